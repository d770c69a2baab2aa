"""Raw observations of a static scan (time, range, scan angle, intensity, target) and tables of
per-target results, read from CSV files with a header line."""

import csv
import difflib
import os
import re
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ..errors import InputError
from ..progress import ensure
from .texttable import COMMENTS as _COMMENTS
from .texttable import cells as _cells
from .texttable import delimiter as _delimiter
from .texttable import normalise as _normalise
from .texttable import open_text as _open_text

#: the columns of an observation file (header names, any case); the first three are required
OBSERVATION_COLUMNS = ("time", "range_m", "scan_angle_deg", "intensity", "target")
REQUIRED = OBSERVATION_COLUMNS[:3]
#: a range beyond this is not metres (a file in millimetres, or garbage)
MAX_RANGE_M = 100_000.0
_CHUNK_ROWS = 200_000

#: per-target result tables: our JSON names and the seed's Table 1 headers (normalised: lower
#: case, units in brackets and every non-alphanumeric character removed)
TABLE_COLUMNS = {
    "id": ("target", "id", "targetid", "name"),
    "n": ("n", "samples", "nsamples", "count"),
    "range_max_m": ("rmax", "rangemaxm", "rangemax"),
    "range_min_m": ("rmin", "rangeminm", "rangemin"),
    "range_mean_m": ("rmean", "rangemeanm", "rangemean"),
    "range_std_m": ("stdr", "rangestdm", "rangestd", "sigmar"),
    "angle_max_deg": ("amax", "anglemaxdeg", "anglemax"),
    "angle_min_deg": ("amin", "anglemindeg", "anglemin"),
    "angle_mean_deg": ("amean", "anglemeandeg", "anglemean"),
    "angle_std_deg": ("stda", "anglestddeg", "anglestd", "sigmaa"),
    "outliers": ("outliers",),
    "intensity_mean": ("intensity", "intensitymean", "meanintensity"),
}
_UNITS = {"m": ("m", "metre", "metres", "meter", "meters"),
          "deg": ("deg", "degree", "degrees", "°")}


@dataclass
class RawObservations:
    """Samples of a static scan, core-boundary units: time (s), range (m), scan angle (degrees).

    ``target``: per sample the index into ``target_ids`` (-1: none given), or None when no file
    had a target column. ``target_ids`` are the ids as the files give them (an integer when
    written as one, else the text). ``file_index``: per sample the index into ``sources``.
    ``n_missing``: rows without a return (empty or non-positive range, empty scan angle),
    skipped. ``range_floor_m`` / ``angle_floor_deg``: per sample the standard deviation the
    coordinates' resolution alone gives (points of a LAS file), else None."""

    time: np.ndarray
    range_m: np.ndarray
    scan_angle_deg: np.ndarray
    intensity: Optional[np.ndarray] = None
    target: Optional[np.ndarray] = None
    target_ids: list = field(default_factory=list)
    sources: list = field(default_factory=list)
    file_index: Optional[np.ndarray] = None
    n_missing: int = 0
    range_floor_m: Optional[np.ndarray] = None
    angle_floor_deg: Optional[np.ndarray] = None
    notes: list = field(default_factory=list)

    def __post_init__(self):
        n = self.time.size
        if self.file_index is None:
            self.file_index = np.zeros(n, dtype=np.int32)

    @property
    def n(self):
        return int(self.time.size)


def concat(parts):
    """One RawObservations of several (targets with the same id are one target)."""
    parts = list(parts)
    if len(parts) == 1:
        return parts[0]
    ids, codes = [], []
    any_target = any(p.target is not None for p in parts)
    for p in parts:
        if p.target is None:
            codes.append(np.full(p.n, -1, dtype=np.int64))
            continue
        remap = np.empty(len(p.target_ids) + 1, dtype=np.int64)
        remap[-1] = -1
        for k, tid in enumerate(p.target_ids):
            if tid not in ids:
                ids.append(tid)
            remap[k] = ids.index(tid)
        codes.append(remap[p.target])
    sources, file_index = [], []
    for p in parts:
        file_index.append(p.file_index + len(sources))
        sources.extend(p.sources)

    def cat(name):
        vals = [getattr(p, name) for p in parts]
        if all(v is None for v in vals):
            return None
        return np.concatenate([np.full(p.n, np.nan) if v is None else v for p, v in zip(parts, vals)])

    return RawObservations(
        time=cat("time"), range_m=cat("range_m"), scan_angle_deg=cat("scan_angle_deg"), intensity=cat("intensity"),
        target=np.concatenate(codes) if any_target else None, target_ids=ids, sources=sources,
        file_index=np.concatenate(file_index).astype(np.int32), n_missing=sum(p.n_missing for p in parts),
        range_floor_m=cat("range_floor_m"), angle_floor_deg=cat("angle_floor_deg"),
        notes=[n for p in parts for n in p.notes])


# --- reading ----------------------------------------------------------------------------------
def _unit(name):
    m = re.search(r"[\(\[]\s*(.*?)\s*[\)\]]", str(name))
    return m.group(1).lower() if m else None


def _header(fh, path):
    """(line number, header cells, delimiter) of the first non-blank, non-comment line."""
    for k, line in enumerate(fh, start=1):
        s = line.strip()
        if not s or s.startswith(_COMMENTS):
            continue
        d = _delimiter(s)
        return k, _cells(s, d), d
    raise InputError(f"{path}: the file is empty (no header line); the first line must name the columns, "
                     f"e.g. {','.join(OBSERVATION_COLUMNS)}")


def csv_kind(path):
    """"observations" (time, range_m, scan_angle_deg...) or "targets" (a per-target table such as
    the seed's Table 1), from the header line; InputError naming the columns otherwise."""
    with _open_text(path) as fh:
        _k, cells, _d = _header(fh, path)
    keys = {_normalise(c) for c in cells}
    if {_normalise(c) for c in REQUIRED} <= keys:
        return "observations"
    if keys & set(TABLE_COLUMNS["range_std_m"] + TABLE_COLUMNS["angle_std_deg"]):
        return "targets"
    raise InputError(_missing_message(path, cells, REQUIRED))


def _missing_message(path, cells, needed):
    keys = {_normalise(c): c for c in cells}
    missing = [c for c in needed if _normalise(c) not in keys]
    hints = []
    for m in missing:
        close = difflib.get_close_matches(_normalise(m), list(keys), n=1, cutoff=0.6)
        if close:
            hints.append(f"{keys[close[0]]!r} for {m!r}?")
    hint = f" (did you mean {', '.join(hints)})" if hints else ""
    return (f"{path}: the header line ({', '.join(cells) or 'empty'}) lacks the column(s) {', '.join(missing)}"
            f"{hint}. An observation file needs the columns {', '.join(REQUIRED)} (optional: intensity, "
            "target; range in metres, scan angle in degrees); a table of per-target results needs target and "
            "STD_R or STD_A (the seed's Table 1) or range_std_m / angle_std_deg")


def _rows(fh, path, first_line, delimiter, width, progress, size):
    """Chunks of (line numbers, rows) of the data lines; a row with too few cells is an error."""
    lines, rows = [], []
    reader = csv.reader(fh, delimiter=delimiter) if delimiter else (ln.split() for ln in fh)
    k = first_line
    for cells in reader:
        k += 1
        if not cells or (len(cells) == 1 and not cells[0].strip()):
            continue
        c0 = cells[0].strip()
        if c0.startswith(_COMMENTS):
            continue
        if len(cells) < width:
            raise InputError(f"{path}: line {k} has {len(cells)} field(s) where the header line needs {width}; "
                             "every line needs a value (or an empty field) in every column")
        lines.append(k)
        rows.append(cells)
        if len(rows) >= _CHUNK_ROWS:
            yield lines, rows
            progress.update(min(fh.tell() / size, 0.99) if size else 0.0, f"reading {os.path.basename(path)}")
            progress.check()
            lines, rows = [], []
    if rows:
        yield lines, rows


def _floats(path, name, values, lines, decimal_comma):
    vals = [v.strip() for v in values]
    if decimal_comma:
        vals = [v.replace(",", ".") for v in vals]
    vals = [v if v else "nan" for v in vals]
    try:
        return np.array(vals, dtype=float)
    except ValueError:
        for v, k in zip(vals, lines):
            try:
                float(v)
            except ValueError:
                raise InputError(f"{path}: line {k}: {name} is {v!r}, not a number") from None
        raise


def _target_id(text):
    """The id as the file gives it: an integer when written as one (``7``), else the text."""
    s = text.strip()
    if re.fullmatch(r"-?(0|[1-9][0-9]*)", s):
        return int(s)
    return s


def read_observations(path, progress=None):
    """The samples of an observation CSV (header line naming time, range_m, scan_angle_deg and
    optionally intensity and target; comma, semicolon, tab or blank separated; ``#`` comments).
    Rows without a return (empty or non-positive range, empty angle) are skipped and counted.
    InputError naming the file, the line and the value otherwise."""
    progress = ensure(progress)
    path = os.fspath(path)
    size = os.path.getsize(path) if os.path.isfile(path) else 0
    with _open_text(path) as fh:
        first, cells, delim = _header(fh, path)
        keys = [_normalise(c) for c in cells]
        if not {_normalise(c) for c in REQUIRED} <= set(keys):
            raise InputError(_missing_message(path, cells, REQUIRED))
        col = {name: keys.index(_normalise(name)) for name in OBSERVATION_COLUMNS if _normalise(name) in keys}
        width = max(col.values()) + 1
        chunks = {name: [] for name in col}
        codes, ids = [], {}
        decimal_comma = delim == ";"
        for lines, rows in _rows(fh, path, first, delim, width, progress, size):
            for name, c in col.items():
                values = [r[c] for r in rows]
                if name == "target":
                    out = np.empty(len(values), dtype=np.int64)
                    for i, (v, k) in enumerate(zip(values, lines)):
                        if not v.strip():
                            raise InputError(f"{path}: line {k} has no target id while the file has a target "
                                             "column; give every line its target (or leave the column out to "
                                             "find the targets by clustering)")
                        tid = _target_id(v)
                        out[i] = ids.setdefault(tid, len(ids))
                    codes.append(out)
                else:
                    chunks[name].append((_floats(path, name, values, lines, decimal_comma), np.asarray(lines)))
    if not chunks["time"]:
        raise InputError(f"{path}: no data lines after the header line")
    arrays = {name: np.concatenate([a for a, _ in chunks[name]]) for name in chunks if name != "target"}
    line_no = np.concatenate([ln for _, ln in chunks["time"]])
    t, r, a = arrays["time"], arrays["range_m"], arrays["scan_angle_deg"]
    bad = ~np.isfinite(t)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"{path}: line {line_no[i]}: time is empty or not finite ({int(bad.sum())} such lines); "
                         "every sample needs its time in seconds")
    far = np.isfinite(r) & (r > MAX_RANGE_M)
    if far.any():
        i = int(np.argmax(far))
        raise InputError(f"{path}: line {line_no[i]}: range_m {r[i]:g} is beyond {MAX_RANGE_M:g} m: the column "
                         "must be metres (is it millimetres?)")
    wild = np.isfinite(a) & (np.abs(a) > 360.0)
    if wild.any():
        i = int(np.argmax(wild))
        raise InputError(f"{path}: line {line_no[i]}: scan_angle_deg {a[i]:g} is beyond +-360: the column must be "
                         "degrees")
    keep = np.isfinite(r) & (r > 0) & np.isfinite(a)
    n_missing = int(np.count_nonzero(~keep))
    notes = []
    if n_missing:
        notes.append(f"{os.path.basename(path)}: {n_missing} line(s) without a return (empty or non-positive range "
                     "or an empty scan angle) skipped")
    if not keep.any():
        raise InputError(f"{path}: no line has a positive range and a scan angle")
    intensity = arrays.get("intensity")
    target = np.concatenate(codes)[keep] if codes else None
    progress.update(1.0, f"read {int(keep.sum()):,} samples from {os.path.basename(path)}")
    return RawObservations(time=t[keep], range_m=r[keep], scan_angle_deg=a[keep],
                           intensity=None if intensity is None else intensity[keep], target=target,
                           target_ids=list(ids), sources=[path], n_missing=n_missing, notes=notes)


# --- per-target result tables --------------------------------------------------------------------
@dataclass
class TargetTable:
    """Per-target results as a table gives them (e.g. the seed's Table 1): ``ids`` and, per
    known column (TABLE_COLUMNS' keys), a float array (NaN where a cell is empty)."""

    ids: list
    columns: dict
    source: str = ""


def read_target_table(path):
    """A CSV table of per-target results (a header line with target and STD_R and/or STD_A, or
    our precision.json names; units in brackets may say m or deg). Several tables: call once per
    file."""
    path = os.fspath(path)
    with _open_text(path) as fh:
        first, cells, delim = _header(fh, path)
        keys = [_normalise(c) for c in cells]
        col = {}
        for name, aliases in TABLE_COLUMNS.items():
            hit = [i for i, k in enumerate(keys) if k in aliases]
            if hit:
                col[name] = hit[0]
                unit = _unit(cells[hit[0]])
                want = "m" if name.endswith("_m") else ("deg" if name.endswith("_deg") else None)
                if unit and want and unit not in _UNITS[want]:
                    raise InputError(f"{path}: column {cells[hit[0]]!r} is in {unit!r}; the table must give "
                                     f"{'ranges in metres' if want == 'm' else 'angles in degrees'}")
        if "id" not in col:
            raise InputError(f"{path}: the header line ({', '.join(cells)}) has no target column (Target or id)")
        if "range_std_m" not in col and "angle_std_deg" not in col:
            raise InputError(f"{path}: the header line ({', '.join(cells)}) has neither STD_R nor STD_A "
                             "(range_std_m, angle_std_deg)")
        width = max(col.values()) + 1
        lines, rows = [], []
        for ln, rw in _rows(fh, path, first, delim, width, ensure(None), 0):
            lines += ln
            rows += rw
    if not rows:
        raise InputError(f"{path}: no target rows after the header line")
    ids = [_target_id(r[col["id"]]) for r in rows]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise InputError(f"{path}: target {dup!r} appears twice; one row per target")
    columns = {name: _floats(path, cells[c], [r[c] for r in rows], lines, delim == ";")
               for name, c in col.items() if name != "id"}
    for name in ("range_std_m", "angle_std_deg"):
        v = columns.get(name)
        if v is not None and (v[np.isfinite(v)] < 0).any():
            i = int(np.argmax(np.isfinite(v) & (v < 0)))
            raise InputError(f"{path}: line {lines[i]}: {cells[col[name]]} is {v[i]:g}; a standard deviation "
                             "cannot be negative")
    return TargetTable(ids=ids, columns=columns, source=path)
