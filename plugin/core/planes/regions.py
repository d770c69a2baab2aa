"""Planes in regions the user draws (polygons): the strips' points inside, robustly fitted."""

import os

import numpy as np

from ..errors import GeometryError, InputError
from ..io.vectors import read_polygons
from ..progress import ensure


def _params(params):
    from .model import PlaneParams

    return params or PlaneParams()


def points_in_polygon(xy, rings):
    """Boolean mask of points (n, 2) inside the polygon given by its rings (even-odd rule, so
    holes and multi-part polygons work)."""
    xy = np.asarray(xy, dtype=float)
    inside = np.zeros(xy.shape[0], bool)
    if xy.shape[0] == 0:
        return inside
    allv = np.vstack(rings)
    lo, hi = allv.min(0), allv.max(0)
    cand = np.flatnonzero((xy[:, 0] >= lo[0]) & (xy[:, 0] <= hi[0]) & (xy[:, 1] >= lo[1]) & (xy[:, 1] <= hi[1]))
    if cand.size == 0:
        return inside
    px, py = xy[cand, 0], xy[cand, 1]
    res = np.zeros(cand.size, bool)
    for ring in rings:
        x0, y0 = ring[:, 0], ring[:, 1]
        x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
        for a, b, c, d in zip(x0, y0, x1, y1):
            if b == d:
                continue
            cross = (b > py) != (d > py)
            xint = a + (py - b) * (c - a) / (d - b)
            res ^= cross & (px < xint)
    inside[cand] = res
    return inside


#: from this many polygons on, a strip's points are searched through their order in x (hundreds
#: of ground control points on strips of millions of points took minutes box by box)
SORTED_SEARCH_MIN_POLYGONS = 8


def points_in_polygons(xy, polygons, ok):
    """Per polygon (its list of rings) the indices of one strip's points ``xy`` (n, 2) inside it,
    among those ``ok`` (n,) marks. With many polygons the points are sorted by x once (about
    12 bytes a point while this runs) and each polygon's bounding box is a slice of them; the
    polygon test only inside the box. The same indices either way, in increasing order."""
    xy = np.asarray(xy, dtype=float)
    if len(polygons) < SORTED_SEARCH_MIN_POLYGONS:
        return [np.flatnonzero(ok & points_in_polygon(xy, rings)) for rings in polygons]
    rows = np.flatnonzero(ok)
    order = rows[np.argsort(xy[rows, 0])]
    del rows
    order = order.astype(np.int32) if xy.shape[0] < 2 ** 31 else order
    xs = xy[order, 0]
    out = []
    for rings in polygons:
        allv = np.vstack(rings)
        lo, hi = allv.min(axis=0), allv.max(axis=0)
        box = order[np.searchsorted(xs, lo[0], side="left"):np.searchsorted(xs, hi[0], side="right")]
        box = box[(xy[box, 1] >= lo[1]) & (xy[box, 1] <= hi[1])].astype(np.int64)
        out.append(np.sort(box[points_in_polygon(xy[box], rings)]))
    return out


# --- robust fit --------------------------------------------------------------------------------
def robust_plane_fit(pts, params=None, rng=None, sig2=None):
    """Robust plane through (n, 3) points: RANSAC on up to 3000 of them, then least-squares
    re-fits that keep points within grow_k * max(sigma_D, 1.4826 MAD). Returns (inlier mask,
    normal, d, sigma0), or (None, None, None, None) when fewer than 3 points fit one plane."""
    from .model import fit_plane, sigma_d2

    p = _params(params)
    pts = np.asarray(pts, dtype=float)
    n = pts.shape[0]
    if n < 3:
        return None, None, None, None
    rng = np.random.default_rng(0 if rng is None else rng)
    if sig2 is None:
        sig2 = np.array([p.default_sigma_xy_m ** 2, p.default_sigma_xy_m ** 2, p.default_sigma_z_m ** 2])
    c = pts.mean(axis=0)
    q = pts - c
    sub = q if n <= 3000 else q[rng.choice(n, 3000, replace=False)]
    tri = rng.integers(0, sub.shape[0], size=(256, 3))
    a, b, cc = sub[tri[:, 0]], sub[tri[:, 1]], sub[tri[:, 2]]
    nh = np.cross(b - a, cc - a)
    ln = np.linalg.norm(nh, axis=1)
    good = ln > 1e-9
    if not good.any():
        return None, None, None, None
    nh, a = nh[good] / ln[good, None], a[good]
    thr = p.grow_k * np.sqrt(sigma_d2(nh, sig2))
    dist = np.abs(sub @ nh.T - np.einsum("ij,ij->i", a, nh)[None, :])
    score = (dist <= thr[None, :]).sum(axis=0)
    best = int(np.argmax(score))
    inl = np.abs(q @ nh[best] - a[best] @ nh[best]) <= thr[best]
    for _ in range(10):
        if inl.sum() < 3:
            return None, None, None, None
        nv, dv, s0, _ = fit_plane(pts[inl])
        r = pts @ nv + dv
        scale = max(float(np.sqrt(sigma_d2(nv, sig2))), 1.4826 * float(np.median(np.abs(r[inl]))))
        new = np.abs(r) <= p.grow_k * scale
        if np.array_equal(new, inl):
            break
        inl = new
    if inl.sum() < 3:
        return None, None, None, None
    nv, dv, s0, _ = fit_plane(pts[inl])
    return inl, nv, dv, s0


def _consistent(fits, params):
    """Keep the strips whose plane agrees with the best-supported strip's (normals within
    3 * match_angle_deg, each within match_distance_m of the other's centroid)."""
    ref = max(fits, key=lambda k: fits[k]["idx"].size)
    nr, dr, mr = fits[ref]["normal"], fits[ref]["d"], fits[ref]["mu"]
    keep, dropped = {}, []
    for k, f in fits.items():
        ang = np.degrees(np.arccos(min(1.0, abs(float(f["normal"] @ nr)))))
        dist = max(abs(float(nr @ f["mu"] + dr)), abs(float(f["normal"] @ mr + f["d"])))
        if k == ref or (ang <= 3 * params.match_angle_deg and dist <= params.match_distance_m):
            keep[k] = f
        else:
            dropped.append((k, ang, dist))
    return keep, dropped


def _fit_strips(candidates, xyz, params, rng):
    """Per strip robust fits of the candidate points: {strip: {"idx", "normal", "d", "mu"}}."""
    fits = {}
    for k, idx in candidates.items():
        if idx.size < params.min_points:
            continue
        inl, n, d, s0 = robust_plane_fit(xyz[k][idx], params, rng)
        if inl is None or inl.sum() < params.min_points:
            continue
        fits[k] = {"idx": idx[inl], "normal": n, "d": d, "mu": xyz[k][idx[inl]].mean(axis=0), "n_in": idx.size}
    return fits


def planes_from_regions(path, xyz, xy_crs, crs_wkt, height_range=None, params=None, z_crs=None,
                        strip_names=None, progress=None):
    """One tie plane (source "region") per polygon of ``path``, holding each strip's points on it.

    xyz[k]: (N_k, 3) points of strip k in frame L (NaN rows are ignored); xy_crs[k]: the same
    points' x, y in the strip CRS (N_k, 2; a third column is taken as the heights); z_crs[k]:
    strip-CRS heights for ``height_range`` = (zmin, zmax). GeometryError naming every polygon
    that lies outside the strips, holds no points, or has fewer than min_points on one plane
    in at least two strips."""
    from .model import make_plane

    p = _params(params)
    progress = ensure(progress)
    polys = read_polygons(path, crs_wkt, progress)
    names = list(strip_names) if strip_names else [f"strip {k}" for k in range(len(xyz))]
    xyz = [np.asarray(x, dtype=float) for x in xyz]
    xy_crs = [np.asarray(x, dtype=float) for x in xy_crs]
    if z_crs is None and height_range is not None:
        if not all(x.shape[1] >= 3 for x in xy_crs):
            raise InputError("a height range needs the strips' heights in their CRS (z_crs)")
        z_crs = [x[:, 2] for x in xy_crs]
    finite = [np.isfinite(x).all(axis=1) & np.isfinite(c[:, :2]).all(axis=1) for x, c in zip(xyz, xy_crs)]
    boxes = []
    for c, f in zip(xy_crs, finite):
        boxes.append((*c[f, :2].min(0), *c[f, :2].max(0)) if f.any() else None)
    rng = np.random.default_rng(0)
    planes, problems = [], []
    base = os.path.basename(os.fspath(path))
    touching = []
    for poly in polys:
        x0, y0, x1, y1 = poly["bbox"]
        touching.append([k for k, b in enumerate(boxes)
                         if b is not None and x0 <= b[2] and x1 >= b[0] and y0 <= b[3] and y1 >= b[1]])
    inside = [{} for _ in polys]
    for k in range(len(xyz)):                   # a strip at a time: every polygon's points in it
        progress.check()
        mine = [i for i, t in enumerate(touching) if k in t]
        for i, idx in zip(mine, points_in_polygons(xy_crs[k][:, :2], [polys[i]["rings"] for i in mine], finite[k])):
            inside[i][k] = idx
    for i, poly in enumerate(polys):
        progress.check()
        progress.update(i / len(polys), f"region {poly['label']}")
        if not touching[i]:
            cover = [b for b in boxes if b is not None]
            ext = ""
            if cover:
                ext = (f" (the strips cover x {min(b[0] for b in cover):.1f}..{max(b[2] for b in cover):.1f}, "
                       f"y {min(b[1] for b in cover):.1f}..{max(b[3] for b in cover):.1f} in their CRS)")
            problems.append(f"polygon {poly['label']} lies outside every strip{ext}")
            continue
        cand = {}
        for k in touching[i]:
            idx = inside[i][k]
            if height_range is not None:
                z = z_crs[k][idx]
                idx = idx[(z >= height_range[0]) & (z <= height_range[1])]
            cand[k] = idx
        total = sum(v.size for v in cand.values())
        hr = f" between heights {height_range[0]} and {height_range[1]} m" if height_range is not None else ""
        if total == 0:
            problems.append(f"polygon {poly['label']} holds no points of any strip{hr}")
            continue
        fits = _fit_strips(cand, xyz, p, rng)
        fits, dropped = _consistent(fits, p) if fits else ({}, [])
        for k, ang, dist in dropped:
            progress.info(f"{base}: polygon {poly['label']}: {names[k]} left out, its plane differs by "
                          f"{ang:.2f} deg / {dist:.2f} m from the best strip's")
        if len(fits) < 2:
            counts = ", ".join(
                f"{names[k]} {cand[k].size}" + (f" ({fits[k]['idx'].size} on the plane)" if k in fits else "")
                for k in sorted(cand))
            problems.append(f"polygon {poly['label']} holds too few points{hr}: {counts}; at least "
                            f"planes.min_points = {p.min_points} on one plane in each of 2 strips are needed")
            continue
        planes.append(make_plane(len(planes) + 1, "region", xyz, {k: f["idx"] for k, f in fits.items()},
                                 name=poly["label"]))
    if problems:
        raise GeometryError(f"{base}: " + "; ".join(problems))
    progress.update(1.0, f"{len(planes)} region planes")
    return planes
