"""The trajectory interpolated window by window (plugin.core.correction.windows) against the
whole trajectory's spline: the same states, whatever times a call holds."""

import numpy as np
from plugin.core.correction import windows as W
from plugin.core.io.trajectory import Trajectory
from tests.correction.conftest import Line, sbet_like


def _flight():
    """A rough SBET-like trajectory of 30 s (four windows) whose heading crosses +-180 deg."""
    traj = sbet_like(Line(np.radians(179.9), 1003.0, 1033.0), seed=3)
    heading = (traj.heading + np.linspace(0.0, 0.02, traj.n) + np.pi) % (2 * np.pi) - np.pi
    return Trajectory(time=traj.time, lat=traj.lat, lon=traj.lon, h=traj.h, roll=traj.roll, pitch=traj.pitch,
                      heading=heading, source="rough test flight")


def test_windows_give_the_whole_trajectorys_states():
    traj = _flight()
    assert traj.heading.max() > 3.1 and traj.heading.min() < -3.1      # crosses the +-180 deg line
    win = W.WindowedTrajectory(traj)
    t = np.sort(np.random.default_rng(0).uniform(1002.2, 1033.8, 20_000))
    t = np.concatenate([t, [900.0, 2000.0, np.nan]])
    got, ref = win.interpolate(t), traj.interpolate(t)
    assert np.array_equal(got.valid, ref.valid) and got.valid[:-3].all()
    ok = ref.valid
    assert np.abs(got.pos_ecef[ok] - ref.pos_ecef[ok]).max() < 1e-9
    for name in ("roll", "pitch"):
        assert np.abs(getattr(got, name)[ok] - getattr(ref, name)[ok]).max() < 1e-12
    dh = (got.heading[ok] - ref.heading[ok] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(dh).max() < 1e-12
    pos, att, covered = win.kinematics(t)
    rpos, ratt, rcov = traj.kinematics(t)
    assert np.array_equal(covered, rcov)
    # one unwrapping for every window: the heading as continuous as the whole trajectory's
    assert np.abs(att[ok] - ratt[ok]).max() < 1e-12 and np.abs(pos[ok] - rpos[ok]).max() < 1e-9
    assert len(win._windows) == 5          # 1000-1008 .. 1032-1040, built only where times fell


def test_a_points_state_does_not_depend_on_the_call():
    traj = _flight()
    t = np.linspace(1002.0, 1034.0, 5001)
    whole = W.WindowedTrajectory(traj).kinematics(t)
    win = W.WindowedTrajectory(traj)
    parts = [win.kinematics(t[a:a + 37]) for a in range(0, t.size, 37)]
    for k in range(3):
        assert np.array_equal(whole[k], np.concatenate([p[k] for p in parts]), equal_nan=k < 2)
