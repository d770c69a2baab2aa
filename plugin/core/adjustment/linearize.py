"""The condition equations linearised per point: misclosures and the analytic partials."""

import math
from dataclasses import dataclass, field

import numpy as np

from ..geo.rotations import r_bore
from .prepare import _prepare, _unsort
from .problem import AdjustOptions, TrajectoryModel, _sensor_vector, plane_basis


@dataclass
class State:
    """The current estimates: calibration x (9,), trajectory parameters t, plane normals n
    (J, 3), centroids c (J, 3) and offsets dp (J,) (d' = d + n . c), observation corrections v
    (8, N), the active points with their rejection reason and round, and the variance factors
    (per point group ``point_factor``, per trajectory-prior part ``prior_factor`` (6,):
    trajectory.PRIOR_PARTS); per (plane, strip, interval) group its offset ``u`` along the plane's
    normal (None when Prepared.group_var is 0) and the variance factor of their prior, ``u_factor``."""

    x: np.ndarray
    t: np.ndarray
    n: np.ndarray
    c: np.ndarray
    dp: np.ndarray
    v: np.ndarray
    active: np.ndarray
    reason: np.ndarray
    round: np.ndarray
    vce_group: np.ndarray      # per point: its variance-component group
    point_factor: np.ndarray   # per variance-component group of points
    prior_factor: np.ndarray   # (6,): trajectory.PRIOR_PARTS
    pv: np.ndarray | None = None   # per point v^T P v of its observations (= W e^2), set by each iteration
    u: np.ndarray | None = None    # per group its offset (m)
    u_factor: np.ndarray = field(default_factory=lambda: np.ones(2))   # per class (problem.OFFSET_CLASSES)
    u_step: np.ndarray = field(default_factory=lambda: np.zeros(2))    # the factors' last step (log)
    prior_step: np.ndarray = field(default_factory=lambda: np.zeros(6))

    def group_weight(self, D):
        """Per group 1 / the variance of its offset with its class's factor (None: no offsets)."""
        if self.u is None or D.group_var <= 0:
            return None
        return 1.0 / (D.group_var * self.u_factor[D.group_class])

    def point_scale(self):
        """Per point the variance factor of its group."""
        return self.point_factor[self.vce_group]


@dataclass
class Linearization:
    """At a state: conditions f (N,), A (8, N), the calibration columns Bc (nc, N), the plane
    columns e1.(p - c), e2.(p - c) with the planes' tangent basis e1, e2 (J, 3), the points p
    (3, N, only when asked) and the misclosure w (set by the iteration)."""

    f: np.ndarray
    A: np.ndarray | None = None
    Bc: np.ndarray | None = None
    e1p: np.ndarray | None = None
    e2p: np.ndarray | None = None
    e1: np.ndarray | None = None
    e2: np.ndarray | None = None
    p: np.ndarray | None = None
    w: np.ndarray | None = None


def vce_groups(D):
    """Per point its variance-component group (strip, plane kind tie / control) and the
    groups' (strip, kind) list."""
    kind = (D.planes.kind[D.plane] != 0).astype(np.int64)
    key = D.strip * 2 + kind
    uniq, inv = np.unique(key, return_inverse=True)
    return inv, [(int(k // 2), int(k % 2)) for k in uniq]


def _initial_state(D):
    g, groups = vce_groups(D)
    st = State(x=D.cal.x0.copy(), t=np.zeros(D.layout.size), n=D.planes.normals.copy(),
               c=np.zeros((D.n_planes, 3)), dp=D.planes.d.copy(), v=np.zeros((8, D.n)),
               active=np.ones(D.n, dtype=bool), reason=np.zeros(D.n, dtype=np.int8),
               round=np.zeros(D.n, dtype=np.int32), vce_group=g, point_factor=np.ones(len(groups)),
               prior_factor=np.ones(6), u=np.zeros(D.groups.n) if D.group_var > 0 else None)
    p = _linearize(D, st, (), partials=False).p
    cnt = np.bincount(D.plane, minlength=D.n_planes)
    st.c = np.stack([np.bincount(D.plane, weights=p[k], minlength=D.n_planes) for k in range(3)], 1) / cnt[:, None]
    st.dp = D.planes.d + np.einsum("jk,jk->j", D.planes.normals, st.c)
    # a weighted control plane without surveyed points: its sigma d holds where its points are
    pending = np.flatnonzero((D.planes.kind == 1) & ~np.isfinite(D.planes.ctrl_point[:, 0]) & (cnt > 0))
    n0 = D.planes.normals[pending]
    D.planes.ctrl_point[pending] = st.c[pending] - (np.einsum("jk,jk->j", n0, st.c[pending])
                                                    + D.planes.d[pending])[:, None] * n0
    return st


def point_corrections(D, t):
    """The trajectory correction at every point (6, N): east, north, up (m), roll, pitch,
    heading (rad); zero for components not estimated."""
    lay, G = D.layout, D.groups
    out = np.zeros((6, D.n))
    if not lay.n_comp:
        return out
    ia = np.take(lay.start[G.strip] + G.knot_a * lay.n_comp, G.of_point)
    ib = np.take(lay.start[G.strip] + G.knot_b * lay.n_comp, G.of_point)
    for ci, c in enumerate(lay.components):
        va, vb = t[ia + ci], t[ib + ci]
        out[c] = va + D.lam * (vb - va)
    return out


# --- the model ---------------------------------------------------------------------------
def _linearize(D, st, cal, partials=True):
    """Conditions f, A (8, N), B columns Bc of the parameters `cal` (indices into PARAMETERS),
    the plane columns e1.(p - c), e2.(p - c) and the points p (3, N), at the state st. Written
    out component by component: a few products per point instead of (N, 3, 3) chains. The
    geometry is geo.sensor's forward model (tests/adjustment check it against it)."""
    v, x = st.v, st.x
    gidx = D.groups.of_point

    def rep(a):       # group values -> points
        return np.take(a, gidx)

    corr = point_corrections(D, st.t)
    r = D.att[0] + v[3] + corr[3]
    pt = D.att[1] + v[4] + corr[4]
    hd = D.att[2] + v[5] + corr[5]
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
    rc = rbore @ D.cal.rsb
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
    gp = D.groups.plane
    gn = st.n[gp]
    e1, e2 = plane_basis(st.n)
    ge1, ge2 = e1[gp], e2[gp]
    # f = n . (p - c) + d', e1p = e1 . (p - c), e2p = e2 . (p - c); p = pos + dpos + r_nl a
    f = rep(st.dp[gp] - np.einsum("gk,gk->g", gn, st.c[gp]))
    e1p = rep(-np.einsum("gk,gk->g", ge1, st.c[gp]))
    e2p = rep(-np.einsum("gk,gk->g", ge2, st.c[gp]))
    p = np.empty((3, D.n)) if not partials else None
    nj = [rep(gn[:, k]) for k in range(3)]
    for k in range(3):
        pk = R[3 * k] * a0
        pk += R[3 * k + 1] * a1
        pk += R[3 * k + 2] * a2
        pk += D.pos[k]
        pk += corr[k]
        f += nj[k] * pk
        e1p += rep(ge1[:, k]) * pk
        e2p += rep(ge2[:, k]) * pk
        if p is not None:
            p[k] = pk
        del pk
    del corr
    if not partials:
        return Linearization(f=f, p=p)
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
    return Linearization(f=f, A=A, Bc=Bc, e1p=e1p, e2p=e2p, e1=e1, e2=e2)


def condition(problem, corrections=None, sensor=None, strip_offsets=None, normals=None, d=None):
    """The conditions and their analytic partials at given values (for checks and tests).

    corrections: (N, 8) added to the observations (OBSERVATIONS order); sensor: parameter values
    (default the problem's; the mounting R_s^b is always the problem's); strip_offsets (n_strips,
    3) or (n_strips, 6) constant trajectory corrections (with the attitude); normals (J, 3), d
    (J,): planes. Returns f (N,), A (N, 8) and B (N, 15): d f / d (PARAMETERS, the point's
    position correction east, north, up, the tangent rotations a, b of its plane's normal about
    plane_basis(normals), its d). The columns of attitude corrections equal A's roll, pitch and
    heading columns."""
    import dataclasses

    model = TrajectoryModel(components="full", knot_spacing_s=None, free=True)
    D = _prepare(dataclasses.replace(problem, trajectory=model),
                 AdjustOptions(min_planes=1, min_plane_points=1))
    off = np.zeros((D.n_strips, 6))
    if strip_offsets is not None:
        so = np.asarray(strip_offsets, float)
        off[:, :so.shape[1]] = so
    t = np.zeros(D.layout.size)
    for s in range(D.n_strips):
        t[D.layout.rows(np.array([s]), np.array([0]))[0]] = off[s]
    st = State(x=_sensor_vector(sensor or problem.sensor), t=t, v=np.zeros((8, D.n)),
               n=D.planes.normals.copy() if normals is None else np.asarray(normals, float),
               c=np.zeros((D.n_planes, 3)), dp=D.planes.d.copy() if d is None else np.asarray(d, float),
               active=np.ones(D.n, bool), reason=np.zeros(D.n, np.int8), round=np.zeros(D.n, np.int32),
               vce_group=np.zeros(D.n, np.int64), point_factor=np.ones(1), prior_factor=np.ones(6))
    if corrections is not None:
        st.v = np.asarray(corrections, dtype=float).T[:, D.order].copy()
    lin = _linearize(D, st, tuple(range(9)))
    B = np.vstack([lin.Bc, st.n[D.plane].T, lin.e1p, lin.e2p, np.ones(D.n)])
    return _unsort(D, lin.f), _unsort(D, lin.A).T.copy(), _unsort(D, B).T.copy()


def points_local(problem, corrections=None, sensor=None, trajectory=None):
    """The problem's points in frame L (N, 3) as the adjustment's model puts them: sensor
    (default the problem's), observation corrections (N, 8), trajectory corrections (one
    geo.TrajectoryCorrection per strip, evaluated at problem.time)."""
    import dataclasses

    model = TrajectoryModel(components="none", knot_spacing_s=None, free=True)
    D = _prepare(dataclasses.replace(problem, trajectory=model), AdjustOptions(min_planes=1, min_plane_points=1))
    v = np.zeros((8, D.n)) if corrections is None else np.asarray(corrections, float).T[:, D.order].copy()
    if trajectory is not None:
        t = np.zeros(D.n) if problem.time is None else np.asarray(problem.time, float)[D.order]
        for s, tc in enumerate(trajectory):
            m = D.strip == s
            dpos, datt = tc.at(t[m])
            v[3:6, m] += datt.T
            v[0:3, m] += np.einsum("kjn,kn->jn", D.rnl.reshape(3, 3, -1)[:, :, m], dpos.T)   # L -> NED
    st = State(x=_sensor_vector(sensor or problem.sensor), t=np.zeros(0), v=v, n=D.planes.normals.copy(),
               c=np.zeros((D.n_planes, 3)), dp=D.planes.d.copy(), active=np.ones(D.n, bool),
               reason=np.zeros(D.n, np.int8), round=np.zeros(D.n, np.int32), vce_group=np.zeros(D.n, np.int64),
               point_factor=np.ones(1), prior_factor=np.ones(6))
    return _unsort(D, _linearize(D, st, (), partials=False).p).T.copy()
