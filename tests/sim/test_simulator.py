"""The simulator: files a vendor would write, an exact forward model, a scene that calibrates."""

import argparse
import datetime
import importlib
import json
import os

import laspy
import numpy as np
import pytest

from plugin.core.errors import Cancelled, ConfigError, OutputError
from plugin.core.geo.crs import CrsTransformer
from plugin.core.geo.ellipsoid import geodetic_to_ecef
from plugin.core.geo.rotations import r_n2e
from plugin.core.geo.sensor import forward_ecef, inverse_ecef
from plugin.core.progress import Progress, ensure
from plugin.core.sim.flight import DRIFT_RMS, NO_TRAJECTORY_ERRORS, flight_states
from plugin.core.sim.scene import _axes
from plugin.core.sim.simulator import PRESETS, existing_outputs, simulate
from plugin.workflow.commands._common import add_arguments, config_from_args

TINY = {"pulse_rate_hz": 2000.0, "n_buildings": 6}


def _strip_arrays(res):
    ct = CrsTransformer(res.truth_data["crs_wkt"])
    for k in range(len(res.strips)):
        yield k, res.points(k), ct


def _local(res, ct, x, y, z):
    return res.frame.from_ecef(ct.to_ecef(x, y, z))


# --- the files --------------------------------------------------------------------------------
def test_las_files_carry_crs_gps_time_and_vendor_coordinates(sim_small):
    from osgeo import osr

    truth = sim_small.truth_data
    assert len(sim_small.strips) >= 4
    total = 0
    for k, pts, _ in _strip_arrays(sim_small):
        line = truth["flight_lines"][k]
        las = laspy.read(sim_small.strips[k])
        h = las.header
        assert (h.version.major, h.version.minor, h.point_format.id) == (1, 2, 1)
        assert np.allclose(h.scales, 0.001)
        assert int(h.global_encoding.gps_time_type) == 0          # GPS seconds of week
        wkt = [v for v in h.vlrs if v.record_id == 2112][0].string
        srs = osr.SpatialReference()
        srs.ImportFromWkt(wkt)
        assert srs.GetAuthorityCode(None) == "32632"
        # creation date is the flight day of the GPS week in truth.json
        week, day = divmod((h.creation_date - datetime.date(1980, 1, 6)).days, 7)
        assert week == truth["gps_week"] == 2300
        assert day == int(line["t_start"] // 86400)
        n = len(las.points)
        total += n
        assert n == line["n_points"] == pts["time"].size
        assert 10_000 < n < 60_000
        assert np.array_equal(las.gps_time, pts["time"])
        assert np.all((las.gps_time >= line["t_start"]) & (las.gps_time < line["t_end"]))
        assert np.all(np.diff(las.gps_time) > 0)
        assert line["point_source_id"] == k + 1 and np.all(las.point_source_id == k + 1)
        assert np.array_equal(las.scan_angle_rank, np.round(np.degrees(pts["theta_measured"])).astype(int))
        assert np.abs(las.scan_angle_rank).max() <= 21
        # the stored coordinates are the vendor's, quantised to the 1 mm grid
        for axis in "xyz":
            assert np.abs(np.asarray(las[axis]) - pts[axis + "_las"]).max() <= 0.0005 + 1e-6
    assert total <= 200_000


def test_sbet_is_the_measured_trajectory_with_consistent_velocities(sim_small):
    truth = sim_small.truth_data
    size = os.path.getsize(sim_small.trajectory)
    assert size % 136 == 0
    rec = np.fromfile(sim_small.trajectory, dtype="<f8").reshape(-1, 17)
    assert size == 136 * rec.shape[0]
    t = rec[:, 0]
    assert np.all(np.diff(t) > 0)
    assert np.all(rec[:, 10] == 0.0)                                 # wander angle
    assert np.abs(rec[:, 9]).max() <= np.pi
    covered = 0
    for k, line in enumerate(truth["flight_lines"]):
        seg = (t >= line["sbet_t_start"]) & (t <= line["sbet_t_end"])
        r = rec[seg]
        covered += r.shape[0]
        assert r[0, 0] <= line["t_start"] - 4.9 and r[-1, 0] >= line["t_end"] + 4.9
        assert np.allclose(np.diff(r[:, 0]), 0.005, atol=1e-9, rtol=0)
        st = flight_states(truth, k, r[:, 0], measured=True)
        assert np.abs(r[:, 1] - st["lat"]).max() < 1e-14 and np.abs(r[:, 2] - st["lon"]).max() < 1e-14
        assert np.abs(r[:, 3] - st["h"]).max() < 1e-8
        for col, name in ((7, "roll"), (8, "pitch")):
            assert np.abs(r[:, col] - st[name]).max() < 1e-14
        assert np.abs(np.angle(np.exp(1j * (r[:, 9] - st["heading"])))).max() < 1e-12
        # velocities (north, east, down) are the derivative of the written positions
        pos = geodetic_to_ecef(r[:, 1], r[:, 2], r[:, 3])
        vel = np.einsum("nij,nj->ni", r_n2e(r[:, 1], r[:, 2]), r[:, 4:7])
        central = (pos[2:] - pos[:-2]) / (r[2:, 0] - r[:-2, 0])[:, None]
        assert np.abs(central - vel[1:-1]).max() < 1e-3
        assert 55.0 < np.median(np.linalg.norm(r[:, 4:6], axis=1)) < 65.0
        # the measured trajectory is the true one plus cm / milli-degree drifts
        true = flight_states(truth, k, r[:, 0])
        drift = np.linalg.norm(st["pos_ecef"] - true["pos_ecef"], axis=1)
        assert 0.001 < drift.max() < 0.15
        att = np.degrees(np.abs(st["roll"] - true["roll"]))
        assert 1e-5 < att.max() < 0.005
    assert covered == rec.shape[0]


def test_config_json_is_a_calibrate_setup(sim_small):
    from plugin.core.config import load_config

    truth = sim_small.truth_data
    cfg = load_config(sim_small.config)
    assert cfg["command"] == "calibrate"
    assert cfg["strips"] == [os.path.join(sim_small.out_dir, f) for f in truth["strips"]]
    assert all(os.path.isfile(s) for s in cfg["strips"]) and os.path.isfile(cfg["trajectory"])
    assert cfg["lever_arm"] == truth["lever_arm_m"] and cfg["mounting_deg"] == truth["mounting_deg"]
    assert cfg["boresight_deg"] == [0.0, 0.0, 0.0] and cfg["range_bias_m"] == 0.0
    assert cfg["sigmas"]["range_m"] == truth["noise"]["range_m"] == 0.025
    assert cfg["sigmas"]["scan_angle_deg"] == truth["noise"]["scan_angle_deg"] == 0.00067
    drift = json.load(open(sim_small.config))["sigmas"]
    assert {k: cfg["sigmas"][k] for k in drift} == drift
    par = truth["parameters"]
    assert drift["position_m"] == pytest.approx(DRIFT_RMS * par["trajectory_drift_m"])
    assert drift["attitude_deg"] == pytest.approx(DRIFT_RMS * par["trajectory_drift_deg"])
    assert drift["position_vertical_m"] > par["trajectory_height_offset_m"]
    assert not os.path.realpath(cfg["out"]).startswith(os.path.realpath(sim_small.out_dir) + os.sep)
    assert cfg["gps_week"] == truth["gps_week"] and cfg["time_system"] == "week_seconds"
    t = truth["true"]
    assert (t["boresight_roll_deg"], t["boresight_pitch_deg"], t["boresight_heading_deg"]) == (0.05, -0.08, 0.12)
    assert (t["range_bias_m"], t["scan_angle_bias_deg"]) == (0.06, 0.01)
    assert all(v == 0.0 for v in truth["apriori"].values())


# --- the model ---------------------------------------------------------------------------------
def test_true_observations_reproduce_the_true_points(sim_small):
    true = sim_small.sensor("true")
    d_rho, d_theta = [], []
    for k, pts, ct in _strip_arrays(sim_small):
        st = sim_small.states(k, pts["time"])
        p = forward_ecef(st["pos_ecef"], st["lat"], st["lon"], st["roll"], st["pitch"], st["heading"],
                         pts["rho_true"] - true.range_bias, pts["theta_true"] - true.scan_angle_bias, true)
        err = np.linalg.norm(p - ct.to_ecef(pts["x"], pts["y"], pts["z"]), axis=1)
        assert err.max() < 1e-6
        assert 480.0 < pts["rho_true"].min() and pts["rho_true"].max() < 1000.0
        assert np.abs(np.degrees(pts["theta_true"])).max() <= 20.0 + 1e-9
        d_rho.append(pts["rho_measured"] - (pts["rho_true"] - true.range_bias))
        d_theta.append(pts["theta_measured"] - (pts["theta_true"] - true.scan_angle_bias))
    d_rho, d_theta = np.concatenate(d_rho), np.degrees(np.concatenate(d_theta))
    assert abs(d_rho.std() - 0.025) < 0.001 and abs(d_rho.mean()) < 0.001
    assert abs(d_theta.std() - 0.00067) < 0.00003 and abs(d_theta.mean()) < 0.00002


def test_las_points_are_off_by_the_calibration_errors_only(sim_small):
    true, apriori = sim_small.sensor("true"), sim_small.sensor("apriori")
    for k, pts, ct in _strip_arrays(sim_small):
        stm = sim_small.states(k, pts["time"], measured=True)
        args = (stm["pos_ecef"], stm["lat"], stm["lon"], stm["roll"], stm["pitch"], stm["heading"])
        las = ct.to_ecef(pts["x_las"], pts["y_las"], pts["z_las"])
        vendor = forward_ecef(*args, pts["rho_measured"], pts["theta_measured"], apriori)
        assert np.abs(vendor - las).max() < 1e-6
        rho, theta, along = inverse_ecef(las, *args, apriori)
        assert np.abs(rho - pts["rho_measured"]).max() < 1e-6
        assert np.degrees(np.abs(theta - pts["theta_measured"])).max() < 1e-8
        assert np.abs(along).max() < 1e-6
        true_xyz = ct.to_ecef(pts["x"], pts["y"], pts["z"])
        off = np.linalg.norm(las - true_xyz, axis=1)
        assert 0.3 < np.median(off) < 2.5 and off.min() > 0.1           # decimetres and more
        # with the true sensor model only noise and the trajectory drift remain
        rest = np.linalg.norm(forward_ecef(*args, pts["rho_measured"], pts["theta_measured"], true) - true_xyz, axis=1)
        assert np.sqrt(np.mean(rest ** 2)) < 0.1


# --- the scene ---------------------------------------------------------------------------------
def test_scene_planes_hold_the_points_that_hit_them(sim_small):
    truth = sim_small.truth_data
    planes = {p["id"]: p for p in truth["planes"]}
    for p in truth["planes"]:
        n = np.array(p["normal"])
        assert abs(np.linalg.norm(n) - 1) < 1e-12 and n[2] >= 0
        poly = np.array(p["polygon_l"])
        assert np.abs(poly @ n + p["d"]).max() < 1e-9
        assert abs(p["slope_deg"] - np.degrees(np.arccos(n[2]))) < 1e-9
    ids = sorted(planes)
    assert ids == list(range(len(ids)))
    normal = np.array([planes[i]["normal"] for i in ids])
    offset = np.array([planes[i]["d"] for i in ids])
    is_terrain = np.array([planes[i]["kind"] == "terrain" for i in ids])
    hit = 0
    for _k, pts, ct in _strip_arrays(sim_small):
        loc = _local(sim_small, ct, pts["x"], pts["y"], pts["z"])
        pid = pts["plane_id"]
        on = pid >= 0
        hit += on.sum()
        assert np.abs(np.einsum("ij,ij->i", normal[pid[on]], loc[on]) + offset[pid[on]]).max() < 1e-6
        # a point given a sloped or flat face lies inside that face's footprint polygon
        for i in np.unique(pid[on]):
            if planes[i]["kind"] == "wall":
                continue
            poly = np.array(planes[i]["polygon_l"])[:, :2]
            q = loc[pid == i, :2]
            e = np.roll(poly, -1, axis=0) - poly
            cross = e[:, 0] * (q[:, None, 1] - poly[:, 1]) - e[:, 1] * (q[:, None, 0] - poly[:, 0])
            assert (np.all(cross >= -1e-6, axis=1) | np.all(cross <= 1e-6, axis=1)).all()
        # no ground is seen under a building: roofs and walls occlude it
        ground = ~on | is_terrain[np.maximum(pid, 0)]
        for b in truth["scene"]["buildings"]:
            u, v = _axes(b["azimuth_deg"])
            dxy = loc[ground, :2] - b["centre"]
            inside = (np.abs(dxy @ u) < b["length_m"] / 2 - 1e-3) & (np.abs(dxy @ v) < b["width_m"] / 2 - 1e-3)
            assert not inside.any()
    assert hit > 10_000


def test_sloped_roofs_of_many_orientations_lie_in_overlaps(sim_small):
    truth = sim_small.truth_data
    planes = {p["id"]: p for p in truth["planes"]}
    counts = {}
    for k, pts, _ in _strip_arrays(sim_small):
        ids, n = np.unique(pts["plane_id"][pts["plane_id"] >= 0], return_counts=True)
        for i, c in zip(ids, n):
            counts.setdefault(int(i), []).append(int(c))
    kinds = {p["kind"] for p in truth["planes"]}
    assert {"roof", "flat_roof", "wall", "terrain"} <= kinds
    roofs = {p["roof"] for p in truth["scene"]["buildings"]}
    assert roofs == {"gable", "hip", "flat"}
    tied = [i for i, c in counts.items() if planes[i]["kind"] == "roof" and sum(x >= 30 for x in c) >= 2]
    assert len(tied) >= 20
    assert sum(sum(x >= 30 for x in counts[i]) >= 4 for i in tied) >= 10        # seen by all four strips
    aspects = np.array([planes[i]["aspect_deg"] for i in tied])
    assert len(np.unique((aspects // 45).astype(int))) >= 7                      # octants of the compass
    slopes = np.array([planes[i]["slope_deg"] for i in tied])
    assert slopes.min() < 25 and slopes.max() > 35 and (slopes >= 14.999).all() and (slopes <= 45.001).all()
    terrain = [i for i, c in counts.items() if planes[i]["kind"] == "terrain" and sum(x >= 30 for x in c) >= 2]
    assert len(terrain) >= 1 and all(0.5 < planes[i]["slope_deg"] < 13 for i in terrain)


def test_flight_geometry(sim_small):
    lines = sim_small.truth_data["flight_lines"]
    az = [ln["azimuth_deg"] for ln in lines]
    alt = [ln["altitude_l_m"] for ln in lines]
    pairs = [(i, j) for i in range(len(lines)) for j in range(i + 1, len(lines))
             if abs((az[i] - az[j]) % 360 - 180) < 1e-9 and alt[i] == alt[j]]
    assert pairs                                                        # two opposite lines
    assert len(set(alt)) >= 2                                           # another altitude
    assert any(abs((a - az[0]) % 180 - 90) < 1e-9 for a in az)          # a cross line
    assert all(500 <= a <= 1000 for a in alt)
    for ln in lines:
        e0, n0, _ = ln["start_utm"]
        e1, n1, _ = ln["end_utm"]
        assert 400_000 < e0 < 500_000 and 5_200_000 < n0 < 5_300_000     # UTM 32N at 47.4 N, 8.5 E
        assert abs(np.hypot(e1 - e0, n1 - n0) - ln["length_m"]) < 0.5


# --- presets, seeds, cancel, command ------------------------------------------------------------
def _same(a, b, path=""):
    """JSON trees equal, floats to 1e-12 relative (numpy's stacked matmul may differ in the last bit)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{path}[{i}]")
    elif isinstance(a, float):
        assert a == pytest.approx(b, rel=1e-12, abs=1e-9), path
    else:
        assert a == b, path


def test_deterministic_with_the_seed(tmp_path):
    a = simulate(str(tmp_path / "a"), preset="small", seed=5, overrides=TINY)
    b = simulate(str(tmp_path / "b"), preset="small", seed=5, overrides=TINY)
    c = simulate(str(tmp_path / "c"), preset="small", seed=6, overrides=TINY)
    _same(a.truth_data, b.truth_data)
    ca, cb = (json.load(open(r.config)) for r in (a, b))
    assert ca.pop("out") == "../a_calibration" and cb.pop("out") == "../b_calibration" and ca == cb
    for fa, fb in zip(a.strips, b.strips):
        la, lb = laspy.read(fa), laspy.read(fb)
        for dim in la.point_format.dimension_names:
            if dim in "XYZ":      # a last-bit difference may flip a rounding to the 1 mm grid
                d = np.abs(la[dim].astype(np.int64) - lb[dim])
                assert d.max() <= 1 and np.count_nonzero(d) <= 5
            else:
                assert np.array_equal(la[dim], lb[dim]), dim
    ra = np.fromfile(a.trajectory, dtype="<f8").reshape(-1, 17)
    rb = np.fromfile(b.trajectory, dtype="<f8").reshape(-1, 17)
    assert np.array_equal(ra[:, 0], rb[:, 0]) and np.allclose(ra, rb, rtol=0, atol=1e-8)
    with np.load(a.truth_points) as za, np.load(b.truth_points) as zb:
        assert za.files == zb.files
        for k in za.files:
            assert np.allclose(za[k], zb[k], rtol=0, atol=1e-8), k
    assert a.truth_data["planes"] != c.truth_data["planes"]
    with np.load(c.truth_points) as zc, np.load(a.truth_points) as za:
        assert not np.allclose(za["strip_01_rho_measured"], zc["strip_01_rho_measured"], atol=1e-3)
    assert a.truth_data["flight_lines"][0]["n_pulses"] == 2000 * 210 // 60


def test_flat_preset_has_no_slopes(tmp_path):
    res = simulate(str(tmp_path / "flat"), preset="flat", seed=2, overrides=TINY)
    truth = res.truth_data
    assert truth["planes"] and all(p["slope_deg"] == 0.0 for p in truth["planes"])
    assert {p["kind"] for p in truth["planes"]} == {"terrain", "flat_roof"}
    assert {b["roof"] for b in truth["scene"]["buildings"]} == {"flat"}
    planes = {p["id"]: p for p in truth["planes"]}
    for _k, pts, ct in _strip_arrays(res):
        assert (pts["plane_id"] >= 0).all()                      # every point on a horizontal plane
        z = _local(res, ct, pts["x"], pts["y"], pts["z"])[:, 2]
        assert np.abs(z + np.array([planes[i]["d"] for i in pts["plane_id"]])).max() < 1e-6
        assert (pts["plane_id"] > 0).sum() > 100                 # roofs are hit


def test_without_trajectory_errors_the_sbet_is_the_truth(tmp_path):
    res = simulate(str(tmp_path / "exact"), preset="small", seed=3,
                       overrides=dict(TINY, **NO_TRAJECTORY_ERRORS))
    true = res.sensor("true")
    rec = np.fromfile(res.trajectory, dtype="<f8").reshape(-1, 17)
    for k, pts, ct in _strip_arrays(res):
        line = res.truth_data["flight_lines"][k]
        r = rec[(rec[:, 0] >= line["sbet_t_start"]) & (rec[:, 0] <= line["sbet_t_end"])]
        st = res.states(k, r[:, 0])
        assert np.abs(r[:, 7] - st["roll"]).max() < 1e-14 and np.abs(r[:, 3] - st["h"]).max() < 1e-8
        stm = res.states(k, pts["time"], measured=True)
        p = forward_ecef(stm["pos_ecef"], stm["lat"], stm["lon"], stm["roll"], stm["pitch"], stm["heading"],
                         pts["rho_measured"], pts["theta_measured"], true)
        d = p - ct.to_ecef(pts["x"], pts["y"], pts["z"])
        assert 0.02 < np.sqrt(np.mean(np.sum(d * d, axis=1))) < 0.03           # the range noise only


class _CancelAfter(Progress):
    def __init__(self, n):
        super().__init__()
        self.n = n
        self.updates = []

    def report(self, fraction, message):
        self.updates.append(fraction)

    def is_canceled(self):
        return len(self.updates) >= self.n


def test_cancel_leaves_no_partial_outputs(tmp_path):
    out = tmp_path / "c"
    prog = _CancelAfter(20)
    with pytest.raises(Cancelled):
        simulate(str(out), preset="small", seed=0, progress=prog, overrides=TINY)
    assert existing_outputs(str(out)) == []
    assert len(prog.updates) == 20 and prog.updates == sorted(prog.updates)


def test_bad_preset_and_override_name_the_key(tmp_path):
    with pytest.raises(ConfigError, match="preset.*'huge'"):
        simulate(str(tmp_path), preset="huge")
    with pytest.raises(ConfigError, match="overrides.pulse_rate"):
        simulate(str(tmp_path), overrides={"pulse_rate": 1})


def test_simulate_command(tmp_path, monkeypatch):
    from plugin.core.config import load_config
    from plugin.workflow.commands import simulate as cmd

    p = argparse.ArgumentParser()
    add_arguments(cmd, p)
    out = str(tmp_path / "s")
    args = p.parse_args(["--out", out, "--seed", "4", "--preset", "small"])
    over = config_from_args(cmd, args)
    assert over == {"out": out, "seed": 4, "preset": "small"}
    cfg = load_config(None, command="simulate", **over)
    monkeypatch.setitem(PRESETS, "small", dict(PRESETS["small"], **TINY))
    res = cmd.run(cfg, ensure(None))
    assert [os.path.basename(s) for s in res["strips"]] == ["strip_01.las", "strip_02.las", "strip_03.las",
                                                             "strip_04.las"]
    assert all(os.path.isfile(res[k]) for k in ("trajectory", "truth", "truth_points", "config"))
    assert res["n_points"] == [ln["n_points"] for ln in json.load(open(res["truth"]))["flight_lines"]]
    assert not [f for f in os.listdir(out) if f.startswith((".stripcal-partial", ".stripcal-staging"))]
    assert load_config(res["config"])["out"] == str(tmp_path / "s_calibration")
    text = cmd.summary(res)
    assert "4 strips" in text and "calibrate --config" in text and out in text
    with pytest.raises(OutputError, match="--overwrite"):
        cmd.run(cfg, ensure(None))
    open(os.path.join(out, "strip_09.las"), "wb").close()      # from an earlier, longer simulation:
    manifest = os.path.join(out, ".stripcal-manifest.json")     # in that run's manifest
    doc = json.load(open(manifest))
    json.dump(dict(doc, files=doc["files"] + ["strip_09.las"]), open(manifest, "w"))
    open(os.path.join(out, "notes.txt"), "w").write("the user's")   # never touched
    again = cmd.run(dict(cfg, overwrite=True), ensure(None))
    assert again["n_points"] == res["n_points"]
    assert sorted(os.listdir(out)) == sorted([os.path.basename(s) for s in res["strips"]]
                                             + ["config.json", "trajectory.out", "truth.json", "truth_points.npz",
                                                ".stripcal-manifest.json", "notes.txt"])
    assert any("strip_09.las" in n for n in again["notes"])


def _all_commands_import():
    from plugin.workflow import pipeline

    try:
        for name in pipeline.COMMANDS:
            importlib.import_module(f"plugin.workflow.commands.{name}")
    except ImportError:
        return False
    return True


@pytest.mark.skipif(not _all_commands_import(), reason="the CLI parser needs every command module")
def test_cli_simulate(tmp_path, monkeypatch, capsys):
    from plugin import cli

    monkeypatch.setitem(PRESETS, "small", dict(PRESETS["small"], **TINY))
    out = str(tmp_path / "cli")
    assert cli.main(["simulate", "--out", out, "--preset", "small", "--quiet"]) == 0
    assert "4 strips" in capsys.readouterr().out
    assert os.path.isfile(os.path.join(out, "strip_04.las"))
    assert cli.main(["simulate", "--out", out, "--preset", "small", "--quiet"]) == 2
