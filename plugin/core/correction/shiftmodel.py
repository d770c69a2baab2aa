"""The correction's fast path: every point's re-georeferencing shift from a field evaluated
exactly at the nodes of short flight segments (the derivation and its error budget:
docs/ARCHITECTURE.md, The shift model)."""

import threading

import numpy as np

from ..geo.rotations import matmul, r_b2n, r_enu2e, r_n2e

#: base interval of the time segments, seconds; segments are anchored at its multiples
BASE_S = 0.4
#: halvings of a base interval allowed (shortest segment BASE_S / 2**MAX_LEVEL)
MAX_LEVEL = 5
#: error allowed for the time interpolation, metres, at REFERENCE_RANGE_M from the aircraft
TIME_TOLERANCE_M = 1e-5
REFERENCE_RANGE_M = 2000.0
#: the trajectory's validity is sampled 512 times per base interval (0.78 ms)
_N_VALID = 512
VALID_STEP_S = BASE_S / _N_VALID
#: step of the finite differences giving the CRS's Jacobian and curvature, metres
STENCIL_M = 100.0
#: points computed in one pass: few numpy calls per point (the arrays, about 17 MB per thread,
#: stay in the last-level cache)
RUN = 1 << 17

#: columns per matrix product: 10 x 17 x 1536 stays under OpenBLAS's threshold for threads, whose
#: helpers would otherwise spin after each product against the correction's own threads
_GEMM_COLUMNS = 1536
_FINE = 2 ** (MAX_LEVEL + 1)          # fine nodes per base interval (quarter nodes down to MAX_LEVEL - 1)
_STRIDE = _N_VALID // _FINE           # validity samples per fine-node step
_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
_PER_EARTH_RADIUS = 1.0 / 6371000.0
_F32 = np.float32


def _quadratic(v0, vh, v1):
    """Coefficients (c0, c1, c2) of c0 + c1 w + c2 w^2 through (0, v0), (1/2, vh), (1, v1)."""
    return v0, -3.0 * v0 + 4.0 * vh - v1, 2.0 * v0 - 4.0 * vh + 2.0 * v1


def _sym_coefficients(t3):
    """(3, 6) coefficients on the products of _PAIRS of a quadratic form t3[i, j, k] p_j p_k."""
    out = np.empty((3, 6))
    for m, (j, k) in enumerate(_PAIRS):
        out[:, m] = t3[:, j, k] if j == k else t3[:, j, k] + t3[:, k, j]
    return out


def covered_state(interpolate, t):
    """(interpolate(t), mask of the times it covers: a finite position and ``valid`` when the
    state has it)."""
    st = interpolate(t)
    ok = np.isfinite(np.asarray(st.pos_ecef, dtype=float).reshape(-1, 3)).all(axis=1)
    valid = getattr(st, "valid", None)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool).reshape(-1)
    return st, ok


class _Segment:
    """One segment's float32 coefficients (see the module docstring)."""

    __slots__ = ("t_a", "inv_h", "origin", "x_p", "w", "g", "a_n")


class _Base:
    """Base interval k: its level, segments (None where not servable) and validity samples."""

    __slots__ = ("level", "segments", "valid")


class ShiftModel:
    """The shift field of one (a priori -> new) sensor change along one trajectory, in one CRS.

    interpolate(t) -> trajectory state (lat, lon, h, pos_ecef, roll, pitch, heading, valid)
    at GPS week seconds; crs a :class:`~.georeferencing.CrsTransformer`; offset_l an optional
    (3,) strip offset in frame L of ``frame`` (a LocalFrame), or without a frame in the local
    east-north-up at the aircraft. Base intervals are built when first needed and kept (under
    a lock: blocks may be computed on several threads)."""

    def __init__(self, interpolate, crs, sensor_apriori, sensor_new, offset_l=None, frame=None):
        self.interpolate, self.crs = interpolate, crs
        r_o = sensor_apriori.r_scanner_to_body()
        r_n = sensor_new.r_scanner_to_body()
        dth = sensor_new.scan_angle_bias - sensor_apriori.scan_angle_bias
        c, s = np.cos(dth), np.sin(dth)
        rx = np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])
        self.m1 = r_n @ rx @ r_o.T
        self.ex_o, self.ex_n = r_o[:, 0], r_n[:, 0]     # the scanners' x axes in the body frame
        self.mm = self.m1 - np.eye(3)
        alpha = (1.0 + sensor_new.range_scale) / (1.0 + sensor_apriori.range_scale)
        self.kappa0 = alpha - 1.0
        self.beta = sensor_new.range_bias - alpha * sensor_apriori.range_bias
        self.lo = np.asarray(sensor_apriori.lever_arm, dtype=float)
        self.dl = np.asarray(sensor_new.lever_arm, dtype=float) - self.lo
        self.offset = None if offset_l is None else np.asarray(offset_l, dtype=float).reshape(3)
        self.frame = frame
        self._bases = {}
        self._lock = threading.Lock()
        self.levels = {}   # level -> number of base intervals built at it (-1: the exact chain)

    # -- building -----------------------------------------------------------------------
    def prepare(self, t, is_sorted=False):
        """Build the base intervals holding the finite times ``t`` (GPS week seconds; with
        ``is_sorted`` the caller says they are sorted and finite)."""
        t = np.asarray(t, dtype=float)
        if is_sorted and t.size and t[-1] - t[0] <= 8 * BASE_S:
            # a few base intervals: all of them are used
            used = np.arange(int(np.floor(t[0] * (1.0 / BASE_S))), int(np.floor(t[-1] * (1.0 / BASE_S))) + 1)
        else:
            t = t[np.isfinite(t)]
            if not t.size:
                return
            k = np.floor(t * (1.0 / BASE_S)).astype(np.int64)
            lo = int(k.min())
            used = np.flatnonzero(np.bincount(k - lo)) + lo
        with self._lock:
            missing = [int(b) for b in used if int(b) not in self._bases]
            if missing:
                for b, base in zip(missing, self._build(np.asarray(missing, dtype=np.int64))):
                    self._bases[b] = base
                    self.levels[base.level] = self.levels.get(base.level, 0) + 1

    def _state(self, t):
        return covered_state(self.interpolate, t)

    def _jacobians(self, origin):
        """Jinv (n, 3, 3) and K (n, 3, 3, 3) of the CRS at the CRS points ``origin`` (n, 3)."""
        n = origin.shape[0]
        step = np.array([STENCIL_M / self.crs.unit_m] * 2 + [STENCIL_M / self.crs.vertical_unit_m])
        offs = [np.zeros(3)]
        for j in range(3):
            e = np.zeros(3)
            e[j] = step[j]
            offs += [e, -e]
        for j, k in ((0, 1), (0, 2), (1, 2)):
            for sj in (1.0, -1.0):
                for sk in (1.0, -1.0):
                    e = np.zeros(3)
                    e[j], e[k] = sj * step[j], sk * step[k]
                    offs.append(e)
        offs = np.array(offs)                                   # (19, 3)
        pts = (origin[:, None, :] + offs[None]).reshape(-1, 3)
        phi = self.crs.to_ecef(pts[:, 0], pts[:, 1], pts[:, 2]).reshape(n, len(offs), 3)
        c = phi[:, 0]
        jinv = np.empty((n, 3, 3))
        hess = np.empty((n, 3, 3, 3))
        for j in range(3):
            plus, minus = phi[:, 1 + 2 * j], phi[:, 2 + 2 * j]
            jinv[:, :, j] = (plus - minus) / (2.0 * step[j])
            hess[:, :, j, j] = (plus - 2.0 * c + minus) / step[j] ** 2
        for m, (j, k) in enumerate(((0, 1), (0, 2), (1, 2))):
            pp, pm, mp, mmm = (phi[:, 7 + 4 * m + i] for i in range(4))
            v = (pp - pm - mp + mmm) / (4.0 * step[j] * step[k])
            hess[:, :, j, k] = v
            hess[:, :, k, j] = v
        jc = np.linalg.inv(jinv)
        kk = np.einsum("nim,nmjk->nijk", jc, hess)
        return jinv, jc, kk

    def _build(self, ks):
        """The _Base of every base index in ``ks``."""
        nb = ks.size
        # the trajectory at the validity samples; the fine nodes are every _STRIDE-th of them
        tv = (ks[:, None] * BASE_S + np.arange(_N_VALID + 1)[None] * VALID_STEP_S).ravel()
        st_v, valid = self._state(tv)
        valid = valid.reshape(nb, _N_VALID + 1)
        ok = valid[:, ::_STRIDE]

        def fine(name):
            return np.asarray(getattr(st_v, name), dtype=float).reshape(nb, _N_VALID + 1)[:, ::_STRIDE].ravel()

        lat = np.where(ok.ravel(), fine("lat"), np.nan)
        lon = np.where(ok.ravel(), fine("lon"), np.nan)
        h = fine("h")
        bases = []
        first = np.where(ok.any(axis=1), np.argmax(ok, axis=1), -1)
        good = first >= 0
        p_crs = np.full((nb * (_FINE + 1), 3), np.nan)
        sel = ok.ravel()
        if sel.any():
            e, nn, zc = self.crs.from_geodetic(lat[sel], lon[sel], h[sel])   # CRS heights (unit, datum)
            p_crs[sel] = np.column_stack([e, nn, zc])
        p_crs = p_crs.reshape(nb, _FINE + 1, 3)
        safe = lambda a: np.where(np.isfinite(a), a, 0.0)  # noqa: E731 - invalid nodes are never used
        r_eb = matmul(r_n2e(safe(lat), safe(lon)),
                      r_b2n(*(safe(fine(a)) for a in ("roll", "pitch", "heading")))).reshape(nb, _FINE + 1, 3, 3)
        origin = np.zeros((nb, 3))
        origin[good] = p_crs[np.flatnonzero(good), first[good]]
        jinv, jc, kk = self._jacobians(origin[good]) if good.any() else (None, None, None)
        gi = np.cumsum(good) - 1
        # everything at the fine nodes of all good bases at once: (nb_good, _FINE + 1, ...)
        idx = np.flatnonzero(good)
        if idx.size:
            reb = r_eb[idx]
            a_all = np.matmul(jc[:, None], reb)                            # body -> CRS
            ainv_all = np.matmul(np.swapaxes(reb, -1, -2), jinv[:, None])  # CRS -> body
            f_all = np.matmul(np.matmul(a_all, self.mm), ainv_all)
            h1_all = a_all @ (self.dl - self.mm @ self.lo)
            if self.offset is not None:
                if self.frame is not None:
                    h1_all += (jc @ (self.frame.r_l2e @ self.offset))[:, None, :]
                else:
                    enu = r_enu2e(safe(lat.reshape(nb, -1)[idx]), safe(lon.reshape(nb, -1)[idx]))
                    h1_all += np.einsum("gij,gnjk,k->gni", jc, enu, self.offset)
            h2_all = a_all @ (self.m1 @ self.lo)
            c_all = np.einsum("gnji,j->gni", ainv_all, self.ex_o)           # v_x = c_o . (A u)
            an_all = a_all @ self.ex_n
            xp_all = p_crs[idx] - origin[idx][:, None, :]
            sc = np.sqrt((jinv * jinv).sum(axis=1))                         # metres per CRS unit
            whole = ok[idx].all(axis=1) & valid[idx].all(axis=1)
            levels = self._levels(whole, f_all * sc[:, None, :, None] / sc[:, None, None, :],
                                  xp_all * sc[:, None, :], h1_all * sc[:, None, :])
        for b in range(nb):
            base = _Base()
            base.valid = valid[b]
            if not good[b]:
                base.level, base.segments = MAX_LEVEL, [None] * (2 ** MAX_LEVEL)
                bases.append(base)
                continue
            g = gi[b]
            if levels[g] < 0:   # attitude too lively for the model: the exact chain (level -1)
                base.level, base.segments = -1, [None] * (2 ** MAX_LEVEL)
                bases.append(base)
                continue
            base.level = int(levels[g])
            base.segments = self._segments(ks[b], base.level, ok[b], valid[b], origin[b], f_all[g], xp_all[g],
                                           h1_all[g], h2_all[g], c_all[g], an_all[g], jinv[g], kk[g])
            bases.append(base)
        return bases

    @staticmethod
    def _levels(whole, f, x_p, h1):
        """Per base (axis 0): the coarsest level whose quadratic time interpolation meets
        TIME_TOLERANCE_M (f, x_p, h1 in metres, scaled from the CRS's units); MAX_LEVEL where
        a node or validity sample is invalid (``whole`` False: to serve as much as possible);
        -1 where even MAX_LEVEL would miss it (those bases go to the exact chain)."""
        nb = f.shape[0]
        out = np.full(nb, MAX_LEVEL)
        todo = whole.copy()
        fnorm = np.abs(f).sum(axis=3).max(axis=(1, 2))
        for level in range(MAX_LEVEL):
            if not todo.any():
                break
            n = 2 ** level
            span = _FINE // n
            i0 = np.arange(n) * span
            q = span // 4
            err = np.zeros(nb)
            for w, off in ((0.25, q), (0.75, 3 * q)):
                for vals, scale in ((f, REFERENCE_RANGE_M), (x_p, fnorm), (h1, 1.0)):
                    v0, vh, v1, vq = vals[:, i0], vals[:, i0 + span // 2], vals[:, i0 + span], vals[:, i0 + off]
                    if vals is h1:   # h1 is interpolated linearly
                        approx = v0 + w * (v1 - v0)
                    else:
                        c0, c1, c2 = _quadratic(v0, vh, v1)
                        approx = c0 + w * c1 + w * w * c2
                    dev = np.abs(approx - vq)
                    dev = dev.sum(axis=-1).max(axis=-1) if dev.ndim == 4 else dev.max(axis=-1)
                    err += dev.max(axis=1) * scale
            meets = todo & (err <= TIME_TOLERANCE_M)
            out[meets] = level
            todo &= ~meets
        # the finest level has no quarter nodes to check: its error is about 1/8 of the level
        # above's (cubic convergence); where even that misses the tolerance, the exact chain
        if todo.any():
            out[todo & (err / 8.0 > TIME_TOLERANCE_M)] = -1
        return out

    def _segments(self, kb, level, ok, valid, origin, f, x_p, h1, h2, c_o, a_n, jinv, kk):
        """The 2^level _Segment of base ``kb`` (None where a node or validity sample is invalid),
        from the fine-node values of one base (see the module docstring for the symbols)."""
        n = 2 ** level
        span = _FINE // n
        vspan = _N_VALID // n
        gdiag = (jinv * jinv).sum(axis=0)             # |Jinv e_j|^2: metres^2 per CRS unit^2
        ssym = _sym_coefficients(0.5 * kk)            # S = K(p', p') / 2: one per base
        out = []
        for j in range(n):
            a, m, e = j * span, j * span + span // 2, (j + 1) * span
            if not (ok[a:e + 1].all() and valid[j * vspan:(j + 1) * vspan + 1].all()):
                out.append(None)
                continue
            f0, f1, f2 = _quadratic(f[a], f[m], f[e])
            p0, p1, p2 = _quadratic(x_p[a], x_p[m], x_p[e])
            fm = f[m]
            # T = F K(p', p') / 2 - K(p', F p'), as coefficients on the products of p'
            t3 = 0.5 * np.einsum("im,mjk->ijk", fm, kk) - np.einsum("ijm,mk->ijk", kk, fm)
            # K(p', v) for the small vectors left out of T, moved onto d (p' = d + x_P)
            lin = lambda v: np.einsum("ijk,k->ij", kk, v)   # noqa: E731
            f0 = f0 + lin(fm @ p0 - 0.5 * (h1[a] + h1[e]))
            f1 = f1 + lin(fm @ p1)
            # Y = W D with D = [d, w d, w^2 d, products of p', 1, w]:
            #   L1 = F(w) d + T + h1(w),  L2 = F(w) d + d - S - h2,  L3 = d + S - h2
            tsym = _sym_coefficients(t3)
            w = np.zeros((10, 17))
            for r in (0, 3):
                w[r:r + 3, 0:3], w[r:r + 3, 3:6], w[r:r + 3, 6:9] = f0, f1, f2
            w[3:6, 0:3] += np.eye(3)
            w[6:9, 0:3] = np.eye(3)
            w[0:3, 9:15], w[3:6, 9:15], w[6:9, 9:15] = tsym, -ssym, ssym
            w[0:3, 15], w[0:3, 16] = h1[a], h1[e] - h1[a]
            w[3:6, 15] = w[6:9, 15] = -h2[m]
            # the along-track residual v_x = c_o(w) . L3, its range change is not along it
            c0, c1, c2 = _quadratic(c_o[a], c_o[m], c_o[e])
            w[9, 0:3], w[9, 3:6], w[9, 6:9] = c0, c1, c2
            w[9, 9:15] = c_o[m] @ ssym
            w[9, 15], w[9, 16] = -c0 @ h2[m], -c1 @ h2[m]
            seg = _Segment()
            seg.t_a = kb * BASE_S + j * (BASE_S / n)
            seg.inv_h = n / BASE_S
            seg.origin = origin
            seg.x_p = (p0.astype(_F32), p1.astype(_F32), p2.astype(_F32))
            seg.w = w.astype(_F32)
            seg.g = gdiag.astype(_F32)
            seg.a_n = a_n[m].astype(_F32)
            out.append(seg)
        return out

    # -- applying -----------------------------------------------------------------------
    def runs(self, t):
        """Split the sorted finite times ``t`` (GPS week seconds, prepared) into runs:
        ([(segment, start, stop)] of servable segments, at most RUN long, and
        [(start, stop)] of the others)."""
        if not t.size:
            return [], []
        k0 = int(np.floor(t[0] * (1.0 / BASE_S)))
        k1 = int(np.floor(t[-1] * (1.0 / BASE_S)))
        bounds, segs = [], []
        for b in range(k0, k1 + 1):
            base = self._bases.get(b)
            if base is None:
                bounds.append(b * BASE_S)
                segs.append(None)
                continue
            n = len(base.segments)
            for j, s in enumerate(base.segments):
                bounds.append(b * BASE_S + j * (BASE_S / n))
                segs.append(s)
        # boundaries by comparison with the times (deterministic per point); a point that
        # the floor of t / BASE_S puts in an unbuilt neighbour falls to the exact chain
        idx = [int(i) for i in np.searchsorted(t, np.asarray(bounds), side="left")]
        idx.append(t.size)
        idx[0] = 0
        served, other = [], []
        for s, a, e in zip(segs, idx[:-1], idx[1:]):
            if e <= a:
                continue
            if s is None:
                other.append((a, e))
            else:
                for a2 in range(a, e, RUN):
                    served.append((s, a2, min(e, a2 + RUN)))
        return served, other

    def valid(self, t):
        """Validity of the finite times ``t`` (prepared): the trajectory's samples, and the
        trajectory itself asked for points between a valid and an invalid sample."""
        kb = np.floor(t * (1.0 / BASE_S)).astype(np.int64)
        out = np.zeros(t.shape, dtype=bool)
        for b in np.unique(kb):
            sel = np.flatnonzero(kb == b)
            base = self._bases[int(b)]
            iv = np.clip(np.floor((t[sel] - b * BASE_S) * (1.0 / VALID_STEP_S)).astype(np.int64), 0, _N_VALID - 1)
            lo, hi = base.valid[iv], base.valid[iv + 1]
            v = lo & hi
            edge = lo != hi
            if edge.any():
                v[edge] = self._state(t[sel[edge]])[1]
            out[sel] = v
        return out


class _Workspace(threading.local):
    """Per-thread float32 buffers of RUN points (D's row 15 stays 1)."""

    def __init__(self):
        self.d = np.empty((17, RUN), _F32)
        self.d[15] = 1.0
        self.y = np.empty((10, RUN), _F32)
        self.p = np.empty((3, RUN), _F32)
        self.tmp = np.empty(RUN, _F32)
        self.kap = np.empty(RUN, _F32)
        self.i32 = np.empty(RUN, np.int32)
        self.f64 = np.empty(RUN)


_WS = _Workspace()
#: |shift| / scale below this: the integer steps are rounded in float32 (to 1e-3 of a step)
_F32_STEPS = 2.0 ** 13


class StepOverflow(Exception):
    """A shifted integer coordinate left int32: axis (0, 1, 2) and the integer it would be."""

    def __init__(self, axis, value):
        super().__init__(axis, value)
        self.axis, self.value = axis, value


def shift_run(seg, beta, kappa0, t, ints, scales, offsets, margin=None):
    """Shift the points of one run in place: ``t`` (m,) GPS week seconds, ``ints`` three int32
    arrays (views into the LAS record, or copies) of coordinates relative to ``offsets`` with
    ``scales`` (CRS units). m <= RUN. ``margin``: (3,) CRS units every coordinate can move
    without leaving int32 (None: each run is checked). Returns (sum of squared shift lengths,
    largest shift length (metres), (mins, maxs) of the shifted integers); StepOverflow when a
    coordinate would leave int32."""
    ws = _WS
    m = t.size
    tmp, kap, i32, f64 = ws.tmp[:m], ws.kap[:m], ws.i32[:m], ws.f64[:m]
    p, d, y = ws.p[:, :m], ws.d[:, :m], ws.y[:, :m]
    w = d[16]
    np.subtract(t, seg.t_a, out=f64)
    np.multiply(f64, seg.inv_h, out=w, casting="same_kind")
    for i in range(3):
        # p' = X s + off - O  =  (X - X_o) s + r,  X_o the integer step nearest O
        xo = min(max(round((float(seg.origin[i]) - float(offsets[i])) / float(scales[i])), -2 ** 31), 2 ** 31 - 1)
        r = xo * float(scales[i]) + float(offsets[i]) - float(seg.origin[i])
        np.subtract(ints[i], np.int32(xo), out=i32)
        np.multiply(i32, _F32(scales[i]), out=p[i], dtype=_F32)
        p[i] += _F32(r)
        # d = p' - x_P(w), then w d and w^2 d
        np.multiply(w, seg.x_p[2][i], out=tmp)
        tmp += seg.x_p[1][i]
        tmp *= w
        tmp += seg.x_p[0][i]
        np.subtract(p[i], tmp, out=d[i])
        np.multiply(d[i], w, out=d[3 + i])
        np.multiply(d[3 + i], w, out=d[6 + i])
    for k, (i, j) in enumerate(_PAIRS):
        np.multiply(p[i], p[j], out=d[9 + k])
    for a in range(0, m, _GEMM_COLUMNS):   # below OpenBLAS's threading threshold: no spinning helpers
        e = min(m, a + _GEMM_COLUMNS)
        np.matmul(seg.w, d[:, a:e], out=y[:, a:e])
    # kappa = kappa0 + beta / rho, rho^2 = |Jinv L3|^2 - v_x^2
    l3, vx = y[6:9], y[9]
    l3 *= l3
    np.multiply(l3[0], seg.g[0], out=kap)
    for i in (1, 2):
        l3[i] *= seg.g[i]
        kap += l3[i]
    np.multiply(vx, vx, out=tmp)
    kap -= tmp
    np.sqrt(kap, out=kap)
    np.divide(_F32(beta), kap, out=kap)
    kap += _F32(kappa0)
    # Delta = L1 + kappa (L2 - v_x a_n); its length
    delta = y[3:6]
    for i in range(3):
        np.multiply(vx, seg.a_n[i], out=tmp)
        delta[i] -= tmp
    delta *= kap
    delta += y[0:3]
    sq = y[6:9]
    # lengths with the CRS metric at the points' height, not the aircraft's (horizontal units
    # grow with (R + h) / R: 1.6e-4 per km)
    lift = (1.0 + float(d[2].mean()) * _PER_EARTH_RADIUS) ** 2
    gl = (_F32(seg.g[0] * lift), _F32(seg.g[1] * lift), seg.g[2])
    np.multiply(delta, delta, out=sq)
    np.multiply(sq[0], gl[0], out=kap)
    for i in (1, 2):
        sq[i] *= gl[i]
        kap += sq[i]
    big = float(np.sqrt(kap.max()))
    total = float(kap.sum(dtype=np.float64))
    # the integer steps, added to the record's integers
    per_unit = np.sqrt(seg.g.astype(float))              # metres per CRS unit, per axis
    f32_ok = big < _F32_STEPS * float(np.min(np.asarray(scales, dtype=float) * per_unit))
    check = margin is None or not big < 0.5 * float(np.min(np.asarray(margin, dtype=float) * per_unit))
    bounds = (np.empty(3, dtype=np.int64), np.empty(3, dtype=np.int64))
    for i in range(3):
        if f32_ok and not check:
            delta[i] *= _F32(1.0 / scales[i])
            np.rint(delta[i], out=i32, casting="unsafe")
        else:
            np.multiply(delta[i], 1.0 / scales[i], out=f64)
            np.rint(f64, out=f64)
            if check:
                v = ints[i] + f64          # float64: exact for these integers
                lo, hi = float(v.min()), float(v.max())
                if not (lo >= -2 ** 31 and hi <= 2 ** 31 - 1):
                    raise StepOverflow(i, lo if not lo >= -2 ** 31 else hi)
            i32[...] = f64
        np.add(ints[i], i32, out=i32)
        bounds[0][i], bounds[1][i] = i32.min(), i32.max()   # contiguous: cheap here
        ints[i][...] = i32
    return total, big, bounds
