"""A strip's trajectory correction as a function of time: what the adjustment estimates and
the correction applies (docs/CONVENTIONS.md, Trajectory corrections).

The corrected trajectory at time t is the recorded one plus the correction:
position + dpos(t) (east, north, up in frame L, metres) and attitude + datt(t) (roll, pitch,
heading, radians, added to the recorded angles before R_b^n is formed). Between knots the
correction is linear in time; before the first and after the last knot it stays at the end
value. A constant correction is one knot.
"""

from dataclasses import dataclass

import numpy as np


@dataclass(eq=False)
class TrajectoryCorrection:
    """Knot times (GPS seconds of week, increasing) and the corrections there.

    ``position`` (K, 3): metres in frame L (east, north, up); ``attitude`` (K, 3): radians
    (roll, pitch, heading). The sigmas (same shapes) are optional: what the adjustment says of
    them; the correction itself does not use them."""

    knots: np.ndarray
    position: np.ndarray
    attitude: np.ndarray
    position_sigma: np.ndarray | None = None
    attitude_sigma: np.ndarray | None = None

    def __post_init__(self):
        self.knots = np.atleast_1d(np.asarray(self.knots, dtype=float))
        k = self.knots.size
        self.position = np.asarray(self.position, dtype=float).reshape(k, 3)
        self.attitude = np.asarray(self.attitude, dtype=float).reshape(k, 3)
        for name in ("position_sigma", "attitude_sigma"):
            v = getattr(self, name)
            if v is not None:
                setattr(self, name, np.asarray(v, dtype=float).reshape(k, 3))
        if k == 0:
            raise ValueError("a trajectory correction needs at least one knot")
        if not (np.isfinite(self.knots).all() and np.isfinite(self.position).all()
                and np.isfinite(self.attitude).all()):
            raise ValueError("a trajectory correction holds non-finite knots or values")
        if k > 1 and not (np.diff(self.knots) > 0).all():
            raise ValueError("the knots of a trajectory correction must increase strictly")

    @classmethod
    def constant(cls, position=(0.0, 0.0, 0.0), attitude=(0.0, 0.0, 0.0)):
        """One offset for the whole strip (knot time 0: it holds at every time)."""
        return cls(np.zeros(1), np.reshape(position, (1, 3)), np.reshape(attitude, (1, 3)))

    @property
    def is_constant(self):
        return self.knots.size == 1 or (np.ptp(self.position, axis=0).max() == 0.0
                                         and np.ptp(self.attitude, axis=0).max() == 0.0)

    @property
    def is_zero(self):
        return not (self.position.any() or self.attitude.any())

    def at(self, t):
        """(dpos (N, 3) metres in frame L, datt (N, 3) radians) at times ``t`` (N,)."""
        t = np.asarray(t, dtype=float).ravel()
        if self.knots.size == 1:
            return (np.broadcast_to(self.position[0], (t.size, 3)).copy(),
                    np.broadcast_to(self.attitude[0], (t.size, 3)).copy())
        dpos = np.column_stack([np.interp(t, self.knots, self.position[:, c]) for c in range(3)])
        datt = np.column_stack([np.interp(t, self.knots, self.attitude[:, c]) for c in range(3)])
        return dpos, datt

    def to_json(self):
        """Knots and values at the user boundary: seconds, metres, degrees."""
        out = {"knots_s": self.knots.tolist(), "position_m": self.position.tolist(),
               "attitude_deg": np.degrees(self.attitude).tolist()}
        if self.position_sigma is not None:
            out["position_sigma_m"] = self.position_sigma.tolist()
        if self.attitude_sigma is not None:
            out["attitude_sigma_deg"] = np.degrees(self.attitude_sigma).tolist()
        return out

    @classmethod
    def from_json(cls, d):
        """The inverse of :meth:`to_json` (raises KeyError/ValueError on a malformed entry)."""
        sig_p = d.get("position_sigma_m")
        sig_a = d.get("attitude_sigma_deg")
        return cls(np.asarray(d["knots_s"], dtype=float), np.asarray(d["position_m"], dtype=float),
                   np.radians(np.asarray(d["attitude_deg"], dtype=float)),
                   None if sig_p is None else np.asarray(sig_p, dtype=float),
                   None if sig_a is None else np.radians(np.asarray(sig_a, dtype=float)))
