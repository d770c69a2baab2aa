"""The StripCal dock: the calibration set-up, the runs and their results.

The form comes from ``ui/stripcal_dock.ui`` (loaded at run time). :meth:`StripCalDock.config`
turns the widgets into a validated config dict (``core/config.py``); :meth:`set_config` fills
them from one. Keys the dock does not show are kept from the last loaded set-up.
"""

import copy
import datetime
import hashlib
import html
import os

from qgis.core import (
    Qgis,
    QgsApplication,
    QgsCoordinateReferenceSystem,
    QgsCoordinateTransform,
    QgsMapLayerProxyModel,
    QgsProject,
    QgsRectangle,
    QgsVectorLayer,
)
from qgis.gui import QgsDockWidget, QgsFileWidget
from qgis.PyQt import sip, uic
from qgis.PyQt.QtCore import Qt, QTimer, QUrl, pyqtSignal
from qgis.PyQt.QtGui import QDesktopServices, QDoubleValidator, QIcon
from qgis.PyQt.QtWidgets import (
    QAbstractSpinBox,
    QCheckBox,
    QComboBox,
    QFileDialog,
    QHeaderView,
    QBoxLayout,
    QLayout,
    QLineEdit,
    QListWidgetItem,
    QPushButton,
    QTableWidgetItem,
)

from ..core.config import DEFAULT_ESTIMATE, PARAMETERS, load_config, save_config
from ..core.options import get, put
from ..core.errors import ConfigError, StripCalError
from ..workflow import pipeline
from . import bindings, layers
from .maptool import RegionMapTool
from .settings import Settings, read_project_setup, write_project_setup
from .task import StripCalTask, start

PLUGIN_DIR = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
UI_PATH = os.path.join(PLUGIN_DIR, "ui", "stripcal_dock.ui")
ICON_DIR = os.path.join(PLUGIN_DIR, "resources", "icons")

FORM_CLASS, _ = uic.loadUiType(UI_PATH)

#: how the parameters read in the estimate and results tables: (label, unit of the config)
PARAMETER_LABELS = {
    "boresight_roll": ("Bore-sight roll", "°"),
    "boresight_pitch": ("Bore-sight pitch", "°"),
    "boresight_heading": ("Bore-sight heading", "°"),
    "range_bias": ("Range bias", "m"),
    "scan_angle_bias": ("Scan-angle offset", "°"),
    "lever_x": ("Lever arm x", "m"),
    "lever_y": ("Lever arm y", "m"),
    "lever_z": ("Lever arm z", "m"),
    "range_scale": ("Range scale", ""),
}
MODES = ("free", "fixed", "prior")
MAX_WARNINGS_SHOWN = 3
QC_GROUPS = {"before": "Overlap dz before calibration", "after": "Overlap dz after calibration"}


def icon(name):
    return QIcon(os.path.join(ICON_DIR, name))


#: Python packages the pipeline needs beyond what QGIS ships (pip names)
REQUIRED_PACKAGES = (("laspy", "laspy"), ("lazrs", "lazrs"), ("numpy", "numpy"), ("scipy", "scipy"))


def missing_packages():
    """pip names of the required packages QGIS's Python cannot import."""
    import importlib.util

    return [pip for module, pip in REQUIRED_PACKAGES if importlib.util.find_spec(module) is None]


def result_label(key):
    """A calibration.json parameter key (e.g. boresight_roll_deg) -> (label, unit, factor)."""
    for suffix, unit in (("_deg", "°"), ("_m", "m")):
        if key.endswith(suffix):
            base = key[: -len(suffix)]
            return PARAMETER_LABELS.get(base, (base.replace("_", " "), unit))[0], unit, 1.0
    if key == "range_scale":
        return "Range scale", "ppm", 1e6
    return key.replace("_", " "), "", 1.0


def format_value(value, unit):
    if value is None:
        return "–"
    digits = {"°": 5, "m": 4, "ppm": 1}.get(unit, 6)
    return f"{value:+.{digits}f} {unit}".rstrip()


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


class StripCalDock(QgsDockWidget, FORM_CLASS):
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
        self._filling = False
        self._restoring_layers = False
        self.map_tool = RegionMapTool(iface.mapCanvas())
        self._save_timer = QTimer(self, singleShot=True, interval=400)
        self._save_timer.timeout.connect(self.save_settings)
        self._preview_timer = QTimer(self, singleShot=True, interval=300)
        self._preview_timer.timeout.connect(self.update_preview)
        self._init_widgets()
        self._connect()
        self._init_info_button()   # inputs helper: the `info` command in the dock
        self.setAcceptDrops(True)
        stored = self.settings.setup()  # layers follow in restore_layers(), once QGIS has started
        self.set_config(stored if stored is not None else load_config({}), restore_layers=False)
        missing = missing_packages()
        if missing:
            self.set_status(f"Missing Python packages: {', '.join(missing)} "
                            f"(python3 -m pip install --user {' '.join(missing)})")
            self.log(self.statusLabel.text())

    # ------------------------------------------------------------------ set-up
    def _init_widgets(self):
        bindings.fill_combos(self)   # the option combos: the schema's choices
        for text, data in (("degrees", "deg"), ("radians", "rad")):
            self.asciiAnglesCombo.addItem(text, data)
        self.regionsLayerCombo.setFilters(QgsMapLayerProxyModel.PolygonLayer)
        self.regionsLayerCombo.setAllowEmptyLayer(True)
        self.crsWidget.setOptionVisible(self.crsWidget.CrsNotSet, True)
        self.outFolder.setStorageMode(QgsFileWidget.GetDirectory)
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
        self.resultsTable.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeToContents)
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
        for col, mode in enumerate((QHeaderView.ResizeToContents, QHeaderView.ResizeToContents,
                                    QHeaderView.Stretch, QHeaderView.Stretch)):
            header.setSectionResizeMode(col, mode)
        self._mode_combos = {}
        self._prior_edits = {}
        for row, name in enumerate(PARAMETERS):
            label, unit = PARAMETER_LABELS[name]
            item = QTableWidgetItem(f"{label} [{unit}]" if unit else label)
            item.setFlags(Qt.ItemIsEnabled)
            item.setData(Qt.UserRole, name)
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
        t.setHorizontalScrollBarPolicy(Qt.ScrollBarAlwaysOff)
        t.setFixedHeight(t.horizontalHeader().sizeHint().height() + sum(t.rowHeight(r) for r in range(t.rowCount()))
                         + 2 * t.frameWidth())

    def _mode_changed(self, name, mode):
        for edit in self._prior_edits[name]:
            edit.setEnabled(mode == "prior")

    def _connect(self):
        self.loadSetupButton.clicked.connect(self.load_setup_dialog)
        self.saveSetupButton.clicked.connect(self.save_setup_dialog)
        self.resetSetupButton.clicked.connect(lambda: self.set_config(load_config({})))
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
        # every edit: persist (debounced); strips or trajectory: redraw the preview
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
        self.trajectoryFile.fileChanged.connect(self._inputs_changed)
        self.splitPsidCheck.toggled.connect(self._inputs_changed)
        self.crsWidget.crsChanged.connect(self._inputs_changed)
        self.crsCheck.toggled.connect(self._inputs_changed)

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
            self._save_timer.start()
            self.setupChanged.emit()

    def _inputs_changed(self, *_args):
        self._changed()
        if not self._filling:
            self._preview_timer.start()

    # ------------------------------------------------------------------ strips
    def strips(self):
        return [self.stripsList.item(i).data(Qt.UserRole) for i in range(self.stripsList.count())]

    def set_strips(self, paths):
        self.stripsList.clear()
        self.add_strips(paths)
        if not paths:
            self._inputs_changed()

    def add_strips(self, paths):
        """Append LAS/LAZ files not yet in the list; returns how many were added."""
        have = {os.path.realpath(p) for p in self.strips()}
        added = 0
        for p in paths:
            p = os.path.abspath(p)
            if not p.lower().endswith(layers.LAS_SUFFIXES) or os.path.realpath(p) in have:
                continue
            item = QListWidgetItem(os.path.basename(p))
            item.setData(Qt.UserRole, p)
            item.setToolTip(p)
            self.stripsList.addItem(item)
            have.add(os.path.realpath(p))
            added += 1
        self._update_strips_info()
        if added:
            self._inputs_changed()
        return added

    def _update_strips_info(self):
        n = self.stripsList.count()
        missing = [p for p in self.strips() if not os.path.isfile(p)]
        text = f"{n} strip file{'s' if n != 1 else ''}." if n else "No strips: add or drop LAS/LAZ files."
        if missing:
            text += f" Missing: {', '.join(os.path.basename(p) for p in missing)}"
        self.stripsInfoLabel.setText(text)

    def add_strips_dialog(self):
        paths, _ = QFileDialog.getOpenFileNames(self, "Add strips", self.settings.last_dir,
                                                "LAS/LAZ point clouds (*.las *.laz *.LAS *.LAZ)")
        if paths:
            self.settings.last_dir = os.path.dirname(paths[0])
            self.add_strips(paths)

    def add_strips_from_layers(self):
        paths = layers.project_point_cloud_files()
        if not paths:
            self.message("The project has no LAS/LAZ point-cloud layers.", Qgis.Info)
            return
        self.add_strips(paths)

    def remove_selected_strips(self):
        for item in self.stripsList.selectedItems():
            self.stripsList.takeItem(self.stripsList.row(item))
        self._update_strips_info()
        self._inputs_changed()

    @staticmethod
    def _dropped_las(event):
        md = event.mimeData()
        if not md.hasUrls():
            return []
        return [u.toLocalFile() for u in md.urls()
                if u.isLocalFile() and u.toLocalFile().lower().endswith(layers.LAS_SUFFIXES)]

    def dragEnterEvent(self, event):  # noqa: N802
        if self._dropped_las(event):
            event.acceptProposedAction()
        else:
            event.ignore()

    dragMoveEvent = dragEnterEvent  # noqa: N815

    def dropEvent(self, event):  # noqa: N802
        paths = self._dropped_las(event)
        if paths:
            self.add_strips(paths)
            event.acceptProposedAction()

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

    # ------------------------------------------------------------------ persistence
    def save_settings(self):
        """Store the set-up in QgsSettings (skipped while it does not validate)."""
        try:
            self.settings.set_setup(self.config())
        except StripCalError:
            pass

    def store_in_project(self, *_args):
        try:
            write_project_setup(self.config())
        except StripCalError as exc:
            self.log(f"set-up not stored in the project: {exc}")

    def load_from_project(self, *_args):
        cfg = read_project_setup()
        if cfg is not None:
            self.set_config(cfg)
            self.log("set-up read from the project")

    def load_setup(self, path):
        self.set_config(path)
        self.log(f"set-up loaded from {path}")

    def save_setup(self, path):
        cfg = self.prepare(self.config())
        save_config(cfg, path)
        self.log(f"set-up saved to {path}")
        return cfg

    def load_setup_dialog(self):
        path, _ = QFileDialog.getOpenFileName(self, "Load a StripCal set-up", self.settings.last_dir,
                                              "StripCal set-up (*.json)")
        if path:
            try:
                self.load_setup(path)
            except StripCalError as exc:
                self.error(str(exc))

    def save_setup_dialog(self):
        path, _ = QFileDialog.getSaveFileName(self, "Save the StripCal set-up", self.settings.last_dir,
                                              "StripCal set-up (*.json)")
        if path:
            if not path.lower().endswith(".json"):
                path += ".json"
            try:
                self.save_setup(path)
            except (StripCalError, OSError) as exc:
                self.error(str(exc))

    # ------------------------------------------------------------------ regions
    def regions_dir(self):
        """Where drawn regions are kept: in the profile, not in the output folder (which must
        not hold inputs)."""
        return self.settings.value("regions_dir", "", str) or os.path.join(
            QgsApplication.qgisSettingsDirPath(), "stripcal", "regions")

    def _own_file(self, path):
        return bool(path) and os.path.dirname(os.path.abspath(path)) == os.path.abspath(self.regions_dir())

    def regions_path(self):
        """The planes.regions file for the current choice: the drawn regions' GeoPackage, or
        the export of the chosen polygon layer (written by :meth:`prepare`)."""
        if self.drawnRadio.isChecked():
            layer = self.regions_layer()
            if layer is not None:
                return layer.source().split("|")[0]
            base = self._base["planes"]["regions"]
            return base if self._own_file(base) and os.path.isfile(base) else None
        layer = self.regionsLayerCombo.currentLayer()
        if layer is None:
            return None
        key = hashlib.sha1(layer.source().encode()).hexdigest()[:10]
        return os.path.join(self.regions_dir(), f"layer-{key}.gpkg")

    def regions_layer(self, create=False):
        """The editable GeoPackage layer of drawn regions (created on first use)."""
        layer = QgsProject.instance().mapLayer(self._regions_layer_id) if self._regions_layer_id else None
        if layer is None and create:
            crs = self._strip_crs if self._strip_crs.isValid() else self.iface.mapCanvas().mapSettings().destinationCrs()
            stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S-%f")
            path = os.path.join(self.regions_dir(), f"regions-{stamp}.gpkg")
            layer = self._use_regions_layer(layers.regions_layer(path, crs))
        return layer

    def _use_regions_layer(self, layer):
        layers.add_layer(layer, "regions")
        self._regions_layer_id = layer.id()
        for signal in (layer.featureAdded, layer.featuresDeleted, layer.afterCommitChanges):
            signal.connect(self._update_regions_count)
        return layer

    def _load_regions(self, path):
        """A set-up's regions file: ours -> the drawn layer; another file -> a project layer."""
        if not path or not os.path.isfile(path):
            self._update_regions_count()
            return
        if self._own_file(path) and os.path.basename(path).startswith("regions-"):
            self.drawnRadio.setChecked(True)
            if self.regions_layer() is None or self.regions_layer().source().split("|")[0] != path:
                self._use_regions_layer(layers.open_regions_layer(path))
        else:
            src = QgsVectorLayer(path, "Plane regions (file)", "ogr")
            if not src.isValid():
                self.log(f"regions file {path} is not readable")
                return
            layers.add_layer(src, "regions_file")
            self.layerRadio.setChecked(True)
            self.regionsLayerCombo.setLayer(src)
        self._update_regions_count()

    def set_drawing(self, on):
        """Activate (or release) the region map tool."""
        canvas = self.iface.mapCanvas()
        if on:
            self.regionsCheck.setChecked(True)
            self.drawnRadio.setChecked(True)
            self.regions_layer(create=True)
            if canvas.mapTool() is not self.map_tool:
                canvas.setMapTool(self.map_tool)
        elif canvas.mapTool() is self.map_tool:
            canvas.unsetMapTool(self.map_tool)
        self._show_drawing(on)

    def _show_drawing(self, on):
        """Sync the Draw button (without re-entering set_drawing) and tell the plugin."""
        self.drawRegionsButton.blockSignals(True)
        self.drawRegionsButton.setChecked(on)
        self.drawRegionsButton.blockSignals(False)
        self.drawingChanged.emit(on)

    def _region_drawn(self, geometry):
        layer = self.regions_layer(create=True)
        layers.add_region(layer, geometry, self.iface.mapCanvas().mapSettings().destinationCrs())
        self._update_regions_count()
        self._changed()

    def clear_regions(self):
        layer = self.regions_layer()
        if layer is not None:
            if layer.isEditable():
                layer.rollBack()
            layer.dataProvider().truncate()
            layer.triggerRepaint()
        self._update_regions_count()

    def _update_regions_count(self, *_args):
        layer = self.regions_layer()
        n = layer.featureCount() if layer is not None else 0
        self.regionsCountLabel.setText(f"{n} region{'s' if n != 1 else ''}")

    def prepare(self, cfg):
        """Make the regions file the config names complete: pending edits of the drawn layer
        are saved, a chosen polygon layer is exported (in the strips' CRS)."""
        path = cfg["planes"]["regions"]
        if cfg["planes"]["source"] not in ("regions", "both") or not path:
            return cfg
        if self.drawnRadio.isChecked():
            layer = self.regions_layer()
            if layer is not None and layer.isEditable() and not layer.commitChanges():
                raise ConfigError("planes.regions", f"cannot save the edited regions: {layer.commitErrors()}")
            if layer is None and os.path.isfile(path):
                layer = layers.open_regions_layer(path)
            if layer is None or layer.featureCount() == 0:
                raise ConfigError("planes.regions", "no regions: draw them on the map or choose a polygon layer")
        elif self.regionsLayerCombo.currentLayer() is not None:
            layers.export_regions(self.regionsLayerCombo.currentLayer(), path,
                                  self._strip_crs if self._strip_crs.isValid() else None)
        return cfg

    # ------------------------------------------------------------------ preview
    def update_preview(self):
        """Footprints and flight lines of the chosen strips (background task, once the dock shows)."""
        if missing_packages():
            return
        if not self.isVisible():
            self._preview_on_show = True
            return
        self._preview_on_show = False
        if self._preview_task is not None:
            self._preview_pending = True
            return
        try:
            cfg = self.config("check")
        except StripCalError:
            return
        if not cfg["strips"] or not all(os.path.isfile(p) for p in cfg["strips"]):
            layers.remove_role("footprints")
            layers.remove_role("flight_lines")
            return
        self._preview_task = StripCalTask(cfg, self._preview_finished, job=pipeline.preview,
                                          description="StripCal footprints")
        start(self._preview_task)

    def _preview_finished(self, task):
        if sip.isdeleted(self):
            return
        self._preview_task = None
        if task.error is not None and not task.cancelled:
            self.log(f"footprints: {task.message}")
        elif task.result is not None:
            self.show_preview(task.result)
            for w in task.result.get("warnings", []):
                self.log(f"footprints: {w}")
        if self._preview_pending:
            self._preview_pending = False
            self.update_preview()

    def showEvent(self, event):  # noqa: N802
        super().showEvent(event)
        if self._preview_on_show:
            self._preview_timer.start()

    def show_preview(self, preview):
        """Draw a ``pipeline.preview()`` result and zoom to it."""
        crs = layers.crs_from_wkt(preview.get("crs_wkt"))
        if crs.isValid():
            self._strip_crs = crs
        fp = layers.add_layer(layers.footprints_layer(preview), "footprints")
        layers.add_layer(layers.flight_lines_layer(preview), "flight_lines")
        project = QgsProject.instance()
        canvas = self.iface.mapCanvas()
        others = [lyr for lyr in project.mapLayers().values() if not lyr.customProperty(layers.ROLE)]
        if crs.isValid() and (not project.crs().isValid() or not others):
            project.setCrs(crs)
            canvas.setDestinationCrs(crs)
        extent = QgsRectangle(fp.extent())
        if not extent.isEmpty():
            if fp.crs().isValid() and canvas.mapSettings().destinationCrs().isValid():
                extent = QgsCoordinateTransform(fp.crs(), canvas.mapSettings().destinationCrs(),
                                                project).transformBoundingBox(extent)
            extent.scale(1.1)
            canvas.setExtent(extent)
            canvas.refresh()

    # ------------------------------------------------------------------ runs
    def detect_planes(self):
        return self._start("planes")

    def run_calibration(self):
        return self._start("calibrate")

    def _start(self, command):
        """Validate, write the regions file and start the task; returns it (None on a bad set-up)."""
        if self._task is not None:
            return None
        missing = missing_packages()
        if missing:
            self.error(f"StripCal needs the Python package(s) {', '.join(missing)} in QGIS's Python: "
                       f"run `python3 -m pip install --user {' '.join(missing)}` and restart QGIS")
            return None
        try:
            cfg = self.config(command)
            if not cfg["strips"]:
                raise ConfigError("strips", "add the strips (Data tab)")
            if command == "calibrate" and not cfg["trajectory"]:
                raise ConfigError("trajectory", "choose the trajectory file (Data tab)")
            if not cfg["out"]:
                raise ConfigError("out", "choose an output folder (Data tab)")
            cfg = self.prepare(cfg)
        except (StripCalError, OSError) as exc:
            self.error(str(exc))
            return None
        if command == "planes":
            layers.remove_role("planes")  # release the GeoPackage it is about to replace
            cfg["out"] = os.path.join(cfg["out"], "planes_check")
            cfg["overwrite"] = True
        self.save_settings()
        self.log(f"{command}: {len(cfg['strips'])} strips -> {cfg['out']}")
        task = StripCalTask(cfg, self._task_finished)
        task.progressChanged.connect(lambda v: self.progressBar.setValue(int(v)))
        task.status.connect(self._task_status)
        task.logged.connect(self.log)
        self._task = task
        self._set_running(True)
        self.set_status(f"{command}: starting…")
        start(task)
        return task

    def _task_status(self, text):
        self.set_status(text)
        self.log(text)

    def cancel(self):
        if self._task is not None:
            self._task.cancel()
            self.set_status("cancelling…")

    def _set_running(self, running):
        self.runButton.setEnabled(not running)
        self.detectPlanesButton.setEnabled(not running)
        self.cancelButton.setEnabled(running)
        if running:
            self.progressBar.setValue(0)

    def _task_finished(self, task):
        if sip.isdeleted(self):
            return
        self._task = None
        self._set_running(False)
        command = task.config["command"]
        if task.cancelled:
            self.progressBar.setValue(0)
            self.set_status(f"{command} cancelled")
            self.log(f"{command}: {task.message}")
            self.message(f"{command}: {task.message}", Qgis.Warning)
        elif task.error is not None:
            self.progressBar.setValue(0)
            self.log(f"{command} failed: {task.error}\n{task.details}".rstrip())
            self.error(f"{command}: {task.message}", details=task.details or str(task.error))
            self.set_status(f"{command} failed: {task.message}")
        else:
            self.progressBar.setValue(100)
            if command == "planes":
                self.show_planes(task.result)
            else:
                self.show_results(task.result)
            self.set_status(f"{command} finished")

    def show_planes(self, result):
        """The planes found (layer coloured by sigma0) and the geometry check's verdict."""
        gc = result.get("geometry_check") or {}
        self.show_verdict(gc, result.get("n_planes"))
        if result.get("path"):
            self._add_planes(result["path"], "Tie planes (check)")
        self.tabs.setCurrentWidget(self.tabPlanes)

    def show_verdict(self, gc, n_planes=None):
        lines = []
        if n_planes is not None:
            lines.append(f"<b>{n_planes} tie planes.</b>")
        if gc.get("verdict"):
            lines.append(html.escape(gc["verdict"]))
        lines += [f"⚠ {html.escape(w)}" for w in gc.get("warnings", [])]
        self.verdictLabel.setText("<br>".join(lines) or "No geometry check in the result.")

    def _add_planes(self, path, name):
        try:
            lyr = layers.planes_layer(path, name)
        except StripCalError as exc:
            self.log(str(exc))
            return None
        return layers.add_layer(lyr, "planes")

    def show_results(self, result):
        """Fill the results tab from a calibrate result."""
        self._result = result
        cal = result.get("calibration", {})
        params = cal.get("parameters", {})
        t = self.resultsTable
        t.setRowCount(len(params))
        for row, (key, p) in enumerate(params.items()):
            label, unit, factor = result_label(key)
            value = p.get("value")
            value = None if value is None else value * factor
            sigma = p.get("sigma")
            if p.get("fixed"):
                sigma_text, test = "fixed", "–"
                tip = p.get("reason") or "held at its a priori value"
            else:
                sigma_text = format_value(None if sigma is None else sigma * factor, unit).lstrip("+")
                tval, sig = p.get("t"), p.get("significant")
                test = ("" if tval is None else f"{tval:.1f}") + (" ✓" if sig else "")
                tip = ("" if tval is None else f"t = {tval:.2f}: ") + (
                    "significantly different from the a priori value" if sig else
                    "not significantly different from the a priori value" if sig is not None else "")
            cells = (label, format_value(value, unit), sigma_text, test)
            for col, text in enumerate(cells):
                item = QTableWidgetItem(text)
                item.setToolTip(tip)
                if col > 0:
                    item.setTextAlignment(int(Qt.AlignRight | Qt.AlignVCenter))
                t.setItem(row, col, item)
        t.resizeColumnsToContents()
        parts = []
        if "sigma0" in cal:
            parts.append(f"σ0 = {cal['sigma0']:.3f}")
        if "n_planes" in cal:
            parts.append(f"{cal['n_planes']} planes")
        if "n_points" in cal:
            parts.append(f"{cal['n_points']:,} points")
        if "converged" in cal:
            parts.append("converged" if cal["converged"] else "<b>NOT converged</b>")
        text = ", ".join(parts)
        warnings = result.get("warnings", [])
        if warnings:
            shown = warnings[:MAX_WARNINGS_SHOWN]
            more = len(warnings) - len(shown)
            text += "<br>" + "<br>".join(f"⚠ {html.escape(w)}" for w in shown)
            if more:
                text += f"<br>… and {more} more warnings (Log tab, report)"
            for w in warnings:
                self.log(f"warning: {w}")
        self.summaryLabel.setText(text)
        if cal.get("geometry_check"):
            self.show_verdict(cal["geometry_check"], cal.get("n_planes"))
        outputs = result.get("outputs", {})
        self.openReportButton.setEnabled(bool(outputs.get("report")))
        self.openFolderButton.setEnabled(bool(result.get("out")))
        self.loadQcButton.setEnabled(bool(outputs.get("qc")))
        self.loadPlanesButton.setEnabled(bool(outputs.get("planes")))
        self.loadCorrectedButton.setEnabled(bool(outputs.get("corrected")))
        if outputs.get("corrected") and layers.point_cloud_provider() is None:
            self.pointCloudNote.setText(layers.no_point_cloud_message(
                os.path.dirname(outputs["corrected"][0])))
        self.tabs.setCurrentWidget(self.tabResults)
        self.log(f"calibration finished: {', '.join(parts)}; report {outputs.get('report')}".replace("<b>", "")
                 .replace("</b>", ""))

    # ------------------------------------------------------------------ result buttons
    def _outputs(self):
        return (self._result or {}).get("outputs", {})

    def open_report(self):
        path = self._outputs().get("report")
        if path:
            QDesktopServices.openUrl(QUrl.fromLocalFile(path))

    def open_folder(self):
        if self._result and self._result.get("out"):
            QDesktopServices.openUrl(QUrl.fromLocalFile(self._result["out"]))

    def load_qc_layers(self):
        """Before/after height-difference rasters with one symmetric diverging ramp."""
        pairs = self._outputs().get("qc", [])
        paths = [q[k] for q in pairs for k in ("before", "after") if q.get(k)]
        if not paths:
            return []
        limit = layers.symmetric_limit([q["before"] for q in pairs if q.get("before")] or paths)
        layers.remove_role("qc")
        added = []
        for k in ("before", "after"):  # one sub-group each, "after" on top: one checkbox compares
            for q in reversed(pairs):
                if q.get(k):
                    a, b = q["pair"]
                    lyr = layers.difference_layer(q[k], f"dz {k} {a} / {b}", limit)
                    added.append(layers.add_layer(lyr, "qc", subgroup=QC_GROUPS[k], replace=False))
                    layers.group().findLayer(lyr.id()).setExpanded(False)
        self.log(f"overlap rasters: colour limit ±{limit:g} m")
        return added

    def load_planes_layer(self):
        path = self._outputs().get("planes")
        return self._add_planes(path, "Tie planes") if path else None

    def load_corrected_layers(self):
        paths = self._outputs().get("corrected", [])
        if layers.point_cloud_provider() is None:
            msg = layers.no_point_cloud_message(os.path.dirname(paths[0]) if paths else "")
            self.pointCloudNote.setText(msg)
            self.message(msg, Qgis.Info)
            return []
        layers.remove_role("corrected")
        added = [layers.add_layer(layers.point_cloud_layer(p), "corrected", replace=False) for p in paths]
        return added

    # ------------------------------------------------------------------ info (inputs helper)
    def _init_info_button(self):
        """An "Info" button after the strip list's Remove button: what StripCal reads in the
        selected strip files (all when none is selected), written to the log panel."""
        self._info_task = None
        self.infoStripsButton = QPushButton("Info", self)
        self.infoStripsButton.setObjectName("infoStripsButton")
        self.infoStripsButton.setToolTip("What StripCal reads in the selected (or all) strip files: LAS version, "
                                         "point format and count, CRS and units, GPS times, flight lines "
                                         "(point source ids), extent, scan angles, density")
        for layout in self.findChildren(QLayout):
            if isinstance(layout, QBoxLayout) and layout.indexOf(self.removeStripsButton) >= 0:
                layout.insertWidget(layout.indexOf(self.removeStripsButton) + 1, self.infoStripsButton)
                break
        self.infoStripsButton.clicked.connect(self.show_strip_info)

    def show_strip_info(self):
        """Start the `info` command on the selected (or all) strips; returns its task (None when busy)."""
        if self._info_task is not None:
            return None
        paths = [i.data(Qt.UserRole) for i in self.stripsList.selectedItems()] or self.strips()
        if not paths:
            self.error("Info: no strips: add LAS/LAZ files first")
            return None
        self._info_task = StripCalTask({"command": "info", "strips": paths}, self._info_finished,
                                       description="StripCal info")
        self.set_status(f"info: reading {len(paths)} file{'s' if len(paths) != 1 else ''}…")
        return start(self._info_task)

    def _info_finished(self, task):
        self._info_task = None
        if sip.isdeleted(self):
            return
        if task.result is None:
            self.error(f"info: {task.message}", task.details or None)
            return
        from ..workflow.commands import info

        for line in info.summary(task.result).splitlines():
            self.log(line)
        bad = sum("error" in f for f in task.result["files"])
        text = f"info: {len(task.result['files'])} file(s) read" + (f", {bad} unreadable" if bad else "")
        self.set_status(text + " (details in the log panel)")
        self.message(text + " (details in the log panel)", Qgis.Warning if bad else Qgis.Info)

    # ------------------------------------------------------------------ messages
    def set_status(self, text):
        self.statusLabel.setText(text)

    def log(self, text):
        stamp = datetime.datetime.now().strftime("%H:%M:%S")
        self.logText.appendPlainText(f"{stamp}  {text}")

    def message(self, text, level=Qgis.Info):
        self.iface.messageBar().pushMessage("StripCal", text, level, 8 if level == Qgis.Info else 0)

    def error(self, text, details=None):
        """Message bar (with the details behind 'Show more') and the log panel."""
        self.log(f"error: {text}")
        if details:
            self.iface.messageBar().pushMessage("StripCal", text, details, Qgis.Critical, 0)
        else:
            self.iface.messageBar().pushMessage("StripCal", text, Qgis.Critical, 0)
        self.set_status(text)

    # ------------------------------------------------------------------ teardown
    def cleanup(self):
        """Before unload: stop timers and tasks, release the map tool."""
        self._save_timer.stop()
        self._preview_timer.stop()
        self.save_settings()
        for task in (self._task, self._preview_task):
            if task is not None:
                task.on_finished = None
                task.cancel()
        self._task = self._preview_task = None
        canvas = self.iface.mapCanvas()
        if canvas.mapTool() is self.map_tool:
            canvas.unsetMapTool(self.map_tool)
        self.map_tool.remove()
