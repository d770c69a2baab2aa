"""simulate: write a synthetic calibration flight with known errors (strips, SBET, truth, config)."""

import os

from ...core.errors import ConfigError, OutputError
from ...core.io.staging import OutputStaging
from ...core.sim.simulator import PRESETS, existing_outputs, open_simulation, simulate
from ._common import add_options, options_from_args

NAME = "simulate"
HELP = ("simulate a calibration flight with known bore-sight, range and scan-angle errors: LAS strips, "
        "SBET trajectory, truth.json, truth_points.npz and a config.json ready for calibrate --config")


def add_arguments(p):
    add_options(p, NAME)


def config_from_args(args):
    return options_from_args(args, NAME)


def run(cfg, progress):
    out = cfg.get("out")
    if not out:
        raise ConfigError("out", "no output folder given: use --out DIR")
    preset = cfg.get("preset") or "medium"
    if preset not in PRESETS:
        raise ConfigError("preset", f"{preset!r} is not one of {', '.join(sorted(PRESETS))}")
    old = existing_outputs(out)
    if old and not cfg.get("overwrite"):
        raise OutputError(f"{out} already holds a simulation ({os.path.basename(old[0])}"
                          f"{' and more' if len(old) > 1 else ''}): use --overwrite or another --out")
    name = os.path.basename(os.path.abspath(out))
    with OutputStaging(out, overwrite=bool(cfg.get("overwrite"))) as st:
        simulate(st.staging, preset=preset, seed=int(cfg.get("seed") or 0), progress=progress,
                 config_out=os.path.join("..", name + "_calibration"))
    sim = open_simulation(os.path.abspath(out))   # a previous simulation's extra strips: removed by the commit
    truth = sim.truth_data
    return {
        "command": NAME, "out": sim.out_dir, "preset": preset, "seed": truth["seed"],
        "strips": sim.strips, "trajectory": sim.trajectory, "truth": sim.truth,
        "truth_points": sim.truth_points, "config": sim.config,
        "n_points": [ln["n_points"] for ln in truth["flight_lines"]],
        "n_planes": len(truth["planes"]), "n_buildings": len(truth["scene"]["buildings"]),
        "true": truth["true"], "notes": st.notes,
    }


def summary(result):
    t = result["true"]
    lines = [f"simulated preset '{result['preset']}' (seed {result['seed']}) in {result['out']}:",
             f"  {len(result['strips'])} strips, {sum(result['n_points'])} points "
             f"({', '.join(str(n) for n in result['n_points'])}), {result['n_buildings']} buildings, "
             f"{result['n_planes']} scene planes",
             "  true errors: bore-sight roll {:+.4f} pitch {:+.4f} heading {:+.4f} deg, range bias {:+.4f} m, "
             "scan-angle offset {:+.4f} deg".format(t["boresight_roll_deg"], t["boresight_pitch_deg"],
                                                   t["boresight_heading_deg"], t["range_bias_m"],
                                                   t["scan_angle_bias_deg"]),
             f"  trajectory: {result['trajectory']}",
             f"  truth:      {result['truth']} and {os.path.basename(result['truth_points'])}",
             f"  calibrate:  python3 -m plugin.cli calibrate --config {result['config']}"]
    return "\n".join(lines)
