"""What the operator reads: an error as one sentence in the dock's words (no command-line
flags, no config keys, no traceback), and the dock's names for the set-up options."""

import re
import traceback
from dataclasses import dataclass

from ..core.errors import Cancelled, ConfigError, StripCalError

# --- the dock's names for the options --------------------------------------------------
# OPERATOR-OPTIONS (until the option schema lands on main: then schema.label(key, "dock")
# replaces DOCK_LABELS and schema's CLI flags replace CLI_FLAGS)
#: config key (or section prefix) -> (the dock's name of the option, its tab)
DOCK_LABELS = {
    "strips": ("Strips", "Data"),
    "split_by_point_source": ("Split files by point source ID", "Data"),
    "crs": ("CRS", "Data"),
    "trajectory": ("Trajectory file", "Data"),
    "trajectory_format": ("Trajectory format", "Data"),
    "trajectory_ascii": ("ASCII columns", "Data"),
    "time_system": ("LAS time", "Data"),
    "gps_week": ("GPS week", "Data"),
    "time_offset_s": ("Time offset", "Data"),
    "max_gap_s": ("Longest gap", "Data"),
    "out": ("Output folder", "Data"),
    "overwrite": ("Replace earlier results", "Data"),
    "output.laz": ("Corrected as", "Data"),
    "output.correction_method": ("Correction", "Data"),
    "output": ("Output", "Data"),
    "qc.cell_size_m": ("QC cell size", "Data"),
    "lever_arm": ("Lever arm", "Sensor"),
    "mounting_deg": ("Scanner mounting", "Sensor"),
    "boresight_deg": ("Bore-sight, a priori", "Sensor"),
    "range_bias_m": ("Range bias", "Sensor"),
    "scan_angle_bias_deg": ("Scan-angle offset", "Sensor"),
    "range_scale": ("Range scale", "Sensor"),
    "sigmas.position_m": ("Position accuracy", "Sensor"),
    "sigmas.position_vertical_m": ("Vertical position accuracy", "Sensor"),
    "sigmas.attitude_deg": ("Roll, pitch accuracy", "Sensor"),
    "sigmas.heading_deg": ("Heading accuracy", "Sensor"),
    "sigmas.range_m": ("Range accuracy", "Sensor"),
    "sigmas.scan_angle_deg": ("Scan-angle accuracy", "Sensor"),
    "sigmas": ("Observation accuracies", "Sensor"),
    "estimate": ("What to estimate", "Estimate"),
    "strip_offsets": ("Per-strip offsets", "Estimate"),
    "adjustment.max_iterations": ("Max. iterations", "Estimate"),
    "adjustment.alpha": ("Test level α", "Estimate"),
    "adjustment.snooping": ("Reject blunders", "Estimate"),
    "adjustment": ("Adjustment", "Estimate"),
    "planes.source": ("Tie-plane source", "Planes"),
    "planes.regions": ("Candidate regions", "Planes"),
    "planes.height_range": ("Height range", "Planes"),
    "planes.control": ("Control planes", "Planes"),
    "planes.control_mode": ("Control planes", "Planes"),
    "planes.max_sigma_m": ("Max. σ0", "Planes"),
    "planes.min_points": ("Min. points", "Planes"),
    "planes.min_extent_m": ("Min. extent", "Planes"),
    "planes.max_points_per_plane_strip": ("Sample/plane", "Planes"),
    "planes": ("Tie planes", "Planes"),
    "config": ("Set-up file", None),
    "calibration": ("Calibration file (calibration.json)", None),
}

#: command-line flag -> config key, for messages the core words for the command line
CLI_FLAGS = {
    "--strips": "strips", "--split-by-point-source": "split_by_point_source", "--crs": "crs",
    "--trajectory": "trajectory", "--trajectory-format": "trajectory_format", "--time-system": "time_system",
    "--gps-week": "gps_week", "--time-offset": "time_offset_s", "--max-gap": "max_gap_s",
    "--lever-arm": "lever_arm", "--mounting": "mounting_deg", "--boresight": "boresight_deg",
    "--out": "out", "--overwrite": "overwrite", "--laz": "output.laz", "--estimate": "estimate",
    "--sigma-position": "sigmas.position_m", "--sigma-attitude": "sigmas.attitude_deg",
    "--sigma-range": "sigmas.range_m", "--sigma-scan-angle": "sigmas.scan_angle_deg",
    "--planes": "planes.source", "--regions": "planes.regions", "--control": "planes.control",
    "--control-mode": "planes.control_mode", "--height-range": "planes.height_range",
    "--max-sigma": "planes.max_sigma_m", "--min-points": "planes.min_points",
    "--min-extent": "planes.min_extent_m", "--strip-offsets": "strip_offsets", "--cell-size": "qc.cell_size_m",
    "--config": "config", "--calibration": "calibration",
}

#: config values -> the dock's words for them (choices shown in the combo boxes)
VALUE_WORDS = {
    "week_seconds": "GPS seconds of week", "adjusted_standard": "Adjusted standard GPS time",
}
# END OPERATOR-OPTIONS

#: how a failed run is announced (the dock's buttons)
COMMAND_WORDS = {"calibrate": "Calibration failed", "planes": "Detect planes failed", "check": "Check failed"}

#: the parameters as the Estimate and Results tabs name them: (label, unit of the config)
PARAMETER_LABELS = {
    "boresight_roll": ("Bore-sight roll", "°"),
    "boresight_pitch": ("Bore-sight pitch", "°"),
    "boresight_heading": ("Bore-sight heading", "°"),
    "range_bias": ("Range bias", "m"),
    "scan_angle_bias": ("Scan-angle offset", "°"),
    "lever_x": ("Lever arm x", "m"),
    "lever_y": ("Lever arm y", "m"),
    "lever_z": ("Lever arm z", "m"),
    "range_scale": ("Range scale", ""),
}


def dock_label(key):
    """(name, tab) the dock shows for a config key: the key itself, else its nearest section."""
    if key.startswith("estimate.") and key.split(".")[1] in PARAMETER_LABELS:
        return PARAMETER_LABELS[key.split(".")[1]][0], "Estimate"
    parts = key.split(".")
    for n in range(len(parts), 0, -1):
        hit = DOCK_LABELS.get(".".join(parts[:n]))
        if hit:
            return hit
    return key.replace("_", " "), None


def option_words(key):
    """“Name” (Tab tab): how a message in the dock names an option."""
    name, tab = dock_label(key)
    return f"“{name}” ({tab} tab)" if tab else f"“{name}”"


# --- rewriting the core's command-line wording -------------------------------------------
_CONFIG_FILE_NOTE = re.compile(r"\s*\(or '[^']*' in the --config file\)")
_KEY_NOTE = re.compile(r"\s*\((?:[a-z_]+\.)*[a-z_]+: [^()]*\)")  # "(overwrite: true)"
_FLAG = re.compile(r"(?<![\w-])(--[a-z][a-z0-9-]*)(?: (?!or\b|and\b|to\b|for\b|the\b)([A-Za-z0-9_:.+-]+))?")
_VERB_FLAG = re.compile(r"\b(use|give|rerun with|set) (?=--)")


#: flags that take no value (a word after them belongs to the sentence)
SWITCHES = ("--overwrite", "--laz", "--split-by-point-source")


def _flag_words(match):
    flag, value = match.group(1), match.group(2)
    key = CLI_FLAGS.get(flag)
    if key is None:
        return match.group(0)
    name, tab = dock_label(key)
    where = f" ({tab} tab)" if tab else ""
    if flag in SWITCHES:
        return f"“{name}”{where}" + (f" {value}" if value else "")
    if value is None or value.isupper() or key == "config":  # a placeholder such as EPSG:XXXX or DIR
        return f"“{name}”{where}" + (f", e.g. {value}" if value and ":" in value else "")
    if value.replace(".", "").replace("-", "").isdigit() and "_" not in value:
        return f"“{name}” = {value}{where}"
    return f"“{name}” = “{VALUE_WORDS.get(value, value)}”{where}"


_COLUMNS_DICT = re.compile(r"(?:\(columns=)?\{('[A-Za-z_]+': [^{}]+)\}\)?")


def _columns_words(match):
    """A Python dict of ASCII columns ({'time': 0, 'lat': 1}) as the ASCII columns field reads."""
    pairs = re.findall(r"'([A-Za-z_]+)': ('[^']*'|\d+)", match.group(1))
    if not pairs:
        return match.group(0)
    if all(v.isdigit() for _k, v in pairs):
        text = ",".join(k for k, _v in sorted(pairs, key=lambda kv: int(kv[1])))
    else:
        text = ",".join(f"{k}={v.strip(chr(39))}" for k, v in pairs)
    return f"(“ASCII columns”: {text})"


def dock_wording(text):
    """A core message worded for the command line, in the dock's words (flags -> option names,
    Python dicts of columns -> the ASCII columns field's text)."""
    text = _COLUMNS_DICT.sub(_columns_words, text)
    text = _CONFIG_FILE_NOTE.sub("", text)
    text = _KEY_NOTE.sub(lambda m: "" if "--" not in m.group(0) else m.group(0), text)
    text = re.sub(r"\b(?:use|give|set) (?=--(?:overwrite|laz|split-by-point-source)\b)", "tick ", text)
    text = _VERB_FLAG.sub(lambda m: "set " if m.group(1) in ("use", "rerun with") else "give ", text)
    text = _FLAG.sub(_flag_words, text)
    text = re.sub(r"(tick “[^”]*”(?: \([A-Za-z]+ tab\))?) or another folder", r"\1 or choose another output folder", text)
    return text


def _sentence(text):
    text = " ".join(str(text).split())
    if text and text[0].islower():
        text = text[0].upper() + text[1:]
    if text and text[-1] not in ".!?":
        text += "."
    return text


@dataclass
class OperatorMessage:
    """An error for the operator: ``text`` (one sentence for the message bar, the status line
    and the Log tab), ``details`` (the traceback, for QGIS's log panel only; empty for the
    errors a user causes) and ``bug`` (True when it is not a StripCalError)."""

    text: str
    details: str = ""
    bug: bool = False


def operator_message(exc, command=None, details=None):
    """The operator's reading of an exception raised by StripCal (or by a bug in it)."""
    prefix = f"{COMMAND_WORDS.get(command, command)}: " if command else ""
    if isinstance(exc, Cancelled):
        return OperatorMessage(_sentence(f"{prefix}cancelled; no partial output was kept"))
    if isinstance(exc, ConfigError):
        raw = str(exc)
        head = f"config key '{exc.key}': "
        body = raw[len(head):] if raw.startswith(head) else raw
        return OperatorMessage(_sentence(f"{prefix}{option_words(exc.key)}: {dock_wording(body)}"))
    if isinstance(exc, StripCalError):
        text = dock_wording(str(exc))
        if "no line with numbers" in text:  # most often a binary SBET read as text
            text += f"; if it is a binary SBET file, set {option_words('trajectory_format')} to Automatic or SBET"
        return OperatorMessage(_sentence(prefix + text))
    if isinstance(exc, OSError):  # e.g. a set-up file that cannot be written
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        return OperatorMessage(_sentence(f"{prefix}{exc.strerror or exc}{where}"))
    tb = details if details is not None else "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    what = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    return OperatorMessage(
        _sentence(f"{prefix}StripCal stopped on an unexpected error ({what}); the details are in QGIS's log "
                  "panel (StripCal tab): please send them with your report"), details=tb, bug=True)


def setup_problem_text(key, what_to_do):
    """One sentence for a set-up the dock refuses before starting: the option and what to do."""
    return _sentence(f"{option_words(key)}: {what_to_do}")
