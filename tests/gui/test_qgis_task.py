"""The background task: progress and cancel forwarding, errors on the main thread, the
calibration of the simulator's small flight from the dock, and a cancel that leaves nothing."""

import json
import os
import time

import pytest
from qgis.core import Qgis, QgsGraduatedSymbolRenderer, QgsSingleBandPseudoColorRenderer
from qgis.PyQt.QtCore import QCoreApplication, QEventLoop

from plugin.core.config import load_config
from plugin.core.errors import Cancelled
from tests.conftest import ROOT

pytestmark = pytest.mark.qgis


def wait_until(condition, limit_s=300):
    """Run the event loop until condition() (a guard against hanging, not a timing test)."""
    end = time.monotonic() + limit_s
    while not condition():
        assert time.monotonic() < end, "the task did not finish"
        QCoreApplication.processEvents(QEventLoop.AllEvents, 50)
        time.sleep(0.005)
    QCoreApplication.processEvents()


def sim_setup(sim, out):
    cfg = load_config(sim.config)
    cfg["out"] = str(out)
    return cfg


def all_files(folder):
    return sorted(os.path.relpath(os.path.join(r, f), folder) for r, _d, fs in os.walk(folder) for f in fs)


def test_progress_and_cancel_are_forwarded_to_the_task():
    from plugin.gui.task import StripCalTask, TaskProgress

    task = StripCalTask({"command": "check"})
    progress = TaskProgress(task)
    messages, lines = [], []
    task.status.connect(messages.append)
    task.logged.connect(lines.append)
    sub = progress.sub(0.5, 1.0)
    sub.update(0.5, "reading strips")
    assert task.progress() == pytest.approx(75.0)
    sub.update(0.6, "reading strips")  # same message: not repeated
    sub.info("strip_01: 1,000 points")
    assert messages == ["reading strips"] and lines == ["strip_01: 1,000 points"]
    sub.check()
    task.cancel()
    assert task.isCanceled() and progress.canceled()
    with pytest.raises(Cancelled):
        sub.check()


def log_panel():
    """Messages that reach QGIS's log panel: [(tag, level, text)]."""
    from qgis.core import QgsApplication

    seen = []
    QgsApplication.messageLog().messageReceived.connect(lambda text, tag, level: seen.append((tag, level, text)))
    return seen


def test_a_bug_in_the_worker_is_one_sentence_for_the_operator_and_a_traceback_in_the_log_panel(dock, qgis_iface):
    from plugin.gui.task import RUNNING, StripCalTask, start

    def boom(cfg, progress):
        progress.update(0.3, "about to fail")
        return 1 / 0

    panel = log_panel()
    task = start(StripCalTask({"command": "calibrate"}, dock._task_finished, job=boom))
    dock._task = task
    assert task in RUNNING
    wait_until(lambda: dock._task is None)
    assert task not in RUNNING
    (critical,) = qgis_iface.messageBar().get_messages(Qgis.Critical)
    assert "ZeroDivisionError" in critical and "log panel" in critical and "Traceback" not in critical
    log = dock.logText.toPlainText()
    assert "ZeroDivisionError" in log and "Traceback" not in log and "log panel" in log
    assert "failed" in dock.statusLabel.text() and "Traceback" not in dock.statusLabel.text()
    tracebacks = [text for tag, _level, text in panel if tag == "StripCal" and "Traceback" in text]
    assert tracebacks and "1 / 0" in tracebacks[0]
    assert dock.runButton.isEnabled() and not dock.cancelButton.isEnabled()


def test_a_user_error_in_the_worker_is_one_sentence_everywhere_and_no_traceback(dock, qgis_iface, tmp_path):
    from plugin.core.io.staging import OutputStaging
    from plugin.gui.task import StripCalTask, start

    out = tmp_path / "out"
    out.mkdir()
    (out / "calibration.json").write_text("{}")

    def refuse(cfg, progress):  # what calibrate does first in a folder holding results
        OutputStaging(str(out)).refuse_existing(["calibration.json"])

    panel = log_panel()
    dock._task = start(StripCalTask({"command": "calibrate"}, dock._task_finished, job=refuse))
    wait_until(lambda: dock._task is None)
    (critical,) = qgis_iface.messageBar().get_messages(Qgis.Critical)
    lines = [text for tag, _level, text in panel if tag == "StripCal"] + [critical, dock.logText.toPlainText(),
                                                                          dock.statusLabel.text()]
    for text in lines:
        assert "Traceback" not in text and "--overwrite" not in text and "overwrite: true" not in text, text
    assert "Replace earlier results" in critical and "Replace earlier results" in lines[0]


def test_a_strip_that_cannot_be_read_is_named_on_the_status_line_before_any_run(dock, tmp_path):
    empty = os.path.join(ROOT, "..", "shared", "realdata", "las-corpus", "las", "no-points.las")  # beside the clone
    if not os.path.isfile(empty):
        pytest.skip("the shared LAS corpus is not here")
    dock.show()
    dock.add_strips([empty])
    wait_until(lambda: dock._preview_problem is not None and dock._preview_task is None, 60)
    dock.refresh_status()
    assert "no-points.las: the file holds no points" in dock.statusLabel.text()
    dock.set_strips([])  # gone with the strip
    dock.refresh_status()
    assert dock.statusLabel.text().startswith("Add the strips")


def test_a_bad_input_file_gives_its_name_and_no_output(dock, qgis_iface, tmp_path):
    bad = tmp_path / "inputs" / "broken.las"
    bad.parent.mkdir()
    bad.write_bytes(b"this is not a LAS file" * 10)
    traj = tmp_path / "inputs" / "t.out"
    traj.write_bytes(b"\0" * 136)
    out = tmp_path / "out"
    dock.set_config({"strips": [str(bad)], "trajectory": str(traj), "out": str(out)})
    assert dock.run_calibration() is not None
    wait_until(lambda: dock._task is None)
    critical = qgis_iface.messageBar().get_messages(Qgis.Critical)
    assert len(critical) == 1 and "broken.las" in critical[0]
    assert "broken.las" in dock.logText.toPlainText()
    assert "failed" in dock.statusLabel.text()
    assert not out.exists()


def test_missing_inputs_are_named_before_anything_starts(dock, qgis_iface):
    assert dock.run_calibration() is None
    (msg,) = qgis_iface.messageBar().get_messages(Qgis.Critical)
    assert "strips" in msg and "Data tab" in msg


def test_choosing_strips_draws_footprints_and_flight_lines(dock, sim_small, tmp_path):
    import laspy
    import numpy as np
    from matplotlib.path import Path

    from plugin.gui import layers

    dock.show()
    dock.set_config(sim_setup(sim_small, tmp_path / "out"))
    wait_until(lambda: layers.layers_with_role("footprints") and dock._preview_task is None)
    (fp,) = layers.layers_with_role("footprints")
    (fl,) = layers.layers_with_role("flight_lines")
    names = sorted(os.path.splitext(os.path.basename(p))[0] for p in sim_small.strips)
    assert sorted(f["name"] for f in fp.getFeatures()) == names
    assert sorted(f["name"] for f in fl.getFeatures()) == names
    for f in fp.getFeatures():  # each footprint (hull of a subsample) holds its strip's points
        las = laspy.read(next(p for p in sim_small.strips if f["name"] in p))
        ring = Path([(v.x(), v.y()) for v in f.geometry().asPolygon()[0]])
        inside = ring.contains_points(np.column_stack([las.x, las.y])[::7], radius=1e-6)
        assert inside.mean() > 0.99
    for f in fl.getFeatures():  # each flight line runs over its own strip
        footprint = next(g.geometry() for g in fp.getFeatures() if g["name"] == f["name"])
        line = f.geometry()
        assert line.length() > 50
        assert footprint.intersection(line).length() > 0.6 * line.length()


@pytest.mark.slow
def test_the_task_calibrates_the_small_flight_and_shows_the_results(dock, sim_small, tmp_path):
    out = tmp_path / "calibration"
    dock.set_config(sim_setup(sim_small, out))
    task = dock.run_calibration()
    assert task is not None and not dock.runButton.isEnabled() and dock.cancelButton.isEnabled()
    seen = []
    task.progressChanged.connect(seen.append)
    wait_until(lambda: dock._task is None)
    assert dock.statusLabel.text() == "calibrate finished", dock.logText.toPlainText()
    assert dock.progressBar.value() == 100 and seen and max(seen) >= 90
    files = all_files(out)
    assert "calibration.json" in files and "report.pdf" in files and "planes.gpkg" in files
    assert sorted(f for f in files if f.startswith("corrected")) == sorted(
        os.path.join("corrected", os.path.basename(s)) for s in sim_small.strips)
    assert any(f.startswith("qc") and f.endswith(".tif") for f in files)
    assert not any(".stripcal-partial" in f for f in files)
    with open(out / "calibration.json", encoding="utf-8") as fh:
        cal = json.load(fh)
    # the table shows what calibration.json holds
    t = dock.resultsTable
    assert t.rowCount() == len(cal["parameters"])
    roll = cal["parameters"]["boresight_roll_effective_deg"]
    row = next(r for r in range(t.rowCount()) if t.item(r, 0).text() == "Effective bore-sight roll")
    assert t.item(row, 1).text() == f"{roll['value']:+.5f} °"
    assert "minus the scan-angle offset" in t.item(row, 0).toolTip()
    assert f"{cal['n_planes']} planes" in dock.summaryLabel.text()
    # the result layers
    rasters = dock.load_qc_layers()
    assert rasters and all(isinstance(r.renderer(), QgsSingleBandPseudoColorRenderer) for r in rasters)
    by_pair = {}
    for r in rasters:  # each pair's before and after on one symmetric ramp
        by_pair.setdefault(r.name().split(" ", 2)[2], set()).add(
            (r.renderer().classificationMin(), r.renderer().classificationMax()))
    assert len(by_pair) == len(rasters) // 2
    assert all(len(lims) == 1 and sum(next(iter(lims))) == 0.0 for lims in by_pair.values())
    planes = dock.load_planes_layer()
    assert isinstance(planes.renderer(), QgsGraduatedSymbolRenderer)
    assert planes.featureCount() == cal["n_planes"]


@pytest.mark.slow
def test_cancel_stops_the_run_and_leaves_no_partial_output(dock, sim_small, tmp_path, qgis_iface):
    out = tmp_path / "cancelled"
    dock.set_config(sim_setup(sim_small, out))
    task = dock.run_calibration()
    stages = []

    def cancel_in_correction(value):  # once the corrected strips are being written
        stages.append(value)
        if value >= 56 and dock._task is not None and not task.isCanceled():
            dock.cancel()

    task.progressChanged.connect(cancel_in_correction)
    wait_until(lambda: dock._task is None)
    assert dock.statusLabel.text() == "calibrate cancelled"
    assert max(stages) < 100
    warnings = qgis_iface.messageBar().get_messages(Qgis.Warning)
    assert any("cancelled" in w for w in warnings)
    assert not out.exists() or all_files(out) == []
    assert dock.runButton.isEnabled() and dock.progressBar.value() == 0
