"""Fuzz of the input boundary: mutated LAS/LAZ files, SBET records, ASCII trajectories and
set-ups. Only success or StripCal's own errors (StripCalError subclasses, with their message)
may come out: never another exception, never a hang, never an abort. LAZ files are read in a
worker process with a timeout (lazrs is native code: a panic that escaped would end the process).

The in-suite runs are short; ``STRIPCAL_FUZZ_EXAMPLES=N`` sets the examples per test for a
long session (e.g. ``STRIPCAL_FUZZ_EXAMPLES=20000 pytest tests/io/test_fuzz.py``).
"""

import copy
import json
import math
import os
import select
import struct
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from plugin.core.config import ASCII_OPTIONS, DEFAULTS, PARAMETERS, load_config
from plugin.core.errors import ConfigError, StripCalError, TrajectoryError
from plugin.core.io import las as lasio
from plugin.core.io.trajectory import SBET_FIELDS, Trajectory, read_sbet, read_trajectory, write_sbet
from tests.conftest import ROOT, fuzz_settings

WORKER_TIMEOUT_S = 10.0


# --- mutations of bytes ---------------------------------------------------------------------------
#: LAS header fields (offset, struct format) worth setting to edge values (LAS 1.2 / 1.4 layout)
HEADER_FIELDS = {
    "global_encoding": (6, "<H"), "version_minor": (25, "<B"), "header_size": (94, "<H"),
    "offset_to_points": (96, "<I"), "n_vlrs": (100, "<I"), "point_format": (104, "<B"),
    "record_length": (105, "<H"), "legacy_point_count": (107, "<I"),
    "scale_x": (131, "<d"), "scale_z": (147, "<d"), "offset_x": (155, "<d"), "offset_z": (171, "<d"),
    "max_x": (179, "<d"), "min_x": (187, "<d"), "max_z": (211, "<d"), "min_z": (219, "<d"),
    "first_evlr": (235, "<Q"), "n_evlrs": (243, "<I"), "point_count_14": (247, "<Q"),
}
_INT_EDGES = {"B": (0, 1, 5, 10, 255), "H": (0, 1, 54, 226, 227, 375, 0xFFFF), "I": (0, 1, 2, 0x7FFFFFFF, 0xFFFFFFFF),
              "Q": (0, 1, 2 ** 31, 2 ** 63 - 1, 2 ** 64 - 1)}
_FLOAT_EDGES = (0.0, -0.0, 1e-300, 1e-9, -1.0, 1e300, math.inf, -math.inf, math.nan)


def _field_value(fmt):
    kind = fmt[-1]
    if kind == "d":
        return st.sampled_from(_FLOAT_EDGES) | st.floats(allow_nan=True, allow_infinity=True)
    bits = struct.calcsize(fmt) * 8
    return st.sampled_from(_INT_EDGES[kind]) | st.integers(0, 2 ** bits - 1)


field_mutation = st.sampled_from(sorted(HEADER_FIELDS)).flatmap(
    lambda name: st.tuples(st.just("field"), st.just(name), _field_value(HEADER_FIELDS[name][1])))
byte_mutation = st.one_of(
    st.tuples(st.just("overwrite"), st.floats(0, 1), st.binary(min_size=1, max_size=16)),
    st.tuples(st.just("flip"), st.floats(0, 1), st.integers(0, 7)),
    st.tuples(st.just("insert"), st.floats(0, 1), st.binary(min_size=1, max_size=64)),
    st.tuples(st.just("delete"), st.floats(0, 1), st.integers(1, 64)),
    st.tuples(st.just("cut"), st.floats(0, 1), st.just(None)),
)


def mutate(data, mutations, head_bias=0.0):
    """Apply (kind, where, what) mutations to bytes; ``where`` in 0..1 of the length (squared
    towards the start by ``head_bias`` so that headers, VLRs and chunk tables get hit often)."""
    b = bytearray(data)
    for kind, where, what in mutations:
        if kind == "field":
            off, fmt = HEADER_FIELDS[where]
            if off + struct.calcsize(fmt) <= len(b):
                b[off:off + struct.calcsize(fmt)] = struct.pack(fmt, what)
            continue
        if not b:
            break
        pos = min(int((where ** (1 + head_bias)) * len(b)), len(b) - 1)
        if kind == "overwrite":
            b[pos:pos + len(what)] = what
        elif kind == "flip":
            b[pos] ^= 1 << what
        elif kind == "insert":
            b[pos:pos] = what
        elif kind == "delete":
            del b[pos:pos + what]
        elif kind == "cut":
            del b[pos:]
    return bytes(b)


las_mutations = st.lists(st.one_of(field_mutation, byte_mutation), min_size=1, max_size=4)


# --- LAS / LAZ ------------------------------------------------------------------------------------
def _write_base(path, version, point_format, n=300, seed=0):
    rng = np.random.default_rng(seed)
    extra = {"intensity": rng.integers(0, 4000, n), "return_number": np.ones(n, int),
             "number_of_returns": np.ones(n, int), "classification": rng.integers(1, 7, n),
             "point_source_id": np.full(n, 7)}
    lasio.write_las(path, 462000 + rng.uniform(0, 200, n), 5249500 + rng.uniform(0, 200, n),
                    rng.uniform(380, 420, n), 378000 + np.sort(rng.uniform(0, 5, n)), rng.uniform(-20, 20, n),
                    version=version, point_format=point_format, crs_wkt="EPSG:32632", extra=extra,
                    creation=(2024, 38))
    return open(path, "rb").read()


@pytest.fixture(scope="module")
def base_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz_base")
    return {name: _write_base(str(d / name), version, fmt)
            for name, version, fmt in (("a.las", "1.2", 1), ("b.las", "1.4", 6),
                                       ("c.laz", "1.2", 1), ("d.laz", "1.4", 6))}


def vlr_count_beyond_the_file(data):
    """The hang this fuzz found (fixed in lasio._check_raw_header): a header claiming more VLRs
    than the file can hold, with an (absurd) point-data offset leaving room for them, made laspy
    read millions of empty VLRs."""
    if len(data) < 104 or data[:4] != lasio.LAS_SIGNATURE:
        return False
    header_size, point_offset, n_vlrs = struct.unpack_from("<HII", data, 94)
    return n_vlrs > 10_000 and n_vlrs * 54 <= point_offset - header_size and n_vlrs * 54 > len(data) - header_size


_WORKER = r"""
import sys
sys.path.insert(0, sys.argv[1])
from plugin.core.io import las as lasio
from plugin.core.errors import StripCalError
print("ready", flush=True)
for line in sys.stdin:
    path = line.rstrip("\n")
    try:
        strips = lasio.read_strips([path])
        fields = ("x", "y", "z", "gps_time", "index")
        ok = all(s.n == s.info.point_count and all(getattr(s, f).shape == (s.n,) for f in fields) for s in strips)
        print("ok" if ok else "bad: strips whose arrays do not match the header count", flush=True)
    except StripCalError as exc:
        named = path in str(exc) or "CRS" in str(exc)
        print(("clear " if named else "unnamed ") + type(exc).__name__ + ": " + str(exc)[:200], flush=True)
    except BaseException as exc:
        print("other " + type(exc).__name__ + ": " + repr(exc).replace("\n", " ")[:300], flush=True)
"""


class Worker:
    """A process reading LAS/LAZ files on request; reports aborts (the process ends) and hangs."""

    def __init__(self):
        self.proc = None

    def start(self):
        self.proc = subprocess.Popen([sys.executable, "-c", _WORKER, ROOT], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1,
                                     env=dict(os.environ, PROJ_DATA=os.environ.get("PROJ_DATA", "/usr/share/proj")))
        assert self._line(60.0) == "ready"

    def _line(self, timeout):
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        if not ready:
            return None
        return self.proc.stdout.readline().rstrip("\n")

    def read(self, path, timeout=WORKER_TIMEOUT_S):
        """'ok', 'clear <error>' (a StripCalError naming the file) or what went wrong."""
        if self.proc is None or self.proc.poll() is not None:
            self.start()
        self.proc.stdin.write(path + "\n")
        self.proc.stdin.flush()
        line = self._line(timeout)
        if line is None:
            self.stop()
            return f"hang: no answer within {timeout} s"
        if line == "":
            code = self.proc.wait()
            err = self.proc.stderr.read()[-500:]
            self.proc = None
            return f"abort: the reader process ended with status {code}: {err}"
        return line

    def stop(self):
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait()
            self.proc = None


@pytest.fixture(scope="module")
def worker():
    w = Worker()
    yield w
    w.stop()


@pytest.mark.parametrize("name", ["a.las", "b.las", "c.laz", "d.laz"])
@fuzz_settings(100)
@given(mutations=las_mutations, bias=st.sampled_from([0.0, 2.0, 4.0]))
def test_mutated_las_and_laz_give_strips_or_a_clear_error_without_abort_or_hang(tmp_path, base_files, worker, name,
                                                                                mutations, bias):
    data = mutate(base_files[name], mutations, bias)
    path = str(tmp_path / name)
    with open(path, "wb") as fh:
        fh.write(data)
    answer = worker.read(path)
    assert answer == "ok" or answer.startswith("clear "), answer


def test_vlr_count_beyond_the_file_is_refused_at_once(tmp_path, base_files, worker):
    data = mutate(base_files["c.laz"], [("insert", 0.25, b"\0\0\0")], 2.0)     # the fuzz's find
    assert vlr_count_beyond_the_file(data)
    path = str(tmp_path / "shifted.laz")
    with open(path, "wb") as fh:
        fh.write(data)
    answer = worker.read(path, timeout=1.5)
    assert answer.startswith("clear LasError") and "VLR" in answer, answer


# --- trajectories ---------------------------------------------------------------------------------
def _base_trajectory(n=60):
    t = 378000.0 + np.arange(n) * 0.005
    lat = np.radians(47.4) + 60.0 * (t - t[0]) / 6.371e6
    z = np.zeros(n)
    return Trajectory(time=t, lat=lat, lon=z + np.radians(8.5), h=z + 950.0, roll=z + 0.01, pitch=z - 0.02,
                      heading=z + 0.1, vel_ned=np.column_stack([z + 60.0, z, z]), source="base")


@pytest.fixture(scope="module")
def base_sbet(tmp_path_factory):
    p = str(tmp_path_factory.mktemp("fuzz_sbet") / "base.out")
    write_sbet(p, _base_trajectory())
    return open(p, "rb").read()


_SPECIAL = (math.nan, math.inf, -math.inf, 0.0, -1.0, 1e308, -1e308, 5e-324, 604800.0, 1e9, 90.0, 360.0, 7.0)
record_edit = st.tuples(st.integers(0, 59), st.integers(0, len(SBET_FIELDS) - 1),
                        st.sampled_from(_SPECIAL) | st.floats(allow_nan=True, allow_infinity=True))


def check_trajectory(tr):
    """A trajectory that passed validation interpolates and reports its coverage cleanly."""
    t0, t1 = tr.time_range()
    t = np.linspace(t0, t1, 7)
    s = tr.interpolate(t)
    assert s.valid.all()
    assert np.isfinite(s.pos_ecef).all() and np.isfinite(s.heading).all()
    try:
        inside, rep = tr.coverage(np.r_[t, t1 + 10.0], 1.0)
    except TrajectoryError:
        return
    assert rep["after"] == 1 and inside.sum() == rep["inside"]


@fuzz_settings(200)
@given(edits=st.lists(record_edit, max_size=4), mutations=st.lists(byte_mutation, max_size=2))
def test_mutated_sbet_gives_a_trajectory_or_a_clear_error(tmp_path, base_sbet, edits, mutations):
    path = str(tmp_path / "m.out")
    rec = np.frombuffer(base_sbet, dtype="<f8").reshape(-1, 17).copy()
    for r, f, v in edits:
        rec[r, f] = v
    with open(path, "wb") as fh:
        fh.write(mutate(rec.tobytes(), mutations))
    try:
        tr = read_trajectory(path)
    except TrajectoryError as exc:
        assert path in str(exc), exc
        return
    check_trajectory(tr)
    assert read_sbet(path).n == tr.n


_NUM = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                 st.sampled_from(["0", "-0", "1e308", "1e-320", "nan", "inf", "-inf", "47.4", "8.5", "378000.5",
                                  "1,5", "0x10", "1_000"]),
                 st.integers(-10 ** 6, 10 ** 6).map(str))
_WORD = st.sampled_from(["time", "lat", "lon", "h", "roll", "pitch", "heading", "x", "y", "vel_n", "Time", "",
                         "#", "//", "%", "abc", "\u00e9t\u00e9", "\x00", "\t", ";", ","]) | st.text(max_size=6)
_LINE = st.tuples(st.lists(_NUM | _WORD, max_size=9), st.sampled_from([" ", ",", ";", "\t", "  ", ", "]))
ascii_text = st.lists(_LINE, max_size=12).map(lambda ls: "\n".join(d.join(cells) for cells, d in ls))


def _good_lines(n):
    t = 378000.0 + np.arange(n) * 0.01
    return [f"{a:.3f} {47.4 + 1e-6 * k:.9f} 8.5 950.0 0.5 -1.0 {10 + 0.01 * k:.4f}" for k, a in enumerate(t)]


ascii_options = st.fixed_dictionaries({}, optional={
    "columns": st.dictionaries(st.sampled_from(["time", "lat", "lon", "h", "roll", "pitch", "heading", "x", "y",
                                                "vel_n", "vel_e", "vel_d", "speed"]),
                               st.integers(-2, 9) | st.sampled_from(["time", "lat", "LAT", "nope", "3"]), max_size=8),
    "angle_units": st.sampled_from(["deg", "rad", "grad"]),
    "position": st.sampled_from(["geodetic", "projected", "utm"]),
    "crs": st.sampled_from([None, "EPSG:32632", "EPSG:4326", "EPSG:999999", "not a crs", ""]),
    "delimiter": st.sampled_from([None, ",", ";", "\t", " ", "|"]),
    "skip_rows": st.integers(0, 20),
    "heading_is": st.sampled_from(["true", "grid", "magnetic"]),
})


@fuzz_settings(200)
@given(noise=ascii_text, n_good=st.integers(0, 40), where=st.integers(0, 40), opts=ascii_options,
       fmt=st.sampled_from(["auto", "ascii"]), latin1=st.booleans())
def test_fuzzed_ascii_trajectory_gives_a_trajectory_or_a_clear_error(tmp_path, noise, n_good, where, opts, fmt,
                                                                     latin1):
    path = str(tmp_path / "t.txt")
    lines = _good_lines(n_good)
    lines[min(where, len(lines)):min(where, len(lines))] = noise.split("\n") if noise else []
    text = "\n".join(lines)
    with open(path, "wb") as fh:
        fh.write(text.encode("latin-1", "replace") if latin1 else text.encode("utf-8", "surrogatepass"))
    try:
        tr = read_trajectory(path, fmt=fmt, **opts)
    except StripCalError as exc:
        assert path in str(exc) or "CRS" in str(exc), exc
        return
    check_trajectory(tr)


# --- configuration --------------------------------------------------------------------------------
def _leaf_paths(d, prefix=()):
    for k, v in d.items():
        if isinstance(v, dict) and k not in ("estimate", "trajectory_ascii"):
            yield from _leaf_paths(v, prefix + (k,))
        else:
            yield prefix + (k,)


LEAVES = sorted(_leaf_paths(DEFAULTS)) + [("estimate", p) for p in PARAMETERS] + \
    [("trajectory_ascii", k) for k in ASCII_OPTIONS]
_json_leaf = (st.none() | st.booleans() | st.integers(-10 ** 12, 10 ** 12)
              | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=10) | st.sampled_from(["free", "fixed", "auto", "EPSG:32632", "a.las", "", "deg"]))
_json_key = st.sampled_from(["prior", "sigma", "x", "regions", "time"]) | st.text(max_size=8)
json_value = st.recursive(_json_leaf, lambda c: st.lists(c, max_size=4) | st.dictionaries(_json_key, c, max_size=4),
                          max_leaves=10)
plausible = st.one_of(st.sampled_from([0, 1, 2, 3, 1000, 2300, -1, 0.5, 1e-12, 50.5, 361, True, False, None, [],
                                       [0, 0, 0], [1, 2], [0.1, "a", 3], {"prior": 0.0, "sigma": 0.001},
                                       {"sigma": 0.0}, {"prior": None, "sigma": 1}, {"time": 0, "lat": "x"}]
                                      ).map(copy.deepcopy),           # edits must not share (and nest) one object
                      json_value)
config_edit = st.tuples(st.sampled_from(LEAVES), plausible)


def _set(cfg, path, value):
    d = cfg
    for k in path[:-1]:
        if not isinstance(d.get(k), dict):
            d[k] = {}
        d = d[k]
    d[path[-1]] = value


NUMBER = "number"
#: the type every key must have after validation (None where it may be null)
TYPES = {
    "command": str, "strips": list, "split_by_point_source": (bool, "auto"), "trajectory": (str, None),
    "split_by_time_gap_s": (NUMBER, None), "scanner_channel": (int, None), "vertical_crs": (str, None),
    "trajectory_format": str, "trajectory_ascii": dict, "time_system": str, "gps_week": (int, None),
    "time_offset_s": NUMBER, "max_gap_s": NUMBER, "crs": (str, None), "lever_arm": list, "mounting_deg": list,
    "boresight_deg": list, "range_bias_m": NUMBER, "scan_angle_bias_deg": NUMBER, "range_scale": NUMBER,
    "estimate": dict, "strip_offsets": str, "strip_offsets_free": bool,
    "sigmas.position_vertical_m": (NUMBER, None), "sigmas.heading_deg": (NUMBER, None),
    "planes.source": str, "planes.regions": (str, None), "planes.height_range": (list, None),
    "planes.control": (str, None), "planes.control_mode": str, "planes.max_sigma_m": NUMBER,
    "planes.min_points": int, "planes.min_extent_m": NUMBER, "planes.max_points_per_plane_strip": int,
    "planes.thin_cell_m": NUMBER, "planes.max_adjustment_points": int,
    "adjustment.max_iterations": int, "adjustment.tolerance": NUMBER, "adjustment.snooping": bool,
    "adjustment.alpha": NUMBER, "adjustment.max_rejection_rounds": int, "qc.cell_size_m": NUMBER,
    "output.laz": (bool, None), "output.chunk_size": int, "output.apply_strip_offsets": bool,
    "output.correction_method": str, "output.correction_kernel": str, "output.workers": int,
    "output.scheduler": (str, None),
    "trajectory_model.knot_spacing_s": (NUMBER, None),
    "trajectory_model.min_planes_per_interval": int, "trajectory_model.max_parameters": int,
    "trajectory_model.drift_time_s": NUMBER, "trajectory_model.wander_time_s": NUMBER,
    "trajectory_model.position_offset_share": NUMBER, "trajectory_model.attitude_offset_share": NUMBER,
    "trajectory_model.attitude_frame": str,
    "adjustment.variance_components": bool,
    "calibration": (str, None), "out": (str, None), "overwrite": bool, "preset": str, "seed": int,
    "precision.inputs": list, "precision.targets": str, "precision.polygons": (str, None),
    "precision.range_spec_m": (NUMBER, None), "precision.angle_spec_deg": (NUMBER, None),
    "precision.operating_range_m": (NUMBER, None), "precision.outlier_alpha": NUMBER, "precision.min_samples": int,
    "precision.cluster_range_m": (NUMBER, None), "precision.cluster_angle_deg": (NUMBER, None),
    "precision.setup": (str, None),
    "sim_trajectory_errors": str, "sim_control_planes": (int, None), "sim_control_survey": str,
}


def _type_ok(v, want):
    wants = want if isinstance(want, tuple) else (want,)
    for w in wants:
        if w is None and v is None:
            return True
        if w is NUMBER and isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            return True
        if w is int and isinstance(v, int) and not isinstance(v, bool):
            return True
        if w in (str, bool, list, dict) and isinstance(v, w):
            return True
        if isinstance(w, str) and w is not NUMBER and v == w:     # a literal value
            return True
    return False


def check_config(cfg):
    """What a validated set-up promises: every key of the expected type, finite JSON, a fixed point."""
    for path in _leaf_paths(DEFAULTS):
        key = ".".join(path)
        v = cfg
        for k in path:
            v = v[k]
        want = TYPES.get(key, NUMBER if key.startswith("sigmas.") else None)
        assert want is not None, f"no expected type for {key}"
        assert _type_ok(v, want), f"{key} = {v!r} passed validation"
    assert all(isinstance(s, str) for s in cfg["strips"])
    for name, mode in cfg["estimate"].items():
        assert name in PARAMETERS and (mode in ("free", "fixed") or set(mode) == {"prior", "sigma"}), (name, mode)
    assert set(cfg["trajectory_ascii"]) <= set(ASCII_OPTIONS)
    json.dumps(cfg, allow_nan=False)
    assert load_config(cfg) == cfg


@fuzz_settings(400)
@given(edits=st.lists(config_edit, max_size=5), extra=st.dictionaries(st.text(max_size=10), json_value, max_size=2),
       through_file=st.booleans())
def test_fuzzed_config_is_valid_or_names_the_key(tmp_path, edits, extra, through_file):
    path = str(tmp_path / "setup.json")
    cfg = {"strips": ["a.las"], "trajectory": "t.out"}
    for p, v in edits:
        _set(cfg, p, v)
    cfg.update(extra)
    try:
        if through_file:
            with open(path, "w", encoding="utf-8") as fh:
                json.dump(cfg, fh)
            out = load_config(path)
        else:
            out = load_config(cfg)
    except ConfigError as exc:
        assert str(exc).startswith(f"config key '{exc.key}'")
        assert exc.key == "config" or exc.key.split(".")[0] in DEFAULTS or exc.key in extra, exc
        return
    check_config(out)


@fuzz_settings(200)
@given(overrides=st.dictionaries(st.sampled_from(sorted(DEFAULTS)), plausible, max_size=3))
def test_fuzzed_command_line_overrides(tmp_path, overrides):
    """Options arrive as keyword overrides on top of a file: the same promises."""
    path = str(tmp_path / "setup.json")
    with open(path, "w", encoding="utf-8") as fh:
        json.dump({"strips": ["a.las"], "trajectory": "t.out", "out": "res"}, fh)
    try:
        out = load_config(path, **overrides)
    except ConfigError as exc:
        assert exc.key.split(".")[0] in set(DEFAULTS) | {"config"}, exc
        return
    check_config(out)
    if overrides.get("strips") is None:        # the file's own relative paths: from its folder
        assert out["strips"] == [str(tmp_path / "a.las")]
    else:                                      # options: as given (from the working folder)
        assert out["strips"] == overrides["strips"]
