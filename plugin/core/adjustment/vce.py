"""Variance component estimation: a variance factor per observation group (the points of each
strip on tie planes and on control planes and points, the trajectory priors of position and
attitude, the offsets of the (plane, strip) groups), by Foerstner's iteration
f <- f * (v^T P v)_g / r_g, robust to blunders not yet snooped."""

import math

import numpy as np

from .linearize import vce_groups
from .normals import prior_precisions
from .problem import OFFSET_CLASSES, VarianceComponent
from .trajectory import PRIOR_PARTS

#: a group's points by what they lie on: tie planes; control planes, control points' surfaces or both
_ON = {(0, False, True): "on tie planes", (1, True, False): "on control planes",
       (1, False, True): "around control points", (1, True, True): "on control planes and around control points"}
_PRIOR_NAMES = tuple(f"trajectory {p} prior" for p in PRIOR_PARTS)
OFFSET_NAMES = tuple(f"offsets of the strips on {c}" for c in OFFSET_CLASSES)
#: the groups' offsets keep a factor above this (sigma x 0.1): below it the data see none
OFFSET_FLOOR = 0.01
_LIMITS = (1e-4, 1e4)
#: a trajectory prior's factor stays above this (sigma x 0.22): below it the data see no trajectory
#: error worth modelling, and the factor would only creep towards zero
PRIOR_FLOOR = 0.05


def truncation_factor(k):
    """E[w^2 | |w| < k] for a standard normal w: the expected v^T P v / r of kept points."""
    from scipy.stats import norm

    inside = 2 * norm.cdf(k) - 1
    return 1.0 - 2 * k * norm.pdf(k) / inside


def _prior_parts(D, st, it):
    """Per trajectory-prior part (PRIOR_PARTS): (n, Omega, redundancy) with the current factors:
    Omega = t^T P C_k P t and r = tr(C_k P) - tr(C_k P Q P), C_k the part's covariance with its
    factor (Foerstner's estimator for covariance components; one part: v^T P v and n - tr(P Q))."""
    nc = it.ne.nc
    K = len(PRIOR_PARTS)
    n, om, red = np.zeros(K, int), np.zeros(K), np.zeros(K)
    for pb, P in zip(D.priors, prior_precisions(D, st)[0]):
        idx = nc + pb.index
        Q = it.Qxx[np.ix_(idx, idx)]
        Pt = P @ st.t[pb.index]
        PQP = P @ Q @ P
        for part, C in enumerate(pb.parts):
            k = pb.factor_index(part)
            Ck = st.prior_factor[k] * C
            if not np.any(Ck):
                continue
            n[k] += idx.size
            om[k] += float(Pt @ Ck @ Pt)
            red[k] += float(np.sum(Ck * P) - np.sum(Ck * PQP))
    return [(int(n[k]), float(om[k]), float(red[k])) for k in range(K)]


def components(D, st, it, stats, options):
    """The VarianceComponents at the current solution and the factors the next iteration
    would take: (list, new point factors, new prior factors, new offset factors per class)."""
    _, keys = vce_groups(D)
    act = st.active & np.isfinite(stats.w)
    k = stats.crit
    kept = act & (np.abs(stats.w) <= k) if options.snooping else act
    c = truncation_factor(k) if options.snooping else 1.0
    p = 1.0 / it.q
    om = np.bincount(st.vce_group[kept], weights=(p * it.e ** 2)[kept], minlength=len(keys))
    red = np.bincount(st.vce_group[kept], weights=stats.red[kept], minlength=len(keys))
    n = np.bincount(st.vce_group[act], minlength=len(keys))
    at_points = np.bincount(st.vce_group, weights=D.planes.points[D.plane], minlength=len(keys))
    everyone = np.bincount(st.vce_group, minlength=len(keys))
    out, f_pts = [], st.point_factor.copy()
    for g, (s, kind) in enumerate(keys):
        ok = red[g] >= options.vce_min_redundancy
        if ok:
            f_pts[g] = float(np.clip(st.point_factor[g] * om[g] / (red[g] * c), *_LIMITS))
        on = _ON[kind, bool(kind) and at_points[g] < everyone[g], not kind or at_points[g] > 0]
        out.append(VarianceComponent(name=f"points of {D.strip_names[s]} {on}", kind="points",
                                     n=int(n[g]), redundancy=float(red[g]), factor=float(st.point_factor[g]),
                                     estimated=bool(ok or st.point_factor[g] != 1.0), strip=int(s)))
    f_pri = st.prior_factor.copy()
    if D.priors:
        for kind, (n_k, om_k, r_k) in enumerate(_prior_parts(D, st, it)):
            if n_k == 0:
                continue
            ok = r_k >= options.vce_min_redundancy
            if ok:
                f_pri[kind] = float(np.clip(st.prior_factor[kind] * om_k / r_k, PRIOR_FLOOR, _LIMITS[1]))
            out.append(VarianceComponent(name=_PRIOR_NAMES[kind], kind="trajectory prior", n=int(n_k),
                                         redundancy=float(r_k), factor=float(st.prior_factor[kind]),
                                         estimated=bool(ok or st.prior_factor[kind] != 1.0)))
    f_u = st.u_factor.copy()
    weight = st.group_weight(D)
    if weight is not None and stats.u_red is not None:
        for cls, name in enumerate(OFFSET_NAMES):
            live = (stats.n_act > 0) & (D.group_class == cls)
            if not live.any():
                continue
            om_u, r_u = float(np.sum(weight[live] * st.u[live] ** 2)), float(np.sum(stats.u_red[live]))
            ok = r_u >= options.vce_min_redundancy
            if ok:
                f_u[cls] = float(np.clip(st.u_factor[cls] * om_u / r_u, OFFSET_FLOOR, _LIMITS[1]))
            out.append(VarianceComponent(name=name, kind="plane offsets", n=int(live.sum()), redundancy=r_u,
                                         factor=float(st.u_factor[cls]), estimated=bool(ok or st.u_factor[cls] != 1.0)))
    return out, f_pts, f_pri, f_u


def accelerate(old, new, previous, floor):
    """Factors (old -> new, this step) with Aitken's extrapolation: Foerstner's step for the
    offsets and the trajectory priors shrinks by a steady ratio rho (0.7-0.8 on the simulator's
    flights: their variances share the residuals), so when this step goes the way the previous
    one did and is shorter, the rest of the way, step rho / (1 - rho) more (rho at most 0.75:
    4 steps), is taken at once (in the logarithm). Returns (the factors, this step for the next
    call)."""
    step = np.log(new / old)
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = np.where(previous != 0, step / np.where(previous != 0, previous, 1.0), 0.0)
    go = (rho > 0) & (rho < 1)
    out = np.where(go, step / (1.0 - np.minimum(rho, 0.75)), step)
    return np.clip(old * np.exp(out), floor, _LIMITS[1]), step


def converged(st, f_pts, f_pri, tol, comps=(), f_u=None):
    """True when no factor would change by more than tol (relative), or by more than a quarter
    of its own relative precision sqrt(2 / r) (the trajectory priors' and the offsets'
    redundancy can be small); f_u counts where the state has offsets."""
    if st.u is None:
        f_u = None
    red = {c.name: c.redundancy for c in comps if c.kind in ("trajectory prior", "plane offsets")}
    names = _PRIOR_NAMES + (OFFSET_NAMES if f_u is not None else ())
    lim = [tol] * len(f_pts) + [max(tol, 0.25 * np.sqrt(2.0 / max(red.get(n, 1e9), 1.0))) for n in names]
    new = np.r_[f_pts, f_pri, f_u if f_u is not None else []]
    old = np.r_[st.point_factor, st.prior_factor, st.u_factor if f_u is not None else []]
    rel = [abs(a / b - 1) for a, b in zip(new, old)]
    return all(r <= t for r, t in zip(rel, lim))


def disagreement(comps, alpha):
    """Per point group the two-sided F-test of its factor against the others' (their median,
    so that one deviant group does not make the rest look deviant; p_value set on the
    components); returns the groups that disagree with their ratio."""
    from scipy.stats import f as fdist

    pts = [c for c in comps if c.kind == "points" and c.estimated]
    bad = []
    if len(pts) < 2:
        return bad
    for c in pts:
        rest = [o for o in pts if o is not c]
        r_rest = sum(o.redundancy for o in rest)
        F = c.factor / float(np.median([o.factor for o in rest]))
        cdf = float(fdist.cdf(F, c.redundancy, r_rest))
        c.p_value = 2 * min(cdf, 1 - cdf)
        if c.p_value < alpha:
            bad.append((c, F))
    return bad


def _significant(c, alpha):
    """Whether a group's variance factor differs from 1 beyond what its redundancy r leaves to
    chance (r * factor against chi-square with r degrees of freedom, two-sided): a trajectory
    prior seen by a few strips (r ~ 5-10) has a factor that scatters by tens of percent."""
    from scipy.stats import chi2

    r = float(c.redundancy)
    if not r > 0:
        return False
    cdf = float(chi2.cdf(r * c.factor, r))
    return 2 * min(cdf, 1 - cdf) < alpha


def messages(comps, sigma0_apriori, options):
    """Warnings that matter: the a priori sigmas off by more than options.vce_warn, one group
    disagreeing with the rest, or a trajectory prior's factor off by more than that range (each
    significant as well as outside the range)."""
    lo, hi = options.vce_warn
    out = []
    f0 = sigma0_apriori ** 2
    if not lo <= f0 <= hi:
        out.append(f"the a priori sigmas are too {'optimistic' if f0 > 1 else 'pessimistic'}: the residuals say "
                   f"sigma0 = {sigma0_apriori:.2f} (variance factor {f0:.2f}, outside {lo:g}-{hi:g}); the variance "
                   "components rescale the observation groups, so the sigmas reported are the data's; to keep them "
                   f"from the set-up, multiply the range, scan-angle and trajectory-noise sigmas by about "
                   f"{math.sqrt(f0):.2f}")
    for c, F in disagreement(comps, options.alpha_global):
        if not lo <= F <= hi:
            out.append(f"{c.name}: variance factor {c.factor:.2f}, {F:.2f} times the other strips' (p = {c.p_value:.2g}): "
                       "this strip's points scatter differently (another scanner setting, a worse trajectory, "
                       "vegetation on the planes?); check it in the report's residual plots")
    for c in comps:
        if c.kind == "trajectory prior" and c.estimated and not lo <= c.factor <= hi \
                and _significant(c, options.alpha_global):
            what = "position" if "position" in c.name else "attitude"
            part = next(p for p in ("offset", "drift", "wander") if p in c.name)
            key = {"position": "sigmas.position_wander_m", "attitude": "sigmas.attitude_wander_deg"}[what] \
                if part == "wander" else {"position": "sigmas.position_m", "attitude": "sigmas.attitude_deg"}[what]
            if c.factor <= PRIOR_FLOOR * (1 + 1e-9):
                out.append(f"{c.name}: the data see less trajectory {what} {part} than {math.sqrt(PRIOR_FLOOR):.2f} "
                           f"times the configured sigma; the prior is held at that (variance factor {PRIOR_FLOOR:g}); "
                           f"set {key} lower for the next flights")
                continue
            out.append(f"{c.name}: the trajectory's {what} {part} is {math.sqrt(c.factor):.2f} times the configured "
                       f"sigma (variance factor {c.factor:.2f}); the corrections and every sigma use the data's value; "
                       f"set {key} accordingly for the next flights")
    return out
