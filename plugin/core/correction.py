"""Re-georeference a LAS/LAZ strip with new sensor parameters, chunk by chunk.

Per point: LAS coordinates -> ECEF (through the strip CRS), inverted with the a priori
sensor model into the measured range/scan angle (:func:`~.georeferencing.inverse_ecef`),
forward again with the new model (:func:`~.georeferencing.forward_ecef`), an optional
per-strip offset, ECEF -> CRS. The along-track residual of the inversion (zero for
consistent data) is kept along the new scanner x axis, so correcting with the a priori
model returns every point unchanged.

Only X/Y/Z and the header bounds change; every other dimension, the VLRs, EVLRs, CRS and
header fields are copied. The output is written to a hidden ``.NAME.partial`` beside it and
renamed when complete; on any error or cancel the partial file is removed.
"""

import copy
import io
import os

import numpy as np

from .errors import Cancelled, LasError, OutputError, TrajectoryError
from .georeferencing import forward_ecef, inverse_ecef, r_b2n, r_enu2e, r_n2e
from .outputs import wrap_os_error
from .progress import ensure

INT32_MIN, INT32_MAX = -(2 ** 31), 2 ** 31 - 1
#: room kept in the integer range for the correction's shifts when checking the offsets
#: up front (CRS units: metres, or degrees horizontally for a geographic CRS)
MARGIN_PROJECTED = 1000.0
MARGIN_GEOGRAPHIC = 0.01


class _Overflow(Exception):
    """Corrected coordinates left the int32 range of the current scale/offset."""

    def __init__(self, axis, value):
        super().__init__(axis, value)
        self.axis, self.value = axis, value


class _RecordingFile(io.FileIO):
    """The output file; remembers the first OSError of a write (lazrs reports a failed write
    as "Failed to call seek", without the errno that says the disk is full)."""

    error = None

    def write(self, b):
        try:
            return super().write(b)
        except OSError as exc:
            if self.error is None:
                self.error = exc
            raise


def _write_error(exc, raw, out_path):
    """The OutputError for a failure while writing: from the recorded OSError when there is one."""
    if isinstance(exc, OutputError):
        return exc
    err = raw.error if raw.error is not None else (exc if isinstance(exc, OSError) else None)
    if err is not None:
        return wrap_os_error(err, out_path)
    return OutputError(f"writing {out_path} failed ({exc}); nothing partial was kept")


def partial_path(out_path):
    """The temporary name an output is written under: ``.NAME.partial`` beside it."""
    d, b = os.path.split(os.path.abspath(os.fspath(out_path)))
    return os.path.join(d, f".{b}.partial")


def _same_file(a, b):
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _groups(point_source_id, sensor_apriori, sensor_new):
    """[(psid or None, a priori model, new model)]: which points get which models."""
    if point_source_id is not None:
        keys = [int(point_source_id)]
    elif isinstance(sensor_new, dict):
        keys = sorted(int(k) for k in sensor_new)
    elif isinstance(sensor_apriori, dict):
        keys = sorted(int(k) for k in sensor_apriori)
    else:
        return [(None, sensor_apriori, sensor_new)]
    out = []
    for k in keys:
        apri = sensor_apriori.get(k) if isinstance(sensor_apriori, dict) else sensor_apriori
        new = sensor_new.get(k) if isinstance(sensor_new, dict) else sensor_new
        if apri is None or new is None:
            raise ValueError(f"point source {k}: no {'a priori' if apri is None else 'new'} sensor model given")
        out.append((k, apri, new))
    return out


def _offsets_ecef(offset_l, psid, lat, lon, frame):
    """Per-point offset (N, 3) in ECEF from an offset in frame L (or per-psid dict), or None."""
    if offset_l is None:
        return None
    if isinstance(offset_l, dict):
        off = np.zeros((psid.size, 3))
        for k, v in offset_l.items():
            off[psid == int(k)] = np.asarray(v, dtype=float).reshape(3)
        if not off.any():
            return None
    else:
        off = np.broadcast_to(np.asarray(offset_l, dtype=float).reshape(3), (psid.size, 3))
    if frame is not None:
        return off @ frame.r_l2e.T
    return np.einsum("nij,nj->ni", r_enu2e(lat, lon), off)


def _check_offsets(header, crs):
    """Offsets that leave room for the correction: the input's, or the bounds' centre."""
    margin = np.array([MARGIN_GEOGRAPHIC if crs.is_geographic else MARGIN_PROJECTED] * 2 + [MARGIN_PROJECTED])
    scales = np.asarray(header.scales, dtype=float)
    offsets = np.asarray(header.offsets, dtype=float)
    if header.point_count == 0:
        return offsets, False
    lo = (np.asarray(header.mins) - margin - offsets) / scales
    hi = (np.asarray(header.maxs) + margin - offsets) / scales
    if np.all(lo >= INT32_MIN) and np.all(hi <= INT32_MAX):
        return offsets, False
    return _centred_offsets(header), True


def _centred_offsets(header):
    """The input offsets moved by whole scale steps to the centre of the bounds."""
    scales = np.asarray(header.scales, dtype=float)
    offsets = np.asarray(header.offsets, dtype=float)
    mid = 0.5 * (np.asarray(header.mins) + np.asarray(header.maxs))
    steps = np.round((mid - offsets) / scales)
    return offsets + steps * scales


def _scaled(ints, idx, scale, offset):
    """Scaled coordinates of the points ``idx`` from an integer field."""
    return ints[idx].astype(np.float64) * scale + offset


def _correct_chunk(chunk, groups, interpolate, to_week_seconds, offset_l, frame, crs, in_off, out_off, scales):
    """Correct one chunk in place (integer X/Y/Z). Returns (n_selected, n_changed, shifts)."""
    arr = chunk.array
    n = len(chunk)
    ints = {}
    steps = np.round((in_off - out_off) / scales).astype(np.int64)
    for i, ax in enumerate("XYZ"):
        ints[ax] = arr[ax].astype(np.int64) + steps[i]
    psid = np.asarray(arr["point_source_id"]).astype(np.int64)
    n_sel = n_chg = 0
    shifts = []
    for key, apri, new in groups:
        idx = np.arange(n) if key is None else np.flatnonzero(psid == key)
        if idx.size == 0:
            continue
        n_sel += idx.size
        t = to_week_seconds(np.asarray(arr["gps_time"], dtype=float)[idx])
        st = interpolate(np.asarray(t, dtype=float))
        pos = np.asarray(st.pos_ecef, dtype=float).reshape(-1, 3)
        ok = np.isfinite(pos).all(axis=1)
        valid = getattr(st, "valid", None)
        if valid is not None:
            ok &= np.asarray(valid, dtype=bool).reshape(-1)
        if not ok.any():
            continue
        idx = idx[ok]
        pos = pos[ok]
        lat, lon = np.asarray(st.lat)[ok], np.asarray(st.lon)[ok]
        att = (np.asarray(st.roll)[ok], np.asarray(st.pitch)[ok], np.asarray(st.heading)[ok])
        x = _scaled(arr["X"], idx, scales[0], in_off[0])
        y = _scaled(arr["Y"], idx, scales[1], in_off[1])
        z = _scaled(arr["Z"], idx, scales[2], in_off[2])
        p_old = crs.to_ecef(x, y, z)
        rho, theta, along = inverse_ecef(p_old, pos, lat, lon, *att, apri)
        p_new = forward_ecef(pos, lat, lon, *att, rho, theta, new)
        # keep the along-track residual along the new scanner x axis
        vb = along[:, None] * new.r_scanner_to_body()[:, 0]
        vn = np.einsum("nij,nj->ni", r_b2n(*att), vb)
        p_new += np.einsum("nij,nj->ni", r_n2e(lat, lon), vn)
        off = _offsets_ecef(offset_l, psid[idx], lat, lon, frame)
        if off is not None:
            p_new += off
        e, nn, h = crs.from_ecef(p_new)
        for i, (ax, v) in enumerate(zip("XYZ", (e, nn, h))):
            ints[ax][idx] = np.clip(np.round((v - out_off[i]) / scales[i]), -2.0 ** 62, 2.0 ** 62)
        shifts.append(np.linalg.norm(p_new - p_old, axis=1))
        n_chg += idx.size
    for i, ax in enumerate("XYZ"):
        v = ints[ax]
        if v.size and (v.min() < INT32_MIN or v.max() > INT32_MAX):
            raise _Overflow(ax, float(v[np.argmax(np.abs(v))]) * scales[i] + out_off[i])
        arr[ax] = v.astype(np.int32)
    chunk.offsets = np.array(out_off, dtype=float)
    return n_sel, n_chg, (np.concatenate(shifts) if shifts else np.empty(0))


def _keep_extra_bytes_vlr(hout, hin):
    """Put the input's extra-bytes VLR back: those dimensions are copied, so are their statistics
    (laspy 2.7 recomputes them per chunk, wrongly for one-element dimensions)."""
    for i, v in enumerate(hout.vlrs):
        if type(v).__name__ == "ExtraBytesVlr":
            original = [w for w in hin.vlrs if type(w).__name__ == "ExtraBytesVlr"]
            if original:
                hout.vlrs[i] = copy.deepcopy(original[0])
            return


def correct_strip(in_path, out_path, interpolate, to_week_seconds, sensor_apriori, sensor_new, crs, *,
                  point_source_id=None, offset_l=None, frame=None, chunk_size=1_000_000, laz=None,
                  progress=None):
    """Write ``out_path``: ``in_path`` re-georeferenced from ``sensor_apriori`` to ``sensor_new``.

    interpolate(t_week) -> state with lat, lon, h, pos_ecef (N, 3), roll, pitch, heading and
    optionally valid (points with valid False or non-finite positions are copied unchanged and
    counted in n_outside). to_week_seconds(gps_time) -> GPS seconds of week. crs: a
    :class:`~.georeferencing.CrsTransformer` of the strip's CRS.

    point_source_id: only that source's points change (the others are copied). sensor_new /
    sensor_apriori may be dicts {psid: SensorModel}: then only the listed sources change, each
    with its own model. offset_l: (3,) metres added to every corrected point in frame L
    (east, north, up of ``frame``, a LocalFrame; without a frame the local east-north-up at
    each trajectory position), or a dict {psid: (3,)}. laz: None keeps the input's
    compression.

    Scale and offset are kept unless the corrected coordinates would not fit the int32
    range; then the offsets move by whole scale steps to the centre of the bounds
    (``offset_changed``; unchanged points keep their exact coordinates).

    An existing ``out_path`` is replaced (the caller decides whether that is allowed).
    Returns {"n_points", "n_selected", "n_changed", "n_outside", "shift_rms_m",
    "shift_max_m", "offset_changed", "offsets", "compressed", "out"}."""
    import laspy

    in_path, out_path = os.fspath(in_path), os.fspath(out_path)
    progress = ensure(progress)
    if _same_file(in_path, out_path):
        raise OutputError(f"{out_path}: the output is the input file itself; StripCal never writes into an input")
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    groups = _groups(point_source_id, sensor_apriori, sensor_new)
    try:
        reader = laspy.open(in_path)
    except (laspy.errors.LaspyException, OSError, ValueError) as exc:
        raise LasError(f"{in_path}: cannot read as LAS/LAZ ({exc})") from exc
    with reader:
        header = reader.header
        if "gps_time" not in header.point_format.dimension_names:
            raise LasError(f"{in_path}: point format {header.point_format.id} has no GPS time; "
                           "the points cannot be matched to the trajectory")
        out_off, changed = _check_offsets(header, crs)
    for _ in range(2):
        try:
            result = _write(in_path, out_path, groups, interpolate, to_week_seconds, offset_l, frame, crs,
                            chunk_size, laz, out_off, progress)
        except _Overflow as ov:
            if not changed:
                with laspy.open(in_path) as r:
                    out_off, changed = _centred_offsets(r.header), True
                progress.info(f"{os.path.basename(in_path)}: corrected coordinates leave the LAS integer "
                              "range of the input offsets; writing again with offsets at the centre of the bounds")
                continue
            raise OutputError(
                f"{out_path}: corrected {ov.axis.lower()} = {ov.value:.3f} does not fit the LAS int32 range even "
                f"with offsets at the centre of the bounds (scale and offset {list(out_off)}): the correction moves "
                "points too far (check the calibration) or the scale is too fine for the extent") from None
        result["offset_changed"] = changed
        if changed:
            progress.info(f"{os.path.basename(out_path)}: new LAS offsets {list(result['offsets'])} "
                          "(the input's do not leave room for the corrected coordinates)")
        return result


def _write(in_path, out_path, groups, interpolate, to_week_seconds, offset_l, frame, crs, chunk_size, laz,
           out_off, progress):
    import laspy

    tmp = partial_path(out_path)
    name = os.path.basename(in_path)
    writer = raw = None
    try:
        with laspy.open(in_path) as reader:
            hin = reader.header
            total = int(hin.point_count)
            in_off = np.asarray(hin.offsets, dtype=float)
            scales = np.asarray(hin.scales, dtype=float)
            hout = copy.deepcopy(hin)
            hout.offsets = np.asarray(out_off, dtype=float)
            evlrs = hin.evlrs
            compress = bool(hin.are_points_compressed) if laz is None else bool(laz)
            try:
                raw = _RecordingFile(tmp, "w+")
            except OSError as exc:
                raise wrap_os_error(exc, os.path.dirname(os.path.abspath(out_path))) from exc
            try:
                writer = laspy.open(io.BufferedRandom(raw), mode="w", header=hout, do_compress=compress)
            except Exception as exc:  # noqa: BLE001 - any failure of the writer is an output failure
                raise _write_error(exc, raw, out_path) from exc
            done = n_sel = n_chg = 0
            sum2, smax = 0.0, 0.0
            it = iter(reader.chunk_iterator(chunk_size))
            while True:
                progress.check()
                try:
                    chunk = next(it)
                except StopIteration:
                    break
                except (laspy.errors.LaspyException, OSError, ValueError) as exc:
                    raise LasError(f"{in_path}: cannot read the points after {done} of {total} ({exc})") from exc
                if len(chunk) == 0:
                    break
                s, c, sh = _correct_chunk(chunk, groups, interpolate, to_week_seconds, offset_l, frame, crs,
                                          in_off, out_off, scales)
                n_sel += s
                n_chg += c
                if sh.size:
                    sum2 += float(np.sum(sh * sh))
                    smax = max(smax, float(sh.max()))
                try:
                    writer.write_points(chunk)
                except Exception as exc:  # noqa: BLE001
                    raise _write_error(exc, raw, out_path) from exc
                done += len(chunk)
                progress.update(done / max(total, 1), f"correcting {name}: {done:,} of {total:,} points written")
            if done < total:
                raise LasError(f"{in_path}: truncated: the header claims {total} points but only {done} could be "
                               "read; re-export the file")
            if n_sel and not n_chg:
                raise TrajectoryError(f"{in_path}: none of its {n_sel} points lies inside the trajectory "
                                      "coverage (check the trajectory file and the time system)")
            _keep_extra_bytes_vlr(writer.header, hin)
            try:
                if evlrs is not None and len(evlrs) > 0:
                    writer.write_evlrs(evlrs)
                writer.close()
                writer = None
                os.replace(tmp, out_path)
            except Exception as exc:  # noqa: BLE001
                raise _write_error(exc, raw, out_path) from exc
    except BaseException as exc:
        for f in (writer, raw):  # the writer closes the file; without a writer close it directly
            if f is not None:
                try:
                    f.close()
                except Exception:  # noqa: BLE001 - the original error is the one to report
                    pass
                break
        try:
            os.remove(tmp)
        except OSError:
            pass
        if isinstance(exc, Cancelled):
            raise Cancelled(f"cancelled while correcting {name}: the partial {os.path.basename(out_path)} "
                            "was removed") from None
        raise
    return {
        "n_points": done,
        "n_selected": n_sel,
        "n_changed": n_chg,
        "n_outside": n_sel - n_chg,
        "shift_rms_m": float(np.sqrt(sum2 / n_chg)) if n_chg else 0.0,
        "shift_max_m": smax,
        "offsets": [float(v) for v in out_off],
        "compressed": compress,
        "out": out_path,
    }
