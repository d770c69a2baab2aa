"""The precision test in QGIS: the dock's Precision tab (a run as a background task, its table,
the sigmas carried into the calibration's set-up) and the Processing algorithm."""

import os
import time

import pytest
from qgis.core import QgsApplication, QgsFeature, QgsField, QgsGeometry, QgsPointXY, QgsProject, QgsVectorLayer
from qgis.PyQt.QtCore import QCoreApplication, QEventLoop, QVariant

from tests.precision.conftest import SEED_TABLE

pytestmark = pytest.mark.qgis


def wait_until(condition, limit_s=300):
    """Run the event loop until condition() (a guard against hanging, not a timing test)."""
    end = time.monotonic() + limit_s
    while not condition():
        assert time.monotonic() < end, "the task did not finish"
        QCoreApplication.processEvents(QEventLoop.ProcessEventsFlag.AllEvents, 50)
        time.sleep(0.005)
    QCoreApplication.processEvents()


def test_the_tab_runs_the_seeds_table_and_carries_its_sigmas(dock, tmp_path):
    tab = dock.precisionTab
    assert dock.tabs.tabText(dock.tabs.indexOf(tab)) == "Precision"
    assert dock.tab_of("precision.range_spec_m") == "Precision"
    # nothing to run yet: the tab says what is missing, in its own words
    assert tab.run() is None and "Add the observations" in tab.statusLabel.text()
    tab.set_inputs([SEED_TABLE])
    assert tab.run() is None and "output folder" in tab.statusLabel.text()
    dock.outFolder.setFilePath(str(tmp_path / "out"))
    before = dock.config()["sigmas"]
    task = tab.run()
    assert task is not None
    wait_until(lambda: tab._task is None)
    assert task.error is None, task.details
    assert tab.resultsTable.rowCount() == 10 and tab.resultsTable.item(9, 4).text() == "0.1870"
    assert "outside the specification" in tab.conclusionLabel.text()
    assert os.path.isfile(tmp_path / "out" / "precision" / "precision.json")
    assert tab.useButton.isEnabled() and tab.openReportButton.isEnabled()
    tab.use_in_calibration()
    after = dock.config()["sigmas"]
    assert after == dict(before, range_m=0.187, scan_angle_deg=0.0006689)
    assert dock.sigRangeSpin.value() == pytest.approx(0.187)


def test_polygons_need_a_layer_and_las_needs_the_trajectory(dock, static_scan, tmp_path):
    tab = dock.precisionTab
    dock.outFolder.setFilePath(str(tmp_path / "out"))
    tab.set_inputs([static_scan.las])
    assert tab.run() is None and "trajectory" in tab.statusLabel.text()
    tab.targetsCombo.setCurrentIndex(tab.targetsCombo.findData("polygons"))
    assert tab.polygonsCombo.isEnabled()
    dock.trajectoryFile.setFilePath(static_scan.trajectory)
    assert tab.run() is None and "target polygons" in tab.statusLabel.text()


@pytest.fixture(scope="module")
def provider(qgis_processing):
    from plugin.processing_provider.provider import StripCalProvider

    registry = QgsApplication.processingRegistry()
    added = registry.providerById("stripcal") is None
    if added:
        assert registry.addProvider(StripCalProvider())
    yield registry.providerById("stripcal")
    if added:
        registry.removeProvider("stripcal")


def test_processing_precision_with_polygons_of_a_layer(provider, static_scan, tmp_path):
    """The LAS static scan, targets from a memory layer's polygons (named by its name field)."""
    import json

    import laspy
    import numpy as np
    from qgis import processing
    from qgis.core import QgsProcessingFeedback

    las = laspy.read(static_scan.las)
    truth = static_scan.truth_data["targets"]
    layer = QgsVectorLayer("Polygon?crs=EPSG:32632", "targets", "memory")
    layer.dataProvider().addAttributes([QgsField("name", QVariant.String)])
    layer.updateFields()
    start = 0
    for t in truth:
        sl = slice(start, start + t["n"])
        start += t["n"]
        if t["id"] not in (1, 9):
            continue
        cx, cy = float(np.median(las.x[sl])), float(np.median(las.y[sl]))
        f = QgsFeature(layer.fields())
        f.setGeometry(QgsGeometry.fromPolygonXY([[QgsPointXY(cx + dx, cy + dy) for dx, dy in
                                                  ((-0.8, -0.8), (0.8, -0.8), (0.8, 0.8), (-0.8, 0.8))]]))
        f.setAttribute("name", f"pillar {t['id']}")
        layer.dataProvider().addFeature(f)
    QgsProject.instance().addMapLayer(layer)
    try:
        res = processing.run("stripcal:precision", {
            "INPUT": [static_scan.las], "TRAJECTORY": static_scan.trajectory, "MOUNTING_ROLL": 0.0,
            "MOUNTING_PITCH": 90.0, "MOUNTING_HEADING": 0.0, "LEVER_X": 0.12, "LEVER_Y": 0.0, "LEVER_Z": -0.25,
            "TARGETS": 2, "POLYGONS": layer, "OUTPUT": str(tmp_path / "out")}, feedback=QgsProcessingFeedback())
    finally:
        QgsProject.instance().removeMapLayer(layer.id())
    with open(res["PRECISION"], encoding="utf-8") as fh:
        doc = json.load(fh)
    assert [t["id"] for t in doc["targets"]] == ["pillar 1", "pillar 9"]
    assert doc["targets"][0]["range_std_m"] == pytest.approx(truth[0]["range_std_m"], rel=0.05)
    assert res["MEAN_RANGE_STD_M"] == pytest.approx(doc["mean_range_std_m"])
    assert os.path.isfile(res["REPORT"]) and os.path.isfile(res["SETUP_FRAGMENT"])
    assert "outside the specification" in res["CONCLUSION"]
