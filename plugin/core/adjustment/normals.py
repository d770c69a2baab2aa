"""Normal equations: planes eliminated per plane (Schur), priors, control planes and the datum."""

from dataclasses import dataclass

import numpy as np


@dataclass
class ReducedNormals:
    """The normal equations over x = (calibration ``nc``, trajectory parameters) after the
    planes are eliminated: N x = r. Per plane j its x columns ``cols`` (J, l: calibration
    first, then its strips' knots; ``m`` pads, a zero column), Nxy (J, l, 3), Ninv (J, 3, 3) =
    N_yy^-1, K = Ninv Nxy^T (J, 3, l), Nry = Ninv r_y, so that dy_j = Nry_j - K_j dx[cols_j].
    E (G, 2 n_comp, 2 na + 2): per group its knots' columns over the point columns."""

    N: np.ndarray
    r: np.ndarray
    nc: int
    cols: np.ndarray
    Nxy: np.ndarray
    Ninv: np.ndarray
    K: np.ndarray
    Nry: np.ndarray
    E: np.ndarray
    has_unknowns: np.ndarray
    Nyy: np.ndarray

    @property
    def m(self):
        return self.N.shape[0]

    def plane_step(self, dx):
        """dy (J, 3) of the planes for a step dx of x."""
        ext = np.append(dx, 0.0)
        return self.Nry - (self.K @ ext[self.cols][:, :, None])[:, :, 0]


def column_layout(D):
    """The point columns besides the calibration's, in order: the attitude columns of A of the
    estimated attitude components (Sa, na), lambda Sa, lambda, 1, e1.(p - c), e2.(p - c).
    Returns (na, the trajectory part's indices, the plane part's indices (e1p, e2p, 1))."""
    na = sum(1 for c in D.layout.components if c >= 3)
    s_idx = list(range(2 * na + 2))
    y_idx = [2 * na + 2, 2 * na + 3, 2 * na + 1]
    return na, s_idx, y_idx


def point_columns(D, lin):
    """The per-point columns of column_layout (None = 1)."""
    na, _, _ = column_layout(D)
    att = [lin.A[3 + c - 3] for c in D.layout.components if c >= 3]
    return att + [D.lam * a for a in att] + [D.lam, None, lin.e1p, lin.e2p]


def strip_map(D, st):
    """E (G, 2 n_comp, 2 na + 2): a group's knot parameters as combinations of its trajectory
    point columns. Knot a's correction enters with (1 - lambda), knot b's with lambda; a
    position component through the plane normal, an attitude component through A's column."""
    lay, Gr = D.layout, D.groups
    nc = lay.n_comp
    na, _, _ = column_layout(D)
    E = np.zeros((Gr.n, 2 * nc, 2 * na + 2))
    ai = 0
    for ci, c in enumerate(lay.components):
        if c < 3:
            nn = st.n[Gr.plane, c]
            E[:, ci, 2 * na + 1] = nn
            E[:, ci, 2 * na] = -nn
            E[:, nc + ci, 2 * na] = nn
        else:
            E[:, ci, ai] = 1.0
            E[:, ci, na + ai] = -1.0
            E[:, nc + ci, na + ai] = 1.0
            ai += 1
    return E


def group_sums(D, W, cols, w=None, Bc=None):
    """Gam (G, nv, nv) = sum W V V^T per group, GB (G, nc, nv) = sum W Bc V^T, gam (G, nv) =
    sum W V w over the point columns ``cols`` (point_columns)."""
    start = D.groups.start
    tmp = np.empty(D.n)

    def gs(a, b=None):
        if b is None:
            return np.add.reduceat(a, start)
        np.multiply(a, b, out=tmp)
        return np.add.reduceat(tmp, start)

    WV = [W if v is None else W * v for v in cols]
    nv = len(cols)
    Gam = np.empty((D.groups.n, nv, nv))
    for i in range(nv):
        for k in range(i, nv):
            Gam[:, i, k] = Gam[:, k, i] = gs(WV[i], cols[k])
    GB = gam = None
    if Bc is not None:
        GB = np.empty((D.groups.n, Bc.shape[0], nv))
        for c in range(Bc.shape[0]):
            for k in range(nv):
                GB[:, c, k] = gs(WV[k], Bc[c])
    if w is not None:
        gam = np.array([gs(x, w) for x in WV]).T.reshape(D.groups.n, nv)
    return Gam, GB, gam


def eliminate_offsets(st, k, Gam, GB, gam, one):
    """The groups' sums with each group's offset u eliminated (one parameter per group that
    enters its points as the point column ``one`` does, prior 0 with weight k): rank-one
    downdates Gam - g g^T / (S + k), g = Gam[:, :, one], S = sum W, the right-hand side with
    the current offsets; and the calibration block's (downdate of Bc W Bc^T, of -Bc W w). k: per
    group (G,) or one for all."""
    S = Gam[:, one, one]
    c = 1.0 / (S + k)
    g1 = Gam[:, :, one].copy()
    t1 = gam[:, one] + k * st.u
    Gam = Gam - (c[:, None, None] * g1[:, :, None]) * g1[:, None, :]
    gam = gam - (c * t1)[:, None] * g1
    cal = None
    if GB is not None:
        b1 = GB[:, :, one].copy()
        GB = GB - (c[:, None, None] * b1[:, :, None]) * g1[:, None, :]
        cal = (np.einsum("g,ga,gb->ab", c, b1, b1), b1.T @ (c * t1))
    return Gam, GB, gam, cal


def offset_step(D, st, W, e):
    """The step du of the groups' offsets for the residuals e (N,) of the other unknowns' step
    (None without offsets)."""
    k = st.group_weight(D)
    if k is None:
        return None
    start = D.groups.start
    return -(np.add.reduceat(W * e, start) + k * st.u) / (np.add.reduceat(W, start) + k)


#: plane blocks per chunk of the Schur complement: chunk x l^2 entries
_SCHUR_CHUNK = 10_000_000
#: the chunks' flat indices are kept (computed once) up to this many entries in all
_KEEP_FLAT = 20_000_000


@dataclass
class Scatter:
    """The static places of one normal-equation layout (``nc`` calibration columns): each
    plane's x columns and the flat indices the group blocks are summed into (computed once)."""

    cols: np.ndarray
    ntt: np.ndarray | None
    nct: np.ndarray | None
    rt: np.ndarray | None
    nxy: np.ndarray | None
    nyy: np.ndarray
    ry: np.ndarray
    chunks: list          # [(plane indices, width)]: planes of similar width, few entries each

    flat: list | None = None   # per chunk its flat indices, kept when they are few

    def plane_chunks(self, m):
        """(planes, width, flat indices into the (m + 1)^2 matrix) per chunk."""
        if self.flat is None:
            flat = [self._flat(planes, width, m) for planes, width in self.chunks]
            if sum(f.size for f in flat) <= _KEEP_FLAT:
                self.flat = flat
            else:
                return ((planes, width, f) for (planes, width), f in zip(self.chunks, flat))
        return ((planes, width, f) for (planes, width), f in zip(self.chunks, self.flat))

    def _flat(self, planes, width, m):
        c = self.cols[planes, :width].astype(np.int32 if (m + 1) ** 2 < 2 ** 31 else np.int64)
        return (c[:, :, None] * (m + 1) + c[:, None, :]).ravel()


def scatter(D, nc):
    """The Scatter of D for nc calibration columns (cached on D)."""
    hit = D.cache.get(("scatter", nc))
    if hit is not None:
        return hit
    Gr, J = D.groups, D.n_planes
    mt = D.layout.size
    m = nc + mt
    cols = np.full((J, nc + D.plane_tcols.shape[1]), m, dtype=np.int64)
    cols[:, :nc] = np.arange(nc)
    cols[:, nc:] = np.where(D.plane_tcols >= 0, nc + D.plane_tcols, m)
    l = cols.shape[1]
    ntt = nct = rt = nxy = None
    if mt:
        rows = nc + Gr.rows
        nsb = rows.shape[1]
        ntt = (rows[:, :, None] * m + rows[:, None, :]).ravel()
        nct = (np.arange(nc)[None, :, None] * m + rows[:, None, :]).ravel() if nc else None
        rt = rows.ravel()
        nxy = (((Gr.plane[:, None, None] * l + nc + Gr.local[:, :, None]) * 3) + np.arange(3)).ravel()
    p3 = Gr.plane[:, None, None] * 9 + np.arange(3)[None, :, None] * 3 + np.arange(3)[None, None, :]
    ry = (Gr.plane[:, None] * 3 + np.arange(3)).ravel()
    width = nc + (D.plane_tcols >= 0).sum(axis=1)
    order = np.argsort(width, kind="stable")
    chunks, a = [], 0
    while a < J:
        w = int(width[order[min(J, a + 1) - 1]])
        b = a
        while b < J and (b - a + 1) * int(width[order[b]]) ** 2 <= _SCHUR_CHUNK:
            b += 1
        b = max(b, a + 1)
        chunks.append((order[a:b], max(int(width[order[b - 1]]), 1)))
        a = b
    out = Scatter(cols=cols, ntt=ntt, nct=nct, rt=rt, nxy=nxy, nyy=p3.ravel(), ry=ry, chunks=chunks)
    D.cache[("scatter", nc)] = out
    return out


def _sum_into(index, values, size):
    return np.bincount(index, weights=np.ravel(values), minlength=size)


def _normals(D, st, lin, cal, W):
    """The ReducedNormals at a linearisation (weights W per point, zero for rejected points),
    with the trajectory priors and the control planes; the calibration priors and the datum
    are added by the caller."""
    Gr, J = D.groups, D.n_planes
    nc, mt = len(cal), D.layout.size
    m = nc + mt
    sc = scatter(D, nc)
    _, s_idx, y_idx = column_layout(D)
    cols_pt = point_columns(D, lin)
    Gam, GB, gam = group_sums(D, W, cols_pt, lin.w, lin.Bc)
    k = st.group_weight(D)
    cal_down = None
    if k is not None:                                         # each group's offset, eliminated
        Gam, GB, gam, cal_down = eliminate_offsets(st, k, Gam, GB, gam, one=s_idx[-1])
    E = strip_map(D, st)
    Nxx = np.zeros((m, m))
    rx = np.zeros(m)
    Nxx[:nc, :nc] = (lin.Bc * W) @ lin.Bc.T
    rx[:nc] = -(lin.Bc @ (W * lin.w))
    if cal_down is not None and nc:
        Nxx[:nc, :nc] -= cal_down[0]
        rx[:nc] += cal_down[1]
    Gss = Gam[:, s_idx][:, :, s_idx]
    Gsy = Gam[:, s_idx][:, :, y_idx]
    cols = sc.cols
    l = cols.shape[1]
    Nxy = np.zeros((J, l, 3))
    if nc:
        cy = np.zeros((J, nc, 3))
        np.add.at(cy, Gr.plane, GB[:, :, y_idx])
        Nxy[:, :nc] = cy
    if mt:
        Et = E.transpose(0, 2, 1)
        Nxx += _sum_into(sc.ntt, E @ Gss @ Et, m * m).reshape(m, m)
        if nc:
            blk = _sum_into(sc.nct, GB[:, :, s_idx] @ Et, nc * m).reshape(nc, m)
            Nxx[:nc] += blk
            Nxx[:, :nc] += blk.T                          # blk is zero on the calibration block
        rx -= _sum_into(sc.rt, (E @ gam[:, s_idx, None])[:, :, 0], m)
        Nxy += _sum_into(sc.nxy, E @ Gsy, J * l * 3).reshape(J, l, 3)
        if D.priors:                                          # the trajectory priors
            P = prior_matrix(D, st)
            Nxx[nc:, nc:] += P
            rx[nc:] -= P @ st.t
    Nyy = _sum_into(sc.nyy, Gam[:, y_idx][:, :, y_idx], J * 9).reshape(J, 3, 3)
    ry = -_sum_into(sc.ry, gam[:, y_idx], J * 3).reshape(J, 3)
    # control planes
    has_unknowns = (D.planes.kind != 2) & (np.bincount(D.plane[st.active], minlength=J) > 0)
    for j in np.flatnonzero(D.planes.kind == 1):
        Gm, r0 = _control_rows(D, st, lin, j)
        wc = 1.0 / np.array([D.planes.ctrl_sigma[j, 0], D.planes.ctrl_sigma[j, 0], D.planes.ctrl_sigma[j, 1]]) ** 2
        Nyy[j] += Gm.T @ (wc[:, None] * Gm)
        ry[j] -= Gm.T @ (wc * r0)
    off = ~has_unknowns
    Nyy[off] = np.eye(3)
    Nxy[off] = 0.0
    ry[off] = 0.0
    Ninv = np.linalg.inv(Nyy)
    Ninv[off] = 0.0
    K = Ninv @ Nxy.transpose(0, 2, 1)
    Nry = (Ninv @ ry[:, :, None])[:, :, 0]
    # N_xx - sum_j Nxy_j Ninv_j Nyx_j: per plane a dense (l, l) block into its columns, in chunks of planes
    for planes, width, idx in sc.plane_chunks(m):
        blocks = Nxy[planes, :width] @ K[planes, :, :width]
        Nxx -= _sum_into(idx, blocks, (m + 1) ** 2).reshape(m + 1, m + 1)[:m, :m]
    rx -= _sum_into(cols.ravel(), (Nxy @ Nry[:, :, None])[:, :, 0], m + 1)[:m]
    return ReducedNormals(N=Nxx, r=rx, nc=nc, cols=cols, Nxy=Nxy, Ninv=Ninv, K=K, Nry=Nry, E=E,
                          has_unknowns=has_unknowns, Nyy=Nyy)


def control_misfit(D, st, j):
    """Weighted control plane j against the estimated plane: the tilt (two components along
    the control's tangent basis) and the offset at the control's own point (its sigma d holds
    there: at the origin of frame L, a plane surveyed 100 m away could tilt by its sigma angle
    and move by centimetres where it lies). With (c - q) the points' centroid from that point.
    The offset is positive where the control lies above the estimated plane."""
    q = D.planes.ctrl_point[j]
    cq = st.c[j] - q
    at_q = st.dp[j] - st.n[j] @ cq - (D.planes.d[j] + D.planes.normals[j] @ q)
    return np.array([D.planes.ctrl_e1[j] @ st.n[j], D.planes.ctrl_e2[j] @ st.n[j], at_q]), cq


def _control_rows(D, st, lin, j):
    """Pseudo-observations of weighted control plane j: rows G (3x3 over a, b, d') and value r0."""
    e1, e2 = lin.e1[j], lin.e2[j]
    c1, c2 = D.planes.ctrl_e1[j], D.planes.ctrl_e2[j]
    r0, cq = control_misfit(D, st, j)
    Gm = np.array([[c1 @ e1, c1 @ e2, 0.0], [c2 @ e1, c2 @ e2, 0.0], [-(e1 @ cq), -(e2 @ cq), 1.0]])
    return Gm, r0


def _control_omega(D, st):
    om = 0.0
    live = np.bincount(D.plane[st.active], minlength=D.n_planes) > 0
    for j in np.flatnonzero((D.planes.kind == 1) & live):
        r = control_misfit(D, st, j)[0]
        s = D.planes.ctrl_sigma[j]
        om += float(np.sum(r ** 2 / np.array([s[0], s[0], s[1]]) ** 2))
    return om


def prior_precisions(D, st):
    """Per PriorBlock its precision with the current variance factors, and the whole (mt, mt)
    matrix: (list, matrix), cached for one set of factors at a time."""
    key = tuple(np.round(st.prior_factor, 12))
    hit = D.cache.get("prior")
    if hit is not None and hit[0] == key:
        return hit[1], hit[2]
    blocks = [pb.precision(st.prior_factor) for pb in D.priors]
    P = np.zeros((D.layout.size, D.layout.size))
    for pb, Pb in zip(D.priors, blocks):
        P[np.ix_(pb.index, pb.index)] += Pb
    D.cache["prior"] = (key, blocks, P)
    return blocks, P


def prior_matrix(D, st):
    """The trajectory priors' precision (mt, mt) with the current variance factors."""
    return prior_precisions(D, st)[1]


def prior_omega(D, st):
    """t^T P t of the trajectory priors (with their variance factors)."""
    if not D.priors:
        return 0.0
    return float(st.t @ prior_matrix(D, st) @ st.t)


# --- datum of free corrections ----------------------------------------------------------
def _datum(D, st, extra):
    """Basis T (mt, r) of the trajectory parameters left after the datum constraints, and
    notes; None when the priors are the datum (weighted corrections: no constraint)."""
    from scipy.linalg import null_space
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    lay = D.layout
    S, J, mt = D.n_strips, D.n_planes, lay.size
    if mt == 0:
        return np.zeros((0, 0)), []
    if D.weighted:
        return None, []
    Gr = D.groups
    npts = np.bincount(Gr.of_point[st.active], minlength=Gr.n)
    live = npts > 0
    tie = live & (D.planes.kind[Gr.plane] == 0)
    graph = coo_matrix((np.ones(int(tie.sum())), (Gr.strip[tie], S + Gr.plane[tie])), shape=(S + J, S + J))
    _, label = connected_components(graph, directed=False)
    has = np.bincount(Gr.strip[live], minlength=S) > 0
    cols, notes = [], []
    for k in np.flatnonzero(~has):
        for i in range(lay.start[k], lay.start[k + 1]):
            z = np.zeros(mt)
            z[i] = 1.0
            cols.append(z)
        notes.append(f"{D.strip_names[k]}: no points on the planes; its trajectory correction is not estimated")
    pos = [ci for ci, c in enumerate(lay.components) if c < 3]
    ctrl = live & (D.planes.kind[Gr.plane] != 0)
    for comp in np.unique(label[:S][has]):
        members = np.flatnonzero(has & (label[:S] == comp))
        M = np.zeros((len(pos), len(pos)))
        for g in np.flatnonzero(ctrl & np.isin(Gr.strip, members)):
            nn = st.n[Gr.plane[g]][[lay.components[ci] for ci in pos]]
            M += np.outer(nn, nn)
        lam, vec = np.linalg.eigh(M)
        for u in vec[:, lam < 0.01].T:
            z = np.zeros(mt)
            for k in members:
                for a, ci in enumerate(pos):
                    z[lay.comp_index(k, ci)] = u[a]
            cols.append(z)
            names = ", ".join(D.strip_names[k] for k in members[:5]) + (" ..." if members.size > 5 else "")
            full = np.zeros(3)
            full[[lay.components[ci] for ci in pos]] = u
            notes.append(f"trajectory corrections along {np.round(full, 3).tolist()} of the strips connected "
                         f"through tie planes ({names}) constrained to a zero sum (minimal constraints): no control "
                         "plane fixes that direction (the tie planes float)")
    cols += list(extra)
    if not cols:
        return np.eye(mt), notes
    return null_space(np.column_stack(cols).T), notes


def _expand(nc, Ts):
    """The basis of x = (cal, trajectory) from the trajectory's (None: identity)."""
    if Ts is None:
        return None
    T = np.zeros((nc + Ts.shape[0], nc + Ts.shape[1]))
    T[:nc, :nc] = np.eye(nc)
    T[nc:, nc:] = Ts
    return T


def _add_priors(D, cal, st, N, r):
    for c, i in enumerate(cal):
        if D.cal.mode[i] == "prior":
            w = 1.0 / D.cal.prior_sigma[i] ** 2
            N[c, c] += w
            r[c] += w * (D.cal.prior[i] - st.x[i])
