"""The pipeline's stages, in the order data flows: reconstruct, find planes, adjust, correct, QC.

Each stage is a plain function of the validated set-up (``core/config.py``) and the previous
stage's result (the load stage is ``inputs.py``); the commands in ``commands/`` chain them.
"""

import os
from dataclasses import dataclass, replace

import numpy as np

from ..core.errors import GeometryError
from ..core.geo.frames import block_frame
from ..core.progress import ensure
from .calibration_file import sensor_from_json
from .inputs import covered_interpolator
from .settings import param_specs, plane_params, sigmas_from_config, trajectory_model


# --- reconstruct -------------------------------------------------------------------
#: points per strip of the full observations for consistency(), and of those kept for the
#: report (its flight lines and headings)
OBS_SAMPLE = 200_000
REPORT_SAMPLE = 5_000


@dataclass
class StripPoints:
    """What the later stages keep of one strip's reconstruction, per point of the (thinned)
    strip: its position in frame L (float32, NaN outside the trajectory), its random standard
    deviations (E, N, U, float32: :func:`point_sigmas`; None once the planes are found) and
    whether the trajectory covers it; the strip's time and coverage reports, the consistency()
    of a spread sample and part of that sample (every k-th point's full Observations, for the
    report's flight lines and headings)."""

    name: str
    xyz: np.ndarray
    sigma: np.ndarray
    valid: np.ndarray
    n_outside: int
    time_info: dict
    coverage: dict
    consistency: dict
    sample: object

    @property
    def n(self):
        return int(self.valid.size)


def reconstruct_all(cfg, inputs, frame, progress=None, release=False):
    """Each strip reconstructed chunk by chunk into :class:`StripPoints` (the full
    Observations of a chunk live only while it is worked on); strips on parallel threads,
    each with its own CRS transformer (PROJ's are not shared between threads). ``release``:
    each strip's x, y, z are given back (None) once it is reconstructed (see
    :func:`releases_coordinates`)."""
    from ..core.geo.crs import CrsTransformer
    from ..core.progress import threaded

    sig = sigmas_from_config(cfg)
    several = len(inputs.strips) > 1
    traj = inputs.trajectory
    traj.interpolate(traj.time[:1])     # its interpolant built once, before the threads share it

    def job(strip):
        def run(sink):
            crs = CrsTransformer(inputs.crs.wkt) if several else inputs.crs
            done = _reconstruct_strip(cfg, inputs, strip, frame, sig, sink, crs)
            if release:
                strip.x = strip.y = strip.z = None
            return done
        return run

    return threaded([job(s) for s in inputs.strips], progress, weights=[max(s.n, 1) for s in inputs.strips],
                    message="reconstructing the strips")


def reconstruct_observations(cfg, inputs, progress=None):
    """Each strip's full Observations (every pulse's range, scan angle and point), strip after
    strip: for inputs small enough to hold whole (the precision command's static scan, tests);
    calibrate streams through :func:`reconstruct_all`."""
    from ..core.reconstruction import reconstruct

    progress = ensure(progress)
    obs = []
    n = len(inputs.strips)
    for k, strip in enumerate(inputs.strips):
        progress.check()
        obs.append(reconstruct(strip, inputs.trajectory, inputs.sensor, inputs.crs,
                               time_system=cfg["time_system"], gps_week=cfg["gps_week"],
                               time_offset_s=cfg["time_offset_s"], max_gap_s=cfg["max_gap_s"],
                               progress=progress.sub(k / n, (k + 1) / n)))
        progress.update((k + 1) / n, f"reconstructed {strip.name}")
    return obs


def _reconstruct_strip(cfg, inputs, strip, frame, sig, progress, crs):
    from ..core.reconstruction import consistency, reconstruct_chunks

    if strip.n == 0:   # no point where another strip can overlap (thinned reads keep only those)
        e = _no_observations(strip.name)
        return StripPoints(name=strip.name, xyz=np.empty((0, 3), np.float32), sigma=np.empty((0, 3), np.float32),
                           valid=np.empty(0, bool), n_outside=0, time_info={"notes": [], "system": cfg["time_system"],
                                                                             "gps_week": cfg["gps_week"]},
                           coverage={}, consistency={"consistent": True, "n_points": 0}, sample=e)
    head, chunks = reconstruct_chunks(strip, inputs.trajectory, inputs.sensor, crs,
                                      time_system=cfg["time_system"], gps_week=cfg["gps_week"],
                                      time_offset_s=cfg["time_offset_s"], max_gap_s=cfg["max_gap_s"],
                                      progress=progress)
    n = strip.n
    step = max(1, -(-n // OBS_SAMPLE))
    xyz = np.full((n, 3), np.nan, np.float32)
    sigma = np.zeros((n, 3), np.float32)
    samples, where = [], []
    for sl, part in chunks:
        ok = part.valid
        xyz[sl][ok] = frame.from_ecef(part.point_ecef[ok])
        sigma[sl][ok] = point_sigmas(part.subset(ok), frame, sig)
        pick = np.arange((-sl.start) % step, sl.stop - sl.start, step)
        samples.append(part.subset(pick))
        where.append(pick + sl.start)
    sample = _concat_observations(samples, head, np.concatenate(where))
    cons = consistency(sample)
    sample = sample.subset(np.arange(0, sample.n, max(1, sample.n // REPORT_SAMPLE)))
    n_outside = int(n - np.count_nonzero(head.valid))
    return StripPoints(name=strip.name, xyz=xyz, sigma=sigma, valid=head.valid, n_outside=n_outside,
                       time_info=head.time_info, coverage=head.coverage, consistency=cons, sample=sample)


#: strips keeping more points than this together give their coordinates back once reconstructed
#: and read them again where later stages need them (the adjustment's sample, the QC): 24 bytes
#: a point (420 MB of the 8 x 20 M block's 17.6 M kept points) for two re-reads of the files
#: (about 10 s there)
RELEASE_MIN_POINTS = 8_000_000


def releases_coordinates(cfg, strips):
    """Whether the reconstruction gives the strips' x, y, z back once it has them in frame L:
    when they are many and no later stage reads them whole (drawn regions and control planes
    do). :func:`with_coordinates` reads them again where needed."""
    return (sum(s.n for s in strips) >= RELEASE_MIN_POINTS and cfg["planes"]["source"] not in ("regions", "both")
            and not cfg["planes"]["control"])


def with_coordinates(strips, rows, progress=None):
    """The Strips ``strips[k].subset(rows[k])``, with their x, y, z read again from the files
    where the reconstruction gave them back."""
    out = [s.subset(np.asarray(r, dtype=np.int64)) for s, r in zip(strips, rows)]
    released = [k for k, s in enumerate(strips) if s.x is None]
    for k, xyz in _xyz_from_files(strips, rows, released, progress=progress).items():
        out[k].x, out[k].y, out[k].z = xyz
    return out


def coordinates_at(strips, rows, progress=None):
    """(x, y, z) of each strip at its ``rows``: from the strip, or where the reconstruction gave
    them back (None) read again from its file."""
    out = [None if s.x is None else (s.x[r], s.y[r], s.z[r]) for s, r in zip(strips, rows)]
    released = [k for k, s in enumerate(strips) if s.x is None]
    for k, xyz in _xyz_from_files(strips, rows, released, progress=progress).items():
        out[k] = xyz
    return out


def _xyz_from_files(strips, rows, ks, file_of=None, progress=None):
    """{k: (x, y, z)} of the strips ``ks`` at their ``rows``, read from each strip's file (or
    from ``file_of[path]``, e.g. its corrected file): one streamed read per file for all its
    strips."""
    from ..core.io import las as lasio

    progress = ensure(progress)
    files = list(dict.fromkeys(strips[k].path for k in ks))
    out = {}
    for f, path in enumerate(files):
        mine = [k for k in ks if strips[k].path == path]
        file_index = {k: strips[k].index[np.asarray(rows[k], dtype=np.int64)] for k in mine}
        index = np.unique(np.concatenate(list(file_index.values())))
        xyz = lasio.read_points_at((file_of or {}).get(path, path), index,
                                   progress.sub(f / len(files), (f + 1) / len(files)))
        for k in mine:
            at = np.searchsorted(index, file_index[k])
            out[k] = (xyz["x"][at], xyz["y"][at], xyz["z"][at])
        del xyz
    return out


def _concat_observations(parts, head, where):
    """One Observations of the pieces ``parts`` (the points at positions ``where`` of the
    strip), with the strip's reports and scan-angle field from ``head``."""
    from dataclasses import fields

    from ..core.reconstruction import Observations

    kw = {}
    for f in fields(Observations):
        v = getattr(parts[0], f.name)
        kw[f.name] = np.concatenate([getattr(p, f.name) for p in parts]) if isinstance(v, np.ndarray) \
            else getattr(head, f.name)
    if head.scan_angle_las is not None:
        kw["scan_angle_las"] = head.scan_angle_las[where]
    out = Observations(**kw)
    out.n_outside = int(out.n - out.n_valid)
    return out


def observations_frame(obs_list):
    """Frame L at the centre of all points inside the trajectory (see geo.frames.block_frame)."""
    return block_frame([o.point_ecef[o.valid] for o in obs_list],
                       "no point lies inside the trajectory's time span")


def strips_frame(strips, crs):
    """Frame L at the centre of the strips' own coordinates."""
    return block_frame([crs.to_ecef([s.x.mean()], [s.y.mean()], [s.z.mean()]) for s in strips if s.n],
                       "the strips hold no points")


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


def find_planes(cfg, inputs, points, frame, progress=None):
    """Tie planes from the configured source(s) plus control planes, joined with priority
    control > regions > auto (no point in two planes); GeometryError when none is found.

    With the reconstruction (``points``, :class:`StripPoints` per strip) the points are the
    reconstructed ones inside the trajectory, with per-point accuracies propagated from the
    configured sigmas (handed over: each StripPoints' sigma is None afterwards); without
    (``None``) the strips' own coordinates with PlaneParams' default accuracies. Plane members
    index the points of ``inputs.strips``."""
    from ..core.planes.control import attach_control, read_control_planes
    from ..core.planes.match import combine_planes, extract_planes
    from ..core.planes.regions import planes_from_regions

    progress = ensure(progress)
    params = plane_params(cfg)
    src = cfg["planes"]["source"]
    strips = inputs.strips
    names = [s.name for s in strips]
    if points is None:
        xyz = [frame.from_ecef(inputs.crs.to_ecef(s.x, s.y, s.z)) for s in strips]
        valid = [np.ones(s.n, bool) for s in strips]
        sigma = None
    else:   # NaN rows for the points outside the trajectory
        xyz = [p.xyz for p in points]
        valid = [p.valid for p in points]
        sigma = [p.sigma for p in points]      # handed to the plane search: gone once each strip is segmented
        for p in points:
            p.sigma = None
    auto, drawn, control = [], [], []
    if src in ("auto", "both"):
        auto = extract_planes(xyz, sigma, params, progress=progress.sub(0.0, 0.9), valid=valid)
    xy_crs = None
    if src in ("regions", "both") or cfg["planes"]["control"]:
        xy_crs = [np.column_stack([s.x, s.y]) for s in strips]
    if src in ("regions", "both"):
        drawn = planes_from_regions(cfg["planes"]["regions"], xyz, xy_crs, inputs.crs.wkt,
                                    height_range=cfg["planes"]["height_range"], params=params,
                                    z_crs=[s.z for s in strips], strip_names=names,
                                    progress=progress.sub(0.9, 0.95))
    if cfg["planes"]["control"]:
        # control_mode "fixed" holds every control plane fixed; "weighted" keeps each file entry's own flag
        known = read_control_planes(cfg["planes"]["control"], frame, inputs.crs.wkt,
                                    fixed=True if cfg["planes"]["control_mode"] == "fixed" else None)
        control = attach_control(known, xyz, params, xy_crs=xy_crs, strip_names=names,
                                 progress=progress.sub(0.95, 1.0))
    found = combine_planes(xyz, control, drawn, auto)
    progress.update(1.0, f"{len(found)} planes")
    if not found:
        raise GeometryError(
            "no tie planes found in the strip overlaps: the strips may not overlap, or the scene has no planar "
            f"surfaces within planes.max_sigma_m = {cfg['planes']['max_sigma_m']} m; draw regions or relax it")
    return found


def sample_cap(planes, per_plane_strip, budget):
    """The largest sample per plane and strip (at most ``per_plane_strip``, at least 30) that
    keeps the adjustment's points within ``budget``."""
    sizes = np.array([len(m) for p in planes for m in p.members.values()], dtype=np.int64)
    cap = int(per_plane_strip)
    if sizes.size == 0 or np.minimum(sizes, cap).sum() <= budget:
        return cap
    lo, hi = 30, cap
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if np.minimum(sizes, mid).sum() <= budget:
            lo = mid
        else:
            hi = mid - 1
    return lo


def sample_observations(cfg, inputs, planes, seed=0, points=None, progress=None):
    """The adjustment's sample of each plane's points per strip (Plane.sample, at most
    planes.max_points_per_plane_strip, less when planes.max_adjustment_points asks: said on
    ``progress``) reconstructed in full: (Observations per strip of its sampled points,
    ascending in the strip, and the planes with members renumbered into them).
    :func:`build_problem` takes both as it would the whole strips and planes. With ``points``
    (the :class:`StripPoints`) each strip's time system is the one decided there."""
    import copy

    from ..core.reconstruction import reconstruct

    rng = np.random.default_rng(seed)
    pc = cfg["planes"]
    maxp = sample_cap(planes, pc["max_points_per_plane_strip"], pc["max_adjustment_points"])
    if maxp < pc["max_points_per_plane_strip"]:
        ensure(progress).info(f"{len(planes)} tie planes: the adjustment takes at most {maxp} points per plane and "
                              f"strip (planes.max_adjustment_points = {pc['max_adjustment_points']:,})")
    picked = [dict() for _ in inputs.strips]
    for j, p in enumerate(planes):
        for k in sorted(p.members):
            picked[k][j] = p.sample(k, maxp, rng)
    where = [np.unique(np.concatenate(list(picked[k].values()))) if picked[k] else np.empty(0, np.int64)
             for k in range(len(inputs.strips))]
    obs = []
    for k, sub in enumerate(with_coordinates(inputs.strips, where)):
        system, week = cfg["time_system"], cfg["gps_week"]
        if points is not None:
            system, week = points[k].time_info["system"], points[k].time_info["gps_week"]
        if sub.n == 0:
            obs.append(_no_observations(sub.name))
            continue
        obs.append(reconstruct(sub, inputs.trajectory, inputs.sensor, inputs.crs, time_system=system,
                               gps_week=week, time_offset_s=cfg["time_offset_s"], max_gap_s=cfg["max_gap_s"]))
    out = []
    for j, p in enumerate(planes):
        q = copy.copy(p)
        q.members = {k: np.searchsorted(where[k], picked[k][j]) for k in sorted(p.members)}
        q.uv = {}
        out.append(q)
    return obs, out


def _no_observations(name):
    from ..core.reconstruction import Observations

    e, e3 = np.empty(0), np.empty((0, 3))
    return Observations(strip=name, name=name, time=e, pos_ecef=e3, lat=e, lon=e, h=e, roll=e, pitch=e, heading=e,
                        rho=e, theta=e, along=e, point_ecef=e3, valid=np.empty(0, bool), index=np.empty(0, np.int64))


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
    gather = {name: [] for name in ("pos", "lat", "lon", "roll", "pitch", "heading", "rho", "theta", "time", "pid")}
    for k, o in enumerate(obs_list):
        m = strip == k
        i = idx[m]
        gather["pos"].append(o.pos_ecef[i])
        for name in ("lat", "lon", "roll", "pitch", "heading", "rho", "theta", "time"):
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
        rho=cat["rho"], theta=cat["theta"], time=cat["time"],
        strip=strip, plane=plane, planes=inits,
        sigmas=sigmas_from_config(cfg), params=param_specs(cfg),
        trajectory=trajectory_model(cfg, getattr(inputs.trajectory, "accuracy", None)), n_strips=len(obs_list),
        point_id=cat["pid"], strip_names=[s.name for s in inputs.strips],
    ), idx


#: trajectory records kept beyond each end of a strip's time span: the attitude spline there
#: equals the whole trajectory's to rounding (a not-a-knot end's influence falls 3.7x per record)
SPAN_MARGIN_RECORDS = 64


@dataclass
class CorrectionJob:
    """One file's correction, picklable for a worker process or a Dask worker (which reads the
    input and writes the output by path: storage they share)."""

    in_path: str
    out_path: str
    trajectory: object         # the Trajectory over the file's time span (and a margin)
    max_gap_s: float
    time_conversion: object    # core.io.timesystem.TimeConversion
    time_offset_s: float
    crs: tuple                 # CrsTransformer.source: (the CRS text, the vertical CRS set-up)
    apriori: object            # SensorModel, or {psid: SensorModel}
    new: object
    corrections: object        # TrajectoryCorrection, {psid: TrajectoryCorrection} or None
    frame: object
    chunk_size: int
    laz: object
    method: str
    kernel: str
    threads: int = None
    scanner_channel: int = None     # only that channel's points change (None: every point)


_CRS = {}


def correct_file(job, progress=None):
    """Run one :class:`CorrectionJob` (here, in a worker process or on a Dask worker): the
    correct_strip result."""
    from ..core.correction.engine import correct_strip
    from ..core.geo.crs import CrsTransformer

    crs = _CRS.get(job.crs)
    if crs is None:
        crs = _CRS[job.crs] = CrsTransformer(job.crs[0], vertical=job.crs[1])
    conv, off = job.time_conversion, job.time_offset_s

    def to_week_seconds(t):
        return conv.apply(np.asarray(t, dtype=float) + off)

    from ..core.correction.windows import WindowedTrajectory

    windows = WindowedTrajectory(job.trajectory, lambda sub: covered_interpolator(sub, job.max_gap_s))
    interpolate = windows.interpolate
    return correct_strip(job.in_path, job.out_path, interpolate, to_week_seconds, job.apriori, job.new, crs,
                         corrections=job.corrections, frame=job.frame, chunk_size=job.chunk_size, laz=job.laz,
                         method=job.method, kernel=job.kernel, threads=job.threads, progress=progress,
                         scanner_channel=job.scanner_channel)


#: what the worker processes of correct_file import once, before they are forked (parallel.prestart)
CORRECTION_PRELOAD = (__package__.rsplit(".", 1)[0] + ".core.correction.warm",)


def prestart_correction(cfg, n_files):
    """Start :func:`correct_all`'s worker processes' machinery now (parallel.prestart), while the
    command goes on reading its inputs."""
    from ..core import parallel

    parallel.prestart(correction_plan(cfg, n_files)[0], correct_file, n_files, preload=CORRECTION_PRELOAD)


def _span_trajectory(traj, t0, t1):
    """The records covering [t0, t1] and SPAN_MARGIN_RECORDS more each side."""
    i0 = max(int(np.searchsorted(traj.time, t0, side="right")) - 1 - SPAN_MARGIN_RECORDS, 0)
    i1 = min(int(np.searchsorted(traj.time, t1, side="left")) + SPAN_MARGIN_RECORDS, traj.n - 1)
    if i1 - i0 < 1:
        return traj
    return traj.subset(float(traj.time[i0]), float(traj.time[i1]))


def correction_plan(cfg, n_files):
    """(parallel.Plan, threads per file) of correcting ``n_files`` files. apply spreads them
    (output.workers, output.scheduler); calibrate corrects here, on threads. output.workers is
    the cores apply uses: that many processes (at most one per file), each computing its file's
    blocks on its share of them as threads (None: the cores)."""
    from ..core import parallel

    out_cfg = cfg["output"]
    producing = cfg.get("command") == "apply"
    scheduler = out_cfg["scheduler"] if producing else None
    cores = (int(out_cfg["workers"]) or (os.cpu_count() or 1)) if producing else None
    plan = parallel.Plan(workers=1 if scheduler or not producing else min(parallel.local_workers(cores), n_files),
                         scheduler=scheduler)
    return plan, (None if plan.scheduler or cores is None else max(1, cores // plan.workers))


def correct_all(cfg, inputs, sensor_estimated_json, st, progress, trajectory_corrections=None, frame=None,
                reports=None):
    """Correct every input file once (all its strips) into st's corrected/ folder, the files on
    ``output.workers`` local processes or the Dask cluster at ``output.scheduler``.

    trajectory_corrections: optional TrajectoryCorrection per strip of ``inputs.strips`` (the
    calibration flight's own trajectory errors, as estimated; positions in frame L of
    ``frame``), applied per point. Points outside the trajectory (beyond its ends or in gaps
    longer than max_gap_s) are copied unchanged. ``reports`` (a list) receives per file
    correct_strip's result with "name", "input_offsets" and "time_notes" (see
    :func:`correction_warnings`)."""
    from ..core import parallel
    from ..core.reconstruction import time_conversion

    new = sensor_from_json(sensor_estimated_json)
    files = list(dict.fromkeys(s.path for s in inputs.strips))
    names = corrected_names(files, cfg)
    out_cfg = cfg["output"]
    plan, threads = correction_plan(cfg, len(files))
    jobs, notes, file_notes, firsts = [], [], [], []
    for path in files:
        in_file = [(i, s) for i, s in enumerate(inputs.strips) if s.path == path]
        strip = in_file[0][1]
        exact = all(s.gps_time.size for _i, s in in_file)
        if not exact:   # header-only strips (apply): the time system from the file's first and last points
            from ..core.correction.engine import time_probe

            strip = replace(strip, gps_time=time_probe(path, info=strip.info))
            in_file = [(i, strip) for i, _s in in_file]
        conv, off = time_conversion(strip, inputs.trajectory, cfg["time_system"], cfg["gps_week"],
                                    cfg["time_offset_s"])
        sensor_new, corrections, apriori = new, None, inputs.sensor
        said = []
        if names[path] != os.path.basename(path) and names[path] != corrected_name(path, cfg):
            said.append(f"{path}: written as corrected/{names[path]} (another input has the same name)")
        lines = trajectory_corrections is not None and any(s.line is not None for _i, s in in_file)
        if lines:   # the engine selects points by point source id: lines cut at time gaps share one
            said.append(f"{os.path.basename(path)}: its flight lines were cut at time gaps (no point source ids): "
                        "corrected with the calibrated sensor model only, without each line's own trajectory "
                        "offsets")
        elif trajectory_corrections is not None:
            per = {s.point_source_id: trajectory_corrections[i] for i, s in in_file}
            if strip.point_source_id is None:
                corrections = per[None]
            else:
                corrections = per
                sensor_new = {psid: new for psid in per}
                apriori = {psid: inputs.sensor for psid in per}
        times = np.array([f(s.gps_time) for _i, s in in_file for f in (np.nanmin, np.nanmax)]) if exact else None
        span = conv.apply(np.array([times.min(), times.max()]) + off) if exact else None
        # the span's records when the strips' times are known; else the whole trajectory (its windows
        # are interpolated only where points fall: correct_file)
        traj = inputs.trajectory if span is None else _span_trajectory(inputs.trajectory, *span)
        dst = st.path(os.path.join("corrected", names[path]))
        channel = cfg["scanner_channel"]
        others = sorted(set(strip.info.scanner_channels or ()) - {channel}) if channel is not None else []
        if others:
            said.append(f"{os.path.basename(path)}: only its scanner channel {channel}'s points were corrected; "
                        f"those of channel {', '.join(map(str, others))} are as they were (correct them in this "
                        "output with their own channel's calibration: apply --scanner-channel)")
        jobs.append(CorrectionJob(path, dst, traj, cfg["max_gap_s"], conv, off, inputs.crs.source, apriori, sensor_new,
                                  corrections, frame, out_cfg["chunk_size"], out_cfg["laz"],
                                  out_cfg["correction_method"], out_cfg["correction_kernel"], threads, channel))
        notes.append(list(conv.notes))
        file_notes.append(said)
        firsts.append(strip)
    _CRS.setdefault(inputs.crs.source, inputs.crs)
    if out_cfg["correction_method"] == "fast" and not plan.scheduler:
        from ..core.compiled.kernel import prepare

        prepare(out_cfg["correction_kernel"], sum(int(s.info.point_count) for s in firsts), progress)
    if plan.workers > 1 or plan.scheduler:
        progress.info(f"correcting {len(files)} files on {plan.where}")
    results = parallel.run(correct_file, jobs, plan, progress, names=[os.path.basename(p) for p in files],
                           preload=CORRECTION_PRELOAD)
    if reports is not None:
        for res, strip, note, said in zip(results, firsts, notes, file_notes):
            reports.append(dict(res, name=os.path.basename(strip.path), input_offsets=list(strip.info.offsets),
                                time_notes=note, notes=said))
    return [job.out_path for job in jobs]


def correction_summary(reports, cfg):
    """How the points were corrected (calibration.json's "correction", the report's settings):
    the method, the kernel(s) that ran and where."""
    kernels = sorted({r.get("kernel") for r in reports if r.get("kernel")})
    out = cfg["output"]
    return {"method": out["correction_method"], "kernel": ", ".join(kernels) or None,
            "kernel_setting": out["correction_kernel"],
            "ran_on": (f"Dask cluster {out['scheduler']}" if out["scheduler"] and cfg.get("command") == "apply" else
                       "this process" if cfg.get("command") != "apply" else
                       f"{min(out['workers'] or (os.cpu_count() or 1), max(len(reports), 1))} local process(es)")}


def correction_warnings(report, cfg, outside=True):
    """What a correction did beyond the plain (time system decided from the values, points left
    out, new LAS offsets), as sentences naming the file."""
    name = report["name"]
    out = list(report["time_notes"]) + list(report.get("notes", []))
    if outside and report["n_outside"]:
        out.append(f"{name}: {report['n_outside']:,} of {report['n_points']:,} points lie outside the trajectory "
                   f"(beyond its ends or in gaps longer than {cfg['max_gap_s']:g} s) and were copied unchanged")
    if report["offset_changed"]:
        out.append(f"{name}: the corrected coordinates do not fit the LAS integer range of the input offsets "
                   f"{list(report['input_offsets'])}: written with the offsets {report['offsets']} (same scale, "
                   "same coordinates)")
    return out


def corrected_name(path, cfg):
    """The name of a strip's corrected file (.laz when the set-up asks for LAZ)."""
    name = os.path.basename(path)
    if cfg["output"]["laz"] is True and not name.lower().endswith(".laz"):
        name = os.path.splitext(name)[0] + ".laz"
    return name


def corrected_names(paths, cfg):
    """{input path: corrected file name}, one distinct name per input (compared without case,
    as Windows and macOS do): inputs of the same name from different folders get the names of
    the folders that tell them apart (d1_strip.las, d2_strip.las); OutputError, before any work,
    when two inputs of one folder would still share a name (foo.las and foo.laz with --laz)."""
    from ..core.errors import OutputError
    from ..core.io.las import _folder_prefixed

    paths = list(dict.fromkeys(paths))
    plain = {p: corrected_name(p, cfg) for p in paths}
    out = {}
    for p in paths:
        same = [q for q in paths if plain[q].lower() == plain[p].lower()]
        one_folder = [q for q in same if os.path.dirname(os.path.abspath(q)) == os.path.dirname(os.path.abspath(p))]
        if len(same) == 1 or len(one_folder) > 1:     # unique, or folders cannot tell them apart
            out[p] = plain[p]
        else:
            out[p] = _folder_prefixed(os.path.abspath(p), [os.path.abspath(q) for q in same], plain[p])
    seen = {}
    for p in paths:
        key = out[p].lower()
        if key in seen:
            why = " (--laz writes every corrected strip as .laz)" if cfg["output"]["laz"] else ""
            raise OutputError(f"{seen[key]} and {p} would both be written as corrected/{out[p]}{why}: give only "
                              "one of them (the same strip in two formats?) or rename one")
        seen[key] = p
    return out


@dataclass
class QcPoints:
    """The points of one strip that the overlap QC compares: x, y, z in the strips' CRS."""

    name: str
    crs_wkt: object
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray

    @classmethod
    def of(cls, strip, rows):
        return cls(strip.name, strip.crs_wkt, strip.x[rows], strip.y[rows], strip.z[rows])

    @property
    def n(self):
        return int(self.x.size)

    def subset(self, pos):
        return QcPoints(self.name, self.crs_wkt, self.x[pos], self.y[pos], self.z[pos])


@dataclass
class CorrectedPoints:
    """Some points of each input strip before and after the correction: ``rows[k]`` (rows of
    the input strip ``k``, ascending) and ``before[k]``, ``after[k]`` (:class:`QcPoints`)
    those points as read for the calibration and in the corrected file."""

    rows: list
    before: list
    after: list

    def at(self, k, rows):
        """(before, after) of strip ``k`` at ``rows`` (rows of the input strip that were read);
        the QcPoints themselves when ``rows`` are all of them."""
        have = self.rows[k]
        if rows.size == have.size and np.array_equal(rows, have):
            return self.before[k], self.after[k]
        pos = np.searchsorted(have, rows)
        if pos.size and (pos.max() >= have.size or np.any(have[pos] != rows)):
            raise ValueError(f"strip {k}: rows asked that were not read from the corrected file")
        return self.before[k].subset(pos), self.after[k].subset(pos)


def read_for_qc(paths, strips, rows, progress=None):
    """The corrected files (``paths``, as correct_all returned them for the input ``strips``) at
    the points ``rows[k]`` of each strip (ascending rows): a :class:`CorrectedPoints`. Streamed:
    no file is held whole, and only the points asked for are kept."""
    rows = [np.asarray(r, dtype=np.int64) for r in rows]
    files = list(dict.fromkeys(s.path for s in strips))
    after = _xyz_from_files(strips, rows, range(len(strips)), dict(zip(files, paths)), progress)
    return CorrectedPoints(rows=rows, before=[QcPoints(s.name, s.crs_wkt, *xyz) for s, xyz in
                                             zip(strips, coordinates_at(strips, rows))],
                           after=[QcPoints(s.name, s.crs_wkt, *after[k]) for k, s in enumerate(strips)])


def qc_rows(cfg, strips):
    """Per strip, the rows the overlap QC compares: one point per half raster cell (four per
    cell are plenty for its 3 x 3 window's plane), the same points before and after."""
    from ..core.io.thin import GridThinner

    grid = _qc_grid(cfg, strips)[1]
    thin = GridThinner(0.5 * grid)
    return [thin.select(s.x, s.y).astype(np.int32 if s.n < 2 ** 31 else np.int64) if s.n else np.arange(0)
            for s in strips]


def _qc_grid(cfg, strips):
    """(CRS WKT, raster cell in CRS units, metres per vertical unit) of the QC rasters."""
    crs_wkt = cfg["crs"] or next((s.crs_wkt for s in strips if s.crs_wkt), None)
    unit_m, vunit_m = _units(crs_wkt, cfg)
    return crs_wkt, cfg["qc"]["cell_size_m"] / unit_m, vunit_m      # the grid in CRS units, the differences in metres


def _tag(text):
    """A file-name part: letters, digits, '.', '-' and '_' kept, anything else '_'."""
    import re

    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("._") or "strip"


def qc_pairs(cfg, strips, corrected, st, progress):
    """Height differences for every overlapping pair of ``strips`` (:class:`QcPoints` of the rows
    :func:`qc_rows` picks); ``corrected`` (the same points, corrected) adds 'after'. Pairs on
    parallel threads."""
    from ..core import qc
    from ..core.progress import threaded

    crs_wkt, grid, vunit_m = _qc_grid(cfg, strips)
    names = [s.name for s in strips]
    pairs = [(p.i, p.j) for p in qc.overlap_pairs(*overlap_sample(strips, cfg))]
    tags = []
    for i, j in pairs:
        tag = _tag(f"{names[i]}__{names[j]}")
        while tag.lower() in {t.lower() for t in tags}:  # two pairs whose names differ only in '/' or '#'
            tag += "_"
        tags.append(tag)

    def job(i, j, tag):
        def run(sink):
            item = {"pair": [names[i], names[j]]}
            item["before"] = st.path(os.path.join("qc", f"dz_before_{tag}.tif"))
            item["stats_before"] = qc.height_difference(_metric(strips[i], vunit_m), _metric(strips[j], vunit_m),
                                                        grid, item["before"], crs_wkt, progress=sink.sub(0.0, 0.5))
            if corrected is not None:
                item["after"] = st.path(os.path.join("qc", f"dz_after_{tag}.tif"))
                item["stats_after"] = qc.height_difference(_metric(corrected[i], vunit_m),
                                                           _metric(corrected[j], vunit_m), grid, item["after"],
                                                           crs_wkt, progress=sink.sub(0.5, 1.0))
            sink.update(1.0, f"QC {names[i]} / {names[j]}")
            return item
        return run

    return threaded([job(i, j, tag) for (i, j), tag in zip(pairs, tags)], progress,
                    weights=[strips[i].n + strips[j].n for i, j in pairs], message="overlap height differences")


def _units(crs_wkt, cfg):
    """(metres per horizontal, per vertical CRS unit) of the strips' CRS; (1, 1) without one."""
    from ..core.errors import CrsError
    from ..core.geo.crs import crs_facts

    if not crs_wkt:
        return 1.0, 1.0
    try:
        f = crs_facts(crs_wkt, cfg["vertical_crs"])
    except CrsError:
        return 1.0, 1.0
    return float(f["horizontal_unit_m"]), float(f["vertical_unit_m"])


def _metric(strip, vunit_m):
    """(x, y in CRS units, z in metres): height differences in metres whatever the unit; the
    strip's own arrays (no copy) but for z in another unit."""
    return strip.x, strip.y, strip.z * vunit_m if vunit_m != 1.0 else strip.z


def overlap_sample(strips, cfg, cell_m=10.0, max_points=200_000):
    """(xy samples, names, cell, min overlap) for :func:`..core.qc.overlap_pairs`, in CRS units."""
    crs_wkt = cfg["crs"] or next((s.crs_wkt for s in strips if s.crs_wkt), None)
    unit_m, _ = _units(crs_wkt, cfg)
    step = [max(1, s.n // max_points) for s in strips]
    xy = [np.column_stack([s.x[::k], s.y[::k]]) for s, k in zip(strips, step)]
    cell = cell_m / unit_m
    return xy, [s.name for s in strips], cell, 500.0 / unit_m ** 2


def no_pair_reason(strips, cfg):
    """Why a QC found no overlapping pair, as a sentence with what to do."""
    from .inputs import single_strip_hint

    if len(strips) < 2:
        what = f"a single strip ({strips[0].name})" if strips else "no strip"
        return f"{what}: the overlap QC compares strips that overlap; {single_strip_hint(strips)}"
    ext = "; ".join(f"{s.name} x {b[0]:.1f}..{b[2]:.1f}, y {b[1]:.1f}..{b[3]:.1f}" for s in strips for b in [s.bounds()])
    return (f"no two of the {len(strips)} strips overlap by 500 m2 or more ({ext} in their CRS): there is nothing "
            "to compare; give strips of the same area")
