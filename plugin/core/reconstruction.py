"""Observation reconstruction: invert every LAS point to (rho, theta) and the along-track residual.

Each point p of a strip, with the trajectory interpolated at its time, is inverted through
seed eq. 6 (:func:`.georeferencing.inverse_ecef`): ``u = (R_bore R_s^b)^T (R_b^n^T R_n^e^T (p - X)
- l_b)`` gives the measured range and scan angle and ``u_x``, the along-track residual, which is
zero when points, trajectory, times, lever arm and mounting agree. A time offset or a wrong
mounting shows up there first; :func:`consistency` judges it by angle (``u_x / rho``),
:func:`suggest_mounting` and :func:`time_offset_estimate` explain it.
"""

import itertools
from dataclasses import dataclass, field, fields
from typing import Optional

import numpy as np

from .errors import InputError, TimeSystemError
from .geo.crs import CrsTransformer
from .geo.rotations import rpy_from_matrix, rpy_matrix
from .geo.sensor import inverse_ecef, true_range_angle
from .io.las import SCAN_ANGLE_UNIT_DEG
from .io.pointcloud import select_points
from .progress import ensure

#: Consistency limit on RMS(along / rho), degrees. The along-track residual of a consistent
#: strip comes from the trajectory's attitude error (IMU pitch/heading, 0.003-0.005 deg for
#: navigation-grade systems: the default ``sigmas.attitude_deg``), its interpolation and the
#: point timing (1 ms at 60 m/s is 6 cm, 0.0034 deg at 1 km) and the 1 mm coordinate quantisation
#: (0.00006 deg at 1 km). At 5 km range 0.005 deg is 0.44 m: decimetres of residual pass, while a
#: time offset of 0.01 s (0.6 m) or a mounting error above 0.005 deg does not.
DEFAULT_MAX_ALONG_DEG = 0.005

#: Limit on the RMS difference between the reconstructed scan angle and the LAS scan-angle field,
#: degrees: generous because the field is rounded to whole degrees in formats 0-5 and some
#: vendors include the aircraft roll; a flipped scan direction (180 deg mounting) differs by
#: 2 theta, tens of degrees.
DEFAULT_MAX_SCAN_FIELD_DEG = 5.0

#: Points per chunk (about 200 MB of temporaries per chunk).
CHUNK = 262_144

_ARRAYS = ("time", "pos_ecef", "lat", "lon", "h", "roll", "pitch", "heading", "rho", "theta",
           "along", "point_ecef", "valid", "index", "scan_angle_las")


@dataclass
class Observations:
    """Per-point observations of one strip, core units (radians, metres, GPS week seconds).

    Points outside the trajectory coverage (``valid`` False) keep ``time``, ``index`` and
    ``scan_angle_las`` and hold NaN in every other field (``point_ecef`` too, so that no consumer
    uses them by mistake). ``rho``/``theta`` are the measured values (the sensor's a priori
    range/scan-angle errors removed); ``along`` is ``u_x`` (m). ``scan_angle_las`` is the file's
    scan-angle field (radians) or None, ``scan_angle_step`` its quantum (radians); ``time_info``
    says how the time system was decided, ``coverage`` is the trajectory's coverage report."""

    strip: object
    time: np.ndarray
    pos_ecef: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    h: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    heading: np.ndarray
    rho: np.ndarray
    theta: np.ndarray
    along: np.ndarray
    point_ecef: np.ndarray
    valid: np.ndarray
    index: np.ndarray
    n_outside: int = 0
    name: str = ""
    scan_angle_las: Optional[np.ndarray] = None
    scan_angle_step: float = 0.0
    time_info: dict = field(default_factory=dict)
    coverage: dict = field(default_factory=dict)
    crs_wkt: Optional[str] = None

    @property
    def n(self):
        return int(self.time.shape[0])

    @property
    def n_valid(self):
        return int(np.count_nonzero(self.valid))

    def subset(self, mask):
        """A new Observations with the points of a boolean mask or index array
        (``n_outside`` counts the invalid points kept)."""
        out = select_points(self, mask, _ARRAYS)
        out.n_outside = int(out.n - out.n_valid)
        return out


# --- reconstruction ------------------------------------------------------------------------
def _transformer(crs, strip):
    if isinstance(crs, CrsTransformer):
        return crs
    return CrsTransformer(crs if crs is not None else strip.crs_wkt)


def time_conversion(strip, traj, time_system="auto", gps_week=None, time_offset_s=0.0):
    """How the strip's LAS GPS time meets the trajectory: ``(conv, offset)`` with
    ``t_week = conv.apply(gps_time + offset)`` (a :class:`.timesystem.TimeConversion`).

    'auto' reads the header's global-encoding bit 0, cross-checked against the values
    (:func:`.timesystem.detect_system`; its remarks go first into ``conv.notes``). No overlap
    with the trajectory raises :class:`TimeSystemError` with both ranges and the likely cause.
    Correction applies the same rule chunk by chunk."""
    from .io import timesystem as ts

    off = float(time_offset_s or 0.0)
    raw = np.asarray(strip.gps_time, dtype=float) + off
    notes = []
    system = ts.detect_system(strip.info, (raw.min(), raw.max()), notes) if time_system == "auto" else time_system
    conv = ts.reconcile(raw, traj.time_range(), system, gps_week, name=f"{strip.path} ({strip.name})")
    conv.notes = notes + [n for n in conv.notes if n not in notes]
    return conv, off


def strip_week_seconds(strip, traj, time_system="auto", gps_week=None, time_offset_s=0.0):
    """LAS GPS time of ``strip`` as GPS seconds of week (``time_offset_s`` added) and how the
    time system was decided (JSON-able dict: system, reason, gps_week, notes, ranges)."""
    from .io import timesystem as ts

    conv, off = time_conversion(strip, traj, time_system, gps_week, time_offset_s)
    t = conv.apply(np.asarray(strip.gps_time, dtype=float) + off)
    bit = strip.info.adjusted_standard_time
    bit_text = f"global-encoding bit 0 {'set' if bit else 'clear'}"
    if time_system != "auto":
        reason = f"given as {time_system} ({bit_text})"
    elif conv.system == ("adjusted_standard" if bit else "week_seconds"):
        reason = bit_text
    else:
        reason = conv.notes[0] if conv.notes else f"from the values ({bit_text})"
    info = {"system": conv.system, "reason": reason, "gps_week": conv.gps_week, "notes": list(conv.notes),
            "file_range_s": [float(strip.gps_time.min()), float(strip.gps_time.max())],
            "week_seconds_range_s": [float(t.min()), float(t.max())], "time_offset_s": off}
    if strip.info.creation_year:
        try:
            info["header_date_week"] = ts.gps_week_from_date(strip.info.creation_year, strip.info.creation_doy)
        except TimeSystemError:
            info["header_date_week"] = None
    return t, info


def reconstruct(strip, traj, sensor, crs=None, time_system="auto", gps_week=None, time_offset_s=0.0,
                max_gap_s=1.0, progress=None, strip_id=None, chunk=CHUNK):
    """Invert every point of ``strip`` with ``traj`` and ``sensor``: :class:`Observations`.

    ``crs``: a :class:`CrsTransformer`, a CRS string (WKT, EPSG:XXXX) or None (the strip's).
    Points outside the trajectory coverage (beyond its ends or in gaps longer than ``max_gap_s``)
    are counted (``n_outside``, ``coverage`` report); no time overlap raises
    :class:`TimeSystemError` (both ranges and the likely cause), no point inside
    :class:`TrajectoryError`."""
    head, chunks = reconstruct_chunks(strip, traj, sensor, crs, time_system, gps_week, time_offset_s,
                                      max_gap_s, progress, strip_id, chunk)
    n = head.n
    nan3 = np.full((n, 3), np.nan)
    obs = Observations(
        strip=head.strip, name=head.name, time=head.time, pos_ecef=nan3.copy(),
        lat=np.full(n, np.nan), lon=np.full(n, np.nan), h=np.full(n, np.nan), roll=np.full(n, np.nan),
        pitch=np.full(n, np.nan), heading=np.full(n, np.nan), rho=np.full(n, np.nan),
        theta=np.full(n, np.nan), along=np.full(n, np.nan), point_ecef=nan3, valid=head.valid.copy(),
        index=head.index, time_info=head.time_info, coverage=head.coverage, crs_wkt=head.crs_wkt,
        scan_angle_las=head.scan_angle_las, scan_angle_step=head.scan_angle_step)
    for sl, part in chunks:
        for f in fields(Observations):
            if f.name in _ARRAYS and f.name not in ("time", "index", "scan_angle_las"):
                getattr(obs, f.name)[sl] = getattr(part, f.name)
    obs.n_outside = int(n - obs.n_valid)
    return obs


def reconstruct_chunks(strip, traj, sensor, crs=None, time_system="auto", gps_week=None, time_offset_s=0.0,
                       max_gap_s=1.0, progress=None, strip_id=None, chunk=CHUNK):
    """:func:`reconstruct` piece by piece, for callers that keep only part of it: returns
    ``(head, chunks)``. ``head`` is an Observations holding the per-point ``time``, ``index``,
    ``valid`` (the trajectory's coverage; the chunks refine it) and ``scan_angle_las`` and the
    strip's time and coverage reports, its other arrays empty; ``chunks`` yields ``(slice,
    Observations of those points)`` in order."""
    progress = ensure(progress)
    name = strip.name
    if strip.n == 0:
        raise InputError(f"{strip.path}: strip {name} has no points to reconstruct")
    tr = _transformer(crs, strip)
    t, tinfo = strip_week_seconds(strip, traj, time_system, gps_week, time_offset_s)
    inside, cov = traj.coverage(t, max_gap_s, name=f"{strip.path} ({name})")
    inside = np.asarray(inside, dtype=bool)
    n = strip.n
    empty, empty3 = np.empty(0), np.empty((0, 3))
    head = Observations(
        strip=name if strip_id is None else strip_id, name=name, time=t, pos_ecef=empty3, lat=empty, lon=empty,
        h=empty, roll=empty, pitch=empty, heading=empty, rho=empty, theta=empty, along=empty, point_ecef=empty3,
        valid=inside, index=np.asarray(strip.index), time_info=tinfo, coverage=cov, crs_wkt=tr.wkt)
    if strip.scan_angle_deg is not None:
        head.scan_angle_las = np.radians(np.asarray(strip.scan_angle_deg, dtype=float))
        head.scan_angle_step = np.radians(SCAN_ANGLE_UNIT_DEG if strip.info.point_format >= 6 else 1.0)

    def chunks():
        for s in range(0, n, chunk):
            progress.check()
            e = min(n, s + chunk)
            sl = slice(s, e)
            k = e - s
            nan3 = np.full((k, 3), np.nan)
            part = Observations(
                strip=head.strip, name=name, time=t[sl], pos_ecef=nan3.copy(), lat=np.full(k, np.nan),
                lon=np.full(k, np.nan), h=np.full(k, np.nan), roll=np.full(k, np.nan), pitch=np.full(k, np.nan),
                heading=np.full(k, np.nan), rho=np.full(k, np.nan), theta=np.full(k, np.nan),
                along=np.full(k, np.nan), point_ecef=nan3, valid=inside[sl].copy(), index=head.index[sl],
                crs_wkt=tr.wkt)
            m = np.flatnonzero(inside[sl])
            if m.size:
                st = traj.interpolate(t[sl][m])
                ok = np.asarray(st.valid, dtype=bool)
                part.valid[m[~ok]] = False
                m, sel = m[ok], np.flatnonzero(ok)
                part.point_ecef[m] = tr.to_ecef(strip.x[sl][m], strip.y[sl][m], strip.z[sl][m])
                for key in ("lat", "lon", "h", "roll", "pitch", "heading"):
                    getattr(part, key)[m] = np.asarray(getattr(st, key))[sel]
                part.pos_ecef[m] = np.asarray(st.pos_ecef)[sel]
                rho, theta, along = inverse_ecef(part.point_ecef[m], part.pos_ecef[m], part.lat[m], part.lon[m],
                                                 part.roll[m], part.pitch[m], part.heading[m], sensor)
                part.rho[m], part.theta[m], part.along[m] = rho, theta, along
            head.valid[sl] = part.valid
            part.n_outside = int(k - part.n_valid)
            progress.update(e / n, f"{name}: reconstructing range and scan angle")
            yield sl, part

    return head, chunks()


# --- consistency ---------------------------------------------------------------------------------
def _rms(a):
    return float(np.sqrt(np.mean(np.square(a)))) if a.size else float("nan")


def _stats(a, scale=1.0):
    """min/max/mean of ``a * scale`` (None when empty)."""
    if not a.size:
        return {"min": None, "max": None, "mean": None}
    return {"min": float(a.min() * scale), "max": float(a.max() * scale), "mean": float(a.mean() * scale)}


def _along_angle(u):
    """Angle of u out of the scan plane, atan(u_x / |(u_y, u_z)|) (bounded, radians)."""
    return np.arctan2(u[:, 0], np.hypot(u[:, 1], u[:, 2]))


def _field_diff(theta, field, roll):
    """theta minus the LAS scan-angle field, wrapped: the better of 'field without' and 'field
    with the aircraft roll' (vendors differ)."""
    d0 = _wrap(theta - field)
    d1 = _wrap(theta + roll - field)
    return d0 if np.mean(np.abs(d0)) <= np.mean(np.abs(d1)) else d1


def _usable_field(obs, m):
    """The LAS scan-angle field (radians) at m, or None when absent or constant (not filled)."""
    if obs.scan_angle_las is None:
        return None
    f = obs.scan_angle_las[m]
    return f if f.size and np.ptp(f) > 0 else None


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def consistency(obs, max_along_deg=DEFAULT_MAX_ALONG_DEG, max_scan_field_deg=DEFAULT_MAX_SCAN_FIELD_DEG,
                n_bins=8):
    """Along-track residual statistics and the verdict (JSON-able dict, degrees at this boundary).

    ``consistent`` is True when RMS(along / rho) < ``max_along_deg`` (judged by angle: the
    residual grows with range) and, if the file has a usable scan-angle field, the reconstructed
    scan angle agrees with it to ``max_scan_field_deg`` RMS."""
    m = obs.valid & np.isfinite(obs.along) & (obs.rho > 0)
    along, rho, theta = obs.along[m], obs.rho[m], obs.theta[m]
    ang = np.arctan2(along, rho)
    out = {
        "n_points": obs.n, "n_valid": int(m.sum()), "n_outside": int(obs.n_outside),
        "along_rms_m": _rms(along), "along_max_m": float(np.abs(along).max()) if along.size else None,
        "along_mean_m": float(along.mean()) if along.size else None,
        "angle_rms_rad": _rms(ang), "angle_rms_deg": float(np.degrees(_rms(ang))),
        "angle_max_deg": float(np.degrees(np.abs(ang).max())) if ang.size else None,
        "range_m": _stats(rho),
        "scan_angle_deg": _stats(theta, np.degrees(1.0)),
        "max_along_deg": float(max_along_deg),
    }
    bins = []
    if theta.size:
        edges = np.linspace(theta.min(), theta.max() + 1e-12, n_bins + 1)
        k = np.clip(np.searchsorted(edges, theta, side="right") - 1, 0, n_bins - 1)
        for b in range(n_bins):
            s = k == b
            bins.append({"theta_lo_deg": float(np.degrees(edges[b])), "theta_hi_deg": float(np.degrees(edges[b + 1])),
                         "n": int(s.sum()), "along_rms_m": _rms(along[s]),
                         "angle_rms_deg": float(np.degrees(_rms(ang[s])))})
    out["bins"] = bins
    field = _usable_field(obs, m)
    out["scan_field_rms_deg"] = (None if field is None else
                                 float(np.degrees(_rms(_field_diff(theta, field, obs.roll[m])))))
    out["max_scan_field_deg"] = float(max_scan_field_deg)
    problems = []
    if not along.size:
        problems.append("no point inside the trajectory")
    elif out["angle_rms_deg"] >= max_along_deg:
        problems.append(f"along-track residual RMS {out['angle_rms_deg']:.4g} deg "
                        f"({out['along_rms_m']:.3f} m) exceeds {max_along_deg:g} deg")
    if out["scan_field_rms_deg"] is not None and out["scan_field_rms_deg"] > max_scan_field_deg:
        problems.append(f"reconstructed scan angle differs from the LAS scan-angle field by "
                        f"{out['scan_field_rms_deg']:.3g} deg RMS (limit {max_scan_field_deg:g} deg)")
    out["problems"] = problems
    out["consistent"] = not problems
    return out


# --- mounting suggestion ---------------------------------------------------------------------------
def _sample(obs, n_max, seed=0):
    m = np.flatnonzero(obs.valid & np.isfinite(obs.along) & (obs.rho > 0))
    if m.size > n_max:
        m = np.sort(np.random.default_rng(seed).choice(m, n_max, replace=False))
    return m


def scanner_body_vectors(obs, sensor, idx=None):
    """q = R_bore^T (r_b - l_b) per point (N, 3): the laser vector in the mounting's parent frame,
    from which any candidate mounting M gives u = M^T q."""
    idx = slice(None) if idx is None else idx
    rho_t, theta_t = true_range_angle(obs.rho[idx], obs.theta[idx], sensor)
    u = np.column_stack([obs.along[idx], rho_t * np.sin(theta_t), rho_t * np.cos(theta_t)])
    return u @ sensor.r_sb().T


def _axis_rotations():
    """The 24 proper rotations that map axes onto axes (multiples of 90 deg about each axis),
    the identity first."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            r = np.zeros((3, 3))
            r[range(3), perm] = signs
            if np.linalg.det(r) > 0:
                out.append(r)
    return out


AXIS_ROTATIONS = _axis_rotations()


def _angle(r):
    """Rotation angle of a rotation matrix (radians)."""
    return float(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))


def _mounting_cost(u, field, roll):
    """Along-track angle RMS plus penalties that tell apart the rotations about the scan-plane
    normal: mismatch with the LAS scan-angle field, else pulses looking upwards."""
    along = _rms(_along_angle(u))
    theta = np.arctan2(u[:, 1], u[:, 2])
    if field is not None:
        pen = np.mean(np.abs(_field_diff(theta, field, roll)))
    else:
        pen = np.mean(u[:, 2] < 0) + abs(np.median(theta)) / np.pi
    return along + pen


def suggest_mounting(obs, sensor, n_sample=20000, max_along_deg=DEFAULT_MAX_ALONG_DEG,
                     max_scan_field_deg=DEFAULT_MAX_SCAN_FIELD_DEG, seed=0):
    """The scanner mounting R_s^b that removes the along-track residual (JSON-able dict).

    Tries the current mounting turned by the 24 multiples of 90 deg about the axes (a mounting
    given 90 or 180 deg wrong), keeps the best, then refines it with scipy's least_squares.
    The along-track residual fixes the scan plane's normal (a scan plane turned in heading by
    kappa against the assumed mounting gives ``along = -rho sin(kappa) sin(theta)``, a pitch phi
    ``rho sin(phi) cos(theta)``); the rotation about the normal (mounting roll, or a 180 deg flip
    of the scan direction) comes from the LAS scan-angle field when there is one, else from the
    pulses looking downwards. A roll correction below a tenth of the field's quantum (or three
    standard errors) is not applied: the bore-sight roll takes it up in the calibration."""
    from scipy.optimize import least_squares

    idx = _sample(obs, n_sample, seed)
    if not idx.size:
        raise InputError(f"strip {obs.name}: no point inside the trajectory to fit a mounting to")
    q = scanner_body_vectors(obs, sensor, idx)
    field = _usable_field(obs, idx)
    roll_ac = obs.roll[idx]
    m0 = sensor.r_sb()
    cands = [m0 @ c for c in AXIS_ROTATIONS]
    costs = [_mounting_cost(q @ c, field, roll_ac) for c in cands]
    dist = [_angle(m0.T @ c) for c in cands]
    # ties (rotations the data cannot tell apart): nearest the current mounting, then identity
    near = [i for i in range(len(cands)) if costs[i] <= min(costs) + 1e-6]
    best = min(near, key=lambda i: (round(dist[i], 6), _angle(cands[i])))
    c = cands[best]

    def resid(x):  # pitch and heading of a small correction; roll does not change u_x
        return _along_angle(q @ (c @ rpy_matrix(0.0, x[0], x[1])))

    fit = least_squares(resid, np.zeros(2), method="lm", x_scale=1e-3)
    rot = c @ rpy_matrix(0.0, fit.x[0], fit.x[1])
    u = q @ rot
    if field is None:
        roll_note = "roll kept: no scan-angle field, and the along-track residual does not determine it"
    else:
        d = _field_diff(np.arctan2(u[:, 1], u[:, 2]), field, roll_ac)
        d = d[np.abs(d - np.median(d)) <= 2 * max(obs.scan_angle_step, 1e-4)]
        droll = -float(np.mean(d))            # rot @ R_x(droll) turns theta into theta + droll
        limit = max(obs.scan_angle_step / 10, 3 * float(np.std(d)) / np.sqrt(max(d.size, 1)))
        step = np.degrees(obs.scan_angle_step)
        if abs(droll) > limit:
            rot = rot @ rpy_matrix(droll, 0.0, 0.0)
            u = q @ rot
            roll_note = (f"roll from the LAS scan-angle field (quantum {step:g} deg): the calibration's "
                         "bore-sight roll refines it")
        else:
            roll_note = (f"roll kept: the LAS scan-angle field (quantum {step:g} deg) agrees to "
                         f"{np.degrees(droll):.3f} deg, which the bore-sight roll takes up")
    r, p, h = (float(np.degrees(a)) for a in rpy_from_matrix(rot))
    ang, ang0 = _along_angle(u), _along_angle(q @ m0)
    theta = np.arctan2(u[:, 1], u[:, 2])
    out = {
        "mounting_deg": [round(a, 4) + 0.0 for a in (r, p, h)],
        "rotation_from_current_deg": float(np.degrees(_angle(m0.T @ rot))),
        "right_angle_candidate": bool(best != 0),
        "angle_rms_before_deg": float(np.degrees(_rms(ang0))),
        "angle_rms_after_deg": float(np.degrees(_rms(ang))),
        "along_rms_after_m": _rms(u[:, 0]),
        "scan_angle_after_deg": _stats(theta, np.degrees(1.0)),
        "scan_field_rms_before_deg": None, "scan_field_rms_after_deg": None,
        "roll_note": roll_note,
        "n_sample": int(idx.size),
    }
    explains = out["angle_rms_after_deg"] < max_along_deg
    if field is not None:
        u0 = q @ m0
        out["scan_field_rms_before_deg"] = float(np.degrees(_rms(_field_diff(np.arctan2(u0[:, 1], u0[:, 2]),
                                                                             field, roll_ac))))
        out["scan_field_rms_after_deg"] = float(np.degrees(_rms(_field_diff(theta, field, roll_ac))))
        explains = explains and out["scan_field_rms_after_deg"] <= max_scan_field_deg
    out["explains"] = bool(explains)
    return out


# --- time offset -------------------------------------------------------------------------------------
def time_offset_estimate(obs, traj, sensor, n_sample=20000, iterations=4, step_s=0.01,
                         max_along_deg=DEFAULT_MAX_ALONG_DEG, seed=0):
    """Estimate the offset dt to add to the point times that removes the along-track residual.

    A time offset moves the interpolated position by ``v dt``: the residual is about the
    aircraft's velocity along the scanner x axis times dt (plus pitch/heading rates times dt).
    The sensitivity d(along)/d(dt) is taken by re-inverting a sample with the trajectory at
    ``t +- step_s`` (velocity and rates at once) and dt solved by Gauss-Newton regression.
    Returns a JSON-able dict with ``time_offset_s``, the forward speed and the residual after."""
    idx = _sample(obs, n_sample, seed)
    if not idx.size:
        raise InputError(f"strip {obs.name}: no point inside the trajectory to estimate a time offset from")
    p, t = obs.point_ecef[idx], obs.time[idx]

    def along_at(dt):
        st = traj.interpolate(t + dt)
        rho, _, along = inverse_ecef(p, st.pos_ecef, st.lat, st.lon, st.roll, st.pitch, st.heading, sensor)
        ok = np.asarray(st.valid, dtype=bool) & np.isfinite(along)
        return along, rho, ok

    a0 = obs.along[idx]
    dt, speed = 0.0, float("nan")
    for _ in range(iterations):
        a, _, ok = along_at(dt)
        ap, _, okp = along_at(dt + step_s)
        am, _, okm = along_at(dt - step_s)
        ok = ok & okp & okm
        if ok.sum() < 10:
            break
        jac = (ap[ok] - am[ok]) / (2 * step_s)
        ddt = -float(np.dot(jac, a[ok]) / np.dot(jac, jac))
        speed = float(-np.mean(jac))
        dt += ddt
        if abs(ddt) < 1e-7:
            break
    a, rho, ok = along_at(dt)
    ang = np.arctan2(a[ok], rho[ok])
    after = float(np.degrees(_rms(ang)))
    return {
        "time_offset_s": float(dt),
        "forward_speed_mps": speed,
        "along_rms_before_m": _rms(a0),
        "angle_rms_before_deg": float(np.degrees(_rms(np.arctan2(a0, obs.rho[idx])))),
        "along_rms_after_m": _rms(a[ok]),
        "angle_rms_after_deg": after,
        "explains": bool(ok.sum() > 0 and after < max_along_deg),
        "n_sample": int(ok.sum()),
    }
