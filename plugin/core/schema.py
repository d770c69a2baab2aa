"""Typed values checked key by key: the machinery of the option schema (core/options.py) and of
calibration.json's document schema (workflow/calibration_file.py).

A type's ``check(key, value)`` returns the normalised value or raises :class:`Invalid` naming
the key, what was expected and the limit; the caller turns that into its own StripCalError.
"""

import difflib
import math
import os


class Invalid(Exception):
    """A value does not fit its type: ``key`` (dotted, ``[i]`` for list items) and ``message``."""

    def __init__(self, key, message):
        super().__init__(f"{key}: {message}")
        self.key = key
        self.message = message


def show(value, limit=80):
    """A value as a message shows it: JSON's null/true/false, huge integers by their size,
    long texts and containers cut (never an error, whatever the value)."""
    if value is None or isinstance(value, bool):
        return {None: "null", True: "true", False: "false"}[value]
    if isinstance(value, int):
        if abs(value) >= 10 ** 30:
            bits = abs(value).bit_length()   # str() of an integer beyond 4300 digits is itself an error
            digits = len(str(abs(value))) if bits < 14000 else int(bits * 0.30103) + 1
            return f"a {digits}-digit integer"
        return repr(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple, dict)):
        text = _short(value, depth=3)
    else:
        try:
            text = repr(value)
        except Exception:   # noqa: BLE001 - an object that cannot show itself
            text = f"a {type(value).__name__}"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _short(value, depth):
    if depth == 0:
        return "[...]" if isinstance(value, (list, tuple)) else "{...}" if isinstance(value, dict) else show(value)
    if isinstance(value, (list, tuple)):
        items = [_short(v, depth - 1) for v in list(value)[:8]]
        return "[" + ", ".join(items + (["..."] if len(value) > 8 else [])) + "]"
    if isinstance(value, dict):
        items = [f"{show(k, 30)}: {_short(v, depth - 1)}" for k, v in list(value.items())[:8]]
        return "{" + ", ".join(items + (["..."] if len(value) > 8 else [])) + "}"
    return show(value)


def read_json_file(path, fail, max_bytes=64 * 1024 * 1024):
    """The JSON value of a file, or ``fail(message)`` raised for a file that is missing, a
    folder, too large, not UTF-8, not JSON or nested too deeply (message starts with the path)."""
    import json

    try:
        if os.path.isdir(path):
            raise fail(f"{path} is a folder, not a file")
        size = os.path.getsize(path)
        if size > max_bytes:
            raise fail(f"{path}: {size:,} bytes is too large (at most {max_bytes:,}): is it the right file?")
        with open(path, "rb") as fh:
            raw = fh.read()
    except FileNotFoundError:
        raise fail(f"{path}: no such file") from None
    except OSError as exc:
        raise fail(f"{path}: cannot be read ({exc.strerror or exc})") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise fail(f"{path}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start}): "
                   "save it as UTF-8 JSON") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise fail(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except RecursionError:
        raise fail(f"{path}: nested too deeply (lists or objects inside each other hundreds of times)") from None
    except ValueError as exc:
        if "digits" in str(exc):    # Python's limit on integer conversion (4300 digits)
            raise fail(f"{path}: holds an integer of thousands of digits: no value StripCal reads is that "
                       "long; is it the right file?") from None
        raise fail(f"{path}: not a usable JSON value ({exc})") from None


def did_you_mean(key, known):
    """' (did you mean 'x'?)' for the closest known name, or ''."""
    close = difflib.get_close_matches(str(key), [str(k) for k in known], n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def is_number(v):
    """A finite JSON number (not a boolean, not an integer beyond the float range)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def is_int(v):
    return isinstance(v, int) and not isinstance(v, bool)


def _with_unit(unit):
    return f" {unit}" if unit else ""


class Type:
    """A value's type; subclasses check and normalise. ``nullable``: null is allowed (and means
    what the option's ``none_text`` says)."""

    expected = "a value"
    unit = ""
    nullable = False

    def check(self, key, value):
        """The value checked and normalised: null where ``nullable``, else :meth:`convert`'s;
        raises :class:`Invalid`."""
        if value is None and self.nullable:
            return None
        return self.convert(key, value)

    def convert(self, key, value):
        """A value that is not the allowed null, checked and normalised (subclasses)."""
        raise NotImplementedError

    def fail(self, key, value):
        raise Invalid(key, f"expected {self.expected}, got {show(value)}")

    def text(self, value):
        """The value in words for the report."""
        if isinstance(value, bool):
            return "yes" if value else "no"
        if isinstance(value, float):
            return f"{value:g}"
        return str(value)


class Number(Type):
    """A finite number in [lo, hi]; ``positive``: also > 0; ``limits``: ((bound, message), ...),
    refused when |value| > bound with the message (``{value}`` is replaced)."""

    def __init__(self, lo=None, hi=None, unit="", *, positive=False, nullable=False, limits=(), expected=None):
        self.lo, self.hi, self.unit, self.positive = lo, hi, unit, positive
        self.nullable, self.limits = nullable, limits
        self.expected = expected or f"a finite number{_with_unit(unit)}"

    def convert(self, key, value):
        if not is_number(value):
            self.fail(key, value)
        if self.lo is not None and value < self.lo:
            raise Invalid(key, f"{show(value)} is below the minimum {self.lo}{_with_unit(self.unit)}")
        if self.hi is not None and value > self.hi:
            raise Invalid(key, f"{show(value)} is above the maximum {self.hi}{_with_unit(self.unit)}")
        if self.positive and value <= 0:
            raise Invalid(key, f"must be > 0, got {show(value)}")
        for bound, message in self.limits:
            if abs(value) > bound:
                raise Invalid(key, message.format(value=show(value)))
        return float(value)

    def text(self, value):
        return "–" if value is None else f"{value:g}{_with_unit(self.unit)}"


#: the largest integer a JSON reader keeps exactly (the ceiling of an Integer without ``hi``)
MAX_JSON_INT = 2 ** 53 - 1


class Integer(Type):
    """An integer in [lo, hi] (a float like 3.0 is refused: JSON integers only); without ``hi``,
    at most :data:`MAX_JSON_INT`."""

    def __init__(self, lo=None, hi=None, unit="", *, nullable=False, expected=None):
        self.lo, self.hi, self.unit, self.nullable = lo, hi, unit, nullable
        if expected is None:
            expected = ("an integer" + (f" {lo}..{hi}" if lo is not None and hi is not None else
                                        f" >= {lo}" if lo is not None else f" <= {hi}" if hi is not None else ""))
        self.expected = expected

    def convert(self, key, value):
        if not is_int(value) or (self.lo is not None and value < self.lo) or (self.hi is not None and value > self.hi):
            self.fail(key, value)
        if abs(value) > MAX_JSON_INT:
            raise Invalid(key, f"{show(value)} is beyond the largest integer JSON keeps exactly ({MAX_JSON_INT})")
        return value


class Boolean(Type):
    """true or false; ``nullable``: also null, a three-way choice whose front-end words are
    ``labels`` (for null, false, true)."""

    def __init__(self, *, nullable=False, labels=None, expected=None):
        self.nullable = nullable
        self.values = (None, False, True) if nullable else (False, True)
        self.labels = tuple(labels) if labels else tuple(show(v) for v in self.values)
        self.expected = expected or ("true, false or null" if nullable else "true or false")

    def convert(self, key, value):
        if not isinstance(value, bool):
            self.fail(key, value)
        return value

    def text(self, value):
        return self.labels[[v is value for v in self.values].index(True)] if self.nullable else super().text(value)


class Choice(Type):
    """One of ``values`` (strings, numbers, true/false or null: a choice like "auto", true,
    false); ``labels``: the same values in the front ends' words (dock combos, Processing
    enums, the report)."""

    def __init__(self, values, labels=None, *, expected=None):
        self.values = tuple(values)
        self.labels = tuple(labels) if labels else tuple(str(v) for v in self.values)
        assert len(self.labels) == len(self.values)
        self.expected = expected

    def convert(self, key, value):
        if self.index(value) is not None:
            return value
        if self.expected:
            self.fail(key, value)
        words = ", ".join(v if isinstance(v, str) else show(v) for v in self.values)
        raise Invalid(key, f"{show(value)} is not one of {words}")

    def index(self, value):
        """The position of ``value`` among the choices (same type: true is not 1), or None."""
        for i, v in enumerate(self.values):
            if type(v) is type(value) and v == value:
                return i
        return None

    def text(self, value):
        i = self.index(value)
        return str(value) if i is None else self.labels[i]


class Text(Type):
    def __init__(self, *, nullable=True, expected="a string"):
        self.nullable, self.expected = nullable, expected

    def convert(self, key, value):
        if not isinstance(value, str):
            self.fail(key, value)
        return value


class Path(Text):
    """A path; in a set-up file, relative to the file's folder. ``kind``: "file", "folder" or
    "polygons" (a vector file of polygons); ``extension``: the file's usual one."""

    def __init__(self, kind="file", extension="", *, nullable=True, expected="a file path (a string)"):
        super().__init__(nullable=nullable, expected=expected)
        self.kind, self.extension = kind, extension

    def text(self, value):
        return "–" if value is None else os.path.basename(value) or value


class PathList(Type):
    expected = "a list of file paths"

    def convert(self, key, value):
        if not isinstance(value, (list, tuple)) or not all(isinstance(s, str) for s in value):
            self.fail(key, value)
        return [str(s) for s in value]

    def text(self, value):
        return f"{len(value)} files"


class Vector(Type):
    """``n`` finite numbers; ``components`` name them for the front ends (e.g. "xyz");
    ``limits`` as for :class:`Number`, on every component; ``increasing``: strictly."""

    _COUNT = {2: "two", 3: "three"}

    def __init__(self, n, unit="", *, components=None, limits=(), nullable=False, increasing=False, expected=None):
        self.n, self.unit, self.limits, self.nullable, self.increasing = n, unit, limits, nullable, increasing
        self.components = tuple(components) if components else tuple(str(i) for i in range(n))
        self.expected = expected or f"{self._COUNT.get(n, n)} finite numbers"

    def convert(self, key, value):
        if (not isinstance(value, (list, tuple)) or len(value) != self.n or not all(is_number(a) for a in value)
                or (self.increasing and any(b <= a for a, b in zip(value, value[1:])))):
            self.fail(key, value)
        out = [float(a) for a in value]
        for bound, message in self.limits:
            if any(abs(a) > bound for a in out):
                raise Invalid(key, message.format(value=out))
        return out

    def text(self, value):
        return "–" if value is None else ", ".join(f"{a:g}" for a in value) + _with_unit(self.unit)


class Rows(Type):
    """A list of rows of ``n`` finite numbers (a (K, n) array), at least ``min_rows``."""

    def __init__(self, n, unit="", *, min_rows=1, limit=None):
        self.n, self.unit, self.min_rows, self.limit = n, unit, min_rows, limit
        self.expected = f"a list of rows of {n} finite numbers"

    def convert(self, key, value):
        if not isinstance(value, (list, tuple)) or len(value) < self.min_rows:
            raise Invalid(key, f"expected {self.expected} (at least {self.min_rows}), got {show(value)}")
        row = Vector(self.n, self.unit)
        out = [row.check(f"{key}[{i}]", r) for i, r in enumerate(value)]
        if self.limit is not None:
            for i, r in enumerate(out):
                if any(abs(a) > self.limit for a in r):
                    raise Invalid(f"{key}[{i}]", f"{show(r)} has a value beyond {self.limit}{_with_unit(self.unit)}")
        return out


class Numbers(Type):
    """A list of finite numbers (at least ``min_len``; ``increasing``: strictly)."""

    def __init__(self, unit="", *, min_len=1, increasing=False):
        self.unit, self.min_len, self.increasing = unit, min_len, increasing
        self.expected = "a list of finite numbers" + (" that increase" if increasing else "")

    def convert(self, key, value):
        if not isinstance(value, (list, tuple)) or len(value) < self.min_len:
            raise Invalid(key, f"expected {self.expected} (at least {self.min_len}), got {show(value)}")
        for i, v in enumerate(value):
            if not is_number(v):
                raise Invalid(f"{key}[{i}]", f"expected a finite number, got {show(v)}")
            if self.increasing and i and not v > value[i - 1]:
                raise Invalid(f"{key}[{i}]", f"{show(v)} does not follow {show(value[i - 1])}: "
                                             "the values must increase")
        return [float(v) for v in value]


class Field:
    """A field of an :class:`Object`: its type and whether it may be left out."""

    def __init__(self, type_, required=True):
        self.type, self.required = type_, required


class Object(Type):
    """A JSON object with known fields (``{name: Type or Field}``); unknown fields are refused
    (with "did you mean") unless ``open``; ``rules``: functions of the checked dict that return
    (field, message) when the fields do not fit together, else None."""

    expected = "an object"

    def __init__(self, fields, *, open=False, rules=(), nullable=False):
        self.fields = {k: f if isinstance(f, Field) else Field(f) for k, f in fields.items()}
        self.open, self.rules, self.nullable = open, tuple(rules), nullable

    def convert(self, key, value):
        if not isinstance(value, dict):
            self.fail(key, value)
        prefix = f"{key}." if key else ""
        if not self.open:       # first: a misspelt key is better named than the key it lacks
            for name in value:
                if name not in self.fields:
                    raise Invalid(prefix + str(name), f"unknown key{did_you_mean(name, self.fields)}; "
                                                      f"known keys: {', '.join(self.fields)}")
        out = {}
        for name, f in self.fields.items():
            if name in value:
                out[name] = f.type.check(prefix + name, value[name])
            elif f.required:
                raise Invalid(prefix + name, "missing")
        out.update((name, v) for name, v in value.items() if name not in self.fields)
        for rule in self.rules:
            bad = rule(out)
            if bad:
                raise Invalid(prefix + bad[0], bad[1])
        return out


class MapOf(Type):
    """A JSON object whose values all have one type (e.g. strip name -> offsets)."""

    expected = "an object"

    def __init__(self, value_type, *, nullable=False):
        self.value_type, self.nullable = value_type, nullable

    def convert(self, key, value):
        if not isinstance(value, dict):
            self.fail(key, value)
        return {k: self.value_type.check(f"{key}.{k}", v) for k, v in value.items()}
