"""Time systems: known GPS dates and times, conversions, and the mismatch messages."""

import numpy as np
import pytest

from plugin.core.errors import TimeSystemError
from plugin.core.io.pointcloud import LasInfo
from plugin.core.io.timesystem import (
    WEEK,
    TimeConversion,
    detect_system,
    full_week,
    gps_week_from_date,
    reconcile,
    to_week_seconds,
    week_of,
)

# Adjusted standard time 0 is GPS time 1e9 s = 2011-09-14 01:46:40 GPS = week 1653, 265600 s.
WEEK_1653_AT_ADJ0 = 1e9 - 1653 * 604800


def test_gps_week_from_date_known_dates():
    assert gps_week_from_date(1980, 6) == 0            # the GPS epoch, 1980-01-06
    assert gps_week_from_date(1999, 234) == 1024       # first rollover, 1999-08-22
    assert gps_week_from_date(2019, 96) == 2047        # 2019-04-06, last day before the second
    assert gps_week_from_date(2019, 97) == 2048        # second rollover, 2019-04-07
    assert gps_week_from_date(2011, 257) == 1653       # 2011-09-14
    with pytest.raises(TimeSystemError, match="before the GPS epoch"):
        gps_week_from_date(1979, 300)
    with pytest.raises(TimeSystemError, match="give --gps-week"):
        gps_week_from_date(2023, 366)                  # 2023 has 365 days
    with pytest.raises(TimeSystemError, match="give --gps-week"):
        gps_week_from_date(0, 0)                       # an empty LAS header date


def test_adjusted_standard_to_week_seconds():
    assert WEEK_1653_AT_ADJ0 == 265600.0
    assert week_of(0.0) == 1653
    np.testing.assert_array_equal(to_week_seconds(np.array([0.0, 10.5]), "adjusted_standard", 1653),
                                  [265600.0, 265610.5])
    # the week from the times themselves
    np.testing.assert_array_equal(to_week_seconds(np.array([0.0]), "adjusted_standard"), [265600.0])
    # 2024: adjusted time of week 2300 + 1000 s
    t = 2300 * WEEK - 1e9 + 1000.0 + np.array([0.0, 0.25])
    np.testing.assert_allclose(to_week_seconds(t, "adjusted_standard"), [1000.0, 1000.25], atol=1e-6)
    # before 2011-09-14 adjusted standard time is negative
    t = np.array([1500 * WEEK - 1e9 + 7.0])
    assert t[0] < 0
    np.testing.assert_allclose(to_week_seconds(t, "adjusted_standard"), [7.0])
    np.testing.assert_array_equal(to_week_seconds([5.0, 6.0], "week_seconds"), [5.0, 6.0])
    with pytest.raises(TimeSystemError, match="not one of"):
        to_week_seconds([1.0], "utc")


def test_week_boundary_and_rollover():
    start = 2300 * WEEK - 1e9 + WEEK - 30.0           # 30 s before the end of week 2300
    t = start + np.arange(0.0, 60.0, 10.0)
    out = to_week_seconds(t, "adjusted_standard")
    np.testing.assert_allclose(out, WEEK - 30.0 + np.arange(0.0, 60.0, 10.0))
    assert out.max() > WEEK                            # keeps counting, as an SBET does
    # week seconds that wrap to 0 at the week's end are unwrapped
    wrapped = np.array([604790.0, 604799.0, 3.0, 12.0])
    np.testing.assert_array_equal(to_week_seconds(wrapped, "week_seconds"),
                                  [604790, 604799, WEEK + 3, WEEK + 12])
    # a 10-bit week number (mod 1024) completed from the data
    assert full_week(2300 - 2048, 2300) == 2300
    assert full_week(2300, 2300) == 2300
    assert full_week(17, 2300) == 17                   # not a rollover alias: left as given
    t = 2300 * WEEK - 1e9 + np.array([500.0])
    np.testing.assert_allclose(to_week_seconds(t, "adjusted_standard", 2300 - 2048), [500.0])


def info(bit, year=2024):
    return LasInfo(path="s.las", global_encoding=bit, creation_year=year, creation_doy=100)


def test_detect_system_bit_and_values():
    assert detect_system(info(1)) == "adjusted_standard"
    assert detect_system(info(0)) == "week_seconds"
    assert detect_system(info(0x11)) == "adjusted_standard"   # bit 0 among others
    notes = []
    assert detect_system(info(0), (3.5e8, 3.5e8 + 100), notes) == "adjusted_standard"
    assert "bit 0 is not set" in notes[0] and "s.las" in notes[0]
    assert detect_system(info(0), (-2e7, -2e7 + 10)) == "adjusted_standard"
    notes = []
    assert detect_system(info(1, 2023), (300000.0, 300100.0), notes) == "week_seconds"
    assert "seconds of week" in notes[0]
    assert detect_system(info(1, 2011), (300000.0, 300100.0)) == "adjusted_standard"
    assert detect_system(info(0), (300000.0, 300100.0)) == "week_seconds"


def test_reconcile_matching_systems():
    traj = (300000.0, 303000.0)
    c = reconcile((301000.0, 301100.0), traj, "week_seconds", name="s1")
    assert isinstance(c, TimeConversion) and c.shift_s == 0.0 and c.gps_week is None
    adj = 2300 * WEEK - 1e9 + np.array([301000.0, 301100.0])
    c = reconcile(adj, traj, "adjusted_standard", name="s1")
    assert c.gps_week == 2300
    np.testing.assert_allclose(c.apply(adj), [301000.0, 301100.0])
    c = reconcile(adj, traj, "auto")
    assert c.system == "adjusted_standard"
    # partial overlap is accepted (coverage counts the rest)
    assert reconcile((302900.0, 303500.0), traj, "week_seconds").system == "week_seconds"


def test_reconcile_sbet_from_previous_week():
    """The SBET started before the week's end and counts on; the strip lies in the next week."""
    traj = (WEEK - 600.0, WEEK + 3000.0)
    adj = 2301 * WEEK - 1e9 + np.array([100.0, 400.0])   # 100 s into week 2301
    c = reconcile(adj, traj, "adjusted_standard", name="s2")
    assert c.gps_week == 2300
    np.testing.assert_allclose(c.apply(adj), [WEEK + 100.0, WEEK + 400.0])
    assert "counts from week 2300" in c.notes[0]


def test_reconcile_week_seconds_wrapping_at_week_end():
    """LAS seconds of week that restart at 0 mid-strip; the SBET counts on past 604800."""
    t = np.array([604790.0, 604795.0, 604799.5, 2.0, 8.0])
    c = reconcile(t, (604000.0, WEEK + 600.0), "week_seconds", name="s3")
    assert c.unwrap and "wrap to 0" in c.notes[0]
    np.testing.assert_array_equal(c.apply(t), [604790.0, 604795.0, 604799.5, WEEK + 2.0, WEEK + 8.0])
    # chunk by chunk: a chunk entirely after the wrap is converted the same way
    np.testing.assert_array_equal(c.apply(t[3:]), [WEEK + 2.0, WEEK + 8.0])
    # adjusted standard chunks after the week's end keep the strip's week
    adj = 2300 * WEEK - 1e9 + np.array([WEEK - 5.0, WEEK + 5.0])
    c = reconcile(adj, (WEEK - 100.0, WEEK + 100.0), "adjusted_standard")
    np.testing.assert_allclose(c.apply(adj[1:]), [WEEK + 5.0])


def test_reconcile_rollover_week():
    traj = (1000.0, 2000.0)
    adj = 2300 * WEEK - 1e9 + np.array([1200.0, 1300.0])
    c = reconcile(adj, traj, "adjusted_standard", gps_week=2300 - 2048)
    assert c.gps_week == 2300 and "rollover" in c.notes[0]


def test_mismatch_adjusted_as_week_seconds():
    traj = (300000.0, 303000.0)
    adj = (2300 * WEEK - 1e9 + 301000.0, 2300 * WEEK - 1e9 + 301100.0)
    with pytest.raises(TimeSystemError) as e:
        reconcile(adj, traj, "week_seconds", name="strip_1")
    msg = str(e.value)
    assert "strip_1" in msg
    assert "LAS times look like adjusted standard GPS time but --time-system week_seconds was given" in msg
    assert f"{adj[0]:.3f}" in msg and "300000.000 .. 303000.000" in msg


def test_mismatch_week_seconds_as_adjusted():
    with pytest.raises(TimeSystemError) as e:
        reconcile((301000.0, 301100.0), (300000.0, 303000.0), "adjusted_standard", name="s")
    msg = str(e.value)
    assert "look like GPS seconds of week but are taken as adjusted standard" in msg
    assert "--time-system week_seconds" in msg and "301000.000 .. 301100.000" in msg


def test_mismatch_offsets():
    traj = (300000.0, 303000.0)
    with pytest.raises(TimeSystemError) as e:
        reconcile((310000.0, 310100.0), traj, "week_seconds", name="s")
    msg = str(e.value)
    assert "offset of about -8550 s: a time offset or the wrong day/week" in msg
    assert "310000.000 .. 310100.000" in msg and "300000.000 .. 303000.000" in msg
    with pytest.raises(TimeSystemError, match=r"offset of about 86400 s: about 1 day"):
        reconcile((301495.0 - 86400, 301505.0 - 86400), traj, "week_seconds")
    # the wrong week given by the user
    adj = 2300 * WEEK - 1e9 + np.array([301000.0, 301100.0])
    with pytest.raises(TimeSystemError) as e:
        reconcile(adj, traj, "adjusted_standard", gps_week=2299)
    assert "offset of about -604" in str(e.value) and "give --gps-week 2300" in str(e.value)


def test_trajectory_not_in_week_seconds():
    with pytest.raises(TimeSystemError, match="trajectory times are not GPS seconds of week"):
        reconcile((1000.0, 1100.0), (3.5e8, 3.5e8 + 100), "week_seconds")
