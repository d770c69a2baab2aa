"""The local model's per-point chain compiled with numba (optional): the same formulas as
:func:`~.localmodel._shift`, one pass per point, no temporaries; numba is imported only when a
correction asks for it."""

import os
import threading

import numpy as np

#: below this many points to correct, numba's import and the loading of its cached code
#: (about half a second) cost more than the compiled chain saves
AUTO_MIN_POINTS = 10_000_000
KERNELS = ("auto", "numpy", "numba")

_lock = threading.Lock()
_loaded = {}


def missing_reason():
    """None when numba imports, else why not (for the message and the report)."""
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
    if kernel == "auto" and not _installed():
        return "numpy"
    err = missing_reason()
    if err is not None:
        if kernel == "numba":
            raise ImportError(f"the numba kernel was asked for but numba does not import ({err}); install it "
                              "with `python -m pip install numba` into QGIS's Python, or choose the numpy kernel")
        return "numpy"
    return "numba"


def _installed():
    import importlib.util

    return importlib.util.find_spec("numba") is not None


def shift_points():
    """The compiled (run chain, whole-block chain): :func:`_chain`, :func:`_block`; loaded once
    per process."""
    _load()
    fn = _loaded.get("fn")
    if fn is None:
        raise ImportError(_loaded.get("error") or "numba is not available")
    return fn, _loaded["block"]


def _load():
    with _lock:
        if _loaded:
            return
        try:
            import numba
        except Exception as exc:  # noqa: BLE001 - any import failure means: the numpy kernel
            _loaded["error"] = f"{type(exc).__name__}: {exc}"
            return
        jit = numba.njit(cache=_cache_ok(), nogil=True, fastmath=False, error_model="numpy")
        # the compiled chains call the compiled point, inlined
        globals()["_point"] = numba.njit(cache=_cache_ok(), nogil=True, error_model="numpy", inline="always")(_point)
        _loaded["fn"] = jit(_chain)
        _loaded["block"] = jit(_block)


def _cache_ok():
    """numba caches beside this file (__pycache__); where that is not writable, it would warn
    on every run: compile in memory instead."""
    here = os.path.dirname(os.path.abspath(__file__))
    cache = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(here, "__pycache__")
    try:
        os.makedirs(cache, exist_ok=True)
    except OSError:
        return False
    return os.access(cache, os.W_OK)


def _point(v, nrow, d0, d1, d2, w1, w2, kc, so, sn, m, alpha, beta, cos_dth, sin_dth, moves_attitude, max_r2,
           scales):
    """One point: localmodel._shift's chain from its interpolated node rows ``v`` and its CRS
    offsets (d0, d1, d2) from the origin of its cell kc (w1, w2: (cells, 3, 10), (cells, 3, 18)).
    (served, steps x, y, z, squared shift length)."""
    e0, e1, e2 = d0 * d0, d1 * d1, d2 * d2
    e3, e4, e5 = d0 * d1, d0 * d2, d1 * d2
    xr = nrow - 3
    r0 = (w1[kc, 0, 0] + w1[kc, 0, 1] * d0 + w1[kc, 0, 2] * d1 + w1[kc, 0, 3] * d2 + w1[kc, 0, 4] * e0 + w1[kc, 0, 5] * e1
          + w1[kc, 0, 6] * e2 + w1[kc, 0, 7] * e3 + w1[kc, 0, 8] * e4 + w1[kc, 0, 9] * e5) - v[xr]
    r1 = (w1[kc, 1, 0] + w1[kc, 1, 1] * d0 + w1[kc, 1, 2] * d1 + w1[kc, 1, 3] * d2 + w1[kc, 1, 4] * e0 + w1[kc, 1, 5] * e1
          + w1[kc, 1, 6] * e2 + w1[kc, 1, 7] * e3 + w1[kc, 1, 8] * e4 + w1[kc, 1, 9] * e5) - v[xr + 1]
    r2 = (w1[kc, 2, 0] + w1[kc, 2, 1] * d0 + w1[kc, 2, 2] * d1 + w1[kc, 2, 3] * d2 + w1[kc, 2, 4] * e0 + w1[kc, 2, 5] * e1
          + w1[kc, 2, 6] * e2 + w1[kc, 2, 7] * e3 + w1[kc, 2, 8] * e4 + w1[kc, 2, 9] * e5) - v[xr + 2]
    if r0 * r0 + r1 * r1 + r2 * r2 > max_r2:
        return False, 0, 0, 0, 0.0
    s0 = v[0] * r0 + v[3] * r1 + v[6] * r2 - so[0]
    s1 = v[1] * r0 + v[4] * r1 + v[7] * r2 - so[1]
    s2 = v[2] * r0 + v[5] * r1 + v[8] * r2 - so[2]
    k_ = alpha
    if beta != 0.0:
        k_ = alpha + beta / np.sqrt(s1 * s1 + s2 * s2)
    t1 = k_ * (cos_dth * s1 + sin_dth * s2)
    t2 = k_ * (cos_dth * s2 - sin_dth * s1)
    if moves_attitude:
        bx, by, bz = s0, t1, t2
        q = 9
        lc = 18
    else:
        bx = m[0, 0] * s0 + m[0, 1] * t1 + m[0, 2] * t2 + sn[0]
        by = m[1, 0] * s0 + m[1, 1] * t1 + m[1, 2] * t2 + sn[1]
        bz = m[2, 0] * s0 + m[2, 1] * t1 + m[2, 2] * t2 + sn[2]
        q = 0
        lc = 9
    g0 = v[q] * bx + v[q + 1] * by + v[q + 2] * bz + v[lc] - r0
    g1 = v[q + 3] * bx + v[q + 4] * by + v[q + 5] * bz + v[lc + 1] - r1
    g2 = v[q + 6] * bx + v[q + 7] * by + v[q + 8] * bz + v[lc + 2] - r2
    h0, h1, h2 = g0 * g0, g1 * g1, g2 * g2
    h3, h4, h5 = g0 * g1, g0 * g2, g1 * g2
    st0, st1, st2 = 0, 0, 0
    for c in range(3):
        sh = (w2[kc, c, 0] * g0 + w2[kc, c, 1] * g1 + w2[kc, c, 2] * g2
              + d0 * (w2[kc, c, 3] * g0 + w2[kc, c, 4] * g1 + w2[kc, c, 5] * g2)
              + d1 * (w2[kc, c, 6] * g0 + w2[kc, c, 7] * g1 + w2[kc, c, 8] * g2)
              + d2 * (w2[kc, c, 9] * g0 + w2[kc, c, 10] * g1 + w2[kc, c, 11] * g2)
              + w2[kc, c, 12] * h0 + w2[kc, c, 13] * h1 + w2[kc, c, 14] * h2 + w2[kc, c, 15] * h3 + w2[kc, c, 16] * h4
              + w2[kc, c, 17] * h5)
        step = int(np.rint(sh * (1.0 / scales[c])))
        if c == 0:
            st0 = step
        elif c == 1:
            st1 = step
        else:
            st2 = step
    return True, st0, st1, st2, h0 + h1 + h2


def _chain(jj, frac, table, diff, ok, ints0, ints1, ints2, rows, base, scales, w1, w2, so, sn, m, alpha, beta,
           cos_dth, sin_dth, moves_attitude, max_r2, served, sq):
    """Per point p (rows[p] its index in ints*/served/sq): its node pair jj[p] (ok[jj[p]]: both
    covered) interpolated (table and diff node-major, (n, m)), then :func:`_point` (w1, w2 of the
    one cell as (1, 3, 10), (1, 3, 18)); ints* shifted in place."""
    nrow = table.shape[1]
    v = np.empty(24)
    for p in range(jj.size):
        g = jj[p]
        if not ok[g]:
            continue
        w = frac[p]
        for k in range(nrow):
            v[k] = table[g, k] + w * diff[g, k]
        i = rows[p]
        good, st0, st1, st2, q2 = _point(v, nrow, ints0[i] * scales[0] + base[0], ints1[i] * scales[1] + base[1],
                                         ints2[i] * scales[2] + base[2], w1, w2, 0, so, sn, m, alpha, beta, cos_dth,
                                         sin_dth, moves_attitude, max_r2, scales)
        if good:
            ints0[i] += st0
            ints1[i] += st1
            ints2[i] += st2
            sq[i] = q2
            served[i] = True


def _block(t, xs, ys, zs, k0, cell_ok, t0, inv_h, node_start, node_count, base, w1, w2, table, diff, ok, scales,
           so, sn, m, alpha, beta, cos_dth, sin_dth, moves_attitude, max_r2, served, out):
    """A whole block in one pass, the record's own X/Y/Z (int32, strided) shifted in place:
    point p in cell k = floor(t_p / CELL_S) - k0 (cell_ok[k]; its nodes node_start[k] ..
    + node_count[k] of the node-major tables from the cell's start), then :func:`_point`.
    served[p] says which; out[0] the sum of squared shifts, out[1] the largest, out[2:8] the
    served points' integer mins and maxs (the others are left to the exact chain)."""
    nrow = table.shape[1]
    v = np.empty(24)
    inv_cell = 1.0 / 0.25
    for p in range(t.size):
        tp = t[p]
        if not (tp == tp):
            continue
        k = int(np.floor(tp * inv_cell)) - k0
        if k < 0 or k >= cell_ok.size or not cell_ok[k]:
            continue
        u = (tp - t0[k]) * inv_h[k]
        j = int(np.floor(u))
        if j < 0 or j >= node_count[k]:
            continue
        g = node_start[k] + j
        if not ok[g]:
            continue
        w = u - j
        for c in range(nrow):
            v[c] = table[g, c] + w * diff[g, c]
        good, st0, st1, st2, q2 = _point(v, nrow, xs[p] * scales[0] + base[k, 0], ys[p] * scales[1] + base[k, 1],
                                         zs[p] * scales[2] + base[k, 2], w1, w2, k, so, sn, m, alpha, beta,
                                         cos_dth, sin_dth, moves_attitude, max_r2, scales)
        if not good:
            continue
        nx, ny, nz = int(xs[p]) + st0, int(ys[p]) + st1, int(zs[p]) + st2
        if nx < -2147483648 or nx > 2147483647 or ny < -2147483648 or ny > 2147483647 \
                or nz < -2147483648 or nz > 2147483647:
            continue    # the exact chain reports the overflow
        xs[p], ys[p], zs[p] = nx, ny, nz
        served[p] = True
        out[0] += q2
        if q2 > out[1]:
            out[1] = q2
        if nx < out[2]:
            out[2] = nx
        if ny < out[3]:
            out[3] = ny
        if nz < out[4]:
            out[4] = nz
        if nx > out[5]:
            out[5] = nx
        if ny > out[6]:
            out[6] = ny
        if nz > out[7]:
            out[7] = nz
