"""Tie planes: the Plane record, its parameters, and plane fitting from moments."""

import functools
from dataclasses import dataclass, field, fields

import numpy as np

from ..errors import ConfigError, GeometryError

# packed symmetric 3x3: xx, xy, xz, yy, yz, zz
_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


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
    return _scatter_columns([np.array(points[:, c], dtype=float) for c in range(3)], labels, n_labels)


def _scatter_columns(cols, labels, n_labels):
    """:func:`_scatter` of the points as three float64 columns, which it overwrites (with the
    points less their label's mean): the temporaries of one coordinate at a time."""
    cnt = np.bincount(labels, minlength=n_labels).astype(float)
    safe = np.maximum(cnt, 1.0)
    mu = np.stack([np.bincount(labels, c, n_labels) for c in cols], axis=1) / safe[:, None]
    for k, c in enumerate(cols):
        c -= mu[labels, k]
    m = np.stack([np.bincount(labels, cols[i] * cols[j], n_labels) for i, j in _PAIRS], axis=1)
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
