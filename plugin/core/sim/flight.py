"""Simulated flight lines: the aircraft's true and measured kinematics and the SBET records."""

import numpy as np

from ..geo.ellipsoid import ecef_to_geodetic, geodetic_to_ecef
from ..geo.frames import LocalFrame
from ..geo.rotations import r_b2n, r_n2e
from .scene import _axes

FIRST_LINE_S = 3 * 86400 + 9 * 3600       # Wednesday 09:00 GPS time, seconds of week
SBET_RATE_HZ = 200.0
SBET_MARGIN_S = 5.0                       # trajectory beyond each end of a strip
TURN_S = 60.0                             # time between the trajectory segments of two lines


#: overrides for a flight whose SBET is the true trajectory (tests that need exact geometry)
NO_TRAJECTORY_ERRORS = {"trajectory_drift_m": 0.0, "trajectory_height_offset_m": 0.0, "trajectory_drift_deg": 0.0}

#: every random amplitude is ``amplitude * U(AMP_LO, 1)``; with a random phase the RMS of such
#: a sinusoid is DRIFT_RMS times the amplitude
AMP_LO = 0.6
DRIFT_RMS = float(np.sqrt((1.0 - AMP_LO ** 3) / (3.0 * (1.0 - AMP_LO)) / 2.0))
#: the per-pulse trajectory noise in config.json: the simulated trajectory has none (its drift
#: changes by a few mm / 0.0004 deg at most within a strip)
TRAJECTORY_NOISE = {"position_noise_m": 0.002, "attitude_noise_deg": 0.0002}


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
