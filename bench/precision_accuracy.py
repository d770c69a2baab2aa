"""Accuracy of the precision analysis over many simulated static scans (not a speed benchmark).

    python -m bench.precision_accuracy [--seeds 200] [--las-seeds 5] [--out bench/precision_accuracy.json]

Per preset (static: the seed's nine targets and Table 1 noise; static-range: 80 to 1,600 m with
the SNR model), for every seed: each target's STD_R and STD_A against the simulated value (the
issue's contract is 5 %; at 1,355 samples one standard error of a std is 1.9 %, so 5 % is 2.6
standard errors and about 1 target in 100 falls outside by chance), whether every outlier was
found and nothing else, and whether clustering gives every sample its target. --las-seeds: the
LAS route (points at 1 mm and at 1 cm with the SBET, reconstructed): how much of STD_A is the
file's rounding. Writes JSON and a Markdown table beside it.
"""

import argparse
import json
import os
import tempfile
import time

import numpy as np

from plugin.core.io.observations import RawObservations
from plugin.core.precision import PrecisionOptions, analyse, assign_targets
from plugin.core.sim.static import STATIC_PRESETS, StaticInstrument, simulate_static, static_samples

from .common import ROOT, git_commit, machine, now_iso


def _observations(preset, seed):
    spec = STATIC_PRESETS[preset]
    targets = spec["targets"]()
    s, truth = static_samples(targets, StaticInstrument(), spec["samples"], seed)
    ids = [t.id for t in targets]
    obs = RawObservations(time=s["time"], range_m=s["range_m"], scan_angle_deg=s["angle_deg"],
                          intensity=s["intensity"], target=s["target"].astype(np.int64), target_ids=ids,
                          sources=[f"{preset} seed {seed}"])
    return obs, truth


def run_preset(preset, seeds):
    ratios_r, ratios_a, outliers_ok, cluster_ok, n_targets = [], [], 0, 0, 0
    for seed in seeds:
        obs, truth = _observations(preset, seed)
        res = analyse(obs)
        start = 0
        for t, tt in zip(res.targets, truth):
            ratios_r.append(t.range.std / tt["range_std_m"] - 1.0)
            ratios_a.append(t.angle.std / tt["angle_std_deg"] - 1.0)
            found = (start + np.flatnonzero(t.samples.outlier)).tolist()
            outliers_ok += found == tt["outlier_rows"]
            start += tt["n"]
            n_targets += 1
        labels, ids, _, _ = assign_targets(obs, PrecisionOptions(targets="cluster"))
        cluster_ok += len(ids) == len(truth) and np.array_equal(labels, obs.target)
    r, a = np.abs(ratios_r), np.abs(ratios_a)
    return {"preset": preset, "seeds": len(seeds), "targets": n_targets,
            "range_rel_error_rms": float(np.sqrt(np.mean(np.square(ratios_r)))), "range_rel_error_max": float(r.max()),
            "range_beyond_5pct": int((r > 0.05).sum()),
            "angle_rel_error_rms": float(np.sqrt(np.mean(np.square(ratios_a)))), "angle_rel_error_max": float(a.max()),
            "angle_beyond_5pct": int((a > 0.05).sum()),
            "expected_beyond_5pct_per_quantity": float(n_targets * _two_sided(0.05 * np.sqrt(2 * 1354))),
            "targets_outliers_exact": int(outliers_ok), "scans_clustered_exactly": int(cluster_ok)}


def _two_sided(z):
    from scipy.stats import norm

    return 2.0 * norm.sf(z)


def run_las(seeds, scale):
    """The LAS route: STD_A measured from reconstructed points over the simulated value."""
    from plugin.workflow import pipeline

    rel, floors = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            sim = simulate_static(os.path.join(tmp, f"s{seed}"), seed=seed, las_scale_m=scale)
            res = pipeline.run(dict(json.load(open(sim.config_las)), out=os.path.join(tmp, f"o{seed}"),
                                    precision={"inputs": [sim.las]}, trajectory=sim.trajectory))
            for t, tt in zip(res["precision"]["targets"], sim.truth_data["targets"]):
                rel.append(t["angle_std_deg"] / tt["angle_std_deg"] - 1.0)
                floors.append(t["angle_resolution_std_deg"])
    return {"las_scale_m": scale, "seeds": len(seeds), "angle_std_over_simulated_mean": float(np.mean(rel)),
            "angle_std_over_simulated_max": float(np.max(rel)), "resolution_std_deg_median": float(np.median(floors))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=200)
    ap.add_argument("--las-seeds", type=int, default=3)
    ap.add_argument("--out", default=os.path.join(ROOT, "bench", "precision_accuracy.json"))
    args = ap.parse_args(argv)
    t0 = time.time()
    rows = [run_preset(p, range(k * 100_000, k * 100_000 + args.seeds))      # distinct noise per preset
            for k, p in enumerate(("static", "static-range"))]
    las = [run_las(range(args.las_seeds), s) for s in (0.001, 0.01)] if args.las_seeds else []
    doc = {"date": now_iso(), "commit": git_commit(), "machine": machine(), "load": os.getloadavg()[0],
           "seconds": time.time() - t0, "presets": rows, "las": las}
    with open(args.out, "w", encoding="utf-8") as fh:
        json.dump(doc, fh, indent=2)
    lines = ["| preset | seeds | targets | STD_R rel. error RMS / max | beyond 5 % | STD_A rel. error RMS / max | "
             "beyond 5 % | expected beyond 5 % (each) | outliers exact | clusters exact |", "|" + "---|" * 10]
    for r in rows:
        lines.append(f"| {r['preset']} | {r['seeds']} | {r['targets']} | {100 * r['range_rel_error_rms']:.2f} / "
                     f"{100 * r['range_rel_error_max']:.2f} % | {r['range_beyond_5pct']} | "
                     f"{100 * r['angle_rel_error_rms']:.2f} / {100 * r['angle_rel_error_max']:.2f} % | "
                     f"{r['angle_beyond_5pct']} | {r['expected_beyond_5pct_per_quantity']:.1f} | "
                     f"{r['targets_outliers_exact']} of {r['targets']} | "
                     f"{r['scans_clustered_exactly']} of {r['seeds']} |")
    for r in las:
        lines.append(f"\nLAS route, scale {r['las_scale_m']} m ({r['seeds']} seeds): STD_A / simulated - 1 = "
                     f"{100 * r['angle_std_over_simulated_mean']:+.1f} % "
                     f"(max {100 * r['angle_std_over_simulated_max']:+.1f} %),"
                     f" resolution alone {r['resolution_std_deg_median']:.2g} deg")
    lines.append(f"\n{doc['date']}, load {doc['load']:.1f}, {doc['seconds']:.0f} s")
    with open(os.path.splitext(args.out)[0] + ".md", "w", encoding="utf-8") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
