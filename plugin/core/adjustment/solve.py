"""The Gauss-Helmert adjustment of the calibration on tie planes (seed eq. 5-10): iterate,
estimate the variance components, snoop, assemble the result. The model, the solution and the
statistics: docs/ARCHITECTURE.md (Adjustment)."""

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from ..config import PARAMETERS
from ..errors import AdjustmentError
from ..progress import ensure
from . import vce
from .estimability import _estimability, mean_correction_vectors
from .linearize import _initial_state, _linearize, point_corrections
from .normals import _add_priors, _control_omega, _datum, _expand, _normals, offset_step, prior_matrix, prior_omega
from .prepare import _prepare, _unsort
from .problem import COMPONENT_NAMES, AdjustmentResult, AdjustOptions, Datum, _vector_sensor
from .statistics import _dof, _plane_reports, _statistics


@dataclass
class Iteration:
    """One Gauss-Helmert iteration: the linearisation, q_i = A_i C A_i^T, weights W, the
    ReducedNormals, Qxx (over x = (cal, trajectory); None when not computed this time), the
    condition residuals e = B d + w, the steps dx, dy and the largest step / sigma."""

    lin: object
    q: np.ndarray
    W: np.ndarray
    ne: object
    Qxx: np.ndarray | None
    e: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    rel: float
    N: np.ndarray
    T: np.ndarray | None


# --- the iteration -----------------------------------------------------------------------
def _omega(D, st, cal, apriori=False):
    """v^T P v: the points' (W e^2 of the last iteration; apriori: with every variance factor 1),
    the calibration priors, the trajectory priors and the weighted control planes."""
    act = st.active
    pv = st.pv[act] if st.pv is not None else np.zeros(0)
    om = float(np.sum(pv * st.point_scale()[act]) if apriori else np.sum(pv))
    for i in cal:
        if D.cal.mode[i] == "prior":
            om += ((st.x[i] - D.cal.prior[i]) / D.cal.prior_sigma[i]) ** 2
    k = st.group_weight(D)
    if k is not None:                  # the groups' offsets against their prior 0
        om += float(np.sum(k * st.u ** 2))
    return om + prior_omega(D, st) + _control_omega(D, st)


def _inverse(N):
    """(Cholesky factor, scaling, inverse or None) of a positive definite N, scaled to unit diagonal."""
    from scipy.linalg import LinAlgError, cho_factor

    dsc = np.diag(N).copy()
    if not np.all(dsc > 0) or not np.all(np.isfinite(N)):
        raise AdjustmentError("the reduced normal matrix has a zero or non-finite diagonal: a parameter does not "
                              "influence the conditions; see the estimability messages")
    dsc = 1.0 / np.sqrt(dsc)
    try:
        cf = cho_factor(N * np.outer(dsc, dsc), lower=False)
    except LinAlgError:
        raise AdjustmentError("the reduced normal matrix is singular: the planes do not determine the unknowns "
                              "(see the estimability messages)") from None
    return cf, dsc


def _full_inverse(cf, dsc):
    from scipy.linalg.lapack import dpotri

    inv, info = dpotri(cf[0], lower=0)
    if info != 0:
        raise AdjustmentError("the reduced normal matrix could not be inverted (LAPACK dpotri info "
                              f"{info}); see the estimability messages")
    inv = np.triu(inv) + np.triu(inv, 1).T
    return inv * np.outer(dsc, dsc)


def _iterate(D, st, cal, Ts, want_inverse, sx):
    """One Gauss-Helmert iteration: linearise at st, solve, update st. sx: the sigmas of x
    for the convergence test (None: from this iteration's inverse)."""
    from scipy.linalg import cho_solve

    lin = _linearize(D, st, cal)
    A = lin.A
    scale = st.point_scale()
    q = np.zeros(D.n)
    w = lin.f                          # becomes the misclosure w = f + u + A (l0 - l^)
    if st.u is not None:
        w += np.take(st.u, D.groups.of_point)
    tmp = np.empty(D.n)
    for k in range(8):
        np.multiply(A[k], A[k], out=tmp)
        tmp *= D.var[k]
        q += tmp
        np.multiply(A[k], st.v[k], out=tmp)
        w -= tmp
    q *= scale
    lin.w = w
    W = 1.0 / q
    W[~st.active] = 0.0
    ne = _normals(D, st, lin, cal, W)
    nc = ne.nc
    T = _expand(nc, Ts)
    N, r = ne.N, ne.r.copy()
    _add_priors(D, cal, st, N, r)
    if T is not None:
        N, r = T.T @ N @ T, T.T @ r
    Qxx = None
    if N.size:
        cf, dsc = _inverse(N)
        dt = cho_solve(cf, dsc * r) * dsc
        if want_inverse or sx is None:
            Qt = _full_inverse(cf, dsc)
            Qxx = Qt if T is None else T @ Qt @ T.T
            sx = np.sqrt(np.maximum(np.diag(Qxx), 0))
    else:
        dt = np.zeros(0)
    dx = dt if T is None else T @ dt
    dy = ne.plane_step(dx)
    # the condition residuals e = B d + w per point, then v = -Cvv A^T W e
    e = w + np.take(dy[:, 2], D.plane)
    if nc:
        e += dx[:nc] @ lin.Bc
    dcorr = point_corrections(D, dx[nc:])
    gn = st.n[D.groups.plane]
    for c in D.layout.components:
        if c < 3:
            np.multiply(np.take(gn[:, c], D.groups.of_point), dcorr[c], out=tmp)
        else:
            np.multiply(A[c], dcorr[c], out=tmp)
        e += tmp
    del dcorr
    np.multiply(lin.e1p, np.take(dy[:, 0], D.plane), out=tmp)
    e += tmp
    np.multiply(lin.e2p, np.take(dy[:, 1], D.plane), out=tmp)
    e += tmp
    du = offset_step(D, st, W, e)
    if du is not None:
        e += np.take(du, D.groups.of_point)
        st.u += du
    np.multiply(W, e, out=tmp)
    st.pv = tmp * e                         # v^T P v per point: v = -Cvv A^T W e gives W e^2
    tmp *= -scale
    np.multiply(A, tmp, out=st.v)
    st.v *= D.var[:, None]
    st.x[list(cal)] += dx[:nc]
    st.t += dx[nc:]
    nn = st.n + dy[:, :1] * lin.e1 + dy[:, 1:2] * lin.e2
    st.n = nn / np.linalg.norm(nn, axis=1)[:, None]
    st.dp = st.dp + dy[:, 2]
    if not (np.all(np.isfinite(st.x)) and np.all(np.isfinite(st.v)) and np.all(np.isfinite(st.t))):
        raise AdjustmentError("the adjustment diverged (non-finite corrections); check the start values and planes")
    relx = np.abs(dx) / np.where(sx > 0, sx, np.inf) if dx.size else np.zeros(0)
    sy = np.sqrt(np.maximum(np.einsum("jaa->ja", ne.Ninv), 0))
    rely = np.abs(dy) / np.where(sy > 0, sy, np.inf)
    rel = float(max(relx.max(initial=0.0), rely.max(initial=0.0)))
    return Iteration(lin=lin, q=q, W=W, ne=ne, Qxx=Qxx, e=e, dx=dx, dy=dy, rel=rel, N=N, T=T)


def _finish_inverse(it):
    """Qxx of the last iteration when it was not computed."""
    if it.Qxx is None and it.N.size:
        Qt = _full_inverse(*_inverse(it.N))
        it.Qxx = Qt if it.T is None else it.T @ Qt @ it.T.T
    elif it.Qxx is None:
        it.Qxx = np.zeros((0, 0))
    return it


#: an intermediate phase (before a variance-component update or a snooping round) stops when
#: every correction is below this many sigmas: its statistics do not need more
LOOSE_SIGMA = 0.05


def _run(D, st, cal, Ts, options, progress, history, rnd, label, loose, single=False):
    """Iterate to convergence (loose: to LOOSE_SIGMA; single: one step, from a converged state
    whose weights or points changed). Returns (last iteration with Qxx, iterations, converged)."""
    om_prev = None
    it = None
    tol = options.tolerance
    sx = None
    done = sum(1 for h in history if h["round"] == rnd)
    span = 1.0 / (options.max_rejection_rounds + 1 if options.snooping else 1)
    budget = max(1, options.max_iterations - done)       # max_iterations holds per round, over its phases
    for i in range(1, budget + 1):
        progress.check()
        it = None                      # free the previous iteration's arrays first
        t0 = time.perf_counter()
        it = _iterate(D, st, cal, Ts, want_inverse=i == 1, sx=sx)
        if it.Qxx is not None:
            sx = np.sqrt(np.maximum(np.diag(it.Qxx), 0))
        seconds = time.perf_counter() - t0
        om = _omega(D, st, cal)
        dof = _dof(D, st, cal, Ts)
        history.append({"round": rnd, "vce": label, "iteration": done + i, "max_correction_sigma": it.rel,
                        "sigma0": math.sqrt(om / dof) if dof > 0 else float("nan"), "vtpv": om,
                        "seconds": seconds})
        frac = min(0.98, (rnd + 1.0 - 0.7 ** (done + i)) * span)      # monotone over phases and rounds
        progress.update(frac, f"adjustment round {rnd}, iteration {done + i}: sigma0 {history[-1]['sigma0']:.4f}")
        if loose and (single or it.rel <= LOOSE_SIGMA):
            return _finish_inverse(it), i, True
        if om_prev is not None and it.rel <= math.sqrt(tol) and abs(om - om_prev) <= tol * max(om, 1.0):
            return _finish_inverse(it), i, True
        om_prev = om
    return _finish_inverse(it), budget, False


# --- adjust ----------------------------------------------------------------------------
def adjust(problem, options=None, progress=None):
    """Validate, check estimability, iterate the Gauss-Helmert adjustment, estimate the
    variance components, snoop for blunders and mismatching planes, and return an
    AdjustmentResult."""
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
    lead = len(warnings)       # what cannot be determined first, then what rests on the priors
    history = []
    rnd_max = options.max_rejection_rounds if options.snooping else 0
    vce_max = options.vce_max_iterations if options.variance_components else 0
    total_iter = 0
    converged_all = True
    rnd = 0
    n_vce = 0          # variance-component iterations in all (the history's labels)
    settling = 0       # in this snooping round: its rejections change what the factors settle to
    unsettled = False  # the last round's iterations ran out before the factors settled
    comps = []
    final = False
    while True:
        Ts, dnotes = _datum(D, st, extra)
        if _dof(D, st, cal, Ts) <= 0:
            raise AdjustmentError(f"{int(st.active.sum())} conditions do not give any redundancy for "
                                  f"{len(cal)} calibration parameters, the trajectory corrections and {D.n_planes} planes")
        it, n_it, conv = _run(D, st, cal, Ts, options, progress, history, rnd, n_vce, loose=not final,
                              single=bool(history))
        total_iter += n_it
        stats = _statistics(D, st, it, options)
        comps, f_pts, f_pri, f_u = vce.components(D, st, it, stats, options)
        if final or sum(1 for h in history if h["round"] == rnd) >= options.max_iterations:
            converged_all &= conv and final
            break
        settled = not vce_max or vce.converged(st, f_pts, f_pri, options.vce_tolerance, comps, f_u)
        if settling < vce_max and not settled:
            f_pri, st.prior_step = vce.accelerate(st.prior_factor, f_pri, st.prior_step, vce.PRIOR_FLOOR)
            f_u, st.u_step = vce.accelerate(st.u_factor, f_u, st.u_step, vce.OFFSET_FLOOR)
            st.point_factor, st.prior_factor, st.u_factor = f_pts, f_pri, f_u
            n_vce += 1
            settling += 1
            continue
        unsettled = not settled
        if rnd < rnd_max and _snoop(D, st, stats, options, rnd + 1):
            rnd += 1
            settling = 0
            continue
        final = True          # nothing changes any more: converge strictly from here
    if not converged_all:
        warnings.append(f"the adjustment did not converge within {options.max_iterations} iterations "
                        f"(last correction {history[-1]['max_correction_sigma']:.3g} sigma)")
    if options.snooping and rnd >= rnd_max and rnd_max > 0:
        left = int(np.sum(st.active & (np.abs(np.nan_to_num(stats.w)) > stats.crit)))
        if left:
            warnings.append(f"data snooping stopped after {rnd} rounds with {left} points still above the "
                            f"critical value {stats.crit:.2f}")
    if unsettled:
        warnings.append(f"the variance components did not settle within {vce_max} iterations; the sigmas may be "
                        "off by a few per cent")
    # --- estimates and statistics
    om = _omega(D, st, cal)
    dof = _dof(D, st, cal, Ts)
    sigma0 = math.sqrt(om / dof)
    # snooping truncates the w's at +-k: the kept points' expected sigma0^2 is c < 1
    k = stats.crit
    c_trunc = (1 - 2 * (k * norm.pdf(k) + norm.sf(k))) / (1 - options.alpha) if options.snooping and rnd_max else 1.0
    om_apriori = _omega_apriori(D, st, cal)
    sigma0_apriori = math.sqrt(om_apriori / dof)
    cdf = float(chi2.cdf(om_apriori / c_trunc, dof))
    p_chi = 2 * min(cdf, 1 - cdf)
    chi = {"statistic": om_apriori, "dof": dof, "truncation_factor": c_trunc, "p_value": p_chi,
           "alpha": options.alpha_global, "passed": bool(p_chi >= options.alpha_global),
           "interval": [float(c_trunc * chi2.ppf(options.alpha_global / 2, dof)),
                        float(c_trunc * chi2.ppf(1 - options.alpha_global / 2, dof))],
           "of": "the a priori sigmas (variance factors 1)", "variance_factor": sigma0_apriori ** 2}
    warnings += vce.messages(comps, sigma0_apriori, options) if options.variance_components else (
        [] if chi["passed"] or 0.8 <= sigma0 ** 2 <= 1.25 else
        [f"sigma0 = {sigma0:.3f}: the a priori sigmas do not match the data "
         + ("(too optimistic)" if sigma0 > 1 else "(too pessimistic)")])
    nc = len(cal)
    Qxx = it.Qxx
    names = [PARAMETERS[i] for i in cal]
    cov = sigma0 ** 2 * Qxx[:nc, :nc]
    sd = np.sqrt(np.diag(cov))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sd, sd) if nc else cov
    values = {n: float(st.x[i]) for n, i in zip(names, cal)}
    sigmas = {n: float(s) for n, s in zip(names, sd)}
    tcrit = float(tdist.isf(options.alpha_global / 2, dof))
    tests = {}
    for c, i in enumerate(cal):
        tt = (st.x[i] - D.cal.apriori[i]) / sd[c]
        tests[PARAMETERS[i]] = {"t": float(tt), "critical": tcrit, "significant": bool(abs(tt) > tcrit),
                                "correction": float(st.x[i] - D.cal.apriori[i])}
    # trajectory corrections
    lay = D.layout
    Qtt = Qxx[nc:, nc:]
    t_sd = sigma0 * np.sqrt(np.maximum(np.diag(Qtt), 0)) if lay.size else np.zeros(0)
    corrections = lay.corrections(st.t, t_sd)
    means = np.zeros((D.n_strips, 6))
    means_sd = np.zeros((D.n_strips, 6))
    for (s, ci), g in mean_correction_vectors(D, st.active).items():
        c = lay.components[ci]
        means[s, c] = g @ st.t
        means_sd[s, c] = sigma0 * math.sqrt(max(g @ Qtt @ g, 0.0))
    # planes: covariance of (a, b, d) = J (Ninv + K Q K^T) J^T with d = d' - n . c
    ne = it.ne
    from .statistics import _plane_local

    _, S_kqk = _plane_local(D, it)
    Qyy = ne.Ninv + S_kqk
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
    datum = _datum_report(D, st, it, Ts, sigma0)
    lin, loose_sigmas = None, None
    if "range_bias" in sigmas or (D.priors and any(n in sigmas for n, _ in _BORESIGHT)):
        lin = _linearize(D, st, cal)      # neither the priors' factors nor the planes' kinds enter it
        lin.w = lin.f
        loose_sigmas = _sigmas_of(D, _loose(st), cal, Ts, lin, it.W, sigma0) if D.priors else None
    rb_note, rb_warning, rb_data = _range_bias_note(D, st, cal, Ts, it, sigma0, sigmas, lin, loose_sigmas)
    bs_note = _boresight_note(D, st, sigmas, loose_sigmas)
    if rb_warning:
        warnings.insert(lead, rb_warning)
    rejected = ~st.active
    sensor = _vector_sensor(st.x, D.cal.mounting)
    res = AdjustmentResult(
        names=names, values=values, sigmas=sigmas,
        apriori={n: float(D.cal.apriori[i]) for i, n in enumerate(PARAMETERS)},
        sensor=sensor, fixed=fixed, trajectory_corrections=corrections,
        strip_offsets=means[:, :3].copy(), strip_offset_sigmas=means_sd[:, :3].copy(),
        strip_attitude_offsets=means[:, 3:].copy(), strip_attitude_offset_sigmas=means_sd[:, 3:].copy(),
        strip_offsets_weighted=D.weighted, trajectory_components=tuple(lay.components), sigma0=sigma0, dof=dof,
        chi2=chi, covariance=cov, correlation=corr, tests=tests, iterations=total_iter, converged=converged_all,
        history=history, plane_ids=list(D.planes.ids), plane_normals=st.n.copy(), plane_d=plane_d,
        plane_sigma_angle=sig_angle, plane_sigma_d=sig_d, residual=_unsort(D, it.e), w=_unsort(D, stats.w),
        redundancy=_unsort(D, stats.red), rejected=_unsort(D, rejected), rejection_round=_unsort(D, st.round),
        rejection_reason=_unsort(D, st.reason), point_id=_unsort(D, D.point_id),
        plane_tests=plane_tests, group_tests=group_tests, warnings=warnings, estimability=est,
        n_points=int(st.active.sum()), n_planes=int(np.sum(np.bincount(D.plane[st.active], minlength=D.n_planes) > 0)),
        n_rejected=int(rejected.sum()), rounds=rnd, strip_names=list(D.strip_names), point_plane=_unsort(D, D.plane),
        point_strip=_unsort(D, D.strip), variance_components=comps, sigma0_apriori_model=sigma0_apriori,
        datum=datum, range_bias_note=rb_note, range_bias_sigma_tie_planes=rb_data, boresight_note=bs_note,
        notes=est.messages + [n for n in dnotes + lay.notes if n not in est.messages])
    progress.update(1.0, f"adjustment done: sigma0 {sigma0:.3f}, {res.n_rejected} points rejected")
    return res


def _omega_apriori(D, st, cal):
    """v^T P v with the a priori weights (every variance factor 1)."""
    s = dataclasses.replace(st, prior_factor=np.ones_like(st.prior_factor), u_factor=np.ones_like(st.u_factor))
    return _omega(D, s, cal, apriori=True)


def _snoop(D, st, stats, options, rnd):
    """One rejection round. The hypothesis with the largest |w| wins (Baarda): either the
    (plane, strip) groups with |w| > max(critical, ratio * max group |w|), one per plane, or the
    points with |w| > max(critical, ratio * max point |w|). Returns the number rejected."""
    act = st.active
    Gr = D.groups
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
            best.setdefault(int(Gr.plane[g]), g)
        bad = np.zeros(Gr.n, dtype=bool)
        bad[list(best.values())] = True
        drop, code = act & bad[Gr.of_point], 2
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


# --- what the data cannot see -------------------------------------------------------------
_DIRECTIONS = ("shift east", "shift north", "shift up", "rotation about east", "rotation about north",
               "rotation about up")


def _datum_directions(D, st):
    """The six directions tie planes cannot see, as vectors over the trajectory parameters
    (None when the components cannot express one): a common shift, and a common rotation
    about the block centre (positions rotate about it, attitudes with it)."""
    from ..geo.rotations import rot_z

    lay = D.layout
    centre = np.mean(D.pos, axis=1)
    out = []
    for k in range(6):
        u = np.zeros(lay.size)
        ok = True
        for s, kn in enumerate(lay.knots):
            pos, att, rnl = lay.state[s]
            if k < 3:
                vals = np.zeros((kn.size, 6))
                vals[:, k] = 1.0
            else:
                axis = np.eye(3)[k - 3]
                vals = np.zeros((kn.size, 6))
                vals[:, :3] = np.cross(axis, pos - centre)
                for q in range(kn.size):
                    r, p, h = att[q]
                    w_n = rnl[q].T @ axis                       # the rotation vector in NED
                    ez, ey = np.array([0.0, 0, 1]), rot_z(h) @ np.array([0.0, 1, 0])
                    ex = rot_z(h) @ np.array([np.cos(p), 0.0, -np.sin(p)])
                    vals[q, 3:] = np.linalg.solve(np.column_stack([ex, ey, ez]), w_n)
            for c in range(6):
                if c in lay.components:
                    u[lay.comp_index(s, lay.components.index(c))] = vals[:, c]
                elif np.abs(vals[:, c]).max() > 1e-9:
                    ok = False
        out.append(u if ok and lay.size else None)
    return out


def _datum_report(D, st, it, Ts, sigma0):
    """Datum: for each invisible direction what fixes it (control, the trajectory priors or
    minimal constraints) and its sigma."""
    nc = it.ne.nc
    Qtt = it.Qxx[nc:, nc:]
    prior_info = prior_matrix(D, st) if D.priors else np.zeros((D.layout.size, D.layout.size))
    Ntt = it.ne.N[nc:, nc:]
    has_control = bool(np.any(D.planes.kind != 0))
    control = control_words(D)
    rows = []
    for name, u in zip(_DIRECTIONS, _datum_directions(D, st)):
        if u is None or not u.any():
            rows.append({"direction": name, "fixed_by": "not corrected (the trajectory's own)", "sigma": None})
            continue
        h = u / (u @ u)
        sigma = sigma0 * math.sqrt(max(h @ Qtt @ h, 0.0))
        data = float(u @ (Ntt - prior_info) @ u)
        if Ts is not None and np.linalg.norm(Ts.T @ u) < 1e-6 * np.linalg.norm(u):
            by = "minimal constraints (zero mean correction)"
        elif has_control and data > float(u @ prior_info @ u):
            by = control
        elif D.weighted:
            by = "trajectory priors (stays at the trajectory's own, zero mean correction)"
        else:
            by = control if has_control else "minimal constraints (zero mean correction)"
        unit = "m" if name.startswith("shift") else "deg"
        rows.append({"direction": name, "fixed_by": by,
                     "sigma": sigma if unit == "m" else math.degrees(sigma), "unit": unit})
    groups = {}
    for r in rows:
        groups.setdefault(r["fixed_by"], []).append(r["direction"])
    summary = ("Tie planes cannot see a common shift or rotation of all strips. " +
               "; ".join(f"{', '.join(v)}: {k}" for k, v in groups.items()) + ".")
    return Datum(directions=rows, summary=summary)


#: a parameter rests on the trajectory priors, not on the tie planes, when its sigma from the
#: planes alone (the priors ten times looser) is more than PRIOR_RELIANCE times its sigma:
#: the priors then carry more than 1 - 1/PRIOR_RELIANCE**2 (94 %) of what is known of it (the
#: bore-sight's note)
PRIOR_RELIANCE = 4.0
#: the range bias's warning comes earlier, at 89 % (3 times): the 8 x 20 M block of parallel
#: lines at one height had 3.8 and its range bias 3.7 sigma off; the accuracy flights with
#: cross lines and a higher line have 1.64-2.71
RANGE_BIAS_RELIANCE = 3.0


def range_bias_rests_on_priors(sigma_tie_planes, sigma):
    """True when a range bias of sigma (m) would be +-sigma_tie_planes (m) from the tie planes alone,
    more than RANGE_BIAS_RELIANCE times as uncertain."""
    return sigma_tie_planes is not None and bool(sigma) and sigma_tie_planes > RANGE_BIAS_RELIANCE * sigma


def _sigmas_of(D, st, cal, Ts, lin, W, sigma0):
    """{name: sigma} of the calibration parameters for the problem D at the state st (its priors
    and variance factors) from the linearisation ``lin`` at st and the weights W; None when the
    normal equations are singular."""
    ne = _normals(D, st, lin, cal, W)
    N, r = ne.N, np.zeros(ne.m)
    _add_priors(D, cal, st, N, r)
    T = _expand(len(cal), Ts)
    if T is not None:
        N = T.T @ N @ T
    try:
        Q = np.linalg.inv(N)
    except np.linalg.LinAlgError:
        return None
    return {PARAMETERS[i]: sigma0 * math.sqrt(max(Q[c, c], 0.0)) for c, i in enumerate(cal)}


def _sigma_of(D, st, cal, Ts, lin, W, sigma0, name):
    """sigma of calibration parameter ``name`` (see :func:`_sigmas_of`)."""
    got = _sigmas_of(D, st, cal, Ts, lin, W, sigma0)
    return None if got is None else got[name]


def _loose(st):
    """The state with the trajectory priors 100 times looser in variance: what the tie planes
    alone determine."""
    return dataclasses.replace(st, prior_factor=st.prior_factor * 100.0)


_BORESIGHT = (("boresight_roll", 3), ("boresight_pitch", 4), ("boresight_heading", 5))


def mean_attitude_sigmas(D, st):
    """{component: sigma (rad)} of the mean over all knots of each attitude correction under its
    prior (the trajectory's stated accuracy, with its variance factors): the error of the
    recorded attitude over the whole flight that a bore-sight absorbs."""
    out = {}
    for pb in D.priors:
        if pb.kind != 1:
            continue
        C = pb.covariance(st.prior_factor)
        for c in pb.components:
            w = (pb.of_entry == c) / max(int(np.count_nonzero(pb.of_entry == c)), 1)
            out[c] = math.sqrt(max(float(w @ C @ w), 0.0))
    return out


def _boresight_note(D, st, sigmas, loose_sigmas):
    """How far the bore-sight angles rest on the trajectory's attitude priors: a rotation of the
    body that lasts the whole flight moves the points as a bore-sight does, so the tie planes
    see only their sum; where the planes alone (the priors 100 times looser) determine an angle
    more than PRIOR_RELIANCE times less well, the note says so and gives the mean attitude
    error the trajectory's accuracy allows. None when no angle rests on them."""
    if not D.priors or not loose_sigmas:
        return None
    mean = mean_attitude_sigmas(D, st)
    held = [(name.split("_")[1], sigmas[name], loose_sigmas[name], mean[c]) for name, c in _BORESIGHT
            if sigmas.get(name) and loose_sigmas.get(name) and c in mean
            and loose_sigmas[name] > PRIOR_RELIANCE * sigmas[name]]
    if not held:
        return None
    deg = math.degrees
    return ("the bore-sight rests on the trajectory's attitude accuracy: "
            + ", ".join(f"{a} +-{deg(s):.4f} deg (the tie planes alone +-{deg(sa):.4f})" for a, s, sa, _ in held)
            + "; that accuracy allows a mean error of the recorded "
            + ", ".join(f"{a} of +-{deg(m):.4f} deg" for a, _, _, m in held)
            + " over the flight, which the tie planes cannot tell from a bore-sight (a rotation of the body held "
            "through the flight moves the points as one does): more lines flown over a longer time, or a trajectory "
            "of better attitude accuracy, bring the bore-sight closer")


def control_words(D):
    """What the control is called in the notes: "control planes", "control points" (surveyed
    points on flat ground, their surface's tilt not surveyed) or both."""
    points = D.planes.points
    if points.any():
        return "control points" if points.sum() == np.count_nonzero(D.planes.kind) else "control planes and points"
    return "control planes"


def _range_bias_note(D, st, cal, Ts, it, sigma0, sigmas, lin, loose_sigmas):
    """How well the range bias is determined (by the tie planes alone, ``loose_sigmas``, and with
    the trajectory priors), without control what one surveyed plane would bring; and a warning
    when it rests on the trajectory priors. ``lin``: the linearisation at st. Returns (note or
    None, warning or None, the tie planes' sigma or None)."""
    if "range_bias" not in sigmas:
        return None, None, None
    have = bool(np.any(D.planes.kind != 0))
    s_now = sigmas["range_bias"]
    s_data, warning = None, None
    loose = _loose(st) if D.priors else None
    if loose_sigmas:
        s_data = loose_sigmas.get("range_bias")
    planes = "the tie and control planes" if have else "the tie planes"
    alone = "" if s_data is None else f" ({planes} alone: {100 * s_data:.2f} cm; the rest from the trajectory priors)"
    if range_bias_rests_on_priors(s_data, s_now):
        warning = (f"range_bias rests on the trajectory priors, not on {planes}: the planes alone determine it "
                   f"to {100 * s_data:.2f} cm, the trajectory's priors bring it to {100 * s_now:.2f} cm, so its value "
                   "and sigma hold only if the trajectory is as accurate as those priors say (a range bias moves "
                   "the points much as the strips' height and roll errors do: lines flown side by side at one "
                   "height, for one, see it only as a tilt between neighbouring strips); add "
                   + ("" if have else "control planes, ")
                   + "a cross line or a line at another height, or hold it at a known value (estimate range_bias=fixed)")
    if have:
        return (f"{control_words(D)} fix the height datum: the range bias is determined to {100 * s_now:.2f} cm{alone}",
                warning, s_data)
    live = np.bincount(D.plane[st.active], minlength=D.n_planes)
    flat = np.flatnonzero((np.abs(st.n[:, 2]) > math.cos(math.radians(5.0))) & (live > 0))
    if flat.size == 0:
        return (f"without control planes the range bias is determined to {100 * s_now:.2f} cm{alone}; a surveyed "
                "flat plane (a sports ground, a flat roof) would fix the height datum", warning, s_data)
    j = int(flat[np.argmax(live[flat])])
    kind = D.planes.kind.copy()
    kind[j] = 1
    sig = D.planes.ctrl_sigma.copy()
    sig[j] = (math.radians(0.01), 0.02)
    point = D.planes.ctrl_point.copy()
    point[j] = st.c[j]                                   # surveyed where its points are
    Dh = dataclasses.replace(D, planes=dataclasses.replace(D.planes, kind=kind, ctrl_sigma=sig, ctrl_point=point))
    s_ctrl = _sigma_of(Dh, st, cal, Ts, lin, it.W, sigma0, "range_bias")
    if s_ctrl is None:
        return None, warning, s_data
    # where the priors carry it, what the surveyed plane brings shows without them
    s_ctrl_data = _sigma_of(Dh, loose, cal, Ts, lin, it.W, sigma0, "range_bias") if warning else None
    with_data = "" if s_ctrl_data is None else f" ({100 * s_ctrl_data:.2f} cm from the planes alone)"
    return (f"without control planes the range bias is determined to {100 * s_now:.2f} cm{alone}; one surveyed "
            f"plane of +-2 cm, e.g. plane {D.planes.ids[j]} ({int(live[j])} points), would bring it to "
            f"{100 * s_ctrl:.2f} cm{with_data} and fix the height datum", warning, s_data)


def component_names(lay):
    return [COMPONENT_NAMES[c] for c in lay.components]
