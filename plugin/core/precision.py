"""The seed's laboratory analysis (section 4.1, Table 1): range and scan-angle precision from
repeated measurements of fixed targets, and what follows for the calibration's a priori sigmas
(docs/ARCHITECTURE.md, Precision)."""

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .errors import ConfigError, GeometryError, InputError
from .io.observations import RawObservations
from .progress import ensure

SIGMA_MAD = 1.482602218505602        # sigma of a normal distribution / its median absolute deviation
TARGET_MODES = ("auto", "column", "cluster", "polygons")
TREND_ALPHA = 0.05                   # significance level of STD_R's dependence on range / intensity
RANGE_SPAN = 0.1                     # a trend against range needs ranges spanning 10 % of their mean
INTENSITY_SPAN_DECADES = 0.1         # and against intensity a span of 0.1 decade (26 %)
ANGLE_NEGLIGIBLE = 0.25              # scan-angle noise across the beam / range noise below this: negligible
_MIN_CELL = 3                        # samples in a (range, angle) cell of one noise sigma that count as dense
_REACH = 10.0                        # a sample between targets joins one within this many sigmas in range or angle


@dataclass
class PrecisionOptions:
    """How targets are found and judged (set-up keys ``precision.*``, docs/ARCHITECTURE.md).

    targets: auto (the target column when there is one, else clustering), column, cluster or
    polygons (the samples were labelled by polygons before). range_spec_m / angle_spec_deg: the
    instrument's specified precision (1 sigma; None: not stated). operating_range_m: the range at
    which the scan-angle noise is judged (None: the largest target range). outlier_alpha: the
    probability that a target of clean normal noise shows one false outlier. cluster_range_m /
    cluster_angle_deg: the clustering's cell (None: the noise estimated from consecutive samples)."""

    targets: str = "auto"
    range_spec_m: Optional[float] = 0.025
    angle_spec_deg: Optional[float] = None
    operating_range_m: Optional[float] = None
    outlier_alpha: float = 0.01
    min_samples: int = 30
    cluster_range_m: Optional[float] = None
    cluster_angle_deg: Optional[float] = None

    @classmethod
    def from_config(cls, section):
        keys = cls.__dataclass_fields__
        return cls(**{k: v for k, v in (section or {}).items() if k in keys})


# --- one target ----------------------------------------------------------------------------------
@dataclass
class Spread:
    """One quantity of one target (range in m or scan angle in degrees). ``n``, min, max, mean
    and std (ddof 1) without the target's outliers; ``median`` and ``sigma_mad`` of all its samples;
    ``std_all`` with the outliers; ``outliers``: samples beyond ``threshold`` from the median in this
    quantity; ``floor``: the std the file's coordinate resolution alone gives (LAS input)."""

    n: int
    min: float
    max: float
    mean: float
    std: float
    median: Optional[float] = None
    sigma_mad: Optional[float] = None
    std_all: Optional[float] = None
    outliers: Optional[int] = None
    threshold: Optional[float] = None
    floor: Optional[float] = None

    @property
    def std_error(self):
        """The standard error of ``std`` for normal noise: std / sqrt(2 (n - 1))."""
        return self.std / math.sqrt(2.0 * (self.n - 1)) if self.n > 1 and _finite(self.std) else None


@dataclass
class TargetSamples:
    """A target's samples for the report's plots (time order)."""

    time: np.ndarray
    range_m: np.ndarray
    angle_deg: np.ndarray
    outlier: np.ndarray


@dataclass
class TargetResult:
    """One target: ``n`` samples, ``outliers`` of them left out (in range or angle), the
    statistics of the others."""

    id: object
    n: int
    outliers: Optional[int]
    range: Optional[Spread]
    angle: Optional[Spread]
    intensity_mean: Optional[float] = None
    k: Optional[float] = None
    samples: Optional[TargetSamples] = field(default=None, repr=False)

    def json(self):
        r, a = self.range, self.angle
        g = lambda s, name: None if s is None else _clean(getattr(s, name))  # noqa: E731
        return {
            "id": self.id, "n": self.n,
            "range_min_m": g(r, "min"), "range_max_m": g(r, "max"), "range_mean_m": g(r, "mean"),
            "range_std_m": g(r, "std"),
            "angle_min_deg": g(a, "min"), "angle_max_deg": g(a, "max"), "angle_mean_deg": g(a, "mean"),
            "angle_std_deg": g(a, "std"),
            "outliers": self.outliers,
            "range_median_m": g(r, "median"), "range_sigma_mad_m": g(r, "sigma_mad"),
            "range_std_all_m": g(r, "std_all"), "range_outliers": g(r, "outliers"),
            "angle_median_deg": g(a, "median"), "angle_sigma_mad_deg": g(a, "sigma_mad"),
            "angle_std_all_deg": g(a, "std_all"), "angle_outliers": g(a, "outliers"),
            "range_resolution_std_m": g(r, "floor"), "angle_resolution_std_deg": g(a, "floor"),
            "intensity_mean": _clean(self.intensity_mean), "outlier_k": _clean(self.k),
        }


def _finite(v):
    return v is not None and isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(float(v))


def _clean(v):
    """JSON value: a float, an int or None (NaN and inf become None)."""
    if v is None:
        return None
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    v = float(v)
    return v if math.isfinite(v) else None


def _resolution(values):
    """The smallest step between distinct values (a quantised quantity's resolution; about 0
    for continuous values)."""
    u = np.unique(values)
    return float(np.diff(u).min()) if u.size > 1 else 0.0


def outlier_k(n, alpha):
    """The threshold in sigmas beyond which a sample is an outlier: a target of n samples of
    clean normal noise has a false one with probability ``alpha``."""
    from scipy.stats import norm

    return float(norm.isf(alpha / (2.0 * max(n, 1))))


def _bisect(f, lo, hi, target, iterations=80):
    """x in [lo, hi] with f(x) = target for a non-decreasing f."""
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        if f(mid) < target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def robust_centre_scale(values):
    """(median, sigma-MAD) of values. Quantised values (a resolution step that is not negligible
    against the MAD) are taken as spread evenly over their step, the median and MAD of grouped
    data: a scan angle rounded to 0.0001 deg does not round its sigma-MAD to a multiple of the step."""
    v = np.asarray(values, dtype=float)
    med = float(np.median(v))
    mad = float(np.median(np.abs(v - med)))
    step = _resolution(v)
    if step <= 0 or step < 1e-3 * mad:
        return med, SIGMA_MAD * mad
    u, c = np.unique(v, return_counts=True)
    edges = np.empty(2 * u.size)
    edges[0::2], edges[1::2] = u - step / 2, u + step / 2
    cum = np.cumsum(c) / v.size
    cdf = np.empty(2 * u.size)
    cdf[0::2], cdf[1::2] = np.r_[0.0, cum[:-1]], cum

    def big_f(x):
        return float(np.interp(x, edges, cdf))

    m = _bisect(big_f, edges[0], edges[-1], 0.5)
    reach = max(m - edges[0], edges[-1] - m)
    d = _bisect(lambda x: big_f(m + x) - big_f(m - x), 0.0, reach, 0.5)
    return m, SIGMA_MAD * d


def _outliers(v, k, centre, sigma_mad):
    """Samples beyond k sigmas of the centre: sigma-MAD first, then the standard deviation of the
    samples kept, until the set stops changing (the scale at least the values' resolution).
    Returns the mask and the final threshold."""
    floor = _resolution(v)
    thr = k * max(sigma_mad, floor)
    out = np.abs(v - centre) > thr
    for _ in range(10):
        kept = v[~out]
        if kept.size < 3:
            break
        thr = k * max(float(kept.std(ddof=1)), floor)
        new = np.abs(v - centre) > thr
        if np.array_equal(new, out):
            break
        out = new
    return out, thr


def target_result(tid, range_m, angle_deg, options, time=None, intensity=None, range_floor=None, angle_floor=None):
    """The statistics of one target's samples: outliers beyond k sigmas of the median (k from
    ``options.outlier_alpha`` and n; the sigma robust first, then that of the samples kept:
    :func:`_outliers`) left out of min/max/mean/std, in range or in angle alike."""
    r = np.asarray(range_m, dtype=float)
    a = np.asarray(angle_deg, dtype=float)
    n = r.size
    k = outlier_k(n, options.outlier_alpha)
    med_r, mad_r = robust_centre_scale(r)
    med_a, mad_a = robust_centre_scale(a)
    out_r, thr_r = _outliers(r, k, med_r, mad_r)
    out_a, thr_a = _outliers(a, k, med_a, mad_a)
    bad = out_r | out_a
    good = ~bad
    if np.count_nonzero(good) < 2:
        raise GeometryError(f"target {tid!r}: {np.count_nonzero(good)} of its {n} samples are not outliers; "
                            "a standard deviation needs at least 2")

    def spread(v, med, mad, out, thr, floor):
        g = v[good]
        return Spread(n=int(g.size), min=float(g.min()), max=float(g.max()), mean=float(g.mean()),
                      std=float(g.std(ddof=1)), median=med, sigma_mad=mad, std_all=float(v.std(ddof=1)),
                      outliers=int(np.count_nonzero(out)), threshold=float(thr),
                      floor=None if floor is None else float(np.median(floor)))

    order = np.argsort(time, kind="stable") if time is not None else np.arange(n)
    samples = TargetSamples(time=None if time is None else np.asarray(time, float)[order], range_m=r[order],
                            angle_deg=a[order], outlier=bad[order])
    inten = None
    if intensity is not None:
        iv = np.asarray(intensity, dtype=float)[good]
        iv = iv[np.isfinite(iv)]
        inten = float(iv.mean()) if iv.size else None
    return TargetResult(id=tid, n=int(n), outliers=int(np.count_nonzero(bad)),
                        range=spread(r, med_r, mad_r, out_r, thr_r, range_floor),
                        angle=spread(a, med_a, mad_a, out_a, thr_a, angle_floor),
                        intensity_mean=inten, k=k, samples=samples)


# --- targets -------------------------------------------------------------------------------------
def _noise_scale(v):
    """The noise of a quantity from consecutive samples (time order): sigma-MAD of the
    differences / sqrt 2; at least the values' resolution."""
    d = np.abs(np.diff(v))
    s = SIGMA_MAD * float(np.median(d)) / math.sqrt(2.0) if d.size else 0.0
    if s > 0:
        return s
    pos = d[d > 0]
    if pos.size:
        return float(pos.min())
    return max(float(np.abs(v).max()) * 1e-9, 1e-12) if v.size else 1.0


def cluster_targets(time, range_m, angle_deg, range_cell=None, angle_cell=None, min_samples=30):
    """Targets found as clusters in (range, scan angle): labels per sample (-1: none) numbered in
    the order of their median time, and notes.

    The plane is divided into cells of one noise sigma per axis (estimated from consecutive
    samples: the targets' samples follow one another, as with the seed's fixed mirror; or given);
    connected dense cells (3 samples or more) form a cluster, clusters of fewer than
    ``min_samples`` samples are dropped. A sample outside the dense cells (an outlier, a tail)
    joins the target of its neighbours in time when both are the same, else the nearer of them when
    within 10 sigmas in range or in angle; a short run inside another target's run joins it
    (:func:`_runs_in_time`)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    t = np.asarray(time, dtype=float)
    n = t.size
    order = np.argsort(t, kind="stable")
    r = np.asarray(range_m, dtype=float)[order]
    a = np.asarray(angle_deg, dtype=float)[order]
    sr = float(range_cell) if range_cell else _noise_scale(r)
    sa = float(angle_cell) if angle_cell else _noise_scale(a)
    notes = [f"clusters in cells of {sr:.4g} m in range and {sa:.3g} deg in scan angle"]
    ir = np.floor((r - r.min()) / sr).astype(np.int64)
    ia = np.floor((a - a.min()) / sa).astype(np.int64)
    width = int(ia.max()) + 3
    if float(ir.max()) * width > 2.0 ** 62:
        raise GeometryError(f"the samples span {np.ptp(r):.1f} m in range and {np.ptp(a):.3f} deg in scan angle, "
                            f"too many cells of {sr:.3g} m x {sa:.3g} deg to cluster: give the targets (a target "
                            "column or polygons) or larger cells (precision.cluster_range_m, cluster_angle_deg)")
    key = ir * width + ia + 1
    ukey, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    dense = np.flatnonzero(cnt >= _MIN_CELL)
    dk = ukey[dense]
    src, dst = [], []
    for dr in (-1, 0, 1):
        for da in (-1, 0, 1):
            if dr == 0 and da == 0:
                continue
            nb = dk + dr * width + da
            j = np.minimum(np.searchsorted(dk, nb), max(dk.size - 1, 0))
            hit = np.flatnonzero(dk[j] == nb) if dk.size else np.zeros(0, dtype=np.int64)
            src.append(hit)
            dst.append(j[hit])
    src = np.concatenate(src) if src else np.zeros(0, np.int64)
    dst = np.concatenate(dst) if dst else np.zeros(0, np.int64)
    graph = coo_matrix((np.ones(src.size), (src, dst)), shape=(dk.size, dk.size))
    ncomp, comp = connected_components(graph, directed=False)
    cell = np.full(ukey.size, -1, dtype=np.int64)
    cell[dense] = comp
    lab = cell[inv]
    counts = np.bincount(lab[lab >= 0], minlength=ncomp)
    small = counts < min_samples
    if small.any():
        dropped = int(counts[small].sum())
        if dropped:
            notes.append(f"{int(np.count_nonzero(small & (counts > 0)))} cluster(s) of fewer than {min_samples} "
                         f"samples ({dropped} samples) are no target")
        lab[(lab >= 0) & small[np.maximum(lab, 0)]] = -1
    lab = _join_neighbours(lab, r, a, sr, sa)
    lab = _runs_in_time(lab)
    # number the clusters by the median time of their samples
    present = np.unique(lab[lab >= 0])
    when = {int(c): float(np.median(np.flatnonzero(lab == c))) for c in present}
    renum = np.full(max(ncomp, 1), -1, dtype=np.int64)
    for new, old in enumerate(sorted(when, key=when.get)):
        renum[old] = new
    out = np.full(n, -1, dtype=np.int64)
    out[order] = np.where(lab >= 0, renum[np.maximum(lab, 0)], -1)
    return out, notes


RUN_FRACTION = 0.9                   # targets measured one after another: this share of neighbours agree
SHORT_RUN = 5                        # a run of at most this many samples inside another target's run


def _runs_in_time(lab):
    """When the targets were measured one after another (RUN_FRACTION of consecutive samples in one
    cluster), a short run of another cluster inside a target's run (an outlier that landed in a
    neighbouring target's cells: same scan angle, range off by the distance between the two) is
    that target's."""
    ok = lab >= 0
    pairs = ok[1:] & ok[:-1]
    if not pairs.any() or np.mean(lab[1:][pairs] == lab[:-1][pairs]) < RUN_FRACTION:
        return lab
    idx = np.flatnonzero(ok)
    seq = lab[idx]
    starts = np.r_[0, np.flatnonzero(np.diff(seq)) + 1]
    ends = np.r_[starts[1:], seq.size]
    length = ends - starts
    out = lab.copy()
    last = starts.size - 1
    for j in range(starts.size):
        if length[j] > SHORT_RUN or last == 0:
            continue
        before = seq[starts[j - 1]] if j > 0 else None
        after = seq[starts[j + 1]] if j < last else None
        if before is not None and before == after and length[j - 1] + length[j + 1] > SHORT_RUN:
            out[idx[starts[j]:ends[j]]] = before                 # inside one target's run
        elif j == 0 and length[1] > SHORT_RUN:
            out[idx[starts[j]:ends[j]]] = after                  # before the first target's run
        elif j == last and length[j - 1] > SHORT_RUN:
            out[idx[starts[j]:ends[j]]] = before                 # after the last one's
    return out


def _join_neighbours(lab, r, a, sr, sa):
    """Samples outside the dense cells joined to the target of their neighbours in time."""
    n = lab.size
    un = np.flatnonzero(lab < 0)
    if un.size == 0 or not (lab >= 0).any():
        return lab
    idx = np.arange(n)
    assigned = lab >= 0
    prev_i = np.maximum.accumulate(np.where(assigned, idx, -1))
    next_i = np.minimum.accumulate(np.where(assigned, idx, n)[::-1])[::-1]
    labels = np.unique(lab[assigned])
    centre = {int(c): (float(np.median(r[lab == c])), float(np.median(a[lab == c]))) for c in labels}
    out = lab.copy()
    for i in un:
        cand = []
        if prev_i[i] >= 0:
            cand.append(int(lab[prev_i[i]]))
        if next_i[i] < n:
            cand.append(int(lab[next_i[i]]))
        if not cand:
            continue
        if len(cand) == 2 and cand[0] == cand[1]:
            out[i] = cand[0]
            continue
        best, dist = None, np.inf
        for c in set(cand):
            cr, ca = centre[c]
            dr, da = abs(r[i] - cr) / sr, abs(a[i] - ca) / sa
            if min(dr, da) <= _REACH and math.hypot(dr, da) < dist:
                best, dist = c, math.hypot(dr, da)
        if best is not None:
            out[i] = best
    return out


def assign_targets(obs, options):
    """(labels per sample (-1: none), target ids, how, notes) for ``obs`` by ``options.targets``."""
    mode = options.targets
    if mode not in TARGET_MODES:
        raise ConfigError("precision.targets", f"{mode!r} is not one of {', '.join(TARGET_MODES)}")
    has_column = obs.target is not None and (obs.target >= 0).any()
    if mode in ("column", "polygons") and not has_column:
        if mode == "polygons":
            raise InputError("no sample lies inside the polygons (precision.polygons): draw them around the "
                             "targets' points, in a CRS the points' CRS can be transformed from")
        raise InputError(f"precision.targets is 'column' but {', '.join(obs.sources) or 'the input'} has no "
                         "target column: add a column 'target', or use 'cluster' to find the targets")
    if mode in ("column", "polygons") or (mode == "auto" and has_column):
        how = "polygons" if mode == "polygons" else "column"
        return obs.target, list(obs.target_ids), how, []
    labels, notes = cluster_targets(obs.time, obs.range_m, obs.scan_angle_deg, options.cluster_range_m,
                                    options.cluster_angle_deg, options.min_samples)
    k = int(labels.max()) + 1 if labels.size and labels.max() >= 0 else 0
    return labels, list(range(1, k + 1)), "cluster", notes


# --- the analysis --------------------------------------------------------------------------------
@dataclass
class Trend:
    """STD_R of the targets as a straight line of x (their mean range, or log10 of their mean
    intensity: echoes span decades): slope per unit of x, its standard error, t, p (two-sided) and
    whether it differs from 0 at TREND_ALPHA."""

    what: str
    n: int
    x: list
    y: list
    slope: float
    intercept: float
    slope_se: float
    t: float
    p: float
    significant: bool
    change: float            # slope * (x span): the change of STD_R from the lowest to the highest x
    ids: list = field(default_factory=list)
    #: when significant: the target without which it is not (a trend that rests on one target), and
    #: the t of the fit without it
    rests_on: object = None
    t_without: Optional[float] = None

    def json(self):
        return {"against": self.what, "n_targets": self.n, "slope": _clean(self.slope),
                "intercept": _clean(self.intercept), "slope_se": _clean(self.slope_se), "t": _clean(self.t),
                "p": _clean(self.p), "significant": bool(self.significant), "change_m": _clean(self.change),
                "x_min": _clean(min(self.x)), "x_max": _clean(max(self.x)), "rests_on_target": self.rests_on,
                "t_without_it": _clean(self.t_without)}


def _line_fit(x, y):
    """(slope, intercept, slope standard error, t, two-sided p) of the least-squares line."""
    from scipy.stats import t as t_dist

    n = x.size
    xm, ym = x.mean(), y.mean()
    sxx = float(((x - xm) ** 2).sum())
    slope = float(((x - xm) * (y - ym)).sum() / sxx)
    intercept = float(ym - slope * xm)
    sse = float(((y - intercept - slope * x) ** 2).sum())
    se = math.sqrt(sse / (n - 2) / sxx)
    if se == 0.0:
        return slope, intercept, se, (math.inf if slope else 0.0), (0.0 if slope else 1.0)
    tval = slope / se
    return slope, intercept, se, float(tval), float(2.0 * t_dist.sf(abs(tval), n - 2))


def _spread_ok(x, min_span):
    return x.size >= 3 and np.ptp(x) > max(min_span, 1e-6 * max(np.abs(x).max(), 1e-12))


def trend(what, x, y, ids=None, min_span=0.0):
    """The Trend of y on x over targets, or None when fewer than 3 targets or x spans no more than
    ``min_span``. A significant trend is refitted without each target in turn (4 targets or more):
    ``rests_on`` names one without which it is no longer significant."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    ids = list(ids) if ids is not None else list(range(1, x.size + 1))
    ok = np.isfinite(x) & np.isfinite(y)
    x, y, ids = x[ok], y[ok], [i for i, k in zip(ids, ok) if k]
    if not _spread_ok(x, min_span):
        return None
    slope, intercept, se, tval, p = _line_fit(x, y)
    out = Trend(what=what, n=int(x.size), x=x.tolist(), y=y.tolist(), slope=slope, intercept=intercept,
                slope_se=se, t=tval, p=p, significant=bool(p < TREND_ALPHA), change=slope * float(np.ptp(x)),
                ids=ids)
    if out.significant and x.size >= 4:
        worst = None
        for k in range(x.size):
            keep = np.arange(x.size) != k
            if not _spread_ok(x[keep], min_span):
                worst = (k, None, 1.0)        # the others span too little to show a trend at all
                break
            fit = _line_fit(x[keep], y[keep])
            if worst is None or fit[4] > worst[2]:
                worst = (k, fit[3], fit[4])
        if worst[2] >= TREND_ALPHA:
            out.rests_on, out.t_without = ids[worst[0]], worst[1]
    return out


@dataclass
class Conclusion:
    """What the precision means for the calibration, in words and as flags."""

    model_range_bias: Optional[bool]
    neglect_scan_angle_noise: Optional[bool]
    operating_range_m: Optional[float]
    angle_effect_m: Optional[float]          # the scan-angle noise across the beam at operating_range_m
    range_text: str
    angle_text: str
    trend_texts: list = field(default_factory=list)
    fragment_basis: str = "the mean STD_R over the targets"     # what sigmas.range_m of the fragment is
    range_sigma: Optional[float] = None                         # and its value

    def json(self):
        return {"model_range_bias": self.model_range_bias, "neglect_scan_angle_noise": self.neglect_scan_angle_noise,
                "operating_range_m": _clean(self.operating_range_m), "angle_effect_m": _clean(self.angle_effect_m),
                "range": self.range_text, "scan_angle": self.angle_text, "dependence": list(self.trend_texts),
                "range_sigma_is": self.fragment_basis}


@dataclass
class PrecisionResult:
    """The analysis: the targets, their means, the trends, the conclusion and the set-up fragment."""

    targets: list
    options: PrecisionOptions
    targets_from: str
    n_samples: int
    n_unassigned: int
    n_missing: int
    mean_range_std_m: Optional[float]
    mean_angle_std_deg: Optional[float]
    mean_range_sigma_mad_m: Optional[float]
    mean_angle_sigma_mad_deg: Optional[float]
    range_trend: Optional[Trend]
    intensity_trend: Optional[Trend]
    conclusion: Conclusion
    fragment: dict
    sources: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    notes: list = field(default_factory=list)

    @property
    def n_outliers(self):
        return sum(t.outliers or 0 for t in self.targets)

    def json(self):
        o = self.options
        spec_r = o.range_spec_m
        return {
            "targets": [t.json() for t in self.targets],
            "mean_range_std_m": _clean(self.mean_range_std_m),
            "mean_angle_std_deg": _clean(self.mean_angle_std_deg),
            "mean_range_sigma_mad_m": _clean(self.mean_range_sigma_mad_m),
            "mean_angle_sigma_mad_deg": _clean(self.mean_angle_sigma_mad_deg),
            "n_targets": len(self.targets), "n_samples": self.n_samples, "n_outliers": self.n_outliers,
            "n_unassigned": self.n_unassigned, "n_missing": self.n_missing, "targets_from": self.targets_from,
            "specification": {
                "range_std_m": _clean(spec_r), "angle_std_deg": _clean(o.angle_spec_deg),
                "range_within": None if spec_r is None or self.mean_range_std_m is None
                else bool(self.mean_range_std_m <= spec_r),
                "targets_outside_range_spec": None if spec_r is None
                else sum(1 for t in self.targets if t.range and t.range.std > spec_r),
                "angle_within": None if o.angle_spec_deg is None or self.mean_angle_std_deg is None
                else bool(self.mean_angle_std_deg <= o.angle_spec_deg),
            },
            "outlier_rule": {"alpha": o.outlier_alpha, "text": outlier_rule_text(o)},
            "trend_range": None if self.range_trend is None else self.range_trend.json(),
            "trend_intensity": None if self.intensity_trend is None else self.intensity_trend.json(),
            "conclusion": self.conclusion.json(),
            "setup_fragment": self.fragment,
            "inputs": list(self.sources), "warnings": list(self.warnings), "notes": list(self.notes),
        }


def outlier_rule_text(options):
    return (f"a sample is an outlier when its range or its scan angle lies more than k σMAD from its "
            f"target's median (k such that a target of clean normal noise shows a false outlier with probability "
            f"{options.outlier_alpha:g}: k = {outlier_k(1355, options.outlier_alpha):.2f} for 1,355 samples); "
            "outliers are left out of min, max, mean and std")


def analyse(obs, options=None, progress=None):
    """The precision analysis of raw observations: targets (by ``options.targets``), per target
    the statistics (:func:`target_result`), the means and trends, the conclusion and the set-up
    fragment. GeometryError when no target has ``options.min_samples`` samples."""
    progress = ensure(progress)
    options = options or PrecisionOptions()
    if not isinstance(obs, RawObservations):
        raise TypeError("analyse() takes RawObservations")
    labels, ids, how, notes = assign_targets(obs, options)
    progress.update(0.3, f"{len(ids)} targets ({how})")
    warnings = []
    targets = []
    for code, tid in enumerate(ids):
        m = np.flatnonzero(labels == code)
        if m.size < max(options.min_samples, 3):
            warnings.append(f"target {tid!r} has {m.size} samples{' with a return' if not m.size else ''}, fewer "
                            f"than precision.min_samples ({options.min_samples}): left out")
            continue
        pick = lambda v: None if v is None else v[m]  # noqa: E731
        targets.append(target_result(tid, obs.range_m[m], obs.scan_angle_deg[m], options, time=obs.time[m],
                                     intensity=pick(obs.intensity), range_floor=pick(obs.range_floor_m),
                                     angle_floor=pick(obs.angle_floor_deg)))
        progress.update(0.3 + 0.6 * (code + 1) / max(len(ids), 1), f"target {tid}")
        progress.check()
    if not targets:
        raise GeometryError(f"no target with {options.min_samples} samples or more in {', '.join(obs.sources)} "
                            f"({obs.n} samples, targets from the {how}): check the targets, or lower "
                            "precision.min_samples")
    n_unassigned = int(np.count_nonzero(labels < 0))
    if n_unassigned:
        warnings.append(f"{n_unassigned} of {obs.n} samples belong to no target (between targets, or in a "
                        "target left out)")
    warnings += _resolution_warnings(targets)
    if how == "cluster":
        warnings += _cluster_warnings(targets, options, notes)
    result = summarise(targets, options, how, n_samples=obs.n, n_unassigned=n_unassigned, n_missing=obs.n_missing,
                       sources=obs.sources, warnings=warnings, notes=list(obs.notes) + notes)
    progress.update(1.0, f"precision of {len(targets)} targets")
    return result


def _resolution_warnings(targets):
    out = []
    for what, unit, get in (("range", "m", lambda t: t.range), ("scan angle", "deg", lambda t: t.angle)):
        worst = max((t for t in targets if get(t).floor), key=lambda t: get(t).floor / max(get(t).std, 1e-30),
                    default=None)
        if worst is not None and get(worst).floor > 0.3 * get(worst).std:
            s = get(worst)
            out.append(f"target {worst.id!r}: the LAS coordinates' resolution alone gives a {what} std of "
                       f"{s.floor:.3g} {unit}, {100 * s.floor / max(s.std, 1e-30):.0f} % of the measured "
                       f"{s.std:.3g} {unit}: the {what} precision is partly the file's rounding (write the static "
                       "scan with a finer scale, e.g. 0.0001 m)")
    return out


def _cluster_warnings(targets, options, notes):
    """Clusters whose noise is far below the cell size may be several targets merged."""
    if options.cluster_range_m is None:
        return []
    out = []
    for t in targets:
        if t.range.sigma_mad and t.range.sigma_mad < 0.2 * options.cluster_range_m:
            out.append(f"target {t.id!r}: its range noise ({t.range.sigma_mad:.3g} m) is far below the cluster "
                       f"cell ({options.cluster_range_m:g} m): targets closer than the cell would be merged")
    return out


def _mean(values):
    v = [float(x) for x in values if _finite(x)]
    return float(np.mean(v)) if v else None


def summarise(targets, options, targets_from, n_samples=0, n_unassigned=0, n_missing=0, sources=(),
              warnings=(), notes=()):
    """The PrecisionResult of per-target results: means over targets, trends, conclusion, fragment."""
    mean_r = _mean(t.range.std for t in targets if t.range)
    mean_a = _mean(t.angle.std for t in targets if t.angle)
    mad_r = _mean(t.range.sigma_mad for t in targets if t.range)
    mad_a = _mean(t.angle.sigma_mad for t in targets if t.angle)
    with_r = [t for t in targets if t.range]
    ranges = [t.range.mean for t in with_r]
    rt = trend("range", ranges, [t.range.std for t in with_r], [t.id for t in with_r],
               min_span=RANGE_SPAN * float(np.mean(ranges)) if ranges else 0.0)
    with_i = [t for t in with_r if _finite(t.intensity_mean) and t.intensity_mean > 0]
    it = trend("intensity", [math.log10(t.intensity_mean) for t in with_i], [t.range.std for t in with_i],
               [t.id for t in with_i], min_span=INTENSITY_SPAN_DECADES)
    max_range = max((t.range.mean for t in with_r if _finite(t.range.mean)), default=None)
    conclusion = conclude(mean_r, mean_a, options, max_range, rt, it, n_targets=len(targets))
    fragment, frag_warn = setup_fragment(conclusion.range_sigma, mean_a)
    return PrecisionResult(targets=list(targets), options=options, targets_from=targets_from, n_samples=int(n_samples),
                           n_unassigned=int(n_unassigned), n_missing=int(n_missing), mean_range_std_m=mean_r,
                           mean_angle_std_deg=mean_a, mean_range_sigma_mad_m=mad_r, mean_angle_sigma_mad_deg=mad_a,
                           range_trend=rt, intensity_trend=it, conclusion=conclusion, fragment=fragment,
                           sources=list(sources), warnings=list(warnings) + frag_warn, notes=list(notes))


def _len(v):
    """A length in the unit that reads best: mm below 1 cm, else cm, else m."""
    if v is None:
        return "–"
    if abs(v) < 0.01:
        return f"{v * 1000:.1f} mm"
    if abs(v) < 1.0:
        return f"{v * 100:.1f} cm"
    return f"{v:.3f} m"


def _range_noise_at(rng, mean_r, range_trend):
    """The range noise at range rng: the line of a range trend that holds (significant, not resting
    on one target; at least its smallest STD_R), else the mean STD_R."""
    tr = range_trend
    if rng and tr is not None and tr.significant and tr.rests_on is None:
        return float(max(tr.intercept + tr.slope * rng, min(tr.y)))
    return mean_r


def conclude(mean_r, mean_a, options, max_range=None, range_trend=None, intensity_trend=None, n_targets=0):
    """The plain-language conclusion for the calibration (the seed's reasoning): a range precision
    outside the specification means range errors beyond those specified, so the range bias is
    modelled; a scan-angle noise whose effect across the beam at the operating range is below
    ANGLE_NEGLIGIBLE times the range noise (it adds less than 3 % to a point's error) is neglected."""
    spec = options.range_spec_m
    model = None
    carried, basis = mean_r, "the mean STD_R over the targets"
    if options.operating_range_m and mean_r is not None:
        at = _range_noise_at(options.operating_range_m, None, range_trend)
        if at is not None:           # a range trend that holds: the noise at the flight's range
            carried = at
            basis = f"STD_R at the operating range {options.operating_range_m:.0f} m (the range trend)"
    carry_text = f"{_len(carried)}" + ("" if carried == mean_r else f", {basis},")
    if mean_r is None:
        rtext = "No range statistics: the input gives no range precision."
    elif spec is None:
        rtext = (f"Range precision: mean STD_R {_len(mean_r)} over {n_targets} targets; no specification was stated "
                 "(precision.range_spec_m), so this test does not decide on the range bias.")
    elif mean_r > spec:
        model = True
        rtext = (f"The range precision (mean STD_R {_len(mean_r)} over {n_targets} targets) is outside the "
                 f"specification (1σ = {_len(spec)}): the range errors are larger than specified, so the calibration "
                 "models a range bias as a systematic error (estimate.range_bias free, the default) and takes "
                 f"{carry_text} as the range's a priori sigma.")
    else:
        model = False
        rtext = (f"The range precision (mean STD_R {_len(mean_r)} over {n_targets} targets) is within the "
                 f"specification (1σ = {_len(spec)}): no reason from this test to add a range bias. Repeated "
                 "measurements cannot show a constant bias; the calibration may still estimate one "
                 "(estimate.range_bias).")
    rng = options.operating_range_m or max_range
    neglect, effect = None, None
    if mean_a is None:
        atext = "No scan-angle statistics: the input gives no scan-angle precision."
    else:
        effect = math.radians(mean_a) * rng if rng else None
        noise = _range_noise_at(rng, mean_r, range_trend) if mean_r else spec
        which = "the operating range" if options.operating_range_m else "the largest target range"
        where = f"at {rng:.0f} m ({which})" if rng else ""
        spec_a = options.angle_spec_deg
        spec_ok = spec_a is None or mean_a <= spec_a
        spec_txt = "" if spec_a is None else (f", {'within' if spec_ok else 'outside'} the specified {spec_a:g}°")
        if effect is not None and noise:
            neglect = bool(effect <= ANGLE_NEGLIGIBLE * noise and spec_ok)
            if neglect:
                atext = (f"The scan angle is stable: mean STD_A {mean_a:.3g}°{spec_txt}, {_len(effect)} across the "
                         f"beam {where} against {_len(noise)} of range noise along it. Its random error can be "
                         "neglected, and the scan-angle offset stays fixed in the calibration "
                         "(estimate.scan_angle_bias fixed, the default).")
            else:
                atext = (f"The scan-angle noise is not negligible: mean STD_A {mean_a:.3g}°{spec_txt}, "
                         f"{_len(effect)} across the beam {where} against {_len(noise)} of range noise: keep its "
                         "sigma in the adjustment (carried by the set-up fragment) and consider estimating the "
                         "scan-angle offset.")
        else:
            atext = f"Scan-angle precision: mean STD_A {mean_a:.3g}°{spec_txt}."
    texts = []
    for tr, what in ((range_trend, "range"), (intensity_trend, "intensity")):
        if tr is None:
            continue
        if what == "range":
            span = f"{min(tr.x):.0f} m to {max(tr.x):.0f} m"
        else:
            span = f"intensity {10 ** min(tr.x):.0f} to {10 ** max(tr.x):.0f}"
        head = (f"STD_R {'grows' if tr.change > 0 else 'falls'} with {what}: {'+' if tr.change > 0 else '−'}"
                f"{_len(abs(tr.change))} from {span} ({tr.n} targets, t = {tr.t:.1f}, significant at "
                f"{100 * TREND_ALPHA:.0f} %)")
        if tr.significant and tr.rests_on is not None:
            without = ("the others span too little to show a trend" if tr.t_without is None
                       else f"t = {tr.t_without:.1f}, not significant")
            texts.append(f"{head}, but only with target {tr.rests_on}: without it {without}. One target decides, so "
                         f"the dependence on "
                         f"{'distance' if what == 'range' else 'signal strength'} is a hint, not a finding: "
                         "measure more targets over the span.")
        elif tr.significant:
            texts.append(f"{head}: the precision depends on {'distance' if what == 'range' else 'signal strength'}.")
        else:
            texts.append(f"No significant dependence of STD_R on {what} ({span}, {tr.n} targets: "
                         f"{'+' if tr.change >= 0 else '−'}{_len(abs(tr.change))}, t = {tr.t:.1f}).")
    return Conclusion(model_range_bias=model, neglect_scan_angle_noise=neglect, operating_range_m=rng,
                      angle_effect_m=effect, range_text=rtext, angle_text=atext, trend_texts=texts,
                      fragment_basis=basis, range_sigma=carried)


def _significant(v, digits=4):
    return float(f"{v:.{digits}g}")


def setup_fragment(mean_r, mean_a):
    """({"sigmas": {"range_m", "scan_angle_deg"}}, warnings): the means as the calibration's a
    priori sigmas (4 significant digits); a mean of 0 is not a sigma and is left out."""
    sig, warn = {}, []
    for key, v, what in (("range_m", mean_r, "range"), ("scan_angle_deg", mean_a, "scan-angle")):
        if v is None:
            continue
        if not v > 0:
            warn.append(f"the mean {what} std is 0 (the values do not vary at their resolution): no {what} sigma "
                        "carried into the set-up")
            continue
        sig[key] = _significant(v)
    return ({"sigmas": sig} if sig else {}), warn


def carry_into(setup, fragment):
    """A copy of the set-up dict ``setup`` with the fragment's sigmas in it (the other keys as they were)."""
    import copy

    out = copy.deepcopy(setup)
    for section, values in fragment.items():
        out.setdefault(section, {})
        out[section].update(values)
    return out


# --- a table of per-target results (the seed's Table 1) --------------------------------------------
def from_table(table, options=None):
    """The PrecisionResult of a per-target result table (:class:`~.io.observations.TargetTable`):
    the same means, trends, conclusion and fragment as from raw samples."""
    options = options or PrecisionOptions()
    c = table.columns
    nan = np.full(len(table.ids), np.nan)
    get = lambda name: c.get(name, nan)  # noqa: E731
    targets = []
    for i, tid in enumerate(table.ids):
        n = get("n")[i]
        n = int(n) if np.isfinite(n) else None

        def spread(prefix):
            std = get(f"{prefix}_std_{'m' if prefix == 'range' else 'deg'}")[i]
            if not np.isfinite(std):
                return None
            u = "m" if prefix == "range" else "deg"
            return Spread(n=n or 0, min=float(get(f"{prefix}_min_{u}")[i]), max=float(get(f"{prefix}_max_{u}")[i]),
                          mean=float(get(f"{prefix}_mean_{u}")[i]), std=float(std))

        out = get("outliers")[i]
        targets.append(TargetResult(id=tid, n=n, outliers=int(out) if np.isfinite(out) else None,
                                    range=spread("range"), angle=spread("angle"),
                                    intensity_mean=float(get("intensity_mean")[i])
                                    if np.isfinite(get("intensity_mean")[i]) else None))
    n_samples = sum(t.n or 0 for t in targets)
    return summarise(targets, options, "table", n_samples=n_samples, sources=[table.source],
                     notes=[f"{table.source}: per-target results as given (no samples: no robust statistics, no "
                            "outlier test)"])


# --- observations reconstructed from a LAS strip ---------------------------------------------------
def resolution_floor(obs, sensor, scales_m):
    """Per point the std of range (m) and scan angle (deg) that the LAS coordinates' rounding
    alone gives: scale / sqrt(12) per coordinate, projected on the ray and across it in the scan
    plane (``scales_m``: the x, y, z scales in metres; x and y taken as horizontal)."""
    from .geo.rotations import r_b2n

    m = np.flatnonzero(obs.valid)
    sx, sy, sz = (float(s) for s in scales_m)
    th = obs.theta[m] + sensor.scan_angle_bias
    rot = r_b2n(obs.roll[m], obs.pitch[m], obs.heading[m]) @ sensor.r_scanner_to_body()
    zero = np.zeros_like(th)
    ray = np.einsum("nij,nj->ni", rot, np.column_stack([zero, np.sin(th), np.cos(th)]))
    across = np.einsum("nij,nj->ni", rot, np.column_stack([zero, np.cos(th), -np.sin(th)]))
    h2 = 0.5 * (sx * sx + sy * sy)

    def var(e):
        return (h2 * (e[:, 0] ** 2 + e[:, 1] ** 2) + sz * sz * e[:, 2] ** 2) / 12.0

    rho = obs.rho[m] * (1.0 + sensor.range_scale) + sensor.range_bias
    return np.sqrt(var(ray)), np.degrees(np.sqrt(var(across)) / rho)


def from_reconstruction(obs_list, strips, sensor, scales_m, labels=None, label_ids=None):
    """RawObservations of reconstructed LAS strips (the points inside the trajectory): time
    (GPS week seconds), rho, theta in degrees, the strips' intensity, the resolution floors, and
    per point ``labels`` (e.g. from polygons: index into ``label_ids``, -1 none) when given."""
    from .io.observations import concat

    parts = []
    for k, (o, s) in enumerate(zip(obs_list, strips)):
        v = np.asarray(o.valid, dtype=bool)
        fr, fa = resolution_floor(o, sensor, scales_m[k])
        parts.append(RawObservations(
            time=o.time[v], range_m=o.rho[v], scan_angle_deg=np.degrees(o.theta[v]),
            intensity=None if s.intensity is None else np.asarray(s.intensity, dtype=float)[v],
            sources=[s.path], range_floor_m=fr, angle_floor_deg=fa,
            notes=[f"{s.name}: {int((~v).sum())} points outside the trajectory left out"] if (~v).any() else []))
    out = concat(parts)
    if labels is not None:
        out.target = np.concatenate([np.asarray(labels[k])[np.asarray(o.valid, bool)] for k, o in enumerate(obs_list)])
        out.target_ids = list(label_ids or [])
    return out
