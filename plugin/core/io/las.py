"""LAS/LAZ input and output at the loader boundary: files -> :class:`~.pointcloud.Strip`.

Points come through PDAL (``readers.las``) when the ``pdal`` module imports, else laspy
(+ lazrs for LAZ) in chunks. Headers, CRS and the checks that refuse unusable files
(not LAS, truncated, no GPS time, empty, given twice, mixed CRSs) are done here once,
whatever the backend, before any point is read.

CRS in PDAL's order: the OGC WKT VLR/EVLR (LASF_Projection or liblas 2112), else the GeoTIFF
keys (34735-34737) interpreted by GDAL's GeoTIFF reader (:func:`~.crs.crs_from_geotiff_keys`),
else a WKT2 (4224) or PROJJSON (PDAL 4225) record; an empty or unreadable WKT falls back to the
keys with a warning. LAZ goes through lazrs, or laszip where lazrs cannot decode the file.
"""

import datetime
import hashlib
import json
import os
import struct
import sys

import numpy as np

from ..errors import Cancelled, CrsError, LasError
from ..geo.crs import crs_facts, crs_from_geotiff_keys, parse_srs, read_srs, srs_name
from ..progress import ensure, threaded
from .pointcloud import LasInfo, LasSummary, Strip
from .staging import atomic_write
from .thin import BLOCK

LAS_SIGNATURE = b"LASF"
SCAN_ANGLE_UNIT_DEG = 0.006      # LAS 1.4 scaled scan angle
WKT_BIT = 0x10                   # global encoding bit 4 (LAS 1.4): CRS is WKT
_CHECKSUM_BYTES = 1 << 20
_GEOKEY_PROJECTED = 3072
_GEOKEY_GEOGRAPHIC = 2048
_INT32 = 2 ** 31 - 1
_VLR_HEADER = 54
#: points beyond the header bounds by more than this share of the extent (and LAS steps) are corrupt
BOUNDS_TOLERANCE = 0.01
BOUNDS_TOLERANCE_STEPS = 1000
#: at most this share of a file's points may lie outside its bounds (they are left out); more: corrupt
OUTLIER_SHARE = 0.001

# The standard dimensions write_las accepts in ``extra`` (laspy names).
EXTRA_DIMS = ("intensity", "return_number", "number_of_returns", "classification",
              "point_source_id", "user_data", "scan_direction_flag", "edge_of_flight_line")


# --- CRS helpers ---------------------------------------------------------------------
def _srs(text, what):
    """osr.SpatialReference of a CRS text; CrsError naming ``what`` when it is not a usable CRS."""
    return parse_srs(text, what)


def crs_to_wkt(crs, what="--crs"):
    """A user's CRS ('EPSG:25832', WKT, PROJ CRS string) as WKT; CrsError for anything else
    (a PROJ pipeline, a vertical CRS alone, nonsense)."""
    return _srs(crs, what).ExportToWkt()


def crs_name(wkt):
    """Short name of a CRS for messages."""
    if not wkt:
        return "no CRS"
    srs = read_srs(wkt)
    return str(wkt)[:60] if srs is None else srs_name(srs)


def _vlr_bytes(v):
    try:
        return bytes(v.record_data_bytes())
    except Exception:  # noqa: BLE001 - laspy's parsed VLRs re-serialise; a broken one has no bytes
        return b""


def _find_vlr(vlrs, user_ids, record_id):
    for v in vlrs:
        if getattr(v, "record_id", None) == record_id and str(getattr(v, "user_id", "")).strip("\0 ") in user_ids:
            return v
    return None


def _wkt_text(v):
    raw = getattr(v, "string", None)
    if raw is None:
        raw = _vlr_bytes(v).decode("utf-8", errors="replace")
    return str(raw).replace("\0", "").strip()


def _header_crs(header, path):
    """(WKT or None, source, warnings) of the file's CRS, in PDAL's order (module docstring).
    CrsError naming the file when it states a CRS that cannot be understood and holds no other."""
    vlrs = list(header.vlrs) + list(header.evlrs or [])
    warnings = []
    hint = "; give the CRS with --crs EPSG:XXXX"
    bad_wkt = None
    wkt_vlr = _find_vlr(vlrs, ("LASF_Projection", "liblas"), 2112)
    if wkt_vlr is not None:
        wkt = _wkt_text(wkt_vlr)
        if not wkt:
            warnings.append(f"{path}: the WKT VLR is empty: the CRS is read from the GeoTIFF keys")
        else:
            if _parses(wkt):
                return wkt, "WKT VLR", warnings
            shown = wkt if len(wkt) <= 60 else wkt[:57] + "..."
            bad_wkt = CrsError(f"{path}: WKT VLR: cannot understand the CRS {shown!r}")
            warnings.append(f"{bad_wkt}: the CRS is read from the GeoTIFF keys")
    keys = _find_vlr(vlrs, ("LASF_Projection",), 34735)
    if keys is not None:
        doubles = _find_vlr(vlrs, ("LASF_Projection",), 34736)
        ascii_params = _find_vlr(vlrs, ("LASF_Projection",), 34737)
        wkt, messages = crs_from_geotiff_keys(_vlr_bytes(keys), b"" if doubles is None else _vlr_bytes(doubles),
                                              b"" if ascii_params is None else _vlr_bytes(ascii_params))
        code = _geokey_code(keys)
        if wkt:
            if wkt.startswith(("LOCAL_CS", "ENGCRS", "COMPD_CS[\"unnamed + ")) and "LOCAL_CS" in wkt:
                named = f": they name EPSG:{code}, which PROJ does not know" if code else ""
                warnings.append(f"{path}: GDAL reads the GeoTIFF keys as a local CRS, not tied to the earth{named}")
            return wkt, "GeoTIFF keys", warnings
        said = f" (they name EPSG:{code}; if that is right, give --crs EPSG:{code})" if code else ""
        why = f": {messages[-1]}" if messages else ""
        warnings.append(f"{path}: GDAL finds no CRS in the GeoTIFF keys{why}{said}")
    for users, rid, what in ((("LASF_Projection",), 4224, "WKT2 VLR"), (("PDAL",), 4225, "PROJJSON VLR")):
        v = _find_vlr(vlrs, users, rid)
        if v is not None:
            text = _wkt_text(v)
            if _parses(text):
                return text, what, warnings
            warnings.append(f"{path}: {what}: cannot understand the CRS {text[:60]!r}")
    if bad_wkt is not None:
        raise CrsError(f"{bad_wkt}{hint}") from None
    return None, "", warnings


def _parses(text):
    """True when osr reads the text as a spatial reference (whether usable or not)."""
    return read_srs(text) is not None


def _geokey_code(vlr):
    """The EPSG code of ProjectedCSTypeGeoKey (else GeographicTypeGeoKey), or None."""
    try:
        keys = {k.id: int(k.value_offset) for k in vlr.geo_keys if k.tiff_tag_location == 0}
    except Exception:  # noqa: BLE001 - a directory laspy could not parse
        return None
    for key in (_GEOKEY_PROJECTED, _GEOKEY_GEOGRAPHIC):
        if 1024 <= keys.get(key, 0) <= 32766:
            return keys[key]
    return None


def same_crs(wkt_a, wkt_b):
    """True when two CRS texts describe the same CRS (osr IsSame, not string equality)."""
    if wkt_a == wkt_b:
        return True
    if not wkt_a or not wkt_b:
        return False
    a, b = read_srs(wkt_a), read_srs(wkt_b)
    return a is not None and b is not None and bool(a.IsSame(b))


def require_crs(strips, crs=None):
    """The one CRS (WKT) of the strips, or the override; CrsError when there is none."""
    if crs:
        return crs_to_wkt(crs)
    missing = [s for s in strips if not s.crs_wkt]
    if missing or not strips:
        why = [w for s in missing for w in s.info.warnings if "CRS" in w or "GeoTIFF" in w]
        names = ", ".join(dict.fromkeys(s.name for s in missing)) or "the strips"
        raise CrsError(f"no CRS: {names} carry none and none was given"
                       + (f" ({'; '.join(dict.fromkeys(why))})" if why else "")
                       + "; give --crs EPSG:XXXX (the strips' projected CRS)")
    s = strips[0]
    try:
        _srs(s.crs_wkt, f"{s.path}: the CRS of its {s.info.crs_source or 'header'}")
    except CrsError as exc:
        why = [w for w in s.info.warnings if "CRS" in w]
        raise CrsError(f"{exc}{' (' + '; '.join(why) + ')' if why else ''}; give the strips' CRS with "
                       "--crs EPSG:XXXX") from None
    return s.crs_wkt


# --- header ------------------------------------------------------------------------
def _fatal(exc):
    """Exceptions that must pass: interrupts and StripCal's own (pyo3 panics from lazrs are
    BaseExceptions too, and are turned into LasError)."""
    return isinstance(exc, (KeyboardInterrupt, SystemExit, GeneratorExit, LasError, CrsError, Cancelled))


#: what laspy imports at its own import and StripCal never uses through it: the HTTP client of
#: its COPC reader (StripCal reads files, never URLs) and pyproj for its CRS helpers (StripCal
#: reads a file's CRS through GDAL): 0.05-0.08 s of a new process's start-up each
_LASPY_UNUSED = ("requests", "pyproj")


def laspy_module():
    """laspy, imported in a plain Python process (the command line, a worker) without the
    modules of _LASPY_UNUSED, which laspy imports only if they are there. Inside QGIS (other
    threads, other plugins) it is imported as it is. Later imports of them work as usual."""
    mod = sys.modules.get("laspy")
    if mod is not None:
        return mod
    blocked = [] if "qgis" in sys.modules else [m for m in _LASPY_UNUSED if m not in sys.modules]
    for name in blocked:
        sys.modules[name] = None            # import NAME: ModuleNotFoundError, which laspy expects
    try:
        import laspy
    finally:
        for name in blocked:
            if sys.modules.get(name, False) is None:
                del sys.modules[name]
    return laspy


def _laz_backends(name=""):
    """laspy LAZ backends: lazrs's sequential decompressor (as fast as the parallel one on
    chunked reads, and a corrupt laszip VLR gives an error instead of aborting the process),
    or only laszip (``name`` "laszip") for the files lazrs cannot decode."""
    laspy = laspy_module()
    found = laspy.LazBackend.detect_available()
    if name == "laszip":
        return (laspy.LazBackend.Laszip,)
    return tuple(b for b in found if b not in (laspy.LazBackend.LazrsParallel, laspy.LazBackend.Laszip)) or found


def laszip_available():
    """True when laspy's laszip backend (the ``laszip`` package) is installed."""
    laspy = laspy_module()
    return laspy.LazBackend.Laszip in laspy.LazBackend.detect_available()


def _laz_backend_for(path, kind):
    """"lazrs", or "laszip" for LASzip 1.x point-wise compression (which lazrs cannot decode);
    LasError saying what to install when laszip is needed and missing."""
    if kind != "pointwise":
        return "lazrs"
    if laszip_available():
        return "laszip"
    raise LasError(f"{path}: compressed with LASzip's old point-wise scheme (LASzip 1.x, compressor 1), which "
                   "lazrs cannot decode: install the laszip package (pip install laszip) into QGIS's Python, "
                   "or re-compress the file with a current LASzip/PDAL")


def laz_backends_for(path):
    """The laspy ``laz_backend`` argument that decodes this file (laszip for LASzip 1.x point-wise
    LAZ, which lazrs cannot read): for every ``laspy.open`` of an input, e.g. the correction's."""
    return _laz_backends(read_info(path).laz_backend)


def _laszip_vlr(header):
    """The header's laszip VLR (record 22204), or None."""
    return next((v for v in header.vlrs if getattr(v, "record_id", None) == 22204), None)


def laz_chunk_size(header):
    """Points per chunk of a LAZ file (its laszip VLR, as :func:`_check_laz` reads it), or None:
    variable-sized chunks, point-wise compression, no or a short VLR."""
    raw = _vlr_bytes(_laszip_vlr(header))
    if len(raw) < 16 or struct.unpack_from("<H", raw, 0)[0] not in (2, 3):
        return None
    size = struct.unpack_from("<I", raw, 12)[0]
    return size if 0 < size < 0xFFFFFFFF else None


def open_las(path, info=None):
    """laspy reader of a checked file, with the LAZ backend its header asked for (:func:`read_info`)."""
    return _open(os.fspath(path), info.laz_backend if info is not None else "")


def _open(path, laz_backend=""):
    laspy = laspy_module()

    try:
        return laspy.open(path, read_evlrs=True, laz_backend=_laz_backends(laz_backend))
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
    _check_vlr_lengths(path, header_size, point_offset, n_vlrs, size)
    if head[25] >= 4 and header_size >= 247 and len(head) >= 247:
        first_evlr, n_evlrs = struct.unpack_from("<QI", head, 235)
        if n_evlrs and (first_evlr > size or n_evlrs * 60 > size - first_evlr):
            raise LasError(f"{path}: corrupt or truncated: {n_evlrs} EVLRs from byte {first_evlr} "
                           f"do not fit in the file's {size} bytes")


def _check_vlr_lengths(path, header_size, point_offset, n_vlrs, size):
    """The VLRs, walked by their own lengths, end where the points begin (PDAL refuses a
    header whose VLR count or lengths run past the point data; laspy would read points as VLRs)."""
    end = header_size
    with open(path, "rb") as fh:
        for i in range(n_vlrs):
            fh.seek(end)
            b = fh.read(_VLR_HEADER)
            if len(b) < _VLR_HEADER:
                raise LasError(f"{path}: truncated: VLR {i + 1} of {n_vlrs} starts at byte {end}, past the end "
                               f"of the file ({size} bytes)")
            user = "".join(c if c.isascii() and c.isprintable() else "?" for c in
                           b[2:18].split(b"\0", 1)[0].decode("ascii", errors="replace"))
            rid, length = struct.unpack_from("<HH", b, 18)
            end += _VLR_HEADER + length
            if end > point_offset:
                raise LasError(
                    f"{path}: corrupt header: VLR {i + 1} of {n_vlrs} (user id {user!r}, record {rid}, "
                    f"{length} bytes) ends at byte {end}, past the start of the points at byte {point_offset}: "
                    "the header's VLR count or a VLR's length is wrong (PDAL refuses it too); re-export the file")


def _records_in_file(h, size):
    """How many whole point records an uncompressed file holds between the point offset and
    the first EVLR / waveform packet or the end of the file."""
    start = int(h.offset_to_point_data)
    end = size
    for attr in ("start_of_first_evlr", "start_of_waveform_data_packet_record"):
        v = int(getattr(h, attr, 0) or 0)
        if start < v < end:
            end = v
    return max(end - start, 0) // max(int(h.point_format.size), 1)


def _check_laz(path, header, size):
    """The laszip VLR and chunk table that lazrs trusts for its allocations.

    VLR data: compressor (uint16; 2, 3: chunked), ..., chunk size (uint32 at byte 12),
    number of items (uint16 at 32), items of (type, size, version) uint16. Point data start with the chunk table's offset (int64; -1: in the file's last 8
    bytes); the table starts with version and number of chunks (uint32 each)."""
    vlr = _laszip_vlr(header)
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
        return "pointwise"  # LASzip 1.x point-wise compression: no chunk table, and lazrs cannot decode it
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
    layers = _layers(raw, n_items)
    if struct.unpack_from("<H", raw, 0)[0] == 3 and layers:
        _check_layers(path, start + 8, table, n_chunks, record, layers, None if variable else chunk_size)


#: layers of each item of LAZ 1.4's layered chunks (point formats 6-10), by item type: the
#: point (9), RGB, RGB and NIR, wave packets; extra bytes (type 14) one layer a byte
_ITEM_LAYERS = {10: 9, 11: 1, 12: 2, 13: 1}
_EXTRA_BYTES_ITEM = 14


def _layers(raw, n_items):
    """The number of compressed layers of each chunk of a layered LAZ (0: items not known here)."""
    items = [struct.unpack_from("<HH", raw, 34 + 6 * i) for i in range(n_items)]
    if not items or any(t not in _ITEM_LAYERS and t != _EXTRA_BYTES_ITEM for t, _size in items):
        return 0
    return sum(size if t == _EXTRA_BYTES_ITEM else _ITEM_LAYERS[t] for t, size in items)


def _check_layers(path, first, table, n_chunks, record, layers, chunk_size):
    """Each layered chunk (its first point raw, its point count and its layers' byte sizes,
    then the layers) ends before the chunk table: lazrs reserves the sizes it reads there
    before it reads the layers, and a damaged size (up to 4 GB a layer) would take the
    process's memory (an out-of-memory abort or kill, not an error)."""
    at = first
    with open(path, "rb") as fh:
        for k in range(n_chunks):
            fh.seek(at + record)
            b = fh.read(4 + 4 * layers)
            if len(b) < 4 + 4 * layers:
                raise LasError(f"{path}: truncated: LAZ chunk {k + 1} of {n_chunks} starts at byte {at}, past the "
                               "end of its data")
            points, *sizes = struct.unpack(f"<I{layers}I", b)
            end = at + record + len(b) + sum(sizes)
            if end > table or (chunk_size is not None and points > chunk_size):
                raise LasError(f"{path}: corrupt LAZ: chunk {k + 1} of {n_chunks} (from byte {at}) claims {points:,} "
                               f"points in {sum(sizes):,} bytes of layers, past the chunk table at byte {table}"
                               + (f" or beyond the {chunk_size:,} points of a chunk" if chunk_size is not None else "")
                               + "; the file is damaged: copy it again")
            at = end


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
            info.crs_wkt, info.crs_source, crs_warnings = _header_crs(h, path)
            info.warnings += crs_warnings
        except CrsError:
            if need_crs:
                raise
        size = os.path.getsize(path)
        if info.compressed:
            info.laz_backend = _laz_backend_for(path, _check_laz(path, h, size))
        else:
            record = int(h.point_format.size)
            needed = int(h.offset_to_point_data) + info.point_count * record
            if size < needed:
                room = max(size - int(h.offset_to_point_data), 0) // max(record, 1)
                raise LasError(
                    f"{path}: truncated: the header claims {info.point_count} points of {record} "
                    f"bytes from byte {h.offset_to_point_data} ({needed} bytes), but the file has "
                    f"{size} bytes (room for {room} points); copy the file again")
            records = _records_in_file(h, size)
            if records > info.point_count:
                extra = records - info.point_count
                info.warnings.append(
                    f"{path}: the header counts {info.point_count:,} points but the file holds {records:,} point "
                    f"records: the {extra:,} records after the counted ones are not read (as PDAL does): they "
                    "take no part in the calibration or QC, a corrected LAS copies them unchanged after the "
                    "corrected points and a corrected LAZ leaves them out; fix the header's point count to "
                    "include them")
    return info


#: points read at each end of a file to learn of its points without reading them all (the time
#: system, the scanner channels). Of a LAZ file with chunks of one size, from its first chunk and
#: from the start of its last: a seek to a chunk's start costs nothing, into one it decompresses
#: the chunk up to there. 65,536 took 12 ms of a LAS file, 48 ms of a 1.5 M point LAZ
PROBE_POINTS = 4096


def probe_points(path, fields, n=PROBE_POINTS, info=None):
    """{field: array} of the first and last ``n`` points of ``path`` (laspy's names), the first
    then the last; of a LAZ file with chunks of one size the first ``n`` of its first chunk and
    of its last (that chunk stands for the file's end). ``info``: its header (:func:`read_info`),
    for the LAZ decoder it needs; what was read is kept there (``info.probe``) for the next probe."""
    if info is not None and info.probe is not None and info.probe[0] == n and set(fields) <= set(info.probe[1]):
        return {f: info.probe[1][f] for f in fields}
    try:
        with open_las(path, info) as reader:
            total = int(reader.header.point_count)
            chunk = laz_chunk_size(reader.header) if reader.header.are_points_compressed else None
            if chunk and total > chunk:
                n_head, start = min(n, chunk), (total - 1) // chunk * chunk
                n_tail = min(n_head, total - start)
            else:
                n_head, start = min(n, total), max(total - n, n)
                n_tail = total - start
            head = reader.read_points(n_head)
            parts = [{f: np.asarray(head[f]) for f in fields}]
            if n_tail > 0:
                reader.seek(start)
                tail = reader.read_points(n_tail)
                parts.append({f: np.asarray(tail[f]) for f in fields})
    except BaseException as exc:  # lazrs.LazrsError, pyo3 panics, laspy errors, short reads
        if _fatal(exc):
            raise
        raise LasError(f"{path}: cannot read its first and last points ({type(exc).__name__}: {exc}); the file "
                       "is truncated or corrupt") from exc
    got = {f: np.concatenate([p[f] for p in parts]) for f in fields}
    if info is not None:
        info.probe = (n, got)
    return got


def _check_channels(info, channel=None):
    """Point formats 6-10 name each point's scanner channel: the file's first and last points
    probed (``info.scanner_channels`` counts them); a file of several channels
    refused unless ``channel`` chooses one (each channel of a multi-channel scanner is a scanner
    of its own, with its own mounting and bore-sight: calibrated as one they would be mixed)."""
    if channel is not None and info.point_format < 6:
        raise LasError(f"{info.path}: point format {info.point_format} names no scanner channel (formats 6-10 "
                       f"do): its points cannot be chosen by channel {channel}; leave scanner_channel unset")
    if info.point_format < 6 or info.point_count == 0:
        return
    # the times too: the correction's time probe reads the same points
    probed = probe_points(info.path, ("scanner_channel", "gps_time"), info=info)["scanner_channel"]
    counts = info.scanner_channels
    if channel is not None:
        return          # the channel's points are chosen as they are read (none: refused then)
    if len(counts) > 1:
        name = os.path.basename(info.path)
        stem = os.path.splitext(name)[0]
        first = min(counts)
        shares = ", ".join(f"channel {i}: {c / probed.size:.0%}" for i, c in counts.items())
        raise LasError(
            f"{info.path}: its points come from {len(counts)} scanner channels ({shares} of {probed.size:,} "
            "points at its start and end): StripCal calibrates one scanner at a time, and each channel of a "
            "multi-channel scanner has its own mounting and bore-sight. Split the file by channel (PDAL: "
            f"pdal translate {name} {stem}_ch{first}.las range "
            f"--filters.range.limits=\"ScannerChannel[{first}:{first}]\", and so for each channel) "
            "and calibrate and correct each channel's strips on their own, with that channel's mounting; or "
            "choose one channel with --scanner-channel N (only its points are then read and corrected)")


def read_info(path):
    """Header facts of a LAS/LAZ file (no points read). LasError/CrsError when unusable."""
    return _info(path)


#: cells of the occupancy grid a summary counts the density on: at most this many
DENSITY_MAX_CELLS = 1 << 24


def summarize(path, crs=None, progress=None, chunk_size=1_000_000):
    """:class:`LasSummary` of one file: every point read in chunks (no GPS time, no points,
    any CRS allowed: as PDAL reads it). LasError/CrsError when the file is unreadable.
    The density counts the points per square metre of the cells of a grid (side about two
    mean point spacings, at least 1 m) that hold points; ``crs`` (WKT) gives the unit when
    the file has none."""
    from .timesystem import detect_system

    progress = ensure(progress)
    info = _info(os.fspath(path), need_crs=False)
    out = LasSummary(info=info)
    grid = _DensityGrid(info, crs or info.crs_wkt)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    t_lo, t_hi, a_lo, a_hi = np.inf, -np.inf, np.inf, -np.inf
    ids, channels = {}, {}
    mins, maxs = np.asarray(info.mins, float), np.asarray(info.maxs, float)
    tol = np.maximum(BOUNDS_TOLERANCE * (maxs - mins), BOUNDS_TOLERANCE_STEPS * np.asarray(info.scales, float))
    bounded = bool(np.any(mins != 0) or np.any(maxs != 0))
    for attempt in ("first", "laszip"):
        pos = 0
        try:
            with _open(info.path, info.laz_backend) as reader:
                scaled = reader.header.point_format.id >= 6
                has_time = "gps_time" in reader.header.point_format.dimension_names
                for chunk in reader.chunk_iterator(chunk_size):
                    k = len(chunk)
                    if k == 0:
                        break
                    xyz = [np.asarray(getattr(chunk, a), dtype=float) for a in "xyz"]
                    for i, v in enumerate(xyz):
                        lo[i], hi[i] = min(lo[i], v.min()), max(hi[i], v.max())
                        if bounded:
                            out.outside_bounds += int(np.count_nonzero((v < mins[i] - tol[i]) | (v > maxs[i] + tol[i])))
                    grid.add(xyz[0], xyz[1])
                    if has_time:
                        t = np.asarray(chunk.gps_time, dtype=float)
                        ok = np.isfinite(t)
                        out.non_finite_times += int(k - ok.sum())
                        if ok.any():
                            t_lo, t_hi = min(t_lo, t[ok].min()), max(t_hi, t[ok].max())
                    a = (np.asarray(chunk.scan_angle, dtype=float) * SCAN_ANGLE_UNIT_DEG if scaled
                         else np.asarray(chunk.scan_angle_rank, dtype=float))
                    a_lo, a_hi = min(a_lo, a.min()), max(a_hi, a.max())
                    for key, c in zip(*np.unique(np.asarray(chunk.point_source_id), return_counts=True)):
                        ids[int(key)] = ids.get(int(key), 0) + int(c)
                    if scaled:
                        for key, c in zip(*np.unique(np.asarray(chunk.scanner_channel), return_counts=True)):
                            channels[int(key)] = channels.get(int(key), 0) + int(c)
                    pos += k
                    progress.update(pos / max(info.point_count, 1), f"reading {os.path.basename(info.path)}")
                    progress.check()
            break
        except BaseException as exc:  # lazrs errors, pyo3 panics, laspy errors, short reads
            if _fatal(exc):
                raise
            if attempt == "first" and info.compressed and info.laz_backend == "lazrs" and laszip_available():
                info.laz_backend = "laszip"
                out, ids, channels, grid = LasSummary(info=info), {}, {}, _DensityGrid(info, crs or info.crs_wkt)
                lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
                t_lo, t_hi, a_lo, a_hi = np.inf, -np.inf, np.inf, -np.inf
                continue
            raise LasError(f"{info.path}: cannot read the points after point {pos} of {info.point_count} "
                           f"({type(exc).__name__}: {exc}); the file is truncated or corrupt") from exc
    info.reader = "laspy"
    out.n_points = pos
    if pos != info.point_count:
        raise LasError(f"{info.path}: truncated: the header claims {info.point_count} points but only {pos} "
                       "could be read")
    out.point_source_ids = dict(sorted(ids.items()))
    if info.point_format >= 6:
        out.scanner_channels = dict(sorted(channels.items()))
    if pos:
        out.bounds = tuple(float(v) for v in np.concatenate([lo, hi]))
        out.scan_angle_deg = (float(a_lo), float(a_hi))
        out.density_per_m2, out.density_cell_m = grid.density(pos)
    if t_lo <= t_hi:
        out.gps_time = (float(t_lo), float(t_hi))
        out.time_system = detect_system(info, out.gps_time)
    return out


class _DensityGrid:
    """Occupied cells of a regular grid over the header's bounds (a bitmap of at most
    DENSITY_MAX_CELLS cells)."""

    def __init__(self, info, crs_wkt):
        unit_m, lat = 1.0, 0.0
        if crs_wkt:
            try:
                from osgeo import osr

                srs = parse_srs(crs_wkt, "CRS")
                geographic = bool(srs.IsGeographic())
                unit_m = (6378137.0 * srs.GetAngularUnits()) if geographic else srs.GetLinearUnits()
                if geographic:
                    lat = np.radians(0.5 * (info.mins[1] + info.maxs[1]))
                    del osr
            except CrsError:
                pass
        self.mx, self.my = unit_m * max(np.cos(lat), 1e-6), unit_m    # metres per CRS unit in x, y
        self.x0, self.y0 = float(info.mins[0]), float(info.mins[1])
        w = max(float(info.maxs[0] - info.mins[0]) * self.mx, 1e-9)
        h = max(float(info.maxs[1] - info.mins[1]) * self.my, 1e-9)
        n = max(int(info.point_count), 1)
        self.cell_m = max(1.0, 2.0 * np.sqrt(w * h / n), np.sqrt(w * h / DENSITY_MAX_CELLS))
        self.nx = int(w // self.cell_m) + 1
        self.ny = int(h // self.cell_m) + 1
        self.bits = np.zeros(self.nx * self.ny, dtype=bool) if self.nx * self.ny <= 4 * DENSITY_MAX_CELLS else None

    def add(self, x, y):
        if self.bits is None:
            return
        ix = np.floor((x - self.x0) * self.mx / self.cell_m)
        iy = np.floor((y - self.y0) * self.my / self.cell_m)
        ok = (ix >= 0) & (ix < self.nx) & (iy >= 0) & (iy < self.ny)
        self.bits[(ix[ok] * self.ny + iy[ok]).astype(np.int64)] = True

    def density(self, n):
        if self.bits is None or not self.bits.any():
            return None, None
        return float(n / (np.count_nonzero(self.bits) * self.cell_m ** 2)), float(self.cell_m)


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


def _chunks_laspy(info, progress, chunk_size, thin=None, sources=None, boxes=None, at=None, channel=None):
    """The file's points chunk by chunk: (first point index, dict of the Strip arrays, the rows
    of the chunk they are). With ``thin`` (:class:`~.thin.GridThinner`) only the rows it keeps
    and only the arrays the calibration uses (no intensity, returns or classification),
    chosen on the raw integer coordinates before any field is converted, with ``boxes`` (K, 4:
    xmin, ymin, xmax, ymax) only those in a cell that meets one, and always each chunk's first
    and last point in time (so the strip keeps its time range); ``sources`` (an int64 array of 65536) counts
    every point read per point_source_id. With ``at`` (ascending file indices) only those
    points, and only their x, y, z. With ``channel`` (point formats 6-10) only that scanner
    channel's points (then ``rows`` are always given)."""
    n = info.point_count
    pos = 0
    try:
        with _open(info.path, info.laz_backend) as reader:
            scaled = reader.header.point_format.id >= 6
            scales, offsets = tuple(reader.header.scales), tuple(reader.header.offsets)
            # thinned: only the kept rows are copied out of a chunk, so an uncompressed file's
            # records are mapped from the file, not read
            chunks = (reader.chunk_iterator(chunk_size) if thin is None or info.compressed
                      else _record_chunks(reader.header, info.path, chunk_size))
            for chunk in chunks:
                k = len(chunk)
                if k == 0:
                    break
                rows = picked = None
                if at is not None:
                    lo, hi = np.searchsorted(at, [pos, pos + k])
                    rows = at[lo:hi] - pos
                    chunk = _take(chunk, rows)
                elif channel is not None:
                    picked = np.flatnonzero(np.asarray(chunk.scanner_channel) == channel)
                    if picked.size == 0:            # none of the channel's points here
                        pos += k
                        progress.update(pos / n, f"reading {os.path.basename(info.path)}: {pos:,} of {n:,} points")
                        progress.check()
                        continue
                    if picked.size < k:
                        chunk = _take(chunk, picked)
                    rows = picked
                if thin is not None:
                    rows, arrays = _thinned(chunk, thin, scales, offsets, scaled, sources, boxes)
                    if picked is not None:
                        rows = picked[rows]
                else:
                    if sources is not None:
                        _count_sources(sources, np.asarray(chunk.point_source_id))
                    arrays = _arrays(chunk, scaled, "xyz" if at is not None else "all")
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


def record_chunks(fh, start, total, record_size, chunk_size):
    """The point records of an uncompressed LAS file from byte ``start`` of ``fh``: uint8
    arrays of up to ``chunk_size`` whole records, ``total`` records in all, the last one short
    where the file is (and none after it); each in a buffer of its own (the correction
    writes chunk k - 1 while it reads k + 1)."""
    fh.seek(start)
    left = int(total)
    while left > 0:
        k = min(int(chunk_size), left)
        view = np.empty(k * record_size, dtype=np.uint8)
        got = fh.readinto(memoryview(view))
        if got < view.size:
            k = got // record_size
            if k:
                yield view[:k * record_size]
            return
        left -= k
        yield view


def _record_chunks(header, path, chunk_size):
    """Chunks of laspy records (ScaleAwarePointRecord, read-only) of an uncompressed LAS,
    each mapped from the file (:func:`mapped_records`): no copy into fresh memory, whose page
    faults cost a read of small files more than the reading itself."""
    laspy = laspy_module()

    dtype = header.point_format.dtype()
    for records in mapped_records(path, int(header.offset_to_point_data), int(header.point_count), dtype,
                                  chunk_size):
        yield laspy.ScaleAwarePointRecord(records, header.point_format, header.scales, header.offsets)


def mapped_records(path, start, total, dtype, chunk_size):
    """Read-only arrays of up to ``chunk_size`` records (``dtype``) of ``path`` from byte
    ``start``, ``total`` records in all, each a window of the file mapped into memory, unmapped
    when the array is gone (a process's memory holds one chunk, not the file); the last one
    short where the file is (and none after it). Where the file cannot be mapped (a file
    system without it), the rest is read (:func:`record_chunks`)."""
    import mmap

    dtype = np.dtype(dtype)
    size = dtype.itemsize
    with open(path, "rb") as fh:
        have = min(int(total), max(os.fstat(fh.fileno()).st_size - int(start), 0) // size)
        for first in range(0, have, int(chunk_size)):
            k = min(int(chunk_size), have - first)
            at = int(start) + first * size
            base = at - at % mmap.ALLOCATIONGRANULARITY
            try:
                window = mmap.mmap(fh.fileno(), at + k * size - base, access=mmap.ACCESS_READ, offset=base)
            except (OSError, ValueError):
                for records in record_chunks(fh, at, have - first, size, chunk_size):
                    yield records.view(dtype)
                return
            yield np.frombuffer(window, dtype, k, at - base)


def _count_sources(sources, ids):
    """Add the points per point_source_id of ``ids`` to ``sources`` (65536 counts): a strip's
    chunk mostly holds one id, counted without a pass of bincount over the table."""
    lo, hi = int(ids.min()), int(ids.max())
    if lo == hi:
        sources[lo] += ids.size
    else:
        sources[:hi + 1] += np.bincount(ids, minlength=hi + 1)


def _arrays(chunk, scaled, which):
    """The Strip arrays of a laspy chunk: "xyz" or "all"."""
    out = {"x": np.asarray(chunk.x, dtype=float), "y": np.asarray(chunk.y, dtype=float),
           "z": np.asarray(chunk.z, dtype=float)}
    if which == "xyz":
        return out
    if scaled:
        angle = (np.asarray(chunk.scan_angle) * SCAN_ANGLE_UNIT_DEG).astype(np.float32)
    else:
        angle = np.asarray(chunk.scan_angle_rank, dtype=np.float32)
    out.update(gps_time=np.asarray(chunk.gps_time, dtype=float), scan_angle_deg=angle,
               point_source=np.asarray(chunk.point_source_id, np.uint16),
               intensity=np.asarray(chunk.intensity, np.uint16),
               return_number=np.asarray(chunk.return_number, np.uint8),
               number_of_returns=np.asarray(chunk.number_of_returns, np.uint8),
               classification=np.asarray(chunk.classification, np.uint8))
    return out


#: which does a thinned read's passes over a chunk: "auto" (the compiled kernel where
#: ``compiled.kernel.thinning`` takes it for the chunk's points), "numpy" or "numba"; the same
#: rows and values either way
THIN_KERNEL = "auto"


def _thinned(chunk, thin, scales, offsets, scaled, sources, boxes):
    """(rows, arrays) of a thinned read's chunk (:func:`_chunks_laspy`): its points counted into
    ``sources`` by id, the rows ``thin`` keeps (only in cells meeting ``boxes``) with the first
    and last point in time, and their arrays (:func:`_kept_arrays`). The compiled kernel's
    passes read the records in place, three where numpy takes about ten."""
    compiled = None
    if THIN_KERNEL != "numpy" and thin.cell_m > 0:
        from ..compiled import kernel

        compiled = kernel.thinning(THIN_KERNEL, len(chunk))
    layout = None if compiled is None else compiled.layout(chunk.array)
    if layout is None:
        if sources is not None:
            _count_sources(sources, np.asarray(chunk.point_source_id))
        rows = thin.select_raw(chunk.X, chunk.Y, scales, offsets, boxes)
        t = np.asarray(chunk.gps_time)
        rows = _with_rows(rows, (int(np.argmin(t)), int(np.argmax(t))))
        return rows, _kept_arrays(chunk, rows, scaled)
    records, (at, angle) = chunk.array, layout
    ends, t_ends = compiled.scan(records, at, np.zeros(1 << 16, np.int64) if sources is None else sources)
    plan = thin.table(ends, scales, offsets, len(records), boxes)
    if plan is None:                 # sorted cells: numpy's
        rows = _with_rows(thin.select_raw(chunk.X, chunk.Y, scales, offsets, boxes), t_ends)
    else:
        rows = compiled.rows(records, at, scales, offsets, thin.inverse(), *plan, t_ends)
    arrays = _kept_buffers(rows.size)
    compiled.gather(records, at, angle, SCAN_ANGLE_UNIT_DEG, rows, chunk.scales, chunk.offsets, arrays)
    return rows, arrays


def _kept_buffers(k):
    """The arrays of :func:`_kept_arrays` for ``k`` points, empty."""
    # by lifetime: x, y, z may be given back after the reconstruction (stages.RELEASE_MIN_POINTS)
    return dict(_together(k, (("x", np.float64), ("y", np.float64), ("z", np.float64))),
                **_together(k, (("gps_time", np.float64), ("scan_angle_deg", np.float32),
                                ("point_source", np.uint16))))


def _kept_arrays(chunk, rows, scaled):
    """The arrays the calibration uses (no intensity, returns or classification) of the
    chunk's ``rows``, converted as :func:`_arrays` converts them, a block of :data:`BLOCK` rows
    at a time through one scratch of records (no copy of all the kept records beside them).
    Not ``_arrays(_take(...))`` per block: its new records and arrays in every block made the
    4 x 0.5 M read 4 % slower (two runs of 21 pairs); the thinned read's tests hold the two
    conversions to the same values."""
    arr = np.ascontiguousarray(chunk.array)
    whole = arr.view(f"V{arr.dtype.itemsize}")
    k = rows.size
    out = _kept_buffers(k)
    scratch = np.empty(min(k, BLOCK), arr.dtype)
    angle = np.empty(scratch.size)
    for start in range(0, k, BLOCK):
        part = slice(start, min(start + BLOCK, k))
        sub = scratch[:part.stop - start]
        np.take(whole, rows[part], out=sub.view(whole.dtype), mode="clip")
        for key, dim, sc, off in zip("xyz", "XYZ", chunk.scales, chunk.offsets):
            v = out[key][part]
            np.multiply(sub[dim], sc, out=v)          # as laspy scales: integer * scale + offset
            v += off
        out["gps_time"][part] = sub["gps_time"]
        out["point_source"][part] = sub["point_source_id"]
        if scaled:
            np.multiply(sub["scan_angle"], SCAN_ANGLE_UNIT_DEG, out=angle[:sub.size])
            out["scan_angle_deg"][part] = angle[:sub.size]
        else:
            out["scan_angle_deg"][part] = sub["scan_angle_rank"]
    return out


def _together(k, fields):
    """{name: array of k values of its dtype} for ``fields`` (largest items first), views of one
    allocation: one allocation of a chunk's kept points is large enough for numpy to ask for
    huge pages (from 4 MiB), one per field mostly is not, and a new process pays a page fault per
    4 KiB it first touches (4 x 0.5 M points: 28,800 faults -> 19,500, the read about 0.92 of
    the time). The arrays live as long as the longest-lived of them."""
    buf = np.empty(k * sum(np.dtype(dt).itemsize for _name, dt in fields), np.uint8)
    out, at = {}, 0
    for name, dt in fields:
        size = k * np.dtype(dt).itemsize
        out[name] = buf[at:at + size].view(dt)
        at += size
    return out


def _with_rows(rows, extra):
    """The ascending indices ``rows`` with the few ``extra`` ones added (np.union1d without
    sorting all of them again)."""
    extra = np.unique(np.asarray(extra, dtype=np.int64))
    at = np.searchsorted(rows, extra)
    present = at < rows.size
    present[present] = rows[at[present]] == extra[present]
    return np.insert(rows, at[~present], extra[~present])


def _take(chunk, rows):
    """chunk[rows] (a laspy ScaleAwarePointRecord) through a view of whole records: numpy's
    fancy indexing of the packed, unaligned record dtype copies field by field, 18x slower
    (65 ms against 3.6 ms for 282 k of 500 k points)."""
    laspy = laspy_module()

    arr = np.ascontiguousarray(chunk.array)
    taken = arr.view(f"V{arr.dtype.itemsize}")[rows].view(arr.dtype)
    return laspy.ScaleAwarePointRecord(taken, chunk.point_format, chunk.scales, chunk.offsets)


def _read_laspy(info, progress, chunk_size, channel=None):
    if channel is not None:       # the channel's points, their count not known before
        parts = []
        for pos, arrays, rows in _chunks_laspy(info, progress, chunk_size, channel=channel):
            arrays["index"] = rows.astype(np.int64) + pos
            parts.append(arrays)
        return _joined(parts, info, channel)
    out = _alloc_for(info)
    for pos, arrays, _ in _chunks_laspy(info, progress, chunk_size):
        s = slice(pos, pos + arrays["x"].size)
        for key, v in arrays.items():
            out[key][s] = v
    out["index"] = np.arange(info.point_count, dtype=np.int64)
    return out


def _joined(parts, info=None, channel=None):
    """The chunks' arrays as one (a LasError where a channel's points were asked for and the
    file holds none)."""
    if not parts:
        raise LasError(f"{info.path}: none of its {info.point_count:,} points is of scanner channel {channel}")
    return {key: np.concatenate([p[key] for p in parts]) if len(parts) > 1 else parts[0][key] for key in parts[0]}


def _read_thinned(info, progress, chunk_size, thin, boxes=None, channel=None):
    """Only the points ``thin`` keeps of each chunk (their file indices in "index"; see
    :func:`_chunks_laspy` for ``boxes`` and ``channel``), and the number of points read per
    point_source_id."""
    parts = []
    sources = np.zeros(1 << 16, np.int64)
    for pos, arrays, rows in _chunks_laspy(info, progress, chunk_size, thin, sources, boxes, channel=channel):
        index = rows.astype(np.int64, copy=False)
        index += pos
        arrays["index"] = index
        parts.append(arrays)
    ids = np.flatnonzero(sources)
    return _joined(parts, info, channel), dict(zip(ids.tolist(), sources[ids].tolist()))


def _read_pdal(info, progress, channel=None):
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
    out["index"] = np.arange(len(a), dtype=np.int64)
    if channel is not None:
        if "ScannerChannel" not in names:
            raise LasError(f"{info.path}: PDAL gives no ScannerChannel dimension to choose channel {channel} by")
        keep = np.asarray(a["ScannerChannel"]) == channel
        out = {key: v[keep] for key, v in out.items()}
    progress.update(1.0, f"read {os.path.basename(info.path)}")
    progress.check()
    return out


def load_reader():
    """Import what reading needs (laspy with its LAZ and GeoTIFF parts, GDAL's osr for the
    CRSs: 0.2-0.5 s on a fresh process) ahead of the reading, so that a caller timing the
    reading keeps this start-up apart."""
    laspy_module()
    from osgeo import gdal, osr  # noqa: F401  (gdal: the CRS checks' message handler)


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


def _checked(paths, crs, channel=None):
    """The header checks every reader runs before touching points: (paths, crs_wkt, infos);
    ``channel``: the scanner channel whose points are read (None: files of one channel)."""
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
    for info in infos:
        _check_channels(info, channel)
    if crs_wkt is None:
        _check_same_crs(infos)
    return paths, crs_wkt, infos


#: with ``near_others``, a file's points are kept within this distance of another file's header box
NEAR_OTHERS_MARGIN_M = 25.0


def read_strips(paths, split_by_point_source=False, crs=None, backend="auto", progress=None,
                chunk_size=1_000_000, split_by_time_gap_s=None, thin=None, near_others=False, scanner_channel=None):
    """Read LAS/LAZ files into Strips (one per file, per point_source_id, or per flight line).

    ``crs`` (EPSG:XXXX / WKT) overrides the files' CRS; without it strips in different
    CRSs are refused (CrsError) and strips without a CRS keep ``crs_wkt=None`` (see
    :func:`require_crs`). Every check runs on the headers before the points are read, and
    on the points (finite GPS times, coordinates inside the header bounds) before they are
    returned. ``split_by_point_source``: True (each id a strip), False (each file a strip)
    or "auto" (files holding several flight lines, i.e. ids, are split, and their
    ``info.warnings`` say so). ``split_by_time_gap_s``: files whose point source ids are all
    0 are split into flight lines where the sorted times jump by more than this (seconds).

    ``thin`` (a :class:`~.thin.GridThinner` in metres, taken into each file's CRS units) thins
    every chunk as it is read (laspy, whatever ``backend``): only the
    kept points are held, ``Strip.index`` gives their indices in the file and
    ``Strip.extra["points_read"]`` the strip's number of points before thinning. With
    ``near_others`` too, only the points within NEAR_OTHERS_MARGIN_M of another file's header
    bounding box are kept (where two strips can overlap). ``scanner_channel`` (point formats
    6-10): only that channel's points (``Strip.index`` their indices in the file), of files
    that may hold several; without it a file of several channels is refused."""
    progress = ensure(progress)
    paths, crs_wkt, infos = _checked(paths, crs, scanner_channel)
    if crs_wkt is not None:
        for info in infos:
            if info.crs_wkt and not same_crs(info.crs_wkt, crs_wkt):
                progress.info(f"{info.path}: its CRS {crs_name(info.crs_wkt)} is overridden by "
                              f"{crs_name(crs_wkt)}")
    use = _backend(backend)
    names = unique_names(paths)
    if thin is not None and thin.cell_m > 0:
        from ..compiled import kernel

        kernel.prepare(THIN_KERNEL, sum(i.point_count for i in infos), progress)   # large reads compile first

    def job(info, name):
        def run(sub):
            boxes, grid = None, None
            if thin is not None:                   # metres, in the file's CRS units (feet, degrees)
                unit_m = _unit_m(crs_wkt or info.crs_wkt)
                grid = thin.in_units(unit_m)
                if near_others:
                    m = NEAR_OTHERS_MARGIN_M / unit_m
                    boxes = np.array([(o.mins[0] - m, o.mins[1] - m, o.maxs[0] + m, o.maxs[1] + m)
                                      for o in infos if o is not info])
            arrays, by_source = _read_points(info, sub, chunk_size, use, grid, boxes, scanner_channel)
            read = {"points_read": info.point_count if scanner_channel is None else
                    sum(by_source.values()) if by_source is not None else int(arrays["x"].size)}
            if by_source is not None:
                read["points_read_by_source"] = by_source
            keep = _check_points(info, arrays)
            base = Strip(name=name, path=info.path, info=info, crs_wkt=crs_wkt or info.crs_wkt, extra=read,
                         **arrays)
            if keep is not None:
                base = base.subset(keep)
            return divide(base, split_by_point_source, split_by_time_gap_s)
        return run

    # files on parallel threads (decoding and thinning release the GIL) when thinned: each
    # file's memory is then its kept points only
    parts = threaded([job(i, n) for i, n in zip(infos, names)], progress, weights=[i.point_count for i in infos],
                     workers=None if thin is not None and use != "pdal" else 1, message="reading the strips")
    return [s for part in parts for s in part]


def _unit_m(crs_wkt):
    """Metres per horizontal unit of a CRS (1 without one, or one osr cannot read)."""
    if not crs_wkt:
        return 1.0
    try:
        return float(crs_facts(crs_wkt)["horizontal_unit_m"]) or 1.0
    except CrsError:
        return 1.0


def read_points_at(path, index, progress=None, chunk_size=1_000_000):
    """x, y, z (float arrays) of the points of a LAS/LAZ file at the given ascending file
    indices, streamed chunk by chunk (e.g. a corrected file at the points kept of its input)."""
    progress = ensure(progress)
    info = _info(os.fspath(path), need_crs=False)
    index = np.asarray(index, dtype=np.int64)
    if index.size and (index[0] < 0 or index[-1] >= info.point_count or np.any(np.diff(index) < 0)):
        raise LasError(f"{path}: point indices must be ascending within 0..{info.point_count - 1}")
    out = {k: np.empty(index.size) for k in ("x", "y", "z")}
    for pos, arrays, rows in _chunks_laspy(info, progress, chunk_size, at=index):
        lo = np.searchsorted(index, pos)
        for k in out:
            out[k][lo:lo + rows.size] = arrays[k]
    return out


def _read_points(info, progress, chunk_size, use, thin=None, boxes=None, channel=None):
    """(arrays, points read per point_source_id or None) of one file through PDAL or laspy
    (thinned reads always laspy: see :func:`_read_thinned`); a LAZ that lazrs fails to decode
    is read again with laszip when it is installed (a warning says so)."""
    if use == "pdal" and thin is None:
        arrays = _read_pdal(info, progress, channel)
        info.reader = "pdal"
        return arrays, None

    def once():
        if thin is not None:
            return _read_thinned(info, progress, chunk_size, thin, boxes, channel)
        return _read_laspy(info, progress, chunk_size, channel), None

    try:
        result = once()
    except LasError as exc:
        if not (info.compressed and info.laz_backend == "lazrs"):
            raise
        if not laszip_available():
            raise LasError(f"{exc}; lazrs could not decode it: installing the laszip package (pip install "
                           "laszip) lets StripCal try LASzip itself") from None
        info.laz_backend = "laszip"
        try:
            result = once()
        except LasError:
            raise exc from None
        info.warnings.append(f"{info.path}: lazrs could not decode the points ({exc}); read with LASzip instead")
    info.reader = "laspy"
    return result


def _check_times(info, t, first=0):
    """LasError when GPS times of a chunk (point ``first`` on) are NaN or infinite."""
    bad = ~np.isfinite(t)
    if bad.any():
        i = int(np.argmax(bad))
        n_nan = int(np.isnan(t).sum())
        where = f"of the {t.size:,} points from point {first:,} on" if first else f"of {t.size:,} points"
        raise LasError(f"{info.path}: {int(bad.sum()):,} {where} have a GPS time that is not a finite number "
                       f"({n_nan:,} NaN, {int(bad.sum()) - n_nan:,} infinite; the first is point {first + i:,}): "
                       "they cannot be matched to the trajectory; the file is corrupt or was exported wrongly: "
                       "re-export it, or remove those points")


def _check_points(info, arrays):
    """The points just read: finite GPS times (LasError otherwise), and coordinates inside the
    header's bounds. In a LAS file a few points outside (at most OUTLIER_SHARE of them: spurious
    records, bounds written before a filter) are left out, said in ``info.warnings``; more are
    refused, and so is any in a LAZ file (damaged compressed data decode to far-away
    coordinates), before any work. Returns the mask of the points kept, or None for all."""
    n = arrays["x"].size
    if not n:
        return None
    _check_times(info, arrays["gps_time"])
    mins, maxs = np.asarray(info.mins, float), np.asarray(info.maxs, float)
    if not (np.any(mins != 0) or np.any(maxs != 0)):
        info.warnings.append(f"{info.path}: the header bounds are all zero (not written): the coordinates "
                             "could not be checked against them")
        return None
    tol = np.maximum(BOUNDS_TOLERANCE * (maxs - mins), BOUNDS_TOLERANCE_STEPS * np.asarray(info.scales, float))
    outside = np.zeros(n, bool)
    worst = []
    for k, axis in enumerate("xyz"):
        v = arrays[axis]
        lo, hi = float(v.min()), float(v.max())
        if lo >= mins[k] - tol[k] and hi <= maxs[k] + tol[k]:
            continue
        outside |= (v < mins[k] - tol[k]) | (v > maxs[k] + tol[k])
        worst.append(f"{axis} {lo:.6g} .. {hi:.6g} against the header's {mins[k]:.6g} .. {maxs[k]:.6g}")
    m = int(outside.sum())
    if not m:
        return None
    if info.compressed:
        raise LasError(f"{info.path}: {m:,} of {n:,} points decode outside the header's bounds ({'; '.join(worst)}): "
                       "the compressed data are damaged (after a damaged byte LASzip decodes the rest of its "
                       "chunk to wrong coordinates, most of them still inside the bounds); copy or re-export the file")
    if m > OUTLIER_SHARE * n:
        raise LasError(f"{info.path}: {m:,} of {n:,} points lie outside the header's bounds ({'; '.join(worst)}): "
                       "the points are corrupt or the header is wrong; re-export or repair the file")
    info.warnings.append(f"{info.path}: {m:,} of {n:,} points lie outside the header's bounds "
                         f"({'; '.join(worst)}): left out as spurious (they take no part in the calibration)")
    return ~outside


#: a file's point source id (or time-gap line) with fewer points than this is no flight line
MIN_LINE_POINTS = 100
#: ... nor one holding less than this share of the file's points
MIN_LINE_SHARE = 0.01


def divide(strip, split_by_point_source=False, split_by_time_gap_s=None):
    """One file's Strip as calibration strips: itself, one per point source id, or one per
    flight line between time gaps (see :func:`read_strips`); what was done is said in
    ``strip.info.warnings``."""
    info = strip.info
    psid = strip.point_source if strip.point_source is not None else np.zeros(strip.n, np.uint16)
    ids, counts = _id_counts(psid)
    gap = split_by_time_gap_s
    zero_ids = ids.size == 1 and int(ids[0]) == 0
    if gap and zero_ids and split_by_point_source is not True:
        return _split_time(strip, float(gap))
    if gap and not zero_ids:
        info.warnings.append(f"{strip.path}: its points carry point source ids ({_id_list(ids)}): the split at "
                             "time gaps applies only to files whose ids are all 0")
    lines = ids[counts >= max(MIN_LINE_POINTS, MIN_LINE_SHARE * strip.n)]
    if split_by_point_source is True:
        return _split(strip)
    if split_by_point_source == "auto" and lines.size > 1:
        parts = _split(strip, keep=lines)
        left = int(strip.n - sum(p.n for p in parts))
        rest = (f"; the {left:,} points of the other ids ({_id_list(np.setdiff1d(ids, lines))}, too few for a "
                "line) take no part and are copied unchanged" if left else "")
        info.warnings.append(
            f"{strip.path}: holds {lines.size} flight lines (point source ids {_id_list(lines)}): calibrated "
            f"and checked as the strips {', '.join(p.name for p in parts)}{rest} (\"split_by_point_source\": false "
            "in the set-up keeps the file as one strip)")
        return parts
    if split_by_point_source is False and lines.size > 1:
        info.warnings.append(f"{strip.path}: holds {lines.size} point source ids ({_id_list(lines)}) but is "
                             "taken as one strip, as asked (--split-by-point-source splits it)")
    return [strip]


def _id_counts(psid):
    """np.unique(psid, return_counts=True), by a count table for LAS's 16-bit ids (no sort)."""
    if psid.size and psid.dtype.kind in "ui" and psid.dtype.itemsize <= 2:
        counts = np.bincount(psid)
        ids = np.flatnonzero(counts)
        return ids.astype(psid.dtype), counts[ids]
    return np.unique(psid, return_counts=True)


def _id_list(ids, most=8):
    ids = [int(i) for i in ids]
    return ", ".join(map(str, ids[:most])) + (f" and {len(ids) - most} more" if len(ids) > most else "")


def _split(strip, keep=None):
    """One Strip per point source id (only those in ``keep`` when given); each one's
    ``extra["points_read"]`` is its count before thinning when the read counted it."""
    psid = strip.point_source
    order = np.argsort(psid, kind="stable")
    ids, starts = np.unique(psid[order], return_index=True)
    ends = np.append(starts[1:], len(order))
    by_source = strip.extra.get("points_read_by_source")
    out = []
    for pid, a, b in zip(ids, starts, ends):
        if keep is not None and pid not in keep:
            continue
        s = strip.subset(order[a:b])
        s.name = f"{strip.name}#{int(pid)}"
        s.point_source_id = int(pid)
        s.extra = {"points_read": int(by_source.get(int(pid), b - a)) if by_source else int(b - a)}
        out.append(s)
    return out


def _split_time(strip, gap):
    """The flight lines of a file with no point source ids: the points between jumps of more
    than ``gap`` seconds in their sorted times (lines of too few points are left out)."""
    order = np.argsort(strip.gps_time, kind="stable")
    t = strip.gps_time[order]
    cuts = np.flatnonzero(np.diff(t) > gap) + 1
    if not cuts.size:
        return [strip]
    bounds = np.concatenate([[0], cuts, [t.size]])
    out, left = [], 0
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b - a < max(MIN_LINE_POINTS, MIN_LINE_SHARE * strip.n):
            left += int(b - a)
            continue
        s = strip.subset(np.sort(order[a:b]))
        s.line = len(out) + 1
        s.name = f"{strip.name}#line{s.line}"
        s.extra = {"points_read": int(round(s.n * strip.extra.get("points_read", strip.n) / max(strip.n, 1)))}
        out.append(s)
    if len(out) < 2:
        return [strip]
    rest = f"; {left:,} points between them, too few for a line, take no part" if left else ""
    strip.info.warnings.append(
        f"{strip.path}: no point source ids (all 0); split at time gaps longer than {gap:g} s into "
        f"{len(out)} flight lines {', '.join(s.name for s in out)}{rest}")
    return out


def read_time_ranges(paths, split_by_point_source=False, crs=None, progress=None, chunk_size=1_000_000,
                     scanner_channel=None):
    """Strips that hold only their header facts and GPS-time range, streamed in chunks.

    For the production step (`apply`), which needs each strip's time system and CRS but not
    its points in memory: each Strip's gps_time is [min, max] and its x/y/z/index are empty.
    The same header checks as :func:`read_strips` run first, and the GPS times are checked
    to be finite. ``split_by_point_source`` as in :func:`read_strips` (time gaps do not
    matter here: every line of a file gets the same sensor model). ``scanner_channel``: the
    channel that is corrected (files of several channels allowed; the ranges are every point's)."""
    progress = ensure(progress)
    paths, crs_wkt, infos = _checked(paths, crs, scanner_channel)
    out = []
    empty = np.empty(0)
    for k, (info, name) in enumerate(zip(infos, unique_names(paths))):
        ranges, counts = {}, {}
        pos = 0
        try:
            with _open(info.path, info.laz_backend) as reader:
                for chunk in reader.chunk_iterator(chunk_size):
                    if len(chunk) == 0:
                        break
                    t = np.asarray(chunk.gps_time)
                    _check_times(info, t, pos)
                    keys = np.asarray(chunk.point_source_id)
                    for key, c in zip(*np.unique(keys, return_counts=True)):
                        tk = t[keys == key]
                        lo, hi = ranges.get(int(key), (np.inf, -np.inf))
                        ranges[int(key)] = (min(lo, float(tk.min())), max(hi, float(tk.max())))
                        counts[int(key)] = counts.get(int(key), 0) + int(c)
                    pos += len(chunk)
                    progress.update((k + pos / max(info.point_count, 1)) / len(infos),
                                    f"scanning {os.path.basename(info.path)}")
                    progress.check()
        except BaseException as exc:
            if _fatal(exc):
                raise
            raise LasError(f"{info.path}: cannot read the points after point {pos} of {info.point_count} "
                           f"({type(exc).__name__}: {exc}); the file is truncated or corrupt") from exc
        ids = sorted(ranges)
        lines = [i for i in ids if counts[i] >= max(MIN_LINE_POINTS, MIN_LINE_SHARE * info.point_count)]
        split = split_by_point_source is True or (split_by_point_source == "auto" and len(lines) > 1)
        if split_by_point_source == "auto" and split:
            info.warnings.append(f"{info.path}: holds {len(lines)} flight lines (point source ids "
                                 f"{_id_list(lines)}): each is corrected as its own strip")
        groups = [(i, ranges[i]) for i in (ids if split_by_point_source is True else lines)] if split else \
            [(None, (min(r[0] for r in ranges.values()), max(r[1] for r in ranges.values())))] if ranges else []
        for key, (lo, hi) in groups:
            out.append(Strip(name=name if key is None else f"{name}#{key}", path=info.path,
                             x=empty, y=empty, z=empty, gps_time=np.array([lo, hi]),
                             index=np.empty(0, np.int64), info=info, crs_wkt=crs_wkt or info.crs_wkt,
                             point_source_id=key))
    return out


def unique_names(paths):
    """A name per file for strips, tables and output files: its stem; where stems collide
    the file name (foo.las, foo.laz), and where those collide too the names of the folders
    that tell them apart, joined with '_' (d1_strip, d2_strip). Never a path separator."""
    paths = [os.path.abspath(os.fspath(p)) for p in paths]
    stems = [os.path.splitext(os.path.basename(p))[0] for p in paths]
    bases = [os.path.basename(p) for p in paths]
    out = []
    for p, s, b in zip(paths, stems, bases):
        if stems.count(s) > 1:
            s = b if bases.count(b) == 1 else _folder_prefixed(p, [q for q, c in zip(paths, bases) if c == b], s)
        out.append(s)
    return out


def _folder_prefixed(path, same, name):
    """``name`` preceded by the shortest tail of ``path``'s folders that no other path in
    ``same`` shares, joined with '_'."""
    parts = os.path.dirname(path).strip(os.sep).split(os.sep)
    others = [os.path.dirname(q).strip(os.sep).split(os.sep) for q in same if q != path]
    for k in range(1, len(parts) + 1):
        tail = parts[-k:]
        if all(o[-k:] != tail for o in others):
            return "_".join(tail + [name])
    return "_".join(parts + [name])


def _check_duplicates(paths):
    seen = {}
    for p in paths:
        real = os.path.realpath(p)
        if real in seen:
            raise LasError(f"{p}: the same file is given twice (also as {seen[real]}); give each strip once")
        seen[real] = p
    sizes = {}
    for p in paths:
        sizes.setdefault(os.path.getsize(p), []).append(p)
    sums = {}
    for p in (p for same in sizes.values() if len(same) > 1 for p in same):   # one of a size differs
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
    laspy = laspy_module()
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
