"""Synthetic inputs for the benchmarks: a flight line with its trajectory, a strip of any
size written chunk by chunk, and a roof/terrain scene with known planes.

Everything goes through the core's own model (plugin.core.geo.sensor, Trajectory), so
the strips are consistent with their trajectory: correcting with the a priori sensor model
moves no point.
"""

import os

import numpy as np

from plugin.core.geo.crs import CrsTransformer
from plugin.core.geo.ellipsoid import ecef_to_geodetic
from plugin.core.geo.frames import LocalFrame
from plugin.core.geo.rotations import r_n2e
from plugin.core.geo.sensor import SensorModel, forward_ecef
from plugin.core.io.las import crs_to_wkt
from plugin.core.io.trajectory import Trajectory

CRS = "EPSG:32632"           # UTM 32N; the origin lies on its central meridian
LAT0, LON0 = np.radians(48.0), np.radians(9.0)
T0 = 300000.0                # GPS seconds of week
SPEED = 60.0                 # m/s, flying east
HEIGHT = 1000.0              # flying height above the ellipsoid, m
GROUND = 300.0               # mean terrain height, m
PRF = 200_000.0              # pulses per second
LINE_RATE = 100.0            # scan lines per second (zig-zag)
FOV = np.radians(30.0)       # half field of view
TRAJ_RATE = 200.0            # trajectory records per second
#: std of the second difference of roll, pitch, heading between records of a real 200 Hz SBET, deg
SBET_ROUGHNESS_DEG = (0.008, 0.002, 0.0009)

SENSOR_APRIORI = SensorModel.from_degrees(lever_arm=(0.12, -0.05, 0.25))
SENSOR_NEW = SensorModel.from_degrees(lever_arm=(0.12, -0.05, 0.25), boresight_deg=(0.01, -0.02, 0.015),
                                          range_bias=0.05)


def frame():
    return LocalFrame(LAT0, LON0, 0.0)


def flight_trajectory(duration_s, rough=True, seed=0):
    """A flight line sampled at TRAJ_RATE, one second beyond each end, with velocities: east at
    SPEED with gentle roll/pitch/heading oscillations and (``rough``) white noise on the angles
    making the records as rough as a real SBET's (second differences of SBET_ROUGHNESS_DEG:
    white noise of std s has second differences of std s sqrt(6))."""
    t = T0 - 1.0 + np.arange(int((duration_s + 2.0) * TRAJ_RATE) + 1) / TRAJ_RATE
    s = t - T0
    w = 2 * np.pi * 0.1
    pos_l = np.column_stack([-0.5 * SPEED * duration_s + SPEED * s, 3.0 * np.sin(w * s),
                             HEIGHT + 2.0 * np.sin(0.5 * w * s)])
    vel_l = np.column_stack([np.full_like(s, SPEED), 3.0 * w * np.cos(w * s), 1.0 * w * np.cos(0.5 * w * s)])
    fr = frame()
    lat, lon, h = ecef_to_geodetic(fr.to_ecef(pos_l))
    vel_ned = np.einsum("nji,nj->ni", r_n2e(lat, lon), vel_l @ fr.r_l2e.T)
    heading = np.arctan2(vel_ned[:, 1], vel_ned[:, 0]) + np.radians(1.5) * np.sin(0.7 * w * s)
    roll = np.radians(2.0) * np.sin(w * s)
    pitch = np.radians(1.0) + np.radians(0.5) * np.cos(0.8 * w * s)
    if rough:
        rng = np.random.default_rng(seed)
        roll, pitch, heading = (a + rng.normal(0.0, np.radians(r) / np.sqrt(6.0), t.size)
                                for a, r in zip((roll, pitch, heading), SBET_ROUGHNESS_DEG))
    return Trajectory(time=t, lat=lat, lon=lon, h=h, roll=roll, pitch=pitch, heading=heading,
                      vel_ned=vel_ned, source="synthetic flight" + (" (rough as an SBET)" if rough else ""))


def _points(traj, crs, i0, i1, rng):
    """Pulses i0..i1: times, CRS coordinates and scan angles (deg), a priori model."""
    i = np.arange(i0, i1)
    t = T0 + i / PRF
    phase = (t - T0) * LINE_RATE
    theta = FOV * (4.0 * np.abs(phase - np.floor(phase + 0.5)) - 1.0)   # triangle wave
    st = traj.interpolate(t)
    agl = HEIGHT - GROUND - 5.0 * np.sin(t * 0.9) + rng.normal(0.0, 0.03, t.size)
    rho = agl / (np.cos(theta + st.roll) * np.cos(st.pitch))
    p = forward_ecef(st.pos_ecef, st.lat, st.lon, st.roll, st.pitch, st.heading, rho, theta, SENSOR_APRIORI)
    e, n, h = crs.from_ecef(p)
    return t, e, n, h, np.degrees(theta)


def write_strip(path, n_points, chunk=1_000_000, seed=0, rough=True):
    """Write a LAS (or LAZ, by extension) flight strip of ``n_points`` chunk by chunk (memory
    bounded). Returns (path, trajectory). Point format 1, GPS week seconds, CRS as WKT VLR;
    ``rough``: the trajectory as rough as a real SBET (:func:`flight_trajectory`)."""
    import laspy
    from laspy.vlrs.known import WktCoordinateSystemVlr

    duration = n_points / PRF
    traj = flight_trajectory(duration, rough=rough, seed=seed)
    crs = CrsTransformer(CRS)
    rng = np.random.default_rng(seed)
    e0, n0 = crs.from_geodetic(np.array([LAT0]), np.array([LON0]))
    header = laspy.LasHeader(version="1.2", point_format=1)
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.array([np.floor(e0[0] / 1000) * 1000, np.floor(n0[0] / 1000) * 1000, 0.0])
    header.vlrs.append(WktCoordinateSystemVlr(crs_to_wkt(CRS)))
    header.generating_software = "StripCal bench"
    tmp = path + ".part"
    with laspy.open(tmp, mode="w", header=header, do_compress=path.lower().endswith(".laz")) as w:
        for a in range(0, n_points, chunk):
            b = min(a + chunk, n_points)
            t, e, n, h, ang = _points(traj, crs, a, b, rng)
            rec = laspy.ScaleAwarePointRecord.zeros(b - a, header=header)
            rec.x, rec.y, rec.z = e, n, h
            rec.gps_time = t
            rec.scan_angle_rank = np.round(ang).astype(np.int8)
            rec.intensity = rng.integers(20, 400, b - a).astype(np.uint16)
            rec.return_number = np.ones(b - a, np.uint8)
            rec.number_of_returns = np.ones(b - a, np.uint8)
            rec.point_source_id = np.ones(b - a, np.uint16)
            w.write_points(rec)
    os.replace(tmp, path)
    return path, traj


# --- plane scene ----------------------------------------------------------------------
def plane_scene(n_points, seed=0, noise=0.03, clutter=0.05, scale=1.0):
    """A scene in a local ENU frame with known planes: gently tilted terrain facets and
    gable roofs (two faces each) on a grid, plus a share ``clutter`` of unstructured points
    (vegetation); ``scale`` shrinks the layout (400 m square at 1). Returns (xyz (N, 3), label (N,) plane index or -1, planes (P, 4) as
    s1, s2, s3, s4 with the normal up)."""
    rng = np.random.default_rng(seed)
    planes, patches = [], []   # patches: (plane index, x0, x1, y0, y1, area)

    def add(normal, point, box):
        nrm = np.asarray(normal, float)
        nrm /= np.linalg.norm(nrm)
        planes.append(np.append(nrm, -nrm @ np.asarray(point, float)))
        patches.append((len(planes) - 1,) + tuple(box))

    # terrain: 4 x 4 facets of 100 m with slopes up to ~8 degrees
    size = 100.0 * scale
    for i in range(4):
        for j in range(4):
            slope = np.radians(rng.uniform(1.0, 8.0))
            az = rng.uniform(0, 2 * np.pi)
            nrm = [np.sin(slope) * np.sin(az), np.sin(slope) * np.cos(az), np.cos(slope)]
            c = [(i + 0.5) * size, (j + 0.5) * size, rng.uniform(-3, 3)]
            add(nrm, c, (i * size, (i + 1) * size, j * size, (j + 1) * size))
    terrain = list(range(len(planes)))
    # gable roofs: 3 x 3 buildings of 24 x 14 m, ridge along x, pitch 20-40 degrees, 8-12 m high
    roofs = []
    for i in range(3):
        for j in range(3):
            cx, cy = (60.0 + i * 140.0) * scale, (60.0 + j * 140.0) * scale
            pitch = np.radians(rng.uniform(20, 40))
            eave = rng.uniform(8.0, 12.0)
            half, length = 7.0 * scale, 12.0 * scale
            for side in (-1, 1):
                nrm = [0.0, -side * np.sin(pitch), np.cos(pitch)]
                p = [cx, cy + side * half, eave]
                y0, y1 = sorted((cy, cy + side * half))
                add(nrm, p, (cx - length, cx + length, y0, y1))
                roofs.append(len(planes) - 1)
    # sample points: density equal everywhere, roofs replace the terrain beneath them
    n_struct = int(n_points * (1 - clutter))
    xy = rng.uniform(0, 4 * size, (n_struct, 2))
    label = np.full(n_struct, -1)
    fi = np.clip((xy[:, 0] // size).astype(int), 0, 3)
    fj = np.clip((xy[:, 1] // size).astype(int), 0, 3)
    label[:] = np.array(terrain)[fi * 4 + fj]
    for k in roofs:
        _, x0, x1, y0, y1 = patches[k]
        inside = (xy[:, 0] >= x0) & (xy[:, 0] < x1) & (xy[:, 1] >= y0) & (xy[:, 1] < y1)
        label[inside] = k
    pl = np.array(planes)
    s = pl[label]
    z = -(s[:, 0] * xy[:, 0] + s[:, 1] * xy[:, 1] + s[:, 3]) / s[:, 2]
    xyz = np.column_stack([xy, z])
    xyz += rng.normal(0.0, noise, xyz.shape) * np.array([0.5, 0.5, 1.0])
    n_clut = n_points - n_struct
    # vegetation: blobs 2-15 m above the terrain
    cxy = rng.uniform(0, 4 * size, (n_clut, 2))
    cl = np.array(terrain)[np.clip((cxy[:, 0] // size).astype(int), 0, 3) * 4
                           + np.clip((cxy[:, 1] // size).astype(int), 0, 3)]
    sc = pl[cl]
    cz = -(sc[:, 0] * cxy[:, 0] + sc[:, 1] * cxy[:, 1] + sc[:, 3]) / sc[:, 2] + rng.uniform(2, 15, n_clut)
    xyz = np.vstack([xyz, np.column_stack([cxy, cz])])
    label = np.concatenate([label, np.full(n_clut, -1)])
    perm = rng.permutation(xyz.shape[0])
    return xyz[perm], label[perm], pl
