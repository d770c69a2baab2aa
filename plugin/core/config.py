"""The calibration set-up: one JSON-able dict, its defaults and validation made from the option
schema (core/options.py), read from and saved to JSON files.

Every error names the key (``ConfigError.key``) and says what was expected. Units at this
boundary: metres and degrees (keys carry ``_deg`` / ``_m`` where it matters).
"""

import copy
import os

from .errors import ConfigError
from .options import ASCII_OPTIONS, DEFAULT_ESTIMATE, OPTIONS, OVERRIDE_RULES, PARAMETERS, RULES, defaults, put
from .options import sections as _sections
from .schema import Invalid, Path, PathList, did_you_mean, read_json_file

__all__ = ["ASCII_OPTIONS", "DEFAULTS", "DEFAULT_ESTIMATE", "PARAMETERS", "load_config", "save_config",
           "unknown_key", "validate"]

DEFAULTS = defaults()
SECTIONS = _sections()

#: a set-up file larger than this is not a set-up file
MAX_FILE_BYTES = 16 * 1024 * 1024


def unknown_key(full, key, known):
    """The ConfigError for an unknown key: the closest known one, and all of them."""
    return ConfigError(full, f"unknown key{did_you_mean(key, known)}; known keys: {', '.join(sorted(map(str, known)))}")


def _merge(key_prefix, base, given):
    """``given`` over ``base``, section by section; unknown keys are refused."""
    out = copy.deepcopy(base)
    for k, v in given.items():
        full = f"{key_prefix}{k}"
        if k not in base:
            raise unknown_key(full, k, base)
        if not key_prefix and k in SECTIONS:
            if not isinstance(v, dict):
                raise ConfigError(full, f"expected an object, got {type(v).__name__}")
            out[k] = _merge(full + ".", base[k], v)
        else:
            out[k] = v
    return out


def validate(cfg):
    """Check every option of a merged set-up by its type, then the rules across options;
    returns a normalised copy."""
    c = copy.deepcopy(cfg)
    try:
        for o in OPTIONS:
            value = c
            for part in o.key.split("."):
                value = value[part]
            put(c, o.key, o.type.check(o.key, value))
    except Invalid as exc:
        raise ConfigError(exc.key, exc.message) from None
    for rule in RULES:
        bad = rule(c)
        if bad:
            raise ConfigError(*bad)
    return c


def _read_file(path):
    """The JSON object of a set-up file, or a ConfigError that says what is wrong with the file."""
    given = read_json_file(path, lambda message: ConfigError("config", message), MAX_FILE_BYTES)
    if not isinstance(given, dict):
        raise ConfigError("config", f"{path}: expected a JSON object at the top level, got {type(given).__name__}")
    return given


def load_config(source=None, **overrides):
    """Merge defaults, a JSON file or dict, and keyword overrides (the front ends' options:
    top-level keys, sections as dicts); validate.

    ``source`` may be None, a dict or a path to a JSON file. Relative paths inside a JSON
    file are taken relative to that file's folder; those of the overrides stay as given."""
    try:
        return _load(source, overrides)
    except RecursionError:
        raise ConfigError("config", "the set-up is nested too deeply (an object or list inside itself "
                                    "hundreds of times)") from None


def _load(source, overrides):
    given = {}
    base_dir = None
    if isinstance(source, (str, os.PathLike)):
        path = os.fspath(source)
        given = _read_file(path)
        base_dir = os.path.dirname(os.path.abspath(path))
    elif isinstance(source, dict):
        given = copy.deepcopy(source)
    elif source is not None:
        raise ConfigError("config", f"expected a dict or a JSON file path, got {type(source).__name__}")
    merged = _merge("", DEFAULTS, given)
    if base_dir:
        _resolve_paths(merged, base_dir)
    over = {k: copy.deepcopy(v) for k, v in overrides.items() if v is not None}
    for rule in OVERRIDE_RULES:
        for key, value in rule(over, merged).items():
            put(over, key, value)
    merged = _merge("", merged, over)
    return validate(merged)


def _resolve_paths(c, base):
    """Relative paths of a set-up file against its folder (values of other types are left for
    :func:`validate` to refuse)."""
    def res(p):
        return p if not isinstance(p, str) or os.path.isabs(p) else os.path.normpath(os.path.join(base, p))

    for o in OPTIONS:
        *path, last = o.key.split(".")
        d = c
        for part in path:
            d = d.get(part) if isinstance(d, dict) else None
        if not isinstance(d, dict) or last not in d:
            continue
        if isinstance(o.type, PathList) and isinstance(d[last], list):
            d[last] = [res(s) for s in d[last]]
        elif isinstance(o.type, Path):
            d[last] = res(d[last])


def save_config(cfg, path):
    """Write a set-up as JSON (atomic: core.atomic's temporary name, then rename)."""
    from .atomic import atomic_write_json

    atomic_write_json(path, cfg, indent=2, sort_keys=True)
