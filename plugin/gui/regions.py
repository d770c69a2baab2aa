"""Candidate plane regions in the dock: drawn on the map into a GeoPackage kept beside the
user's data, or exported from a polygon layer; a set-up naming a missing file says so
(docs/ARCHITECTURE.md, "The QGIS dock")."""

import hashlib
import os

from qgis.core import QgsProject, QgsVectorLayer

from ..core.errors import ConfigError
from . import layers

FOLDER = "stripcal-regions"
SUFFIX = "-regions.gpkg"


def _parent(path):
    return os.path.dirname(os.path.abspath(os.path.normpath(path)))


def regions_folder(project_path="", out_dir="", strips=()):
    """The folder for new region files: beside the project file, else beside the output
    folder, else beside the strips' folder (never in it: StripCal writes into no input
    folder); None when none of them is known yet."""
    if project_path:
        return os.path.join(_parent(project_path), FOLDER)
    if out_dir:
        return os.path.join(_parent(out_dir), FOLDER)
    if strips:
        return os.path.join(_parent(_parent(strips[0])), FOLDER)
    return None


def drawn_regions_file(project_path="", out_dir="", strips=()):
    """The GeoPackage the drawn regions go into (named after the project, the output folder
    or the strips' folder)."""
    folder = regions_folder(project_path, out_dir, strips)
    if folder is None:
        return None
    if project_path:
        stem = os.path.splitext(os.path.basename(project_path))[0]
    elif out_dir:
        stem = os.path.basename(os.path.normpath(out_dir))
    else:
        stem = os.path.basename(_parent(strips[0]))
    return os.path.join(folder, f"{stem or 'stripcal'}{SUFFIX}")


def is_drawn_regions_file(path):
    """True for a file the dock draws into (this layout, or a profile file of older versions)."""
    if not path:
        return False
    name, folder = os.path.basename(path), os.path.basename(os.path.dirname(os.path.abspath(path)))
    return (folder == FOLDER and name.endswith(SUFFIX)) or (folder == "regions" and name.startswith("regions-"))


def missing_regions_text(path):
    return (f"The set-up names the regions file {path}, which does not exist (drawn in another QGIS profile "
            "or moved): draw the regions again or choose a polygon layer (Planes tab).")


class RegionsPart:
    """Candidate regions of the dock: the drawing layer, the layer choice, the count line."""

    _missing_regions = None  # a regions file the set-up names that does not exist

    def regions_folder(self):
        return regions_folder(QgsProject.instance().fileName(), self.outFolder.filePath(), self.strips())

    def drawn_regions_file(self):
        return drawn_regions_file(QgsProject.instance().fileName(), self.outFolder.filePath(), self.strips())

    def regions_path(self):
        """The planes.regions file for the current choice: the drawn regions' GeoPackage (the
        one in use, else where the next drawing goes), or the export of the chosen polygon
        layer (written by :meth:`prepare`); None when there is nowhere to put it yet."""
        if self.drawnRadio.isChecked():
            layer = self.regions_layer()
            if layer is not None:
                return layer.source().split("|")[0]
            base = self._base["planes"]["regions"]
            if base and (is_drawn_regions_file(base) or not os.path.isfile(base)):
                return base  # the set-up's (even when missing: the status line says so)
            return self.drawn_regions_file()
        layer = self.regionsLayerCombo.currentLayer()
        if layer is None:
            return None
        folder = self.regions_folder()
        if folder is None:
            return None
        key = hashlib.sha1(layer.source().encode()).hexdigest()[:10]
        return os.path.join(folder, f"layer-{key}.gpkg")

    def regions_layer(self, create=False):
        """The editable GeoPackage layer of drawn regions (opened or created on first use);
        raises ConfigError when there is nowhere to keep it yet."""
        layer = QgsProject.instance().mapLayer(self._regions_layer_id) if self._regions_layer_id else None
        if layer is None and create:
            path = self.drawn_regions_file()
            if path is None:
                raise ConfigError("out", "add the strips or choose the output folder first: the drawn regions "
                                         "are kept beside them")
            if os.path.isfile(path):  # drawn earlier for this project or output folder
                layer = self._use_regions_layer(layers.open_regions_layer(path))
            else:
                crs = (self._strip_crs if self._strip_crs.isValid()
                       else self.iface.mapCanvas().mapSettings().destinationCrs())
                layer = self._use_regions_layer(layers.regions_layer(path, crs))
            self._missing_regions = None
        return layer

    def _use_regions_layer(self, layer):
        layers.add_layer(layer, "regions")
        self._regions_layer_id = layer.id()
        for signal in (layer.featureAdded, layer.featuresDeleted, layer.afterCommitChanges):
            signal.connect(self._update_regions_count)
        return layer

    def _load_regions(self, path):
        """A set-up's regions file: a drawn one -> the drawing layer; another -> a project layer;
        a missing one -> said in the count line and the status line."""
        self._missing_regions = None
        if path and not os.path.isfile(path):
            self._missing_regions = path
            current = self.regions_layer()
            if current is not None and not os.path.isfile(current.source().split("|")[0]):
                QgsProject.instance().removeMapLayer(current.id())  # its file went away too
                self._regions_layer_id = None
            self.log(missing_regions_text(path))
        elif path and is_drawn_regions_file(path):
            self.drawnRadio.setChecked(True)
            current = self.regions_layer()
            if current is None or current.source().split("|")[0] != path:
                self._use_regions_layer(layers.open_regions_layer(path))
        elif path:
            src = QgsVectorLayer(path, "Plane regions (file)", "ogr")
            if not src.isValid():
                self.log(f"The regions file {path} is not a readable polygon layer.")
                return
            layers.add_layer(src, "regions_file")
            self.layerRadio.setChecked(True)
            self.regionsLayerCombo.setLayer(src)
        self._update_regions_count()

    def set_drawing(self, on):
        """Activate (or release) the region map tool."""
        canvas = self.iface.mapCanvas()
        if on:
            try:
                self.regions_layer(create=True)
            except ConfigError as exc:
                self.error(exc)
                self._show_drawing(False)
                return
            self.regionsCheck.setChecked(True)
            self.drawnRadio.setChecked(True)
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
        if layer is None and self._missing_regions:
            self.regionsCountLabel.setText("file missing")
            self.regionsCountLabel.setToolTip(missing_regions_text(self._missing_regions))
            self.regionsCountLabel.setStyleSheet("color: #b00020; font-weight: bold")
        else:
            n = layer.featureCount() if layer is not None else 0
            self.regionsCountLabel.setText(f"{n} region{'s' if n != 1 else ''}")
            self.regionsCountLabel.setToolTip(layer.source().split("|")[0] if layer is not None else "")
            self.regionsCountLabel.setStyleSheet("")
        self._changed()

    def regions_problem(self, cfg):
        """A sentence when the chosen regions cannot be used (else None)."""
        if cfg["planes"]["source"] not in ("regions", "both"):
            return None
        path = cfg["planes"]["regions"]
        if self.drawnRadio.isChecked():
            layer = self.regions_layer()
            if layer is None and path and not os.path.isfile(path):
                return missing_regions_text(path)
            if (layer is None and not path) or (layer is not None and layer.featureCount() == 0) or \
                    (layer is None and path and layers.open_regions_layer(path).featureCount() == 0):
                return "No candidate regions: draw them on the map (Planes tab, Draw) or choose a polygon layer."
        elif self.regionsLayerCombo.currentLayer() is None:
            return "No candidate regions: choose the polygon layer (Planes tab)."
        return None

    def prepare(self, cfg):
        """Make the regions file the config names complete: pending edits of the drawn layer
        are saved, a chosen polygon layer is exported (in the strips' CRS)."""
        path = cfg["planes"]["regions"]
        if cfg["planes"]["source"] not in ("regions", "both"):
            return cfg
        problem = self.regions_problem(cfg)
        if problem or not path:
            raise ConfigError("planes.regions", problem or "no regions: draw them on the map or choose a polygon layer")
        if self.drawnRadio.isChecked():
            layer = self.regions_layer()
            if layer is not None and layer.isEditable() and not layer.commitChanges():
                raise ConfigError("planes.regions", f"cannot save the edited regions: {layer.commitErrors()}")
        elif self.regionsLayerCombo.currentLayer() is not None:
            layers.export_regions(self.regionsLayerCombo.currentLayer(), path,
                                  self._strip_crs if self._strip_crs.isValid() else None)
        return cfg
