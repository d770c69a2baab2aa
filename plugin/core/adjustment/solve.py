"""The Gauss-Helmert adjustment of the calibration on tie planes (seed eq. 5-10): iterate,
snoop, assemble the result. The model, the solution and the statistics: docs/ARCHITECTURE.md
(Adjustment)."""

import math
import time
from types import SimpleNamespace

import numpy as np

from ..config import PARAMETERS
from ..errors import AdjustmentError
from ..progress import ensure
from .estimability import _estimability
from .linearize import _initial_state, _linearize
from .normals import _add_priors, _control_omega, _datum, _expand, _normals
from .prepare import _prepare, _unsort
from .problem import _OFFSET_NAMES, AdjustmentResult, AdjustOptions, _vector_sensor
from .statistics import _dof, _plane_reports, _statistics


# --- the iteration -----------------------------------------------------------------------
def _omega(D, st, cal):
    act = st.active
    om = float(np.sum((st.v[:, act] ** 2) / D.var[:, None]))
    for i in cal:
        if D.mode[i] == "prior":
            om += ((st.x[i] - D.prior[i]) / D.prior_sigma[i]) ** 2
    if D.off_sigma is not None:
        om += float(np.sum((st.off[:, list(D.ocomps)] / D.off_sigma) ** 2))
    return om + _control_omega(D, st)


def _iterate(D, st, cal, Ts):
    """One Gauss-Helmert iteration: linearise at st, solve, update st. Returns the pieces."""
    from scipy.linalg import LinAlgError, cho_factor, cho_solve

    lin = _linearize(D, st, cal)
    A = lin.A
    q = np.zeros(D.n)
    w = lin.f                          # becomes the misclosure w = f + A (l0 - l^)
    tmp = np.empty(D.n)
    for k in range(8):
        np.multiply(A[k], A[k], out=tmp)
        tmp *= D.var[k]
        q += tmp
        np.multiply(A[k], st.v[k], out=tmp)
        w -= tmp
    lin.w = w
    W = 1.0 / q
    W[~st.active] = 0.0
    ne = _normals(D, st, lin, cal, W)
    nc, nsb = ne.nc, ne.nsb
    T = _expand(nc, Ts)
    N = T.T @ ne.Nred @ T
    r = T.T @ ne.rred
    _add_priors(D, cal, st, N, r)
    Qt = np.zeros_like(N)
    if N.size:
        dsc = np.diag(N).copy()
        if not np.all(dsc > 0) or not np.all(np.isfinite(N)):
            raise AdjustmentError("the reduced normal matrix has a zero or non-finite diagonal: a parameter does not "
                                  "influence the conditions; see the estimability messages")
        dsc = 1.0 / np.sqrt(dsc)
        try:
            cf = cho_factor(N * np.outer(dsc, dsc))
        except LinAlgError:
            raise AdjustmentError("the reduced normal matrix is singular: the planes do not determine the unknowns "
                                  "(see the estimability messages)") from None
        Qt = cho_solve(cf, np.eye(N.shape[0])) * np.outer(dsc, dsc)
    dt = Qt @ r
    dx = T @ dt
    Qxx = T @ Qt @ T.T
    dy = ne.Nry - ne.K @ dx
    # points: v = -Cvv A^T W (B d + w)
    dts = dx[nc:].reshape(D.n_strips, nsb)
    coef = np.einsum("gra,gr->ga", ne.E, dts[D.g_strip])        # per group, on (Sa, 1)
    dyg = dy[D.g_plane]
    e = np.take(coef[:, -1] + dyg[:, 2], D.gidx)                # e = B d + w
    e += lin.w
    if nc:
        e += dx[:nc] @ lin.Bc
    for a, c in enumerate(D.acomps):
        np.multiply(lin.A[3 + c], np.take(coef[:, a], D.gidx), out=tmp)
        e += tmp
    np.multiply(lin.e1p, np.take(dyg[:, 0], D.gidx), out=tmp)
    e += tmp
    np.multiply(lin.e2p, np.take(dyg[:, 1], D.gidx), out=tmp)
    e += tmp
    np.multiply(W, e, out=tmp)                              # k = W (B d + w); v = -Cvv A^T k
    tmp *= -1.0
    np.multiply(A, tmp, out=st.v)
    st.v *= D.var[:, None]
    st.x[list(cal)] += dx[:nc]
    st.off[:, list(D.ocomps)] += dts
    nn = st.n + dy[:, :1] * lin.e1 + dy[:, 1:2] * lin.e2
    st.n = nn / np.linalg.norm(nn, axis=1)[:, None]
    st.dp = st.dp + dy[:, 2]
    if not (np.all(np.isfinite(st.x)) and np.all(np.isfinite(st.v))):
        raise AdjustmentError("the adjustment diverged (non-finite corrections); check the start values and planes")
    Qyy_d = np.einsum("jam,mn,jan->ja", ne.K, Qxx, ne.K) + np.einsum("jaa->ja", ne.Ninv)
    sx = np.sqrt(np.maximum(np.diag(Qxx), 0))
    relx = np.abs(dx) / np.where(sx > 0, sx, np.inf)
    sy = np.sqrt(np.maximum(Qyy_d, 0))
    rely = np.abs(dy) / np.where(sy > 0, sy, np.inf)
    rel = float(max(relx.max(initial=0.0), rely.max(initial=0.0)))
    return SimpleNamespace(lin=lin, q=q, W=W, ne=ne, Qxx=Qxx, e=e, dx=dx, dy=dy, rel=rel, T=T)


def _run(D, st, cal, Ts, options, progress, history, rnd, frac):
    """Iterate to convergence. Returns (last iteration, iterations, converged)."""
    om_prev = None
    it = None
    tol = options.tolerance
    for i in range(1, options.max_iterations + 1):
        progress.check()
        it = None                      # free the previous iteration's arrays first
        t0 = time.perf_counter()
        it = _iterate(D, st, cal, Ts)
        seconds = time.perf_counter() - t0
        om = _omega(D, st, cal)
        dof = _dof(D, st, cal, Ts)
        history.append({"round": rnd, "iteration": i, "max_correction_sigma": it.rel,
                        "sigma0": math.sqrt(om / dof) if dof > 0 else float("nan"), "vtpv": om,
                        "seconds": seconds})
        progress.update(frac(i), f"adjustment round {rnd}, iteration {i}: sigma0 {history[-1]['sigma0']:.4f}")
        if om_prev is not None and it.rel <= math.sqrt(tol) and abs(om - om_prev) <= tol * max(om, 1.0):
            return it, i, True
        om_prev = om
    return it, options.max_iterations, False


# --- adjust ----------------------------------------------------------------------------
def adjust(problem, options=None, progress=None):
    """Validate, check estimability, iterate the Gauss-Helmert adjustment, snoop for blunders
    and mismatching planes, and return an AdjustmentResult."""
    from scipy.stats import chi2, norm
    from scipy.stats import t as tdist

    options = options or AdjustOptions()
    progress = ensure(progress)
    D = _prepare(problem, options)
    st = _initial_state(D)
    progress.update(0.0, "adjustment: estimability")
    est, extra = _estimability(D, st, options)
    warnings = []
    cal = tuple(PARAMETERS.index(n) for n in est.estimable)
    fixed = dict(est.user_fixed)
    fixed.update(est.not_determinable)
    for name, why in est.not_determinable.items():
        if est.degeneracy is not None and name == "scan_angle_bias":
            continue   # the expected resolution of the roll / scan-angle degree of freedom: a note
        warnings.append(f"{name} {why}")
    history = []
    rnd_max = options.max_rejection_rounds if options.snooping else 0
    total_iter = 0
    converged_all = True
    rnd = 0
    while True:
        Ts, dnotes = _datum(D, st, extra)
        if _dof(D, st, cal, Ts) <= 0:
            raise AdjustmentError(f"{int(st.active.sum())} conditions do not give any redundancy for "
                                  f"{len(cal)} calibration parameters, the strip offsets and {D.n_planes} planes")
        span = 1.0 / (rnd_max + 1)

        def frac(i, rnd=rnd):
            return min(0.98, (rnd + min(i, options.max_iterations) / options.max_iterations) * span)

        it, n_it, conv = _run(D, st, cal, Ts, options, progress, history, rnd, frac)
        total_iter += n_it
        converged_all &= conv
        stats = _statistics(D, st, it, options)
        if rnd >= rnd_max:
            break
        rejected = _snoop(D, st, stats, options, rnd + 1)
        if not rejected:
            break
        rnd += 1
    if not converged_all:
        warnings.append(f"the adjustment did not converge within {options.max_iterations} iterations "
                        f"(last correction {history[-1]['max_correction_sigma']:.3g} sigma)")
    if options.snooping and rnd >= rnd_max and rnd_max > 0:
        left = int(np.sum(st.active & (np.abs(np.nan_to_num(stats.w)) > stats.crit)))
        if left:
            warnings.append(f"data snooping stopped after {rnd} rounds with {left} points still above the "
                            f"critical value {stats.crit:.2f}")
    # --- estimates and statistics
    om = _omega(D, st, cal)
    dof = _dof(D, st, cal, Ts)
    sigma0 = math.sqrt(om / dof)
    # snooping truncates the w's at +-k: the kept points' expected sigma0^2 is c < 1
    k = stats.crit
    c_trunc = (1 - 2 * (k * norm.pdf(k) + norm.sf(k))) / (1 - options.alpha) if options.snooping and rnd_max else 1.0
    cdf = float(chi2.cdf(om / c_trunc, dof))
    p_chi = 2 * min(cdf, 1 - cdf)
    chi = {"statistic": om, "dof": dof, "truncation_factor": c_trunc, "p_value": p_chi, "alpha": options.alpha_global,
           "passed": bool(p_chi >= options.alpha_global),
           "interval": [float(c_trunc * chi2.ppf(options.alpha_global / 2, dof)),
                        float(c_trunc * chi2.ppf(1 - options.alpha_global / 2, dof))]}
    if not chi["passed"]:
        warnings.append(f"sigma0 = {sigma0:.3f}: the chi-square test of sigma0^2 against 1 fails (p = {p_chi:.3g}); "
                        "the a priori sigmas do not match the data" + (" (too optimistic)" if sigma0 > 1 else " (too pessimistic)"))
    nc, nsb = len(cal), len(D.ocomps)
    Qxx = it.Qxx
    all_names = [PARAMETERS[i] for i in cal] + [f"{_OFFSET_NAMES[c]}[{k}]" for k in range(D.n_strips) for c in D.ocomps]
    keep = [i for i in range(len(all_names)) if i < nc or Qxx[i, i] > 1e-18 * max(1.0, np.abs(Qxx).max())]
    names = [all_names[i] for i in keep]
    Qk = Qxx[np.ix_(keep, keep)]
    cov = sigma0 ** 2 * Qk
    sd = np.sqrt(np.diag(cov))
    corr = cov / np.outer(sd, sd)
    xall = np.concatenate([st.x[list(cal)], st.off[:, list(D.ocomps)].ravel()])
    values = {n: float(xall[i]) for n, i in zip(names, keep)}
    sigmas = {n: float(s) for n, s in zip(names, sd)}
    tcrit = float(tdist.isf(options.alpha_global / 2, dof))
    tests = {}
    for c, i in enumerate(cal):
        tt = (st.x[i] - D.apriori[i]) / sd[c]
        tests[PARAMETERS[i]] = {"t": float(tt), "critical": tcrit, "significant": bool(abs(tt) > tcrit),
                                "correction": float(st.x[i] - D.apriori[i])}
    offs_sd = np.zeros((D.n_strips, 6))
    offs_sd[:, list(D.ocomps)] = (sigma0 * np.sqrt(np.maximum(np.diag(Qxx)[nc:], 0))).reshape(D.n_strips, nsb)
    # planes: covariance of (a, b, d) = J (Ninv + K Q K^T) J^T with d = d' - n . c
    ne = it.ne
    Qyy = ne.Ninv + np.einsum("jam,mn,jbn->jab", ne.K, Qxx, ne.K)
    e1, e2 = it.lin.e1, it.lin.e2
    Jd = np.stack([-np.einsum("jk,jk->j", e1, st.c), -np.einsum("jk,jk->j", e2, st.c), np.ones(D.n_planes)], axis=1)
    plane_d = st.dp - np.einsum("jk,jk->j", st.n, st.c)
    sig_angle = sigma0 * np.sqrt(np.maximum(Qyy[:, 0, 0] + Qyy[:, 1, 1], 0))
    sig_d = sigma0 * np.sqrt(np.maximum(np.einsum("ja,jab,jb->j", Jd, Qyy, Jd), 0))
    sig_angle[~ne.has_unknowns] = 0.0
    sig_d[~ne.has_unknowns] = 0.0
    plane_tests, group_tests = _plane_reports(D, st, stats, options, plane_d, sig_angle, sig_d)
    for pt_ in plane_tests:
        if pt_["flagged"]:
            warnings.append(f"plane {pt_['plane_id']}: {pt_['flag_reason']}")
    rejected = ~st.active
    red = stats.red
    sensor = _vector_sensor(st.x, D.mounting)
    res = AdjustmentResult(
        names=names, values=values, sigmas=sigmas, apriori={n: float(D.apriori[i]) for i, n in enumerate(PARAMETERS)},
        sensor=sensor, fixed=fixed, strip_offsets=st.off[:, :3].copy(), strip_offset_sigmas=offs_sd[:, :3],
        strip_attitude_offsets=st.off[:, 3:].copy(), strip_attitude_offset_sigmas=offs_sd[:, 3:],
        strip_offsets_weighted=D.off_sigma is not None, sigma0=sigma0, dof=dof,
        chi2=chi, covariance=cov, correlation=corr, tests=tests, iterations=total_iter, converged=converged_all,
        history=history, plane_ids=list(D.plane_ids), plane_normals=st.n.copy(), plane_d=plane_d,
        plane_sigma_angle=sig_angle, plane_sigma_d=sig_d, residual=_unsort(D, it.e), w=_unsort(D, stats.w),
        redundancy=_unsort(D, red), rejected=_unsort(D, rejected), rejection_round=_unsort(D, st.round),
        rejection_reason=_unsort(D, st.reason), point_id=_unsort(D, D.point_id),
        plane_tests=plane_tests, group_tests=group_tests, warnings=warnings, estimability=est,
        n_points=int(st.active.sum()), n_planes=int(np.sum(np.bincount(D.plane[st.active], minlength=D.n_planes) > 0)),
        n_rejected=int(rejected.sum()), rounds=rnd, strip_names=list(D.strip_names), point_plane=_unsort(D, D.plane),
        point_strip=_unsort(D, D.strip), notes=est.messages + [n for n in dnotes if n not in est.messages])
    progress.update(1.0, f"adjustment done: sigma0 {sigma0:.3f}, {res.n_rejected} points rejected")
    return res


def _snoop(D, st, stats, options, rnd):
    """One rejection round. The hypothesis with the largest |w| wins (Baarda): either the
    (plane, strip) groups with |w| > max(critical, ratio * max group |w|), one per plane, or the
    points with |w| > max(critical, ratio * max point |w|). Returns the number rejected."""
    act = st.active
    crit, ratio = stats.crit, options.rejection_ratio
    aw = np.where(act, np.abs(np.nan_to_num(stats.w)), 0.0)
    gw = np.where((stats.n_act > 0) & ~stats.excl, np.abs(np.nan_to_num(stats.wg)), 0.0)
    wmax, gmax = aw.max(initial=0.0), gw.max(initial=0.0)
    if wmax <= crit and gmax <= stats.crit_g:
        return 0
    if gmax > max(wmax, stats.crit_g):
        cand = np.flatnonzero(gw > max(stats.crit_g, ratio * gmax))
        best = {}
        for g in cand[np.argsort(-gw[cand])]:
            best.setdefault(int(D.g_plane[g]), g)
        bad = np.zeros(D.n_groups, dtype=bool)
        bad[list(best.values())] = True
        drop, code = act & bad[D.gidx], 2
    else:
        drop, code = aw > max(crit, ratio * wmax), 1
    st.reason[drop], st.round[drop] = code, rnd
    count = int(drop.sum())
    act = act & ~drop
    counts = np.bincount(D.plane[act], minlength=D.n_planes)
    thin = (counts > 0) & (counts < options.min_plane_points)
    if thin.any():
        gone = act & thin[D.plane]
        st.reason[gone], st.round[gone] = 3, rnd
        act = act & ~gone
    st.active = act
    st.v[:, ~act] = 0.0
    return count
