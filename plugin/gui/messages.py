"""What the operator reads: an error as one sentence in the dock's words (no command-line
flags, no config keys, no traceback), and the dock's names for the set-up options."""

import re
import traceback
from dataclasses import dataclass

from ..core import options as schema
from ..core.errors import Cancelled, ConfigError, StripCalError
from ..core.schema import Boolean, Choice

# --- the dock's names for the options (the option schema's, core/options.py) -------------
#: how a failed run is announced (the dock's buttons)
COMMAND_WORDS = {"calibrate": "Calibration failed", "planes": "Detect planes failed", "check": "Check failed"}

#: keys that are not options of the schema but appear in messages
OTHER_NAMES = {"config": "Set-up file"}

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

#: command-line flag -> option key, for messages the core words for the command line
CLI_FLAGS = dict({o.cli: o.key for o in schema.OPTIONS if o.cli}, **{"--config": "config"})
#: flags that take no value (a word after them belongs to the sentence)
SWITCHES = tuple(o.cli for o in schema.OPTIONS if o.cli and isinstance(o.type, Boolean))


def _option_key(key):
    """The nearest key the schema knows: the key itself or its section (estimate.lever_x ->
    estimate), or None."""
    parts = key.split(".")
    for n in range(len(parts), 0, -1):
        k = ".".join(parts[:n])
        try:
            schema.option(k)
            return k
        except KeyError:
            continue
    return None


def dock_label(key, tab_of=None):
    """(name, tab) the dock shows for a config key (``tab_of(option key)`` -> the tab's title,
    or None: no tab named)."""
    tab_of = tab_of or (lambda _k: None)
    parts = key.split(".")
    if parts[0] == "estimate" and len(parts) > 1 and parts[1] in PARAMETER_LABELS:
        return PARAMETER_LABELS[parts[1]][0], tab_of("estimate")
    if key in OTHER_NAMES:
        return OTHER_NAMES[key], None
    found = _option_key(key)
    if found is None:
        return key.replace("_", " "), None
    return schema.label(found, "dock"), tab_of(found)


def option_words(key, tab_of=None):
    """“Name” (Tab tab): how a message in the dock names an option."""
    name, tab = dock_label(key, tab_of)
    return f"“{name}” ({tab} tab)" if tab else f"“{name}”"


def value_words(key, value):
    """A value as the dock's combo box shows it (a choice's label), else as given."""
    try:
        t = schema.option(key).type
    except KeyError:
        return value
    if isinstance(t, Choice) and value in t.values:
        label = t.labels[list(t.values).index(value)]
        return label[:1].upper() + label[1:]
    return value


# --- rewriting the core's command-line wording -------------------------------------------
_CONFIG_FILE_NOTE = re.compile(r"\s*\(or '[^']*' in the --config file\)")
_KEY_NOTE = re.compile(r"\s*\((?:[a-z_]+\.)*[a-z_]+: [^()]*\)")  # "(overwrite: true)"
_FLAG = re.compile(r"(?<![\w-])(--[a-z][a-z0-9-]*)(?: (?!or\b|and\b|to\b|for\b|the\b)([A-Za-z0-9_:.+-]+))?")
_VERB_FLAG = re.compile(r"\b(use|give|rerun with|set) (?=--)")


def _flag_words(match, tab_of=None, front="dock"):
    flag, value = match.group(1), match.group(2)
    key = CLI_FLAGS.get(flag)
    if key is None:
        return match.group(0)
    name, tab = dock_label(key, tab_of) if front == "dock" else (schema.label(key, front), None)
    where = f" ({tab} tab)" if tab else ""
    if flag in SWITCHES:
        return f"“{name}”{where}" + (f" {value}" if value else "")
    if value is None or value.isupper() or key == "config":  # a placeholder such as EPSG:XXXX or DIR
        return f"“{name}”{where}" + (f", e.g. {value}" if value and ":" in value else "")
    if value.replace(".", "").replace("-", "").isdigit() and "_" not in value:
        return f"“{name}” = {value}{where}"
    return f"“{name}” = “{value_words(key, value)}”{where}"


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
    return f"(“{schema.label('trajectory_ascii', 'report')}”: {text})"


def dock_wording(text, tab_of=None, front="dock"):
    """A core message worded for the command line, in the dock's words (flags -> option names,
    Python dicts of columns -> the ASCII columns field's text); ``front`` "processing": in the
    Processing dialog's (the parameters' names)."""
    text = _COLUMNS_DICT.sub(_columns_words, text)
    text = _CONFIG_FILE_NOTE.sub("", text)
    text = _KEY_NOTE.sub(lambda m: "" if "--" not in m.group(0) else m.group(0), text)
    switches = "|".join(re.escape(f) for f in SWITCHES)
    text = re.sub(rf"\b(?:use|give|set) (?=(?:{switches})\b)", "tick ", text)
    text = _VERB_FLAG.sub(lambda m: "set " if m.group(1) in ("use", "rerun with") else "give ", text)
    text = _FLAG.sub(lambda m: _flag_words(m, tab_of, front), text)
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


def operator_message(exc, command=None, details=None, tab_of=None):
    """The operator's reading of an exception raised by StripCal (or by a bug in it);
    ``tab_of(option key)``: the dock tab that shows an option (None: no tab named)."""
    prefix = f"{COMMAND_WORDS.get(command, command)}: " if command else ""
    if isinstance(exc, Cancelled):
        return OperatorMessage(_sentence(f"{prefix}cancelled; no partial output was kept"))
    if isinstance(exc, ConfigError):
        raw = str(exc)
        head = f"config key '{exc.key}': "
        body = raw[len(head):] if raw.startswith(head) else raw
        return OperatorMessage(_sentence(f"{prefix}{option_words(exc.key, tab_of)}: {dock_wording(body, tab_of)}"))
    if isinstance(exc, StripCalError):
        text = dock_wording(str(exc), tab_of)
        if "no line with numbers" in text:  # most often a binary SBET read as text
            text += f"; if it is a binary SBET file, set {option_words('trajectory_format', tab_of)} to Automatic or SBET"
        return OperatorMessage(_sentence(prefix + text))
    if isinstance(exc, OSError):  # e.g. a set-up file that cannot be written
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        return OperatorMessage(_sentence(f"{prefix}{exc.strerror or exc}{where}"))
    tb = details if details is not None else "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    what = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    return OperatorMessage(
        _sentence(f"{prefix}StripCal stopped on an unexpected error ({what}); the details are in QGIS's log "
                  "panel (StripCal tab): please send them with your report"), details=tb, bug=True)


def processing_text(exc):
    """A StripCalError in the Processing dialog's words (its parameters named, not flags)."""
    if isinstance(exc, ConfigError):
        raw = str(exc)
        head = f"config key '{exc.key}': "
        body = raw[len(head):] if raw.startswith(head) else raw
        found = _option_key(exc.key)
        name = schema.label(found, "processing") if found else exc.key
        return _sentence(f"{name}: {dock_wording(body, front='processing')}")
    return _sentence(dock_wording(str(exc), front="processing"))

