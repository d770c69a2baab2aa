"""The set-up schema: defaults, validation that names the key, JSON round trip."""

import json

import pytest
from hypothesis import given
from hypothesis import strategies as st

from plugin.core.config import DEFAULTS, load_config, save_config
from plugin.core.errors import ConfigError
from tests.conftest import fuzz_settings


def test_defaults_validate():
    cfg = load_config({"strips": ["a.las"]})
    assert cfg["sigmas"]["range_m"] == 0.025
    assert cfg["estimate"]["scan_angle_bias"] == "fixed"


@pytest.mark.parametrize(
    "given, key, words",
    [
        ({"sigma": {}}, "sigma", "did you mean 'sigmas'"),
        ({"sigmas": {"range": 0.02}}, "sigmas.range", "unknown key"),
        ({"lever_arm": [1, 2]}, "lever_arm", "three finite numbers"),
        ({"lever_arm": [100, 0, 0]}, "lever_arm", "metres"),
        ({"boresight_deg": [0, 0, "x"]}, "boresight_deg", "three finite numbers"),
        ({"sigmas": {"attitude_deg": 18.0}}, "sigmas.attitude_deg", "degrees"),
        ({"sigmas": {"range_m": -1}}, "sigmas.range_m", "minimum"),
        ({"estimate": {"boresight_yaw": "free"}}, "estimate.boresight_yaw", "unknown parameter"),
        ({"estimate": {"range_bias": {"prior": 0}}}, "estimate.range_bias", "sigma"),
        ({"planes": {"source": "regions"}}, "planes.regions", "no regions file"),
        ({"time_system": "utc"}, "time_system", "week_seconds"),
        ({"gps_week": "2300"}, "gps_week", "GPS week"),
        ({"strips": "a.las"}, "strips", "list of file paths"),
        ({"output": {"laz": "yes"}}, "output.laz", "true, false or null"),
    ],
)
def test_bad_values_name_the_key(given, key, words):
    with pytest.raises(ConfigError) as info:
        load_config(given)
    assert info.value.key == key
    assert key in str(info.value) and words in str(info.value)


def test_json_file_round_trip_and_relative_paths(tmp_path):
    cfg = load_config({"strips": ["s1.las"], "trajectory": "t.out", "lever_arm": [0.1, 0.2, 0.3],
                       "estimate": {"scan_angle_bias": {"prior": 0.0, "sigma": 0.001}}})
    path = tmp_path / "setup.json"
    save_config(cfg, str(path))
    back = load_config(str(path))
    assert back["lever_arm"] == [0.1, 0.2, 0.3]
    assert back["estimate"]["scan_angle_bias"] == {"prior": 0.0, "sigma": 0.001}
    assert back["strips"] == [str(tmp_path / "s1.las")] and back["trajectory"] == str(tmp_path / "t.out")
    assert set(json.loads(path.read_text())) == set(DEFAULTS)


def test_broken_json_names_the_file(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text("{ not json")
    with pytest.raises(ConfigError, match="bad.json: not valid JSON"):
        load_config(str(p))
    with pytest.raises(ConfigError, match="no such file"):
        load_config(str(tmp_path / "missing.json"))


def test_correction_method_is_fast_or_exact():
    from plugin.core.config import load_config
    from plugin.core.errors import ConfigError

    assert load_config({"command": "apply"})["output"]["correction_method"] == "fast"
    assert load_config({"command": "apply", "output": {"correction_method": "exact"}})["output"][
        "correction_method"] == "exact"
    with pytest.raises(ConfigError, match="output.correction_method.*fast.*exact.*'quick'"):
        load_config({"command": "apply", "output": {"correction_method": "quick"}})


# --- no traceback for any set-up file (issue 17) ---------------------------------------------------
@pytest.mark.parametrize("raw, words", [
    (b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
    (b'{"seed": ' + b"9" * 5000 + b"}", "an integer of thousands of digits"),
    ('{"out": "r\u00e9sultats"}'.encode("latin-1"), "not UTF-8 text (byte 0xe9 at offset 10)"),
    (b"strips = a.las, b.las\n", "not valid JSON"),
    (b"", "not valid JSON"),
    (b'"a string"', "expected a JSON object at the top level, got str"),
    (b'{"max_gap_s": 1e999}', "config key 'max_gap_s': expected a finite number s, got inf"),
    (b'{"seed": NaN}', "config key 'seed': expected an integer 0..4294967295, got nan"),
    (b'{"estimate": ' + b'{"a": ' * 5000 + b"1" + b"}" * 5000 + b"}", "nested too deeply"),
])
def test_a_bad_setup_file_gives_a_clean_error(tmp_path, raw, words):
    path = tmp_path / "setup.json"
    path.write_bytes(raw)
    with pytest.raises(ConfigError) as err:
        load_config(str(path))
    assert words in str(err.value), str(err.value)
    assert err.value.key != "config" or str(path) in str(err.value)


def test_a_folder_or_a_deep_dict_gives_a_clean_error(tmp_path):
    with pytest.raises(ConfigError, match="is a folder"):
        load_config(str(tmp_path))
    deep = {}
    node = deep
    for _ in range(5000):
        node["x"] = {}
        node = node["x"]
    with pytest.raises(ConfigError, match="nested too deeply"):
        load_config({"trajectory_ascii": {"columns": deep}})
    with pytest.raises(ConfigError, match="config key 'gps_week': expected a GPS week number .* got a 5001-digit integer"):
        load_config({"gps_week": 10 ** 5000})


def test_the_cli_reports_a_bad_setup_file_without_a_traceback(tmp_path, capsys):
    from plugin import cli

    path = tmp_path / "setup.json"
    for raw in (b"[" * 100_000, b'{"seed": ' + b"9" * 5000 + b"}", '{"out": "\u00e9"}'.encode("latin-1")):
        path.write_bytes(raw)
        code = cli.main(["calibrate", "--quiet", "--config", str(path)])
        err = capsys.readouterr().err
        assert code == 2 and "Traceback" not in err and str(path) in err, err


@fuzz_settings(150)
@given(base=st.sampled_from([b'{"strips": ["a.las"], "trajectory": "t.out", "sigmas": {"range_m": 0.02}}',
                             b'{"planes": {"source": "regions", "regions": "r.gpkg"}, "lever_arm": [0, 0, 0]}']),
       at=st.integers(0, 120), junk=st.binary(min_size=1, max_size=6), encoding=st.sampled_from(["utf-8", "latin-1"]))
def test_fuzzed_setup_bytes_give_a_setup_or_a_clean_error(tmp_path, base, at, junk, encoding):
    raw = base.decode().encode(encoding)
    raw = raw[:at] + junk + raw[at + len(junk):]
    path = tmp_path / "setup.json"
    path.write_bytes(raw)
    try:
        cfg = load_config(str(path))
    except ConfigError as exc:
        assert str(exc).startswith(f"config key '{exc.key}'")
        return
    assert load_config(cfg) == cfg
    json.dumps(cfg, allow_nan=False)
