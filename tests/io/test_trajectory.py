"""Trajectory readers, validation, interpolation and coverage.

SBET bytes are built here with struct/numpy and ASCII text by hand, independently of the
readers; interpolation is compared with an analytic trajectory."""

import struct

import numpy as np
import pytest

from plugin.core.errors import TrajectoryError
from plugin.core.geo.ellipsoid import ecef_to_geodetic, geodetic_to_ecef
from plugin.core.geo.rotations import r_enu2e, r_n2e
from plugin.core.io.trajectory import Trajectory, read_ascii, read_sbet, read_trajectory, write_sbet

LAT0, LON0 = np.radians(50.0), np.radians(8.0)


def sbet_bytes(cols):
    """17 columns (time, lat, lon, h, vx, vy, vz, roll, pitch, platform heading, wander,
    ax, ay, az, wx, wy, wz) -> little-endian SBET bytes."""
    return np.column_stack(cols).astype("<f8").tobytes()


def local_to_ecef(enu):
    """Points in a local ENU frame at (LAT0, LON0, 0) to ECEF."""
    return geodetic_to_ecef(LAT0, LON0, 0.0) + np.asarray(enu) @ r_enu2e(LAT0, LON0).T


def simple_traj(t, **kw):
    n = len(t)
    args = dict(time=t, lat=np.full(n, LAT0), lon=np.full(n, LON0), h=np.full(n, 500.0),
                roll=np.zeros(n), pitch=np.zeros(n), heading=np.zeros(n), source="test.out")
    args.update(kw)
    return Trajectory(**args)


# --- SBET ------------------------------------------------------------------------------
def test_sbet_values_and_true_heading(tmp_path):
    recs = []
    for i in range(3):
        recs.append(struct.pack("<17d", 1000.0 + i * 0.005, 0.87 + i * 1e-7, 0.14, 350.0 + i,
                                1.0, 0.0, -0.5, 0.01, -0.02, 1.2, 0.3,
                                0.1, 0.2, 9.8, 0.001, 0.002, 0.003))
    p = tmp_path / "a.out"
    p.write_bytes(b"".join(recs))
    tr = read_sbet(p)
    assert tr.n == 3 and tr.source == str(p)
    np.testing.assert_array_equal(tr.time, [1000.0, 1000.005, 1000.01])
    np.testing.assert_allclose(tr.lat, [0.87, 0.8700001, 0.8700002], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(tr.h, [350.0, 351.0, 352.0])
    np.testing.assert_array_equal(tr.roll, 0.01)
    np.testing.assert_array_equal(tr.pitch, -0.02)
    np.testing.assert_allclose(tr.heading, 1.2 - 0.3, atol=1e-15)  # platform - wander
    # x along the wander axis at azimuth -0.3 from north: (cos 0.3, -sin 0.3, down)
    np.testing.assert_allclose(tr.vel_ned, [[np.cos(0.3), -np.sin(0.3), -0.5]] * 3, atol=1e-15)


def test_sbet_wander_quarter_turn(tmp_path):
    """Wander angle 90 deg: platform heading 0 is true west; so is the wander x axis."""
    rec = [struct.pack("<17d", t, LAT0, LON0, 100.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, np.pi / 2,
                       0, 0, 0, 0, 0, 0) for t in (10.0, 11.0)]
    p = tmp_path / "w.out"
    p.write_bytes(b"".join(rec))
    tr = read_sbet(p)
    np.testing.assert_allclose(tr.heading, -np.pi / 2)
    np.testing.assert_allclose(tr.vel_ned, [[0.0, -2.0, 0.0]] * 2, atol=1e-15)


def test_sbet_velocity_rotation_consistent_with_motion(tmp_path):
    """Straight line at true heading 30 deg, 60 m/s, a varying wander angle: the aircraft
    moves along its body x axis, i.e. at the platform heading in the wander frame."""
    t = 400000.0 + np.arange(0, 10.0, 0.1)
    psi, v = np.radians(30.0), 60.0
    s = v * (t - t[0])
    xyz = local_to_ecef(np.column_stack([s * np.sin(psi), s * np.cos(psi), np.full(t.size, 900.0)]))
    lat, lon, h = ecef_to_geodetic(xyz)
    alpha = 0.4 + 0.05 * (t - t[0])
    platform = psi + alpha
    z = np.zeros(t.size)
    p = tmp_path / "line.out"
    p.write_bytes(sbet_bytes([t, lat, lon, h, v * np.cos(platform), v * np.sin(platform), z,
                              z, z, platform, alpha, z, z, z, z, z, z]))
    tr = read_sbet(p)
    np.testing.assert_allclose(tr.heading, psi, atol=1e-12)
    # NED velocity from the positions themselves, in each record's NED frame
    v_ecef = np.gradient(xyz, t, axis=0)
    v_ned = np.einsum("nji,nj->ni", r_n2e(lat, lon), v_ecef)
    np.testing.assert_allclose(tr.vel_ned, v_ned, atol=0.02)  # frames differ by < 2e-4 rad over 600 m
    assert tr.uses_velocities and not tr.warnings


def test_truncated_sbet(tmp_path):
    z = np.zeros(10)
    p = tmp_path / "t.out"
    p.write_bytes(sbet_bytes([np.arange(10.0)] + [z] * 16) + b"\0" * 48)
    with pytest.raises(TrajectoryError) as e:
        read_sbet(p)
    msg = str(e.value)
    assert str(p) in msg and "1408 bytes" in msg and "136" in msg
    assert "10 records" in msg and "48 bytes left over" in msg


def test_empty_sbet(tmp_path):
    p = tmp_path / "e.out"
    p.write_bytes(b"")
    with pytest.raises(TrajectoryError, match="empty"):
        read_sbet(p)


@pytest.mark.parametrize("field,col,value", [("lat", 1, np.nan), ("h", 3, np.inf), ("time", 0, np.nan)])
def test_sbet_non_finite(tmp_path, field, col, value):
    n = 6
    cols = [np.arange(n, dtype=float)] + [np.zeros(n)] * 16
    cols[col] = cols[col].copy()
    cols[col][2] = value
    p = tmp_path / "nan.out"
    p.write_bytes(sbet_bytes(cols))
    with pytest.raises(TrajectoryError) as e:
        read_sbet(p)
    msg = str(e.value)
    assert str(p) in msg and "record 3 of 6" in msg and f"field {field}" in msg


def test_non_monotonic_time():
    with pytest.raises(TrajectoryError) as e:
        simple_traj(np.array([10.0, 11.0, 12.0, 12.0, 13.0]))
    msg = str(e.value)
    assert "test.out" in msg and "not strictly increasing" in msg
    assert "record 4" in msg and "12.0" in msg and "record 3" in msg
    with pytest.raises(TrajectoryError, match="record 3 has time 10.5"):
        simple_traj(np.array([10.0, 11.0, 10.5]))


@pytest.mark.parametrize("field,value", [("lat", 50.0), ("lon", 8.0 + 360.0), ("roll", 5.0),
                                         ("pitch", 3.0), ("heading", 270.0)])
def test_degrees_where_radians_expected(field, value):
    t = np.arange(4.0)
    with pytest.raises(TrajectoryError) as e:
        simple_traj(t, **{field: np.full(4, value)})
    msg = str(e.value)
    assert "looks like degrees" in msg and f"field {field}" in msg and "record 1" in msg


def test_absurd_magnitudes():
    with pytest.raises(TrajectoryError, match=r"field time is -2.7e\+154 s at record 1"):
        simple_traj(np.array([-2.7e154, 1.0, 2.0]))
    with pytest.raises(TrajectoryError, match="field h is 1e\+09 m at record 2"):
        simple_traj(np.arange(3.0), h=np.array([0.0, 1e9, 0.0]))
    with pytest.raises(TrajectoryError, match="field vel_e is 100000 m/s at record 2"):
        simple_traj(np.arange(3.0), vel_ned=np.array([[0, 0, 0], [0, 1e5, 0], [0, 0, 0]]))


def test_too_few_records_and_lengths():
    with pytest.raises(TrajectoryError, match="at least 2"):
        simple_traj(np.array([1.0]))
    with pytest.raises(TrajectoryError, match="field h has 3 values"):
        simple_traj(np.arange(4.0), h=np.zeros(3))


def test_write_read_sbet_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    t = 1000.0 + np.arange(50) * 0.005
    vel = rng.normal(size=(50, 3))
    tr = simple_traj(t, roll=rng.uniform(-0.1, 0.1, 50), heading=rng.uniform(-3, 3, 50), vel_ned=vel)
    p = write_sbet(tmp_path / "rt.out", tr)
    raw = np.fromfile(p, dtype="<f8").reshape(-1, 17)  # independent look at the bytes
    np.testing.assert_array_equal(raw[:, 0], t)
    np.testing.assert_array_equal(raw[:, 10], 0.0)
    back = read_sbet(p)
    for name in ("time", "lat", "lon", "h", "roll", "pitch", "heading"):
        np.testing.assert_array_equal(getattr(back, name), getattr(tr, name))
    np.testing.assert_array_equal(back.vel_ned, vel)
    assert not list(tmp_path.glob("*.part"))


# --- interpolation -------------------------------------------------------------------
R, V = 1000.0, 60.0
W = V / R


def analytic(t):
    """A right turn of 1 km radius at 60 m/s with climbing, and a smooth attitude."""
    u = t - 400000.0
    enu = np.column_stack([R * np.sin(W * u), R * np.cos(W * u), 800.0 + 30.0 * np.sin(0.2 * u)])
    d_enu = np.column_stack([R * W * np.cos(W * u), -R * W * np.sin(W * u), 6.0 * np.cos(0.2 * u)])
    pos = local_to_ecef(enu)
    vel = d_enu @ r_enu2e(LAT0, LON0).T
    roll = 0.1 + 0.3 * np.sin(0.5 * u)
    pitch = 0.05 * np.cos(0.3 * u)
    heading = np.mod(np.pi / 2 + W * u + 0.02 * np.sin(1.1 * u) + np.pi, 2 * np.pi) - np.pi
    return pos, vel, roll, pitch, heading


def analytic_traj(with_velocities, rate=200.0, duration=60.0):
    t = 400000.0 + np.arange(0.0, duration + 1e-9, 1.0 / rate)
    pos, vel, roll, pitch, heading = analytic(t)
    lat, lon, h = ecef_to_geodetic(pos)
    vel_ned = np.einsum("nji,nj->ni", r_n2e(lat, lon), vel) if with_velocities else None
    return Trajectory(time=t, lat=lat, lon=lon, h=h, roll=roll, pitch=pitch, heading=heading,
                      vel_ned=vel_ned, source="analytic")


@pytest.mark.parametrize("with_velocities", [True, False])
def test_interpolation_accuracy(with_velocities):
    tr = analytic_traj(with_velocities)
    assert np.ptp(np.unwrap(tr.heading)) > 3.5  # the turn crosses +-pi
    assert tr.uses_velocities == with_velocities
    rng = np.random.default_rng(7)
    tq = rng.uniform(tr.time[0], tr.time[-1], 20000)
    st = tr.interpolate(tq)
    pos, _, roll, pitch, heading = analytic(tq)
    assert st.valid.all()
    err = np.linalg.norm(st.pos_ecef - pos, axis=1)
    assert err.max() < 1e-3
    np.testing.assert_allclose(geodetic_to_ecef(st.lat, st.lon, st.h), st.pos_ecef, rtol=0, atol=1e-6)
    _, _, h_true = ecef_to_geodetic(pos)
    assert np.abs(st.h - h_true).max() < 1e-3
    assert np.abs(st.roll - roll).max() < 1e-5
    assert np.abs(st.pitch - pitch).max() < 1e-5
    dh = np.angle(np.exp(1j * (st.heading - heading)))
    assert np.abs(dh).max() < 1e-5
    assert np.all(np.abs(st.heading) <= np.pi)


def test_attitude_near_a_sharp_change():
    """A roll-rate step (0 -> 0.5 rad/s) between records: the cubic's error stays local."""
    t = 400000.0 + np.arange(0.0, 4.0 + 1e-9, 0.005)
    tk = 400002.0025                                    # between two records
    roll = lambda u: 0.5 * np.clip(u - tk, 0.0, None)   # noqa: E731
    tr = simple_traj(t, roll=roll(t))
    tq = np.random.default_rng(2).uniform(t[0], t[-1], 20000)
    err = np.abs(tr.interpolate(tq).roll - roll(tq))
    far = np.abs(tq - tk) > 0.05                        # ten records away
    assert err[far].max() < 1e-5
    assert err.max() < 0.5 * 0.005                      # even next to the kink: < rate jump x spacing


def test_interpolation_outside_is_invalid():
    tr = analytic_traj(True, duration=2.0)
    t0, t1 = tr.time_range()
    st = tr.interpolate(np.array([t0 - 0.1, t0, 0.5 * (t0 + t1), t1, t1 + 1e-3, np.nan]))
    np.testing.assert_array_equal(st.valid, [False, True, True, True, False, False])
    for v in (st.lat, st.h, st.roll, st.heading, st.pos_ecef[:, 0]):
        assert np.isnan(v[[0, 4, 5]]).all() and np.isfinite(v[[1, 2, 3]]).all()
    np.testing.assert_allclose(st.pos_ecef[1], tr.pos_ecef()[0], atol=1e-9)


def test_inconsistent_velocities_fall_back_to_spline():
    good = analytic_traj(True, duration=5.0)
    bad = Trajectory(time=good.time, lat=good.lat, lon=good.lon, h=good.h, roll=good.roll,
                     pitch=good.pitch, heading=good.heading, vel_ned=-good.vel_ned, source="bad")
    assert not bad.uses_velocities
    assert "velocities disagree" in bad.warnings[0]
    tq = np.linspace(good.time[0], good.time[-1], 999)
    pos, *_ = analytic(tq)
    assert np.linalg.norm(bad.interpolate(tq).pos_ecef - pos, axis=1).max() < 1e-3


def test_velocity_from_positions_when_missing():
    tr = analytic_traj(False, duration=5.0)
    ref = analytic_traj(True, duration=5.0)
    np.testing.assert_allclose(tr.velocity_ned(), ref.vel_ned, atol=1e-4)


# --- coverage --------------------------------------------------------------------------
def gap_traj():
    t = np.concatenate([np.arange(100.0, 150.5, 0.5), np.arange(155.0, 200.5, 0.5)])
    return simple_traj(t)


def test_coverage_gaps_and_partial():
    tr = gap_traj()
    t = np.array([90.0, 95.0, 120.0, 120.25, 151.0, 152.0, 154.9, 160.0, 200.0, 210.0, np.nan])
    inside, rep = tr.coverage(t, max_gap_s=2.0, name="s1")
    np.testing.assert_array_equal(inside, [0, 0, 1, 1, 0, 0, 0, 1, 1, 0, 0])
    assert (rep["points"], rep["inside"], rep["before"], rep["after"], rep["in_gaps"],
            rep["non_finite"]) == (11, 4, 2, 1, 3, 1)
    assert rep["gaps"] == [{"start": 150.0, "end": 155.0, "length_s": 5.0, "points": 3}]
    assert rep["trajectory_range"] == (100.0, 200.0)
    # a limit above the gap's length accepts the points in it
    inside, rep = tr.coverage(t, max_gap_s=6.0)
    assert rep["in_gaps"] == 0 and rep["inside"] == 7 and rep["gaps"] == []


def test_coverage_all_outside():
    tr = gap_traj()
    with pytest.raises(TrajectoryError) as e:
        tr.coverage(np.array([300.0, 310.0]), max_gap_s=1.0, name="strip_3")
    msg = str(e.value)
    assert "strip_3" in msg and "300.000 .. 310.000" in msg and "100.000 .. 200.000" in msg
    assert "2 after" in msg
    with pytest.raises(TrajectoryError, match="3 in gaps"):
        tr.coverage(np.array([151.0, 152.0, 153.0]), max_gap_s=1.0)


def test_subset_and_time_range():
    tr = simple_traj(np.arange(0.0, 10.0, 1.0))
    assert tr.time_range() == (0.0, 9.0)
    s = tr.subset(2.5, 5.0)
    np.testing.assert_array_equal(s.time, [2.0, 3.0, 4.0, 5.0])
    np.testing.assert_array_equal(tr.subset(2.5, 5.5).time, [2.0, 3.0, 4.0, 5.0, 6.0])
    assert tr.subset(-5, 100).n == 10
    with pytest.raises(TrajectoryError, match="fewer than 2 records"):
        tr.subset(20.0, 30.0)


# --- ASCII -------------------------------------------------------------------------------
ASCII_GEO = """# exported by some tool
time lat lon h roll pitch heading
1000.0 50.0 8.0 500.0 1.0 -2.0 90.0
1000.5 50.0001 8.0002 501.0 1.5 -2.5 91.0

1001.0 50.0002 8.0004 502.0 2.0 -3.0 179.5
"""


def test_ascii_geodetic_degrees(tmp_path):
    p = tmp_path / "traj.txt"
    p.write_text(ASCII_GEO)
    tr = read_ascii(p)
    np.testing.assert_array_equal(tr.time, [1000.0, 1000.5, 1001.0])
    np.testing.assert_allclose(np.degrees(tr.lat), [50.0, 50.0001, 50.0002], atol=1e-12)
    np.testing.assert_allclose(np.degrees(tr.lon), [8.0, 8.0002, 8.0004], atol=1e-12)
    np.testing.assert_array_equal(tr.h, [500.0, 501.0, 502.0])
    np.testing.assert_allclose(np.degrees(tr.roll), [1.0, 1.5, 2.0])
    np.testing.assert_allclose(np.degrees(tr.heading), [90.0, 91.0, 179.5])
    assert tr.vel_ned is None and tr.source == str(p)


def test_ascii_named_columns_csv_radians_and_velocity(tmp_path):
    text = ("date,GPSTime,Lon,Lat,Height,Heading,Pitch,Roll,VN,VE,VD\n"
            "2024-05-01, 200.0, 0.14, 0.87, 300.0, 1.0, 0.01, 0.02, 10.0, 1.0, 0.0\n"
            "2024-05-01, 201.0, 0.1400001, 0.8700002, 301.0, 1.1, 0.01, 0.02, 10.0, 1.0, 0.5\n")
    p = tmp_path / "t.csv"
    p.write_text(text)
    cols = {"time": "gpstime", "lat": "Lat", "lon": "Lon", "h": "Height", "roll": "Roll",
            "pitch": "Pitch", "heading": "Heading", "vel_n": "VN", "vel_e": "VE", "vel_d": "VD"}
    tr = read_ascii(p, columns=cols, angle_units="rad")
    np.testing.assert_array_equal(tr.lat, [0.87, 0.8700002])
    np.testing.assert_array_equal(tr.heading, [1.0, 1.1])
    np.testing.assert_array_equal(tr.roll, [0.02, 0.02])
    np.testing.assert_array_equal(tr.vel_ned, [[10.0, 1.0, 0.0], [10.0, 1.0, 0.5]])
    with pytest.raises(TrajectoryError, match="'Alt' for h is not in the header"):
        read_ascii(p, columns=dict(cols, h="Alt"), angle_units="rad")


def test_ascii_errors_name_the_line(tmp_path):
    p = tmp_path / "bad.txt"
    p.write_text(ASCII_GEO.replace("501.0", "5O1.0"))
    with pytest.raises(TrajectoryError) as e:
        read_ascii(p)
    assert str(p) in str(e.value) and "line 4" in str(e.value) and "'5O1.0'" in str(e.value)
    assert "column 3 (h)" in str(e.value)
    p.write_text(ASCII_GEO.replace("1.5 -2.5 91.0", ""))
    with pytest.raises(TrajectoryError, match=r"line 4 has 4 columns; roll is column 4"):
        read_ascii(p)
    with pytest.raises(TrajectoryError, match="no column given for heading"):
        read_ascii(p, columns={"time": 0, "lat": 1, "lon": 2, "h": 3, "roll": 4, "pitch": 5})
    with pytest.raises(TrajectoryError, match="unknown trajectory column key"):
        read_ascii(p, columns={"time": 0, "lat": 1, "lon": 2, "h": 3, "roll": 4, "pitch": 5,
                               "heading": 6, "yaw": 7})
    # a corrupt first data line is reported, not skipped as a header
    p.write_text("Project: calibration flight\n" + ASCII_GEO.replace("1000.0 50.0 8.0", "1000.0 5O.0 8.0"))
    with pytest.raises(TrajectoryError, match=r"line 4: column 1 \(lat\) is '5O.0'"):
        read_ascii(p)
    q = tmp_path / "deg.txt"
    q.write_text(ASCII_GEO)
    with pytest.raises(TrajectoryError, match="looks like degrees"):
        read_ascii(q, angle_units="rad")


def test_ascii_projected_and_grid_heading(tmp_path):
    from osgeo import osr

    lat = np.array([50.0, 50.001, 50.002])
    lon = np.array([12.0, 12.001, 12.002])  # 3 degrees east of zone 32's central meridian
    src, dst = osr.SpatialReference(), osr.SpatialReference()
    src.ImportFromEPSG(4326)
    dst.ImportFromEPSG(32632)
    src.SetAxisMappingStrategy(osr.OAMS_TRADITIONAL_GIS_ORDER)
    dst.SetAxisMappingStrategy(osr.OAMS_TRADITIONAL_GIS_ORDER)
    en = np.array(osr.CoordinateTransformation(src, dst).TransformPoints(np.column_stack([lon, lat])))
    lines = [f"{100 + i}.0 {en[i, 0]:.4f} {en[i, 1]:.4f} 400.0 0.0 0.0 45.0" for i in range(3)]
    p = tmp_path / "utm.txt"
    p.write_text("\n".join(lines) + "\n")
    tr = read_ascii(p, position="projected", crs="EPSG:32632")
    np.testing.assert_allclose(np.degrees(tr.lat), lat, atol=1e-8)  # 0.1 mm of rounding
    np.testing.assert_allclose(np.degrees(tr.lon), lon, atol=1e-8)
    np.testing.assert_allclose(np.degrees(tr.heading), 45.0)
    g = read_ascii(p, position="projected", crs="EPSG:32632", heading_is="grid")
    gamma = np.degrees(np.arctan(np.tan(np.radians(lon - 9.0)) * np.sin(np.radians(lat))))
    assert np.all(gamma > 2.2)
    np.testing.assert_allclose(np.degrees(g.heading), 45.0 + gamma, atol=1e-4)
    p.write_text(p.read_text().replace(" 45.0", " 359.0"))  # crosses north after the convergence
    g = read_ascii(p, position="projected", crs="EPSG:32632", heading_is="grid")
    np.testing.assert_allclose(np.degrees(g.heading), gamma - 1.0, atol=1e-4)
    with pytest.raises(TrajectoryError, match="needs the trajectory's CRS"):
        read_ascii(p, position="projected")


def test_read_trajectory_auto(tmp_path):
    a = tmp_path / "t.txt"
    a.write_text(ASCII_GEO)
    assert read_trajectory(a).n == 3
    t = np.arange(5.0)
    z = np.zeros(5)
    b = tmp_path / "t.out"
    b.write_bytes(sbet_bytes([t, z + 0.8, z + 0.1, z + 100] + [z] * 13))
    tr = read_trajectory(b)
    assert tr.n == 5 and tr.vel_ned is not None
    c = tmp_path / "cut.out"
    c.write_bytes(b.read_bytes()[:-10])
    with pytest.raises(TrajectoryError, match="not a multiple of the 136-byte SBET record"):
        read_trajectory(c)
    with pytest.raises(TrajectoryError, match="not auto, sbet, trj or ascii"):
        read_trajectory(a, fmt="pos")


def test_mutated_sbet_gives_clear_errors(tmp_path):
    """Random bytes in or cut from an SBET: TrajectoryError or a valid trajectory, nothing else."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    t = np.arange(40.0)
    z = np.zeros(40)
    src = sbet_bytes([t, z + 0.8, z + 0.1, z + 100.0] + [z] * 13)
    path = tmp_path / "m.out"

    @settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(st.integers(0, len(src) - 1), st.binary(min_size=1, max_size=8), st.booleans())
    def check(pos, chunk, cut):
        path.write_bytes(src[:pos] if cut else src[:pos] + chunk + src[pos + len(chunk):])
        try:
            tr = read_trajectory(path)
        except TrajectoryError:
            return
        st_ = tr.interpolate(tr.time[:5])
        assert st_.valid.all()

    check()
