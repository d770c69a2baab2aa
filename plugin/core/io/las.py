"""LAS/LAZ input and output at the loader boundary: files -> :class:`~.pointcloud.Strip`.

Points come through PDAL (``readers.las``) when the ``pdal`` module imports, else laspy
(+ lazrs for LAZ) in chunks. Headers, CRS and the checks that refuse unusable files
(not LAS, truncated, no GPS time, empty, given twice, mixed CRSs) are done here once,
whatever the backend, before any point is read.

CRS: the OGC WKT VLR/EVLR (LASF_Projection 2112) first, else the GeoTIFF keys
(34735: ProjectedCSTypeGeoKey 3072, else GeographicTypeGeoKey 2048) turned into WKT by
osr. laspy's own ``parse_crs`` needs pyproj, which the core does not use.
"""

import datetime
import hashlib
import json
import os
import struct

import numpy as np

from ..errors import Cancelled, CrsError, LasError
from ..progress import ensure, threaded
from .pointcloud import LasInfo, Strip
from .staging import atomic_write

LAS_SIGNATURE = b"LASF"
SCAN_ANGLE_UNIT_DEG = 0.006      # LAS 1.4 scaled scan angle
WKT_BIT = 0x10                   # global encoding bit 4 (LAS 1.4): CRS is WKT
_CHECKSUM_BYTES = 1 << 20
_GEOKEY_PROJECTED = 3072
_GEOKEY_GEOGRAPHIC = 2048
_INT32 = 2 ** 31 - 1

# The standard dimensions write_las accepts in ``extra`` (laspy names).
EXTRA_DIMS = ("intensity", "return_number", "number_of_returns", "classification",
              "point_source_id", "user_data", "scan_direction_flag", "edge_of_flight_line")


# --- CRS helpers ---------------------------------------------------------------------
def _srs(text, what):
    """osr.SpatialReference from WKT / 'EPSG:XXXX' / PROJ text; CrsError naming ``what``."""
    from osgeo import osr

    srs = osr.SpatialReference()
    try:
        ok = srs.SetFromUserInput(str(text))
    except RuntimeError as exc:
        raise CrsError(f"{what}: cannot understand the CRS {str(text)[:80]!r} ({exc})") from exc
    if ok != 0:
        raise CrsError(f"{what}: cannot understand the CRS {str(text)[:80]!r}")
    return srs


def crs_to_wkt(crs, what="--crs"):
    """A user's CRS ('EPSG:25832', WKT, PROJ string) as WKT."""
    return _srs(crs, what).ExportToWkt()


def crs_name(wkt):
    """Short name of a CRS for messages."""
    if not wkt:
        return "no CRS"
    try:
        srs = _srs(wkt, "CRS")
    except CrsError:
        return str(wkt)[:60]
    code = srs.GetAuthorityCode(None)
    name = srs.GetName() or str(wkt)[:60]
    return f"{name} (EPSG:{code})" if code else name


def _header_crs(header, path):
    """WKT of the file's CRS, or None; CrsError naming the file when it is unusable."""
    from laspy.vlrs.known import GeoKeyDirectoryVlr, WktCoordinateSystemVlr

    hint = "; give the CRS with --crs EPSG:XXXX"
    vlrs = list(header.vlrs) + list(header.evlrs or [])
    for v in vlrs:
        if isinstance(v, WktCoordinateSystemVlr) and v.string.strip("\0 \n"):
            wkt = v.string.strip("\0 \n")
            try:
                _srs(wkt, f"{path}: WKT VLR")
            except CrsError as exc:
                raise CrsError(f"{exc}{hint}") from None
            return wkt
    for v in vlrs:
        if isinstance(v, GeoKeyDirectoryVlr):
            keys = {k.id: int(k.value_offset) for k in v.geo_keys if k.tiff_tag_location == 0}
            for key, name in ((_GEOKEY_PROJECTED, "ProjectedCSTypeGeoKey"),
                              (_GEOKEY_GEOGRAPHIC, "GeographicTypeGeoKey")):
                code = keys.get(key)
                if code is not None and 1024 <= code <= 32766:
                    try:
                        return _srs(f"EPSG:{code}", f"{path}: GeoTIFF key {name} = {code}").ExportToWkt()
                    except CrsError as exc:
                        raise CrsError(f"{exc}{hint}") from None
    return None


def same_crs(wkt_a, wkt_b):
    """True when two CRS texts describe the same CRS (osr IsSame, not string equality)."""
    if wkt_a == wkt_b:
        return True
    if not wkt_a or not wkt_b:
        return False
    return bool(_srs(wkt_a, "CRS").IsSame(_srs(wkt_b, "CRS")))


def require_crs(strips, crs=None):
    """The one CRS (WKT) of the strips, or the override; CrsError when there is none."""
    if crs:
        return crs_to_wkt(crs)
    missing = [s.name for s in strips if not s.crs_wkt]
    if missing or not strips:
        raise CrsError(f"no CRS: {', '.join(missing) or 'the strips'} carry none and none was "
                       "given; give --crs EPSG:XXXX (the strips' projected CRS, ellipsoidal heights)")
    return strips[0].crs_wkt


# --- header ------------------------------------------------------------------------
def _fatal(exc):
    """Exceptions that must pass: interrupts and StripCal's own (pyo3 panics from lazrs are
    BaseExceptions too, and are turned into LasError)."""
    return isinstance(exc, (KeyboardInterrupt, SystemExit, GeneratorExit, LasError, CrsError, Cancelled))


def _laz_backends():
    """lazrs's sequential decompressor: as fast as the parallel one on chunked reads, and a
    corrupt laszip VLR (absurd chunk size) gives an error instead of aborting the process."""
    import laspy

    found = laspy.LazBackend.detect_available()
    return tuple(b for b in found if b != laspy.LazBackend.LazrsParallel) or found


def _open(path):
    import laspy

    try:
        return laspy.open(path, read_evlrs=True, laz_backend=_laz_backends())
    except BaseException as exc:  # laspy raises many kinds on corrupt headers
        if _fatal(exc):
            raise
        raise LasError(f"{path}: unreadable LAS header ({type(exc).__name__}: {exc}); "
                       "the file is truncated or corrupt") from exc


def _check_raw_header(path):
    """Signature and the counts laspy would loop over, checked on the raw bytes first."""
    if not os.path.isfile(path):
        raise LasError(f"{path}: no such file")
    size = os.path.getsize(path)
    with open(path, "rb") as fh:
        head = fh.read(375)
    if head[:4] != LAS_SIGNATURE:
        raise LasError(f"{path}: not a LAS/LAZ file (it starts with {head[:4]!r}; a LAS file "
                       f"starts with {LAS_SIGNATURE!r})")
    if len(head) < 227:
        raise LasError(f"{path}: truncated: {size} bytes, shorter than a LAS header (227 bytes)")
    header_size, point_offset, n_vlrs = struct.unpack_from("<HII", head, 94)
    room = min(point_offset, size) - header_size
    if n_vlrs * 54 > room:
        raise LasError(f"{path}: corrupt header: {n_vlrs} VLRs cannot fit (54 bytes each at least) between "
                       f"the header ({header_size} bytes) and byte {min(point_offset, size)} "
                       f"(the {'points' if point_offset <= size else 'end of the file'})")
    if head[25] >= 4 and header_size >= 247 and len(head) >= 247:
        first_evlr, n_evlrs = struct.unpack_from("<QI", head, 235)
        if n_evlrs and (first_evlr > size or n_evlrs * 60 > size - first_evlr):
            raise LasError(f"{path}: corrupt or truncated: {n_evlrs} EVLRs from byte {first_evlr} "
                           f"do not fit in the file's {size} bytes")


def _check_laz(path, header, size):
    """The laszip VLR and chunk table that lazrs trusts for its allocations.

    VLR data: compressor (uint16; 2, 3: chunked), ..., chunk size (uint32 at byte 12),
    number of items (uint16 at 32), items of (type, size, version) uint16. Point data start with the chunk table's offset (int64; -1: in the file's last 8
    bytes); the table starts with version and number of chunks (uint32 each)."""
    vlr = next((v for v in header.vlrs if getattr(v, "record_id", None) == 22204), None)
    if vlr is None:
        raise LasError(f"{path}: compressed points but no laszip VLR; the file is corrupt")
    raw = vlr.record_data_bytes()
    if len(raw) < 34:
        raise LasError(f"{path}: corrupt laszip VLR ({len(raw)} bytes)")
    chunk_size = struct.unpack_from("<I", raw, 12)[0]
    n_items = struct.unpack_from("<H", raw, 32)[0]
    if len(raw) < 34 + 6 * n_items:
        raise LasError(f"{path}: corrupt laszip VLR ({n_items} items in {len(raw)} bytes)")
    item_bytes = sum(struct.unpack_from("<H", raw, 36 + 6 * i)[0] for i in range(n_items))
    record = int(header.point_format.size)
    if item_bytes != record:
        raise LasError(f"{path}: corrupt laszip VLR: its items make {item_bytes}-byte points, "
                       f"the header says {record}")
    if struct.unpack_from("<H", raw, 0)[0] not in (2, 3):
        return  # not chunked (LASzip 1 pointwise): no chunk table; lazrs reports on it
    start = int(header.offset_to_point_data)
    with open(path, "rb") as fh:
        fh.seek(start)
        b = fh.read(8)
        table = struct.unpack("<q", b)[0] if len(b) == 8 else None
        if table == -1 and size >= 8:
            fh.seek(size - 8)
            table = struct.unpack("<q", fh.read(8))[0]
        if table is None or not start + 8 <= table <= size - 8:
            raise LasError(f"{path}: truncated or corrupt: the LAZ chunk table offset {table} lies "
                           f"outside the file's {size} bytes")
        fh.seek(table)
        n_chunks = struct.unpack("<II", fh.read(8))[1]
    count = int(header.point_count)
    variable = chunk_size == 0xFFFFFFFF
    limit = count + 1 if variable else count // max(chunk_size, 1) + 2
    if n_chunks > limit or (not variable and count > n_chunks * chunk_size):
        raise LasError(f"{path}: corrupt LAZ: {n_chunks} chunks of {chunk_size} points do not "
                       f"match the {count} points of the header")


def _info(path, need_crs=True):
    path = os.fspath(path)
    _check_raw_header(path)
    with _open(path) as reader:
        h = reader.header
        info = LasInfo(
            path=path,
            version=f"{h.version.major}.{h.version.minor}",
            point_format=int(h.point_format.id),
            point_count=int(h.point_count),
            scales=tuple(float(v) for v in h.scales),
            offsets=tuple(float(v) for v in h.offsets),
            mins=tuple(float(v) for v in h.mins),
            maxs=tuple(float(v) for v in h.maxs),
            global_encoding=int(h.global_encoding.value),
            creation_year=h.creation_date.year if h.creation_date else 0,
            creation_doy=h.creation_date.timetuple().tm_yday if h.creation_date else 0,
            system_identifier=str(h.system_identifier).strip("\0 "),
            generating_software=str(h.generating_software).strip("\0 "),
            compressed=bool(h.are_points_compressed),
        )
        try:
            info.crs_wkt = _header_crs(h, path)
        except CrsError:
            if need_crs:
                raise
        size = os.path.getsize(path)
        if info.compressed:
            _check_laz(path, h, size)
        else:
            record = int(h.point_format.size)
            needed = int(h.offset_to_point_data) + info.point_count * record
            if size < needed:
                room = max(size - int(h.offset_to_point_data), 0) // max(record, 1)
                raise LasError(
                    f"{path}: truncated: the header claims {info.point_count} points of {record} "
                    f"bytes from byte {h.offset_to_point_data} ({needed} bytes), but the file has "
                    f"{size} bytes (room for {room} points); copy the file again")
    return info


def read_info(path):
    """Header facts of a LAS/LAZ file (no points read). LasError/CrsError when unusable."""
    return _info(path)


def _checksum(path):
    h = hashlib.sha256()
    h.update(str(os.path.getsize(path)).encode())
    with open(path, "rb") as fh:
        h.update(fh.read(_CHECKSUM_BYTES))
    return h.hexdigest()


def _usable(info):
    if not info.has_gps_time:
        raise LasError(f"{info.path}: point format {info.point_format} has no GPS time; calibration "
                       "needs each pulse's time (export the strip with point format 1, 3, 6 or higher)")
    if info.point_count == 0:
        raise LasError(f"{info.path}: the file holds no points (empty strip)")


# --- points ------------------------------------------------------------------------
def _alloc(n):
    return {
        "x": np.empty(n), "y": np.empty(n), "z": np.empty(n), "gps_time": np.empty(n),
        "scan_angle_deg": np.empty(n, np.float32), "intensity": np.empty(n, np.uint16),
        "return_number": np.empty(n, np.uint8), "number_of_returns": np.empty(n, np.uint8),
        "classification": np.empty(n, np.uint8), "point_source": np.empty(n, np.uint16),
    }


def _alloc_for(info):
    try:
        return _alloc(info.point_count)
    except (MemoryError, ValueError) as exc:
        raise LasError(f"{info.path}: the header claims {info.point_count} points, more than "
                       "memory holds; the header is corrupt or the strip must be split") from exc


def _chunks_laspy(info, progress, chunk_size, thin=None, sources=None, boxes=None):
    """The file's points chunk by chunk: (first point index, dict of the Strip arrays, the rows
    of the chunk they are). With ``thin`` (:class:`~.thin.GridThinner`) only the rows it keeps,
    chosen on the raw integer coordinates before any field is converted, with ``boxes`` (K, 4:
    xmin, ymin, xmax, ymax) only those inside one, and always each chunk's first and last point
    in time (so the strip keeps its time range); ``sources`` (an int64 array of 65536) counts
    every point read per point_source_id."""
    n = info.point_count
    pos = 0
    try:
        with _open(info.path) as reader:
            scaled = reader.header.point_format.id >= 6
            scales, offsets = tuple(reader.header.scales), tuple(reader.header.offsets)
            for chunk in reader.chunk_iterator(chunk_size):
                k = len(chunk)
                if k == 0:
                    break
                rows = None
                if sources is not None:
                    sources += np.bincount(np.asarray(chunk.point_source_id), minlength=1 << 16)
                if thin is not None:
                    rows = thin.select_raw(chunk.X, chunk.Y, chunk.Z, scales, offsets)
                    if boxes is not None:
                        x = np.asarray(chunk.X[rows]) * scales[0] + offsets[0]
                        y = np.asarray(chunk.Y[rows]) * scales[1] + offsets[1]
                        inside = np.zeros(rows.size, bool)
                        for x0, y0, x1, y1 in boxes:
                            inside |= (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
                        rows = rows[inside]
                    t = np.asarray(chunk.gps_time)
                    rows = np.union1d(rows, [int(np.argmin(t)), int(np.argmax(t))])
                    chunk = chunk[rows]
                if scaled:
                    angle = (np.asarray(chunk.scan_angle) * SCAN_ANGLE_UNIT_DEG).astype(np.float32)
                else:
                    angle = np.asarray(chunk.scan_angle_rank, dtype=np.float32)
                arrays = {"x": np.asarray(chunk.x, dtype=float), "y": np.asarray(chunk.y, dtype=float),
                          "z": np.asarray(chunk.z, dtype=float), "gps_time": np.asarray(chunk.gps_time, dtype=float),
                          "scan_angle_deg": angle, "intensity": np.asarray(chunk.intensity, np.uint16),
                          "return_number": np.asarray(chunk.return_number, np.uint8),
                          "number_of_returns": np.asarray(chunk.number_of_returns, np.uint8),
                          "classification": np.asarray(chunk.classification, np.uint8),
                          "point_source": np.asarray(chunk.point_source_id, np.uint16)}
                yield pos, arrays, rows
                pos += k
                progress.update(pos / n, f"reading {os.path.basename(info.path)}: {pos:,} of {n:,} points")
                progress.check()
    except BaseException as exc:  # lazrs.LazrsError, pyo3 panics, laspy errors, short reads
        if _fatal(exc):
            raise
        raise LasError(f"{info.path}: cannot read the points after point {pos} of {info.point_count} "
                       f"({type(exc).__name__}: {exc}); the file is truncated or corrupt") from exc
    if pos != n:
        raise LasError(f"{info.path}: truncated: the header claims {n} points but only {pos} could be read")


def _read_laspy(info, progress, chunk_size):
    out = _alloc_for(info)
    for pos, arrays, _ in _chunks_laspy(info, progress, chunk_size):
        s = slice(pos, pos + arrays["x"].size)
        for key, v in arrays.items():
            out[key][s] = v
    out["index"] = np.arange(info.point_count, dtype=np.int64)
    return out


def _read_thinned(info, progress, chunk_size, thin, boxes=None):
    """Only the points ``thin`` keeps of each chunk (their file indices in "index"; see
    :func:`_chunks_laspy` for ``boxes``), and the number of points read per point_source_id."""
    parts = []
    sources = np.zeros(1 << 16, np.int64)
    for pos, arrays, rows in _chunks_laspy(info, progress, chunk_size, thin, sources, boxes):
        arrays["index"] = rows.astype(np.int64) + pos
        parts.append(arrays)
    ids = np.flatnonzero(sources)
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}, dict(zip(ids.tolist(),
                                                                                     sources[ids].tolist()))


def _read_pdal(info, progress):
    try:
        import pdal
    except ImportError as exc:
        raise LasError("backend 'pdal' was asked for but the pdal Python module does not import "
                       f"({exc}); install python-pdal or use backend 'laspy' or 'auto'") from exc
    spec = {"pipeline": [{"type": "readers.las", "filename": info.path}]}
    try:
        pipe = pdal.Pipeline(json.dumps(spec))
        pipe.execute()
        a = pipe.arrays[0]
    except Exception as exc:  # PDAL raises RuntimeError with its own message
        raise LasError(f"{info.path}: PDAL cannot read the file ({exc})") from exc
    if len(a) != info.point_count:
        raise LasError(f"{info.path}: truncated: the header claims {info.point_count} points "
                       f"but PDAL read {len(a)}")
    names = a.dtype.names
    for dim in ("X", "Y", "Z", "GpsTime"):
        if dim not in names:
            raise LasError(f"{info.path}: PDAL gives no {dim} dimension")
    out = _alloc(len(a))
    pairs = (("x", "X"), ("y", "Y"), ("z", "Z"), ("gps_time", "GpsTime"),
             ("scan_angle_deg", "ScanAngleRank"), ("intensity", "Intensity"),
             ("return_number", "ReturnNumber"), ("number_of_returns", "NumberOfReturns"),
             ("classification", "Classification"), ("point_source", "PointSourceId"))
    for key, dim in pairs:
        if dim in names:
            out[key][:] = a[dim]
        else:
            out[key][:] = 0
    progress.update(1.0, f"read {os.path.basename(info.path)}")
    progress.check()
    return out


def _backend(backend):
    if backend not in ("auto", "pdal", "laspy"):
        raise LasError(f"backend {backend!r} is not one of auto, pdal, laspy")
    if backend == "auto":
        try:
            import pdal  # noqa: F401
        except ImportError:
            return "laspy"
        return "pdal"
    return backend


def _checked(paths, crs):
    """The header checks every reader runs before touching points: (paths, crs_wkt, infos)."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    paths = [os.fspath(p) for p in paths]
    if not paths:
        raise LasError("no strips given")
    crs_wkt = crs_to_wkt(crs) if crs else None
    infos = [_info(p, need_crs=crs_wkt is None) for p in paths]
    for info in infos:
        _usable(info)
    _check_duplicates(paths)
    if crs_wkt is None:
        _check_same_crs(infos)
    return paths, crs_wkt, infos


#: with ``near_others``, a file's points are kept within this distance of another file's header box
NEAR_OTHERS_MARGIN_M = 25.0


def read_strips(paths, split_by_point_source=False, crs=None, backend="auto", progress=None,
                chunk_size=1_000_000, thin=None, near_others=False):
    """Read LAS/LAZ files into Strips (one per file, or per point_source_id).

    ``crs`` (EPSG:XXXX / WKT) overrides the files' CRS; without it strips in different
    CRSs are refused (CrsError) and strips without a CRS keep ``crs_wkt=None`` (see
    :func:`require_crs`). Every check runs on the headers before the points are read.

    ``thin`` (e.g. :class:`~.thin.GridThinner`; its ``select(x, y, z)`` gives the indices to
    keep of each chunk) thins every chunk as it is read (laspy, whatever ``backend``): only the
    kept points are held, ``Strip.index`` gives their indices in the file and
    ``Strip.extra["points_read"]`` the strip's number of points before thinning. With
    ``near_others`` too, only the points within NEAR_OTHERS_MARGIN_M of another file's header
    bounding box are kept (where two strips can overlap)."""
    progress = ensure(progress)
    paths, crs_wkt, infos = _checked(paths, crs)
    if crs_wkt is not None:
        for info in infos:
            if info.crs_wkt and not same_crs(info.crs_wkt, crs_wkt):
                progress.info(f"{info.path}: its CRS {crs_name(info.crs_wkt)} is overridden by "
                              f"{crs_name(crs_wkt)}")
    use = _backend(backend)
    names = _names(paths)

    def job(info, name):
        def run(sub):
            read = {"points_read": info.point_count}
            if thin is not None:
                boxes = None
                if near_others:
                    m = NEAR_OTHERS_MARGIN_M
                    boxes = np.array([(o.mins[0] - m, o.mins[1] - m, o.maxs[0] + m, o.maxs[1] + m)
                                      for o in infos if o is not info])
                arrays, by_source = _read_thinned(info, sub, chunk_size, thin, boxes)
                if split_by_point_source:
                    read["points_read_by_source"] = by_source
            elif use == "pdal":
                arrays = _read_pdal(info, sub)
                arrays["index"] = np.arange(info.point_count, dtype=np.int64)
            else:
                arrays = _read_laspy(info, sub, chunk_size)
            base = Strip(name=name, path=info.path, info=info, crs_wkt=crs_wkt or info.crs_wkt, extra=read,
                         **arrays)
            return _split(base) if split_by_point_source else [base]
        return run

    # files on parallel threads (decoding and thinning release the GIL) when thinned: each
    # file's memory is then its kept points only
    parts = threaded([job(i, n) for i, n in zip(infos, names)], progress, weights=[i.point_count for i in infos],
                     workers=None if thin is not None and use != "pdal" else 1, message="reading the strips")
    return [s for part in parts for s in part]


def read_points_at(path, index, progress=None, chunk_size=1_000_000):
    """x, y, z (float arrays) of the points of a LAS/LAZ file at the given ascending file
    indices, streamed chunk by chunk (e.g. a corrected file at the points kept of its input)."""
    progress = ensure(progress)
    info = _info(os.fspath(path), need_crs=False)
    index = np.asarray(index, dtype=np.int64)
    if index.size and (index[0] < 0 or index[-1] >= info.point_count or np.any(np.diff(index) < 0)):
        raise LasError(f"{path}: point indices must be ascending within 0..{info.point_count - 1}")
    out = {k: np.empty(index.size) for k in ("x", "y", "z")}
    for pos, arrays, _ in _chunks_laspy(info, progress, chunk_size):
        lo, hi = np.searchsorted(index, [pos, pos + arrays["x"].size])
        if hi > lo:
            for k in out:
                out[k][lo:hi] = arrays[k][index[lo:hi] - pos]
    return out


def read_time_ranges(paths, split_by_point_source=False, crs=None, progress=None, chunk_size=1_000_000):
    """Strips that hold only their header facts and GPS-time range, streamed in chunks.

    For the production step (`apply`), which needs each strip's time system and CRS but not
    its points in memory: each Strip's gps_time is [min, max] and its x/y/z/index are empty.
    The same header checks as :func:`read_strips` run first."""
    progress = ensure(progress)
    paths, crs_wkt, infos = _checked(paths, crs)
    out = []
    empty = np.empty(0)
    for k, (info, name) in enumerate(zip(infos, _names(paths))):
        ranges = {}
        pos = 0
        try:
            with _open(info.path) as reader:
                for chunk in reader.chunk_iterator(chunk_size):
                    if len(chunk) == 0:
                        break
                    t = np.asarray(chunk.gps_time)
                    keys = np.asarray(chunk.point_source_id) if split_by_point_source else np.zeros(1, int)
                    for key in np.unique(keys):
                        tk = t[keys == key] if split_by_point_source else t
                        lo, hi = ranges.get(int(key), (np.inf, -np.inf))
                        ranges[int(key)] = (min(lo, float(tk.min())), max(hi, float(tk.max())))
                    pos += len(chunk)
                    progress.update((k + pos / max(info.point_count, 1)) / len(infos),
                                    f"scanning {os.path.basename(info.path)}")
                    progress.check()
        except BaseException as exc:
            if _fatal(exc):
                raise
            raise LasError(f"{info.path}: cannot read the points after point {pos} of {info.point_count} "
                           f"({type(exc).__name__}: {exc}); the file is truncated or corrupt") from exc
        for key, (lo, hi) in sorted(ranges.items()):
            psid = key if split_by_point_source else None
            out.append(Strip(name=f"{name}#{key}" if split_by_point_source else name, path=info.path,
                             x=empty, y=empty, z=empty, gps_time=np.array([lo, hi]),
                             index=np.empty(0, np.int64), info=info, crs_wkt=crs_wkt or info.crs_wkt,
                             point_source_id=psid))
    return out


def _names(paths):
    """File stems; the file name, then folder/name, where stems collide."""
    stems = [os.path.splitext(os.path.basename(p))[0] for p in paths]
    bases = [os.path.basename(p) for p in paths]
    out = []
    for p, s, b in zip(paths, stems, bases):
        if stems.count(s) > 1:
            s = b if bases.count(b) == 1 else f"{os.path.basename(os.path.dirname(os.path.abspath(p)))}/{b}"
        out.append(s)
    return out


def _split(strip):
    psid = strip.point_source
    order = np.argsort(psid, kind="stable")
    ids, starts = np.unique(psid[order], return_index=True)
    ends = np.append(starts[1:], len(order))
    out = []
    by_source = strip.extra.get("points_read_by_source")
    for pid, a, b in zip(ids, starts, ends):
        s = strip.subset(order[a:b])
        s.name = f"{strip.name}#{int(pid)}"
        s.point_source_id = int(pid)
        s.extra = {"points_read": int(by_source.get(int(pid), b - a)) if by_source else int(b - a)}
        out.append(s)
    return out


def _check_duplicates(paths):
    seen = {}
    for p in paths:
        real = os.path.realpath(p)
        if real in seen:
            raise LasError(f"{p}: the same file is given twice (also as {seen[real]}); give each strip once")
        seen[real] = p
    sums = {}
    for p in paths:
        c = _checksum(p)
        if c in sums:
            raise LasError(f"{p} and {sums[c]} have the same content: the same strip is given twice; "
                           "give each strip once")
        sums[c] = p


def _check_same_crs(infos):
    with_crs = [i for i in infos if i.crs_wkt]
    if not with_crs:
        return
    ref = with_crs[0]
    for i in infos:
        if not i.crs_wkt:
            raise CrsError(f"{i.path} has no CRS while {ref.path} is in {crs_name(ref.crs_wkt)}; "
                           "give --crs EPSG:XXXX for all strips")
        if not same_crs(i.crs_wkt, ref.crs_wkt):
            raise CrsError(f"strips in different CRSs: {ref.path} is in {crs_name(ref.crs_wkt)}, "
                           f"{i.path} in {crs_name(i.crs_wkt)}; reproject them or give --crs to override")


# --- writing -------------------------------------------------------------------------
def _quantise(path, name, v, scale, offset):
    with np.errstate(invalid="ignore", over="ignore"):
        q = np.round((v - offset) / scale)
        bad = ~(np.abs(q) <= _INT32)
    if bad.any():
        raise LasError(f"{path}: {name} = {v[bad][0]!r} overflows the LAS integer range with scale {scale} "
                       f"and offset {offset} (|({name} - offset) / scale| must stay below 2^31); "
                       "choose another offset or a coarser scale")
    return q.astype(np.int32)


def write_las(path, x, y, z, gps_time, scan_angle_deg=None, *, version="1.2", point_format=1,
              crs_wkt=None, scales=(0.001, 0.001, 0.001), offsets=None, extra=None,
              global_encoding=0, creation=None):
    """Write points to LAS (or LAZ when ``path`` ends with .laz), atomically.

    Coordinates are quantised with ``scales``/``offsets`` (offsets default to the minima
    floored to 1000 m); ``extra`` maps standard dimension names (EXTRA_DIMS) to arrays;
    ``creation`` is (year, day of year), default today; ``crs_wkt`` goes into an OGC WKT
    VLR (with the global-encoding WKT bit for LAS 1.4). gps_time must be None for point
    formats 0 and 2."""
    import laspy
    from laspy.vlrs.known import WktCoordinateSystemVlr

    path = os.fspath(path)
    x, y, z = (np.asarray(a, dtype=float).ravel() for a in (x, y, z))
    n = x.size
    if y.size != n or z.size != n:
        raise LasError(f"{path}: x, y, z have different lengths ({n}, {y.size}, {z.size})")
    try:
        header = laspy.LasHeader(version=str(version), point_format=int(point_format))
    except Exception as exc:
        raise LasError(f"{path}: cannot write LAS {version} point format {point_format} ({exc})") from exc
    has_time = int(point_format) not in (0, 2)
    if has_time and gps_time is None:
        raise LasError(f"{path}: point format {point_format} needs gps_time")
    if not has_time and gps_time is not None:
        raise LasError(f"{path}: point format {point_format} has no GPS time")
    xyz = (x, y, z)
    if offsets is None:
        offsets = tuple(float(np.floor(a.min() / 1000.0) * 1000.0) if n else 0.0 for a in xyz)
    header.scales = np.asarray(scales, dtype=float)
    header.offsets = np.asarray(offsets, dtype=float)
    enc = int(global_encoding)
    if crs_wkt:
        header.vlrs.append(WktCoordinateSystemVlr(crs_to_wkt(crs_wkt, path)))
        if header.version.minor >= 4:
            enc |= WKT_BIT
    header.global_encoding.value = enc
    if creation is not None:
        year, doy = creation
        header.creation_date = datetime.date(int(year), 1, 1) + datetime.timedelta(days=int(doy) - 1)
    header.generating_software = "StripCal"
    las = laspy.LasData(header)
    las.X = _quantise(path, "x", x, header.scales[0], header.offsets[0])
    las.Y = _quantise(path, "y", y, header.scales[1], header.offsets[1])
    las.Z = _quantise(path, "z", z, header.scales[2], header.offsets[2])
    if has_time:
        las.gps_time = np.asarray(gps_time, dtype=float).ravel()
    if scan_angle_deg is not None:
        a = np.asarray(scan_angle_deg, dtype=float).ravel()
        if header.point_format.id >= 6:
            las.scan_angle = np.clip(np.round(a / SCAN_ANGLE_UNIT_DEG), -30000, 30000).astype(np.int16)
        else:
            las.scan_angle_rank = np.clip(np.round(a), -90, 90).astype(np.int8)
    for name, values in (extra or {}).items():
        if name not in EXTRA_DIMS or name not in header.point_format.dimension_names:
            raise LasError(f"{path}: cannot write dimension {name!r} (allowed: {', '.join(EXTRA_DIMS)})")
        las[name] = np.asarray(values).ravel()
    return atomic_write(path, lambda fh: las.write(fh, do_compress=path.lower().endswith(".laz")))
