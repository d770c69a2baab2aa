"""End to end through the CLI: calibrate, apply, qc on the simulator's small data set."""

import json
import os
import shutil
import subprocess

import laspy
import numpy as np
import pytest

from plugin import cli
from tests.conftest import sha256

#: with the scan-angle offset held (the default) the roll is the effective roll, named so
TRUTH_KEYS = ("boresight_roll_effective_deg", "boresight_pitch_deg", "boresight_heading_deg", "range_bias_m")


@pytest.fixture(scope="module")
def calibrated(sim_small, tmp_path_factory):
    """calibrate run once on the small data set, exactly as the contract command line says."""
    out = tmp_path_factory.mktemp("cal") / "out"
    before = {p: sha256(p) for p in sim_small.strips + [sim_small.trajectory]}
    truth = json.load(open(sim_small.truth))
    argv = ["calibrate", "--quiet", "--strips", *sim_small.strips, "--trajectory", sim_small.trajectory,
            "--lever-arm", *map(str, truth["lever_arm_m"]), "--out", str(out), "--config", sim_small.config]
    code = cli.main(argv)
    assert code == 0
    return {"out": out, "before": before, "truth": truth, "sim": sim_small,
            "cal": json.load(open(out / "calibration.json"))}


def test_calibrate_writes_a_calibration_json_that_its_own_schema_accepts(calibrated):
    from plugin.workflow.calibration_file import FORMAT_VERSION, read_calibration

    notes = []
    doc = read_calibration(str(calibrated["out"] / "calibration.json"), notes)
    assert calibrated["cal"]["format_version"] == FORMAT_VERSION and notes == []
    assert doc["sensor_estimated"] == calibrated["cal"]["sensor_estimated"]
    assert not [w for w in calibrated["cal"]["warnings"] if "apply will refuse" in w]


def test_calibration_json_contract(calibrated):
    cal = calibrated["cal"]
    for key in ("sigma0", "n_planes", "n_points", "converged"):
        assert key in cal
    assert cal["converged"] is True and cal["n_planes"] >= 20 and cal["n_points"] > 5000
    params = cal["parameters"]
    for key in TRUTH_KEYS + ("scan_angle_bias_deg",):
        assert key in params
    for key, p in params.items():
        if p["fixed"]:
            assert p["sigma"] is None and p["reason"], key
        else:
            assert np.isfinite(p["sigma"]) and p["sigma"] > 0, key
    # the roll / scan-angle degeneracy is said, not hidden
    sab = params["scan_angle_bias_deg"]
    assert sab["fixed"] and sab["reason"]
    assert {f["path"] for f in cal["inputs"]["files"]} >= {os.path.abspath(s) for s in calibrated["sim"].strips}
    assert all(len(f["sha256"]) == 64 for f in cal["inputs"]["files"])
    assert cal["versions"]["laspy"] and cal["versions"]["gdal"]


def test_calibration_recovers_the_truth(calibrated):
    cal, truth = calibrated["cal"], calibrated["truth"]["true"]
    p = cal["parameters"]
    # roll and scan-angle offset are one degree of freedom: the determinable combination
    combos = {
        "boresight_roll_effective_deg": (p["boresight_roll_effective_deg"]["value"] - p["scan_angle_bias_deg"]["value"],
                                         truth["boresight_roll_deg"] - truth["scan_angle_bias_deg"]),
        "boresight_pitch_deg": (p["boresight_pitch_deg"]["value"], truth["boresight_pitch_deg"]),
        "boresight_heading_deg": (p["boresight_heading_deg"]["value"], truth["boresight_heading_deg"]),
        "range_bias_m": (p["range_bias_m"]["value"], truth["range_bias_m"]),
    }
    for key, (est, true) in combos.items():
        sigma = p[key]["sigma"]
        err = est - true
        print(f"{key}: estimate {est:+.5f} truth {true:+.5f} error {err:+.5f} ({abs(err) / sigma:.1f} sigma)")
        assert abs(err) <= 3 * sigma, key
        if key.endswith("_deg"):
            assert abs(err) <= 0.003, key
    # the small set's range-bias sigma is ~0.01 m by its geometry: bound it by 3 sigma there
    # and by 0.015 m; the demo (medium) set shows the 0.01 m bound
    assert abs(combos["range_bias_m"][0] - combos["range_bias_m"][1]) <= 0.015
    assert 0.8 < cal["sigma0"] < 1.25


def test_corrected_strips_meet_the_truth(calibrated):
    sim = calibrated["sim"]
    tp = np.load(sim.truth_points)
    rms_in, rms_out = [], []
    for src in sim.strips:
        name = os.path.basename(src)
        key = os.path.splitext(name)[0]
        a = laspy.read(src)
        b = laspy.read(calibrated["out"] / "corrected" / name)
        true = np.column_stack([tp[f"{key}_x"], tp[f"{key}_y"], tp[f"{key}_z"]])
        rms_in.append(np.sqrt(np.mean(np.sum((np.column_stack([a.x, a.y, a.z]) - true) ** 2, axis=1))))
        rms_out.append(np.sqrt(np.mean(np.sum((np.column_stack([b.x, b.y, b.z]) - true) ** 2, axis=1))))
    print(f"3D RMS to the true points: input {np.mean(rms_in):.3f} m, corrected {np.mean(rms_out):.3f} m")
    assert np.mean(rms_in) > 0.3
    # what is left is the range noise (2.5 cm) and the simulated trajectory errors (1.5-2 cm)
    assert np.mean(rms_out) < 0.06


def _same_dimensions(src, dst):
    a, b = laspy.read(src), laspy.read(dst)
    assert a.header.point_count == b.header.point_count
    assert a.header.version == b.header.version and a.header.point_format.id == b.header.point_format.id
    for dim in a.point_format.dimension_names:
        if dim in ("X", "Y", "Z"):
            continue
        assert np.array_equal(np.asarray(a[dim]), np.asarray(b[dim])), dim
    assert [v.record_id for v in a.header.vlrs] == [v.record_id for v in b.header.vlrs]
    assert a.header.scales.tolist() == b.header.scales.tolist()
    return a, b


def test_corrected_files_keep_every_other_dimension(calibrated):
    for src in calibrated["sim"].strips:
        a, b = _same_dimensions(src, calibrated["out"] / "corrected" / os.path.basename(src))
        assert not np.array_equal(np.asarray(a.X), np.asarray(b.X))
        assert np.isclose(b.header.maxs[2], np.max(b.z), atol=1e-3)


def test_outputs_written_and_inputs_untouched(calibrated):
    out = calibrated["out"]
    assert (out / "report.pdf").stat().st_size > 50_000
    assert open(out / "report.pdf", "rb").read(5) == b"%PDF-"
    qc = sorted(os.listdir(out / "qc"))
    assert any(f.startswith("dz_before_") for f in qc) and any(f.startswith("dz_after_") for f in qc)
    assert not [p for p in os.listdir(out) if p.startswith(".stripcal-partial")]
    for q in calibrated["cal"]["qc"]:
        assert abs(q["stats_after"]["mean_m"]) < abs(q["stats_before"]["mean_m"]) + 0.01
        assert q["stats_after"]["rms_m"] < q["stats_before"]["rms_m"]
    from osgeo import ogr

    ds = ogr.Open(str(out / "planes.gpkg"))
    layer = ds.GetLayerByName("tie_planes")
    assert layer.GetFeatureCount() == calibrated["cal"]["n_planes"]
    names = {layer.GetLayerDefn().GetFieldDefn(i).GetName() for i in range(layer.GetLayerDefn().GetFieldCount())}
    assert {"plane_id", "n_points", "n_strips", "strips", "s1", "s2", "s3", "s4", "sigma0_m", "slope_deg",
            "aspect_deg", "source"} <= names
    for p, digest in calibrated["before"].items():
        assert sha256(p) == digest


def test_apply_to_las14_laz(calibrated, tmp_path):
    """The production step on other strips: a LAS 1.4 format 6 LAZ copy of one strip."""
    sim = calibrated["sim"]
    src = laspy.read(sim.strips[0])
    las14 = laspy.convert(src, point_format_id=6, file_version="1.4")
    indir = tmp_path / "project"
    indir.mkdir()
    laz = indir / "line_a.laz"
    las14.write(str(laz))
    out = tmp_path / "applied"
    code = cli.main(["apply", "--quiet", "--calibration", str(calibrated["out"] / "calibration.json"),
                     "--strips", str(laz), "--trajectory", sim.trajectory, "--out", str(out),
                     "--config", sim.config])
    assert code == 0
    dst = out / "corrected" / "line_a.laz"
    a, b = _same_dimensions(str(laz), str(dst))
    assert b.header.version.minor == 4 and b.header.point_format.id == 6
    # the same correction as apply gives the LAS 1.2 original (within the 1 mm quantisation);
    # calibrate's own corrected strips differ by the flight's estimated strip offsets
    out12 = tmp_path / "applied12"
    assert cli.main(["apply", "--quiet", "--calibration", str(calibrated["out"] / "calibration.json"),
                     "--strips", sim.strips[0], "--trajectory", sim.trajectory, "--out", str(out12),
                     "--config", sim.config]) == 0
    ref = laspy.read(out12 / "corrected" / os.path.basename(sim.strips[0]))
    assert np.max(np.abs(np.asarray(b.x) - np.asarray(ref.x))) < 0.0015
    assert np.max(np.abs(np.asarray(b.z) - np.asarray(ref.z))) < 0.0015
    cal_ref = laspy.read(calibrated["out"] / "corrected" / os.path.basename(sim.strips[0]))
    assert np.max(np.abs(np.asarray(ref.z) - np.asarray(cal_ref.z))) < 0.1


def test_qc_command_without_trajectory(sim_small, tmp_path, capsys):
    out = tmp_path / "qc"
    code = cli.main(["qc", "--quiet", "--strips", *sim_small.strips[:2], "--out", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "strip_01 / strip_02" in printed and "rms" in printed.lower()
    tifs = os.listdir(out / "qc")
    assert tifs and all(t.endswith(".tif") for t in tifs)


def test_second_run_needs_overwrite(calibrated, capsys):
    sim = calibrated["sim"]
    code = cli.main(["qc", "--quiet", "--strips", *sim.strips[:2], "--out", str(calibrated["out"])])
    assert code == 2
    assert "already holds" in capsys.readouterr().err


def test_existing_results_are_refused_before_the_work(calibrated, capsys, monkeypatch):
    """calibrate and apply into a folder that holds their results: refused before any strip is read."""
    from plugin.core.io import las

    def never(*a, **k):
        raise AssertionError("the strips were read before the output folder was checked")

    sim = calibrated["sim"]
    out = str(calibrated["out"])
    monkeypatch.setattr(las, "read_strips", never)
    monkeypatch.setattr(las, "read_time_ranges", never)
    code = cli.main(["calibrate", "--quiet", "--strips", *sim.strips, "--trajectory", sim.trajectory, "--out", out])
    assert code == 2
    assert "already holds calibration.json" in capsys.readouterr().err


def test_apply_refuses_existing_corrected_files_before_correcting(calibrated, capsys, monkeypatch, tmp_path):
    import shutil

    from plugin.core.correction import engine

    def never(*a, **k):
        raise AssertionError("a strip was corrected before the output folder was checked")

    sim = calibrated["sim"]
    monkeypatch.setattr(engine, "correct_strip", never)
    cal = shutil.copy(calibrated["out"] / "calibration.json", tmp_path / "calibration.json")
    code = cli.main(["apply", "--quiet", "--calibration", str(cal),
                     "--strips", *sim.strips, "--trajectory", sim.trajectory, "--out", str(calibrated["out"])])
    assert code == 2
    err = capsys.readouterr().err
    assert "already holds corrected/" in err and "--overwrite" in err


def test_planes_and_calibrate_read_one_control_file_the_same_way(sim_small, tmp_path, capsys):
    """One control-plane file, one reading: an entry marked "fixed": true (without sigmas) stays
    fixed under control_mode "weighted" for `planes` without a trajectory, `planes` with one and
    the calibration's plane stage; a weighted entry keeps its sigmas in all three."""
    from plugin.core.config import load_config
    from plugin.core.geo.crs import CrsTransformer
    from plugin.core.geo.frames import LocalFrame
    from plugin.workflow import stages
    from plugin.workflow.inputs import load_inputs

    truth = json.load(open(sim_small.truth))
    f = truth["frame"]
    lf = LocalFrame(np.radians(f["lat0_deg"]), np.radians(f["lon0_deg"]), f["h0_m"])
    utm = CrsTransformer("EPSG:32632")

    def footprint(plane):   # the roof's outline in the strips' CRS
        e, n, _h = utm.from_ecef(lf.to_ecef(np.asarray(plane["polygon_l"], float)))
        return np.column_stack([e, n]).tolist()

    roofs = [p for p in truth["planes"] if p["kind"] == "roof" and p["slope_deg"] > 10][:2]
    entries = [{"id": "surveyed A", "normal": roofs[0]["normal"], "d": roofs[0]["d"], "fixed": True,
                "footprint": footprint(roofs[0])},
               {"id": "surveyed B", "normal": roofs[1]["normal"], "d": roofs[1]["d"],
                "sigma_angle_deg": 0.02, "sigma_d_m": 0.01, "footprint": footprint(roofs[1])}]
    (tmp_path / "in").mkdir()
    path = tmp_path / "in" / "control.json"
    path.write_text(json.dumps({"frame": {"lat_deg": f["lat0_deg"], "lon_deg": f["lon0_deg"], "h_m": f["h0_m"]},
                                "planes": entries}))
    cfg = load_config(sim_small.config, planes={"control": str(path)})
    assert cfg["planes"]["control_mode"] == "weighted"
    inputs = load_inputs(cfg)
    frame = stages.strips_frame(inputs.strips, inputs.crs)
    obs = stages.reconstruct_all(cfg, inputs, frame)

    def control(found):
        return {p.name: (p.control["fixed"], round(p.control["sigma_angle"], 12), round(p.control["sigma_d"], 12),
                         sorted(p.members)) for p in found if p.source == "control"}

    with_traj = control(stages.find_planes(cfg, inputs, obs, frame))
    without = control(stages.find_planes(cfg, inputs, None, stages.strips_frame(inputs.strips, inputs.crs)))
    assert set(with_traj) == set(without) == {"surveyed A", "surveyed B"}
    for name in with_traj:
        assert with_traj[name][:3] == without[name][:3], name
        assert len(with_traj[name][3]) >= 2, name
    assert with_traj["surveyed A"][0] is True and with_traj["surveyed B"][0] is False
    assert with_traj["surveyed B"][1] == pytest.approx(np.radians(0.02))
    # the calibration accepts the same file (it used to refuse the fixed entry without sigmas)
    out = tmp_path / "cal"
    code = cli.main(["calibrate", "--quiet", "--config", sim_small.config, "--control", str(path), "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    planes = json.load(open(out / "calibration.json"))["adjustment"]["planes"]
    kinds = [p["kind"] for p in planes]
    assert kinds.count("fixed control") == 1 and kinds.count("weighted control") == 1
    # the weighted one is checked where its points are (its entry gave no surveyed points)
    check = next(p["control"] for p in planes if p["kind"] == "weighted control")
    assert abs(check["offset_m"]) < 0.05 and check["offset_sigmas"] == pytest.approx(check["offset_m"] / 0.01)
    assert all(p["control"] is None for p in planes if p["kind"] != "weighted control")
    if shutil.which("pdftotext"):
        text = subprocess.run(["pdftotext", "-layout", str(out / "report.pdf"), "-"], capture_output=True,
                              text=True).stdout
        assert "Control planes" in text and "surveyed B" in text and "offset (cm)" in text


class _Recorder:
    """A progress sink that keeps every (fraction, message)."""

    def __init__(self):
        from plugin.core.progress import Progress

        outer = self
        self.seen = []

        class Sink(Progress):
            def report(self, fraction, message):
                outer.seen.append((fraction, message))

        self.progress = Sink()


def test_calibrate_progress_follows_the_stages_time_shares(sim_small, tmp_path):
    """Each stage's messages fall in its span of the bar (STAGE_SHARES: the stages' shares of the
    time on the 8 x 20 M block), in the order the data flow, so that the time left holds."""
    from plugin.workflow import pipeline
    from plugin.workflow.commands.calibrate import STAGE_SHARES, stage_spans

    truth = json.load(open(sim_small.truth))
    cfg = json.load(open(sim_small.config))
    cfg.update(command="calibrate", out=str(tmp_path / "out"), lever_arm=truth["lever_arm_m"], strips=sim_small.strips,
               trajectory=sim_small.trajectory)
    rec = _Recorder()
    pipeline.run(cfg, rec.progress)
    assert abs(sum(STAGE_SHARES.values()) - 1.0) < 1e-9
    span = stage_spans()
    firsts = {}
    for stage, word in (("read", "reading the strips"), ("reconstruct", "reconstructing"), ("planes", "planes of the strips"),
                        ("adjust", "adjustment"), ("correct", "correcting"), ("qc", "overlap height differences"),
                        ("report", "report: page"), ("commit", "moving the results into place")):
        at = [f for f, m in rec.seen if word in m]
        assert at, f"no progress message of the {stage} stage"
        lo, hi = span[stage]
        assert lo - 1e-9 <= min(at) and max(at) <= hi + 1e-9, (stage, lo, hi, min(at), max(at))
        firsts[stage] = min(at)
    assert list(firsts.values()) == sorted(firsts.values())
    assert rec.seen[-1][0] == 1.0


def test_coordinates_given_back_and_read_again_change_nothing(calibrated, tmp_path, monkeypatch):
    """Strips that keep many points give their x, y, z back after the reconstruction and read
    them again for the adjustment's sample and the QC: the same calibration, QC and corrected
    files as holding them (forced here on the small flight)."""
    from plugin.workflow import stages

    released = []
    real = stages.reconstruct_all

    def reconstruct_all(cfg, inputs, frame, progress=None, release=False):
        out = real(cfg, inputs, frame, progress, release)
        released.append([s.x is None for s in inputs.strips])
        return out

    monkeypatch.setattr(stages, "RELEASE_MIN_POINTS", 0)
    monkeypatch.setattr(stages, "reconstruct_all", reconstruct_all)
    sim, truth = calibrated["sim"], calibrated["truth"]
    out = tmp_path / "out"
    argv = ["calibrate", "--quiet", "--strips", *sim.strips, "--trajectory", sim.trajectory,
            "--lever-arm", *map(str, truth["lever_arm_m"]), "--out", str(out), "--config", sim.config]
    assert cli.main(argv) == 0
    assert released and all(released[0]) and len(released[0]) == len(sim.strips)
    cal, ref = json.load(open(out / "calibration.json")), calibrated["cal"]
    assert cal["parameters"] == ref["parameters"] and cal["sigma0"] == ref["sigma0"]
    assert cal["qc"] == ref["qc"] and cal["n_points"] == ref["n_points"]
    for src in sim.strips:
        name = os.path.basename(src)
        assert sha256(out / "corrected" / name) == sha256(calibrated["out"] / "corrected" / name)
