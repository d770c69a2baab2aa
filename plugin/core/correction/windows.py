"""The trajectory interpolated window by window: fixed windows of flight time, each window's
spline built from its own records and a margin, only when a point falls in it (a correction
needs no scan of its file's times first; a point's result depends only on its own time)."""

import threading

import numpy as np

from ..io.trajectory import TrajectoryState

#: seconds of flight per window; windows are anchored at multiples of WINDOW_S
WINDOW_S = 8.0
#: trajectory records kept beyond each end of a window: the spline there equals the whole
#: trajectory's to rounding (a not-a-knot end's influence falls 3.7x per record)
MARGIN_RECORDS = 64


class WindowedTrajectory:
    """``interpolate(t)`` and ``kinematics(t)`` of a Trajectory (``make(sub)`` turns a window's
    sub-trajectory into its interpolate, e.g. with the coverage rule for gaps; default its own),
    each window's interpolant built when first needed and kept (under a lock: blocks run on
    several threads). Points outside the trajectory stay outside (valid False)."""

    def __init__(self, traj, make=None):
        self.traj = traj
        self.make = make or (lambda sub: sub.interpolate)
        t0, t1 = traj.time_range()
        self.k_lo, self.k_hi = int(np.floor(t0 / WINDOW_S)), int(np.floor(t1 / WINDOW_S))
        self._windows = {}
        self._lock = threading.Lock()
        self._unwrapped = None

    def _window(self, k):
        win = self._windows.get(k)
        if win is None:
            with self._lock:
                win = self._windows.get(k)
                if win is None:
                    time = self.traj.time
                    a = max(int(np.searchsorted(time, k * WINDOW_S, side="right")) - 1 - MARGIN_RECORDS, 0)
                    b = min(int(np.searchsorted(time, (k + 1) * WINDOW_S, side="left")) + MARGIN_RECORDS,
                            self.traj.n - 1)
                    sub = self.traj if (a == 0 and b == self.traj.n - 1) else \
                        self.traj.subset(float(time[a]), float(time[b]))
                    interp = self.make(sub)
                    own = getattr(interp, "kinematics", None) or getattr(getattr(interp, "__self__", None),
                                                                          "kinematics")
                    if self._unwrapped is None:
                        self._unwrapped = np.unwrap(self.traj.heading)
                    # the window's heading unwrapped from its first record: turned by whole turns
                    # onto the whole trajectory's unwrapping, so windows agree where they meet
                    turn = float(self._unwrapped[a] - self.traj.heading[a])
                    win = self._windows[k] = (interp, own, turn)
        return win

    def _kinematics(self, k, t):
        _interp, own, turn = self._window(k)
        pos, att, ok = own(t)
        if turn:
            att = att.copy()
            att[:, 2] += turn
        return pos, att, ok

    def _groups(self, t):
        """[(window, indices or None for all)] of the times ``t`` (NaN in the first window)."""
        with np.errstate(invalid="ignore"):
            k = np.floor(t * (1.0 / WINDOW_S))
        k = np.clip(np.nan_to_num(k, nan=self.k_lo), self.k_lo, self.k_hi).astype(np.int64)
        if not k.size or k[0] == k[-1] and bool(np.all(k == k[0])):
            return [(int(k[0]) if k.size else self.k_lo, None)]
        return [(int(w), np.flatnonzero(k == w)) for w in np.unique(k)]

    def kinematics(self, t):
        """(pos_ecef (n, 3), attitude (n, 3), covered (n,)) as Trajectory.kinematics."""
        t = np.asarray(t, dtype=float).ravel()
        groups = self._groups(t)
        if groups[0][1] is None:
            return self._kinematics(groups[0][0], t)
        pos, att, ok = np.empty((t.size, 3)), np.empty((t.size, 3)), np.empty(t.size, dtype=bool)
        for w, idx in groups:
            pos[idx], att[idx], ok[idx] = self._kinematics(w, t[idx])
        return pos, att, ok

    def interpolate(self, t):
        """The TrajectoryState at ``t`` as Trajectory.interpolate."""
        t = np.asarray(t, dtype=float).ravel()
        groups = self._groups(t)
        if groups[0][1] is None:
            return self._window(groups[0][0])[0](t)
        parts = [(idx, self._window(w)[0](t[idx])) for w, idx in groups]
        fields = {}
        for name in ("lat", "lon", "h", "roll", "pitch", "heading", "valid"):
            out = np.empty(t.size, dtype=bool if name == "valid" else float)
            for idx, st in parts:
                out[idx] = getattr(st, name)
            fields[name] = out
        pos = np.empty((t.size, 3))
        for idx, st in parts:
            pos[idx] = st.pos_ecef
        return TrajectoryState(pos_ecef=pos, **fields)
