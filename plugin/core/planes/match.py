"""Automatic tie planes: segments of several strips matched into one plane; all sources combined."""

import numpy as np

from ..errors import GeometryError, InputError
from ..progress import ensure
from .model import PlaneParams, _combine, _f_crit, make_plane, smallest_eigvec, sym_eigvals
from .segment import _segment_strips


# --- matching across strips -------------------------------------------------------------------
def _cells(xyz, label, cell, grid):
    """Unique (cell key, segment) pairs of one strip (sorted by key) and the number of cells
    per segment; ``grid`` = (x0, y0, n_rows) common to all strips."""
    sel = label >= 0
    ij = np.floor((xyz[sel, :2].astype(float) - np.asarray(grid[:2])) / cell).astype(np.int64)
    key = ij[:, 0] * grid[2] + ij[:, 1]
    nseg = int(label.max()) + 1
    u = np.unique(key * nseg + label[sel].astype(np.int64))
    pair = np.stack([u // nseg, u % nseg], axis=1)
    return pair, np.bincount(pair[:, 1], minlength=nseg)


def _shared_cells(pa, pb):
    """For two strips' (key, seg) pairs: (seg_a, seg_b, shared cell count)."""
    ka, kb = pa[:, 0], pb[:, 0]
    lo = np.searchsorted(ka, kb, side="left")
    hi = np.searchsorted(ka, kb, side="right")
    cnt = hi - lo
    if cnt.sum() == 0:
        return np.empty((0, 3), np.int64)
    rb = np.repeat(np.arange(kb.size), cnt)
    ra = np.repeat(lo, cnt) + (np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt))
    sa, sb = pa[ra, 1], pb[rb, 1]
    nb_ = int(sb.max()) + 1
    u, c = np.unique(sa * nb_ + sb, return_counts=True)
    return np.stack([u // nb_, u % nb_, c], axis=1)


def _match(segs, cells, params):
    """Edges (strip_a, seg_a, strip_b, seg_b) of matching planes between strips."""
    edges = []
    for ka in range(len(segs)):
        for kb in range(ka + 1, len(segs)):
            if segs[ka] is None or segs[kb] is None:
                continue
            sh = _shared_cells(cells[ka][0], cells[kb][0])
            if sh.size == 0:
                continue
            sa, sb, c = sh[:, 0], sh[:, 1], sh[:, 2].astype(float)
            A, B = segs[ka], segs[kb]
            overlap = c / np.minimum(cells[ka][1][sa], cells[kb][1][sb])
            na, nb_ = A["normal"][sa], B["normal"][sb]
            ang = np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", na, nb_)), 0.0, 1.0)))
            tol = params.match_angle_deg + 3.0 * np.degrees(np.hypot(A["sigma_angle"][sa], B["sigma_angle"][sb]))
            dab = np.abs(np.einsum("ij,ij->i", na, B["mu"][sb]) + A["d"][sa])
            dba = np.abs(np.einsum("ij,ij->i", nb_, A["mu"][sa]) + B["d"][sb])
            ok = (ang <= tol) & (dab <= params.match_distance_m) & (dba <= params.match_distance_m) \
                & (overlap >= params.match_min_overlap)
            for x, y in zip(sa[ok], sb[ok]):
                edges.append((ka, int(x), kb, int(y)))
    return edges


def _coplanar(m_a, mu_a, s_a, m_b, mu_b, s_b, params, limit):
    """The in-strip merge test on two sets of moments: normals within merge_angle_deg, F-test
    of the joint fit's extra residuals, joint sigma0 <= limit. Returns (ok, joint moments)."""
    cm, mu, mm = _combine(m_a, mu_a, s_a, m_b, mu_b, s_b)
    la, lb, lm = sym_eigvals(s_a), sym_eigvals(s_b), sym_eigvals(mm)
    na, nb_ = smallest_eigvec(s_a, la[0]), smallest_eigvec(s_b, lb[0])
    dof = max(cm - 6.0, 1.0)
    pooled = max((la[0] + lb[0]) / dof, 1e-12)
    fstat = max(lm[0] - la[0] - lb[0], 0.0) / 3.0 / pooled
    ok = (abs(float(na @ nb_)) >= np.cos(np.radians(params.merge_angle_deg))
          and fstat <= float(_f_crit(params.merge_alpha, dof))
          and np.sqrt(lm[0] / max(cm - 3.0, 1.0)) <= limit)
    return ok, (cm, mu, mm)


def _tie_groups(segs, edges, params):
    """Connected components of the match graph: list of {strip: [segments]} with 2+ strips;
    several segments of one strip stay together only when they pass the in-strip merge test
    (pieces of one face split by an obstacle), else the largest is kept."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    offs = np.cumsum([0] + [0 if s is None else s["cnt"].size for s in segs])
    if not edges:
        return []
    e = np.array(edges)
    u = offs[e[:, 0]] + e[:, 1]
    v = offs[e[:, 2]] + e[:, 3]
    n = int(offs[-1])
    g = coo_matrix((np.ones(u.size), (u, v)), shape=(n, n))
    comp = connected_components(g, directed=False)[1]
    node_strip = np.repeat(np.arange(len(segs)), np.diff(offs))
    node_seg = np.arange(n) - offs[node_strip]
    used = np.zeros(n, bool)
    used[u] = used[v] = True
    groups = {}
    for node in np.flatnonzero(used):
        groups.setdefault(int(comp[node]), {}).setdefault(int(node_strip[node]), []).append(int(node_seg[node]))
    out = []
    for grp in groups.values():
        clean = {}
        for k, lst in grp.items():
            s = segs[k]
            if len(lst) > 1:
                # keep the pieces coplanar with the largest one
                lst = sorted(lst, key=lambda i: -s["cnt"][i])
                keep = [lst[0]]
                cm, mu, mm = s["cnt"][lst[0]], s["mu"][lst[0]], s["m"][lst[0]]
                for i in lst[1:]:
                    ok, joint = _coplanar(cm, mu, mm, s["cnt"][i], s["mu"][i], s["m"][i], params,
                                          max(s["accept"][lst[0]], s["accept"][i]))
                    if ok:
                        keep.append(i)
                        cm, mu, mm = joint
                lst = keep
            clean[k] = lst
        if len(clean) >= 2:
            out.append(clean)
    return out


def overlap_mask(xyz, cell=10.0, valid=None):
    """Per strip, the points in ``cell`` cells (L east/north) that another strip also covers,
    grown by one cell for the strips' relative offsets: only there can tie planes be. Also the
    largest of the strips' typical point spacings (from the median count per occupied cell).
    Rows with NaN (or ``valid[k]`` False) are never in the overlap."""
    keys = []
    for k, x in enumerate(xyz):
        ok = np.isfinite(x[:, 0]) & np.isfinite(x[:, 1])
        if valid is not None:
            ok &= valid[k]
        ij = np.floor(np.where(ok[:, None], x[:, :2], 0.0) / cell).astype(np.int64)
        kk = (ij[:, 0] + (1 << 30)) * (1 << 31) + (ij[:, 1] + (1 << 30))
        keys.append(np.where(ok, kk, -1))
    per_strip = [np.unique(k[k >= 0], return_counts=True) for k in keys]
    u, c = np.unique(np.concatenate([ku for ku, _ in per_strip]), return_counts=True)
    shared = u[c >= 2]
    grown = np.unique((shared[:, None] + np.array([dx * (1 << 31) + dy for dx in (-1, 0, 1)
                                                  for dy in (-1, 0, 1)])[None, :]).ravel())
    spacing = max([cell / np.sqrt(np.median(kc)) for _, kc in per_strip if kc.size] or [cell])
    return [np.isin(k, grown) & (k >= 0) for k in keys], float(spacing)


def extract_planes(xyz, sigma=None, params=None, progress=None, valid=None):
    """Tie planes found automatically in strips ``xyz[k]`` ((N_k, 3) points in frame L, metres,
    float32 or float64; rows with NaN, or where ``valid[k]`` is False, take no part);
    ``sigma[k]`` (N_k, 3) per-point standard deviations (E, N, U) or None for the defaults.
    Plane members are row indices of ``xyz[k]``. Each strip is copied (float64) only while it
    is segmented. A list ``sigma`` is handed over: each entry is set to None once its strip's
    copy is made (the caller holding no other reference, the memory goes)."""
    params = params or PlaneParams()
    progress = ensure(progress)
    if not len(xyz):
        raise GeometryError("no strips to extract planes from")
    xyz = [x if isinstance(x, np.ndarray) and x.dtype in (np.float32, np.float64) else np.asarray(x, dtype=float)
           for x in xyz]
    sig = sigma if isinstance(sigma, list) else [None] * len(xyz) if sigma is None else list(sigma)
    for k in range(len(xyz)):
        sig[k] = None if sig[k] is None else np.asarray(sig[k])
    for k, x in enumerate(xyz):
        if x.ndim != 2 or x.shape[1] != 3:
            raise InputError(f"strip {k}: expected (N, 3) points, got shape {x.shape}")
        if sig[k] is not None and sig[k].shape != x.shape:
            raise InputError(f"strip {k}: sigma has shape {sig[k].shape}, points {x.shape}")
        if valid is not None and np.shape(valid[k]) != (x.shape[0],):
            raise InputError(f"strip {k}: valid has shape {np.shape(valid[k])}, points {x.shape}")
    in_overlap, spacing = overlap_mask(xyz, valid=valid)
    use = [np.flatnonzero(m & np.isfinite(x[:, 2])) for x, m in zip(xyz, in_overlap)]
    del in_overlap
    jobs = [k for k in range(len(xyz)) if use[k].size >= max(params.knn, params.min_points)]
    def make(k):
        s, sig[k] = sig[k], None
        return xyz[k][use[k]], None if s is None else s[use[k]]

    results = _segment_strips([(lambda k=k: make(k), use[k].size) for k in jobs], params, progress.sub(0.0, 0.9))
    segs, labels = [None] * len(xyz), []
    for k, x in enumerate(xyz):
        labels.append(np.full(x.shape[0], -1, np.int32))
    for k, (sub_lab, seg, noise) in zip(jobs, results):
        labels[k][use[k]] = sub_lab
        segs[k] = seg
        if noise is not None and noise > 1.0:
            progress.info(f"strip {k}: even the smoothest local plane fits scatter {noise:.1f} times the given "
                          "point accuracy: the accuracies are optimistic, so planes are missed or split; "
                          "give larger ones")
    del use, results
    progress.update(0.92, "matching planes across strips")
    # footprint cells: at least overlap_cell_m, and large enough to hold a few points of each strip
    cell = max(params.overlap_cell_m, 2.5 * spacing)
    lo = np.min([x[lab >= 0, :2].min(axis=0) for x, lab, s in zip(xyz, labels, segs) if s is not None]
                or [np.zeros(2)], axis=0) - cell
    hi = np.max([x[lab >= 0, :2].max(axis=0) for x, lab, s in zip(xyz, labels, segs) if s is not None]
                or [np.zeros(2)], axis=0)
    grid = (float(lo[0]), float(lo[1]), int((hi[1] - lo[1]) / cell) + 2)
    cells = [(_cells(x, lab, cell, grid) if s is not None else None) for x, lab, s in zip(xyz, labels, segs)]
    groups = _tie_groups(segs, _match(segs, cells, params), params)
    del cells
    # the labelled points of each strip, by segment
    order, starts = [], []
    for lab, s in zip(labels, segs):
        lab_idx = np.flatnonzero(lab >= 0)
        o = lab_idx[np.argsort(lab[lab_idx], kind="stable")]
        order.append(o)
        starts.append(np.searchsorted(lab[o], np.arange(0 if s is None else s["cnt"].size + 1)))
    planes = []
    for g, grp in enumerate(groups):
        members, moments = _shared_members(grp, xyz, segs, order, starts, cell, params)
        if len(members) >= 2:
            planes.append(make_plane(0, "auto", xyz, members, moments=moments))
        if g % 25 == 0:
            progress.update(0.94 + 0.06 * g / len(groups), f"tie planes: {g} of {len(groups)} matched groups")
            progress.check()
    planes.sort(key=lambda p: -p.n_points)
    for i, p in enumerate(planes):
        p.plane_id = i + 1
    progress.update(1.0, f"{len(planes)} tie planes")
    return planes


def _shared_members(grp, xyz, segs, order, starts, cell, params):
    """A tie group's points per strip, only in the footprint cells that every strip of the
    group covers: there all strips see the same surface, so their planes agree even on
    smooth, not exactly planar, terrain. When that leaves a strip too few points (a small face
    and the strips' offsets), half-size cells grown by one are used instead, if every strip
    then keeps 70 % of its points (all strips see the face). While a strip is still left with
    fewer than min_points the least covering strip drops out. Returns
    (members, moments), moments only for strips that kept all their points."""
    members = {}
    for k, lst in grp.items():
        members[k] = np.sort(np.concatenate([order[k][starts[k][i]:starts[k][i + 1]] for i in lst]))
    allxy = np.concatenate([xyz[k][m, :2] for k, m in members.items()])
    lo = allxy.min(axis=0) - cell
    grids = []
    for c, grow in ((cell, False), (0.5 * cell, True)):
        rows = int((allxy[:, 1].max() - lo[1]) / c) + 3
        keys = {}
        for k, m in members.items():
            ij = np.floor((xyz[k][m, :2] - lo) / c).astype(np.int64)
            keys[k] = ij[:, 0] * rows + ij[:, 1]
        ring = np.array([dx * rows + dy for dx in (-1, 0, 1) for dy in (-1, 0, 1)]) if grow else np.zeros(1, int)
        grids.append((keys, ring))
    strips = list(grp)
    while len(strips) >= 2:
        for (keys, ring), least in zip(grids, (0.0, 0.7)):
            u, c = np.unique(np.concatenate([np.unique(keys[k]) for k in strips]), return_counts=True)
            common = np.unique((u[c == len(strips)][:, None] + ring[None, :]).ravel())
            keep = {k: np.isin(keys[k], common) for k in strips}
            worst = min(strips, key=lambda k: keep[k].sum())
            ok = keep[worst].sum() >= params.min_points and min(keep[k].mean() for k in strips) >= least
            if ok:
                break
        if ok:
            break
        strips.remove(worst)
    if len(strips) < 2:
        return {}, {}
    out, moments = {}, {}
    for k in strips:
        if keep[k].all():
            sg = segs[k]
            for i in grp[k]:
                cur = (sg["cnt"][i], sg["mu"][i], sg["m"][i])
                moments[k] = cur if k not in moments else _combine(*moments[k], *cur)
        out[k] = members[k][keep[k]]
    return out, moments


def combine_planes(xyz, *lists):
    """Join plane lists in priority order (e.g. control, regions, auto): a plane sharing more
    than 10 % of a strip's points with an earlier one is dropped, smaller overlaps leave that
    plane; ids are renumbered from 1. (One mask of the points taken per strip.)"""
    taken = [None] * len(xyz)
    out = []
    for lst in lists:
        for p in lst:
            if not p.members:
                out.append(p)
                continue
            members, drop = {}, False
            for k, idx in p.members.items():
                idx = np.asarray(idx, dtype=np.int64)
                shared = taken[k][idx] if taken[k] is not None else np.zeros(idx.size, bool)
                if shared.mean() > 0.1:
                    drop = True
                    break
                members[k] = idx[~shared]
            if drop:
                continue
            if any(len(members[k]) != len(p.members[k]) for k in members):
                q = make_plane(p.plane_id, p.source, xyz, members, p.name, p.control)
                if p.source == "control":
                    q.normal, q.d = p.normal, p.d
                p = q
            for k, idx in p.members.items():
                if taken[k] is None:
                    taken[k] = np.zeros(len(xyz[k]), bool)
                taken[k][np.asarray(idx, dtype=np.int64)] = True
            out.append(p)
    for i, p in enumerate(out):
        p.plane_id = i + 1
    return out
