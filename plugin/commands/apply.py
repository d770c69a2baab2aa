"""apply: the production step - a finished calibration applied to (other) strips."""

import json
import os

from .. import stages
from ..core.errors import ConfigError, InputError
from ..core.outputs import OutputStaging
from ._common import add_out_arg, add_strip_args, add_trajectory_args, common_config

NAME = "apply"
HELP = "apply a calibration.json to strips: re-georeference every point, write corrected LAS/LAZ"


def add_arguments(p):
    p.add_argument("--calibration", metavar="JSON", help="calibration.json written by calibrate")
    add_strip_args(p)
    add_trajectory_args(p)
    add_out_arg(p)
    p.add_argument("--laz", action="store_true", default=None, help="write LAZ (default: as the input)")


def config_from_args(args):
    cfg = common_config(args)
    if args.calibration:
        cfg["calibration"] = args.calibration
    if args.laz:
        cfg["output"] = {"laz": True}
    return cfg


def read_calibration(path):
    try:
        with open(path, encoding="utf-8") as fh:
            doc = json.load(fh)
    except FileNotFoundError:
        raise InputError(f"{path}: no such calibration file") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not a calibration.json ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(doc, dict) or "sensor_estimated" not in doc:
        raise InputError(f"{path}: no 'sensor_estimated' section: not written by `calibrate`")
    return doc


def run(cfg, progress):
    stages.require(cfg, "calibration", "strips", "trajectory", "out")
    doc = read_calibration(cfg["calibration"])
    apriori = doc.get("sensor_apriori")
    if apriori is None:
        raise ConfigError("calibration", f"{cfg['calibration']}: no 'sensor_apriori' section")
    # the strips were georeferenced with the calibration's a priori model unless told otherwise
    cfg = dict(cfg)
    from .calibrate import sensor_from_json

    with OutputStaging(cfg["out"], inputs=stages.input_files(cfg), overwrite=cfg["overwrite"]) as st:
        inputs = stages.load_inputs(cfg, progress.sub(0.0, 0.2))
        inputs.sensor = sensor_from_json(apriori)
        paths = correct_all(cfg, inputs, doc["sensor_estimated"], st, progress.sub(0.2, 1.0))
    final = [st.final(os.path.relpath(p, st.staging)) for p in paths]
    return {"command": NAME, "out": st.out_dir, "outputs": {"corrected": final}}


def correct_all(cfg, inputs, sensor_estimated_json, st, progress):
    """Correct every input file once (all its strips) into st's corrected/ folder."""
    from ..core import correction
    from .calibrate import sensor_from_json

    new = sensor_from_json(sensor_estimated_json)
    files = list(dict.fromkeys(s.path for s in inputs.strips))
    out = []
    for k, path in enumerate(files):
        progress.check()
        strip = next(s for s in inputs.strips if s.path == path)
        conv = stages.time_converter(strip, inputs.trajectory, cfg)
        name = os.path.basename(path)
        laz = cfg["output"]["laz"]
        if laz is True and not name.lower().endswith(".laz"):
            name = os.path.splitext(name)[0] + ".laz"
        dst = st.path(os.path.join("corrected", name))
        correction.correct_strip(path, dst, inputs.trajectory.interpolate, conv, inputs.sensor, new, inputs.crs,
                                 chunk_size=cfg["output"]["chunk_size"], laz=laz,
                                 progress=progress.sub(k / len(files), (k + 1) / len(files)))
        out.append(dst)
    return out


def summary(result):
    return "corrected:\n" + "\n".join("  " + p for p in result["outputs"]["corrected"])
