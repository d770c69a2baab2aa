"""The simulated scanner: rays cast from the flight lines into the scene.

The aircraft's state (ray origin, body-to-L rotation; the measured trajectory the vendor
used) varies slowly: it is evaluated exactly at nodes NODE_S apart and interpolated to each
pulse with cubic Lagrange polynomials, checked against the exact state at a sample of the
pulses of every chunk (a chunk whose check fails is evaluated pulse by pulse)."""

import numpy as np

from ..geo.ellipsoid import ecef_to_geodetic, geodetic_to_ecef
from ..geo.rotations import r_b2n
from ..geo.sensor import forward_ecef, scanner_vector
from .flight import _kinematics
from .scene import _ABSORBED, _KIND_ROOF, _KIND_TERRAIN

CHUNK_S = 0.25                            # ray-casting chunk (flight seconds)
NODE_S = 0.002                            # node spacing of the interpolated aircraft state
#: largest interpolation error allowed (metres for positions, radians for angles and rotation
#: entries: 1e-10 rad is 0.1 micrometre at 1 km)
NODE_TOL_M, NODE_TOL_RAD = 1e-7, 1e-10
CHECK_PULSES = 64


def _cast_buildings(o, d, s_best, pid, kind, solids, normal):
    """Nearest entry into any building solid (ray-convex polyhedron); updates in place."""
    if not solids:
        return
    # only the solids whose box the chunk's rays can reach (their ground track's bounding box)
    zt = max(sol["ztop"] for sol in solids)
    zl = min(sol["zlo"] for sol in solids)
    ends = [o[:, :2] + ((o[:, 2] - z) / -d[:, 2])[:, None] * d[:, :2] for z in (zt, zl)]
    lo = np.minimum(ends[0].min(axis=0), ends[1].min(axis=0))
    hi = np.maximum(ends[0].max(axis=0), ends[1].max(axis=0))
    for sol in solids:
        xmin, ymin, xmax, ymax = sol["bbox"]
        if xmax < lo[0] or xmin > hi[0] or ymax < lo[1] or ymin > hi[1]:
            continue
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


# --- the aircraft's state per pulse --------------------------------------------------------------
def _states(line, t, frame, lever):
    """Exact state at times t: a dict of (N, k) columns (true ray origin and body-to-L rotation;
    the measured trajectory's ECEF position, latitude, longitude and attitude)."""
    p_l, _, _, att, _ = _kinematics(line, t, measured=False)
    lat, lon, _ = ecef_to_geodetic(frame.to_ecef(p_l))
    rot = frame.r_n2l(lat, lon) @ r_b2n(att[:, 0], att[:, 1], att[:, 2])     # body -> L
    pm, _, _, attm, _ = _kinematics(line, t, measured=True)
    latm, lonm, hm = ecef_to_geodetic(frame.to_ecef(pm))
    return {"o": p_l + np.einsum("nij,j->ni", rot, lever), "rot": rot.reshape(-1, 9),
            "pos_m": geodetic_to_ecef(latm, lonm, hm), "geo_m": np.column_stack([latm, lonm]), "att_m": attm}


def _lagrange(nodes, t0, h, t):
    """Cubic Lagrange interpolation of node values (M, k) at t0 + i h to times t."""
    x = (t - t0) / h
    i = np.clip(np.floor(x).astype(np.int64), 1, nodes.shape[0] - 3)
    u = (x - i)[:, None]
    w = (-u * (u - 1.0) * (u - 2.0) / 6.0, (u + 1.0) * (u - 1.0) * (u - 2.0) / 2.0,
         -(u + 1.0) * u * (u - 2.0) / 2.0, (u + 1.0) * u * (u - 1.0) / 6.0)
    return w[0] * nodes[i - 1] + w[1] * nodes[i] + w[2] * nodes[i + 1] + w[3] * nodes[i + 2]


def _interpolated_states(line, t, frame, lever):
    """The state of :func:`_states` at times t (sorted), from nodes NODE_S apart; the exact
    one when the interpolation misses the tolerances at the checked pulses."""
    t0 = np.floor(t[0] / NODE_S) * NODE_S - NODE_S
    m = int(np.ceil((t[-1] - t0) / NODE_S)) + 3
    if m >= t.size:
        return _states(line, t, frame, lever)
    nodes = _states(line, t0 + np.arange(m) * NODE_S, frame, lever)
    names = list(nodes)
    cols = np.cumsum([0] + [nodes[k].shape[1] for k in names])
    packed = _lagrange(np.concatenate([nodes[k] for k in names], axis=1), t0, NODE_S, t)
    out = {k: packed[:, cols[i]:cols[i + 1]] for i, k in enumerate(names)}
    check = np.unique(np.linspace(0, t.size - 1, CHECK_PULSES).astype(np.int64))
    exact = _states(line, t[check], frame, lever)
    tol = {"o": NODE_TOL_M, "rot": NODE_TOL_RAD, "pos_m": NODE_TOL_M, "geo_m": NODE_TOL_RAD, "att_m": NODE_TOL_RAD}
    if any(np.abs(out[k][check] - exact[k]).max() > tol[k] for k in out):
        return _states(line, t, frame, lever)
    return out


# --- one strip -----------------------------------------------------------------------------------
def _scan_angle(line, p, t):
    x = p["scan_rate_hz"] * (t - line["t_ref"]) + line["scan_phase"]
    return np.radians(p["half_fov_deg"]) * (1.0 - 4.0 * np.abs(x - np.floor(x) - 0.5))


def scan_chunks(k, line, p, seed, frame, ct, terrain, solids, true_sensor, apriori, progress):
    """Cast the pulses of one line chunk by chunk (CHUNK_S of flight each): yields per chunk the
    returned pulses' observations and the vendor's coordinates (arrays as :func:`_simulate_strip`).
    The random noise is drawn in the same sequence as in one piece, so the chunks together are
    the strip whatever their size."""
    n = line["n_pulses"]
    chunk = max(int(CHUNK_S * p["pulse_rate_hz"]), 1)
    r_sb = true_sensor.r_scanner_to_body()
    rng_rho = np.random.default_rng([seed, 3, k])          # range noise of every pulse, then ...
    rng_theta = np.random.default_rng([seed, 3, k])        # ... the scan-angle noise after them
    for a in range(0, n, chunk):
        rng_theta.normal(0.0, 1.0, min(chunk, n - a))
    irng = np.random.default_rng([seed, 4, k])
    for a in range(0, n, chunk):
        progress.check()
        m = min(a + chunk, n) - a
        t = line["t_start"] + np.arange(a, a + m) / p["pulse_rate_hz"]
        theta = _scan_angle(line, p, t)
        rho_noise = rng_rho.normal(0.0, p["range_noise_m"], m)
        theta_noise = rng_theta.normal(0.0, np.radians(p["scan_angle_noise_deg"]), m)
        st = _interpolated_states(line, t, frame, true_sensor.lever_arm)
        o, rot = st["o"], st["rot"].reshape(-1, 3, 3)
        d = np.einsum("nij,nj->ni", rot, scanner_vector(np.ones(m), theta) @ r_sb.T)
        s = terrain.intersect(o, d)
        _, gx, gy, pid = terrain.height(o[:, 0] + s * d[:, 0], o[:, 1] + s * d[:, 1])
        kind = np.zeros(m, dtype=np.int8)
        normal = np.column_stack([-gx, -gy, np.ones_like(gx)]) / np.sqrt(1.0 + gx * gx + gy * gy)[:, None]
        _cast_buildings(o, d, s, pid, kind, solids, normal)
        keep = pid != _ABSORBED
        true_l = (o + s[:, None] * d)[keep]
        cos = np.abs(np.einsum("ni,ni->n", normal, d))[keep]
        t, s, pid, kind, theta_true = t[keep], s[keep], pid[keep], kind[keep], theta[keep]
        xt, yt, zt = ct.from_ecef(frame.to_ecef(true_l))
        rho_meas = s - true_sensor.range_bias + rho_noise[keep]
        theta_meas = theta_true - true_sensor.scan_angle_bias + theta_noise[keep]
        # the vendor: measured trajectory (as the SBET holds it), a priori sensor model
        latm, lonm = st["geo_m"][keep, 0], st["geo_m"][keep, 1]
        attm = st["att_m"][keep]
        las_ecef = forward_ecef(st["pos_m"][keep], latm, lonm, attm[:, 0], attm[:, 1], attm[:, 2],
                                rho_meas, theta_meas, apriori)
        xl, yl, zl = ct.from_ecef(las_ecef)
        base = np.where(kind == _KIND_TERRAIN, 350.0, np.where(kind == _KIND_ROOF, 900.0, 600.0))
        intensity = np.clip(base * (0.4 + 0.6 * cos) + irng.normal(0.0, 25.0, t.size), 1, 65535)
        progress.update((a + m) / n, f"{line['name']}: ray casting")
        yield {
            "x": xt, "y": yt, "z": zt, "x_las": xl, "y_las": yl, "z_las": zl, "time": t,
            "rho_true": s, "theta_true": theta_true, "rho_measured": rho_meas, "theta_measured": theta_meas,
            "plane_id": pid.astype(np.int32), "kind": kind, "intensity": intensity.astype(np.uint16),
        }


def _simulate_strip(k, line, p, seed, frame, ct, terrain, solids, true_sensor, apriori, progress):
    """Cast every pulse of one line; the observations and the vendor's coordinates."""
    parts = list(scan_chunks(k, line, p, seed, frame, ct, terrain, solids, true_sensor, apriori, progress))
    return {key: np.concatenate([c[key] for c in parts]) for key in parts[0]}
