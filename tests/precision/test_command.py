"""The precision command: precision.json as issue 19 states it, the PDF, the set-up fragment, the
seed's own Table 1, and LAS static scans reconstructed with their trajectory (and polygons)."""

import json
import os
import shutil
import subprocess

import numpy as np
import pytest

from plugin.cli import main
from tests.conftest import ROOT
from tests.precision.conftest import SEED_TABLE

TARGET_KEYS = ("id", "n", "range_min_m", "range_max_m", "range_mean_m", "range_std_m", "angle_min_deg",
               "angle_max_deg", "angle_mean_deg", "angle_std_deg", "outliers")


def _run(capsys, *argv):
    code = main(["precision", "--quiet", *argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def _doc(out_dir):
    with open(os.path.join(out_dir, "precision.json"), encoding="utf-8") as fh:
        return json.load(fh)


def _pdf_text(path):
    if not shutil.which("pdftotext"):
        return None
    return subprocess.run(["pdftotext", "-layout", str(path), "-"], capture_output=True, text=True).stdout


def _render(pdf, name):
    """STRIPCAL_REPORT_PAGES=DIR renders the pages for a visual check (pdftoppm -png -r 60)."""
    pages = os.environ.get("STRIPCAL_REPORT_PAGES")
    if pages and shutil.which("pdftoppm"):
        os.makedirs(pages, exist_ok=True)
        subprocess.run(["pdftoppm", "-png", "-r", "60", str(pdf), os.path.join(pages, name)], check=True)


def test_json_contract_report_and_fragment(static_scan, tmp_path, capsys):
    out = tmp_path / "lab"
    code, text, err = _run(capsys, "--input", static_scan.observations, "--out", str(out))
    assert code == 0, err
    doc = _doc(out)
    truth = static_scan.truth_data
    assert len(doc["targets"]) == 9
    for t, tt in zip(doc["targets"], truth["targets"]):
        assert tuple(t)[:len(TARGET_KEYS)] == TARGET_KEYS          # the keys, in its order, first
        assert t["id"] == tt["id"] and isinstance(t["id"], int)      # ids as the target column gives them
        assert t["n"] == 1355 and t["outliers"] == tt["outliers"]
        assert t["range_min_m"] <= t["range_mean_m"] <= t["range_max_m"]
        assert t["angle_min_deg"] <= t["angle_mean_deg"] <= t["angle_max_deg"]
        assert t["range_std_m"] == pytest.approx(tt["range_std_m"], rel=0.05)
        assert t["angle_std_deg"] == pytest.approx(tt["angle_std_deg"], rel=0.05)
    assert doc["mean_range_std_m"] == pytest.approx(np.mean([t["range_std_m"] for t in doc["targets"]]))
    assert doc["mean_angle_std_deg"] == pytest.approx(np.mean([t["angle_std_deg"] for t in doc["targets"]]))
    with open(out / "precision_setup.json", encoding="utf-8") as fh:
        frag = json.load(fh)
    assert frag == doc["setup_fragment"]
    assert frag["sigmas"]["range_m"] == pytest.approx(doc["mean_range_std_m"], rel=1e-3)
    assert "mean STD_R 0.18" in text and "outside the specification" in text
    pdf = out / "precision_report.pdf"
    pdf_text = _pdf_text(pdf)
    if pdf_text is not None:
        for words in ("Table 1. Range results", "Table 2. Scan angle results", "Figure 8.", "Figure 9.",
                      "against range", "Set-up fragment", "page 6 of 6"):
            assert words in pdf_text, words
    _render(pdf, "static")
    # a second run into the same folder is refused before any work
    code, _, err = _run(capsys, "--input", static_scan.observations, "--out", str(out))
    assert code == 2 and "precision.json" in err and "--overwrite" in err


def test_the_seeds_own_table_1_reproduces_its_means(tmp_path, capsys):
    out = tmp_path / "seed"
    code, text, err = _run(capsys, "--input", SEED_TABLE, "--out", str(out))
    assert code == 0, err
    doc = _doc(out)
    assert [t["id"] for t in doc["targets"]] == list(range(1, 10))
    assert round(doc["mean_range_std_m"], 3) == 0.187             # the seed: "The mean of STDR is 0.187 m"
    assert round(doc["mean_angle_std_deg"], 5) == 0.00067         # "The mean of STDA is 0.00067°"
    assert doc["targets"][8]["range_max_m"] == 231.319 and doc["targets"][8]["angle_mean_deg"] == -3.099
    c = doc["conclusion"]
    assert c["model_range_bias"] is True                          # outside 2.5 cm: range bias in the model
    assert c["neglect_scan_angle_noise"] is True                  # "scan angle errors ... can be omitted"
    assert doc["trend_range"]["significant"] and doc["trend_range"]["rests_on_target"] == 9
    assert doc["setup_fragment"] == {"sigmas": {"range_m": 0.187, "scan_angle_deg": 0.0006689}}
    pdf_text = _pdf_text(out / "precision_report.pdf")
    if pdf_text is not None:
        assert "0.1870" in pdf_text and "a table of per-target results" in pdf_text
    _render(out / "precision_report.pdf", "seed_table")


def test_las_static_scan_reconstructed_with_its_trajectory(static_scan, tmp_path, capsys):
    """The same samples as LAS points (1 mm, UTM) with the static SBET: range and scan angle
    reconstructed as calibrate does, targets by clustering."""
    out = tmp_path / "las"
    code, _, err = _run(capsys, "--config", static_scan.config_las, "--out", str(out))
    assert code == 0, err
    doc = _doc(out)
    truth = static_scan.truth_data["targets"]
    assert doc["targets_from"] == "cluster" and len(doc["targets"]) == 9
    for t, tt in zip(doc["targets"], truth):
        floor_a = t["angle_resolution_std_deg"]
        assert 0 < floor_a < 0.2 * tt["angle_std_deg"]               # 1 mm at 150-230 m: 0.00007-0.0001 deg
        want_a = np.hypot(tt["angle_std_deg"], floor_a)
        assert t["range_std_m"] == pytest.approx(tt["range_std_m"], rel=0.05)
        assert t["angle_std_deg"] == pytest.approx(want_a, rel=0.05)
        assert t["outliers"] == tt["outliers"]
        assert t["range_mean_m"] == pytest.approx(tt["range_m"], abs=0.03)
        assert t["angle_mean_deg"] == pytest.approx(tt["angle_deg"], abs=0.0002)


def test_las_without_trajectory_and_polygons_for_csv_are_refused(static_scan, tmp_path, capsys):
    code, _, err = _run(capsys, "--input", static_scan.las, "--out", str(tmp_path / "a"))
    assert code == 2 and "--trajectory" in err and "Traceback" not in err
    code, _, err = _run(capsys, "--input", static_scan.observations, "--targets", "polygons", "--polygons",
                        static_scan.truth, "--out", str(tmp_path / "b"))
    assert code == 2 and "no coordinates" in err
    assert not os.path.exists(tmp_path / "a") or not os.listdir(tmp_path / "a")


def test_polygons_drawn_around_the_targets(static_scan, tmp_path, capsys):
    """One polygon per target (a GeoPackage with a name field, as drawn in QGIS): the points inside
    are the target, named as the polygon."""
    import laspy
    from osgeo import ogr, osr

    las = laspy.read(static_scan.las)
    truth = static_scan.truth_data["targets"]
    (tmp_path / "in").mkdir()
    gpkg = str(tmp_path / "in" / "targets.gpkg")
    srs = osr.SpatialReference()
    srs.ImportFromEPSG(32632)
    ds = ogr.GetDriverByName("GPKG").CreateDataSource(gpkg)
    lyr = ds.CreateLayer("targets", srs, ogr.wkbPolygon)
    lyr.CreateField(ogr.FieldDefn("name", ogr.OFTString))
    start = 0
    names = []
    for k, t in enumerate(truth):
        sl = slice(start, start + t["n"])
        start += t["n"]
        # targets 2 and 6 lie 1.05 m apart in range (5.6 sigma) and 0.56 m across: their points touch
        # on the map, so no polygon drawn there separates them (the clustering in range and scan angle
        # does); they get none, and their points belong to no target
        if t["id"] in (2, 6):
            continue
        xy = np.column_stack([las.x[sl], las.y[sl]])
        inlier = np.ones(t["n"], bool)
        inlier[np.asarray(t["outlier_rows"]) - sl.start] = False
        centre = np.median(xy[inlier], axis=0)
        along = np.linalg.svd(xy[inlier] - centre, full_matrices=False)[2][0]    # the beam: the range noise
        across = np.array([-along[1], along[0]])
        ring = ogr.Geometry(ogr.wkbLinearRing)
        for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1), (-1, -1)):
            corner = centre + 5.0 * t["range_sigma_m"] * a * along + 1.0 * b * across
            ring.AddPoint_2D(float(corner[0]), float(corner[1]))
        poly = ogr.Geometry(ogr.wkbPolygon)
        poly.AddGeometry(ring)
        f = ogr.Feature(lyr.GetLayerDefn())
        f.SetField("name", f"T{t['id']}")
        f.SetGeometry(poly)
        lyr.CreateFeature(f)
        names.append(f"T{t['id']}")
    ds = None
    out = tmp_path / "poly"
    code, _, err = _run(capsys, "--config", static_scan.config_las, "--targets", "polygons", "--polygons", gpkg,
                        "--out", str(out))
    assert code == 0, err
    doc = _doc(out)
    assert [t["id"] for t in doc["targets"]] == names
    want = {f"T{t['id']}": t for t in truth}
    for t in doc["targets"]:
        assert t["range_std_m"] == pytest.approx(want[t["id"]]["range_std_m"], rel=0.05)
        # a rectangle of +-5 sigma along the beam and 2 m across holds the target's points and its
        # scan-angle glitches (< 0.81 m across) but not its range outliers (1.5 to 30 m along) nor the
        # points of the target on the same beam 1.7 m further (targets 1 and 5, 4 and 8)
        assert t["n"] == want[t["id"]]["n"] - want[t["id"]]["range_outliers"]
    assert doc["n_unassigned"] > 2 * 1355


@pytest.mark.parametrize("name, words", [
    ("autzen_trim.las", "from every position of the trajectory"),   # a real strip, far from this static scan
    ("epsg_4326.las", "point format 0 has no GPS time"),
    ("garbage_nVariableLength.las", "corrupt header"),
])
def test_real_las_files_that_are_no_static_scan_are_refused_in_words(static_scan, tmp_path, capsys, name, words):
    path = os.path.join(ROOT, "..", "shared", "realdata", "las-corpus", "las", name)      # beside the clone
    if not os.path.isfile(path):
        pytest.skip("the LAS corpus is not on this machine")
    code, _, err = _run(capsys, "--input", path, "--trajectory", static_scan.trajectory, "--mounting", "0", "90", "0",
                        "--out", str(tmp_path / "out"))
    assert code == 2 and words in err and name in err and "Traceback" not in err
    assert not (tmp_path / "out").exists() or not [f for f in os.listdir(tmp_path / "out") if not f.startswith(".")]
