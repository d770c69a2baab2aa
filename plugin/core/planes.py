"""Tie planes: automatic extraction by region growing, matching across strips, control planes,
geometry check and the GeoPackage layer (seed section 3.3).

Extraction, per strip, only where another strip also has points (vectorised over points;
Python loops only over growth and merge rounds; strips run in parallel threads):

1. Local fits: the ``knn`` nearest neighbours (3-D, scipy cKDTree) of every point give a plane
   (normal = eigenvector of the smallest eigenvalue of the neighbourhood scatter). sigma_D,
   the standard deviation of a point's distance to a plane of normal n, comes by error
   propagation from the point accuracies: sigma_D^2 = n^T C_p n (z for flat planes, x/y more
   and more for steep ones). A point is *planar* when its local sigma0 <= ``seed_sigma_factor``
   * sigma_D and its normal is well determined (angular std < max_normal_angle_deg / 3).
2. Seeds: the most planar point of each ``seed_spacing_m`` cell. All seeds grow at once over
   the neighbour graph, one ring per round. A neighbour joins a region when its distance to
   the region's current plane passes |d| <= ``grow_k`` * sigma (sigma_D of the point and the
   plane's own uncertainty there) and, when its own normal is reliable, that normal is within
   ``max_normal_angle_deg`` of the plane's: this stops growth at ridges, so two roof faces are
   never glued. Each round updates the regions' moment sums (count, mean, scatter) sequentially:
   a sequential least-squares update of the plane.
3. Adjacent regions merge when coplanar (mutual best pairs, repeated): normals within
   ``merge_angle_deg`` and an F-test (``merge_alpha``) on the increase of the residual sum of
   squares of the joint fit. Failed regions leave, a second, finer seeding covers faces the
   first missed, all grow and merge again; boundary points move to the plane they fit best and
   outliers leave. A region whose points mostly fit an adjacent larger plane (a compromise
   plane along a shallow fold) gives its points to it. Curved regions (F-test on quadratic
   terms, RMS > ``max_curvature_factor`` * sigma_D: smooth terrain) lose the points where they
   leave the plane, or go. A plane is kept when sigma0 <= min(max_sigma_m,
   ``accept_sigma_factor`` * sigma_D averaged over its points), with >= ``min_points`` points
   and a width (minor in-plane extent, sqrt(12 lambda/n)) >= ``min_extent_m``.

Tie planes: extraction per strip, then matching. Uncorrected strips are offset by up to ~1 m
and tilted by ~0.3 deg; on the merged cloud one physical plane is two parallel layers that
the ~15 cm acceptance rejects (or glues into one thick plane). Per strip each layer is clean.
Planes of two strips match when their normals agree within ``match_angle_deg`` plus three
standard deviations of the two fitted normals, each passes within ``match_distance_m`` of the
other's centroid, and their footprints share at least ``match_min_overlap`` of the smaller
one's cells (``overlap_cell_m``, or 2.5 point spacings when the points are sparser). Matches
form tie planes (connected components; pieces of one strip in one component are joined when
they pass the merge test); each keeps only the points in the cells all its strips cover
(there they see the same surface), and only planes seen by 2+ strips are kept. The common
plane's normal comes from the pooled within-strip scatter, so the strips' offsets do not
tilt it; each strip keeps its points, fit and offset from it.

Planes are ``s1 x + s2 y + s3 z + s4 = 0`` in frame L with the normal up (docs/CONVENTIONS.md).
Fits are unweighted: the accuracy hardly varies over one face; the adjustment weighs points.
"""

import functools
import json
import os
from dataclasses import dataclass, field, fields

import numpy as np

from .errors import Cancelled, ConfigError, GeometryError, InputError, OutputError
from .progress import Progress, ensure
from .regions import attach_control, planes_from_regions  # noqa: F401  (part of this module's API)

# packed symmetric 3x3: xx, xy, xz, yy, yz, zz
_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))

SLOPE_CLASSES_DEG = (("flat", 0.0, 5.0), ("gentle", 5.0, 15.0), ("moderate", 15.0, 30.0),
                     ("steep", 30.0, 60.0), ("near-vertical", 60.0, 90.01))
FLAT_SLOPE_DEG = 5.0
FLAT_ONLY_WARNING = "flat ground only: pitch and heading bore-sight angles cannot be determined"


@dataclass
class PlaneParams:
    """Extraction and matching settings (metres; degrees at this boundary). See the module
    docstring for where each enters."""

    max_sigma_m: float = 0.15            # largest sigma0 of a plane ("most good surfaces < 15 cm")
    min_points: int = 30                 # per strip
    min_extent_m: float = 2.0            # minor in-plane width
    knn: int = 16                        # neighbours of a local fit (the point included)
    seed_sigma_factor: float = 1.5       # local fit planar when sigma0 <= factor * sigma_D
    accept_sigma_factor: float = 1.5     # plane kept when sigma0 <= factor * mean sigma_D
    grow_k: float = 3.0                  # growth test |distance| <= k * sigma
    max_normal_angle_deg: float = 6.0    # a point's own normal vs the plane's in growth
    seed_spacing_m: float = 4.0          # first seeding cell (the second uses half)
    merge_angle_deg: float = 5.0
    merge_alpha: float = 1e-3            # merge and curvature F-tests
    max_curvature_factor: float = 0.25   # curved when the quadratic part's RMS > factor * sigma_D
    max_points_per_plane_strip: int = 400   # the adjustment's sample (Plane.sample)
    match_angle_deg: float = 1.0         # strips' tilt difference allowed (plus 3 sigma of the fits)
    match_distance_m: float = 1.5        # strips' offset allowed
    match_min_overlap: float = 0.3       # shared footprint cells / the smaller plane's
    overlap_cell_m: float = 1.0
    default_sigma_xy_m: float = 0.05     # point accuracy when none is given
    default_sigma_z_m: float = 0.03
    max_rounds: int = 2000               # growth rounds (a guard)

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v) or v < 0:
                raise ConfigError(f"planes.{f.name}", f"expected a finite number >= 0, got {v!r}")
        if self.knn < 6:
            raise ConfigError("planes.knn", f"{self.knn} neighbours cannot give a local plane; use >= 6 (default 16)")
        if self.min_points < 3:
            raise ConfigError("planes.min_points", f"expected >= 3, got {self.min_points}")
        for name in ("max_sigma_m", "default_sigma_xy_m", "default_sigma_z_m", "seed_spacing_m", "overlap_cell_m"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"planes.{name}", f"must be > 0, got {getattr(self, name)}")

    @classmethod
    def from_config(cls, planes_cfg):
        """From the config's ``planes`` section (unknown keys there are not extraction settings)."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in planes_cfg.items() if k in names})


@dataclass
class Plane:
    """A tie plane (or control plane) in frame L; see the module docstring."""

    plane_id: int
    normal: np.ndarray
    d: float
    source: str = "auto"
    sigma0: float = 0.0
    members: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    footprint: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))
    control: dict = None
    name: str = ""
    uv: dict = field(default_factory=dict, repr=False)  # strip -> (n, 2) float32 in-plane coordinates

    @property
    def slope_deg(self):
        return float(np.degrees(np.arccos(np.clip(abs(self.normal[2]), 0.0, 1.0))))

    @property
    def aspect_deg(self):
        """Azimuth of the normal's horizontal part, clockwise from north (the downhill direction);
        NaN for an exactly horizontal plane."""
        if self.normal[0] == 0 and self.normal[1] == 0:
            return float("nan")
        return float(np.degrees(np.arctan2(self.normal[0], self.normal[1])) % 360.0)

    @property
    def n_points(self):
        return int(sum(len(v) for v in self.members.values()))

    @property
    def strips(self):
        return sorted(int(k) for k in self.members)

    @property
    def n_strips(self):
        return len(self.members)

    def sample(self, strip, max_points, rng=None):
        """At most ``max_points`` indices of ``strip``'s member points, spread over the plane
        (one random point per cell of a grid sized to the plane, then random fill)."""
        idx = np.asarray(self.members[strip])
        if idx.size <= max_points:
            return np.sort(idx)
        rng = np.random.default_rng(rng)
        uv = self.uv.get(strip)
        if uv is None or len(uv) != idx.size:
            return np.sort(rng.choice(idx, max_points, replace=False))
        lo, hi = uv.min(0), uv.max(0)
        span = np.maximum(hi - lo, 1e-6)
        cell = np.sqrt(span[0] * span[1] / max_points)
        for _ in range(2):   # size the cells so that about max_points of them hold points
            nx = np.maximum(np.ceil(span / cell), 1).astype(np.int64)
            ij = np.minimum(((uv - lo) / cell).astype(np.int64), nx - 1)
            key = ij[:, 0] * nx[1] + ij[:, 1]
            cell *= np.sqrt(np.unique(key).size / max_points)
        perm = rng.permutation(idx.size)
        _, first = np.unique(key[perm], return_index=True)
        pick = perm[first]
        if pick.size > max_points:
            pick = rng.choice(pick, max_points, replace=False)
        elif pick.size < max_points:
            rest = np.setdiff1d(np.arange(idx.size), pick)
            pick = np.concatenate([pick, rng.choice(rest, max_points - pick.size, replace=False)])
        return np.sort(idx[pick])


# --- small numerics -------------------------------------------------------------------------
def orient(normal, d):
    """Apply the sign convention (s3 >= 0; vertical planes s2 > 0, then s1 > 0); vectorised."""
    n = np.array(normal, dtype=float)
    d = np.array(d, dtype=float)
    flip = (n[..., 2] < 0) | ((n[..., 2] == 0) & ((n[..., 1] < 0) | ((n[..., 1] == 0) & (n[..., 0] < 0))))
    n = np.where(flip[..., None], -n, n)
    d = np.where(flip, -d, d)
    return n, d


def sym_eigvals(c):
    """Eigenvalues (ascending) of packed symmetric 3x3 matrices (..., 6), closed form (in
    the input's float precision)."""
    c = np.asarray(c)
    c = c if c.dtype in (np.float32, np.float64) else c.astype(float)
    a, b, e, dd, f, g = (c[..., i] for i in range(6))
    q = (a + dd + g) / 3.0
    p1 = b * b + e * e + f * f
    p2 = (a - q) ** 2 + (dd - q) ** 2 + (g - q) ** 2 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    ps = np.where(p > 0, p, 1.0)
    b11, b22, b33 = (a - q) / ps, (dd - q) / ps, (g - q) / ps
    b12, b13, b23 = b / ps, e / ps, f / ps
    r = 0.5 * (b11 * (b22 * b33 - b23 * b23) - b12 * (b12 * b33 - b23 * b13) + b13 * (b12 * b23 - b22 * b13))
    phi = np.arccos(np.clip(r, -1.0, 1.0)) / 3.0
    l_max = q + 2.0 * p * np.cos(phi)
    l_min = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    l_mid = 3.0 * q - l_max - l_min
    return np.stack([np.maximum(l_min, 0.0), l_mid, l_max], axis=-1)


def smallest_eigvec(c, lam_min):
    """Unit eigenvector of the smallest eigenvalue (largest cross product of rows of C - l I)."""
    c = np.asarray(c)
    c = c if c.dtype in (np.float32, np.float64) else c.astype(float)
    lam = np.asarray(lam_min, dtype=c.dtype)
    r0 = np.stack([c[..., 0] - lam, c[..., 1], c[..., 2]], axis=-1)
    r1 = np.stack([c[..., 1], c[..., 3] - lam, c[..., 4]], axis=-1)
    r2 = np.stack([c[..., 2], c[..., 4], c[..., 5] - lam], axis=-1)
    cands = np.stack([np.cross(r0, r1), np.cross(r0, r2), np.cross(r1, r2)], axis=-2)
    norms = np.linalg.norm(cands, axis=-1)
    best = np.argmax(norms, axis=-1)
    v = np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    nv = np.take_along_axis(norms, best[..., None], axis=-1)[..., 0]
    ok = nv > 0
    v = np.where(ok[..., None], v / np.where(ok, nv, 1.0)[..., None], np.array([0.0, 0.0, 1.0], dtype=c.dtype))
    return v


def plane_basis(n):
    """Two unit vectors spanning the plane of unit normal(s) n (..., 3)."""
    n = np.asarray(n, dtype=float)
    ref = np.where((np.abs(n[..., 2]) < 0.9)[..., None], np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    a = np.cross(n, ref)
    a /= np.linalg.norm(a, axis=-1, keepdims=True)
    b = np.cross(n, a)
    return a, b


def _quad(c, u, v):
    """u^T C v for packed C (..., 6) and vectors (..., 3)."""
    return (c[..., 0] * u[..., 0] * v[..., 0] + c[..., 3] * u[..., 1] * v[..., 1] + c[..., 5] * u[..., 2] * v[..., 2]
            + c[..., 1] * (u[..., 0] * v[..., 1] + u[..., 1] * v[..., 0])
            + c[..., 2] * (u[..., 0] * v[..., 2] + u[..., 2] * v[..., 0])
            + c[..., 4] * (u[..., 1] * v[..., 2] + u[..., 2] * v[..., 1]))


def fit_plane(points):
    """Least-squares plane through (n, 3) points: (normal, d, sigma0, centroid), oriented."""
    p = np.asarray(points, dtype=float)
    if p.shape[0] < 3:
        raise GeometryError(f"a plane needs at least 3 points, got {p.shape[0]}")
    cnt, mu, m = _scatter(p, np.zeros(p.shape[0], np.int64), 1)
    n, d, s0 = _moment_plane(cnt[0], mu[0], m[0])
    return n, d, s0, mu[0]


def _scatter(points, labels, n_labels):
    """Per-label count, mean (n_labels, 3) and packed scatter (n_labels, 6): two passes."""
    cnt = np.bincount(labels, minlength=n_labels).astype(float)
    safe = np.maximum(cnt, 1.0)
    mu = np.stack([np.bincount(labels, points[:, c], n_labels) for c in range(3)], axis=1) / safe[:, None]
    q = points - mu[labels]
    m = np.stack([np.bincount(labels, q[:, i] * q[:, j], n_labels) for i, j in _PAIRS], axis=1)
    return cnt, mu, m


def _combine(m_a, mu_a, s_a, m_b, mu_b, s_b):
    """Moments of the union of two point sets from theirs (parallel-axis theorem)."""
    m = m_a + m_b
    dlt = mu_b - mu_a
    w = (m_a * m_b / np.maximum(m, 1e-300))[..., None]
    outer = np.stack([dlt[..., i] * dlt[..., j] for i, j in _PAIRS], axis=-1)
    mu = mu_a + dlt * (m_b / np.maximum(m, 1e-300))[..., None]
    return m, mu, s_a + s_b + w * outer


def sigma_d2(n, sig2):
    """sigma_D^2 = n^T C_p n for diagonal point variances sig2 (..., 3)."""
    return (np.asarray(n) ** 2 * sig2).sum(axis=-1)


@functools.lru_cache(maxsize=8)
def _f_table(alpha):
    from scipy.special import fdtri

    ldof = np.linspace(0.0, 8.0, 161)
    return ldof, fdtri(3, 10.0 ** ldof, 1.0 - alpha)


def _f_crit(alpha, dof):
    """Upper alpha quantile of F(3, dof), interpolated in log10(dof) (1 to 1e8)."""
    ldof, crit = _f_table(float(alpha))
    return np.interp(np.log10(np.maximum(dof, 1.0)), ldof, crit)


# --- per-strip segmentation ------------------------------------------------------------------
class _Regions:
    """Growing regions: moments (count, mean, scatter) and the plane each defines."""

    def __init__(self, cnt, mu, m, sig2):
        self.cnt, self.mu, self.m = cnt.astype(float), mu.astype(float), m.astype(float)
        self.sig2 = np.broadcast_to(sig2, (cnt.size, 3)).astype(float)  # mean point variances (E, N, U)
        r = cnt.size
        self.n = np.zeros((r, 3))
        self.a = np.zeros((r, 3))
        self.b = np.zeros((r, 3))
        self.gi = np.zeros((r, 3))
        self.omega = np.zeros(r)
        self.lam_mid = np.zeros(r)
        self.refresh(np.arange(r))

    def refresh(self, idx):
        m = self.m[idx]
        lam = sym_eigvals(m)
        n = smallest_eigvec(m, lam[:, 0])
        a, b = plane_basis(n)
        gaa, gab, gbb = _quad(m, a, a), _quad(m, a, b), _quad(m, b, b)
        floor = 1e-6 * np.maximum(self.cnt[idx], 1.0)
        gaa, gbb = np.maximum(gaa, floor), np.maximum(gbb, floor)
        det = np.maximum(gaa * gbb - gab * gab, floor * floor)
        self.n[idx], self.a[idx], self.b[idx] = n, a, b
        self.gi[idx] = np.stack([gbb / det, -gab / det, gaa / det], axis=1)
        self.omega[idx] = lam[:, 0]
        self.lam_mid[idx] = lam[:, 1]

    def add(self, pts, r, sig2):
        """Sequential update with a batch of points (pts (n, 3), variances sig2) joining regions r."""
        R = self.cnt.size
        q = pts - self.mu[r]
        cnt = np.bincount(r, minlength=R).astype(float)
        if sig2.shape[0] > 1:
            ssum = np.stack([np.bincount(r, sig2[:, c], R) for c in range(3)], axis=1)
            nz = cnt > 0
            self.sig2[nz] = (self.sig2[nz] * self.cnt[nz, None] + ssum[nz]) / (self.cnt[nz] + cnt[nz])[:, None]
        s = np.stack([np.bincount(r, q[:, c], R) for c in range(3)], axis=1)
        qq = np.stack([np.bincount(r, q[:, i] * q[:, j], R) for i, j in _PAIRS], axis=1)
        idx = np.flatnonzero(cnt)
        mnew = self.cnt[idx] + cnt[idx]
        sb = s[idx]
        self.m[idx] += qq[idx] - np.stack([sb[:, i] * sb[:, j] for i, j in _PAIRS], axis=1) / mnew[:, None]
        self.mu[idx] += sb / mnew[:, None]
        self.cnt[idx] = mnew
        self.refresh(idx)

    def s0(self):
        return np.sqrt(self.omega / np.maximum(self.cnt - 3.0, 1.0))

    def width(self):
        return np.sqrt(12.0 * np.maximum(self.lam_mid, 0.0) / np.maximum(self.cnt, 1.0))

    def sigma_d(self):
        """sigma_D of each plane: n^T C_p n averaged over its points."""
        return np.sqrt(sigma_d2(self.n, self.sig2))


class _StripSegmenter:
    """Region growing on one strip's points (sorted spatially for cache locality)."""

    def __init__(self, xyz, sigma, params, progress, knn_workers=-1):
        self.p = params
        self.progress = progress
        self.knn_workers = knn_workers
        xyz = np.asarray(xyz, dtype=float)
        n = xyz.shape[0]
        self.n_in = n
        cell = np.floor((xyz[:, :2] - xyz[:, :2].min(0)) / 8.0).astype(np.int64)
        self.order = np.argsort(cell[:, 0] * (cell[:, 1].max() + 1) + cell[:, 1], kind="stable")
        self.origin = xyz.mean(axis=0)
        self.P = xyz[self.order] - self.origin
        if sigma is None:
            self.sig2 = np.array([[params.default_sigma_xy_m ** 2, params.default_sigma_xy_m ** 2,
                                   params.default_sigma_z_m ** 2]])
        else:
            s = np.asarray(sigma, dtype=float)[self.order]
            self.sig2 = s * s
        self.cos_thr = np.cos(np.radians(params.max_normal_angle_deg))

    def _sig2(self, j):
        return self.sig2 if self.sig2.shape[0] == 1 else self.sig2[j]

    # -- 1. local fits ---------------------------------------------------------------------
    def local_fits(self):
        from scipy.spatial import cKDTree

        p, n = self.p, self.P.shape[0]
        k = int(min(p.knn, n))
        self.nb = cKDTree(self.P).query(self.P, k=k, workers=self.knn_workers)[1].astype(np.int32)
        self.progress.update(0.3, "local plane fits")
        self.progress.check()
        cx, cy, cz = (np.ascontiguousarray(self.P[:, i], dtype=np.float32) for i in range(3))
        self.nrm = np.empty((n, 3), np.float32)
        self.planar = np.zeros(n, bool)
        self.score = np.full(n, np.inf, np.float32)
        ratio = np.empty(n, np.float32)
        tan_thr = np.tan(np.radians(p.max_normal_angle_deg)) / 3.0
        chunk = 65536
        for s in range(0, n, chunk):
            nbc = self.nb[s:s + chunk]
            x, y, z = cx[nbc], cy[nbc], cz[nbc]     # (n, k) each: 1-D gathers are the fast ones
            x -= x.mean(axis=1, keepdims=True)
            y -= y.mean(axis=1, keepdims=True)
            z -= z.mean(axis=1, keepdims=True)
            c = np.stack([(x * x).sum(1), (x * y).sum(1), (x * z).sum(1), (y * y).sum(1), (y * z).sum(1),
                          (z * z).sum(1)], axis=1)
            lam = sym_eigvals(c)
            nv = smallest_eigvec(c, lam[:, 0])
            sd = np.sqrt(sigma_d2(nv, self.sig2 if self.sig2.shape[0] == 1 else self.sig2[s:s + chunk]))
            s0 = np.sqrt(lam[:, 0] / max(k - 3, 1))
            ok = (s0 <= p.seed_sigma_factor * sd) & (s0 <= p.max_sigma_m)
            # normal well determined: its angular std sigma_D / sqrt(lambda_mid) < a third of the test
            ok &= sd <= tan_thr * np.sqrt(np.maximum(lam[:, 1], 0.0))
            self.nrm[s:s + chunk] = nv
            self.planar[s:s + chunk] = ok
            self.score[s:s + chunk] = np.where(ok, s0 / sd, np.inf)
            ratio[s:s + chunk] = s0 / sd
            self.progress.update(0.3 + 0.2 * min(1.0, (s + chunk) / n), "local plane fits")
            self.progress.check()
        # the quietest tenth of the local fits (smooth surfaces) against the given accuracy
        self.noise_ratio = float(np.percentile(ratio, 10))

    # -- 2. seeds and growth ---------------------------------------------------------------------
    def seeds(self, label=None, spacing=None):
        """The most planar point per cell (of unlabelled points when ``label`` is given),
        none next to a better one, best first."""
        cand = np.flatnonzero(self.planar if label is None else self.planar & (label < 0))
        if cand.size == 0:
            return cand
        key_xy = np.floor(self.P[cand, :2] / (spacing or self.p.seed_spacing_m)).astype(np.int64)
        key = (key_xy[:, 0] - key_xy[:, 0].min()) * (key_xy[:, 1].max() - key_xy[:, 1].min() + 1) \
            + (key_xy[:, 1] - key_xy[:, 1].min())
        o = np.lexsort((self.score[cand], key))
        first = np.r_[True, key[o][1:] != key[o][:-1]]
        seeds = cand[o][first]
        is_seed = np.zeros(self.P.shape[0], bool)
        is_seed[seeds] = True
        nbs = self.nb[seeds, 1:]
        better = is_seed[nbs] & (self.score[nbs] < self.score[seeds][:, None])
        seeds = seeds[~better.any(axis=1)]
        return seeds[np.argsort(self.score[seeds], kind="stable")]

    def _test(self, j, r, reg):
        """Growth statistic t of points j against regions r, and whether they pass."""
        q = self.P[j] - reg.mu[r]
        nr = reg.n[r]
        dist = np.einsum("ij,ij->i", q, nr)
        s2 = sigma_d2(nr, self._sig2(j))
        ua, ub = np.einsum("ij,ij->i", q, reg.a[r]), np.einsum("ij,ij->i", q, reg.b[r])
        gi = reg.gi[r]
        lev = 1.0 / reg.cnt[r] + gi[:, 0] * ua * ua + 2.0 * gi[:, 1] * ua * ub + gi[:, 2] * ub * ub
        t = np.abs(dist) / np.sqrt(s2 * (1.0 + np.minimum(lev, 3.0)))
        ok = t <= self.p.grow_k
        pl = self.planar[j]
        if pl.any():
            cosang = np.abs(np.einsum("ij,ij->i", self.nrm[j].astype(float), nr))
            ok &= ~pl | (cosang >= self.cos_thr)
        return t, ok

    def _assign(self, j, r, t):
        """Among candidate (point, region, t) keep the best region per point."""
        o = np.lexsort((t, j))
        j, r, t = j[o], r[o], t[o]
        first = np.r_[True, j[1:] != j[:-1]]
        return j[first], r[first], t[first]

    def _candidates(self, cj, cr):
        """Distinct candidate points with up to two proposing regions (first and last), without
        sorting: (j, r1, r2) where r2 == r1 when one region proposed the point."""
        n = cj.size
        ar = np.arange(n)
        self._pos[cj] = ar
        last = np.flatnonzero(self._pos[cj] == ar)
        self._pos[cj[::-1]] = ar[::-1]
        j = cj[last]
        return j, cr[last], cr[self._pos[j]]

    def _test_best(self, j, r1, r2, reg):
        """Test points against one or two regions; the passing one with the smaller t wins."""
        t, ok = self._test(j, r1, reg)
        two = np.flatnonzero(r2 != r1)
        r = r1.copy()
        if two.size:
            t2, ok2 = self._test(j[two], r2[two], reg)
            better = ok2 & (~ok[two] | (t2 < t[two]))
            r[two[better]] = r2[two][better]
            t[two[better]] = t2[better]
            ok[two[better]] = True
        return r, t, ok

    def grow(self, reg, label, frontier, frac=(0.5, 0.7)):
        """Multi-region ring growth from ``frontier`` points until no region can grow."""
        kcols = self.nb.shape[1]
        self._pos = np.zeros(label.size, np.int64)
        rounds = 0
        while frontier.size and rounds < self.p.max_rounds:
            rounds += 1
            cj = self.nb[frontier, 1:].ravel()
            cr = np.repeat(label[frontier], kcols - 1)
            free = label[cj] < 0
            cj, cr = cj[free], cr[free]
            if cj.size == 0:
                break
            j, r1, r2 = self._candidates(cj, cr)
            r, _, ok = self._test_best(j, r1, r2, reg)
            if not ok.any():
                break
            j, r = j[ok], r[ok]
            label[j] = r
            reg.add(self.P[j], r, self._sig2(j))
            frontier = j[self.planar[j]]
            if rounds % 10 == 0:
                self.progress.update(frac[0] + (frac[1] - frac[0]) * min(1.0, (label >= 0).mean()),
                                     "growing planes")
                self.progress.check()
        return label

    def init_regions(self, seeds, label=None):
        """Regions from seeds and their unlabelled neighbours that fit the seed's local plane;
        new regions are numbered after those already in ``label``."""
        label = np.full(self.P.shape[0], -1, np.int64) if label is None else label
        if seeds.size == 0:
            return label, None if not (label >= 0).any() else self.regions(label, int(label.max()) + 1)
        cnt, mu, m = _scatter(self.P[self.nb[seeds].ravel()], np.repeat(np.arange(seeds.size), self.nb.shape[1]),
                              seeds.size)
        reg = _Regions(cnt, mu, m, self.sig2.mean(axis=0))   # the seeds' local planes
        cj = self.nb[seeds].ravel().astype(np.int64)
        cr = np.repeat(np.arange(seeds.size), self.nb.shape[1])
        t, ok = self._test(cj, cr, reg)
        t = np.where(cj == seeds[cr], -1.0, t)      # a seed belongs to its own region
        ok = (ok | (cj == seeds[cr])) & (label[cj] < 0)
        j, r, _ = self._assign(cj[ok], cr[ok], t[ok])
        first = int(label.max()) + 1
        label[j] = r + first
        return label, self.regions(label, first + seeds.size)

    def regions(self, label, n_regions):
        """Exact moments of the labelled points."""
        sel = label >= 0
        cnt, mu, m = _scatter(self.P[sel], label[sel], n_regions)
        if self.sig2.shape[0] == 1:
            sig2 = self.sig2[0]
        else:
            sig2 = np.stack([np.bincount(label[sel], self.sig2[sel, c], n_regions) for c in range(3)], axis=1)
            sig2 /= np.maximum(cnt, 1.0)[:, None]
        return _Regions(cnt, mu, m, sig2)

    # -- 3. merge, clean up --------------------------------------------------------------------
    def _neighbour_pairs(self, label):
        """(point i, label of a neighbour) where both are labelled and the labels differ; in
        chunks of points to bound the memory."""
        out_i, out_b = [], []
        lab32 = label.astype(np.int32)
        for s in range(0, label.size, 262144):
            lab = lab32[s:s + 262144]
            b = lab32[self.nb[s:s + 262144, 1:]]
            ok = (lab[:, None] >= 0) & (b >= 0) & (b != lab[:, None])
            rows, _ = np.nonzero(ok)
            out_i.append(rows + s)
            out_b.append(b[ok].astype(np.int64))
        return np.concatenate(out_i), np.concatenate(out_b)

    def adjacency(self, label):
        i, b = self._neighbour_pairs(label)
        a = label[i]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        R = max(int(label.max()) + 1, 1)
        return np.unique(lo * R + hi), R

    def merge(self, reg, label):
        """Merge adjacent coplanar regions (mutual best pairs, repeated); relabels in place."""
        pairs, R = self.adjacency(label)
        if pairs.size == 0:
            return label, reg
        a0, b0 = pairs // R, pairs % R
        root = np.arange(reg.cnt.size)
        cos_m = np.cos(np.radians(self.p.merge_angle_deg))
        acc = self.accept_limit(reg)
        while True:
            a, b = root[a0], root[b0]
            keep = a != b
            a, b = np.minimum(a[keep], b[keep]), np.maximum(a[keep], b[keep])
            if a.size == 0:
                break
            u = np.unique(a * reg.cnt.size + b)
            a, b = u // reg.cnt.size, u % reg.cnt.size
            a0, b0 = a, b
            cm, mum, mm = _combine(reg.cnt[a], reg.mu[a], reg.m[a], reg.cnt[b], reg.mu[b], reg.m[b])
            om = sym_eigvals(mm)[:, 0]
            dof = np.maximum(cm - 6.0, 1.0)
            pooled = np.maximum((reg.omega[a] + reg.omega[b]) / dof, 1e-12)
            fstat = np.maximum(om - reg.omega[a] - reg.omega[b], 0.0) / 3.0 / pooled
            cosang = np.abs(np.einsum("ij,ij->i", reg.n[a], reg.n[b]))
            s0m = np.sqrt(om / np.maximum(cm - 3.0, 1.0))
            ok = (cosang >= cos_m) & (fstat <= _f_crit(self.p.merge_alpha, dof)) & (s0m <= np.maximum(acc[a], acc[b]))
            if not ok.any():
                break
            a, b, fs = a[ok], b[ok], fstat[ok]
            both = np.concatenate([a, b])
            other = np.concatenate([b, a])
            fs2 = np.concatenate([fs, fs])
            o = np.lexsort((other, fs2, both))
            first = np.r_[True, both[o][1:] != both[o][:-1]]
            best = np.full(reg.cnt.size, -1)
            best[both[o][first]] = other[o][first]
            mutual = (best[a] == b) & (best[b] == a)
            a, b = a[mutual], b[mutual]
            cm, mum, mm = _combine(reg.cnt[a], reg.mu[a], reg.m[a], reg.cnt[b], reg.mu[b], reg.m[b])
            reg.sig2[a] = (reg.sig2[a] * reg.cnt[a, None] + reg.sig2[b] * reg.cnt[b, None]) / cm[:, None]
            reg.cnt[a], reg.mu[a], reg.m[a] = cm, mum, mm
            reg.cnt[b] = 0.0
            root[b] = a
            reg.refresh(a)
            while True:  # path compression
                nxt = root[root]
                if np.array_equal(nxt, root):
                    break
                root = nxt
            acc[a] = np.maximum(acc[a], acc[b])
        assigned = label >= 0
        label[assigned] = root[label[assigned]]
        return label, reg

    def accept_limit(self, reg):
        """Largest acceptable sigma0 per region: min(max_sigma_m, factor * sigma_D)."""
        return np.minimum(self.p.max_sigma_m, self.p.accept_sigma_factor * reg.sigma_d())

    def compact(self, label, keep):
        """Drop regions not in ``keep`` (bool per region) and renumber; returns label, Regions."""
        if keep is None:
            keep = np.ones(int(label.max()) + 1, bool)
        if keep.size == 0 or not (label >= 0).any():
            return np.full_like(label, -1), None
        lab = np.where((label >= 0) & keep[np.maximum(label, 0)], label, -1)
        uniq, inv = np.unique(lab[lab >= 0], return_inverse=True)
        out = np.full_like(lab, -1)
        out[lab >= 0] = inv
        if uniq.size == 0:
            return out, None
        return out, self.regions(out, uniq.size)

    def boundary(self, reg, label):
        """Move boundary points to the adjacent plane they fit best."""
        i, b = self._neighbour_pairs(label)
        if i.size == 0:
            return label
        key = np.unique(i * reg.cnt.size + b)
        i, b = key // reg.cnt.size, key % reg.cnt.size
        tb, okb = self._test(i, b, reg)
        i, b, tb = i[okb], b[okb], tb[okb]
        if i.size == 0:
            return label
        i, b, tb = self._assign(i, b, tb)
        ta, oka = self._test(i, label[i], reg)
        move = (tb < ta) | ~oka
        label[i[move]] = b[move]
        return label

    def curvature(self, reg, label):
        """Curvature test per region: least-squares quadratic surface w = f(u, v) of the
        distances to the plane over in-plane coordinates; curved = F-test on the 3 quadratic
        terms (``merge_alpha``) and their RMS > ``max_curvature_factor`` * sigma_D. Curved
        regions lose the points where that surface leaves the plane by more than sigma_D / 2
        (a planar facet's blended margin), are re-fitted and tested again; still curved ones
        are dropped. Returns the label."""
        tri = [(i, j) for i in range(6) for j in range(i, 6)]
        test = np.ones(reg.cnt.size, bool)
        for it in range(5):
            j = np.flatnonzero((label >= 0) & test[np.maximum(label, 0)])
            if j.size == 0:
                break
            r = label[j]
            R = reg.cnt.size
            q = self.P[j] - reg.mu[r]
            w = np.einsum("ij,ij->i", q, reg.n[r])
            u = np.einsum("ij,ij->i", q, reg.a[r])
            v = np.einsum("ij,ij->i", q, reg.b[r])
            sc = np.sqrt(np.bincount(r, u * u + v * v, R) / np.maximum(reg.cnt, 1.0)) + 1e-9
            u, v = u / sc[r], v / sc[r]
            cols = [np.ones_like(u), u, v, u * u, u * v, v * v]
            nm = np.zeros((R, 6, 6))
            for a_, b_ in tri:
                nm[:, a_, b_] = nm[:, b_, a_] = np.bincount(r, cols[a_] * cols[b_], R)
            rhs = np.stack([np.bincount(r, c * w, R) for c in cols], axis=1)
            nm += np.eye(6) * 1e-9 * np.maximum(np.trace(nm, axis1=1, axis2=2), 1e-12)[:, None, None]
            coef = np.linalg.solve(nm, rhs[..., None])[..., 0]
            rss_p = np.bincount(r, w * w, R)
            rss_q = np.maximum(rss_p - np.einsum("ij,ij->i", coef, rhs), 1e-12)
            g = sum(coef[r, c] * cols[c] for c in range(6))
            grms = np.sqrt(np.bincount(r, g * g, R) / np.maximum(reg.cnt, 1.0))
            dof = np.maximum(reg.cnt - 6.0, 1.0)
            fstat = np.maximum(rss_p - rss_q, 0.0) / 3.0 / (rss_q / dof)
            sd = reg.sigma_d()
            curved = test & (reg.cnt > 6) & (fstat > _f_crit(self.p.merge_alpha, dof)) \
                & (grms > self.p.max_curvature_factor * sd)
            if not curved.any():
                break
            if it == 4:
                label[(label >= 0) & curved[np.maximum(label, 0)]] = -1
                break
            cut = curved[r] & (np.abs(g) > 0.5 * sd[r])
            label[j[cut]] = -1
            label, reg = self.compact(label, None)
            if reg is None:
                break
            test = np.ones(reg.cnt.size, bool)
        return label

    def dissolve(self, reg, label):
        """Regions whose points mostly fit adjacent larger planes (a compromise plane in the
        gap along a shallow fold, an unmerged piece) give their points to those planes."""
        pairs, R = self.adjacency(label)
        if pairs.size == 0:
            return label
        a, b = pairs // R, pairs % R
        small = np.where(reg.cnt[a] <= reg.cnt[b], a, b)
        big = np.where(reg.cnt[a] <= reg.cnt[b], b, a)
        order = np.argsort(label, kind="stable")
        starts = np.searchsorted(label[order], np.arange(R + 1))

        def points_of(regions, limit):
            """(point, pair index) of up to ``limit`` points (spread by stride) of each region."""
            cnt = starts[regions + 1] - starts[regions]
            take = np.minimum(cnt, limit)
            step = np.maximum(cnt // np.maximum(take, 1), 1)
            pair = np.repeat(np.arange(regions.size), take)
            rank = np.arange(take.sum()) - np.repeat(np.cumsum(take) - take, take)
            return order[starts[regions][pair] + rank * step[pair]], pair

        # decide on up to 200 points per region: do most fit an adjacent plane at least as large?
        pi, pair = points_of(small, 200)
        _, ok = self._test(pi, big[pair], reg)
        expl = np.bincount(label[np.unique(pi[ok])], minlength=R)
        gone = expl / np.minimum(np.maximum(reg.cnt, 1.0), 200.0) >= 0.5
        if not gone.any():
            return label
        # the dissolved regions' points go to the adjacent plane they fit best
        sel = gone[small] & ~gone[big]
        pi, pair = points_of(small[sel], np.iinfo(np.int64).max)
        pr = big[sel][pair]
        t, ok = self._test(pi, pr, reg)
        pi, pr, _ = self._assign(pi[ok], pr[ok], t[ok])
        label[np.flatnonzero(gone[np.maximum(label, 0)] & (label >= 0))] = -1
        label[pi] = pr
        return label

    def frontier(self, label):
        """Labelled planar points with an unlabelled neighbour."""
        out = []
        free_pt = label < 0
        for s in range(0, label.size, 262144):
            lab = label[s:s + 262144]
            free = free_pt[self.nb[s:s + 262144, 1:]].any(axis=1)
            out.append(np.flatnonzero((lab >= 0) & self.planar[s:s + 262144] & free) + s)
        return np.concatenate(out) if out else np.empty(0, np.int64)

    def run(self):
        p = self.p
        n = self.P.shape[0]
        label = np.full(n, -1, np.int64)
        if n < max(p.knn, p.min_points):
            return self._result(label, None)
        self.local_fits()
        label, reg = self.init_regions(self.seeds())
        if reg is None:
            return self._result(label, None)
        label = self.grow(reg, label, self.frontier(label), (0.5, 0.7))
        label, reg = self.merge(reg, label)
        self.progress.update(0.75, "merging coplanar neighbours")
        self.progress.check()
        # drop what cannot become a plane (narrow strips along ridges, rough patches), grow again
        label, reg = self.compact(label, (reg.s0() <= self.accept_limit(reg)) & (reg.cnt >= 6)
                                  & (reg.width() >= 0.5 * p.min_extent_m))
        # second seeding, finer, where no plane reached (small faces the coarse cells missed)
        label, reg = self.init_regions(self.seeds(label, 0.5 * p.seed_spacing_m), label)
        if reg is None:
            return self._result(label, None)
        label = self.grow(reg, label, self.frontier(label), (0.75, 0.85))
        label, reg = self.merge(reg, label)
        label, reg = self.compact(label, reg.cnt > 0)
        label = self.boundary(reg, label)
        j = np.flatnonzero(label >= 0)   # outliers against the planes leave
        _, ok = self._test(j, label[j], reg)
        label[j[~ok]] = -1
        label, reg = self.compact(label, None)
        if reg is None:
            return self._result(label, None)
        for step in (self.dissolve, self.curvature):
            before = label.copy()
            label = step(reg, label)
            if not np.array_equal(before, label):
                label, reg = self.compact(label, None)
                if reg is None:
                    return self._result(label, None)
        keep = (reg.cnt >= p.min_points) & (reg.width() >= p.min_extent_m) & (reg.s0() <= self.accept_limit(reg))
        if not keep.all():
            label, reg = self.compact(label, keep)
        self.progress.update(0.9, f"{0 if reg is None else reg.cnt.size} planes in the strip")
        return self._result(label, reg)

    def _result(self, label, reg):
        """(labels in input order, segment table or None, noise ratio of the local fits)."""
        out = np.full(self.n_in, -1, np.int64)
        out[self.order] = label
        if reg is None:
            return out, None, getattr(self, "noise_ratio", None)
        n, d = orient(reg.n, -np.einsum("ij,ij->i", reg.n, reg.mu + self.origin))
        seg = {"cnt": reg.cnt, "mu": reg.mu + self.origin, "m": reg.m, "normal": n, "d": d, "s0": reg.s0(),
               "sigma_angle": reg.s0() / np.sqrt(np.maximum(reg.lam_mid, 1e-12)),
               "accept": self.accept_limit(reg), "sigma_d": reg.sigma_d()}
        return out, seg, self.noise_ratio


# --- matching across strips -------------------------------------------------------------------
def _cells(xyz, label, cell, grid):
    """Unique (cell key, segment) pairs of one strip (sorted by key) and the number of cells
    per segment; ``grid`` = (x0, y0, n_rows) common to all strips."""
    sel = label >= 0
    ij = np.floor((xyz[sel, :2] - grid[:2]) / cell).astype(np.int64)
    key = ij[:, 0] * grid[2] + ij[:, 1]
    nseg = int(label.max()) + 1
    u = np.unique(key * nseg + label[sel])
    pair = np.stack([u // nseg, u % nseg], axis=1)
    return pair, np.bincount(pair[:, 1], minlength=nseg)


def _shared_cells(pa, pb):
    """For two strips' (key, seg) pairs: (seg_a, seg_b, shared cell count)."""
    ka, kb = pa[:, 0], pb[:, 0]
    lo = np.searchsorted(ka, kb, side="left")
    hi = np.searchsorted(ka, kb, side="right")
    cnt = hi - lo
    if cnt.sum() == 0:
        return np.empty((0, 3), np.int64)
    rb = np.repeat(np.arange(kb.size), cnt)
    ra = np.repeat(lo, cnt) + (np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt))
    sa, sb = pa[ra, 1], pb[rb, 1]
    nb_ = int(sb.max()) + 1
    u, c = np.unique(sa * nb_ + sb, return_counts=True)
    return np.stack([u // nb_, u % nb_, c], axis=1)


def _match(segs, cells, params):
    """Edges (strip_a, seg_a, strip_b, seg_b) of matching planes between strips."""
    edges = []
    for ka in range(len(segs)):
        for kb in range(ka + 1, len(segs)):
            if segs[ka] is None or segs[kb] is None:
                continue
            sh = _shared_cells(cells[ka][0], cells[kb][0])
            if sh.size == 0:
                continue
            sa, sb, c = sh[:, 0], sh[:, 1], sh[:, 2].astype(float)
            A, B = segs[ka], segs[kb]
            overlap = c / np.minimum(cells[ka][1][sa], cells[kb][1][sb])
            na, nb_ = A["normal"][sa], B["normal"][sb]
            ang = np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", na, nb_)), 0.0, 1.0)))
            tol = params.match_angle_deg + 3.0 * np.degrees(np.hypot(A["sigma_angle"][sa], B["sigma_angle"][sb]))
            dab = np.abs(np.einsum("ij,ij->i", na, B["mu"][sb]) + A["d"][sa])
            dba = np.abs(np.einsum("ij,ij->i", nb_, A["mu"][sa]) + B["d"][sb])
            ok = (ang <= tol) & (dab <= params.match_distance_m) & (dba <= params.match_distance_m) \
                & (overlap >= params.match_min_overlap)
            for x, y in zip(sa[ok], sb[ok]):
                edges.append((ka, int(x), kb, int(y)))
    return edges


def _coplanar(m_a, mu_a, s_a, m_b, mu_b, s_b, params, limit):
    """The in-strip merge test on two sets of moments: normals within merge_angle_deg, F-test
    of the joint fit's extra residuals, joint sigma0 <= limit. Returns (ok, joint moments)."""
    cm, mu, mm = _combine(m_a, mu_a, s_a, m_b, mu_b, s_b)
    la, lb, lm = sym_eigvals(s_a), sym_eigvals(s_b), sym_eigvals(mm)
    na, nb_ = smallest_eigvec(s_a, la[0]), smallest_eigvec(s_b, lb[0])
    dof = max(cm - 6.0, 1.0)
    pooled = max((la[0] + lb[0]) / dof, 1e-12)
    fstat = max(lm[0] - la[0] - lb[0], 0.0) / 3.0 / pooled
    ok = (abs(float(na @ nb_)) >= np.cos(np.radians(params.merge_angle_deg))
          and fstat <= float(_f_crit(params.merge_alpha, dof))
          and np.sqrt(lm[0] / max(cm - 3.0, 1.0)) <= limit)
    return ok, (cm, mu, mm)


def _tie_groups(segs, edges, params):
    """Connected components of the match graph: list of {strip: [segments]} with 2+ strips;
    several segments of one strip stay together only when they pass the in-strip merge test
    (pieces of one face split by an obstacle), else the largest is kept."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    offs = np.cumsum([0] + [0 if s is None else s["cnt"].size for s in segs])
    if not edges:
        return []
    e = np.array(edges)
    u = offs[e[:, 0]] + e[:, 1]
    v = offs[e[:, 2]] + e[:, 3]
    n = int(offs[-1])
    g = coo_matrix((np.ones(u.size), (u, v)), shape=(n, n))
    comp = connected_components(g, directed=False)[1]
    node_strip = np.repeat(np.arange(len(segs)), np.diff(offs))
    node_seg = np.arange(n) - offs[node_strip]
    used = np.zeros(n, bool)
    used[u] = used[v] = True
    groups = {}
    for node in np.flatnonzero(used):
        groups.setdefault(int(comp[node]), {}).setdefault(int(node_strip[node]), []).append(int(node_seg[node]))
    out = []
    for grp in groups.values():
        clean = {}
        for k, lst in grp.items():
            s = segs[k]
            if len(lst) > 1:
                # keep the pieces coplanar with the largest one
                lst = sorted(lst, key=lambda i: -s["cnt"][i])
                keep = [lst[0]]
                cm, mu, mm = s["cnt"][lst[0]], s["mu"][lst[0]], s["m"][lst[0]]
                for i in lst[1:]:
                    ok, joint = _coplanar(cm, mu, mm, s["cnt"][i], s["mu"][i], s["m"][i], params,
                                          max(s["accept"][lst[0]], s["accept"][i]))
                    if ok:
                        keep.append(i)
                        cm, mu, mm = joint
                lst = keep
            clean[k] = lst
        if len(clean) >= 2:
            out.append(clean)
    return out


def _unpack(m):
    """Packed symmetric (6,) -> (3, 3)."""
    return np.array([[m[0], m[1], m[2]], [m[1], m[3], m[4]], [m[2], m[4], m[5]]], dtype=float)


def _moment_plane(cnt, mu, m):
    """(normal, d, sigma0) of the least-squares plane of moments (count, mean, packed scatter)."""
    lam, vec = np.linalg.eigh(_unpack(m))
    n, d = orient(vec[:, 0], -float(vec[:, 0] @ mu))
    return n, float(d), float(np.sqrt(max(lam[0], 0.0) / max(cnt - 3.0, 1.0)))


def make_plane(plane_id, source, xyz, members, name="", control=None, moments=None):
    """A Plane from member point indices per strip: the common plane (normal from the pooled
    within-strip scatter, through the centroid of all points; sigma0 of all points' distances
    to it), per-strip fits and offsets (mean signed distance to the common plane), footprint
    (convex hull in L east/north) and in-plane coordinates. ``moments`` {strip: (count, mean,
    packed scatter)} of (some of) the same points saves those fits."""
    parts = {int(k): np.asarray(v, dtype=np.int64) for k, v in members.items() if len(v)}
    if not parts:
        raise GeometryError(f"plane {name or plane_id}: no points")
    pts = {k: np.asarray(xyz[k])[v].astype(float, copy=False) for k, v in parts.items()}
    moments = dict(moments or {})
    for k, p in pts.items():
        if k not in moments:
            c, mu, m = _scatter(p, np.zeros(p.shape[0], np.int64), 1)
            moments[k] = (c[0], mu[0], m[0])
    tot = None
    for k in parts:
        tot = moments[k] if tot is None else _combine(*tot, *moments[k])
    if tot[0] < 3:
        raise GeometryError(f"plane {name or plane_id}: a plane needs at least 3 points, got {int(tot[0])}")
    # normal from the pooled within-strip scatter: the strips' relative offsets do not tilt it
    pooled = sum(moments[k][2] for k in parts)
    n = np.linalg.eigh(_unpack(pooled))[1][:, 0]
    n, d = orient(n, -float(n @ tot[1]))
    d = float(d)
    s0 = float(np.sqrt(max(_quad(tot[2], n, n), 0.0) / max(tot[0] - 3.0, 1.0)))
    a, b = plane_basis(n)
    stats, uv = {}, {}
    for k, p in pts.items():
        c, mu, m = moments[k]
        nk, dk, sk = _moment_plane(c, mu, m) if c >= 3 else (n, d, float("nan"))
        stats[k] = {"n_points": int(c), "sigma0": sk, "offset_m": float(n @ mu + d), "normal": nk, "d": dk}
        q = p - tot[1]
        uv[k] = np.stack([q @ a, q @ b], axis=1).astype(np.float32)
    fp = convex_hull(np.concatenate([p[:, :2] for p in pts.values()]))
    return Plane(plane_id=int(plane_id), normal=n, d=d, source=source, sigma0=s0, members=parts,
                 stats=stats, footprint=fp, control=control, name=str(name), uv=uv)


def convex_hull(xy):
    """Convex hull polygon (K, 2) of 2-D points (open ring, counter-clockwise)."""
    from scipy.spatial import ConvexHull, QhullError

    xy = np.asarray(xy, dtype=float)
    if xy.shape[0] < 3:
        return xy.copy()
    try:
        return xy[ConvexHull(xy).vertices]
    except QhullError:  # collinear (vertical plane): the segment's two ends
        c = xy.mean(0)
        vt = np.linalg.svd(xy - c, full_matrices=False)[2]
        t = (xy - c) @ vt[0]
        return np.array([c + t.min() * vt[0], c + t.max() * vt[0]])


class _ThreadProgress(Progress):
    """A worker thread's progress: records its fraction, stops when the caller cancels (the
    front end's progress is only ever called from the calling thread)."""

    def __init__(self, cancel):
        super().__init__()
        self.fraction, self.cancel = 0.0, cancel

    def update(self, fraction, message=""):
        self.fraction = min(max(float(fraction), 0.0), 1.0)

    def check(self):
        if self.cancel.is_set():
            raise Cancelled("cancelled by the user")


def _segment_strips(jobs, params, progress):
    """segment_strip on each (xyz, sigma) job; strips run in parallel threads (numpy releases
    the GIL in its heavy loops) when there are several strips and cores."""
    import threading
    from concurrent.futures import ThreadPoolExecutor, wait

    sizes = np.array([len(x) for x, _ in jobs], dtype=float)
    weight = sizes / max(sizes.sum(), 1.0)
    workers = min(len(jobs), os.cpu_count() or 1, 4)
    if workers <= 1:
        out, done = [], 0.0
        for (x, sg), w in zip(jobs, weight):
            out.append(_StripSegmenter(x, sg, params, progress.sub(done, done + w)).run())
            done += w
        return out
    cancel = threading.Event()
    sinks = [_ThreadProgress(cancel) for _ in jobs]
    with ThreadPoolExecutor(workers) as ex:
        futs = [ex.submit(_StripSegmenter(x, sg, params, sink, knn_workers=1).run)
                for (x, sg), sink in zip(jobs, sinks)]
        pending = futs
        while pending:
            _, pending = wait(futs, timeout=0.25)
            progress.update(float(sum(w * s.fraction for w, s in zip(weight, sinks))),
                            f"planes of {len(jobs) - len(pending)}/{len(jobs)} strips found")
            try:
                progress.check()
            except Cancelled:
                cancel.set()
                wait(futs)
                raise
    return [f.result() for f in futs]


def overlap_mask(xyz, cell=10.0):
    """Per strip, the points in ``cell`` cells (L east/north) that another strip also covers,
    grown by one cell for the strips' relative offsets: only there can tie planes be. Also the
    largest of the strips' typical point spacings (from the median count per occupied cell)."""
    keys = []
    for x in xyz:
        x = np.asarray(x, dtype=float)
        ok = np.isfinite(x[:, :2]).all(axis=1)
        ij = np.floor(np.where(ok[:, None], x[:, :2], 0.0) / cell).astype(np.int64)
        k = (ij[:, 0] + (1 << 30)) * (1 << 31) + (ij[:, 1] + (1 << 30))
        keys.append(np.where(ok, k, -1))
    per_strip = [np.unique(k[k >= 0], return_counts=True) for k in keys]
    u, c = np.unique(np.concatenate([ku for ku, _ in per_strip]), return_counts=True)
    shared = u[c >= 2]
    grown = np.unique((shared[:, None] + np.array([dx * (1 << 31) + dy for dx in (-1, 0, 1)
                                                  for dy in (-1, 0, 1)])[None, :]).ravel())
    spacing = max([cell / np.sqrt(np.median(kc)) for _, kc in per_strip if kc.size] or [cell])
    return [np.isin(k, grown) for k in keys], float(spacing)


def extract_planes(xyz, sigma=None, params=None, progress=None):
    """Tie planes found automatically in strips ``xyz[k]`` ((N_k, 3) points in frame L, metres);
    ``sigma[k]`` (N_k, 3) per-point standard deviations (E, N, U) or None for the defaults."""
    params = params or PlaneParams()
    progress = ensure(progress)
    if not len(xyz):
        raise GeometryError("no strips to extract planes from")
    xyz = [np.asarray(x, dtype=float) for x in xyz]
    sig = [None if sigma is None or sigma[k] is None else np.asarray(sigma[k], dtype=float) for k in range(len(xyz))]
    for k, x in enumerate(xyz):
        if x.ndim != 2 or x.shape[1] != 3:
            raise InputError(f"strip {k}: expected (N, 3) points, got shape {x.shape}")
        if sig[k] is not None and sig[k].shape != x.shape:
            raise InputError(f"strip {k}: sigma has shape {sig[k].shape}, points {x.shape}")
    in_overlap, spacing = overlap_mask(xyz)
    ok = [np.isfinite(x).all(axis=1) & m for x, m in zip(xyz, in_overlap)]
    jobs = [k for k in range(len(xyz)) if ok[k].sum() >= max(params.knn, params.min_points)]
    results = _segment_strips([(xyz[k][ok[k]], None if sig[k] is None else sig[k][ok[k]]) for k in jobs],
                              params, progress.sub(0.0, 0.9))
    segs, labels = [None] * len(xyz), []
    for k, x in enumerate(xyz):
        labels.append(np.full(x.shape[0], -1, np.int64))
    for k, (sub_lab, seg, noise) in zip(jobs, results):
        labels[k][np.flatnonzero(ok[k])] = sub_lab
        segs[k] = seg
        if noise is not None and noise > 1.0:
            progress.info(f"strip {k}: even the smoothest local plane fits scatter {noise:.1f} times the given "
                          "point accuracy: the accuracies are optimistic, so planes are missed or split; "
                          "give larger ones")
    progress.update(0.92, "matching planes across strips")
    # footprint cells: at least overlap_cell_m, and large enough to hold a few points of each strip
    cell = max(params.overlap_cell_m, 2.5 * spacing)
    lo = np.min([x[lab >= 0, :2].min(axis=0) for x, lab, s in zip(xyz, labels, segs) if s is not None]
                or [np.zeros(2)], axis=0) - cell
    hi = np.max([x[lab >= 0, :2].max(axis=0) for x, lab, s in zip(xyz, labels, segs) if s is not None]
                or [np.zeros(2)], axis=0)
    grid = (lo[0], lo[1], int((hi[1] - lo[1]) / cell) + 2)
    cells = [(_cells(x, lab, cell, grid) if s is not None else None) for x, lab, s in zip(xyz, labels, segs)]
    groups = _tie_groups(segs, _match(segs, cells, params), params)
    order = [np.argsort(lab, kind="stable") for lab in labels]
    starts = [np.searchsorted(lab[o], np.arange(0 if s is None else s["cnt"].size + 1)) for lab, o, s in
              zip(labels, order, segs)]
    planes = []
    for grp in groups:
        members, moments = _shared_members(grp, xyz, segs, order, starts, cell, params)
        if len(members) >= 2:
            planes.append(make_plane(0, "auto", xyz, members, moments=moments))
    planes.sort(key=lambda p: -p.n_points)
    for i, p in enumerate(planes):
        p.plane_id = i + 1
    progress.update(1.0, f"{len(planes)} tie planes")
    return planes


def _shared_members(grp, xyz, segs, order, starts, cell, params):
    """A tie group's points per strip, only in the footprint cells that every strip of the
    group covers: there all strips see the same surface, so their planes agree even on
    smooth, not exactly planar, terrain. When that leaves a strip too few points (a small face
    and the strips' offsets), half-size cells grown by one are used instead, if every strip
    then keeps 70 % of its points (all strips see the face). While a strip is still left with
    fewer than min_points the least covering strip drops out. Returns
    (members, moments), moments only for strips that kept all their points."""
    members = {}
    for k, lst in grp.items():
        members[k] = np.sort(np.concatenate([order[k][starts[k][i]:starts[k][i + 1]] for i in lst]))
    allxy = np.concatenate([xyz[k][m, :2] for k, m in members.items()])
    lo = allxy.min(axis=0) - cell
    grids = []
    for c, grow in ((cell, False), (0.5 * cell, True)):
        rows = int((allxy[:, 1].max() - lo[1]) / c) + 3
        keys = {}
        for k, m in members.items():
            ij = np.floor((xyz[k][m, :2] - lo) / c).astype(np.int64)
            keys[k] = ij[:, 0] * rows + ij[:, 1]
        ring = np.array([dx * rows + dy for dx in (-1, 0, 1) for dy in (-1, 0, 1)]) if grow else np.zeros(1, int)
        grids.append((keys, ring))
    strips = list(grp)
    while len(strips) >= 2:
        for (keys, ring), least in zip(grids, (0.0, 0.7)):
            u, c = np.unique(np.concatenate([np.unique(keys[k]) for k in strips]), return_counts=True)
            common = np.unique((u[c == len(strips)][:, None] + ring[None, :]).ravel())
            keep = {k: np.isin(keys[k], common) for k in strips}
            worst = min(strips, key=lambda k: keep[k].sum())
            ok = keep[worst].sum() >= params.min_points and min(keep[k].mean() for k in strips) >= least
            if ok:
                break
        if ok:
            break
        strips.remove(worst)
    if len(strips) < 2:
        return {}, {}
    out, moments = {}, {}
    for k in strips:
        if keep[k].all():
            sg = segs[k]
            for i in grp[k]:
                cur = (sg["cnt"][i], sg["mu"][i], sg["m"][i])
                moments[k] = cur if k not in moments else _combine(*moments[k], *cur)
        out[k] = members[k][keep[k]]
    return out, moments


def combine_planes(xyz, *lists):
    """Join plane lists in priority order (e.g. control, regions, auto): a plane sharing more
    than 10 % of a strip's points with an earlier one is dropped, smaller overlaps leave that
    plane; ids are renumbered from 1."""
    taken = [dict() for _ in range(len(xyz))]
    out = []
    for lst in lists:
        for p in lst:
            if not p.members:
                out.append(p)
                continue
            members, drop = {}, False
            for k, idx in p.members.items():
                t = taken[k].get("idx")
                shared = np.isin(idx, t) if t is not None else np.zeros(len(idx), bool)
                if shared.mean() > 0.1:
                    drop = True
                    break
                members[k] = idx[~shared]
            if drop:
                continue
            if any(len(members[k]) != len(p.members[k]) for k in members):
                q = make_plane(p.plane_id, p.source, xyz, members, p.name, p.control)
                if p.source == "control":
                    q.normal, q.d = p.normal, p.d
                p = q
            for k, idx in p.members.items():
                t = taken[k].get("idx")
                taken[k]["idx"] = idx if t is None else np.union1d(t, idx)
            out.append(p)
    for i, p in enumerate(out):
        p.plane_id = i + 1
    return out


# --- control planes ---------------------------------------------------------------------------
CONTROL_FORMAT = """\
Control planes: JSON or CSV.

JSON: {"frame": F, "planes": [...]} or a bare list of planes (F = "ecef"). A plane is either
  {"id": "hall", "normal": [s1, s2, s3], "d": s4, "sigma_angle_deg": 0.01, "sigma_d_m": 0.01,
   "fixed": false, "footprint": [[x, y], ...]}        (known plane, in frame F)
or {"id": "P2", "points": [[x, y, z], ...], "sigma_m": 0.01, "fixed": false}
                                                     (3+ surveyed points in the strip CRS, ellipsoidal heights).
  F (for the whole file or per plane, key "frame"): "ecef" (WGS84 Earth-centred), "local"
  (the block's frame L that StripCal reports) or {"lat_deg", "lon_deg", "h_m"} (the origin of
  an east-north-up frame). "footprint" (strip CRS, optional) limits the points that belong to it.
CSV (surveyed points): header id,x,y,z[,sigma_m]; one row per point, grouped by id.
"""


def _ctl_err(path, pid, msg):
    return InputError(f"{os.path.basename(path)}: control plane {pid!r}: {msg}")


def _frame_rotation(path, pid, spec, frame):
    """(R_F->e, origin_F in ECEF) for a frame spec of a control-plane file."""
    from .georeferencing import LocalFrame

    if spec == "ecef":
        return np.eye(3), np.zeros(3)
    if spec == "local":
        return frame.r_l2e, frame.origin
    if isinstance(spec, dict) and {"lat_deg", "lon_deg"} <= set(spec):
        f = LocalFrame(np.radians(float(spec["lat_deg"])), np.radians(float(spec["lon_deg"])),
                       float(spec.get("h_m", 0.0)))
        return f.r_l2e, f.origin
    raise _ctl_err(path, pid, f"frame {spec!r} is not 'ecef', 'local' or {{'lat_deg', 'lon_deg', 'h_m'}}")


def _footprint_to_local(fp, n, d, tr, frame):
    """Strip-CRS polygon vertices -> frame L east/north on the plane (along the local vertical)."""
    fp = np.asarray(fp, dtype=float)
    p0 = frame.from_ecef(tr.to_ecef(fp[:, 0], fp[:, 1], np.zeros(len(fp))))
    p1 = frame.from_ecef(tr.to_ecef(fp[:, 0], fp[:, 1], np.full(len(fp), 100.0)))
    v = p1 - p0
    den = v @ n
    s = np.where(np.abs(den) > 1e-9, -(p0 @ n + d) / np.where(np.abs(den) > 1e-9, den, 1.0), 0.0)
    return (p0 + s[:, None] * v)[:, :2]


def read_control_planes(path, frame, crs_wkt, fixed=None):
    """Known planes from a JSON/CSV file (format: CONTROL_FORMAT) in frame L, source "control",
    without points (attach them with :func:`plugin.core.regions.attach_control`).
    ``fixed`` overrides every plane's "fixed" flag when not None."""
    from .georeferencing import CrsTransformer

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such control-plane file")
    entries, frame_spec = _read_control_entries(path)
    tr = CrsTransformer(crs_wkt)
    r_e2l = frame.rot_from_ecef()
    out = []
    for i, e in enumerate(entries):
        if not isinstance(e, dict):
            raise InputError(f"{os.path.basename(path)}: entry {i + 1} is not an object")
        pid = e.get("id", i + 1)
        is_fixed = bool(e.get("fixed", False)) if fixed is None else bool(fixed)
        if "points" in e:
            pts = np.asarray(e["points"], dtype=float)
            if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 3 or not np.isfinite(pts).all():
                raise _ctl_err(path, pid, f"'points' must be 3 or more [x, y, z] rows, got shape {pts.shape}")
            sig = float(e.get("sigma_m", 0.01))
            if not sig > 0:
                raise _ctl_err(path, pid, f"sigma_m must be > 0, got {sig}")
            loc = frame.from_ecef(tr.to_ecef(pts[:, 0], pts[:, 1], pts[:, 2]))
            n, d, s0, mu = fit_plane(loc)
            q = loc - mu
            lam = sym_eigvals(np.array([np.dot(q[:, a], q[:, b]) for a, b in _PAIRS]))
            if lam[1] < 1e-6 * max(lam[2], 1e-12) or lam[1] < 1e-8:
                raise _ctl_err(path, pid, "the surveyed points are (nearly) collinear: they do not define a plane")
            ctl = {"fixed": is_fixed, "sigma_angle": float(sig / np.sqrt(lam[1])),
                   "sigma_d": float(sig / np.sqrt(pts.shape[0])), "centroid": mu, "id": pid,
                   "residual_rms_m": float(np.sqrt(np.mean((loc @ n + d) ** 2)))}
            fp = convex_hull(loc[:, :2])
        elif "normal" in e and "d" in e:
            nf = np.asarray(e["normal"], dtype=float)
            if nf.shape != (3,) or not np.isfinite(nf).all() or np.linalg.norm(nf) < 1e-9:
                raise _ctl_err(path, pid, f"'normal' must be three finite numbers, not all zero, got {e['normal']!r}")
            df = float(e["d"]) / np.linalg.norm(nf)
            nf = nf / np.linalg.norm(nf)
            rot, org = _frame_rotation(path, pid, e.get("frame", frame_spec), frame)
            ne = rot @ nf
            pe = org + rot @ (-df * nf)
            n = r_e2l @ ne
            pl = frame.from_ecef(pe[None])[0]
            n, d = orient(n, -float(n @ pl))
            d = float(d)
            sa = float(e.get("sigma_angle_deg", 0.0))
            sd = float(e.get("sigma_d_m", 0.0))
            if sa < 0 or sd < 0 or (not is_fixed and (sa == 0 or sd == 0)):
                raise _ctl_err(path, pid, "a weighted control plane needs sigma_angle_deg > 0 and sigma_d_m > 0 "
                                          f"(got {sa}, {sd}); or set \"fixed\": true")
            ctl = {"fixed": is_fixed, "sigma_angle": float(np.radians(sa)), "sigma_d": sd, "id": pid}
            fp = np.empty((0, 2))
            if e.get("footprint") is not None:
                f = np.asarray(e["footprint"], dtype=float)
                if f.ndim != 2 or f.shape[0] < 3 or f.shape[1] < 2:
                    raise _ctl_err(path, pid, f"'footprint' must be 3 or more [x, y] vertices, got shape {f.shape}")
                ctl["footprint_crs"] = f[:, :2]
                fp = _footprint_to_local(f[:, :2], n, d, tr, frame)
        else:
            raise _ctl_err(path, pid, "needs either 'points' or 'normal' and 'd'")
        out.append(Plane(plane_id=i + 1, normal=np.asarray(n, float), d=float(d), source="control", sigma0=0.0,
                         footprint=fp, control=ctl, name=str(pid)))
    if not out:
        raise InputError(f"{path}: holds no control planes")
    return out


def _read_control_entries(path):
    if path.lower().endswith(".csv"):
        import csv

        groups = {}
        with open(path, newline="", encoding="utf-8") as fh:
            rd = csv.DictReader(fh)
            need = {"id", "x", "y", "z"}
            if not rd.fieldnames or not need <= {c.strip().lower() for c in rd.fieldnames}:
                raise InputError(f"{path}: a control-plane CSV needs the header id,x,y,z[,sigma_m]; "
                                 f"got {rd.fieldnames}")
            for line, row in enumerate(rd, start=2):
                row = {k.strip().lower(): v for k, v in row.items() if k}
                try:
                    xyz = [float(row["x"]), float(row["y"]), float(row["z"])]
                    sig = float(row["sigma_m"]) if row.get("sigma_m") not in (None, "") else None
                except ValueError:
                    raise InputError(f"{path}: line {line}: x, y, z (and sigma_m) must be numbers") from None
                g = groups.setdefault(row["id"].strip(), {"id": row["id"].strip(), "points": []})
                g["points"].append(xyz)
                if sig is not None:
                    g["sigma_m"] = sig
        return list(groups.values()), "ecef"
    try:
        with open(path, encoding="utf-8") as fh:
            doc = json.load(fh)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno}); "
                         "control planes are JSON or CSV (see the format in the docs)") from None
    if isinstance(doc, dict):
        return doc.get("planes", []), doc.get("frame", "ecef")
    if isinstance(doc, list):
        return doc, "ecef"
    raise InputError(f"{path}: expected a list of planes or {{\"planes\": [...]}}")


# --- geometry check ---------------------------------------------------------------------------
def geometry_check(planes, n_strips, strip_names=None):
    """Data-level check of a plane set: slope/aspect distributions (all and per strip), strip
    pairs sharing planes, slope classes, the observability of horizontal shifts, warnings
    and a verdict. JSON-able (degrees at this boundary)."""
    names = list(strip_names) if strip_names else [f"strip {k}" for k in range(n_strips)]
    slopes = np.array([p.slope_deg for p in planes]) if planes else np.empty(0)
    aspects = np.array([p.aspect_deg for p in planes]) if planes else np.empty(0)
    npts = np.array([p.n_points for p in planes]) if planes else np.empty(0)
    sectors = ("N", "NE", "E", "SE", "S", "SW", "W", "NW")

    def sector_counts(sel):
        sel = sel & (slopes >= FLAT_SLOPE_DEG)
        idx = (np.floor(((aspects[sel] + 22.5) % 360.0) / 45.0)).astype(int)
        c = np.bincount(idx, minlength=8)
        return {s: int(v) for s, v in zip(sectors, c)}

    def slope_counts(sel):
        return {name: int(((slopes >= lo) & (slopes < hi) & sel).sum()) for name, lo, hi in SLOPE_CLASSES_DEG}

    everything = np.ones(len(planes), bool)
    per_strip = []
    for k in range(n_strips):
        sel = np.array([k in p.members for p in planes], bool) if planes else np.zeros(0, bool)
        per_strip.append({"strip": names[k], "n_planes": int(sel.sum()),
                          "n_points": int(sum(len(p.members[k]) for p in planes if k in p.members)),
                          "slope_classes": slope_counts(sel), "aspect_sectors": sector_counts(sel)})
    pairs = []
    for a in range(n_strips):
        for b in range(a + 1, n_strips):
            shared = [p for p in planes if a in p.members and b in p.members]
            if shared:
                pairs.append({"strips": [names[a], names[b]], "n_planes": len(shared),
                              "n_points": int(sum(len(p.members[a]) + len(p.members[b]) for p in shared)),
                              "n_sloped": int(sum(p.slope_deg >= FLAT_SLOPE_DEG for p in shared))})
    # horizontal shifts are seen through the horizontal parts of the normals: M = sum w n_h n_h^T
    m = np.zeros((2, 2))
    for p, w in zip(planes, npts):
        nh = np.asarray(p.normal[:2], float)
        m += np.sqrt(w) * np.outer(nh, nh)
    ev, evec = np.linalg.eigh(m)
    weak_az = float(np.degrees(np.arctan2(evec[0, 0], evec[1, 0])) % 180.0)
    ratio = float(ev[0] / ev[1]) if ev[1] > 0 else 0.0
    sloped = slopes >= FLAT_SLOPE_DEG
    n_sectors = int(sum(v > 0 for v in sector_counts(everything).values()))
    warnings = []
    if not planes:
        warnings.append("no tie planes: nothing can be determined; the strips may not overlap or the scene has "
                        "no planar surfaces (draw regions or relax planes.max_sigma_m)")
    elif not sloped.any():
        warnings.append(f"{FLAT_ONLY_WARNING} (all {len(planes)} planes slope less than {FLAT_SLOPE_DEG:g} deg); "
                        "only the roll and the range bias are seen: add sloped roofs or terrain facing several "
                        "directions")
    else:
        if sloped.sum() < 3 or n_sectors < 2 or ratio < 0.05:
            warnings.append(
                f"sloped planes ({int(sloped.sum())}) face {n_sectors} of 8 directions: horizontal shifts towards "
                f"azimuth {weak_az:.0f}/{weak_az + 180:.0f} deg are barely seen, so pitch and heading bore-sight "
                "angles are weakly determined; add planes sloping in other directions")
    for s in per_strip:
        if s["n_planes"] == 0 and n_strips > 1:
            warnings.append(f"{s['strip']} shares no tie plane with another strip: it adds nothing to the calibration")
    verdict = "good: sloped planes facing several directions in the overlaps" if not warnings else warnings[0]
    return {
        "n_planes": len(planes),
        "n_points": int(npts.sum()) if npts.size else 0,
        "by_source": {s: int(sum(p.source == s for p in planes)) for s in ("auto", "region", "control")},
        "slope_classes": slope_counts(everything),
        "slope_histogram_deg": {"edges": [0, 5, 10, 15, 20, 30, 45, 60, 90],
                                "counts": np.histogram(slopes, bins=[0, 5, 10, 15, 20, 30, 45, 60, 90.01])[0].tolist()},
        "aspect_sectors": sector_counts(everything),
        "n_aspect_sectors": n_sectors,
        "horizontal_observability": {"eigen_ratio": ratio, "weak_azimuth_deg": weak_az},
        "per_strip": per_strip,
        "strip_pairs": pairs,
        "flat_only": bool(planes) and not sloped.any(),
        "warnings": warnings,
        "verdict": verdict,
    }


def format_geometry_check(check):
    """The geometry check as text lines for the console."""
    lines = [f"{check['n_planes']} tie planes, {check['n_points']:,} points "
             f"({', '.join(f'{k} {v}' for k, v in check['by_source'].items() if v)})"]
    lines.append("slopes: " + ", ".join(f"{k} {v}" for k, v in check["slope_classes"].items()))
    lines.append("aspects (sloped planes): " + ", ".join(f"{k} {v}" for k, v in check["aspect_sectors"].items()))
    for s in check["per_strip"]:
        lines.append(f"  {s['strip']}: {s['n_planes']} planes, {s['n_points']:,} points")
    for pr in check["strip_pairs"]:
        lines.append(f"  {pr['strips'][0]} / {pr['strips'][1]}: {pr['n_planes']} shared planes "
                     f"({pr['n_sloped']} sloped), {pr['n_points']:,} points")
    lines.append("verdict: " + check["verdict"])
    lines += [f"warning: {w}" for w in check["warnings"][1:]]
    return "\n".join(lines)


# --- GeoPackage --------------------------------------------------------------------------------
GPKG_LAYER = "tie_planes"
GPKG_FIELDS = (("plane_id", "int"), ("n_points", "int"), ("n_strips", "int"), ("strips", "str"),
               ("s1", "real"), ("s2", "real"), ("s3", "real"), ("s4", "real"), ("sigma0_m", "real"),
               ("slope_deg", "real"), ("aspect_deg", "real"), ("source", "str"))


def footprint_to_crs(plane, frame, transformer):
    """A plane's footprint (L east/north) as strip-CRS x, y: vertices lifted onto the plane
    (mean height for vertical planes), L -> ECEF -> CRS."""
    fp = np.asarray(plane.footprint, dtype=float)
    if fp.shape[0] == 0:
        return fp
    n, d = plane.normal, plane.d
    if abs(n[2]) > 1e-6:
        z = -(d + fp @ n[:2]) / n[2]
    else:
        z = np.zeros(len(fp))
    e, nn, _ = transformer.from_ecef(frame.to_ecef(np.column_stack([fp, z])))
    return np.column_stack([e, nn])


def write_planes_gpkg(path, planes, frame, crs_wkt, strip_names=None):
    """GeoPackage layer ``tie_planes``: one feature per plane, footprint polygon in the strip
    CRS, fields GPKG_FIELDS; written to a temporary name, then renamed."""
    from osgeo import ogr, osr

    from .georeferencing import CrsTransformer

    path = os.fspath(path)
    tr = CrsTransformer(crs_wkt)
    names = list(strip_names) if strip_names else None
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise OutputError(f"{path}: the folder {folder} does not exist")
    tmp = os.path.join(folder, f".{os.path.basename(path)}.tmp-{os.getpid()}.gpkg")
    drv = ogr.GetDriverByName("GPKG")
    if os.path.exists(tmp):
        drv.DeleteDataSource(tmp)
    ds = drv.CreateDataSource(tmp)
    if ds is None:
        raise OutputError(f"{path}: cannot create a GeoPackage in {folder}")
    try:
        srs = osr.SpatialReference()
        srs.ImportFromWkt(tr.wkt)
        lyr = ds.CreateLayer(GPKG_LAYER, srs, ogr.wkbPolygon)
        types = {"int": ogr.OFTInteger, "real": ogr.OFTReal, "str": ogr.OFTString}
        for fname, ftype in GPKG_FIELDS:
            lyr.CreateField(ogr.FieldDefn(fname, types[ftype]))
        lyr.StartTransaction()
        for p in planes:
            f = ogr.Feature(lyr.GetLayerDefn())
            strips = [names[k] if names else str(k) for k in p.strips]
            vals = {"plane_id": int(p.plane_id), "n_points": p.n_points, "n_strips": p.n_strips,
                    "strips": ",".join(strips), "s1": float(p.normal[0]), "s2": float(p.normal[1]),
                    "s3": float(p.normal[2]), "s4": float(p.d), "sigma0_m": float(p.sigma0),
                    "slope_deg": p.slope_deg, "aspect_deg": p.aspect_deg, "source": p.source}
            for k, v in vals.items():
                if isinstance(v, float) and not np.isfinite(v):
                    f.SetFieldNull(k)
                else:
                    f.SetField(k, v)
            ring_xy = footprint_to_crs(p, frame, tr)
            if ring_xy.shape[0] >= 3:
                ring = ogr.Geometry(ogr.wkbLinearRing)
                for x, y in np.vstack([ring_xy, ring_xy[:1]]):
                    ring.AddPoint_2D(float(x), float(y))
                poly = ogr.Geometry(ogr.wkbPolygon)
                poly.AddGeometry(ring)
                f.SetGeometry(poly)
            lyr.CreateFeature(f)
        lyr.CommitTransaction()
    finally:
        ds = None
    try:
        os.replace(tmp, path)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({exc.strerror})") from exc
    return path
