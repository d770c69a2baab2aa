"""The set-up schema: defaults, validation that names the key, JSON round trip."""

import json

import pytest

from plugin.core.config import DEFAULTS, load_config, save_config
from plugin.core.errors import ConfigError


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
