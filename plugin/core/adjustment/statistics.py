"""Statistics after the adjustment: sigma0, redundancy, w-tests, plane and group tests."""

from types import SimpleNamespace

import numpy as np

from .problem import _finite_or_none


def _dof(D, st, cal, Ts):
    act = st.active
    live = np.bincount(D.plane[act], minlength=D.n_planes) > 0
    n_obs = int(act.sum()) + sum(D.mode[i] == "prior" for i in cal) + 3 * int(np.sum(live & (D.kind == 1)))
    if D.off_sigma is not None:
        n_obs += D.n_strips * len(D.ocomps)
    n_unk = len(cal) + Ts.shape[1] + 3 * int(np.sum(live & (D.kind != 2)))
    return n_obs - n_unk


# --- statistics ------------------------------------------------------------------------
def _point_columns(D, it):
    """The per-point columns z = (Bc, Sa, e1.(p - c), e2.(p - c), 1) of the group forms (None = 1)."""
    lin = it.lin
    return list(lin.Bc) + [lin.A[3 + c] for c in D.acomps] + [lin.e1p, lin.e2p, None]


def _group_forms(D, it):
    """Per (plane, strip) group g the matrix H_g with B_i Q B_k^T = z_i^T H_g z_k for two points of
    the group (z from _point_columns): Q the cofactor matrix of all unknowns, the plane blocks from
    the Schur elimination (Q_yy = Ninv + K Qxx K^T, Q_xy = -Qxx K^T)."""
    ne = it.ne
    nc, na, nsb, m = ne.nc, ne.na, ne.nsb, ne.m
    G = D.n_groups
    L = nc + na + 3
    M = np.zeros((G, m, L))                                # z -> (cal, strip offsets, plane) columns
    M[:, np.arange(nc), np.arange(nc)] = 1.0
    rows = nc + D.g_strip[:, None] * nsb + np.arange(nsb)
    Ms = np.zeros((G, nsb, L))
    Ms[:, :, nc:nc + na] = ne.E[:, :, :na]
    Ms[:, :, L - 1] = ne.E[:, :, na]
    M[np.arange(G)[:, None], rows] = Ms
    M[:, :, nc + na:] -= ne.K[D.g_plane].transpose(0, 2, 1)
    H = np.einsum("gml,mn,gnk->glk", M, it.Qxx, M, optimize=True)
    H[:, nc + na:, nc + na:] += ne.Ninv[D.g_plane]
    return H


def _point_quadratic(D, it, H):
    """h_i = B_i Q B_i^T per point, from the group forms."""
    z = _point_columns(D, it)
    h = np.zeros(D.n)
    for a in range(len(z)):
        for b in range(a, len(z)):
            term = np.take(H[:, a, b] * (1.0 if a == b else 2.0), D.gidx)
            if z[a] is not None:
                term *= z[a]
            if z[b] is not None:
                term *= z[b]
            h += term
    return h


def _group_quadratic(D, it, H, wt):
    """Per group: sum p, sum p e and c^T P B Q B^T P c (c the group's indicator) for weights wt."""
    def gs(x):
        return np.add.reduceat(x, D.g_start)

    zeta = np.array([gs(wt) if x is None else gs(wt * x) for x in _point_columns(D, it)])
    return zeta[-1], gs(wt * it.e), np.einsum("lg,glk,kg->g", zeta, H, zeta)


def _statistics(D, st, it, options):
    from scipy.stats import chi2, norm

    act = st.active
    H = _group_forms(D, it)
    h = _point_quadratic(D, it, H)
    p = 1.0 / it.q
    qee = np.where(act, it.q - h, it.q + h)
    red = np.where(act, 1.0 - p * h, np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(qee > 1e-6 * it.q, it.e / np.sqrt(np.maximum(qee, 0)), np.nan)
    crit = float(norm.isf(options.alpha / 2))
    crit_g = float(norm.isf(options.alpha_group / 2))
    # groups: the active part, or (wholly excluded groups) the prediction
    Sp, Pe, quad = _group_quadratic(D, it, H, p * act)
    n_act = np.add.reduceat(act.astype(np.int64), D.g_start)
    excl = (n_act == 0) & (D.g_count > 0)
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
    esum = np.bincount(D.gidx, weights=np.where(act | excl[D.gidx], it.e, 0.0), minlength=D.n_groups)
    ecnt = np.where(excl, D.g_count, n_act)
    with np.errstate(invalid="ignore", divide="ignore"):
        gmean = esum / ecnt
    # planes: variance factor from their active points
    J = D.n_planes
    r_sum = np.bincount(D.plane[act], weights=red[act], minlength=J)
    pe2 = np.bincount(D.plane[act], weights=(p * it.e ** 2)[act], minlength=J)
    with np.errstate(invalid="ignore", divide="ignore"):
        s2 = pe2 / r_sum
    pvar = np.where(r_sum > 0.5, chi2.sf(pe2, np.maximum(r_sum, 1e-9)), np.nan)
    return SimpleNamespace(h=h, w=w, red=red, crit=crit, crit_g=crit_g, wg=wg, shift=shift, sshift=sshift, gmean=gmean,
                           excl=excl, n_act=n_act, s2=s2, r_sum=r_sum, pvar=pvar)


def _plane_reports(D, st, stats, options, plane_d, sig_angle, sig_d):
    from scipy.stats import norm

    act = st.active
    crit = stats.crit_g
    groups = []
    per_plane = {j: [] for j in range(D.n_planes)}
    for g in range(D.n_groups):
        j, k = int(D.g_plane[g]), int(D.g_strip[g])
        wg = stats.wg[g]
        flagged = bool(np.isfinite(wg) and abs(wg) > crit)
        entry = {"plane_id": D.plane_ids[j], "strip": k, "strip_name": D.strip_names[k], "n": int(D.g_count[g]),
                 "n_used": int(stats.n_act[g]), "mean_residual_m": _finite_or_none(stats.gmean[g]),
                 "shift_m": _finite_or_none(stats.shift[g]), "shift_sigma_m": _finite_or_none(stats.sshift[g]),
                 "w": _finite_or_none(wg), "p_value": _finite_or_none(2 * norm.sf(abs(wg))) if np.isfinite(wg) else None,
                 "flagged": flagged, "excluded": bool(stats.excl[g])}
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
        kind = ("tie", "weighted control", "fixed control")[int(D.kind[j])]
        planes.append({"plane_id": D.plane_ids[j], "kind": kind, "normal": st.n[j].tolist(), "d": float(plane_d[j]),
                       "sigma_angle_deg": float(np.degrees(sig_angle[j])), "sigma_d_m": float(sig_d[j]),
                       "slope_deg": float(np.degrees(np.arccos(np.clip(st.n[j, 2], -1, 1)))),
                       "n_points": int(cnt[j]), "n_used": int(cnt_act[j]), "n_rejected_w": int(rej_w[j]),
                       "n_rejected_mismatch": int(rej_g[j]), "n_strips": len(gl),
                       "variance_factor": _finite_or_none(stats.s2[j]), "variance_p_value": _finite_or_none(pvar),
                       "max_abs_w_strip": _finite_or_none(max((abs(g["w"]) for g in gl if g["w"] is not None), default=float("nan"))),
                       "flagged": bool(reasons), "flag_reason": "; ".join(reasons) or None})
    return planes, groups
