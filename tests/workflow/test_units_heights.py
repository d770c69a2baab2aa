"""Strips in US survey feet with orthometric (EGM96) heights: the simulator's small flight
converted point by point (x, y to feet; h to H = h - N with EGM96's undulation N from PROJ,
in feet) and labelled with that compound CRS. Calibrating it gives the parameters of the
metre / ellipsoidal original; correcting it gives the original's corrected points; a vertical
datum whose geoid grid is not installed is refused naming the grid and --vertical-crs."""

import os

import laspy
import numpy as np
import pytest
from laspy.vlrs.known import WktCoordinateSystemVlr
from osgeo import osr

from plugin.core.config import load_config
from plugin.core.errors import CrsError
from plugin.core.progress import Progress
from plugin.workflow.commands.calibrate import calibrate_inputs
from plugin.workflow.inputs import load_inputs, time_converter

FTUS = 1200.0 / 3937.0


def feet_crs_wkt():
    """WGS 84 / UTM zone 32N in US survey feet + EGM96 height in US survey feet."""
    h = osr.SpatialReference()
    h.ImportFromEPSG(32632)
    h.SetLinearUnitsAndUpdateParameters("US survey foot", FTUS)
    h.SetAttrValue("PROJCS", "WGS 84 / UTM zone 32N (ftUS)")
    v = osr.SpatialReference()
    v.ImportFromEPSG(5773)
    v.SetTargetLinearUnits("VERT_CS", "US survey foot", FTUS)
    c = osr.SpatialReference()
    c.SetCompoundCS("WGS 84 / UTM zone 32N (ftUS) + EGM96 height (ftUS)", h, v)
    return c.ExportToWkt()


def egm96_undulation(lat_deg, lon_deg):
    """N (m) of EGM96 from PROJ directly (pyproj), independently of StripCal's CrsTransformer."""
    pyproj = pytest.importorskip("pyproj")
    t = pyproj.Transformer.from_crs("EPSG:4326+5773", "EPSG:4979", always_xy=True)
    return np.asarray(t.transform(lon_deg, lat_deg, np.zeros_like(lat_deg))[2])


def to_feet(src, dst, wkt):
    """The strip ``src`` (UTM 32N, ellipsoidal metres) written as ``dst`` in the feet CRS."""
    pyproj = pytest.importorskip("pyproj")
    las = laspy.read(src)
    lon, lat = pyproj.Transformer.from_crs("EPSG:32632", "EPSG:4326", always_xy=True).transform(las.x, las.y)
    n = egm96_undulation(lat, lon)
    x, y, z = np.asarray(las.x) / FTUS, np.asarray(las.y) / FTUS, (np.asarray(las.z) - n) / FTUS
    las.header.vlrs = [WktCoordinateSystemVlr(wkt)]
    # steps of 10 micrometres, offsets the metre file's: x, y are the same points exactly (within
    # 1e-10 m), z within 5 micrometres (H = h - N is not a multiple of the step)
    las.header.scales = np.full(3, 1e-5 / FTUS)
    las.header.offsets = np.asarray(las.header.offsets, dtype=float) / FTUS
    las.x, las.y, las.z = x, y, z
    las.write(dst)
    return float(n.mean())


@pytest.fixture(scope="module")
def flights(sim_small, tmp_path_factory):
    d = tmp_path_factory.mktemp("feet")
    wkt = feet_crs_wkt()
    feet = [str(d / os.path.basename(s)) for s in sim_small.strips]
    n = [to_feet(s, f, wkt) for s, f in zip(sim_small.strips, feet)]
    metric = load_config(sim_small.config)
    return {"metric": metric, "feet": load_config(dict(metric, strips=feet)), "sim": sim_small, "N": np.mean(n)}


def _calibrate(cfg):
    inputs = load_inputs(cfg)
    return inputs, calibrate_inputs(cfg, inputs, Progress(), {})["json"]


def test_feet_and_orthometric_heights_reconstruct_the_same_pulses(flights):
    """Each pulse's range, scan angle and along-track residual from the feet file are those of
    the metre file, to the feet file's 10 micrometre steps."""
    from plugin.workflow.stages import reconstruct_observations

    got = {}
    for kind in ("metric", "feet"):
        cfg = dict(flights[kind], strips=flights[kind]["strips"][:2])
        got[kind] = reconstruct_observations(cfg, load_inputs(cfg))
    for m, f in zip(got["metric"], got["feet"]):
        assert np.array_equal(m.valid, f.valid) and m.n_valid > 1000
        v = m.valid
        assert np.abs(m.rho[v] - f.rho[v]).max() < 2e-5
        assert np.abs(m.theta[v] - f.theta[v]).max() * 1000 < 2e-5          # at 1 km range
        assert np.abs(m.along[v] - f.along[v]).max() < 2e-5
        assert np.linalg.norm(m.point_ecef[v] - f.point_ecef[v], axis=1).max() < 2e-5


def test_feet_and_orthometric_heights_calibrate_like_metres(flights):
    """End to end: the same parameters within 1.5 sigma and the same sigmas within 15 %. The
    plane detection itself moves its results for micrometre changes of the coordinates (the metre
    strips re-quantised with 0.15 mm of jitter give 0.55 sigma in heading; since the segmentation
    works in blocks, up to 0.65 sigma in range bias between these two versions; with the strips'
    offsets on the planes, whose information each plane caps, 1.02 sigma in heading): a units
    error would show as many sigmas (a foot is 0.3 m; the geoid moves the heights by 47 m)."""
    assert 45.0 < flights["N"] < 50.0   # EGM96 in the simulator's area: the heights moved by ~47 m
    ins_f, feet = _calibrate(flights["feet"])
    assert ins_f.crs.unit_name == "US survey foot" and ins_f.crs.vertical_name == "EGM96 height"
    _ins, metric = _calibrate(flights["metric"])
    for name, m in metric["parameters"].items():
        f = feet["parameters"][name]
        assert f["fixed"] == m["fixed"], name
        if not m["fixed"]:
            print(f"{name}: metres {m['value']:+.6f}, feet {f['value']:+.6f} (sigma {m['sigma']:.6f})")
            assert abs(f["value"] - m["value"]) <= 1.5 * m["sigma"], name
            assert f["sigma"] == pytest.approx(m["sigma"], rel=0.15), name
    assert feet["sigma0"] == pytest.approx(metric["sigma0"], rel=0.05)


@pytest.mark.parametrize("method", ["exact", "fast"])
def test_corrected_feet_strip_is_the_corrected_metre_strip(flights, tmp_path, method):
    """The same sensor change applied to both versions of a strip: the feet result, taken back to
    metres and ellipsoidal heights, is the metre result (within the feet file's 0.3 mm steps)."""
    pyproj = pytest.importorskip("pyproj")
    from plugin.core.correction.engine import correct_strip
    from plugin.core.geo.sensor import SensorModel

    out = {}
    for kind in ("metric", "feet"):
        cfg = flights[kind]
        inputs = load_inputs(dict(cfg, strips=cfg["strips"][:1]), points=False)
        strip = inputs.strips[0]
        new = SensorModel.from_degrees(cfg["lever_arm"], [0, 0, 0], [0.05, -0.08, 0.12], 0.06, 0.0, 0.0)
        dst = tmp_path / f"{kind}.las"
        correct_strip(strip.path, dst, inputs.trajectory.interpolate, time_converter(strip, inputs.trajectory, cfg),
                      inputs.sensor, new, inputs.crs, method=method)
        out[kind] = laspy.read(dst)
    m, f = out["metric"], out["feet"]
    lon, lat = pyproj.Transformer.from_crs("EPSG:32632", "EPSG:4326", always_xy=True).transform(
        np.asarray(f.x) * FTUS, np.asarray(f.y) * FTUS)
    back = np.column_stack([np.asarray(f.x) * FTUS, np.asarray(f.y) * FTUS,
                            np.asarray(f.z) * FTUS + egm96_undulation(lat, lon)])
    ref = np.column_stack([m.x, m.y, m.z])
    moved = np.linalg.norm(ref - laspy.read(flights["metric"]["strips"][0]).xyz, axis=1)
    assert np.median(moved) > 0.05            # the change moved the points by decimetres
    assert np.abs(back - ref).max() < 0.0015  # 1 mm (metres) and 0.3 mm (feet) quantisation


def test_vertical_datum_without_its_grid_is_refused_with_the_grid_and_the_option(tmp_path):
    from plugin.core.io.las import write_las

    p = tmp_path / "navd88.las"
    rng = np.random.default_rng(0)
    write_las(p, 300000 + rng.uniform(0, 100, 50), 4500000 + rng.uniform(0, 100, 50), rng.uniform(0, 5, 50),
              1000.0 + np.arange(50.0), crs_wkt="EPSG:6347+5703")   # NAD83(2011) / UTM 18N + NAVD88 height
    cfg = load_config({"command": "check", "strips": [str(p)], "trajectory": str(tmp_path / "none.out")})
    with pytest.raises(CrsError) as e:
        load_inputs(cfg)
    msg = str(e.value)
    assert str(p) in msg and "NAVD88 height" in msg and "us_noaa_g2018u0.tif" in msg and "--vertical-crs" in msg
    # the heights stated ellipsoidal: accepted, units kept
    from plugin.workflow.inputs import read_strips, strips_crs

    crs = strips_crs(read_strips(load_config(dict(cfg, vertical_crs="ellipsoidal"))),
                     load_config(dict(cfg, vertical_crs="ellipsoidal")))
    assert crs.vertical_name.startswith("ellipsoidal") and crs.vertical_unit_m == 1.0
