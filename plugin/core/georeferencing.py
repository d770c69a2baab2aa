"""The geo-referencing model (seed eq. 1 and 6) under StripCal's frame conventions.

The conventions are a contract, written once in docs/CONVENTIONS.md; everything here
follows them and every other module uses these functions rather than its own rotations.

* Body frame b (IMU): x forward, y right, z down. Navigation frame n: local NED.
* R_b^n = R_z(heading) R_y(pitch) R_x(roll), right-handed elementary rotations.
* R_n^e(lat, lon) as in :func:`r_n2e`.
* Scanner: r_s = rho [0, sin(theta), cos(theta)], theta positive to starboard.
* r_b = l_b + R_bore R_s^b r_s with R_bore = R_z(kappa) R_y(phi) R_x(omega).
* p_ecef = X_ecef + R_n^e R_b^n r_b.
* rho = rho_measured * (1 + range_scale) + range_bias; theta = theta_measured + scan_angle_bias.

All angles in radians inside the core; degrees only at the user boundary (config, CLI,
JSON, report). Arrays are vectorised over a leading point axis: rotations are (N, 3, 3).
"""

from dataclasses import dataclass, field, replace

import numpy as np

# --- WGS84 -----------------------------------------------------------------------
WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
WGS84_B = WGS84_A * (1.0 - WGS84_F)
WGS84_EP2 = WGS84_E2 / (1.0 - WGS84_E2)


# --- elementary rotations ------------------------------------------------------------
def _stack(rows, shape):
    out = np.empty(shape + (3, 3))
    for i in range(3):
        for j in range(3):
            out[..., i, j] = rows[i][j]
    return out


def rot_x(a):
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return _stack(((o, z, z), (z, c, -s), (z, s, c)), a.shape)


def rot_y(a):
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return _stack(((c, z, s), (z, o, z), (-s, z, c)), a.shape)


def rot_z(a):
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return _stack(((c, -s, z), (s, c, z), (z, z, o)), a.shape)


def matmul(a, b):
    """Batched a @ b for (..., 3, 3) stacks, bit-reproducible (einsum, not BLAS)."""
    return np.einsum("...ij,...jk->...ik", a, b)


def rpy_matrix(roll, pitch, heading):
    """R = R_z(heading) R_y(pitch) R_x(roll): R_b^n, R_s^b and R_bore all use it."""
    return matmul(matmul(rot_z(heading), rot_y(pitch)), rot_x(roll))


def r_b2n(roll, pitch, heading):
    """Body to navigation (NED) rotation R_b^n."""
    return rpy_matrix(roll, pitch, heading)


def r_bore(omega, phi, kappa):
    """Bore-sight rotation R_bore = R_z(kappa) R_y(phi) R_x(omega)."""
    return rpy_matrix(omega, phi, kappa)


def rpy_from_matrix(r):
    """Inverse of :func:`rpy_matrix`: (roll, pitch, heading) in radians."""
    r = np.asarray(r, dtype=float)
    roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    pitch = -np.arcsin(np.clip(r[..., 2, 0], -1.0, 1.0))
    heading = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    return roll, pitch, heading


def r_n2e(lat, lon):
    """NED navigation frame to ECEF at geodetic latitude/longitude (radians)."""
    lat = np.asarray(lat, dtype=float)
    lon = np.asarray(lon, dtype=float)
    sl, cl = np.sin(lat), np.cos(lat)
    so, co = np.sin(lon), np.cos(lon)
    z = np.zeros_like(lat)
    return _stack(
        (
            (-sl * co, -so, -cl * co),
            (-sl * so, co, -cl * so),
            (cl, z, -sl),
        ),
        lat.shape,
    )


def r_enu2e(lat, lon):
    """Local east-north-up to ECEF (columns: east, north, up)."""
    rn = r_n2e(lat, lon)
    out = np.empty_like(rn)
    out[..., :, 0] = rn[..., :, 1]
    out[..., :, 1] = rn[..., :, 0]
    out[..., :, 2] = -rn[..., :, 2]
    return out


# --- geodesy -----------------------------------------------------------------------
def geodetic_to_ecef(lat, lon, h):
    """WGS84 geodetic (radians, metres) to ECEF (N, 3)."""
    lat = np.asarray(lat, dtype=float)
    lon = np.asarray(lon, dtype=float)
    h = np.asarray(h, dtype=float)
    sl = np.sin(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sl * sl)
    x = (n + h) * np.cos(lat) * np.cos(lon)
    y = (n + h) * np.cos(lat) * np.sin(lon)
    z = (n * (1.0 - WGS84_E2) + h) * sl
    return np.stack([x, y, z], axis=-1)


def ecef_to_geodetic(xyz):
    """ECEF (N, 3) to WGS84 geodetic (lat, lon in radians, h in metres).

    Bowring's formula started from the reduced latitude of the point and iterated once,
    with the reduced latitude kept as a normalised (sin, cos) pair (no trigonometry inside
    the iteration): 6e-16 rad and 1e-8 m (the float64 rounding of ECEF) for heights from
    -10 km to 40 000 km."""
    xyz = np.asarray(xyz, dtype=float)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    lon = np.arctan2(y, x)
    p = np.sqrt(x * x + y * y)
    sb, cb = WGS84_A * z, WGS84_B * p
    for last in (False, True):
        r = np.sqrt(sb * sb + cb * cb)
        sb /= r
        cb /= r
        num = z + (WGS84_EP2 * WGS84_B) * (sb * sb * sb)
        den = p - (WGS84_E2 * WGS84_A) * (cb * cb * cb)
        if not last:
            sb, cb = WGS84_B * num, WGS84_A * den   # tan(beta) = (1 - f) tan(lat)
    lat = np.arctan2(num, den)
    r = np.sqrt(num * num + den * den)
    sl = num / r
    h = p * (den / r) + z * sl - WGS84_A * np.sqrt(1.0 - WGS84_E2 * sl * sl)
    return lat, lon, h


#: side of the tiles of :meth:`CrsTransformer.local`, metres (converted to the CRS's units)
TILE_M = 4096.0
#: a tile's polynomial models are used only where they reproduce PROJ to this, metres
TILE_TOLERANCE_M = 5e-8
_TILE_DEGREE = 4
_TILE_FIT_NODES = 8     # Chebyshev nodes per axis the models are fitted to
_TILE_CHECK_NODES = 9   # equispaced nodes per axis, edges included, they are checked on
_TILE_MARGIN = 0.125    # the forward model's box extends the tile's image by this share per side
_TILE_SCAN_MAX = 64     # more tiles than this in one call: grouped with np.unique


def _pyproj_transformers(src_wkt, geo_wkt):
    """(to geographic, from geographic) pyproj Transformers built from the same WKT, or None
    when pyproj is not importable or does not read the CRS."""
    try:
        import pyproj
    except ImportError:
        return None
    try:
        src, geo = pyproj.CRS.from_wkt(src_wkt), pyproj.CRS.from_wkt(geo_wkt)
        return (pyproj.Transformer.from_crs(src, geo, always_xy=True),
                pyproj.Transformer.from_crs(geo, src, always_xy=True))
    except pyproj.exceptions.ProjError:
        return None


def _osr_points(ct, a, b):
    """osr TransformPoints of coordinate arrays a, b: the first two outputs as arrays."""
    from itertools import chain

    out = ct.TransformPoints(np.column_stack([a, b]))
    flat = np.fromiter(chain.from_iterable(out), dtype=float, count=3 * len(out))
    return flat[0::3].copy(), flat[1::3].copy()


class CrsTransformer:
    """Projected (or geographic) CRS with ellipsoidal heights <-> ECEF, through PROJ.

    The map projection runs in PROJ through pyproj when it is importable (``backend``
    "pyproj": vectorised on numpy arrays, several times faster) and through GDAL/osr
    otherwise ("osr"); both start from the same WKT and the same WGS84 geographic CRS
    (tests/test_crs_fast.py: they agree to well below 0.1 mm). ``backend="osr"`` forces osr.

    Heights in the LAS files are taken as ellipsoidal (WGS84 or the datum's ellipsoid,
    which for ETRS89/NAD83(2011)-class datums differs from WGS84 by centimetres at most).
    Only the horizontal part of the CRS is used; a compound CRS's vertical part is ignored
    and said so in ``warning``.
    """

    def __init__(self, crs_wkt, backend="auto"):
        import threading

        from osgeo import osr

        from .errors import CrsError

        if backend not in ("auto", "pyproj", "osr"):
            raise ValueError(f"backend must be 'auto', 'pyproj' or 'osr', got {backend!r}")
        if not crs_wkt:
            raise CrsError("no CRS: the strips carry none and none was given (use --crs EPSG:XXXX)")
        src = osr.SpatialReference()
        try:
            ok = src.SetFromUserInput(str(crs_wkt))
        except RuntimeError as exc:  # osr raises when exceptions are enabled
            raise CrsError(f"cannot understand the CRS {str(crs_wkt)[:80]!r}: {exc}") from exc
        if ok != 0:
            raise CrsError(f"cannot understand the CRS {str(crs_wkt)[:80]!r}")
        self.warning = None
        if src.IsCompound():
            self.warning = "compound CRS: vertical part ignored, heights taken as ellipsoidal"
            src = src.Clone()
            src.StripVertical()
        src.SetAxisMappingStrategy(osr.OAMS_TRADITIONAL_GIS_ORDER)
        geo = osr.SpatialReference()
        geo.SetWellKnownGeogCS("WGS84")
        geo.SetAxisMappingStrategy(osr.OAMS_TRADITIONAL_GIS_ORDER)
        self.srs = src
        self.wkt = src.ExportToWkt()
        self.is_geographic = bool(src.IsGeographic())
        self._to_geo = osr.CoordinateTransformation(src, geo)
        self._from_geo = osr.CoordinateTransformation(geo, src)
        self._pyproj = None if backend == "osr" else _pyproj_transformers(self.wkt, geo.ExportToWkt())
        if backend == "pyproj" and self._pyproj is None:
            raise CrsError(f"pyproj is not importable or does not read the CRS {self.wkt[:80]!r}")
        self.backend = "osr" if self._pyproj is None else "pyproj"
        #: metres per horizontal CRS unit (for a geographic CRS: per angular unit on the equator)
        self.unit_m = WGS84_A * src.GetAngularUnits() if self.is_geographic else src.GetLinearUnits()
        self._tile_side = TILE_M / self.unit_m
        self._tiles = {}
        self._lock = threading.Lock()   # osr transformations are not thread-safe

    def _lonlat(self, x, y):
        """lon, lat (degrees) of CRS coordinates (float64 arrays)."""
        if self._pyproj is not None:
            return self._pyproj[0].transform(x, y)
        with self._lock:
            return _osr_points(self._to_geo, x, y)

    def _xy(self, lon_deg, lat_deg):
        if self._pyproj is not None:
            return self._pyproj[1].transform(lon_deg, lat_deg)
        with self._lock:
            return _osr_points(self._from_geo, lon_deg, lat_deg)

    def to_geodetic(self, x, y):
        """Easting/northing (or lon/lat degrees) to lat, lon in radians."""
        x = np.asarray(x, dtype=float).ravel()
        y = np.asarray(y, dtype=float).ravel()
        if x.size == 0:
            return np.empty(0), np.empty(0)
        lon, lat = self._lonlat(x, y)
        return np.radians(lat), np.radians(lon)

    def from_geodetic(self, lat, lon):
        lat = np.asarray(lat, dtype=float).ravel()
        lon = np.asarray(lon, dtype=float).ravel()
        if lat.size == 0:
            return np.empty(0), np.empty(0)
        e, n = self._xy(np.degrees(lon), np.degrees(lat))
        return np.asarray(e, dtype=float), np.asarray(n, dtype=float)

    def to_ecef(self, x, y, z):
        lat, lon = self.to_geodetic(x, y)
        return geodetic_to_ecef(lat, lon, np.asarray(z, dtype=float).ravel())

    def from_ecef(self, xyz):
        lat, lon, h = ecef_to_geodetic(xyz)
        e, n = self.from_geodetic(lat, lon)
        return e, n, h

    # -- per-tile polynomial models of the projection ------------------------------------
    def tile_side(self):
        """Side of the tiles of :meth:`local`, in CRS units (TILE_M when it was made)."""
        return self._tile_side

    def tile(self, ix, iy):
        """The :class:`TileModel` of tile (ix, iy), the square [ix, ix + 1) x [iy, iy + 1)
        times :meth:`tile_side`; None where polynomials do not reproduce PROJ to
        TILE_TOLERANCE_M. Fitted once per tile and kept."""
        key = (int(ix), int(iy))
        if key not in self._tiles:
            self._tiles[key] = TileModel.fit(self, *key)
        return self._tiles[key]

    def local(self, x, y):
        """:class:`LocalGeodetic` of the points (x, y): their latitude/longitude, and CRS
        coordinates of positions near them, from their tiles' polynomial models."""
        return LocalGeodetic(self, x, y)


def _exponents(degree):
    """(i, j) of the monomials u^i v^j of total degree <= degree, Horner order."""
    return [(i, j) for j in range(degree + 1) for i in range(degree + 1 - j)]


def _poly(c, u, v, degree=_TILE_DEGREE):
    """sum c_k u^i v^j over _exponents(degree): Horner in u inside Horner in v."""
    k = dict(zip(_exponents(degree), c))
    acc = np.full_like(u, k[(0, degree)])
    for j in range(degree - 1, -1, -1):
        top = degree - j
        p = u * k[(top, j)]
        p += k[(top - 1, j)]
        for i in range(top - 2, -1, -1):
            p *= u
            p += k[(i, j)]
        acc *= v
        acc += p
    return acc


def _fit_poly(u, v, values, degree=_TILE_DEGREE):
    a = np.column_stack([u ** i * v ** j for i, j in _exponents(degree)])
    return np.linalg.lstsq(a, values, rcond=None)[0]


def _wrap(a):
    return (a + np.pi) % (2.0 * np.pi) - np.pi


class TileModel:
    """Polynomials reproducing PROJ on one tile of a CRS, both ways.

    Inverse: lat = lat_c + P(u, v), lon = lon_c + Q(u, v) with (u, v) the tile's CRS
    coordinates scaled to [-1, 1]. Forward: x = x_c + F(s, t), y = y_c + G(s, t) on a
    latitude/longitude box holding the tile's image with a margin, (s, t) scaled to
    [-1, 1] on it. Total degree 4, least squares on Chebyshev nodes, accepted only when
    both reproduce PROJ to TILE_TOLERANCE_M on a grid of other nodes that includes the
    edges (for a smooth projection over 4 km the truncation is of order 1e-12 m)."""

    def __init__(self, centre, half, geo_centre, c_inv, box, c_fwd, error_m):
        self.centre, self.half, self.geo_centre = centre, half, geo_centre
        self.c_inv, self.box, self.c_fwd, self.error_m = c_inv, box, c_fwd, error_m

    @classmethod
    def fit(cls, crs, ix, iy):
        """The model of tile (ix, iy) of ``crs`` (see :meth:`CrsTransformer.tile`), or None."""
        side = crs.tile_side()
        xc, yc, half = (ix + 0.5) * side, (iy + 0.5) * side, 0.5 * side
        g = np.cos((2.0 * np.arange(_TILE_FIT_NODES) + 1.0) * np.pi / (2.0 * _TILE_FIT_NODES))
        q = np.linspace(-1.0, 1.0, _TILE_CHECK_NODES)
        uf, vf = (a.ravel() for a in np.meshgrid(g, g))
        uq, vq = (a.ravel() for a in np.meshgrid(q, q))
        with np.errstate(all="ignore"):
            latc, lonc = (a[0] for a in crs.to_geodetic([xc], [yc]))
            lat, lon = crs.to_geodetic(xc + half * uf, yc + half * vf)
            lat_q, lon_q = crs.to_geodetic(xc + half * uq, yc + half * vq)
            if not (np.isfinite([latc, lonc]).all() and np.isfinite(lat).all() and np.isfinite(lat_q).all()
                    and np.isfinite(lon).all() and np.isfinite(lon_q).all()):
                return None
            c_inv = (_fit_poly(uf, vf, lat - latc), _fit_poly(uf, vf, _wrap(lon - lonc)))
            dlon_q = _wrap(lon_q - lonc)
            err_inv = max(np.max(np.abs(_poly(c_inv[0], uq, vq) - (lat_q - latc))) * WGS84_A,
                          np.max(np.abs(_poly(c_inv[1], uq, vq) - dlon_q) * np.cos(lat_q)) * WGS84_A)
            # forward, on the latitude/longitude box of the tile's image plus a margin
            lo = np.array([lat_q.min(), dlon_q.min()])
            hi = np.array([lat_q.max(), dlon_q.max()])
            mid, rad = 0.5 * (lo + hi), (0.5 + _TILE_MARGIN) * (hi - lo)
            if not (rad > 0).all() or abs(mid[0]) + rad[0] >= 0.5 * np.pi:
                return None
            lat_f, lon_f = mid[0] + rad[0] * uf, lonc + mid[1] + rad[1] * vf
            x, y = crs.from_geodetic(lat_f, lon_f)
            xq, yq = crs.from_geodetic(mid[0] + rad[0] * uq, lonc + mid[1] + rad[1] * vq)
            if not (np.isfinite(x).all() and np.isfinite(y).all() and np.isfinite(xq).all()
                    and np.isfinite(yq).all()):
                return None
            c_fwd = (_fit_poly(uf, vf, x - xc), _fit_poly(uf, vf, y - yc))
            err_fwd = max(np.max(np.abs(_poly(c_fwd[0], uq, vq) - (xq - xc))),
                          np.max(np.abs(_poly(c_fwd[1], uq, vq) - (yq - yc)))) * crs.unit_m
        error = max(err_inv, err_fwd)
        if not error <= TILE_TOLERANCE_M:
            return None
        return cls((xc, yc), half, (latc, lonc), c_inv, (mid[0], lonc + mid[1], 1.0 / rad[0], 1.0 / rad[1]),
                   c_fwd, float(error))

    def inverse(self, x, y):
        """lat, lon (radians) of CRS coordinates on the tile."""
        u = (x - self.centre[0]) * (1.0 / self.half)
        v = (y - self.centre[1]) * (1.0 / self.half)
        lat = _poly(self.c_inv[0], u, v)
        lat += self.geo_centre[0]
        lon = _poly(self.c_inv[1], u, v)
        lon += self.geo_centre[1]
        return lat, lon

    def forward(self, lat, lon):
        """x, y of latitudes/longitudes and the mask of those outside the model's box
        (their x, y are not valid)."""
        s = (lat - self.box[0]) * self.box[2]
        t = (lon - self.box[1]) * self.box[3]
        outside = (np.abs(s) > 1.0) | (np.abs(t) > 1.0)
        x = _poly(self.c_fwd[0], s, t)
        x += self.centre[0]
        y = _poly(self.c_fwd[1], s, t)
        y += self.centre[1]
        return x, y, outside


class LocalGeodetic:
    """Latitude/longitude (``lat``, ``lon``, radians) of points (x, y) of a CRS, and CRS
    coordinates of positions near them (:meth:`from_geodetic`), from each point's tile's
    :class:`TileModel`; exact PROJ on tiles without a model and for positions outside
    their tile's forward box. A point's result depends only on its own coordinates, not
    on the other points given with it."""

    def __init__(self, crs, x, y):
        self._crs = crs
        x = np.asarray(x, dtype=float).ravel()
        y = np.asarray(y, dtype=float).ravel()
        self._groups = self._group(crs, x, y)
        if len(self._groups) == 1 and self._groups[0][1] is None:
            self.lat, self.lon = self._inverse(self._groups[0][0], x, y)
            return
        self.lat, self.lon = np.empty(x.size), np.empty(x.size)
        for model, idx in self._groups:
            self.lat[idx], self.lon[idx] = self._inverse(model, x[idx], y[idx])

    @staticmethod
    def _group(crs, x, y):
        """[(model, index array or None for all)] of the tiles the points fall on."""
        if x.size == 0:
            return []
        side = crs.tile_side()
        ix0, ix1 = int(np.floor(x.min() / side)), int(np.floor(x.max() / side))
        iy0, iy1 = int(np.floor(y.min() / side)), int(np.floor(y.max() / side))
        if ix0 == ix1 and iy0 == iy1:
            return [(crs.tile(ix0, iy0), None)]
        ix = np.floor(x / side)
        iy = np.floor(y / side)
        if (ix1 - ix0 + 1) * (iy1 - iy0 + 1) > _TILE_SCAN_MAX:
            keys, inv = np.unique(np.column_stack([ix, iy]), axis=0, return_inverse=True)
            return [(crs.tile(*k), np.flatnonzero(inv.ravel() == n)) for n, k in enumerate(keys)]
        out = []
        for a in range(ix0, ix1 + 1):
            in_a = ix == a
            for b in range(iy0, iy1 + 1):
                idx = np.flatnonzero(in_a & (iy == b))
                if idx.size:
                    out.append((crs.tile(a, b), idx))
        return out

    def _inverse(self, model, x, y):
        return self._crs.to_geodetic(x, y) if model is None else model.inverse(x, y)

    def _forward(self, model, lat, lon):
        if model is None:
            return self._crs.from_geodetic(lat, lon)
        x, y, outside = model.forward(lat, lon)
        if outside.any():
            x[outside], y[outside] = self._crs.from_geodetic(lat[outside], lon[outside])
        return x, y

    def from_geodetic(self, lat, lon):
        """x, y of positions (lat, lon), one per point and near it (within a few hundred
        metres: farther ones go through PROJ)."""
        lat = np.asarray(lat, dtype=float).ravel()
        lon = np.asarray(lon, dtype=float).ravel()
        if len(self._groups) == 1 and self._groups[0][1] is None:
            return self._forward(self._groups[0][0], lat, lon)
        x, y = np.empty(lat.size), np.empty(lat.size)
        for model, idx in self._groups:
            x[idx], y[idx] = self._forward(model, lat[idx], lon[idx])
        return x, y


@dataclass
class LocalFrame:
    """A local east-north-up Cartesian frame at a geodetic origin (the block centre).

    The adjustment works here: Cartesian, so planes stay planes, and axes a user reads
    (slope/aspect of a normal come straight from its components)."""

    lat0: float
    lon0: float
    h0: float = 0.0

    def __post_init__(self):
        self.origin = geodetic_to_ecef(self.lat0, self.lon0, self.h0)
        self.r_l2e = r_enu2e(self.lat0, self.lon0)  # columns E, N, U in ECEF

    def from_ecef(self, xyz):
        return (np.asarray(xyz, dtype=float) - self.origin) @ self.r_l2e

    def to_ecef(self, xyz_local):
        return np.asarray(xyz_local, dtype=float) @ self.r_l2e.T + self.origin

    def rot_from_ecef(self):
        """R_e^L (3, 3)."""
        return self.r_l2e.T

    def r_n2l(self, lat, lon):
        """Rotation from each point's NED frame into this frame, (N, 3, 3)."""
        return matmul(self.r_l2e.T, r_n2e(lat, lon))


# --- sensor model ------------------------------------------------------------------
@dataclass
class SensorModel:
    """Mounting, lever arm and the systematic-error parameters, in core units.

    lever_arm: body frame, metres. mounting: R_s^b as (roll, pitch, heading) radians.
    boresight: (omega, phi, kappa) radians. range_bias metres, range_scale unitless,
    scan_angle_bias radians."""

    lever_arm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    mounting: np.ndarray = field(default_factory=lambda: np.zeros(3))
    boresight: np.ndarray = field(default_factory=lambda: np.zeros(3))
    range_bias: float = 0.0
    range_scale: float = 0.0
    scan_angle_bias: float = 0.0

    def __post_init__(self):
        self.lever_arm = np.asarray(self.lever_arm, dtype=float).reshape(3)
        self.mounting = np.asarray(self.mounting, dtype=float).reshape(3)
        self.boresight = np.asarray(self.boresight, dtype=float).reshape(3)
        self.range_bias = float(self.range_bias)
        self.range_scale = float(self.range_scale)
        self.scan_angle_bias = float(self.scan_angle_bias)

    def r_sb(self):
        return rpy_matrix(*self.mounting)

    def r_bore(self):
        return r_bore(*self.boresight)

    def r_scanner_to_body(self):
        """R_bore R_s^b (3, 3)."""
        return self.r_bore() @ self.r_sb()

    def replace(self, **kw):
        return replace(self, **kw)

    @classmethod
    def from_degrees(cls, lever_arm=(0, 0, 0), mounting_deg=(0, 0, 0), boresight_deg=(0, 0, 0),
                     range_bias=0.0, range_scale=0.0, scan_angle_bias_deg=0.0):
        return cls(
            lever_arm=np.asarray(lever_arm, dtype=float),
            mounting=np.radians(np.asarray(mounting_deg, dtype=float)),
            boresight=np.radians(np.asarray(boresight_deg, dtype=float)),
            range_bias=range_bias,
            range_scale=range_scale,
            scan_angle_bias=np.radians(scan_angle_bias_deg),
        )


def scanner_vector(rho, theta):
    """r_s = rho [0, sin(theta), cos(theta)] (N, 3)."""
    rho = np.asarray(rho, dtype=float)
    theta = np.asarray(theta, dtype=float)
    return np.stack([np.zeros_like(rho), rho * np.sin(theta), rho * np.cos(theta)], axis=-1)


def true_range_angle(rho_measured, theta_measured, sensor):
    """Apply the systematic errors: (rho, theta) actually flown along."""
    rho = np.asarray(rho_measured, dtype=float) * (1.0 + sensor.range_scale) + sensor.range_bias
    theta = np.asarray(theta_measured, dtype=float) + sensor.scan_angle_bias
    return rho, theta


def body_vector(rho_measured, theta_measured, sensor):
    """r_b = l_b + R_bore R_s^b r_s(rho, theta) (N, 3)."""
    rho, theta = true_range_angle(rho_measured, theta_measured, sensor)
    rs = scanner_vector(rho, theta)
    return sensor.lever_arm + rs @ sensor.r_scanner_to_body().T


def _apply(r, v):
    """Batched r @ v for r (N,3,3) or (3,3), v (N,3)."""
    if r.ndim == 2:
        return v @ r.T
    return np.einsum("nij,nj->ni", r, v)


def _apply_t(r, v):
    """Batched r^T @ v."""
    if r.ndim == 2:
        return v @ r
    return np.einsum("nji,nj->ni", r, v)


def forward_ecef(pos_ecef, lat, lon, roll, pitch, heading, rho_measured, theta_measured, sensor):
    """Seed eq. 6 in ECEF: p = X + R_n^e R_b^n (l_b + R_bore R_s^b r_s(rho, theta))."""
    rb = body_vector(rho_measured, theta_measured, sensor)
    rn = _apply(r_b2n(roll, pitch, heading), rb)
    return np.asarray(pos_ecef, dtype=float) + _apply(r_n2e(lat, lon), rn)


def inverse_ecef(points_ecef, pos_ecef, lat, lon, roll, pitch, heading, sensor):
    """Invert eq. 6: the measured (rho, theta) and the along-track residual of each point.

    r_b = R_b^n^T R_n^e^T (p - X); u = (R_bore R_s^b)^T (r_b - l_b) is r_s, whose x
    component is zero for consistent data (the along-track residual, metres). Returns
    rho_measured, theta_measured (radians) and the along-track residual; the range
    bias/scale and scan-angle bias of ``sensor`` are removed, so forward_ecef of the
    result gives back the point when the residual is zero."""
    d = np.asarray(points_ecef, dtype=float) - np.asarray(pos_ecef, dtype=float)
    rn = _apply_t(r_n2e(lat, lon), d)
    rb = _apply_t(r_b2n(roll, pitch, heading), rn)
    u = (rb - sensor.lever_arm) @ sensor.r_scanner_to_body()
    along = u[:, 0]
    rho_true = np.hypot(u[:, 1], u[:, 2])
    theta_true = np.arctan2(u[:, 1], u[:, 2])
    rho_measured = (rho_true - sensor.range_bias) / (1.0 + sensor.range_scale)
    theta_measured = theta_true - sensor.scan_angle_bias
    return rho_measured, theta_measured, along


def _rows(m, x, y, z):
    """The three components of m @ (x, y, z) for a constant (3, 3) m (zero entries skipped;
    a row with a single unit entry returns that input array itself)."""
    out = []
    for row in np.asarray(m, dtype=float):
        acc = None
        for c, v in zip(row, (x, y, z)):
            if c == 0.0:
                continue
            term = v if c == 1.0 else c * v
            acc = term if acc is None else acc + term
        out.append(np.zeros_like(x) if acc is None else acc)
    return out


def _fma(a, x, b, y):
    """a * x + b * y with one temporary."""
    r = a * x
    r += b * y
    return r


def _fms(a, x, b, y):
    """a * x - b * y with one temporary."""
    r = a * x
    r -= b * y
    return r


def reapply_shift(points_ecef, pos_ecef, lat, lon, roll, pitch, heading, sensor_old, sensor_new):
    """p_new - p (N, 3) for points p geo-referenced with ``sensor_old``: each point inverted
    into its measured range, scan angle and along-track residual (as :func:`inverse_ecef`)
    and geo-referenced again with ``sensor_new`` (as :func:`forward_ecef`), the residual
    kept along the new scanner x axis.

    One pass over (N,) component arrays: R_b^e = R_n^e R_z R_y R_x is applied factor by
    factor, both ways, from ten sines/cosines per point; the new scanner vector comes from
    the old one without trigonometry (rho' = alpha rho + beta, theta' = theta + dtheta).
    With sensor_new == sensor_old the shift is zero to 1e-12 m."""
    p = np.asarray(points_ecef, dtype=float).reshape(-1, 3)
    x0 = np.asarray(pos_ecef, dtype=float).reshape(-1, 3)
    d0, d1, d2 = (p[:, k] - x0[:, k] for k in range(3))
    (sl, cl), (so, co), (sh, ch), (sp, cp), (sr, cr) = (
        (np.sin(a), np.cos(a)) for a in (np.asarray(v, dtype=float).ravel() for v in (lat, lon, heading, pitch, roll)))
    # ECEF -> NED -> body: R_x^T R_y^T R_z^T R_n^e^T
    a = _fma(co, d0, so, d1)
    dn = _fms(cl, d2, sl, a)
    de = _fms(co, d1, so, d0)
    dd = _fma(cl, a, sl, d2)
    dd *= -1.0
    x1 = _fma(ch, dn, sh, de)
    y1 = _fms(ch, de, sh, dn)
    bx = _fms(cp, x1, sp, dd)
    z2 = _fma(sp, x1, cp, dd)
    by = _fma(cr, y1, sr, z2)
    bz = _fms(cr, z2, sr, y1)
    # body -> old scanner frame: v = (R_bore R_s^b)^T (r_b - l_b); v_x is the along-track residual
    lo, ln = sensor_old.lever_arm, sensor_new.lever_arm
    vx, vy, vz = _rows(sensor_old.r_scanner_to_body().T, bx - lo[0], by - lo[1], bz - lo[2])
    # the new range/angle from the true old ones: rho' = alpha rho + beta, theta' = theta + dtheta
    alpha = (1.0 + sensor_new.range_scale) / (1.0 + sensor_old.range_scale)
    beta = sensor_new.range_bias - alpha * sensor_old.range_bias
    dth = sensor_new.scan_angle_bias - sensor_old.scan_angle_bias
    k = alpha
    if beta != 0.0:
        r = vy * vy
        r += vz * vz
        np.sqrt(r, out=r)
        np.maximum(r, 1e-9, out=r)
        k = np.divide(beta, r, out=r)
        k += alpha
    if dth != 0.0:
        c, s = np.cos(dth), np.sin(dth)
        vy, vz = _fma(c, vy, s, vz), _fms(c, vz, s, vy)
    if not (np.isscalar(k) and k == 1.0):
        vy, vz = k * vy, k * vz
    # new body vector minus the old one, then body -> NED -> ECEF: R_n^e R_z R_y R_x
    nx, ny, nz = _rows(sensor_new.r_scanner_to_body(), vx, vy, vz)
    gx = nx - bx
    gx += ln[0]
    gy = ny - by
    gy += ln[1]
    gz = nz - bz
    gz += ln[2]
    y3 = _fms(cr, gy, sr, gz)
    z3 = _fma(sr, gy, cr, gz)
    x4 = _fma(cp, gx, sp, z3)
    z4 = _fms(cp, z3, sp, gx)
    n5 = _fms(ch, x4, sh, y3)
    e5 = _fma(sh, x4, ch, y3)
    r = _fma(sl, n5, cl, z4)
    r *= -1.0
    out = np.empty((p.shape[0], 3))
    np.subtract(co * r, so * e5, out=out[:, 0])
    np.add(so * r, co * e5, out=out[:, 1])
    np.subtract(cl * n5, sl * z4, out=out[:, 2])
    return out
