"""apply: the production step - a finished calibration applied to (other) strips."""

import json
import os

import numpy as np

from .. import stages
from ...core.errors import ConfigError, InputError
from ...core.io.staging import OutputStaging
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
        inputs = stages.load_inputs(cfg, progress.sub(0.0, 0.2), points=False)
        inputs.sensor = sensor_from_json(apriori)
        st.refuse_existing([os.path.join("corrected", corrected_name(p, cfg))
                            for p in dict.fromkeys(s.path for s in inputs.strips)])   # before the work
        reports = []
        paths = correct_all(cfg, inputs, doc["sensor_estimated"], st, progress.sub(0.2, 1.0), reports=reports)
    final = [st.final(os.path.relpath(p, st.staging)) for p in paths]
    warnings = list(inputs.warnings)
    for r in reports:
        warnings += correction_warnings(r, cfg)
    return {"command": NAME, "out": st.out_dir, "outputs": {"corrected": final}, "warnings": warnings,
            "files": [{k: r[k] for k in ("name", "n_points", "n_changed", "n_outside", "offset_changed", "offsets")}
                      for r in reports]}


def correction_warnings(report, cfg, outside=True):
    """What a correction did beyond the plain (time system decided from the values, points left
    out, new LAS offsets), as sentences naming the file."""
    name = report["name"]
    out = list(report["time_notes"])
    if outside and report["n_outside"]:
        out.append(f"{name}: {report['n_outside']:,} of {report['n_points']:,} points lie outside the trajectory "
                   f"(beyond its ends or in gaps longer than {cfg['max_gap_s']:g} s) and were copied unchanged")
    if report["offset_changed"]:
        out.append(f"{name}: the corrected coordinates do not fit the LAS integer range of the input offsets "
                   f"{list(report['input_offsets'])}: written with the offsets {report['offsets']} (same scale, "
                   "same coordinates)")
    return out


def strip_sensor(sensor, attitude_offset):
    """The sensor model one strip needs to also take out its estimated attitude offset.

    R_b^n(r + dr, p + dp, h + dh) = R_b^n(r, p, h) R(dr, dp, dh) up to second order in the
    aircraft's roll/pitch, so a strip's attitude offset composes with the bore-sight
    (its rotation of the lever arm, micrometres, is neglected)."""
    from ...core.geo.rotations import rpy_from_matrix, rpy_matrix

    r = rpy_matrix(*np.asarray(attitude_offset, float)) @ sensor.r_bore()
    return sensor.replace(boresight=np.array(rpy_from_matrix(r), dtype=float))


def correct_all(cfg, inputs, sensor_estimated_json, st, progress, strip_offsets=None, frame=None, reports=None):
    """Correct every input file once (all its strips) into st's corrected/ folder.

    strip_offsets: optional [(position (3,) in frame L, attitude (3,) rad)] per strip of
    ``inputs.strips`` (the calibration flight's own trajectory errors, as estimated). Points
    outside the trajectory (beyond its ends or in gaps longer than max_gap_s) are copied
    unchanged. ``reports`` (a list) receives per file correct_strip's result with "name",
    "input_offsets" and "time_notes" (see :func:`correction_warnings`)."""
    from ...core.correction.engine import correct_strip
    from .calibrate import sensor_from_json

    new = sensor_from_json(sensor_estimated_json)
    files = list(dict.fromkeys(s.path for s in inputs.strips))
    out = []
    for k, path in enumerate(files):
        progress.check()
        in_file = [(i, s) for i, s in enumerate(inputs.strips) if s.path == path]
        strip = in_file[0][1]
        conv = stages.time_converter(strip, inputs.trajectory, cfg)
        sensor_new, offset = new, None
        if strip_offsets is not None:
            per = {s.point_source_id: strip_offsets[i] for i, s in in_file}
            if strip.point_source_id is None:
                pos, att = per[None]
                sensor_new, offset = strip_sensor(new, att), np.asarray(pos, float)
            else:
                sensor_new = {psid: strip_sensor(new, att) for psid, (_pos, att) in per.items()}
                offset = {psid: np.asarray(pos, float) for psid, (pos, _att) in per.items()}
        laz = cfg["output"]["laz"]
        dst = st.path(os.path.join("corrected", corrected_name(path, cfg)))
        apriori = inputs.sensor
        if isinstance(sensor_new, dict):
            apriori = {psid: inputs.sensor for psid in sensor_new}
        interpolate = stages.covered_interpolator(inputs.trajectory, cfg["max_gap_s"])
        res = correct_strip(path, dst, interpolate, conv, apriori, sensor_new, inputs.crs,
                                       offset_l=offset, frame=frame, chunk_size=cfg["output"]["chunk_size"], laz=laz,
                                       method=cfg["output"]["correction_method"],
                                       progress=progress.sub(k / len(files), (k + 1) / len(files)))
        if reports is not None:
            reports.append(dict(res, name=os.path.basename(path), input_offsets=list(strip.info.offsets),
                                time_notes=list(conv.notes)))
        out.append(dst)
    return out


def corrected_name(path, cfg):
    """The name of a strip's corrected file (.laz when the set-up asks for LAZ)."""
    name = os.path.basename(path)
    if cfg["output"]["laz"] is True and not name.lower().endswith(".laz"):
        name = os.path.splitext(name)[0] + ".laz"
    return name


def summary(result):
    lines = ["corrected:"] + ["  " + p for p in result["outputs"]["corrected"]]
    return "\n".join(lines + [f"warning: {w}" for w in result.get("warnings", [])])
