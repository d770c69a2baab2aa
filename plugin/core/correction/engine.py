"""Re-georeference a LAS/LAZ strip with new sensor parameters, chunk by chunk, by one of two
methods (the shift model or the exact chain); outputs are written under a partial name and
renamed when complete (docs/ARCHITECTURE.md, Correction)."""

import copy
import io
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from ..compiled.kernel import choose as choose_kernel
from ..errors import Cancelled, LasError, OutputError, TrajectoryError
from ..io.las import PROBE_POINTS, probe_points
from ..io.staging import finish_partial, partial_path, wrap_os_error
from ..progress import ensure
from .exact import exact_ints
from .localmodel import Change, LocalModel
from .rawlas import _RawChunk, _RawLas, _RecordingFile

INT32_MIN, INT32_MAX = -(2 ** 31), 2 ** 31 - 1

#: room kept in the integer range for the correction's shifts when checking the offsets
#: up front (CRS units: metres, or degrees horizontally for a geographic CRS)
MARGIN_PROJECTED = 1000.0
MARGIN_GEOGRAPHIC = 0.01
#: points computed at once: a block's arrays stay in the CPU caches
BLOCK = 1 << 17
#: default number of threads computing blocks (at most the number of cores)
MAX_THREADS = 4


class _Overflow(Exception):
    """Corrected coordinates left the int32 range of the current scale/offset."""

    def __init__(self, axis, value):
        super().__init__(axis, value)
        self.axis, self.value = axis, value


def _write_error(exc, raw, out_path):
    """The OutputError for a failure while writing: from the recorded OSError when there is one."""
    if isinstance(exc, OutputError):
        return exc
    err = raw.error if raw.error is not None else (exc if isinstance(exc, OSError) else None)
    if err is not None:
        return wrap_os_error(err, out_path)
    return OutputError(f"writing {out_path} failed ({exc}); nothing partial was kept")


class _Writeback:
    """The written file's data sent to the disk in the background after each write (one flush
    at a time: a write while one runs asks for none), so that the final fsync of the commit
    finds little left to write. One thread for the file: starting one per write cost the
    writing thread about 0.1 s at 6 M points on two busy cores."""

    def __init__(self, fd):
        self.fd = fd
        self.thread = None
        self._asked = threading.Event()
        self._busy = self._done = False

    def kick(self):
        if self.thread is None:
            self.thread = threading.Thread(target=self._run, name="stripcal-writeback", daemon=True)
            self.thread.start()
        if not self._busy:
            self._asked.set()

    def _run(self):
        while True:
            self._asked.wait()
            self._asked.clear()
            if self._done:
                return
            self._busy = True
            try:
                getattr(os, "fdatasync", os.fsync)(self.fd)
            except OSError:     # the final fsync reports what matters
                pass
            finally:
                self._busy = False

    def wait(self):
        """Before the file is closed (the descriptor must outlive the flush)."""
        if self.thread is not None:
            self._done = True
            self._asked.set()
            self.thread.join()
            self.thread = None


class _TimeCheck:
    """GPS times that are not finite numbers, counted over the chunks as they are read, or over
    the blocks as they are computed (on the pool's threads: a block gives the index of its first
    point in the file; the week seconds it computes anyway are summed, contiguous, and only a
    block whose sum is not finite reads its times again). The file is refused at its end, as
    reading refuses it: the points cannot meet the trajectory."""

    def __init__(self):
        self.seen = self.bad = self.nan = 0
        self.first = None
        self._lock = threading.Lock()

    def count(self, gps_time, start=None, week_seconds=None):
        """Count ``gps_time`` (the file's times from point ``start``; None: right after the
        points counted so far). ``week_seconds``: their conversion, finite where they are."""
        t = np.asarray(gps_time)
        quick = t if week_seconds is None else week_seconds
        if t.size and np.isfinite(quick.sum()):   # a NaN or an infinity shows in the sum (one pass)
            with self._lock:
                self.seen += t.size
            return
        bad = ~np.isfinite(t)
        k = int(np.count_nonzero(bad))
        with self._lock:
            if k:
                first = (self.seen if start is None else start) + int(np.argmax(bad))
                self.first = first if self.first is None else min(self.first, first)
                self.bad += k
                self.nan += int(np.count_nonzero(np.isnan(t)))
            self.seen += t.size

    def check(self, path):
        if self.bad:
            raise LasError(f"{path}: {self.bad:,} of {self.seen:,} points have a GPS time that is not a finite number "
                           f"({self.nan:,} NaN, {self.bad - self.nan:,} infinite; the first is point {self.first:,}): "
                           "they cannot be matched to the trajectory; the file is corrupt or was exported wrongly: "
                           "re-export it, or remove those points")


def _same_file(a, b):
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


@dataclass
class Group:
    """The points of one source (``key`` a point source id, or None for all) and of one scanner
    channel (``channel``, or None for all) and their change."""

    key: object
    change: Change
    channel: object = None


def _scanner_channels(arr):
    """The scanner channel of each record of a point format 6-10 chunk (bits 4-5 of its
    classification flags byte)."""
    return (np.asarray(arr["classification_flags"]) >> 4) & 3


@dataclass
class BlockResult:
    """What correcting one block did: points changed, sum of squared and largest shift length
    (metres), the block's integer bounds (mins, maxs) after the correction."""

    n_changed: int
    sum_sq: float
    max_shift: float
    lo: np.ndarray
    hi: np.ndarray


@dataclass
class _Context:
    interpolate: object
    to_week_seconds: object
    crs: object
    in_off: np.ndarray
    out_off: np.ndarray
    scales: np.ndarray
    models: dict        # group key -> LocalModel (the default method), or None (the exact chain)


def _groups(point_source_id, sensor_apriori, sensor_new, corrections, frame, scanner_channel=None):
    """[Group]: which points get which change."""
    channel = None if scanner_channel is None else int(scanner_channel)
    dicts = [d for d in (sensor_new, sensor_apriori, corrections) if isinstance(d, dict)]
    if point_source_id is not None:
        keys = [int(point_source_id)]
    elif dicts:
        keys = sorted(int(k) for k in dicts[0])
    else:
        return [Group(None, Change(sensor_apriori, sensor_new, corrections, frame), channel)]
    out = []
    for k in keys:
        apri = sensor_apriori.get(k) if isinstance(sensor_apriori, dict) else sensor_apriori
        new = sensor_new.get(k) if isinstance(sensor_new, dict) else sensor_new
        corr = corrections.get(k) if isinstance(corrections, dict) else corrections
        if apri is None or new is None:
            raise ValueError(f"point source {k}: no {'a priori' if apri is None else 'new'} sensor model given")
        out.append(Group(k, Change(apri, new, corr, frame), channel))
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


def _correct_block(sel, arr, group, ctx, times=None, start=0):
    """Correct the points ``sel`` (a slice or indices) of the chunk record ``arr`` in place:
    sorted by time (when they are not), through the local model where it serves them (the
    default method), the others (and every point with the exact method) through the exact
    chain. _Overflow when a corrected coordinate leaves int32. ``times``: a _TimeCheck that
    counts the block's GPS times (a slice: the chunk's first point is point ``start`` of the
    file)."""
    raw = np.asarray(arr["gps_time"][sel], dtype=float)
    t = np.asarray(ctx.to_week_seconds(raw), dtype=float)
    if times is not None:
        times.count(raw, start + sel.start, t)
    n = t.size
    empty = BlockResult(0, 0.0, 0.0, np.full(3, INT32_MAX, dtype=np.int64), np.full(3, INT32_MIN, dtype=np.int64))
    if n == 0:
        return empty
    model = None if ctx.models is None else ctx.models[group.key]
    if model is not None:
        # a slice: the record's X/Y/Z in place; indices (a point source's or a channel's
        # points): their X/Y/Z gathered, shifted, and put back
        views = [arr[ax][sel] for ax in "XYZ"]
        done = _compiled_block(views, t, group, model, ctx)
        if done is not None:
            if not isinstance(sel, slice):
                for ax, v in zip("XYZ", views):
                    arr[ax][sel] = v
            return done
    order = None
    if not (n < 2 or bool(np.all(t[1:] >= t[:-1]))):
        order = np.argsort(t, kind="stable")     # NaN last
        t = t[order]
    n_fin = n if np.isfinite(t[-1]) else int(np.count_nonzero(np.isfinite(t)))
    ints = [np.asarray(arr[ax][sel], dtype=np.int64) for ax in "XYZ"]
    if order is not None:
        ints = [v[order] for v in ints]
    sq = np.zeros(n)
    changed = np.zeros(n, dtype=bool)
    rest = np.arange(n_fin)
    if model is not None:
        model.prepare(t[:n_fin])
        served, sq_m = model.apply(t[:n_fin], ints, ctx.scales, ctx.out_off)
        changed[:n_fin] = served
        sq[:n_fin] = sq_m
        rest = np.flatnonzero(~served)
    if rest.size:
        ok, new_ints, lengths = exact_ints(t[rest], [v[rest] for v in ints], group.change, ctx)
        idx = rest[ok]
        for i in range(3):
            ints[i][idx] = new_ints[i]
        changed[idx] = True
        sq[idx] = lengths * lengths
    lo = np.array([v.min() for v in ints], dtype=np.int64)
    hi = np.array([v.max() for v in ints], dtype=np.int64)
    for i in range(3):
        if lo[i] < INT32_MIN or hi[i] > INT32_MAX:
            bad = lo[i] if lo[i] < INT32_MIN else hi[i]
            raise _Overflow("XYZ"[i], float(bad) * ctx.scales[i] + ctx.out_off[i])
    pos = np.arange(len(arr))[sel] if isinstance(sel, slice) else np.asarray(sel)
    if order is not None:
        pos = pos[order]
    if isinstance(sel, slice) and order is None:
        for i, ax in enumerate("XYZ"):
            arr[ax][sel] = ints[i]
    else:
        for i, ax in enumerate("XYZ"):
            arr[ax][pos] = ints[i]
    n_chg = int(np.count_nonzero(changed))
    if not n_chg:
        return BlockResult(0, 0.0, 0.0, lo, hi)
    return BlockResult(n_chg, float(sq.sum()), float(np.sqrt(sq.max())), lo, hi)


def _compiled_block(views, t, group, model, ctx):
    """_correct_block through the compiled whole-block pass (the points' X/Y/Z int32 arrays
    ``views`` shifted in place, no sorting), the points it does not serve through the exact
    chain; None where the pass does not apply."""
    model.prepare(t)
    done = model.apply_block(t, views, ctx.scales, ctx.out_off)
    if done is None:
        return None
    served, sum_sq, max_sq, lo, hi = done
    n_chg = int(np.count_nonzero(served))
    if n_chg == t.size:     # every point served: none left to the exact chain, bounds all known
        return BlockResult(n_chg, float(sum_sq), float(np.sqrt(max_sq)), lo.astype(np.int64), hi.astype(np.int64))
    lo, hi = np.where(np.isfinite(lo), lo, INT32_MAX).astype(np.int64), np.where(np.isfinite(hi), hi, INT32_MIN).astype(np.int64)
    rest = np.flatnonzero(~served & np.isfinite(t))
    if rest.size:
        ints = [np.asarray(v[rest], dtype=np.int64) for v in views]
        ok, new_ints, lengths = exact_ints(t[rest], ints, group.change, ctx)
        for i in range(3):
            ints[i][ok] = new_ints[i]
            if ints[i].min() < INT32_MIN or ints[i].max() > INT32_MAX:
                bad = ints[i].min() if ints[i].min() < INT32_MIN else ints[i].max()
                raise _Overflow("XYZ"[i], float(bad) * ctx.scales[i] + ctx.out_off[i])
            views[i][rest] = ints[i]
        if lengths.size:
            n_chg += lengths.size
            sum_sq += float(np.dot(lengths, lengths))
            max_sq = max(max_sq, float(lengths.max()) ** 2)
    untouched = ~served
    if untouched.any():   # the bounds of the points the pass did not shift (the exact chain's included)
        for i in range(3):
            v = views[i][untouched]
            lo[i], hi[i] = min(lo[i], int(v.min())), max(hi[i], int(v.max()))
    return BlockResult(n_chg, float(sum_sq), float(np.sqrt(max_sq)), lo, hi)


def _every_point(groups):
    """Whether ``groups`` is the one group of all the points (no point source nor channel
    chosen): then the blocks are the chunk's slices in order and hold every point."""
    return len(groups) == 1 and groups[0].key is None and groups[0].channel is None


def _correct_chunk(chunk, groups, ctx, pool=None, inline_first=False, times=None, start=0):
    """Start correcting one chunk in place: its integers move to the output offsets, then its
    blocks of BLOCK points are computed on ``pool``'s threads (without a pool: here, now;
    ``inline_first``: the first block here, so that lazily built interpolants are built
    once). Returns finish(each=None) -> (n_selected, n_changed, sum of squared shifts, largest
    shift), which waits for the blocks and calls each(selection, BlockResult) for every block
    in order as soon as it is done. ``times``: the blocks count their GPS times into this
    _TimeCheck (they must then hold every point: one group of all; the chunk starts at point
    ``start`` of the file)."""
    if times is not None and not _every_point(groups):
        raise ValueError("the blocks count the GPS times only where they hold every point")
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
        # the cells of the whole chunk at once (one vectorised build) from every 64th point;
        # a cell holding none of those is built by its block
        t = np.asarray(ctx.to_week_seconds(np.asarray(arr["gps_time"][::64], dtype=float)), dtype=float)
        for model in ctx.models.values():
            model.prepare(t)
    psid = None if groups[0].key is None else np.asarray(arr["point_source_id"]).astype(np.int64)
    channel = None if groups[0].channel is None else _scanner_channels(arr)
    n_sel = 0
    jobs = []
    for group in groups:
        if group.key is None and group.channel is None:
            n_sel += n
            sels = [slice(a, min(a + BLOCK, n)) for a in range(0, n, BLOCK)]
        else:
            mine = True
            if group.key is not None:
                mine = psid == group.key
            if group.channel is not None:
                mine = mine & (channel == group.channel)
            idx = np.flatnonzero(mine)
            n_sel += idx.size
            sels = [idx[a:a + BLOCK] for a in range(0, idx.size, BLOCK)]
        jobs += [(sel, group) for sel in sels]

    def run(job):
        return _correct_block(job[0], arr, job[1], ctx, times, start)

    k = len(jobs) if pool is None else int(inline_first)
    done = [run(j) for j in jobs[:k]]
    futures = [pool.submit(run, j) for j in jobs[k:]]

    def finish(each=None):
        results = []
        for job, got in zip(jobs, done + futures):
            results.append(got if isinstance(got, BlockResult) else got.result())
            if each is not None:     # each block as soon as it and those before it are done
                each(job[0], results[-1])
        # the chunk's integer bounds when the blocks hold all its points (handed out one by one,
        # each block carries its own)
        if each is None and isinstance(chunk, _RawChunk) and n_sel == n and results:
            chunk.bounds = (np.min([r.lo for r in results], axis=0), np.max([r.hi for r in results], axis=0))
        return (n_sel, sum(r.n_changed for r in results), sum(r.sum_sq for r in results),
                max((r.max_shift for r in results), default=0.0))

    return finish


def time_probe(path, n=PROBE_POINTS, info=None):
    """The finite GPS times of the first and last ``n`` points of ``path``
    (:func:`~..io.las.probe_points`): what deciding the time system needs, without reading every
    point first. ``info``: its header (io.las.read_info), for the LAZ decoder it needs."""
    probed = probe_points(path, ("gps_time",), n, info)["gps_time"].astype(float)
    t = probed[np.isfinite(probed)]
    if not t.size:
        raise LasError(f"{path}: none of its first and last {min(n, probed.size):,} points has a finite GPS time; "
                       "re-export the file with the pulses' times")
    return np.array([t.min(), t.max()])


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
                  point_source_id=None, corrections=None, frame=None, chunk_size=1_000_000, laz=None,
                  progress=None, threads=None, method="fast", kernel="auto", scanner_channel=None):
    """Write ``out_path``: ``in_path`` re-georeferenced from ``sensor_apriori`` to ``sensor_new``.

    interpolate(t_week) -> state with lat, lon, h, pos_ecef (N, 3), roll, pitch, heading and
    optionally valid (points with valid False or non-finite positions are copied unchanged and
    counted in n_outside); with a ``kinematics(t)`` attribute (pos_ecef, attitude, covered)
    the default method uses that. to_week_seconds(gps_time) -> GPS seconds of week. crs: a
    :class:`~.geo.crs.CrsTransformer` of the strip's CRS.

    point_source_id: only that source's points change (the others are copied). sensor_new /
    sensor_apriori may be dicts {psid: SensorModel}: then only the listed sources change, each
    with its own model. scanner_channel (point formats 6-10): only that channel's points change
    (the others are copied: a multi-channel scanner's channels are corrected one at a time).
    corrections: the strip's trajectory correction for the new
    georeferencing (a :class:`~.geo.trajectory_correction.TrajectoryCorrection`, position in
    frame L of ``frame``, a LocalFrame; without a frame the local east-north-up at the
    aircraft), or a dict {psid: TrajectoryCorrection}. laz: None keeps the input's
    compression. threads: how many threads compute the blocks of a chunk (default: the
    cores, at most MAX_THREADS); with more than one, chunk k is computed while chunk k - 1
    is written and k + 1 read. The output does not depend on chunk_size or threads.
    interpolate and to_week_seconds are then called from several threads at once.

    method: "fast" (the default) evaluates the exact chain's model with the local models of
    :mod:`~.localmodel` (within a micrometre of the exact chain on any trajectory), "exact"
    the exact chain per point. kernel: the default method's per-point chain in "numpy", or
    compiled by "numba" (optional; "auto": numba when installed and the file is large enough,
    :data:`~.kernel.AUTO_MIN_POINTS`); the result's "kernel" says which ran.

    Scale and offset are kept unless the corrected coordinates would not fit the int32
    range; then the offsets move by whole scale steps to the centre of the bounds
    (``offset_changed``; unchanged points keep their exact coordinates).

    An existing ``out_path`` is replaced (the caller decides whether that is allowed).
    Returns {"n_points", "n_selected", "n_changed", "n_outside", "shift_rms_m",
    "shift_max_m", "offset_changed", "offsets", "compressed", "out", "method", "kernel"}."""
    from ..io.las import laspy_module

    laspy = laspy_module()

    in_path, out_path = os.fspath(in_path), os.fspath(out_path)
    progress = ensure(progress)
    if _same_file(in_path, out_path):
        raise OutputError(f"{out_path}: the output is the input file itself; StripCal never writes into an input")
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    threads = min(os.cpu_count() or 1, MAX_THREADS) if threads is None else int(threads)
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    if method not in ("fast", "exact"):
        raise ValueError(f"method must be 'fast' or 'exact', got {method!r}")
    groups = _groups(point_source_id, sensor_apriori, sensor_new, corrections, frame, scanner_channel)
    try:
        reader = laspy.open(in_path)
    except (laspy.errors.LaspyException, OSError, ValueError) as exc:
        raise LasError(f"{in_path}: cannot read as LAS/LAZ ({exc})") from exc
    with reader:
        header = reader.header
        used_kernel = choose_kernel(kernel, int(header.point_count)) if method == "fast" else None
        models = None
        if method == "fast":
            models = {g.key: LocalModel(interpolate, crs, g.change, used_kernel) for g in groups}
        if "gps_time" not in header.point_format.dimension_names:
            raise LasError(f"{in_path}: point format {header.point_format.id} has no GPS time; "
                           "the points cannot be matched to the trajectory")
        if scanner_channel is not None and header.point_format.id < 6:
            raise LasError(f"{in_path}: point format {header.point_format.id} names no scanner channel (formats "
                           f"6-10 do): its points cannot be chosen by channel {scanner_channel}")
        out_off, changed = _check_offsets(header, crs)
    for _ in range(2):
        try:
            result = _write(in_path, out_path, groups, interpolate, to_week_seconds, crs, chunk_size, laz,
                            out_off, progress, threads, models)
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
        result["kernel"] = used_kernel
        if changed:
            progress.info(f"{os.path.basename(out_path)}: new LAS offsets {list(result['offsets'])} "
                          "(the input's do not leave room for the corrected coordinates)")
        return result


def _block_writer(writer, chunk, flusher, raw, out_path):
    """each(selection, BlockResult) of a chunk's finish(): the block's records written (a
    _RawLas writer, the chunk's slices in order) and sent on to the disk."""

    def each(sel, result):
        try:
            writer.write_part(chunk, sel, result.lo, result.hi)
        except Exception as exc:  # noqa: BLE001 - any failure of the writer is an output failure
            raise _write_error(exc, raw, out_path) from exc
        flusher.kick()

    return each


def _write(in_path, out_path, groups, interpolate, to_week_seconds, crs, chunk_size, laz, out_off, progress,
           threads, models=None):
    from ..io.las import laspy_module

    laspy = laspy_module()

    tmp = partial_path(out_path)
    name = os.path.basename(in_path)
    writer = raw = flusher = None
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
            flusher = _Writeback(raw.fileno())
            use_raw = not hin.are_points_compressed and not compress
            # the records written block by block as they are done (the disk busy meanwhile, and
            # little left for the final fsync) where the blocks are the chunk's slices in order
            whole = _every_point(groups)
            streamed = use_raw and whole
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
            ctx = _Context(interpolate=interpolate, to_week_seconds=to_week_seconds, crs=crs, in_off=in_off,
                           out_off=np.asarray(out_off, dtype=float), scales=scales, models=models)
            it = iter((writer if use_raw else reader).chunk_iterator(chunk_size))
            pool = ThreadPoolExecutor(threads) if threads > 1 else None
            pending = None
            times = _TimeCheck()
            # the blocks count the GPS times where they hold every point (on the pool's threads,
            # from the week seconds they compute: a strided pass less here)
            read = 0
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
                        if not whole:
                            times.count(chunk.array["gps_time"])
                        # without a model the first block builds the trajectory's interpolants
                        # here (with one, the chunk's cells built them)
                        started = (chunk, _correct_chunk(chunk, groups, ctx, pool,
                                                         inline_first=pending is None and done == 0
                                                         and models is None,
                                                         times=times if whole else None, start=read))
                        read += len(chunk)
                    if pending is not None:
                        s, c, s2, sm = pending[1](_block_writer(writer, pending[0], flusher, raw, out_path)
                                                  if streamed else None)
                        n_sel, n_chg, sum2, smax = n_sel + s, n_chg + c, sum2 + s2, max(smax, sm)
                        if not streamed:
                            try:
                                writer.write_points(pending[0])
                            except Exception as exc:  # noqa: BLE001
                                raise _write_error(exc, raw, out_path) from exc
                        done += len(pending[0])
                        flusher.kick()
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
            times.check(in_path)
            if n_sel and not n_chg:
                raise TrajectoryError(f"{in_path}: none of its {n_sel} points lies inside the trajectory "
                                      "coverage (check the trajectory file and the time system)")
            try:
                flusher.wait()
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
        if flusher is not None:
            flusher.wait()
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
