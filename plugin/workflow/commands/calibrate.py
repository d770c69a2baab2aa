"""calibrate: strips + trajectory -> calibration.json, corrected strips, planes, QC, report."""

import os
import time

import numpy as np

from ...core.errors import DocumentError
from ...core.geo.rotations import r_b2n
from ...core.geo.sensor import body_vector
from ...core.io.staging import OutputStaging, atomic_write_json
from .. import stages
from ..calibration_file import FORMAT_VERSION, check_document, sensor_json, strip_json
from ..inputs import input_files, load_inputs, require, require_overlap
from ._common import add_options, options_from_args

NAME = "calibrate"
HELP = "estimate bore-sight, range bias and scan-angle offset from overlapping strips; write corrected strips and a report"

JSON_NAMES = {
    "boresight_roll": "boresight_roll_deg", "boresight_pitch": "boresight_pitch_deg",
    "boresight_heading": "boresight_heading_deg", "range_bias": "range_bias_m",
    "scan_angle_bias": "scan_angle_bias_deg", "lever_x": "lever_x_m", "lever_y": "lever_y_m",
    "lever_z": "lever_z_m", "range_scale": "range_scale",
}


def add_arguments(p):
    add_options(p, NAME)


def config_from_args(args):
    return options_from_args(args, NAME)


def versions():
    """Software versions for calibration.json: the report's table, lower-case keys, plus PDAL."""
    from ...core.report.context import library_versions

    v = {k.lower(): val for k, val in library_versions().items()}
    try:
        import pdal

        v["pdal"] = getattr(pdal, "__version__", "yes")
    except ImportError:
        v["pdal"] = None
    return v


def run(cfg, progress):
    require(cfg, "strips", "trajectory", "out")
    t0 = time.time()
    timings = {}
    with OutputStaging(cfg["out"], inputs=input_files(cfg), overwrite=cfg["overwrite"]) as st:
        st.refuse_existing(["calibration.json", "report.pdf", "planes.gpkg"])   # before the work
        progress.update(0.0, "reading strips and trajectory")
        inputs = load_inputs(cfg, progress.sub(0.0, 0.15), thin=cfg["planes"]["thin_cell_m"])
        st.refuse_existing([os.path.join("corrected", stages.corrected_name(p, cfg))     # before the adjustment
                            for p in dict.fromkeys(s.path for s in inputs.strips)])
        require_overlap(inputs.strips)
        timings["read_s"] = time.time() - t0
        timings.update({f"read_{k}": v for k, v in inputs.timings.items()})
        cal = calibrate_inputs(cfg, inputs, progress.sub(0.15, 0.55), timings)
        outputs = write_products(cfg, inputs, cal, st, progress.sub(0.55, 0.98), timings)
        progress.update(0.98, "writing calibration.json and moving the results into place")
        timings["total_s"] = time.time() - t0
        cal["json"]["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
        atomic_write_json(st.path("calibration.json"), cal["json"], indent=2, default=_json_default)
    final = {k: _final_paths(st, v) for k, v in outputs.items()}
    final["calibration"] = st.final("calibration.json")
    progress.update(1.0, f"done: {final['report']}")
    return {"command": NAME, "out": st.out_dir, "calibration": cal["json"], "outputs": final,
            "warnings": cal["json"]["warnings"], "notes": st.notes}


def _final_paths(st, v):
    if isinstance(v, str):
        return st.final(os.path.relpath(v, st.staging))
    if isinstance(v, list):
        return [_final_paths(st, x) for x in v]
    if isinstance(v, dict):
        return {k: _final_paths(st, x) if k in ("before", "after", "path", "stats_before", "stats_after") else x
                for k, x in v.items()}
    return v


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def calibrate_inputs(cfg, inputs, progress, timings):
    """Reconstruct, find planes, check geometry, adjust. Returns a dict of everything made."""
    from ...core import reconstruction as rec
    from ...core.adjustment.problem import AdjustOptions
    from ...core.adjustment.solve import adjust
    from ...core.errors import GeometryError
    from ...core.planes.check import geometry_check, sufficiency

    t = time.time()
    frame = stages.strips_frame(inputs.strips, inputs.crs)
    points = stages.reconstruct_all(cfg, inputs, frame, progress.sub(0.0, 0.3))
    timings["reconstruct_s"] = time.time() - t
    warnings = list(inputs.warnings)
    consistency = []
    for s, o in zip(inputs.strips, points):
        c = dict(o.consistency, strip=s.name)
        consistency.append(c)
        if not c.get("consistent", True):
            warnings.append(f"{s.name}: along-track residual {c.get('angle_rms_deg', float('nan')):.4f} deg RMS: "
                            "the data are not consistent with the trajectory/mounting; run `check`")
        if o.n_outside:
            read = int(s.extra.get("points_read", s.n))
            count = (f"{o.n_outside:,} of {read:,}" if read == s.n else
                     f"about {round(o.n_outside * read / max(s.n, 1)):,} of {read:,}")
            warnings.append(f"{s.name}: {count} points lie outside the trajectory (beyond its ends or in gaps longer "
                            f"than {cfg['max_gap_s']:g} s): left out of the calibration and copied unchanged")
        warnings += [n for n in o.time_info.get("notes", []) if n not in warnings]
    t = time.time()
    planes = stages.find_planes(cfg, inputs, points, frame, progress.sub(0.3, 0.6))
    timings["planes_s"] = time.time() - t
    geometry = geometry_check(planes, len(inputs.strips), [s.name for s in inputs.strips])
    free = [k for k, v in cfg["estimate"].items() if v != "fixed"]
    geometry["sufficiency"] = sufficiency(geometry, free, cfg["strip_offsets"])
    if geometry["sufficiency"]["refuse"]:
        raise GeometryError(f"calibration refused: {geometry['sufficiency']['refuse']}")
    # first, so that the dock's short list shows them
    warnings = list(geometry["sufficiency"]["warnings"]) + warnings + list(geometry.get("warnings", []))
    obs, planes_sample = stages.sample_observations(cfg, inputs, planes, seed=cfg["seed"], points=points)
    pc = cfg["planes"]
    cap = stages.sample_cap(planes, pc["max_points_per_plane_strip"], pc["max_adjustment_points"])
    if cap < pc["max_points_per_plane_strip"]:
        progress.info(f"{len(planes)} tie planes: the adjustment takes at most {cap} points per plane and strip "
                      f"(planes.max_adjustment_points = {pc['max_adjustment_points']:,})")
    problem, _ = stages.build_problem(cfg, inputs, obs, planes_sample, frame, seed=cfg["seed"])
    a = cfg["adjustment"]
    options = AdjustOptions(max_iterations=a["max_iterations"], tolerance=a["tolerance"],
                                snooping=a["snooping"], alpha=a["alpha"],
                                max_rejection_rounds=a["max_rejection_rounds"])
    t = time.time()
    result = adjust(problem, options, progress=progress.sub(0.6, 1.0))
    timings["adjust_s"] = time.time() - t
    warnings += list(result.warnings)
    before, after = plane_residuals(problem, result, frame)
    doc = {
        "format_version": FORMAT_VERSION,
        "parameters": result.parameters_json(),
        "sigma0": float(result.sigma0),
        "n_planes": int(result.n_planes),
        "n_points": int(result.n_points),
        "converged": bool(result.converged),
        "adjustment": result.to_dict(),
        "geometry_check": geometry,
        "consistency": consistency,
        "frame": {"lat0_deg": np.degrees(frame.lat0), "lon0_deg": np.degrees(frame.lon0), "h0_m": frame.h0},
        "sensor_apriori": sensor_json(inputs.sensor),
        "sensor_estimated": sensor_json(result.sensor),
        "strip_offsets_m": {n: list(map(float, v)) for n, v in zip([s.name for s in inputs.strips], result.strip_offsets)},
        "inputs": {"files": inputs.files, "strips": [strip_json(s, o) for s, o in zip(inputs.strips, points)],
                   "crs_wkt": inputs.crs.wkt},
        "config": cfg,
        "versions": versions(),
        "residuals_m": {"before_rms": _rms(before), "after_rms": _rms(after[~result.rejected]) if after.size else None},
        "warnings": warnings,
    }
    try:                 # what apply will refuse, said now
        check_document(doc)
    except DocumentError as exc:
        warnings.append(f"calibration.json {exc.key}: {exc.detail}: apply will refuse this calibration")
    return {"json": doc, "points": points, "frame": frame, "planes": planes, "problem": problem,
            "result": result, "residuals": (before, after), "geometry": geometry}


def _rms(x):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else None


def corrected_local(problem, sensor, offsets=None, attitude_offsets=None):
    """The adjustment sample's points in frame L under a sensor model, optionally with the
    per-strip position offsets (frame L, m) and attitude offsets (added to roll, pitch,
    heading, rad) that the adjustment estimated."""
    roll, pitch, heading = problem.roll, problem.pitch, problem.heading
    if attitude_offsets is not None:
        att = np.asarray(attitude_offsets, float)[problem.strip]
        roll, pitch, heading = roll + att[:, 0], pitch + att[:, 1], heading + att[:, 2]
    rb = body_vector(problem.rho, problem.theta, sensor)
    rn = np.einsum("nij,nj->ni", r_b2n(roll, pitch, heading), rb)
    p = problem.pos + np.einsum("nij,nj->ni", problem.r_nl, rn)
    if offsets is not None:
        p = p + np.asarray(offsets, float)[problem.strip]
    return p


def plane_residuals(problem, result, frame):
    """Point-to-plane distances of the adjustment sample before (a priori, initial planes) and
    after (estimated parameters and planes)."""
    n0 = np.array([p.normal for p in problem.planes])
    d0 = np.array([p.d for p in problem.planes])
    p_before = corrected_local(problem, problem.sensor)
    before = np.einsum("ij,ij->i", p_before, n0[problem.plane]) + d0[problem.plane]
    n1 = np.asarray(result.plane_normals)
    d1 = np.asarray(result.plane_d)
    p_after = corrected_local(problem, result.sensor, result.strip_offsets,
                              getattr(result, "strip_attitude_offsets", None))
    after = np.einsum("ij,ij->i", p_after, n1[problem.plane]) + d1[problem.plane]
    return before, after


def write_products(cfg, inputs, cal, st, progress, timings):
    """Corrected strips, planes layer, QC rasters and the report, into the staging folder."""
    from ...core.io.vectors import write_planes_gpkg

    outputs = {}
    t = time.time()
    offsets = None
    res = cal["result"]
    if cfg["output"]["apply_strip_offsets"] and cfg["strip_offsets"] != "none":
        att = getattr(res, "strip_attitude_offsets", None)
        if att is None:
            att = np.zeros((len(inputs.strips), 3))
        offsets = [(res.strip_offsets[k], att[k]) for k in range(len(inputs.strips))]
    reports = []
    outputs["corrected"] = stages.correct_all(cfg, inputs, cal["json"]["sensor_estimated"], st,
                                                 progress.sub(0.0, 0.5), strip_offsets=offsets,
                                                 frame=cal["frame"], reports=reports)
    for r in reports:  # points outside and the time systems are already said by the reconstruction
        cal["json"]["warnings"] += [w for w in stages.correction_warnings(r, cfg, outside=False)
                                    if w not in cal["json"]["warnings"]]
    timings["correct_s"] = time.time() - t
    write_planes_gpkg(st.path("planes.gpkg"), cal["planes"], cal["frame"], inputs.crs.wkt,
                         [s.name for s in inputs.strips])
    outputs["planes"] = st.path("planes.gpkg")
    t = time.time()
    corrected_strips = stages.read_for_qc(outputs["corrected"], cfg, inputs, progress.sub(0.5, 0.58))
    outputs["qc"] = stages.qc_pairs(cfg, inputs.strips, corrected_strips, st, progress.sub(0.58, 0.75))
    cal["json"]["qc"] = [{k: ({kk: vv for kk, vv in v.items() if kk != "path"} if k.startswith("stats") else v)
                          for k, v in q.items() if k not in ("before", "after")} for q in outputs["qc"]]
    timings["qc_s"] = time.time() - t
    t = time.time()
    from .. import reporting

    outputs["report"] = st.path("report.pdf")
    reporting.write(outputs["report"], cfg, inputs, cal, outputs, corrected_strips, progress.sub(0.75, 1.0))
    timings["report_s"] = time.time() - t
    progress.update(1.0, "report written")
    return outputs


def summary(result):
    cal = result["calibration"]
    lines = ["parameter                 value          sigma"]
    for name, p in cal["parameters"].items():
        if p.get("fixed"):
            lines.append(f"{name:24s} {p['value']:+12.6f}   fixed: {p.get('reason', '')}")
        else:
            lines.append(f"{name:24s} {p['value']:+12.6f}   {p['sigma']:.6f}")
    lines.append(f"sigma0 {cal['sigma0']:.3f}, {cal['n_planes']} planes, {cal['n_points']} points, "
                 f"converged: {cal['converged']}")
    warnings = result.get("warnings", [])
    plane_w = [w for w in warnings if w.startswith("plane ")]
    for w in warnings:
        if not w.startswith("plane "):
            lines.append(f"warning: {w}")
    for w in plane_w[:3]:
        lines.append(f"warning: {w}")
    if len(plane_w) > 3:
        lines.append(f"warning: ... and {len(plane_w) - 3} more planes flagged by the plane tests "
                     "(all in calibration.json and the report)")
    lines.append(f"report: {result['outputs']['report']}")
    return "\n".join(lines)
