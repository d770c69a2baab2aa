"""`make accuracy`: StripCal's calibration against the truth on many unseen simulated flights.

    python -m bench.accuracy [--quick] [--seeds N] [--constant-seeds M] [--jobs J] [--keep DIR]
                             [--out bench/accuracy-results.json] [--readme]

Each seed simulates the "realistic" preset (a GNSS/INS trajectory: constant, wandering and white
errors; a rough 200 Hz attitude; its own true calibration drawn from the seed; every second
seed with surveyed control planes) and runs `calibrate --config` in a new process as a new user
would (the simulator's config.json: the defaults plus the flight's files, lever arm and
accuracies). Then it compares, per estimated parameter, the error with its sigma; the 3D RMS
of the corrected strips against the true points with the RMS the true calibration alone gives
on the same recorded trajectory; and the estimated trajectory corrections with the true ones.
Two more sets of seeds have constant trajectory errors only (every component per strip; a
height offset per strip only): there StripCal's bore-sight errors stand beside those of a plain
point-to-plane Gauss-Newton with per-strip height offsets (bench/point_to_plane.py) on the tie
planes StripCal found. The seeds with control planes are flown once more with ground control
points instead (one surveyed point on each of as many flat faces): their range bias beside the
planes'. Results: bench/accuracy-results.json and .md (the README's table,
between the accuracy-table markers, with --readme).
"""

import argparse
import glob
import json
import os
import subprocess
import sys
import tempfile
import time
import traceback

import numpy as np

from .common import ROOT, error_summary, git_commit, machine, now_iso
from .run import _cpu_seconds, _f, _other_cores

PRESET = "realistic"
SIZES = {
    "full": {"seeds": 24, "constant_seeds": 8, "height_seeds": 8, "overrides": {}},
    "quick": {"seeds": 2, "constant_seeds": 1, "height_seeds": 0,
              "overrides": {"pulse_rate_hz": 4000.0, "n_buildings": 50}},
}
#: the two comparisons with the point-to-plane reference: every component of the trajectory
#: errors constant per strip, and only a height offset per strip (the reference's own model)
COMPARISONS = {"constant": "constant offsets (east, north, up, roll, pitch, heading) per strip",
               "height": "a constant height offset per strip only (the reference's model)"}
CONTROL_PLANES = 4                       # on the odd seeds
FIRST_SEED = 1000                        # seeds no test or demo uses
MAX_POINTS_PER_PLANE_STRIP = 400         # the reference solver's sample (calibrate's default cap)
#: the issue's targets
TARGETS = {"boresight_deg": 0.002, "z_max": 4.0, "z_rms": (0.65, 1.5), "range_bias_control_m": 0.01,
           "rms_ratio": 1.0}
BORESIGHT = ("boresight_roll_deg", "boresight_pitch_deg", "boresight_heading_deg")
PARAMETERS = BORESIGHT + ("range_bias_m", "scan_angle_bias_deg", "lever_x_m", "lever_y_m", "lever_z_m", "range_scale")
TABLE_START, TABLE_END = "<!-- accuracy-table -->", "<!-- /accuracy-table -->"


# --- one flight ---------------------------------------------------------------------------------
def true_calibration(seed):
    """The seed's true bore-sight (deg), range bias (m) and scan-angle offset (deg)."""
    rng = np.random.default_rng([seed, 1013])
    return {"boresight_deg": [float(v) for v in rng.uniform(-0.15, 0.15, 3)],
            "range_bias_m": float(rng.uniform(-0.08, 0.08)),
            "scan_angle_bias_deg": float(rng.uniform(-0.01, 0.01))}


def flight_overrides(seed, kind, sizes):
    over = dict(sizes["overrides"], **true_calibration(seed))
    if kind == "constant":
        over["trajectory_errors"] = "constant"
    elif kind == "height":
        over.update(trajectory_errors="constant", error_constant_horizontal_factor=0.0, error_constant_deg=(0.0, 0.0))
    elif kind == "gcp":         # the same flight as the realistic seed, its control surveyed as points
        over.update(n_control_planes=CONTROL_PLANES, control_survey="points")
    else:
        over["n_control_planes"] = CONTROL_PLANES if seed % 2 else 0
    return over


def run_calibrate(config, out):
    """`python -m plugin.cli calibrate --config CONFIG --out OUT --quiet` in a new process:
    (calibration.json as a dict or None, wall seconds, the command's output)."""
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "plugin.cli", "calibrate", "--config", config, "--out", out,
                           "--quiet"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=3600)
    wall = time.perf_counter() - t
    path = os.path.join(out, "calibration.json")
    doc = None
    if proc.returncode == 0 and os.path.isfile(path):
        with open(path, encoding="utf-8") as fh:
            doc = json.load(fh)
    return doc, wall, (proc.stdout + proc.stderr).strip(), proc.returncode


def _param_truth(key, truth, params):
    """The true value of a calibration.json parameter (degrees / metres). The roll, with the
    scan-angle offset fixed, is the effective roll: omega minus the offset's error."""
    t = truth["true"]
    if key.startswith("boresight_roll"):
        sab = params.get("scan_angle_bias_deg", {})
        if sab.get("fixed", True):
            return t["boresight_roll_deg"] - (t["scan_angle_bias_deg"] - float(sab.get("value", 0.0)))
        return t["boresight_roll_deg"]
    for name in ("boresight_pitch_deg", "boresight_heading_deg", "range_bias_m", "scan_angle_bias_deg"):
        if key.startswith(name[:-4] if name.endswith("_deg") else name[:-2]):
            return t[name]
    if key.startswith("lever_"):
        return truth["lever_arm_m"]["xyz".index(key[6])]
    if key.startswith("range_scale"):
        return t.get("range_scale", 0.0)
    return None


def _canonical_key(key):
    for name in PARAMETERS:
        stem = name[:-4] if name.endswith("_deg") else (name[:-2] if name.endswith("_m") else name)
        if key.startswith(stem):
            return name
    return key


def estimates(doc, truth):
    """Per parameter the set-up asks to estimate (canonical keys): value, sigma, truth, error,
    error/sigma; one StripCal fixed itself (not determinable) keeps its value and error, with
    sigma and error/sigma None and its reason."""
    out = {}
    params = doc["parameters"]
    modes = (doc.get("config") or {}).get("estimate", {})
    for key, p in params.items():
        name = _canonical_key(key)
        stem = name[:-4] if name.endswith("_deg") else (name[:-2] if name.endswith("_m") else name)
        fixed = bool(p.get("fixed")) or p.get("sigma") is None
        if fixed and modes.get(stem, "fixed") == "fixed":
            continue
        true = _param_truth(key, truth, params)
        if true is None:
            continue
        err = float(p["value"]) - true
        sigma = None if fixed else float(p["sigma"])
        out[name] = {"key": key, "value": float(p["value"]), "sigma": sigma, "truth": float(true), "error": err,
                     "z": err / sigma if sigma else None, "fixed": fixed, "reason": p.get("reason") if fixed else None}
    return out


def _corrected_files(out, names):
    found = {}
    for name in names:
        cand = sorted(glob.glob(os.path.join(out, "corrected", name + "*.la[sz]")))
        if cand:
            found[name] = cand[0]
    return found


def strip_rms(sim, out):
    """3D RMS (m) against the true points: as delivered, corrected by StripCal, and with the true
    calibration alone on the same recorded trajectory (per strip and over all points)."""
    import laspy

    from plugin.core.geo.crs import CrsTransformer
    from plugin.core.geo.sensor import forward_ecef

    ct = CrsTransformer(sim.truth_data["crs_wkt"])
    true_sensor = sim.sensor("true")
    names = [ln["name"] for ln in sim.truth_data["flight_lines"]]
    files = _corrected_files(out, names)
    sums = {"delivered": 0.0, "corrected": 0.0, "true_parameters": 0.0}
    n_all = 0
    per_strip = []
    for k, name in enumerate(names):
        pts = sim.points(k)
        truth = np.column_stack([pts["x"], pts["y"], pts["z"]])
        st = sim.states(k, pts["time"], measured=True)
        ref = forward_ecef(st["pos_ecef"], st["lat"], st["lon"], st["roll"], st["pitch"], st["heading"],
                           pts["rho_measured"], pts["theta_measured"], true_sensor)
        ref = np.column_stack(ct.from_ecef(ref))
        las = laspy.read(files[name])
        if len(las.points) != truth.shape[0] or not np.array_equal(np.asarray(las.gps_time), pts["time"]):
            raise RuntimeError(f"{files[name]}: not the points of {name} in the same order")
        corr = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])
        delivered = np.column_stack([pts["x_las"], pts["y_las"], pts["z_las"]])
        row = {"strip": name}
        for what, xyz in (("delivered", delivered), ("corrected", corr), ("true_parameters", ref)):
            sq = np.sum((xyz - truth) ** 2, axis=1)
            row[what] = float(np.sqrt(sq.mean()))
            sums[what] += float(sq.sum())
        n_all += truth.shape[0]
        per_strip.append(row)
    tot = {k: float(np.sqrt(v / n_all)) for k, v in sums.items()}
    tot["ratio"] = tot["corrected"] / tot["true_parameters"]
    tot["per_strip"] = per_strip
    return tot


def estimated_corrections(doc, names):
    """The strips' estimated TrajectoryCorrections from calibration.json: "trajectory_corrections"
    when the adjustment writes them, else its constant offsets (position, attitude)."""
    from plugin.core.geo.trajectory_correction import TrajectoryCorrection

    tc = doc.get("trajectory_corrections")
    if isinstance(tc, dict) and tc:
        return {n: TrajectoryCorrection.from_json(tc[n]) for n in names if n in tc}, "trajectory_corrections"
    pos = doc.get("strip_offsets_m") or {}
    att = (doc.get("adjustment") or {}).get("strip_attitude_offsets_deg", {}).get("values")
    out = {}
    for k, n in enumerate(names):
        if n in pos:
            a = np.radians(att[k]) if att is not None and k < len(att) else np.zeros(3)
            out[n] = TrajectoryCorrection.constant(pos[n], a)
    return out, "strip_offsets"


def knot_truth(correction, t, truth):
    """The true correction as the estimate's model can hold it: the least-squares fit of
    ``truth`` (N, 6) at times ``t`` by a correction linear between ``correction``'s knots (one
    knot: the mean). What the model cannot follow (wander faster than its knots) is no error
    of its parameters, so their sigmas are compared with this."""
    if correction.knots.size == 1:
        return truth.mean(axis=0, keepdims=True)
    basis = np.column_stack([np.interp(t, correction.knots, np.eye(correction.knots.size)[j])
                             for j in range(correction.knots.size)])
    return np.linalg.lstsq(basis, truth, rcond=None)[0]


def trajectory_residuals(sim, doc):
    """RMS over each strip's time of the true correction and of estimated minus true (east,
    north, up in m; roll, pitch, heading in deg), over all strips; and at the estimate's knots,
    where it has sigmas, error/sigma per component (the error against :func:`knot_truth`)."""
    names = [ln["name"] for ln in sim.truth_data["flight_lines"]]
    est, source = estimated_corrections(doc, names)
    true_sq, res_sq, n = np.zeros(6), np.zeros(6), 0
    knot_z = [[] for _ in range(6)]
    for k, name in enumerate(names):
        line = sim.truth_data["flight_lines"][k]
        t = np.linspace(line["t_start"], line["t_end"], 500)
        tp, ta = sim.true_correction(k).at(t)
        truth = np.column_stack([tp, np.degrees(ta)])
        if name in est:
            ep, ea = est[name].at(t)
            e = np.column_stack([ep, np.degrees(ea)])
            c = est[name]
            if c.position_sigma is not None and c.attitude_sigma is not None:
                value = np.column_stack([c.position, np.degrees(c.attitude)])
                sigma = np.column_stack([c.position_sigma, np.degrees(c.attitude_sigma)])
                z = (value - knot_truth(c, t, truth)) / np.where(sigma > 0, sigma, np.nan)
                for j in range(6):
                    knot_z[j] += [float(v) for v in z[:, j] if np.isfinite(v)]
        else:
            e = np.zeros_like(truth)
        true_sq += np.sum(truth ** 2, axis=0)
        res_sq += np.sum((e - truth) ** 2, axis=0)
        n += t.size
    return {"source": source, "true_rms": np.sqrt(true_sq / n).tolist(), "residual_rms": np.sqrt(res_sq / n).tolist(),
            "knot_z": knot_z}


def mean_attitude_error(sim, samples=400):
    """The flight's mean error of the recorded roll, pitch and heading (deg; measured minus true,
    over each strip's time, the strips weighted by their points). A rotation of the body that
    lasts the whole flight: the data see it as a bore-sight, which it shifts by minus this mean
    (the tie planes cannot tell the two apart; only the trajectory priors share it out)."""
    from plugin.core.sim.flight import line_errors

    lines = sim.truth_data["flight_lines"]
    means = [line_errors(ln, np.linspace(ln["t_start"], ln["t_end"], samples))[:, 3:].mean(axis=0) for ln in lines]
    w = np.array([ln["n_points"] for ln in lines], dtype=float)
    return (np.asarray(means) * w[:, None]).sum(axis=0) / max(w.sum(), 1.0)


# --- the reference solver on StripCal's tie planes ------------------------------------------------
def match_planes(doc, sim, max_angle_deg=1.0, max_offset_m=0.5):
    """Truth plane ids of calibration.json's tie planes (normal and offset in StripCal's frame,
    taken into the simulator's frame L); planes that match none are left out."""
    from plugin.core.geo.frames import LocalFrame

    f = doc["frame"]
    frame_s = LocalFrame(np.radians(f["lat0_deg"]), np.radians(f["lon0_deg"]), f["h0_m"])
    frame_l = sim.frame
    true = [p for p in sim.truth_data["planes"] if p["kind"] != "wall"]
    tn = np.array([p["normal"] for p in true])
    td = np.array([p["d"] for p in true])
    ids = []
    for p in doc["adjustment"]["planes"]:
        n_s = np.asarray(p["normal"], dtype=float)
        n_l = frame_l.rot_from_ecef() @ (frame_s.r_l2e @ n_s)
        p_l = frame_l.from_ecef(frame_s.to_ecef((-p["d"] * n_s)[None]))[0]
        d_l = -float(n_l @ p_l)
        ang = np.degrees(np.arccos(np.clip(tn @ n_l, -1.0, 1.0)))
        off = np.abs(td - d_l)
        ok = np.flatnonzero((ang < max_angle_deg) & (off < max_offset_m))
        if ok.size:
            ids.append(true[int(ok[np.argmin(off[ok])])]["id"])
    return sorted(set(ids))


def reference_solution(sim, plane_ids, seed):
    """The point-to-plane Gauss-Newton on the true points of the given planes (at most
    MAX_POINTS_PER_PLANE_STRIP per plane and strip, planes seen by 2+ strips)."""
    from . import point_to_plane as ptp

    rng = np.random.default_rng([seed, 77])
    cols = {k: [] for k in ("pos_ecef", "lat", "lon", "roll", "pitch", "heading", "rho", "theta", "strip", "plane")}
    wanted = np.asarray(plane_ids)
    per_plane = {}
    picks = []
    for k in range(len(sim.strips)):
        pts = sim.points(k)
        for j in wanted:
            idx = np.flatnonzero(pts["plane_id"] == j)
            if idx.size >= 30:
                if idx.size > MAX_POINTS_PER_PLANE_STRIP:
                    idx = np.sort(rng.choice(idx, MAX_POINTS_PER_PLANE_STRIP, replace=False))
                per_plane.setdefault(int(j), []).append(k)
                picks.append((k, int(j), idx))
    keep = {j for j, s in per_plane.items() if len(s) >= 2}
    index = {j: i for i, j in enumerate(sorted(keep))}
    for k, j, idx in picks:
        if j not in keep:
            continue
        pts = sim.points(k)
        st = sim.states(k, pts["time"][idx], measured=True)
        for c in ("pos_ecef", "lat", "lon", "roll", "pitch", "heading"):
            cols[c].append(st[c])
        cols["rho"].append(pts["rho_measured"][idx])
        cols["theta"].append(pts["theta_measured"][idx])
        cols["strip"].append(np.full(idx.size, k))
        cols["plane"].append(np.full(idx.size, index[j]))
    obs = ptp.PlaneObservations(**{k: np.concatenate(v) for k, v in cols.items()})
    t = time.perf_counter()
    res = ptp.solve(obs, sim.sensor("apriori"), sim.frame, len(sim.strips), len(index))
    truth = sim.truth_data["true"]
    bore = np.degrees(res.boresight)
    errors = {"boresight_roll_deg": float(bore[0] - (truth["boresight_roll_deg"] - truth["scan_angle_bias_deg"])),
              "boresight_pitch_deg": float(bore[1] - truth["boresight_pitch_deg"]),
              "boresight_heading_deg": float(bore[2] - truth["boresight_heading_deg"]),
              "range_bias_m": float(res.range_bias - truth["range_bias_m"])}
    return {"errors": errors, "sigma": res.sigma, "n_planes": len(index), "n_points": int(obs.rho.size),
            "iterations": res.iterations, "rms_m": res.rms_m, "seconds": time.perf_counter() - t}


# --- a seed -------------------------------------------------------------------------------------
def run_seed(work, seed, kind, sizes, keep=False):
    """Simulate, calibrate and compare one flight; a dict (status "ok" or the error)."""
    from plugin.core.sim.simulator import simulate

    row = {"seed": seed, "kind": kind, "status": "ok"}
    sim_dir = os.path.join(work, f"{kind}_{seed}")
    out = sim_dir + "_calibration"
    try:
        t = time.perf_counter()
        sim = simulate(sim_dir, preset=PRESET, seed=seed, overrides=flight_overrides(seed, kind, sizes))
        row["simulate_s"] = time.perf_counter() - t
        truth = sim.truth_data
        lines = truth["flight_lines"]
        row.update({"n_strips": len(lines), "n_points": int(sum(ln["n_points"] for ln in lines)),
                    "control_planes": len(truth.get("control", {}).get("plane_ids", [])),
                    "true": truth["true"]})
        doc, wall, text, code = run_calibrate(sim.config, out)
        row["calibrate_s"] = wall
        if doc is None:
            row["status"] = f"calibrate exit {code}: {text.splitlines()[-1] if text else ''}"
            return row
        row.update({"estimates": estimates(doc, truth), "sigma0": doc.get("sigma0"), "n_planes": doc.get("n_planes"),
                    "n_obs": doc.get("n_points"), "converged": doc.get("converged"),
                    "warnings": list(doc.get("warnings", [])), "rms": strip_rms(sim, out),
                    "control_used": sum(1 for p in doc["adjustment"]["planes"] if p.get("control")),
                    "trajectory": trajectory_residuals(sim, doc),
                    "attitude_mean_deg": mean_attitude_error(sim).tolist()})
        if kind in COMPARISONS:
            matched = match_planes(doc, sim)
            row["reference"] = reference_solution(sim, matched, seed)
            row["reference"]["stripcal_planes_matched"] = [len(matched), len(doc["adjustment"]["planes"])]
    except Exception as exc:  # noqa: BLE001 - one failing seed must not lose the others
        row["status"] = f"error: {type(exc).__name__}: {error_summary(exc)}"
        row["traceback"] = traceback.format_exc()
    finally:
        if not keep:
            import shutil

            for d in (sim_dir, out):
                shutil.rmtree(d, ignore_errors=True)
    return row


def _worker(args):
    return run_seed(*args)


# --- the tables ---------------------------------------------------------------------------------
def _rms(v):
    v = np.asarray([x for x in v if x is not None], dtype=float)
    return float(np.sqrt(np.mean(v * v))) if v.size else None


def summarize(rows):
    """Per parameter over the realistic seeds; the strips' RMS; the constant-error comparison."""
    ok = [r for r in rows if r["status"] == "ok" and r["kind"] == "realistic"]
    params = sorted({p for r in ok for p in r["estimates"]},
                    key=lambda p: (PARAMETERS.index(p) if p in PARAMETERS else len(PARAMETERS), p))
    table = {}
    for p in params:
        e = [r["estimates"][p] for r in ok if p in r["estimates"]]
        err = np.array([x["error"] for x in e])
        z = np.array([x["z"] for x in e if x["z"] is not None])
        sig = [x["sigma"] for x in e if x["sigma"] is not None]
        row = {"n": len(e), "n_fixed": sum(x["fixed"] for x in e), "mean_error": float(err.mean()),
               "rms_error": _rms(err), "max_abs_error": float(np.abs(err).max()),
               "median_sigma": float(np.median(sig)) if sig else None, "rms_z": _rms(z),
               "max_abs_z": float(np.abs(z).max()) if z.size else None,
               # a parameter StripCal had to fix is not "within 4 sigma": it has none
               "within_4_sigma": int(np.sum(np.abs(z) <= TARGETS["z_max"])), "errors": err.tolist()}
        row["z_rms_ok"] = row["rms_z"] is not None and TARGETS["z_rms"][0] <= row["rms_z"] <= TARGETS["z_rms"][1]
        if p in BORESIGHT:
            row["within_target"] = int(np.sum(np.abs(err) <= TARGETS["boresight_deg"]))
            with_mean = [(r["estimates"][p]["error"], r["attitude_mean_deg"][BORESIGHT.index(p)]) for r in ok
                         if p in r["estimates"] and r.get("attitude_mean_deg") is not None]
            if len(with_mean) >= 2:
                e, m = np.array(with_mean).T
                varied = e.std() > 0 and m.std() > 0    # a correlation needs both to vary
                row["attitude_mean"] = {"n": int(e.size), "rms_mean_deg": _rms(m),
                                        "correlation": float(np.corrcoef(e, m)[0, 1]) if varied else None,
                                        "rms_error_less_mean_deg": _rms(e + m)}
        if p == "range_bias_m":
            for label, want in (("with_control", True), ("without_control", False)):
                ee = [r["estimates"][p] for r in ok if p in r["estimates"] and (r["control_planes"] > 0) == want]
                if ee:
                    row[label] = _range_bias_summary(ee)
        table[p] = row
    ratios = [r["rms"]["ratio"] for r in ok]
    strips = {"n": len(ok), "rms_delivered_m": _rms([r["rms"]["delivered"] for r in ok]),
              "rms_corrected_m": _rms([r["rms"]["corrected"] for r in ok]),
              "rms_true_parameters_m": _rms([r["rms"]["true_parameters"] for r in ok]),
              "ratio_max": float(max(ratios)) if ratios else None,
              "ratio_median": float(np.median(ratios)) if ratios else None,
              "seeds_further_than_truth": int(sum(x > TARGETS["rms_ratio"] for x in ratios))}
    traj = {}
    if ok:
        traj = {"source": ok[0]["trajectory"]["source"],
                "true_rms": np.sqrt(np.mean([np.square(r["trajectory"]["true_rms"]) for r in ok], axis=0)).tolist(),
                "residual_rms": np.sqrt(np.mean([np.square(r["trajectory"]["residual_rms"]) for r in ok], axis=0)).tolist()}
        pooled = [[z for r in ok for z in (r["trajectory"].get("knot_z") or [[]] * 6)[j]] for j in range(6)]
        if all(pooled):
            traj["knot_z"] = [{"n": len(z), "rms_z": _rms(z), "max_abs_z": float(np.max(np.abs(z))),
                               "within_4_sigma": int(np.sum(np.abs(z) <= TARGETS["z_max"]))} for z in pooled]
    comparison = {}
    for kind in COMPARISONS:
        const = [r for r in rows if r["status"] == "ok" and r["kind"] == kind and "reference" in r]
        for p in BORESIGHT + ("range_bias_m",):
            s = [r["estimates"][p]["error"] for r in const if p in r["estimates"]]
            f = [r["reference"]["errors"][p] for r in const]
            if s:
                comparison.setdefault(kind, {})[p] = {
                    "n": len(s), "stripcal_rms": _rms(s), "reference_rms": _rms(f),
                    "stripcal_max": float(np.max(np.abs(s))), "reference_max": float(np.max(np.abs(f))),
                    "stripcal": s, "reference": f}
    met = {
        "boresight_within_0.002deg": all(table[p].get("within_target") == table[p]["n"] for p in BORESIGHT if p in table),
        "boresight_within_4sigma": all(table[p]["within_4_sigma"] == table[p]["n"] for p in BORESIGHT if p in table),
        "rms_z_0.65_to_1.5": all(row["z_rms_ok"] for row in table.values()),
        "trajectory_corrections_rms_z_0.65_to_1.5": bool(traj.get("knot_z")) and all(
            TARGETS["z_rms"][0] <= c["rms_z"] <= TARGETS["z_rms"][1] for c in traj["knot_z"]),
        "range_bias_1cm_with_control": ("range_bias_m" in table and "with_control" in table["range_bias_m"]
                                        and table["range_bias_m"]["with_control"]["within_1cm"]
                                        == table["range_bias_m"]["with_control"]["n"]),
        "corrected_no_further_than_truth": strips["seeds_further_than_truth"] == 0 and bool(ok),
        "constant_errors_no_worse_than_reference": bool(comparison) and all(
            c["stripcal_rms"] <= c["reference_rms"] for table in comparison.values() for p, c in table.items()
            if p in BORESIGHT),
    }
    failed = [{"seed": r["seed"], "kind": r["kind"], "status": r["status"]} for r in rows if r["status"] != "ok"]
    return {"parameters": table, "strips": strips, "trajectory": traj, "constant_comparison": comparison,
            "control_points": control_points(rows), "met": met, "failed": failed}


def control_points(rows):
    """The range bias of the flights whose control is ground control points, beside the same
    seeds' flights with control planes (None without such flights)."""
    gcp = {r["seed"]: r for r in rows if r["status"] == "ok" and r["kind"] == "gcp" and "range_bias_m" in r["estimates"]}
    if not gcp:
        return None
    planes = {r["seed"]: r for r in rows if r["status"] == "ok" and r["kind"] == "realistic" and r["seed"] in gcp}
    out = dict(_range_bias_summary([gcp[s]["estimates"]["range_bias_m"] for s in sorted(gcp)]),
               control_used=[gcp[s].get("control_used") for s in sorted(gcp)], control_points=CONTROL_PLANES)
    paired = [s for s in sorted(gcp) if s in planes and "range_bias_m" in planes[s]["estimates"]]
    if paired:
        out["planes_same_seeds"] = _range_bias_summary([planes[s]["estimates"]["range_bias_m"] for s in paired])
    return out


def _range_bias_summary(estimates):
    """Over the flights' range-bias estimates: count, RMS and largest error, median sigma, RMS
    error/sigma and how many lie within the 1 cm target."""
    v = np.array([x["error"] for x in estimates])
    return {"n": len(estimates), "rms_error": _rms(v), "max_abs_error": float(np.abs(v).max()),
            "median_sigma": float(np.median([x["sigma"] for x in estimates if x["sigma"]] or [np.nan])),
            "rms_z": _rms([x["z"] for x in estimates]),
            "within_1cm": int(np.sum(np.abs(v) <= TARGETS["range_bias_control_m"]))}


def _yes(ok):
    return "yes" if ok else "**no**"


def _unit(p):
    return "deg" if p.endswith("_deg") else ("m" if p.endswith("_m") else "")


def markdown(doc):
    m, s = doc["meta"], doc["summary"]
    mc = m["machine"]
    lines = [f"Measured {m['date']} with `{m['command']}` ({m['duration_s'] / 60:.1f} min, commit {m['commit'] or '?'}, "
             f"{m['jobs']} job(s)) on {mc['cores']} cores {mc['cpu']}; load average {_f(m['loadavg_start'][0])} at "
             f"the start, {_f(m['loadavg_end'][0])} at the end"
             + (f", other processes kept {_f(m['other_cores'])} cores busy on average" if m.get("other_cores") is not None
                else "") + f". {m['n_realistic']} flights of the realistic profile "
             f"({m['n_with_control']} with {CONTROL_PLANES} control planes"
             + (f", flown again with {CONTROL_PLANES} ground control points instead" if m.get("n_gcp") else "")
             + f"), {m['n_constant']} with constant trajectory errors; {m['flight']}.", ""]
    if s["failed"]:
        lines += ["**Failed seeds**: " + "; ".join(f"{f['kind']} {f['seed']}: {f['status']}" for f in s["failed"]), ""]
    lines += ["| Parameter | Seeds | RMS error | Max abs error | Median sigma | RMS error/sigma | Max abs error/sigma "
              "| Within 4 sigma | Target met |", "|---|---|---|---|---|---|---|---|---|"]
    for p, r in s["parameters"].items():
        u = _unit(p)
        checks = [r["z_rms_ok"], r["within_4_sigma"] == r["n"]]
        note = f"RMS z in {TARGETS['z_rms'][0]}-{TARGETS['z_rms'][1]}: {_yes(r['z_rms_ok'])}"
        if r["n_fixed"]:
            note += f"; **fixed by StripCal (not determinable) on {r['n_fixed']} seeds**"
        if p in BORESIGHT:
            checks.append(r["within_target"] == r["n"])
            note += f"; {r['within_target']}/{r['n']} within {TARGETS['boresight_deg']} deg"
        lines.append(f"| {p} | {r['n']} | {_f(r['rms_error'])} {u} | {_f(r['max_abs_error'])} {u} | "
                     f"{_f(r['median_sigma'])} {u} | {_f(r['rms_z'])} | {_f(r['max_abs_z'])} | "
                     f"{r['within_4_sigma']}/{r['n']} | {_yes(all(checks))} ({note}) |")
    rb = s["parameters"].get("range_bias_m", {})
    for label, text in (("with_control", f"with {CONTROL_PLANES} control planes"), ("without_control", "without control")):
        if label in rb:
            c = rb[label]
            target = (f"{c['within_1cm']}/{c['n']} within 1 cm: {_yes(c['within_1cm'] == c['n'])}"
                      if label == "with_control" else "-")
            lines.append(f"| range_bias_m {text} | {c['n']} | {_f(c['rms_error'])} m | {_f(c['max_abs_error'])} m | "
                         f"{_f(c['median_sigma'])} m | {_f(c['rms_z'])} | | | {target} |")
    cp = s.get("control_points")
    if cp:
        used = [u for u in cp["control_used"] if u is not None]
        same = cp.get("planes_same_seeds")
        lines.append(f"| range_bias_m with {cp['control_points']} ground control points instead (the same flights) | "
                     f"{cp['n']} | {_f(cp['rms_error'])} m | {_f(cp['max_abs_error'])} m | {_f(cp['median_sigma'])} m | "
                     f"{_f(cp['rms_z'])} | | | {cp['within_1cm']}/{cp['n']} within 1 cm; "
                     f"{sum(u == cp['control_points'] for u in used)}/{len(used)} flights held every point"
                     + (f"; the planes on the same seeds: RMS {_f(same['rms_error'])} m, median sigma "
                        f"{_f(same['median_sigma'])} m" if same else "") + " |")
    st = s["strips"]
    lines += ["", "| Corrected strips against the true points (3D RMS over all points) | |", "|---|---|",
              f"| As delivered (a priori calibration) | {_f(st['rms_delivered_m'])} m |",
              f"| True calibration alone, same recorded trajectory | {_f(st['rms_true_parameters_m'])} m |",
              f"| StripCal's corrected strips | {_f(st['rms_corrected_m'])} m |",
              f"| Ratio corrected / true calibration: median, max (target <= 1) | {_f(st['ratio_median'])}, "
              f"{_f(st['ratio_max'])}: {st['seeds_further_than_truth']}/{st['n']} seeds further: "
              f"{_yes(st['seeds_further_than_truth'] == 0)} |"]
    tr = s["trajectory"]
    if tr:
        comp = ("east", "north", "up", "roll", "pitch", "heading")
        lines += ["", f"| Trajectory errors (RMS over the strips' time; estimate from `{tr['source']}`) | "
                  + " | ".join(comp) + " |", "|---|" + "---|" * 6,
                  "| True error (what a perfect correction removes) | " + " | ".join(
                      f"{_f(v)} {'m' if i < 3 else 'deg'}" for i, v in enumerate(tr["true_rms"])) + " |",
                  "| Left after StripCal's correction | " + " | ".join(
                      f"{_f(v)} {'m' if i < 3 else 'deg'}" for i, v in enumerate(tr["residual_rms"])) + " |"]
        if tr.get("knot_z"):
            kz = tr["knot_z"]
            lines += [f"| At the corrections' knots ({kz[0]['n']} over the seeds): RMS error/sigma, the error against "
                      "the true error's least-squares fit on the same knots (target 0.65-1.5) | " + " | ".join(
                          f"{_f(c['rms_z'])}" for c in kz) + " |",
                      "| At the knots: max abs error/sigma; within 4 sigma | " + " | ".join(
                          f"{_f(c['max_abs_z'])}; {c['within_4_sigma']}/{c['n']}" for c in kz) + " |"]
    att = {p: r["attitude_mean"] for p, r in s["parameters"].items() if r.get("attitude_mean")}
    if att:
        lines += ["", "| Bore-sight error and the flight's mean attitude error (deg) | RMS error | RMS mean error of "
                  "the recorded attitude | Correlation | RMS of error + mean (the rest) |", "|---|---|---|---|---|"]
        for p, a in att.items():
            lines.append(f"| {p} | {_f(s['parameters'][p]['rms_error'])} | {_f(a['rms_mean_deg'])} | "
                         f"{'-' if a['correlation'] is None else format(a['correlation'], '+.2f')} | "
                         f"{_f(a['rms_error_less_mean_deg'])} |")
    cc = s["constant_comparison"]
    if cc:
        lines += ["", "| Constant trajectory errors only | Seeds | StripCal RMS error | Point-to-plane RMS error "
                  "| StripCal max | Point-to-plane max | StripCal no worse | Squared errors, StripCal less "
                  "point-to-plane: mean +- its standard error over the seeds |", "|---|---|---|---|---|---|---|---|"]
        for kind, table in cc.items():
            for p, c in table.items():
                u = _unit(p)
                lines.append(f"| {p}, {COMPARISONS[kind]} | {c['n']} | {_f(c['stripcal_rms'])} {u} | "
                             f"{_f(c['reference_rms'])} {u} | {_f(c['stripcal_max'])} {u} | {_f(c['reference_max'])} {u} | "
                             f"{_yes(c['stripcal_rms'] <= c['reference_rms']) if p in BORESIGHT else '-'} | "
                             f"{paired_difference(c['stripcal'], c['reference'], u)} |")
    lines += ["", "Targets met: " + "; ".join(f"{k.replace('_', ' ')}: {_yes(v)}" for k, v in s["met"].items()) + "."]
    return "\n".join(lines) + "\n"


def paired_difference(stripcal, reference, unit):
    """The seeds' squared errors, StripCal's less the reference's: "mean +- standard error unit^2",
    and whether StripCal's are larger by more than two standard errors (a difference the seeds
    show, not their noise)."""
    d = np.square(np.asarray(stripcal, dtype=float)) - np.square(np.asarray(reference, dtype=float))
    if d.size < 2:
        return "-"
    mean, se = float(d.mean()), float(d.std(ddof=1) / np.sqrt(d.size))
    verdict = "larger beyond 2 s.e." if mean > 2.0 * se else ("smaller beyond 2 s.e." if mean < -2.0 * se
                                                              else "within 2 s.e.")
    return f"{mean:+.2g} +- {se:.2g} {unit}^2: {verdict}"


def seed_table(doc):
    """One line per seed: errors (error/sigma) of the bore-sight and the range bias, RMS ratio."""
    cols = BORESIGHT + ("range_bias_m",)
    lines = ["| Flight | Seed | Control planes | " + " | ".join(f"{c} (error/sigma)" for c in cols)
             + " | 3D RMS corrected / true calibration | Reference (point-to-plane) bore-sight errors |",
             "|---|---|---|" + "---|" * len(cols) + "---|---|"]
    for r in doc["rows"]:
        if r["status"] != "ok":
            lines.append(f"| {r['kind']} | {r['seed']} | | {r['status']} |" + " |" * (len(cols) + 1))
            continue
        cells = []
        for c in cols:
            e = r["estimates"].get(c)
            cells.append("-" if e is None else (f"{e['error']:+.4f} (fixed)" if e["fixed"] else
                                                 f"{e['error']:+.4f} ({e['z']:+.1f})"))
        ref = r.get("reference", {}).get("errors")
        ref_text = ", ".join(f"{ref[c]:+.4f}" for c in BORESIGHT) if ref else ""
        lines.append(f"| {r['kind']} | {r['seed']} | {r['control_planes']} | " + " | ".join(cells)
                     + f" | {r['rms']['ratio']:.3f} | {ref_text} |")
    return "\n".join(lines) + "\n"


def write_readme(text, path=os.path.join(ROOT, "README.md")):
    """Put the table between the README's accuracy-table markers (False when they are missing)."""
    with open(path, encoding="utf-8") as fh:
        readme = fh.read()
    if TABLE_START not in readme or TABLE_END not in readme:
        return False
    head, rest = readme.split(TABLE_START, 1)
    _, tail = rest.split(TABLE_END, 1)
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(head + TABLE_START + "\n" + text + TABLE_END + tail)
    return True


def run(work, sizes, seeds=None, constant_seeds=None, jobs=1, keep=False, progress=print):
    """The rows of every seed (realistic first, then the two constant-error kinds, then the
    realistic flights with control planes again with ground control points)."""
    n_real = sizes["seeds"] if seeds is None else seeds
    n_const = sizes["constant_seeds"] if constant_seeds is None else constant_seeds
    n_height = sizes["height_seeds"] if constant_seeds is None else constant_seeds
    tasks = [(work, FIRST_SEED + i, "realistic", sizes, keep) for i in range(n_real)]
    tasks += [(work, FIRST_SEED + 500 + i, "constant", sizes, keep) for i in range(n_const)]
    tasks += [(work, FIRST_SEED + 700 + i, "height", sizes, keep) for i in range(n_height)]
    # the flights with control planes once more, their control surveyed as points
    tasks += [(work, FIRST_SEED + i, "gcp", sizes, keep) for i in range(n_real)
              if flight_overrides(FIRST_SEED + i, "realistic", sizes)["n_control_planes"]]
    rows = []

    def report(r):
        e = r.get("estimates", {})
        msg = ", ".join(f"{p.split('_')[1]} {e[p]['error']:+.4f}{' (fixed)' if e[p]['fixed'] else ''}"
                        for p in BORESIGHT if p in e)
        ratio = r.get("rms", {}).get("ratio")
        progress(f"  {r['kind']} seed {r['seed']}: {r['status']}" + (f"; errors {msg}; RMS ratio {ratio:.3f}"
                                                                       if ratio else ""))
    if jobs > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=jobs) as pool:
            for r in pool.map(_worker, tasks):
                report(r)
                rows.append(r)
    else:
        for task in tasks:
            r = run_seed(*task)
            report(r)
            rows.append(r)
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m bench.accuracy", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="2 + 1 small flights (about a minute)")
    p.add_argument("--seeds", type=int, help="realistic flights (default 24; quick 2)")
    p.add_argument("--constant-seeds", type=int,
                   help="flights of each constant-error kind (default 8 + 8: all components, heights only; quick 1 + 0)")
    p.add_argument("--pulse-rate", type=float, metavar="HZ",
                   help="the flights' pulse rate (default the preset's 15 kHz: about 1-2 points a square metre; "
                        "60000 flies the same seeds four times as densely)")
    p.add_argument("--jobs", type=int, default=1, help="flights at once (each calibrate is a process of its own)")
    p.add_argument("--keep", metavar="DIR", help="keep the flights and calibrations in DIR")
    p.add_argument("--out", help="results JSON (the Markdown beside it); default bench/accuracy-results.json "
                                 "(bench/accuracy-results-quick.json with --quick)")
    p.add_argument("--readme", action="store_true", help="write the table into README.md between its markers")
    p.add_argument("--render", metavar="JSON", help="only write the Markdown (and README) again from a results JSON")
    args = p.parse_args(argv)
    if args.render:
        with open(args.render, encoding="utf-8") as fh:
            doc = json.load(fh)
        doc["summary"] = summarize(doc["rows"])     # the tables of this version from the rows
        return _write(doc, args.render, args.readme)
    sizes = SIZES["quick" if args.quick else "full"]
    if args.pulse_rate:
        sizes = dict(sizes, overrides=dict(sizes["overrides"], pulse_rate_hz=float(args.pulse_rate)))
    t0 = time.perf_counter()
    date, load0, cpu0 = now_iso(), os.getloadavg(), _cpu_seconds()
    if args.keep:
        os.makedirs(args.keep, exist_ok=True)
        rows = run(args.keep, sizes, args.seeds, args.constant_seeds, args.jobs, keep=True)
    else:
        with tempfile.TemporaryDirectory(prefix="stripcal_accuracy_") as work:
            rows = run(work, sizes, args.seeds, args.constant_seeds, args.jobs)
    from plugin.core.sim.simulator import PRESETS

    pre = dict(PRESETS[PRESET], **sizes["overrides"])
    ok = [r for r in rows if r["status"] == "ok"]
    flight = (f"{len(pre['lines'])} strips, {pre['pulse_rate_hz'] / 1000:g} kHz, about "
              f"{int(np.median([r['n_points'] for r in ok])) if ok else 0:,} points a flight")
    doc = {"meta": {"date": date, "command": "python -m bench.accuracy" + "".join(f" {a}" for a in (argv or sys.argv[1:])),
                    "quick": bool(args.quick), "duration_s": time.perf_counter() - t0, "commit": git_commit(),
                    "machine": machine(), "jobs": args.jobs, "loadavg_start": load0, "loadavg_end": os.getloadavg(),
                    "other_cores": _other_cores(cpu0, time.perf_counter() - t0),
                    "n_realistic": sum(r["kind"] == "realistic" for r in rows),
                    "n_with_control": sum(r["kind"] == "realistic" and r.get("control_planes", 0) > 0 for r in rows),
                    "n_constant": sum(r["kind"] in COMPARISONS for r in rows), "flight": flight,
                    "n_gcp": sum(r["kind"] == "gcp" for r in rows),
                    "targets": TARGETS, "preset": PRESET, "overrides": sizes["overrides"]},
           "summary": summarize(rows), "rows": rows}
    out = args.out or os.path.join(ROOT, "bench", "accuracy-results-quick.json" if args.quick else "accuracy-results.json")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with open(out, "w", encoding="utf-8") as fh:
        json.dump(doc, fh, indent=1, default=float)
    return _write(doc, out, args.readme)


def _write(doc, out, readme):
    """The Markdown beside the results JSON (summary, then one line per seed); the README's table."""
    text = markdown(doc)
    md = os.path.splitext(out)[0] + ".md"
    with open(md, "w", encoding="utf-8") as fh:
        fh.write(text + "\n## Per flight\n\n" + seed_table(doc))
    print()
    print(text)
    print(f"written: {out}, {md}")
    if readme:
        print("README.md table updated" if write_readme(text) else "README.md has no accuracy-table markers")
    return 0


if __name__ == "__main__":
    sys.exit(main())
