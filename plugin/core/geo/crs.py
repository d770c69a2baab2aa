"""A map projection (or geographic CRS) with ellipsoidal heights <-> ECEF, through PROJ, and
per-tile polynomial models of it for the hot paths."""

import numpy as np

from .ellipsoid import WGS84_A, ecef_to_geodetic, geodetic_to_ecef

#: side of the tiles of :meth:`CrsTransformer.local`, metres (converted to the CRS's units)
TILE_M = 4096.0
#: a tile's polynomial models are used only where they reproduce PROJ to this, metres
TILE_TOLERANCE_M = 5e-8
_TILE_DEGREE = 4
_TILE_FIT_NODES = 8     # Chebyshev nodes per axis the models are fitted to
_TILE_CHECK_NODES = 9   # equispaced nodes per axis, edges included, they are checked on
_TILE_MARGIN = 0.125    # the forward model's box extends the tile's image by this share per side
_TILE_SCAN_MAX = 64     # more tiles than this in one call: grouped with np.unique


def _osr():
    from osgeo import osr

    return osr


def _pyproj_crs(source):
    """(horizontal pyproj CRS, was compound, (to WGS84 geographic, from it) Transformers) of the
    CRS given as ``source``, or None when pyproj is not importable or does not read it."""
    try:
        import pyproj
    except ImportError:
        return None
    try:
        crs = pyproj.CRS.from_user_input(source)
        compound = bool(crs.is_compound)
        if compound:
            crs = next(c for c in crs.sub_crs_list if not c.is_vertical)
        if not (crs.is_projected or crs.is_geographic) or not crs.axis_info:
            return None
        geo = pyproj.CRS.from_epsg(4326)
        return crs, compound, (pyproj.Transformer.from_crs(crs, geo, always_xy=True),
                               pyproj.Transformer.from_crs(geo, crs, always_xy=True))
    except (pyproj.exceptions.ProjError, pyproj.exceptions.CRSError, StopIteration):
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
    (tests/geo/test_crs.py: they agree to well below 0.1 mm). ``backend="osr"`` forces osr.

    Heights in the LAS files are taken as ellipsoidal (WGS84 or the datum's ellipsoid,
    which for ETRS89/NAD83(2011)-class datums differs from WGS84 by centimetres at most).
    Only the horizontal part of the CRS is used; a compound CRS's vertical part is ignored
    and said so in ``warning``.
    """

    def __init__(self, crs_wkt, backend="auto"):
        import threading

        from ..errors import CrsError

        if backend not in ("auto", "pyproj", "osr"):
            raise ValueError(f"backend must be 'auto', 'pyproj' or 'osr', got {backend!r}")
        if not crs_wkt:
            raise CrsError("no CRS: the strips carry none and none was given (use --crs EPSG:XXXX)")
        #: the CRS as given (a worker process builds the same transformer from it)
        self.source = str(crs_wkt)
        self._srs = self._wkt = None
        self._pyproj = None
        self._lock = threading.Lock()   # osr transformations are not thread-safe
        parsed = None if backend == "osr" else _pyproj_crs(self.source)
        if parsed is not None:
            # pyproj alone (laspy has imported it already): osgeo only when .srs / .wkt are asked for
            horizontal, compound, self._pyproj = parsed
            self.warning = "compound CRS: vertical part ignored, heights taken as ellipsoidal" if compound else None
            self.is_geographic = bool(horizontal.is_geographic)
            factor = float(horizontal.axis_info[0].unit_conversion_factor)
            self.backend = "pyproj"
        else:
            if backend == "pyproj":
                raise CrsError(f"pyproj is not importable or does not read the CRS {self.source[:80]!r}")
            src, geo = self._osr_pair()
            self._to_geo = _osr().CoordinateTransformation(src, geo)
            self._from_geo = _osr().CoordinateTransformation(geo, src)
            self.is_geographic = bool(src.IsGeographic())
            factor = src.GetAngularUnits() if self.is_geographic else src.GetLinearUnits()
            self.backend = "osr"
        #: metres per horizontal CRS unit (for a geographic CRS: per angular unit on the equator)
        self.unit_m = WGS84_A * factor if self.is_geographic else factor
        self._tile_side = TILE_M / self.unit_m
        self._tiles = {}

    def _osr_pair(self):
        """(the CRS as an osr SpatialReference, vertical part stripped; WGS84), GIS axis order;
        sets ``warning``."""
        from ..errors import CrsError

        osr = _osr()
        src = osr.SpatialReference()
        try:
            ok = src.SetFromUserInput(self.source)
        except RuntimeError as exc:  # osr raises when exceptions are enabled
            raise CrsError(f"cannot understand the CRS {self.source[:80]!r}: {exc}") from exc
        if ok != 0:
            raise CrsError(f"cannot understand the CRS {self.source[:80]!r}")
        if src.IsCompound():
            self.warning = "compound CRS: vertical part ignored, heights taken as ellipsoidal"
            src = src.Clone()
            src.StripVertical()
        elif self._pyproj is None:
            self.warning = None
        src.SetAxisMappingStrategy(osr.OAMS_TRADITIONAL_GIS_ORDER)
        geo = osr.SpatialReference()
        geo.SetWellKnownGeogCS("WGS84")
        geo.SetAxisMappingStrategy(osr.OAMS_TRADITIONAL_GIS_ORDER)
        self._srs = src
        self._wkt = src.ExportToWkt()
        return src, geo

    @property
    def srs(self):
        """The CRS as an osr SpatialReference (horizontal part; GIS axis order)."""
        if self._srs is None:
            self._osr_pair()
        return self._srs

    @property
    def wkt(self):
        """The CRS's WKT as osr writes it (horizontal part)."""
        if self._wkt is None:
            self._osr_pair()
        return self._wkt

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
