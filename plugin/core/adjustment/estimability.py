"""Which parameters the planes can determine, at the start values (before iterating)."""

import math

import numpy as np

from ..config import PARAMETERS
from ..errors import AdjustmentError
from .linearize import _initial_state, _linearize
from .normals import _add_priors, _datum, _expand, _normals
from .prepare import _prepare
from .problem import _ANGLES, _FIX_PREFERENCE, _JSON, AdjustOptions, Estimability, _finite_or_none


# --- estimability ----------------------------------------------------------------------
def estimability(problem, options=None):
    """Which calibration parameters the data determine; see Estimability and the module docstring."""
    options = options or AdjustOptions()
    D = _prepare(problem, options)
    st = _initial_state(D)
    return _estimability(D, st, options)[0]


def _metres_scale(D, names):
    return np.array([D.rho_median if (n in _ANGLES or n == "range_scale") else 1.0 for n in names])


def _estimability(D, st, options):
    cand_idx = [i for i, m in enumerate(D.cal.mode) if m != "fixed"]
    cand = [PARAMETERS[i] for i in cand_idx]
    user_fixed = {}
    for i, m in enumerate(D.cal.mode):
        if m == "fixed":
            name = PARAMETERS[i]
            user_fixed[name] = (f"fixed by default at {_fmt(name, st.x[i])}"
                                if D.cal.by_default[i] else f"fixed by the user at {_fmt(name, st.x[i])}")
    lin = _linearize(D, st, tuple(cand_idx))
    q = np.einsum("kn,k->n", lin.A ** 2, D.var)
    lin.w = lin.f
    W = 1.0 / q
    ne = _normals(D, st, lin, tuple(cand_idx), W)
    lam_p = np.linalg.eigvalsh(ne.Nyy[ne.has_unknowns])
    bad = np.flatnonzero(ne.has_unknowns)[lam_p[:, 0] < 1e-12 * lam_p[:, 2]]
    if bad.size:
        raise AdjustmentError(f"plane {D.planes.ids[bad[0]]}: its points are (nearly) collinear, its orientation "
                              f"cannot be estimated ({bad.size} such planes); remove them")
    messages, extra = [], []
    Ts, notes = _datum(D, st, extra)
    messages += notes
    nc = len(cand_idx)
    lay = D.layout
    # free correction combinations the planes cannot see (cal known; metres at the median range):
    # constrain them to zero
    if Ts is not None and Ts.size:
        from scipy.linalg import eigh

        sd = np.zeros(lay.size)
        for ci, c in enumerate(lay.components):
            for s in range(D.n_strips):
                sd[lay.comp_index(s, ci)] = 1.0 if c < 3 else D.rho_median
        Bm = Ts.T @ (sd[:, None] ** 2 * Ts)
        lam, vec = eigh(Ts.T @ ne.N[nc:, nc:] @ Ts, Bm)
        weak = lam < max(1.0 / options.max_sigma_m ** 2, lam.max() / options.condition_limit)
        if weak.any():
            for u in vec[:, weak].T:
                extra.append(Ts @ (Bm @ u))
            messages.append(f"{int(weak.sum())} combination(s) of the free trajectory corrections are not determined "
                            f"by the planes (sigma above {options.max_sigma_m:g} m at the ground, e.g. horizontal "
                            "offsets over flat terrain or a rotation of the whole block); constrained to zero "
                            "(minimal constraints)")
            Ts, _ = _datum(D, st, extra)
    T = _expand(nc, Ts)
    N = ne.N.copy() if T is None else T.T @ ne.N @ T
    r = np.zeros(N.shape[0])
    _add_priors(D, cand_idx, st, N, r)
    A11, A12, A22 = N[:nc, :nc], N[:nc, nc:], N[nc:, nc:]
    Ncal = A11 - A12 @ np.linalg.solve(A22, A12.T) if A22.size else A11.copy()
    # 1. the roll / scan-angle offset degree of freedom
    not_det, degeneracy = {}, None
    # the scan-angle offset turns the beam about the scanner's x-axis, ex in the body frame:
    # R_s^b R_x(d) = R_ex(d) R_s^b, a bore-sight rotation about ex (its roll, pitch and heading
    # parts ex to first order): along the body's x-axis the roll alone, tilted also the others
    ex = D.cal.rsb[:, 0]
    sign = 1.0 if ex[0] > 0 else -1.0
    along_x = bool(np.linalg.norm(ex - sign * np.array([1.0, 0, 0])) < 1e-9)
    iw, ia = PARAMETERS.index("boresight_roll"), PARAMETERS.index("scan_angle_bias")
    carried = [(n, float(c)) for n, c in zip(("boresight_roll", "boresight_pitch", "boresight_heading"), ex)
               if ((n == "boresight_roll") if along_x else abs(c) > 1e-3)]
    exact = (bool(carried) and carried[0][0] == "boresight_roll"
             and all(D.cal.mode[PARAMETERS.index(n)] != "fixed" for n, _c in carried[1:]))
    if exact:
        mw, ma = D.cal.mode[iw], D.cal.mode[ia]
        if along_x:
            comb = "boresight_roll - scan_angle_bias" if sign > 0 else "boresight_roll + scan_angle_bias"
            text = ("R_x(omega) r_s(theta) = r_s(theta - omega) for this mounting: the bore-sight roll and the "
                    f"scan-angle offset are one degree of freedom; only {comb} is determined")
            who, verb = "the bore-sight roll", "absorbs"
        else:
            comb = " and ".join(f"{n} {'-' if c > 0 else '+'} {abs(c):.3f} scan_angle_bias" for n, c in carried)
            axis = ", ".join(f"{c:+.3f}" for c in ex)
            text = (f"R_s^b R_x(theta) = R_a(theta) R_s^b with a = ({axis}), the scanner's x-axis in the body frame "
                    "(the scanner is mounted tilted): the scan-angle offset turns the beam as a bore-sight rotation "
                    f"about it, one degree of freedom with the bore-sight; only {comb} are determined")
            who, verb = "the bore-sight " + " and ".join(n.split("_")[1] for n, _c in carried), "absorb"
        if mw == "free" and ma == "free":
            res = f"scan_angle_bias fixed at its a priori value, {who} {verb} it"
            not_det["scan_angle_bias"] = (f"not determinable: one degree of freedom with {who} "
                                          f"({text.split(':')[0]}); fixed at its a priori value "
                                          f"{_fmt('scan_angle_bias', st.x[ia])}, {who} {verb} it")
        elif mw != "fixed" and ma != "fixed":
            res = "both estimated: their separation rests on the prior, their sigmas reflect it"
        elif ma == "fixed" and mw != "fixed":
            how = "by default" if D.cal.by_default[ia] else "by the user"
            res = (f"scan_angle_bias is held ({how}): {who} {verb} the scan-angle offset"
                   + (f" and is the effective roll, {comb}" if along_x else f": effective values, {comb}"))
        elif mw == "fixed" and ma != "fixed":
            how = "by default" if D.cal.by_default[iw] else "by the user"
            res = f"boresight_roll is held ({how}): the scan-angle offset absorbs the roll"
        else:
            res = "both held by the set-up"
        degeneracy = {"parameters": [n for n, _c in carried] + ["scan_angle_bias"], "exact": True,
                      "determined": comb, "message": text, "resolution": res}
        messages.append(f"{text}; {res}")
    # 2. flat terrain
    live_planes = np.bincount(D.plane, minlength=D.n_planes) > 0
    slopes = np.arccos(np.clip(np.abs(st.n[live_planes, 2]), 0.0, 1.0))
    flat = bool(slopes.size and slopes.max() < options.flat_slope_limit)
    if flat:
        txt = (f"flat terrain: all {slopes.size} planes slope less than {math.degrees(options.flat_slope_limit):.1f} deg "
               f"(steepest {math.degrees(slopes.max()):.2f} deg); a bore-sight pitch or heading error moves the "
               "points along the surface, not off it; add sloped planes (roofs) from different directions")
        for name in ("boresight_pitch", "boresight_heading"):
            i = PARAMETERS.index(name)
            if D.cal.mode[i] == "free":
                not_det[name] = f"not determinable: {txt}; fixed at its a priori value {_fmt(name, st.x[i])}"
            elif D.cal.mode[i] == "prior":
                messages.append(f"{name}: {txt}; it rests on its prior")
        messages.append(txt)
    # 3. numerical rank, weak combinations, insensitive parameters
    scale = _metres_scale(D, cand)
    Nm = Ncal / np.outer(scale, scale)
    lam_all, vec_all = np.linalg.eigh(Nm) if nc else (np.zeros(0), np.zeros((0, 0)))
    keep = [k for k in range(nc) if cand[k] not in not_det]
    while keep:
        sub = Nm[np.ix_(keep, keep)]
        diag = np.diag(sub)
        dead = [keep[k] for k in np.flatnonzero(~(diag > 0) | ~np.isfinite(diag))]
        if dead:
            for k in dead:
                not_det[cand[k]] = "not determinable: the conditions do not depend on it for these data"
                keep.remove(k)
            continue
        lam, vec = np.linalg.eigh(sub)
        lmax = lam[-1]
        prior = np.array([D.cal.mode[cand_idx[k]] == "prior" for k in keep])
        fix = None
        for e in range(len(keep)):           # weakest first
            lmin, u = lam[e], vec[:, e]
            sig_m = 1.0 / math.sqrt(lmin) if lmin > 0 else math.inf
            singular = lmax / max(lmin, 1e-300) > options.condition_limit
            if not singular and sig_m <= options.max_sigma_m:
                break
            comp = ", ".join(f"{u[k]:+.2f} {cand[keep[k]]}" for k in np.argsort(-np.abs(u)) if abs(u[k]) > 0.1)
            if np.sum(u[prior] ** 2) >= 0.25:   # a combination the priors carry: estimated, sigma from them
                note = f"the combination {comp} rests on priors: sigma {sig_m:.3g} m at the ground"
                if note not in messages:
                    messages.append(note)
                continue
            choices = [k for k in range(len(keep)) if not prior[k] and abs(u[k]) >= 0.5 * np.abs(u).max()]
            k = min(choices, key=lambda c: _FIX_PREFERENCE.index(cand[keep[c]]))
            if singular:
                why = f"the normal matrix is (nearly) singular in the combination {comp}"
            else:
                why = (f"the data determine the combination {comp} only to {sig_m:.3g} m at the ground "
                       f"(limit {options.max_sigma_m:g} m)")
            fix = (k, why)
            break
        if fix is None:
            break
        k, why = fix
        name = cand[keep[k]]
        not_det[name] = f"not determinable: {why}; fixed at its a priori value {_fmt(name, st.x[cand_idx[keep[k]]])}"
        messages.append(f"{name}: {not_det[name]}")
        keep.pop(k)
    estimable = [cand[k] for k in keep]
    ce = [cand.index(n) for n in estimable]
    sel = ce + list(range(nc, N.shape[0]))
    Tsel = None if T is None else T[np.ix_(ce + list(range(nc, T.shape[0])), sel)]
    traj_corr = _trajectory_correlations(D, N[np.ix_(sel, sel)], Tsel, estimable, len(estimable))
    for name, rr in traj_corr.items():
        if abs(rr) > options.correlation_limit:
            axis = name.split("_")[1]
            constant = lay.spacing_s is None or all(k.size == 1 for k in lay.knots)
            what = ("constant per-strip attitude offsets are a per-strip bore-sight (a constant attitude error in the "
                    "body frame is one): " if constant else "")
            prior = "free: nothing separates them" if not D.weighted else "the trajectory attitude prior"
            messages.append(f"{what}{name} and the strips' mean {axis} correction are one effect for these data "
                            f"(correlation {rr:+.3f}); the bore-sight is separated from the trajectory's attitude "
                            f"error only through {prior}"
                            + ("; use time-varying corrections (trajectory_model.knot_spacing_s) or position "
                               "corrections only (strip_offsets xyz or z)" if constant else ""))
    sub = Ncal[np.ix_(keep, keep)]
    lam_e = np.linalg.eigvalsh(Nm[np.ix_(keep, keep)]) if keep else np.ones(1)
    Q = np.linalg.inv(sub) if keep else np.zeros((0, 0))
    sd = np.sqrt(np.diag(Q))
    corr = Q / np.outer(sd, sd) if keep else Q
    high = [(estimable[a], estimable[b], float(corr[a, b])) for a in range(len(keep)) for b in range(a + 1, len(keep))
            if abs(corr[a, b]) > options.correlation_limit]
    for a, b, rr in high:
        messages.append(f"high correlation {rr:+.3f} between {a} and {b}")
    order = np.argsort(lam_all)
    weak_dirs = [{"sigma_m": _finite_or_none(1 / math.sqrt(lam_all[k]) if lam_all[k] > 0 else math.inf),
                  "composition": {cand[c]: float(vec_all[c, k]) for c in range(nc) if abs(vec_all[c, k]) > 0.05}}
                 for k in order[:3]]
    cond = float(lam_all.max() / lam_all.min()) if nc and lam_all.min() > 0 else math.inf
    rank = int(np.sum(lam_all > lam_all.max() / options.condition_limit)) if nc else 0
    est = Estimability(candidates=cand, estimable=estimable, not_determinable=not_det, user_fixed=user_fixed,
                       degeneracy=degeneracy, eigenvalues=lam_all, eigenvectors=vec_all, condition=cond,
                       condition_estimable=float(lam_e.max() / lam_e.min()) if lam_e.min() > 0 else math.inf, rank=rank,
                       weak_directions=weak_dirs, predicted_sigmas=dict(zip(estimable, sd)), correlation=corr,
                       high_correlations=high, messages=messages, flat_terrain=flat, trajectory_correlations=traj_corr)
    return est, extra


def mean_correction_vectors(D, active=None):
    """Per strip and component position ci: g (mt,) with g . t the correction's mean over the
    strip's (active) points. Returns {(strip, ci): g}."""
    lay, Gr = D.layout, D.groups
    act = np.ones(D.n, bool) if active is None else active
    ia = np.take(lay.start[Gr.strip] + Gr.knot_a * lay.n_comp, Gr.of_point)
    ib = np.take(lay.start[Gr.strip] + Gr.knot_b * lay.n_comp, Gr.of_point)
    out = {}
    for s in range(D.n_strips):
        m = act & (D.strip == s)
        cnt = int(m.sum())
        for ci in range(lay.n_comp):
            g = np.zeros(lay.size)
            if cnt:
                g += np.bincount(ia[m] + ci, weights=1.0 - D.lam[m], minlength=lay.size)
                g += np.bincount(ib[m] + ci, weights=D.lam[m], minlength=lay.size)
                g /= cnt
            out[(s, ci)] = g
    return out


def _trajectory_correlations(D, N, T, cand, nc):
    """Correlation of each candidate bore-sight angle with the mean attitude correction of the
    same axis over all points (the one effect both are for a body-frame attitude error)."""
    lay = D.layout
    out = {}
    axes = {"boresight_roll": 3, "boresight_pitch": 4, "boresight_heading": 5}
    want = [(name, lay.components.index(c)) for name, c in axes.items() if name in cand and c in lay.components]
    if not want or N.shape[0] == nc:
        return out
    try:
        Q = np.linalg.inv(N)
    except np.linalg.LinAlgError:
        return out
    if T is not None:
        Q = T @ Q @ T.T
    vecs = mean_correction_vectors(D)
    for name, ci in want:
        g = sum(vecs[(s, ci)] for s in range(D.n_strips)) / D.n_strips
        c = cand.index(name)
        cov = Q[c, nc:] @ g
        var = g @ Q[nc:, nc:] @ g
        if var > 0 and Q[c, c] > 0:
            out[name] = float(cov / np.sqrt(var * Q[c, c]))
    return out


def _fmt(name, value):
    key, f = _JSON[name]
    unit = " deg" if key.endswith("_deg") else (" m" if key.endswith("_m") else "")
    return f"{value * f:.6g}{unit}"
