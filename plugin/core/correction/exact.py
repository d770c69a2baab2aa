"""The exact chain: each point inverted and geo-referenced again with the new sensor model and
the strip's trajectory correction."""

import numpy as np

from ..geo.ellipsoid import ecef_to_geodetic, geodetic_to_ecef
from ..geo.rotations import r_enu2e
from ..geo.sensor import reapply_shift


def covered_state(interpolate, t):
    """(interpolate(t), mask of the times it covers: a finite position and ``valid`` when the
    state has it)."""
    st = interpolate(t)
    ok = np.isfinite(np.asarray(st.pos_ecef, dtype=float).reshape(-1, 3)).all(axis=1)
    valid = getattr(st, "valid", None)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool).reshape(-1)
    return st, ok


def corrected_trajectory(change, t, lat, lon):
    """``reapply_shift``'s ``corrected`` for the times ``t`` (the trajectory at lat, lon), or None."""
    corr = change.correction
    if corr is None:
        return None
    dpos, datt = corr.at(t)
    if change.frame is not None:
        dx = dpos @ change.frame.r_l2e.T
    else:
        dx = np.einsum("nij,nj->ni", r_enu2e(lat, lon), dpos)
    return dx, datt[:, 0], datt[:, 1], datt[:, 2]


def shifted(x, y, z, st, change, crs, t=None):
    """Corrected CRS coordinates of points (x, y, z) and the lengths of their shifts (metres).

    The points' latitude/longitude come from the CRS's tile models (PROJ to 5e-8 m), the
    shift from :func:`~.geo.sensor.reapply_shift`, the corrected points' CRS coordinates from
    ecef_to_geodetic and the same tiles' models back. Heights go through the CRS's vertical unit
    and datum (``loc.h``; unchanged for ellipsoidal metres). ``t``: the times (for a trajectory
    correction)."""
    loc = crs.local(x, y, z)
    p = geodetic_to_ecef(loc.lat, loc.lon, loc.h)
    lat, lon = np.asarray(st.lat, dtype=float).ravel(), np.asarray(st.lon, dtype=float).ravel()
    corrected = None if change.correction is None else corrected_trajectory(change, t, lat, lon)
    shift = reapply_shift(p, st.pos_ecef, lat, lon, st.roll, st.pitch, st.heading, change.apriori, change.new,
                          corrected=corrected)
    lat2, lon2, h = ecef_to_geodetic(p + shift)
    xn, yn, zn = loc.from_geodetic(lat2, lon2, h)
    return xn, yn, zn, np.sqrt(np.einsum("ij,ij->i", shift, shift))


def exact_ints(t, ints, change, ctx):
    """The exact chain for points at times ``t`` with integer coordinates ``ints`` (relative to
    the output offsets): (mask of the points the trajectory covers, their new integers (3, m)
    int64, their shift lengths)."""
    st, ok = covered_state(ctx.interpolate, t)
    if not ok.any():
        return ok, np.zeros((3, 0), dtype=np.int64), np.zeros(0)
    if not ok.all():
        st = _Subset(st, ok)
    xyz = [np.asarray(ints[i])[ok].astype(np.float64) * ctx.scales[i] + ctx.out_off[i] for i in range(3)]
    new_xyz = shifted(*xyz, st, change, ctx.crs, t=np.asarray(t)[ok])
    out = np.empty((3, xyz[0].size), dtype=np.int64)
    for i in range(3):
        v = np.round((new_xyz[i] - ctx.out_off[i]) / ctx.scales[i])
        v[~np.isfinite(v)] = 2.0 ** 62      # left to the engine's range check
        out[i] = v
    return ok, out, new_xyz[3]


class _Subset:
    """The trajectory state of the points ``ok`` of a block."""

    def __init__(self, st, ok):
        for name in ("lat", "lon", "roll", "pitch", "heading"):
            setattr(self, name, np.asarray(getattr(st, name)).reshape(-1)[ok])
        self.pos_ecef = np.asarray(st.pos_ecef, dtype=float).reshape(-1, 3)[ok]
