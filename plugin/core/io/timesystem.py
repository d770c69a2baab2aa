"""LAS GPS time -> GPS seconds of week (the trajectory's time), and the checks around it.

LAS GPS time is GPS seconds of week, or adjusted standard GPS time (global encoding
bit 0): ``t_adj = t_gps - 1e9``, so ``t_week = t_adj + 1e9 - 604800 * week``. The week
of adjusted standard times is exact from the times themselves; a user's week is taken
when given (a 10-bit week from an old receiver is completed by the 1024-week rollover).
The LAS header date is the file's creation (often processing) date: :func:`gps_week_from_date`
turns it into a week for display and cross-checks only.
"""

import datetime
import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ..errors import TimeSystemError

WEEK = 604800
DAY = 86400
ADJUSTED_OFFSET = 1_000_000_000
ROLLOVER = 1024
GPS_EPOCH = datetime.date(1980, 1, 6)
SYSTEMS = ("week_seconds", "adjusted_standard")
_WEEK_LIMIT = WEEK + DAY        # a week-seconds trajectory may run on past the week's end


def looks_like_week_seconds(tmin, tmax):
    """True when a time range can be GPS seconds of week (0 .. one week and a day)."""
    return bool(tmin >= 0 and tmax <= _WEEK_LIMIT)


def detect_system(info, t_range=None, notes=None):
    """'adjusted_standard' or 'week_seconds' from the header's global-encoding bit 0.

    With ``t_range`` (the strip's min, max GPS time) the values are cross-checked:
    adjusted standard times of recent years are ~1e8..1e9 (negative before 2011-09-14),
    seconds of week 0..604800. Times that cannot be week seconds win over a missing bit;
    times in 0..604800 with the bit set are taken as week seconds unless the header
    date is in 2011 (the only year such adjusted times occur). Each override appends a
    sentence to ``notes`` (a list) when given."""
    system = "adjusted_standard" if info.adjusted_standard_time else "week_seconds"
    if t_range is None:
        return system
    tmin, tmax = float(t_range[0]), float(t_range[1])
    week_like = looks_like_week_seconds(tmin, tmax)
    note = None
    if system == "week_seconds" and not week_like:
        system = "adjusted_standard"
        note = (f"{info.path}: global-encoding bit 0 is not set, but the GPS times {tmin:.3f} .. "
                f"{tmax:.3f} s cannot be seconds of week: taken as adjusted standard GPS time")
    elif system == "adjusted_standard" and week_like and info.creation_year not in (0, 2011):
        system = "week_seconds"
        note = (f"{info.path}: global-encoding bit 0 says adjusted standard GPS time, but the GPS "
                f"times {tmin:.3f} .. {tmax:.3f} s are seconds of week (the header date is "
                f"{info.creation_year}): taken as seconds of week")
    if note and notes is not None:
        notes.append(note)
    return system


def gps_week_from_date(year, doy):
    """GPS week (full, not modulo 1024) of a date given as year and day of year."""
    try:
        d = datetime.date(int(year), 1, 1) + datetime.timedelta(days=int(doy) - 1)
        if not 1 <= int(doy) <= 366 or d.year != int(year):
            raise ValueError("day of year out of range")
    except (ValueError, OverflowError) as exc:
        raise TimeSystemError(f"no GPS week from the date year {year}, day {doy} ({exc}); "
                              "give --gps-week") from exc
    if d < GPS_EPOCH:
        raise TimeSystemError(f"the date {d.isoformat()} is before the GPS epoch 1980-01-06; give --gps-week")
    return (d - GPS_EPOCH).days // 7


def week_of(t_adjusted):
    """GPS week of an adjusted standard GPS time."""
    return int(math.floor((float(t_adjusted) + ADJUSTED_OFFSET) / WEEK))


def full_week(gps_week, data_week):
    """Complete a 10-bit (mod 1024) week with the week the data lie in; else unchanged."""
    gps_week = int(gps_week)
    if gps_week < ROLLOVER and data_week is not None and data_week >= ROLLOVER:
        k = round((data_week - gps_week) / ROLLOVER)
        cand = gps_week + ROLLOVER * k
        if abs(cand - data_week) <= 1:
            return cand
    return gps_week


def wraps_at_week_end(t):
    """True when week-seconds times span more than half a week: they wrapped to 0 at its end."""
    t = np.asarray(t, dtype=float)
    return bool(t.size and np.nanmax(t) - np.nanmin(t) > WEEK / 2)


def to_week_seconds(t, system, gps_week=None, unwrap=None):
    """GPS seconds of week of LAS GPS times ``t`` (float64 array).

    adjusted_standard: ``t + 1e9 - 604800 * week`` with ``gps_week`` (completed by
    :func:`full_week`) or, when None, the week of the earliest time. A strip that crosses
    the week's end keeps counting: values beyond 604800 are fine (an SBET does the same).
    week_seconds: returned as they are, except times that wrapped from ~604800 to 0 at
    the week's end (``unwrap``; None: decided by :func:`wraps_at_week_end` on ``t``),
    which get 604800 added to those below half a week. Give ``gps_week`` and ``unwrap``
    explicitly when converting a strip chunk by chunk (:class:`TimeConversion` does)."""
    t = np.asarray(t, dtype=float)
    if system == "week_seconds":
        if wraps_at_week_end(t) if unwrap is None else unwrap:
            return np.where(t < WEEK / 2, t + WEEK, t)
        return t.copy()
    if system != "adjusted_standard":
        raise TimeSystemError(f"time system {system!r} is not one of {', '.join(SYSTEMS)}")
    if not t.size:
        return t.copy()
    data_week = week_of(np.nanmin(t))
    week = data_week if gps_week is None else full_week(gps_week, data_week)
    return t + float(ADJUSTED_OFFSET - WEEK * week)


@dataclass
class TimeConversion:
    """The chosen conversion of a strip's LAS GPS time to GPS seconds of week."""

    system: str
    gps_week: Optional[int] = None
    notes: list = field(default_factory=list)
    unwrap: bool = False

    @property
    def shift_s(self):
        """Seconds added to the LAS times (0 for week seconds)."""
        if self.system == "week_seconds":
            return 0.0
        return float(ADJUSTED_OFFSET - WEEK * self.gps_week)

    def apply(self, t):
        """Convert any part of the strip (the same rule for every chunk)."""
        return to_week_seconds(t, self.system, self.gps_week, self.unwrap)


def _range(times, conv=None):
    t = np.asarray(times, dtype=float).ravel()
    if conv is not None:
        t = conv.apply(t)
    return float(np.nanmin(t)), float(np.nanmax(t))


def _cause(system, raw, conv_range, traj, week):
    """The likely reason for no overlap, as words."""
    if system == "adjusted_standard" and looks_like_week_seconds(*raw):
        return ("the LAS times look like GPS seconds of week but are taken as adjusted standard GPS "
                "time (global-encoding bit 0 or --time-system adjusted_standard): use "
                "--time-system week_seconds")
    d = 0.5 * (traj[0] + traj[1]) - 0.5 * (conv_range[0] + conv_range[1])
    text = f"offset of about {d:.0f} s: "
    n_weeks = round(d / WEEK)
    n_days = round(d / DAY)
    if n_weeks and abs(d - n_weeks * WEEK) < DAY:
        if week is not None:
            return text + (f"the wrong GPS week (the trajectory fits week {week - n_weeks}, not {week}: "
                           f"give --gps-week {week - n_weeks})")
        return text + "a trajectory from another GPS week"
    if n_days and abs(d - n_days * DAY) < 3600:
        return text + f"about {n_days} day(s): the trajectory of another day?"
    if 10 <= abs(d) <= 20:
        return text + "UTC against GPS time (leap seconds) or another time offset"
    return text + "a time offset or the wrong day/week"


def reconcile(strip_times, traj_time_range, system, gps_week=None, name="strip"):
    """Choose how to bring a strip's LAS GPS times into the trajectory's seconds of week.

    ``strip_times``: the strip's GPS times (array) or their (min, max); ``system``:
    'week_seconds', 'adjusted_standard' (e.g. from :func:`detect_system`) or 'auto'
    (from the values alone). Returns a :class:`TimeConversion` when the converted strip
    overlaps the trajectory at all (partial cover is counted later); else
    TimeSystemError printing both ranges and the likely cause. Without ``gps_week`` the
    strip's own week is tried, then the week before (an SBET started before the week's
    end keeps counting past 604800 s)."""
    raw = _range(strip_times)
    tmin, tmax = float(traj_time_range[0]), float(traj_time_range[1])
    ranges = f"strip {raw[0]:.3f} .. {raw[1]:.3f} s, trajectory {tmin:.3f} .. {tmax:.3f} s"
    if system == "auto":
        system = "week_seconds" if looks_like_week_seconds(*raw) else "adjusted_standard"
    if system not in SYSTEMS:
        raise TimeSystemError(f"{name}: time system {system!r} is not one of auto, {', '.join(SYSTEMS)}")
    if not looks_like_week_seconds(tmin, tmax):
        raise TimeSystemError(f"{name}: the trajectory times are not GPS seconds of week ({ranges}); "
                              "export the trajectory with GPS seconds of week")
    notes = []
    if system == "week_seconds":
        if not looks_like_week_seconds(*raw):
            raise TimeSystemError(
                f"{name}: LAS times look like adjusted standard GPS time but --time-system "
                f"week_seconds was given ({ranges}); use --time-system adjusted_standard or auto")
        weeks = [None]
        unwrap = wraps_at_week_end(raw)
        if unwrap:
            notes.append(f"{name}: the LAS seconds of week wrap to 0 at the week's end; "
                         "the times after it are counted on past 604800 s")
    else:
        unwrap = False
        data_week = week_of(raw[0])
        if gps_week is not None:
            week = full_week(gps_week, data_week)
            if week != int(gps_week):
                notes.append(f"{name}: GPS week {gps_week} taken as week {week} "
                             f"(10-bit week number, {ROLLOVER}-week rollover)")
            weeks = [week]
        else:
            weeks = [data_week, data_week - 1]
    for week in weeks:
        conv = TimeConversion(system, week, list(notes), unwrap)
        a, b = _range(strip_times, conv)
        if a <= tmax and b >= tmin:
            if gps_week is None and week is not None and week != weeks[0]:
                conv.notes.append(f"{name}: the strip lies in GPS week {weeks[0]}, but the trajectory "
                                  f"counts from week {week}: its times taken in week {week}")
            return conv
    conv = TimeConversion(system, weeks[0], notes, unwrap)
    conv_range = _range(strip_times, conv)
    as_text = "seconds of week" if system == "week_seconds" else f"adjusted standard, week {weeks[0]}"
    raise TimeSystemError(
        f"{name}: no time overlap with the trajectory: {ranges} (the strip as {as_text}: "
        f"{conv_range[0]:.3f} .. {conv_range[1]:.3f} s of week); "
        f"{_cause(system, raw, conv_range, (tmin, tmax), weeks[0])}")
