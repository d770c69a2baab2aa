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
        # the compiled chains call the compiled point and its stages, inlined
        inline = numba.njit(cache=_cache_ok(), nogil=True, error_model="numpy", inline="always")
        for name in ("_relative", "_delta", "_crs_shift", "_point"):
            globals()[name] = inline(globals()[name])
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


def _relative(w1, kc, v, b, xr, d0, d1, d2):
    """p - X: the point (CRS offsets d from the origin of cell kc, through w1) from the aircraft
    (row b of the node rows ``v``, from column ``xr`` on)."""
    e0, e1, e2 = d0 * d0, d1 * d1, d2 * d2
    e3, e4, e5 = d0 * d1, d0 * d2, d1 * d2
    r0 = (w1[kc, 0, 0] + w1[kc, 0, 1] * d0 + w1[kc, 0, 2] * d1 + w1[kc, 0, 3] * d2 + w1[kc, 0, 4] * e0 + w1[kc, 0, 5] * e1
          + w1[kc, 0, 6] * e2 + w1[kc, 0, 7] * e3 + w1[kc, 0, 8] * e4 + w1[kc, 0, 9] * e5) - v[b, xr]
    r1 = (w1[kc, 1, 0] + w1[kc, 1, 1] * d0 + w1[kc, 1, 2] * d1 + w1[kc, 1, 3] * d2 + w1[kc, 1, 4] * e0 + w1[kc, 1, 5] * e1
          + w1[kc, 1, 6] * e2 + w1[kc, 1, 7] * e3 + w1[kc, 1, 8] * e4 + w1[kc, 1, 9] * e5) - v[b, xr + 1]
    r2 = (w1[kc, 2, 0] + w1[kc, 2, 1] * d0 + w1[kc, 2, 2] * d1 + w1[kc, 2, 3] * d2 + w1[kc, 2, 4] * e0 + w1[kc, 2, 5] * e1
          + w1[kc, 2, 6] * e2 + w1[kc, 2, 7] * e3 + w1[kc, 2, 8] * e4 + w1[kc, 2, 9] * e5) - v[b, xr + 2]
    return r0, r1, r2


def _delta(v, b, r0, r1, r2, so, sn, m, alpha, beta, cos_dth, sin_dth, moves_attitude):
    """The point's shift in ECEF: the old scanner vector, the range and angle change, the new
    scanner (and corrected trajectory)."""
    s0 = v[b, 0] * r0 + v[b, 3] * r1 + v[b, 6] * r2 - so[0]
    s1 = v[b, 1] * r0 + v[b, 4] * r1 + v[b, 7] * r2 - so[1]
    s2 = v[b, 2] * r0 + v[b, 5] * r1 + v[b, 8] * r2 - so[2]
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
    g0 = v[b, q] * bx + v[b, q + 1] * by + v[b, q + 2] * bz + v[b, lc] - r0
    g1 = v[b, q + 3] * bx + v[b, q + 4] * by + v[b, q + 5] * bz + v[b, lc + 1] - r1
    g2 = v[b, q + 6] * bx + v[b, q + 7] * by + v[b, q + 8] * bz + v[b, lc + 2] - r2
    return g0, g1, g2


def _crs_shift(w2, kc, c, d0, d1, d2, g0, g1, g2, h0, h1, h2, h3, h4, h5):
    """Axis c of the shift in the CRS (through w2 of cell kc) from the ECEF shift g (h: its
    products g0 g0, g1 g1, g2 g2, g0 g1, g0 g2, g1 g2)."""
    return (w2[kc, c, 0] * g0 + w2[kc, c, 1] * g1 + w2[kc, c, 2] * g2
            + d0 * (w2[kc, c, 3] * g0 + w2[kc, c, 4] * g1 + w2[kc, c, 5] * g2)
            + d1 * (w2[kc, c, 6] * g0 + w2[kc, c, 7] * g1 + w2[kc, c, 8] * g2)
            + d2 * (w2[kc, c, 9] * g0 + w2[kc, c, 10] * g1 + w2[kc, c, 11] * g2)
            + w2[kc, c, 12] * h0 + w2[kc, c, 13] * h1 + w2[kc, c, 14] * h2 + w2[kc, c, 15] * h3 + w2[kc, c, 16] * h4
            + w2[kc, c, 17] * h5)


def _point(v, nrow, d0, d1, d2, w1, w2, kc, so, sn, m, alpha, beta, cos_dth, sin_dth, moves_attitude, max_r2,
           scales):
    """One point: localmodel._shift's chain from its interpolated node rows ``v`` (1, m) and its CRS
    offsets (d0, d1, d2) from the origin of its cell kc (w1, w2: (cells, 3, 10), (cells, 3, 18)).
    (served, steps x, y, z, squared shift length)."""
    r0, r1, r2 = _relative(w1, kc, v, 0, nrow - 3, d0, d1, d2)
    if r0 * r0 + r1 * r1 + r2 * r2 > max_r2:
        return False, 0, 0, 0, 0.0
    g0, g1, g2 = _delta(v, 0, r0, r1, r2, so, sn, m, alpha, beta, cos_dth, sin_dth, moves_attitude)
    h0, h1, h2, h3, h4, h5 = g0 * g0, g1 * g1, g2 * g2, g0 * g1, g0 * g2, g1 * g2
    st0 = int(np.rint(_crs_shift(w2, kc, 0, d0, d1, d2, g0, g1, g2, h0, h1, h2, h3, h4, h5) * (1.0 / scales[0])))
    st1 = int(np.rint(_crs_shift(w2, kc, 1, d0, d1, d2, g0, g1, g2, h0, h1, h2, h3, h4, h5) * (1.0 / scales[1])))
    st2 = int(np.rint(_crs_shift(w2, kc, 2, d0, d1, d2, g0, g1, g2, h0, h1, h2, h3, h4, h5) * (1.0 / scales[2])))
    return True, st0, st1, st2, h0 + h1 + h2


def _chain(jj, frac, table, diff, ok, ints0, ints1, ints2, rows, base, scales, w1, w2, so, sn, m, alpha, beta,
           cos_dth, sin_dth, moves_attitude, max_r2, served, sq):
    """Per point p (rows[p] its index in ints*/served/sq): its node pair jj[p] (ok[jj[p]]: both
    covered) interpolated (table and diff node-major, (n, m)), then :func:`_point` (w1, w2 of the
    one cell as (1, 3, 10), (1, 3, 18)); ints* shifted in place."""
    nrow = table.shape[1]
    v = np.empty((1, 24))
    for p in range(jj.size):
        g = jj[p]
        if not ok[g]:
            continue
        w = frac[p]
        for k in range(nrow):
            v[0, k] = table[g, k] + w * diff[g, k]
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


#: points taken through the whole-block pass's stages at once: each stage's loop over them has
#: short independent iterations the processor overlaps (one point's chain is too long for it)
BATCH = 64


def _block(t, xs, ys, zs, k0, cell_ok, t0, inv_h, node_start, node_count, base, w1, w2, table, diff, ok, scales,
           so, sn, m, alpha, beta, cos_dth, sin_dth, moves_attitude, max_r2, served, out):
    """A whole block in one pass, the record's own X/Y/Z (int32, strided) shifted in place:
    point p in cell k = floor(t_p / CELL_S) - k0 (cell_ok[k]; its nodes node_start[k] ..
    + node_count[k] of the node-major tables from the cell's start), then :func:`_point`'s
    chain in stages over BATCH points at a time (the same formulas: the same bytes).
    served[p] says which; out[0] the sum of squared shifts, out[1] the largest, out[2:8] the
    served points' integer mins and maxs (the others are left to the exact chain)."""
    nrow = table.shape[1]
    inv_cell = 1.0 / 0.25
    at = np.empty(BATCH, dtype=np.int64)
    cell = np.empty(BATCH, dtype=np.int64)
    rows = np.empty((BATCH, 24))
    d = np.empty((BATCH, 3))
    rel = np.empty((BATCH, 3))
    ecef = np.empty((BATCH, 3))
    shift = np.empty((BATCH, 3))
    steps = np.empty((BATCH, 3), dtype=np.int64)
    q2 = np.empty(BATCH)
    far = np.empty(BATCH, dtype=np.bool_)
    n = t.size
    p = 0
    while p < n:
        nb = 0      # the next points served: their node rows and CRS offsets
        while p < n and nb < BATCH:
            tp = t[p]
            if tp == tp:
                k = int(np.floor(tp * inv_cell)) - k0
                if k >= 0 and k < cell_ok.size and cell_ok[k]:
                    u = (tp - t0[k]) * inv_h[k]
                    j = int(np.floor(u))
                    if j >= 0 and j < node_count[k] and ok[node_start[k] + j]:
                        g = node_start[k] + j
                        w = u - j
                        for c in range(nrow):
                            rows[nb, c] = table[g, c] + w * diff[g, c]
                        d[nb, 0] = xs[p] * scales[0] + base[k, 0]
                        d[nb, 1] = ys[p] * scales[1] + base[k, 1]
                        d[nb, 2] = zs[p] * scales[2] + base[k, 2]
                        at[nb], cell[nb] = p, k
                        nb += 1
            p += 1
        for b in range(nb):
            r0, r1, r2 = _relative(w1, cell[b], rows, b, nrow - 3, d[b, 0], d[b, 1], d[b, 2])
            rel[b, 0], rel[b, 1], rel[b, 2] = r0, r1, r2
            far[b] = r0 * r0 + r1 * r1 + r2 * r2 > max_r2
        for b in range(nb):
            g0, g1, g2 = _delta(rows, b, rel[b, 0], rel[b, 1], rel[b, 2], so, sn, m, alpha, beta, cos_dth, sin_dth,
                                moves_attitude)
            ecef[b, 0], ecef[b, 1], ecef[b, 2] = g0, g1, g2
        for b in range(nb):
            g0, g1, g2 = ecef[b, 0], ecef[b, 1], ecef[b, 2]
            h0, h1, h2, h3, h4, h5 = g0 * g0, g1 * g1, g2 * g2, g0 * g1, g0 * g2, g1 * g2
            kc, d0, d1, d2 = cell[b], d[b, 0], d[b, 1], d[b, 2]
            for c in range(3):
                shift[b, c] = _crs_shift(w2, kc, c, d0, d1, d2, g0, g1, g2, h0, h1, h2, h3, h4, h5) * (1.0 / scales[c])
            q2[b] = h0 + h1 + h2
        for b in range(nb):
            for c in range(3):
                steps[b, c] = int(np.rint(shift[b, c]))
        for b in range(nb):
            if far[b]:
                continue
            i = at[b]
            nx, ny, nz = int(xs[i]) + steps[b, 0], int(ys[i]) + steps[b, 1], int(zs[i]) + steps[b, 2]
            if nx < -2147483648 or nx > 2147483647 or ny < -2147483648 or ny > 2147483647 \
                    or nz < -2147483648 or nz > 2147483647:
                continue    # the exact chain reports the overflow
            xs[i], ys[i], zs[i] = nx, ny, nz
            served[i] = True
            out[0] += q2[b]
            if q2[b] > out[1]:
                out[1] = q2[b]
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
