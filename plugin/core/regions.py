"""Tie planes from user polygons ("regions") and the points of control planes: robust fits.

A region is a polygon in any OGR vector file (GeoPackage, shapefile, GeoJSON...) in any CRS
(reprojected to the strips' CRS with osr). The points of each strip inside it (optionally
within a height range, strip-CRS heights) get a robust plane fit: RANSAC on a subset, then
least squares re-fits that drop points beyond ``grow_k`` times max(sigma_D, robust scale of
the residuals), so chimneys, dormers and vegetation leave. Each strip is fitted on its own
(uncorrected strips are offset by up to ~1 m); a strip whose plane differs from the
best-supported strip's by more than 3 * match_angle_deg or match_distance_m is left out
(said via progress). One tie plane per polygon.

The core's planes module imports this one, so the imports of ``planes`` here are local.
"""

import os

import numpy as np

from .errors import GeometryError, InputError
from .progress import ensure

NAME_FIELDS = ("name", "label", "id")


def _params(params):
    from .planes import PlaneParams

    return params or PlaneParams()


# --- polygons ----------------------------------------------------------------------------------
def _rings(geom):
    """Rings ((K, 2) arrays) of a (multi)polygon geometry, exterior and holes alike."""
    from osgeo import ogr

    g = geom.GetLinearGeometry() if geom.HasCurveGeometry() else geom
    flat = ogr.GT_Flatten(g.GetGeometryType())
    if flat == ogr.wkbPolygon:
        polys = [g]
    elif flat == ogr.wkbMultiPolygon:
        polys = [g.GetGeometryRef(i) for i in range(g.GetGeometryCount())]
    else:
        return None
    out = []
    for poly in polys:
        for i in range(poly.GetGeometryCount()):
            pts = np.asarray(poly.GetGeometryRef(i).GetPoints() or [], dtype=float)
            if pts.shape[0] >= 3:
                out.append(pts[:, :2])
    return out


def read_polygons(path, crs_wkt, progress=None):
    """The polygons of every layer of an OGR vector file, in the strip CRS: list of
    {"label", "fid", "layer", "rings", "bbox"}; InputError naming the feature otherwise."""
    from osgeo import ogr, osr

    from .georeferencing import CrsTransformer

    progress = ensure(progress)
    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError(f"{path}: no such regions file")
    ds = ogr.Open(path)
    if ds is None:
        raise InputError(f"{path}: not a vector file OGR can read (GeoPackage, shapefile, GeoJSON...)")
    dst = CrsTransformer(crs_wkt).srs
    out = []
    for li in range(ds.GetLayerCount()):
        lyr = ds.GetLayer(li)
        src = lyr.GetSpatialRef()
        ct = None
        if src is None:
            progress.info(f"{path}: layer {lyr.GetName()} has no CRS; taken as the strips' CRS")
        else:
            src = src.Clone()
            src.SetAxisMappingStrategy(osr.OAMS_TRADITIONAL_GIS_ORDER)
            if not src.IsSame(dst):
                ct = osr.CoordinateTransformation(src, dst)
        defn = lyr.GetLayerDefn()
        fields = {defn.GetFieldDefn(i).GetName().lower(): defn.GetFieldDefn(i).GetName()
                  for i in range(defn.GetFieldCount())}
        name_field = next((fields[n] for n in NAME_FIELDS if n in fields), None)
        for feat in lyr:
            fid = feat.GetFID()
            label = f"layer {lyr.GetName()} fid {fid}" if ds.GetLayerCount() > 1 else f"fid {fid}"
            if name_field and feat.GetField(name_field) not in (None, ""):
                label += f" ({name_field} {feat.GetField(name_field)!r})"
            geom = feat.GetGeometryRef()
            if geom is None or geom.IsEmpty():
                raise InputError(f"{path}: polygon {label} has an empty geometry")
            geom = geom.Clone()
            if ct is not None and geom.Transform(ct) != 0:
                raise InputError(f"{path}: polygon {label} cannot be transformed into the strips' CRS")
            rings = _rings(geom)
            if rings is None:
                raise InputError(f"{path}: feature {label} is a {geom.GetGeometryName()}, not a polygon: "
                                 "regions must be polygons around a planar surface")
            if not rings:
                raise InputError(f"{path}: polygon {label} has no ring of 3 or more vertices")
            allv = np.vstack(rings)
            out.append({"label": label, "fid": fid, "layer": lyr.GetName(), "rings": rings,
                        "bbox": (*allv.min(0), *allv.max(0))})
    if not out:
        raise InputError(f"{path}: holds no polygons")
    return out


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


# --- robust fit --------------------------------------------------------------------------------
def robust_plane_fit(pts, params=None, rng=None, sig2=None):
    """Robust plane through (n, 3) points: RANSAC on up to 3000 of them, then least-squares
    re-fits that keep points within grow_k * max(sigma_D, 1.4826 MAD). Returns (inlier mask,
    normal, d, sigma0), or (None, None, None, None) when fewer than 3 points fit one plane."""
    from .planes import fit_plane, sigma_d2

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
    from .planes import make_plane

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
    for i, poly in enumerate(polys):
        progress.check()
        progress.update(i / len(polys), f"region {poly['label']}")
        x0, y0, x1, y1 = poly["bbox"]
        touching = [k for k, b in enumerate(boxes)
                    if b is not None and x0 <= b[2] and x1 >= b[0] and y0 <= b[3] and y1 >= b[1]]
        if not touching:
            cover = [b for b in boxes if b is not None]
            ext = ""
            if cover:
                ext = (f" (the strips cover x {min(b[0] for b in cover):.1f}..{max(b[2] for b in cover):.1f}, "
                       f"y {min(b[1] for b in cover):.1f}..{max(b[3] for b in cover):.1f} in their CRS)")
            problems.append(f"polygon {poly['label']} lies outside every strip{ext}")
            continue
        cand = {}
        for k in touching:
            sel = finite[k] & points_in_polygon(xy_crs[k][:, :2], poly["rings"])
            if height_range is not None:
                z = z_crs[k]
                sel &= (z >= height_range[0]) & (z <= height_range[1])
            cand[k] = np.flatnonzero(sel)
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


# --- control planes' points --------------------------------------------------------------------
def attach_control(control, xyz, params=None, xy_crs=None, strip_names=None, progress=None):
    """Give control planes (from read_control_planes) the points of each strip that lie on
    them: inside the footprint (strip CRS when the file gave one and ``xy_crs`` is passed,
    else the footprint in L), within match_distance_m of the known plane, then a robust fit
    per strip. The plane keeps its known normal and d; stats' offset_m is each strip's mean
    distance to it. A control plane with no strip points is left out (said via progress);
    GeometryError when none is left."""
    from .planes import make_plane

    p = _params(params)
    progress = ensure(progress)
    names = list(strip_names) if strip_names else [f"strip {k}" for k in range(len(xyz))]
    xyz = [np.asarray(x, dtype=float) for x in xyz]
    rng = np.random.default_rng(0)
    out, missing = [], []
    for c in control:
        fp_crs = (c.control or {}).get("footprint_crs")
        use_crs = fp_crs is not None and xy_crs is not None
        ring = np.asarray(fp_crs if use_crs else c.footprint, dtype=float)
        if ring.shape[0] < 3:
            raise InputError(f"control plane {c.name!r} has no footprint: give 'footprint' (polygon in the strip "
                             "CRS) or surveyed 'points', so that StripCal knows which points lie on it")
        cand = {}
        for k, x in enumerate(xyz):
            xy = np.asarray(xy_crs[k], dtype=float)[:, :2] if use_crs else x[:, :2]
            ok = np.isfinite(x).all(axis=1)
            ok &= np.abs(np.where(ok[:, None], x, 0.0) @ c.normal + c.d) <= p.match_distance_m
            ok &= points_in_polygon(xy, [ring])
            cand[k] = np.flatnonzero(ok)
        fits = _fit_strips(cand, xyz, p, rng)
        if not fits:
            missing.append(f"{c.name!r} ({', '.join(f'{names[k]} {v.size}' for k, v in cand.items())} points "
                           f"within {p.match_distance_m} m)")
            continue
        q = make_plane(c.plane_id, "control", xyz, {k: f["idx"] for k, f in fits.items()}, name=c.name,
                       control=c.control)
        q.normal, q.d = np.asarray(c.normal, float), float(c.d)
        q.footprint = c.footprint if len(c.footprint) >= 3 else q.footprint
        allr = []
        for k, idx in q.members.items():
            r = xyz[k][idx] @ q.normal + q.d
            q.stats[k]["offset_m"] = float(r.mean())
            allr.append(r)
        q.sigma0 = float(np.sqrt(np.mean(np.concatenate(allr) ** 2)))
        out.append(q)
    if missing:
        progress.info("control planes without points on them, left out: " + "; ".join(missing))
    if control and not out:
        raise GeometryError("no control plane has points of any strip on it: " + "; ".join(missing)
                            + f"; at least planes.min_points = {p.min_points} are needed")
    return out
