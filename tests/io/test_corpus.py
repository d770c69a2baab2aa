"""The real LAS/LAZ corpus (PDAL's own test files, read in place) held to PDAL 2.8.4's answer:
the same point count, the same CRS by meaning, GPS time or not, and a clear refusal where PDAL
refuses; for calibration, every file either reads or is refused with a StripCalError."""

import csv
import os

import numpy as np
import pytest
from osgeo import osr

from plugin.core.errors import StripCalError
from plugin.core.io.las import read_strips, summarize
from tests.conftest import ROOT

CORPUS = os.path.join(os.path.dirname(ROOT), "shared", "realdata", "las-corpus")
EXPECTED = os.path.join(CORPUS, "expected-pdal.csv")


def corpus_file(name):
    path = os.path.join(CORPUS, name)
    if not os.path.isfile(path):
        pytest.skip(f"the LAS corpus is not beside the repository ({CORPUS})")
    return path


def _rows():
    if not os.path.isfile(EXPECTED):
        return [pytest.param(None, marks=pytest.mark.skip(reason=f"no corpus at {CORPUS}"))]
    with open(EXPECTED, newline="") as fh:
        return [pytest.param(r, id=r["file"]) for r in csv.DictReader(fh)]


ROWS = _rows()


def _pdal_srs(name):
    """osr of the CRS PDAL names, when PROJ's database knows the name (pyproj looks it up); else None."""
    pyproj = pytest.importorskip("pyproj")
    try:
        wkt = pyproj.CRS.from_user_input(name).to_wkt()
    except pyproj.exceptions.CRSError:
        return None
    srs = osr.SpatialReference()
    srs.SetFromUserInput(wkt)
    return srs


def _same(ours_wkt, pdal_name):
    ours = osr.SpatialReference()
    assert ours.SetFromUserInput(ours_wkt) == 0
    ref = _pdal_srs(pdal_name)
    if ref is None:       # a user-defined CRS: its name comes from the file itself
        return ours.GetName() == pdal_name
    if ours.GetAuthorityCode(None) and ours.GetAuthorityName(None) == "EPSG":   # an older EPSG edition's WKT
        return ours.GetAuthorityCode(None) == ref.GetAuthorityCode(None)       # (RGF93 -> RGF93 v1)
    return bool(ours.IsSame(ref, ["IGNORE_DATA_AXIS_TO_SRS_AXIS_MAPPING=YES",
                                  "CRITERION=EQUIVALENT_EXCEPT_AXIS_ORDER_GEOGCRS"]))


@pytest.mark.parametrize("row", ROWS)
def test_same_answer_as_pdal(row):
    path = corpus_file(row["file"])
    if row["pdal_points"] == "ERR":
        with pytest.raises(StripCalError) as e:
            summarize(path)
        assert path in str(e.value)
        return
    s = summarize(path)
    assert s.n_points == int(row["pdal_points"])
    assert s.info.has_gps_time == (row["pdal_has_gpstime"] == "True")
    if not row["pdal_srs_name"]:
        assert s.info.crs_wkt is None
    else:
        assert s.info.crs_wkt and _same(s.info.crs_wkt, row["pdal_srs_name"]), (s.info.crs_wkt, row["pdal_srs_name"])


@pytest.mark.parametrize("row", ROWS)
def test_calibration_reader_reads_or_refuses_cleanly(row):
    """What PDAL reads, read_strips reads, or refuses with a message naming the file (no GPS
    time, no points): never another exception."""
    path = corpus_file(row["file"])
    try:
        strips = read_strips([path])
    except StripCalError as exc:
        assert path in str(exc)
        assert row["pdal_points"] == "ERR" or row["pdal_has_gpstime"] != "True" or row["pdal_points"] == "0"
        return
    assert row["pdal_points"] != "ERR"
    n = sum(s.n for s in strips)
    spurious = sum("left out as spurious" in w for w in strips[0].info.warnings)
    assert n == int(row["pdal_points"]) or (spurious and n < int(row["pdal_points"]))


def test_user_defined_keys_and_old_laszip():
    """lots_of_vlr.las: a user-defined transverse Mercator on GRS 1980 in the keys (PDAL: "unnamed");
    simple-laszip-compressor-version-1.2r0.laz: LASzip 1.x point-wise, read through laszip."""
    s = summarize(corpus_file("las/lots_of_vlr.las"))
    srs = osr.SpatialReference()
    srs.SetFromUserInput(s.info.crs_wkt)
    assert srs.IsProjected() and srs.GetAttrValue("PROJECTION") == "Transverse_Mercator"
    assert srs.GetProjParm("central_meridian") == pytest.approx(-81.0)
    assert srs.GetProjParm("scale_factor") == pytest.approx(0.999941)
    assert srs.GetLinearUnitsName().lower().startswith("foot") or "foot" in srs.GetLinearUnitsName().lower()
    old = summarize(corpus_file("laz/simple-laszip-compressor-version-1.2r0.laz"))
    new = summarize(corpus_file("laz/simple.laz"))
    assert old.info.laz_backend == "laszip" and old.n_points == new.n_points == 1065
    assert old.bounds == new.bounds and old.gps_time == new.gps_time


LAS_ROWS = [r for r in ROWS if r.values[0] and r.values[0]["file"].endswith(".las")]


@pytest.mark.parametrize("row", LAS_ROWS)
def test_thinned_reads_of_the_raw_records_are_laspys(row, monkeypatch):
    """A thinned read of an uncompressed file maps its records from the file, a window per
    chunk: on every real LAS file, in chunks of 97 points (hundreds of windows, most not on a
    page boundary, the last chunk short), the same strips as through laspy's own chunks, or the
    same refusal."""
    from plugin.core.io import las as lasio
    from plugin.core.io.thin import GridThinner

    path = corpus_file(row["file"])

    def read():
        try:
            return read_strips([path], thin=GridThinner(0.5), chunk_size=97)
        except StripCalError as exc:
            return type(exc).__name__

    def laspys_chunks(header, p, n):
        with lasio.laspy_module().open(p) as reader:
            yield from reader.chunk_iterator(n)

    raw = read()
    monkeypatch.setattr(lasio, "_record_chunks", laspys_chunks)
    ref = read()
    if isinstance(ref, str) or isinstance(raw, str):
        assert raw == ref
        return
    assert len(raw) == len(ref)
    for a, b in zip(raw, ref):
        for key in ("x", "y", "z", "gps_time", "scan_angle_deg", "point_source", "index"):
            assert np.array_equal(getattr(a, key), getattr(b, key)), key


@pytest.mark.parametrize("row", ROWS)
def test_the_compiled_thinned_read_of_every_real_file_is_numpys(row, monkeypatch):
    """Every real LAS and LAZ file read thinned through the compiled kernel's passes (the
    records in place, whatever their point format and extra bytes): numpy's strips value for
    value, or the same refusal."""
    pytest.importorskip("numba")
    from plugin.core.io import las as lasio
    from plugin.core.io.thin import GridThinner

    path = corpus_file(row["file"])

    def read(kernel):
        monkeypatch.setattr(lasio, "THIN_KERNEL", kernel)
        try:
            return read_strips([path], thin=GridThinner(0.5), chunk_size=50_000)
        except StripCalError as exc:
            return str(exc)

    ref, got = read("numpy"), read("numba")
    if isinstance(ref, str) or isinstance(got, str):
        assert got == ref
        return
    assert len(got) == len(ref)
    for a, b in zip(got, ref):
        assert a.extra == b.extra
        for key in ("x", "y", "z", "gps_time", "scan_angle_deg", "point_source", "index"):
            mine, numpys = getattr(a, key), getattr(b, key)
            assert mine.dtype == numpys.dtype and np.array_equal(mine, numpys), key


def test_a_real_point_format_7_file_is_one_scanner_channel():
    """autzen_trim_7.las (LAS 1.4, point format 7): its points say channel 0, probed at both ends."""
    from plugin.core.io.las import PROBE_POINTS, _checked

    (info,) = _checked([corpus_file("las/autzen_trim_7.las")], None)[2]
    assert info.point_format == 7 and info.scanner_channels == {0: 2 * PROBE_POINTS}
