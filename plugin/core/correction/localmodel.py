"""The correction's default method: the exact chain's model with the trajectory's rotations
interpolated between dense nodes and the CRS by a local model per cell of flight time
(the derivation and its error budget: docs/ARCHITECTURE.md, The local model)."""

import threading
from dataclasses import dataclass

import numpy as np

from ..geo.ellipsoid import ecef_to_geodetic
from ..geo.rotations import r_enu2e

#: seconds of flight per cell; cells are anchored at multiples of CELL_S, so a point's result
#: depends only on its own time and coordinates
CELL_S = 0.25
#: error allowed per point for interpolating the rotations between nodes, metres
NODE_TOLERANCE_M = 1e-6
#: the farthest a point is taken to be from the aircraft when choosing the node spacing, metres
RANGE_M = 3000.0
#: node spacing CELL_S / 2**level, level in [MIN_LEVEL, MAX_LEVEL] (0.98 ms .. 15 us)
MIN_LEVEL, MAX_LEVEL = 8, 14
#: the attitude is sampled every CELL_S / _N_SAMPLES to bound its second derivative
_N_SAMPLES = 256
#: step of the finite differences giving the CRS's Jacobian and curvature, metres
STENCIL_M = 100.0
#: points farther than this from the aircraft go to the exact chain, metres
MAX_DISTANCE_M = 6000.0
#: node tables of this many cells are kept for the block pass (a block spans two to four cells)
TABLES_KEPT = 8
#: points computed in one pass (the temporaries stay in the caches)
PIECE = 16384
#: columns per matrix product: under OpenBLAS's threading threshold, whose helper threads would
#: otherwise spin against the correction's own
_GEMM_COLUMNS = 1536
_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def kinematics_of(interpolate):
    """t -> (pos_ecef (n, 3), attitude (n, 3) roll, pitch, heading, covered (n,)): the
    trajectory's own ``kinematics`` when it has one (no latitude/longitude per point), else
    built from ``interpolate``'s state."""
    own = getattr(interpolate, "kinematics", None)
    if own is None:   # a Trajectory's bound interpolate
        own = getattr(getattr(interpolate, "__self__", None), "kinematics", None)
    if own is not None:
        return own

    def kinematics(t):
        st = interpolate(np.asarray(t, dtype=float))
        pos = np.asarray(st.pos_ecef, dtype=float).reshape(-1, 3)
        att = np.column_stack([np.asarray(getattr(st, a), dtype=float).ravel() for a in ("roll", "pitch", "heading")])
        ok = np.isfinite(pos).all(axis=1) & np.isfinite(att).all(axis=1)
        valid = getattr(st, "valid", None)
        if valid is not None:
            ok &= np.asarray(valid, dtype=bool).reshape(-1)
        return pos, att, ok

    return kinematics


@dataclass
class Change:
    """One (a priori -> new) change: the sensor models and the new georeferencing's trajectory
    correction (a :class:`~.geo.trajectory_correction.TrajectoryCorrection` or None) in frame L
    of ``frame`` (a LocalFrame; None: the local east-north-up at the aircraft)."""

    apriori: object
    new: object
    correction: object = None
    frame: object = None

    def __post_init__(self):
        r_o = self.apriori.r_scanner_to_body()
        r_n = self.new.r_scanner_to_body()
        self.r_o, self.r_n = r_o, r_n
        self.m = r_o.T @ r_n                              # new scanner -> old scanner
        self.so = r_o.T @ self.apriori.lever_arm          # old lever arm, old scanner frame
        self.sn = r_o.T @ self.new.lever_arm              # new lever arm, old scanner frame
        self.alpha = (1.0 + self.new.range_scale) / (1.0 + self.apriori.range_scale)
        self.beta = self.new.range_bias - self.alpha * self.apriori.range_bias
        dth = self.new.scan_angle_bias - self.apriori.scan_angle_bias
        self.cos_dth, self.sin_dth = float(np.cos(dth)), float(np.sin(dth))
        c = self.correction
        if c is not None and c.is_zero:
            c = self.correction = None
        self.moves_attitude = c is not None and bool(c.attitude.any())
        self.moves_position = c is not None and bool(c.position.any())
        # how far the change moves a point RANGE_M away (for the node spacing)
        rx = np.array([[1.0, 0.0, 0.0], [0.0, self.cos_dth, self.sin_dth], [0.0, -self.sin_dth, self.cos_dth]])
        turn = np.linalg.norm(r_n @ rx @ r_o.T - np.eye(3), 2)
        if c is not None:
            turn += float(np.abs(c.attitude).sum(axis=1).max())
        self.lever_m = (RANGE_M * (turn + abs(self.alpha - 1.0)) + abs(self.beta)
                        + float(np.linalg.norm(self.new.lever_arm - self.apriori.lever_arm)))


@dataclass
class Cell:
    """The local models of one cell of flight time (see the module docstring)."""

    t0: float              # start, GPS week seconds
    inv_h: float           # 1 / node spacing
    x0: np.ndarray         # aircraft at the cell's centre, ECEF
    lat0: float
    lon0: float
    grad: np.ndarray       # (2, 3) d lat / d ECEF, d lon / d ECEF at x0
    origin: np.ndarray     # (3,) CRS coordinates of x0
    w1: np.ndarray         # (3, 10) p - x0 from [1, d, d d]
    w2: np.ndarray         # (3, 18) the CRS shift from [D, d D, D D]


class LocalModel:
    """The shift of one :class:`Change` along one trajectory in one CRS, evaluated point by
    point from the cells' models (built when first needed and kept, under a lock: blocks may be
    computed on several threads)."""

    def __init__(self, interpolate, crs, change, kernel="numpy"):
        self.kinematics = kinematics_of(interpolate)
        self.crs, self.change = crs, change
        self._compiled = self._block = self._node_table = None
        if kernel == "numba":
            from ..compiled.kernel import shift_points

            self._compiled, self._block, self._node_table = shift_points()
        self._cells = {}
        self._lock = threading.Lock()
        self._tables = {}   # cell number -> its whole node table for the block pass (the last few)
        self.levels = {}   # node level -> number of cells built at it (-1: no model, exact chain)

    # -- cells -----------------------------------------------------------------------
    def prepare(self, t):
        """Build the cells holding the finite times ``t`` (GPS week seconds)."""
        t = np.asarray(t, dtype=float)
        if t.size:      # most calls: every cell from the first to the last time is built already
            lo, hi = float(t.min()), float(t.max())
            if np.isfinite(lo) and np.isfinite(hi):
                k0, k1 = int(np.floor(lo * (1.0 / CELL_S))), int(np.floor(hi * (1.0 / CELL_S)))
                if k1 - k0 < 64 and all(k in self._cells for k in range(k0, k1 + 1)):
                    return
        t = t[np.isfinite(t)]
        if not t.size:
            return
        k = np.floor(t * (1.0 / CELL_S)).astype(np.int64)
        lo = int(k.min())
        used = np.flatnonzero(np.bincount(k - lo)) + lo
        with self._lock:
            missing = np.array([b for b in used.tolist() if b not in self._cells], dtype=np.int64)
            if missing.size:
                for b, cell in zip(missing.tolist(), self._build(missing)):
                    self._cells[b] = cell
                    lvl = -1 if cell is None else int(round(np.log2(cell.inv_h * CELL_S)))
                    self.levels[lvl] = self.levels.get(lvl, 0) + 1

    def _build(self, ks):
        n = ks.size
        tc = (ks + 0.5) * CELL_S
        x0, _att, ok = self.kinematics(tc)
        out = [None] * n
        good = np.flatnonzero(ok)
        if not good.size:
            return out
        x0 = x0[good]
        lat0, lon0, h0 = ecef_to_geodetic(x0)
        step = 1.0
        grad = np.empty((good.size, 2, 3))
        for i in range(3):
            e = np.zeros(3)
            e[i] = step
            la_p, lo_p, _ = ecef_to_geodetic(x0 + e)
            la_m, lo_m, _ = ecef_to_geodetic(x0 - e)
            grad[:, 0, i] = (la_p - la_m) / (2.0 * step)
            grad[:, 1, i] = _wrap(lo_p - lo_m) / (2.0 * step)
        e0, n0, z0 = self.crs.from_geodetic(lat0, lon0, h0)     # z in the CRS's vertical unit and datum
        origin = np.column_stack([e0, n0, z0])
        phi0, jinv, hess = self._jacobians(origin)
        jc = _inv3(jinv)
        levels = self._levels(ks[good])
        for g, b in enumerate(good):
            w1 = np.empty((3, 10))
            w1[:, 0] = phi0[g] - x0[g]
            w1[:, 1:4] = jinv[g]
            for m, (j, k) in enumerate(_PAIRS):
                w1[:, 4 + m] = 0.5 * hess[g][:, j, j] if j == k else hess[g][:, j, k]
            w2 = np.empty((3, 18))
            w2[:, 0:3] = jc[g]
            for j in range(3):   # d Jc / d x_j = -Jc (d Jinv / d x_j) Jc (einsum: no BLAS threads)
                w2[:, 3 + 3 * j:6 + 3 * j] = -np.einsum("ia,ab,bm->im", jc[g], hess[g][:, :, j], jc[g])
            # second order: -1/2 Jc H(Jc D, Jc D)
            t3 = -0.5 * np.einsum("ia,abc,bm,cn->imn", jc[g], hess[g], jc[g], jc[g])
            for m, (j, k) in enumerate(_PAIRS):
                w2[:, 12 + m] = t3[:, j, j] if j == k else t3[:, j, k] + t3[:, k, j]
            if levels[g] < 0:
                continue
            out[b] = Cell(t0=float(ks[b] * CELL_S), inv_h=float(2 ** levels[g] / CELL_S), x0=x0[g],
                          lat0=float(lat0[g]), lon0=float(lon0[g]), grad=grad[g], origin=origin[g], w1=w1, w2=w2)
        return out

    def _jacobians(self, origin):
        """Phi(O) (n, 3), Jinv (n, 3, 3) and the second derivatives H (n, 3, 3, 3) of the CRS ->
        ECEF map Phi at the CRS points ``origin``, by central differences."""
        n = origin.shape[0]
        step = np.array([STENCIL_M / self.crs.unit_m] * 2 + [STENCIL_M / getattr(self.crs, "vertical_unit_m", 1.0)])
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
        offs = np.array(offs)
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
            pp, pm, mp, mm = (phi[:, 7 + 4 * m + i] for i in range(4))
            v = (pp - pm - mp + mm) / (4.0 * step[j] * step[k])
            hess[:, :, j, k] = v
            hess[:, :, k, j] = v
        return c, jinv, hess

    def _levels(self, ks):
        """Per cell the node level meeting NODE_TOLERANCE_M: linear interpolation of a rotation
        errs by h^2 / 8 |R''| (the attitude's second derivative and rate squared, from samples of
        the trajectory), which moves a point by that times the change's lever (the errors of the
        inversion and the georeferencing cancel but for the change) plus h^2 w^2 / 4 RANGE_M
        (the interpolated matrix is not quite orthogonal). -1 where the samples are not all
        covered: the exact chain."""
        dt = CELL_S / _N_SAMPLES
        ts = (ks[:, None] * CELL_S + np.arange(-1, _N_SAMPLES + 2)[None] * dt).ravel()
        _pos, att, ok = self.kinematics(ts)
        ok = ok.reshape(ks.size, -1).all(axis=1)
        att = att.reshape(ks.size, -1, 3)
        if self.change.correction is not None and self.change.moves_attitude:
            att = att + self.change.correction.at(ts)[1].reshape(ks.size, -1, 3)
        second = np.abs(att[:, 2:] - 2.0 * att[:, 1:-1] + att[:, :-2]).sum(axis=2).max(axis=1) / dt ** 2
        rate = np.abs(np.diff(att, axis=1)).sum(axis=2).max(axis=1) / dt
        curv = 2.0 * second + rate ** 2          # bound of |R''| with a margin for the sampling
        per_h2 = curv / 8.0 * self.change.lever_m + rate ** 2 / 4.0 * RANGE_M
        ok &= np.isfinite(per_h2)
        with np.errstate(divide="ignore"):
            h = np.sqrt(NODE_TOLERANCE_M / np.maximum(np.where(ok, per_h2, 1.0), 1e-300))
        level = np.ceil(np.log2(CELL_S / np.clip(h, CELL_S / 2.0 ** 62, CELL_S))).astype(np.int64)
        level = np.clip(level, MIN_LEVEL, None)
        return np.where(ok & (level <= MAX_LEVEL), level, -1)

    # -- applying --------------------------------------------------------------------
    def cell(self, k):
        return self._cells.get(int(k))

    def nodes(self, cell, jn, piece=0):
        """The node table of nodes j0..j1 of ``cell``: (values (m, n), differences to the next
        (m, n - 1), covered (n,)); rows: Q_o (R_b^e R_o, 9), Q_n (9, only with an attitude
        correction), L (3: R_b^e' l_n + the position correction), X - x0 (3). The trajectory
        correction is the linear ``piece`` between its knots (extended over the nodes: no kink
        between two nodes)."""
        ch = self.change
        tn = _node_times(cell, jn)
        pos, att, ok = self.kinematics(tn)
        rel = np.where(ok, np.asarray(pos, dtype=float).T - cell.x0[:, None], 0.0)   # (3, n)
        att = np.where(ok, np.asarray(att, dtype=float).T, 0.0)
        g = cell.grad
        lat = cell.lat0 + g[0, 0] * rel[0] + g[0, 1] * rel[1] + g[0, 2] * rel[2]
        lon = cell.lon0 + g[1, 0] * rel[0] + g[1, 1] * rel[1] + g[1, 2] * rel[2]
        r_ne = _r_ne(lat, lon)
        r_eb = _product(r_ne, _r_bn(att[0], att[1], att[2]))
        rows = [_product(r_eb, ch.r_o)]
        dx = None
        if ch.correction is not None:
            dpos, datt = _linear_piece(ch.correction, piece, tn)
            if ch.moves_position:
                if ch.frame is not None:
                    dx = (dpos @ ch.frame.r_l2e.T).T
                else:
                    dx = np.einsum("nij,nj->in", r_enu2e(lat, lon), dpos)
            if ch.moves_attitude:
                att2 = att + datt.T
                r_eb2 = _product(r_ne, _r_bn(att2[0], att2[1], att2[2]))
                rows.append(_product(r_eb2, ch.r_n))
                lc = _product(r_eb2, ch.new.lever_arm.reshape(3, 1))
                rows.append(lc if dx is None else lc + dx)
        if not ch.moves_attitude:
            rows.append(np.zeros((3, tn.size)) if dx is None else dx)
        rows.append(rel)
        return np.ascontiguousarray(np.vstack(rows)), ok

    def node_pairs(self, cell, j, piece=0):
        """For the points of nodes ``j`` (sorted): (their column in the tables, the tables of their
        first nodes (m, k) and the differences to their second (m, k), both nodes covered (k,)).
        All nodes from the first to the last point's where points are dense, only the points'
        own where they are sparse (at most two nodes per point: never dearer than the exact chain)."""
        j0, j1 = int(j[0]), int(j[-1]) + 1
        if j1 - j0 + 1 <= 2 * j.size:
            table, ok = self.nodes(cell, np.arange(j0, j1 + 1), piece)
            return j - j0, table[:, :-1], np.diff(table, axis=1), ok[:-1] & ok[1:]
        uj = np.unique(j)
        table, ok = self.nodes(cell, np.concatenate([uj, uj + 1]), piece)
        k = uj.size
        return (np.searchsorted(uj, j), table[:, :k], table[:, k:] - table[:, :k], ok[:k] & ok[k:])

    def apply_block(self, t, xyz, scales, offsets):
        """The compiled whole-block pass: the points at GPS week seconds ``t`` (any order), their
        record's X, Y, Z (int32 views, shifted in place where served). (served (n,) bool, sum of
        squared shifts, largest squared shift, integer mins (3,), maxs (3,) of the served), or
        None where it does not apply (no numba, a correction with knots, points sparser than the
        nodes): then :meth:`apply`."""
        ch = self.change
        if self._block is None or (ch.correction is not None and ch.correction.knots.size > 1):
            return None
        scan = self._block.cells(t)     # one compiled pass: the cells' points
        if scan is None:
            return None
        k0, counts = scan
        nk = counts.size
        cell_ok = np.zeros(nk, dtype=bool)
        t0, inv_h = np.zeros(nk), np.ones(nk)
        start, count = np.zeros(nk, dtype=np.int64), np.zeros(nk, dtype=np.int64)
        base, w1, w2 = np.zeros((nk, 3)), np.zeros((nk, 3, 10)), np.zeros((nk, 3, 18))
        tables, diffs, oks = [], [], []
        at = 0
        for c in range(nk):
            cell = self.cell(k0 + c)
            if cell is None or not counts[c]:
                continue
            nn = int(round(cell.inv_h * CELL_S))
            if 2 * counts[c] < nn:
                return None
            table, diff, ok = self._block_table(k0 + c, cell, nn)
            tables.append(table)
            diffs.append(diff)
            oks.append(ok)
            cell_ok[c], t0[c], inv_h[c], start[c], count[c] = True, cell.t0, cell.inv_h, at, nn
            base[c], w1[c], w2[c] = np.asarray(offsets, dtype=float) - cell.origin, cell.w1, cell.w2
            at += nn
        if not tables:
            return None
        served = np.zeros(t.size, dtype=bool)
        out = np.array([0.0, 0.0, np.inf, np.inf, np.inf, -np.inf, -np.inf, -np.inf])
        self._block(t, xyz[0], xyz[1], xyz[2], k0, cell_ok, t0, inv_h, start, count, base, w1, w2,
                    np.ascontiguousarray(np.vstack(tables)), np.ascontiguousarray(np.vstack(diffs)),
                    np.concatenate(oks), np.asarray(scales, dtype=float), ch.so, ch.sn, ch.m, ch.alpha, ch.beta,
                    ch.cos_dth, ch.sin_dth, ch.moves_attitude, MAX_DISTANCE_M ** 2, served, out)
        return served, out[0], out[1], out[2:5], out[5:8]

    def _block_table(self, k, cell, nn):
        """Cell k's nodes for the block pass, node-major (values, differences to the next, both
        covered), kept for the last TABLES_KEPT cells: a cell cut by blocks is built once."""
        with self._lock:
            got = self._tables.get(k)
        if got is not None:
            return got
        if self._node_table is not None and self.change.correction is None:   # compiled: the same values
            pos, att, ok = self.kinematics(_node_times(cell, np.arange(nn + 1)))
            got = self._node_table(pos, att, ok, cell.x0, cell.lat0, cell.lon0, cell.grad, self.change.r_o)
        else:
            table, ok = self.nodes(cell, np.arange(nn + 1))
            got = (np.ascontiguousarray(table[:, :-1].T), np.ascontiguousarray(np.diff(table, axis=1).T),
                   ok[:-1] & ok[1:])
        with self._lock:
            self._tables[k] = got
            while len(self._tables) > TABLES_KEPT:
                self._tables.pop(next(iter(self._tables)))
        return got

    def apply(self, t, ints, scales, offsets):
        """Shift the points (sorted finite GPS week seconds ``t``, three int64 arrays ``ints`` of
        coordinates relative to ``offsets`` with ``scales``) in place where the model serves them.
        Returns (served mask, squared shift lengths of the served points)."""
        n = t.size
        served = np.zeros(n, dtype=bool)
        sq = np.zeros(n)
        if not n:
            return served, sq
        ks = np.floor(t * (1.0 / CELL_S)).astype(np.int64)
        cuts = np.flatnonzero(np.diff(ks)) + 1
        if self.change.correction is not None and self.change.correction.knots.size > 1:
            pieces = np.searchsorted(self.change.correction.knots, t, side="right")
            cuts = np.union1d(cuts, np.flatnonzero(np.diff(pieces)) + 1)
        else:
            pieces = np.zeros(n, dtype=np.int64)
        starts = np.concatenate([[0], cuts]).astype(np.int64)
        stops = np.concatenate([cuts, [n]]).astype(np.int64)
        for a, e in zip(starts.tolist(), stops.tolist()):
            cell = self.cell(ks[a])
            if cell is None:
                continue
            u = (t[a:e] - cell.t0) * cell.inv_h
            j = np.floor(u).astype(np.int64)
            col, table, diff, ok = self.node_pairs(cell, j, int(pieces[a]))
            if self._compiled is not None:
                ch = self.change
                self._compiled(col, u - j, np.ascontiguousarray(table.T), np.ascontiguousarray(diff.T), ok, ints[0], ints[1], ints[2], np.arange(a, e),
                               np.asarray(offsets, dtype=float) - cell.origin, np.asarray(scales, dtype=float),
                               cell.w1[None], cell.w2[None], ch.so, ch.sn, ch.m, ch.alpha, ch.beta, ch.cos_dth, ch.sin_dth,
                               ch.moves_attitude, MAX_DISTANCE_M ** 2, served, sq)
                continue
            for p in range(a, e, PIECE):
                q = min(e, p + PIECE)
                jj = col[p - a:q - a]
                good = ok[jj]
                w = u[p - a:q - a] - j[p - a:q - a]
                s = slice(p, q)
                if not good.all():
                    idx = np.flatnonzero(good)
                    if not idx.size:
                        continue
                    jj, w = jj[idx], w[idx]
                    rows = idx + p
                else:
                    rows = s
                v = np.take(table, jj, axis=1)
                v += w * np.take(diff, jj, axis=1)
                d = []
                for i in range(3):
                    di = ints[i][rows].astype(float)
                    di *= scales[i]
                    di += offsets[i] - cell.origin[i]
                    d.append(di)
                steps, sq_p, far = _shift(v, d, cell, self.change, scales)
                if far.any():
                    keep = ~far
                    rows = (np.arange(p, q) if isinstance(rows, slice) else rows)[keep]
                    steps, sq_p = steps[:, keep], sq_p[keep]
                for i in range(3):
                    ints[i][rows] += steps[i]
                served[rows] = True
                sq[rows] = sq_p
        return served, sq


def _node_times(cell, jn):
    """GPS week seconds of ``cell``'s nodes ``jn``."""
    return cell.t0 + np.asarray(jn) / cell.inv_h


def _r_ne(lat, lon):
    """R_n^e as (9, n) rows (row-major), docs/CONVENTIONS.md."""
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    return np.stack([-sl * co, -so, -cl * co, -sl * so, co, -cl * so, cl, np.zeros_like(lat), -sl])


def _r_bn(roll, pitch, heading):
    """R_b^n = R_z(heading) R_y(pitch) R_x(roll) as (9, n) rows (row-major)."""
    sr, cr, sp, cp, sh, ch = np.sin(roll), np.cos(roll), np.sin(pitch), np.cos(pitch), np.sin(heading), np.cos(heading)
    return np.stack([ch * cp, ch * sp * sr - sh * cr, sh * sr + ch * sp * cr,
                     sh * cp, ch * cr + sh * sp * sr, sh * sp * cr - ch * sr,
                     -sp, cp * sr, cp * cr])


def _product(a, b):
    """a @ b for a (9, n) rows of 3 x 3 matrices and b (9, n) rows, a (3, 3) constant or a (3, 1)
    constant vector; (9, n) or (3, n) rows."""
    if b.shape == (3, 3):
        return np.stack([a[3 * i] * b[0, j] + a[3 * i + 1] * b[1, j] + a[3 * i + 2] * b[2, j]
                         for i in range(3) for j in range(3)])
    if b.shape == (3, 1):
        return np.stack([a[3 * i] * b[0, 0] + a[3 * i + 1] * b[1, 0] + a[3 * i + 2] * b[2, 0] for i in range(3)])
    return np.stack([a[3 * i] * b[j] + a[3 * i + 1] * b[3 + j] + a[3 * i + 2] * b[6 + j]
                     for i in range(3) for j in range(3)])


def _linear_piece(corr, piece, t):
    """(dpos, datt) at times ``t`` of the trajectory correction's linear piece ``piece`` (0: before
    the first knot, K: after the last, else between knots piece - 1 and piece), extended."""
    k = corr.knots.size
    if k == 1 or piece <= 0 or piece >= k:
        i = 0 if piece <= 0 else k - 1
        return (np.broadcast_to(corr.position[i], (t.size, 3)).copy(),
                np.broadcast_to(corr.attitude[i], (t.size, 3)).copy())
    t_a, t_b = corr.knots[piece - 1], corr.knots[piece]
    w = ((t - t_a) / (t_b - t_a))[:, None]
    return (corr.position[piece - 1] + w * (corr.position[piece] - corr.position[piece - 1]),
            corr.attitude[piece - 1] + w * (corr.attitude[piece] - corr.attitude[piece - 1]))


def _inv3(m):
    """Inverses of (n, 3, 3) matrices by cofactors (no LAPACK: its first call costs a tenth of a
    second)."""
    a, b, c = m[:, 0, 0], m[:, 0, 1], m[:, 0, 2]
    d, e, f = m[:, 1, 0], m[:, 1, 1], m[:, 1, 2]
    g, h, i = m[:, 2, 0], m[:, 2, 1], m[:, 2, 2]
    co = np.stack([np.stack([e * i - f * h, c * h - b * i, b * f - c * e], axis=-1),
                   np.stack([f * g - d * i, a * i - c * g, c * d - a * f], axis=-1),
                   np.stack([d * h - e * g, b * g - a * h, a * e - b * d], axis=-1)], axis=-2)
    det = a * co[:, 0, 0] + b * co[:, 1, 0] + c * co[:, 2, 0]
    return co / det[:, None, None]


def _matmul(w, d):
    """w @ d in pieces of _GEMM_COLUMNS columns."""
    out = np.empty((w.shape[0], d.shape[1]))
    for a in range(0, d.shape[1], _GEMM_COLUMNS):
        np.matmul(w, d[:, a:a + _GEMM_COLUMNS], out=out[:, a:a + _GEMM_COLUMNS])
    return out


def _wrap(a):
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _shift(v, d, cell, ch, scales):
    """The per-point chain (numpy): (integer steps (3, n) int64, squared shift lengths (n,),
    points too far from the cell's origin (n,) bool) from the interpolated node rows ``v`` and
    the points' CRS offsets ``d`` from the origin."""
    d0, d1, d2 = d
    dd = np.stack([np.ones_like(d0), d0, d1, d2, d0 * d0, d1 * d1, d2 * d2, d0 * d1, d0 * d2, d1 * d2])
    r = _matmul(cell.w1, dd)
    r -= v[-3:]                                    # p - X
    far = r[0] * r[0] + r[1] * r[1] + r[2] * r[2] > MAX_DISTANCE_M ** 2
    q = v[0:9]
    s = [q[a] * r[0] + q[3 + a] * r[1] + q[6 + a] * r[2] - ch.so[a] for a in range(3)]
    rho = np.sqrt(s[1] * s[1] + s[2] * s[2])
    k = ch.alpha + ch.beta / rho if ch.beta != 0.0 else ch.alpha
    c, sn = ch.cos_dth, ch.sin_dth
    s1 = k * (c * s[1] + sn * s[2])
    s2 = k * (c * s[2] - sn * s[1])
    s0 = s[0]
    if ch.moves_attitude:
        qn, lc = v[9:18], v[18:21]
        bx, by, bz = s0, s1, s2
    else:
        qn, lc = q, v[9:12]
        m, sn_ = ch.m, ch.sn
        bx = m[0, 0] * s0 + m[0, 1] * s1 + m[0, 2] * s2 + sn_[0]
        by = m[1, 0] * s0 + m[1, 1] * s1 + m[1, 2] * s2 + sn_[1]
        bz = m[2, 0] * s0 + m[2, 1] * s1 + m[2, 2] * s2 + sn_[2]
    delta = np.empty((18, d0.size))
    for i in range(3):
        di = qn[3 * i] * bx + qn[3 * i + 1] * by + qn[3 * i + 2] * bz
        di += lc[i]
        di -= r[i]
        delta[i] = di
    sq = delta[0] * delta[0] + delta[1] * delta[1] + delta[2] * delta[2]
    for j, dj in enumerate(d):
        np.multiply(delta[0:3], dj, out=delta[3 + 3 * j:6 + 3 * j])
    for m_, (a, b) in enumerate(_PAIRS):
        np.multiply(delta[a], delta[b], out=delta[12 + m_])
    shift = _matmul(cell.w2, delta)
    steps = np.empty((3, d0.size), dtype=np.int64)
    for i in range(3):
        steps[i] = np.rint(shift[i] * (1.0 / scales[i]))
    return steps, sq, far
