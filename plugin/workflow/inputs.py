"""The load stage: strips, trajectory and CRS read and checked before any heavy work."""

import hashlib
import os
from dataclasses import dataclass, field

import numpy as np

from ..core.errors import ConfigError, GeometryError
from ..core.geo.crs import CrsTransformer
from ..core.options import option
from ..core.progress import ensure
from .settings import sensor_from_config


def require(cfg, *keys):
    for k in keys:
        v = cfg.get(k)
        if v is None or v == [] or v == "":
            flag = option(k).cli or k
            raise ConfigError(k, f"missing: give {flag} (or '{k}' in the --config file)")


def sha256(path, limit=None):
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# --- load ----------------------------------------------------------------------------
@dataclass
class Inputs:
    strips: list
    trajectory: object
    crs: object           # CrsTransformer
    sensor: object        # a priori SensorModel
    files: list = field(default_factory=list)   # [{"path", "sha256", "size"}]
    warnings: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)  # seconds: strips_s, trajectory_s, checksums_s


def input_files(cfg):
    files = list(dict.fromkeys(cfg["strips"]))
    for extra in (cfg.get("trajectory"), cfg["planes"].get("regions"), cfg["planes"].get("control"),
                  cfg.get("calibration")):
        if extra:
            files.append(extra)
    return files


def describe_inputs(paths):
    out = []
    for p in paths:
        if os.path.isfile(p):
            out.append({"path": os.path.abspath(p), "size": os.path.getsize(p), "sha256": sha256(p)})
    return out


def load_inputs(cfg, progress=None, need_trajectory=True, points=True, thin=None):
    """Strips, trajectory, CRS and the a priori sensor. ``points=False`` keeps only each strip's
    header and time range (the streaming production step needs no points in memory); ``thin``
    (metres, > 0) keeps one point per cube of that size of each chunk read
    (:class:`~..core.io.thin.GridThinner`)."""
    from ..core.io import las as lasio
    from ..core.io.trajectory import read_trajectory

    import time

    progress = ensure(progress)
    require(cfg, "strips")
    timings = {}
    t = time.perf_counter()
    if not points:
        strips = lasio.read_time_ranges(cfg["strips"], split_by_point_source=cfg["split_by_point_source"],
                                        crs=cfg["crs"], progress=progress.sub(0.0, 0.8))
    else:
        from ..core.io.thin import GridThinner

        # thinned reads keep only where another file can overlap, unless control planes (which
        # one strip may see alone) are given
        near = bool(thin) and not cfg["split_by_point_source"] and not cfg["planes"].get("control")
        strips = lasio.read_strips(cfg["strips"], split_by_point_source=cfg["split_by_point_source"],
                                   crs=cfg["crs"], progress=progress.sub(0.0, 0.8),
                                   thin=GridThinner(float(thin)) if thin else None, near_others=near)
    timings["strips_s"] = time.perf_counter() - t
    crs_wkt = lasio.require_crs(strips, cfg["crs"])
    crs = CrsTransformer(crs_wkt)
    traj = None
    if need_trajectory:
        require(cfg, "trajectory")
        progress.update(0.85, "reading the trajectory")
        t = time.perf_counter()
        traj = read_trajectory(cfg["trajectory"], fmt=cfg["trajectory_format"], **(cfg["trajectory_ascii"] or {}))
        timings["trajectory_s"] = time.perf_counter() - t
    progress.update(0.9, "checksums of the inputs")
    t = time.perf_counter()
    files = describe_inputs(input_files(cfg))
    timings["checksums_s"] = time.perf_counter() - t
    progress.update(1.0, f"read {len(strips)} strips")
    warnings = [crs.warning] if crs.warning else []
    return Inputs(strips=strips, trajectory=traj, crs=crs, sensor=sensor_from_config(cfg),
                  files=files, warnings=warnings, timings=timings)


def time_converter(strip, traj, cfg):
    """gps_time (as stored in the strip's file) -> GPS week seconds, decided as reconstruct does;
    the function's ``notes`` say how the time system was decided when it was not plain."""
    from ..core.reconstruction import time_conversion

    conv, off = time_conversion(strip, traj, cfg["time_system"], cfg["gps_week"], cfg["time_offset_s"])

    def convert(t):
        return conv.apply(np.asarray(t, dtype=float) + off)

    convert.notes = list(conv.notes)
    return convert


def covered_interpolator(traj, max_gap_s):
    """``traj.interpolate`` whose ``valid`` is also False inside gaps between records longer than
    ``max_gap_s`` (the rule of :meth:`Trajectory.coverage`): correction then leaves unchanged
    exactly the points that reconstruction left out, instead of bridging the gap."""
    long_gap = np.diff(traj.time) > max_gap_s

    def interpolate(t):
        st = traj.interpolate(t)
        if long_gap.any():
            t = np.asarray(t, dtype=float).ravel()
            i = np.clip(np.searchsorted(traj.time, t, side="right") - 1, 0, traj.n - 2)
            st.valid = st.valid & ~long_gap[i]
        return st

    return interpolate


def require_overlap(strips, cell_m=10.0, max_points=200_000):
    """GeometryError, before any heavy work, when calibration cannot have a tie plane: a single
    strip, or no two strips whose points share ground (coarse occupancy grid of the strip CRS)."""
    from ..core.qc import overlap_pairs

    if len(strips) < 2:
        what = f"a single strip ({strips[0].name})" if strips else "no strip"
        raise GeometryError(f"{what}: calibration needs at least two overlapping strips (tie planes are "
                            "surfaces seen by two or more strips); give the other strips of the flight")
    xy = [np.column_stack([s.x[::max(1, s.n // max_points)], s.y[::max(1, s.n // max_points)]]) for s in strips]
    if overlap_pairs(xy, [s.name for s in strips], cell_size=cell_m, min_overlap_m2=cell_m * cell_m):
        return
    def bounds(s):   # a thinned strip holds only the points near the others: its file's header box then
        thinned = s.extra.get("points_read", s.n) != s.n or not s.n
        return (s.info.mins[0], s.info.mins[1], s.info.maxs[0], s.info.maxs[1]) if thinned else s.bounds()

    extents = "; ".join(f"{s.name} x {b[0]:.1f}..{b[2]:.1f}, y {b[1]:.1f}..{b[3]:.1f}"
                        for s in strips for b in [bounds(s)])
    raise GeometryError(f"the strips do not overlap ({extents} in their CRS): no surface is seen by two "
                        "strips, so there can be no tie plane; give strips of the same area")


def footprint(x, y, max_points=20000):
    """Convex hull of a strip's points (subsampled), closed ring [[x, y], ...]."""
    from scipy.spatial import ConvexHull, QhullError

    n = x.size
    if n < 3:
        return []
    step = max(1, n // max_points)
    pts = np.column_stack([x[::step], y[::step]])
    try:
        hull = ConvexHull(pts)
    except QhullError:
        return []
    ring = pts[hull.vertices]
    return np.vstack([ring, ring[:1]]).tolist()


def preview(cfg, progress=None):
    """Strip footprints and, with a trajectory, the flight line of each strip, in the strip CRS."""
    from ..core.io import las as lasio

    progress = ensure(progress)
    strips = lasio.read_strips(cfg["strips"], split_by_point_source=cfg["split_by_point_source"],
                               crs=cfg["crs"], progress=progress.sub(0.0, 0.8))
    crs_wkt = cfg["crs"] or next((s.crs_wkt for s in strips if s.crs_wkt), None)
    out = {"crs_wkt": crs_wkt, "footprints": [], "flight_lines": [], "warnings": []}
    for s in strips:
        out["footprints"].append({"name": s.name, "polygon": footprint(s.x, s.y), "n_points": s.n})
    if cfg.get("trajectory") and crs_wkt:
        from ..core.io.trajectory import read_trajectory

        traj = read_trajectory(cfg["trajectory"], fmt=cfg["trajectory_format"], **(cfg["trajectory_ascii"] or {}))
        crs = CrsTransformer(crs_wkt)
        for s in strips:
            try:
                conv = time_converter(s, traj, cfg)
            except Exception as exc:  # shown, not fatal, in a preview
                out["warnings"].append(f"{s.name}: {exc}")
                continue
            t = conv(np.array([s.gps_time.min(), s.gps_time.max()]))
            m = (traj.time >= t[0]) & (traj.time <= t[1])
            idx = np.flatnonzero(m)[:: max(1, int(m.sum() // 200))]
            if idx.size < 2:
                continue
            e, n = crs.from_geodetic(traj.lat[idx], traj.lon[idx])
            out["flight_lines"].append({"name": s.name, "line": np.column_stack([e, n]).tolist()})
    progress.update(1.0, "preview ready")
    return out
