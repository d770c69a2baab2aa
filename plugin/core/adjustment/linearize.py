"""The condition equations linearised per point: misclosures and the analytic partials."""

import math
from types import SimpleNamespace

import numpy as np

from ..geo.rotations import r_bore
from .prepare import _prepare, _unsort
from .problem import AdjustOptions, _sensor_vector, plane_basis


def _initial_state(D):
    st = SimpleNamespace()
    st.x = D.x0.copy()
    st.off = np.zeros((D.n_strips, 6))     # strip offsets: position (L, m), attitude (rad)
    st.n = D.normals.copy()
    st.v = np.zeros((8, D.n))
    st.active = np.ones(D.n, dtype=bool)
    st.reason = np.zeros(D.n, dtype=np.int8)
    st.round = np.zeros(D.n, dtype=np.int32)
    st.c = np.zeros((D.n_planes, 3))
    st.dp = D.d.copy()
    p = _linearize(D, st, (), partials=False).p
    cnt = np.bincount(D.plane, minlength=D.n_planes)
    st.c = np.stack([np.bincount(D.plane, weights=p[k], minlength=D.n_planes) for k in range(3)], 1) / cnt[:, None]
    st.dp = D.d + np.einsum("jk,jk->j", D.normals, st.c)
    return st


# --- the model ---------------------------------------------------------------------------
def _linearize(D, st, cal, partials=True):
    """Conditions f, A (8, N), B columns Bc of the parameters `cal` (indices into PARAMETERS),
    the plane columns e1.(p - c), e2.(p - c) and the points p (3, N), at the state st. Written
    out component by component: a few products per point instead of (N, 3, 3) chains."""
    v, x = st.v, st.x

    def rep(a):       # group values -> points
        return np.take(a, D.gidx)

    r, pt, hd = D.att[0] + v[3], D.att[1] + v[4], D.att[2] + v[5]
    g_att = st.off[D.g_strip, 3:]
    for k, a in enumerate((r, pt, hd)):
        if np.any(g_att[:, k]):
            a += rep(g_att[:, k])
    cr, sr, cp, sp, ch, sh = np.cos(r), np.sin(r), np.cos(pt), np.sin(pt), np.cos(hd), np.sin(hd)
    del r, pt, hd
    rho_hat = D.rho + v[6]
    rho_p = rho_hat * (1.0 + x[8])
    rho_p += x[3]
    thp = D.theta + v[7]
    thp += x[4]
    s_t, c_t = np.sin(thp), np.cos(thp)
    del thp
    rs_y, rs_z = rho_p * s_t, rho_p * c_t
    rbore = r_bore(x[0], x[1], x[2])
    rc = rbore @ D.rsb
    rb = []
    for k in range(3):
        b = rc[k, 1] * rs_y
        b += rc[k, 2] * rs_z
        b += x[5 + k]
        rb.append(b)
    # R_b^n r_b = Rz Ry Rx r_b, plus the position perturbation (NED)
    y1 = cr * rb[1] - sr * rb[2]
    z1 = sr * rb[1] + cr * rb[2]
    x2 = cp * rb[0] + sp * z1
    a2 = cp * z1 - sp * rb[0]
    a2 += v[2]
    a0 = ch * x2 - sh * y1
    a0 += v[0]
    a1 = sh * x2 + ch * y1
    a1 += v[1]
    del y1, z1, x2
    R = D.rnl
    gp = D.g_plane
    gn = st.n[gp]
    gc = st.c[gp]
    e1, e2 = plane_basis(st.n)
    ge1, ge2 = e1[gp], e2[gp]
    gt = st.off[D.g_strip, :3] - gc
    # f = n . (p - c) + d', e1p = e1 . (p - c), e2p = e2 . (p - c); p - c = pos + t - c + r_nl a
    f = rep(st.dp[gp] + np.einsum("gk,gk->g", gn, gt))
    e1p = rep(np.einsum("gk,gk->g", ge1, gt))
    e2p = rep(np.einsum("gk,gk->g", ge2, gt))
    p = np.empty((3, D.n)) if not partials else None
    nj = [rep(gn[:, k]) for k in range(3)]
    for k in range(3):
        pk = R[3 * k] * a0
        pk += R[3 * k + 1] * a1
        pk += R[3 * k + 2] * a2
        pk += D.pos[k]
        f += nj[k] * pk
        e1p += rep(ge1[:, k]) * pk
        e2p += rep(ge2[:, k]) * pk
        if p is not None:
            p[k] = pk + rep(gt[:, k] + gc[:, k])
        del pk
    out = SimpleNamespace(f=f, p=p)
    if not partials:
        return out
    m = []
    for k in range(3):                       # m = r_nl^T n
        mk = R[k] * nj[0]
        mk += R[3 + k] * nj[1]
        mk += R[6 + k] * nj[2]
        m.append(mk)
    del nj
    m1x = ch * m[0] + sh * m[1]
    m1y = ch * m[1] - sh * m[0]
    nbx = cp * m1x - sp * m[2]
    m2z = sp * m1x + cp * m[2]
    nb = [nbx, cr * m1y + sr * m2z, cr * m2z - sr * m1y]      # body frame normal
    del m1x, m1y, m2z
    cx = rb[1] * nb[2] - rb[2] * nb[1]                        # c = r_b x nb
    cy = rb[2] * nb[0] - rb[0] * nb[2]
    cz = rb[0] * nb[1] - rb[1] * nb[0]
    ns_y = rc[0, 1] * nb[0] + rc[1, 1] * nb[1] + rc[2, 1] * nb[2]
    ns_z = rc[0, 2] * nb[0] + rc[1, 2] * nb[1] + rc[2, 2] * nb[2]
    g = ns_y * s_t + ns_z * c_t
    h = ns_y * c_t - ns_z * s_t
    h *= rho_p
    A = np.empty((8, D.n))
    A[0], A[1], A[2] = m
    A[3] = cx
    np.multiply(cr, cy, out=A[4])
    A[4] -= sr * cz
    np.multiply(sr, cy, out=A[5])
    A[5] += cr * cz
    A[5] *= cp
    A[5] -= sp * cx
    np.multiply(g, 1.0 + x[8], out=A[6])
    A[7] = h
    Bc = np.empty((len(cal), D.n))
    if any(i < 3 for i in cal):
        # d f / d(omega, phi, kappa) = (R_bore u) . ((r_b - l_b) x nb), u the three rotation axes
        l = x[5:8]
        c0 = cx - (l[1] * nb[2] - l[2] * nb[1])
        c1 = cy - (l[2] * nb[0] - l[0] * nb[2])
        c2 = cz - (l[0] * nb[1] - l[1] * nb[0])
        co, so, cf, sf = math.cos(x[0]), math.sin(x[0]), math.cos(x[1]), math.sin(x[1])
        axes = rbore @ np.array([[1.0, 0.0, -sf], [0.0, co, so * cf], [0.0, -so, co * cf]])
    for col, i in enumerate(cal):
        if i < 3:
            u = axes[:, i]
            np.multiply(c0, u[0], out=Bc[col])
            Bc[col] += u[1] * c1
            Bc[col] += u[2] * c2
        elif i == 3:
            Bc[col] = g
        elif i == 4:
            Bc[col] = h
        elif i in (5, 6, 7):
            Bc[col] = nb[i - 5]
        else:
            np.multiply(g, rho_hat, out=Bc[col])
    out.A, out.Bc, out.e1p, out.e2p, out.e1, out.e2 = A, Bc, e1p, e2p, e1, e2
    return out


def condition(problem, corrections=None, sensor=None, strip_offsets=None, normals=None, d=None):
    """The conditions and their analytic partials at given values (for checks and tests).

    corrections: (N, 8) added to the observations (OBSERVATIONS order); sensor: parameter values
    (default the problem's; the mounting R_s^b is always the problem's); strip_offsets (n_strips,
    3) or (n_strips, 6) with the attitude offsets; normals (J, 3), d (J,): planes. Returns f (N,),
    A (N, 8) and B (N, 15): d f / d (PARAMETERS, the point's strip offset x, y, z, the tangent
    rotations a, b of its plane's normal about plane_basis(normals), its d). The columns of the
    strip attitude offsets equal A's roll, pitch and heading columns."""
    D = _prepare(problem, AdjustOptions(min_planes=1, min_plane_points=1))
    off = np.zeros((D.n_strips, 6))
    if strip_offsets is not None:
        so = np.asarray(strip_offsets, float)
        off[:, :so.shape[1]] = so
    st = SimpleNamespace(x=_sensor_vector(sensor or problem.sensor), v=np.zeros((8, D.n)), off=off,
                         n=D.normals.copy() if normals is None else np.asarray(normals, float),
                         c=np.zeros((D.n_planes, 3)), dp=D.d.copy() if d is None else np.asarray(d, float))
    if corrections is not None:
        st.v = np.asarray(corrections, dtype=float).T[:, D.order].copy()
    lin = _linearize(D, st, tuple(range(9)))
    B = np.vstack([lin.Bc, st.n[D.plane].T, lin.e1p, lin.e2p, np.ones(D.n)])
    return _unsort(D, lin.f), _unsort(D, lin.A).T.copy(), _unsort(D, B).T.copy()


# --- normal equations, Schur elimination of the planes --------------------------------------
def _strip_map(D, st):
    """Per group, the strip-offset columns as combinations of (attitude columns of A, 1):
    E (G, nsb, na + 1); a position offset acts through the plane normal, an attitude offset
    through A's roll/pitch/heading column."""
    na = len(D.acomps)
    E = np.zeros((D.n_groups, len(D.ocomps), na + 1))
    for r, c in enumerate(D.ocomps):
        if c < 3:
            E[:, r, na] = st.n[D.g_plane, c]
        else:
            E[:, r, D.acomps.index(c - 3)] = 1.0
    return E
