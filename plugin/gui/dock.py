"""The StripCal dock: the calibration set-up form (``ui/stripcal_dock.ui``, loaded at run
time) and the parts it is assembled from, one module each: the strips list
(``strips_list.py``), candidate regions (``regions.py``), runs and the readiness of the
set-up (``runs.py``), results (``results_view.py``), the package installer
(``installer.py``) and what the operator reads (``notices.py``, ``messages.py``).

:meth:`StripCalDock.config` turns the widgets into a validated config dict
(``core/config.py``); :meth:`set_config` fills them from one. Keys the dock does not show are
kept from the last loaded set-up.
"""

import copy
import os

from qgis.core import QgsCoordinateReferenceSystem, QgsMapLayerProxyModel
from qgis.gui import QgsDockWidget, QgsFileWidget
from qgis.PyQt import uic
from qgis.PyQt.QtCore import Qt, QTimer, pyqtSignal
from qgis.PyQt.QtGui import QDoubleValidator, QIcon
from qgis.PyQt.QtWidgets import (
    QAbstractSpinBox,
    QCheckBox,
    QComboBox,
    QFileDialog,
    QHeaderView,
    QLineEdit,
    QMessageBox,
    QTableWidgetItem,
)

from ..core.config import DEFAULT_ESTIMATE, PARAMETERS, load_config, save_config
from ..core.errors import ConfigError, StripCalError
from . import layers
from .installer import InstallerPart
from .maptool import RegionMapTool
from .messages import PARAMETER_LABELS, operator_message
from .notices import NoticesPart
from .regions import RegionsPart
from .results_view import ResultsPart
from .runs import RunsPart
from .settings import Settings, read_project_setup, relative_setup, write_project_setup
from .strips_list import StripsPart
from .task import RUNNING

PLUGIN_DIR = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
UI_PATH = os.path.join(PLUGIN_DIR, "ui", "stripcal_dock.ui")
ICON_DIR = os.path.join(PLUGIN_DIR, "resources", "icons")

FORM_CLASS, _ = uic.loadUiType(UI_PATH)

MODES = ("free", "fixed", "prior")
#: what "Defaults" keeps: the data and the installation of the sensor (config keys)
KEPT_BY_DEFAULTS = ("strips", "split_by_point_source", "crs", "trajectory", "trajectory_format",
                    "trajectory_ascii", "time_system", "gps_week", "out", "lever_arm", "mounting_deg")


def icon(name):
    return QIcon(os.path.join(ICON_DIR, name))


def crs_setting(crs):
    """The config 'crs' value for a QgsCoordinateReferenceSystem (authority id when it has one)."""
    if not crs.isValid():
        return None
    return crs.authid() or crs.toWkt(QgsCoordinateReferenceSystem.WktVariant.WKT_PREFERRED)


def columns_from_text(text):
    """'time,lat,-,lon' (names in file order, '-' for a skipped column) -> {name: index};
    'time=GPSTime,lat=Latitude' (name=header) -> {name: header}."""
    out = {}
    for i, token in enumerate(t.strip() for t in text.split(",") if text.strip()):
        if "=" in token:
            name, header = (x.strip() for x in token.split("=", 1))
            out[name] = header
        elif token and token != "-":
            out[token] = i
    return out


def columns_to_text(columns):
    """The inverse of :func:`columns_from_text` (header-name mappings shown as name=header)."""
    if not columns:
        return ""
    if not all(isinstance(v, int) for v in columns.values()):
        return ",".join(f"{k}={v}" for k, v in columns.items())
    names = ["-"] * (max(columns.values()) + 1)
    for name, i in columns.items():
        names[i] = name
    return ",".join(names)


class StripCalDock(StripsPart, RegionsPart, RunsPart, ResultsPart, InstallerPart, NoticesPart,
                   QgsDockWidget, FORM_CLASS):
    """The dock widget. ``iface`` is QGIS's QgisInterface."""

    setupChanged = pyqtSignal()  # noqa: N815 - Qt naming
    drawingChanged = pyqtSignal(bool)  # noqa: N815 - the region tool was (de)activated

    def __init__(self, iface, parent=None):
        super().__init__(parent)
        self.setupUi(self)
        self.setObjectName("StripCalDock")
        self.iface = iface
        self.settings = Settings()
        self._base = load_config({})
        self._task = None
        self._preview_task = None
        self._preview_pending = False
        self._preview_on_show = False
        self._result = None
        self._regions_layer_id = None
        self._strip_crs = QgsCoordinateReferenceSystem()
        self._filling = True  # no saving or status while the form is built
        self.map_tool = RegionMapTool(iface.mapCanvas())
        self._save_timer = QTimer(self, singleShot=True, interval=400)
        self._save_timer.timeout.connect(self.save_settings)
        self._preview_timer = QTimer(self, singleShot=True, interval=300)
        self._preview_timer.timeout.connect(self.update_preview)
        self._status_timer = QTimer(self, singleShot=True, interval=150)
        self._status_timer.timeout.connect(self.refresh_status)
        self._init_widgets()
        self._connect()
        self.setAcceptDrops(True)
        self._filling = False
        stored = self.settings.setup()  # layers follow in restore_layers(), once QGIS has started
        self.set_config(stored if stored is not None else load_config({}), restore_layers=False)
        missing = self.update_install_strip()
        if missing:
            self.log(f"missing Python packages: {', '.join(missing)} (the “Install packages” button installs them)")
        self.refresh_status()

    # ------------------------------------------------------------------ set-up
    def _init_widgets(self):
        for combo, items in (
            (self.trajectoryFormatCombo, (("Automatic", "auto"), ("SBET (binary)", "sbet"), ("ASCII", "ascii"))),
            (self.asciiAnglesCombo, (("degrees", "deg"), ("radians", "rad"))),
            (self.timeSystemCombo, (("From the LAS header", "auto"), ("GPS seconds of week", "week_seconds"),
                                    ("Adjusted standard GPS time", "adjusted_standard"))),
            (self.lazCombo, (("as each input", None), ("LAS", False), ("LAZ", True))),
            (self.methodCombo, (("shift model (fast)", "fast"), ("exact chain", "exact"))),
            (self.stripOffsetsCombo, (("none", "none"), ("height (z)", "z"), ("x, y, z", "xyz"),
                                      ("x, y, z and attitude", "full"))),
            (self.controlModeCombo, (("weighted", "weighted"), ("fixed", "fixed"))),
        ):
            for text, data in items:
                combo.addItem(text, data)
        self.regionsLayerCombo.setFilters(QgsMapLayerProxyModel.Filter.PolygonLayer)
        self.regionsLayerCombo.setAllowEmptyLayer(True)
        self.crsWidget.setOptionVisible(self.crsWidget.CrsOption.CrsNotSet, True)
        self.outFolder.setStorageMode(QgsFileWidget.StorageMode.GetDirectory)
        self.outFolder.setDialogTitle("StripCal output folder")
        self.trajectoryFile.setDialogTitle("Trajectory (SBET or ASCII)")
        self.controlFile.setDialogTitle("Control planes")
        self.drawRegionsButton.setIcon(icon("regions.svg"))
        self.detectPlanesButton.setIcon(icon("planes.svg"))
        self.runButton.setIcon(icon("stripcal.svg"))
        self.setWindowIcon(icon("stripcal.svg"))
        for sb in self.findChildren(QAbstractSpinBox):
            sb.setKeyboardTracking(False)
        self._init_param_table()
        self.resultsTable.setColumnCount(4)
        self.resultsTable.setHorizontalHeaderLabels(["Parameter", "Value", "σ", "t"])
        self.resultsTable.horizontalHeaderItem(3).setToolTip("t = (estimate - a priori) / σ; ✓: significant")
        self.resultsTable.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.ResizeToContents)
        if layers.point_cloud_provider() is None:
            self.addLayersButton.setEnabled(False)
            self.addLayersButton.setToolTip("This QGIS build has no point-cloud provider for LAS/LAZ (no PDAL)")
            self.loadCorrectedButton.setToolTip(layers.no_point_cloud_message())

    def _init_param_table(self):
        t = self.paramTable
        t.setColumnCount(4)
        t.setRowCount(len(PARAMETERS))
        t.setHorizontalHeaderLabels(["Parameter", "Mode", "Prior value", "Prior σ"])
        header = t.horizontalHeader()
        resize = QHeaderView.ResizeMode
        for col, mode in enumerate((resize.ResizeToContents, resize.ResizeToContents, resize.Stretch,
                                    resize.Stretch)):
            header.setSectionResizeMode(col, mode)
        self._mode_combos = {}
        self._prior_edits = {}
        for row, name in enumerate(PARAMETERS):
            label, unit = PARAMETER_LABELS[name]
            item = QTableWidgetItem(f"{label} [{unit}]" if unit else label)
            item.setFlags(Qt.ItemFlag.ItemIsEnabled)
            item.setData(Qt.ItemDataRole.UserRole, name)
            t.setItem(row, 0, item)
            combo = QComboBox()
            combo.addItems(MODES)
            t.setCellWidget(row, 1, combo)
            value, sigma = QLineEdit(), QLineEdit()
            value.setPlaceholderText("a priori")
            sigma.setPlaceholderText("σ")
            for edit in (value, sigma):
                edit.setValidator(QDoubleValidator())
                edit.setFrame(False)
            t.setCellWidget(row, 2, value)
            t.setCellWidget(row, 3, sigma)
            self._mode_combos[name] = combo
            self._prior_edits[name] = (value, sigma)
            combo.currentTextChanged.connect(lambda mode, n=name: self._mode_changed(n, mode))
        t.resizeRowsToContents()
        t.setHorizontalScrollBarPolicy(Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        t.setFixedHeight(t.horizontalHeader().sizeHint().height() + sum(t.rowHeight(r) for r in range(t.rowCount()))
                         + 2 * t.frameWidth())

    def _mode_changed(self, name, mode):
        for edit in self._prior_edits[name]:
            edit.setEnabled(mode == "prior")

    def _connect(self):
        self.loadSetupButton.clicked.connect(self.load_setup_dialog)
        self.saveSetupButton.clicked.connect(self.save_setup_dialog)
        self.resetSetupButton.clicked.connect(lambda: self.reset_to_defaults(confirm=True))
        self.installButton.clicked.connect(self.install_packages)
        self.addStripsButton.clicked.connect(self.add_strips_dialog)
        self.addLayersButton.clicked.connect(self.add_strips_from_layers)
        self.removeStripsButton.clicked.connect(self.remove_selected_strips)
        self.clearStripsButton.clicked.connect(lambda: self.set_strips([]))
        self.crsCheck.toggled.connect(self.crsWidget.setEnabled)
        self.heightRangeCheck.toggled.connect(self.zMinSpin.setEnabled)
        self.heightRangeCheck.toggled.connect(self.zMaxSpin.setEnabled)
        self.controlCheck.toggled.connect(self.controlFile.setEnabled)
        self.controlCheck.toggled.connect(self.controlModeCombo.setEnabled)
        self.regionsCheck.toggled.connect(self._regions_enabled)
        self.drawnRadio.toggled.connect(lambda _checked: self._regions_enabled(self.regionsCheck.isChecked()))
        self.trajectoryFormatCombo.currentIndexChanged.connect(self._format_changed)
        self.drawRegionsButton.toggled.connect(self.set_drawing)
        self.clearRegionsButton.clicked.connect(self.clear_regions)
        self.map_tool.regionDrawn.connect(self._region_drawn)
        self.map_tool.deactivated.connect(lambda: self._show_drawing(False))
        self.detectPlanesButton.clicked.connect(self.detect_planes)
        self.runButton.clicked.connect(self.run_calibration)
        self.cancelButton.clicked.connect(self.cancel)
        self.openReportButton.clicked.connect(self.open_report)
        self.openFolderButton.clicked.connect(self.open_folder)
        self.loadQcButton.clicked.connect(self.load_qc_layers)
        self.loadPlanesButton.clicked.connect(self.load_planes_layer)
        self.loadCorrectedButton.clicked.connect(self.load_corrected_layers)
        self.clearLogButton.clicked.connect(self.logText.clear)
        self.tabs.currentChanged.connect(self._tab_changed)
        # every edit: persist (debounced) and re-read the status; strips or trajectory: redraw the preview
        for w in self.findChildren(QAbstractSpinBox):
            w.editingFinished.connect(self._changed)
            if hasattr(w, "valueChanged"):
                w.valueChanged.connect(self._changed)
        for w in self.findChildren(QCheckBox):
            w.toggled.connect(self._changed)
        for w in self.findChildren(QComboBox):
            w.currentIndexChanged.connect(self._changed)
        for w in self.findChildren(QLineEdit):
            w.textChanged.connect(self._changed)
        for w in (self.outFolder, self.controlFile):
            w.fileChanged.connect(self._changed)
        self.outFolder.fileChanged.connect(lambda _path: self._update_regions_count())
        self.trajectoryFile.fileChanged.connect(self._inputs_changed)
        self.splitPsidCheck.toggled.connect(self._inputs_changed)
        self.crsWidget.crsChanged.connect(self._inputs_changed)
        self.crsCheck.toggled.connect(self._inputs_changed)

    def _tab_changed(self, _index):
        if self.tabs.currentWidget() is self.tabLog:  # the Log tab shows the newest lines
            bar = self.logText.verticalScrollBar()
            bar.setValue(bar.maximum())

    def _regions_enabled(self, on):
        drawn = self.drawnRadio.isChecked()
        for w in (self.drawnRadio, self.layerRadio):
            w.setEnabled(on)
        for w in (self.drawRegionsButton, self.clearRegionsButton):
            w.setEnabled(on and drawn)
        self.regionsLayerCombo.setEnabled(on and not drawn)

    def _format_changed(self):
        ascii_ = self.trajectoryFormatCombo.currentData() == "ascii"
        self.asciiColumnsEdit.setEnabled(ascii_)
        self.asciiAnglesCombo.setEnabled(ascii_)

    def _changed(self, *_args):
        if not self._filling:
            self._run_outcome = None  # an old run's error never outlives a change of the set-up
            self._save_timer.start()
            self._status_timer.start()
            self.setupChanged.emit()

    def _inputs_changed(self, *_args):
        self._changed()
        if not self._filling:
            self._preview_timer.start()

    # ------------------------------------------------------------------ config <-> widgets
    @staticmethod
    def _num(spin, base):
        """Spin value, or the base value it shows (keeps the precision of a loaded set-up)."""
        v = spin.value()
        if base is not None and round(float(base), spin.decimals()) == round(v, spin.decimals()):
            return base
        return v

    @staticmethod
    def _set_combo(combo, data):
        """Select ``data``; a value the combo does not list is added, never replaced."""
        i = combo.findData(data)
        if i < 0:
            combo.addItem(str(data), data)
            i = combo.count() - 1
        combo.setCurrentIndex(i)

    def raw_config(self, command="calibrate"):
        """The widgets' set-up as a config dict (not validated)."""
        b = self._base
        c = copy.deepcopy(b)
        c["command"] = command
        c["strips"] = self.strips()
        c["split_by_point_source"] = self.splitPsidCheck.isChecked()
        c["crs"] = crs_setting(self.crsWidget.crs()) if self.crsCheck.isChecked() else None
        c["trajectory"] = self.trajectoryFile.filePath() or None
        c["trajectory_format"] = self.trajectoryFormatCombo.currentData()
        ascii_opts = dict(b["trajectory_ascii"] or {})
        columns = columns_from_text(self.asciiColumnsEdit.text())
        if columns:
            ascii_opts["columns"] = columns
            ascii_opts["angle_units"] = self.asciiAnglesCombo.currentData()
        else:
            ascii_opts.pop("columns", None)
        c["trajectory_ascii"] = ascii_opts
        c["time_system"] = self.timeSystemCombo.currentData()
        c["gps_week"] = self.gpsWeekSpin.value() or None
        c["time_offset_s"] = self._num(self.timeOffsetSpin, b["time_offset_s"])
        c["max_gap_s"] = self._num(self.maxGapSpin, b["max_gap_s"])
        c["lever_arm"] = [self._num(s, v) for s, v in zip((self.leverXSpin, self.leverYSpin, self.leverZSpin),
                                                            b["lever_arm"])]
        c["mounting_deg"] = [self._num(s, v) for s, v in zip(
            (self.mountRollSpin, self.mountPitchSpin, self.mountHeadingSpin), b["mounting_deg"])]
        c["boresight_deg"] = [self._num(s, v) for s, v in zip(
            (self.boreRollSpin, self.borePitchSpin, self.boreHeadingSpin), b["boresight_deg"])]
        c["range_bias_m"] = self._num(self.rangeBiasSpin, b["range_bias_m"])
        c["scan_angle_bias_deg"] = self._num(self.scanBiasSpin, b["scan_angle_bias_deg"])
        ppm = self._num(self.rangeScaleSpin, b["range_scale"] * 1e6)
        c["range_scale"] = b["range_scale"] if ppm == b["range_scale"] * 1e6 else ppm * 1e-6
        s, bs = c["sigmas"], b["sigmas"]
        s["position_m"] = self._num(self.sigPosSpin, bs["position_m"])
        s["position_vertical_m"] = self._num(self.sigPosVSpin, bs["position_vertical_m"]) or None
        s["attitude_deg"] = self._num(self.sigAttSpin, bs["attitude_deg"])
        s["heading_deg"] = self._num(self.sigHeadSpin, bs["heading_deg"]) or None
        s["range_m"] = self._num(self.sigRangeSpin, bs["range_m"])
        s["scan_angle_deg"] = self._num(self.sigScanSpin, bs["scan_angle_deg"])
        c["estimate"] = self._estimate()
        c["strip_offsets"] = self.stripOffsetsCombo.currentData()
        a = c["adjustment"]
        a["max_iterations"] = self.maxIterSpin.value()
        a["alpha"] = self._num(self.alphaSpin, b["adjustment"]["alpha"])
        a["snooping"] = self.snoopingCheck.isChecked()
        p, bp = c["planes"], b["planes"]
        auto, regions = self.autoPlanesCheck.isChecked(), self.regionsCheck.isChecked()
        p["source"] = {(True, False): "auto", (False, True): "regions", (True, True): "both"}.get(
            (auto, regions), "none")
        p["regions"] = self.regions_path() if regions else None
        if regions and p["regions"] is None:
            raise ConfigError("planes.regions", "no regions: draw them on the map or choose a polygon layer")
        p["height_range"] = ([self.zMinSpin.value(), self.zMaxSpin.value()]
                             if self.heightRangeCheck.isChecked() else None)
        p["control"] = (self.controlFile.filePath() or None) if self.controlCheck.isChecked() else None
        p["control_mode"] = self.controlModeCombo.currentData()
        p["max_sigma_m"] = self._num(self.maxSigmaSpin, bp["max_sigma_m"])
        p["min_points"] = self.minPointsSpin.value()
        p["min_extent_m"] = self._num(self.minExtentSpin, bp["min_extent_m"])
        p["max_points_per_plane_strip"] = self.maxPointsSpin.value()
        c["out"] = self.outFolder.filePath() or None
        c["overwrite"] = self.overwriteCheck.isChecked()
        c["output"]["laz"] = self.lazCombo.currentData()
        c["output"]["correction_method"] = self.methodCombo.currentData()
        c["qc"]["cell_size_m"] = self._num(self.qcCellSpin, b["qc"]["cell_size_m"])
        return c

    def config(self, command="calibrate"):
        """The validated config for ``command`` (raises ConfigError naming the key)."""
        return load_config(self.raw_config(command))

    def _estimate(self):
        out = {}
        for name in PARAMETERS:
            mode = self._mode_combos[name].currentText()
            if mode != "prior":
                out[name] = mode
                continue
            value, sigma = (e.text().strip() for e in self._prior_edits[name])
            try:
                out[name] = {"prior": float(value) if value else None, "sigma": float(sigma)}
            except ValueError:
                raise ConfigError(f"estimate.{name}", "a prior needs a standard deviation (Estimate tab)") from None
        return out

    def set_config(self, cfg, restore_layers=True):
        """Fill the widgets from a config dict or set-up file (validated first) and, unless
        ``restore_layers`` is False, show its regions and footprints on the map."""
        cfg = load_config(cfg)
        self._filling = True
        try:
            self._base = copy.deepcopy(cfg)
            self.stripsList.clear()
            self.add_strips(cfg["strips"])
            self.splitPsidCheck.setChecked(cfg["split_by_point_source"])
            self.crsCheck.setChecked(bool(cfg["crs"]))
            self.crsWidget.setEnabled(bool(cfg["crs"]))
            self.crsWidget.setCrs(layers.crs_from_setting(cfg["crs"]))
            self.trajectoryFile.setFilePath(cfg["trajectory"] or "")
            self._set_combo(self.trajectoryFormatCombo, cfg["trajectory_format"])
            ascii_opts = cfg["trajectory_ascii"] or {}
            self.asciiColumnsEdit.setText(columns_to_text(ascii_opts.get("columns")))
            self._set_combo(self.asciiAnglesCombo, ascii_opts.get("angle_units", "deg"))
            self._format_changed()
            self._set_combo(self.timeSystemCombo, cfg["time_system"])
            self.gpsWeekSpin.setValue(cfg["gps_week"] or 0)
            self.timeOffsetSpin.setValue(cfg["time_offset_s"])
            self.maxGapSpin.setValue(cfg["max_gap_s"])
            for spins, key in (((self.leverXSpin, self.leverYSpin, self.leverZSpin), "lever_arm"),
                               ((self.mountRollSpin, self.mountPitchSpin, self.mountHeadingSpin), "mounting_deg"),
                               ((self.boreRollSpin, self.borePitchSpin, self.boreHeadingSpin), "boresight_deg")):
                for spin, v in zip(spins, cfg[key]):
                    spin.setValue(v)
            self.rangeBiasSpin.setValue(cfg["range_bias_m"])
            self.scanBiasSpin.setValue(cfg["scan_angle_bias_deg"])
            self.rangeScaleSpin.setValue(cfg["range_scale"] * 1e6)
            s = cfg["sigmas"]
            self.sigPosSpin.setValue(s["position_m"])
            self.sigPosVSpin.setValue(s["position_vertical_m"] or 0.0)
            self.sigAttSpin.setValue(s["attitude_deg"])
            self.sigHeadSpin.setValue(s["heading_deg"] or 0.0)
            self.sigRangeSpin.setValue(s["range_m"])
            self.sigScanSpin.setValue(s["scan_angle_deg"])
            for name in PARAMETERS:
                mode = cfg["estimate"].get(name, DEFAULT_ESTIMATE[name])
                value_edit, sigma_edit = self._prior_edits[name]
                if isinstance(mode, dict):
                    self._mode_combos[name].setCurrentText("prior")
                    value_edit.setText("" if mode.get("prior") is None else repr(mode["prior"]))
                    sigma_edit.setText(repr(mode["sigma"]))
                else:
                    self._mode_combos[name].setCurrentText(mode)
                    value_edit.clear()
                    sigma_edit.clear()
                self._mode_changed(name, self._mode_combos[name].currentText())
            self._set_combo(self.stripOffsetsCombo, cfg["strip_offsets"])
            a = cfg["adjustment"]
            self.maxIterSpin.setValue(a["max_iterations"])
            self.alphaSpin.setValue(a["alpha"])
            self.snoopingCheck.setChecked(a["snooping"])
            p = cfg["planes"]
            self.autoPlanesCheck.setChecked(p["source"] in ("auto", "both"))
            self.regionsCheck.setChecked(p["source"] in ("regions", "both"))
            if restore_layers:
                self._load_regions(p["regions"])
            self._regions_enabled(self.regionsCheck.isChecked())
            self.heightRangeCheck.setChecked(p["height_range"] is not None)
            if p["height_range"] is not None:
                self.zMinSpin.setValue(p["height_range"][0])
                self.zMaxSpin.setValue(p["height_range"][1])
            self.zMinSpin.setEnabled(p["height_range"] is not None)
            self.zMaxSpin.setEnabled(p["height_range"] is not None)
            self.controlCheck.setChecked(bool(p["control"]))
            self.controlFile.setFilePath(p["control"] or "")
            self.controlFile.setEnabled(bool(p["control"]))
            self._set_combo(self.controlModeCombo, p["control_mode"])
            self.controlModeCombo.setEnabled(bool(p["control"]))
            self.maxSigmaSpin.setValue(p["max_sigma_m"])
            self.minPointsSpin.setValue(p["min_points"])
            self.minExtentSpin.setValue(p["min_extent_m"])
            self.maxPointsSpin.setValue(p["max_points_per_plane_strip"])
            self.outFolder.setFilePath(cfg["out"] or "")
            self.overwriteCheck.setChecked(cfg["overwrite"])
            self._set_combo(self.lazCombo, cfg["output"]["laz"])
            self._set_combo(self.methodCombo, cfg["output"]["correction_method"])
            self.qcCellSpin.setValue(cfg["qc"]["cell_size_m"])
        finally:
            self._filling = False
        self._changed()
        if restore_layers:
            self._preview_timer.start()

    def restore_layers(self):
        """The set-up's layers (drawn regions, footprints), once QGIS can take layers."""
        self._load_regions(self._base["planes"]["regions"])
        self._preview_timer.start()

    def reset_to_defaults(self, confirm=False):
        """Every option back to its default, keeping the data (strips, trajectory, output folder,
        CRS) and the sensor's installation (lever arm, mounting); asks first when ``confirm``."""
        if confirm:
            answer = QMessageBox.question(
                self, "StripCal: defaults",
                "Set every option back to its default?\n\nKept: the strips, the trajectory, the output folder, "
                "the CRS, the lever arm and the mounting.",
                QMessageBox.StandardButton.Yes | QMessageBox.StandardButton.Cancel, QMessageBox.StandardButton.Cancel)
            if answer != QMessageBox.StandardButton.Yes:
                return False
        try:
            current = self.config()
        except StripCalError:
            current = self._base
        kept = {k: copy.deepcopy(current[k]) for k in KEPT_BY_DEFAULTS}
        self.set_config(load_config(kept))
        self.log("options set back to their defaults (data, lever arm and mounting kept)")
        return True

    # ------------------------------------------------------------------ persistence
    def save_settings(self):
        """Store the set-up in QgsSettings (skipped while it does not validate)."""
        try:
            self.settings.set_setup(self.config())
        except StripCalError:
            pass

    def store_in_project(self, *_args):
        try:
            write_project_setup(self.prepare(self.config()))
        except StripCalError as exc:
            self.log(f"set-up not stored in the project: {operator_message(exc).text}")

    def load_from_project(self, *_args):
        cfg = read_project_setup()
        self._run_outcome = None  # another project: the last run's outcome is not its
        if cfg is not None:
            self.set_config(cfg)
            self.log("set-up read from the project")
        self._status_timer.start()

    def load_setup(self, path):
        self.set_config(path)
        self.log(f"set-up loaded from {path}")

    def save_setup(self, path):
        """Write the set-up file (paths relative to its folder where they lie below it, the
        regions always), the same JSON the command line reads with --config."""
        cfg = self.prepare(self.config())
        save_config(relative_setup(cfg, os.path.dirname(os.path.abspath(path))), path)
        self.log(f"set-up saved to {path}")
        return cfg

    def load_setup_dialog(self):
        path, _ = QFileDialog.getOpenFileName(self, "Load a StripCal set-up", self.settings.last_dir,
                                              "StripCal set-up (*.json)")
        if path:
            try:
                self.load_setup(path)
            except StripCalError as exc:
                self.error(exc)

    def save_setup_dialog(self):
        path, _ = QFileDialog.getSaveFileName(self, "Save the StripCal set-up", self.settings.last_dir,
                                              "StripCal set-up (*.json)")
        if path:
            if not path.lower().endswith(".json"):
                path += ".json"
            try:
                self.save_setup(path)
            except (StripCalError, OSError) as exc:
                self.error(exc)

    # ------------------------------------------------------------------ teardown
    def cleanup(self):
        """Before unload: stop timers and tasks, release the map tool."""
        for timer in (self._save_timer, self._preview_timer, self._status_timer):
            timer.stop()
        self.save_settings()
        for task in (self._task, self._preview_task):
            if task is not None:
                task.on_finished = None
                task.cancel()
        if self._install_task is not None:
            self._install_task.cancel()
            RUNNING.discard(self._install_task)
        self._task = self._preview_task = self._install_task = None
        canvas = self.iface.mapCanvas()
        if canvas.mapTool() is self.map_tool:
            canvas.unsetMapTool(self.map_tool)
        self.map_tool.remove()
