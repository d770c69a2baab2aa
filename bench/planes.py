"""Benchmark 3: plane extraction per million points, against Open3D's detect_planar_patches.

Scene: bench.synth.plane_scene (terrain facets, gable roofs, 5 % vegetation; 3 cm noise in
height, 1.5 cm in position) with every point's true plane known. StripCal extracts tie planes
from two strips (the cloud's points split alternately, as two overlapping strips would see
the scene); Open3D gets the same merged cloud (normals estimated first, part of its time).

Both are scored the same way: planes found, RMS of the assigned points to their plane, share
of points assigned, purity (share of assigned points whose true plane is their plane's
majority), planes that mix true planes (purity < 0.9), and true planes recovered (an unmixed
plane whose majority is that true plane, normal within 0.5 deg and passing within 5 cm of its
centroid: issue 3's criterion). Open3D returns oriented boxes: a point belongs to the first box holding
it; the box's third axis is the plane normal, the box centre on the plane.
"""

import time

import numpy as np

from . import synth

TARGET_S_PER_MILLION = 10.0
SIGMA = (0.015, 0.015, 0.03)
RECOVER_ANGLE_DEG = 0.5
RECOVER_OFFSET_M = 0.05
MIXED_PURITY = 0.9
#: Open3D settings: the best of a small grid on this scene at 1e6 points (normal variance 30/60
#: deg, coplanarity 75/85 deg, outlier ratio 0.25/0.75, knn 30/50 or radius 2 m): 16 planes,
#: 11 of 34 true planes recovered, purity 1.0. Open3D's defaults (60, 75, 0.75, knn 30) take
#: the whole 400 m scene as one plane: its tests are scale-free (no distance threshold), and a
#: terrain 20 m high over 400 m looks planar to them.
OPEN3D_PARAMS = {"normal_variance_threshold_deg": 30.0, "coplanarity_deg": 75.0, "outlier_ratio": 0.25,
                 "min_plane_edge_length": 0.0, "min_num_points": 0}
OPEN3D_KNN = 50


def quality(xyz, label, true_planes, found):
    """Score detected planes [(normal (3,), d, member indices)] against the truth."""
    n = xyz.shape[0]
    assigned = np.zeros(n, bool)
    sq, cnt, pure = 0.0, 0, 0
    recovered = set()
    mixed = 0
    structured = label >= 0
    centroids = np.array([xyz[label == j].mean(axis=0) if np.any(label == j) else np.full(3, np.nan)
                          for j in range(true_planes.shape[0])])
    for normal, d, idx in found:
        idx = np.asarray(idx, dtype=np.int64)
        if idx.size == 0:
            continue
        assigned[idx] = True
        r = xyz[idx] @ normal + d
        sq += float(r @ r)
        cnt += idx.size
        lab = label[idx]
        vals, counts = np.unique(lab, return_counts=True)
        major = int(vals[np.argmax(counts)])
        share = counts.max() / idx.size
        pure += int(counts.max()) if major >= 0 else 0
        if share < MIXED_PURITY or major < 0:
            mixed += 1
        elif major >= 0:
            tn = true_planes[major, :3]
            ang = np.degrees(np.arccos(min(abs(float(tn @ normal)), 1.0)))
            off = abs(float(centroids[major] @ normal + d))
            if ang <= RECOVER_ANGLE_DEG and off <= RECOVER_OFFSET_M:
                recovered.add(major)
    return {"n_planes": len(found), "rms_m": float(np.sqrt(sq / cnt)) if cnt else None,
            "assigned_share": float(assigned.mean()),
            "structured_assigned_share": float(assigned[structured].mean()),
            "purity": pure / cnt if cnt else None, "mixed_planes": mixed,
            "true_planes": int(true_planes.shape[0]), "true_planes_recovered": len(recovered)}


def stripcal(xyz):
    """extract_planes on two strips made of alternate points; [(normal, d, global indices)]."""
    from plugin.core.planes.match import extract_planes
    from plugin.core.planes.model import PlaneParams

    parts = [np.arange(0, xyz.shape[0], 2), np.arange(1, xyz.shape[0], 2)]
    sig = [np.tile(SIGMA, (p.size, 1)) for p in parts]
    planes = extract_planes([xyz[p] for p in parts], sig, PlaneParams())
    return [(np.asarray(p.normal, float), float(p.d),
             np.concatenate([parts[k][np.asarray(m, np.int64)] for k, m in p.members.items()])) for p in planes]


def open3d_planes(xyz, params=None, knn=OPEN3D_KNN):
    """Open3D: estimate normals, detect planar patches, points assigned to the first box."""
    import open3d as o3d

    centre = xyz.mean(axis=0)
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(xyz - centre)
    search = o3d.geometry.KDTreeSearchParamKNN(knn=knn)
    pc.estimate_normals(search)
    boxes = pc.detect_planar_patches(search_param=search, **(params or OPEN3D_PARAMS))
    taken = np.zeros(xyz.shape[0], bool)
    out = []
    for b in boxes:
        idx = np.asarray(b.get_point_indices_within_bounding_box(pc.points), dtype=np.int64)
        idx = idx[~taken[idx]]
        taken[idx] = True
        normal = np.asarray(b.R)[:, 2].copy()
        if normal[2] < 0:
            normal = -normal
        c = np.asarray(b.center) + centre
        out.append((normal, -float(normal @ c), idx))
    return out


def _timed(fn, xyz):
    t = time.perf_counter()
    found = fn(xyz)
    return time.perf_counter() - t, found


def open3d_available():
    try:
        import open3d  # noqa: F401
    except ImportError as exc:
        return f"open3d unavailable ({exc}); pip install -r bench/requirements.txt"
    return None


def run(sizes, progress=print, scale=1.0):
    """One row per size; ``scale`` shrinks the scene (tiny smoke runs keep a usable density)."""
    rows = []
    missing = open3d_available()
    for n in sizes:
        xyz, label, true_planes = synth.plane_scene(n, scale=scale)
        t, found = _timed(stripcal, xyz)
        ours = {"seconds": t, "s_per_million": t * 1e6 / n, **quality(xyz, label, true_planes, found)}
        row = {"n_points": n, "stripcal": ours}
        progress(f"  planes {n:,} points: StripCal {t:.1f} s, {ours['n_planes']} planes, "
                 f"{ours['true_planes_recovered']}/{ours['true_planes']} true planes, RMS {ours['rms_m']}")
        if missing:
            row["open3d"] = {"status": missing}
        else:
            t, found = _timed(open3d_planes, xyz)
            o3 = {"seconds": t, "s_per_million": t * 1e6 / n, **quality(xyz, label, true_planes, found)}
            row["open3d"] = o3
            row["ratio_time"] = o3["seconds"] / ours["seconds"]
            row["quality_no_worse"] = bool(ours["true_planes_recovered"] >= o3["true_planes_recovered"]
                                           and (ours["purity"] or 0) >= (o3["purity"] or 0) - 0.01)
            progress(f"  planes {n:,} points: Open3D {t:.1f} s, {o3['n_planes']} planes, "
                     f"{o3['true_planes_recovered']}/{o3['true_planes']} true planes, RMS {o3['rms_m']}")
        rows.append(row)
    return {"reference": "Open3D detect_planar_patches (with estimate_normals) on the same cloud",
            "ratio_definition": "Open3D time / StripCal time (> 1: StripCal faster)",
            "target": f"<= {TARGET_S_PER_MILLION} s per million points; quality no worse than Open3D",
            "open3d_params": dict(OPEN3D_PARAMS, knn=OPEN3D_KNN), "open3d": missing or "ok", "rows": rows,
            "meets_target": all(r["stripcal"]["s_per_million"] <= TARGET_S_PER_MILLION
                                and r.get("quality_no_worse", True) for r in rows)}
