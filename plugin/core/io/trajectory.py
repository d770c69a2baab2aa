"""The aircraft trajectory: SBET (with its smrmsg accuracy file), TerraScan TRJ and ASCII
readers, validation, interpolation, coverage.

Internal units: GPS seconds of week, radians, metres, TRUE heading (clockwise from
true north). Interpolation (:meth:`Trajectory.interpolate`):

* position: cubic Hermite in ECEF using the velocities (NED rotated to ECEF) when the
  trajectory has them and they agree with the positions, else a not-a-knot cubic spline
  per ECEF coordinate (both in numpy, ``spline.py``: scipy's definitions); lat/lon/h from :func:`~.georeferencing.ecef_to_geodetic`. At
  200 Hz and 60 m/s in a 1 km-radius turn with climbing, both are within a few
  micrometres of the truth (tests/io/test_trajectory.py).
* attitude: not-a-knot cubic spline on roll, pitch and the unwrapped heading. Its error
  is about (5/384) h^4 max|angle''''| (h = record spacing): at 200 Hz about 8e-12 s^4
  times the fourth derivative, e.g. 2e-10 rad for a 1 Hz, 1 degree roll oscillation
  (linear interpolation would give 2e-6 rad). Next to a genuinely sharp change
  (a step between two records) a cubic rings for a few records.
"""

import os
import re
import struct
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ..errors import TrajectoryError
from ..geo.crs import CrsTransformer
from ..geo.ellipsoid import ecef_to_geodetic, geodetic_to_ecef
from ..geo.rotations import r_n2e
from .staging import atomic_write

SBET_RECORD_BYTES = 136
SBET_FIELDS = ("time", "lat", "lon", "h", "vx", "vy", "vz", "roll", "pitch", "platform_heading",
               "wander", "ax", "ay", "az", "wx", "wy", "wz")
_ANGLE_LIMITS = (("lat", np.pi / 2, "pi/2"), ("lon", 2 * np.pi, "2 pi"), ("roll", np.pi, "pi"),
                 ("pitch", np.pi / 2, "pi/2"), ("heading", 2 * np.pi, "2 pi"))
_ANGLE_MARGIN = 1e-6
# beyond these no aircraft trajectory goes (and the interpolation would overflow)
_MAGNITUDE_LIMITS = (("time", 1e10, "s"), ("h", 1e7, "m"), ("vel_n", 1e4, "m/s"),
                     ("vel_e", 1e4, "m/s"), ("vel_d", 1e4, "m/s"))
_VELOCITY_TOLERANCE = 0.5   # m/s, median disagreement of velocities and positions
_EVAL_CHUNK = 1 << 20


@dataclass
class TrajectoryState:
    """Interpolated trajectory at query times; NaN and valid=False outside the trajectory."""

    lat: np.ndarray
    lon: np.ndarray
    h: np.ndarray
    pos_ecef: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    heading: np.ndarray
    valid: np.ndarray


@dataclass(eq=False)
class TrajectoryAccuracy:
    """The trajectory's own a priori accuracy per epoch (e.g. an SBET's smrmsg file): standard
    deviations of the position (north, east, down, metres) and the attitude (roll, pitch,
    heading, radians) at ``time`` (GPS seconds of week, increasing)."""

    time: np.ndarray
    position: np.ndarray     # (K, 3) north, east, down sigma, m
    attitude: np.ndarray     # (K, 3) roll, pitch, heading sigma, rad
    source: str = ""

    def at(self, t):
        """(position sigmas (N, 3), attitude sigmas (N, 3)) interpolated at times ``t``."""
        t = np.asarray(t, dtype=float).ravel()
        pos = np.column_stack([np.interp(t, self.time, self.position[:, c]) for c in range(3)])
        att = np.column_stack([np.interp(t, self.time, self.attitude[:, c]) for c in range(3)])
        return pos, att


@dataclass(eq=False)
class Trajectory:
    """Time (GPS s of week), lat/lon (rad), h (ellipsoidal m), roll/pitch/true heading (rad).

    ``vel_ned`` (N, 3) m/s or None. Validated on construction (TrajectoryError naming
    ``source``, the record and the field). ``warnings`` collects remarks (e.g. velocities
    not used). ``accuracy``: the trajectory's own per-epoch sigmas (:class:`TrajectoryAccuracy`)
    when a reader found them, else None."""

    time: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    h: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    heading: np.ndarray
    vel_ned: Optional[np.ndarray] = None
    source: str = ""
    warnings: list = field(default_factory=list, repr=False)
    accuracy: Optional[TrajectoryAccuracy] = field(default=None, repr=False)

    _SCALARS = ("time", "lat", "lon", "h", "roll", "pitch", "heading")

    def __post_init__(self):
        for name in self._SCALARS:
            setattr(self, name, np.ascontiguousarray(getattr(self, name), dtype=float).ravel())
        if self.vel_ned is not None:
            self.vel_ned = np.ascontiguousarray(self.vel_ned, dtype=float)
        self._pp = None
        self._validate()

    # -- validation --------------------------------------------------------------------
    def _where(self):
        return self.source or "trajectory"

    def _validate(self):
        src = self._where()
        n = self.time.size
        for name in self._SCALARS:
            if getattr(self, name).size != n:
                raise TrajectoryError(f"{src}: field {name} has {getattr(self, name).size} values, "
                                      f"time has {n}")
        if self.vel_ned is not None and self.vel_ned.shape != (n, 3):
            raise TrajectoryError(f"{src}: vel_ned has shape {self.vel_ned.shape}, expected ({n}, 3)")
        if n < 2:
            raise TrajectoryError(f"{src}: {n} record(s); a trajectory needs at least 2")
        checks = [(name, getattr(self, name)) for name in self._SCALARS]
        if self.vel_ned is not None:
            checks += [(f"vel_{c}", self.vel_ned[:, k]) for k, c in enumerate("ned")]
        for name, v in checks:
            bad = ~np.isfinite(v)
            if bad.any():
                i = int(np.argmax(bad))
                raise TrajectoryError(
                    f"{src}: record {i + 1} of {n} (time {self.time[i]!r} s): field {name} is "
                    f"{v[i]!r} ({int(bad.sum())} non-finite values in {name}); repair or cut the records")
        values = dict(checks)
        for name, limit, unit in _MAGNITUDE_LIMITS:
            v = values.get(name)
            if v is not None and (np.abs(v) > limit).any():
                i = int(np.argmax(np.abs(v) > limit))
                raise TrajectoryError(f"{src}: field {name} is {v[i]:.6g} {unit} at record {i + 1}, "
                                      f"beyond +-{limit:g} {unit}: the file is corrupt or not this format")
        for name, limit, text in _ANGLE_LIMITS:
            v = getattr(self, name)
            over = np.abs(v) > limit + _ANGLE_MARGIN
            if over.any():
                i = int(np.argmax(over))
                raise TrajectoryError(
                    f"{src}: field {name} is {v[i]:.6g} at record {i + 1}, beyond +-{text} rad: "
                    "looks like degrees where radians are expected (SBET angles are radians; for "
                    "an ASCII trajectory set angle_units to 'deg')")
        d = np.diff(self.time)
        bad = np.flatnonzero(~(d > 0))
        if bad.size:
            i = int(bad[0])
            raise TrajectoryError(
                f"{src}: time is not strictly increasing: record {i + 2} has time {self.time[i + 1]!r} s, "
                f"record {i + 1} {self.time[i]!r} s ({bad.size} such places); sort the records and "
                "remove duplicates")

    # -- basic ------------------------------------------------------------------------
    @property
    def n(self):
        return int(self.time.size)

    def time_range(self):
        return float(self.time[0]), float(self.time[-1])

    def subset(self, t0, t1):
        """The records from the last at or before t0 to the first at or after t1 (all that cover [t0, t1])."""
        a = max(int(np.searchsorted(self.time, t0, side="right")) - 1, 0)
        b = min(int(np.searchsorted(self.time, t1, side="left")) + 1, self.n)
        if b - a < 2:
            raise TrajectoryError(f"{self._where()}: fewer than 2 records between {t0!r} and {t1!r} s "
                                  f"(trajectory {self.time[0]!r} .. {self.time[-1]!r} s)")
        s = slice(a, b)
        return Trajectory(time=self.time[s], lat=self.lat[s], lon=self.lon[s], h=self.h[s],
                          roll=self.roll[s], pitch=self.pitch[s], heading=self.heading[s],
                          vel_ned=None if self.vel_ned is None else self.vel_ned[s],
                          source=self.source)

    def pos_ecef(self):
        return geodetic_to_ecef(self.lat, self.lon, self.h)

    # -- interpolation ------------------------------------------------------------------
    def _velocities_usable(self, pos):
        """The ECEF velocities when they agree with the positions, else None (and a warning)."""
        if self.vel_ned is None:
            return None
        vel = np.einsum("nij,nj->ni", r_n2e(self.lat, self.lon), self.vel_ned)
        mean_pos = np.diff(pos, axis=0) / np.diff(self.time)[:, None]
        mean_vel = 0.5 * (vel[1:] + vel[:-1])
        mismatch = float(np.median(np.linalg.norm(mean_pos - mean_vel, axis=1)))
        if mismatch > _VELOCITY_TOLERANCE:
            self.warnings.append(
                f"{self._where()}: the velocities disagree with the positions (median "
                f"{mismatch:.3f} m/s over the records); positions interpolated with a cubic "
                "spline instead")
            return None
        return vel

    def _interpolant(self):
        if self._pp is None:
            from .spline import Cubic, hermite, not_a_knot

            pos = self.pos_ecef()
            vel = self._velocities_usable(pos)
            p = hermite(self.time, pos, vel) if vel is not None else not_a_knot(self.time, pos)
            att = np.column_stack([self.roll, self.pitch, np.unwrap(self.heading)])
            a = not_a_knot(self.time, att)
            self._pp = Cubic(self.time, np.concatenate([p.c, a.c], axis=2))
            self._uses_velocities = vel is not None
        return self._pp

    @property
    def uses_velocities(self):
        """True when positions are interpolated with the velocities (cubic Hermite)."""
        self._interpolant()
        return self._uses_velocities

    def interpolate(self, t):
        """State at times ``t`` (GPS s of week); valid=False and NaN outside [t0, t1].

        Evaluated into one (6, N) array: pos_ecef (its transposed first rows), roll, pitch
        and heading are views of it, each ECEF column contiguous."""
        pp = self._interpolant()
        t = np.asarray(t, dtype=float).ravel()
        n = t.size
        v = np.empty((6, n))
        lat, lon, h = np.empty(n), np.empty(n), np.empty(n)
        for a in range(0, n, _EVAL_CHUNK):
            s = slice(a, min(a + _EVAL_CHUNK, n))
            v[:, s] = pp(t[s]).T
            lat[s], lon[s], h[s] = ecef_to_geodetic(v[:3, s].T)
        heading = v[5]
        heading += np.pi
        np.mod(heading, 2 * np.pi, out=heading)
        heading -= np.pi
        return TrajectoryState(lat=lat, lon=lon, h=h, pos_ecef=v[:3].T, roll=v[3], pitch=v[4], heading=heading,
                               valid=(t >= self.time[0]) & (t <= self.time[-1]))

    def kinematics(self, t):
        """(pos_ecef (N, 3), attitude (N, 3) roll, pitch, unwrapped heading, covered (N,)) at
        times ``t``: :meth:`interpolate` without the geodetic coordinates (the correction's per
        point need)."""
        pp = self._interpolant()
        t = np.asarray(t, dtype=float).ravel()
        v = pp(t)
        return v[:, :3], v[:, 3:6], (t >= self.time[0]) & (t <= self.time[-1])

    def velocity_ned(self):
        """The NED velocities: the stored ones, else the position spline's derivative."""
        if self.vel_ned is not None:
            return self.vel_ned
        d = self._interpolant().derivative_at_breakpoints()[:, :3]
        return np.einsum("nji,nj->ni", r_n2e(self.lat, self.lon), d)

    # -- coverage ----------------------------------------------------------------------
    def coverage(self, t, max_gap_s, name=""):
        """Which times the trajectory covers: (inside mask, report dict).

        Outside: before the first record, after the last, non-finite, or inside a gap
        between records longer than ``max_gap_s``. TrajectoryError when nothing is inside."""
        if not max_gap_s > 0:
            raise TrajectoryError(f"max_gap_s must be positive, got {max_gap_s!r}")
        t = np.asarray(t, dtype=float).ravel()
        t0, t1 = self.time_range()
        finite = np.isfinite(t)
        before = finite & (t < t0)
        after = finite & (t > t1)
        within = finite & ~before & ~after
        idx = np.clip(np.searchsorted(self.time, t[within], side="right") - 1, 0, self.n - 2)
        gap_of = (np.diff(self.time) > max_gap_s)[idx]
        inside = within.copy()
        inside[np.flatnonzero(within)[gap_of]] = False
        gi, gc = np.unique(idx[gap_of], return_counts=True)
        gaps = [{"start": float(self.time[i]), "end": float(self.time[i + 1]),
                 "length_s": float(self.time[i + 1] - self.time[i]), "points": int(c)}
                for i, c in zip(gi, gc)]
        report = {
            "points": int(t.size), "inside": int(inside.sum()), "before": int(before.sum()),
            "after": int(after.sum()), "in_gaps": int(gap_of.sum()), "non_finite": int((~finite).sum()),
            "gaps": gaps, "max_gap_s": float(max_gap_s), "trajectory_range": (t0, t1),
            "point_range": ((float(t[finite].min()), float(t[finite].max())) if finite.any()
                            else (np.nan, np.nan)),
        }
        if report["inside"] == 0:
            pr = report["point_range"]
            raise TrajectoryError(
                f"{name or 'strip'}: no point lies inside the trajectory {self._where()}: points "
                f"{pr[0]:.3f} .. {pr[1]:.3f} s, trajectory {t0:.3f} .. {t1:.3f} s (GPS seconds of week); "
                f"{report['before']} before, {report['after']} after, {report['in_gaps']} in gaps "
                f"longer than {max_gap_s} s, {report['non_finite']} non-finite")
        return inside, report


# --- SBET ----------------------------------------------------------------------------
def _sbet_count(path):
    size = os.path.getsize(path)
    n, rest = divmod(size, SBET_RECORD_BYTES)
    if rest:
        raise TrajectoryError(
            f"{path}: size {size} bytes is not a multiple of the {SBET_RECORD_BYTES}-byte SBET record "
            f"({n} records and {rest} bytes left over); the file is truncated or not an SBET")
    if n == 0:
        raise TrajectoryError(f"{path}: empty file (0 SBET records)")
    return n


def read_sbet(path):
    """Applanix SBET: little-endian, 17 float64 per record (see SBET_FIELDS).

    True heading = platform heading - wander angle. The velocities are in the wander
    frame: x along the wander axis, which lies at azimuth -wander from true north (the
    same rotation the heading relation implies), y 90 degrees clockwise from x, z down.
    So v_north = vx cos(a) + vy sin(a), v_east = -vx sin(a) + vy cos(a), v_down = vz."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise TrajectoryError(f"{path}: no such file")
    n = _sbet_count(path)
    mm = np.memmap(path, dtype="<f8", mode="r", shape=(n, 17))
    try:
        col = {name: np.array(mm[:, k], dtype=float) for k, name in enumerate(SBET_FIELDS[:11])}
    finally:
        del mm
    with np.errstate(invalid="ignore", over="ignore"):   # non-finite records: Trajectory says which
        ca, sa = np.cos(col["wander"]), np.sin(col["wander"])
        vel = np.column_stack([col["vx"] * ca + col["vy"] * sa, -col["vx"] * sa + col["vy"] * ca, col["vz"]])
    traj = Trajectory(time=col["time"], lat=col["lat"], lon=col["lon"], h=col["h"], roll=col["roll"],
                      pitch=col["pitch"], heading=col["platform_heading"] - col["wander"],
                      vel_ned=vel, source=path)
    acc = smrmsg_beside(path)
    if acc is not None:
        traj.accuracy = read_smrmsg(acc)
    return traj


# --- smrmsg ---------------------------------------------------------------------------
SMRMSG_RECORD_BYTES = 80
#: smrmsg records: time, north/east/down position RMS (m), north/east/down velocity RMS (m/s),
#: roll/pitch/heading RMS (arc minutes), little-endian float64
SMRMSG_FIELDS = ("time", "north", "east", "down", "v_north", "v_east", "v_down", "roll", "pitch", "heading")
_ARCMIN = np.pi / (180.0 * 60.0)


def smrmsg_beside(sbet_path):
    """The smrmsg file POSPac writes beside an SBET (sbet_X.out -> smrmsg_X.out, any case), or None."""
    folder, name = os.path.split(os.fspath(sbet_path))
    low = name.lower()
    if "sbet" not in low:
        return None
    at = low.index("sbet")
    wanted = (name[:at] + "smrmsg" + name[at + 4:]).lower()
    try:
        names = os.listdir(folder or ".")
    except OSError:
        return None
    for n in names:
        if n.lower() == wanted and os.path.isfile(os.path.join(folder, n)):
            return os.path.join(folder, n)
    return None


def read_smrmsg(path):
    """:class:`TrajectoryAccuracy` of an Applanix smrmsg file (SMRMSG_FIELDS); TrajectoryError
    naming the file, the record and the field when it is not one."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise TrajectoryError(f"{path}: no such file")
    size = os.path.getsize(path)
    n, rest = divmod(size, SMRMSG_RECORD_BYTES)
    if rest or n < 2:
        raise TrajectoryError(f"{path}: {size} bytes is not a whole number (>= 2) of the {SMRMSG_RECORD_BYTES}-byte "
                              "smrmsg records; the file is truncated or not an smrmsg")
    rec = np.fromfile(path, dtype="<f8").reshape(n, 10)
    bad = ~np.isfinite(rec)
    if bad.any():
        i, j = (int(v[0]) for v in np.nonzero(bad))
        raise TrajectoryError(f"{path}: record {i + 1} of {n}: {SMRMSG_FIELDS[j]} is {rec[i, j]!r}; repair or cut the records")
    neg = rec[:, 1:] < 0
    if neg.any() or (rec[:, 1:4] > 1000).any() or (rec[:, 7:] > 6000).any():
        i = int(np.argmax(neg.any(axis=1) | (rec[:, 1:4] > 1000).any(axis=1) | (rec[:, 7:] > 6000).any(axis=1)))
        raise TrajectoryError(f"{path}: record {i + 1} of {n} holds RMS values {rec[i, 1:].tolist()}: negative or beyond "
                              "1 km / 100 deg; the file is not an smrmsg")
    if not (np.diff(rec[:, 0]) > 0).all():
        i = int(np.argmax(~(np.diff(rec[:, 0]) > 0)))
        raise TrajectoryError(f"{path}: time is not increasing at record {i + 2} ({rec[i + 1, 0]!r} s after "
                              f"{rec[i, 0]!r} s)")
    return TrajectoryAccuracy(time=rec[:, 0].copy(), position=rec[:, 1:4].copy(), attitude=rec[:, 7:10] * _ARCMIN,
                              source=path)


def accuracy_summary(acc):
    """JSON-able medians and maxima of a TrajectoryAccuracy (metres, degrees), for `check`."""
    if acc is None:
        return None
    pos, att = acc.position, np.degrees(acc.attitude)
    return {"source": acc.source, "records": int(acc.time.size),
            "time_range_s": [float(acc.time[0]), float(acc.time[-1])],
            "position_m_median": np.median(pos, axis=0).tolist(), "position_m_max": pos.max(axis=0).tolist(),
            "attitude_deg_median": np.median(att, axis=0).tolist(), "attitude_deg_max": att.max(axis=0).tolist()}


# --- TerraScan TRJ ----------------------------------------------------------------------
TRJ_SIGNATURE = b"TSCANTRJ"
#: TerraScan's TrajHdr as far as it is read: signature, version, header size, record count and size
_TRJ_HEAD = struct.Struct("<8siiii")
_TRJ_BEGIN_END_AT = 8 + 4 * 4 + 78 + 2      # BegTime, EndTime (float64) after Desc[78], SysIdv, Quality
#: TrajPos: time, x, y, z, heading, roll, pitch (float64; angles in degrees), then quality bytes and flags
_TRJ_RECORD = np.dtype([("time", "<f8"), ("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("heading", "<f8"),
                        ("roll", "<f8"), ("pitch", "<f8"), ("q_xy", "u1"), ("q_z", "u1"), ("q_h", "u1"),
                        ("q_rp", "u1"), ("mark", "<i2"), ("flag", "<i2")])


def is_trj(path):
    with open(path, "rb") as fh:
        return fh.read(8) == TRJ_SIGNATURE


def read_trj(path, crs=None, heading_is="true"):
    """TerraScan binary trajectory (.trj): the TrajHdr (signature TSCANTRJ, version, header size,
    record count and size) and TrajPos records of time, x, y, z in the project's CRS, heading,
    roll, pitch in degrees and quality bytes (TerraScan User's Guide). ``crs``: a
    :class:`~..geo.crs.CrsTransformer` or CRS text of x, y, z (heights in its vertical unit and
    datum); ``heading_is`` "true" (default) or "grid" (the meridian convergence is added). Times
    that are adjusted standard GPS time are turned into seconds of week (said in warnings).
    The quality bytes, when set, fill ``accuracy`` (TerraScan: (q^1.5) mm for x, y, z and
    (q^1.5) / 10000 deg for the angles)."""
    path = os.fspath(path)
    if crs is None:
        raise TrajectoryError(f"{path}: a TerraScan trajectory's x, y, z are in the project's CRS: give it "
                              "(trajectory_ascii.crs, or the strips' CRS)")
    if heading_is not in ("true", "grid"):
        raise TrajectoryError(f"{path}: heading_is {heading_is!r} is not 'true' or 'grid'")
    size = os.path.getsize(path)
    with open(path, "rb") as fh:
        head = fh.read(max(_TRJ_HEAD.size, _TRJ_BEGIN_END_AT + 16))
    if len(head) < _TRJ_HEAD.size or head[:8] != TRJ_SIGNATURE:
        raise TrajectoryError(f"{path}: not a TerraScan trajectory (it does not start with {TRJ_SIGNATURE!r})")
    _sig, version, hdr_size, count, rec_size = _TRJ_HEAD.unpack_from(head)
    if rec_size < _TRJ_RECORD.itemsize or hdr_size < _TRJ_HEAD.size or count < 2:
        raise TrajectoryError(f"{path}: TerraScan header (version {version}) says {count} records of {rec_size} bytes "
                              f"after a {hdr_size}-byte header; a trajectory needs at least 2 records of at least "
                              f"{_TRJ_RECORD.itemsize} bytes")
    if hdr_size + count * rec_size > size:
        raise TrajectoryError(f"{path}: truncated: the header says {count} records of {rec_size} bytes from byte "
                              f"{hdr_size} ({hdr_size + count * rec_size} bytes), the file has {size}")
    raw = np.fromfile(path, dtype=np.uint8, count=count * rec_size, offset=hdr_size).reshape(count, rec_size)
    rec = np.ascontiguousarray(raw[:, :_TRJ_RECORD.itemsize]).view(_TRJ_RECORD).ravel()
    tr = _crs_transformer(crs)
    lat, lon = tr.to_geodetic(rec["x"], rec["y"])
    h = tr.ellipsoidal_height(lat, lon, rec["z"])
    heading = np.radians(rec["heading"])
    if heading_is == "grid":
        heading = heading + _convergence(tr, lat, lon)
    heading = np.mod(heading + np.pi, 2 * np.pi) - np.pi
    t, warnings = _week_seconds(path, np.asarray(rec["time"], dtype=float))
    traj = Trajectory(time=t, lat=lat, lon=lon, h=h, roll=np.radians(rec["roll"]), pitch=np.radians(rec["pitch"]),
                      heading=heading, source=path)
    traj.warnings += warnings
    q = np.column_stack([rec[k] for k in ("q_xy", "q_z", "q_h", "q_rp")]).astype(float)
    if (q > 0).all():
        pos = np.column_stack([q[:, 0], q[:, 0], q[:, 1]]) ** 1.5 * 0.001
        att = np.radians(np.column_stack([q[:, 3], q[:, 3], q[:, 2]]) ** 1.5 * 0.0001)
        traj.accuracy = TrajectoryAccuracy(time=t.copy(), position=pos, attitude=att, source=f"{path} (quality bytes)")
    return traj


def _crs_transformer(crs):
    if isinstance(crs, CrsTransformer):
        return crs
    return CrsTransformer(crs)


def _week_seconds(path, t):
    """Trajectory times as GPS seconds of week: adjusted standard GPS time (beyond a week) is
    turned into the seconds of its week."""
    from .timesystem import ADJUSTED_OFFSET, WEEK, looks_like_week_seconds

    if t.size == 0 or not np.isfinite(t).all() or looks_like_week_seconds(float(t.min()), float(t.max())):
        return t, []
    week = np.floor((t[0] + ADJUSTED_OFFSET) / WEEK)
    out = t + ADJUSTED_OFFSET - WEEK * week
    return out, [f"{path}: times {t[0]:.3f} .. {t[-1]:.3f} s are adjusted standard GPS time: taken as seconds of "
                 f"GPS week {int(week)}"]


def write_sbet(path, traj):
    """Write an SBET (wander angle 0, accelerations and angular rates 0), atomically."""
    path = os.fspath(path)
    rec = np.zeros((traj.n, 17), dtype="<f8")
    rec[:, 0], rec[:, 1], rec[:, 2], rec[:, 3] = traj.time, traj.lat, traj.lon, traj.h
    rec[:, 4:7] = traj.velocity_ned()
    rec[:, 7], rec[:, 8], rec[:, 9] = traj.roll, traj.pitch, traj.heading
    return atomic_write(path, lambda fh: fh.write(rec.tobytes()))


# --- ASCII ---------------------------------------------------------------------------
DEFAULT_COLUMNS = {
    "geodetic": {"time": 0, "lat": 1, "lon": 2, "h": 3, "roll": 4, "pitch": 5, "heading": 6},
    "projected": {"time": 0, "x": 1, "y": 2, "h": 3, "roll": 4, "pitch": 5, "heading": 6},
}
_OPTIONAL = ("vel_n", "vel_e", "vel_d")
_COMMENTS = ("#", "%", "//")


def _split(line, delimiter):
    return [c.strip() for c in line.split(delimiter)] if delimiter else line.split()


def _is_float(s):
    try:
        float(s)
    except ValueError:
        return False
    return True


def _check_keys(path, columns, needed):
    unknown = set(columns) - set(needed) - set(_OPTIONAL)
    if unknown:
        raise TrajectoryError(f"{path}: unknown trajectory column key(s) {sorted(unknown)}; "
                              f"expected {', '.join(needed + _OPTIONAL)}")
    missing = [k for k in needed if k not in columns]
    if missing:
        raise TrajectoryError(f"{path}: no column given for {', '.join(missing)} (columns={columns})")
    vel = [k for k in _OPTIONAL if k in columns]
    if vel and len(vel) != 3:
        raise TrajectoryError(f"{path}: give all of vel_n, vel_e, vel_d or none (got {vel})")


def _is_name(c):
    """A column given by header name (not by index)."""
    return isinstance(c, str) and not c.strip().lstrip("-").isdigit()


def _resolve_columns(path, columns, header):
    """Field -> 0-based column index (names matched case-insensitively against the header)."""
    lower = [h.lower() for h in header or []]
    out = {}
    for key, c in columns.items():
        if _is_name(c):
            if c.lower() not in lower:
                raise TrajectoryError(f"{path}: column {c!r} for {key} is not in the header line "
                                      f"({', '.join(header) if header else 'no header line found'})")
            out[key] = lower.index(c.lower())
        else:
            c = int(c)
            if c < 0:
                raise TrajectoryError(f"{path}: column index {c} for {key} is negative (counting from 0)")
            out[key] = c
    return out


def _find_bad_cell(path, lines, first, idx, delimiter):
    """Line number and description of the first unparseable cell (error path only)."""
    for k, line in enumerate(lines[first:], start=first):
        s = line.strip()
        if not s or s.startswith(_COMMENTS):
            continue
        cells = _split(s, delimiter)
        for key, c in idx.items():
            if c >= len(cells):
                return (f"{path}: line {k + 1} has {len(cells)} columns; {key} is column {c} "
                        "(counting from 0)")
            if not _is_float(cells[c]):
                return (f"{path}: line {k + 1}: column {c} ({key}) is {cells[c]!r}, not a number")
    return None


def _content(lines, start, delimiter):
    """(line index, cells, delimiter) of the non-blank, non-comment lines from ``start``."""
    for k in range(start, len(lines)):
        s = lines[k].strip()
        if not s or s.startswith(_COMMENTS):
            continue
        delim = delimiter
        if delim is None:
            delim = "," if "," in s else (";" if ";" in s else None)
        yield k, _split(s, delim), delim


def _locate_data(path, lines, columns, skip_rows, delimiter):
    """First data line, column indices and delimiter.

    With column names, the header is the first line holding all of them. Lines before the
    first data line are skipped as a preamble only when fewer than half of the used cells
    are numbers; otherwise the line is data and its bad cell is reported."""
    start = skip_rows
    header = None
    names = [c.lower() for c in columns.values() if _is_name(c)]
    if names:
        first_line = None
        for k, cells, _ in _content(lines, skip_rows, delimiter):
            first_line = first_line or cells
            if all(n in [c.lower() for c in cells] for n in names):
                header, start = cells, k + 1
                break
        else:
            _resolve_columns(path, columns, first_line)  # says which name is missing
    idx = _resolve_columns(path, columns, header)
    for k, cells, delim in _content(lines, start, delimiter):
        ok = [c < len(cells) and _is_float(cells[c]) for c in idx.values()]
        if all(ok):
            return k, idx, delim
        if 2 * sum(ok) >= len(ok):
            raise TrajectoryError(_find_bad_cell(path, lines, k, idx, delim))
    raise TrajectoryError(f"{path}: no line with numbers in every trajectory column "
                          f"{dict(columns)} (after {skip_rows} skipped rows)")


def read_ascii(path, columns=None, angle_units="deg", position="geodetic", crs=None, delimiter=None,
               skip_rows=0, heading_is="true"):
    """ASCII trajectory with configurable columns.

    ``columns`` maps fields (time, lat, lon or x, y, h, roll, pitch, heading, optionally
    vel_n, vel_e, vel_d) to 0-based column indices or header names; default
    DEFAULT_COLUMNS[position]. ``angle_units`` 'deg' or 'rad' (lat/lon and attitude);
    ``position`` 'geodetic' (lat/lon) or 'projected' (x/y in ``crs``); heights ellipsoidal.
    ``heading_is`` 'true' or 'grid' (grid heading in ``crs``: the meridian convergence is
    added). ``delimiter`` None: comma, semicolon or tab/space detected from the first data
    line. Comment lines (#, %, //) and header lines before the data are skipped."""
    path = os.fspath(path)
    if angle_units not in ("deg", "rad"):
        raise TrajectoryError(f"{path}: angle_units {angle_units!r} is not 'deg' or 'rad'")
    if position not in DEFAULT_COLUMNS:
        raise TrajectoryError(f"{path}: position {position!r} is not 'geodetic' or 'projected'")
    if heading_is not in ("true", "grid"):
        raise TrajectoryError(f"{path}: heading_is {heading_is!r} is not 'true' or 'grid'")
    if (position == "projected" or heading_is == "grid") and not crs:
        what = "projected position" if position == "projected" else "grid heading"
        raise TrajectoryError(f"{path}: a {what} needs the trajectory's CRS (crs='EPSG:XXXX')")
    try:
        with open(path, "r", encoding="utf-8", errors="replace") as fh:
            lines = fh.read().splitlines()
    except OSError as exc:
        raise TrajectoryError(f"{path}: cannot read ({exc})") from exc
    if columns is None:
        sniffed = sniff_columns(lines, int(skip_rows), delimiter)
        if sniffed is not None:
            columns, position, units = sniffed.columns, sniffed.position, sniffed.angle_units
            angle_units = units or angle_units
            if position == "projected" and not crs:
                raise TrajectoryError(f"{path}: its header names projected columns ({', '.join(sniffed.names)}): "
                                      "give the trajectory's CRS (trajectory_ascii.crs)")
    columns = dict(columns or DEFAULT_COLUMNS[position])
    _check_keys(path, columns, tuple(DEFAULT_COLUMNS[position]))
    first, idx, delimiter = _locate_data(path, lines, columns, int(skip_rows), delimiter)
    keys = list(idx)
    try:
        data = np.loadtxt(lines[first:], delimiter=delimiter, usecols=[idx[k] for k in keys],
                          comments=_COMMENTS, ndmin=2, dtype=float)
    except (ValueError, IndexError) as exc:
        msg = _find_bad_cell(path, lines, first, idx, delimiter)
        raise TrajectoryError(msg or f"{path}: cannot parse the data ({exc})") from exc
    col = {k: data[:, j] for j, k in enumerate(keys)}
    f = np.radians if angle_units == "deg" else np.asarray
    tr = CrsTransformer(crs) if crs and (position == "projected" or heading_is == "grid") else None
    if position == "projected":
        lat, lon = tr.to_geodetic(col["x"], col["y"])
    else:
        lat, lon = f(col["lat"]), f(col["lon"])
    heading = f(col["heading"])
    if heading_is == "grid":
        heading = np.mod(heading + _convergence(tr, lat, lon) + np.pi, 2 * np.pi) - np.pi
    vel = np.column_stack([col[k] for k in _OPTIONAL]) if "vel_n" in col else None
    return Trajectory(time=col["time"], lat=lat, lon=lon, h=col["h"], roll=f(col["roll"]),
                      pitch=f(col["pitch"]), heading=heading, vel_ned=vel, source=path)


#: header names of the fields (lower case, units in brackets removed), as exports write them
COLUMN_NAMES = {
    "time": ("time", "gps_time", "gpstime", "gps time", "t", "sow", "time_s", "seconds", "gps_seconds", "utctime",
             "week_seconds", "timestamp"),
    "lat": ("lat", "latitude", "lat_deg", "phi"),
    "lon": ("lon", "long", "longitude", "lon_deg", "lambda"),
    "h": ("h", "height", "ellipsoidal height", "ellipsoid height", "ellh", "h_ell", "alt", "altitude", "z",
          "elevation"),
    "x": ("x", "easting", "east", "e"),
    "y": ("y", "northing", "north", "n"),
    "roll": ("roll", "phi_roll", "bank"),
    "pitch": ("pitch", "theta", "elevation angle"),
    "heading": ("heading", "yaw", "true heading", "hdg", "azimuth", "psi"),
    "vel_n": ("vel_n", "vn", "v_north", "north velocity", "velocity north", "vnorth"),
    "vel_e": ("vel_e", "ve", "v_east", "east velocity", "velocity east", "veast"),
    "vel_d": ("vel_d", "vd", "v_down", "down velocity", "velocity down", "vdown"),
}


@dataclass
class SniffedColumns:
    """What a header line names: field -> header name, geodetic or projected, angle unit (or None)."""

    columns: dict
    position: str
    angle_units: Optional[str]
    names: list


def _plain_name(cell):
    """'Latitude [deg]' -> ('latitude', 'deg'); 'Roll(rad)' -> ('roll', 'rad')."""
    m = re.match(r"^\s*(.*?)\s*(?:[\[(]\s*([^\])]*)\s*[\])])?\s*$", cell)
    name, unit = (m.group(1), m.group(2)) if m else (cell, None)
    return name.strip().strip('"').lower(), (unit or "").strip().lower() or None


def sniff_columns(lines, skip_rows=0, delimiter=None):
    """The columns of an ASCII export from its header line (the first content line, when most of its
    cells are not numbers), by the usual names (COLUMN_NAMES); None without such a line or when it
    does not name time, position and attitude."""
    for _k, cells, _delim in _content(lines, skip_rows, delimiter):
        if sum(_is_float(c) for c in cells) * 2 >= len(cells):
            return None
        plain = [_plain_name(c) for c in cells]
        found, units = {}, set()
        for field_name, names in COLUMN_NAMES.items():
            for (name, unit), cell in zip(plain, cells):
                if name in names and field_name not in found and cell not in found.values():
                    found[field_name] = cell.strip()
                    if field_name in ("lat", "lon", "roll", "pitch", "heading") and unit:
                        units.add("rad" if unit.startswith("rad") else "deg" if unit.startswith("deg") else unit)
                    break
        geodetic = all(k in found for k in ("lat", "lon"))
        need = ("time", "h", "roll", "pitch", "heading") + (("lat", "lon") if geodetic else ("x", "y"))
        if not all(k in found for k in need):
            return None
        keep = set(need) | ({"vel_n", "vel_e", "vel_d"} if all(k in found for k in ("vel_n", "vel_e", "vel_d")) else set())
        cols = {k: v for k, v in found.items() if k in keep}
        unit = units.pop() if len(units) == 1 and next(iter(units)) in ("deg", "rad") else None
        return SniffedColumns(cols, "geodetic" if geodetic else "projected", unit, [c.strip() for c in cells])
    return None


def _convergence(tr, lat, lon, dlat=1e-7):
    """Meridian convergence (rad): true azimuth = grid azimuth + convergence."""
    e0, n0 = tr.from_geodetic(lat, lon)
    e1, n1 = tr.from_geodetic(lat + dlat, lon)
    return -np.arctan2(e1 - e0, n1 - n0)


# --- format detection ------------------------------------------------------------------
_CONTROL = bytes(set(range(32)) - {9, 10, 11, 12, 13})


def _is_binary(path):
    """True when the first 4 KiB hold control bytes (an SBET always does: its doubles)."""
    with open(path, "rb") as fh:
        head = fh.read(4096)
    return len(head.translate(None, _CONTROL)) != len(head)


def read_trajectory(path, fmt="auto", strip_crs=None, **ascii_opts):
    """Read an SBET (with its smrmsg beside it), a TerraScan TRJ or an ASCII trajectory.
    ``fmt`` auto: TRJ when the file starts with TSCANTRJ, SBET when it is binary (control bytes in
    its first 4 KiB: its size and values are then checked as an SBET's), else ASCII (columns
    from ``ascii_opts``, or sniffed from a header line naming them). ``strip_crs`` (the strips'
    CrsTransformer) is the CRS of a TRJ's (and a projected ASCII's) coordinates unless
    ``ascii_opts`` give ``crs``."""
    path = os.fspath(path)
    if fmt not in ("auto", "sbet", "ascii", "trj"):
        raise TrajectoryError(f"{path}: trajectory format {fmt!r} is not auto, sbet, trj or ascii")
    if not os.path.isfile(path):
        raise TrajectoryError(f"{path}: no such file")
    if fmt == "auto":
        fmt = "trj" if is_trj(path) else "sbet" if _is_binary(path) else "ascii"
    if fmt == "trj":
        unknown = sorted(set(ascii_opts) - {"crs", "heading_is"})
        if unknown:
            raise TrajectoryError(f"{path}: options {unknown} do not apply to a TerraScan trajectory (crs, heading_is do)")
        return read_trj(path, crs=ascii_opts.get("crs") or strip_crs, heading_is=ascii_opts.get("heading_is", "true"))
    if fmt == "sbet":
        if ascii_opts:
            raise TrajectoryError(f"{path}: ASCII options {sorted(ascii_opts)} given for an SBET")
        return read_sbet(path)
    if strip_crs is not None and not ascii_opts.get("crs"):
        ascii_opts = dict(ascii_opts, crs=getattr(strip_crs, "wkt", strip_crs))
    return read_ascii(path, **ascii_opts)
