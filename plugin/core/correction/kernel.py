"""The local model's per-point chain compiled with numba (optional): the same formulas as
:func:`~.localmodel._shift`, over batches of points in the vector registers; numba is imported
only when a correction asks for it."""

import os
import threading

import numpy as np

#: below this many points to correct, numba's import and the loading of its cached code
#: (a quarter of a second) cost more than the compiled chain saves (measured: even at about 3 M)
AUTO_MIN_POINTS = 4_000_000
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
        # both passes call the one chain (_batch) and its helpers, inlined
        inline = numba.njit(cache=_cache_ok(), nogil=True, error_model="numpy", inline="always")
        for name in ("_crs_axis", "_batch", "_constants", "_set_cell"):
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


def _constants(so, sn, m, scales, alpha, beta, cos_dth, sin_dth, moves_attitude, max_r2):
    """The change's constants in a batch's coefficient vector (the cell's w1 and w2 follow:
    :func:`_set_cell`). With an attitude correction m is the identity and sn zero."""
    coef = np.zeros(_NCOEF)
    for c in range(3):
        coef[_SO + c], coef[_INV + c] = so[c], 1.0 / scales[c]
        coef[_SN + c] = 0.0 if moves_attitude else sn[c]
        for j in range(3):
            coef[_M + 3 * c + j] = (1.0 if c == j else 0.0) if moves_attitude else m[c, j]
    coef[_AL], coef[_BE], coef[_CO], coef[_SI], coef[_FAR] = alpha, beta, cos_dth, sin_dth, max_r2
    return coef


def _set_cell(coef, w1, w2, kc):
    for c in range(3):
        for j in range(10):
            coef[_W1 + 10 * c + j] = w1[kc, c, j]
        for j in range(18):
            coef[_W2 + 18 * c + j] = w2[kc, c, j]


def _chain(jj, frac, table, diff, ok, ints0, ints1, ints2, rows, base, scales, w1, w2, so, sn, m, alpha, beta,
           cos_dth, sin_dth, moves_attitude, max_r2, served, sq):
    """The points of one run (rows[p] its index in ints*/served/sq) in one cell (w1, w2 as
    (1, 3, 10), (1, 3, 18)): point p between node jj[p] and the next (ok[jj[p]]: both covered;
    table and diff node-major, (n, m)) at weight frac[p], through :func:`_batch`; ints*
    shifted in place."""
    nrow = table.shape[1]
    coef = _constants(so, sn, m, scales, alpha, beta, cos_dth, sin_dth, moves_attitude, max_r2)
    _set_cell(coef, w1, w2, 0)
    at = np.empty(BATCH, dtype=np.int64)
    inp = np.zeros((_D + 3, BATCH))
    res = np.empty((5, BATCH))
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
                served[i] = True


def _block(t, xs, ys, zs, k0, cell_ok, t0, inv_h, node_start, node_count, base, w1, w2, table, diff, ok, scales,
           so, sn, m, alpha, beta, cos_dth, sin_dth, moves_attitude, max_r2, served, out):
    """A whole block in one pass, the record's own X/Y/Z (int32, strided) shifted in place:
    point p in cell k = floor(t_p / CELL_S) - k0 (cell_ok[k]; its nodes node_start[k] ..
    + node_count[k] of the node-major tables from the cell's start), then the chain over BATCH
    points of one cell at a time (:func:`_batch`). served[p] says which; out[0] the sum of
    squared shifts, out[1] the largest, out[2:8] the served points' integer mins and maxs (the
    others are left to the exact chain)."""
    nrow = table.shape[1]
    inv_cell = 1.0 / 0.25
    coef = _constants(so, sn, m, scales, alpha, beta, cos_dth, sin_dth, moves_attitude, max_r2)
    at = np.empty(BATCH, dtype=np.int64)
    inp = np.zeros((_D + 3, BATCH))
    res = np.empty((5, BATCH))
    n = t.size
    p = 0
    kc_prev = -1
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
                        for c in range(nrow):
                            inp[c, nb] = table[g, c] + w * diff[g, c]
                        inp[_D, nb] = xs[p] * scales[0] + base[k, 0]
                        inp[_D + 1, nb] = ys[p] * scales[1] + base[k, 1]
                        inp[_D + 2, nb] = zs[p] * scales[2] + base[k, 2]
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
            nx, ny, nz = int(xs[i]) + int(res[0, b]), int(ys[i]) + int(res[1, b]), int(zs[i]) + int(res[2, b])
            if nx < -2147483648 or nx > 2147483647 or ny < -2147483648 or ny > 2147483647 \
                    or nz < -2147483648 or nz > 2147483647:
                continue    # the exact chain reports the overflow
            xs[i], ys[i], zs[i] = nx, ny, nz
            served[i] = True
            q2 = res[3, b]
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
