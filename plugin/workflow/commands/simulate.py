"""simulate: write a synthetic calibration flight with known errors (strips, SBET, truth, config)."""

import os

from ...core.errors import ConfigError, OutputError
from ...core.io.staging import OutputStaging
from ...core.sim.simulator import PRESETS, existing_outputs, open_simulation, simulate
from ...core.sim.static import STATIC_PRESETS, existing_static_outputs, open_static, simulate_static


NAME = "simulate"
HELP = ("simulate a calibration flight with known bore-sight, range and scan-angle errors: LAS strips, "
        "SBET trajectory, truth.json, truth_points.npz and a config.json ready for calibrate --config")


def run(cfg, progress):
    out = cfg.get("out")
    if not out:
        raise ConfigError("out", "no output folder given: use --out DIR")
    preset = cfg.get("preset") or "medium"
    if preset in STATIC_PRESETS:
        return _run_static(cfg, out, preset, progress)
    if preset not in PRESETS:
        raise ConfigError("preset", f"{preset!r} is not one of {', '.join(sorted(PRESETS) + sorted(STATIC_PRESETS))}")
    old = existing_outputs(out)
    if old and not cfg.get("overwrite"):
        raise OutputError(f"{out} already holds a simulation ({os.path.basename(old[0])}"
                          f"{' and more' if len(old) > 1 else ''}): use --overwrite or another --out")
    name = os.path.basename(os.path.abspath(out))
    overrides = {}
    if cfg.get("sim_trajectory_errors", "preset") != "preset":
        overrides["trajectory_errors"] = cfg["sim_trajectory_errors"]
    if cfg.get("sim_control_planes") is not None:
        overrides["n_control_planes"] = cfg["sim_control_planes"]
    if cfg.get("sim_control_survey", "planes") != "planes":
        overrides["control_survey"] = cfg["sim_control_survey"]
    with OutputStaging(out, overwrite=bool(cfg.get("overwrite"))) as st:
        simulate(st.staging, preset=preset, seed=int(cfg.get("seed") or 0), progress=progress,
                 overrides=overrides, config_out=os.path.join("..", name + "_calibration"))
    sim = open_simulation(os.path.abspath(out))   # a previous simulation's extra files: removed by the commit
    truth = sim.truth_data
    return {
        "command": NAME, "out": sim.out_dir, "preset": preset, "seed": truth["seed"],
        "strips": sim.strips, "trajectory": sim.trajectory, "truth": sim.truth,
        "truth_points": sim.truth_points, "config": sim.config, "control": sim.control,
        "trajectory_accuracy": sim.trajectory_accuracy, "trajectory_errors": truth["trajectory_errors"]["profile"],
        "n_points": [ln["n_points"] for ln in truth["flight_lines"]],
        "n_planes": len(truth["planes"]), "n_buildings": len(truth["scene"]["buildings"]),
        "true": truth["true"], "notes": st.notes,
    }


def _run_static(cfg, out, preset, progress):
    """The static mode: a fixed mirror ranging to targets (core/sim/static.py)."""
    old = existing_static_outputs(out)
    if old and not cfg.get("overwrite"):
        raise OutputError(f"{out} already holds a static scan ({os.path.basename(old[0])}"
                          f"{' and more' if len(old) > 1 else ''}): use --overwrite or another --out")
    with OutputStaging(out, overwrite=bool(cfg.get("overwrite"))) as st:
        name = os.path.basename(os.path.abspath(out))
        simulate_static(st.staging, preset=preset, seed=int(cfg.get("seed") or 0), progress=progress,
                        config_out=os.path.join("..", name + "_precision"))
    sim = open_static(os.path.abspath(out))
    truth = sim.truth_data
    return {"command": NAME, "kind": "static", "out": sim.out_dir, "preset": preset, "seed": truth["seed"],
            "observations": sim.observations, "las": sim.las, "trajectory": sim.trajectory, "truth": sim.truth,
            "config": sim.config, "config_las": sim.config_las, "n_targets": len(truth["targets"]),
            "n_samples": truth["n_samples"], "n_outliers": truth["n_outliers"], "mean": truth["mean"],
            "notes": st.notes}


def _static_summary(result):
    m = result["mean"]
    return "\n".join([
        f"simulated static scan '{result['preset']}' (seed {result['seed']}) in {result['out']}:",
        f"  {result['n_targets']} targets, {result['n_samples']:,} samples, {result['n_outliers']} outliers; expected "
        f"mean STD_R {m['range_std_m']:.4f} m, mean STD_A {m['angle_std_deg']:.6f} deg",
        f"  observations: {result['observations']}",
        f"  LAS strip:    {result['las']} with {os.path.basename(result['trajectory'])}",
        f"  precision:    python3 -m plugin.cli precision --config {result['config']}",
        f"                python3 -m plugin.cli precision --config {result['config_las']}"])


def summary(result):
    if result.get("kind") == "static":
        return _static_summary(result)
    t = result["true"]
    lines = [f"simulated preset '{result['preset']}' (seed {result['seed']}) in {result['out']}:",
             f"  {len(result['strips'])} strips, {sum(result['n_points'])} points "
             f"({', '.join(str(n) for n in result['n_points'])}), {result['n_buildings']} buildings, "
             f"{result['n_planes']} scene planes",
             "  true errors: bore-sight roll {:+.4f} pitch {:+.4f} heading {:+.4f} deg, range bias {:+.4f} m, "
             "scan-angle offset {:+.4f} deg".format(t["boresight_roll_deg"], t["boresight_pitch_deg"],
                                                   t["boresight_heading_deg"], t["range_bias_m"],
                                                   t["scan_angle_bias_deg"]),
             f"  trajectory: {result['trajectory']} (errors: {result.get('trajectory_errors', 'drift')}"
             + (f"; accuracy: {os.path.basename(result['trajectory_accuracy'])})" if result.get("trajectory_accuracy")
                else ")"),
             *([f"  control:    {result['control']}"] if result.get("control") else []),
             f"  truth:      {result['truth']} and {os.path.basename(result['truth_points'])}",
             f"  calibrate:  python3 -m plugin.cli calibrate --config {result['config']}"]
    return "\n".join(lines)
