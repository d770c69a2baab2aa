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
    """The compiled chain (see :func:`_source`); loaded once per process."""
    _load()
    fn = _loaded.get("fn")
    if fn is None:
        raise ImportError(_loaded.get("error") or "numba is not available")
    return fn


def _load():
    with _lock:
        if _loaded:
            return
        try:
            import numba
        except Exception as exc:  # noqa: BLE001 - any import failure means: the numpy kernel
            _loaded["error"] = f"{type(exc).__name__}: {exc}"
            return
        _loaded["fn"] = numba.njit(cache=_cache_ok(), nogil=True, fastmath=False, error_model="numpy")(_chain)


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


def _chain(jj, frac, table, diff, ok, ints0, ints1, ints2, rows, base, scales, w1, w2, so, sn, m, alpha, beta,
           cos_dth, sin_dth, moves_attitude, max_r2, served, sq):
    """Per point p (rows[p] its index in ints*/served/sq): its node pair jj[p] (ok[jj[p]]: both
    covered) interpolated (table and diff node-major, (n, m)), then localmodel._shift's chain;
    ints* shifted in place."""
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
        d0 = ints0[i] * scales[0] + base[0]
        d1 = ints1[i] * scales[1] + base[1]
        d2 = ints2[i] * scales[2] + base[2]
        e0, e1, e2 = d0 * d0, d1 * d1, d2 * d2
        e3, e4, e5 = d0 * d1, d0 * d2, d1 * d2
        xr = nrow - 3
        r0 = (w1[0, 0] + w1[0, 1] * d0 + w1[0, 2] * d1 + w1[0, 3] * d2 + w1[0, 4] * e0 + w1[0, 5] * e1
              + w1[0, 6] * e2 + w1[0, 7] * e3 + w1[0, 8] * e4 + w1[0, 9] * e5) - v[xr]
        r1 = (w1[1, 0] + w1[1, 1] * d0 + w1[1, 2] * d1 + w1[1, 3] * d2 + w1[1, 4] * e0 + w1[1, 5] * e1
              + w1[1, 6] * e2 + w1[1, 7] * e3 + w1[1, 8] * e4 + w1[1, 9] * e5) - v[xr + 1]
        r2 = (w1[2, 0] + w1[2, 1] * d0 + w1[2, 2] * d1 + w1[2, 3] * d2 + w1[2, 4] * e0 + w1[2, 5] * e1
              + w1[2, 6] * e2 + w1[2, 7] * e3 + w1[2, 8] * e4 + w1[2, 9] * e5) - v[xr + 2]
        if r0 * r0 + r1 * r1 + r2 * r2 > max_r2:
            continue
        s0 = v[0] * r0 + v[3] * r1 + v[6] * r2 - so[0]
        s1 = v[1] * r0 + v[4] * r1 + v[7] * r2 - so[1]
        s2 = v[2] * r0 + v[5] * r1 + v[8] * r2 - so[2]
        k_ = alpha
        if beta != 0.0:
            k_ = alpha + beta / (s1 * s1 + s2 * s2) ** 0.5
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
        sq[i] = g0 * g0 + g1 * g1 + g2 * g2
        h0, h1, h2 = g0 * g0, g1 * g1, g2 * g2
        h3, h4, h5 = g0 * g1, g0 * g2, g1 * g2
        for c in range(3):
            sh = (w2[c, 0] * g0 + w2[c, 1] * g1 + w2[c, 2] * g2
                  + d0 * (w2[c, 3] * g0 + w2[c, 4] * g1 + w2[c, 5] * g2)
                  + d1 * (w2[c, 6] * g0 + w2[c, 7] * g1 + w2[c, 8] * g2)
                  + d2 * (w2[c, 9] * g0 + w2[c, 10] * g1 + w2[c, 11] * g2)
                  + w2[c, 12] * h0 + w2[c, 13] * h1 + w2[c, 14] * h2 + w2[c, 15] * h3 + w2[c, 16] * h4
                  + w2[c, 17] * h5)
            step = round(sh * (1.0 / scales[c]))
            if c == 0:
                ints0[i] += int(step)
            elif c == 1:
                ints1[i] += int(step)
            else:
                ints2[i] += int(step)
        served[i] = True
