"""The Processing provider: registration, parameter definitions, parameters -> config, and
every algorithm through processing.run on the simulator's small flight."""

import json
import os

import numpy as np
import pytest
from osgeo import ogr, osr
from qgis.core import (
    QgsApplication,
    QgsFeature,
    QgsGeometry,
    QgsPointXY,
    QgsProcessingContext,
    QgsProcessingException,
    QgsProcessingFeedback,
    QgsProject,
    QgsVectorLayer,
)

from plugin.core import options
from plugin.core.config import PARAMETERS, load_config, save_config
from plugin.core.options import OPTIONS, for_command, get
from plugin.core.schema import Boolean, Choice, Integer, Number, Vector
from plugin.core.errors import Cancelled

pytestmark = pytest.mark.qgis


@pytest.fixture(scope="module")
def provider(qgis_processing):
    from plugin.processing_provider.provider import StripCalProvider

    registry = QgsApplication.processingRegistry()
    added = registry.providerById("stripcal") is None
    if added:
        assert registry.addProvider(StripCalProvider())
    yield registry.providerById("stripcal")
    if added:
        registry.removeProvider("stripcal")


def create(alg_id):
    return QgsApplication.processingRegistry().createAlgorithmById(alg_id)


def run(alg_id, params):
    from qgis import processing

    return processing.run(alg_id, params, feedback=QgsProcessingFeedback())


def test_provider_registers_five_algorithms_with_their_parameters(provider):
    assert provider.name() == "StripCal"
    algs = {a.id(): a for a in provider.algorithms()}
    assert sorted(algs) == ["stripcal:apply", "stripcal:calibrate", "stripcal:planes", "stripcal:precision",
                            "stripcal:qc"]
    assert {a.displayName() for a in algs.values()} == {"Calibrate strips", "Apply calibration", "Overlap QC",
                                                        "Detect tie planes", "Range and scan-angle precision"}
    for alg in algs.values():
        if alg.id() == "stripcal:precision":        # no strips: observations (tests/gui/test_precision_gui.py)
            continue
        names = {p.name() for p in alg.parameterDefinitions()}
        assert {"CONFIG", "STRIPS", "OUTPUT", "OVERWRITE"} <= names
        assert "OUTPUT" in {o.name() for o in alg.outputDefinitions()}
        assert alg.shortHelpString()
    cal = algs["stripcal:calibrate"]
    names = {p.name() for p in cal.parameterDefinitions()}
    assert {"TRAJECTORY", "LEVER_X", "LEVER_Y", "LEVER_Z", "BORESIGHT_ROLL", "ESTIMATE", "REGIONS",
            "CONTROL", "PLANE_SOURCE", "SIGMA_RANGE"} <= names
    assert cal.parameterDefinition("ESTIMATE").options() == list(PARAMETERS)
    assert cal.parameterDefinition("ESTIMATE").allowMultiple()
    assert {"CALIBRATION", "REPORT", "PLANES", "CORRECTED", "SIGMA0", "BORESIGHT_ROLL_DEG",
            "RANGE_BIAS_M"} <= {o.name() for o in cal.outputDefinitions()}
    assert "CALIBRATION" in {p.name() for p in algs["stripcal:apply"].parameterDefinitions()}
    assert "CELL_SIZE" in {p.name() for p in algs["stripcal:qc"].parameterDefinitions()}
    assert "TRAJECTORY" not in {p.name() for p in algs["stripcal:qc"].parameterDefinitions()}


def test_feedback_progress_forwards_fraction_text_and_cancel():
    from plugin.processing_provider.algorithms import FeedbackProgress

    texts = []

    class Feedback(QgsProcessingFeedback):
        def setProgressText(self, text):  # noqa: N802
            texts.append(text)

    feedback = Feedback()
    progress = FeedbackProgress(feedback).sub(0.0, 0.5)
    progress.update(0.5, "reading strips")
    progress.update(0.8, "reading strips")
    assert feedback.progress() == pytest.approx(40.0) and texts == ["reading strips"]
    feedback.cancel()
    with pytest.raises(Cancelled):
        progress.check()


def touch(path):
    with open(path, "wb") as fh:
        fh.write(b"x")
    return str(path)


def test_parameters_override_the_setup_file(provider, tmp_path):
    setup = {"strips": [touch(tmp_path / "a.las"), touch(tmp_path / "b.las")],
             "trajectory": touch(tmp_path / "t.out"), "lever_arm": [1.0, 2.0, 3.0],
             "estimate": {"scan_angle_bias": {"prior": 0.0, "sigma": 0.001}},
             "sigmas": {"position_m": 0.04}, "gps_week": 2300}
    path = str(tmp_path / "setup.json")
    save_config(setup, path)
    alg = create("stripcal:calibrate")
    ctx, fb = QgsProcessingContext(), QgsProcessingFeedback()
    params = {"CONFIG": path, "LEVER_Y": -0.5, "ESTIMATE": [0, 1, 3, 4], "SIGMA_RANGE": 0.01,
              "OUTPUT": str(tmp_path / "out")}
    cfg = alg.build_config(params, ctx, fb)
    assert cfg["command"] == "calibrate" and cfg["strips"] == setup["strips"]
    assert cfg["lever_arm"] == [1.0, -0.5, 3.0]
    assert cfg["sigmas"]["range_m"] == 0.01 and cfg["sigmas"]["position_m"] == 0.04
    assert cfg["gps_week"] == 2300 and cfg["out"] == str(tmp_path / "out")
    expected = {n: "fixed" for n in PARAMETERS}
    expected.update({"boresight_roll": "free", "boresight_pitch": "free", "range_bias": "free",
                     "scan_angle_bias": {"prior": 0.0, "sigma": 0.001}})
    assert cfg["estimate"] == expected
    assert cfg["output"]["correction_method"] == "fast"
    cfg = alg.build_config(dict(params, CORRECTION_METHOD=1, LAZ=2), ctx, fb)
    assert cfg["output"]["correction_method"] == "exact" and cfg["output"]["laz"] is True
    # nothing given: the set-up (or the defaults) throughout
    cfg = alg.build_config({"CONFIG": path, "OUTPUT": str(tmp_path / "out")}, ctx, fb)
    assert cfg == load_config(path, out=str(tmp_path / "out"))
    with pytest.raises(QgsProcessingException, match="STRIPS"):
        alg.build_config({"OUTPUT": str(tmp_path / "o")}, ctx, fb)
    with pytest.raises(QgsProcessingException, match="BORESIGHT_HEADING") as err:  # the parameter named
        alg.build_config({"CONFIG": path, "BORESIGHT_HEADING": 9.0, "OUTPUT": str(tmp_path / "o")}, ctx, fb)
    assert "config key" not in str(err.value) and "--" not in str(err.value)


def test_a_regions_layer_is_written_in_the_strips_crs(provider, tmp_path):
    layer = QgsVectorLayer("Polygon?crs=EPSG:4326", "regions", "memory")
    f = QgsFeature()
    ring = [QgsPointXY(9.0, 51.0), QgsPointXY(9.001, 51.0), QgsPointXY(9.001, 51.001), QgsPointXY(9.0, 51.0)]
    f.setGeometry(QgsGeometry.fromPolygonXY([ring]))
    layer.dataProvider().addFeatures([f])
    QgsProject.instance().addMapLayer(layer)
    try:
        alg = create("stripcal:planes")
        ctx = QgsProcessingContext()
        ctx.setProject(QgsProject.instance())
        cfg = alg.build_config({"STRIPS": [touch(tmp_path / "a.las")], "CRS": "EPSG:25832",
                                "REGIONS": layer.id(), "OUTPUT": str(tmp_path / "out")}, ctx,
                               QgsProcessingFeedback())
    finally:
        QgsProject.instance().removeMapLayer(layer.id())
    assert cfg["planes"]["source"] == "both" and cfg["crs"] == "EPSG:25832"
    ds = ogr.Open(cfg["planes"]["regions"])
    lyr = ds.GetLayer(0)
    assert lyr.GetFeatureCount() == 1 and lyr.GetSpatialRef().GetAuthorityCode(None) == "25832"
    src, dst = osr.SpatialReference(), osr.SpatialReference()
    src.ImportFromEPSG(4326)
    dst.ImportFromEPSG(25832)
    for s in (src, dst):
        s.SetAxisMappingStrategy(osr.OAMS_TRADITIONAL_GIS_ORDER)
    ct = osr.CoordinateTransformation(src, dst)
    corners = [ct.TransformPoint(p.x(), p.y())[:2] for p in ring]
    x0, x1, y0, y1 = lyr.GetExtent()
    assert x0 == pytest.approx(min(c[0] for c in corners), abs=1e-3)
    assert x1 == pytest.approx(max(c[0] for c in corners), abs=1e-3)
    assert y0 == pytest.approx(min(c[1] for c in corners), abs=1e-3)
    assert y1 == pytest.approx(max(c[1] for c in corners), abs=1e-3)


def test_a_bad_strip_raises_a_processing_exception_naming_it(provider, tmp_path):
    bad = tmp_path / "in" / "broken.las"
    bad.parent.mkdir()
    bad.write_bytes(b"not a point cloud at all")
    with pytest.raises(QgsProcessingException) as err:
        run("stripcal:qc", {"STRIPS": [str(bad)], "OUTPUT": str(tmp_path / "qc")})
    assert "broken.las" in str(err.value) and "LAS" in str(err.value)
    assert not (tmp_path / "qc").exists()


# -- end to end on the simulator's small flight -------------------------------------------
@pytest.fixture(scope="module")
def calibrated(provider, sim_small, tmp_path_factory):
    """Calibrate from a set-up file that keeps the per-strip trajectory offsets out of the
    corrected strips, so that Apply (which has no offsets for other strips) must match them."""
    folder = tmp_path_factory.mktemp("proc")
    setup = load_config(sim_small.config)
    setup["output"]["apply_strip_offsets"] = False
    save_config(setup, str(folder / "setup.json"))
    res = run("stripcal:calibrate", {"CONFIG": str(folder / "setup.json"), "OUTPUT": str(folder / "calibration")})
    return res, folder / "calibration"


def read_xyz(path):
    import laspy

    las = laspy.read(path)
    return np.column_stack([las.x, las.y, las.z]), las


@pytest.mark.slow
def test_calibrate_through_processing_run(calibrated, sim_small):
    res, out = calibrated
    with open(res["CALIBRATION"], encoding="utf-8") as fh:
        cal = json.load(fh)
    assert res["OUTPUT"] == str(out) and os.path.isfile(res["REPORT"])
    assert res["SIGMA0"] == cal["sigma0"] and res["N_PLANES"] == cal["n_planes"]
    assert res["CONVERGED"] == cal["converged"]
    assert res["BORESIGHT_ROLL_DEG"] == cal["parameters"]["boresight_roll_effective_deg"]["value"]
    assert res["RANGE_BIAS_M"] == cal["parameters"]["range_bias_m"]["value"]
    assert sorted(map(os.path.basename, res["CORRECTED"])) == sorted(map(os.path.basename, sim_small.strips))
    planes = QgsVectorLayer(res["PLANES"], "planes", "ogr")
    assert planes.isValid() and planes.featureCount() == res["N_PLANES"]
    assert res["QC_RASTERS"] and all(os.path.isfile(p) for p in res["QC_RASTERS"])
    assert len(json.loads(res["QC_STATISTICS"])) * 2 == len(res["QC_RASTERS"])


@pytest.mark.slow
def test_apply_through_processing_run_reproduces_the_corrected_strips(calibrated, sim_small, tmp_path):
    res, _out = calibrated
    applied = run("stripcal:apply", {"CONFIG": sim_small.config, "CALIBRATION": res["CALIBRATION"],
                                     "OUTPUT": str(tmp_path / "applied")})
    assert len(applied["CORRECTED"]) == len(sim_small.strips)
    by_name = {os.path.basename(p): p for p in res["CORRECTED"]}
    for path in applied["CORRECTED"]:
        xyz, las = read_xyz(path)
        ref, ref_las = read_xyz(by_name[os.path.basename(path)])
        np.testing.assert_array_equal(xyz, ref)
        np.testing.assert_array_equal(las.gps_time, ref_las.gps_time)


@pytest.mark.slow
def test_qc_through_processing_run_matches_the_before_statistics(calibrated, sim_small, tmp_path):
    res, _out = calibrated
    qc = run("stripcal:qc", {"STRIPS": sim_small.strips, "OUTPUT": str(tmp_path / "qc"), "CELL_SIZE": 2.0})
    stats = json.loads(qc["QC_STATISTICS"])
    assert stats and len(qc["QC_RASTERS"]) == len(stats) and all(os.path.isfile(p) for p in qc["QC_RASTERS"])
    before = {tuple(s["pair"]): s["stats_before"] for s in json.loads(res["QC_STATISTICS"])}
    for s in stats:
        assert s["stats_before"]["rms_m"] == pytest.approx(before[tuple(s["pair"])]["rms_m"], rel=1e-9)


@pytest.mark.slow
def test_planes_through_processing_run(provider, sim_small, tmp_path):
    res = run("stripcal:planes", {"CONFIG": sim_small.config, "OUTPUT": str(tmp_path / "planes")})
    layer = QgsVectorLayer(res["PLANES"], "planes", "ogr")
    assert layer.isValid() and layer.featureCount() == res["N_PLANES"] > 0
    fields = {f.name() for f in layer.fields()}
    assert {"plane_id", "n_points", "n_strips", "sigma0_m", "slope_deg", "aspect_deg", "source"} <= fields
    assert all(f["n_strips"] >= 2 for f in layer.getFeatures())
    assert res["VERDICT"]


# -- made from the option schema (core/options.py) -------------------------------------
@pytest.fixture
def algorithms(provider):
    return {a.name(): create(a.id()) for a in provider.algorithms()}


def test_each_algorithm_has_exactly_its_commands_options(algorithms):
    for command, alg in algorithms.items():
        names = {p.name() for p in alg.parameterDefinitions()} - {"CONFIG"}
        want = {n for o in for_command(command, "processing") for n in o.processing_names}
        assert names == want, command


def processing_example(o):
    """(parameter values, expected set-up value) of an option other than its default."""
    t = o.type
    names = o.processing_names
    if isinstance(t, Vector):
        values = [float(k + 1) / 10 for k in range(t.n)]
        return dict(zip(names, values)), values
    if o.key == "estimate":
        return {names[0]: [0, 3]}, {n: "free" if n in ("boresight_roll", "range_bias") else "fixed"
                                    for n in options.PARAMETERS}
    if isinstance(t, Boolean) and not t.nullable:
        return {names[0]: not o.default}, not o.default
    if isinstance(t, (Choice, Boolean)):
        i = next(i for i in reversed(range(len(t.values))) if t.values[i] is not o.default and t.values[i] != o.default)
        return {names[0]: i}, t.values[i]
    if isinstance(t, Integer):
        v = (t.lo or 0) + 7 if t.hi is None else min((t.lo or 0) + 7, t.hi)
        return {names[0]: v}, v
    if isinstance(t, Number):
        v = o.default * 0.5 if o.default else 0.5
        return {names[0]: v}, v
    return None


def test_every_processing_parameter_reaches_its_key(algorithms, tmp_path):
    ctx, fb = QgsProcessingContext(), QgsProcessingFeedback()
    strips = [touch(tmp_path / "a.las")]
    base = {"STRIPS": strips, "TRAJECTORY": touch(tmp_path / "t.out"), "CALIBRATION": touch(tmp_path / "c.json"),
            "INPUT": [touch(tmp_path / "lab.csv")], "OUTPUT": str(tmp_path / "out")}
    for command, alg in algorithms.items():
        plain = alg.build_config({k: v for k, v in base.items() if alg.parameterDefinition(k)}, ctx, fb)
        for o in for_command(command, "processing"):
            ex = processing_example(o)
            if ex is None:       # paths, CRS and regions: test_processing.py gives them
                continue
            params, want = ex
            cfg = alg.build_config(dict({k: v for k, v in base.items() if alg.parameterDefinition(k)}, **params),
                                   ctx, fb)
            assert get(cfg, o.key) == want, (command, o.key)
            changed = {p.key for p in OPTIONS if get(cfg, p.key) != get(plain, p.key)}
            assert changed == {o.key}, (command, o.key, changed)


def test_processing_precision_with_polygons_of_a_layer(provider, static_scan, tmp_path):
    """The LAS static scan, targets from a memory layer's polygons (named by its name field)."""
    import laspy
    from qgis.core import QgsField
    from qgis.PyQt.QtCore import QVariant

    las = laspy.read(static_scan.las)
    truth = static_scan.truth_data["targets"]
    layer = QgsVectorLayer("Polygon?crs=EPSG:32632", "targets", "memory")
    layer.dataProvider().addAttributes([QgsField("name", QVariant.String)])
    layer.updateFields()
    start = 0
    for t in truth:
        sl = slice(start, start + t["n"])
        start += t["n"]
        if t["id"] not in (1, 9):
            continue
        cx, cy = float(np.median(las.x[sl])), float(np.median(las.y[sl]))
        f = QgsFeature(layer.fields())
        f.setGeometry(QgsGeometry.fromPolygonXY([[QgsPointXY(cx + dx, cy + dy) for dx, dy in
                                                  ((-0.8, -0.8), (0.8, -0.8), (0.8, 0.8), (-0.8, 0.8))]]))
        f.setAttribute("name", f"pillar {t['id']}")
        layer.dataProvider().addFeature(f)
    QgsProject.instance().addMapLayer(layer)
    try:
        res = run("stripcal:precision", {
            "INPUT": [static_scan.las], "TRAJECTORY": static_scan.trajectory, "MOUNTING_ROLL": 0.0,
            "MOUNTING_PITCH": 90.0, "MOUNTING_HEADING": 0.0, "LEVER_X": 0.12, "LEVER_Y": 0.0, "LEVER_Z": -0.25,
            "TARGETS": 2, "POLYGONS": layer, "OUTPUT": str(tmp_path / "out")})
    finally:
        QgsProject.instance().removeMapLayer(layer.id())
    with open(res["PRECISION"], encoding="utf-8") as fh:
        doc = json.load(fh)
    assert [t["id"] for t in doc["targets"]] == ["pillar 1", "pillar 9"]
    assert doc["targets"][0]["range_std_m"] == pytest.approx(truth[0]["range_std_m"], rel=0.05)
    assert res["MEAN_RANGE_STD_M"] == pytest.approx(doc["mean_range_std_m"])
    assert os.path.isfile(res["REPORT"]) and os.path.isfile(res["SETUP_FRAGMENT"])
    assert "outside the specification" in res["CONCLUSION"]
