"""The WGS84 ellipsoid: geodetic coordinates <-> ECEF."""

import numpy as np

# --- WGS84 -----------------------------------------------------------------------
WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
WGS84_B = WGS84_A * (1.0 - WGS84_F)
WGS84_EP2 = WGS84_E2 / (1.0 - WGS84_E2)


# --- geodesy -----------------------------------------------------------------------
def geodetic_to_ecef(lat, lon, h):
    """WGS84 geodetic (radians, metres) to ECEF (N, 3)."""
    lat = np.asarray(lat, dtype=float)
    lon = np.asarray(lon, dtype=float)
    h = np.asarray(h, dtype=float)
    sl = np.sin(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sl * sl)
    x = (n + h) * np.cos(lat) * np.cos(lon)
    y = (n + h) * np.cos(lat) * np.sin(lon)
    z = (n * (1.0 - WGS84_E2) + h) * sl
    return np.stack([x, y, z], axis=-1)


def ecef_to_geodetic(xyz):
    """ECEF (N, 3) to WGS84 geodetic (lat, lon in radians, h in metres).

    Bowring's formula started from the reduced latitude of the point and iterated once,
    with the reduced latitude kept as a normalised (sin, cos) pair (no trigonometry inside
    the iteration): 6e-16 rad and 1e-8 m (the float64 rounding of ECEF) for heights from
    -10 km to 40 000 km."""
    xyz = np.asarray(xyz, dtype=float)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    lon = np.arctan2(y, x)
    p = np.sqrt(x * x + y * y)
    sb, cb = WGS84_A * z, WGS84_B * p
    for last in (False, True):
        r = np.sqrt(sb * sb + cb * cb)
        sb /= r
        cb /= r
        num = z + (WGS84_EP2 * WGS84_B) * (sb * sb * sb)
        den = p - (WGS84_E2 * WGS84_A) * (cb * cb * cb)
        if not last:
            sb, cb = WGS84_B * num, WGS84_A * den   # tan(beta) = (1 - f) tan(lat)
    lat = np.arctan2(num, den)
    r = np.sqrt(num * num + den * den)
    sl = num / r
    h = p * (den / r) + z * sl - WGS84_A * np.sqrt(1.0 - WGS84_E2 * sl * sl)
    return lat, lon, h
