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
from ..core.options import get, put
from ..core.errors import ConfigError, StripCalError
from . import bindings, layers, precision_tab
from .installer import InstallerPart
from .strip_info import StripInfoPart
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
KEPT_BY_DEFAULTS = ("strips", "split_by_point_source", "scanner_channel", "crs", "trajectory", "trajectory_format",
                    "trajectory_ascii", "time_system", "gps_week", "out", "lever_arm", "mounting_deg")


def icon(name):
    return QIcon(os.path.join(ICON_DIR, name))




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


class StripCalDock(StripsPart, StripInfoPart, RegionsPart, RunsPart, ResultsPart, InstallerPart, NoticesPart,
                   QgsDockWidget, FORM_CLASS):
    """The dock widget. ``iface`` is QGIS's QgisInterface."""

    setupChanged = pyqtSignal()  # noqa: N815 - Qt naming
    drawingChanged = pyqtSignal(bool)  # noqa: N815 - the region tool was (de)activated

    def __init__(self, iface, parent=None):
        super().__init__(parent)
        self.setupUi(self)
        precision_tab.attach(self)   # the Precision tab (its option widgets before the combos are filled)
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
        self._restoring_layers = False
        self.map_tool = RegionMapTool(iface.mapCanvas())
        self._save_timer = QTimer(self, singleShot=True, interval=400)
        self._save_timer.timeout.connect(self.save_settings)
        self._preview_timer = QTimer(self, singleShot=True, interval=300)
        self._preview_timer.timeout.connect(self.update_preview)
        self._status_timer = QTimer(self, singleShot=True, interval=150)
        self._status_timer.timeout.connect(self.refresh_status)
        self._init_widgets()
        self._connect()
        self.init_info_button()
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
        bindings.fill_combos(self)   # the option combos: the schema's choices
        for text, data in (("degrees", "deg"), ("radians", "rad")):
            self.asciiAnglesCombo.addItem(text, data)
        self.regionsLayerCombo.setFilters(QgsMapLayerProxyModel.Filter.PolygonLayer)
        self.regionsLayerCombo.setAllowEmptyLayer(True)
        self.crsWidget.setOptionVisible(self.crsWidget.CrsOption.CrsNotSet, True)
        self.outFolder.setStorageMode(QgsFileWidget.StorageMode.GetDirectory)
        self.outFolder.setDialogTitle("StripCal output folder")
        self.trajectoryFile.setDialogTitle("Trajectory (SBET or ASCII)")
        self.controlFile.setDialogTitle("Control planes or ground control points")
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
        self.channelCheck.toggled.connect(self.channelSpin.setEnabled)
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
        self.channelCheck.toggled.connect(self._inputs_changed)
        self.channelSpin.valueChanged.connect(self._inputs_changed)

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
    def raw_config(self, command="calibrate"):
        """The widgets' set-up as a config dict (not validated): every option the schema binds
        to the dock read from its widgets; the others kept from the last loaded set-up."""
        c = copy.deepcopy(self._base)
        c["command"] = command
        for o in bindings.DOCK_OPTIONS:
            base = get(self._base, o.key)
            custom = self._CUSTOM.get(o.key)
            put(c, o.key, getattr(self, f"_get_{custom}")(base) if custom else bindings.read(self, o, base))
        return c

    def config(self, command="calibrate"):
        """The validated config for ``command`` (raises ConfigError naming the key)."""
        return load_config(self.raw_config(command))

    def set_config(self, cfg, restore_layers=True):
        """Fill the widgets from a config dict or set-up file (validated first) and, unless
        ``restore_layers`` is False, show its regions and footprints on the map."""
        cfg = load_config(cfg)
        self._filling = True
        try:
            self._base = copy.deepcopy(cfg)
            self._restoring_layers = restore_layers
            for o in bindings.DOCK_OPTIONS:
                custom = self._CUSTOM.get(o.key)
                if custom:
                    getattr(self, f"_set_{custom}")(get(cfg, o.key))
                else:
                    bindings.write(self, o, get(cfg, o.key))
            self._format_changed()
            self._regions_enabled(self.regionsCheck.isChecked())
            self.controlModeCombo.setEnabled(self.controlCheck.isChecked())
        finally:
            self._filling = False
        self._changed()
        if restore_layers:
            self._preview_timer.start()

    #: options whose widgets need more than one binding: key -> name of the _get_/_set_ pair
    _CUSTOM = {"strips": "strips", "trajectory_ascii": "ascii", "estimate": "estimate",
               "planes.source": "plane_source", "planes.regions": "regions"}

    def _get_strips(self, _base):
        return self.strips()

    def _set_strips(self, paths):
        self.stripsList.clear()
        self.add_strips(paths)

    def _get_ascii(self, base):
        ascii_opts = dict(base or {})
        columns = columns_from_text(self.asciiColumnsEdit.text())
        if columns:
            ascii_opts["columns"] = columns
            ascii_opts["angle_units"] = self.asciiAnglesCombo.currentData()
        else:
            ascii_opts.pop("columns", None)
        return ascii_opts

    def _set_ascii(self, ascii_opts):
        ascii_opts = ascii_opts or {}
        self.asciiColumnsEdit.setText(columns_to_text(ascii_opts.get("columns")))
        bindings.set_combo(self.asciiAnglesCombo, ascii_opts.get("angle_units", "deg"))

    def _get_estimate(self, _base):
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

    def _set_estimate(self, modes):
        for name in PARAMETERS:
            mode = modes.get(name, DEFAULT_ESTIMATE[name])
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

    def _get_plane_source(self, _base):
        auto, regions = self.autoPlanesCheck.isChecked(), self.regionsCheck.isChecked()
        return {(True, False): "auto", (False, True): "regions", (True, True): "both"}.get((auto, regions), "none")

    def _set_plane_source(self, source):
        self.autoPlanesCheck.setChecked(source in ("auto", "both"))
        self.regionsCheck.setChecked(source in ("regions", "both"))

    def _get_regions(self, _base):
        if not self.regionsCheck.isChecked():
            return None
        path = self.regions_path()
        if path is None:
            raise ConfigError("planes.regions", "no regions: draw them on the map or choose a polygon layer")
        return path

    def _set_regions(self, path):
        if self._restoring_layers:
            self._load_regions(path)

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
            self.log(f"set-up not stored in the project: {operator_message(exc, tab_of=self.tab_of).text}")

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
        self.precisionTab.cleanup()
        canvas = self.iface.mapCanvas()
        if canvas.mapTool() is self.map_tool:
            canvas.unsetMapTool(self.map_tool)
        self.map_tool.remove()
