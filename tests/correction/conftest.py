"""Helpers shared by the correction tests: a simulated flight over a UTM strip, LAS files of it."""

import datetime
from types import SimpleNamespace
from uuid import UUID

import laspy
import numpy as np
from plugin.core.geo.crs import CrsTransformer
from plugin.core.geo.ellipsoid import ecef_to_geodetic
from plugin.core.geo.frames import LocalFrame
from plugin.core.geo.sensor import SensorModel, forward_ecef

LAT0, LON0 = np.radians(47.2), np.radians(8.4)
FRAME = LocalFrame(LAT0, LON0, 0.0)
CRS = CrsTransformer("EPSG:32632")
GPS_WEEK = 2250
APRIORI = SensorModel.from_degrees(lever_arm=(0.1, -0.2, 0.3), mounting_deg=(0.0, 0.0, 0.0))
TRUE = SensorModel.from_degrees(lever_arm=(0.1, -0.2, 0.3), boresight_deg=(0.05, -0.03, 0.1),
                                  range_bias=0.08, scan_angle_bias_deg=0.0)
TRUE2 = SensorModel.from_degrees(lever_arm=(0.1, -0.2, 0.3), boresight_deg=(-0.04, 0.02, -0.06),
                                   range_bias=-0.05)


class Line:
    """Analytic trajectory: straight flight at 60 m/s, 1000 m up, wobbling attitude, covering [t0, t1]."""

    def __init__(self, heading, t0, t1, start=(-300.0, -300.0)):
        self.h0, self.t0, self.t1, self.start = heading, t0, t1, start

    def interpolate(self, t):
        t = np.asarray(t, dtype=float)
        s = 60.0 * (t - self.t0)
        loc = np.column_stack([self.start[0] + s * np.sin(self.h0), self.start[1] + s * np.cos(self.h0),
                               np.full(t.shape, 1000.0)])
        pos = FRAME.to_ecef(loc)
        lat, lon, h = ecef_to_geodetic(pos)
        return SimpleNamespace(
            lat=lat, lon=lon, h=h, pos_ecef=pos,
            roll=0.02 * np.sin(0.5 * t), pitch=0.01 * np.cos(0.3 * t) + 0.005,
            heading=self.h0 + 0.004 * np.sin(0.2 * t),
            valid=(t >= self.t0) & (t <= self.t1))


def observe(traj, t, rng):
    """Measured range/angle of each pulse and the state, for times t."""
    theta = np.radians(20.0) * (2.0 * ((t * 37.0) % 1.0) - 1.0)
    rho = 1000.0 / np.cos(theta) + rng.normal(0.0, 3.0, t.size)
    return rho, theta, traj.interpolate(t)


def georef(st, rho, theta, sensor):
    p = forward_ecef(st.pos_ecef, st.lat, st.lon, st.roll, st.pitch, st.heading, rho, theta, sensor)
    return np.column_stack(CRS.from_ecef(p))


def make_las(path, xyz, gps_time, rng, version="1.2", fmt=1, compress=False, psid=None, offsets=None,
             adjusted=False, scales=(0.001, 0.001, 0.001), crs_wkt=None):
    header = laspy.LasHeader(point_format=fmt, version=version)
    header.add_extra_dim(laspy.ExtraBytesParams(name="reflectance", type=np.float32))
    header.scales = np.array(scales, dtype=float)
    header.offsets = np.round(xyz.min(axis=0)) if offsets is None else np.asarray(offsets)
    header.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(crs_wkt or CRS.wkt))
    header.vlrs.append(laspy.VLR(user_id="StripCalTest", record_id=7, description="kept", record_data=b"hello vlr"))
    header.system_identifier = "TEST SCANNER 1"
    header.generating_software = "test_correction"
    header.creation_date = datetime.date(2023, 2, 14)
    header.file_source_id = 42
    header.uuid = UUID("12345678-1234-5678-1234-567812345678")
    if version == "1.4":
        header.global_encoding.wkt = True
    if adjusted:
        header.global_encoding.gps_time_type = laspy.header.GpsTimeType.STANDARD
    las = laspy.LasData(header)
    n = xyz.shape[0]
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.gps_time = gps_time
    las.intensity = rng.integers(0, 65535, n)
    nret = rng.integers(1, 4, n)
    las.number_of_returns = nret
    las.return_number = rng.integers(1, 4, n) % nret + 1
    las.classification = rng.integers(1, 7, n)
    las.user_data = rng.integers(0, 255, n)
    las.point_source_id = np.full(n, 3) if psid is None else psid
    las.reflectance = rng.normal(0, 1, n).astype(np.float32)
    if fmt >= 6:
        las.scan_angle = rng.integers(-3000, 3000, n)
    else:
        las.scan_angle_rank = rng.integers(-20, 20, n)
    if fmt in (3, 7, 8):
        las.red, las.green, las.blue = (rng.integers(0, 65535, n) for _ in range(3))
    if version == "1.4":
        las.evlrs = laspy.vlrs.vlrlist.VLRList([laspy.VLR(user_id="StripCalTest", record_id=99,
                                                          description="an evlr", record_data=b"evlr payload" * 10)])
    las.write(path, do_compress=compress)


def flight(rng, n=6000, heading=np.radians(30.0)):
    traj = Line(heading, 1000.0, 1000.0 + 20.0)
    t = np.sort(rng.uniform(traj.t0, traj.t1, n))
    rho, theta, st = observe(traj, t, rng)
    return traj, t, georef(st, rho, theta, TRUE), georef(st, rho, theta, APRIORI)


def week_seconds(t):
    return t


# --- the fast path against the reference model -----------------------------------------------
# an a priori model that does not fit the data (along-track residuals of decimetres) and a new
# one changing every parameter: the fast path must still follow the reference path exactly
APRIORI_X = SensorModel.from_degrees(lever_arm=(0.1, -0.2, 0.3), mounting_deg=(0.2, -0.1, 0.3),
                                       boresight_deg=(0.01, 0.02, -0.03), range_bias=0.02, range_scale=1e-5,
                                       scan_angle_bias_deg=0.01)


NEW_X = SensorModel.from_degrees(lever_arm=(0.15, -0.1, 0.25), mounting_deg=(0.2, -0.1, 0.3),
                                   boresight_deg=(0.3, -0.2, 0.5), range_bias=-0.07, range_scale=-2e-5,
                                   scan_angle_bias_deg=-0.05)


# --- a trajectory as rough as a real 200 Hz SBET ------------------------------------------
#: standard deviation of the second difference of roll, pitch, heading between 200 Hz records
SBET_ROUGHNESS_DEG = (0.008, 0.002, 0.0009)


def sbet_like(line, rate=200.0, roughness_deg=SBET_ROUGHNESS_DEG, seed=0):
    """``line``'s flight as a :class:`~plugin.core.io.trajectory.Trajectory` of ``rate`` Hz records
    whose attitude carries white noise with the second-difference standard deviations
    ``roughness_deg`` (a white noise of std s has second differences of std s sqrt(6))."""
    from plugin.core.io.trajectory import Trajectory

    rng = np.random.default_rng(seed)
    t = np.arange(line.t0 - 1.0, line.t1 + 1.0, 1.0 / rate)
    st = line.interpolate(t)
    noise = [rng.normal(0.0, np.radians(r) / np.sqrt(6.0), t.size) for r in roughness_deg]
    return Trajectory(time=t, lat=st.lat, lon=st.lon, h=st.h, roll=st.roll + noise[0], pitch=st.pitch + noise[1],
                      heading=st.heading + noise[2], source="rough test flight")


def rough_flight(rng, n=6000, heading=np.radians(30.0), seed=0):
    """As :func:`flight`, with the trajectory as rough as a real SBET."""
    line = Line(heading, 1000.0, 1000.0 + 20.0)
    traj = sbet_like(line, seed=seed)
    t = np.sort(rng.uniform(line.t0, line.t1, n))
    rho, theta, st = observe(traj, t, rng)
    return traj, t, georef(st, rho, theta, TRUE), georef(st, rho, theta, APRIORI)
