"""Normal equations: planes eliminated per plane (Schur), priors, control planes and the datum."""

from types import SimpleNamespace

import numpy as np

from .linearize import _strip_map


def _normals(D, st, lin, cal, W):
    """Reduced normal equations over x = (cal, strip offsets) after eliminating the planes.

    Per point the columns are U = (Bc, Sa, e1p, e2p, 1): calibration, the attitude columns of
    A used by attitude strip offsets, and the plane's three. Their weighted Gram matrix per
    (plane, strip) group gives every block: the strip columns through E (_strip_map)."""
    G, J, S = D.n_groups, D.n_planes, D.n_strips
    nc, na, nsb = len(cal), len(D.acomps), len(D.ocomps)
    m = nc + S * nsb
    tmp = np.empty(D.n)

    def gs(a, b):             # group sums of W a b: the points are sorted by group
        np.multiply(a, b, out=tmp)
        return np.add.reduceat(tmp, D.g_start)

    V = [lin.A[3 + a] for a in D.acomps] + [lin.e1p, lin.e2p]      # the non-constant columns besides Bc
    WV = [W * x for x in V] + [W]
    nv = na + 3
    Gam = np.empty((G, nv, nv))                                    # over (Sa, e1p, e2p, 1)
    for i in range(nv):
        for k in range(i, nv):
            Gam[:, i, k] = Gam[:, k, i] = (np.add.reduceat(WV[i], D.g_start) if k == nv - 1
                                           else gs(WV[i], V[k]))
    GB = np.empty((G, nc, nv))                                     # Bc x (Sa, e1p, e2p, 1)
    for c in range(nc):
        for k in range(nv):
            GB[:, c, k] = gs(WV[k], lin.Bc[c])
    gam = np.array([gs(x, lin.w) for x in WV]).T.reshape(G, nv)    # W w (Sa, e1p, e2p, 1)
    del WV
    si = list(range(na)) + [na + 2]                                # strip part: (Sa, 1)
    yi = [na, na + 1, na + 2]                                      # plane part: (e1p, e2p, 1)
    E = _strip_map(D, st)
    Nyy = np.zeros((J, 3, 3))
    np.add.at(Nyy, D.g_plane, Gam[:, yi][:, :, yi])
    ry = np.zeros((J, 3))
    np.add.at(ry, D.g_plane, -gam[:, yi])
    Nxy = np.zeros((J, m, 3))
    cal_y = np.zeros((J, nc, 3))
    np.add.at(cal_y, D.g_plane, GB[:, :, yi])
    Nxy[:, :nc] = cal_y
    rows = nc + D.g_strip[:, None] * nsb + np.arange(nsb)          # (G, nsb) strip slots
    Nxy[D.g_plane[:, None], rows] = np.einsum("gra,gay->gry", E, Gam[:, si][:, :, yi])
    Nxx = np.zeros((m, m))
    rx = np.zeros(m)
    Nxx[:nc, :nc] = (lin.Bc * W) @ lin.Bc.T
    rx[:nc] = -(lin.Bc @ (W * lin.w))
    if nsb:
        ss = np.zeros((S, nsb, nsb))
        np.add.at(ss, D.g_strip, np.einsum("gra,gab,gsb->grs", E, Gam[:, si][:, :, si], E))
        cs = np.zeros((S, nc, nsb))
        np.add.at(cs, D.g_strip, np.einsum("gca,gra->gcr", GB[:, :, si], E))
        rs = np.zeros((S, nsb))
        np.add.at(rs, D.g_strip, -np.einsum("gra,ga->gr", E, gam[:, si]))
        for k in range(S):
            sl = slice(nc + k * nsb, nc + (k + 1) * nsb)
            Nxx[sl, sl] = ss[k]
            Nxx[:nc, sl] = cs[k]
            Nxx[sl, :nc] = cs[k].T
            rx[sl] = rs[k]
        if D.off_sigma is not None:                                # trajectory accuracy: priors
            wo = np.tile(1.0 / D.off_sigma ** 2, S)
            Nxx[nc:, nc:] += np.diag(wo)
            rx[nc:] -= wo * st.off[:, list(D.ocomps)].ravel()
    # control planes
    has_unknowns = (D.kind != 2) & (np.bincount(D.plane[st.active], minlength=J) > 0)
    for j in np.flatnonzero(D.kind == 1):
        Gm, r0 = _control_rows(D, st, lin, j)
        wc = 1.0 / np.array([D.ctrl_sigma[j, 0], D.ctrl_sigma[j, 0], D.ctrl_sigma[j, 1]]) ** 2
        Nyy[j] += Gm.T @ (wc[:, None] * Gm)
        ry[j] -= Gm.T @ (wc * r0)
    off = ~has_unknowns
    Nyy[off] = np.eye(3)
    Nxy[off] = 0.0
    ry[off] = 0.0
    Ninv = np.linalg.inv(Nyy)
    Ninv[off] = 0.0
    K = Ninv @ Nxy.transpose(0, 2, 1)
    Nred = Nxx - np.tensordot(Nxy, K, axes=([0, 2], [0, 1]))
    Nry = np.einsum("jab,jb->ja", Ninv, ry)
    rred = rx - np.einsum("jma,ja->m", Nxy, Nry)
    return SimpleNamespace(Nred=Nred, rred=rred, Ninv=Ninv, K=K, Nry=Nry, Nxy=Nxy, m=m, nc=nc, na=na, nsb=nsb,
                           E=E, has_unknowns=has_unknowns, Nyy=Nyy)


def _control_rows(D, st, lin, j):
    """Pseudo-observations of weighted control plane j: rows G (3x3 over a, b, d') and value r0."""
    e1, e2 = lin.e1[j], lin.e2[j]
    c1, c2 = D.ctrl_e1[j], D.ctrl_e2[j]
    cj = st.c[j]
    Gm = np.array([[c1 @ e1, c1 @ e2, 0.0], [c2 @ e1, c2 @ e2, 0.0], [-(e1 @ cj), -(e2 @ cj), 1.0]])
    r0 = np.array([c1 @ st.n[j], c2 @ st.n[j], st.dp[j] - st.n[j] @ cj - D.d[j]])
    return Gm, r0


def _control_omega(D, st):
    om = 0.0
    live = np.bincount(D.plane[st.active], minlength=D.n_planes) > 0
    for j in np.flatnonzero((D.kind == 1) & live):
        r = np.array([D.ctrl_e1[j] @ st.n[j], D.ctrl_e2[j] @ st.n[j], st.dp[j] - st.n[j] @ st.c[j] - D.d[j]])
        om += float(np.sum(r ** 2 / np.array([D.ctrl_sigma[j, 0], D.ctrl_sigma[j, 0], D.ctrl_sigma[j, 1]]) ** 2))
    return om


# --- datum of the strip offsets --------------------------------------------------------
def _datum(D, st, extra):
    """Basis T_s (S*ns, r) of the strip-offset space left after the datum constraints, and notes."""
    from scipy.linalg import null_space
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    S, J, ns, npos = D.n_strips, D.n_planes, len(D.ocomps), len(D.comps)
    if ns == 0:
        return np.zeros((0, 0)), []
    if D.off_sigma is not None:            # weighted offsets: their priors are the datum
        return np.eye(S * ns), []
    act = st.active
    npts = np.bincount(D.gidx[act], minlength=D.n_groups)
    live = npts > 0
    tie = live & (D.kind[D.g_plane] == 0)
    graph = coo_matrix((np.ones(int(tie.sum())), (D.g_strip[tie], S + D.g_plane[tie])), shape=(S + J, S + J))
    _, label = connected_components(graph, directed=False)
    has = np.bincount(D.g_strip[live], minlength=S) > 0
    cols, notes = [], []
    for k in np.flatnonzero(~has):
        for a in range(ns):
            z = np.zeros(S * ns)
            z[k * ns + a] = 1.0
            cols.append(z)
        notes.append(f"{D.strip_names[k]}: no points on the planes; its offset is not estimated")
    ctrl = live & (D.kind[D.g_plane] != 0)
    for comp in np.unique(label[:S][has]):
        members = np.flatnonzero(has & (label[:S] == comp))
        M = np.zeros((npos, npos))
        for g in np.flatnonzero(ctrl & np.isin(D.g_strip, members)):
            nn = st.n[D.g_plane[g]][list(D.comps)]
            M += np.outer(nn, nn)
        lam, vec = np.linalg.eigh(M)
        for u in vec[:, lam < 0.01].T:
            z = np.zeros(S * ns)
            for k in members:
                z[k * ns:k * ns + npos] = u
            cols.append(z)
            names = ", ".join(D.strip_names[k] for k in members[:5]) + (" ..." if members.size > 5 else "")
            notes.append(f"strip offsets along {np.round(_embed(D.comps, u), 3).tolist()} of the strips "
                         f"connected through tie planes ({names}) constrained to a zero sum: no control plane fixes "
                         "that direction (the tie planes float)")
    cols += list(extra)
    if not cols:
        return np.eye(S * ns), notes
    return null_space(np.column_stack(cols).T), notes


def _embed(comps, u):
    out = np.zeros(3)
    out[list(comps)] = u
    return out


def _expand(nc, Ts):
    T = np.zeros((nc + Ts.shape[0], nc + Ts.shape[1]))
    T[:nc, :nc] = np.eye(nc)
    T[nc:, nc:] = Ts
    return T


def _add_priors(D, cal, st, N, r):
    for c, i in enumerate(cal):
        if D.mode[i] == "prior":
            w = 1.0 / D.prior_sigma[i] ** 2
            N[c, c] += w
            r[c] += w * (D.prior[i] - st.x[i])
