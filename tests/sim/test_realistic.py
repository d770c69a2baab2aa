"""The realistic trajectory-error profile: a rough 200 Hz SBET, GNSS/INS errors that wander
continuously over the flight, white noise, the smrmsg accuracy file and surveyed control planes."""

import json

import numpy as np
import pytest

from plugin.core.errors import ConfigError
from plugin.core.geo.sensor import forward_ecef
from plugin.core.io.trajectory import read_sbet
from plugin.core.sim.flight import ERROR_COMPONENTS, SBET_RATE_HZ, euler_errors, line_errors
from plugin.core.sim.simulator import PRESETS, REAL_SBET_ROUGHNESS_DEG, open_simulation, simulate
from plugin.workflow.commands._common import add_arguments, config_from_args

#: small and quick, but the realistic preset's lines, motion and errors
QUICK = {"pulse_rate_hz": 1500.0, "n_buildings": 30, "n_control_planes": 4}


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    return simulate(str(tmp_path_factory.mktemp("realistic")), preset="realistic", seed=11, overrides=QUICK)


def _segments(res):
    rec = np.fromfile(res.trajectory, dtype="<f8").reshape(-1, 17)
    for k, line in enumerate(res.truth_data["flight_lines"]):
        yield k, line, rec[(rec[:, 0] >= line["sbet_t_start"]) & (rec[:, 0] <= line["sbet_t_end"])]


def test_flight_has_opposite_and_crossing_lines(sim):
    lines = sim.truth_data["flight_lines"]
    az = np.array([ln["azimuth_deg"] for ln in lines])
    assert 4 <= len(lines) <= 6
    assert any(abs((a - b) % 360 - 180) < 1e-9 for a in az for b in az)            # opposite
    assert any(abs((a - b) % 180 - 90) < 1e-9 for a in az for b in az)             # crossing
    assert min(ln["t_end"] - ln["t_start"] for ln in lines) >= 5.0                  # long enough to wander
    assert max(ln["t_end"] - ln["t_start"] for ln in lines) >= 10.0


def test_recorded_attitude_is_as_rough_as_a_real_200hz_sbet(sim):
    """The std of the second difference of the written roll, pitch and heading (a real SBET:
    0.008, 0.002, 0.0009 deg), from the file as StripCal reads it."""
    traj = read_sbet(sim.trajectory)
    assert not traj.warnings and traj.uses_velocities          # velocities agree with the positions
    for _k, line, _ in _segments(sim):
        seg = (traj.time >= line["sbet_t_start"]) & (traj.time <= line["sbet_t_end"])
        assert np.allclose(np.diff(traj.time[seg]), 1.0 / SBET_RATE_HZ)
        for angle, goal in zip((traj.roll[seg], traj.pitch[seg], np.unwrap(traj.heading[seg])),
                               REAL_SBET_ROUGHNESS_DEG):
            assert np.degrees(np.diff(angle, 2)).std() == pytest.approx(goal, rel=0.1)
    # the roughness is the aircraft's motion, which the points follow: the TRUE attitude has it too
    line = sim.truth_data["flight_lines"][0]
    t = np.arange(line["t_start"], line["t_end"], 1.0 / SBET_RATE_HZ)
    true_roll = sim.states(0, t)["roll"]
    assert np.degrees(np.diff(true_roll, 2)).std() > 0.9 * REAL_SBET_ROUGHNESS_DEG[0]


def test_errors_are_constant_plus_wander_plus_white_noise(sim):
    te = sim.truth_data["trajectory_errors"]
    assert te["profile"] == "realistic" and te["components"] == list(ERROR_COMPONENTS)
    p = PRESETS["realistic"]
    const = np.array(te["constant_sigma"])
    assert p["error_constant_m"][0] <= const[0] <= p["error_constant_m"][1]
    assert p["error_constant_deg"][0] <= const[3] <= p["error_constant_deg"][1]
    assert const[5] == pytest.approx(p["error_heading_factor"] * const[3])
    assert len(te["wander"]) == 2
    for band, periods in zip(te["wander"], p["error_wander_periods_s"]):
        assert p["error_wander_m"][0] <= band["sigma"][0] <= p["error_wander_m"][1]
        assert p["error_wander_deg"][0] <= band["sigma"][3] <= p["error_wander_deg"][1]
        assert all(periods[0] <= tau <= periods[1] for tau in band["tau_s"])
    white_att = []
    for k, line, rec in _segments(sim):
        t = rec[:, 0]
        meas, true = sim.states(k, t, measured=True), sim.states(k, t)
        d_att = np.degrees(np.column_stack([meas[a] - true[a] for a in ("roll", "pitch", "heading")]))
        d_pos = sim.frame.from_ecef(meas["pos_ecef"]) - sim.frame.from_ecef(true["pos_ecef"])
        smooth = line_errors(line, t)
        white_att.append(d_att - smooth[:, 3:])
        white_pos = d_pos - smooth[:, :3]
        assert 0.001 < white_pos.std() < 0.003                                   # 2 mm per GNSS epoch
        # the constant of the line is its own; the wander varies within the strip
        assert np.abs(smooth[:, :3] - line["errors"]["constant"][:3]).max() > 0.001
    white_att = np.concatenate(white_att)
    assert white_att.std(axis=0) == pytest.approx([0.0003] * 3, rel=0.05)
    assert np.abs(white_att.mean(axis=0)).max() < 0.00002
    # constants differ between strips (a new ambiguity fix after each turn)
    consts = np.array([ln["errors"]["constant"] for ln in sim.truth_data["flight_lines"]])
    assert np.ptp(consts, axis=0).min() > 0


def test_attitude_errors_are_the_navigation_frame_s():
    """A GNSS/INS's attitude error is a tilt of its navigation frame (about north and east) and an
    azimuth error: flown east the north tilt is a pitch error and the east tilt a roll error,
    flown west both change sign; the heading error is the azimuth error either way."""
    tilt = np.array([[0.002, -0.001, 0.003]] * 4)                  # north, east, down (deg)
    heading = np.radians([0.0, 180.0, 90.0, 270.0])
    att = np.column_stack([np.radians([1.5, -2.0, 0.5, 3.0]), np.radians([2.0, -1.0, 1.5, 0.0]), heading])
    d = euler_errors(att, tilt)
    # small roll and pitch: the body-frame projection of the tilt, to a few per cent
    assert d[0] == pytest.approx([0.002, -0.001, 0.003], abs=1e-4)      # north: roll = north tilt
    assert d[1] == pytest.approx([-0.002, 0.001, 0.003], abs=1e-4)     # south: both change sign
    assert d[2] == pytest.approx([-0.001, -0.002, 0.003], abs=1e-4)    # east
    assert d[3] == pytest.approx([0.001, 0.002, 0.003], abs=1e-4)      # west
    # exact: the measured attitude's rotation is the tilt times the true one
    from plugin.core.geo.rotations import r_b2n

    meas = att + np.radians(d)
    rel = np.einsum("nij,nkj->nik", r_b2n(*meas.T), r_b2n(*att.T))
    v = np.column_stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0], rel[:, 1, 0] - rel[:, 0, 1]]) / 2
    assert np.degrees(v) == pytest.approx(tilt, abs=1e-9)


def test_opposite_lines_see_opposite_roll_errors_from_one_wander(sim):
    """The long wander is nearly the same in two consecutive lines flown opposite ways: their
    roll errors (the component the wander's north or east tilt makes along the line) have
    opposite signs where a body-frame error would keep its sign."""
    lines = sim.truth_data["flight_lines"]
    assert sim.truth_data["trajectory_errors"]["attitude_frame"] == "navigation"
    a, b = lines[0], lines[1]
    assert abs((a["azimuth_deg"] - b["azimuth_deg"]) % 360 - 180) < 1e-9
    t_a, t_b = a["t_end"], b["t_start"]      # the end of one line, the start of the next
    # the wander alone (each line's constant is its own, drawn anew after the turn)
    ea, eb = (line_errors(ln, [t])[0] - ln["errors"]["constant"] for ln, t in ((a, t_a), (b, t_b)))
    tilt_a, tilt_b = (line_errors(dict(ln, errors=dict(ln["errors"], attitude_frame="body")), [t])[0][3:]
                      - ln["errors"]["constant"][3:] for ln, t in ((a, t_a), (b, t_b)))
    # each line's error is its own tilt seen from its own true attitude
    for k, e, tilt, t in ((0, ea, tilt_a, t_a), (1, eb, tilt_b, t_b)):
        st = sim.states(k, np.array([t]))
        att = np.array([[st["roll"][0], st["pitch"][0], st["heading"][0]]])
        assert e[3:] == pytest.approx(euler_errors(att, tilt[None])[0], abs=1e-12)
        h = att[0, 2]       # near level: the roll error is the tilt along the heading
        assert e[3] == pytest.approx(np.cos(h) * tilt[0] + np.sin(h) * tilt[1], abs=0.1 * np.abs(tilt).max())
    # the two tilts are close (the long band), the two roll errors are not of the same sign
    # unless the short band turned the tilt around in the turn
    assert np.sign(ea[3]) != np.sign(eb[3]) or np.sign(tilt_a[1]) != np.sign(tilt_b[1])


def test_wander_is_one_process_across_the_whole_flight(sim):
    """Each line's wander is a window of one grid over the flight (turns included), so strips
    flown minutes apart see correlated errors."""
    te = sim.truth_data["trajectory_errors"]
    grid = np.sum(te["grid"], axis=0)
    t_grid = te["grid_t0"] + np.arange(grid.shape[0]) * te["grid_step_s"]
    lines = sim.truth_data["flight_lines"]
    assert t_grid[0] <= lines[0]["sbet_t_start"] and t_grid[-1] >= lines[-1]["sbet_t_end"]
    for line in lines:
        w = np.asarray(line["errors"]["wander"])
        i0 = int(round((line["errors"]["wander_t0"] - te["grid_t0"]) / te["grid_step_s"]))
        assert np.array_equal(w, grid[i0:i0 + w.shape[0]])
    # the long band barely changes over one turn: consecutive strips' long errors are close
    long_band = np.asarray(te["grid"][1])
    step = int((lines[1]["t_start"] - lines[0]["t_start"]) / te["grid_step_s"])
    lag = long_band[step:] - long_band[:-step]
    assert np.sqrt(np.mean(lag ** 2)) < np.sqrt(2.0) * np.sqrt(np.mean(long_band ** 2))


def test_reader_and_vendor_see_the_sbet_the_simulator_wrote(sim):
    """StripCal's interpolation of the SBET is the measured trajectory the vendor used for the
    LAS coordinates: the reconstruction is exact."""
    import laspy

    traj = read_sbet(sim.trajectory)
    apriori = sim.sensor("apriori")
    from plugin.core.geo.crs import CrsTransformer

    ct = CrsTransformer(sim.truth_data["crs_wkt"])
    for k in range(len(sim.strips)):
        pts = sim.points(k)
        st = traj.interpolate(pts["time"])
        meas = sim.states(k, pts["time"], measured=True)
        assert np.abs(st.pos_ecef - meas["pos_ecef"]).max() < 1e-6
        assert np.abs(st.roll - meas["roll"]).max() < 1e-12 and np.abs(st.pitch - meas["pitch"]).max() < 1e-12
        vendor = forward_ecef(st.pos_ecef, st.lat, st.lon, st.roll, st.pitch, st.heading,
                              pts["rho_measured"], pts["theta_measured"], apriori)
        las = laspy.read(sim.strips[k])
        assert np.abs(ct.to_ecef(las.x, las.y, las.z) - vendor).max() < 0.0015          # the 1 mm grid


def test_true_correction_takes_the_measured_trajectory_to_the_truth(sim):
    """truth.json's true_correction (a TrajectoryCorrection): applied to the recorded trajectory,
    with the true sensor, only the white noise and the pulse noise remain."""
    from plugin.core.geo.crs import CrsTransformer

    ct = CrsTransformer(sim.truth_data["crs_wkt"])
    true = sim.sensor("true")
    r_le = sim.frame.r_l2e
    rms = {}
    for k in range(len(sim.strips)):
        pts = sim.points(k)
        tc = sim.true_correction(k)
        line = sim.truth_data["flight_lines"][k]
        assert tc.knots[0] == line["t_start"] and tc.knots[-1] == pytest.approx(line["t_end"])
        m = sim.states(k, pts["time"], measured=True)
        truth_ecef = ct.to_ecef(pts["x"], pts["y"], pts["z"])
        for name, dpos, datt in (("recorded", np.zeros((pts["time"].size, 3)), np.zeros((pts["time"].size, 3))),
                                 ("corrected", *tc.at(pts["time"]))):
            p = forward_ecef(m["pos_ecef"] + dpos @ r_le.T, m["lat"], m["lon"], m["roll"] + datt[:, 0],
                             m["pitch"] + datt[:, 1], m["heading"] + datt[:, 2],
                             pts["rho_measured"], pts["theta_measured"], true)
            rho_noise = pts["rho_measured"] - (pts["rho_true"] - true.range_bias)
            e = np.linalg.norm(p - truth_ecef, axis=1)
            rms.setdefault(name, []).append(np.sqrt(np.mean(e ** 2 - rho_noise ** 2)))
    assert max(rms["corrected"]) < 0.015                  # white noise (2 mm, 0.0003 deg at ~700 m)
    assert min(rms["recorded"]) > 1.5 * max(rms["corrected"])


def test_config_smrmsg_and_control_say_the_truth(sim):
    from plugin.core.config import load_config
    from plugin.core.planes.control import read_control_planes

    te = sim.truth_data["trajectory_errors"]
    cfg = load_config(sim.config)
    total = np.array(te["total_sigma"])
    slow = np.sqrt(total ** 2 - np.square(te["white_sigma"]))
    assert cfg["sigmas"]["position_vertical_m"] == pytest.approx(slow[2])
    assert cfg["sigmas"]["attitude_deg"] == pytest.approx(slow[3])
    assert cfg["sigmas"]["heading_deg"] == pytest.approx(slow[5])
    assert cfg["sigmas"]["position_noise_m"] == 0.002 and cfg["sigmas"]["attitude_noise_deg"] == 0.0003
    assert (cfg["sigmas"]["position_wander_m"], cfg["sigmas"]["attitude_wander_deg"]) == (0.0125, 0.002)  # a real INS's
    # smrmsg: time, N, E, D position RMS (m), N, E, D velocity RMS (m/s), roll, pitch, heading RMS (arcmin)
    acc = np.fromfile(sim.trajectory_accuracy, dtype="<f8").reshape(-1, 10)
    assert np.all(np.diff(acc[:, 0]) > 0)
    for line in sim.truth_data["flight_lines"]:
        seg = acc[(acc[:, 0] >= line["sbet_t_start"]) & (acc[:, 0] <= line["sbet_t_end"])]
        assert seg.shape[0] >= line["sbet_t_end"] - line["sbet_t_start"] - 1
    assert np.allclose(acc[:, 1:4], [total[1], total[0], total[2]])
    assert np.allclose(acc[:, 7:10] / 60.0, total[3:])
    assert (acc[:, 4:7] > 0).all() and (acc[:, 4:7] < 0.05).all()
    # control: 4 surveyed planes, the set-up points to them, and they are the true planes
    ctl = sim.truth_data["control"]
    assert cfg["planes"]["control"] == sim.control and len(ctl["plane_ids"]) == 4
    planes = {p["id"]: p for p in sim.truth_data["planes"]}
    assert {planes[i]["slope_deg"] <= 5.0 for i in ctl["plane_ids"]} == {True, False}
    read = read_control_planes(sim.control, sim.frame, sim.truth_data["crs_wkt"])
    assert [p.name for p in read] == [f"CP{i}" for i in ctl["plane_ids"]]
    for p in read:
        true = planes[int(p.name[2:])]
        assert np.degrees(np.arccos(min(1.0, float(np.dot(p.normal, true["normal"]))))) < 0.5
        centre = p.control["centroid"]                       # frame L
        assert abs(float(np.dot(true["normal"], centre)) + true["d"]) < 0.02
        assert p.control["sigma_d"] == pytest.approx(ctl["sigma_m"] / np.sqrt(ctl["points_per_plane"]))


def test_profiles_work_with_every_preset_and_keep_the_flight(tmp_path):
    tiny = {"pulse_rate_hz": 500.0, "n_buildings": 4}
    drift = simulate(str(tmp_path / "d"), preset="small", seed=4, overrides=tiny)
    const = simulate(str(tmp_path / "c"), preset="small", seed=4, overrides=dict(tiny, trajectory_errors="constant"))
    none = simulate(str(tmp_path / "n"), preset="small", seed=4, overrides=dict(tiny, trajectory_errors="none"))
    assert const.truth_data["planes"] == drift.truth_data["planes"]
    said = json.load(open(const.config))                  # errors constant per strip: the set-up says so
    assert said["sigmas"]["position_wander_m"] <= 1e-4 and said["sigmas"]["attitude_wander_deg"] <= 1e-5
    assert said["trajectory_model"]["position_offset_share"] == said["trajectory_model"]["attitude_offset_share"] == 0.99
    assert "position_offset_share" not in json.load(open(drift.config)).get("trajectory_model", {})
    for a, b in zip(const.truth_data["flight_lines"], drift.truth_data["flight_lines"]):
        assert a["motion"] == b["motion"]                 # the same flight, other errors
    for k, line, rec in _segments(const):
        t = rec[:, 0]
        m, tr = const.states(k, t, measured=True), const.states(k, t)
        d = np.degrees(m["roll"] - tr["roll"])
        assert np.allclose(d, line["errors"]["constant"][3], atol=1e-12, rtol=0)
        tc = const.true_correction(k)
        assert tc.is_constant and np.allclose(np.degrees(tc.attitude[0]), -np.asarray(line["errors"]["constant"][3:]))
    for k, _, rec in _segments(none):
        m, tr = none.states(k, rec[:, 0], measured=True), none.states(k, rec[:, 0])
        assert np.abs(m["pos_ecef"] - tr["pos_ecef"]).max() < 1e-6 and np.abs(m["roll"] - tr["roll"]).max() == 0
        assert none.true_correction(k).is_zero
    assert const.trajectory_accuracy and drift.trajectory_accuracy is None and drift.control is None
    # config.json says what made the attitude errors: the drift's are each line's own angles,
    # not an INS's tilt shared over the flight (the adjustment's default)
    with open(drift.config) as fh:
        assert json.load(fh)["trajectory_model"] == {"attitude_frame": "body"}
    with open(const.config) as fh:
        assert "attitude_frame" not in json.load(fh).get("trajectory_model", {})
    again = open_simulation(const.out_dir)
    assert again.files == const.files
    json.dumps(const.truth_data)


def test_realistic_is_deterministic_with_the_seed(tmp_path):
    tiny = {"pulse_rate_hz": 800.0, "n_buildings": 12, "n_control_planes": 3}
    a = simulate(str(tmp_path / "a"), preset="realistic", seed=9, overrides=tiny)
    b = simulate(str(tmp_path / "b"), preset="realistic", seed=9, overrides=tiny)
    for fa, fb in ((a.trajectory, b.trajectory), (a.trajectory_accuracy, b.trajectory_accuracy),
                   (a.control, b.control)):
        assert open(fa, "rb").read() == open(fb, "rb").read()
    assert a.truth_data["trajectory_errors"] == b.truth_data["trajectory_errors"]


def test_bad_profile_options_name_the_key(tmp_path):
    with pytest.raises(ConfigError, match="trajectory_errors.*'wobbly'"):
        simulate(str(tmp_path), preset="small", overrides={"trajectory_errors": "wobbly"})
    with pytest.raises(ConfigError, match="attitude_roughness_deg"):
        simulate(str(tmp_path), preset="small", overrides={"attitude_roughness_deg": [0.008]})
    with pytest.raises(ConfigError, match="n_control_planes"):
        simulate(str(tmp_path), preset="small", overrides={"n_control_planes": -1})


def test_simulate_command_takes_the_profile_and_control(tmp_path, monkeypatch):
    import argparse
    import os

    from plugin.core.config import load_config
    from plugin.core.progress import ensure
    from plugin.workflow.commands import simulate as cmd

    p = argparse.ArgumentParser()
    add_arguments(cmd, p)
    out = str(tmp_path / "s")
    args = p.parse_args(["--out", out, "--preset", "small", "--trajectory-errors", "realistic", "--control-planes", "3"])
    over = config_from_args(cmd, args)
    assert over == {"out": out, "preset": "small", "sim_trajectory_errors": "realistic", "sim_control_planes": 3}
    cfg = load_config(None, command="simulate", **over)
    monkeypatch.setitem(PRESETS, "small", dict(PRESETS["small"], pulse_rate_hz=3000.0, n_buildings=10))
    res = cmd.run(cfg, ensure(None))
    assert res["trajectory_errors"] == "realistic" and os.path.isfile(res["trajectory_accuracy"])
    assert os.path.isfile(res["control"]) and load_config(res["config"])["planes"]["control"] == res["control"]
    assert "control:" in cmd.summary(res) and "errors: realistic" in cmd.summary(res)
    again = cmd.run(dict(cfg, overwrite=True, sim_control_planes=0), ensure(None))     # stale control.csv removed
    assert again["control"] is None and not os.path.exists(res["control"])
    with pytest.raises(ConfigError, match="sim_trajectory_errors"):
        load_config(None, command="simulate", sim_trajectory_errors="wobbly")
