"""calibration.json read through its document schema: every bad value refused with the file,
the key and the limit (never a traceback), the format version, and apply writing nothing from
an invalid calibration (issue 17)."""

import copy
import json
import math
import os

import pytest
from hypothesis import given
from hypothesis import strategies as st

from plugin import cli
from plugin.core.config import load_config
from plugin.core.errors import DocumentError, InputError, StripCalError
from plugin.core.geo.sensor import SensorModel
from plugin.core.progress import Progress
from plugin.workflow.calibration_file import (
    DOCUMENT,
    FORMAT_VERSION,
    SENSOR,
    check_document,
    read_calibration,
    sensor_from_json,
    sensor_json,
)
from plugin.workflow.commands import apply
from tests.conftest import fuzz_settings


def document():
    """A calibration.json as calibrate writes the sections a reader checks."""
    apriori = SensorModel.from_degrees(lever_arm=[0.2, 0.0, -0.3])
    est = SensorModel.from_degrees(lever_arm=[0.2, 0.0, -0.3], boresight_deg=[0.05, -0.08, 0.12], range_bias=0.06)
    return {"format_version": FORMAT_VERSION, "sensor_apriori": sensor_json(apriori),
            "sensor_estimated": sensor_json(est), "strip_offsets_m": {"strip_01": [0.01, -0.02, 0.03]},
            "trajectory_corrections": {"strip_01": {"knots_s": [10.0, 20.0], "position_m": [[0, 0, 0.01], [0, 0, 0.02]],
                                                    "attitude_deg": [[0, 0, 0], [0.001, 0, 0]]}},
            "frame": {"lat0_deg": 51.0, "lon0_deg": 9.0, "h0_m": 120.0}, "sigma0": 1.02, "n_planes": 40,
            "n_points": 12000, "converged": True, "parameters": {"anything": "kept as written"}}


def write(path, doc):
    path.write_text(json.dumps(doc))
    return str(path)


def with_value(doc, key, value):
    d = copy.deepcopy(doc)
    *path, last = key.split(".")
    node = d
    for p in path:
        node = node[p]
    if value is DELETE:
        del node[last]
    else:
        node[last] = value
    return d


DELETE = object()


@pytest.mark.parametrize("key, value, words", [
    ("sensor_estimated.range_scale", -1, "-1 is below the minimum -0.01"),
    ("sensor_estimated.boresight_deg", [1e6, 0, 0], "has an angle beyond 360: angles are in degrees"),
    ("sensor_estimated.boresight_deg", [0, 0, 9.0], "beyond 5 deg"),
    ("sensor_estimated.range_bias_m", True, "expected a finite number m, got true"),
    ("sensor_estimated.range_bias_m", "0.06", "expected a finite number m, got '0.06'"),
    ("sensor_estimated.lever_arm_m", [[0.2], [0.0], [-0.3]], "expected three finite numbers"),
    ("sensor_estimated.lever_arm_m", [0.2, 0.0], "expected three finite numbers, got [0.2, 0.0]"),
    ("sensor_estimated.range_bias_m", None, "got null"),
    ("sensor_estimated.range_bias_m", DELETE, "missing"),
    ("sensor_apriori.mounting_deg", [0, 0, math.inf], "expected three finite numbers"),
    ("sensor_apriori", DELETE, "missing"),
    ("sensor_estimated", [], "expected an object"),
    ("strip_offsets_m.strip_01", [0, 0, 5000.0], "beyond 1000 m"),
    ("trajectory_corrections.strip_01.knots_s", [20.0, 10.0], "must increase"),
    ("trajectory_corrections.strip_01.position_m", [[0, 0, 0]], "1 rows for 2 knots"),
    ("frame.lat0_deg", 123.0, "above the maximum 90.0 deg"),
    ("format_version", FORMAT_VERSION + 1, "written by a newer StripCal"),
    ("format_version", "1", "expected an integer >= 1"),
])
def test_a_bad_value_is_refused_with_the_file_the_key_and_the_limit(tmp_path, key, value, words):
    path = write(tmp_path / "calibration.json", with_value(document(), key, value))
    with pytest.raises(DocumentError) as err:
        read_calibration(path)
    assert err.value.path == path and str(err.value).startswith(f"{path}: key '")
    assert err.value.key.startswith(key.split(".")[0]) and words in str(err.value), str(err.value)


def test_unknown_sensor_keys_are_refused_with_did_you_mean(tmp_path):
    doc = document()
    doc["sensor_estimated"]["range_bias"] = doc["sensor_estimated"].pop("range_bias_m")
    with pytest.raises(DocumentError, match=r"sensor_estimated.range_bias'.*did you mean 'range_bias_m'"):
        read_calibration(write(tmp_path / "c.json", doc))


def test_a_good_document_is_read_and_a_file_without_version_is_version_1(tmp_path):
    notes = []
    doc = read_calibration(write(tmp_path / "c.json", document()), notes)
    assert doc["parameters"] == {"anything": "kept as written"} and notes == []
    assert sensor_from_json(doc["sensor_estimated"]).range_bias == pytest.approx(0.06)
    old = document()
    del old["format_version"]
    path = write(tmp_path / "old.json", old)
    read_calibration(path, notes)
    assert notes == [f"{path}: no format_version: read as format version 1 (written before StripCal wrote one)"]


@pytest.mark.parametrize("raw, words", [
    (b"[" * 100_000, "nested too deeply"),
    (b'{"sensor_estimated": ' + b"7" * 5000 + b"}", "an integer of thousands of digits"),
    ('{"note": "\u00e9t\u00e9"}'.encode("latin-1"), "not UTF-8 text (byte 0xe9"),
    (b'{"sensor_estimated": {', "not valid JSON"),
    (b"[1, 2, 3]", "expected a JSON object at the top level"),
])
def test_unreadable_files_give_clean_errors(tmp_path, raw, words):
    path = tmp_path / "calibration.json"
    path.write_bytes(raw)
    with pytest.raises(InputError) as err:
        read_calibration(str(path))
    assert str(path) in str(err.value) and words in str(err.value)
    with pytest.raises(InputError, match="is a folder"):
        read_calibration(str(tmp_path))
    with pytest.raises(InputError, match="no such calibration file"):
        read_calibration(str(tmp_path / "missing.json"))


def test_apply_writes_nothing_from_an_invalid_calibration(sim_small, tmp_path, capsys):
    cal = write(tmp_path / "calibration.json", with_value(document(), "sensor_estimated.range_scale", -1))
    out = tmp_path / "out"
    code = cli.main(["apply", "--quiet", "--calibration", cal, "--strips", *sim_small.strips,
                     "--trajectory", sim_small.trajectory, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert f"{cal}: key 'sensor_estimated.range_scale': -1 is below the minimum -0.01" in err
    assert not out.exists() and os.listdir(tmp_path) == ["calibration.json"]


# --- fuzz ---------------------------------------------------------------------------------------
def _leaves(d, prefix=""):
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and k != "parameters":
            yield from _leaves(v, key + ".")
        else:
            yield key


LEAVES = sorted(_leaves(document()))
_junk = st.sampled_from([None, True, False, 0, 1, -1, 0.5, -0.011, 5.0001, 1e6, -1e6, 1e308, math.inf, math.nan,
                         10 ** 400, "", "1", "x", [], [0], [0, 0], [0, 0, 0], [[0, 0, 0]], [0, 0, 0, 0], [1, "a", 2],
                         [True, 0, 0], {}, {"a": 1}, [20.0, 10.0], [[0, 0, 0], [0, 0, 0]]])
_json = st.recursive(st.none() | st.booleans() | st.integers(-10 ** 6, 10 ** 6) | st.floats() | st.text(max_size=6),
                     lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c, max_size=3),
                     max_leaves=8)
_edit = st.tuples(st.sampled_from(LEAVES), _junk | _json | st.just(DELETE))


def _apply_config(path, sim, out):
    return load_config({"command": "apply", "calibration": path, "strips": list(sim.strips[:1]),
                        "trajectory": sim.trajectory, "out": str(out)})


@fuzz_settings(150)
@pytest.mark.filterwarnings("ignore::hypothesis.errors.HypothesisWarning")
@given(edits=st.lists(_edit, min_size=1, max_size=4),
       garble=st.none() | st.tuples(st.integers(0, 2000), st.binary(max_size=4)))
def test_fuzzed_calibration_is_valid_or_refused_and_apply_writes_nothing(sim_small, tmp_path, edits, garble):
    doc = document()
    for key, value in edits:
        try:
            doc = with_value(doc, key, value if value is DELETE else copy.deepcopy(value))
        except (KeyError, TypeError):     # a parent of the key was already replaced
            pass
    raw = json.dumps(doc).encode()
    if garble is not None:
        at, junk = garble
        raw = raw[:at] + junk + raw[at + len(junk):]
    path = tmp_path / "calibration.json"
    path.write_bytes(raw)
    out = tmp_path / "out"
    try:
        got = read_calibration(str(path))
    except StripCalError as exc:
        assert str(path) in str(exc), exc
        with pytest.raises(StripCalError):
            apply.run(_apply_config(str(path), sim_small, out), Progress())
        assert not out.exists()
        return
    assert check_document(got) == got                        # a fixed point
    for section in ("sensor_apriori", "sensor_estimated"):
        assert SENSOR.check(section, got[section]) == got[section]
        s = sensor_from_json(got[section])
        assert abs(s.range_scale) <= 0.01 and all(abs(a) <= 5.0 + 1e-12 for a in s.boresight * 180 / math.pi)
    json.dumps({k: got[k] for k in DOCUMENT.fields if k in got}, allow_nan=False)
