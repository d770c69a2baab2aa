"""The precision test in the dock's Precision tab: a run as a background task, its table, the
sigmas carried into the calibration's set-up (the Processing algorithm: tests/gui/test_processing.py)."""

import os
import time

import pytest
from qgis.PyQt.QtCore import QCoreApplication, QEventLoop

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
