"""The load stage: strips, trajectory and CRS read and checked before any heavy work."""

import hashlib
import os
from dataclasses import dataclass, field

import numpy as np

from ..core.arrays import unique_inverse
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


#: bytes read (and hashed) at a time by :func:`sha256`
HASH_BLOCK = 4 << 20


def sha256(path, progress=None):
    """The SHA-256 (hex) of a file, read HASH_BLOCK bytes at a time into one buffer (hashlib
    lets other threads run while it hashes them); ``progress`` told and asked to cancel as it
    goes (a real flight's inputs are tens of GB)."""
    progress = ensure(progress)
    size = max(os.path.getsize(path), 1)
    h = hashlib.sha256()
    buf = bytearray(HASH_BLOCK)
    view = memoryview(buf)
    done = 0
    with open(path, "rb") as fh:
        while True:
            k = fh.readinto(buf)
            if not k:
                break
            h.update(view[:k])
            done += k
            progress.update(done / size)
            progress.check()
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
    timings: dict = field(default_factory=dict)  # seconds: imports_s, strips_s, trajectory_s, checksums_s


def input_files(cfg):
    files = list(dict.fromkeys(cfg["strips"]))
    for extra in (cfg.get("trajectory"), cfg["planes"].get("regions"), cfg["planes"].get("control"),
                  cfg.get("calibration")):
        if extra:
            files.append(extra)
    return files


def describe_inputs(paths, progress=None):
    """[{path, size, sha256}] of the input files there are (the report's provenance), hashed on
    threads (files of a flight in parallel), with progress and cancel."""
    from ..core.progress import threaded

    files = [p for p in paths if os.path.isfile(p)]
    sizes = [os.path.getsize(p) for p in files]
    sums = threaded([lambda sub, p=p: sha256(p, sub) for p in files], progress, weights=sizes,
                    message="checksums of the inputs")
    return [{"path": os.path.abspath(p), "size": n, "sha256": h} for p, n, h in zip(files, sizes, sums)]


def read_strips(cfg, paths=None, progress=None, points=True, crs=None, thin=None, near_others=None):
    """The configured strips (or ``paths``) read with the set-up's splitting and CRS override:
    Strips with their points, or (``points=False``) only their header and time range.
    ``thin`` (metres, > 0) keeps one point per square column of that size of each chunk read
    (:class:`~..core.io.thin.GridThinner`); thinned reads keep only where another file can
    overlap (``near_others``, by default unless the strips are split by point source or
    control planes, which one strip may see alone, are given)."""
    from ..core.io import las as lasio

    paths = cfg["strips"] if paths is None else paths
    if not points:
        return lasio.read_time_ranges(paths, split_by_point_source=cfg["split_by_point_source"],
                                      crs=crs or cfg["crs"], progress=progress, scanner_channel=cfg["scanner_channel"])
    grid = None
    if thin:
        from ..core.io.thin import GridThinner

        grid = GridThinner(float(thin))
        if near_others is None:
            near_others = not cfg["split_by_point_source"] and not cfg["planes"].get("control")
    return lasio.read_strips(paths, split_by_point_source=cfg["split_by_point_source"], crs=crs or cfg["crs"],
                             progress=progress, split_by_time_gap_s=cfg["split_by_time_gap_s"], thin=grid,
                             near_others=bool(grid) and bool(near_others), scanner_channel=cfg["scanner_channel"])


def file_warnings(strips):
    """What reading the strips' files found (CRS fallbacks, splits, extra records...), once each."""
    return list(dict.fromkeys(w for s in strips for w in s.info.warnings))


def strips_crs(strips, cfg):
    """The CrsTransformer of the strips (the --crs override or their files' CRS, with the set-up's
    vertical_crs); a CrsError names the file whose CRS it is."""
    from ..core.errors import CrsError
    from ..core.io import las as lasio

    crs_wkt = lasio.require_crs(strips, cfg["crs"])
    try:
        return CrsTransformer(crs_wkt, vertical=cfg["vertical_crs"])
    except CrsError as exc:
        if cfg["crs"] or str(exc).startswith(strips[0].path):
            raise
        raise CrsError(f"{strips[0].path}: {exc}") from None


def load_inputs(cfg, progress=None, need_trajectory=True, points=True, describe=True, thin=None):
    """Strips, trajectory, CRS and the a priori sensor. ``points=False`` keeps only each strip's
    header and time range (the streaming production step needs no points in memory);
    ``describe=False`` leaves out the inputs' sizes and sha256 (``files``); ``thin`` as in
    :func:`read_strips`."""
    from ..core.io.trajectory import read_trajectory

    import time

    from ..core.io import las as lasio

    progress = ensure(progress)
    require(cfg, "strips")
    timings = {}
    t = time.perf_counter()
    lasio.load_reader()
    timings["imports_s"] = time.perf_counter() - t   # start-up, apart from the reading
    t = time.perf_counter()
    strips = read_strips(cfg, progress=progress.sub(0.0, 0.8), points=points, thin=thin)
    timings["strips_s"] = time.perf_counter() - t
    crs = strips_crs(strips, cfg)
    traj = None
    if need_trajectory:
        require(cfg, "trajectory")
        progress.update(0.85, "reading the trajectory")
        t = time.perf_counter()
        traj = read_trajectory(cfg["trajectory"], fmt=cfg["trajectory_format"], strip_crs=crs,
                               **(cfg["trajectory_ascii"] or {}))
        timings["trajectory_s"] = time.perf_counter() - t
        if points:
            require_near_trajectory(strips, traj, crs)
    files = []
    if describe:
        progress.update(0.9, "checksums of the inputs")
        t = time.perf_counter()
        files = describe_inputs(input_files(cfg), progress.sub(0.9, 1.0))
        timings["checksums_s"] = time.perf_counter() - t
    progress.update(1.0, f"read {len(strips)} strips")
    return Inputs(strips=strips, trajectory=traj, crs=crs, sensor=sensor_from_config(cfg),
                  files=files, warnings=list(crs.warnings) + file_warnings(strips), timings=timings)


#: farther than this from every trajectory position a point cannot have been scanned from it
MAX_RANGE_M = 20_000.0


def require_near_trajectory(strips, traj, crs, max_range_m=MAX_RANGE_M, max_points=200_000):
    """GeometryError, at reading time, when points lie farther than ``max_range_m`` (horizontally)
    from every position of the trajectory: corrupt coordinates, a wrong CRS or another flight's
    trajectory. Checked on a sample of each strip's points against the trajectory every 0.5 s."""
    from scipy.spatial import cKDTree

    step = max(1, int(round(0.5 / max(float(np.median(np.diff(traj.time))), 1e-6))))
    lat, lon = traj.lat[::step], traj.lon[::step]
    try:
        with np.errstate(all="ignore"):
            e, n = crs.from_geodetic(lat, lon)
    except Exception:  # noqa: BLE001 - a CRS PROJ cannot place the trajectory in: said by the stages
        return
    ok = np.isfinite(e) & np.isfinite(n)
    if not ok.any():
        return
    tree = cKDTree(np.column_stack([e[ok], n[ok]]) * crs.unit_m)
    for s in strips:
        if not s.n:
            continue
        k = max(1, s.n // max_points)
        far = far_from(tree, s.x[::k] * crs.unit_m, s.y[::k] * crs.unit_m, max_range_m)
        if far.any():
            share = far.mean()
            i = int(np.argmax(far)) * k
            raise GeometryError(
                f"{s.path} ({s.name}): {100 * share:.3g}% of its points lie more than {max_range_m / 1000:g} km from "
                f"every position of the trajectory {traj.source or ''} (e.g. point {i:,} at x {s.x[i]:.3f}, y "
                f"{s.y[i]:.3f} in {crs.describe()['name']}): corrupt coordinates, a wrong CRS (--crs) or the "
                "trajectory of another flight")


#: points are judged by square cells of this size (metres) first: a cell whose centre lies
#: within the range less half the cell's diagonal of a position holds only points within range
NEAR_CELL_M = 500.0


def far_from(tree, x, y, max_range_m, cell_m=NEAR_CELL_M):
    """Mask of the points ``x``, ``y`` (metres) farther than ``max_range_m`` from every point of
    the cKDTree ``tree``: one query per occupied cell, then one per point of the cells that
    their centre does not clear (the same answer as querying every point, in a fraction of
    the time: the points of a strip fill few cells)."""
    cx, cy = np.floor(x / cell_m), np.floor(y / cell_m)
    x0, y0 = cx.min(), cy.min()
    nx, ny = cx.max() - x0 + 1.0, cy.max() - y0 + 1.0
    if not nx * ny < 2.0 ** 31:                     # far-flung (corrupt) coordinates: every point
        d, _ = tree.query(np.column_stack([x, y]), distance_upper_bound=max_range_m)
        return ~np.isfinite(d)
    key = (cx - x0).astype(np.int64) * int(ny) + (cy - y0).astype(np.int64)
    occupied, inverse = unique_inverse(key, int(nx * ny))
    centres = (np.column_stack([occupied // int(ny) + x0, occupied % int(ny) + y0]) + 0.5) * cell_m
    d, _ = tree.query(centres, distance_upper_bound=max_range_m - cell_m * np.sqrt(0.5))
    rows = np.flatnonzero(~np.isfinite(d)[inverse])
    far = np.zeros(key.size, bool)
    if rows.size:
        d, _ = tree.query(np.column_stack([x[rows], y[rows]]), distance_upper_bound=max_range_m)
        far[rows] = ~np.isfinite(d)
    return far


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
    exactly the points that reconstruction left out, instead of bridging the gap. Its
    ``kinematics`` is ``traj.kinematics`` under the same rule."""
    long_gap = np.diff(traj.time) > max_gap_s

    def in_gap(t):
        t = np.asarray(t, dtype=float).ravel()
        i = np.clip(np.searchsorted(traj.time, t, side="right") - 1, 0, traj.n - 2)
        return long_gap[i]

    def interpolate(t):
        st = traj.interpolate(t)
        if long_gap.any():
            st.valid = st.valid & ~in_gap(t)
        return st

    def kinematics(t):
        pos, att, ok = traj.kinematics(t)
        return pos, att, (ok & ~in_gap(t)) if long_gap.any() else ok

    interpolate.kinematics = kinematics
    return interpolate


def single_strip_hint(strips):
    """What to do when only one strip was given (a file of several lines, or a single line)."""
    if len(strips) == 1:
        s = strips[0]
        ids = np.unique(s.point_source) if s.point_source is not None and s.n else np.empty(0)
        if ids.size == 1 and int(ids[0]) == 0:
            return ("give the other strips of the flight, or, if the file holds several flight lines without "
                    "point source ids, split it at the time gaps between them with --split-by-time-gap SECONDS")
        if ids.size > 1:
            return (f"the file holds point source ids {', '.join(map(str, ids[:8].tolist()))} but is taken whole: "
                    "split it with --split-by-point-source")
    return "give the other strips of the flight"


def require_overlap(strips, cell_m=10.0, max_points=200_000, unit_m=1.0):
    """GeometryError, before any heavy work, when calibration cannot have a tie plane: a single
    strip, or no two strips whose points share ground (coarse occupancy grid of ``cell_m``
    metres; ``unit_m``: metres per CRS unit)."""
    from ..core.qc import overlap_pairs

    if len(strips) < 2:
        what = f"a single strip ({strips[0].name})" if strips else "no strip"
        raise GeometryError(f"{what}: calibration needs at least two overlapping strips (tie planes are "
                            f"surfaces seen by two or more strips); {single_strip_hint(strips)}")
    # cell in the strips' CRS units (unit_m metres each)
    cell = cell_m / unit_m
    xy = [np.column_stack([s.x[::max(1, s.n // max_points)], s.y[::max(1, s.n // max_points)]]) for s in strips]
    if overlap_pairs(xy, [s.name for s in strips], cell_size=cell, min_overlap_m2=cell * cell):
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
    progress = ensure(progress)
    strips = read_strips(cfg, progress=progress.sub(0.0, 0.8))
    crs_wkt = cfg["crs"] or next((s.crs_wkt for s in strips if s.crs_wkt), None)
    out = {"crs_wkt": crs_wkt, "footprints": [], "flight_lines": [], "warnings": file_warnings(strips)}
    for s in strips:
        out["footprints"].append({"name": s.name, "polygon": footprint(s.x, s.y), "n_points": s.n})
    if cfg.get("trajectory") and crs_wkt:
        from ..core.io.trajectory import read_trajectory

        crs = CrsTransformer(crs_wkt, vertical=cfg["vertical_crs"])
        traj = read_trajectory(cfg["trajectory"], fmt=cfg["trajectory_format"], strip_crs=crs,
                               **(cfg["trajectory_ascii"] or {}))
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
