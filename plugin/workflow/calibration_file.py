"""calibration.json: its document schema and format version, the sensor models it carries, and
reading it back for `apply` (validated before anything is written)."""

import numpy as np

from ..core.errors import DocumentError, InputError
from ..core.geo.sensor import SensorModel
from ..core.options import EFFECTIVE_ROLL_KEY, option
from ..core.schema import (
    Boolean,
    Field,
    Integer,
    Invalid,
    MapOf,
    Number,
    Numbers,
    Object,
    Rows,
    Vector,
    read_json_file,
    show,
)

#: the format version calibrate writes; a file without one is read as version 1
FORMAT_VERSION = 1

#: a sensor model: the same types (and limits) as the set-up's a priori sensor options
SENSOR = Object({
    "lever_arm_m": option("lever_arm").type,
    "mounting_deg": option("mounting_deg").type,
    "boresight_deg": option("boresight_deg").type,
    "range_bias_m": option("range_bias_m").type,
    "range_scale": option("range_scale").type,
    "scan_angle_bias_deg": option("scan_angle_bias_deg").type,
})


def _same_number_of_rows(tc):
    k = len(tc["knots_s"])
    for name in ("position_m", "attitude_deg", "position_sigma_m", "attitude_sigma_deg"):
        if name in tc and len(tc[name]) != k:
            return name, f"{len(tc[name])} rows for {k} knots (knots_s): one row per knot"
    return None


#: a strip's trajectory correction (core/geo/trajectory_correction.TrajectoryCorrection.to_json)
TRAJECTORY_CORRECTION = Object({
    "knots_s": Numbers("s", increasing=True),
    "position_m": Rows(3, "m", limit=1000.0),
    "attitude_deg": Rows(3, "deg", limit=10.0),
    "position_sigma_m": Field(Rows(3, "m", limit=1000.0), required=False),
    "attitude_sigma_deg": Field(Rows(3, "deg", limit=10.0), required=False),
}, rules=(_same_number_of_rows,))

#: the document: the sections a reader relies on are checked; the others (the adjustment's
#: statistics, QC, warnings, the set-up) are the run's record and are kept as they are
DOCUMENT = Object({
    "format_version": Field(Integer(1), required=False),
    "sensor_apriori": SENSOR,
    "sensor_estimated": SENSOR,
    "strip_offsets_m": Field(MapOf(Vector(3, "m", limits=((1000.0, "{value}: an offset beyond 1000 m is not a "
                                                                   "trajectory error"),))), required=False),
    "trajectory_corrections": Field(MapOf(TRAJECTORY_CORRECTION), required=False),
    "frame": Field(Object({"lat0_deg": Number(-90.0, 90.0, "deg"), "lon0_deg": Number(-360.0, 360.0, "deg"),
                           "h0_m": Number(-1e4, 1e5, "m")}), required=False),
    "sigma0": Field(Number(0.0, nullable=True), required=False),
    "n_planes": Field(Integer(0), required=False),
    "n_points": Field(Integer(0), required=False),
    "converged": Field(Boolean(), required=False),
}, open=True)


def sensor_json(s):
    return {"lever_arm_m": s.lever_arm.tolist(), "mounting_deg": np.degrees(s.mounting).tolist(),
            "boresight_deg": np.degrees(s.boresight).tolist(), "range_bias_m": float(s.range_bias),
            "range_scale": float(s.range_scale), "scan_angle_bias_deg": float(np.degrees(s.scan_angle_bias))}


def sensor_from_json(d):
    return SensorModel.from_degrees(d["lever_arm_m"], d["mounting_deg"], d["boresight_deg"],
                                    d["range_bias_m"], d["range_scale"], d["scan_angle_bias_deg"])


def parameter_entry(params, key):
    """calibration.json's entry of a parameter key ({} when absent); "boresight_roll_deg" also
    finds the effective roll (EFFECTIVE_ROLL_KEY, the roll with the scan-angle offset held)."""
    if key in params:
        return params[key]
    if key == "boresight_roll_deg":
        return params.get(EFFECTIVE_ROLL_KEY, {})
    return {}


def strip_json(s, o):
    """A strip's entry of calibration.json's inputs; with thinned reads the number outside the
    trajectory is the kept points' share of the points read (exact when all were kept)."""
    read = int(s.extra.get("points_read", s.n))
    outside = int(getattr(o, "n_outside", 0))
    return {"name": s.name, "path": s.path, "point_source_id": s.point_source_id, "line": s.line,
            "n_points": read, "n_points_kept": s.n,
            "reader": s.info.reader or "laspy", "laz_backend": s.info.laz_backend or None,
            "n_outside_trajectory": outside if read == s.n else int(round(outside * read / max(s.n, 1))),
            "time_range": [float(np.min(s.gps_time)), float(np.max(s.gps_time))] if s.n else None}


def check_document(doc, path="calibration.json"):
    """The validated document (numbers normalised), or a DocumentError naming the key and the limit."""
    if not isinstance(doc, dict):
        raise InputError(f"{path}: expected a JSON object at the top level, got {type(doc).__name__}: "
                         "not a calibration.json")
    for section in ("sensor_estimated", "sensor_apriori"):
        if section not in doc:
            raise DocumentError(path, section, "missing: not a calibration.json written by `calibrate`")
    version = doc.get("format_version", 1)
    if isinstance(version, int) and not isinstance(version, bool) and version > FORMAT_VERSION:
        raise DocumentError(path, "format_version", f"{show(version)}: written by a newer StripCal (this one reads "
                                                    f"format versions up to {FORMAT_VERSION}): update StripCal")
    try:
        return DOCUMENT.check("", doc)
    except Invalid as exc:
        message = exc.message
        if message == "missing":
            message = "missing: the calibration is incomplete (restore the file or run calibrate again)"
        raise DocumentError(path, exc.key, message) from None


def read_calibration(path, notes=None):
    """calibration.json, validated (apply writes nothing from an invalid one). ``notes`` (a
    list) receives what the reader has to say, e.g. that a file without a format version is
    read as version 1."""
    try:
        doc = read_json_file(path, lambda message: InputError(message.replace(
            ": no such file", ": no such calibration file")))
        doc = check_document(doc, path)
    except RecursionError:
        raise InputError(f"{path}: nested too deeply to be a calibration.json") from None
    if "format_version" not in doc and notes is not None:
        notes.append(f"{path}: no format_version: read as format version 1 (written before StripCal wrote one)")
    return doc
