"""Elementary rotations and the attitude, bore-sight and navigation-frame rotations
(docs/CONVENTIONS.md). Angles in radians; arrays vectorised over a leading axis ((N, 3, 3))."""

import numpy as np


# --- elementary rotations ------------------------------------------------------------
def _stack(rows, shape):
    out = np.empty(shape + (3, 3))
    for i in range(3):
        for j in range(3):
            out[..., i, j] = rows[i][j]
    return out


def rot_x(a):
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return _stack(((o, z, z), (z, c, -s), (z, s, c)), a.shape)


def rot_y(a):
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return _stack(((c, z, s), (z, o, z), (-s, z, c)), a.shape)


def rot_z(a):
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return _stack(((c, -s, z), (s, c, z), (z, z, o)), a.shape)


def matmul(a, b):
    """Batched a @ b for (..., 3, 3) stacks, bit-reproducible (einsum, not BLAS)."""
    return np.einsum("...ij,...jk->...ik", a, b)


def rpy_matrix(roll, pitch, heading):
    """R = R_z(heading) R_y(pitch) R_x(roll): R_b^n, R_s^b and R_bore all use it. Written out,
    the sums as :func:`matmul` makes them (from +0, in order; a product by an exact 0 or 1 of
    the elementary rotations adds nothing, a zero sum is +0): the same values and signs of zero
    as ``matmul(matmul(rot_z(heading), rot_y(pitch)), rot_x(roll))``, four times faster."""
    roll, pitch, heading = (np.asarray(a, dtype=float) for a in (roll, pitch, heading))
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    ch, sh = np.cos(heading), np.sin(heading)
    a = ((ch * cp + 0.0, -sh + 0.0, ch * sp + 0.0),         # R_z(heading) R_y(pitch)
         (sh * cp + 0.0, ch + 0.0, sh * sp + 0.0),
         (-sp + 0.0, 0.0, cp + 0.0))
    out = np.empty(np.broadcast(roll, pitch, heading).shape + (3, 3))
    for i in range(3):                                       # ... R_x(roll)
        out[..., i, 0] = a[i][0]
        out[..., i, 1] = (a[i][1] * cr + 0.0) + a[i][2] * sr
        out[..., i, 2] = (a[i][1] * -sr + 0.0) + a[i][2] * cr
    return out


def r_b2n(roll, pitch, heading):
    """Body to navigation (NED) rotation R_b^n."""
    return rpy_matrix(roll, pitch, heading)


def r_bore(omega, phi, kappa):
    """Bore-sight rotation R_bore = R_z(kappa) R_y(phi) R_x(omega)."""
    return rpy_matrix(omega, phi, kappa)


def rpy_from_matrix(r):
    """Inverse of :func:`rpy_matrix`: (roll, pitch, heading) in radians."""
    r = np.asarray(r, dtype=float)
    roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    pitch = -np.arcsin(np.clip(r[..., 2, 0], -1.0, 1.0))
    heading = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    return roll, pitch, heading


def r_n2e(lat, lon):
    """NED navigation frame to ECEF at geodetic latitude/longitude (radians)."""
    lat = np.asarray(lat, dtype=float)
    lon = np.asarray(lon, dtype=float)
    sl, cl = np.sin(lat), np.cos(lat)
    so, co = np.sin(lon), np.cos(lon)
    z = np.zeros_like(lat)
    return _stack(
        (
            (-sl * co, -so, -cl * co),
            (-sl * so, co, -cl * so),
            (cl, z, -sl),
        ),
        lat.shape,
    )


def r_enu2e(lat, lon):
    """Local east-north-up to ECEF (columns: east, north, up)."""
    rn = r_n2e(lat, lon)
    out = np.empty_like(rn)
    out[..., :, 0] = rn[..., :, 1]
    out[..., :, 1] = rn[..., :, 0]
    out[..., :, 2] = -rn[..., :, 2]
    return out
