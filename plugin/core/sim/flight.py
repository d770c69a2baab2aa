"""Simulated flight lines: the aircraft's true and measured kinematics, the trajectory errors
(profiles "drift", "realistic", "constant", "none") and the SBET and smrmsg records
(docs/ARCHITECTURE.md, Simulator)."""

import hashlib
import json
from collections import OrderedDict

import numpy as np

from ..geo.ellipsoid import ecef_to_geodetic, geodetic_to_ecef
from ..geo.frames import LocalFrame
from ..geo.rotations import r_b2n, r_n2e, rpy_from_matrix
from .scene import _axes

FIRST_LINE_S = 3 * 86400 + 9 * 3600       # Wednesday 09:00 GPS time, seconds of week
SBET_RATE_HZ = 200.0
SBET_MARGIN_S = 5.0                       # trajectory beyond each end of a strip
TURN_S = 60.0                             # time between the trajectory segments of two lines


#: overrides for a flight whose SBET is the true trajectory (tests that need exact geometry)
NO_TRAJECTORY_ERRORS = {"trajectory_drift_m": 0.0, "trajectory_height_offset_m": 0.0, "trajectory_drift_deg": 0.0,
                        "trajectory_errors": "none"}

#: the trajectory-error profiles (preset key "trajectory_errors"): "drift" (slow sinusoids per line
#: and a height offset, analytic), "realistic" (a GNSS/INS: constant offsets per line, two
#: Gauss-Markov wanders continuous over the whole flight, white noise per SBET epoch),
#: "constant" (the per-line constant offsets only), "none"
ERROR_PROFILES = ("drift", "realistic", "constant", "none")
#: the six error components: east, north, up in frame L (m); roll, pitch, heading (deg)
ERROR_COMPONENTS = ("east_m", "north_m", "up_m", "roll_deg", "pitch_deg", "heading_deg")
WANDER_STEP_S = 1.0          # the Gauss-Markov wanders are sampled at this step, cubic spline between
WANDER_MARGIN_S = 15.0       # grid beyond each end of a line's SBET segment (spline end effects < 1e-6)
WHITE_POSITION_HZ = 10.0     # the position's white noise is drawn per GNSS epoch at this rate
SMRMSG_STEP_S = 1.0          # epoch spacing of the smrmsg accuracy records
TRUE_CORRECTION_STEP_S = 0.1  # knot spacing of truth.json's true trajectory corrections
#: the attitude roughness model: turbulence (sines in TURBULENCE_HZ, RMS in degrees) and vibration
#: (sines in VIBRATION_HZ, scaled so the recorded 200 Hz attitude has the preset's second-difference std)
TURBULENCE_HZ = (0.3, 3.0)
TURBULENCE_DEG = (0.08, 0.03, 0.02)         # roll, pitch, heading RMS
TURBULENCE_POS_HZ = (0.2, 1.5)
TURBULENCE_M = (0.05, 0.10, 0.15)            # along, lateral, up RMS
VIBRATION_HZ = (5.0, 40.0)
N_TURBULENCE, N_VIBRATION = 8, 16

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
    h_sigma = p["trajectory_height_offset_m"]
    if p["trajectory_errors"] == "none":          # the same random draws, all amplitudes zero
        ep = ea = h_sigma = 0.0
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
            c0 = rng.normal(0.0, h_sigma) if name == "up_m" else 0.0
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


# --- the realistic profile: a rough true attitude and GNSS/INS errors -------------------------
def _second_difference_var(sines, dt=1.0 / SBET_RATE_HZ):
    """Variance of the second difference (step dt) of a sum of sines with random phases."""
    return float(sum(0.5 * (a * 4.0 * np.sin(np.pi * f * dt) ** 2) ** 2 for a, f, _ in sines))


def _random_sines(rng, n, band, rms):
    """n sines of random phase whose sum has RMS ``rms``, one in each of n equal parts of ``band``
    (Hz) so that no two beat slowly (a strip's sample then has the RMS the sum is made for)."""
    amp = rng.uniform(0.5, 1.0, n)
    step = (band[1] - band[0]) / n
    freq = band[0] + step * (np.arange(n) + 0.5 + rng.uniform(-0.3, 0.3, n))
    phase = rng.uniform(0.0, 2 * np.pi, n)
    scale = rms / np.sqrt(0.5 * np.sum(amp ** 2)) if rms > 0 else 0.0
    return [[float(a * scale), float(f), float(ph)] for a, f, ph in zip(amp, freq, phase)]


def _roughen(rng, p, lines, white_deg):
    """Add turbulence and vibration to each line's true motion (which the scanner follows) so that
    the recorded 200 Hz attitude (true motion plus white noise of ``white_deg`` per epoch) has
    p["attitude_roughness_deg"] as the std of its second difference (roll, pitch, heading)."""
    target = p["attitude_roughness_deg"]
    if target is None:
        return
    for line in lines:
        m = line["motion"]
        for key, rms in zip(("along_m", "lateral_m", "up_m"), TURBULENCE_M):
            m[key]["sines"] += _random_sines(rng, N_TURBULENCE, TURBULENCE_POS_HZ, rms)
        for key, rms, goal in zip(("roll_deg", "pitch_deg", "heading_deg"), TURBULENCE_DEG, target):
            m[key]["sines"] += _random_sines(rng, N_TURBULENCE, TURBULENCE_HZ, rms)
            vib = _random_sines(rng, N_VIBRATION, VIBRATION_HZ, 1.0)
            rest = _second_difference_var(m[key]["sines"]) + 6.0 * white_deg ** 2
            scale = np.sqrt(max(goal ** 2 - rest, 0.0) / _second_difference_var(vib))
            m[key]["sines"] += [[a * float(scale), f, ph] for a, f, ph in vib]


def _gauss_markov(rng, n, step, tau, sigma):
    """A stationary first-order Gauss-Markov sequence (n,) of RMS sigma, correlation time tau."""
    phi = np.exp(-step / tau)
    e = rng.normal(0.0, 1.0, n)
    x = np.empty(n)
    x[0] = sigma * e[0]
    q = sigma * np.sqrt(1.0 - phi * phi)
    for i in range(1, n):
        x[i] = phi * x[i - 1] + q * e[i]
    return x


def _realistic_errors(rng, p, lines, seed):
    """Draw the "realistic" or "constant" errors: per-line constants, and (realistic) two
    Gauss-Markov wanders on one grid over the whole flight and white noise per SBET epoch.
    Sets each line's "errors" and "measured"; returns truth.json's "trajectory_errors"."""
    profile = p["trajectory_errors"]
    hf = p["error_heading_factor"]
    factor = np.array([1.0, 1.0, 1.0, 1.0, 1.0, hf])
    c_m, c_deg = rng.uniform(*p["error_constant_m"]), rng.uniform(*p["error_constant_deg"])
    hz = p["error_constant_horizontal_factor"]
    const_sigma = np.array([hz * c_m, hz * c_m, c_m] + [c_deg] * 3) * factor
    bands = []
    if profile == "realistic":
        for k, periods in enumerate(p["error_wander_periods_s"]):
            w_m, w_deg = rng.uniform(*p["error_wander_m"]), rng.uniform(*p["error_wander_deg"])
            bands.append({"sigma": (np.array([w_m] * 3 + [w_deg] * 3) * factor).tolist(),
                          "tau_s": rng.uniform(periods[0], periods[1], 6).tolist(), "periods_s": list(periods)})
    white = np.array([p["error_white_m"]] * 3 + [p["error_white_deg"]] * 3) if profile == "realistic" else np.zeros(6)
    t0 = float(np.floor(lines[0]["sbet_t_start"] - WANDER_MARGIN_S))
    n = int(np.ceil((lines[-1]["sbet_t_end"] + WANDER_MARGIN_S - t0) / WANDER_STEP_S)) + 1
    grid = np.zeros((n, 6))
    for b in bands:
        b["values"] = np.column_stack([_gauss_markov(rng, n, WANDER_STEP_S, tau, s)
                                       for tau, s in zip(b["tau_s"], b["sigma"])])
        grid += b["values"]
    for k, line in enumerate(lines):
        i0 = int(np.floor((line["sbet_t_start"] - WANDER_MARGIN_S - t0) / WANDER_STEP_S))
        i1 = int(np.ceil((line["sbet_t_end"] + WANDER_MARGIN_S - t0) / WANDER_STEP_S)) + 1
        line["errors"] = {
            "profile": profile,
            "constant": (rng.normal(0.0, 1.0, 6) * const_sigma).tolist(),
            "wander_t0": t0 + i0 * WANDER_STEP_S, "wander_step_s": WANDER_STEP_S,
            "wander": grid[i0:i1].tolist(),
            "white": white.tolist(), "white_seed": [int(seed), 6, k],
            "attitude_frame": p["error_attitude_frame"],
        }
        line["measured"] = "sbet"
    total = np.sqrt(const_sigma ** 2 + sum(np.asarray(b["sigma"]) ** 2 for b in bands) + white ** 2)
    return {
        "profile": profile, "components": list(ERROR_COMPONENTS),
        "attitude_frame": p["error_attitude_frame"],
        "constant_sigma": const_sigma.tolist(), "white_sigma": white.tolist(), "total_sigma": total.tolist(),
        "wander": [{"sigma": b["sigma"], "tau_s": b["tau_s"], "periods_s": b["periods_s"]} for b in bands],
        "grid_t0": t0, "grid_step_s": WANDER_STEP_S,
        "grid": [b["values"].tolist() for b in bands],
    }


def _wander(errors, t):
    """The wander (N, 6) of a line at times t: the cubic spline of its grid window."""
    from scipy.interpolate import CubicSpline

    w = np.asarray(errors["wander"], dtype=float)
    tg = errors["wander_t0"] + np.arange(w.shape[0]) * errors["wander_step_s"]
    return CubicSpline(tg, w, axis=0)(np.asarray(t, dtype=float))


def _sbet_epochs(line):
    k0 = int(round(line["sbet_t_start"] * SBET_RATE_HZ))
    k1 = int(round(line["sbet_t_end"] * SBET_RATE_HZ))
    return np.arange(k0, k1 + 1) / SBET_RATE_HZ


def line_errors(line, t, true_attitude=None):
    """The smooth trajectory error (measured minus true, without the white noise) of one line at
    times t: (N, 6) east, north, up (m, frame L), roll, pitch, heading (deg). true_attitude:
    the line's true (N, 3) attitude at t (rad) when the caller has it."""
    t = np.asarray(t, dtype=float).ravel()
    e = line["errors"]
    if "profile" not in e:     # "drift" (and "none"): the analytic series
        tau = t - line["t_ref"]
        return np.column_stack([_eval_series(e[k], tau, 0) for k in ERROR_COMPONENTS])
    wander = _wander(e, t)
    if e.get("attitude_frame", "body") == "navigation" and wander[:, 3:].any():
        if true_attitude is None:
            true_attitude = _analytic_kinematics(line, t, measured=False)[3]
        wander[:, 3:] = euler_errors(true_attitude, wander[:, 3:])
    return np.asarray(e["constant"], dtype=float) + wander


def euler_errors(attitude, tilt_deg):
    """The roll, pitch and heading errors (deg) of an attitude (N, 3 rad, true) whose navigation
    frame is rotated by ``tilt_deg`` (N, 3: about north, east, down, deg): R_b^n measured =
    R(tilt) R_b^n true, the rotation by the vector ``tilt`` (Rodrigues)."""
    att = np.asarray(attitude, dtype=float)
    v = np.radians(np.asarray(tilt_deg, dtype=float))
    angle = np.linalg.norm(v, axis=1)
    axis = v / np.where(angle > 0.0, angle, 1.0)[:, None]
    k = np.zeros((v.shape[0], 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k -= np.transpose(k, (0, 2, 1))
    rot = (np.eye(3) + np.sin(angle)[:, None, None] * k
           + (1.0 - np.cos(angle))[:, None, None] * np.einsum("nij,njk->nik", k, k))
    measured = rpy_from_matrix(np.einsum("nij,njk->nik", rot, r_b2n(att[:, 0], att[:, 1], att[:, 2])))
    d = np.column_stack(measured) - att
    d[:, 2] = (d[:, 2] + np.pi) % (2.0 * np.pi) - np.pi
    return np.degrees(d)


def _sbet_raw(line):
    """The SBET's epochs and their recorded position (L, m) and attitude (rad): truth plus the
    smooth errors plus the white noise: the attitude's independent at each (IMU) epoch, the
    position's at each GNSS epoch (WHITE_POSITION_HZ) with a cubic spline between, so that the
    SBET's velocities (the derivatives) agree with its positions as a real filter's do."""
    from scipy.interpolate import CubicSpline

    t = _sbet_epochs(line)
    p_l, _, _, att, _ = _analytic_kinematics(line, t, measured=False)
    e = line_errors(line, t, att)
    white = np.asarray(line["errors"]["white"], dtype=float)
    if white.any():
        rng = np.random.default_rng(line["errors"]["white_seed"])
        e[:, 3:] += rng.normal(0.0, 1.0, (t.size, 3)) * white[3:]
        tg = np.arange(np.floor(t[0] * WHITE_POSITION_HZ) - 2, np.ceil(t[-1] * WHITE_POSITION_HZ) + 3) / WHITE_POSITION_HZ
        e[:, :3] += CubicSpline(tg, rng.normal(0.0, 1.0, (tg.size, 3)) * white[:3], axis=0)(t)
    return t, p_l + e[:, :3], att + np.radians(e[:, 3:])


_SPLINES = OrderedDict()


def _measured_splines(line):
    """(position spline (L, m), attitude spline (rad)) through the line's SBET records: the
    measured trajectory as StripCal's reader interpolates it (cubic, not-a-knot). Cached."""
    from scipy.interpolate import CubicSpline

    key = hashlib.sha1(json.dumps([line["name"], line["sbet_t_start"], line["sbet_t_end"], line["motion"],
                                   line["errors"]], sort_keys=True).encode()).hexdigest()
    if key not in _SPLINES:
        t, pos, att = _sbet_raw(line)
        _SPLINES[key] = (CubicSpline(t, pos, axis=0), CubicSpline(t, att, axis=0))
        while len(_SPLINES) > 8:
            _SPLINES.popitem(last=False)
    return _SPLINES[key]


def true_trajectory_correction(line, step_s=TRUE_CORRECTION_STEP_S):
    """The TrajectoryCorrection that takes a line's measured trajectory to the true one (minus its
    smooth errors; the white noise is not a correction), knots ``step_s`` apart over the strip."""
    from ..geo.trajectory_correction import TrajectoryCorrection

    n = max(int(np.ceil((line["t_end"] - line["t_start"]) / step_s)), 1)
    knots = np.linspace(line["t_start"], line["t_end"], n + 1)
    e = line_errors(line, knots)
    return TrajectoryCorrection(knots, -e[:, :3], -np.radians(e[:, 3:]))


def _smrmsg_records(line, trajectory_errors):
    """smrmsg records (n, 10) of one line: time, north, east, down position RMS (m), north, east,
    down velocity RMS (m/s), roll, pitch, heading RMS (arc minutes), at SMRMSG_STEP_S: the
    profile's stationary sigmas (what an honest filter would report)."""
    t0 = np.ceil(line["sbet_t_start"] / SMRMSG_STEP_S) * SMRMSG_STEP_S
    t = np.arange(t0, line["sbet_t_end"] + 1e-9, SMRMSG_STEP_S)
    s = np.asarray(trajectory_errors["total_sigma"], dtype=float)
    vel = np.zeros(3)
    for b in trajectory_errors["wander"]:     # RMS rate of a Gauss-Markov sampled at WANDER_STEP_S
        sig, tau = np.asarray(b["sigma"][:3]), np.asarray(b["tau_s"][:3])
        vel = vel + sig ** 2 * 2.0 / (tau * WANDER_STEP_S)
    vel = np.sqrt(vel)
    rec = np.empty((t.size, 10), dtype="<f8")
    rec[:, 0] = t
    rec[:, 1:4] = [s[1], s[0], s[2]]
    rec[:, 4:7] = [vel[1], vel[0], vel[2]]
    rec[:, 7:10] = s[3:] * 60.0
    return rec


def _analytic_kinematics(line, t, measured):
    """The kinematics of the motion series (plus the "drift" error series when measured)."""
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


def _kinematics(line, t, measured):
    """Position, velocity, acceleration in L (N, 3) and attitude, attitude rates (N, 3) rad.

    The true trajectory is analytic (the motion series). The measured one (what the SBET holds)
    is analytic too for the "drift" profile; for the others it is the SBET's records
    interpolated as StripCal's reader does (a cubic spline), since the white noise exists only
    at the records' epochs."""
    if measured and line.get("measured") == "sbet":
        pos, att = _measured_splines(line)
        t = np.asarray(t, dtype=float)
        return pos(t), pos(t, 1), pos(t, 2), att(t), att(t, 1)
    return _analytic_kinematics(line, t, measured)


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
    t = _sbet_epochs(line)
    p_l, v_l, a_l, att, rate = _kinematics(line, t, measured=True)
    if line.get("measured") == "sbet":      # the records themselves, not their spline's rounding
        _, p_l, att = _sbet_raw(line)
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
