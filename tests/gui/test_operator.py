"""What the operator meets (issue 18): drawn regions kept beside the data and found again
elsewhere, errors as one sentence in the dock's words, a status line that never keeps a stale
error, Defaults that keep the data, the report's count of rejected observations, the package
installer's pip call."""

import json
import os
import re
import shutil
import subprocess
import sys
import zipfile

import numpy as np
import pytest
from qgis.core import Qgis, QgsGeometry, QgsPointXY, QgsProject, QgsSettings
from qgis.PyQt.QtCore import QCoreApplication

from plugin.core.config import load_config
from plugin.core.errors import ConfigError, StripCalError

pytestmark = pytest.mark.qgis


def touch(path, data=b"x"):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(data)
    return str(path)


def flight(folder):
    """Strip and trajectory files an operator keeps in one folder (the dock only checks that
    they exist; nothing here is read)."""
    strips = [touch(os.path.join(folder, "flight", f"strip_0{k}.las")) for k in (1, 2)]
    return strips, touch(os.path.join(folder, "flight", "trajectory.out"))


def draw_square(dock, x0=500000.0, y0=5700000.0, side=40.0):
    from qgis.core import QgsCoordinateReferenceSystem

    dock.iface.mapCanvas().setDestinationCrs(QgsCoordinateReferenceSystem("EPSG:25832"))
    ring = [QgsPointXY(x0, y0), QgsPointXY(x0 + side, y0), QgsPointXY(x0 + side, y0 + side), QgsPointXY(x0, y0 + side)]
    dock.set_drawing(True)
    dock._region_drawn(QgsGeometry.fromPolygonXY([ring + ring[:1]]))
    dock.set_drawing(False)


# -- regions ----------------------------------------------------------------------------
def test_regions_go_beside_the_project_else_the_output_else_the_strips_never_into_them(tmp_path):
    from plugin.core.io.staging import check_output_folder
    from plugin.gui.regions import drawn_regions_file, is_drawn_regions_file

    project, out, strip = tmp_path / "p" / "calib.qgz", tmp_path / "res" / "run1", tmp_path / "data" / "las" / "a.las"
    assert drawn_regions_file(str(project), str(out), [str(strip)]) == str(tmp_path / "p" / "stripcal-regions" /
                                                                          "calib-regions.gpkg")
    assert drawn_regions_file("", str(out) + os.sep, [str(strip)]) == str(tmp_path / "res" / "stripcal-regions" /
                                                                          "run1-regions.gpkg")
    assert drawn_regions_file("", "", [str(strip)]) == str(tmp_path / "data" / "stripcal-regions" / "las-regions.gpkg")
    assert drawn_regions_file("", "", []) is None
    for path in (drawn_regions_file("", str(out)), drawn_regions_file("", "", [str(strip)])):
        assert is_drawn_regions_file(path)
        check_output_folder(str(out), [str(strip), path])  # the output folder stays acceptable
        assert not path.startswith(str(out) + os.sep) and not os.path.dirname(path) == os.path.dirname(str(strip))
    assert not is_drawn_regions_file(str(tmp_path / "mine" / "roofs.gpkg"))


def test_a_saved_setup_finds_its_drawn_regions_in_another_folder_and_profile(dock, tmp_path, qgis_iface):
    from plugin.gui.dock import StripCalDock

    site = tmp_path / "site"
    strips, traj = flight(site)
    dock.set_config({"strips": strips, "trajectory": traj, "out": str(site / "run1")})
    draw_square(dock)  # Draw ticks the candidate regions
    assert dock.regions_layer().featureCount() == 1
    setup = site / "setup.json"
    dock.save_setup(str(setup))
    saved = json.loads(setup.read_text())
    assert saved["planes"]["regions"] == os.path.join("stripcal-regions", "run1-regions.gpkg")
    assert saved["strips"] == [os.path.join("flight", "strip_01.las"), os.path.join("flight", "strip_02.las")]
    assert saved["out"] == "run1"
    assert not os.path.exists(site / "run1")  # drawing wrote nothing into the output folder

    # a colleague copies the folder; a dock of another profile (no settings) loads the set-up
    QgsProject.instance().clear()
    copy = tmp_path / "colleague"
    shutil.copytree(site, copy)
    QgsSettings().remove("StripCal")
    other = StripCalDock(qgis_iface)
    try:
        other.load_setup(str(copy / "setup.json"))
        layer = other.regions_layer()
        assert layer is not None and layer.featureCount() == 1
        assert layer.source().startswith(str(copy / "stripcal-regions" / "run1-regions.gpkg"))
        assert other.regionsCountLabel.text() == "1 region" and other.drawnRadio.isChecked()
        cfg = other.prepare(other.config())
        assert cfg["planes"]["regions"] == str(copy / "stripcal-regions" / "run1-regions.gpkg")
        assert cfg["strips"][0] == str(copy / "flight" / "strip_01.las") and cfg["out"] == str(copy / "run1")
        other.refresh_status()
        assert other.statusLabel.text().startswith("Ready: 2 strips")
    finally:
        other.cleanup()
        other.deleteLater()


def test_a_setup_naming_missing_regions_says_so_and_still_previews(dock, tmp_path, qgis_iface):
    strips, traj = flight(tmp_path)
    setup = tmp_path / "setup.json"
    setup.write_text(json.dumps({"strips": strips, "trajectory": traj, "out": str(tmp_path / "out"),
                                 "planes": {"source": "regions",
                                            "regions": "/home/someone/.local/share/QGIS/QGIS3/profiles/default/"
                                                       "stripcal/regions/regions-20261201.gpkg"}}))
    dock.load_setup(str(setup))
    assert dock.regionsCountLabel.text() == "file missing"
    assert "does not exist" in dock.regionsCountLabel.toolTip()
    dock.refresh_status()
    assert "regions-20261201.gpkg, which does not exist" in dock.statusLabel.text()
    assert "Planes tab" in dock.statusLabel.text()
    assert dock.config("check")["strips"] == strips  # the footprints preview is not blocked by it
    assert dock.run_calibration() is None
    (msg,) = qgis_iface.messageBar().get_messages(Qgis.Critical)
    assert "does not exist" in msg and "--" not in msg


def test_the_project_stores_the_setup_with_paths_relative_to_it(dock, tmp_path):
    from plugin.gui.settings import PROJECT_KEY, PROJECT_SCOPE

    strips, traj = flight(tmp_path / "proj")
    dock.set_config({"strips": strips, "trajectory": traj, "out": str(tmp_path / "proj" / "out")})
    project = QgsProject.instance()
    project.writeProject.connect(dock.store_in_project)  # as the plugin connects them
    project.readProject.connect(dock.load_from_project)
    path = str(tmp_path / "proj" / "calib.qgz")
    assert project.write(path)
    text, ok = project.readEntry(PROJECT_SCOPE, PROJECT_KEY, "")
    stored = json.loads(text)
    assert ok and stored["strips"][0] == "./flight/strip_01.las" and stored["out"] == "./out"
    moved = tmp_path / "moved"
    shutil.copytree(tmp_path / "proj", moved)
    dock.set_config(load_config({}))
    project.clear()
    assert project.read(str(moved / "calib.qgz"))
    QCoreApplication.processEvents()
    assert dock.config()["strips"][0] == str(moved / "flight" / "strip_01.las")
    assert dock.config()["out"] == str(moved / "out")
    project.writeProject.disconnect(dock.store_in_project)
    project.readProject.disconnect(dock.load_from_project)


# -- error texts ------------------------------------------------------------------------
def user_errors(tmp_path):
    """Errors an operator causes, raised by the real code that raises them."""
    from plugin.core.geo.crs import CrsTransformer
    from plugin.core.io.staging import OutputStaging
    from plugin.core.io.timesystem import gps_week_from_date
    from plugin.core.io.trajectory import read_trajectory
    from plugin.workflow.inputs import require

    out = tmp_path / "out"
    touch(out / "calibration.json")
    sbet = touch(tmp_path / "t.out", np.arange(17 * 50, dtype=float).tobytes())
    calls = [
        lambda: OutputStaging(str(out), overwrite=False).refuse_existing(["calibration.json"]),
        lambda: read_trajectory(sbet, fmt="ascii"),
        lambda: read_trajectory(sbet, fmt="ascii", columns={"time": 0, "lat": 1}),
        lambda: CrsTransformer(None),
        lambda: gps_week_from_date(1975, 10),
        lambda: require(load_config({}), "strips"),
        lambda: load_config({"gps_week": "next"}),
        lambda: load_config({"planes": {"min_points": 1}}),
        lambda: load_config({"estimate": {"lever_x": {"prior": 0.0}}}),
        lambda: load_config(str(tmp_path / "nothing.json")),
    ]
    errors = []
    for call in calls:
        with pytest.raises(StripCalError) as info:
            call()
        errors.append(info.value)
    return errors


def test_user_errors_read_as_one_sentence_in_the_docks_words(dock, tmp_path):
    from plugin.gui.messages import operator_message

    texts = [operator_message(e, "calibrate", tab_of=dock.tab_of) for e in user_errors(tmp_path)]
    for msg in texts:
        t = msg.text
        assert not msg.bug and not msg.details
        assert not re.search(r"(?<![\w-])--[a-z]", t), t  # no command-line flags
        assert "config key" not in t and "Traceback" not in t and "{'" not in t and "--config" not in t, t
        assert t[0].isupper() and t.endswith(".") and "\n" not in t, t
    by_case = [m.text for m in texts]
    assert "tick “Replace earlier results” (Data tab) or choose another output folder" in by_case[0]
    assert "(overwrite: true)" not in by_case[0]
    assert "“Trajectory format” (Data tab) to Automatic or SBET" in by_case[1]
    assert "(“ASCII trajectory”: time,lat)" in by_case[2]
    assert "“CRS of the strips (overrides the files')” (Data tab), e.g. EPSG:XXXX" in by_case[3]
    assert "“GPS week” (Data tab)" in by_case[4]
    assert by_case[6].startswith("Calibration failed: “GPS week” (Data tab): expected a GPS week number")
    assert "“Plane acceptance: min. points” (Planes tab)" in by_case[7]
    assert "“Lever arm x” (Estimate tab)" in by_case[8]


def test_processing_names_its_parameters_not_flags(tmp_path):
    from plugin.gui.messages import processing_text

    texts = [processing_text(e) for e in user_errors(tmp_path)]
    assert "tick “Replace earlier results (OVERWRITE)” or choose another output folder" in texts[0]
    assert texts[6].startswith("GPS week (GPS_WEEK): ")
    for t in texts:
        assert not re.search(r"(?<![\w-])--[a-z]", t) and "config key" not in t, t


def test_a_bug_is_named_as_one_and_keeps_its_traceback_for_the_log_panel():
    from plugin.gui.messages import operator_message

    try:
        {}["missing"]
    except KeyError as exc:
        msg = operator_message(exc, "planes")
    assert msg.bug and "Traceback" in msg.details and "KeyError" in msg.text
    assert "Traceback" not in msg.text and msg.text.startswith("Detect planes failed: StripCal stopped")


# -- status line, Defaults, Log ---------------------------------------------------------
def test_the_status_line_follows_the_setup_and_drops_stale_errors(dock, tmp_path, qgis_iface):
    assert dock.statusLabel.text().startswith("Add the strips")
    assert dock.run_calibration() is None  # the missing strips: an error...
    assert "Add the strips" in dock.statusLabel.text() and "color" in dock.statusLabel.styleSheet()
    strips, traj = flight(tmp_path)
    dock.add_strips(strips)  # ... that is gone once the strips are there
    dock.refresh_status()
    assert dock.statusLabel.text().startswith("Choose the trajectory file") and not dock.statusLabel.styleSheet()

    dock.trajectoryFile.setFilePath(str(tmp_path / "no-such.out"))
    dock.refresh_status()
    assert "no-such.out does not exist" in dock.statusLabel.text()
    dock.error(ConfigError("trajectory", "an old failure"))  # a run's error stays ...
    dock.refresh_status()
    assert "an old failure" in dock.statusLabel.text()
    for change in (lambda: dock.reset_to_defaults(),  # ... until Defaults, a loaded set-up, a project
                   lambda: dock.set_config({"strips": strips, "trajectory": traj}),
                   lambda: dock.load_from_project()):
        dock.error(ConfigError("trajectory", "an old failure"))
        change()
        dock.refresh_status()
        assert "an old failure" not in dock.statusLabel.text()
    dock.set_config({"strips": strips, "trajectory": traj})
    dock.refresh_status()
    assert dock.statusLabel.text().startswith("Choose the output folder")
    dock.outFolder.setFilePath(str(tmp_path / "out"))
    dock.refresh_status()
    assert dock.statusLabel.text() == f"Ready: 2 strips, trajectory trajectory.out; results go to {tmp_path / 'out'}."
    touch(tmp_path / "out" / "report.pdf")
    dock.refresh_status()
    assert "already holds the results of an earlier run (report.pdf)" in dock.statusLabel.text()
    dock.overwriteCheck.setChecked(True)
    dock.refresh_status()
    assert dock.statusLabel.text().startswith("Ready")


def test_defaults_keep_the_data_and_the_installation_of_the_sensor(dock, tmp_path):
    strips, traj = flight(tmp_path)
    dock.set_config({"strips": strips, "trajectory": traj, "out": str(tmp_path / "out"), "crs": "EPSG:25832",
                     "lever_arm": [0.1, 0.2, -0.3], "mounting_deg": [0.0, 0.0, 180.0],
                     "sigmas": {"range_m": 0.05}, "strip_offsets": "z", "boresight_deg": [0.1, 0.0, 0.0]})
    assert dock.reset_to_defaults() is True
    cfg, default = dock.config(), load_config({})
    assert cfg["strips"] == strips and cfg["trajectory"] == traj and cfg["out"] == str(tmp_path / "out")
    assert cfg["crs"] == "EPSG:25832" and cfg["lever_arm"] == [0.1, 0.2, -0.3]
    assert cfg["mounting_deg"] == [0.0, 0.0, 180.0]
    assert cfg["sigmas"] == default["sigmas"] and cfg["strip_offsets"] == default["strip_offsets"]
    assert cfg["boresight_deg"] == default["boresight_deg"]
    grid = dock.anglesLayout  # the mounting and bore-sight spin boxes under roll / pitch / heading
    assert [grid.itemAtPosition(0, c).widget().text() for c in (1, 2, 3)] == ["roll", "pitch", "heading"]
    assert [grid.itemAtPosition(r, 0).widget().text() for r in (1, 2)] == ["Mounting", "Bore-sight"]
    assert [grid.itemAtPosition(1, c).widget() for c in (1, 2, 3)] == [dock.mountRollSpin, dock.mountPitchSpin,
                                                                      dock.mountHeadingSpin]
    assert grid.itemAtPosition(2, 3).widget() is dock.boreHeadingSpin


def test_the_log_tab_keeps_following_new_lines(dock):
    dock.show()
    dock.tabs.setCurrentWidget(dock.tabLog)
    for k in range(300):
        dock.log(f"line {k}")
    QCoreApplication.processEvents()
    bar = dock.logText.verticalScrollBar()
    assert bar.maximum() > 0 and bar.value() == bar.maximum()
    bar.setValue(0)  # scrolled up to read: stays there
    dock.log("one more")
    assert bar.value() == 0


def test_the_toolbar_button_shows_the_dock_open(qgis_iface, qgis_new_project):
    from plugin.gui.plugin import StripCalPlugin

    QgsSettings().remove("StripCal")
    p = StripCalPlugin(qgis_iface)
    p.initGui()
    try:
        assert p.dock_action.isChecked() == p.dock.isVisible()
        p.dock.show()
        assert p.dock.isVisible() == p.dock_action.isChecked()
        p.dock_action.setChecked(False)
        assert not p.dock.isVisible()
    finally:
        p.unload()


# -- the report's count -------------------------------------------------------------------
def test_the_report_counts_every_rejected_observation_not_only_the_listed(tmp_path):
    from plugin.core.report.context import Blunder, ReportContext
    from plugin.core.report.pages import _summary_rows, write_report

    listed = [Blunder(strip="strip_01", point=k, plane_id=3, w_statistic=9.0 - k / 100, residual_m=0.2)
              for k in range(200)]
    ctx = ReportContext(project="count", blunders=listed, n_rejected=378, n_strips=2, converged=True,
                        sigma0_aposteriori=1.0)
    assert dict(_summary_rows(ctx))["Rejected observations"] == "378"
    assert dict(_summary_rows(ReportContext(blunders=listed)))["Rejected observations"] == "200"
    pdf = tmp_path / "report.pdf"
    write_report(pdf, ctx)
    text = subprocess.run(["pdftotext", str(pdf), "-"], capture_output=True, text=True, check=True).stdout
    assert "378" in text and "378 observations were rejected; the 200 with the largest" in " ".join(text.split())


# -- the installer -----------------------------------------------------------------------
def test_the_installer_uses_pip_target_never_user_and_keeps_qgiss_numpy(tmp_path):
    from plugin.gui import installer

    folder = installer.packages_dir(str(tmp_path / "profile"))
    assert folder.endswith(os.path.join("stripcal", f"python{sys.version_info[0]}.{sys.version_info[1]}"))
    cmd = installer.pip_command("/usr/bin/python3", folder, ["laspy", "lazrs"])
    assert cmd[:4] == ["/usr/bin/python3", "-m", "pip", "install"]
    assert cmd[cmd.index("--target") + 1] == folder and "--user" not in cmd
    assert "--no-deps" in cmd and ":all:" in cmd  # never a second numpy, never a compiler
    assert cmd[-2:] == ["laspy>=2.4,<3", "lazrs>=0.5,<1"]
    import numpy

    scipy = installer.requirements(["scipy"])[0]  # a SciPy that runs with this numpy (1.24 here)
    if installer._version(numpy.__version__) < (1, 25, 2):
        assert scipy in ("scipy>=1.9,<1.12", "scipy>=1.10,<1.16")
    else:
        assert scipy == "scipy"
    python, has_pip = installer.find_python()
    assert python is not None and has_pip  # this very Python, found from sys.exec_prefix


def write_wheel(folder, name="stripcal_probe", version="1.0"):
    """A minimal pure-Python wheel (what pip installs from PyPI, made here: no network)."""
    dist = f"{name}-{version}.dist-info"
    path = os.path.join(folder, f"{name}-{version}-py3-none-any.whl")
    files = {f"{name}/__init__.py": "VALUE = 42\n",
             f"{dist}/METADATA": f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n",
             f"{dist}/WHEEL": "Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\nTag: py3-none-any\n"}
    files[f"{dist}/RECORD"] = "".join(f"{k},,\n" for k in files) + f"{dist}/RECORD,,\n"
    with zipfile.ZipFile(path, "w") as zf:
        for k, v in files.items():
            zf.writestr(k, v)
    return path


def test_the_installer_installs_into_its_folder_and_makes_it_importable(tmp_path, monkeypatch):
    from plugin.gui import installer

    wheels = tmp_path / "wheels"
    wheels.mkdir()
    write_wheel(str(wheels))
    monkeypatch.setenv("PIP_NO_INDEX", "1")
    monkeypatch.setenv("PIP_FIND_LINKS", str(wheels))
    monkeypatch.setattr(installer, "REQUIRED", (("stripcal_probe", "stripcal_probe"),))
    target = installer.packages_dir(str(tmp_path / "profile"))
    seen = []
    try:
        result = installer.install(["stripcal_probe"], target, on_line=lambda f, line: seen.append(f))
        assert result.ok, result.output
        assert result.installed == ["stripcal_probe 1.0"] and "Installed stripcal_probe 1.0" in result.message
        assert os.path.isdir(os.path.join(target, "stripcal_probe")) and target in sys.path
        import stripcal_probe

        assert stripcal_probe.VALUE == 42 and stripcal_probe.__file__.startswith(target)
        assert seen and seen == sorted(seen) and seen[-1] < 1.0
        assert installer.missing_packages() == []
        failed = installer.install(["stripcal_absent"], target)
        assert not failed.ok and "stripcal_absent" in failed.message and "Traceback" not in failed.message
    finally:
        sys.path[:] = [p for p in sys.path if p != target]
        sys.modules.pop("stripcal_probe", None)


def test_the_installer_adds_the_optional_packages_and_survives_their_absence(tmp_path, monkeypatch):
    from plugin.gui import installer

    wheels = tmp_path / "wheels"
    wheels.mkdir()
    write_wheel(str(wheels), "stripcal_needed")
    write_wheel(str(wheels), "stripcal_faster")
    monkeypatch.setenv("PIP_NO_INDEX", "1")
    monkeypatch.setenv("PIP_FIND_LINKS", str(wheels))
    monkeypatch.setattr(installer, "REQUIRED", (("stripcal_needed", "stripcal_needed"),))
    monkeypatch.setattr(installer, "OPTIONAL", (("stripcal_faster", "stripcal_faster"),))
    target = installer.packages_dir(str(tmp_path / "profile"))
    try:
        result = installer.install_with_optional(["stripcal_needed"], target)
        assert result.ok, result.output
        assert result.installed == ["stripcal_needed 1.0", "stripcal_faster 1.0"], result.installed
        assert installer.missing_packages(include_optional=True) == []
        # an optional package without a wheel for this platform: the required ones still land
        monkeypatch.setattr(installer, "OPTIONAL", (("stripcal_faster", "stripcal_faster"),
                                                    ("stripcal_nowheel", "stripcal_nowheel")))
        again = installer.install_with_optional(["stripcal_needed"], target)
        assert again.ok and "stripcal_nowheel could not be installed" in again.message, again.message
        assert "works without them" in again.message and "Traceback" not in again.message
    finally:
        sys.path[:] = [p for p in sys.path if p != target]
        for m in ("stripcal_needed", "stripcal_faster"):
            sys.modules.pop(m, None)


def test_the_plugin_puts_the_profiles_package_folder_on_the_path_at_start(qgis_iface):
    from qgis.core import QgsApplication

    from plugin.gui import installer
    from plugin.gui.plugin import StripCalPlugin

    folder = installer.packages_dir(QgsApplication.qgisSettingsDirPath())
    os.makedirs(folder, exist_ok=True)
    try:
        StripCalPlugin(qgis_iface)  # what classFactory builds: nothing of the GUI yet
        assert sys.path[0] == folder
    finally:
        sys.path[:] = [p for p in sys.path if p != folder]
        shutil.rmtree(os.path.dirname(folder), ignore_errors=True)
