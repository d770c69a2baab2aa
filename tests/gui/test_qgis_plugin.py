"""The QGIS plugin in the real (headless) QGIS of pytest-qgis: load/unload, the dock and its
set-up (file, settings, project), drag and drop, the region map tool, layer styling."""

import importlib.util
import os
import sys

import numpy as np
import pytest
from osgeo import gdal, ogr, osr
from qgis.core import (
    QgsApplication,
    QgsCoordinateReferenceSystem,
    QgsGeometry,
    QgsGraduatedSymbolRenderer,
    QgsPointXY,
    QgsProject,
    QgsProviderRegistry,
    QgsRectangle,
    QgsSettings,
    QgsSingleBandPseudoColorRenderer,
    QgsStyle,
)
from qgis.gui import QgsMapMouseEvent, QgsMapToolPan, QgsRubberBand
from qgis.PyQt.QtCore import QCoreApplication, QEvent, QMimeData, QPoint, QPointF, Qt, QUrl
from qgis.PyQt.QtGui import QDragEnterEvent, QDropEvent, QKeyEvent
from qgis.PyQt.QtWidgets import QAction, QDockWidget, QToolBar

from plugin.core.config import load_config, save_config
from plugin.core.errors import ConfigError
from tests.conftest import ROOT

pytestmark = pytest.mark.qgis


def process_events():
    QCoreApplication.processEvents()
    QCoreApplication.sendPostedEvents(None, QEvent.DeferredDelete)


def stripcal_children(window):
    found = []
    for cls in (QDockWidget, QToolBar, QAction):
        found += [w.objectName() for w in window.findChildren(cls) if w.objectName().startswith("StripCal")]
    return found


@pytest.fixture
def settings_sandbox(tmp_path):
    """StripCal's QgsSettings emptied before and after."""
    s = QgsSettings()
    s.remove("StripCal")
    yield tmp_path
    QgsSettings().remove("StripCal")


@pytest.fixture
def plugin(qgis_iface, qgis_new_project, settings_sandbox):
    from plugin.gui.plugin import StripCalPlugin

    p = StripCalPlugin(qgis_iface)
    p.initGui()
    yield p
    if p.dock is not None:
        p.unload()
    process_events()


def write_file(path, data=b"x"):
    with open(path, "wb") as fh:
        fh.write(data)
    return str(path)


def sample_setup(tmp_path):
    """A set-up with a non-default value in every group the dock shows."""
    strips = [write_file(tmp_path / f"s{k}.las") for k in (1, 2)]
    return {
        "command": "calibrate",
        "strips": strips,
        "split_by_point_source": True,
        "crs": "EPSG:25832",
        "trajectory": write_file(tmp_path / "t.out"),
        "trajectory_format": "sbet",
        "time_system": "adjusted_standard",
        "gps_week": 2301,
        "time_offset_s": 18.0,
        "max_gap_s": 0.5,
        "lever_arm": [0.12, -0.34, 0.567],
        "mounting_deg": [0.0, 0.0, 180.0],
        "boresight_deg": [0.01, -0.02, 0.03],
        "range_bias_m": 0.012,
        "scan_angle_bias_deg": -0.001,
        "range_scale": 2e-5,
        "estimate": {"boresight_roll": "free", "boresight_pitch": "free", "boresight_heading": "fixed",
                     "range_bias": "free", "scan_angle_bias": {"prior": 0.0, "sigma": 0.002},
                     "lever_x": "fixed", "lever_y": "fixed", "lever_z": "free", "range_scale": "fixed"},
        "strip_offsets": "xyz",
        "sigmas": {"position_m": 0.03, "position_vertical_m": 0.06, "attitude_deg": 0.004, "heading_deg": 0.008,
                   "range_m": 0.02, "scan_angle_deg": 0.0005},
        "planes": {"source": "auto", "height_range": [10.0, 80.0], "control": write_file(tmp_path / "ctl.json"),
                   "control_mode": "fixed", "max_sigma_m": 0.1, "min_points": 40, "min_extent_m": 3.0,
                   "max_points_per_plane_strip": 250},
        "adjustment": {"max_iterations": 12, "alpha": 0.01, "snooping": False, "tolerance": 1e-9},
        "qc": {"cell_size_m": 1.5},
        "output": {"laz": True, "chunk_size": 50000, "correction_method": "exact"},
        "out": str(tmp_path / "out"),
        "overwrite": True,
    }


# -- load / unload -----------------------------------------------------------------------
def load_installed_package(folder=ROOT):
    """A plugin folder imported the way QGIS imports it: as the package ``stripcal``."""
    forget_installed_package()
    spec = importlib.util.spec_from_file_location("stripcal", os.path.join(folder, "__init__.py"),
                                                  submodule_search_locations=[str(folder)])
    module = importlib.util.module_from_spec(spec)
    sys.modules["stripcal"] = module
    spec.loader.exec_module(module)
    return module


def forget_installed_package():
    for name in [m for m in sys.modules if m == "stripcal" or m.startswith("stripcal.")]:
        del sys.modules[name]


def test_class_factory_load_and_unload_leave_nothing(qgis_iface, qgis_new_project, settings_sandbox):
    registry = QgsApplication.processingRegistry()
    window = qgis_iface.mainWindow()
    canvas = qgis_iface.mapCanvas()
    bands_before = sum(isinstance(i, QgsRubberBand) for i in canvas.scene().items())
    assert stripcal_children(window) == []
    package = load_installed_package()

    # qgis_process's way: no iface, only the provider
    headless = package.classFactory(None)
    headless.initProcessing()
    assert registry.providerById("stripcal") is not None
    headless.unload()
    assert registry.providerById("stripcal") is None

    p = package.classFactory(qgis_iface)
    assert p.dock is None and registry.providerById("stripcal") is None  # classFactory builds nothing
    p.initGui()
    provider = registry.providerById("stripcal")
    assert sorted(a.name() for a in provider.algorithms()) == ["apply", "calibrate", "planes", "precision", "qc"]
    names = stripcal_children(window)
    assert {"StripCalDock", "StripCalToolbar", "StripCalShowDock", "StripCalDrawRegions"} <= set(names)
    p.dock.outFolder.setFilePath(str(settings_sandbox / "out"))  # the drawn regions go beside it
    p.draw_action.setChecked(True)
    assert canvas.mapTool() is p.dock.map_tool
    assert p.dock.isVisible() or not window.isVisible()

    p.unload()
    process_events()
    assert stripcal_children(window) == []
    assert registry.providerById("stripcal") is None
    assert canvas.mapTool() is None
    assert sum(isinstance(i, QgsRubberBand) for i in canvas.scene().items()) == bands_before
    forget_installed_package()


# -- set-up: file, settings, project ------------------------------------------------------
def test_dock_fills_from_a_saved_setup(plugin, tmp_path):
    cfg = load_config(sample_setup(tmp_path))
    path = str(tmp_path / "setup.json")
    save_config(cfg, path)
    dock = plugin.dock
    dock.load_setup(path)
    assert dock.stripsList.count() == 2
    assert dock.stripsList.item(0).data(Qt.UserRole) == cfg["strips"][0]
    assert dock.splitPsidCheck.isChecked()
    assert dock.crsWidget.crs().authid() == "EPSG:25832"
    assert dock.trajectoryFile.filePath() == cfg["trajectory"]
    assert dock.trajectoryFormatCombo.currentData() == "sbet"
    assert dock.gpsWeekSpin.value() == 2301
    assert [s.value() for s in (dock.leverXSpin, dock.leverYSpin, dock.leverZSpin)] == [0.12, -0.34, 0.567]
    assert dock.mountHeadingSpin.value() == 180.0
    assert dock.rangeScaleSpin.value() == pytest.approx(20.0)
    assert dock._mode_combos["scan_angle_bias"].currentText() == "prior"
    assert dock._prior_edits["scan_angle_bias"][1].text() == "0.002"
    assert dock._mode_combos["lever_z"].currentText() == "free"
    assert dock.controlCheck.isChecked() and dock.controlModeCombo.currentData() == "fixed"
    assert dock.heightRangeCheck.isChecked() and dock.zMaxSpin.value() == 80.0
    assert dock.lazCombo.currentData() is True
    assert dock.outFolder.filePath() == cfg["out"]
    # and the widgets give back exactly the saved set-up (hidden keys like chunk_size included)
    assert dock.config() == cfg
    for other in (load_config({}), load_config(dict(cfg, time_system="auto", strip_offsets="none"))):
        dock.set_config(other)
        assert dock.config() == other
    dock.set_config(cfg)

    # an edit shows up in the config, validated
    dock.boreRollSpin.setValue(0.5)
    dock._mode_combos["range_bias"].setCurrentText("fixed")
    got = dock.config()
    assert got["boresight_deg"][0] == 0.5 and got["estimate"]["range_bias"] == "fixed"

    # saving writes the same JSON the CLI reads with --config
    out = str(tmp_path / "saved.json")
    dock.save_setup(out)
    assert load_config(out) == got

    # the scanner channel: unticked none, ticked the spin box's channel (0 a channel, not none)
    assert not dock.channelCheck.isChecked() and not dock.channelSpin.isEnabled() and got["scanner_channel"] is None
    dock.channelCheck.setChecked(True)
    assert dock.channelSpin.isEnabled() and dock.channelSpin.value() == 0 and dock.config()["scanner_channel"] == 0
    dock.set_config(dict(got, scanner_channel=2))
    assert dock.channelCheck.isChecked() and dock.channelSpin.value() == 2 and dock.config()["scanner_channel"] == 2
    dock.set_config(got)
    assert not dock.channelCheck.isChecked() and dock.config()["scanner_channel"] is None


def test_prior_without_sigma_is_refused_naming_the_key(plugin):
    dock = plugin.dock
    dock._mode_combos["lever_x"].setCurrentText("prior")
    with pytest.raises(Exception) as err:
        dock.config()
    assert "estimate.lever_x" in str(err.value)


def test_settings_round_trip_and_restore_in_a_new_dock(plugin, tmp_path, qgis_iface):
    from plugin.gui.dock import StripCalDock
    from plugin.gui.settings import Settings

    cfg = load_config(sample_setup(tmp_path))
    plugin.dock.set_config(cfg)
    plugin.dock.sigRangeSpin.setValue(0.011)
    plugin.dock.save_settings()
    stored = Settings().setup()
    assert stored == plugin.dock.config()
    assert stored["sigmas"]["range_m"] == 0.011
    Settings().last_dir = str(tmp_path)
    assert Settings().last_dir == str(tmp_path)
    second = StripCalDock(qgis_iface)
    try:
        assert second.config() == stored
    finally:
        second.cleanup()
        second.deleteLater()


def test_setup_is_stored_in_and_read_from_the_project(plugin, tmp_path):
    cfg = load_config(sample_setup(tmp_path))
    dock = plugin.dock
    dock.set_config(cfg)
    project = QgsProject.instance()
    path = str(tmp_path / "calib.qgz")
    assert project.write(path)
    dock.set_config(load_config({}))
    assert dock.config()["lever_arm"] == [0.0, 0.0, 0.0]
    project.clear()
    assert project.read(path)
    process_events()
    assert dock.config() == cfg


def test_dropping_las_files_adds_strips_once(plugin, tmp_path):
    dock = plugin.dock
    files = [write_file(tmp_path / n) for n in ("a.las", "b.LAZ", "notes.txt")]
    mime = QMimeData()
    mime.setUrls([QUrl.fromLocalFile(f) for f in files])
    enter = QDragEnterEvent(QPoint(5, 5), Qt.CopyAction, mime, Qt.LeftButton, Qt.NoModifier)
    dock.dragEnterEvent(enter)
    assert enter.isAccepted()
    for _ in range(2):  # the second drop adds nothing
        dock.dropEvent(QDropEvent(QPointF(5, 5), Qt.CopyAction, mime, Qt.LeftButton, Qt.NoModifier))
    assert dock.strips() == files[:2]
    only_text = QMimeData()
    only_text.setUrls([QUrl.fromLocalFile(files[2])])
    enter = QDragEnterEvent(QPoint(5, 5), Qt.CopyAction, only_text, Qt.LeftButton, Qt.NoModifier)
    dock.dragEnterEvent(enter)
    assert not enter.isAccepted()


# -- map tool ---------------------------------------------------------------------------
def click(tool, canvas, px, py, button=Qt.LeftButton):
    ev = QgsMapMouseEvent(canvas, QEvent.MouseButtonRelease, QPoint(px, py), button, button, Qt.NoModifier)
    tool.canvasReleaseEvent(ev)
    return canvas.getCoordinateTransform().toMapCoordinates(px, py)


def shoelace(points):
    x = np.array([p.x() for p in points])
    y = np.array([p.y() for p in points])
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def test_region_tool_draws_polygons_that_reach_the_pipeline_file(plugin, qgis_iface, tmp_path):
    canvas = qgis_iface.mapCanvas()
    crs = QgsCoordinateReferenceSystem("EPSG:25832")
    canvas.setDestinationCrs(crs)
    canvas.setExtent(QgsRectangle(500000, 5700000, 500600, 5700600))
    dock = plugin.dock
    dock.outFolder.setFilePath(str(tmp_path / "out"))
    dock.autoPlanesCheck.setChecked(False)
    dock.set_drawing(True)
    tool = dock.map_tool
    assert canvas.mapTool() is tool and dock.regionsCheck.isChecked()

    corners = [click(tool, canvas, px, py) for px, py in ((100, 100), (400, 120), (380, 420), (90, 380))]
    click(tool, canvas, 300, 300)  # a stray corner ...
    tool.keyPressEvent(QKeyEvent(QEvent.KeyPress, Qt.Key_Backspace, Qt.NoModifier))  # ... undone
    assert len(tool.points) == 4
    click(tool, canvas, 0, 0, Qt.RightButton)  # closes the polygon
    layer = dock.regions_layer()
    assert layer.featureCount() == 1 and dock.regionsCountLabel.text() == "1 region"
    geom = next(layer.getFeatures()).geometry()
    assert geom.area() == pytest.approx(shoelace(corners), rel=1e-9)

    click(tool, canvas, 10, 10)
    click(tool, canvas, 50, 10)
    tool.keyPressEvent(QKeyEvent(QEvent.KeyPress, Qt.Key_Escape, Qt.NoModifier))  # abandons it
    click(tool, canvas, 0, 0, Qt.RightButton)
    assert layer.featureCount() == 1

    cfg = dock.prepare(dock.config())
    assert cfg["planes"]["source"] == "regions"
    path = cfg["planes"]["regions"]
    # beside the output folder (never in it: it must not hold inputs), not in the QGIS profile
    assert path == str(tmp_path / "stripcal-regions" / "out-regions.gpkg")
    ds = ogr.Open(path)
    lyr = ds.GetLayerByName("regions")
    assert lyr.GetFeatureCount() == 1
    assert lyr.GetNextFeature().GetGeometryRef().GetArea() == pytest.approx(shoelace(corners), rel=1e-9)
    assert lyr.GetSpatialRef().GetAuthorityCode(None) == "25832"

    assert layer.providerType() == "ogr" and layer.source().startswith(path)  # drawn straight into the file
    assert layer.customProperty("skipMemoryLayersCheck") is None  # a real file: QGIS may ask about it

    # a set-up naming that file brings the regions back as the drawn layer (e.g. in a new session)
    QgsProject.instance().removeMapLayer(layer.id())
    assert dock.regions_layer() is None
    dock.set_config(cfg)
    layer = dock.regions_layer()
    assert layer.featureCount() == 1 and dock.drawnRadio.isChecked()
    assert dock.config()["planes"]["regions"] == path
    dock.clear_regions()
    assert ogr.Open(path).GetLayerByName("regions").GetFeatureCount() == 0
    with pytest.raises(ConfigError, match="No candidate regions"):
        dock.prepare(dock.config())
    dock.set_drawing(False)
    assert canvas.mapTool() is None

    # choosing another map tool releases ours and un-checks the button and the toolbar action
    plugin.draw_action.setChecked(True)
    assert canvas.mapTool() is tool and dock.drawRegionsButton.isChecked()
    pan = QgsMapToolPan(canvas)
    canvas.setMapTool(pan)
    assert not dock.drawRegionsButton.isChecked() and not plugin.draw_action.isChecked()
    canvas.unsetMapTool(pan)


# -- layers -----------------------------------------------------------------------------
def write_tif(path, values, nodata=-9999.0):
    ds = gdal.GetDriverByName("GTiff").Create(str(path), values.shape[1], values.shape[0], 1, gdal.GDT_Float32)
    ds.SetGeoTransform((500000, 2, 0, 5700600, 0, -2))
    srs = osr.SpatialReference()
    srs.ImportFromEPSG(25832)
    ds.SetProjection(srs.ExportToWkt())
    band = ds.GetRasterBand(1)
    band.SetNoDataValue(nodata)
    band.WriteArray(values)
    ds = None
    return str(path)


def test_difference_rasters_get_a_symmetric_diverging_ramp(tmp_path):
    from plugin.gui import layers

    rng = np.random.default_rng(3)
    # a roll error: a tilt of +-5 cm across the overlap, 1 cm noise, and a fifth of the cells
    # vegetation or edges (+-1 m): those must not wash out the 5 cm (issue 18, item 9)
    across = np.linspace(-0.05, 0.05, 50)[None, :]
    dz = across + rng.normal(0.0, 0.01, (40, 50))
    rough = rng.random((40, 50)) < 0.2
    dz[rough] = rng.uniform(-1.0, 1.0, rough.sum())
    dz[:5, :5] = -9999.0  # nodata stays out of the limit
    path = write_tif(tmp_path / "dz.tif", dz)
    limit = layers.symmetric_limit([path])
    assert np.percentile(np.abs(dz[dz != -9999.0]), 98) > 0.5  # what the old percentile rule saw
    assert 0.05 <= limit <= 0.2  # a 5 cm difference takes at least a quarter of the colour scale
    mantissa = limit / 10 ** np.floor(np.log10(limit))
    assert min(abs(mantissa - m) for m in (1, 2, 2.5, 5, 10)) < 1e-9
    lyr = layers.difference_layer(path, "dz", limit)
    r = lyr.renderer()
    assert isinstance(r, QgsSingleBandPseudoColorRenderer)
    assert r.classificationMin() == -limit and r.classificationMax() == limit
    items = r.shader().rasterShaderFunction().colorRampItemList()
    ramp = QgsStyle.defaultStyle().colorRamp("RdBu")
    assert len(items) == 11
    assert items[0].value == -limit and items[-1].value == limit and items[5].value == pytest.approx(0.0)
    assert items[0].color == ramp.color(0.0) and items[-1].color == ramp.color(1.0)


def write_planes_gpkg(path, sigmas):
    srs = osr.SpatialReference()
    srs.ImportFromEPSG(25832)
    ds = ogr.GetDriverByName("GPKG").CreateDataSource(str(path))
    lyr = ds.CreateLayer("tie_planes", srs, ogr.wkbPolygon)
    lyr.CreateField(ogr.FieldDefn("plane_id", ogr.OFTInteger))
    lyr.CreateField(ogr.FieldDefn("sigma0_m", ogr.OFTReal))
    for i, s in enumerate(sigmas):
        f = ogr.Feature(lyr.GetLayerDefn())
        f.SetField("plane_id", i + 1)
        f.SetField("sigma0_m", s)
        x = 500000 + 20 * i
        f.SetGeometry(ogr.CreateGeometryFromWkt(f"POLYGON(({x} 0,{x + 10} 0,{x + 10} 10,{x} 10,{x} 0))"))
        lyr.CreateFeature(f)
    ds = None
    return str(path)


def test_planes_layer_is_coloured_by_fit_quality(tmp_path):
    from plugin.gui import layers

    sigmas = [0.01, 0.02, 0.03, 0.06, 0.09, 0.13, 0.2, 0.45]
    path = write_planes_gpkg(tmp_path / "planes.gpkg", sigmas)
    lyr = layers.planes_layer(path)
    r = lyr.renderer()
    assert isinstance(r, QgsGraduatedSymbolRenderer) and r.classAttribute() == "sigma0_m"
    assert len(r.ranges()) == 4
    assert r.ranges()[0].lowerValue() == 0.0 and r.ranges()[-1].upperValue() == pytest.approx(0.45)
    colours = [r.rangeForValue(v).symbol().color().name() for v in sigmas]
    # two planes per class, best fits green, worst red
    assert colours == [c for c in ("#1a9641", "#a6d96a", "#fdae61", "#d7191c") for _ in (0, 1)]


def test_corrected_clouds_without_a_point_cloud_provider_say_so(plugin, tmp_path):
    from plugin.gui import layers

    has_pdal = "pdal" in QgsProviderRegistry.instance().providerList()
    assert (layers.point_cloud_provider() == "pdal") == has_pdal
    dock = plugin.dock
    os.makedirs(tmp_path / "corrected")
    las = write_file(tmp_path / "corrected" / "s1.las")
    dock.show_results({"out": str(tmp_path), "calibration": {"parameters": {}},
                       "outputs": {"corrected": [las], "qc": [], "report": None, "planes": None}})
    added = dock.load_corrected_layers()
    if has_pdal:
        assert len(added) == 1
    else:
        assert added == [] and "PDAL" in dock.pointCloudNote.text()
        assert str(tmp_path / "corrected") in dock.pointCloudNote.text()
        assert not dock.addLayersButton.isEnabled()


def test_results_table_shows_values_sigmas_and_tests(plugin, tmp_path):
    dock = plugin.dock
    cal = {
        "parameters": {
            "boresight_roll_deg": {"value": 0.0123456, "sigma": 0.00021, "fixed": False, "t": 58.8,
                                   "significant": True},
            "range_bias_m": {"value": -0.0021, "sigma": 0.0030, "fixed": False, "t": -0.7, "significant": False},
            "scan_angle_bias_deg": {"value": 0.0, "sigma": None, "fixed": True,
                                    "reason": "one degree of freedom with the bore-sight roll"},
        },
        "sigma0": 1.034, "n_planes": 57, "n_points": 22800, "converged": True,
        "geometry_check": {"verdict": "all parameters determinable", "warnings": []},
    }
    planes = write_planes_gpkg(tmp_path / "planes.gpkg", [0.02, 0.05])
    dock.show_results({"out": str(tmp_path), "calibration": cal, "warnings": ["strip_3: few planes"],
                       "outputs": {"report": str(tmp_path / "report.pdf"), "planes": planes, "qc": [],
                                   "corrected": []}})
    t = dock.resultsTable
    rows = {t.item(r, 0).text(): [t.item(r, c).text() for c in (1, 2, 3)] for r in range(t.rowCount())}
    tips = {t.item(r, 0).text(): t.item(r, 3).toolTip() for r in range(t.rowCount())}
    assert rows["Bore-sight roll"] == ["+0.01235 °", "0.00021 °", "58.8 ✓"]
    assert rows["Range bias"] == ["-0.0021 m", "0.0030 m", "-0.7"]
    assert "not significantly" in tips["Range bias"] and "significantly" in tips["Bore-sight roll"]
    assert rows["Scan-angle offset"][1] == "fixed" and "bore-sight roll" in tips["Scan-angle offset"]
    assert "σ0 = 1.034" in dock.summaryLabel.text() and "57 planes" in dock.summaryLabel.text()
    assert "strip_3: few planes" in dock.summaryLabel.text()
    assert "all parameters determinable" in dock.verdictLabel.text()
    assert dock.openReportButton.isEnabled() and dock.loadPlanesButton.isEnabled()
    assert not dock.loadQcButton.isEnabled()
    assert "control" not in dock.summaryLabel.text()                 # none given
    checked = dict(cal, adjustment={"planes": [
        {"plane_id": 1, "control": None},
        {"plane_id": 2, "control": {"offset_m": -0.014, "offset_sigmas": -1.4, "point": True}},
        {"plane_id": 3, "control": {"offset_m": 0.010, "offset_sigmas": 2.2, "point": False}},
        {"plane_id": 4, "control": {"offset_m": 0.003, "offset_sigmas": 0.3, "point": True}}]})
    dock.show_results({"out": str(tmp_path), "calibration": checked, "warnings": [],
                       "outputs": {"report": None, "planes": planes, "qc": [], "corrected": []}})
    assert ("1 control plane and 2 control points: the strips -1.4 to +1.0 cm from them, at most 2.2 σ"
            in dock.summaryLabel.text())
    many = [f"plane {k}: excluded <w = 5>" for k in range(7)]
    dock.show_results({"out": str(tmp_path), "calibration": cal, "warnings": many,
                       "outputs": {"report": None, "planes": planes, "qc": [], "corrected": []}})
    text = dock.summaryLabel.text()
    assert "plane 2: excluded &lt;w = 5&gt;" in text and "plane 3" not in text and "4 more warnings" in text
    assert all(w in dock.logText.toPlainText() for w in many)
    # a long warning is cut at a word in the summary, whole in its tooltip and the Log tab
    long = ("range_bias rests on the trajectory priors, not on the tie planes: the planes alone determine it to "
            "11.77 cm, the trajectory's priors bring it to 1.64 cm, so its value and sigma hold only if ...")
    dock.show_results({"out": str(tmp_path), "calibration": cal, "warnings": [long, "strip_3: few planes"],
                       "outputs": {"report": None, "planes": planes, "qc": [], "corrected": []}})
    text = dock.summaryLabel.text()
    assert "priors bring it to 1.64 cm, so …" in text and "its value" not in text and "in full: the tooltip" in text and "strip_3: few planes" in text
    assert long in dock.summaryLabel.toolTip() and long in dock.logText.toPlainText()
    lyr = dock.load_planes_layer()
    assert isinstance(lyr.renderer(), QgsGraduatedSymbolRenderer)
    assert lyr.id() in QgsProject.instance().mapLayers()
    assert QgsProject.instance().layerTreeRoot().findGroup("StripCal").findLayer(lyr.id()) is not None


def test_preview_draws_footprints_and_flight_lines(plugin, qgis_iface):
    dock = plugin.dock
    crs = QgsCoordinateReferenceSystem("EPSG:25832")
    preview = {
        "crs_wkt": crs.toWkt(),
        "footprints": [{"name": "s1", "polygon": [[500000, 5700000], [500400, 5700000], [500400, 5700200],
                                                  [500000, 5700200]]},
                       {"name": "s2", "polygon": [[500100, 5700050], [500500, 5700050], [500500, 5700300],
                                                  [500100, 5700300]]}],
        "flight_lines": [{"name": "s1", "line": [[500000, 5700100], [500400, 5700100]]},
                         {"name": "s2", "line": [[500500, 5700175], [500100, 5700175]]}],
    }
    dock.show_preview(preview)
    from plugin.gui import layers

    (fp,) = layers.layers_with_role("footprints")
    (fl,) = layers.layers_with_role("flight_lines")
    assert fp.featureCount() == 2 and fl.featureCount() == 2
    for lyr in (fp, fl):  # redrawn at will: QGIS must not ask to save these scratch layers
        assert lyr.customProperty("skipMemoryLayersCheck") == 1
    assert fp.crs().authid() == "EPSG:25832"
    assert sorted(f["name"] for f in fp.getFeatures()) == ["s1", "s2"]
    assert sum(f.geometry().area() for f in fp.getFeatures()) == pytest.approx(400 * 200 + 400 * 250)
    extent = qgis_iface.mapCanvas().extent()
    assert extent.contains(QgsRectangle(500000, 5700000, 500500, 5700300))
    dock.show_preview(preview)  # a second preview replaces the first
    assert len(layers.layers_with_role("footprints")) == 1


# -- packaging ---------------------------------------------------------------------------
def test_package_zip_installs_and_loads(tmp_path, qgis_iface):
    import zipfile

    sys.path.insert(0, os.path.join(ROOT, "scripts"))
    try:
        import package
    finally:
        sys.path.pop(0)
    out = tmp_path / "dist" / "stripcal.zip"
    version, n = package.build(str(out))
    names = zipfile.ZipFile(out).namelist()
    assert len(names) == n and all(name.startswith("stripcal/") for name in names)
    for needed in ("metadata.txt", "__init__.py", "ui/stripcal_dock.ui", "resources/icons/stripcal.svg",
                   "resources/icons/stripcal.png", "plugin/gui/plugin.py", "plugin/processing_provider/provider.py",
                   "plugin/workflow/pipeline.py", "plugin/core/config.py"):
        assert f"stripcal/{needed}" in names
    assert not [x for x in names if "/tests/" in x or "__pycache__" in x or ".venv" in x or x.endswith(".pyc")]
    # unpacked into a plugins folder, it is an importable package whose classFactory works
    plugins = tmp_path / "plugins"
    zipfile.ZipFile(out).extractall(plugins)
    module = load_installed_package(plugins / "stripcal")
    try:
        assert module.__file__.startswith(str(plugins))
        p = module.classFactory(None)
        p.initProcessing()
        assert QgsApplication.processingRegistry().providerById("stripcal").algorithm("calibrate") is not None
        p.unload()
        assert version == module.plugin.__version__
    finally:
        forget_installed_package()


def test_start_up_adds_layers_only_once_qgis_is_ready(plugin, qgis_iface, tmp_path):
    from plugin.gui.plugin import StripCalPlugin

    qgis_iface.mapCanvas().setDestinationCrs(QgsCoordinateReferenceSystem("EPSG:25832"))
    dock = plugin.dock
    dock.outFolder.setFilePath(str(tmp_path / "out"))
    dock.set_drawing(True)
    ring = [QgsPointXY(500000, 5700000), QgsPointXY(500050, 5700000), QgsPointXY(500050, 5700040)]
    dock._region_drawn(QgsGeometry.fromPolygonXY([ring + ring[:1]]))
    dock.set_drawing(False)
    dock.save_settings()
    path = dock.config()["planes"]["regions"]
    plugin.unload()
    QgsProject.instance().clear()

    again = StripCalPlugin(qgis_iface)  # a new session: the set-up comes from the settings
    again.initGui()
    try:
        assert QgsProject.instance().mapLayers() == {}  # QGIS's start-up project would drop or question them
        assert again.dock.config()["planes"]["regions"] == path
        again.dock.restore_layers()  # what iface.initializationCompleted triggers
        assert again.dock.regions_layer().featureCount() == 1
    finally:
        again.unload()
        process_events()
