"""calibration.json: the sensor models it carries, read back for `apply`."""

import json

import numpy as np

from ..core.errors import InputError
from ..core.geo.sensor import SensorModel


def sensor_json(s):
    return {"lever_arm_m": s.lever_arm.tolist(), "mounting_deg": np.degrees(s.mounting).tolist(),
            "boresight_deg": np.degrees(s.boresight).tolist(), "range_bias_m": s.range_bias,
            "range_scale": s.range_scale, "scan_angle_bias_deg": float(np.degrees(s.scan_angle_bias))}


def sensor_from_json(d):
    return SensorModel.from_degrees(d["lever_arm_m"], d["mounting_deg"], d["boresight_deg"],
                                    d["range_bias_m"], d["range_scale"], d["scan_angle_bias_deg"])


def strip_json(s, o):
    return {"name": s.name, "path": s.path, "point_source_id": s.point_source_id,
            "n_points": int(s.extra.get("points_read", s.n)), "n_points_kept": s.n,
            "n_outside_trajectory": int(getattr(o, "n_outside", 0)),
            "time_range": [float(np.min(s.gps_time)), float(np.max(s.gps_time))] if s.n else None}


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
