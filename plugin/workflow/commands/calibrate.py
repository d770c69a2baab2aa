"""calibrate: strips + trajectory -> calibration.json, corrected strips, planes, QC, report."""

import os
import time

import numpy as np

from ...core import memory
from ...core.errors import DocumentError
from ...core.geo.sensor import forward
from ...core.io.staging import OutputStaging, atomic_write_json
from .. import stages
from ..calibration_file import FORMAT_VERSION, check_document, sensor_json, strip_json
from ..inputs import input_files, load_inputs, require, require_overlap


NAME = "calibrate"
HELP = "estimate bore-sight, range bias and scan-angle offset from overlapping strips; write corrected strips and a report"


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


#: each stage's share of calibrate's progress: its share of the time on the 8 x 20 M points
#: block (bench/results-block.md: 157 s), so that the time left the bar shows holds on long runs
STAGE_SHARES = {"read": 0.07, "reconstruct": 0.11, "planes": 0.38, "adjust": 0.12, "correct": 0.13, "qc": 0.07,
                "report": 0.10, "commit": 0.02}
STAGES = tuple(STAGE_SHARES)


def stage_spans(names=STAGES):
    """(start, end) of each of the consecutive stages ``names`` within the part of the progress
    they make up together (0 to 1), in proportion to their STAGE_SHARES."""
    total = sum(STAGE_SHARES[n] for n in names)
    spans, at = {}, 0.0
    for n in names:
        spans[n] = (at / total, (at + STAGE_SHARES[n]) / total)
        at += STAGE_SHARES[n]
    return spans


def run(cfg, progress):
    require(cfg, "strips", "trajectory", "out")
    stages.corrected_names(cfg["strips"], cfg)    # two inputs onto one corrected file: refused before any work
    t0 = time.time()
    timings = {}
    with OutputStaging(cfg["out"], inputs=input_files(cfg), overwrite=cfg["overwrite"]) as st:
        st.refuse_existing(["calibration.json", "report.pdf", "planes.gpkg"])   # before the work
        span = stage_spans()
        progress.update(0.0, "reading strips and trajectory")
        inputs = load_inputs(cfg, progress.sub(*span["read"]), thin=cfg["planes"]["thin_cell_m"])
        names = stages.corrected_names(list(dict.fromkeys(s.path for s in inputs.strips)), cfg)
        st.refuse_existing([os.path.join("corrected", n) for n in names.values()])   # before the adjustment
        require_overlap(inputs.strips, unit_m=inputs.crs.unit_m)
        timings["read_s"] = time.time() - t0
        memory.trim()    # the reading threads' freed chunks back to the system
        timings.update({f"read_{k}": v for k, v in inputs.timings.items()})
        cal = calibrate_inputs(cfg, inputs, progress.sub(span["reconstruct"][0], span["adjust"][1]), timings)
        outputs = write_products(cfg, inputs, cal, st, progress.sub(span["correct"][0], span["report"][1]), timings)
        progress.update(span["commit"][0], "writing calibration.json and moving the results into place")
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
    span = stage_spans(("reconstruct", "planes", "adjust"))
    frame = stages.strips_frame(inputs.strips, inputs.crs)
    qc_rows = stages.qc_rows(cfg, inputs.strips)      # while every strip has its coordinates
    points = stages.reconstruct_all(cfg, inputs, frame, progress.sub(*span["reconstruct"]),
                                    release=stages.releases_coordinates(cfg, inputs.strips))
    timings["reconstruct_s"] = time.time() - t
    memory.trim()    # the stage's freed temporaries back to the system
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
    planes = stages.find_planes(cfg, inputs, points, frame, progress.sub(*span["planes"]))
    timings["planes_s"] = time.time() - t
    memory.trim()    # the stage's freed temporaries back to the system
    geometry = geometry_check(planes, len(inputs.strips), [s.name for s in inputs.strips])
    free = [k for k, v in cfg["estimate"].items() if v != "fixed"]
    geometry["sufficiency"] = sufficiency(geometry, free, cfg["strip_offsets"])
    if geometry["sufficiency"]["refuse"]:
        raise GeometryError(f"calibration refused: {geometry['sufficiency']['refuse']}")
    # first, so that the dock's short list shows them
    warnings = list(geometry["sufficiency"]["warnings"]) + warnings + list(geometry.get("warnings", []))
    obs, planes_sample = stages.sample_observations(cfg, inputs, planes, seed=cfg["seed"], points=points,
                                                    progress=progress)
    problem, _ = stages.build_problem(cfg, inputs, obs, planes_sample, frame, seed=cfg["seed"])
    a = cfg["adjustment"]
    options = AdjustOptions(max_iterations=a["max_iterations"], tolerance=a["tolerance"],
                            snooping=a["snooping"], alpha=a["alpha"], max_rejection_rounds=a["max_rejection_rounds"],
                            variance_components=a["variance_components"])
    t = time.time()
    result = adjust(problem, options, progress=progress.sub(*span["adjust"]))
    timings["adjust_s"] = time.time() - t
    memory.trim()    # the stage's freed temporaries back to the system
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
        "trajectory_corrections": result.corrections_json(),
        "strip_mean_offsets_m": {n: list(map(float, v)) for n, v in zip(result.strip_names, result.strip_offsets)},
        "strip_mean_attitude_offsets_deg": {n: np.degrees(v).tolist()
                                            for n, v in zip(result.strip_names, result.strip_attitude_offsets)},
        "datum": result.datum.to_dict() if result.datum else None,
        "variance_components": [v.to_dict() for v in result.variance_components],
        "range_bias_note": result.range_bias_note,
        "range_bias_sigma_tie_planes_m": result.range_bias_sigma_tie_planes,
        "boresight_note": result.boresight_note,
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
            "result": result, "residuals": (before, after), "geometry": geometry, "qc_rows": qc_rows}


def _rms(x):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else None


def corrected_local(problem, sensor, corrections=None):
    """The adjustment sample's points in frame L under a sensor model (geo.sensor's forward
    model), optionally with each strip's trajectory correction (one geo.TrajectoryCorrection per
    strip, evaluated at the points' times) added to the recorded position and attitude."""
    pos = np.asarray(problem.pos, float)
    roll, pitch, heading = problem.roll, problem.pitch, problem.heading
    if corrections is not None:
        t = np.zeros(pos.shape[0]) if problem.time is None else np.asarray(problem.time, float)
        dpos, datt = np.zeros_like(pos), np.zeros_like(pos)
        for k, tc in enumerate(corrections):
            m = problem.strip == k
            dpos[m], datt[m] = tc.at(t[m])
        pos = pos + dpos
        roll, pitch, heading = roll + datt[:, 0], pitch + datt[:, 1], heading + datt[:, 2]
    return forward(pos, problem.r_nl, roll, pitch, heading, problem.rho, problem.theta, sensor)


def plane_residuals(problem, result, frame):
    """Point-to-plane distances of the adjustment sample before (a priori, initial planes) and
    after (estimated parameters, trajectory corrections and planes)."""
    n0 = np.array([p.normal for p in problem.planes])
    d0 = np.array([p.d for p in problem.planes])
    p_before = corrected_local(problem, problem.sensor)
    before = np.einsum("ij,ij->i", p_before, n0[problem.plane]) + d0[problem.plane]
    n1 = np.asarray(result.plane_normals)
    d1 = np.asarray(result.plane_d)
    p_after = corrected_local(problem, result.sensor, result.trajectory_corrections)
    after = np.einsum("ij,ij->i", p_after, n1[problem.plane]) + d1[problem.plane]
    return before, after


def write_products(cfg, inputs, cal, st, progress, timings):
    """Corrected strips, planes layer, QC rasters and the report, into the staging folder."""
    from ...core.io.vectors import write_planes_gpkg

    outputs = {}
    t = time.time()
    span = stage_spans(("correct", "qc", "report"))
    qc_read = span["qc"][0] + 0.6 * (span["qc"][1] - span["qc"][0])    # reading the corrected files: 60 % of it
    offsets = None
    res = cal["result"]
    applied = "none: the calibration only (output.apply_strip_offsets is false)"
    if cfg["output"]["apply_strip_offsets"] and cfg["strip_offsets"] != "none":
        # the time-varying corrections, per point (core/correction applies TrajectoryCorrection)
        offsets = list(res.trajectory_corrections)
        applied = ("each strip's estimated trajectory correction, per point at its time" if
                   res.trajectory_corrections and not all(tc.is_constant for tc in res.trajectory_corrections)
                   else "each strip's estimated trajectory correction (constant per strip)")
    cal["json"]["trajectory_applied"] = applied
    reports = []
    outputs["corrected"] = stages.correct_all(cfg, inputs, cal["json"]["sensor_estimated"], st,
                                                 progress.sub(*span["correct"]), trajectory_corrections=offsets,
                                                 frame=cal["frame"], reports=reports)
    for r in reports:  # points outside and the time systems are already said by the reconstruction
        cal["json"]["warnings"] += [w for w in stages.correction_warnings(r, cfg, outside=False)
                                    if w not in cal["json"]["warnings"]]
    cal["json"]["correction"] = stages.correction_summary(reports, cfg)
    timings["correct_s"] = time.time() - t
    memory.trim()    # the stage's freed temporaries back to the system
    write_planes_gpkg(st.path("planes.gpkg"), cal["planes"], cal["frame"], inputs.crs.wkt,
                         [s.name for s in inputs.strips])
    outputs["planes"] = st.path("planes.gpkg")
    t = time.time()
    from .. import reporting

    rows = cal["qc_rows"]
    section = reporting.section_choice(cal)          # the report's profile: its points read with the QC's
    wanted = [np.union1d(r, section.rows[k]) if section and k in section.rows else r for k, r in enumerate(rows)]
    corrected = stages.read_for_qc(outputs["corrected"], inputs.strips, wanted, progress.sub(span["qc"][0], qc_read))
    before, after = zip(*(corrected.at(k, r) for k, r in enumerate(rows)))
    outputs["qc"] = stages.qc_pairs(cfg, list(before), list(after), st, progress.sub(qc_read, span["qc"][1]))
    del before, after
    profile = reporting.cross_section(cal, inputs, section, corrected)
    del corrected
    cal["json"]["qc"] = [{k: ({kk: vv for kk, vv in v.items() if kk != "path"} if k.startswith("stats") else v)
                          for k, v in q.items() if k not in ("before", "after")} for q in outputs["qc"]]
    timings["qc_s"] = time.time() - t
    memory.trim()    # the stage's freed temporaries back to the system
    t = time.time()
    outputs["report"] = st.path("report.pdf")
    reporting.write(outputs["report"], cfg, inputs, cal, outputs, profile, progress.sub(*span["report"]))
    timings["report_s"] = time.time() - t
    progress.update(1.0, "report written")
    return outputs


def summary(result):
    cal = result["calibration"]
    lines = ["parameter                      value          sigma"]
    for name, p in cal["parameters"].items():
        if p.get("fixed"):
            lines.append(f"{name:29s} {p['value']:+12.6f}   {p.get('reason', '')}")
        else:
            lines.append(f"{name:29s} {p['value']:+12.6f}   {p['sigma']:.6f}")
        if p.get("meaning"):
            lines.append(f"  ({p['meaning']})")
    adj = cal.get("adjustment", {})
    lines.append(f"sigma0 {cal['sigma0']:.3f}, {cal['n_planes']} planes, {cal['n_points']} points, "
                 f"converged: {cal['converged']}")
    s0 = adj.get("sigma0_apriori_model")
    if s0 is not None:
        vcs = [v for v in cal.get("variance_components", []) if v["estimated"]]
        factors = ", ".join(f"{v['name']} {v['sigma_factor']:.2f}" for v in vcs[:8])
        lines.append(f"a priori sigmas: sigma0 {s0:.3f} before the variance components"
                     + (f"; sigma factors: {factors}" if factors else ""))
    tc = cal.get("trajectory_corrections") or {}
    if tc:
        rows = []
        for name, c in tc.items():
            pos = np.asarray(c["position_m"], float)
            att = np.asarray(c["attitude_deg"], float)
            rows.append(f"{name} {len(c['knots_s'])} knots, up to {100 * np.abs(pos).max():.1f} cm, "
                        f"{np.abs(att).max():.4f} deg")
        lines.append("trajectory corrections: " + "; ".join(rows[:6]) + (" ..." if len(rows) > 6 else ""))
    if cal.get("datum"):
        lines.append(cal["datum"]["summary"])
    if cal.get("range_bias_note"):
        lines.append(cal["range_bias_note"])
    if cal.get("boresight_note"):
        lines.append(cal["boresight_note"])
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
