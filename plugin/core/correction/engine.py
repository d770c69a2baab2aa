"""Re-georeference a LAS/LAZ strip with new sensor parameters, chunk by chunk, by one of two
methods (the shift model or the exact chain); outputs are written under a partial name and
renamed when complete (docs/ARCHITECTURE.md, Correction)."""

import copy
import io
import os
from concurrent.futures import ThreadPoolExecutor
from types import SimpleNamespace

import numpy as np

from ..errors import Cancelled, LasError, OutputError, TrajectoryError
from ..io.staging import finish_partial, partial_path, wrap_os_error
from ..progress import ensure
from .exact import INT32_MAX, INT32_MIN, _correct_block, _exact_ints, _Overflow
from .rawlas import _RawChunk, _RawLas, _RecordingFile
from .shiftmodel import ShiftModel, StepOverflow, shift_run

#: room kept in the integer range for the correction's shifts when checking the offsets
#: up front (CRS units: metres, or degrees horizontally for a geographic CRS)
MARGIN_PROJECTED = 1000.0
MARGIN_GEOGRAPHIC = 0.01
#: points computed at once: a block's arrays stay in the CPU caches
BLOCK = 1 << 17
#: default number of threads computing blocks (at most the number of cores)
MAX_THREADS = 4


def _write_error(exc, raw, out_path):
    """The OutputError for a failure while writing: from the recorded OSError when there is one."""
    if isinstance(exc, OutputError):
        return exc
    err = raw.error if raw.error is not None else (exc if isinstance(exc, OSError) else None)
    if err is not None:
        return wrap_os_error(err, out_path)
    return OutputError(f"writing {out_path} failed ({exc}); nothing partial was kept")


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


def _margin(crs):
    """How far (CRS units per axis) the correction may move points when the offsets passed
    :func:`_check_offsets`."""
    return np.array([MARGIN_GEOGRAPHIC if crs.is_geographic else MARGIN_PROJECTED] * 2 + [MARGIN_PROJECTED])


def _check_offsets(header, crs):
    """Offsets that leave room for the correction: the input's, or the bounds' centre."""
    margin = _margin(crs)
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


def _correct_block_fast(sel, arr, model, apri, new, offset, ctx):
    """_correct_block through the shift model (plugin.core.shiftmodel): the points sorted by
    time (when they are not), runs of servable segments shifted by the model in place, the
    others (trajectory ends and gaps) through the exact chain."""
    t = np.ascontiguousarray(ctx.to_week_seconds(np.ascontiguousarray(arr["gps_time"][sel], dtype=float)),
                             dtype=float)
    n = t.size
    if n == 0:
        return 0, 0.0, 0.0
    order = None
    if not (n < 2 or bool(np.all(t[1:] >= t[:-1]))):
        order = np.argsort(t, kind="stable")     # NaN last
        t = t[order]
    n_fin = n if np.isfinite(t[-1]) else int(np.count_nonzero(np.isfinite(t)))
    model.prepare(t[:n_fin], is_sorted=True)
    ints = [arr[ax][sel] for ax in "XYZ"]       # views of the record when sel is a slice
    copied = order is not None or not isinstance(sel, slice)
    if order is not None:
        ints = [v[order] for v in ints]
    served, other = model.runs(t[:n_fin])
    n_chg, sum2, smax = 0, 0.0, 0.0
    lo = np.full(3, INT32_MAX, dtype=np.int64)
    hi = np.full(3, INT32_MIN, dtype=np.int64)
    covered = 0
    for seg, a, e in served:
        try:
            s2, mx, (blo, bhi) = shift_run(seg, model.beta, model.kappa0, t[a:e], [v[a:e] for v in ints],
                                           ctx.scales, ctx.out_off, ctx.margin)
        except StepOverflow as ov:
            raise _Overflow("XYZ"[ov.axis], float(ov.value) * ctx.scales[ov.axis] + ctx.out_off[ov.axis]) from None
        n_chg, sum2, smax = n_chg + (e - a), sum2 + s2, max(smax, mx)
        np.minimum(lo, blo, out=lo)
        np.maximum(hi, bhi, out=hi)
        covered += e - a
    for a, e in other:
        ok = model.valid(t[a:e])
        if ok.any():
            idx = np.flatnonzero(ok) + a
            covers, new_ints, sh = _exact_ints(t[idx], [v[idx] for v in ints], apri, new, offset, None, ctx)
            idx = idx[covers]
            for i in range(3):
                ints[i][idx] = new_ints[i]
            if sh.size:
                n_chg, sum2, smax = n_chg + sh.size, sum2 + float(np.dot(sh, sh)), max(smax, float(sh.max()))
    if covered < n:   # the bounds of the points the runs did not hold
        rest = np.ones(n, dtype=bool)
        for _seg, a, e in served:
            rest[a:e] = False
        for i in range(3):
            v = ints[i][rest]
            lo[i], hi[i] = min(lo[i], int(v.min())), max(hi[i], int(v.max()))
    if copied:
        pos = (np.arange(len(arr))[sel] if isinstance(sel, slice) else np.asarray(sel))
        if order is not None:
            pos = pos[order]
        for i, ax in enumerate("XYZ"):
            arr[ax][pos] = ints[i]
    return n_chg, sum2, smax, (lo, hi)


def _correct_chunk(chunk, groups, ctx, pool=None, inline_first=False):
    """Start correcting one chunk in place: its integers move to the output offsets, then its
    blocks of BLOCK points are computed on ``pool``'s threads (without a pool: here, now;
    ``inline_first``: the first block here, so that lazily built interpolants are built
    once). Returns finish() -> (n_selected, n_changed, sum of squared shifts, largest
    shift), which waits for the blocks."""
    arr = chunk.array
    n = len(chunk)
    steps = np.round((ctx.in_off - ctx.out_off) / ctx.scales).astype(np.int64)
    for i, ax in enumerate("XYZ"):
        if steps[i]:
            v = arr[ax].astype(np.int64) + steps[i]
            if v.size and (v.min() < INT32_MIN or v.max() > INT32_MAX):
                raise _Overflow(ax, float(v[np.argmax(np.abs(v))]) * ctx.scales[i] + ctx.out_off[i])
            arr[ax] = v.astype(np.int32)
    chunk.offsets = np.array(ctx.out_off, dtype=float)
    if ctx.models is not None and n:
        # the shift models' segments for the whole chunk at once (one vectorised build) from
        # every 64th point; a segment holding none of those is built by its block
        t = np.asarray(ctx.to_week_seconds(np.asarray(arr["gps_time"][::64], dtype=float)), dtype=float)
        for model, _off in ctx.models.values():
            model.prepare(t)
    psid = None if groups[0][0] is None else np.asarray(arr["point_source_id"]).astype(np.int64)
    n_sel = 0
    jobs = []
    for key, apri, new in groups:
        if key is None:
            n_sel += n
            sels = [slice(a, min(a + BLOCK, n)) for a in range(0, n, BLOCK)]
        else:
            idx = np.flatnonzero(psid == key)
            n_sel += idx.size
            sels = [idx[a:a + BLOCK] for a in range(0, idx.size, BLOCK)]
        jobs += [(sel, apri, new, key) for sel in sels]

    def run(job):
        sel, apri, new, key = job
        if ctx.models is not None:
            model, offset = ctx.models[key]
            return _correct_block_fast(sel, arr, model, apri, new, offset, ctx)
        return _correct_block(sel, arr, apri, new, ctx)

    k = len(jobs) if pool is None else int(inline_first)
    done = [run(j) for j in jobs[:k]]
    futures = [pool.submit(run, j) for j in jobs[k:]]

    def finish():
        results = done + [f.result() for f in futures]
        # the chunk's integer bounds when the blocks hold all its points and report theirs
        if isinstance(chunk, _RawChunk) and n_sel == n and results and all(len(r) > 3 for r in results):
            chunk.bounds = (np.min([r[3][0] for r in results], axis=0), np.max([r[3][1] for r in results], axis=0))
        return (n_sel, sum(r[0] for r in results), sum(r[1] for r in results),
                max((r[2] for r in results), default=0.0))

    return finish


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
                  progress=None, threads=None, method="fast"):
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
    compression. threads: how many threads compute the blocks of a chunk (default: the
    cores, at most MAX_THREADS); with more than one, chunk k is computed while chunk k - 1
    is written and k + 1 read. The output does not depend on chunk_size or threads.
    interpolate and to_week_seconds are then called from several threads at once.

    method: "fast" (the default) computes the shifts from the shift model of
    :mod:`~.shiftmodel` (within 15 micrometres of the exact chain, several times faster),
    "exact" evaluates the exact chain per point; with a dict ``offset_l`` and no per-source
    sensor models the exact chain is used.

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
    threads = min(os.cpu_count() or 1, MAX_THREADS) if threads is None else int(threads)
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    groups = _groups(point_source_id, sensor_apriori, sensor_new)
    if method not in ("fast", "exact"):
        raise ValueError(f"method must be 'fast' or 'exact', got {method!r}")
    models = None
    if method == "fast" and not (isinstance(offset_l, dict) and groups[0][0] is None):
        models = {}
        for key, apri, new in groups:
            off = offset_l.get(key) if isinstance(offset_l, dict) else offset_l
            models[key] = (ShiftModel(interpolate, crs, apri, new, off, frame), off)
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
                            chunk_size, laz, out_off, progress, threads, models,
                            None if changed else _margin(crs))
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
           out_off, progress, threads, models=None, margin=None):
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
            use_raw = not hin.are_points_compressed and not compress
            try:
                if use_raw:
                    writer = _RawLas(in_path, hin, raw)
                    writer.begin()
                else:
                    writer = laspy.open(io.BufferedRandom(raw), mode="w", header=hout, do_compress=compress)
            except Exception as exc:  # noqa: BLE001 - any failure of the writer is an output failure
                raise _write_error(exc, raw, out_path) from exc
            done = n_sel = n_chg = 0
            sum2, smax = 0.0, 0.0
            ctx = SimpleNamespace(interpolate=interpolate, to_week_seconds=to_week_seconds, offset_l=offset_l,
                                  frame=frame, crs=crs, in_off=in_off, out_off=np.asarray(out_off, dtype=float),
                                  scales=scales, models=models, margin=margin)
            it = iter((writer if use_raw else reader).chunk_iterator(chunk_size))
            pool = ThreadPoolExecutor(threads) if threads > 1 else None
            pending = None
            try:
                # chunk k is computed on the pool while chunk k - 1 is written and k + 1 read
                while True:
                    progress.check()
                    try:
                        chunk = next(it)
                    except StopIteration:
                        chunk = None
                    except (laspy.errors.LaspyException, OSError, ValueError) as exc:
                        raise LasError(f"{in_path}: cannot read the points after {done} of {total} "
                                       f"({exc})") from exc
                    started = None
                    if chunk is not None and len(chunk):
                        started = (chunk, _correct_chunk(chunk, groups, ctx, pool,
                                                         inline_first=pending is None and done == 0))
                    if pending is not None:
                        s, c, s2, sm = pending[1]()
                        n_sel, n_chg, sum2, smax = n_sel + s, n_chg + c, sum2 + s2, max(smax, sm)
                        try:
                            writer.write_points(pending[0])
                        except Exception as exc:  # noqa: BLE001
                            raise _write_error(exc, raw, out_path) from exc
                        done += len(pending[0])
                        progress.update(done / max(total, 1),
                                        f"correcting {name}: {done:,} of {total:,} points written")
                    if started is None:
                        break
                    pending = started
            finally:
                if pool is not None:
                    pool.shutdown(wait=True, cancel_futures=True)
            if done < total:
                raise LasError(f"{in_path}: truncated: the header claims {total} points but only {done} could be "
                               "read; re-export the file")
            if n_sel and not n_chg:
                raise TrajectoryError(f"{in_path}: none of its {n_sel} points lies inside the trajectory "
                                      "coverage (check the trajectory file and the time system)")
            try:
                if use_raw:
                    writer.close(scales, out_off)
                    writer = None
                    raw.close()
                else:
                    _keep_extra_bytes_vlr(writer.header, hin)
                    if evlrs is not None and len(evlrs) > 0:
                        writer.write_evlrs(evlrs)
                    writer.close()
                    writer = None
                finish_partial(tmp, out_path)
            except Exception as exc:  # noqa: BLE001
                raise _write_error(exc, raw, out_path) from exc
    except BaseException as exc:
        if isinstance(writer, _RawLas):
            writer.abort()
            writer = None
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
        "method": "exact" if models is None else "fast",
    }
