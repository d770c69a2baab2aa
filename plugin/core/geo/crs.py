"""A map projection (or geographic CRS) with its heights <-> ECEF, through PROJ, per-tile
polynomial models of it for the hot paths, and the CRS of GeoTIFF keys read the way GDAL does."""

import struct
import threading
import uuid
from dataclasses import dataclass, field

import numpy as np

from ..errors import CrsError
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
#: fewer points than this in one call go through osr (0.85 us a point against pyproj's 0.23,
#: whose import takes 0.05 s of a new process: the tiles' fits never import it)
PYPROJ_MIN_POINTS = 50_000
#: the ``vertical`` of a CrsTransformer that takes the heights as ellipsoidal whatever the CRS says
ELLIPSOIDAL = "ellipsoidal"
_PIPELINE_HINT = ("a PROJ pipeline or coordinate operation is not a CRS; give the strips' CRS as EPSG:XXXX "
                  "(e.g. EPSG:25832), a WKT or a PROJ CRS string (+proj=utm +zone=32 +type=crs)")


# --- CRS text -------------------------------------------------------------------------
class _QuietGdal:
    """GDAL/PROJ messages collected instead of printed (``messages``), exceptions as set before."""

    def __init__(self):
        self.messages = []

    def _handler(self, level, code, msg):
        self.messages.append(str(msg))

    def __enter__(self):
        from osgeo import gdal

        gdal.PushErrorHandler(self._handler)
        return self

    def __exit__(self, *exc):
        from osgeo import gdal

        gdal.PopErrorHandler()
        return False


def parse_srs(text, what="--crs"):
    """osr.SpatialReference of a user's or a file's CRS text (WKT, EPSG:XXXX, PROJ string,
    URN...); CrsError naming ``what`` when it is not a CRS with a horizontal part on the earth
    (a PROJ pipeline, a vertical or local CRS alone, nonsense)."""
    from osgeo import osr

    text = str(text)
    shown = text if len(text) <= 80 else text[:77] + "..."
    srs = osr.SpatialReference()
    with _QuietGdal() as quiet:
        try:
            ok = srs.SetFromUserInput(text)
        except (RuntimeError, TypeError, ValueError) as exc:
            raise CrsError(f"{what}: cannot understand the CRS {shown!r} ({exc})") from None
    if ok != 0:
        detail = f" ({quiet.messages[-1]})" if quiet.messages else ""
        raise CrsError(f"{what}: cannot understand the CRS {shown!r}{detail}")
    with _QuietGdal():
        wkt = srs.ExportToWkt() or ""
    head = wkt.split("[", 1)[0].strip().upper()
    if head in ("CONVERSION", "COORDINATEOPERATION", "CONCATENATEDOPERATION", "PROJ-BASED", ""):
        raise CrsError(f"{what}: {shown!r}: {_PIPELINE_HINT}")
    if not (srs.IsProjected() or srs.IsGeographic()):
        kind = ("a vertical CRS alone" if srs.IsVertical() else
                "a local (engineering) CRS, not tied to the earth" if srs.IsLocal() else
                "a geocentric CRS" if srs.IsGeocentric() else "not a projected or geographic CRS")
        raise CrsError(f"{what}: {shown!r} is {kind}; StripCal needs the strips' projected (or geographic) "
                       "CRS, e.g. EPSG:25832, optionally with its vertical part (EPSG:25832+7837)")
    return srs


def read_srs(text):
    """osr.SpatialReference of any CRS text osr reads (usable or not), quietly; None otherwise."""
    from osgeo import osr

    srs = osr.SpatialReference()
    with _QuietGdal():
        try:
            return srs if srs.SetFromUserInput(str(text)) == 0 else None
        except RuntimeError:
            return None


def srs_name(srs):
    """Name of a CRS, with its EPSG code when it has one."""
    code = srs.GetAuthorityCode(None)
    name = srs.GetName() or "unnamed"
    if code:
        return f"{name} (EPSG:{code})"
    h = srs.Clone()
    if h.IsCompound():
        h.StripVertical()
    zone = h.GetUTMZone() if h.IsProjected() else 0
    if zone and "UTM" not in name:     # user-defined keys or WKT of a UTM zone: say which
        name += f" (UTM zone {abs(zone)}{'N' if zone > 0 else 'S'})"
    return name


# --- GeoTIFF keys ---------------------------------------------------------------------
def _tiff_with_geokeys(directory, doubles, ascii_params):
    """A 1x1 8-bit little-endian TIFF holding the three GeoTIFF tags (34735 GeoKeyDirectory,
    34736 GeoDoubleParams, 34737 GeoAsciiParams) as bytes, for GDAL's GeoTIFF reader."""
    entries = [(256, 3, 1, struct.pack("<H", 1)), (257, 3, 1, struct.pack("<H", 1)),
               (258, 3, 1, struct.pack("<H", 8)), (259, 3, 1, struct.pack("<H", 1)),
               (262, 3, 1, struct.pack("<H", 1)), (273, 4, 1, None), (277, 3, 1, struct.pack("<H", 1)),
               (278, 3, 1, struct.pack("<H", 1)), (279, 4, 1, struct.pack("<I", 1)),
               (34735, 3, len(directory) // 2, directory)]
    if doubles:
        entries.append((34736, 12, len(doubles) // 8, doubles))
    if ascii_params:
        entries.append((34737, 2, len(ascii_params), ascii_params))
    data_at = 8 + 2 + 12 * len(entries) + 4
    blobs = bytearray()
    values = []
    for _tag, _typ, _count, payload in entries:
        if payload is None or len(payload) <= 4:
            values.append(None if payload is None else payload.ljust(4, b"\0"))
            continue
        if (data_at + len(blobs)) % 2:
            blobs += b"\0"
        values.append(struct.pack("<I", data_at + len(blobs)))
        blobs += payload
    if (data_at + len(blobs)) % 2:
        blobs += b"\0"
    pixel = struct.pack("<I", data_at + len(blobs))
    blobs += b"\0"
    ifd = bytearray(struct.pack("<H", len(entries)))
    for (tag, typ, count, _payload), value in zip(entries, values):
        ifd += struct.pack("<HHI", tag, typ, count) + (pixel if value is None else value)
    ifd += struct.pack("<I", 0)
    return b"II*\0" + struct.pack("<I", 8) + bytes(ifd) + bytes(blobs)


def crs_from_geotiff_keys(directory, doubles=b"", ascii_params=b""):
    """(WKT or None, [messages]) of GeoTIFF keys as a LAS file stores them (the record data of
    the LASF_Projection VLRs 34735, 34736, 34737), interpreted by GDAL's GeoTIFF reader (libgeotiff,
    as PDAL's readers.las does): EPSG codes and user-defined projections, datums, ellipsoids and
    units alike, and a compound CRS when vertical keys are present. None when GDAL finds no CRS
    in them (corrupt or incomplete keys: the messages say why)."""
    from osgeo import gdal

    directory, doubles, ascii_params = bytes(directory), bytes(doubles or b""), bytes(ascii_params or b"")
    if len(directory) < 8:
        return None, [f"GeoKeyDirectory of {len(directory)} bytes, shorter than its 8-byte header"]
    n_keys = struct.unpack_from("<H", directory, 6)[0]
    if len(directory) < (n_keys + 1) * 8:
        return None, [f"GeoKeyDirectory declares {n_keys} keys but holds {len(directory) // 8 - 1}"]
    directory = directory[:(n_keys + 1) * 8]
    doubles = doubles[:len(doubles) // 8 * 8]
    name = f"/vsimem/stripcal-geokeys-{uuid.uuid4().hex}.tif"
    gdal.FileFromMemBuffer(name, _tiff_with_geokeys(directory, doubles, ascii_params.rstrip(b"\0") + b"\0"))
    old = gdal.GetThreadLocalConfigOption("GTIFF_REPORT_COMPD_CS", None)
    gdal.SetThreadLocalConfigOption("GTIFF_REPORT_COMPD_CS", "YES")
    try:
        with _QuietGdal() as quiet:
            try:
                ds = gdal.Open(name)
                srs = ds.GetSpatialRef() if ds is not None else None
                wkt = srs.ExportToWkt() if srs is not None else None
            except RuntimeError as exc:
                quiet.messages.append(str(exc))
                wkt = None
            ds = None
    finally:
        gdal.SetThreadLocalConfigOption("GTIFF_REPORT_COMPD_CS", old)
        gdal.Unlink(name)
    messages = [m.replace(name + ": ", "").replace(name, "the GeoTIFF keys") for m in quiet.messages]
    return wkt or None, messages


def _pyproj_transformers(src_wkt, geo_wkt):
    """(to geographic, from geographic) pyproj Transformers built from the same WKT, or None
    when pyproj is not importable, does not read the CRS or runs another PROJ than GDAL's (a
    wheel's own: its results could differ from osr's in the last bits, and a point's result
    must not depend on how many points are transformed with it)."""
    from osgeo import osr

    try:
        import pyproj
    except ImportError:
        return None
    gdal_proj = f"{osr.GetPROJVersionMajor()}.{osr.GetPROJVersionMinor()}.{osr.GetPROJVersionMicro()}"
    if pyproj.proj_version_str != gdal_proj:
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
    """Projected (or geographic) CRS with its heights <-> ECEF, through PROJ.

    The map projection runs in PROJ through pyproj for PYPROJ_MIN_POINTS points or more at a
    time when it is importable (``backend`` "pyproj": vectorised on numpy arrays, several times
    faster; imported at the first such call) and through GDAL/osr for fewer, or always ("osr");
    both start from the same WKT and the same WGS84 geographic CRS and call the same PROJ
    (tests/geo/test_crs.py: they agree to well below 0.1 mm). ``backend="osr"`` forces osr.

    Units: x, y in the CRS's horizontal unit (``unit_m`` metres each: US survey feet, feet,
    degrees...), z in its vertical unit (``vertical_unit_m``): the vertical part's unit of a
    compound CRS, else the horizontal linear unit of a projected CRS (said in ``warnings``
    when it is not the metre), else the metre. Heights: ellipsoidal unless the CRS has a
    vertical datum (a compound CRS: orthometric heights on a geoid model) or ``vertical``
    names one; then h = z * vertical_unit_m + N(lat, lon) with the geoid undulation N from
    PROJ (its grid must be installed: CrsError naming it otherwise). ``vertical``: None (as the
    CRS says), ELLIPSOIDAL (heights ellipsoidal, the CRS's vertical datum ignored) or a
    vertical CRS (EPSG:5703, WKT: the datum and unit of the heights, overriding the CRS's).
    Every method that takes or returns heights (:meth:`to_ecef`, :meth:`from_ecef`,
    :meth:`ellipsoidal_height`, :meth:`crs_height`, :meth:`local`) applies them.
    """

    def __init__(self, crs_wkt, backend="auto", vertical=None):
        from osgeo import osr

        if backend not in ("auto", "pyproj", "osr"):
            raise ValueError(f"backend must be 'auto', 'pyproj' or 'osr', got {backend!r}")
        if not crs_wkt:
            raise CrsError("no CRS: the strips carry none and none was given (use --crs EPSG:XXXX)")
        full = parse_srs(crs_wkt, "CRS")
        #: what it was made from (a worker process makes the same transformer from it)
        self.source = (str(crs_wkt), vertical)
        self.warnings = []
        src = full.Clone()
        if src.IsCompound():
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
        self._lock = threading.Lock()   # osr transformations are not thread-safe
        self._geo_wkt = geo.ExportToWkt()
        self._pyproj = False if backend == "osr" else None    # None: not looked for yet
        if backend == "pyproj" and not self._pyproj_pair():
            raise CrsError(f"pyproj is not importable or does not read the CRS {self.wkt[:80]!r}")
        #: metres per horizontal CRS unit (for a geographic CRS: per angular unit on the equator)
        self.unit_m = WGS84_A * src.GetAngularUnits() if self.is_geographic else src.GetLinearUnits()
        self.unit_name = _unit_name(src, self.is_geographic)
        self._tile_side = TILE_M / self.unit_m
        self._tiles = {}
        self._heights(full, vertical)
        self.warning = "; ".join(self.warnings) or None

    # -- heights ---------------------------------------------------------------------
    def _heights(self, full, vertical):
        """vertical_unit_m, vertical_unit_name, vertical_name, full_wkt and the geoid (if any)."""
        facts = _vertical_facts(full, self.srs, self.unit_m, self.unit_name, self.is_geographic, vertical)
        self.vertical_unit_m, self.vertical_unit_name = facts.unit_m, facts.unit_name
        self.vertical_name, self.full_wkt = facts.name, facts.full_wkt
        self.warnings += facts.warnings
        self._geoid = None if facts.compound is None else _Geoid(facts.compound, self.srs, facts.name)

    def ellipsoidal_height(self, lat, lon, z):
        """Ellipsoidal heights (m) of CRS heights ``z`` at lat, lon (radians)."""
        z = np.asarray(z, dtype=float).ravel()
        if self._geoid is None:
            return z if self.vertical_unit_m == 1.0 else z * self.vertical_unit_m
        return z * self.vertical_unit_m + self._geoid.undulation(lat, lon)

    def crs_height(self, lat, lon, h):
        """CRS heights (vertical unit, vertical datum) of ellipsoidal heights ``h`` (m) at lat, lon."""
        h = np.asarray(h, dtype=float).ravel()
        if self._geoid is None:
            return h if self.vertical_unit_m == 1.0 else h / self.vertical_unit_m
        return (h - self._geoid.undulation(lat, lon)) / self.vertical_unit_m

    @property
    def heights_plain(self):
        """True when CRS heights are ellipsoidal metres (nothing to convert)."""
        return self._geoid is None and self.vertical_unit_m == 1.0

    def describe(self):
        """JSON-able facts: name, units, vertical datum, geoid grid."""
        return {"name": srs_name(self.srs), "horizontal_unit": self.unit_name, "horizontal_unit_m": self.unit_m,
                "vertical_unit": self.vertical_unit_name, "vertical_unit_m": self.vertical_unit_m,
                "heights": self.vertical_name, "geoid": None if self._geoid is None else self._geoid.description}

    def _pyproj_pair(self):
        """pyproj's (to geographic, from geographic) Transformers, made at the first need; None
        with ``backend="osr"``, without pyproj or where it does not read the CRS."""
        if self._pyproj is None:
            with self._lock:
                if self._pyproj is None:
                    self._pyproj = _pyproj_transformers(self.wkt, self._geo_wkt) or False
        return self._pyproj or None

    @property
    def backend(self):
        """"pyproj" when large calls run through pyproj (see the class), else "osr"."""
        return "osr" if self._pyproj_pair() is None else "pyproj"

    def _lonlat(self, x, y):
        """lon, lat (degrees) of CRS coordinates (float64 arrays)."""
        fast = self._pyproj_pair() if x.size >= PYPROJ_MIN_POINTS else None
        if fast is not None:
            return fast[0].transform(x, y)
        with self._lock:
            return _osr_points(self._to_geo, x, y)

    def _xy(self, lon_deg, lat_deg):
        fast = self._pyproj_pair() if lon_deg.size >= PYPROJ_MIN_POINTS else None
        if fast is not None:
            return fast[1].transform(lon_deg, lat_deg)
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

    def from_geodetic(self, lat, lon, h=None):
        """lat, lon (radians) to easting/northing (or lon/lat degrees); with ellipsoidal
        heights ``h`` (m) also the CRS heights: x, y, z."""
        lat = np.asarray(lat, dtype=float).ravel()
        lon = np.asarray(lon, dtype=float).ravel()
        if lat.size == 0:
            e = n = np.empty(0)
        else:
            e, n = self._xy(np.degrees(lon), np.degrees(lat))
            e, n = np.asarray(e, dtype=float), np.asarray(n, dtype=float)
        if h is None:
            return e, n
        return e, n, self.crs_height(lat, lon, h)

    def to_ecef(self, x, y, z):
        """ECEF (N, 3) of CRS coordinates (heights converted, see the class)."""
        lat, lon = self.to_geodetic(x, y)
        return geodetic_to_ecef(lat, lon, self.ellipsoidal_height(lat, lon, z))

    def from_ecef(self, xyz):
        """CRS x, y, z of ECEF points (N, 3)."""
        lat, lon, h = ecef_to_geodetic(xyz)
        e, n = self.from_geodetic(lat, lon)
        return e, n, self.crs_height(lat, lon, h)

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

    def local(self, x, y, z=None):
        """:class:`LocalGeodetic` of the points (x, y): their latitude/longitude (and with
        ``z`` their ellipsoidal heights ``h``), and CRS coordinates of positions near them,
        from their tiles' polynomial models."""
        return LocalGeodetic(self, x, y, z)


def _unit_name(srs, geographic):
    if geographic:
        return srs.GetAngularUnitsName() or "degree"
    name = srs.GetLinearUnitsName() or "metre"
    return {"Foot_US": "US survey foot", "US survey foot": "US survey foot", "foot": "foot",
            "Foot": "foot", "meter": "metre", "Meter": "metre"}.get(name, name)


def _vertical_unit_name(unit_m):
    """Name of a vertical unit (from its factor: osr names only a compound CRS's first unit)."""
    for name, factor in (("metre", 1.0), ("US survey foot", 1200.0 / 3937.0), ("foot", 0.3048)):
        if abs(unit_m - factor) < 1e-12:
            return name
    return f"{unit_m:.12g} m"


@dataclass
class _VerticalFacts:
    name: str                 # "ellipsoidal", or the vertical CRS's name
    unit_m: float
    unit_name: str
    full_wkt: str             # the CRS as taken: horizontal, or compound with the vertical datum
    compound: object = None   # osr compound CRS when the heights are on a vertical datum
    warnings: list = field(default_factory=list)


def _vertical_facts(full, horizontal, unit_m, unit_name, geographic, vertical):
    """The heights of a CRS (``full``, osr) as :class:`CrsTransformer` takes them (its docstring)."""
    from osgeo import osr

    if isinstance(vertical, str) and vertical.strip().lower() == ELLIPSOIDAL:
        vertical = ELLIPSOIDAL
    h_wkt = horizontal.ExportToWkt()
    if vertical not in (None, ELLIPSOIDAL):
        v = read_srs(vertical)
        if v is None or not v.IsVertical() or v.IsCompound():
            raise CrsError(f"vertical CRS {str(vertical)[:80]!r}: not a vertical CRS; give the heights' "
                           f"datum as EPSG:XXXX of a vertical CRS (e.g. EPSG:5703 NAVD88 height, "
                           f"EPSG:6360 NAVD88 height (ftUS), EPSG:5773 EGM96 height) or '{ELLIPSOIDAL}'")
        compound = osr.SpatialReference()
        compound.SetCompoundCS(f"{horizontal.GetName()} + {v.GetName()}", horizontal, v)
        compound.SetAxisMappingStrategy(osr.OAMS_TRADITIONAL_GIS_ORDER)
        unit = v.GetLinearUnits()
        return _VerticalFacts(v.GetName(), unit, _vertical_unit_name(unit), compound.ExportToWkt(), compound)
    if full.IsCompound():
        unit = full.GetTargetLinearUnits("VERT_CS") or 1.0
        name = full.GetAttrValue("VERT_CS") or "unnamed vertical CRS"
        if vertical == ELLIPSOIDAL:
            return _VerticalFacts(f"ellipsoidal (as stated; the CRS says {name})", unit, _vertical_unit_name(unit),
                                  h_wkt)
        compound = full.Clone()
        compound.SetAxisMappingStrategy(osr.OAMS_TRADITIONAL_GIS_ORDER)
        return _VerticalFacts(name, unit, _vertical_unit_name(unit), compound.ExportToWkt(), compound)
    if geographic:
        return _VerticalFacts("ellipsoidal", 1.0, "metre", h_wkt)
    warnings = []
    if abs(unit_m - 1.0) > 1e-12:
        warnings.append(f"the CRS states no vertical unit: heights taken in its horizontal unit ({unit_name}, "
                        f"{unit_m:.12g} m)")
    return _VerticalFacts("ellipsoidal", unit_m, unit_name, h_wkt, None, warnings)


def crs_facts(crs_wkt, vertical=None):
    """JSON-able facts of a CRS without converting anything (no geoid grid needed): name,
    horizontal and vertical unit names and factors, heights (ellipsoidal or the vertical
    datum), kind ("projected", "geographic", "local", ...). For any CRS osr reads."""
    srs = read_srs(crs_wkt)
    if srs is None:
        raise CrsError(f"cannot understand the CRS {str(crs_wkt)[:80]!r}")
    h = srs.Clone()
    if h.IsCompound():
        h.StripVertical()
    geographic = bool(h.IsGeographic())
    kind = ("projected" if h.IsProjected() else "geographic" if geographic else "local" if h.IsLocal()
            else "geocentric" if h.IsGeocentric() else "other")
    unit_m = 6378137.0 * h.GetAngularUnits() if geographic else h.GetLinearUnits()
    unit_name = _unit_name(h, geographic)
    v = _vertical_facts(srs, h, unit_m, unit_name, geographic, vertical)
    return {"name": srs_name(srs), "kind": kind, "horizontal_unit": unit_name, "horizontal_unit_m": unit_m,
            "vertical_unit": v.unit_name, "vertical_unit_m": v.unit_m, "heights": v.name, "warnings": v.warnings}


class _Geoid:
    """Undulation N(lat, lon) of a vertical datum above the ellipsoid of a CRS's own geodetic
    datum, through PROJ (pyproj when importable, else osr): h = H + N. CrsError when PROJ has
    only a ballpark transformation (the geoid grid is not installed), naming the grid."""

    def __init__(self, compound, horizontal, name):
        from osgeo import osr

        geog3d = horizontal.CloneGeogCS()
        geog3d.PromoteTo3D(None)
        geog3d.SetAxisMappingStrategy(osr.OAMS_TRADITIONAL_GIS_ORDER)
        geog2d = horizontal.CloneGeogCS()
        geog2d.SetAxisMappingStrategy(osr.OAMS_TRADITIONAL_GIS_ORDER)
        self.name = name
        self._lock = threading.Lock()
        self._to_lonlat = osr.CoordinateTransformation(geog2d, _wgs84())     # lat/lon given are WGS84
        self._from_wgs84 = osr.CoordinateTransformation(_wgs84(), geog2d)
        src = osr.SpatialReference()
        src.SetCompoundCS("geoid", geog2d, _vertical_part(compound))
        src.SetAxisMappingStrategy(osr.OAMS_TRADITIONAL_GIS_ORDER)
        self._pyproj = None
        missing = []
        try:
            import pyproj
            from pyproj.transformer import TransformerGroup
        except ImportError:
            pyproj = None
        if pyproj is not None:
            import warnings

            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    group = TransformerGroup(pyproj.CRS.from_wkt(src.ExportToWkt()),
                                             pyproj.CRS.from_wkt(geog3d.ExportToWkt()), always_xy=True)
            except pyproj.exceptions.ProjError as exc:
                raise CrsError(f"heights on {name}: PROJ finds no transformation to ellipsoidal heights ({exc})") from None
            usable = [t for t in group.transformers if "ballpark" not in t.description.lower()]
            # PROJ sorts the operations best first: their missing grids in that order
            missing = list(dict.fromkeys(g.short_name for op in group.unavailable_operations
                                         for g in op.grids if not g.available))
            if usable:
                self._pyproj = usable[0]
                self.description = usable[0].description
        if self._pyproj is None:
            options = osr.CoordinateTransformationOptions()
            options.SetBallparkAllowed(False)
            with _QuietGdal():
                ct = osr.CoordinateTransformation(src, geog3d, options)
            if ct is None or getattr(ct, "this", None) is None:
                if not missing:
                    raise CrsError(
                        f"heights on {name}: PROJ knows no transformation of them to ellipsoidal heights (no "
                        "geoid model of this vertical datum in its database); state the heights' datum with "
                        f"--vertical-crs (a vertical CRS PROJ can convert, or {ELLIPSOIDAL})")
                grids = f"the geoid grid {' or '.join(missing[:3])}"
                raise CrsError(
                    f"heights on {name}: converting them to ellipsoidal heights needs {grids}, which is not "
                    f"installed in PROJ's data folder ({_proj_data_dir()}): put it there (e.g. `projsync --file "
                    f"{missing[0]}`), or state the heights' datum with --vertical-crs "
                    f"(--vertical-crs {ELLIPSOIDAL} when they are ellipsoidal heights after all)")
            self._osr = ct
            self.description = f"PROJ (osr) {name} to ellipsoidal heights"

    def undulation(self, lat, lon):
        """N (m) at WGS84 latitudes/longitudes (radians)."""
        lat = np.asarray(lat, dtype=float).ravel()
        lon = np.asarray(lon, dtype=float).ravel()
        if lat.size == 0:
            return np.empty(0)
        ok = np.isfinite(lat) & np.isfinite(lon)
        out = np.full(lat.size, np.nan)
        if not ok.any():
            return out
        with self._lock:
            lo, la = _osr_points(self._from_wgs84, np.degrees(lon[ok]), np.degrees(lat[ok]))
            if self._pyproj is not None:
                n = np.asarray(self._pyproj.transform(lo, la, np.zeros(lo.size))[2], dtype=float)
            else:
                res = self._osr.TransformPoints(np.column_stack([lo, la, np.zeros(lo.size)]))
                n = np.array([r[2] for r in res], dtype=float)
        n[~(np.abs(n) < 1000.0)] = np.nan    # PROJ's HUGE_VAL outside the grid
        out[ok] = n
        return out


def _proj_data_dir():
    import os

    return os.environ.get("PROJ_DATA") or os.environ.get("PROJ_LIB") or "/usr/share/proj"


def _wgs84():
    from osgeo import osr

    s = osr.SpatialReference()
    s.SetWellKnownGeogCS("WGS84")
    s.SetAxisMappingStrategy(osr.OAMS_TRADITIONAL_GIS_ORDER)
    return s


def _vertical_part(compound):
    """The vertical CRS of a compound CRS (osr has no accessor: from its WKT2)."""
    from osgeo import osr

    if compound.IsVertical() and not compound.IsCompound():
        return compound
    wkt2 = compound.ExportToWkt(["FORMAT=WKT2_2019"])
    at = wkt2.find("VERTCRS[")
    if at < 0:
        raise CrsError(f"{compound.GetName()}: no vertical CRS in the compound CRS")
    depth, end = 0, at
    for end in range(at, len(wkt2)):
        depth += {"[": 1, "]": -1}.get(wkt2[end], 0)
        if depth == 0 and wkt2[end] == "]":
            break
    v = osr.SpatialReference()
    v.SetFromUserInput(wkt2[at:end + 1])
    return v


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
    on the other points given with it. Given CRS heights ``z``, ``h`` holds their ellipsoidal
    heights (m) and :meth:`from_geodetic` with heights returns CRS heights too (the CRS's
    vertical unit and datum, :meth:`CrsTransformer.crs_height`); ``h`` is None without."""

    def __init__(self, crs, x, y, z=None):
        self._crs = crs
        x = np.asarray(x, dtype=float).ravel()
        y = np.asarray(y, dtype=float).ravel()
        self._groups = self._group(crs, x, y)
        if len(self._groups) == 1 and self._groups[0][1] is None:
            self.lat, self.lon = self._inverse(self._groups[0][0], x, y)
        else:
            self.lat, self.lon = np.empty(x.size), np.empty(x.size)
            for model, idx in self._groups:
                self.lat[idx], self.lon[idx] = self._inverse(model, x[idx], y[idx])
        self.h = None if z is None else crs.ellipsoidal_height(self.lat, self.lon, z)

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

    def from_geodetic(self, lat, lon, h=None):
        """x, y of positions (lat, lon), one per point and near it (within a few hundred
        metres: farther ones go through PROJ); with ellipsoidal heights ``h``: x, y, z."""
        lat = np.asarray(lat, dtype=float).ravel()
        lon = np.asarray(lon, dtype=float).ravel()
        if len(self._groups) == 1 and self._groups[0][1] is None:
            x, y = self._forward(self._groups[0][0], lat, lon)
        else:
            x, y = np.empty(lat.size), np.empty(lat.size)
            for model, idx in self._groups:
                x[idx], y[idx] = self._forward(model, lat[idx], lon[idx])
        if h is None:
            return x, y
        return x, y, self._crs.crs_height(lat, lon, h)
