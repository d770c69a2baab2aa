"""Statistics after the adjustment: sigma0, redundancy, w-tests, plane and group tests."""

from dataclasses import dataclass

import numpy as np

from .normals import column_layout, control_misfit, point_columns
from .problem import _finite_or_none

#: points per block of the per-point quadratic forms (memory: block x L^2 floats)
_BLOCK = 20000


@dataclass
class PointStatistics:
    """After a converged round: h_i = B_i Q B_i^T, w_i, r_i per point; per group the w-test of
    a common shift (wg, shift, its sigma, mean residual, excluded = no active point, n_act);
    per plane the variance factor s2 over its redundancy r_sum and its p-value; the critical
    values of points and groups."""

    h: np.ndarray
    w: np.ndarray
    red: np.ndarray
    crit: float
    crit_g: float
    wg: np.ndarray
    shift: np.ndarray
    sshift: np.ndarray
    gmean: np.ndarray
    excl: np.ndarray
    n_act: np.ndarray
    s2: np.ndarray
    r_sum: np.ndarray
    pvar: np.ndarray
    u_red: np.ndarray | None = None     # per group the redundancy of its offset's prior (None: no offsets)


def _dof(D, st, cal, Ts):
    act = st.active
    live = np.bincount(D.plane[act], minlength=D.n_planes) > 0
    ctrl = live & (D.planes.kind == 1)
    points = int(np.sum(ctrl & D.planes.points))               # a control point: its offset alone
    n_obs = int(act.sum()) + sum(D.cal.mode[i] == "prior" for i in cal) + 3 * int(np.sum(ctrl)) - 2 * points
    mt = D.layout.size
    if D.weighted:
        n_obs += mt
    n_traj = mt if Ts is None else Ts.shape[1]
    n_unk = len(cal) + n_traj + 3 * int(np.sum(live & (D.planes.kind != 2)))
    return n_obs - n_unk


# --- statistics ------------------------------------------------------------------------
def _plane_local(D, it):
    """Per plane RK = Q_loc K^T (J, l, 3) and S = K Q_loc K^T (J, 3, 3), Q_loc = Qxx over the
    plane's columns (chunked over planes: memory stays linear)."""
    from .normals import scatter

    ne = it.ne
    J, l = ne.cols.shape
    m = ne.m
    Qflat = np.zeros((m + 1, m + 1))
    Qflat[:m, :m] = it.Qxx
    Qflat = Qflat.ravel()
    RK = np.zeros((J, l, 3))
    S = np.empty((J, 3, 3))
    for planes, width, idx in scatter(D, ne.nc).plane_chunks(m):
        Q = Qflat[idx].reshape(planes.size, width, width)
        rk = Q @ ne.K[planes, :, :width].transpose(0, 2, 1)
        RK[planes, :width] = rk
        S[planes] = ne.K[planes, :, :width] @ rk
    return RK, S


def _group_forms(D, it):
    """Per (plane, strip, interval) group g the matrix H_g with B_i Q B_k^T = z_i^T H_g z_k for
    two points of the group (z = (Bc, point_columns)): Q the cofactor matrix of all unknowns,
    the plane blocks from the Schur elimination (Q_yy = Ninv + K Qxx K^T, Q_xy = -Qxx K^T)."""
    ne, Gr = it.ne, D.groups
    nc = ne.nc
    na, s_idx, y_idx = column_layout(D)
    nv = 2 * na + 4
    L = nc + nv
    nsb = Gr.rows.shape[1]
    G = Gr.n
    xg = np.concatenate([np.broadcast_to(np.arange(nc), (G, nc)), nc + Gr.rows], axis=1)   # global x of the group
    Mc = np.zeros((G, nc + nsb, L))
    Mc[:, np.arange(nc), np.arange(nc)] = 1.0
    if nsb:
        Mc[:, nc:, nc + np.array(s_idx)] = ne.E
    Qg = it.Qxx[xg[:, :, None], xg[:, None, :]]
    H = np.transpose(Mc, (0, 2, 1)) @ Qg @ Mc
    RK, S = _plane_local(D, it)
    jl = np.concatenate([np.broadcast_to(np.arange(nc), (G, nc)), nc + Gr.local], axis=1)      # local places
    Rg = RK[Gr.plane[:, None], jl]                                                          # (G, nx, 3)
    C = np.transpose(Mc, (0, 2, 1)) @ Rg                                                    # (G, L, 3)
    yz = nc + np.array(y_idx)
    H[:, :, yz] -= C
    H[:, yz, :] -= np.transpose(C, (0, 2, 1))
    H[:, yz[:, None], yz[None, :]] += S[Gr.plane] + ne.Ninv[Gr.plane]
    return H


def _with_offsets(D, st, it, H, s):
    """The group forms with each group's offset u (the point column "1" of the group): H +
    Q_uu e e^T + e Q_zu^T + Q_zu e^T, with Q_uu = c + c^2 s^T H s, Q_zu = -c H s, s = sum W z over
    the group (_group_sums of the active weights), c = 1 / (S + k); and per group the redundancy
    1 - k Q_uu of its prior."""
    k = st.group_weight(D)
    if k is None:
        return H, None
    _, s_idx, _ = column_layout(D)
    one = it.ne.nc + s_idx[-1]
    c = 1.0 / (s[:, one] + k)
    Hs = (H @ s[:, :, None])[:, :, 0]
    quu = c + c * c * np.einsum("gl,gl->g", s, Hs)
    qzu = -c[:, None] * Hs
    H = H.copy()
    H[:, :, one] += qzu
    H[:, one, :] += qzu
    H[:, one, one] += quu
    return H, 1.0 - k * quu


def _z_columns(D, it):
    return list(it.lin.Bc) + point_columns(D, it.lin)


def _point_quadratic(D, it, H):
    """h_i = B_i Q B_i^T per point, from the group forms (in blocks of points)."""
    z = _z_columns(D, it)
    h = np.empty(D.n)
    for a in range(0, D.n, _BLOCK):
        sl = slice(a, min(a + _BLOCK, D.n))
        Z = np.column_stack([np.ones(sl.stop - sl.start) if c is None else c[sl] for c in z])
        Hp = H[D.groups.of_point[sl]]
        h[sl] = np.sum(Z * (Hp @ Z[:, :, None])[:, :, 0], axis=1)
    return h


def _group_sums(D, it, wt):
    """(G, L): per group sum wt z over the columns z (_z_columns)."""
    start = D.groups.start
    return np.array([np.add.reduceat(wt if x is None else wt * x, start) for x in _z_columns(D, it)]).T


def _group_quadratic(D, it, H, wt, zeta=None):
    """Per group: sum p, sum p e and c^T P B Q B^T P c (c the group's indicator) for weights wt
    (zeta: their _group_sums when already made)."""
    start = D.groups.start
    zeta = _group_sums(D, it, wt) if zeta is None else zeta
    return np.add.reduceat(wt, start), np.add.reduceat(wt * it.e, start), np.einsum("gl,glk,gk->g", zeta, H, zeta)


def _statistics(D, st, it, options):
    from scipy.stats import chi2, norm

    act = st.active
    p = 1.0 / it.q
    zeta_act = _group_sums(D, it, p * act)      # the offsets' cofactors and the groups' tests share them
    H, u_red = _with_offsets(D, st, it, _group_forms(D, it), zeta_act)
    h = _point_quadratic(D, it, H)
    qee = np.where(act, it.q - h, it.q + h)
    red = np.where(act, 1.0 - p * h, np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(qee > 1e-6 * it.q, it.e / np.sqrt(np.maximum(qee, 0)), np.nan)
    crit = float(norm.isf(options.alpha / 2))
    crit_g = float(norm.isf(options.alpha_group / 2))
    # groups: the active part, or (wholly excluded groups) the prediction
    Sp, Pe, quad = _group_quadratic(D, it, H, p * act, zeta_act)
    Gr = D.groups
    n_act = np.add.reduceat(act.astype(np.int64), Gr.start)
    excl = (n_act == 0) & (Gr.count > 0)
    var = Sp - quad
    valid = var > 1e-6 * np.maximum(Sp, 1e-300)
    if excl.any():
        Sx, Px, qx = _group_quadratic(D, it, H, p * ~act)
        Sp, Pe = np.where(excl, Sx, Sp), np.where(excl, Px, Pe)
        var = np.where(excl, Sx + qx, var)
        valid = np.where(excl, Sx > 0, valid)
    with np.errstate(invalid="ignore", divide="ignore"):
        wg = np.where(valid, Pe / np.sqrt(np.where(valid, var, 1.0)), np.nan)
        shift = np.where(valid, np.where(excl, Pe / np.where(Sp > 0, Sp, 1), Pe / np.where(valid, var, 1.0)), np.nan)
        sshift = np.where(valid, np.where(excl, np.sqrt(np.abs(var)) / np.where(Sp > 0, Sp, 1),
                                          1 / np.sqrt(np.where(valid, var, 1.0))), np.nan)
    esum = np.bincount(Gr.of_point, weights=np.where(act | excl[Gr.of_point], it.e, 0.0), minlength=Gr.n)
    ecnt = np.where(excl, Gr.count, n_act)
    with np.errstate(invalid="ignore", divide="ignore"):
        gmean = esum / ecnt
    # planes: variance factor from their active points
    J = D.n_planes
    r_sum = np.bincount(D.plane[act], weights=red[act], minlength=J)
    pe2 = np.bincount(D.plane[act], weights=(p * it.e ** 2)[act], minlength=J)
    with np.errstate(invalid="ignore", divide="ignore"):
        s2 = pe2 / r_sum
    pvar = np.where(r_sum > 0.5, chi2.sf(pe2, np.maximum(r_sum, 1e-9)), np.nan)
    return PointStatistics(h=h, w=w, red=red, crit=crit, crit_g=crit_g, wg=wg, shift=shift, sshift=sshift,
                           gmean=gmean, excl=excl, n_act=n_act, s2=s2, r_sum=r_sum, pvar=pvar, u_red=u_red)


#: a weighted control plane further than this many of its own sigmas from the strips' plane
#: (offset where it was surveyed, or tilt) is flagged
CONTROL_SIGMAS = 4.0


def _control_check(D, st, j):
    """Weighted control plane j after the adjustment: the strips' plane's offset above it at
    its point (m), its tilt from it (deg), each also in the control's sigmas, and that point."""
    misfit = control_misfit(D, st, j)[0]
    sa, sd = D.planes.ctrl_sigma[j]
    out = {"offset_m": -float(misfit[2]), "offset_sigmas": -float(misfit[2]) / sd, "tilt_deg": None,
           "tilt_sigmas": None, "at": D.planes.ctrl_point[j].tolist(), "point": bool(D.planes.points[j])}
    if not out["point"]:                # a control point's surface has no surveyed tilt
        tilt = float(np.hypot(misfit[0], misfit[1]))
        out.update(tilt_deg=float(np.degrees(tilt)), tilt_sigmas=tilt / sa)
    return out


def _plane_reports(D, st, stats, options, plane_d, sig_angle, sig_d):
    from scipy.stats import norm

    act = st.active
    crit = stats.crit_g
    Gr = D.groups
    with np.errstate(invalid="ignore"):
        p_g = 2 * norm.sf(np.abs(stats.wg))
    # one row per (plane, strip): its groups (split only by a knot) summed, the interval with
    # the largest |w| speaking for its test (vectorised: thousands of rows)
    key = Gr.plane * D.n_strips + Gr.strip
    ukey, inv = np.unique(key, return_inverse=True)
    K = ukey.size
    aw = np.where(np.isfinite(stats.wg), np.abs(stats.wg), -1.0)
    order = np.lexsort((-aw, inv))
    first = np.flatnonzero(np.r_[True, inv[order][1:] != inv[order][:-1]])
    best = order[first]                                        # per row its group of largest |w|
    n_rows = np.bincount(inv, weights=Gr.count, minlength=K)
    used = np.bincount(inv, weights=stats.n_act, minlength=K)
    wgt = np.where(stats.excl, Gr.count, stats.n_act).astype(float)
    fin = np.isfinite(stats.gmean)
    num = np.bincount(inv, weights=np.where(fin, stats.gmean * wgt, 0.0), minlength=K)
    den = np.bincount(inv, weights=np.where(fin, wgt, 0.0), minlength=K)
    all_excl = np.bincount(inv, weights=stats.excl.astype(float), minlength=K) == np.bincount(inv, minlength=K)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_res = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)
    wg, shift, sshift, pv = (a[best].tolist() for a in (stats.wg, stats.shift, stats.sshift, p_g))
    mean_res, n_rows, used = mean_res.tolist(), n_rows.astype(int).tolist(), used.astype(int).tolist()
    groups = []
    per_plane = {j: [] for j in range(D.n_planes)}
    for r, kk in enumerate(ukey.tolist()):
        j, k = divmod(kk, D.n_strips)
        w = wg[r]
        ok = w == w and abs(w) != float("inf")
        entry = {"plane_id": D.planes.ids[j], "strip": k, "strip_name": D.strip_names[k], "n": n_rows[r],
                 "n_used": used[r], "mean_residual_m": _finite_or_none(mean_res[r]),
                 "shift_m": _finite_or_none(shift[r]), "shift_sigma_m": _finite_or_none(sshift[r]),
                 "w": w if ok else None, "p_value": _finite_or_none(pv[r]) if ok else None,
                 "flagged": bool(ok and abs(w) > crit), "excluded": bool(all_excl[r])}
        groups.append(entry)
        per_plane[j].append(entry)
    planes = []
    cnt = np.bincount(D.plane, minlength=D.n_planes)
    cnt_act = np.bincount(D.plane[act], minlength=D.n_planes)
    rej_w = np.bincount(D.plane[st.reason == 1], minlength=D.n_planes)
    rej_g = np.bincount(D.plane[st.reason == 2], minlength=D.n_planes)
    for j in range(D.n_planes):
        gl = per_plane[j]
        bad = [g for g in gl if g["flagged"]]
        pvar = stats.pvar[j]
        var_fail = bool(np.isfinite(pvar) and pvar < options.alpha_group)
        reasons = []
        if bad:
            worst = max(bad, key=lambda g: abs(g["w"]))
            reasons.append(f"does not match across strips: {worst['strip_name']}'s points are off by "
                           f"{worst['shift_m']:+.3f} m (w = {worst['w']:.1f}, critical {crit:.2f})"
                           + (", excluded" if worst["excluded"] else ""))
        if var_fail:
            reasons.append(f"residuals too large for the a priori sigmas (variance factor {stats.s2[j]:.2f}, p = {pvar:.2g})")
        if cnt_act[j] == 0:
            reasons.append("no points left")
        kind = ("tie", "weighted control", "fixed control")[int(D.planes.kind[j])]
        control = _control_check(D, st, j) if D.planes.kind[j] == 1 and cnt_act[j] else None
        own = f" {D.planes.ctrl_names[j]!r}" if D.planes.ctrl_names[j] else ""
        if control and control["point"] and abs(control["offset_sigmas"]) > CONTROL_SIGMAS:
            reasons.append(f"control point{own} off its survey: the strips' surface lies {100 * control['offset_m']:+.1f} cm "
                           f"({control['offset_sigmas']:+.1f} sigma) from it; check the survey (point id, "
                           "ellipsoidal height, the strips' CRS, flat open ground around it)")
        elif control and max(abs(control["offset_sigmas"]), control["tilt_sigmas"] or 0.0) > CONTROL_SIGMAS:
            reasons.append(f"control plane{own} off its survey: the strips' plane lies {100 * control['offset_m']:+.1f} cm "
                           f"({control['offset_sigmas']:+.1f} sigma) from it and is tilted "
                           f"{control['tilt_deg']:.4f} deg ({control['tilt_sigmas']:.1f} sigma); check the survey "
                           "(point ids, ellipsoidal heights, the strips' CRS)")
        planes.append({"plane_id": D.planes.ids[j], "kind": kind, "normal": st.n[j].tolist(), "d": float(plane_d[j]),
                       "sigma_angle_deg": float(np.degrees(sig_angle[j])), "sigma_d_m": float(sig_d[j]),
                       "slope_deg": float(np.degrees(np.arccos(np.clip(st.n[j, 2], -1, 1)))),
                       "n_points": int(cnt[j]), "n_used": int(cnt_act[j]), "n_rejected_w": int(rej_w[j]),
                       "n_rejected_mismatch": int(rej_g[j]), "n_strips": len(gl),
                       "variance_factor": _finite_or_none(stats.s2[j]), "variance_p_value": _finite_or_none(pvar),
                       "max_abs_w_strip": _finite_or_none(max((abs(g["w"]) for g in gl if g["w"] is not None), default=float("nan"))),
                       "flagged": bool(reasons), "flag_reason": "; ".join(reasons) or None,
                       "control": control})
    return planes, groups
