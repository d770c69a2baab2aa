"""apply: the production step - a finished calibration applied to (other) strips."""

import os

from ...core.errors import ConfigError
from ...core.io.staging import OutputStaging
from ..calibration_file import read_calibration, sensor_from_json
from ..inputs import input_files, load_inputs, require
from ..stages import correct_all, corrected_name, correction_warnings
from ._common import add_out_arg, add_strip_args, add_trajectory_args, common_config

NAME = "apply"
HELP = "apply a calibration.json to strips: re-georeference every point, write corrected LAS/LAZ"


def add_arguments(p):
    p.add_argument("--calibration", metavar="JSON", help="calibration.json written by calibrate")
    add_strip_args(p)
    add_trajectory_args(p)
    add_out_arg(p)
    p.add_argument("--laz", action="store_true", default=None, help="write LAZ (default: as the input)")
    # -- correction helper's options (to port into the option schema) --
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="processes correcting files in parallel (default 0: one per core)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="run the corrections on an existing Dask distributed cluster (tcp://host:8786); inputs "
                        "and --out must be on storage its workers share")
    p.add_argument("--kernel", choices=["auto", "numpy", "numba"], default=None,
                   help="the per-point chain: numpy, numba (compiled, pip install numba) or auto (numba for "
                        "large jobs when installed)")


def config_from_args(args):
    cfg = common_config(args)
    if args.calibration:
        cfg["calibration"] = args.calibration
    out = {}
    if args.laz:
        out["laz"] = True
    for key, value in (("workers", args.workers), ("scheduler", args.scheduler), ("correction_kernel", args.kernel)):
        if value is not None:
            out[key] = value
    if out:
        cfg["output"] = out
    return cfg


def run(cfg, progress):
    require(cfg, "calibration", "strips", "trajectory", "out")
    doc = read_calibration(cfg["calibration"])
    apriori = doc.get("sensor_apriori")
    if apriori is None:
        raise ConfigError("calibration", f"{cfg['calibration']}: no 'sensor_apriori' section")
    # the strips were georeferenced with the calibration's a priori model unless told otherwise
    with OutputStaging(cfg["out"], inputs=input_files(cfg), overwrite=cfg["overwrite"]) as st:
        inputs = load_inputs(cfg, progress.sub(0.0, 0.2), points=False, describe=False)
        inputs.sensor = sensor_from_json(apriori)
        st.refuse_existing([os.path.join("corrected", corrected_name(p, cfg))
                            for p in dict.fromkeys(s.path for s in inputs.strips)])   # before the work
        reports = []
        paths = correct_all(cfg, inputs, doc["sensor_estimated"], st, progress.sub(0.2, 1.0), reports=reports)
    final = [st.final(os.path.relpath(p, st.staging)) for p in paths]
    warnings = list(inputs.warnings)
    for r in reports:
        warnings += correction_warnings(r, cfg)
    return {"command": NAME, "out": st.out_dir, "outputs": {"corrected": final}, "warnings": warnings, "notes": st.notes,
            "files": [{k: r[k] for k in ("name", "n_points", "n_changed", "n_outside", "offset_changed", "offsets",
                                         "method", "kernel")}
                      for r in reports]}


def summary(result):
    lines = ["corrected:"] + ["  " + p for p in result["outputs"]["corrected"]]
    return "\n".join(lines + [f"warning: {w}" for w in result.get("warnings", [])])
