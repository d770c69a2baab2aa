"""The simulated scanner: rays cast from the flight lines into the scene."""

import numpy as np

from ..geo.ellipsoid import ecef_to_geodetic, geodetic_to_ecef
from ..geo.rotations import r_b2n
from ..geo.sensor import forward_ecef, scanner_vector
from .flight import _kinematics
from .scene import _ABSORBED, _KIND_ROOF, _KIND_TERRAIN

CHUNK_S = 0.25                            # ray-casting chunk (flight seconds)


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
