"""The dock's Precision tab: the seed's laboratory test of range and scan-angle precision (the
precision command) as a background task, its per-target table and conclusion, and the measured
sigmas carried into the calibration's set-up. Self-contained: :func:`attach` adds it to the
dock; its option widgets are bound through the schema (``precision*`` objectNames)."""

import os
import tempfile

from qgis.core import Qgis, QgsMapLayerProxyModel
from qgis.gui import QgsMapLayerComboBox
from qgis.PyQt import sip
from qgis.PyQt.QtCore import Qt, QUrl
from qgis.PyQt.QtGui import QDesktopServices
from qgis.PyQt.QtWidgets import (
    QAbstractItemView,
    QComboBox,
    QDoubleSpinBox,
    QFileDialog,
    QFormLayout,
    QFrame,
    QGroupBox,
    QHBoxLayout,
    QHeaderView,
    QLabel,
    QListWidget,
    QProgressBar,
    QPushButton,
    QScrollArea,
    QSpinBox,
    QTableWidget,
    QTableWidgetItem,
    QVBoxLayout,
    QWidget,
)

from ..core.errors import StripCalError
from .messages import OperatorMessage, operator_message
from .settings import Settings
from .task import StripCalTask, start

SUBFOLDER = "precision"          # the tab's results: a folder of their own in the output folder
FILE_FILTER = "Static-scan observations (*.csv *.txt *.tsv *.las *.laz);;All files (*)"
_LAS = (".las", ".laz")


def _spin(name, decimals, hi, step, none_text, suffix):
    """A spin for a nullable number: 0 shows ``none_text`` (the schema's null)."""
    w = QDoubleSpinBox()
    w.setObjectName(name)
    w.setDecimals(decimals)
    w.setRange(0.0, hi)
    w.setSingleStep(step)
    w.setSpecialValueText(none_text)
    w.setSuffix(suffix)
    return w


def _breakable(text):
    """Text whose paths may wrap after a separator (a long path never widens the dock)."""
    return str(text).replace("/", "/\u200b").replace("\\", "\\\u200b")


class _Stop(Exception):
    """What stops a run, in the tab's words."""


class PrecisionTab(QWidget):
    """The tab; ``dock`` is the StripCalDock it lives in (its Data and Sensor tabs give the
    trajectory, mounting and lever arm of LAS inputs, its output folder the results' folder)."""

    def __init__(self, dock):
        super().__init__()
        self.setObjectName("tabPrecision")
        self.dock = dock
        self.settings = Settings()
        self._task = None
        self._result = None
        self._tmp = None
        outer = QVBoxLayout(self)
        outer.setContentsMargins(0, 0, 0, 0)
        scroll = QScrollArea()
        scroll.setWidgetResizable(True)
        scroll.setFrameShape(QFrame.Shape.NoFrame)
        scroll.setHorizontalScrollBarPolicy(Qt.ScrollBarPolicy.ScrollBarAlwaysOff)   # the width of the dock
        outer.addWidget(scroll)
        content = QWidget()
        scroll.setWidget(content)
        v = QVBoxLayout(content)
        v.addWidget(self._wrapping(QLabel(
            "The scanner's own test (seed section 4.1): mirror fixed, repeated ranges to a few targets. The spread "
            "per target is the instrument's precision; its mean becomes the calibration's range and scan-angle "
            "sigmas. LAS inputs use the trajectory and sensor of the Data and Sensor tabs.")))
        box = QGroupBox("Observations")
        bl = QVBoxLayout(box)
        self.inputsList = QListWidget()
        self.inputsList.setObjectName("precisionInputsList")
        self.inputsList.setSelectionMode(QAbstractItemView.SelectionMode.ExtendedSelection)
        self.inputsList.setToolTip("CSV with a header line (time, range_m, scan_angle_deg, optional intensity, "
                                   "target), a table of per-target results (the seed's Table 1), or LAS/LAZ files")
        self.inputsList.setMaximumHeight(90)
        bl.addWidget(self.inputsList)
        row = QHBoxLayout()
        self.addInputsButton = QPushButton("Add…")
        self.removeInputsButton = QPushButton("Remove")
        for b in (self.addInputsButton, self.removeInputsButton):
            row.addWidget(b)
        row.addStretch(1)
        bl.addLayout(row)
        v.addWidget(box)
        form = QFormLayout()
        form.setRowWrapPolicy(QFormLayout.RowWrapPolicy.WrapLongRows)
        self.targetsCombo = QComboBox()
        self.targetsCombo.setObjectName("precisionTargetsCombo")
        self.targetsCombo.setSizeAdjustPolicy(QComboBox.SizeAdjustPolicy.AdjustToMinimumContentsLengthWithIcon)
        self.targetsCombo.setMinimumContentsLength(12)
        form.addRow("Targets from", self.targetsCombo)
        self.polygonsCombo = QgsMapLayerComboBox()
        self.polygonsCombo.setObjectName("precisionPolygonsCombo")
        self.polygonsCombo.setFilters(QgsMapLayerProxyModel.Filter.PolygonLayer)
        self.polygonsCombo.setAllowEmptyLayer(True)
        self.polygonsCombo.setToolTip("a polygon layer: one polygon around each target's points (LAS input); "
                                      "a name, label or id field names the targets")
        form.addRow("Target polygons", self.polygonsCombo)
        self.rangeSpecSpin = _spin("precisionRangeSpecSpin", 4, 100.0, 0.001, "none stated", " m")
        form.addRow("Specified range precision (1σ)", self.rangeSpecSpin)
        self.angleSpecSpin = _spin("precisionAngleSpecSpin", 6, 10.0, 0.0001, "none stated", " °")
        form.addRow("Specified scan-angle precision (1σ)", self.angleSpecSpin)
        self.operatingRangeSpin = _spin("precisionOperatingRangeSpin", 0, 100000.0, 50.0,
                                        "the largest target range", " m")
        form.addRow("Operating range", self.operatingRangeSpin)
        self.minSamplesSpin = QSpinBox()
        self.minSamplesSpin.setObjectName("precisionMinSamplesSpin")
        self.minSamplesSpin.setRange(3, 10_000_000)
        form.addRow("Min. samples per target", self.minSamplesSpin)
        v.addLayout(form)
        row = QHBoxLayout()
        self.runButton = QPushButton("Run precision test")
        self.cancelButton = QPushButton("Cancel")
        self.cancelButton.setEnabled(False)
        self.progressBar = QProgressBar()
        for w in (self.runButton, self.cancelButton, self.progressBar):
            row.addWidget(w)
        v.addLayout(row)
        self.statusLabel = self._wrapping(QLabel(""))
        v.addWidget(self.statusLabel)
        self.resultsTable = QTableWidget(0, 7)
        self.resultsTable.setObjectName("precisionResultsTable")
        self.resultsTable.setHorizontalHeaderLabels(["Target", "n", "Outliers", "Rmean (m)", "STD_R (m)",
                                                     "Amean (°)", "STD_A (°)"])
        self.resultsTable.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.ResizeToContents)
        self.resultsTable.setEditTriggers(QAbstractItemView.EditTrigger.NoEditTriggers)
        self.resultsTable.verticalHeader().setVisible(False)
        self.resultsTable.setMinimumHeight(230)
        v.addWidget(self.resultsTable, 1)
        self.conclusionLabel = self._wrapping(QLabel(""))
        v.addWidget(self.conclusionLabel)
        row = QHBoxLayout()
        self.useButton = QPushButton("Use in calibration")
        self.useButton.setToolTip("set the Sensor tab's range and scan-angle accuracies to the measured means")
        self.openReportButton = QPushButton("Open report")
        for b in (self.useButton, self.openReportButton):
            b.setEnabled(False)
            row.addWidget(b)
        row.addStretch(1)
        v.addLayout(row)
        self.addInputsButton.clicked.connect(self.add_inputs_dialog)
        self.removeInputsButton.clicked.connect(self.remove_selected_inputs)
        self.runButton.clicked.connect(self.run)
        self.cancelButton.clicked.connect(self.cancel)
        self.useButton.clicked.connect(self.use_in_calibration)
        self.openReportButton.clicked.connect(self.open_report)
        self.targetsCombo.currentIndexChanged.connect(self._targets_changed)
        self.inputs_from_settings()

    @staticmethod
    def _wrapping(label):
        label.setWordWrap(True)
        return label

    # ------------------------------------------------------------------ inputs
    def inputs(self):
        return [self.inputsList.item(i).text() for i in range(self.inputsList.count())]

    def set_inputs(self, paths):
        self.inputsList.clear()
        for p in dict.fromkeys(paths):
            self.inputsList.addItem(os.path.abspath(p))
        self.settings.set_value("precision_inputs", self.inputs())

    def inputs_from_settings(self):
        stored = self.settings.value("precision_inputs", []) or []
        stored = [stored] if isinstance(stored, str) else list(stored)
        if stored:
            self.set_inputs([p for p in stored if isinstance(p, str)])

    def add_inputs_dialog(self):
        paths, _ = QFileDialog.getOpenFileNames(self, "Static-scan observations", "", FILE_FILTER)
        if paths:
            self.set_inputs(self.inputs() + paths)

    def remove_selected_inputs(self):
        gone = {i.text() for i in self.inputsList.selectedItems()}
        self.set_inputs([p for p in self.inputs() if p not in gone])

    def _targets_changed(self, *_args):
        self.polygonsCombo.setEnabled(self.targetsCombo.currentData() == "polygons")

    # ------------------------------------------------------------------ run
    def config(self, polygons=None):
        """The precision set-up: the dock's (trajectory, sensor, CRS, this tab's options) with the
        inputs, the target polygons' file and the results' folder; validated."""
        from ..core.config import load_config

        cfg = self.dock.raw_config("precision")
        cfg["precision"]["inputs"] = self.inputs()
        cfg["precision"]["polygons"] = polygons
        if cfg["out"]:
            cfg["out"] = os.path.join(cfg["out"], SUBFOLDER)
        cfg["overwrite"] = True           # the folder is the tab's own: a new test replaces the last one's
        return load_config(cfg)

    def readiness(self, cfg):
        """The first thing that stops a run (an OperatorMessage), or None."""
        files = cfg["precision"]["inputs"]
        if not files:
            return OperatorMessage("Add the observations of the static test (Precision tab: Add…): a CSV with "
                                   "time, range_m and scan_angle_deg, a table of per-target results, or LAS/LAZ.")
        gone = [os.path.basename(p) for p in files if not os.path.isfile(p)]
        if gone:
            return OperatorMessage(f"{', '.join(gone[:3])} not found: remove it or add the file again (Precision tab).")
        if any(p.lower().endswith(_LAS) for p in files) and not cfg["trajectory"]:
            return OperatorMessage("LAS/LAZ observations need the trajectory of the static scan (Data tab) to "
                                   "reconstruct range and scan angle.")
        if not cfg["out"]:
            return OperatorMessage("Choose the output folder (Data tab): the test's results go into its "
                                   f"'{SUBFOLDER}' folder.")
        return None

    def _polygons(self):
        """The chosen polygon layer written to a GeoPackage in the LAS inputs' CRS (None: polygons
        are not asked for); an OperatorMessage when no layer is chosen."""
        from ..core.io import las as lasio
        from . import layers

        if self.targetsCombo.currentData() != "polygons":
            return None
        layer = self.polygonsCombo.currentLayer()
        if layer is None:
            raise _Stop("Choose the layer of target polygons (Precision tab), or find the targets by clustering.")
        las = [p for p in self.inputs() if p.lower().endswith(_LAS) and os.path.isfile(p)]
        crs = self.dock.raw_config("precision")["crs"]
        wkt = crs or (lasio.read_info(las[0]).crs_wkt if las else None)
        self._tmp = tempfile.TemporaryDirectory(prefix="stripcal-targets-")
        return layers.export_regions(layer, os.path.join(self._tmp.name, "targets.gpkg"),
                                     layers.crs_from_setting(wkt), names=True)

    def run(self):
        """Start the test as a background task; returns it (None when the set-up stops it)."""
        if self._task is not None:
            return None
        try:
            cfg = self.config()          # the inputs and the folder first: what the operator gives first
            problem = self.readiness(cfg)
            if problem is None:
                cfg = self.config(self._polygons())
        except _Stop as stop:
            problem = OperatorMessage(str(stop))
        except (StripCalError, OSError) as exc:
            problem = operator_message(exc, tab_of=self.dock.tab_of)
        if problem is not None:
            self._status(problem.text, error=True)
            self.dock.log(f"precision: {problem.text}")
            return None
        self.dock.log(f"precision: {len(cfg['precision']['inputs'])} file(s) -> {cfg['out']}")
        task = StripCalTask(cfg, self._finished, description="StripCal precision")
        task.progressChanged.connect(lambda v: self.progressBar.setValue(int(v)))
        task.status.connect(self._status)
        task.logged.connect(self.dock.log)
        self._task = task
        self._running(True)
        start(task)
        return task

    def cancel(self):
        if self._task is not None:
            self._task.cancel()
            self._status("cancelling…")

    def _running(self, on):
        self.runButton.setEnabled(not on)
        self.cancelButton.setEnabled(on)
        if on:
            self.progressBar.setValue(0)

    def _status(self, text, error=False):
        self.statusLabel.setText(_breakable(text))
        self.statusLabel.setStyleSheet("color: #b00020" if error else "")

    def _finished(self, task):
        if sip.isdeleted(self):
            return
        self._task = None
        self._running(False)
        if task.cancelled:
            self.progressBar.setValue(0)
            self._status("precision test cancelled; nothing was written")
        elif task.error is not None:
            self.progressBar.setValue(0)
            msg = operator_message(task.error, "precision", task.details, self.dock.tab_of)
            self._status(msg.text, error=True)
            self.dock.log(f"precision: error: {msg.text}")
            self.dock.message(msg.text, Qgis.MessageLevel.Critical)
        else:
            self.progressBar.setValue(100)
            self.show_result(task.result)
            for w in task.result.get("warnings", []):
                self.dock.log(f"precision: warning: {w}")
        self._tmp = None

    # ------------------------------------------------------------------ results
    def show_result(self, result):
        self._result = result
        doc = result["precision"]
        t = self.resultsTable
        rows = doc["targets"]
        t.setRowCount(len(rows) + 1)
        fmt = lambda v, spec: "–" if v is None else format(v, spec)  # noqa: E731
        for i, r in enumerate(rows):
            for j, text in enumerate((str(r["id"]), fmt(r["n"], ","), fmt(r["outliers"], "d"),
                                      fmt(r["range_mean_m"], ".3f"), fmt(r["range_std_m"], ".4f"),
                                      fmt(r["angle_mean_deg"], ".4f"), fmt(r["angle_std_deg"], ".5f"))):
                t.setItem(i, j, QTableWidgetItem(text))
        last = len(rows)
        t.setItem(last, 0, QTableWidgetItem("mean"))
        t.setItem(last, 4, QTableWidgetItem(fmt(doc["mean_range_std_m"], ".4f")))
        t.setItem(last, 6, QTableWidgetItem(fmt(doc["mean_angle_std_deg"], ".5f")))
        c = doc["conclusion"]
        self.conclusionLabel.setText("\n".join(f"• {t}" for t in (c["range"], c["scan_angle"], *c["dependence"])))
        self.useButton.setEnabled(bool(doc["setup_fragment"].get("sigmas")))
        self.openReportButton.setEnabled(bool(result["outputs"].get("report")))
        self._status(f"precision of {doc['n_targets']} targets: mean STD_R {fmt(doc['mean_range_std_m'], '.4f')} m, "
                     f"mean STD_A {fmt(doc['mean_angle_std_deg'], '.6f')}°; results in {result['out']}")

    def use_in_calibration(self):
        """The measured sigmas into the dock's set-up (Sensor tab's accuracies)."""
        from ..core.precision import carry_into

        if not self._result:
            return
        fragment = self._result["precision"]["setup_fragment"]
        self.dock.set_config(carry_into(self.dock.raw_config(), fragment), restore_layers=False)
        words = ", ".join(f"{k} {v:g}" for k, v in fragment.get("sigmas", {}).items())
        self.dock.log(f"precision: the calibration's sigmas set from the test ({words})")
        self.dock.message(f"The calibration now uses the measured sigmas ({words}).", Qgis.MessageLevel.Success)

    def open_report(self):
        path = (self._result or {}).get("outputs", {}).get("report")
        if path and os.path.isfile(path):
            QDesktopServices.openUrl(QUrl.fromLocalFile(path))

    def cleanup(self):
        if self._task is not None:
            self._task.on_finished = None
            self._task.cancel()
            self._task = None


def attach(dock):
    """Add the Precision tab before the dock's Log tab and expose its option widgets on the dock
    (the schema binds them by objectName); call before the dock fills its combos."""
    tab = PrecisionTab(dock)
    index = dock.tabs.indexOf(dock.tabLog)
    dock.tabs.insertTab(index if index >= 0 else dock.tabs.count(), tab, "Precision")
    for w in (tab.targetsCombo, tab.rangeSpecSpin, tab.angleSpecSpin, tab.operatingRangeSpin, tab.minSamplesSpin):
        setattr(dock, w.objectName(), w)
    dock.precisionTab = tab
    return tab
