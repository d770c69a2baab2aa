"""Benchmark: the plane search on the same scene at 1 to 200 points per square metre.

The simulator's "small" scene (40 buildings with gable, hip and flat roofs on rolling terrain)
flown by its two opposite lines at 550 m, once per density (the pulse rate scaled: nominal
density = pulse rate / (speed x swath) per strip). Each flight goes through calibrate's own
front half: the strips read and thinned chunk by chunk (planes.thin_cell_m), reconstructed,
and the plane stage (stages.find_planes). Scored against the simulator's truth (each point's
face in truth_points.npz):

- candidates: the roof faces (gable, hip, flat) that both strips see over at least
  SEEN_M2 square metres (a face's point count / the strip's density): the same faces at
  every density;
- a face is recovered when a tie plane's members are at least PURE of its points and every
  strip's fit of its (uncorrected) points is within RECOVER_ANGLE_DEG of the true normal;
- accuracy: per recovered face and strip, the formal standard deviation of the fitted normal
  (sigma0 / sqrt(the middle eigenvalue of the points' scatter): what the noise and the
  points' extent leave), its median; also the median plane sigma0 and, for information, the
  RMS angle between the strips' fits and the true normal (dominated by the uncorrected
  strips' tilts, the same at every density).

The target: recall and normal accuracy at every density above 4 pts/m2 no worse than at
4 pts/m2.
"""

import os
import time

import numpy as np

SEEN_M2 = 15.0
PURE = 0.9
RECOVER_ANGLE_DEG = 0.5
SWATH_HALF_DEG = 20.0
SEED = 5


def _flight(work, density, workers=2):
    """Simulate (once) the scene at ``density`` nominal pts/m2 per strip; its SimResult."""
    from plugin.core.sim.simulator import PRESETS, open_simulation, simulate

    p = PRESETS["small"]
    lines = p["lines"][:2]
    swath = 2.0 * lines[0][3] * np.tan(np.radians(p["half_fov_deg"]))
    rate = float(density) * p["speed_m_s"] * swath
    out = os.path.join(work, f"density_{density:g}")
    if os.path.isfile(os.path.join(out, "truth.json")):
        return open_simulation(out)
    return simulate(out, "small", seed=SEED, overrides={"pulse_rate_hz": rate, "lines": lines},
                    truth_points=("plane_id",), workers=workers)


def _search(sim, thin_cell_m=None):
    """calibrate's read, reconstruction and plane stage on a simulated flight."""
    import json

    from plugin.core.config import load_config
    from plugin.workflow import stages
    from plugin.workflow.inputs import load_inputs

    with open(sim.config, encoding="utf-8") as fh:
        cfg = json.load(fh)
    cfg["strips"] = [os.path.join(sim.out_dir, s) for s in cfg["strips"]]
    cfg["trajectory"] = os.path.join(sim.out_dir, cfg["trajectory"])
    cfg = load_config(cfg)
    if thin_cell_m is not None:
        cfg["planes"]["thin_cell_m"] = float(thin_cell_m)
    times = {}
    t = time.perf_counter()
    inputs = load_inputs(cfg, thin=cfg["planes"]["thin_cell_m"])
    times["read_s"] = time.perf_counter() - t
    t = time.perf_counter()
    frame = stages.strips_frame(inputs.strips, inputs.crs)
    points = stages.reconstruct_all(cfg, inputs, frame)
    times["reconstruct_s"] = time.perf_counter() - t
    t = time.perf_counter()
    planes = stages.find_planes(cfg, inputs, points, frame)
    times["planes_s"] = time.perf_counter() - t
    return inputs, planes, times, points


def _normal_sigma_deg(xyz):
    """Formal standard deviation of the normal of a plane fitted to points (N, 3), degrees."""
    q = xyz - xyz.mean(axis=0)
    lam = np.linalg.eigvalsh(q.T @ q)
    s0 = np.sqrt(max(lam[0], 0.0) / max(len(xyz) - 3, 1))
    return float(np.degrees(s0 / np.sqrt(max(lam[1], 1e-12))))


def score(sim, inputs, planes, density, points):
    """Recall and accuracy of the tie planes against the truth (see the module docstring)."""
    truth = sim.truth_data
    faces = {p["id"]: p for p in truth["planes"]}
    with np.load(sim.truth_points) as z:
        pid = [z[f"{s.name}_plane_id"] for s in inputs.strips]
    roofs = {i for i, f in faces.items() if f["kind"] in ("roof", "flat_roof")}
    seen = {}
    for f in pid:
        vals, cnt = np.unique(f[f >= 0], return_counts=True)
        for v, c in zip(vals, cnt):
            if int(v) in roofs and c / density >= SEEN_M2:
                seen[int(v)] = seen.get(int(v), 0) + 1
    candidates = {v for v, n in seen.items() if n >= 2}
    recovered, angles, sigma0, mixed, formal = set(), [], [], 0, []
    for p in planes:
        ids = np.concatenate([pid[k][inputs.strips[k].index[m]] for k, m in p.members.items()])
        vals, cnt = np.unique(ids, return_counts=True)
        major = int(vals[np.argmax(cnt)])
        if cnt.max() < PURE * ids.size:
            mixed += 1
            continue
        if major not in roofs:
            continue
        n_true = np.asarray(faces[major]["normal"], float)
        ang = [np.degrees(np.arccos(min(1.0, abs(float(p.stats[k]["normal"] @ n_true))))) for k in p.strips]
        sigma0.append(p.sigma0)
        if max(ang) <= RECOVER_ANGLE_DEG and major in candidates:
            recovered.add(major)
            angles += ang
            formal += [_normal_sigma_deg(points[k].xyz[m].astype(float)) for k, m in p.members.items()]
    return {"n_planes": len(planes), "roof_faces_seen": len(candidates), "recovered": len(recovered & candidates),
            "recall": len(recovered & candidates) / max(len(candidates), 1), "mixed_planes": mixed,
            "normal_sigma_deg": float(np.median(formal)) if formal else None,
            "normal_rms_deg": float(np.sqrt(np.mean(np.square(angles)))) if angles else None,
            "median_sigma0_m": float(np.median(sigma0)) if sigma0 else None}


def run(work, densities, progress=print, thin_cell_m=None, workers=2):
    """One row per density: the flight's size, the stage times, the score."""
    rows = []
    for d in densities:
        t = time.perf_counter()
        sim = _flight(work, d, workers)
        sim_s = time.perf_counter() - t
        n_points = sum(ln["n_points"] for ln in sim.truth_data["flight_lines"])
        inputs, planes, times, points = _search(sim, thin_cell_m)
        row = {"density_pts_m2": d, "n_points": n_points, "n_kept": int(sum(s.n for s in inputs.strips)),
               "simulate_s": sim_s, **times, **score(sim, inputs, planes, d, points)}
        del inputs, points
        rows.append(row)
        progress(f"  density {d:g} pts/m2: {n_points:,} points ({row['n_kept']:,} kept), "
                 f"{row['n_planes']} planes, recall {row['recovered']}/{row['roof_faces_seen']}, "
                 f"normal sigma {row['normal_sigma_deg']:.4f} deg, planes {times['planes_s']:.1f} s")
    ref = next((r for r in rows if r["density_pts_m2"] == 4), None)
    ok = None
    if ref is not None:
        ok = all(r["recall"] >= ref["recall"] - 0.02
                 and (r["normal_sigma_deg"] or 9) <= 1.1 * (ref["normal_sigma_deg"] or 9)
                 for r in rows if r["density_pts_m2"] > 4)
    return {"reference": "the same scene at 4 pts/m2", "rows": rows, "meets_target": ok,
            "target": "recall and normal sigma at every density above 4 pts/m2 no worse than at 4 pts/m2"}
