"""Map layers StripCal shows: strip footprints and flight lines, drawn regions, tie planes by
fit quality, before/after overlap rasters with a diverging ramp, corrected point clouds.

Every layer goes into the "StripCal" group of the layer tree and carries a role (custom
property) so a new run replaces the layers of the previous one.
"""

import os

import numpy as np
from osgeo import gdal
from qgis.core import (
    NULL,
    QgsCategorizedSymbolRenderer,
    QgsColorRampShader,
    QgsCoordinateReferenceSystem,
    QgsCoordinateTransform,
    QgsFeature,
    QgsField,
    QgsFields,
    QgsFillSymbol,
    QgsGeometry,
    QgsGraduatedSymbolRenderer,
    QgsLineSymbol,
    QgsMapLayerType,
    QgsMarkerLineSymbolLayer,
    QgsMarkerSymbol,
    QgsPointXY,
    QgsProject,
    QgsProviderRegistry,
    QgsRasterLayer,
    QgsRasterShader,
    QgsRendererCategory,
    QgsRendererRange,
    QgsSingleSymbolRenderer,
    QgsSingleBandPseudoColorRenderer,
    QgsStyle,
    QgsVectorFileWriter,
    QgsVectorLayer,
    QgsWkbTypes,
)
from qgis.PyQt.QtCore import QMetaType, QVariant
from qgis.PyQt.QtGui import QColor

from ..core.errors import OutputError

GROUP = "StripCal"
ROLE = "stripcal/role"
LAS_SUFFIXES = (".las", ".laz")

try:  # QGIS >= 3.38 and QGIS 4 (Qt 6): fields are typed with QMetaType
    QgsField("probe", QMetaType.Type.QString)
    FIELD_STRING, FIELD_INT = QMetaType.Type.QString, QMetaType.Type.Int
except TypeError:  # QGIS 3.22 - 3.36: QVariant types
    FIELD_STRING, FIELD_INT = QVariant.Type.String, QVariant.Type.Int  # qt5-compat

#: qualitative colours for strips (ColorBrewer Set1/Dark2 mix)
STRIP_COLOURS = ("#e41a1c", "#377eb8", "#4daf4a", "#984ea3", "#ff7f00", "#a65628", "#f781bf",
                 "#1b9e77", "#d95f02", "#7570b3", "#e7298a", "#66a61e")


# -- layer tree --------------------------------------------------------------------------
def group(project=None, name=GROUP):
    """The StripCal group at the top of the layer tree (created when missing)."""
    root = (project or QgsProject.instance()).layerTreeRoot()
    node = root.findGroup(name)
    return node if node is not None else root.insertGroup(0, name)


def layers_with_role(role, project=None):
    project = project or QgsProject.instance()
    return [lyr for lyr in project.mapLayers().values() if lyr.customProperty(ROLE) == role]


def remove_role(role, project=None):
    project = project or QgsProject.instance()
    ids = [lyr.id() for lyr in layers_with_role(role, project)]
    if ids:
        project.removeMapLayers(ids)


def add_layer(layer, role, project=None, subgroup=None, replace=True):
    """Add ``layer`` on top of the StripCal group (or of its ``subgroup``), replacing the
    layers of the same role unless ``replace`` is False."""
    project = project or QgsProject.instance()
    if replace:
        remove_role(role, project)
    layer.setCustomProperty(ROLE, role)
    project.addMapLayer(layer, False)
    parent = group(project)
    if subgroup:
        parent = parent.findGroup(subgroup) or parent.insertGroup(0, subgroup)
    parent.insertLayer(0, layer)  # newest on top
    return layer


def crs_from_wkt(wkt):
    return QgsCoordinateReferenceSystem.fromWkt(wkt) if wkt else QgsCoordinateReferenceSystem()


def crs_from_setting(text):
    """A config 'crs' value (EPSG:XXXX or WKT) as a QgsCoordinateReferenceSystem."""
    if not text:
        return QgsCoordinateReferenceSystem()
    return QgsCoordinateReferenceSystem.fromWkt(text) if "[" in text else QgsCoordinateReferenceSystem(text)


# -- preview: footprints and flight lines -------------------------------------------------
def _memory_layer(kind, name, crs, fields):
    """A scratch layer StripCal can redraw at any time: QGIS need not ask to save it."""
    layer = QgsVectorLayer(kind, name, "memory")
    layer.setCustomProperty("skipMemoryLayersCheck", 1)
    layer.setCrs(crs)
    layer.dataProvider().addAttributes(fields)
    layer.updateFields()
    return layer


def _strip_categories(names, make_symbol):
    cats = []
    for i, name in enumerate(names):
        cats.append(QgsRendererCategory(name, make_symbol(QColor(STRIP_COLOURS[i % len(STRIP_COLOURS)])), name))
    return QgsCategorizedSymbolRenderer("name", cats)


def _strip_shapes_layer(preview, key, coords, kind, title, min_vertices, geometry, make_symbol):
    """A memory layer of one named shape per strip (``preview[key]``: dicts with "name" and the
    vertices under ``coords``), those with fewer than ``min_vertices`` left out; each strip in its
    colour from ``make_symbol(colour)``."""
    crs = crs_from_wkt(preview.get("crs_wkt"))
    layer = _memory_layer(kind, title, crs, [QgsField("name", FIELD_STRING)])
    feats = []
    for item in preview.get(key, []):
        vertices = [QgsPointXY(float(x), float(y)) for x, y in item[coords]]
        if len(vertices) < min_vertices:
            continue
        f = QgsFeature(layer.fields())
        f.setGeometry(geometry(vertices))
        f.setAttribute("name", item["name"])
        feats.append(f)
    layer.dataProvider().addFeatures(feats)
    layer.updateExtents()
    layer.setRenderer(_strip_categories([f["name"] for f in feats], make_symbol))
    return layer


def footprints_layer(preview):
    """Polygon memory layer of the strips' footprints (``pipeline.preview()['footprints']``)."""

    def symbol(colour):
        fill = QColor(colour)
        fill.setAlpha(45)
        return QgsFillSymbol.createSimple({"color": fill.name(QColor.NameFormat.HexArgb), "outline_color": colour.name(),
                                           "outline_width": "0.5"})

    return _strip_shapes_layer(preview, "footprints", "polygon", "Polygon", "Strip footprints", 3,
                               lambda ring: QgsGeometry.fromPolygonXY([ring]), symbol)


def flight_lines_layer(preview):
    """Line memory layer of the flight lines, with arrows in the flight direction."""

    def symbol(colour):
        sym = QgsLineSymbol.createSimple({"line_color": colour.name(), "line_width": "0.6"})
        arrow = QgsMarkerSymbol.createSimple({"name": "filled_arrowhead", "color": colour.name(), "size": "3",
                                              "outline_style": "no"})
        marker_line = QgsMarkerLineSymbolLayer(True, 20)
        marker_line.setPlacement(QgsMarkerLineSymbolLayer.Placement.CentralPoint)
        marker_line.setSubSymbol(arrow)
        sym.appendSymbolLayer(marker_line)
        return sym

    return _strip_shapes_layer(preview, "flight_lines", "line", "LineString", "Flight lines", 2,
                               QgsGeometry.fromPolylineXY, symbol)


# -- regions -------------------------------------------------------------------------
def _regions_style(layer):
    layer.setRenderer(QgsSingleSymbolRenderer(QgsFillSymbol.createSimple(
        {"color": "230,120,0,255", "outline_color": "230,120,0,255", "outline_width": "0.6",
         "style": "b_diagonal"})))
    return layer


def regions_layer(path, crs):
    """A new, empty GeoPackage of candidate plane regions (layer ``regions``, field ``id``),
    opened as an editable layer: what is drawn is on disk at once."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fields = QgsFields()
    fields.append(QgsField("id", FIELD_INT))
    opts = QgsVectorFileWriter.SaveVectorOptions()
    opts.driverName = "GPKG"
    opts.layerName = "regions"
    writer = QgsVectorFileWriter.create(path, fields, QgsWkbTypes.Type.MultiPolygon, crs,
                                        QgsProject.instance().transformContext(), opts)
    if writer.hasError() != QgsVectorFileWriter.WriterError.NoError:
        raise OutputError(f"{path}: cannot create the regions file ({writer.errorMessage()})")
    del writer
    return open_regions_layer(path)


def open_regions_layer(path):
    layer = QgsVectorLayer(f"{path}|layername=regions", "Plane regions", "ogr")
    if not layer.isValid():
        raise OutputError(f"{path}: no readable layer 'regions'")
    return _regions_style(layer)


def add_region(layer, geometry, crs):
    """Add a polygon drawn in ``crs`` to the regions layer (transformed to the layer's CRS)."""
    geom = QgsGeometry(geometry)
    if crs.isValid() and layer.crs().isValid() and crs != layer.crs():
        geom.transform(QgsCoordinateTransform(crs, layer.crs(), QgsProject.instance()))
    geom.convertToMultiType()
    f = QgsFeature(layer.fields())
    f.setGeometry(geom)
    top = layer.maximumValue(layer.fields().indexOf("id"))
    f.setAttribute("id", (int(top) if top not in (None, NULL) else 0) + 1)
    if layer.isEditable():
        layer.addFeature(f)
    else:
        layer.dataProvider().addFeatures([f])
        layer.updateExtents()
    layer.triggerRepaint()
    return f


def export_regions(source, path, crs=None, names=False):
    """Write the polygons of a layer or Processing feature source (pending edits included) to
    a GeoPackage for the pipeline's ``planes.regions`` key, in ``crs`` when given (the strips').
    ``names``: also a field ``name`` with each feature's name, label or id (the precision
    command's target polygons)."""
    src_crs = source.crs() if hasattr(source, "crs") else source.sourceCrs()
    name = source.name() if hasattr(source, "name") else "regions"
    if source.featureCount() == 0:
        raise OutputError(f"the layer {name!r} has no polygons: draw regions or choose another layer")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    dest_crs = crs if crs is not None and crs.isValid() else src_crs
    transform = None
    if src_crs.isValid() and dest_crs.isValid() and src_crs != dest_crs:
        transform = QgsCoordinateTransform(src_crs, dest_crs, QgsProject.instance().transformContext())
    opts = QgsVectorFileWriter.SaveVectorOptions()
    opts.driverName = "GPKG"
    opts.layerName = "regions"
    fields = QgsFields()
    fields.append(QgsField("id", FIELD_INT))
    src_names = [f.name() for f in source.fields()]
    name_field = next((n for want in ("name", "label", "id") for n in src_names if n.lower() == want), None) \
        if names else None
    if names:
        fields.append(QgsField("name", FIELD_STRING))
    writer = QgsVectorFileWriter.create(path, fields, QgsWkbTypes.Type.MultiPolygon, dest_crs,
                                        QgsProject.instance().transformContext(), opts)
    if writer.hasError() != QgsVectorFileWriter.WriterError.NoError:
        raise OutputError(f"{path}: cannot write the regions ({writer.errorMessage()})")
    for k, f in enumerate(source.getFeatures(), start=1):
        geom = QgsGeometry(f.geometry())
        if geom.isEmpty():
            continue
        if transform is not None:
            geom.transform(transform)
        geom.convertToMultiType()
        out = QgsFeature(fields)
        out.setGeometry(geom)
        out.setAttribute("id", k)
        if names:
            value = f.attribute(name_field) if name_field else None
            empty = value is None or (hasattr(value, "isNull") and value.isNull()) or str(value) == ""
            out.setAttribute("name", str(k) if empty else str(value))
        writer.addFeature(out)
    del writer  # closes the file
    return path


# -- tie planes ------------------------------------------------------------------------
PLANE_COLOURS = ("#1a9641", "#a6d96a", "#fdae61", "#d7191c")


def planes_layer(gpkg, name="Tie planes"):
    """The planes GeoPackage (layer ``tie_planes``) coloured by sigma0 in four quantile classes
    of its own values (green: best fit). Before the calibration a tie plane's sigma0 mixes
    the strips' offsets, so fixed thresholds would colour almost every plane alike."""
    layer = QgsVectorLayer(f"{gpkg}|layername=tie_planes", name, "ogr")
    if not layer.isValid():
        raise OutputError(f"{gpkg}: no readable layer 'tie_planes'")
    values = np.array([f["sigma0_m"] for f in layer.getFeatures() if f["sigma0_m"] is not None], float)
    values = values[np.isfinite(values)]
    if values.size == 0:
        values = np.zeros(1)
    edges = np.quantile(values, np.linspace(0.0, 1.0, len(PLANE_COLOURS) + 1))
    edges[0], edges[-1] = 0.0, max(edges[-1], 1e-6)
    ranges = []
    for i, colour in enumerate(PLANE_COLOURS):
        lo, hi = float(edges[i]), float(edges[i + 1])
        sym = QgsFillSymbol.createSimple({"color": QColor(colour).name(), "outline_color": "40,40,40,255",
                                          "outline_width": "0.2"})
        ranges.append(QgsRendererRange(lo, hi, sym, f"σ0 {100 * lo:.1f}–{100 * hi:.1f} cm"))
    layer.setRenderer(QgsGraduatedSymbolRenderer("sigma0_m", ranges))
    return layer


# -- overlap rasters ---------------------------------------------------------------------
def symmetric_limit(paths):
    """The symmetric colour limit (m) of height-difference rasters: the report's
    (``report.pages.dz_colour_limit``) over all valid cells of ``paths``."""
    from ..core.report.pages import dz_colour_limit

    values = []
    for p in paths:
        ds = gdal.Open(p)
        if ds is None:
            continue
        band = ds.GetRasterBand(1)
        a = band.ReadAsArray().astype(float)
        nodata = band.GetNoDataValue()
        ok = np.isfinite(a)
        if nodata is not None:
            ok &= a != nodata
        values.append(a[ok])
    return dz_colour_limit(np.concatenate(values) if values else np.zeros(0))


def diverging_renderer(provider, limit, ramp_name="RdBu", stops=11):
    """Single-band pseudo-colour renderer, interpolated ``ramp_name`` from -limit to +limit."""
    ramp = QgsStyle.defaultStyle().colorRamp(ramp_name)
    shader_fn = QgsColorRampShader(-limit, limit)
    shader_fn.setColorRampType(QgsColorRampShader.Type.Interpolated)
    shader_fn.setSourceColorRamp(ramp.clone())
    items = []
    digits = 0 if 200 * limit / (stops - 1) >= 1 - 1e-9 else 1  # cm labels: a decimal for fine steps
    for k in range(stops):
        t = k / (stops - 1)
        value = -limit + 2 * limit * t
        items.append(QgsColorRampShader.ColorRampItem(value, ramp.color(t), f"{100 * value:+.{digits}f} cm"))
    shader_fn.setColorRampItemList(items)
    shader = QgsRasterShader()
    shader.setRasterShaderFunction(shader_fn)
    renderer = QgsSingleBandPseudoColorRenderer(provider, 1, shader)
    renderer.setClassificationMin(-limit)
    renderer.setClassificationMax(limit)
    return renderer


def difference_layer(path, name, limit):
    """A height-difference GeoTIFF as a raster layer with the diverging ramp."""
    layer = QgsRasterLayer(path, name, "gdal")
    if not layer.isValid():
        raise OutputError(f"{path}: not a readable raster")
    layer.setRenderer(diverging_renderer(layer.dataProvider(), limit))
    return layer


# -- point clouds ------------------------------------------------------------------------
def point_cloud_provider():
    """'pdal' when this QGIS build reads LAS/LAZ point clouds, else None."""
    return "pdal" if "pdal" in QgsProviderRegistry.instance().providerList() else None


def no_point_cloud_message(folder=""):
    where = f" They are in {folder}." if folder else ""
    return ("This QGIS build has no PDAL point-cloud provider, so it cannot show LAS/LAZ files."
            f"{where} Open them in a QGIS build with PDAL (e.g. QGIS ≥ 3.18 from qgis.org) or CloudCompare.")


def point_cloud_layer(path):
    from qgis.core import QgsPointCloudLayer

    return QgsPointCloudLayer(path, os.path.basename(path), point_cloud_provider())


def project_point_cloud_files(project=None):
    """LAS/LAZ files behind the point-cloud layers of the project."""
    project = project or QgsProject.instance()
    out = []
    for layer in project.mapLayers().values():
        if layer.type() != QgsMapLayerType.PointCloudLayer:
            continue
        path = QgsProviderRegistry.instance().decodeUri(layer.providerType(), layer.source()).get("path") \
            or layer.source()
        if path.lower().endswith(LAS_SUFFIXES):
            out.append(path)
    return out
