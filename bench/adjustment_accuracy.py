"""The adjustment's accuracy over many seeds on synthetic flights (tests/adjustment/flights.py):
six strips (opposite pairs, a higher line, cross lines) over a town of roofs, the trajectory
errors of issue 13's realistic profile (offsets per strip, Gauss-Markov wanders of 3-30 s and
60-600 s continuous over the flight, white noise) or its constant offsets only. Beside the
default model: a plain solution with free per-strip height offsets (the point-to-plane
reference of `make accuracy`, run through the same adjustment).

Per parameter: the error's RMS and maximum, the mean sigma, the RMS of error / sigma, and the
error minus the trajectory's own mean attitude error over the points (what a bore-sight cannot
be told apart from when the errors are added to the Euler angles); the corrected points'
3-D RMS against the truth beside the true calibration alone (each with its mean removed: the
common shift is invisible to tie planes).

    python -m bench.adjustment_accuracy --seeds 20 [--profile realistic|constant] [--first 200]

Minutes per seed on two cores; not part of `make bench`.
"""

import argparse
import dataclasses
import math
import time

import numpy as np

from plugin.core.adjustment.problem import AdjustOptions, TrajectoryModel
from plugin.core.adjustment.solve import adjust
from plugin.workflow.commands.calibrate import corrected_local
from tests.adjustment import flights as F

ANGLES = ("boresight_roll", "boresight_pitch", "boresight_heading")
TRUTH = {"boresight_roll": F.TRUE.boresight[0] - F.TRUE.scan_angle_bias, "boresight_pitch": F.TRUE.boresight[1],
         "boresight_heading": F.TRUE.boresight[2], "range_bias": F.TRUE.range_bias}
PLAIN = TrajectoryModel(components="z", knot_spacing_s=None, free=True)
PLAIN_SIGMAS = {"position_h": 0.002, "position_v": 0.002, "roll_pitch": math.radians(0.0003),
                "heading": math.radians(0.0003), "range": 0.02, "scan_angle": math.radians(0.0007)}


def flight(seed, constant_only=False, attitude_frame="navigation"):
    """A synthetic flight whose attitude wander is drawn in ``attitude_frame`` (navigation: an
    INS's tilt; body: each angle its own) and adjusted with the prior of that frame."""
    rng = np.random.default_rng(seed)
    planes = F.town(rng)
    strips = F.long_strips()
    errors = F.gauss_markov_errors(rng, strips, constant_only=constant_only, frame=attitude_frame)
    problem, truth = F.simulate(seed, n_per_group=25, planes=planes, strips=strips, errors=errors,
                                sigmas=F.gauss_markov_sigmas(),
                                trajectory_model=TrajectoryModel(attitude_frame=attitude_frame),
                                noise={"range": 0.02})
    true_err = np.vstack([errors(k, problem.time[problem.strip == k]) for k in range(len(strips))])
    return problem, truth["x"], true_err


def evaluate(problem, x, true_err, plain=False):
    p = dataclasses.replace(problem, trajectory=PLAIN, sigmas=PLAIN_SIGMAS) if plain else problem
    t = time.process_time()
    res = adjust(p, AdjustOptions(variance_components=not plain))
    out = {"cpu_s": time.process_time() - t, "iterations": res.iterations}
    for n in TRUTH:
        out[n] = (res.values[n] - TRUTH[n], res.sigmas[n])
    for k, n in enumerate(ANGLES):
        out[n + "_common"] = float(true_err[:, 3 + k].mean())
    est = corrected_local(problem, res.sensor, None if plain else res.trajectory_corrections)
    if plain:
        est[:, 2] += res.strip_offsets[problem.strip, 2]
    alone = corrected_local(problem, F.TRUE)
    keep = ~res.rejected
    out["rms_corrected"], out["rms_true_calibration"] = (
        float(np.sqrt(np.mean(np.sum((d[keep] - d[keep].mean(0)) ** 2, 1)))) for d in (est - x, alone - x))
    return out


def table(rows, which):
    lines = [f"{which}: {len(rows)} seeds",
             "| parameter | error RMS | max | mean sigma | RMS error/sigma | max error/sigma | error - trajectory's "
             "mean, RMS |", "|---|---|---|---|---|---|---|"]
    for n in TRUTH:
        e = np.array([r[which][n][0] for r in rows])
        s = np.array([r[which][n][1] for r in rows])
        f, unit = (1e3 * 180 / math.pi, "mdeg") if n != "range_bias" else (100.0, "cm")
        common = (np.sqrt(np.mean((e - np.array([r[which][n + "_common"] for r in rows])) ** 2)) * f
                  if n in ANGLES else float("nan"))
        lines.append(f"| {n} ({unit}) | {np.sqrt(np.mean(e ** 2)) * f:.3f} | {np.abs(e).max() * f:.3f} | "
                     f"{s.mean() * f:.3f} | {np.sqrt(np.mean((e / s) ** 2)):.2f} | {np.abs(e / s).max():.2f} | "
                     f"{common:.3f} |")
    est = np.array([r[which]["rms_corrected"] for r in rows])
    alone = np.array([r[which]["rms_true_calibration"] for r in rows])
    lines.append(f"corrected points vs truth: {100 * est.mean():.2f} cm (worst {np.max(est / alone):.2f} x) against "
                 f"{100 * alone.mean():.2f} cm with the true calibration alone; CPU "
                 f"{np.mean([r[which]['cpu_s'] for r in rows]):.1f} s per adjustment")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first", type=int, default=200)
    ap.add_argument("--profile", choices=("realistic", "constant"), default="realistic")
    ap.add_argument("--attitude-frame", choices=("navigation", "body"), default="navigation",
                    help="the frame the attitude wander is drawn and modelled in")
    args = ap.parse_args(argv)
    rows = []
    for seed in range(args.first, args.first + args.seeds):
        problem, x, true_err = flight(seed, args.profile == "constant", args.attitude_frame)
        rows.append({"model": evaluate(problem, x, true_err), "plain": evaluate(problem, x, true_err, plain=True)})
        print(f"seed {seed}: " + ", ".join(f"{n} {rows[-1]['model'][n][0] / rows[-1]['model'][n][1]:+.2f} sigma"
                                           for n in TRUTH), flush=True)
    print(table(rows, "model"))
    print(table(rows, "plain"))


if __name__ == "__main__":
    main()
