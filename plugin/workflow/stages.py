"""The pipeline's stages, in the order data flows: load, reconstruct, find planes, adjust.

Each stage is a plain function of the validated config (``core/config.py``) and the
previous stage's result; the commands in ``plugin/commands/`` chain them. No qgis here.
"""

import hashlib
import os
from dataclasses import dataclass, field

import numpy as np

from ..core.geo.crs import CrsTransformer
from ..core.geo.ellipsoid import ecef_to_geodetic
from ..core.geo.frames import LocalFrame
from ..core.geo.sensor import SensorModel
from ..core.errors import ConfigError, GeometryError
from ..core.progress import ensure


# --- configuration -> core objects -------------------------------------------------
def sensor_from_config(cfg):
    """The a priori sensor model (core units)."""
    return SensorModel.from_degrees(
        lever_arm=cfg["lever_arm"],
        mounting_deg=cfg["mounting_deg"],
        boresight_deg=cfg["boresight_deg"],
        range_bias=cfg["range_bias_m"],
        range_scale=cfg["range_scale"],
        scan_angle_bias_deg=cfg["scan_angle_bias_deg"],
    )


#: config parameter name -> (unit conversion factor user->core)
_USER_UNIT = {
    "boresight_roll": np.pi / 180, "boresight_pitch": np.pi / 180, "boresight_heading": np.pi / 180,
    "scan_angle_bias": np.pi / 180, "range_bias": 1.0, "lever_x": 1.0, "lever_y": 1.0, "lever_z": 1.0,
    "range_scale": 1.0,
}


def param_specs(cfg):
    """config['estimate'] -> {name: adjustment.ParamSpec} in core units."""
    from ..core.adjustment.problem import ParamSpec

    out = {}
    for name, mode in cfg["estimate"].items():
        f = _USER_UNIT[name]
        if isinstance(mode, dict):
            value = None if mode.get("prior") is None else mode["prior"] * f
            out[name] = ParamSpec(mode="prior", value=value, sigma=mode["sigma"] * f)
        else:
            out[name] = ParamSpec(mode=mode)
    return out


def sigmas_from_config(cfg):
    s = cfg["sigmas"]
    d2r = np.pi / 180
    return {
        "position_h": s["position_m"],
        "position_v": s["position_vertical_m"] if s["position_vertical_m"] is not None else s["position_m"],
        "roll_pitch": s["attitude_deg"] * d2r,
        "heading": (s["heading_deg"] if s["heading_deg"] is not None else s["attitude_deg"]) * d2r,
        "range": s["range_m"],
        "scan_angle": s["scan_angle_deg"] * d2r,
        "position_noise": s["position_noise_m"],
        "attitude_noise": s["attitude_noise_deg"] * d2r,
    }


def require(cfg, *keys):
    for k in keys:
        v = cfg.get(k)
        if v is None or v == [] or v == "":
            flag = {"strips": "--strips", "trajectory": "--trajectory", "out": "--out",
                    "calibration": "--calibration"}.get(k, k)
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


def load_inputs(cfg, progress=None, need_trajectory=True, points=True):
    """Strips, trajectory, CRS and the a priori sensor. ``points=False`` keeps only each strip's
    header and time range (the streaming production step needs no points in memory)."""
    from ..core.io import las as lasio
    from ..core.io.trajectory import read_trajectory

    progress = ensure(progress)
    require(cfg, "strips")
    read = lasio.read_strips if points else lasio.read_time_ranges
    strips = read(cfg["strips"], split_by_point_source=cfg["split_by_point_source"],
                  crs=cfg["crs"], progress=progress.sub(0.0, 0.8))
    crs_wkt = lasio.require_crs(strips, cfg["crs"])
    crs = CrsTransformer(crs_wkt)
    traj = None
    if need_trajectory:
        require(cfg, "trajectory")
        progress.update(0.85, "reading the trajectory")
        traj = read_trajectory(cfg["trajectory"], fmt=cfg["trajectory_format"], **(cfg["trajectory_ascii"] or {}))
    progress.update(1.0, f"read {len(strips)} strips")
    warnings = [crs.warning] if crs.warning else []
    return Inputs(strips=strips, trajectory=traj, crs=crs, sensor=sensor_from_config(cfg),
                  files=describe_inputs(input_files(cfg)), warnings=warnings)


# --- reconstruct -------------------------------------------------------------------
def reconstruct_all(cfg, inputs, progress=None):
    from ..core.reconstruction import reconstruct

    progress = ensure(progress)
    obs = []
    n = len(inputs.strips)
    for k, strip in enumerate(inputs.strips):
        progress.check()
        o = reconstruct(strip, inputs.trajectory, inputs.sensor, inputs.crs,
                        time_system=cfg["time_system"], gps_week=cfg["gps_week"],
                        time_offset_s=cfg["time_offset_s"], max_gap_s=cfg["max_gap_s"],
                        progress=progress.sub(k / n, (k + 1) / n))
        obs.append(o)
        progress.update((k + 1) / n, f"reconstructed {strip.name}")
    return obs


def block_frame(obs_list):
    """Local ENU frame at the centre of all valid points."""
    centres = [o.point_ecef[o.valid].mean(axis=0) for o in obs_list if np.any(o.valid)]
    if not centres:
        raise GeometryError("no point lies inside the trajectory's time span")
    lat, lon, h = ecef_to_geodetic(np.mean(centres, axis=0)[None])
    return LocalFrame(float(lat[0]), float(lon[0]), float(h[0]))


def point_sigmas(o, frame, sig):
    """Per-point *random* standard deviations (E, N, U) in frame L, by propagating the range
    and scan-angle noise through the geo-referencing: the scatter a plane fit sees (seed 3.3).

    The trajectory's errors are left out on purpose: over the second or so in which a strip
    scans one surface they are nearly constant, so they shift a plane rather than scatter it
    (the adjustment models them separately). Including them would let curved terrain pass
    as planar."""
    st = np.abs(np.sin(o.theta))
    ct = np.abs(np.cos(o.theta))
    across = o.rho * sig["scan_angle"]                 # across the beam, in the scan plane
    horiz = np.hypot(sig["range"] * st, across * ct)
    vert = np.hypot(sig["range"] * ct, across * st)
    return np.column_stack([horiz, horiz, vert])


# --- planes ------------------------------------------------------------------------
def plane_params(cfg):
    from ..core.planes.model import PlaneParams

    return PlaneParams.from_config(cfg["planes"])


def local_points(obs_list, frame):
    """Each strip's points in frame L (NaN rows for points outside the trajectory)."""
    return [frame.from_ecef(o.point_ecef) for o in obs_list]


def find_planes(cfg, inputs, obs_list, frame, progress=None):
    """Tie planes from the configured source(s) plus control planes, joined with priority
    control > regions > auto (no point in two planes); GeometryError when none is found."""
    from ..core.planes.control import read_control_planes
    from ..core.planes.match import combine_planes, extract_planes
    from ..core.planes.regions import planes_from_regions
    from ..core.planes.control import attach_control

    progress = ensure(progress)
    params = plane_params(cfg)
    src = cfg["planes"]["source"]
    xyz = local_points(obs_list, frame)
    sig = sigmas_from_config(cfg)
    names = [s.name for s in inputs.strips]
    xy_crs = [np.column_stack([s.x, s.y]) for s in inputs.strips]
    auto, drawn, control = [], [], []
    if src in ("auto", "both"):
        valid = [o.valid for o in obs_list]
        xyz_v = [x[v] for x, v in zip(xyz, valid)]
        sigma_v = [point_sigmas(o.subset(o.valid), frame, sig) for o in obs_list]
        auto = extract_planes(xyz_v, sigma_v, params, progress=progress.sub(0.0, 0.9))
        # member indices refer to the valid subset: map back to strip indices
        idx = [np.flatnonzero(v) for v in valid]
        for p in auto:
            p.members = {k: idx[k][m] for k, m in p.members.items()}
    if src in ("regions", "both"):
        drawn = planes_from_regions(cfg["planes"]["regions"], xyz, xy_crs, inputs.crs.wkt,
                                       height_range=cfg["planes"]["height_range"], params=params,
                                       z_crs=[s.z for s in inputs.strips], strip_names=names)
    if cfg["planes"]["control"]:
        known = read_control_planes(cfg["planes"]["control"], frame, inputs.crs.wkt,
                                       fixed=cfg["planes"]["control_mode"] == "fixed")
        control = attach_control(known, xyz, params, xy_crs=xy_crs, strip_names=names,
                                         progress=progress)
    found = combine_planes(xyz, control, drawn, auto)
    progress.update(1.0, f"{len(found)} planes")
    if not found:
        raise GeometryError(
            "no tie planes found in the strip overlaps: the strips may not overlap, or the scene has no planar "
            f"surfaces within planes.max_sigma_m = {cfg['planes']['max_sigma_m']} m; draw regions or relax it")
    return found


# --- adjustment problem ----------------------------------------------------------------
def build_problem(cfg, inputs, obs_list, planes, frame, seed=0):
    """The AdjustmentProblem: a spatially spread sample of each plane's points per strip."""
    from ..core.adjustment.problem import AdjustmentProblem, PlaneInit

    rng = np.random.default_rng(seed)
    maxp = cfg["planes"]["max_points_per_plane_strip"]
    cols = {k: [] for k in ("strip", "plane", "idx")}
    inits = []
    for j, p in enumerate(planes):
        inits.append(PlaneInit(normal=np.asarray(p.normal, float), d=float(p.d), control=p.control,
                               plane_id=p.plane_id))
        for k in sorted(p.members):
            sel = p.sample(k, maxp, rng)
            cols["strip"].append(np.full(sel.size, k))
            cols["plane"].append(np.full(sel.size, j))
            cols["idx"].append(sel)
    strip = np.concatenate(cols["strip"]).astype(np.int64)
    plane = np.concatenate(cols["plane"]).astype(np.int64)
    idx = np.concatenate(cols["idx"]).astype(np.int64)
    gather = {name: [] for name in ("pos", "lat", "lon", "roll", "pitch", "heading", "rho", "theta", "pid")}
    for k, o in enumerate(obs_list):
        m = strip == k
        i = idx[m]
        gather["pos"].append(o.pos_ecef[i])
        for name in ("lat", "lon", "roll", "pitch", "heading", "rho", "theta"):
            gather[name].append(getattr(o, name)[i])
        gather["pid"].append(o.index[i] + k * 10 ** 10)
    order = np.concatenate([np.flatnonzero(strip == k) for k in range(len(obs_list))])
    # arrays gathered strip by strip: reorder strip/plane to the same order
    strip, plane, idx = strip[order], plane[order], idx[order]
    cat = {k: np.concatenate(v) for k, v in gather.items()}
    return AdjustmentProblem(
        sensor=inputs.sensor,
        pos=frame.from_ecef(cat["pos"]),
        r_nl=frame.r_n2l(cat["lat"], cat["lon"]),
        roll=cat["roll"], pitch=cat["pitch"], heading=cat["heading"],
        rho=cat["rho"], theta=cat["theta"],
        strip=strip, plane=plane, planes=inits,
        sigmas=sigmas_from_config(cfg), params=param_specs(cfg),
        strip_offsets=cfg["strip_offsets"], strip_offsets_free=cfg["strip_offsets_free"], n_strips=len(obs_list),
        point_id=cat["pid"], strip_names=[s.name for s in inputs.strips],
    ), idx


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
    extents = "; ".join(f"{s.name} x {b[0]:.1f}..{b[2]:.1f}, y {b[1]:.1f}..{b[3]:.1f}"
                        for s in strips for b in [s.bounds()])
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
