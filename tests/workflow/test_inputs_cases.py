"""Issue 16's field cases at the command line, each with its message: inputs of the same name,
NaN GPS times, a header counting fewer points than the file holds, one file holding several
flight lines (with and without point source ids), user-defined GeoTIFF keys, a PROJ pipeline
given as --crs and a LAZ whose damaged bytes decode to far-away coordinates."""

import os
import shutil
import struct

import laspy
import numpy as np
from laspy.vlrs.known import GeoKeyDirectoryVlr, GeoKeyEntryStruct

from plugin.core.io import las as lasio
from tests.workflow.test_robustness import (  # noqa: F401 - fixtures
    apply_args,
    assert_no_output,
    calibrate,
    calibration_json,
    indir,
    rewrite,
    run,
    tiny,
    unchanged,
    words_in,
)


def merged(tiny, dst, psid=True, laz=False):
    """The tiny flight's four strips in one file (point source ids 1-4, or all 0)."""
    strips = lasio.read_strips(tiny.strips)
    cat = {k: np.concatenate([getattr(s, k) for s in strips]) for k in ("x", "y", "z", "gps_time", "scan_angle_deg",
                                                                          "intensity", "point_source")}
    lasio.write_las(dst, cat["x"], cat["y"], cat["z"], cat["gps_time"], cat["scan_angle_deg"],
                    crs_wkt=strips[0].crs_wkt, extra={"intensity": cat["intensity"],
                                                      "point_source_id": cat["point_source"] if psid else
                                                      np.zeros(cat["x"].size, int)})
    return str(dst)


# --- names --------------------------------------------------------------------------------------
def test_same_name_in_two_folders_gets_folder_names(tiny, tmp_path, indir, capsys, unchanged):
    (indir / "north").mkdir()
    (indir / "south").mkdir()
    a = shutil.copy(tiny.strips[0], indir / "north" / "strip.las")
    b = shutil.copy(tiny.strips[1], indir / "south" / "strip.las")
    cal = calibration_json(tmp_path)
    out = tmp_path / "out"
    code, err, text = run(capsys, *apply_args(tiny, cal, out, [a, b]))
    assert code == 0, err
    corrected = sorted(os.listdir(out / "corrected"))
    assert corrected == ["north_strip.las", "south_strip.las"]
    words_in(text, str(out / "corrected" / "north_strip.las"), str(out / "corrected" / "south_strip.las"),
             "written as corrected/north_strip.las (another input has the same name)")
    qc_out = tmp_path / "qc"
    code, err, text = run(capsys, "qc", "--quiet", "--strips", a, b, "--out", qc_out)
    assert code == 0, err
    assert os.listdir(qc_out / "qc") == ["dz_before_north_strip__south_strip.tif"]   # no "/" in a name
    words_in(text, "north_strip / south_strip")


def test_las_and_laz_of_one_name_with_laz_output_are_refused_before_any_work(tiny, tmp_path, indir, capsys,
                                                                              unchanged):
    a = shutil.copy(tiny.strips[0], indir / "strip.las")
    b = rewrite(tiny.strips[1], indir / "strip.laz")
    out = tmp_path / "out"
    code, err, _ = run(capsys, *apply_args(tiny, calibration_json(tmp_path), out, [a, b], "--laz"))
    assert code == 2
    words_in(err, f"{a} and {b} would both be written as corrected/strip.laz", "--laz", "give only one of them")
    assert_no_output(out, tmp_path)
    code, err, _ = run(capsys, *calibrate(tiny, out, "--strips", a, b, "--laz"))
    assert code == 2 and "would both be written as corrected/strip.laz" in err
    assert_no_output(out, tmp_path)


# --- times and counts ---------------------------------------------------------------------------
def test_nan_gps_times_are_refused_with_the_file_and_the_count(tiny, tmp_path, indir, capsys, unchanged):
    (s,) = lasio.read_strips([tiny.strips[0]])
    t = s.gps_time.copy()
    t[[10, 20, 30]] = np.nan
    t[40] = np.inf
    bad = str(indir / "nan_times.las")
    lasio.write_las(bad, s.x, s.y, s.z, t, s.scan_angle_deg, crs_wkt=s.crs_wkt)
    out = tmp_path / "out"
    code, err, _ = run(capsys, *apply_args(tiny, calibration_json(tmp_path), out, [bad]))
    assert code == 2 and "Traceback" not in err
    words_in(err, bad, f"4 of {s.n:,} points", "3 NaN, 1 infinite", "the first is point 10")
    assert_no_output(out, tmp_path)
    code, err, _ = run(capsys, "check", "--quiet", "--config", tiny.config, "--strips", bad, tiny.strips[1])
    assert code == 2
    words_in(err, "not a finite number", bad)
    assert "time system" not in err


def test_a_header_counting_fewer_points_than_the_records_is_said(tiny, tmp_path, indir, capsys, unchanged):
    short = shutil.copy(tiny.strips[0], indir / "short_count.las")
    n = laspy.read(short).header.point_count
    with open(short, "r+b") as fh:          # LAS 1.2: the point count is the uint32 at byte 107
        fh.seek(107)
        fh.write(struct.pack("<I", n - 100))
    (s,) = lasio.read_strips([short])
    assert s.n == n - 100
    out = tmp_path / "out"
    code, err, text = run(capsys, *apply_args(tiny, calibration_json(tmp_path), out, [short]))
    assert code == 0, err
    words_in(text, f"the header counts {n - 100:,} points but the file holds {n:,} point records",
             "the 100 records after the counted ones are not read", "copies them unchanged")
    a, b = laspy.read(short), laspy.read(out / "corrected" / "short_count.las")
    raw_in, raw_out = open(short, "rb").read(), open(out / "corrected" / "short_count.las", "rb").read()
    rec = a.header.point_format.size
    assert raw_in[-100 * rec:] == raw_out[-100 * rec:]      # the uncounted records, copied as they were
    assert not np.array_equal(a.X, b.X)


# --- several lines in one file ------------------------------------------------------------------
def test_one_file_of_four_lines_is_split_for_qc_and_calibration(tiny, tmp_path, indir, capsys, unchanged):
    """qc, and check (the load stage calibrate shares), split the file and say so."""
    one = merged(tiny, indir / "flight.las")
    code, err, text = run(capsys, "qc", "--quiet", "--strips", one, "--out", tmp_path / "qc")
    assert code == 0, err
    words_in(text, "holds 4 flight lines (point source ids 1, 2, 3, 4)", "flight#1, flight#2, flight#3, flight#4",
             "flight#1 / flight#2")
    code, err, text = run(capsys, "check", "--quiet", "--config", tiny.config, "--strips", one)
    assert code == 0, err
    words_in(text, "holds 4 flight lines", "flight#4", "data consistent: ready to calibrate")
    # kept whole on request (split_by_point_source false): then qc says why it has nothing to compare
    setup = tmp_path / "whole.json"
    setup.write_text('{"split_by_point_source": false}')
    code, err, _ = run(capsys, "qc", "--quiet", "--config", setup, "--strips", one, "--out", tmp_path / "qc2")
    assert code == 2
    words_in(err, "a single strip (flight)", "the overlap QC compares strips that overlap", "--split-by-point-source")
    assert_no_output(tmp_path / "qc2", tmp_path)


def test_lines_without_point_source_ids_are_split_at_time_gaps_on_request(tiny, tmp_path, indir, capsys,
                                                                          unchanged):
    one = merged(tiny, indir / "zeros.las", psid=False)
    code, err, _ = run(capsys, "qc", "--quiet", "--strips", one, "--out", tmp_path / "qc")
    assert code == 2
    words_in(err, "a single strip (zeros)", "--split-by-time-gap SECONDS")
    code, err, text = run(capsys, "qc", "--quiet", "--strips", one, "--split-by-time-gap", "10", "--out",
                          tmp_path / "qc")
    assert code == 0, err
    words_in(text, "no point source ids (all 0); split at time gaps longer than 10 s into 4 flight lines",
             "zeros#line1 / zeros#line2")


# --- CRS ----------------------------------------------------------------------------------------
def user_defined_keys(src, dst):
    """``src`` with its CRS as user-defined GeoTIFF keys: ProjectedCSTypeGeoKey and the geographic
    CS and datum user-defined (32767), ProjectionGeoKey 16032 (UTM zone 32N), ellipsoid WGS 84."""
    las = laspy.read(src)
    g = GeoKeyDirectoryVlr()
    keys = [(1024, 1), (1025, 1), (2048, 32767), (2050, 32767), (2054, 9102), (2056, 7030),
            (3072, 32767), (3074, 16032), (3076, 9001)]
    g.geo_keys = [GeoKeyEntryStruct(k, 0, 1, v) for k, v in keys]
    g.geo_keys_header.number_of_keys = len(keys)
    las.header.vlrs = [g]
    las.write(dst)
    return str(dst)


def test_user_defined_geotiff_keys_read_as_utm_and_check_needs_no_crs(tiny, tmp_path, indir, capsys, unchanged):
    from osgeo import osr

    strips = [user_defined_keys(s, indir / os.path.basename(s)) for s in tiny.strips]
    info = lasio.read_info(strips[0])
    srs = osr.SpatialReference()
    srs.SetFromUserInput(info.crs_wkt)
    assert info.crs_source == "GeoTIFF keys" and srs.IsProjected()
    assert srs.GetUTMZone() == 32 and srs.GetProjParm("scale_factor") == 0.9996
    assert srs.GetSemiMajor() == 6378137.0 and srs.GetInvFlattening() == 298.257223563
    code, err, text = run(capsys, "check", "--config", tiny.config, "--strips", *strips)
    assert code == 0, err
    words_in(text, "UTM zone 32N", "data consistent: ready to calibrate")


def test_a_proj_pipeline_as_crs_is_a_clean_error(tiny, tmp_path, capsys, unchanged):
    out = tmp_path / "out"
    code, err, _ = run(capsys, *calibrate(tiny, out, "--crs", "+proj=pipeline +step +proj=unitconvert +xy_in=deg "
                                                             "+xy_out=rad +step +proj=utm +zone=32"))
    assert code == 2 and "Traceback" not in err
    words_in(err, "a PROJ pipeline or coordinate operation is not a CRS", "EPSG:XXXX")
    assert_no_output(out, tmp_path)


def test_a_laz_with_zeroed_bytes_is_refused_at_reading(tiny, tmp_path, indir, capsys, unchanged):
    laz = rewrite(tiny.strips[0], indir / "damaged.laz")
    data = bytearray(open(laz, "rb").read())
    at = int(len(data) * 0.5)
    data[at:at + 4096] = bytes(4096)
    open(laz, "wb").write(bytes(data))
    out = tmp_path / "out"
    code, err, _ = run(capsys, *calibrate(tiny, out, "--strips", laz, tiny.strips[1]))
    assert code == 2 and "Traceback" not in err
    assert laz in err and ("damaged" in err or "corrupt" in err)
    assert_no_output(out, tmp_path)


def test_points_far_from_the_trajectory_are_refused_at_reading(tiny, tmp_path, indir, capsys, unchanged):
    far = rewrite(tiny.strips[1], indir / "elsewhere.las", dx=30000.0)
    out = tmp_path / "out"
    code, err, _ = run(capsys, *calibrate(tiny, out, "--strips", tiny.strips[0], far))
    assert code == 2 and "Traceback" not in err
    words_in(err, far, "100% of its points lie more than 20 km from every position of the trajectory",
             "a wrong CRS (--crs)")
    assert_no_output(out, tmp_path)


def test_laz_backend_for_an_old_laszip_file():
    import laspy

    from tests.io.test_corpus import corpus_file

    path = corpus_file("laz/simple-laszip-compressor-version-1.2r0.laz")
    assert lasio.laz_backends_for(path) == (laspy.LazBackend.Laszip,)
    with laspy.open(path, laz_backend=lasio.laz_backends_for(path)) as r:
        assert len(r.read().points) == 1065


def test_far_from_by_cells_answers_as_every_point_queried():
    """The near-trajectory check judges the points by cells first: the same mask as one query
    per point, for points near, far, and just either side of the range."""
    from scipy.spatial import cKDTree

    from plugin.workflow.inputs import far_from

    rng = np.random.default_rng(3)
    track = np.column_stack([np.linspace(0.0, 30_000.0, 3000), np.zeros(3000)])
    tree = cKDTree(track)
    near = rng.uniform([-5000.0, -15_000.0], [35_000.0, 15_000.0], (50_000, 2))
    edge = np.column_stack([rng.uniform(0.0, 30_000.0, 2000), rng.choice([-1.0, 1.0], 2000)
                            * (1000.0 + rng.uniform(-30.0, 30.0, 2000))])
    far = rng.uniform([-5000.0, 30_000.0], [35_000.0, 40_000.0], (500, 2))
    for xy, max_range in ((np.vstack([near, edge, far]), 20_000.0), (edge, 1000.0), (far, 20_000.0)):
        d, _ = tree.query(xy, distance_upper_bound=max_range)
        expected = ~np.isfinite(d)
        for cell_m in (500.0, 2.0):       # few cells (a table) and many (sorted)
            assert np.array_equal(far_from(tree, xy[:, 0], xy[:, 1], max_range, cell_m), expected)
    assert far_from(tree, far[:, 0], far[:, 1], 20_000.0).all()
    assert 0 < far_from(tree, edge[:, 0], edge[:, 1], 1000.0).sum() < edge.shape[0]
    spread = np.array([[0.0, 0.0], [1e12, 1e12]])      # far-flung: every point queried
    assert far_from(tree, spread[:, 0], spread[:, 1], 20_000.0).tolist() == [False, True]

