"""Overlap pairs from occupied cells; height-difference rasters against known offsets."""

import os

import numpy as np
import pytest
from osgeo import gdal, osr

from plugin.core.errors import Cancelled, GeometryError, OutputError
from plugin.core.io.staging import partial_path
from plugin.core.progress import Progress
from plugin.core.qc import difference_stats, height_difference, overlap_pairs

WKT = osr.SpatialReference()
WKT.ImportFromEPSG(32632)
WKT = WKT.ExportToWkt()


def sloped(rng, n, x0, x1, y0, y1, dz=0.0, noise=0.02):
    x = rng.uniform(x0, x1, n)
    y = rng.uniform(y0, y1, n)
    z = 400.0 + 0.2 * (x - 500000.0) + 0.1 * (y - 5200000.0) + dz + rng.normal(0, noise, n)
    return np.column_stack([x, y, z])


def test_difference_stats_known_values():
    s = difference_stats([1.0, 2.0, 3.0, 4.0, 100.0, np.nan])
    assert s["n_cells"] == 5
    assert s["mean_m"] == pytest.approx(22.0)
    assert s["rms_m"] == pytest.approx(np.sqrt((1 + 4 + 9 + 16 + 10000) / 5))
    assert s["median_m"] == 3.0
    assert s["sigma_mad_m"] == pytest.approx(1.4826)  # |d - 3| = 2, 1, 0, 1, 97 -> median 1
    rng = np.random.default_rng(0)
    s = difference_stats(rng.normal(0.05, 0.03, 200_000))
    assert s["sigma_mad_m"] == pytest.approx(0.03, rel=0.01)
    assert s["p05"] == pytest.approx(0.05 - 1.6449 * 0.03, abs=1e-3)
    assert s["p95"] == pytest.approx(0.05 + 1.6449 * 0.03, abs=1e-3)
    assert difference_stats([])["n_cells"] == 0 and np.isnan(difference_stats([])["mean_m"])


def test_columns_give_the_raster_of_the_n_by_3_arrays(tmp_path):
    from osgeo import gdal

    rng = np.random.default_rng(6)
    a = sloped(rng, 20_000, 500000, 500200, 5200000, 5200150)
    b = sloped(rng, 20_000, 500050, 500250, 5200020, 5200170, dz=-0.05)
    whole = height_difference(a, b, 2.0, tmp_path / "whole.tif", WKT)
    cols = height_difference(tuple(a.T), tuple(b.T), 2.0, tmp_path / "cols.tif", WKT)
    assert {k: v for k, v in whole.items() if k != "path"} == {k: v for k, v in cols.items() if k != "path"}
    r = [gdal.Open(str(tmp_path / f)).ReadAsArray() for f in ("whole.tif", "cols.tif")]
    assert np.array_equal(r[0], r[1], equal_nan=True)


def test_offset_sloped_strips_give_their_offset(tmp_path):
    rng = np.random.default_rng(1)
    a = sloped(rng, 60_000, 500000, 500300, 5200000, 5200200)
    b = sloped(rng, 60_000, 500100, 500400, 5200050, 5200250, dz=-0.10)
    out = tmp_path / "qc" / "a_b.tif"
    out.parent.mkdir()
    stats = height_difference(a, b, 2.0, out, WKT)
    assert stats["mean_m"] == pytest.approx(0.10, abs=0.005)
    assert stats["median_m"] == pytest.approx(0.10, abs=0.005)
    # noise 2 cm per point, ~150 points per 3x3 window per strip: a few mm per cell
    assert stats["sigma_mad_m"] < 0.01
    assert stats["rms_m"] == pytest.approx(0.10, abs=0.01)
    assert os.listdir(out.parent) == ["a_b.tif"]
    ds = gdal.Open(str(out))
    srs = osr.SpatialReference(wkt=ds.GetProjection())
    assert srs.GetAuthorityCode(None) == "32632"
    assert ds.GetGeoTransform() == (500100.0, 2.0, 0.0, 5200200.0, 0.0, -2.0)
    assert (ds.RasterXSize, ds.RasterYSize) == (100, 75)
    band = ds.GetRasterBand(1)
    assert band.DataType == gdal.GDT_Float32 and np.isnan(band.GetNoDataValue())
    assert ds.GetMetadata("IMAGE_STRUCTURE").get("COMPRESSION") == "DEFLATE"
    arr = band.ReadAsArray()
    assert np.isfinite(arr).sum() == stats["n_cells"]
    assert np.nanmean(arr) == pytest.approx(stats["mean_m"], abs=1e-6)
    # a fully covered grid: only the border cells lack a full window of one strip
    assert stats["n_cells"] > 0.9 * 100 * 75


def test_robust_to_outliers_holes_and_rough_cells(tmp_path):
    rng = np.random.default_rng(2)
    a = sloped(rng, 50_000, 0, 200, 0, 200)
    b = sloped(rng, 50_000, 0, 200, 0, 200, dz=0.05)
    birds = rng.random(a.shape[0]) < 0.02  # 2 % of a's points 3..10 m above the ground
    a[birds, 2] += rng.uniform(3, 10, birds.sum())
    hole = (b[:, 0] > 100) & (b[:, 0] < 140) & (b[:, 1] > 100) & (b[:, 1] < 140)
    b = b[~hole]
    trees = (a[:, 0] < 40) & (a[:, 1] < 40)  # a rough patch: +-1 m
    a[trees, 2] += rng.uniform(-1, 1, trees.sum())
    out = tmp_path / "d.tif"
    stats = height_difference(a, b, 4.0, out, None)
    assert stats["mean_m"] == pytest.approx(-0.05, abs=0.005)
    assert stats["warning"] and "no CRS" in stats["warning"]
    ds = gdal.Open(str(out))  # keep the dataset alive while its band is read
    arr = ds.GetRasterBand(1).ReadAsArray()
    # grid rows count from the top (y = 200): the hole is rows 15..24, cols 25..34; cells
    # whose whole 3 x 3 window lies in it have no points of b
    assert np.isnan(arr[16:24, 26:34]).all()
    assert np.isnan(arr[-9:, :9]).all()  # the rough patch
    assert np.isfinite(arr[2:10, 15:40]).all()


def test_disjoint_strips_and_cancel(tmp_path):
    rng = np.random.default_rng(3)
    a = sloped(rng, 2000, 0, 100, 0, 100)
    b = sloped(rng, 2000, 200, 300, 0, 100)
    with pytest.raises(GeometryError, match="do not overlap"):
        height_difference(a, b, 2.0, tmp_path / "x.tif", WKT)

    class Stop(Progress):
        def is_canceled(self):
            return True

    b = sloped(rng, 2000, 0, 100, 0, 100)
    with pytest.raises(Cancelled, match="partial raster was removed"):
        height_difference(a, b, 2.0, tmp_path / "y.tif", WKT, progress=Stop())
    assert os.listdir(tmp_path) == []


def test_overlap_pairs_use_the_points_not_the_boxes():
    rng = np.random.default_rng(4)
    t = rng.uniform(0, 1000, 20_000)
    diag1 = np.column_stack([t, t]) + rng.uniform(-30, 30, (t.size, 2))           # along y = x
    diag2 = np.column_stack([t, t + 300]) + rng.uniform(-30, 30, (t.size, 2))     # 300 m beside it
    cross = np.column_stack([t, 1000 - t]) + rng.uniform(-30, 30, (t.size, 2))   # crosses both
    far = np.column_stack([t + 5000, t]) + rng.uniform(-30, 30, (t.size, 2))
    # diag1 and diag2 have overlapping bounding boxes but no common point cell
    pairs = overlap_pairs([diag1, diag2, cross, far], ["d1", "d2", "c", "far"], cell_size=10.0,
                          min_overlap_m2=500.0)
    found = {(p.i, p.j) for p in pairs}
    assert found == {(0, 2), (1, 2)}
    p = [q for q in pairs if (q.i, q.j) == (0, 2)][0]
    assert (p.name_a, p.name_b) == ("d1", "c")
    # +-30 m in x and y about a 45 deg line: a band 60 * sqrt(2) m wide; two crossing at right
    # angles share a square of (60 sqrt(2))^2 = 7200 m^2 (thin tails, cell edges)
    assert 7200 * 0.8 < p.area_m2 < 7200 * 1.3
    assert overlap_pairs([diag1, cross], min_overlap_m2=1e6) == []


def test_overlap_pairs_the_same_from_boolean_grids_and_sorted_cells(monkeypatch):
    import plugin.core.qc as qc

    rng = np.random.default_rng(5)
    t = rng.uniform(0, 1000, 20_000)
    strips = [np.column_stack([t, t + dy]) + rng.uniform(-30, 30, (t.size, 2)) for dy in (0.0, 40.0, 300.0)]
    strips.append(np.vstack([strips[0][:5000], [[np.nan, 1.0]]]))
    dense = overlap_pairs(strips, cell_size=10.0, min_overlap_m2=100.0)
    monkeypatch.setattr(qc, "DENSE_GRID_CELLS", 0)
    assert overlap_pairs(strips, cell_size=10.0, min_overlap_m2=100.0) == dense
    assert {(p.i, p.j) for p in dense} >= {(0, 1), (0, 3), (1, 3)}


def test_banding_does_not_change_the_raster(tmp_path, monkeypatch):
    import plugin.core.qc as qc

    rng = np.random.default_rng(5)
    a = sloped(rng, 30_000, 0, 150, 0, 150)
    b = sloped(rng, 30_000, 0, 150, 0, 150, dz=0.03)
    a[rng.random(a.shape[0]) < 0.03, 2] += 4.0
    one = height_difference(a, b, 3.0, tmp_path / "one.tif", WKT)
    monkeypatch.setattr(qc, "BAND_CELLS", 7 * 50)  # 7 rows per band
    many = height_difference(a, b, 3.0, tmp_path / "many.tif", WKT)
    ra = gdal.Open(str(tmp_path / "one.tif")).ReadAsArray()
    rb = gdal.Open(str(tmp_path / "many.tif")).ReadAsArray()
    assert np.array_equal(ra, rb, equal_nan=True)
    assert one["n_cells"] == many["n_cells"] > 2000


def test_disk_full_is_an_output_error_and_leaves_nothing(tmp_path):
    rng = np.random.default_rng(6)
    a = sloped(rng, 3000, 0, 100, 0, 100)
    b = sloped(rng, 3000, 0, 100, 0, 100)
    out = tmp_path / "qc"
    out.mkdir()
    # the partial file leads to /dev/full: every write fails with ENOSPC, as on a full disk
    os.symlink("/dev/full", partial_path(out / "d.tif"))
    with pytest.raises(OutputError, match="is the disk full"):
        height_difference(a, b, 2.0, out / "d.tif", WKT)
    assert os.listdir(out) == []
