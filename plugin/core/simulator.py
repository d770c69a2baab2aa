"""Synthetic calibration flights with known errors: the data of the tests and the demo.

A scene in a local east-north-up frame L (terrain of smooth undulations with a few exactly
planar facets, buildings with gable, hip and flat roofs as convex polyhedra) is scanned by
an oscillating-mirror line scanner (triangle mirror motion) from analytic, smooth flight
lines. Every pulse is cast exactly against the scene with the TRUE sensor model and the
TRUE trajectory; the instrument reports ``rho_measured = rho_true - range_bias + noise`` and
``theta_measured = theta_true - scan_angle_bias + noise``. The strips are written as a
vendor would: forward geo-referencing with the MEASURED trajectory (truth plus slowly
varying errors: what the SBET holds) and the A PRIORI sensor model (zero bore-sight and
biases), then ECEF -> UTM 32N with ellipsoidal heights.

Outputs in ``out_dir``: ``strip_NN.las`` (LAS 1.2 point format 1, GPS seconds of week,
point_source_id = strip number, OGC WKT VLR), ``trajectory.out`` (SBET, 200 Hz, one segment
per line with 5 s margins, wander angle 0), ``truth.json`` (parameters, scene planes, flight
lines with their motion and error series: :func:`flight_states` evaluates them),
``truth_points.npz`` (per strip ``strip_NN_<field>``, in file order: ``x, y, z`` true UTM,
``x_las, y_las, z_las`` the written coordinates before quantisation, ``time``, ``rho_true``,
``theta_true``, ``rho_measured``, ``theta_measured``, ``plane_id`` (-1: no planar face)) and
``config.json`` (a set-up for ``calibrate --config``).
"""

import copy
import datetime
import glob
import json
import os
from dataclasses import dataclass

import numpy as np

from .config import DEFAULTS as CONFIG_DEFAULTS
from .errors import ConfigError
from .georeferencing import (
    CrsTransformer,
    LocalFrame,
    SensorModel,
    ecef_to_geodetic,
    forward_ecef,
    geodetic_to_ecef,
    r_b2n,
    r_n2e,
    scanner_vector,
)
from .progress import ensure

ORIGIN_DEG = (47.4, 8.5, 400.0)          # lat, lon (deg), ellipsoidal height (m) of frame L
EPSG = 32632                              # WGS 84 / UTM zone 32N
GPS_WEEK = 2300                           # Sunday 2024-02-04
FIRST_LINE_S = 3 * 86400 + 9 * 3600       # Wednesday 09:00 GPS time, seconds of week
SBET_RATE_HZ = 200.0
SBET_MARGIN_S = 5.0                       # trajectory beyond each end of a strip
TURN_S = 60.0                             # time between the trajectory segments of two lines
CHUNK_S = 0.25                            # ray-casting chunk (flight seconds)

# line = (azimuth_deg, centre_x_m, centre_y_m, height above z_L = 0 (m), crab_deg)
# (the opposite pair sees the block from both sides, up to 19 deg off nadir: heading and range bias)
_SMALL_LINES = ((90.0, 0.0, 90.0, 550.0, 2.5), (270.0, 0.0, -90.0, 550.0, -1.8),
                (90.0, 0.0, 0.0, 850.0, 3.0), (180.0, -40.0, 0.0, 650.0, 0.1))

_BASE = {
    "pulse_rate_hz": 12000.0,
    "scan_rate_hz": 40.0,
    "half_fov_deg": 20.0,
    "speed_m_s": 60.0,
    "block_half_m": (75.0, 90.0),    # buildings and planar terrain facets in |x|, |y| <= these
    "line_extra_m": 30.0,             # lines run this far beyond the block
    "lines": _SMALL_LINES,
    "n_buildings": 40,                # at most: placement stops when the block is full
    "n_patches": 2,
    "flat": False,
    "terrain_max_slope_deg": 12.0,
    "roof_slope_deg": (15.0, 45.0),
    "boresight_deg": (0.05, -0.08, 0.12),
    "range_bias_m": 0.06,
    "scan_angle_bias_deg": 0.01,
    "lever_arm_m": (0.2, 0.0, -0.3),
    "mounting_deg": (0.0, 0.0, 0.0),
    "range_noise_m": 0.025,
    "scan_angle_noise_deg": 0.00067,
    # slowly varying trajectory errors per line (SBET = truth + these): sinusoids of the periods
    # below (nearly constant over one strip, different between strips), a constant height offset
    "trajectory_drift_m": 0.015,                # east, north, up amplitude
    "trajectory_height_offset_m": 0.02,         # sigma of the constant height offset
    "trajectory_drift_deg": 0.002,              # roll, pitch amplitude (heading 1.5 times)
    "trajectory_drift_period_s": (120.0, 600.0),
}

PRESETS = {
    "small": dict(_BASE),
    "medium": dict(_BASE, pulse_rate_hz=25000.0, block_half_m=(130.0, 130.0), n_buildings=100, n_patches=5,
                   lines=((90.0, 0.0, 60.0, 550.0, 2.5), (270.0, 0.0, -60.0, 550.0, -1.8),
                          (90.0, 0.0, 0.0, 850.0, 3.0), (180.0, -60.0, 0.0, 550.0, 0.1),
                          (0.0, 60.0, 0.0, 550.0, -2.2))),
    "flat": dict(_BASE, flat=True, n_patches=0),
}

#: overrides for a flight whose SBET is the true trajectory (tests that need exact geometry)
NO_TRAJECTORY_ERRORS = {"trajectory_drift_m": 0.0, "trajectory_height_offset_m": 0.0, "trajectory_drift_deg": 0.0}

#: every random amplitude is ``amplitude * U(AMP_LO, 1)``; with a random phase the RMS of such
#: a sinusoid is DRIFT_RMS times the amplitude
AMP_LO = 0.6
DRIFT_RMS = float(np.sqrt((1.0 - AMP_LO ** 3) / (3.0 * (1.0 - AMP_LO)) / 2.0))
#: the per-pulse trajectory noise in config.json: the simulated trajectory has none (its drift
#: changes by a few mm / 0.0004 deg at most within a strip)
TRAJECTORY_NOISE = {"position_noise_m": 0.002, "attitude_noise_deg": 0.0002}

_ROOF_CYCLE = ("gable", "hip", "gable", "flat", "hip")      # 40 % gable, 40 % hip, 20 % flat
_KIND_TERRAIN, _KIND_ROOF, _KIND_WALL = 0, 1, 2
_ABSORBED = -2            # plane id of a face without returns (walls of the flat preset)


# --- small helpers -------------------------------------------------------------------------------
def _series(poly, sines=()):
    """A JSON-able smooth function of tau: c0 + c1 tau + sum a sin(2 pi f tau + phase)."""
    return {"poly": [float(c) for c in poly], "sines": [[float(a), float(f), float(p)] for a, f, p in sines]}


def _eval_series(s, tau, order=0):
    """Value (order 0), first or second derivative of a series at tau."""
    c0, c1 = s["poly"]
    out = np.full_like(tau, c0 if order == 0 else (c1 if order == 1 else 0.0))
    if order == 0:
        out += c1 * tau
    for a, f, p in s["sines"]:
        w = 2.0 * np.pi * f
        arg = w * tau + p
        if order == 0:
            out += a * np.sin(arg)
        elif order == 1:
            out += a * w * np.cos(arg)
        else:
            out -= a * w * w * np.sin(arg)
    return out


def _canonical(normal, d):
    """Plane normal up (s3 >= 0; vertical: s2 > 0, then s1 > 0) per CONVENTIONS.md."""
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    if abs(n[2]) < 1e-12:
        n[2] = 0.0
        flip = n[1] < 0 or (abs(n[1]) < 1e-12 and n[0] < 0)
    else:
        flip = n[2] < 0
    return (-n, -d) if flip else (n, d)


def _plane_record(pid, kind, building, normal, d, polygon):
    n, d = _canonical(normal, d)
    slope = float(np.degrees(np.arccos(np.clip(n[2], -1.0, 1.0))))
    aspect = None if slope < 1e-9 else float(np.degrees(np.arctan2(n[0], n[1])) % 360.0)
    return {"id": int(pid), "kind": kind, "building": building, "normal": [float(v) for v in n],
            "d": float(d), "slope_deg": slope, "aspect_deg": aspect,
            "polygon_l": [[float(v) for v in p] for p in polygon]}


def _axes(azimuth_deg):
    """Unit vectors along (u) and left of (v) an azimuth, in the east-north plane."""
    a = np.radians(azimuth_deg)
    return np.array([np.sin(a), np.cos(a)]), np.array([-np.cos(a), np.sin(a)])


# --- terrain -------------------------------------------------------------------------------------
class _Terrain:
    """Height field z(x, y) in L: waves + Gaussian bumps, blended into planar patches."""

    def __init__(self, spec):
        self.z0 = spec["z0_m"]
        self.waves = np.array(spec["waves"], dtype=float).reshape(-1, 4)
        self.bumps = np.array(spec["bumps"], dtype=float).reshape(-1, 4)
        self.patches = spec["patches"]
        self.plane_id = spec["plane_id"]
        bound = np.abs(self.waves[:, 0]).sum() + np.abs(self.bumps[:, 0]).sum()
        lo, hi = self.z0 - bound, self.z0 + bound
        for p in self.patches:
            u, v = _axes(p["axis_azimuth_deg"])
            a, b = np.array(p["half_size_m"]) + p["margin_m"]
            for su in (-1, 1):
                for sv in (-1, 1):
                    xy = np.asarray(p["centre"]) + su * a * u + sv * b * v
                    z = self._plane_z(p, xy[0], xy[1])
                    lo, hi = min(lo, z), max(hi, z)
        self.zmin, self.zmax = lo - 5.0, hi + 5.0

    @staticmethod
    def _plane_z(p, x, y):
        n1, n2, n3, d = p["plane"]
        return -(n1 * x + n2 * y + d) / n3

    def smooth(self, x, y):
        z = np.full_like(x, self.z0)
        gx = np.zeros_like(x)
        gy = np.zeros_like(x)
        for a, kx, ky, ph in self.waves:
            arg = kx * x + ky * y + ph
            z += a * np.sin(arg)
            c = a * np.cos(arg)
            gx += c * kx
            gy += c * ky
        for a, cx, cy, s in self.bumps:
            dx, dy = x - cx, y - cy
            e = a * np.exp(-(dx * dx + dy * dy) / (2 * s * s))
            z += e
            gx -= e * dx / (s * s)
            gy -= e * dy / (s * s)
        return z, gx, gy

    def height(self, x, y):
        """z, dz/dx, dz/dy and the plane id at (x, y) (-1 off the planar facets)."""
        z, gx, gy = self.smooth(x, y)
        pid = np.full(x.shape, -1 if self.plane_id is None else self.plane_id, dtype=np.int64)
        for p in self.patches:
            (ux, uy), (vx, vy) = _axes(p["axis_azimuth_deg"])
            dx, dy = x - p["centre"][0], y - p["centre"][1]
            u, v = dx * ux + dy * uy, dx * vx + dy * vy
            a, b = p["half_size_m"]
            eu, ev = np.maximum(np.abs(u) - a, 0.0), np.maximum(np.abs(v) - b, 0.0)
            dist = np.hypot(eu, ev)
            m = p["margin_m"]
            q = np.clip(1.0 - dist / m, 0.0, 1.0)
            near = q > 0
            if not near.any():
                continue
            w = q * q * (3.0 - 2.0 * q)
            dw = np.where((q > 0) & (q < 1), -6.0 * q * (1.0 - q) / m, 0.0)   # dw / d dist
            safe = np.where(dist > 0, dist, 1.0)
            gu, gv = eu * np.sign(u) / safe, ev * np.sign(v) / safe
            gdx, gdy = gu * ux + gv * vx, gu * uy + gv * vy                   # grad dist
            n1, n2, n3, _ = p["plane"]
            zp = self._plane_z(p, x, y)
            diff = zp - z
            z = z + w * diff
            gx = gx + w * (-n1 / n3 - gx) + diff * dw * gdx
            gy = gy + w * (-n2 / n3 - gy) + diff * dw * gdy
            pid[dist == 0] = p["plane_id"]
        return z, gx, gy, pid

    def intersect(self, o, d):
        """Ray parameter of the terrain hit: bracketed Newton on f(s) = z_ray - z_terrain, which
        falls monotonically since the rays are steeper than the terrain (one root)."""
        lo = (o[:, 2] - self.zmax) / -d[:, 2]
        hi = (o[:, 2] - self.zmin) / -d[:, 2]
        s = 0.5 * (lo + hi)
        for _ in range(60):
            x, y = o[:, 0] + s * d[:, 0], o[:, 1] + s * d[:, 1]
            z, gx, gy, _ = self.height(x, y)
            fs = o[:, 2] + s * d[:, 2] - z
            lo = np.where(fs > 0, s, lo)
            hi = np.where(fs <= 0, s, hi)
            step = fs / (d[:, 2] - gx * d[:, 0] - gy * d[:, 1])
            new = s - step
            out = (new < lo) | (new > hi)
            new[out] = 0.5 * (lo[out] + hi[out])
            s = new
            if (np.abs(step) < 1e-9).all() and not out.any():
                break
        resid = np.abs(o[:, 2] + s * d[:, 2] - self.height(o[:, 0] + s * d[:, 0], o[:, 1] + s * d[:, 1])[0])
        if resid.max() > 1e-6:
            raise RuntimeError(f"terrain ray casting did not converge (residual {resid.max():.3g} m)")
        return s


def _make_terrain(rng, p, extent):
    """Terrain spec (JSON-able), the planar patches and their plane records."""
    if p["flat"]:
        poly = [[-extent, -extent, 0.0], [extent, -extent, 0.0], [extent, extent, 0.0], [-extent, extent, 0.0]]
        spec = {"z0_m": 0.0, "waves": [], "bumps": [], "patches": [], "plane_id": 0}
        return spec, [_plane_record(0, "terrain", None, [0, 0, 1], 0.0, poly)]
    waves = []
    for _ in range(3):
        lam, az = rng.uniform(250.0, 600.0), rng.uniform(0, 2 * np.pi)
        k = 2 * np.pi / lam
        waves.append([rng.uniform(0.5, 1.0), k * np.sin(az), k * np.cos(az), rng.uniform(0, 2 * np.pi)])
    bumps = [[rng.uniform(-1.0, 1.0), rng.uniform(-1.5, 1.5) * extent / 3, rng.uniform(-1.5, 1.5) * extent / 3,
              rng.uniform(60.0, 150.0)] for _ in range(3)]
    spec = {"z0_m": 0.0, "waves": waves, "bumps": bumps, "patches": [], "plane_id": None}
    g = np.linspace(-extent, extent, 241)
    gx, gy = np.meshgrid(g, g)
    _, sx, sy = _Terrain(spec).smooth(gx, gy)
    scale = np.tan(np.radians(p["terrain_max_slope_deg"])) / np.hypot(sx, sy).max()
    for row in waves + bumps:
        row[0] *= scale
    return spec, []


def _rectangle(c, azimuth_deg, a, b):
    """Corners (4, 2) of a rectangle of half sizes a (along the azimuth) and b."""
    u, v = _axes(azimuth_deg)
    return np.array([c + su * a * u + sv * b * v for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1))])


def _apart(rect, taken, gap):
    """Is rectangle ``rect`` (4, 2) at least ``gap`` from every rectangle in ``taken`` (M, 4, 2)?

    Separating-axis test on the edge normals of both rectangles."""
    if len(taken) == 0:
        return True
    others = np.asarray(taken)
    ax_r = _edge_normals(rect[None])                                   # (1, 2, 2)
    ax_o = _edge_normals(others)                                       # (M, 2, 2)
    sep = np.zeros(others.shape[0], dtype=bool)
    for axes in (np.broadcast_to(ax_r, ax_o.shape), ax_o):
        pr = np.einsum("mad,kd->mak", axes, rect)                      # (M, 2, 4)
        po = np.einsum("mad,mkd->mak", axes, others)
        gap_ab = np.maximum(pr.min(axis=2) - po.max(axis=2), po.min(axis=2) - pr.max(axis=2))
        sep |= (gap_ab >= gap).any(axis=1)
    return bool(sep.all())


def _edge_normals(rects):
    """Unit normals of the first two edges of rectangles (M, 4, 2) -> (M, 2, 2)."""
    e = rects[:, 1:3] - rects[:, 0:2]
    return np.stack([-e[..., 1], e[..., 0]], axis=-1) / np.linalg.norm(e, axis=-1)[..., None]


def _place(rng, p, taken, a, b, gap, attempts=200):
    """A free position and azimuth for an a x b half-size rectangle in the block, or None."""
    bx, by = p["block_half_m"]
    for _ in range(attempts):
        az = float(rng.uniform(0.0, 180.0))
        c = rng.uniform([-bx, -by], [bx, by])
        rect = _rectangle(c, az, a, b)
        if (np.abs(rect) <= [bx, by]).all() and _apart(rect, taken, gap):
            taken.append(rect)
            return c, az
    return None


def _add_patches(rng, p, spec, taken):
    """Planar terrain facets: the tangent plane of the smooth terrain over a rectangle."""
    terrain = _Terrain(spec)
    planes, with_margins = [], []
    m = 10.0
    for _ in range(p["n_patches"]):
        a, b = rng.uniform(12.0, 20.0), rng.uniform(8.0, 14.0)
        placed = _place(rng, p, with_margins, a + m, b + m, 2.0)
        if placed is None:
            break
        c, az = placed
        taken.append(_rectangle(c, az, a + 1.0, b + 1.0))     # buildings stay off the planar core
        z, gx, gy = terrain.smooth(np.array([c[0]]), np.array([c[1]]))
        n = np.array([-gx[0], -gy[0], 1.0])
        n /= np.linalg.norm(n)
        d = -float(n @ [c[0], c[1], z[0]])
        pid = len(planes)
        patch = {"plane_id": pid, "centre": [float(c[0]), float(c[1])], "axis_azimuth_deg": az,
                 "half_size_m": [float(a), float(b)], "margin_m": m, "plane": [float(v) for v in n] + [d]}
        u, v = _axes(az)
        poly = []
        for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            xy = c + su * a * u + sv * b * v
            poly.append([xy[0], xy[1], _Terrain._plane_z(patch, xy[0], xy[1])])
        spec["patches"].append(patch)
        planes.append(_plane_record(pid, "terrain", None, n, d, poly))
    return planes


# --- buildings -----------------------------------------------------------------------------------
def _roof_faces(roof, a, b, ze, zr, zb, u_r):
    """(kind, polygon in building coordinates u, v, z) of each face of the convex solid."""
    faces = []
    if roof == "flat":
        faces.append(("flat_roof", [(-a, -b, ze), (a, -b, ze), (a, b, ze), (-a, b, ze)]))
    elif roof == "gable":
        faces.append(("roof", [(-a, 0, zr), (a, 0, zr), (a, b, ze), (-a, b, ze)]))
        faces.append(("roof", [(-a, 0, zr), (-a, -b, ze), (a, -b, ze), (a, 0, zr)]))
    else:  # hip
        faces.append(("roof", [(-a, b, ze), (a, b, ze), (u_r, 0, zr), (-u_r, 0, zr)]))
        faces.append(("roof", [(a, -b, ze), (-a, -b, ze), (-u_r, 0, zr), (u_r, 0, zr)]))
        faces.append(("roof", [(a, -b, ze), (a, b, ze), (u_r, 0, zr)]))
        faces.append(("roof", [(-a, b, ze), (-a, -b, ze), (-u_r, 0, zr)]))
    for s in (-1, 1):
        faces.append(("wall", [(-a, s * b, zb), (a, s * b, zb), (a, s * b, ze), (-a, s * b, ze)]))
        if roof == "gable":
            faces.append(("wall", [(s * a, -b, zb), (s * a, b, zb), (s * a, b, ze), (s * a, 0, zr), (s * a, -b, ze)]))
        else:
            faces.append(("wall", [(s * a, -b, zb), (s * a, b, zb), (s * a, b, ze), (s * a, -b, ze)]))
    return faces


def _newell(poly):
    p = np.asarray(poly, dtype=float)
    q = np.roll(p, -1, axis=0)
    n = np.array([np.sum((p[:, 1] - q[:, 1]) * (p[:, 2] + q[:, 2])),
                  np.sum((p[:, 2] - q[:, 2]) * (p[:, 0] + q[:, 0])),
                  np.sum((p[:, 0] - q[:, 0]) * (p[:, 1] + q[:, 1]))])
    return n / np.linalg.norm(n)


def _make_buildings(rng, p, terrain, taken, first_id):
    """Buildings (JSON-able), their plane records and their half-space solids for casting."""
    buildings, planes, solids = [], [], []
    lo, hi = p["roof_slope_deg"]
    for _attempt in range(200 * p["n_buildings"]):
        if len(buildings) == p["n_buildings"]:
            break
        length, width = rng.uniform(20.0, 40.0), rng.uniform(12.0, 22.0)
        placed = _place(rng, p, taken, length / 2, width / 2, 3.0, attempts=1)
        if placed is None:
            continue
        k = len(buildings)
        c, az = placed
        roof = "flat" if p["flat"] else _ROOF_CYCLE[k % len(_ROOF_CYCLE)]
        a, b = length / 2, width / 2
        slope = end_slope = 0.0
        u_r = 0.0
        if roof != "flat":
            slope = float(rng.uniform(lo, hi))
        if roof == "hip":   # the ridge keeps at least 2 m on each side of the centre
            slope = min(slope, float(np.degrees(np.arctan((a - 2.0) * np.tan(np.radians(hi)) / b))))
            min_end = np.degrees(np.arctan(b * np.tan(np.radians(slope)) / (a - 2.0)))
            end_slope = float(np.clip(slope + rng.uniform(-10.0, 10.0), max(lo, min_end), hi))
            u_r = a - b * np.tan(np.radians(slope)) / np.tan(np.radians(end_slope))
        u, v = _axes(az)
        gu, gv = np.meshgrid(np.linspace(-a, a, 9), np.linspace(-b, b, 9))
        gx, gy = c[0] + gu * u[0] + gv * v[0], c[1] + gu * u[1] + gv * v[1]
        tz = terrain.height(gx.ravel(), gy.ravel())[0]
        zb, base = float(tz.min()), float(tz.max())
        ze = base + float(rng.uniform(4.0, 9.0))
        zr = ze + b * np.tan(np.radians(slope))
        inside = np.array([c[0], c[1], 0.5 * (base + ze)])
        normals, ds, ids, kinds = [], [], [], []
        ids_b = []
        for kind, poly in _roof_faces(roof, a, b, ze, zr, zb, u_r):
            pts = np.array([[c[0] + pu * u[0] + pv * v[0], c[1] + pu * u[1] + pv * v[1], pz]
                            for pu, pv, pz in poly])
            n = _newell(pts)
            if kind == "wall":
                n[2] = 0.0
                n /= np.linalg.norm(n)
            d = -float(n @ pts.mean(axis=0))
            if n @ inside + d > 0:
                n, d = -n, -d
            normals.append(n)
            ds.append(d)
            kinds.append(_KIND_WALL if kind == "wall" else _KIND_ROOF)
            if kind == "wall" and p["flat"]:
                ids.append(_ABSORBED)
                continue
            pid = first_id + len(planes)
            ids.append(pid)
            ids_b.append(pid)
            planes.append(_plane_record(pid, kind, k, n, d, pts))
        corners = np.array([c + su * a * u + sv * b * v for su in (-1, 1) for sv in (-1, 1)])
        solids.append({"bbox": (*corners.min(axis=0), *corners.max(axis=0)), "zlo": zb - 5.0,
                       "ztop": zr, "n": np.array(normals), "d": np.array(ds), "ids": np.array(ids),
                       "kinds": np.array(kinds)})
        buildings.append({"id": k, "roof": roof, "centre": [float(c[0]), float(c[1])], "azimuth_deg": az,
                          "length_m": float(length), "width_m": float(width), "base_z_m": base,
                          "eave_z_m": ze, "ridge_z_m": float(zr), "slope_deg": slope,
                          "end_slope_deg": end_slope, "plane_ids": ids_b})
    return buildings, planes, solids


def _cast_buildings(o, d, s_best, pid, kind, solids, normal):
    """Nearest entry into any building solid (ray-convex polyhedron); updates in place."""
    for sol in solids:
        xmin, ymin, xmax, ymax = sol["bbox"]
        s1 = (o[:, 2] - sol["ztop"]) / -d[:, 2]
        s2 = (o[:, 2] - sol["zlo"]) / -d[:, 2]
        x1, x2 = o[:, 0] + s1 * d[:, 0], o[:, 0] + s2 * d[:, 0]
        y1, y2 = o[:, 1] + s1 * d[:, 1], o[:, 1] + s2 * d[:, 1]
        cand = np.flatnonzero((np.maximum(x1, x2) >= xmin) & (np.minimum(x1, x2) <= xmax)
                              & (np.maximum(y1, y2) >= ymin) & (np.minimum(y1, y2) <= ymax))
        if cand.size == 0:
            continue
        num = o[cand] @ sol["n"].T + sol["d"]
        den = d[cand] @ sol["n"].T
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -num / den
        lower = np.where(den < 0, t, -np.inf)
        upper = np.where(den > 0, t, np.inf)
        miss = ((den == 0) & (num > 0)).any(axis=1)
        face = lower.argmax(axis=1)
        s_in = lower[np.arange(cand.size), face]
        hit = ~miss & (s_in <= upper.min(axis=1)) & (s_in > 0) & (s_in < s_best[cand])
        idx = cand[hit]
        s_best[idx] = s_in[hit]
        pid[idx] = sol["ids"][face[hit]]
        kind[idx] = sol["kinds"][face[hit]]
        normal[idx] = sol["n"][face[hit]]


# --- flight --------------------------------------------------------------------------------------
def _make_lines(rng, p, frame, ct):
    """Flight lines (JSON-able): geometry, times, motion and trajectory-error series."""
    lines = []
    bx, by = p["block_half_m"]
    t0 = float(FIRST_LINE_S)
    ep, ea = p["trajectory_drift_m"], p["trajectory_drift_deg"]
    for k, (az, cx, cy, alt, crab) in enumerate(p["lines"]):
        u, _ = _axes(az)
        length = 2.0 * (abs(u[0]) * bx + abs(u[1]) * by + p["line_extra_m"])
        n_pulses = int(round(length / p["speed_m_s"] * p["pulse_rate_hz"]))
        centre = np.array([cx, cy])
        start = np.r_[centre - 0.5 * length * u, alt]
        end = np.r_[centre + 0.5 * length * u, alt]
        utm = [list(map(float, np.ravel(ct.from_ecef(frame.to_ecef(q[None]))))) for q in (start, end)]

        def sines(amp, fmin, fmax, n=1):
            return [(amp * rng.uniform(AMP_LO, 1.0), rng.uniform(fmin, fmax), rng.uniform(0, 2 * np.pi))
                    for _ in range(n)]

        motion = {
            "along_m": _series([0.0, p["speed_m_s"]], sines(0.5, 0.03, 0.08)),
            "lateral_m": _series([0.0, 0.0], sines(1.5, 0.02, 0.05) + sines(0.4, 0.08, 0.15)),
            "up_m": _series([0.0, 0.0], sines(1.0, 0.02, 0.06)),
            "roll_deg": _series([0.0, 0.0], sines(1.5, 0.04, 0.12) + sines(0.4, 0.15, 0.3)),
            "pitch_deg": _series([rng.uniform(1.0, 2.5), 0.0], sines(0.8, 0.02, 0.06)),
            "heading_deg": _series([az + crab, 0.0], sines(0.3, 0.05, 0.15)),
        }
        fmin, fmax = 1.0 / np.array(p["trajectory_drift_period_s"])[::-1]
        errors = {}
        for name, amp in (("east_m", ep), ("north_m", ep), ("up_m", ep), ("roll_deg", ea),
                          ("pitch_deg", ea), ("heading_deg", 1.5 * ea)):
            c0 = rng.normal(0.0, p["trajectory_height_offset_m"]) if name == "up_m" else 0.0
            errors[name] = _series([c0, 0.0], sines(amp, fmin, fmax))
        t_end = t0 + n_pulses / p["pulse_rate_hz"]
        name = f"strip_{k + 1:02d}"
        lines.append({
            "strip": k + 1, "name": name, "file": name + ".las", "point_source_id": k + 1,
            "azimuth_deg": float(az), "crab_deg": float(crab), "altitude_l_m": float(alt),
            "speed_m_s": p["speed_m_s"],
            "length_m": length, "start_l": start.tolist(), "end_l": end.tolist(),
            "start_utm": utm[0], "end_utm": utm[1], "t_start": t0, "t_end": t_end, "t_ref": t0,
            "n_pulses": n_pulses, "scan_phase": float(rng.uniform(0, 1)),
            "sbet_t_start": float(np.ceil((t0 - SBET_MARGIN_S) * SBET_RATE_HZ) / SBET_RATE_HZ),
            "sbet_t_end": float(np.floor((t_end + SBET_MARGIN_S) * SBET_RATE_HZ) / SBET_RATE_HZ),
            "motion": motion, "errors": errors,
        })
        t0 = float(np.ceil(t_end + 2 * SBET_MARGIN_S + TURN_S))
    return lines


def _kinematics(line, t, measured):
    """Position, velocity, acceleration in L (N, 3) and attitude, attitude rates (N, 3) rad."""
    tau = np.asarray(t, dtype=float) - line["t_ref"]
    m = line["motion"]
    u, _ = _axes(line["azimuth_deg"])
    along = np.r_[u, 0.0]
    right = np.array([u[1], -u[0], 0.0])
    up = np.array([0.0, 0.0, 1.0])
    start = np.asarray(line["start_l"], dtype=float)
    out = []
    for order in (0, 1, 2):
        q = (_eval_series(m["along_m"], tau, order)[:, None] * along
             + _eval_series(m["lateral_m"], tau, order)[:, None] * right
             + _eval_series(m["up_m"], tau, order)[:, None] * up)
        if order == 0:
            q = q + start
        if measured:
            e = line["errors"]
            q = q + np.column_stack([_eval_series(e[k], tau, order) for k in ("east_m", "north_m", "up_m")])
        out.append(q)
    att, rate = [], []
    for k in ("roll_deg", "pitch_deg", "heading_deg"):
        a0, a1 = _eval_series(m[k], tau, 0), _eval_series(m[k], tau, 1)
        if measured:
            a0 = a0 + _eval_series(line["errors"][k], tau, 0)
            a1 = a1 + _eval_series(line["errors"][k], tau, 1)
        att.append(np.radians(a0))
        rate.append(np.radians(a1))
    return out[0], out[1], out[2], np.column_stack(att), np.column_stack(rate)


def frame_from_truth(truth):
    f = truth["frame"]
    return LocalFrame(np.radians(f["lat0_deg"]), np.radians(f["lon0_deg"]), f["h0_m"])


def flight_states(truth, strip, t, measured=False):
    """The true (or measured: the SBET's) trajectory of strip ``strip`` (0-based) at times t.

    Returns a dict of pos_ecef (N, 3), lat, lon, h, roll, pitch, heading (radians, heading
    not wrapped) and vel_ned (N, 3), exactly as the simulator used them."""
    line = truth["flight_lines"][strip]
    frame = frame_from_truth(truth)
    p_l, v_l, _, att, _ = _kinematics(line, t, measured)
    lat, lon, h = ecef_to_geodetic(frame.to_ecef(p_l))
    vel_ned = np.einsum("nji,nj->ni", r_n2e(lat, lon), v_l @ frame.r_l2e.T)
    return {"pos_ecef": geodetic_to_ecef(lat, lon, h), "lat": lat, "lon": lon, "h": h,
            "roll": att[:, 0], "pitch": att[:, 1], "heading": att[:, 2], "vel_ned": vel_ned}


def sensor_from_truth(truth, which="true"):
    """SensorModel of the truth file: ``which`` is "true" or "apriori"."""
    q = truth[which]
    return SensorModel.from_degrees(
        lever_arm=truth["lever_arm_m"], mounting_deg=truth["mounting_deg"],
        boresight_deg=(q["boresight_roll_deg"], q["boresight_pitch_deg"], q["boresight_heading_deg"]),
        range_bias=q["range_bias_m"], range_scale=q.get("range_scale", 0.0),
        scan_angle_bias_deg=q["scan_angle_bias_deg"])


def _sbet_records(line, frame):
    """SBET records (n, 17) of the measured trajectory of one line, sampled at 200 Hz."""
    k0 = int(round(line["sbet_t_start"] * SBET_RATE_HZ))
    k1 = int(round(line["sbet_t_end"] * SBET_RATE_HZ))
    t = np.arange(k0, k1 + 1) / SBET_RATE_HZ
    p_l, v_l, a_l, att, rate = _kinematics(line, t, measured=True)
    lat, lon, h = ecef_to_geodetic(frame.to_ecef(p_l))
    r_ne = r_n2e(lat, lon)
    vel_ned = np.einsum("nji,nj->ni", r_ne, v_l @ frame.r_l2e.T)
    acc_ned = np.einsum("nji,nj->ni", r_ne, a_l @ frame.r_l2e.T)
    roll, pitch, heading = att.T
    acc_body = np.einsum("nji,nj->ni", r_b2n(roll, pitch, heading), acc_ned)
    dr, dp, dh = rate.T
    rates = np.column_stack([dr - dh * np.sin(pitch),
                             dp * np.cos(roll) + dh * np.sin(roll) * np.cos(pitch),
                             -dp * np.sin(roll) + dh * np.cos(roll) * np.cos(pitch)])
    rec = np.empty((t.size, 17), dtype="<f8")
    rec[:, 0], rec[:, 1], rec[:, 2], rec[:, 3] = t, lat, lon, h
    rec[:, 4:7] = vel_ned
    rec[:, 7], rec[:, 8] = roll, pitch
    rec[:, 9] = np.mod(heading + np.pi, 2 * np.pi) - np.pi      # platform heading, wander 0
    rec[:, 10] = 0.0
    rec[:, 11:14] = acc_body
    rec[:, 14:17] = rates
    return rec


# --- one strip -----------------------------------------------------------------------------------
def _scan_angle(line, p, t):
    x = p["scan_rate_hz"] * (t - line["t_ref"]) + line["scan_phase"]
    return np.radians(p["half_fov_deg"]) * (1.0 - 4.0 * np.abs(x - np.floor(x) - 0.5))


def _simulate_strip(k, line, p, seed, frame, ct, terrain, solids, true_sensor, apriori, progress):
    """Cast every pulse of one line; the observations and the vendor's coordinates."""
    n = line["n_pulses"]
    t_all = line["t_start"] + np.arange(n) / p["pulse_rate_hz"]
    chunk = max(int(CHUNK_S * p["pulse_rate_hz"]), 1)
    r_sb = true_sensor.r_scanner_to_body()
    true_all = np.empty((n, 3))
    s_all = np.empty(n)
    pid_all = np.empty(n, dtype=np.int64)
    kind_all = np.empty(n, dtype=np.int8)
    cos_all = np.empty(n)
    theta_all = _scan_angle(line, p, t_all)
    for a in range(0, n, chunk):
        progress.check()
        sl = slice(a, min(a + chunk, n))
        p_l, _, _, att, _ = _kinematics(line, t_all[sl], measured=False)
        lat, lon, _ = ecef_to_geodetic(frame.to_ecef(p_l))
        rot = frame.r_n2l(lat, lon) @ r_b2n(att[:, 0], att[:, 1], att[:, 2])     # body -> L
        o = p_l + np.einsum("nij,j->ni", rot, true_sensor.lever_arm)
        d = np.einsum("nij,nj->ni", rot, scanner_vector(np.ones(sl.stop - sl.start), theta_all[sl]) @ r_sb.T)
        s = terrain.intersect(o, d)
        _, gx, gy, pid = terrain.height(o[:, 0] + s * d[:, 0], o[:, 1] + s * d[:, 1])
        kind = np.zeros(s.size, dtype=np.int8)
        normal = np.column_stack([-gx, -gy, np.ones_like(gx)]) / np.sqrt(1.0 + gx * gx + gy * gy)[:, None]
        _cast_buildings(o, d, s, pid, kind, solids, normal)
        true_all[sl] = o + s[:, None] * d
        s_all[sl], pid_all[sl], kind_all[sl] = s, pid, kind
        cos_all[sl] = np.abs(np.einsum("ni,ni->n", normal, d))
        progress.update(sl.stop / n, f"{line['name']}: ray casting")
    keep = pid_all != _ABSORBED
    rng = np.random.default_rng([seed, 3, k])
    rho_noise = rng.normal(0.0, p["range_noise_m"], n)[keep]
    theta_noise = rng.normal(0.0, np.radians(p["scan_angle_noise_deg"]), n)[keep]
    t, s, pid, kind, theta_true = t_all[keep], s_all[keep], pid_all[keep], kind_all[keep], theta_all[keep]
    xt, yt, zt = ct.from_ecef(frame.to_ecef(true_all[keep]))
    rho_meas = s - true_sensor.range_bias + rho_noise
    theta_meas = theta_true - true_sensor.scan_angle_bias + theta_noise
    # the vendor: measured trajectory (as the SBET holds it), a priori sensor model
    pm, _, _, attm, _ = _kinematics(line, t, measured=True)
    latm, lonm, hm = ecef_to_geodetic(frame.to_ecef(pm))
    las_ecef = forward_ecef(geodetic_to_ecef(latm, lonm, hm), latm, lonm, attm[:, 0], attm[:, 1], attm[:, 2],
                            rho_meas, theta_meas, apriori)
    xl, yl, zl = ct.from_ecef(las_ecef)
    base = np.where(kind == _KIND_TERRAIN, 350.0, np.where(kind == _KIND_ROOF, 900.0, 600.0))
    irng = np.random.default_rng([seed, 4, k])
    intensity = np.clip(base * (0.4 + 0.6 * cos_all[keep]) + irng.normal(0.0, 25.0, t.size), 1, 65535)
    return {
        "x": xt, "y": yt, "z": zt, "x_las": xl, "y_las": yl, "z_las": zl, "time": t,
        "rho_true": s, "theta_true": theta_true, "rho_measured": rho_meas, "theta_measured": theta_meas,
        "plane_id": pid.astype(np.int32), "kind": kind, "intensity": intensity.astype(np.uint16),
    }


def _write_las(path, pts, psid, wkt, date):
    """LAS 1.2, point format 1, scale 1 mm, GPS seconds of week, OGC WKT VLR."""
    import laspy
    from laspy.vlrs.known import WktCoordinateSystemVlr

    header = laspy.LasHeader(point_format=1, version="1.2")
    xyz = np.column_stack([pts["x_las"], pts["y_las"], pts["z_las"]])
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.r_[np.floor(xyz[:, :2].min(axis=0) / 1000.0) * 1000.0, 0.0]
    header.creation_date = date
    header.system_identifier = "StripCal simulator"
    header.generating_software = "StripCal simulate"
    header.vlrs.append(WktCoordinateSystemVlr(wkt))
    las = laspy.LasData(header)
    ints = np.round((xyz - header.offsets) / header.scales).astype(np.int32)
    las.X, las.Y, las.Z = ints[:, 0], ints[:, 1], ints[:, 2]
    las.gps_time = pts["time"]
    las.intensity = pts["intensity"]
    las.return_number = np.ones(pts["time"].size, dtype=np.uint8)
    las.number_of_returns = np.ones(pts["time"].size, dtype=np.uint8)
    las.scan_angle_rank = np.clip(np.round(np.degrees(pts["theta_measured"])), -90, 90).astype(np.int8)
    las.classification = np.where(pts["kind"] == _KIND_TERRAIN, 2, 6).astype(np.uint8)
    las.point_source_id = np.full(pts["time"].size, psid, dtype=np.uint16)
    las.update_header()
    las.write(path)


# --- the result ----------------------------------------------------------------------------------
@dataclass
class SimResult:
    """Paths of a simulated data set, its frame L and the loaded truth.json (``truth_data``)."""

    out_dir: str
    strips: list
    trajectory: str
    truth: str
    truth_points: str
    config: str
    frame: LocalFrame
    truth_data: dict

    def sensor(self, which="true"):
        """The "true" or "apriori" SensorModel."""
        return sensor_from_truth(self.truth_data, which)

    def points(self, strip):
        """The truth_points arrays of strip ``strip`` (0-based), keys without the prefix."""
        name = self.truth_data["flight_lines"][strip]["name"] + "_"
        with np.load(self.truth_points) as z:
            return {k[len(name):]: z[k] for k in z.files if k.startswith(name)}

    def states(self, strip, t, measured=False):
        """True (or measured) trajectory states at times t; see :func:`flight_states`."""
        return flight_states(self.truth_data, strip, t, measured)


def open_simulation(out_dir):
    """The SimResult of a simulation already written to out_dir."""
    path = os.path.join(out_dir, "truth.json")
    with open(path, encoding="utf-8") as fh:
        truth = json.load(fh)
    j = lambda name: os.path.join(out_dir, name)  # noqa: E731
    return SimResult(out_dir=out_dir, strips=[j(f) for f in truth["strips"]], trajectory=j(truth["trajectory"]),
                     truth=path, truth_points=j(truth["truth_points"]), config=j(truth["config"]),
                     frame=frame_from_truth(truth), truth_data=truth)


def config_sigmas(p):
    """config.json's sigmas for preset parameters p: the simulated pulse noise, the drift's RMS as
    the trajectory accuracy (nearly constant over a strip) and the small per-pulse remainder.

    Only keys the configuration schema knows are given (the schema decides what the adjustment
    models)."""
    pos = DRIFT_RMS * p["trajectory_drift_m"]
    att = DRIFT_RMS * p["trajectory_drift_deg"]
    vertical = np.hypot(pos, p["trajectory_height_offset_m"])
    values = {"position_m": max(pos, 1e-4), "position_vertical_m": max(vertical, 1e-4),
              "attitude_deg": max(att, 1e-5), "heading_deg": max(1.5 * att, 1e-5),
              "range_m": p["range_noise_m"], "scan_angle_deg": p["scan_angle_noise_deg"], **TRAJECTORY_NOISE}
    return {k: float(v) for k, v in values.items() if k in CONFIG_DEFAULTS["sigmas"]}


def _preset(preset, overrides):
    if preset not in PRESETS:
        raise ConfigError("preset", f"{preset!r} is not one of {', '.join(sorted(PRESETS))}")
    p = copy.deepcopy(PRESETS[preset])
    for k, v in (overrides or {}).items():
        if k not in p:
            raise ConfigError(f"overrides.{k}", f"unknown simulator parameter; known: {', '.join(sorted(p))}")
        p[k] = v
    return p


def simulate(out_dir, preset="small", seed=0, progress=None, overrides=None, config_out=None):
    """Simulate a calibration flight into out_dir (see the module docstring); returns SimResult.

    ``overrides`` replaces preset parameters (keys of PRESETS[preset]). ``config_out`` is the
    calibration output folder written into config.json, relative to out_dir (default: the
    sibling ``../<out_dir name>_calibration``, since calibrate never writes into an input
    folder). Deterministic for a seed. On cancel or error the files written so far are removed."""
    progress = ensure(progress)
    p = _preset(preset, overrides)
    if config_out is None:
        config_out = os.path.join("..", os.path.basename(os.path.abspath(out_dir)) + "_calibration")
    os.makedirs(out_dir, exist_ok=True)
    written = []
    try:
        return _simulate(out_dir, preset, p, int(seed), progress, written, config_out)
    except BaseException:
        for f in written:
            if os.path.exists(f):
                os.unlink(f)
        raise


def _simulate(out_dir, preset, p, seed, progress, written, config_out):
    from osgeo import osr

    srs = osr.SpatialReference()
    srs.ImportFromEPSG(EPSG)
    wkt = srs.ExportToWkt()
    ct = CrsTransformer(wkt)
    lat0, lon0, h0 = ORIGIN_DEG
    frame = LocalFrame(np.radians(lat0), np.radians(lon0), h0)
    rng = np.random.default_rng([seed, 1])
    extent = max(p["block_half_m"]) + p["line_extra_m"] + 500.0
    terrain_spec, planes = _make_terrain(rng, p, extent)
    taken = []
    planes += _add_patches(rng, p, terrain_spec, taken)
    terrain = _Terrain(terrain_spec)
    buildings, bplanes, solids = _make_buildings(rng, p, terrain, taken, len(planes))
    planes += bplanes
    lines = _make_lines(np.random.default_rng([seed, 2]), p, frame, ct)
    date = datetime.date(1980, 1, 6) + datetime.timedelta(days=7 * GPS_WEEK + int(FIRST_LINE_S // 86400))
    q_true = {"boresight_roll_deg": p["boresight_deg"][0], "boresight_pitch_deg": p["boresight_deg"][1],
              "boresight_heading_deg": p["boresight_deg"][2], "range_bias_m": p["range_bias_m"],
              "scan_angle_bias_deg": p["scan_angle_bias_deg"], "range_scale": 0.0}
    q_apriori = {k: 0.0 for k in q_true}
    truth = {
        "preset": preset, "seed": seed, "parameters": {k: (list(v) if isinstance(v, tuple) else v)
                                                       for k, v in p.items() if k != "lines"},
        "true": q_true, "apriori": q_apriori,
        "lever_arm_m": list(p["lever_arm_m"]), "mounting_deg": list(p["mounting_deg"]),
        "noise": {"range_m": p["range_noise_m"], "scan_angle_deg": p["scan_angle_noise_deg"]},
        "gps_week": GPS_WEEK, "time_system": "week_seconds", "creation_date": date.isoformat(),
        "frame": {"lat0_deg": lat0, "lon0_deg": lon0, "h0_m": h0},
        "crs": f"EPSG:{EPSG}", "crs_wkt": wkt,
        "scanner": {"pulse_rate_hz": p["pulse_rate_hz"], "scan_rate_hz": p["scan_rate_hz"],
                    "half_fov_deg": p["half_fov_deg"], "pattern": "triangle"},
        "scene": {"terrain": terrain_spec, "buildings": buildings, "walls_absorb": bool(p["flat"])},
        "planes": planes, "flight_lines": lines,
        "strips": [ln["file"] for ln in lines], "trajectory": "trajectory.out",
        "truth_points": "truth_points.npz", "config": "config.json",
    }
    true_sensor = sensor_from_truth(truth, "true")
    apriori = sensor_from_truth(truth, "apriori")
    arrays = {}
    sbet = []
    n_lines = len(lines)
    for k, line in enumerate(lines):
        sub = progress.sub(0.95 * k / n_lines, 0.95 * (k + 1) / n_lines)
        pts = _simulate_strip(k, line, p, seed, frame, ct, terrain, solids, true_sensor, apriori, sub)
        path = os.path.join(out_dir, line["file"])
        written.append(path)
        _write_las(path, pts, line["point_source_id"], wkt, date)
        line["n_points"] = int(pts["time"].size)
        for key in ("x", "y", "z", "x_las", "y_las", "z_las", "time", "rho_true", "theta_true",
                    "rho_measured", "theta_measured", "plane_id"):
            arrays[f"{line['name']}_{key}"] = pts[key]
        sbet.append(_sbet_records(line, frame))
        progress.check()
    progress.update(0.96, "writing trajectory, truth and config")
    files = {k: os.path.join(out_dir, truth[k]) for k in ("trajectory", "truth_points", "config")}
    files["truth"] = os.path.join(out_dir, "truth.json")
    written.extend(files.values())
    np.concatenate(sbet).astype("<f8").tofile(files["trajectory"])
    np.savez(files["truth_points"], **arrays)
    config = {
        "command": "calibrate", "strips": list(truth["strips"]), "trajectory": truth["trajectory"],
        "trajectory_format": "sbet", "time_system": "week_seconds", "gps_week": GPS_WEEK,
        "lever_arm": list(p["lever_arm_m"]), "mounting_deg": list(p["mounting_deg"]),
        "boresight_deg": [0.0, 0.0, 0.0], "range_bias_m": 0.0, "scan_angle_bias_deg": 0.0,
        "sigmas": config_sigmas(p),
        "out": config_out, "seed": seed, "preset": preset,
    }
    with open(files["config"], "w", encoding="utf-8") as fh:
        json.dump(config, fh, indent=2)
    with open(files["truth"], "w", encoding="utf-8") as fh:
        json.dump(truth, fh, indent=1)
    progress.update(1.0, f"simulated {n_lines} strips, {sum(ln['n_points'] for ln in lines)} points")
    return open_simulation(out_dir)


def existing_outputs(out_dir):
    """Simulator outputs already present in out_dir."""
    names = ["truth.json", "trajectory.out", "truth_points.npz", "config.json"]
    found = [os.path.join(out_dir, n) for n in names if os.path.exists(os.path.join(out_dir, n))]
    return found + sorted(glob.glob(os.path.join(out_dir, "strip_*.las")))
