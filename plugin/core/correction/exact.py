"""The exact chain: each point inverted and geo-referenced again with the new sensor model."""

import numpy as np

from ..geo.ellipsoid import ecef_to_geodetic, geodetic_to_ecef
from ..geo.rotations import r_enu2e
from ..geo.sensor import reapply_shift
from .shiftmodel import covered_state

INT32_MIN, INT32_MAX = -(2 ** 31), 2 ** 31 - 1


class _Overflow(Exception):
    """Corrected coordinates left the int32 range of the current scale/offset."""

    def __init__(self, axis, value):
        super().__init__(axis, value)
        self.axis, self.value = axis, value


def _offsets_ecef(offset_l, psid, lat, lon, frame):
    """Per-point offset (N, 3) in ECEF from an offset in frame L (or per-psid dict: then
    ``psid`` gives each point's source), or None."""
    if offset_l is None:
        return None
    n = np.asarray(lat).size
    if isinstance(offset_l, dict):
        off = np.zeros((psid.size, 3))
        for k, v in offset_l.items():
            off[psid == int(k)] = np.asarray(v, dtype=float).reshape(3)
        if not off.any():
            return None
    else:
        off = np.broadcast_to(np.asarray(offset_l, dtype=float).reshape(3), (n, 3))
    if frame is not None:
        return off @ frame.r_l2e.T
    return np.einsum("nij,nj->ni", r_enu2e(lat, lon), off)


def _shifted(x, y, z, st, sensor_apriori, sensor_new, offset_ecef, crs):
    """Corrected CRS coordinates of points (x, y, z) and the lengths of their shifts (metres).

    The points' latitude/longitude come from the CRS's tile models (PROJ to 5e-8 m), the
    shift from :func:`~.georeferencing.reapply_shift` (plus the offset), the corrected
    points' CRS coordinates from ecef_to_geodetic and the same tiles' models back. Heights
    go through the CRS's vertical unit and datum (``loc.h``; unchanged for ellipsoidal metres)."""
    loc = crs.local(x, y, z)
    p = geodetic_to_ecef(loc.lat, loc.lon, loc.h)
    shift = reapply_shift(p, st.pos_ecef, st.lat, st.lon, st.roll, st.pitch, st.heading, sensor_apriori, sensor_new)
    if offset_ecef is not None:
        shift += offset_ecef
    lat, lon, h = ecef_to_geodetic(p + shift)
    xn, yn, zn = loc.from_geodetic(lat, lon, h)
    return xn, yn, zn, np.sqrt(np.einsum("ij,ij->i", shift, shift))


def _exact_ints(t, ints, apri, new, offset, psid, ctx):
    """The exact chain for points at times ``t`` with integer coordinates ``ints`` (relative to
    the output offsets): (mask of the points the trajectory covers, their new integers (3, m)
    int64, their shift lengths). ``offset`` a vector or a per-psid dict (``psid`` per point).
    _Overflow when a corrected coordinate leaves int32."""
    st, ok = covered_state(ctx.interpolate, t)
    if not ok.any():
        return ok, np.zeros((3, 0), dtype=np.int64), np.zeros(0)
    if not ok.all():
        st = _Subset(st, ok)
    xyz = [np.asarray(ints[i])[ok].astype(np.float64) * ctx.scales[i] + ctx.out_off[i] for i in range(3)]
    off = _offsets_ecef(offset, None if psid is None else psid[ok], np.asarray(st.lat, dtype=float),
                        np.asarray(st.lon, dtype=float), ctx.frame)
    new_xyz = _shifted(*xyz, st, apri, new, off, ctx.crs)
    out = np.empty((3, xyz[0].size), dtype=np.int64)
    for i in range(3):
        v = np.round((new_xyz[i] - ctx.out_off[i]) / ctx.scales[i])
        lo, hi = v.min(), v.max()
        if not (lo >= INT32_MIN and hi <= INT32_MAX):  # also NaN
            bad = lo if not lo >= INT32_MIN else hi
            raise _Overflow("XYZ"[i], float(bad) * ctx.scales[i] + ctx.out_off[i])
        out[i] = v
    return ok, out, new_xyz[3]


def _correct_block(sel, arr, apri, new, ctx):
    """Correct the points ``sel`` (a slice or indices) of the chunk record ``arr`` in place by
    the exact chain; returns (n corrected, sum of squared shifts, largest shift). _Overflow
    when a corrected coordinate leaves int32."""
    t = np.asarray(ctx.to_week_seconds(np.asarray(arr["gps_time"][sel], dtype=float)), dtype=float)
    # the record's integers are relative to the output offsets already (_correct_chunk)
    ints = [arr[ax][sel] for ax in "XYZ"]
    psid = (np.asarray(arr["point_source_id"][sel]).astype(np.int64)
            if isinstance(ctx.offset_l, dict) else None)
    ok, new_ints, sh = _exact_ints(t, ints, apri, new, ctx.offset_l, psid, ctx)
    if not sh.size:
        return 0, 0.0, 0.0
    sel = (np.arange(len(arr))[sel] if isinstance(sel, slice) else np.asarray(sel))[ok]
    for i, ax in enumerate("XYZ"):
        arr[ax][sel] = new_ints[i]
    return sh.size, float(np.dot(sh, sh)), float(sh.max())


class _Subset:
    """The trajectory state of the points ``ok`` of a block."""

    def __init__(self, st, ok):
        for name in ("lat", "lon", "roll", "pitch", "heading"):
            setattr(self, name, np.asarray(getattr(st, name)).reshape(-1)[ok])
        self.pos_ecef = np.asarray(st.pos_ecef, dtype=float).reshape(-1, 3)[ok]
