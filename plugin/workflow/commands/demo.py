"""demo: simulate the built-in medium data set, calibrate it, and compare with the truth."""

import json
import os

import numpy as np

from ...core.errors import ConfigError
from ..calibration_file import EFFECTIVE_ROLL_KEY


NAME = "demo"
HELP = "simulate the built-in calibration flight, calibrate it, write everything and print where the report is"


def run(cfg, progress):
    from ...core.config import load_config
    from ...core.io.staging import OutputStaging, atomic_write_json, check_output_folder
    from ...core.sim.simulator import open_simulation, simulate
    from . import calibrate

    if cfg["preset"] not in ("small", "medium", "flat"):   # the static presets: simulate, then precision
        raise ConfigError("preset", f"{cfg['preset']!r} is a static scan, not a flight: the demo calibrates a flight "
                                    "(small, medium or flat); for a static scan use simulate, then precision")
    out = os.path.abspath(cfg["out"] or "demo_out")
    data_dir = os.path.join(out, "data")
    cal_dir = os.path.join(out, "calibration")
    check_output_folder(out, [])
    if os.path.exists(cal_dir) and os.listdir(cal_dir) and not cfg["overwrite"]:
        from ...core.errors import OutputError

        raise OutputError(f"{cal_dir} already holds results: use --overwrite or another --out")
    progress.update(0.0, f"simulating the '{cfg['preset']}' data set")
    with OutputStaging(data_dir, overwrite=True) as st:     # the demo's own data: always made anew
        simulate(st.staging, preset=cfg["preset"], seed=cfg["seed"], progress=progress.sub(0.0, 0.25),
                 config_out=os.path.join("..", "calibration"))
    sim = open_simulation(data_dir)
    ccfg = load_config(sim.config, command="calibrate", out=cal_dir, overwrite=True)
    result = calibrate.run(ccfg, progress.sub(0.25, 1.0))
    result["truth"] = compare_with_truth(sim, result)
    result["command"] = NAME
    atomic_write_json(os.path.join(cal_dir, "truth_comparison.json"), result["truth"], indent=2)
    result["notes"] = st.notes + result.get("notes", [])
    return result


def compare_with_truth(sim, result):
    """Estimated vs true parameters, and RMS of input/corrected points against the true points."""
    from ...core.io import las as lasio

    truth = sim.truth if isinstance(sim.truth, dict) else json.load(open(sim.truth))
    true_params = truth.get("true_parameters", truth.get("true", {}))
    params = result["calibration"]["parameters"]
    cmp_params = {}
    for name, p in params.items():
        truth_name = "boresight_roll_deg" if name == EFFECTIVE_ROLL_KEY else name
        if truth_name in true_params:
            truth_value = true_params[truth_name]
            note = ""
            if truth_name == "boresight_roll_deg" and params.get("scan_angle_bias_deg", {}).get("fixed"):
                # roll and scan-angle offset are one degree of freedom (docs/CONVENTIONS.md):
                # with the offset fixed at its a priori value the roll absorbs the rest
                sab = params["scan_angle_bias_deg"]["value"]
                truth_value = true_params[truth_name] - (true_params.get("scan_angle_bias_deg", 0.0) - sab)
                note = "roll - (true scan-angle offset - fixed value)"
            cmp_params[name] = {"estimate": p["value"], "sigma": p["sigma"], "truth": truth_value,
                                "error": None if p.get("fixed") else p["value"] - truth_value,
                                "fixed": bool(p.get("fixed")), "note": note}
    tp = np.load(sim.truth_points)
    rms_in, rms_out = [], []
    for k, (src, dst) in enumerate(zip(sim.strips, result["outputs"]["corrected"])):
        key = os.path.splitext(os.path.basename(src))[0]
        true_xyz = np.column_stack([tp[f"{key}_x"], tp[f"{key}_y"], tp[f"{key}_z"]])
        a = lasio.read_strips([src])[0]
        b = lasio.read_strips([dst])[0]
        rms_in.append(np.sqrt(np.mean(np.sum((a.xyz() - true_xyz[a.index]) ** 2, axis=1))))
        rms_out.append(np.sqrt(np.mean(np.sum((b.xyz() - true_xyz[b.index]) ** 2, axis=1))))
    return {"parameters": cmp_params, "rms_input_vs_truth_m": float(np.sqrt(np.mean(np.square(rms_in)))),
            "rms_corrected_vs_truth_m": float(np.sqrt(np.mean(np.square(rms_out)))),
            "per_strip": [{"strip": os.path.basename(s), "input_m": float(i), "corrected_m": float(o)}
                          for s, i, o in zip(sim.strips, rms_in, rms_out)]}


def summary(result):
    from . import calibrate

    t = result["truth"]
    lines = [calibrate.summary(result), "", "against the simulation's truth:"]
    for name, p in t["parameters"].items():
        if p["fixed"]:
            lines.append(f"  {name:24s} est {p['estimate']:+.5f}  true {p['truth']:+.5f}  (fixed)")
        else:
            lines.append(f"  {name:24s} est {p['estimate']:+.5f}  true {p['truth']:+.5f}  "
                         f"error {p['error']:+.5f} = {abs(p['error']) / p['sigma']:.1f} sigma")
    lines.append(f"  3D RMS of the points vs truth: input {t['rms_input_vs_truth_m']:.3f} m, "
                 f"corrected {t['rms_corrected_vs_truth_m']:.3f} m")
    lines.append(f"report: {result['outputs']['report']}")
    return "\n".join(lines)
