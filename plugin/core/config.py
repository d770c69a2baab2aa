"""The calibration set-up: one JSON-able dict, validated key by key.

The CLI's options, the GUI's dock and the Processing parameters all produce this dict; the
GUI saves/loads it as a JSON file and in the QGIS project. Every error names the key
(``ConfigError.key``) and says what was expected.

Units at this boundary: metres and degrees (keys carry ``_deg`` / ``_m`` where it matters).
"""

import copy
import difflib
import json
import math
import os

from .errors import ConfigError

PARAMETERS = (
    "boresight_roll", "boresight_pitch", "boresight_heading", "range_bias", "scan_angle_bias",
    "lever_x", "lever_y", "lever_z", "range_scale",
)

#: default estimation modes: "free", "fixed", or {"prior": value, "sigma": s}
DEFAULT_ESTIMATE = {
    "boresight_roll": "free",
    "boresight_pitch": "free",
    "boresight_heading": "free",
    "range_bias": "free",
    "scan_angle_bias": "fixed",
    "lever_x": "fixed",
    "lever_y": "fixed",
    "lever_z": "fixed",
    "range_scale": "fixed",
}

DEFAULTS = {
    "command": "calibrate",
    "strips": [],
    "split_by_point_source": False,
    "trajectory": None,
    "trajectory_format": "auto",          # auto | sbet | ascii
    "trajectory_ascii": {},                # columns, angle_units, position, crs, delimiter, skip_rows
    "time_system": "auto",                 # auto | week_seconds | adjusted_standard
    "gps_week": None,
    "time_offset_s": 0.0,
    "max_gap_s": 1.0,
    "crs": None,
    "lever_arm": [0.0, 0.0, 0.0],          # metres, body frame
    "mounting_deg": [0.0, 0.0, 0.0],       # roll, pitch, heading of R_s^b
    "boresight_deg": [0.0, 0.0, 0.0],      # a priori bore-sight roll, pitch, heading
    "range_bias_m": 0.0,                   # a priori
    "scan_angle_bias_deg": 0.0,            # a priori
    "range_scale": 0.0,                    # a priori
    "estimate": dict(DEFAULT_ESTIMATE),
    # per-strip trajectory errors as nuisance parameters: none | z | xyz | full (xyz + attitude);
    # weighted by the trajectory accuracies below (sigmas.position_m, attitude_deg, ...) unless
    # strip_offsets_free is true
    "strip_offsets": "full",
    "strip_offsets_free": False,
    "sigmas": {
        # trajectory accuracy (GNSS/INS, e.g. POSPAC): errors that stay nearly constant over a
        # strip; priors of the per-strip offsets
        "position_m": 0.05,
        "position_vertical_m": None,       # None: same as position_m
        "attitude_deg": 0.005,
        "heading_deg": None,               # None: same as attitude_deg
        # per-pulse random errors (white noise)
        "range_m": 0.025,
        "scan_angle_deg": 0.00067,
        "position_noise_m": 0.005,         # high-frequency trajectory noise
        "attitude_noise_deg": 0.0005,
    },
    "planes": {
        "source": "auto",                  # auto | regions | both
        "regions": None,                   # OGR vector file of polygons
        "height_range": None,              # [zmin, zmax] for region points
        "control": None,                   # control-plane file
        "control_mode": "weighted",        # weighted | fixed
        "max_sigma_m": 0.15,
        "min_points": 30,
        "min_extent_m": 2.0,
        "max_points_per_plane_strip": 400,
        # --- scale helper (issue 14): to be ported into the option schema ---
        # calibrate reads each strip thinned to one point per cube of this size (m; 0: every
        # point): the plane search then sees about the same density from 1 to 500 pts/m2
        "thin_cell_m": 0.5,
        # at most this many points reach the adjustment: with more planes than that allows at
        # max_points_per_plane_strip, each plane's sample per strip gets smaller (memory and
        # time of the adjustment grow with the points)
        "max_adjustment_points": 600_000,
    },
    "adjustment": {
        "max_iterations": 20,
        "tolerance": 1e-10,
        "snooping": True,
        "alpha": 0.001,
        "max_rejection_rounds": 10,
    },
    "qc": {"cell_size_m": 2.0},
    # apply_strip_offsets: the calibration flight's corrected strips also take out each strip's
    # estimated trajectory offsets (apply, on other flights, uses the sensor parameters only)
    "output": {"laz": None, "chunk_size": 1_000_000, "apply_strip_offsets": True,
               "correction_method": "fast"},  # "fast": the shift model; "exact": the exact chain per point
    "calibration": None,                   # apply: path of calibration.json
    "out": None,
    "overwrite": False,
    "preset": "medium",
    "seed": 0,
}

_NUMBER = (int, float)


def _is_number(v):
    return isinstance(v, _NUMBER) and not isinstance(v, bool) and math.isfinite(v)


def _is_int(v):
    return isinstance(v, int) and not isinstance(v, bool)


def _check_vec3(key, v):
    if not isinstance(v, (list, tuple)) or len(v) != 3 or not all(_is_number(a) for a in v):
        raise ConfigError(key, f"expected three finite numbers, got {v!r}")
    return [float(a) for a in v]


def _check_number(key, v, lo=None, hi=None, allow_none=False, unit=""):
    if v is None and allow_none:
        return None
    if not _is_number(v):
        raise ConfigError(key, f"expected a finite number{unit}, got {v!r}")
    if lo is not None and v < lo:
        raise ConfigError(key, f"{v!r} is below the minimum {lo}{unit}")
    if hi is not None and v > hi:
        raise ConfigError(key, f"{v!r} is above the maximum {hi}{unit}")
    return float(v)


def _check_choice(key, v, choices):
    if v not in choices:
        raise ConfigError(key, f"{v!r} is not one of {', '.join(map(str, choices))}")
    return v


def unknown_key(full, key, known):
    """The ConfigError for an unknown key: the closest known one, and all of them."""
    close = difflib.get_close_matches(str(key), list(known), n=1, cutoff=0.6)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return ConfigError(full, f"unknown key{hint}; known keys: {', '.join(sorted(known))}")


def _merge(key_prefix, defaults, given):
    """Recursive merge that refuses unknown keys."""
    out = copy.deepcopy(defaults)
    for k, v in given.items():
        full = f"{key_prefix}{k}"
        if k not in defaults:
            raise unknown_key(full, k, defaults)
        if isinstance(defaults[k], dict) and k not in ("estimate", "trajectory_ascii"):
            if not isinstance(v, dict):
                raise ConfigError(full, f"expected an object, got {type(v).__name__}")
            out[k] = _merge(full + ".", defaults[k], v)
        else:
            out[k] = v
    return out


def _check_estimate(est):
    out = dict(DEFAULT_ESTIMATE)
    if not isinstance(est, dict):
        raise ConfigError("estimate", f"expected an object of parameter modes, got {est!r}")
    for name, mode in est.items():
        key = f"estimate.{name}"
        if name not in DEFAULT_ESTIMATE:
            raise ConfigError(key, f"unknown parameter; known: {', '.join(PARAMETERS)}")
        if mode in ("free", "fixed"):
            out[name] = mode
        elif isinstance(mode, dict):
            unknown = set(mode) - {"prior", "sigma"}
            if unknown or "sigma" not in mode:
                raise ConfigError(key, "a prior is {\"prior\": value, \"sigma\": s} (value optional: the a priori value)")
            sigma = _check_number(key + ".sigma", mode["sigma"], lo=0.0)
            if sigma <= 0:
                raise ConfigError(key + ".sigma", f"must be > 0, got {sigma}")
            prior = _check_number(key + ".prior", mode.get("prior"), allow_none=True)
            out[name] = {"prior": prior, "sigma": sigma}
        else:
            raise ConfigError(key, f"expected 'free', 'fixed' or {{'prior': v, 'sigma': s}}, got {mode!r}")
    return out


#: options of an ASCII trajectory (trajectory.read_ascii's keywords) and their JSON types
ASCII_OPTIONS = {"columns": (dict,), "angle_units": (str,), "position": (str,), "crs": (str, type(None)),
                 "delimiter": (str, type(None)), "skip_rows": (int,), "heading_is": (str,)}


def _check_ascii(opts):
    """trajectory_ascii: known keys of the right JSON types (values are checked by the reader)."""
    if opts is None:
        return {}
    if not isinstance(opts, dict):
        raise ConfigError("trajectory_ascii", f"expected an object of ASCII trajectory options, got {opts!r}")
    for k, v in opts.items():
        key = f"trajectory_ascii.{k}"
        if k not in ASCII_OPTIONS:
            raise unknown_key(key, k, ASCII_OPTIONS)
        types = ASCII_OPTIONS[k]
        if not isinstance(v, types) or isinstance(v, bool):
            names = " or ".join("null" if t is type(None) else {dict: "an object", str: "a string",
                                                                int: "an integer"}[t] for t in types)
            raise ConfigError(key, f"expected {names}, got {v!r}")
    if "skip_rows" in opts and opts["skip_rows"] < 0:
        raise ConfigError("trajectory_ascii.skip_rows", f"expected an integer >= 0, got {opts['skip_rows']!r}")
    if opts.get("delimiter") == "":
        raise ConfigError("trajectory_ascii.delimiter", "an empty delimiter: use null to detect it")
    for field_name, col in (opts.get("columns") or {}).items():
        if not isinstance(col, (int, str)) or isinstance(col, bool):
            raise ConfigError(f"trajectory_ascii.columns.{field_name}",
                              f"expected a column index (0-based) or a header name, got {col!r}")
    return dict(opts)


def validate(cfg):
    """Check types, units and ranges of a merged config; returns a normalised copy."""
    c = copy.deepcopy(cfg)
    if not isinstance(c["command"], str):
        raise ConfigError("command", f"expected the name of a command, got {c['command']!r}")
    if not isinstance(c["strips"], (list, tuple)) or not all(isinstance(s, str) for s in c["strips"]):
        raise ConfigError("strips", f"expected a list of file paths, got {c['strips']!r}")
    c["strips"] = [os.fspath(s) for s in c["strips"]]
    for k in ("trajectory", "crs", "out", "calibration"):
        if c[k] is not None and not isinstance(c[k], str):
            raise ConfigError(k, f"expected a string, got {c[k]!r}")
    for k in ("regions", "control"):
        if c["planes"][k] is not None and not isinstance(c["planes"][k], str):
            raise ConfigError(f"planes.{k}", f"expected a file path (a string), got {c['planes'][k]!r}")
    for k in ("split_by_point_source", "overwrite", "strip_offsets_free"):
        if not isinstance(c[k], bool):
            raise ConfigError(k, f"expected true or false, got {c[k]!r}")
    _check_choice("trajectory_format", c["trajectory_format"], ("auto", "sbet", "ascii"))
    c["trajectory_ascii"] = _check_ascii(c["trajectory_ascii"])
    _check_choice("time_system", c["time_system"], ("auto", "week_seconds", "adjusted_standard"))
    if c["gps_week"] is not None:
        if not isinstance(c["gps_week"], int) or isinstance(c["gps_week"], bool) or not 0 < c["gps_week"] < 10000:
            raise ConfigError("gps_week", f"expected a GPS week number (e.g. 2400), got {c['gps_week']!r}")
    c["time_offset_s"] = _check_number("time_offset_s", c["time_offset_s"], -1e6, 1e6, unit=" s")
    c["max_gap_s"] = _check_number("max_gap_s", c["max_gap_s"], 0.0, 3600.0, unit=" s")
    c["lever_arm"] = _check_vec3("lever_arm", c["lever_arm"])
    for k in ("lever_arm",):
        if any(abs(a) > 50 for a in c[k]):
            raise ConfigError(k, f"{c[k]} has a component beyond 50 m: the lever arm is in metres")
    for k in ("mounting_deg", "boresight_deg"):
        c[k] = _check_vec3(k, c[k])
        if any(abs(a) > 360 for a in c[k]):
            raise ConfigError(k, f"{c[k]} has an angle beyond 360: angles are in degrees")
    if any(abs(a) > 5 for a in c["boresight_deg"]):
        raise ConfigError("boresight_deg", f"{c['boresight_deg']}: a bore-sight angle beyond 5 deg is a mounting; put it in mounting_deg")
    c["range_bias_m"] = _check_number("range_bias_m", c["range_bias_m"], -10, 10, unit=" m")
    c["scan_angle_bias_deg"] = _check_number("scan_angle_bias_deg", c["scan_angle_bias_deg"], -5, 5, unit=" deg")
    c["range_scale"] = _check_number("range_scale", c["range_scale"], -0.01, 0.01)
    c["estimate"] = _check_estimate(c["estimate"])
    _check_choice("strip_offsets", c["strip_offsets"], ("none", "z", "xyz", "full"))
    s = c["sigmas"]
    for k in ("position_m", "attitude_deg", "range_m", "scan_angle_deg", "position_noise_m", "attitude_noise_deg"):
        s[k] = _check_number(f"sigmas.{k}", s[k], 0.0, 100.0)
        if s[k] <= 0:
            raise ConfigError(f"sigmas.{k}", f"must be > 0, got {s[k]}")
    for k in ("position_vertical_m", "heading_deg"):
        s[k] = _check_number(f"sigmas.{k}", s[k], 0.0, 100.0, allow_none=True)
    if s["attitude_deg"] > 1.0 or s["attitude_noise_deg"] > 1.0:
        raise ConfigError("sigmas.attitude_deg", f"{s['attitude_deg']} deg is implausible for an attitude accuracy: the unit is degrees, not arc-seconds or radians*1000")
    p = c["planes"]
    _check_choice("planes.source", p["source"], ("auto", "regions", "both", "none"))
    if p["source"] in ("regions", "both") and not p["regions"]:
        raise ConfigError("planes.regions", f"planes.source is {p['source']!r} but no regions file is given")
    _check_choice("planes.control_mode", p["control_mode"], ("weighted", "fixed"))
    p["max_sigma_m"] = _check_number("planes.max_sigma_m", p["max_sigma_m"], 0.001, 5.0, unit=" m")
    for k in ("min_points", "max_points_per_plane_strip"):
        if not isinstance(p[k], int) or isinstance(p[k], bool) or p[k] < 3:
            raise ConfigError(f"planes.{k}", f"expected an integer >= 3, got {p[k]!r}")
    p["min_extent_m"] = _check_number("planes.min_extent_m", p["min_extent_m"], 0.0, 1000.0, unit=" m")
    # --- scale helper (issue 14) ---
    p["thin_cell_m"] = _check_number("planes.thin_cell_m", p["thin_cell_m"], 0.0, 10.0, unit=" m")
    if not _is_int(p["max_adjustment_points"]) or p["max_adjustment_points"] < 1000:
        raise ConfigError("planes.max_adjustment_points",
                          f"expected an integer >= 1000, got {p['max_adjustment_points']!r}")
    if p["height_range"] is not None:
        hr = p["height_range"]
        if not isinstance(hr, (list, tuple)) or len(hr) != 2 or not all(_is_number(v) for v in hr) or hr[0] >= hr[1]:
            raise ConfigError("planes.height_range", f"expected [zmin, zmax] with zmin < zmax, got {hr!r}")
    a = c["adjustment"]
    for k, lo, hi in (("max_iterations", 1, 1000), ("max_rejection_rounds", 0, 1000)):
        if not _is_int(a[k]) or not lo <= a[k] <= hi:
            raise ConfigError(f"adjustment.{k}", f"expected an integer {lo}..{hi}, got {a[k]!r}")
    if not isinstance(a["snooping"], bool):
        raise ConfigError("adjustment.snooping", f"expected true or false, got {a['snooping']!r}")
    a["alpha"] = _check_number("adjustment.alpha", a["alpha"], 1e-9, 0.5)
    a["tolerance"] = _check_number("adjustment.tolerance", a["tolerance"], 0.0, 1.0)
    c["qc"]["cell_size_m"] = _check_number("qc.cell_size_m", c["qc"]["cell_size_m"], 0.05, 1000.0, unit=" m")
    o = c["output"]
    if o["laz"] is not None and not isinstance(o["laz"], bool):
        raise ConfigError("output.laz", f"expected true, false or null (keep each input's), got {o['laz']!r}")
    if not _is_int(o["chunk_size"]) or o["chunk_size"] < 1000:
        raise ConfigError("output.chunk_size", f"expected an integer >= 1000, got {o['chunk_size']!r}")
    if not isinstance(o["apply_strip_offsets"], bool):
        raise ConfigError("output.apply_strip_offsets", f"expected true or false, got {o['apply_strip_offsets']!r}")
    if o["correction_method"] not in ("fast", "exact"):
        raise ConfigError("output.correction_method",
                          f"expected \"fast\" (the shift model, within 15 micrometres of the exact chain) or "
                          f"\"exact\", got {o['correction_method']!r}")
    if not _is_int(c["seed"]):
        raise ConfigError("seed", f"expected an integer, got {c['seed']!r}")
    if not isinstance(c["preset"], str):
        raise ConfigError("preset", f"expected the name of a simulator preset, got {c['preset']!r}")
    return c


def load_config(source=None, **overrides):
    """Merge defaults, a JSON file or dict, and keyword overrides; validate.

    ``source`` may be None, a dict or a path to a JSON file. Relative paths inside a JSON
    file are taken relative to that file's folder."""
    given = {}
    base_dir = None
    if isinstance(source, (str, os.PathLike)):
        path = os.fspath(source)
        try:
            with open(path, encoding="utf-8") as fh:
                given = json.load(fh)
        except FileNotFoundError:
            raise ConfigError("config", f"{path}: no such file") from None
        except json.JSONDecodeError as exc:
            raise ConfigError("config", f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
        if not isinstance(given, dict):
            raise ConfigError("config", f"{path}: expected a JSON object at the top level")
        base_dir = os.path.dirname(os.path.abspath(path))
    elif isinstance(source, dict):
        given = copy.deepcopy(source)
    elif source is not None:
        raise ConfigError("config", f"expected a dict or a JSON file path, got {type(source).__name__}")
    merged = _merge("", DEFAULTS, given)
    if base_dir:  # the file's own paths; those given as overrides stay as given (working folder)
        _resolve_paths(merged, base_dir)
    merged = _merge("", merged, {k: v for k, v in overrides.items() if v is not None})
    return validate(merged)


def _resolve_paths(c, base):
    """Relative paths of a set-up file against its folder (values of other types are left for
    :func:`validate` to refuse)."""
    def res(p):
        return p if not isinstance(p, str) or os.path.isabs(p) else os.path.normpath(os.path.join(base, p))

    if isinstance(c["strips"], list):
        c["strips"] = [res(s) for s in c["strips"]]
    for k in ("trajectory", "calibration", "out"):
        c[k] = res(c[k])
    for k in ("regions", "control"):
        c["planes"][k] = res(c["planes"][k])


def save_config(cfg, path):
    """Write a set-up as JSON (atomic: temporary name, then rename)."""
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(cfg, fh, indent=2, sort_keys=True)
    os.replace(tmp, path)
