"""A plain point-to-plane Gauss-Newton: the reference solver of `make accuracy`.

Unknowns: the bore-sight (roll, pitch, heading), the range bias, one height offset per strip
(the first strip's fixed: the planes take the datum) and every plane (normal, offset). The
residual of a point is its distance to its plane, all weighted alike; the point coordinates
come from the one forward model (plugin.core.geo.sensor), their derivatives by central
differences. Independent of plugin/core/adjustment by design: it shares no code with it.
"""

from dataclasses import dataclass, field

import numpy as np

from plugin.core.geo.sensor import forward_ecef

N_CAL = 4                      # bore-sight roll, pitch, heading (rad), range bias (m)
STEPS = (1e-6, 1e-6, 1e-6, 1e-4)


@dataclass
class PlaneObservations:
    """The pulses on tie planes: measured trajectory state (ECEF position, lat, lon, attitude
    in radians), measured range and scan angle, strip index and plane index (0-based) per pulse."""

    pos_ecef: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    heading: np.ndarray
    rho: np.ndarray
    theta: np.ndarray
    strip: np.ndarray
    plane: np.ndarray


@dataclass
class PointToPlaneResult:
    boresight: np.ndarray               # rad
    range_bias: float                   # m
    height_offsets: np.ndarray          # m per strip (the first 0)
    normals: np.ndarray
    d: np.ndarray
    iterations: int
    rms_m: float
    sigma: dict = field(default_factory=dict)   # formal sigmas of the four calibration unknowns


def _points(obs, sensor, frame):
    """Points in frame L under a sensor model."""
    return frame.from_ecef(forward_ecef(obs.pos_ecef, obs.lat, obs.lon, obs.roll, obs.pitch, obs.heading,
                                        obs.rho, obs.theta, sensor))


def _sensor(base, x):
    return base.replace(boresight=np.asarray(x[:3], dtype=float), range_bias=float(x[3]))


def _basis(n):
    """Two unit vectors perpendicular to each normal (P, 3)."""
    a = np.where(np.abs(n[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(n, e1)


def solve(obs, apriori, frame, n_strips, n_planes, max_iterations=15, tolerance=1e-9):
    """Gauss-Newton from the a priori sensor; planes started from a fit of the a priori points."""
    x = np.r_[apriori.boresight, apriori.range_bias]
    dz = np.zeros(n_strips)
    p = _points(obs, _sensor(apriori, x), frame)
    normals, d = np.zeros((n_planes, 3)), np.zeros(n_planes)
    for j in range(n_planes):
        q = p[obs.plane == j]
        mu = q.mean(axis=0)
        n = np.linalg.eigh((q - mu).T @ (q - mu))[1][:, 0]
        n = n if n[2] >= 0 else -n
        normals[j], d[j] = n, -n @ mu
    n_g = N_CAL + n_strips - 1
    for it in range(1, max_iterations + 1):
        base = _points(obs, _sensor(apriori, x), frame)
        base[:, 2] += dz[obs.strip]
        nrm = normals[obs.plane]
        r = np.einsum("ij,ij->i", nrm, base) + d[obs.plane]
        # design: calibration (central differences), strip heights, plane (2 tilts, offset)
        jg = np.zeros((r.size, n_g))
        for k in range(N_CAL):
            dx = np.zeros(N_CAL)
            dx[k] = STEPS[k]
            hi = _points(obs, _sensor(apriori, x + dx), frame)
            lo = _points(obs, _sensor(apriori, x - dx), frame)
            jg[:, k] = np.einsum("ij,ij->i", nrm, hi - lo) / (2 * STEPS[k])
        for s in range(1, n_strips):
            m = obs.strip == s
            jg[m, N_CAL + s - 1] = nrm[m, 2]
        e1, e2 = _basis(normals)
        jp = np.column_stack([np.einsum("ij,ij->i", e1[obs.plane], base),
                              np.einsum("ij,ij->i", e2[obs.plane], base), np.ones(r.size)])
        # normal equations, the planes reduced (Schur complement)
        ngg = jg.T @ jg
        bg = -jg.T @ r
        npp = np.zeros((n_planes, 3, 3))
        npg = np.zeros((n_planes, 3, n_g))
        bp = np.zeros((n_planes, 3))
        np.add.at(npp, obs.plane, jp[:, :, None] * jp[:, None, :])
        np.add.at(npg, obs.plane, jp[:, :, None] * jg[:, None, :])
        np.add.at(bp, obs.plane, -jp * r[:, None])
        inv = np.linalg.inv(npp)
        red = ngg - np.einsum("pki,pkl,plj->ij", npg, inv, npg)
        red[N_CAL:, N_CAL:] += 1e-6 * np.eye(n_strips - 1)     # a strip without tie points keeps its 0
        rhs = bg - np.einsum("pki,pkl,pl->i", npg, inv, bp)
        dg = np.linalg.solve(red, rhs)
        dp = np.einsum("pkl,pl->pk", inv, bp - np.einsum("pkj,j->pk", npg, dg))
        x = x + dg[:N_CAL]
        dz[1:] += dg[N_CAL:]
        n_new = normals + dp[:, :1] * e1 + dp[:, 1:2] * e2
        scale = np.linalg.norm(n_new, axis=1)
        normals = n_new / scale[:, None]
        d = (d + dp[:, 2]) / scale
        if np.abs(dg[:3]).max() < tolerance and abs(dg[3]) < 1e3 * tolerance:
            break
    dof = max(r.size - n_g - 3 * n_planes, 1)
    s0 = float(np.sqrt(np.sum(r * r) / dof))
    cov = np.linalg.inv(red) * s0 ** 2
    sig = np.sqrt(np.diag(cov)[:N_CAL])
    return PointToPlaneResult(boresight=x[:3], range_bias=float(x[3]), height_offsets=dz, normals=normals, d=d,
                              iterations=it, rms_m=float(np.sqrt(np.mean(r * r))),
                              sigma={"boresight_roll_deg": float(np.degrees(sig[0])),
                                     "boresight_pitch_deg": float(np.degrees(sig[1])),
                                     "boresight_heading_deg": float(np.degrees(sig[2])),
                                     "range_bias_m": float(sig[3])})

