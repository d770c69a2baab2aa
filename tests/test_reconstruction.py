"""Observation reconstruction: inversion of eq. 6, consistency verdict, mounting and time-offset diagnosis."""

import numpy as np
import pytest

from plugin.core import reconstruction as rec
from plugin.core.geo.crs import CrsTransformer
from plugin.core.geo.ellipsoid import ecef_to_geodetic, geodetic_to_ecef
from plugin.core.geo.frames import LocalFrame
from plugin.core.geo.rotations import rpy_matrix
from plugin.core.geo.sensor import SensorModel, forward_ecef, inverse_ecef

UTM32 = "EPSG:32632"


def _pulses(n, rng, heading=0.7):
    """Aircraft states and pulses near 47N 8E (radians, metres)."""
    lat = np.radians(47.3 + rng.random(n) * 0.01)
    lon = np.radians(8.5 + rng.random(n) * 0.01)
    h = 1500 + rng.random(n) * 500
    att = (rng.normal(0, 0.02, n), rng.normal(0, 0.02, n), np.full(n, heading))
    rho = rng.uniform(1200, 2400, n)
    theta = np.radians(rng.uniform(-20, 20, n))
    return lat, lon, h, att, rho, theta


def _obs(true_sensor, given_sensor, n=4000, seed=3, step_deg=1.0):
    """Observations of pulses georeferenced with ``true_sensor`` and inverted with ``given_sensor``,
    with a LAS-like scan-angle field rounded to ``step_deg``."""
    rng = np.random.default_rng(seed)
    lat, lon, h, att, rho, theta = _pulses(n, rng)
    pos = geodetic_to_ecef(lat, lon, h)
    p = forward_ecef(pos, lat, lon, *att, rho, theta, true_sensor)
    rho2, th2, along = inverse_ecef(p, pos, lat, lon, *att, given_sensor)
    field = np.round(np.degrees(theta) / step_deg) * step_deg
    return rec.Observations(
        strip=0, time=np.linspace(0, 10, n), pos_ecef=pos, lat=lat, lon=lon, h=h, roll=att[0], pitch=att[1],
        heading=att[2], rho=rho2, theta=th2, along=along, point_ecef=p, valid=np.ones(n, bool),
        index=np.arange(n), scan_angle_las=np.radians(field), scan_angle_step=np.radians(step_deg))


def _sensor(mounting_deg):
    return SensorModel.from_degrees([0.12, -0.05, 0.31], mounting_deg, [0.04, -0.03, 0.08], 0.05, 1e-5, 0.002)


def test_forward_of_inverse_reproduces_utm_points_below_a_millimetre():
    rng = np.random.default_rng(11)
    n = 3000
    lat, lon, h, att, rho, theta = _pulses(n, rng)
    s = _sensor([0.4, -0.2, 1.1])
    pos = geodetic_to_ecef(lat, lon, h)
    crs = CrsTransformer(UTM32)
    e, nn, z = crs.from_ecef(forward_ecef(pos, lat, lon, *att, rho, theta, s))
    e, nn, z = (np.round(a, 3) for a in (e, nn, z))       # the LAS file's millimetres
    p = crs.to_ecef(e, nn, z)
    rho2, th2, along = inverse_ecef(p, pos, lat, lon, *att, s)
    back = np.column_stack(crs.from_ecef(forward_ecef(pos, lat, lon, *att, rho2, th2, s)))
    # the along-track residual is dropped by the forward model: its size is the only loss
    assert np.max(np.abs(along)) < 1e-3
    assert np.max(np.linalg.norm(back - np.column_stack([e, nn, z]), axis=1)) < 1e-3


def test_consistent_data_pass_and_the_threshold_is_an_angle():
    s = _sensor([0.4, -0.2, 1.1])
    c = rec.consistency(_obs(s, s))
    assert c["consistent"] and c["angle_rms_deg"] < 1e-9 and c["along_rms_m"] < 1e-6
    assert c["scan_field_rms_deg"] == pytest.approx(1 / np.sqrt(12), rel=0.1)   # 1-degree rounding
    assert c["range_m"]["min"] >= 1100 and c["range_m"]["max"] <= 2500
    assert -20.5 < c["scan_angle_deg"]["min"] < -19 and 19 < c["scan_angle_deg"]["max"] < 20.5
    assert sum(b["n"] for b in c["bins"]) == c["n_valid"] == 4000
    # a mounting pitch error of 0.01 deg: along = rho sin(0.01 deg) cos(theta), 0.2-0.4 m at these ranges
    c = rec.consistency(_obs(_sensor([0.4, -0.19, 1.1]), s))
    assert not c["consistent"] and "along-track residual" in c["problems"][0]
    assert c["angle_rms_deg"] == pytest.approx(0.01 * np.sqrt(np.mean(np.cos(np.radians(np.linspace(-20, 20))) ** 2)),
                                               rel=0.02)
    assert rec.consistency(_obs(_sensor([0.4, -0.19, 1.1]), s), max_along_deg=0.02)["consistent"]


@pytest.mark.parametrize("true_deg, given_deg", [
    ((0, 0, 0), (0, 0, 90)),          # scan plane turned 90 deg in heading: along ~ sin(theta)
    ((0, 0, 0), (0, 0, 180)),         # scan direction flipped: along stays 0, theta changes sign
    ((0, 0, -90), (0, 0, 0)),
    ((0, 0, 0), (90, 0, 0)),          # looking sideways
    ((0, 0, 0), (0, 90, 0)),
    ((0.5, -0.3, 1.2), (0, 0, 0)),    # small mounting, no right angle
])
def test_suggest_mounting_recovers_right_angle_and_small_mounting_errors(true_deg, given_deg):
    obs = _obs(_sensor(true_deg), _sensor(given_deg))
    c = rec.consistency(obs)
    assert not c["consistent"]
    m = rec.suggest_mounting(obs, _sensor(given_deg))
    assert m["explains"] and m["angle_rms_after_deg"] < 1e-6
    err = rpy_matrix(*np.radians(true_deg)).T @ rpy_matrix(*np.radians(m["mounting_deg"]))
    # pitch/heading from the along-track residual exactly; roll from the 1-degree scan-angle field
    assert np.degrees(np.arccos(np.clip((np.trace(err) - 1) / 2, -1, 1))) < 0.02
    assert m["right_angle_candidate"] == (max(abs(a - b) for a, b in zip(true_deg, given_deg)) >= 90)
    fixed = _obs(_sensor(true_deg), _sensor(m["mounting_deg"]))
    assert rec.consistency(fixed)["angle_rms_deg"] < 1e-5


def test_heading_error_gives_an_along_track_residual_proportional_to_sin_theta():
    obs = _obs(_sensor([0, 0, 0.2]), _sensor([0, 0, 0]))
    ratio = obs.along / obs.rho
    k = np.abs(obs.theta) > np.radians(2)
    # the scan plane turned by kappa about z against the assumed mounting: u_x = -rho sin(kappa) sin(theta)
    assert np.allclose(ratio[k] / np.sin(obs.theta[k]), -np.sin(np.radians(0.2)), rtol=2e-3)


def test_suggest_mounting_without_scan_angle_field_keeps_the_roll():
    obs = _obs(_sensor([0, 0, 0]), _sensor([0, 0, 90]))
    obs.scan_angle_las = None
    m = rec.suggest_mounting(obs, _sensor([0, 0, 90]))
    assert np.allclose(m["mounting_deg"], [0, 0, 0], atol=1e-6) and "roll kept" in m["roll_note"]


def test_observations_subset_keeps_fields_aligned():
    s = _sensor([0, 0, 0])
    obs = _obs(s, s, n=100)
    obs.valid[::3] = False
    sub = obs.subset(obs.index % 2 == 0)
    assert sub.n == 50 and np.array_equal(sub.index, np.arange(0, 100, 2))
    assert np.array_equal(sub.rho, obs.rho[::2]) and sub.point_ecef.shape == (50, 3)
    assert sub.n_outside == int(np.count_nonzero(~obs.valid[::2]))


# --- reconstruct() with a trajectory ---------------------------------------------------------------
def _flight(t0=345600.0, duration=8.0, rate=200.0, heading_deg=30.0):
    """A straight 60 m/s line at 1500 m with a 0.5 Hz roll oscillation, as a Trajectory."""
    from plugin.core.io.trajectory import Trajectory

    t = t0 + np.arange(int(duration * rate) + 1) / rate
    frame = LocalFrame(np.radians(47.3), np.radians(8.5), 0.0)
    hd = np.radians(heading_deg)
    s = 60.0 * (t - t0)
    enu = np.column_stack([s * np.sin(hd), s * np.cos(hd), np.full(t.size, 1500.0)])
    lat, lon, h = ecef_to_geodetic(frame.to_ecef(enu))
    vel = np.column_stack([np.full(t.size, 60 * np.cos(hd)), np.full(t.size, 60 * np.sin(hd)), np.zeros(t.size)])
    roll = np.radians(1.5) * np.sin(2 * np.pi * 0.5 * (t - t0))
    return Trajectory(time=t, lat=lat, lon=lon, h=h, roll=roll, pitch=np.full(t.size, np.radians(1.0)),
                      heading=np.full(t.size, hd), vel_ned=vel, source="synthetic.out")


def _strip_from(traj, sensor, t, rho, theta, crs=UTM32):
    """A Strip whose points are georeferenced from ``traj`` with ``sensor`` (float coordinates)."""
    from plugin.core.io.pointcloud import LasInfo, Strip

    st = traj.interpolate(t)
    p = forward_ecef(st.pos_ecef, st.lat, st.lon, st.roll, st.pitch, st.heading, rho, theta, sensor)
    x, y, z = CrsTransformer(crs).from_ecef(p)
    return Strip(name="synthetic", path="synthetic.las", x=x, y=y, z=z, gps_time=np.asarray(t, float),
                 index=np.arange(t.size), info=LasInfo(path="synthetic.las"), crs_wkt=crs,
                 scan_angle_deg=np.round(np.degrees(theta)).astype(np.float32))


def _pulse_times(traj, n, rng, margin=0.5):
    t0, t1 = traj.time_range()
    t = np.sort(rng.uniform(t0 + margin, t1 - margin, n))
    theta = np.radians(20.0) * (1 - 4 * np.abs((40 * t) % 1 - 0.5))      # 40 Hz triangle scan
    return t, rng.uniform(1400, 1700, n), theta


def test_reconstruct_recovers_range_and_angle_from_a_trajectory_and_chunks_alike():
    rng = np.random.default_rng(5)
    traj = _flight()
    s = _sensor([0.3, -0.2, 0.4])
    t, rho, theta = _pulse_times(traj, 20000, rng)
    strip = _strip_from(traj, s, t, rho, theta)
    obs = rec.reconstruct(strip, traj, s, CrsTransformer(UTM32))
    assert obs.n_valid == obs.n == 20000 and obs.n_outside == 0
    assert np.max(np.abs(obs.rho - rho)) < 1e-6 and np.max(np.abs(obs.theta - theta)) < 1e-10
    assert np.max(np.abs(obs.along)) < 1e-6
    assert obs.time_info["system"] == "week_seconds" and "bit 0 clear" in obs.time_info["reason"]
    small = rec.reconstruct(strip, traj, s, UTM32, chunk=1500)      # WKT/EPSG string, many chunks
    for k in ("rho", "theta", "along", "point_ecef", "pos_ecef", "heading"):
        assert np.allclose(getattr(small, k), getattr(obs, k), rtol=0, atol=1e-9)


def test_reconstruct_reports_progress_and_can_be_cancelled():
    from plugin.core.errors import Cancelled
    from tests.conftest import recording_progress as Recorder

    traj = _flight()
    s = _sensor([0, 0, 0])
    strip = _strip_from(traj, s, *_pulse_times(traj, 5000, np.random.default_rng(1)))
    rp = Recorder()
    rec.reconstruct(strip, traj, s, UTM32, progress=rp, chunk=1000)
    assert len(rp.fractions) == 5 and rp.fractions[-1] == 1.0 and rp.fractions == sorted(rp.fractions)
    with pytest.raises(Cancelled):
        rec.reconstruct(strip, traj, s, UTM32, progress=Recorder(stop_after=2), chunk=1000)


def test_points_outside_the_trajectory_are_counted_and_left_out():
    traj = _flight(duration=8.0)
    s = _sensor([0, 0, 0])
    rng = np.random.default_rng(2)
    t, rho, theta = _pulse_times(traj, 6000, rng)
    strip = _strip_from(traj, s, t, rho, theta)
    # the trajectory of the first 5 s only, and a 1.5 s gap in it
    short = traj.subset(traj.time[0], traj.time[0] + 5.0)
    keep = (short.time < short.time[0] + 2.0) | (short.time > short.time[0] + 3.5)
    from plugin.core.io.trajectory import Trajectory

    cut = Trajectory(**{k: getattr(short, k)[keep] for k in ("time", "lat", "lon", "h", "roll", "pitch", "heading")},
                     vel_ned=short.vel_ned[keep], source="cut.out")
    k = int(np.argmax(np.diff(cut.time)))
    gap = (t > cut.time[k]) & (t < cut.time[k + 1])
    beyond = t > cut.time[-1]
    obs = rec.reconstruct(strip, cut, s, UTM32, max_gap_s=1.0)
    assert obs.n_outside == int(np.count_nonzero(gap | beyond))
    assert np.array_equal(obs.valid, ~(gap | beyond))
    assert obs.coverage["in_gaps"] == int(gap.sum()) and obs.coverage["after"] == int(beyond.sum())
    assert np.all(np.isnan(obs.rho[~obs.valid])) and np.all(np.isnan(obs.point_ecef[~obs.valid]))
    ok = obs.valid
    assert np.max(np.abs(obs.rho[ok] - rho[ok])) < 1e-6
    c = rec.consistency(obs)
    assert c["consistent"] and c["n_outside"] == obs.n_outside and c["n_valid"] == int(ok.sum())
    # a longer allowed gap takes the gap's points in (interpolated across it)
    assert rec.reconstruct(strip, cut, s, UTM32, max_gap_s=2.0).n_outside == int(beyond.sum())


def test_no_time_overlap_names_both_ranges_and_the_cause():
    from plugin.core.errors import TimeSystemError

    traj = _flight()
    s = _sensor([0, 0, 0])
    strip = _strip_from(traj, s, *_pulse_times(traj, 500, np.random.default_rng(4)))
    late = strip.subset(np.arange(strip.n))
    late.gps_time = strip.gps_time + 86400.0          # the next day's flight
    with pytest.raises(TimeSystemError) as e:
        rec.reconstruct(late, traj, s, UTM32)
    msg = str(e.value)
    assert "no time overlap" in msg and "synthetic.las" in msg and "day" in msg
    assert f"{traj.time[0]:.3f}" in msg and f"{late.gps_time.min():.3f}" in msg


@pytest.mark.parametrize("dt", [0.25, -1.0])
def test_time_offset_estimate_recovers_the_offset(dt):
    traj = _flight()
    s = _sensor([0.3, -0.2, 0.4])
    t, rho, theta = _pulse_times(traj, 20000, np.random.default_rng(8), margin=1.5)
    strip = _strip_from(traj, s, t, rho, theta)
    strip.gps_time = strip.gps_time - dt                # the LAS clock runs dt behind
    obs = rec.reconstruct(strip, traj, s, UTM32)
    c = rec.consistency(obs)
    assert not c["consistent"] and c["along_rms_m"] > 0.5 * 60 * abs(dt)
    est = rec.time_offset_estimate(obs, traj, s)
    assert est["time_offset_s"] == pytest.approx(dt, abs=1e-5)
    assert est["forward_speed_mps"] == pytest.approx(60.0, rel=0.01)
    assert est["explains"] and est["angle_rms_after_deg"] < 1e-6
    fixed = rec.reconstruct(strip, traj, s, UTM32, time_offset_s=est["time_offset_s"])
    assert rec.consistency(fixed)["consistent"]


# --- on the simulator's flight ---------------------------------------------------------------------
#: LAS quantisation bound: x, y, z rounded to 1 mm in UTM are each within 0.5 mm; grid distances are
#: ground distances times the UTM scale k >= 0.9996, so the point moves by at most
#: 0.5 mm * sqrt(2 / k^2 + 1) = 0.8663 mm. The inverted vector u moves by the same amount (rotations
#: keep lengths), and (d rho, rho d theta, d along) are its orthogonal components: each, and their
#: norm, stays within the bound (plus micrometres of trajectory interpolation).
QUANT_BOUND_M = 0.5e-3 * np.sqrt(2 / 0.9996 ** 2 + 1) + 1e-6


@pytest.fixture(scope="module")
def sim_inputs(sim_small):
    from plugin.core.io import las as lasio
    from plugin.core.io.trajectory import read_trajectory

    strips = lasio.read_strips(sim_small.strips)
    return sim_small, strips, read_trajectory(sim_small.trajectory), CrsTransformer(sim_small.truth_data["crs_wkt"])


def test_simulator_observations_recovered_in_floating_point(sim_inputs):
    sim, strips, traj, crs = sim_inputs
    sensor = sim.sensor("apriori")
    for k, strip in enumerate(strips):
        truth = sim.points(k)
        exact = strip.subset(np.arange(strip.n))
        exact.x, exact.y, exact.z = truth["x_las"], truth["y_las"], truth["z_las"]   # before quantisation
        obs = rec.reconstruct(exact, traj, sensor, crs)
        assert obs.n_valid == strip.n and np.array_equal(obs.time, truth["time"])
        assert np.max(np.abs(obs.rho - truth["rho_measured"])) < 1e-3
        assert np.degrees(np.max(np.abs(obs.theta - truth["theta_measured"]))) < 1e-5
        assert np.sqrt(np.mean(obs.along ** 2)) < 1e-3


def test_simulator_observations_recovered_from_the_files_within_the_quantisation(sim_inputs):
    sim, strips, traj, crs = sim_inputs
    sensor = sim.sensor("apriori")
    for k, strip in enumerate(strips):
        truth = sim.points(k)
        obs = rec.reconstruct(strip, traj, sensor, crs)
        d_rho = obs.rho - truth["rho_measured"]
        d_cross = obs.rho * (obs.theta - truth["theta_measured"])
        assert np.max(np.abs(d_rho)) <= QUANT_BOUND_M
        assert np.max(np.abs(d_cross)) <= QUANT_BOUND_M
        assert np.max(np.sqrt(d_rho ** 2 + d_cross ** 2 + obs.along ** 2)) <= QUANT_BOUND_M
        # uniform rounding of 1 mm: RMS of one component 1 mm / sqrt(12) = 0.29 mm
        assert np.sqrt(np.mean(obs.along ** 2)) < 1e-3
        assert np.sqrt(np.mean(obs.along ** 2)) == pytest.approx(1e-3 / np.sqrt(12), rel=0.1)
        c = rec.consistency(obs)
        assert c["consistent"] and c["angle_rms_deg"] < 1e-4
        assert c["scan_field_rms_deg"] < 0.35        # the 1-degree scan-angle rank, rounded


def test_time_conversion_of_adjusted_standard_time_matches_reconstruct():
    traj = _flight()
    s = _sensor([0, 0, 0])
    t, rho, theta = _pulse_times(traj, 2000, np.random.default_rng(6), margin=1.0)
    strip = _strip_from(traj, s, t, rho, theta)
    week = 2300
    strip.gps_time = t + 604800 * week - 1e9 - 0.25       # adjusted standard, 0.25 s behind
    strip.info.global_encoding = 1
    conv, off = rec.time_conversion(strip, traj, time_offset_s=0.25)
    assert conv.system == "adjusted_standard" and conv.gps_week == week and off == 0.25
    obs = rec.reconstruct(strip, traj, s, UTM32, time_offset_s=0.25)
    assert np.allclose(obs.time, t, rtol=0, atol=1e-6) and np.array_equal(obs.time, conv.apply(strip.gps_time + off))
    assert obs.time_info["reason"] == "global-encoding bit 0 set" and obs.time_info["gps_week"] == week
    assert rec.consistency(obs)["consistent"]
