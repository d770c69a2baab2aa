"""Region growing of planar segments in one strip (seed section 3.3)."""

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ..arrays import unique_inverse
from ..progress import threaded
from .model import (
    _PAIRS,
    _combine,
    _f_crit,
    _quad,
    _scatter,
    _scatter_columns,
    orient,
    plane_basis,
    sigma_d2,
    smallest_eigvec,
    sym_eigvals,
)


#: points per block of the neighbour query and of the growth test (bounded temporaries: the
#: test's come to about 250 bytes a point)
NB_BLOCK = 131072
TEST_BLOCK = 65536
#: frontier points whose neighbours are gathered at once in the growth (bounds its temporaries:
#: a frontier of a million points has some fifteen million neighbours)
FRONTIER_SLICE = 65536
#: which finds each point's neighbours: "auto" (the compiled grid search where
#: ``compiled.kernel.neighbours`` takes it for the strip's points, else scipy's cKDTree),
#: "numpy" (cKDTree) or "numba"; the same neighbours, nearest first (ties of distance aside)
KNN_KERNEL = "auto"


# --- per-strip segmentation ------------------------------------------------------------------
class _Regions:
    """Growing regions: moments (count, mean, scatter) and the plane each defines."""

    def __init__(self, cnt, mu, m, sig2):
        self.cnt, self.mu, self.m = cnt.astype(float), mu.astype(float), m.astype(float)
        self.sig2 = np.broadcast_to(sig2, (cnt.size, 3)).astype(float)  # mean point variances (E, N, U)
        r = cnt.size
        self.n = np.zeros((r, 3))
        self.a = np.zeros((r, 3))
        self.b = np.zeros((r, 3))
        self.gi = np.zeros((r, 3))
        self.omega = np.zeros(r)
        self.lam_mid = np.zeros(r)
        self.refresh(np.arange(r))

    def refresh(self, idx):
        m = self.m[idx]
        lam = sym_eigvals(m)
        n = smallest_eigvec(m, lam[:, 0])
        a, b = plane_basis(n)
        gaa, gab, gbb = _quad(m, a, a), _quad(m, a, b), _quad(m, b, b)
        floor = 1e-6 * np.maximum(self.cnt[idx], 1.0)
        gaa, gbb = np.maximum(gaa, floor), np.maximum(gbb, floor)
        det = np.maximum(gaa * gbb - gab * gab, floor * floor)
        self.n[idx], self.a[idx], self.b[idx] = n, a, b
        self.gi[idx] = np.stack([gbb / det, -gab / det, gaa / det], axis=1)
        self.omega[idx] = lam[:, 0]
        self.lam_mid[idx] = lam[:, 1]

    def add(self, pts, r, sig2):
        """Sequential update with a batch of points (pts (n, 3), variances sig2) joining regions r."""
        R = self.cnt.size
        q = pts - self.mu[r]
        cnt = np.bincount(r, minlength=R).astype(float)
        if sig2.shape[0] > 1:
            ssum = np.stack([np.bincount(r, sig2[:, c], R) for c in range(3)], axis=1)
            nz = cnt > 0
            self.sig2[nz] = (self.sig2[nz] * self.cnt[nz, None] + ssum[nz]) / (self.cnt[nz] + cnt[nz])[:, None]
        s = np.stack([np.bincount(r, q[:, c], R) for c in range(3)], axis=1)
        qq = np.stack([np.bincount(r, q[:, i] * q[:, j], R) for i, j in _PAIRS], axis=1)
        idx = np.flatnonzero(cnt)
        mnew = self.cnt[idx] + cnt[idx]
        sb = s[idx]
        self.m[idx] += qq[idx] - np.stack([sb[:, i] * sb[:, j] for i, j in _PAIRS], axis=1) / mnew[:, None]
        self.mu[idx] += sb / mnew[:, None]
        self.cnt[idx] = mnew
        self.refresh(idx)

    def s0(self):
        return np.sqrt(self.omega / np.maximum(self.cnt - 3.0, 1.0))

    def width(self):
        return np.sqrt(12.0 * np.maximum(self.lam_mid, 0.0) / np.maximum(self.cnt, 1.0))

    def sigma_d(self):
        """sigma_D of each plane: n^T C_p n averaged over its points."""
        return np.sqrt(sigma_d2(self.n, self.sig2))


class _StripSegmenter:
    """Region growing on one strip's points (sorted spatially for cache locality)."""

    def __init__(self, xyz, sigma, params, progress, knn_workers=-1):
        self.p = params
        self.progress = progress
        self.knn_workers = knn_workers
        xyz = np.asarray(xyz, dtype=float)
        n = xyz.shape[0]
        self.n_in = n
        cell = np.floor((xyz[:, :2] - xyz[:, :2].min(0)) / 8.0).astype(np.int64)
        self.order = np.argsort(cell[:, 0] * (cell[:, 1].max() + 1) + cell[:, 1], kind="stable").astype(np.int32)
        self.origin = xyz.mean(axis=0)
        self.P = xyz[self.order] - self.origin
        # the point variances: one row of defaults, or each point's sigmas as given (float32 from
        # the reconstruction: half the memory of their squares), squared in float64 where used
        self.sig = None if sigma is None else np.asarray(sigma)[self.order]
        self.sig2_default = np.array([[params.default_sigma_xy_m ** 2, params.default_sigma_xy_m ** 2,
                                       params.default_sigma_z_m ** 2]])
        self.cos_thr = np.cos(np.radians(params.max_normal_angle_deg))

    def _sig2(self, j=slice(None)):
        """The variances (E, N, U) of the points ``j`` (float64), or the one row of defaults."""
        if self.sig is None:
            return self.sig2_default
        s = self.sig[j].astype(float)
        return s * s

    # -- 1. local fits ---------------------------------------------------------------------
    def _compiled_neighbours(self, k):
        """self.nb from the compiled grid search where the kernel serves (as KNN_KERNEL and the
        points decide; on the cores' threads for a lone strip): True; else False (cKDTree's)."""
        from ..compiled import kernel

        n = self.P.shape[0]
        search = kernel.neighbours(KNN_KERNEL, n)
        grid = None if search is None else search.index(self.P, k)
        if grid is None:
            return False
        starts = range(0, n, NB_BLOCK)

        def block(s):
            grid.query(s, min(s + NB_BLOCK, n), self.nb[s:s + NB_BLOCK])
            return s

        threads = 1 if self.knn_workers == 1 else max(1, min(os.cpu_count() or 1, len(starts)))
        pool = ThreadPoolExecutor(max_workers=threads)
        try:
            for done, _ in enumerate(pool.map(block, starts), 1):
                self.progress.update(0.3 * done / len(starts), "neighbours of the points")
                self.progress.check()
        finally:    # a cancel drops the blocks not yet started
            pool.shutdown(wait=True, cancel_futures=True)
        return True

    def local_fits(self):
        from scipy.spatial import cKDTree

        p, n = self.p, self.P.shape[0]
        k = int(min(p.knn, n))
        self.nb = np.empty((n, k), np.int32)
        if not self._compiled_neighbours(k):
            tree = cKDTree(self.P)
            for s in range(0, n, NB_BLOCK):     # in blocks: the int64 result of one query would be large
                self.nb[s:s + NB_BLOCK] = tree.query(self.P[s:s + NB_BLOCK], k=k, workers=self.knn_workers)[1]
                self.progress.update(0.3 * min(1.0, (s + NB_BLOCK) / n), "neighbours of the points")
                self.progress.check()
            del tree
        self.progress.update(0.3, "local plane fits")
        self.progress.check()
        cx, cy, cz = (np.ascontiguousarray(self.P[:, i], dtype=np.float32) for i in range(3))
        self.nrm = np.empty((n, 3), np.float32)
        self.planar = np.zeros(n, bool)
        self.score = np.full(n, np.inf, np.float32)
        ratio = np.empty(n, np.float32)
        tan_thr = np.tan(np.radians(p.max_normal_angle_deg)) / 3.0
        chunk = 65536
        for s in range(0, n, chunk):
            nbc = self.nb[s:s + chunk]
            x, y, z = cx[nbc], cy[nbc], cz[nbc]     # (n, k) each: 1-D gathers are the fast ones
            x -= x.mean(axis=1, keepdims=True)
            y -= y.mean(axis=1, keepdims=True)
            z -= z.mean(axis=1, keepdims=True)
            c = np.stack([(x * x).sum(1), (x * y).sum(1), (x * z).sum(1), (y * y).sum(1), (y * z).sum(1),
                          (z * z).sum(1)], axis=1)
            lam = sym_eigvals(c)
            nv = smallest_eigvec(c, lam[:, 0])
            sd = np.sqrt(sigma_d2(nv, self._sig2(slice(s, s + chunk))))
            s0 = np.sqrt(lam[:, 0] / max(k - 3, 1))
            ok = (s0 <= p.seed_sigma_factor * sd) & (s0 <= p.max_sigma_m)
            # normal well determined: its angular std sigma_D / sqrt(lambda_mid) < a third of the test
            ok &= sd <= tan_thr * np.sqrt(np.maximum(lam[:, 1], 0.0))
            self.nrm[s:s + chunk] = nv
            self.planar[s:s + chunk] = ok
            self.score[s:s + chunk] = np.where(ok, s0 / sd, np.inf)
            ratio[s:s + chunk] = s0 / sd
            self.progress.update(0.3 + 0.2 * min(1.0, (s + chunk) / n), "local plane fits")
            self.progress.check()
        # the quietest tenth of the local fits (smooth surfaces) against the given accuracy
        self.noise_ratio = float(np.percentile(ratio, 10))

    # -- 2. seeds and growth ---------------------------------------------------------------------
    def seeds(self, label=None, spacing=None):
        """The most planar point per cell (of unlabelled points when ``label`` is given),
        none next to a better one, best first."""
        cand = np.flatnonzero(self.planar if label is None else self.planar & (label < 0))
        if cand.size == 0:
            return cand
        key_xy = np.floor(self.P[cand, :2] / (spacing or self.p.seed_spacing_m)).astype(np.int64)
        key = (key_xy[:, 0] - key_xy[:, 0].min()) * (key_xy[:, 1].max() - key_xy[:, 1].min() + 1) \
            + (key_xy[:, 1] - key_xy[:, 1].min())
        o = np.lexsort((self.score[cand], key))
        first = np.r_[True, key[o][1:] != key[o][:-1]]
        seeds = cand[o][first]
        is_seed = np.zeros(self.P.shape[0], bool)
        is_seed[seeds] = True
        nbs = self.nb[seeds, 1:]
        better = is_seed[nbs] & (self.score[nbs] < self.score[seeds][:, None])
        seeds = seeds[~better.any(axis=1)]
        return seeds[np.argsort(self.score[seeds], kind="stable")]

    def _test(self, j, r, reg):
        """Growth statistic t of points j against regions r, and whether they pass (in blocks of
        TEST_BLOCK points: the temporaries stay bounded)."""
        if j.size <= TEST_BLOCK:
            return self._test_block(j, r, reg)
        t, ok = np.empty(j.size), np.empty(j.size, bool)
        for s in range(0, j.size, TEST_BLOCK):
            t[s:s + TEST_BLOCK], ok[s:s + TEST_BLOCK] = self._test_block(j[s:s + TEST_BLOCK], r[s:s + TEST_BLOCK], reg)
        return t, ok

    def _test_block(self, j, r, reg):
        q = self.P[j] - reg.mu[r]
        nr = reg.n[r]
        dist = np.einsum("ij,ij->i", q, nr)
        s2 = sigma_d2(nr, self._sig2(j))
        ua, ub = np.einsum("ij,ij->i", q, reg.a[r]), np.einsum("ij,ij->i", q, reg.b[r])
        gi = reg.gi[r]
        lev = 1.0 / reg.cnt[r] + gi[:, 0] * ua * ua + 2.0 * gi[:, 1] * ua * ub + gi[:, 2] * ub * ub
        t = np.abs(dist) / np.sqrt(s2 * (1.0 + np.minimum(lev, 3.0)))
        ok = t <= self.p.grow_k
        pl = self.planar[j]
        if pl.any():
            cosang = np.abs(np.einsum("ij,ij->i", self.nrm[j].astype(float), nr))
            ok &= ~pl | (cosang >= self.cos_thr)
        return t, ok

    def _assign(self, j, r, t):
        """Among candidate (point, region, t) keep the best region per point."""
        o = np.lexsort((t, j))
        j, r, t = j[o], r[o], t[o]
        first = np.r_[True, j[1:] != j[:-1]]
        return j[first], r[first], t[first]

    def _candidates(self, cj, cr, cr_first=None):
        """Distinct candidate points with up to two proposing regions (last and first), without
        sorting: (j, r1, r2) where r2 == r1 when one region proposed the point; with
        ``cr_first`` the first proposer is read from it (lists already reduced)."""
        n = cj.size
        ar = np.arange(n, dtype=np.int32)
        self._pos[cj] = ar
        last = np.flatnonzero(self._pos[cj] == ar)
        self._pos[cj[::-1]] = ar[::-1]
        j = cj[last]
        return j, cr[last], (cr if cr_first is None else cr_first)[self._pos[j]]

    def _test_best(self, j, r1, r2, reg):
        """Test points against one or two regions; the passing one with the smaller t wins."""
        t, ok = self._test(j, r1, reg)
        two = np.flatnonzero(r2 != r1)
        r = r1.copy()
        if two.size:
            t2, ok2 = self._test(j[two], r2[two], reg)
            better = ok2 & (~ok[two] | (t2 < t[two]))
            r[two[better]] = r2[two][better]
            t[two[better]] = t2[better]
            ok[two[better]] = True
        return r, t, ok

    def _frontier_candidates(self, label, frontier):
        """:meth:`_candidates` of the free neighbours of ``frontier`` (proposed by the frontier
        points' regions), in slices of FRONTIER_SLICE frontier points: each slice's distinct
        candidates with their first and last proposer, then the same over the slices' lists in
        order (the first proposer of a point is that of the earliest slice holding it, the last
        that of the latest): the result of one pass over all, without its frontier x k arrays."""
        kcols = self.nb.shape[1]
        parts = []
        for s in range(0, frontier.size, FRONTIER_SLICE):
            f = frontier[s:s + FRONTIER_SLICE]
            cj = self.nb[f, 1:].ravel()
            cr = np.repeat(label[f], kcols - 1)
            free = label[cj] < 0
            cj, cr = cj[free], cr[free]
            if cj.size:
                parts.append(self._candidates(cj, cr))
        if len(parts) <= 1:
            return parts[0] if parts else None
        return self._candidates(*(np.concatenate([p[k] for p in parts]) for k in range(3)))

    def grow(self, reg, label, frontier, frac=(0.5, 0.7)):
        """Multi-region ring growth from ``frontier`` points until no region can grow."""
        self._pos = np.zeros(label.size, np.int32)
        rounds = 0
        while frontier.size and rounds < self.p.max_rounds:
            rounds += 1
            got = self._frontier_candidates(label, frontier)
            if got is None:
                break
            j, r1, r2 = got
            r, _, ok = self._test_best(j, r1, r2, reg)
            if not ok.any():
                break
            j, r = j[ok], r[ok]
            label[j] = r
            reg.add(self.P[j], r, self._sig2(j))
            frontier = j[self.planar[j]]
            if rounds % 10 == 0:
                self.progress.update(frac[0] + (frac[1] - frac[0]) * min(1.0, (label >= 0).mean()),
                                     "growing planes")
                self.progress.check()
        return label

    def init_regions(self, seeds, label=None):
        """Regions from seeds and their unlabelled neighbours that fit the seed's local plane;
        new regions are numbered after those already in ``label``."""
        label = np.full(self.P.shape[0], -1, np.int32) if label is None else label
        if seeds.size == 0:
            return label, None if not (label >= 0).any() else self.regions(label, int(label.max()) + 1)
        cnt, mu, m = _scatter(self.P[self.nb[seeds].ravel()], np.repeat(np.arange(seeds.size), self.nb.shape[1]),
                              seeds.size)
        reg = _Regions(cnt, mu, m, self._sig2().mean(axis=0))   # the seeds' local planes
        cj = self.nb[seeds].ravel().astype(np.int64)
        cr = np.repeat(np.arange(seeds.size), self.nb.shape[1])
        t, ok = self._test(cj, cr, reg)
        t = np.where(cj == seeds[cr], -1.0, t)      # a seed belongs to its own region
        ok = (ok | (cj == seeds[cr])) & (label[cj] < 0)
        j, r, _ = self._assign(cj[ok], cr[ok], t[ok])
        first = int(label.max()) + 1
        label[j] = r + first
        return label, self.regions(label, first + seeds.size)

    def regions(self, label, n_regions):
        """Exact moments of the labelled points."""
        sel = np.flatnonzero(label >= 0)
        lab = label[sel]
        cnt, mu, m = _scatter_columns([self.P[sel, c] for c in range(3)], lab, n_regions)
        if self.sig is None:
            sig2 = self.sig2_default[0]
        else:               # column by column: the temporaries of one coordinate at a time
            sig2 = np.empty((n_regions, 3))
            for c in range(3):
                sig2[:, c] = np.bincount(lab, self._sig2((sel, c)), n_regions)
            sig2 /= np.maximum(cnt, 1.0)[:, None]
        return _Regions(cnt, mu, m, sig2)

    # -- 3. merge, clean up --------------------------------------------------------------------
    def _neighbour_pairs(self, label):
        """Distinct (point i, label of a neighbour) where both are labelled and the labels
        differ, by ascending i; in chunks of points to bound the memory."""
        out_i, out_b = [], []
        lab32 = label.astype(np.int32)
        R = max(int(label.max()) + 1, 1)
        for s in range(0, label.size, 262144):
            lab = lab32[s:s + 262144]
            b = lab32[self.nb[s:s + 262144, 1:]]
            ok = (lab[:, None] >= 0) & (b >= 0) & (b != lab[:, None])
            rows, _ = np.nonzero(ok)
            key = np.unique((rows + s).astype(np.int64) * R + b[ok])
            out_i.append(key // R)
            out_b.append(key % R)
        return np.concatenate(out_i), np.concatenate(out_b)

    def adjacency(self, label):
        """Pairs of adjacent labels as keys lo * R + hi (unique), and R; in chunks of points."""
        R = max(int(label.max()) + 1, 1)
        lab32 = label.astype(np.int32)
        keys = []
        for s in range(0, label.size, 262144):
            lab = lab32[s:s + 262144, None]
            b = lab32[self.nb[s:s + 262144, 1:]]
            ok = (lab >= 0) & (b >= 0) & (b != lab)
            a = np.broadcast_to(lab, b.shape)[ok].astype(np.int64)
            b = b[ok].astype(np.int64)
            keys.append(np.unique(np.minimum(a, b) * R + np.maximum(a, b)))
        return (np.unique(np.concatenate(keys)) if keys else np.empty(0, np.int64)), R

    def merge(self, reg, label):
        """Merge adjacent coplanar regions (mutual best pairs, repeated); relabels in place."""
        pairs, R = self.adjacency(label)
        if pairs.size == 0:
            return label, reg
        a0, b0 = pairs // R, pairs % R
        root = np.arange(reg.cnt.size)
        cos_m = np.cos(np.radians(self.p.merge_angle_deg))
        acc = self.accept_limit(reg)
        while True:
            a, b = root[a0], root[b0]
            keep = a != b
            a, b = np.minimum(a[keep], b[keep]), np.maximum(a[keep], b[keep])
            if a.size == 0:
                break
            u = np.unique(a * reg.cnt.size + b)
            a, b = u // reg.cnt.size, u % reg.cnt.size
            a0, b0 = a, b
            cm, mum, mm = _combine(reg.cnt[a], reg.mu[a], reg.m[a], reg.cnt[b], reg.mu[b], reg.m[b])
            om = sym_eigvals(mm)[:, 0]
            dof = np.maximum(cm - 6.0, 1.0)
            pooled = np.maximum((reg.omega[a] + reg.omega[b]) / dof, 1e-12)
            fstat = np.maximum(om - reg.omega[a] - reg.omega[b], 0.0) / 3.0 / pooled
            cosang = np.abs(np.einsum("ij,ij->i", reg.n[a], reg.n[b]))
            s0m = np.sqrt(om / np.maximum(cm - 3.0, 1.0))
            ok = (cosang >= cos_m) & (fstat <= _f_crit(self.p.merge_alpha, dof)) & (s0m <= np.maximum(acc[a], acc[b]))
            if not ok.any():
                break
            a, b, fs = a[ok], b[ok], fstat[ok]
            both = np.concatenate([a, b])
            other = np.concatenate([b, a])
            fs2 = np.concatenate([fs, fs])
            o = np.lexsort((other, fs2, both))
            first = np.r_[True, both[o][1:] != both[o][:-1]]
            best = np.full(reg.cnt.size, -1)
            best[both[o][first]] = other[o][first]
            mutual = (best[a] == b) & (best[b] == a)
            a, b = a[mutual], b[mutual]
            cm, mum, mm = _combine(reg.cnt[a], reg.mu[a], reg.m[a], reg.cnt[b], reg.mu[b], reg.m[b])
            reg.sig2[a] = (reg.sig2[a] * reg.cnt[a, None] + reg.sig2[b] * reg.cnt[b, None]) / cm[:, None]
            reg.cnt[a], reg.mu[a], reg.m[a] = cm, mum, mm
            reg.cnt[b] = 0.0
            root[b] = a
            reg.refresh(a)
            while True:  # path compression
                nxt = root[root]
                if np.array_equal(nxt, root):
                    break
                root = nxt
            acc[a] = np.maximum(acc[a], acc[b])
        assigned = label >= 0
        label[assigned] = root[label[assigned]]
        return label, reg

    def accept_limit(self, reg):
        """Largest acceptable sigma0 per region: min(max_sigma_m, factor * sigma_D)."""
        return np.minimum(self.p.max_sigma_m, self.p.accept_sigma_factor * reg.sigma_d())

    def compact(self, label, keep):
        """Drop regions not in ``keep`` (bool per region) and renumber; returns label, Regions."""
        if keep is None:
            keep = np.ones(int(label.max()) + 1, bool)
        if keep.size == 0 or not (label >= 0).any():
            return np.full_like(label, -1), None
        lab = np.where((label >= 0) & keep[np.maximum(label, 0)], label, -1)
        used = lab >= 0
        uniq, inv = unique_inverse(lab[used], keep.size)
        out = np.full_like(lab, -1)
        out[used] = inv
        if uniq.size == 0:
            return out, None
        return out, self.regions(out, uniq.size)

    def boundary(self, reg, label):
        """Move boundary points to the adjacent plane they fit best."""
        i, b = self._neighbour_pairs(label)
        if i.size == 0:
            return label
        tb, okb = self._test(i, b, reg)
        i, b, tb = i[okb], b[okb], tb[okb]
        if i.size == 0:
            return label
        i, b, tb = self._assign(i, b, tb)
        ta, oka = self._test(i, label[i], reg)
        move = (tb < ta) | ~oka
        label[i[move]] = b[move]
        return label

    def curvature(self, reg, label):
        """Curvature test per region: least-squares quadratic surface w = f(u, v) of the
        distances to the plane over in-plane coordinates; curved = F-test on the 3 quadratic
        terms (``merge_alpha``) and their RMS > ``max_curvature_factor`` * sigma_D. Curved
        regions lose the points where that surface leaves the plane by more than sigma_D / 2
        (a planar facet's blended margin), are re-fitted and tested again; still curved ones
        are dropped. Returns the label."""
        tri = [(i, j) for i in range(6) for j in range(i, 6)]
        test = np.ones(reg.cnt.size, bool)
        for it in range(5):
            j = np.flatnonzero((label >= 0) & test[np.maximum(label, 0)])
            if j.size == 0:
                break
            r = label[j]
            R = reg.cnt.size
            q = self.P[j] - reg.mu[r]
            w = np.einsum("ij,ij->i", q, reg.n[r])
            u = np.einsum("ij,ij->i", q, reg.a[r])
            v = np.einsum("ij,ij->i", q, reg.b[r])
            sc = np.sqrt(np.bincount(r, u * u + v * v, R) / np.maximum(reg.cnt, 1.0)) + 1e-9
            u, v = u / sc[r], v / sc[r]
            cols = [np.ones_like(u), u, v, u * u, u * v, v * v]
            nm = np.zeros((R, 6, 6))
            for a_, b_ in tri:
                nm[:, a_, b_] = nm[:, b_, a_] = np.bincount(r, cols[a_] * cols[b_], R)
            rhs = np.stack([np.bincount(r, c * w, R) for c in cols], axis=1)
            nm += np.eye(6) * 1e-9 * np.maximum(np.trace(nm, axis1=1, axis2=2), 1e-12)[:, None, None]
            coef = np.linalg.solve(nm, rhs[..., None])[..., 0]
            rss_p = np.bincount(r, w * w, R)
            rss_q = np.maximum(rss_p - np.einsum("ij,ij->i", coef, rhs), 1e-12)
            g = sum(coef[r, c] * cols[c] for c in range(6))
            grms = np.sqrt(np.bincount(r, g * g, R) / np.maximum(reg.cnt, 1.0))
            dof = np.maximum(reg.cnt - 6.0, 1.0)
            fstat = np.maximum(rss_p - rss_q, 0.0) / 3.0 / (rss_q / dof)
            sd = reg.sigma_d()
            curved = test & (reg.cnt > 6) & (fstat > _f_crit(self.p.merge_alpha, dof)) \
                & (grms > self.p.max_curvature_factor * sd)
            if not curved.any():
                break
            if it == 4:
                label[(label >= 0) & curved[np.maximum(label, 0)]] = -1
                break
            cut = curved[r] & (np.abs(g) > 0.5 * sd[r])
            label[j[cut]] = -1
            del q, w, u, v, cols, g, cut, j, r     # the points' arrays go before the re-fit builds its own
            label, reg = self.compact(label, None)
            if reg is None:
                break
            test = np.ones(reg.cnt.size, bool)
        return label

    def dissolve(self, reg, label):
        """Regions whose points mostly fit adjacent larger planes (a compromise plane in the
        gap along a shallow fold, an unmerged piece) give their points to those planes."""
        pairs, R = self.adjacency(label)
        if pairs.size == 0:
            return label
        a, b = pairs // R, pairs % R
        small = np.where(reg.cnt[a] <= reg.cnt[b], a, b)
        big = np.where(reg.cnt[a] <= reg.cnt[b], b, a)
        order = np.argsort(label, kind="stable")
        starts = np.searchsorted(label[order], np.arange(R + 1))

        def points_of(regions, limit):
            """(point, pair index) of up to ``limit`` points (spread by stride) of each region."""
            cnt = starts[regions + 1] - starts[regions]
            take = np.minimum(cnt, limit)
            step = np.maximum(cnt // np.maximum(take, 1), 1)
            pair = np.repeat(np.arange(regions.size), take)
            rank = np.arange(take.sum()) - np.repeat(np.cumsum(take) - take, take)
            return order[starts[regions][pair] + rank * step[pair]], pair

        # decide on up to 200 points per region: do most fit an adjacent plane at least as large?
        pi, pair = points_of(small, 200)
        _, ok = self._test(pi, big[pair], reg)
        expl = np.bincount(label[np.unique(pi[ok])], minlength=R)
        gone = expl / np.minimum(np.maximum(reg.cnt, 1.0), 200.0) >= 0.5
        if not gone.any():
            return label
        # the dissolved regions' points go to the adjacent plane they fit best
        sel = gone[small] & ~gone[big]
        pi, pair = points_of(small[sel], np.iinfo(np.int64).max)
        pr = big[sel][pair]
        t, ok = self._test(pi, pr, reg)
        pi, pr, _ = self._assign(pi[ok], pr[ok], t[ok])
        label[np.flatnonzero(gone[np.maximum(label, 0)] & (label >= 0))] = -1
        label[pi] = pr
        return label

    def frontier(self, label):
        """Labelled planar points with an unlabelled neighbour."""
        out = []
        free_pt = label < 0
        for s in range(0, label.size, 262144):
            lab = label[s:s + 262144]
            free = free_pt[self.nb[s:s + 262144, 1:]].any(axis=1)
            out.append(np.flatnonzero((lab >= 0) & self.planar[s:s + 262144] & free) + s)
        return np.concatenate(out) if out else np.empty(0, np.int64)

    def run(self):
        p = self.p
        n = self.P.shape[0]
        label = np.full(n, -1, np.int32)     # labels and positions in int32: the growth's candidates are many
        if n < max(p.knn, p.min_points):
            return self._result(label, None)
        self.local_fits()
        label, reg = self.init_regions(self.seeds())
        if reg is None:
            return self._result(label, None)
        label = self.grow(reg, label, self.frontier(label), (0.5, 0.7))
        label, reg = self.merge(reg, label)
        self.progress.update(0.75, "merging coplanar neighbours")
        self.progress.check()
        # drop what cannot become a plane (narrow strips along ridges, rough patches), grow again
        label, reg = self.compact(label, (reg.s0() <= self.accept_limit(reg)) & (reg.cnt >= 6)
                                  & (reg.width() >= 0.5 * p.min_extent_m))
        # second seeding, finer, where no plane reached (small faces the coarse cells missed)
        label, reg = self.init_regions(self.seeds(label, 0.5 * p.seed_spacing_m), label)
        if reg is None:
            return self._result(label, None)
        label = self.grow(reg, label, self.frontier(label), (0.75, 0.85))
        label, reg = self.merge(reg, label)
        label, reg = self.compact(label, reg.cnt > 0)
        label = self.boundary(reg, label)
        j = np.flatnonzero(label >= 0)   # outliers against the planes leave
        _, ok = self._test(j, label[j], reg)
        label[j[~ok]] = -1
        label, reg = self.compact(label, None)
        if reg is None:
            return self._result(label, None)
        for step in (self.dissolve, self.curvature):
            before = label.copy()
            label = step(reg, label)
            if not np.array_equal(before, label):
                label, reg = self.compact(label, None)
                if reg is None:
                    return self._result(label, None)
        keep = (reg.cnt >= p.min_points) & (reg.width() >= p.min_extent_m) & (reg.s0() <= self.accept_limit(reg))
        if not keep.all():
            label, reg = self.compact(label, keep)
        self.progress.update(0.9, f"{0 if reg is None else reg.cnt.size} planes in the strip")
        return self._result(label, reg)

    def _result(self, label, reg):
        """(labels in input order, segment table or None, noise ratio of the local fits)."""
        out = np.full(self.n_in, -1, np.int64)
        out[self.order] = label
        if reg is None:
            return out, None, getattr(self, "noise_ratio", None)
        n, d = orient(reg.n, -np.einsum("ij,ij->i", reg.n, reg.mu + self.origin))
        seg = {"cnt": reg.cnt, "mu": reg.mu + self.origin, "m": reg.m, "normal": n, "d": d, "s0": reg.s0(),
               "sigma_angle": reg.s0() / np.sqrt(np.maximum(reg.lam_mid, 1e-12)),
               "accept": self.accept_limit(reg), "sigma_d": reg.sigma_d()}
        return out, seg, self.noise_ratio


def _segment_strips(jobs, params, progress):
    """Segment each strip of ``jobs`` ((make, n_points) with make() -> (xyz, sigma), called
    when the strip's turn comes, so only the strips being segmented are copied); strips run in
    parallel threads (numpy releases the GIL in its heavy loops) when there are several strips
    and cores."""
    several = len(jobs) > 1

    def job(make):
        def run(sink):     # the copies make() returns live only while the segmenter is built
            return _StripSegmenter(*make(), params, sink, knn_workers=1 if several else -1).run()
        return run

    return threaded([job(make) for make, _ in jobs], progress, weights=[n for _, n in jobs],
                    message="planes of the strips")
