"""The local model's per-point chain compiled (optional): the same formulas as
:func:`~..correction.localmodel._shift`, over batches of points in the vector registers; and the
thinned read's passes (io.las's ``_thinned``, :mod:`..io.thin`'s cells), numpy's operations in
numpy's order. numba compiles them
once per machine (C signatures, nothing allocated or raised inside); the machine code is kept
beside this file and later processes load it without numba (objcode.py; on Linux x86-64 without
LLVM, elfload.py)."""

import ctypes
import functools
import os
import threading
from dataclasses import dataclass

import numpy as np

from . import elfload

#: below this many points to correct, loading the kept machine code costs more than it saves:
#: loaded by elfload.py (Linux x86-64, about 2 ms) whole-process apply at 200 k points takes 0.89
#: of numpy's time (15 pairs); with llvmlite (0.05 s) the same time at 200 k, 0.75 at 1.5 M
AUTO_MIN_POINTS = 200_000 if elfload.supported() else 500_000
#: below this many, a machine without kept code runs numpy rather than compile (about 10 s, once)
COMPILE_MIN_POINTS = 4_000_000
KERNELS = ("auto", "numpy", "numba")

_lock = threading.Lock()
_loaded = {}


def missing_reason():
    """None when the compiled chain loads, else why not (for the message and the report)."""
    _load()
    return _loaded.get("error")


def choose(kernel, n_points):
    """The kernel a correction of ``n_points`` runs ("numpy" or "numba") for the set-up's
    ``kernel`` ("auto": numba when it is installed and the work is large enough). A "numba"
    asked for without numba installed: ImportError naming the pip command."""
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {', '.join(KERNELS)}, got {kernel!r}")
    if kernel == "numpy" or (kernel == "auto" and n_points < AUTO_MIN_POINTS):
        return "numpy"
    if kernel == "auto" and (not _installed() or (n_points < COMPILE_MIN_POINTS and not _kept())):
        return "numpy"
    err = missing_reason()
    if err is not None:
        if kernel == "numba":
            raise ImportError(f"the numba kernel was asked for but cannot be loaded ({err}); install numba "
                              "with `python -m pip install numba` into QGIS's Python, or choose the numpy kernel")
        return "numpy"
    return "numba"


def prepare(kernel, total_points, progress=None):
    """Before a run correcting (or reading thinned) ``total_points`` in all: with ``kernel``
    "auto", compile the kernels now (once per machine) where the run is large enough for them
    and no machine code is kept, so that every file of the run (and every worker) loads them;
    ``progress`` is told."""
    if kernel != "auto" or total_points < COMPILE_MIN_POINTS or not _installed() or _kept():
        return
    if progress is not None:
        progress.info("compiling StripCal's point kernels (once on this machine, about 10 s)")
    _load()


def _installed():
    import importlib.util

    return importlib.util.find_spec("numba") is not None


def shift_points():
    """The compiled (run chain, whole-block chain, node table): :func:`_chain`, :func:`_block`,
    :func:`_nodes` with their arrays; loaded once per process."""
    _load()
    fn = _loaded.get("fn")
    if fn is None:
        raise ImportError(_loaded.get("error") or "numba is not available")
    return fn, _loaded["block"], _loaded["nodes"]


def loaded_from():
    """How this process got the compiled chain: "kept" (machine code kept by an earlier
    process), "compiled" (by numba, here) or None (not loaded)."""
    return _loaded.get("from")


def loader():
    """What put the machine code in memory: "elf" (objcode's own loader, no LLVM), "mcjit"
    (llvmlite), "numba" (numba's own cache or compiler) or None (not loaded)."""
    return _loaded.get("loader")


#: the C entry points' arguments, in order: "name:kind" with kind f8, f4, i8, i4, u2 or u1 the
#: address of such an array, d a float64; a bare name an int64
_ENTRIES = {
    "stripcal_chain": "jj:i8 frac:f8 n nnode nrow table:f8 diff:f8 ok:u1 ints0:i8 ints1:i8 ints2:i8 rows:i8 nints "
                      "base:f8 scales:f8 w1:f8 w2:f8 so:f8 sn:f8 m:f8 alpha:d beta:d cos:d sin:d moves max_r2:d "
                      "served:u1 sq:f8 coef:f8 at:i8 inp:f8 res:f8",
    "stripcal_block": "t:f8 n xp:u1 xs yp:u1 ys zp:u1 zs k0 nk cell_ok:u1 t0:f8 inv_h:f8 start:i8 count:i8 "
                      "base:f8 w1:f8 w2:f8 nnode nrow table:f8 diff:f8 ok:u1 scales:f8 so:f8 sn:f8 m:f8 alpha:d "
                      "beta:d cos:d sin:d moves max_r2:d served:u1 out:f8 coef:f8 at:i8 inp:f8 res:f8",
    "stripcal_nodes": "n pos:f8 att:f8 okin:u1 x0:f8 lat0:d lon0:d grad:f8 r_o:f8 table:f8 diff:f8 okout:u1 "
                      "prev:f8",
    "stripcal_cells": "t:f8 n counts:i8 out:i8",
    "stripcal_cubic": "t:f8 n x:f8 m c:f8 k out:f8",
    "stripcal_scan": "n rec:u1 size at:i8 sources:i8 out:i8",
    "stripcal_thin": "n rec:u1 size at:i8 sx:d ox:d sy:d oy:d inv:d lox:d loy:d ny ncell owner:i4 use_ok "
                     "cell_ok:u1 e0 e1 rows:i8 out:i8",
    "stripcal_gather": "k rec:u1 size at:i8 angle unit:d rows:i8 scales:f8 offsets:f8 x:f8 y:f8 z:f8 t:f8 "
                       "ang:f4 src:u2",
    "stripcal_knn": "n pts:f8 cell:i4 start:i8 order:i4 x0:d y0:d c:d nx ny q0 q1 k out:i4 bd:f8 bi:i8",
}


def _kinds(spec):
    """The kinds of an :data:`_ENTRIES` spec's arguments, in order: "f8", "f4", "i8", "i4", "u2",
    "u1" (an address of such values), "d" (a float64) or "" (an int64)."""
    return [word.partition(":")[2] for word in spec.split()]


def _load():
    with _lock:
        if _loaded:
            return
        try:
            addresses, how, loader = _addresses()
        except Exception as exc:  # noqa: BLE001 - any failure to import or compile means: the numpy kernel
            _loaded["error"] = f"{type(exc).__name__}: {exc}"
            return
        _loaded["fn"], _loaded["block"], _loaded["nodes"] = callers(addresses)
        _loaded["thin"] = thin_caller(addresses)
        _loaded["cubic"] = cubic_caller(addresses)
        _loaded["knn"] = knn_caller(addresses)
        _loaded["from"], _loaded["loader"] = how, loader


def _functions(addresses):
    """{entry: ctypes function} of the C entry points at ``addresses`` (called without the GIL)."""
    of = {"d": ctypes.c_double, "": ctypes.c_int64}     # the rest: addresses
    return {name: ctypes.CFUNCTYPE(None, *(of.get(k, ctypes.c_void_p) for k in _kinds(spec)))(addresses[name])
            for name, spec in _ENTRIES.items()}


def callers(addresses):
    """(run chain, whole-block chain (its ``cells`` the scan of a block's cells), node table)
    callers of the C entry points at ``addresses``."""
    fns = _functions(addresses)
    return (_chain_caller(fns["stripcal_chain"]), _block_caller(fns["stripcal_block"], fns["stripcal_cells"]),
            _nodes_caller(fns["stripcal_nodes"]))


def thin_caller(addresses):
    """The thinned reading's caller (:class:`Thinning`) of the C entry points at ``addresses``."""
    fns = _functions(addresses)
    return Thinning(fns["stripcal_scan"], fns["stripcal_thin"], fns["stripcal_gather"])


def cubic_caller(addresses):
    """values(t, x, c) of io.spline.Cubic (breakpoints x (m,), coefficients c (4, m - 1, k)): the
    compiled evaluation at ``addresses``, numpy's operations in numpy's order (the same values)."""
    fn = _functions(addresses)["stripcal_cubic"]

    def values(t, x, c):
        # only read: read-only arrays serve as they are (a mapped trajectory's); others are copied
        t, x, c = (np.ascontiguousarray(v, dtype=float) for v in (t, x, c))
        if c.ndim != 3 or c.shape[0] != 4 or c.shape[1] != x.size - 1 or x.size < 2:
            raise ValueError(f"a cubic needs coefficients (4, {x.size - 1}, k), got {c.shape}")
        out = np.empty((t.size, c.shape[2]))
        fn(t.ctypes.data, t.size, x.ctypes.data, x.size, c.ctypes.data, c.shape[2], out.ctypes.data)
        return out

    return values


def loaded_cubic():
    """The compiled cubic's values(t, x, c) where this process has loaded the kernels already
    (never a load or a compile for it alone), else None."""
    return _loaded.get("cubic")


def _chosen(name, kernel, n_points):
    """The loaded caller ``name`` where :func:`choose` takes the compiled kernel for ``n_points``
    (with "auto", never a compile for it alone), else None."""
    if choose(kernel, n_points) != "numba":
        return None
    _load()
    return _loaded.get(name)


def thinning(kernel, n_points):
    """The compiled thinned reading for a chunk of ``n_points`` (:class:`Thinning`), or None
    where numpy does it."""
    return _chosen("thin", kernel, n_points)


def _kept_path():
    """Where this source's machine code for this machine is kept, or None (no writable folder
    or no llvmlite)."""
    from . import objcode

    folder = _cache_folder()
    if folder is None:
        return None
    try:
        return objcode.cache_path(folder, "kernel", _source_key())
    except Exception:  # noqa: BLE001 - llvmlite missing or not loading: nothing can be kept
        return None


@functools.lru_cache(maxsize=1)
def _source_key():
    from . import objcode

    with open(os.path.abspath(__file__), "rb") as fh:
        return objcode.host_key(fh.read())


def _kept():
    path = _kept_path()
    return path is not None and os.path.exists(path)


def _addresses():
    """{entry: address}, "kept" or "compiled", and the loader (:func:`loader`): the kept machine
    code where there is some for this source and machine, else compiled by numba, its object
    code loaded here and kept for the next process. Where object code does not load on this
    machine (marked beside the kept file's name), numba's own cache serves instead (0.33 s a
    process)."""
    from . import objcode

    path = _kept_path()
    data = objcode.read_cached(path) if path else None
    if data is not None:
        try:
            addresses, how = objcode.load(data, _ENTRIES)
            return addresses, "kept", how
        except Exception:  # noqa: BLE001 - a kept file that does not load is compiled again
            pass
    if not _installed():
        raise ModuleNotFoundError("No module named 'numba'")
    unloadable = path is not None and os.path.exists(path + ".unloadable")
    entries = _compile(numba_cache=unloadable)
    if path and not unloadable:
        try:
            data = objcode.object_code([cf.inspect_llvm() for cf in entries.values()],
                                       [(cf.native_name, name) for name, cf in entries.items()])
            addresses, how = objcode.load(data, _ENTRIES)
        except Exception:  # noqa: BLE001 - object code does not load here: say so for the next process
            objcode.keep(path + ".unloadable", b"")
        else:
            objcode.keep(path, data)
            return addresses, "compiled", how
    return {name: cf.address for name, cf in entries.items()}, "compiled", "numba"


def _cache_folder():
    """Beside this file (__pycache__; NUMBA_CACHE_DIR where set), or None where that is not
    writable (then every process compiles)."""
    here = os.path.dirname(os.path.abspath(__file__))
    cache = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(here, "__pycache__")
    try:
        os.makedirs(cache, exist_ok=True)
    except OSError:
        return None
    return cache if os.access(cache, os.W_OK) else None


def _compile(numba_cache=False):
    """The C entry points compiled by numba: {name: numba CFunc} (from numba's own cache with
    ``numba_cache``: its code cannot be inspected, so it is not kept)."""
    import numba
    from llvmlite import ir
    from numba import carray, types
    from numba.extending import intrinsic

    @intrinsic
    def get_i32(typingctx, base, offset):
        def codegen(context, builder, sig, args):
            at = builder.gep(args[0], [args[1]])
            return builder.load(builder.bitcast(at, ir.IntType(32).as_pointer()), align=1)
        return types.int32(base, offset), codegen

    @intrinsic
    def set_i32(typingctx, base, offset, value):
        def codegen(context, builder, sig, args):
            at = builder.bitcast(builder.gep(args[0], [args[1]]), ir.IntType(32).as_pointer())
            builder.store(context.cast(builder, args[2], sig.args[2], types.int32), at, align=1)
            return context.get_dummy_value()
        return types.void(base, offset, value), codegen

    def getter(ir_type, nb_type):
        @intrinsic
        def get(typingctx, base, offset):
            def codegen(context, builder, sig, args):
                at = builder.gep(args[0], [args[1]])
                return builder.load(builder.bitcast(at, ir_type.as_pointer()), align=1)
            return nb_type(base, offset), codegen
        return get

    inline = numba.njit(error_model="numpy", inline="always")
    g = globals()
    g["_get_f64"], g["_get_i16"] = getter(ir.DoubleType(), types.float64), getter(ir.IntType(16), types.int16)
    g["_get_u16"], g["_get_i8"] = getter(ir.IntType(16), types.uint16), getter(ir.IntType(8), types.int8)
    for name in ("_crs_axis", "_batch", "_constants", "_set_cell", "_node_row"):    # (again: their Python functions)
        g[name] = inline(getattr(g[name], "py_func", g[name]))
    g["_get_i32"], g["_set_i32"], g["carray"] = get_i32, set_i32, carray
    for name in ("_chain", "_block", "_cells", "_cubic", "_nodes", "_scan", "_thin_cell", "_thin", "_gather",
                 "_knn_offer", "_knn_cell", "_knn"):
        g[name] = inline(getattr(g[name], "py_func", g[name]))
    sigs = {name: _signature(types, spec) for name, spec in _ENTRIES.items()}
    options = dict(nopython=True, error_model="numpy", cache=numba_cache)
    return {"stripcal_chain": numba.cfunc(sigs["stripcal_chain"], **options)(_chain_entry),
            "stripcal_block": numba.cfunc(sigs["stripcal_block"], **options)(_block_entry),
            "stripcal_nodes": numba.cfunc(sigs["stripcal_nodes"], **options)(_nodes_entry),
            "stripcal_cells": numba.cfunc(sigs["stripcal_cells"], **options)(_cells_entry),
            "stripcal_cubic": numba.cfunc(sigs["stripcal_cubic"], **options)(_cubic_entry),
            "stripcal_scan": numba.cfunc(sigs["stripcal_scan"], **options)(_scan_entry),
            "stripcal_thin": numba.cfunc(sigs["stripcal_thin"], **options)(_thin_entry),
            "stripcal_gather": numba.cfunc(sigs["stripcal_gather"], **options)(_gather_entry),
            "stripcal_knn": numba.cfunc(sigs["stripcal_knn"], **options)(_knn_entry)}


def _signature(types, spec):
    """numba's C signature of an :data:`_ENTRIES` spec."""
    of = {"d": types.float64, "": types.int64, "f8": types.CPointer(types.float64),
          "f4": types.CPointer(types.float32), "i8": types.CPointer(types.int64), "i4": types.CPointer(types.int32),
          "u2": types.CPointer(types.uint16), "u1": types.CPointer(types.uint8)}
    return types.void(*(of[k] for k in _kinds(spec)))


def _address(a, dtype, n=None):
    """The address of the C-contiguous, writable array ``a`` of ``dtype`` (written in place:
    never a copy)."""
    if a.dtype != dtype or not a.flags.c_contiguous or not a.flags.writeable or (n is not None and a.size != n):
        raise ValueError(f"the compiled chain needs a contiguous writable {np.dtype(dtype).name} array"
                         + (f" of {n}" if n is not None else "") + f", got {a.dtype} {a.shape}")
    return a.ctypes.data


def _sized(arrays, sizes):
    """The compiled chain reads as many values as the sizes say: refuse arrays of other sizes
    (a wrong one would read or write beyond them)."""
    for a, n in zip(arrays, sizes):
        if a.size != n:
            raise ValueError(f"the compiled chain needs an array of {n} values, got {a.shape}")


def _chain_caller(fn):
    def chain(jj, frac, table, diff, ok, ints0, ints1, ints2, rows, base, scales, w1, w2, so, sn, m, alpha, beta,
              cos_dth, sin_dth, moves_attitude, max_r2, served, sq):
        keep = [np.ascontiguousarray(jj, dtype=np.int64), np.ascontiguousarray(frac, dtype=float),
                np.ascontiguousarray(table, dtype=float), np.ascontiguousarray(diff, dtype=float),
                np.ascontiguousarray(ok, dtype=bool).view(np.uint8), np.ascontiguousarray(rows, dtype=np.int64)]
        inputs = [np.ascontiguousarray(v, dtype=float) for v in (base, scales, w1, w2, so, sn, m)]
        n, nints = keep[0].size, ints0.size
        nnode, nrow = keep[2].shape
        _sized(keep[1:] + inputs, [n, nnode * nrow, nnode * nrow, nnode, n, 3, 3, 30, 54, 3, 3, 9])
        if n and (keep[0].min() < 0 or keep[0].max() >= nnode or keep[5].min() < 0 or keep[5].max() >= nints):
            raise ValueError("the compiled chain's nodes or rows are outside its tables")
        scratch = _scratch()
        fn(keep[0].ctypes.data, keep[1].ctypes.data, n, keep[2].shape[0], keep[2].shape[1], keep[2].ctypes.data,
           keep[3].ctypes.data, keep[4].ctypes.data, *(_address(v, np.int64, nints) for v in (ints0, ints1, ints2)),
           keep[5].ctypes.data, nints, *(v.ctypes.data for v in inputs), float(alpha), float(beta), float(cos_dth),
           float(sin_dth), int(bool(moves_attitude)), float(max_r2), _address(served, np.bool_, nints),
           _address(sq, np.float64, nints), *(v.ctypes.data for v in scratch))
    return chain


def _block_caller(fn, cells_fn):
    def cells(t):
        """The cells k = floor(t / CELL_S) of the block's finite times ``t``: (the first, the
        number of points in each up to the last (int64)), or None where no time is finite or
        they span more than CELL_SPAN cells."""
        t = np.ascontiguousarray(t, dtype=float)
        counts = np.empty(2 * CELL_SPAN + 1, dtype=np.int64)     # both set by the pass
        out = np.empty(5, dtype=np.int64)
        cells_fn(t.ctypes.data, t.size, counts.ctypes.data, out.ctypes.data)
        first, lo, hi, n_finite, wide = (int(v) for v in out)
        if not n_finite or wide or hi - lo > CELL_SPAN:
            return None
        return lo, counts[lo - first + CELL_SPAN:hi - first + CELL_SPAN + 1]

    def block(t, xs, ys, zs, k0, cell_ok, t0, inv_h, node_start, node_count, base, w1, w2, table, diff, ok, scales,
              so, sn, m, alpha, beta, cos_dth, sin_dth, moves_attitude, max_r2, served, out):
        t = np.ascontiguousarray(t, dtype=float)
        n = t.size
        ints = []
        for v in (xs, ys, zs):
            if v.dtype != np.int32 or v.ndim != 1 or v.size != n or not v.flags.writeable:
                raise ValueError(f"the compiled chain needs writable int32 X, Y, Z of {n} points, got {v.dtype} "
                                 f"{v.shape}")
            ints += [v.ctypes.data, v.strides[0]]
        cells = [np.ascontiguousarray(cell_ok, dtype=bool).view(np.uint8)] + [
            np.ascontiguousarray(v, dtype=dt) for v, dt in ((t0, float), (inv_h, float), (node_start, np.int64),
                                                            (node_count, np.int64), (base, float), (w1, float),
                                                            (w2, float))]
        nodes = [np.ascontiguousarray(table, dtype=float), np.ascontiguousarray(diff, dtype=float),
                 np.ascontiguousarray(ok, dtype=bool).view(np.uint8)]
        inputs = [np.ascontiguousarray(v, dtype=float) for v in (scales, so, sn, m)]
        nk, (nnode, nrow) = cells[0].size, nodes[0].shape
        _sized(cells[1:] + nodes[1:] + inputs, [nk] * 4 + [3 * nk, 30 * nk, 54 * nk, nnode * nrow, nnode, 3, 3, 3, 9])
        if nk and (cells[3].min() < 0 or (cells[3] + cells[4]).max() > nnode):
            raise ValueError("the compiled chain's cells are outside its node tables")
        scratch = _scratch()
        fn(t.ctypes.data, n, *ints, int(k0), cells[0].size, *(v.ctypes.data for v in cells),
           nodes[0].shape[0], nodes[0].shape[1], *(v.ctypes.data for v in nodes), *(v.ctypes.data for v in inputs),
           float(alpha), float(beta), float(cos_dth), float(sin_dth), int(bool(moves_attitude)), float(max_r2),
           _address(served, np.bool_, n), _address(out, np.float64, 8), *(v.ctypes.data for v in scratch))
    block.cells = cells
    return block


def _nodes_caller(fn):
    def nodes(pos, att, ok, x0, lat0, lon0, grad, r_o):
        """localmodel.LocalModel.nodes's table of one cell without a trajectory correction, node-major
        for the block pass: (values (n - 1, 15), differences to the next (n - 1, 15), both nodes
        covered (n - 1,)) of the n nodes' kinematics ``pos`` (n, 3), ``att`` (n, 3), ``ok`` (n,)."""
        keep = [np.ascontiguousarray(pos, dtype=float), np.ascontiguousarray(att, dtype=float),
                np.ascontiguousarray(ok, dtype=bool).view(np.uint8)]
        consts = [np.ascontiguousarray(v, dtype=float) for v in (x0, grad, r_o)]
        n = keep[2].size
        _sized(keep[:2] + consts, [3 * n, 3 * n, 3, 6, 9])
        if n < 2:
            raise ValueError(f"a node table needs two nodes or more, got {n}")
        table, diff = np.empty((n - 1, _NODE_ROWS)), np.empty((n - 1, _NODE_ROWS))
        pairs = np.empty(n - 1, dtype=bool)
        prev = np.empty(_NODE_ROWS)
        fn(n, keep[0].ctypes.data, keep[1].ctypes.data, keep[2].ctypes.data, consts[0].ctypes.data, float(lat0),
           float(lon0), consts[1].ctypes.data, consts[2].ctypes.data, table.ctypes.data, diff.ctypes.data,
           pairs.ctypes.data, prev.ctypes.data)
        return table, diff, pairs
    return nodes


def _scratch():
    """One call's batch scratch: the coefficients, the rows served, their inputs and results."""
    return (np.zeros(_NCOEF), np.zeros(BATCH, dtype=np.int64), np.zeros((_D + 3, BATCH)), np.zeros((5, BATCH)))


#: points taken through the whole-block pass at once, all of one cell: their node rows are
#: gathered first, then the chain runs over them as one loop of independent iterations over
#: contiguous rows, which the compiler runs several points at a time in the vector registers
BATCH = 128
#: the constants of a batch in one vector (cell's w1 and w2, then the change's)
_W1, _W2, _SO, _SN, _M, _INV, _AL, _BE, _CO, _SI, _FAR = 0, 30, 84, 87, 90, 99, 102, 103, 104, 105, 106
_NCOEF = 107
#: the rows of a batch: the node rows (up to 24), then the CRS offsets d0, d1, d2
_D = 24


def _crs_axis(coef, o, d0, d1, d2, g0, g1, g2, h0, h1, h2, h3, h4, h5):
    """Axis c of the shift in the CRS from the ECEF shift g (h: its products g0 g0, g1 g1, g2 g2,
    g0 g1, g0 g2, g1 g2) through the cell's w2, whose row c starts at coef[o]."""
    return (coef[o] * g0 + coef[o + 1] * g1 + coef[o + 2] * g2
            + d0 * (coef[o + 3] * g0 + coef[o + 4] * g1 + coef[o + 5] * g2)
            + d1 * (coef[o + 6] * g0 + coef[o + 7] * g1 + coef[o + 8] * g2)
            + d2 * (coef[o + 9] * g0 + coef[o + 10] * g1 + coef[o + 11] * g2)
            + coef[o + 12] * h0 + coef[o + 13] * h1 + coef[o + 14] * h2 + coef[o + 15] * h3 + coef[o + 16] * h4
            + coef[o + 17] * h5)


def _batch(nb, nrow, inp, coef, moves_attitude, res):
    """localmodel._shift's chain for the nb points of one batch, the same formulas in the same
    order (the same bytes): p - X, the old scanner vector, the range and angle change, the new
    scanner (and corrected trajectory), the shift in ECEF and in the CRS; from the points'
    interpolated node rows and CRS offsets ``inp`` (27, BATCH) and the batch's constants
    ``coef``. res rows: the three integer steps, the squared shift, 1.0 where the point is not
    too far from the aircraft."""
    xr = nrow - 3
    q = 9 if moves_attitude else 0
    lc = 18 if moves_attitude else 9
    alpha, beta, cos_dth, sin_dth = coef[_AL], coef[_BE], coef[_CO], coef[_SI]
    for b in range(nb):
        d0, d1, d2 = inp[_D, b], inp[_D + 1, b], inp[_D + 2, b]
        e0, e1, e2 = d0 * d0, d1 * d1, d2 * d2
        e3, e4, e5 = d0 * d1, d0 * d2, d1 * d2
        r0 = (coef[0] + coef[1] * d0 + coef[2] * d1 + coef[3] * d2 + coef[4] * e0 + coef[5] * e1 + coef[6] * e2
              + coef[7] * e3 + coef[8] * e4 + coef[9] * e5) - inp[xr, b]
        r1 = (coef[10] + coef[11] * d0 + coef[12] * d1 + coef[13] * d2 + coef[14] * e0 + coef[15] * e1
              + coef[16] * e2 + coef[17] * e3 + coef[18] * e4 + coef[19] * e5) - inp[xr + 1, b]
        r2 = (coef[20] + coef[21] * d0 + coef[22] * d1 + coef[23] * d2 + coef[24] * e0 + coef[25] * e1
              + coef[26] * e2 + coef[27] * e3 + coef[28] * e4 + coef[29] * e5) - inp[xr + 2, b]
        s0 = inp[0, b] * r0 + inp[3, b] * r1 + inp[6, b] * r2 - coef[_SO]
        s1 = inp[1, b] * r0 + inp[4, b] * r1 + inp[7, b] * r2 - coef[_SO + 1]
        s2 = inp[2, b] * r0 + inp[5, b] * r1 + inp[8, b] * r2 - coef[_SO + 2]
        k_ = alpha
        if beta != 0.0:
            k_ = alpha + beta / np.sqrt(s1 * s1 + s2 * s2)
        t1 = k_ * (cos_dth * s1 + sin_dth * s2)
        t2 = k_ * (cos_dth * s2 - sin_dth * s1)
        # no branch here (it would keep the loop scalar): with an attitude correction m is the
        # identity and sn zero in coef, which gives s0, t1, t2 exactly
        bx = coef[_M] * s0 + coef[_M + 1] * t1 + coef[_M + 2] * t2 + coef[_SN]
        by = coef[_M + 3] * s0 + coef[_M + 4] * t1 + coef[_M + 5] * t2 + coef[_SN + 1]
        bz = coef[_M + 6] * s0 + coef[_M + 7] * t1 + coef[_M + 8] * t2 + coef[_SN + 2]
        g0 = inp[q, b] * bx + inp[q + 1, b] * by + inp[q + 2, b] * bz + inp[lc, b] - r0
        g1 = inp[q + 3, b] * bx + inp[q + 4, b] * by + inp[q + 5, b] * bz + inp[lc + 1, b] - r1
        g2 = inp[q + 6, b] * bx + inp[q + 7, b] * by + inp[q + 8, b] * bz + inp[lc + 2, b] - r2
        h0, h1, h2, h3, h4, h5 = g0 * g0, g1 * g1, g2 * g2, g0 * g1, g0 * g2, g1 * g2
        res[0, b] = np.rint(_crs_axis(coef, _W2, d0, d1, d2, g0, g1, g2, h0, h1, h2, h3, h4, h5) * coef[_INV])
        res[1, b] = np.rint(_crs_axis(coef, _W2 + 18, d0, d1, d2, g0, g1, g2, h0, h1, h2, h3, h4, h5)
                            * coef[_INV + 1])
        res[2, b] = np.rint(_crs_axis(coef, _W2 + 36, d0, d1, d2, g0, g1, g2, h0, h1, h2, h3, h4, h5)
                            * coef[_INV + 2])
        res[3, b] = h0 + h1 + h2
        res[4, b] = 0.0 if r0 * r0 + r1 * r1 + r2 * r2 > coef[_FAR] else 1.0


def _constants(coef, so, sn, m, scales, alpha, beta, cos_dth, sin_dth, moves_attitude, max_r2):
    """The change's constants in a batch's coefficient vector ``coef`` (the cell's w1 and w2
    follow: :func:`_set_cell`). With an attitude correction m is the identity and sn zero."""
    for c in range(_NCOEF):
        coef[c] = 0.0
    for c in range(3):
        coef[_SO + c], coef[_INV + c] = so[c], 1.0 / scales[c]
        coef[_SN + c] = 0.0 if moves_attitude else sn[c]
        for j in range(3):
            coef[_M + 3 * c + j] = (1.0 if c == j else 0.0) if moves_attitude else m[c, j]
    coef[_AL], coef[_BE], coef[_CO], coef[_SI], coef[_FAR] = alpha, beta, cos_dth, sin_dth, max_r2


def _set_cell(coef, w1, w2, kc):
    for c in range(3):
        for j in range(10):
            coef[_W1 + 10 * c + j] = w1[kc, c, j]
        for j in range(18):
            coef[_W2 + 18 * c + j] = w2[kc, c, j]


def _chain(jj, frac, table, diff, ok, ints0, ints1, ints2, rows, base, scales, w1, w2, so, sn, m, alpha, beta,
           cos_dth, sin_dth, moves_attitude, max_r2, served, sq, scratch):
    """The points of one run (rows[p] its index in ints*/served/sq) in one cell (w1, w2 as
    (1, 3, 10), (1, 3, 18)): point p between node jj[p] and the next (ok[jj[p]]: both covered;
    table and diff node-major, (n, m)) at weight frac[p], through :func:`_batch`; ints*
    shifted in place. scratch: the batch's coefficients, rows, inputs and results."""
    coef, at, inp, res = scratch
    nrow = table.shape[1]
    _constants(coef, so, sn, m, scales, alpha, beta, cos_dth, sin_dth, moves_attitude, max_r2)
    _set_cell(coef, w1, w2, 0)
    n = jj.size
    p = 0
    while p < n:
        nb = 0
        while p < n and nb < BATCH:
            g = jj[p]
            if ok[g]:
                w = frac[p]
                for c in range(nrow):
                    inp[c, nb] = table[g, c] + w * diff[g, c]
                i = rows[p]
                inp[_D, nb] = ints0[i] * scales[0] + base[0]
                inp[_D + 1, nb] = ints1[i] * scales[1] + base[1]
                inp[_D + 2, nb] = ints2[i] * scales[2] + base[2]
                at[nb] = i
                nb += 1
            p += 1
        _batch(nb, nrow, inp, coef, moves_attitude, res)
        for b in range(nb):
            if res[4, b] != 0.0:
                i = at[b]
                ints0[i] += int(res[0, b])
                ints1[i] += int(res[1, b])
                ints2[i] += int(res[2, b])
                sq[i] = res[3, b]
                served[i] = 1


def _block(t, xyz, strides, k0, cell_ok, t0, inv_h, node_start, node_count, base, w1, w2, table, diff,
           ok, scales, so, sn, m, alpha, beta, cos_dth, sin_dth, moves_attitude, max_r2, served, out, scratch):
    """A whole block in one pass, the record's own X/Y/Z (point p's at xyz[c] + p strides[c]
    bytes, int32) shifted in place: point p in cell k = floor(t_p / CELL_S) - k0 (cell_ok[k]; its nodes node_start[k] ..
    + node_count[k] of the node-major tables from the cell's start), then the chain over BATCH
    points of one cell at a time (:func:`_batch`). served[p] says which; out[0] the sum of
    squared shifts, out[1] the largest, out[2:8] the served points' integer mins and maxs (the
    others are left to the exact chain). scratch: as :func:`_chain`'s.

    A table of :data:`_NODE_ROWS` whose L rows are all zero (no trajectory correction) has
    only its other 12 rows interpolated (the L rows of the batch stay zero: the same sums);
    the served points' sums, largest and bounds are kept in registers until the end."""
    coef, at, inp, res = scratch
    nrow = table.shape[1]
    inv_cell = 1.0 / 0.25
    _constants(coef, so, sn, m, scales, alpha, beta, cos_dth, sin_dth, moves_attitude, max_r2)
    l_zero = nrow == _NODE_ROWS
    g = 0
    while l_zero and g < table.shape[0]:
        for c in range(9, 12):
            if table[g, c] != 0.0 or diff[g, c] != 0.0:
                l_zero = False
        g += 1
    if l_zero:
        for c in range(9, 12):
            for b in range(BATCH):
                inp[c, b] = 0.0
    n = t.size
    p = 0
    kc_prev = -1
    sum2, max2 = out[0], out[1]
    lo0, lo1, lo2, hi0, hi1, hi2 = out[2], out[3], out[4], out[5], out[6], out[7]
    while p < n:
        nb = 0      # the next points served, all of one cell kc: their node rows and CRS offsets
        kc = -1
        while p < n and nb < BATCH:
            tp = t[p]
            if tp == tp:
                k = int(np.floor(tp * inv_cell)) - k0
                if k >= 0 and k < cell_ok.size and cell_ok[k]:
                    if kc >= 0 and k != kc:
                        break
                    u = (tp - t0[k]) * inv_h[k]
                    j = int(np.floor(u))
                    if j >= 0 and j < node_count[k] and ok[node_start[k] + j]:
                        kc = k
                        g = node_start[k] + j
                        w = u - j
                        if l_zero:      # rows 0-8 and 12-14: loops of constant length, unrolled
                            for c in range(9):
                                inp[c, nb] = table[g, c] + w * diff[g, c]
                            for c in range(12, 15):
                                inp[c, nb] = table[g, c] + w * diff[g, c]
                        else:
                            for c in range(nrow):
                                inp[c, nb] = table[g, c] + w * diff[g, c]
                        inp[_D, nb] = _get_i32(xyz[0], p * strides[0]) * scales[0] + base[k, 0]
                        inp[_D + 1, nb] = _get_i32(xyz[1], p * strides[1]) * scales[1] + base[k, 1]
                        inp[_D + 2, nb] = _get_i32(xyz[2], p * strides[2]) * scales[2] + base[k, 2]
                        at[nb] = p
                        nb += 1
            p += 1
        if nb == 0:
            continue
        if kc != kc_prev:
            _set_cell(coef, w1, w2, kc)
            kc_prev = kc
        _batch(nb, nrow, inp, coef, moves_attitude, res)
        for b in range(nb):
            if res[4, b] == 0.0:
                continue
            i = at[b]
            nx = int(_get_i32(xyz[0], i * strides[0])) + int(res[0, b])
            ny = int(_get_i32(xyz[1], i * strides[1])) + int(res[1, b])
            nz = int(_get_i32(xyz[2], i * strides[2])) + int(res[2, b])
            if nx < -2147483648 or nx > 2147483647 or ny < -2147483648 or ny > 2147483647 \
                    or nz < -2147483648 or nz > 2147483647:
                continue    # the exact chain reports the overflow
            _set_i32(xyz[0], i * strides[0], nx)
            _set_i32(xyz[1], i * strides[1], ny)
            _set_i32(xyz[2], i * strides[2], nz)
            served[i] = 1
            q2 = res[3, b]
            sum2 += q2
            if q2 > max2:
                max2 = q2
            if nx < lo0:
                lo0 = nx
            if ny < lo1:
                lo1 = ny
            if nz < lo2:
                lo2 = nz
            if nx > hi0:
                hi0 = nx
            if ny > hi1:
                hi1 = ny
            if nz > hi2:
                hi2 = nz
    out[0], out[1] = sum2, max2
    out[2], out[3], out[4], out[5], out[6], out[7] = lo0, lo1, lo2, hi0, hi1, hi2


#: the most cells of CELL_S (localmodel's) a block's times may span beyond its first's for the
#: block pass (more: its points go the other way)
CELL_SPAN = 64


def _cells(t, counts, out):
    """One pass over a block's times ``t``: per cell k = floor(t_p / CELL_S) of a finite time, the
    points in it, counts[k - k_first + CELL_SPAN] (k_first the first finite time's); out: k_first,
    the smallest and largest k, the number of finite times, 1 where a k lies more than
    CELL_SPAN from k_first (numpy's floor, then its cast to int64)."""
    for i in range(counts.size):
        counts[i] = 0
    inv_cell = 1.0 / 0.25
    first = lo = hi = 0
    n_finite = wide = 0
    for p in range(t.size):
        tp = t[p]
        if tp - tp != 0.0:      # NaN or an infinity
            continue
        k = int(np.floor(tp * inv_cell))
        if n_finite == 0:
            first = lo = hi = k
        n_finite += 1
        if k < lo:
            lo = k
        if k > hi:
            hi = k
        j = k - first + CELL_SPAN
        if j < 0 or j >= counts.size:
            wide = 1
        else:
            counts[j] += 1
    out[0], out[1], out[2], out[3], out[4] = first, lo, hi, n_finite, wide


def _cubic(t, x, c, out):
    """io.spline.Cubic's values at ``t``: the interval i of each time as numpy's searchsorted
    (side "right", less one, clipped to the intervals) finds it, then c0 dt^3 + c1 dt^2 + c2 dt +
    c3 in numpy's order (Horner, one operation at a time); NaN outside [x_0, x_m-1]."""
    m = x.size
    k = out.shape[1]
    i = 0
    for p in range(t.size):
        tp = t[p]
        if not (tp >= x[0] and tp <= x[m - 1]):
            for j in range(k):
                out[p, j] = np.nan
            continue
        # the last breakpoint <= tp: from the previous point's interval when the times are
        # sorted (a node table's are), else by bisection
        if not (x[i] <= tp and (i + 1 >= m or tp < x[i + 1])):
            lo, hi = 0, m       # the first breakpoint > tp lies in [lo, hi]
            while lo < hi:
                mid = (lo + hi) // 2
                if x[mid] <= tp:
                    lo = mid + 1
                else:
                    hi = mid
            i = lo - 1
        g = min(max(i, 0), m - 2)
        dt = tp - x[g]
        for j in range(k):
            v = c[0, g, j] * dt
            v += c[1, g, j]
            v *= dt
            v += c[2, g, j]
            v *= dt
            v += c[3, g, j]
            out[p, j] = v


#: the rows of a node table without a trajectory correction: Q_o (9), L (3, zero), X - x0 (3)
_NODE_ROWS = 15


def _node_row(table, diff, prev, j, c, v):
    """Row c of node j: its value into table[j] (but for the last node), its change from the
    node before into diff[j - 1], and kept in prev for the next."""
    if j > 0:
        diff[j - 1, c] = v - prev[c]
    if j < table.shape[0]:
        table[j, c] = v
    prev[c] = v


def _nodes(pos, att, okin, x0, lat0, lon0, grad, r_o, table, diff, okout, prev):
    """localmodel.LocalModel._rows for one cell without a trajectory correction, node-major, the
    same operations in the same order (the same values): node j's rows into table[j] (j < n -
    1), their change from node j - 1 into diff[j - 1], both covered into okout[j - 1]. prev: the
    node before's rows (scratch)."""
    n = okin.size
    for j in range(n):
        ok = okin[j] != 0
        r0, r1, r2 = pos[j, 0] - x0[0], pos[j, 1] - x0[1], pos[j, 2] - x0[2]
        a0, a1, a2 = att[j, 0], att[j, 1], att[j, 2]
        if not ok:
            r0 = r1 = r2 = a0 = a1 = a2 = 0.0
        lat = lat0 + grad[0, 0] * r0 + grad[0, 1] * r1 + grad[0, 2] * r2
        lon = lon0 + grad[1, 0] * r0 + grad[1, 1] * r1 + grad[1, 2] * r2
        sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
        ne0, ne1, ne2 = -sl * co, -so, -cl * co
        ne3, ne4, ne5 = -sl * so, co, -cl * so
        ne6, ne7, ne8 = cl, 0.0, -sl
        sr, cr, sp, cp, sh, ch = np.sin(a0), np.cos(a0), np.sin(a1), np.cos(a1), np.sin(a2), np.cos(a2)
        bn0, bn1, bn2 = ch * cp, ch * sp * sr - sh * cr, sh * sr + ch * sp * cr
        bn3, bn4, bn5 = sh * cp, ch * cr + sh * sp * sr, sh * sp * cr - ch * sr
        bn6, bn7, bn8 = -sp, cp * sr, cp * cr
        e0, e1, e2 = ne0 * bn0 + ne1 * bn3 + ne2 * bn6, ne0 * bn1 + ne1 * bn4 + ne2 * bn7, ne0 * bn2 + ne1 * bn5 + ne2 * bn8
        e3, e4, e5 = ne3 * bn0 + ne4 * bn3 + ne5 * bn6, ne3 * bn1 + ne4 * bn4 + ne5 * bn7, ne3 * bn2 + ne4 * bn5 + ne5 * bn8
        e6, e7, e8 = ne6 * bn0 + ne7 * bn3 + ne8 * bn6, ne6 * bn1 + ne7 * bn4 + ne8 * bn7, ne6 * bn2 + ne7 * bn5 + ne8 * bn8
        for c in range(3):      # Q_o = R_b^e R_o row by row, L (zero), X - x0
            _node_row(table, diff, prev, j, c, e0 * r_o[0, c] + e1 * r_o[1, c] + e2 * r_o[2, c])
            _node_row(table, diff, prev, j, 3 + c, e3 * r_o[0, c] + e4 * r_o[1, c] + e5 * r_o[2, c])
            _node_row(table, diff, prev, j, 6 + c, e6 * r_o[0, c] + e7 * r_o[1, c] + e8 * r_o[2, c])
            _node_row(table, diff, prev, j, 9 + c, 0.0)
        _node_row(table, diff, prev, j, 12, r0)
        _node_row(table, diff, prev, j, 13, r1)
        _node_row(table, diff, prev, j, 14, r2)
        if j > 0:
            okout[j - 1] = 1 if okin[j - 1] != 0 and ok else 0


#: numba's view of foreign memory, set when the entries are compiled (:func:`_compile`)
carray = None


def _chain_entry(jj, frac, n, nnode, nrow, table, diff, ok, ints0, ints1, ints2, rows, nints, base, scales, w1,
                 w2, so, sn, m, alpha, beta, cos_dth, sin_dth, moves_attitude, max_r2, served, sq, coef, at, inp,
                 res):
    """:func:`_chain` from the addresses of its arrays (:data:`_ENTRIES`)."""
    _chain(carray(jj, (n,)), carray(frac, (n,)), carray(table, (nnode, nrow)), carray(diff, (nnode, nrow)),
           carray(ok, (nnode,)), carray(ints0, (nints,)), carray(ints1, (nints,)), carray(ints2, (nints,)),
           carray(rows, (n,)), carray(base, (3,)), carray(scales, (3,)), carray(w1, (1, 3, 10)),
           carray(w2, (1, 3, 18)), carray(so, (3,)), carray(sn, (3,)), carray(m, (3, 3)), alpha, beta, cos_dth,
           sin_dth, moves_attitude, max_r2, carray(served, (nints,)), carray(sq, (nints,)),
           (carray(coef, (_NCOEF,)), carray(at, (BATCH,)), carray(inp, (_D + 3, BATCH)), carray(res, (5, BATCH))))


def _cubic_entry(t, n, x, m, c, k, out):
    """:func:`_cubic` from the addresses of its arrays (:data:`_ENTRIES`)."""
    _cubic(carray(t, (n,)), carray(x, (m,)), carray(c, (4, m - 1, k)), carray(out, (n, k)))


def _cells_entry(t, n, counts, out):
    """:func:`_cells` from the addresses of its arrays (:data:`_ENTRIES`)."""
    _cells(carray(t, (n,)), carray(counts, (2 * CELL_SPAN + 1,)), carray(out, (5,)))


def _nodes_entry(n, pos, att, okin, x0, lat0, lon0, grad, r_o, table, diff, okout, prev):
    """:func:`_nodes` from the addresses of its arrays (:data:`_ENTRIES`)."""
    _nodes(carray(pos, (n, 3)), carray(att, (n, 3)), carray(okin, (n,)), carray(x0, (3,)), lat0, lon0,
           carray(grad, (2, 3)), carray(r_o, (3, 3)), carray(table, (n - 1, _NODE_ROWS)),
           carray(diff, (n - 1, _NODE_ROWS)), carray(okout, (n - 1,)), carray(prev, (_NODE_ROWS,)))


def _block_entry(t, n, xp, xs, yp, ys, zp, zs, k0, nk, cell_ok, t0, inv_h, node_start, node_count, base, w1, w2,
                 nnode, nrow, table, diff, ok, scales, so, sn, m, alpha, beta, cos_dth, sin_dth, moves_attitude,
                 max_r2, served, out, coef, at, inp, res):
    """:func:`_block` from the addresses of its arrays (:data:`_ENTRIES`)."""
    _block(carray(t, (n,)), (xp, yp, zp), (xs, ys, zs), k0, carray(cell_ok, (nk,)), carray(t0, (nk,)),
           carray(inv_h, (nk,)), carray(node_start, (nk,)), carray(node_count, (nk,)), carray(base, (nk, 3)),
           carray(w1, (nk, 3, 10)), carray(w2, (nk, 3, 18)), carray(table, (nnode, nrow)),
           carray(diff, (nnode, nrow)), carray(ok, (nnode,)), carray(scales, (3,)), carray(so, (3,)),
           carray(sn, (3,)), carray(m, (3, 3)), alpha, beta, cos_dth, sin_dth, moves_attitude, max_r2,
           carray(served, (n,)), carray(out, (8,)),
           (carray(coef, (_NCOEF,)), carray(at, (BATCH,)), carray(inp, (_D + 3, BATCH)), carray(res, (5, BATCH))))


# --- the thinned reading --------------------------------------------------------------------
#: the record fields the thinned reading uses, by their byte offsets in :meth:`Thinning.scan` etc.
THIN_FIELDS = ("X", "Y", "Z", "gps_time", "point_source_id", "angle")
#: the scan angle's kinds: LAS 1.0-1.3's int8 degrees, LAS 1.4's int16 in units of :meth:`Thinning.gather`'s
ANGLE_KINDS = {("scan_angle_rank", "int8"): 0, ("scan_angle", "int16"): 1}


class Thinning:
    """The compiled passes of a thinned read (io.las's ``_thinned``: the same values as its
    numpy path) over a chunk's records in place: :meth:`scan`, :meth:`rows`, :meth:`gather`."""

    def __init__(self, scan_fn, thin_fn, gather_fn):
        self._scan, self._thin, self._gather = scan_fn, thin_fn, gather_fn

    @staticmethod
    def layout(records):
        """(byte offsets of THIN_FIELDS as an int64 array, the scan angle's kind) of a chunk's
        records (a contiguous laspy structured array), or None where the layout is not the
        one the passes read."""
        fields = records.dtype.fields or {}
        if records.ndim != 1 or not records.flags.c_contiguous or records.size == 0:
            return None
        angle = [(name, ANGLE_KINDS[(name, str(fields[name][0]))]) for name in ("scan_angle", "scan_angle_rank")
                 if name in fields and (name, str(fields[name][0])) in ANGLE_KINDS]
        want = {"X": "int32", "Y": "int32", "Z": "int32", "gps_time": "float64", "point_source_id": "uint16"}
        if not angle or any(name not in fields or str(fields[name][0]) != dt for name, dt in want.items()):
            return None
        at = np.array([fields[name][1] for name in THIN_FIELDS[:-1]] + [fields[angle[0][0]][1]], dtype=np.int64)
        return at, angle[0][1]

    def scan(self, records, at, sources):
        """The chunk's (smallest X, largest X, smallest Y, largest Y) and (its first smallest and
        first largest GPS time's indices, both the first NaN's where there is one: numpy's
        argmin and argmax); each point counted into ``sources`` (int64, 65536) by its id."""
        out = np.zeros(6, dtype=np.int64)
        self._scan(records.size, records.ctypes.data, records.dtype.itemsize, at.ctypes.data,
                   _address(sources, np.int64, 1 << 16), out.ctypes.data)
        return tuple(int(v) for v in out[:4]), (int(out[4]), int(out[5]))

    def rows(self, records, at, scales, offsets, inv, lo, shape, cell_ok, ends):
        """Ascending indices of the last point of each cell of io.thin's owner table (cells from
        ``lo`` on a table of ``shape`` (nx, ny) that holds every point; with ``cell_ok``, a flat
        mask of its cells, only of those it holds) and of the points ``ends``."""
        n = records.size
        nx, ny = (int(v) for v in shape)
        owner = np.empty(nx * ny, np.int32)
        ok = np.ascontiguousarray(cell_ok if cell_ok is not None else np.zeros(1, bool), dtype=bool).view(np.uint8)
        if cell_ok is not None and ok.size != nx * ny:
            raise ValueError(f"the compiled thinning's cell mask needs {nx * ny} cells, got {ok.size}")
        rows, out = np.empty(n, np.int64), np.zeros(1, dtype=np.int64)
        self._thin(n, records.ctypes.data, records.dtype.itemsize, at.ctypes.data, float(scales[0]),
                   float(offsets[0]), float(scales[1]), float(offsets[1]), float(inv), float(lo[0]), float(lo[1]),
                   ny, nx * ny, owner.ctypes.data, int(cell_ok is not None), ok.ctypes.data, int(ends[0]),
                   int(ends[1]), rows.ctypes.data, out.ctypes.data)
        if out[0] < 0:
            raise ValueError("a point of the chunk falls outside the compiled thinning's table")
        return rows[:out[0]]        # the pages beyond are never touched

    def gather(self, records, at, angle, unit, rows, scales, offsets, out):
        """The kept ``rows``' x, y, z (integer * scale + offset), gps_time, scan_angle_deg (LAS
        1.4's integer times ``unit`` degrees) and point_source into the arrays of ``out``
        (float64 x3, float64, float32, uint16 of len(rows))."""
        k = rows.size
        rows = np.ascontiguousarray(rows, dtype=np.int64)
        if k and (rows[0] < 0 or rows[-1] >= records.size):
            raise ValueError("the compiled gather's rows are outside the chunk")
        sc, off = np.ascontiguousarray(scales, dtype=float), np.ascontiguousarray(offsets, dtype=float)
        _sized([sc, off], [3, 3])
        self._gather(k, records.ctypes.data, records.dtype.itemsize, at.ctypes.data, int(angle), float(unit),
                     rows.ctypes.data,
                     sc.ctypes.data, off.ctypes.data, *(_address(out[key], dt, k) for key, dt in (
                         ("x", np.float64), ("y", np.float64), ("z", np.float64), ("gps_time", np.float64),
                         ("scan_angle_deg", np.float32), ("point_source", np.uint16))))


def _scan(n, rec, size, at, sources, out):
    """:meth:`Thinning.scan` of records 0 .. n - 1 (n >= 1) of ``size`` bytes from ``rec``."""
    x0 = x1 = _get_i32(rec, at[0])
    y0 = y1 = _get_i32(rec, at[1])
    t0 = t1 = _get_f64(rec, at[3])
    i0 = i1 = 0
    nan = 0 if t0 != t0 else -1
    for i in range(n):
        b = i * size
        x = _get_i32(rec, b + at[0])
        y = _get_i32(rec, b + at[1])
        sources[_get_u16(rec, b + at[4])] += 1
        if x < x0:
            x0 = x
        if x > x1:
            x1 = x
        if y < y0:
            y0 = y
        if y > y1:
            y1 = y
        t = _get_f64(rec, b + at[3])
        if t != t:
            if nan < 0:
                nan = i
        else:
            if t < t0:
                t0 = t
                i0 = i
            if t > t1:
                t1 = t
                i1 = i
    if nan >= 0:
        i0 = i1 = nan
    out[0] = x0
    out[1] = x1
    out[2] = y0
    out[3] = y1
    out[4] = i0
    out[5] = i1


def _thin_cell(rec, b, at, sx, ox, sy, oy, inv, lox, loy, ny):
    """io.thin's cell of the record at byte b as numpy computes it: x = X * scale + offset,
    floor(x * inv) - lo, the same for y, then cx * ny + cy."""
    fx = _get_i32(rec, b + at[0]) * sx
    fx += ox
    fx *= inv
    fx = np.floor(fx) - lox
    fy = _get_i32(rec, b + at[1]) * sy
    fy += oy
    fy *= inv
    fy = np.floor(fy) - loy
    fx *= ny
    fx += fy
    return int(fx)


def _thin(n, rec, size, at, sx, ox, sy, oy, inv, lox, loy, ny, owner, use_ok, cell_ok, e0, e1, rows, out):
    """:meth:`Thinning.rows`: the last point of each cell (:func:`_thin_cell`) owns it; the
    owners in order (of the cells cell_ok holds when use_ok) and e0, e1 into rows, how many into
    out[0] (-1 where a cell falls outside the table). The cells are computed again in the
    second pass rather than kept (an array of them would be memory touched first)."""
    ncell = owner.size
    for i in range(n):
        k = _thin_cell(rec, i * size, at, sx, ox, sy, oy, inv, lox, loy, ny)
        if k < 0 or k >= ncell:
            out[0] = -1
            return
        owner[k] = i
    c = 0
    for i in range(n):
        k = _thin_cell(rec, i * size, at, sx, ox, sy, oy, inv, lox, loy, ny)
        if (owner[k] == i and (use_ok == 0 or cell_ok[k])) or i == e0 or i == e1:
            rows[c] = i
            c += 1
    out[0] = c


def _gather(k, rec, size, at, angle, unit, rows, scales, offsets, x, y, z, t, ang, src):
    """:meth:`Thinning.gather`, as io.las's ``_kept_arrays`` converts: integer * scale, then +
    offset; LAS 1.4's scan angle * unit in float64, then float32."""
    for j in range(k):
        b = rows[j] * size
        v = _get_i32(rec, b + at[0]) * scales[0]
        x[j] = v + offsets[0]
        v = _get_i32(rec, b + at[1]) * scales[1]
        y[j] = v + offsets[1]
        v = _get_i32(rec, b + at[2]) * scales[2]
        z[j] = v + offsets[2]
        t[j] = _get_f64(rec, b + at[3])
        src[j] = _get_u16(rec, b + at[4])
        if angle == 1:
            a = _get_i16(rec, b + at[5]) * unit
            ang[j] = np.float32(a)
        else:
            ang[j] = np.float32(_get_i8(rec, b + at[5]))


def _scan_entry(n, rec, size, at, sources, out):
    """:func:`_scan` from the addresses of its arrays (:data:`_ENTRIES`)."""
    _scan(n, rec, size, carray(at, (6,)), carray(sources, (1 << 16,)), carray(out, (6,)))


def _thin_entry(n, rec, size, at, sx, ox, sy, oy, inv, lox, loy, ny, ncell, owner, use_ok, cell_ok, e0, e1, rows,
                out):
    """:func:`_thin` from the addresses of its arrays (:data:`_ENTRIES`)."""
    _thin(n, rec, size, carray(at, (6,)), sx, ox, sy, oy, inv, lox, loy, ny, carray(owner, (ncell,)), use_ok,
          carray(cell_ok, (ncell if use_ok else 1,)), e0, e1, carray(rows, (n,)), carray(out, (1,)))


def _gather_entry(k, rec, size, at, angle, unit, rows, scales, offsets, x, y, z, t, ang, src):
    """:func:`_gather` from the addresses of its arrays (:data:`_ENTRIES`)."""
    _gather(k, rec, size, carray(at, (6,)), angle, unit, carray(rows, (k,)), carray(scales, (3,)),
            carray(offsets, (3,)), carray(x, (k,)), carray(y, (k,)), carray(z, (k,)), carray(t, (k,)),
            carray(ang, (k,)), carray(src, (k,)))


# --- the k nearest neighbours of a strip's points (planes.segment's local fits) -------------------
#: a neighbour grid's cells hold about this share of k points where the points lie (0.15-0.35
#: took the least time on a strip of 1 M points at 1.3 pts/m2: 0.8 s against cKDTree's 3.0 s)
KNN_CELL_SHARE = 0.25
#: more points than this many times k in a query's own cell on average (points stacked in few
#: cells): the grid would search too many, cKDTree serves
KNN_MAX_CELL_LOAD = 32


class Neighbours:
    """The k nearest neighbours of every point among a strip's points, by 3-D distance, from a
    grid of square cells in x, y searched ring by ring (the compiled :func:`_knn`): each point
    itself first, then the others by (squared distance, index), as scipy's cKDTree orders them
    (ties of distance apart, which it orders as it meets them)."""

    def __init__(self, fn):
        self._fn = fn

    def index(self, P, k):
        """The :class:`NeighbourGrid` of the points ``P`` (n, 3) for ``k`` neighbours (1 <= k <=
        n, every coordinate finite); None where the points crowd into so few cells that a query
        would look at more than KNN_MAX_CELL_LOAD * k of them. 8 bytes a point besides ``P``."""
        P = np.ascontiguousarray(P, dtype=float)
        n = P.shape[0]
        if P.ndim != 2 or P.shape[1] != 3 or not 1 <= k <= n:
            raise ValueError(f"neighbours of points (n, 3) for 1 <= k <= n, got {P.shape} and k = {k}")
        lo, hi = P.min(axis=0), P.max(axis=0)
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise ValueError("neighbours of points with coordinates that are not finite")
        span = hi[:2] - lo[:2]
        # cells of KNN_CELL_SHARE * k points at the points' density (the occupied cells' once the
        # box's says where they lie), never more than about 4 n of them
        c = max(float(np.sqrt(max(span[0] * span[1], 1e-12) * KNN_CELL_SHARE * k / n)), 1e-6)
        for refine in (True, False):
            while (np.floor(span[0] / c) + 1) * (np.floor(span[1] / c) + 1) > 4 * n + 16:
                c *= 2.0
            shape = (int(np.floor(span[0] / c)) + 1, int(np.floor(span[1] / c)) + 1)
            cell = np.minimum(np.floor((P[:, 0] - lo[0]) / c), shape[0] - 1).astype(np.int32)
            cell *= np.int32(shape[1])
            cell += np.minimum(np.floor((P[:, 1] - lo[1]) / c), shape[1] - 1).astype(np.int32)
            counts = np.bincount(cell, minlength=shape[0] * shape[1])
            if not refine:
                break
            per_cell = n / max(int(np.count_nonzero(counts)), 1)
            if 0.5 < per_cell / (KNN_CELL_SHARE * k) < 2.0:
                break
            c *= float(np.sqrt(KNN_CELL_SHARE * k / per_cell))
        if float(np.dot(counts, counts)) > KNN_MAX_CELL_LOAD * k * n:
            return None
        start = np.zeros(counts.size + 1, dtype=np.int64)
        np.cumsum(counts, out=start[1:])
        return NeighbourGrid(self._fn, P, cell, start, np.argsort(cell, kind="stable").astype(np.int32),
                             (float(lo[0]), float(lo[1])), c, shape, int(k))


@dataclass
class NeighbourGrid:
    """A strip's points in cells (:meth:`Neighbours.index`): ``cell`` per point (column * rows +
    row, int32), ``start`` of each cell's points in ``order`` (the points by cell), the grid's
    ``origin`` (x, y), cell ``size`` and ``shape`` (columns, rows), for ``k`` neighbours."""

    fn: object
    points: np.ndarray
    cell: np.ndarray
    start: np.ndarray
    order: np.ndarray
    origin: tuple
    size: float
    shape: tuple
    k: int

    def query(self, q0, q1, out):
        """The neighbours of points q0..q1-1 into ``out`` (q1 - q0, k) int32, nearest first."""
        n, k = self.cell.size, self.k
        if not 0 <= q0 <= q1 <= n:
            raise ValueError(f"points {q0}..{q1} of {n}")
        _address(out, np.int32, (q1 - q0) * k)
        best_d2, best = np.empty(k), np.empty(k, dtype=np.int64)
        self.fn(n, self.points.ctypes.data, self.cell.ctypes.data, self.start.ctypes.data, self.order.ctypes.data,
                self.origin[0], self.origin[1], self.size, self.shape[0], self.shape[1], q0, q1, k,
                out.ctypes.data, best_d2.ctypes.data, best.ctypes.data)


def knn_caller(addresses):
    """The neighbour search (:class:`Neighbours`) of the C entry point at ``addresses``."""
    return Neighbours(_functions(addresses)["stripcal_knn"])


def neighbours(kernel, n_points):
    """The compiled neighbour search for ``n_points`` (:class:`Neighbours`), or None where scipy's
    cKDTree does it."""
    return _chosen("knn", kernel, n_points)


def _knn_offer(d2, p, m, k, bd, bi):
    """(d2, p) into the buffer bd, bi of m <= k entries sorted by (d2, index); the new m."""
    j = m if m < k else k - 1
    if m == k and not (d2 < bd[j] or (d2 == bd[j] and p < bi[j])):
        return m
    while j > 1 and (bd[j - 1] > d2 or (bd[j - 1] == d2 and bi[j - 1] > p)):
        bd[j] = bd[j - 1]
        bi[j] = bi[j - 1]
        j -= 1
    bd[j] = d2
    bi[j] = p
    return m + 1 if m < k else m


def _knn_cell(key, q, xq, yq, zq, pts, start, order, m, k, bd, bi):
    """The points of cell ``key`` but q offered to the buffer (:func:`_knn_offer`); the new m."""
    for t in range(start[key], start[key + 1]):
        p = order[t]
        if p != q:
            dx, dy, dz = pts[p, 0] - xq, pts[p, 1] - yq, pts[p, 2] - zq
            m = _knn_offer(dx * dx + dy * dy + dz * dz, p, m, k, bd, bi)
    return m


def _knn(pts, cell, start, order, x0, y0, c, nx, ny, q0, q1, k, out, bd, bi):
    """The k nearest neighbours (3-D) of points q0..q1-1 (:class:`Neighbours`): the point's own
    cell, then ring after ring of cells around it until the k-th distance lies within the rings
    searched (the points beyond lie further in x, y alone)."""
    margin = 1e-7 * c
    for q in range(q0, q1):
        xq, yq, zq = pts[q, 0], pts[q, 1], pts[q, 2]
        a, b = cell[q] // ny, cell[q] % ny
        bd[0] = -1.0        # the point itself, first
        bi[0] = q
        m = 1
        r = 0
        while True:
            for ca in range(max(a - r, 0), min(a + r, nx - 1) + 1):
                if ca == a - r or ca == a + r:      # the ring's first and last columns, whole
                    for cb in range(max(b - r, 0), min(b + r, ny - 1) + 1):
                        m = _knn_cell(ca * ny + cb, q, xq, yq, zq, pts, start, order, m, k, bd, bi)
                else:                               # the columns between: their two ends
                    if b - r >= 0:
                        m = _knn_cell(ca * ny + b - r, q, xq, yq, zq, pts, start, order, m, k, bd, bi)
                    if b + r <= ny - 1:
                        m = _knn_cell(ca * ny + b + r, q, xq, yq, zq, pts, start, order, m, k, bd, bi)
            if a - r <= 0 and a + r >= nx - 1 and b - r <= 0 and b + r >= ny - 1:
                break       # the whole grid searched
            if m == k:
                # the nearest point outside the rings searched lies at least this far in x, y
                near = np.inf
                if a - r > 0:
                    near = min(near, xq - (x0 + (a - r) * c))
                if a + r < nx - 1:
                    near = min(near, x0 + (a + r + 1) * c - xq)
                if b - r > 0:
                    near = min(near, yq - (y0 + (b - r) * c))
                if b + r < ny - 1:
                    near = min(near, y0 + (b + r + 1) * c - yq)
                near -= margin
                if near > 0.0 and near * near > bd[k - 1]:
                    break
            r += 1
        for j in range(k):
            out[q - q0, j] = bi[j]


def _knn_entry(n, pts, cell, start, order, x0, y0, c, nx, ny, q0, q1, k, out, bd, bi):
    """:func:`_knn` from the addresses of its arrays (:data:`_ENTRIES`)."""
    _knn(carray(pts, (n, 3)), carray(cell, (n,)), carray(start, (nx * ny + 1,)), carray(order, (n,)), x0, y0, c,
         nx, ny, q0, q1, k, carray(out, (q1 - q0, k)), carray(bd, (k,)), carray(bi, (k,)))
