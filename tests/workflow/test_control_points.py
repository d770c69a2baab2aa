"""Ground control points (GCPs): one surveyed point on flat ground each, simulated as an
operator's CSV of one row per id, fix the height datum of a calibration as control planes do."""

import json
import shutil
import subprocess

import numpy as np
import pytest

from plugin import cli
from plugin.core.sim.survey import choose_control_planes, survey_points


@pytest.fixture(scope="module")
def gcp_flight(tmp_path_factory):
    """The realistic profile's flight with 4 GCPs, calibrated from its config.json."""
    work = tmp_path_factory.mktemp("gcp")
    sim, out = work / "sim", work / "cal"
    assert cli.main(["simulate", "--quiet", "--preset", "realistic", "--seed", "1001", "--control-planes", "4",
                     "--control-survey", "points", "--out", str(sim)]) == 0
    assert cli.main(["calibrate", "--quiet", "--config", str(sim / "config.json"), "--out", str(out)]) == 0
    return sim, out


def test_the_simulator_surveys_one_point_on_each_flat_face():
    rng = np.random.default_rng(1)
    face = {"polygon_l": [[0, 0, 10], [20, 0, 10], [20, 10, 10], [0, 10, 10]]}
    pts = survey_points(rng, face, 0.01, n=1)
    assert pts.shape == (1, 3) and pts[0] == pytest.approx([10.0, 5.0, 10.0], abs=0.05)
    planes = [{"id": 1, "kind": "terrain", "slope_deg": 2.0, "polygon_l": face["polygon_l"]},
              {"id": 2, "kind": "roof", "slope_deg": 30.0, "polygon_l": [[100, 0, 5], [120, 0, 5], [120, 9, 10]]}]
    seen = [np.repeat([1, 2], 20), np.repeat([1, 2], 20)]
    assert sorted(choose_control_planes(planes, seen, 2)) == [1, 2]
    assert choose_control_planes(planes, seen, 2, flat_only=True) == [1]


def test_control_points_fix_the_height_datum(gcp_flight):
    sim, out = gcp_flight
    rows = (sim / "control.csv").read_text().splitlines()
    assert rows[0] == "id,x,y,z,sigma_m" and len(rows) == 5
    assert len({r.split(",")[0] for r in rows[1:]}) == 4           # one row an id: points, not planes
    doc = json.load(open(out / "calibration.json"))
    truth = json.load(open(sim / "truth.json"))
    control = [p for p in doc["adjustment"]["planes"] if p["control"]]
    assert len(control) == 4 and {p["kind"] for p in control} == {"weighted control"}
    for p in control:
        c = p["control"]
        assert c["point"] is True and c["tilt_deg"] is None and c["tilt_sigmas"] is None
        assert abs(c["offset_sigmas"]) < 4.0 and p["n_strips"] >= 2 and not p["flagged"]
        assert c["offset_sigmas"] == pytest.approx(c["offset_m"] / 0.01)
    # the points, not the trajectory priors, hold the block's height
    up = next(d for d in doc["datum"]["directions"] if d["direction"] == "shift up")
    assert up["fixed_by"] == "control points"
    rb = doc["parameters"]["range_bias_m"]
    assert abs(rb["value"] - truth["true"]["range_bias_m"]) < 3.0 * rb["sigma"] and rb["sigma"] < 0.02
    if shutil.which("pdftotext"):
        text = subprocess.run(["pdftotext", "-layout", str(out / "report.pdf"), "-"], capture_output=True,
                              text=True).stdout
        flat = " ".join(text.split()).lower()
        assert "Control planes and points" in text and "control points fix the height datum" in flat
        names = [r.split(",")[0] for r in rows[1:]]
        assert all(f"{name} " in text for name in names)                # the check's rows, by the survey's ids
