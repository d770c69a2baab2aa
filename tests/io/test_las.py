"""LAS/LAZ loader boundary: round trips checked against laspy's own reading, files made
directly with laspy (independently of write_las), and every refusal."""

import os
import shutil
import struct

import laspy
import numpy as np
import pytest
from osgeo import osr

from plugin.core.errors import Cancelled, CrsError, LasError
from plugin.core.io.las import read_info, read_strips, require_crs, same_crs, write_las
from plugin.core.progress import Progress

N = 2000


def points(seed=0, n=N):
    rng = np.random.default_rng(seed)
    return {
        "x": 500000.0 + rng.uniform(0, 300, n),
        "y": 5540000.0 + rng.uniform(0, 300, n),
        "z": rng.uniform(100, 180, n),
        "gps_time": 400000.0 + np.sort(rng.uniform(0, 20, n)),
        "scan_angle_deg": rng.uniform(-20, 20, n),
        "extra": {"intensity": rng.integers(0, 4000, n), "return_number": rng.integers(1, 3, n),
                  "number_of_returns": np.full(n, 2), "classification": rng.integers(1, 7, n),
                  "point_source_id": np.where(np.arange(n) < n // 3, 11, 12)},
    }


def write(path, seed=0, **kw):
    p = points(seed)
    args = dict(crs_wkt="EPSG:32632", creation=(2024, 123))
    args.update(kw)
    write_las(path, p["x"], p["y"], p["z"], p["gps_time"], p["scan_angle_deg"], extra=p["extra"], **args)
    return p


def epsg(wkt):
    s = osr.SpatialReference()
    s.SetFromUserInput(wkt)
    return s.GetAuthorityCode(None)


@pytest.mark.parametrize("name,version,fmt", [("a.las", "1.2", 1), ("b.las", "1.2", 3),
                                              ("c.las", "1.4", 6), ("d.laz", "1.4", 6),
                                              ("e.laz", "1.2", 1)])
def test_round_trip(tmp_path, name, version, fmt):
    path = tmp_path / name
    p = write(path, version=version, point_format=fmt, global_encoding=1)
    # the file as laspy itself reads it
    las = laspy.read(path)
    assert str(las.header.version) == version and las.header.point_format.id == fmt
    assert las.header.are_points_compressed == name.endswith(".laz")
    np.testing.assert_array_equal(las.gps_time, p["gps_time"])
    np.testing.assert_allclose(las.x, p["x"], atol=0.0005 + 1e-9)
    # and as StripCal reads it
    info = read_info(path)
    assert (info.version, info.point_format, info.point_count) == (version, fmt, N)
    assert info.compressed == name.endswith(".laz")
    assert info.adjusted_standard_time and (info.creation_year, info.creation_doy) == (2024, 123)
    assert info.generating_software == "StripCal"
    assert epsg(info.crs_wkt) == "32632"
    assert bool(info.global_encoding & 0x10) == (version == "1.4")  # WKT bit only in 1.4
    assert info.scales == (0.001, 0.001, 0.001) and info.offsets[0] == 500000.0
    (s,) = read_strips([path])
    assert s.name == path.stem and s.n == N and s.point_source_id is None
    assert epsg(s.crs_wkt) == "32632"
    for k in ("x", "y", "z"):
        np.testing.assert_allclose(getattr(s, k), p[k], rtol=0, atol=0.0005 + 1e-9)
        np.testing.assert_array_equal(getattr(s, k), np.asarray(getattr(las, k)))
    np.testing.assert_array_equal(s.gps_time, p["gps_time"])
    np.testing.assert_array_equal(s.index, np.arange(N))
    step = 0.006 if fmt >= 6 else 1.0
    assert np.abs(s.scan_angle_deg - p["scan_angle_deg"]).max() <= step / 2 + 1e-6
    assert s.scan_angle_deg.dtype == np.float32
    for k in ("intensity", "return_number", "number_of_returns", "classification"):
        np.testing.assert_array_equal(getattr(s, k), p["extra"][k])
    np.testing.assert_array_equal(s.point_source, p["extra"]["point_source_id"])
    assert not list(tmp_path.glob("*.part"))


@pytest.mark.parametrize("name,version,fmt", [("a.las", "1.2", 1), ("c.las", "1.4", 6), ("e.laz", "1.2", 1)])
def test_thinned_read_holds_the_full_reads_fields_at_its_indices(tmp_path, name, version, fmt):
    """The thinned read takes whole records (one copy, not numpy's field-by-field fancy
    indexing): every field the calibration uses as the full read has it at the kept indices,
    the others not kept (memory), each chunk's first and last point in time kept."""
    from plugin.core.io.thin import GridThinner

    path = tmp_path / name
    write(path, version=version, point_format=fmt)
    (full,) = read_strips([path])
    (thin,) = read_strips([path], thin=GridThinner(20.0), chunk_size=500)
    assert 0 < thin.n < full.n and np.all(np.diff(thin.index) > 0)
    for f in ("x", "y", "z", "gps_time", "scan_angle_deg", "point_source"):
        np.testing.assert_array_equal(getattr(thin, f), getattr(full, f)[thin.index], err_msg=f)
    for f in ("intensity", "return_number", "number_of_returns", "classification"):   # not kept: not used
        assert getattr(thin, f) is None and getattr(full, f) is not None
    for a in range(0, N, 500):
        t = full.gps_time[a:a + 500]
        assert {a + int(np.argmin(t)), a + int(np.argmax(t))} <= set(thin.index.tolist())


@pytest.mark.parametrize("name,version,fmt", [("a.las", "1.2", 1), ("c.las", "1.4", 6), ("e.laz", "1.2", 1)])
def test_the_compiled_thinned_read_is_numpys(tmp_path, monkeypatch, name, version, fmt):
    """The compiled kernel's passes over a thinned read's records (in place) give numpy's rows
    and values field for field, and its counts per point source: times in no order (their
    first and last kept, ties too), with the boxes near another strip and without, with a
    table of cells and with cells too sparse for one (sorted), chunks cut anywhere; a NaN
    time (that a thinned read could drop) is refused alike."""
    pytest.importorskip("numba")
    from plugin.core.io import las as lasio
    from plugin.core.io.thin import GridThinner

    rng = np.random.default_rng(7)
    p = points(3)
    t = rng.permutation(p["gps_time"])
    t[[5, 900]] = t.min() - 1.0                     # a tie of the smallest
    paths = [tmp_path / name, tmp_path / ("other" + name[-4:])]
    write_las(paths[0], p["x"], p["y"], p["z"], t, p["scan_angle_deg"], extra=p["extra"], crs_wkt="EPSG:32632",
              version=version, point_format=fmt)
    q = points(4)
    write_las(paths[1], q["x"] + 200.0, q["y"] + 100.0, q["z"], q["gps_time"], q["scan_angle_deg"],
              crs_wkt="EPSG:32632", version=version, point_format=fmt)

    def read(kernel, files, cell, near_others):
        monkeypatch.setattr(lasio, "THIN_KERNEL", kernel)
        try:
            return read_strips(files, thin=GridThinner(cell), chunk_size=613, near_others=near_others)
        except LasError as exc:
            return str(exc)

    fields = ("x", "y", "z", "gps_time", "scan_angle_deg", "point_source", "index")
    for cell, near_others in ((20.0, False), (20.0, True), (0.5, True), (0.001, False)):
        ref, got = read("numpy", paths, cell, near_others), read("numba", paths, cell, near_others)
        assert len(got) == len(ref) == 2
        for a, b in zip(got, ref):
            assert a.n == b.n and a.extra == b.extra, (cell, near_others)
            for f in fields:
                assert getattr(a, f).dtype == getattr(b, f).dtype
                np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f"{f} {cell} {near_others}")
        if cell == 20.0:
            assert 0 < ref[0].n < N / 2 and {5, 900, int(np.argmax(t))} <= set(ref[0].index.tolist())
    assert ref[0].extra["points_read_by_source"] == {11: N // 3, 12: N - N // 3}
    t[1234] = np.nan
    bad = tmp_path / ("nan" + name[-4:])
    write_las(bad, p["x"], p["y"], p["z"], t, p["scan_angle_deg"], crs_wkt="EPSG:32632", version=version,
              point_format=fmt)
    refused = read("numpy", [bad], 50.0, False)
    assert "not a finite number" in refused and read("numba", [bad], 50.0, False) == refused


def test_a_large_thinned_read_has_the_kernels_compiled_first(tmp_path, monkeypatch):
    """A thinned read asks for the kernels with its total of points before any file is read (a
    read of 4 M points or more compiles them once on a machine without kept code, as apply
    does); an unthinned one does not."""
    from plugin.core.compiled import kernel
    from plugin.core.io import las as lasio
    from plugin.core.io.thin import GridThinner

    paths = [tmp_path / "a.las", tmp_path / "b.las"]
    for k, path in enumerate(paths):
        write(path, seed=k)
    asked = []
    monkeypatch.setattr(kernel, "prepare", lambda kind, total, progress=None: asked.append((kind, total)))
    read_strips(paths)
    assert asked == []
    read_strips(paths, thin=GridThinner(5.0))
    assert asked == [(lasio.THIN_KERNEL, 2 * N)]


def test_adding_rows_is_a_union():
    from plugin.core.io.las import _with_rows

    rng = np.random.default_rng(3)
    for _ in range(500):
        rows = np.unique(rng.integers(0, 40, rng.integers(0, 30))).astype(np.int64)
        extra = tuple(int(v) for v in rng.integers(0, 45, 2))
        np.testing.assert_array_equal(_with_rows(rows, extra), np.union1d(rows, extra))


def test_crs_from_geotiff_keys(tmp_path):
    """A LAS 1.2 file with only GeoTIFF keys, made with laspy directly."""
    from laspy.vlrs.known import GeoKeyDirectoryVlr, GeoKeyEntryStruct

    h = laspy.LasHeader(version="1.2", point_format=1)
    g = GeoKeyDirectoryVlr()
    g.geo_keys = [GeoKeyEntryStruct(1024, 0, 1, 1), GeoKeyEntryStruct(3072, 0, 1, 25833)]
    g.geo_keys_header.number_of_keys = 2
    h.vlrs.append(g)
    las = laspy.LasData(h)
    las.x, las.y, las.z = np.array([1.0, 2.0]), np.array([3.0, 4.0]), np.array([5.0, 6.0])
    las.gps_time = np.array([1.0, 2.0])
    path = tmp_path / "geokeys.las"
    las.write(path)
    info = read_info(path)
    assert epsg(info.crs_wkt) == "25833"
    g.geo_keys = [GeoKeyEntryStruct(1024, 0, 1, 2), GeoKeyEntryStruct(2048, 0, 1, 4326)]
    las.write(path)
    assert epsg(read_info(path).crs_wkt) == "4326"
    g.geo_keys = [GeoKeyEntryStruct(1024, 0, 1, 1), GeoKeyEntryStruct(3072, 0, 1, 1999)]
    las.write(path)
    info = read_info(path)     # an EPSG code that does not exist: GDAL's local CRS (as PDAL), and said why
    assert info.crs_wkt.startswith("LOCAL_CS") and "EPSG:1999" in info.warnings[0]
    with pytest.raises(CrsError) as e:
        require_crs(read_strips([path]))
    assert str(path) in str(e.value) and "local (engineering) CRS" in str(e.value)
    assert "EPSG:1999" in str(e.value) and "--crs EPSG:XXXX" in str(e.value)
    (s,) = read_strips([path], crs="EPSG:25832")  # an override makes the bad key harmless
    assert epsg(s.crs_wkt) == "25832"


def test_unusable_wkt_vlr(tmp_path):
    p = tmp_path / "w.las"
    write(p, crs_wkt=None)
    with laspy.open(p) as r:
        las = r.read()
    from laspy.vlrs.known import WktCoordinateSystemVlr

    las.header.vlrs.append(WktCoordinateSystemVlr("PROJCS[garbage"))
    las.write(p)
    with pytest.raises(CrsError) as e:
        read_strips([p])
    assert str(p) in str(e.value) and "WKT VLR" in str(e.value) and "--crs" in str(e.value)
    assert read_strips([p], crs="EPSG:32632")[0].n == N


def test_not_a_las_file(tmp_path):
    p = tmp_path / "notes.las"
    p.write_text("time lat lon\n")
    with pytest.raises(LasError) as e:
        read_info(p)
    assert str(p) in str(e.value) and "not a LAS/LAZ file" in str(e.value) and "b'time'" in str(e.value)
    with pytest.raises(LasError, match="no such file"):
        read_strips([tmp_path / "missing.las"])


def test_truncated_las(tmp_path):
    p = tmp_path / "cut.las"
    write(p)
    data = p.read_bytes()
    p.write_bytes(data[:-100])
    with pytest.raises(LasError) as e:
        read_info(p)
    msg = str(e.value)
    assert str(p) in msg and "truncated" in msg and f"claims {N} points" in msg
    assert f"{len(data) - 100} bytes" in msg and f"room for {N - 4} points" in msg  # 28-byte records
    p.write_bytes(data[:150])  # the header itself is cut
    with pytest.raises(LasError, match="150 bytes, shorter than a LAS header"):
        read_info(p)


def patched(src, dst, offset, fmt, value):
    data = bytearray(src.read_bytes())
    struct.pack_into(fmt, data, offset, value)
    dst.write_bytes(bytes(data))
    return dst


def test_corrupt_headers_refused_not_hung(tmp_path):
    """Counts that laspy/lazrs would loop over or allocate for are checked first."""
    a, z = tmp_path / "a.las", tmp_path / "z.laz"
    write(a)
    write(z)
    # number of VLRs (uint32 at byte 100)
    with pytest.raises(LasError, match="4278190081 VLRs cannot fit"):
        read_info(patched(a, tmp_path / "v.las", 100, "<I", 0xFF000001))
    # laszip VLR item sizes not matching the point record
    with laspy.open(z) as r:
        laszip = next(v for v in r.header.vlrs if v.record_id == 22204).record_data_bytes()
        start = r.header.offset_to_point_data
    off = z.read_bytes().index(laszip)
    with pytest.raises(LasError, match="its items make"):
        read_info(patched(z, tmp_path / "i.laz", off + 36, "<H", 99))
    # LAZ chunk table: number of chunks (second uint32 of the table)
    table = struct.unpack_from("<q", z.read_bytes(), start)[0]
    with pytest.raises(LasError, match="chunks of 50000 points do not match"):
        read_info(patched(z, tmp_path / "c.laz", table + 4, "<I", 0xF0000000))
    with pytest.raises(LasError, match="chunk table offset"):
        read_info(patched(z, tmp_path / "o.laz", start, "<q", 10 ** 12))


def test_truncated_laz(tmp_path):
    p = tmp_path / "cut.laz"
    write(p, version="1.4", point_format=6)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(LasError) as e:
        read_strips([p])
    assert str(p) in str(e.value) and "truncated or corrupt" in str(e.value)


def test_point_format_0_refused(tmp_path):
    p = tmp_path / "f0.las"
    write_las(p, [1.0, 2.0], [1.0, 2.0], [1.0, 2.0], None, point_format=0)
    assert read_info(p).point_format == 0
    with pytest.raises(LasError) as e:
        read_strips([p])
    assert str(p) in str(e.value)
    assert "point format 0 has no GPS time; calibration needs each pulse's time" in str(e.value)
    with pytest.raises(LasError, match="point format 2 has no GPS time"):
        write_las(tmp_path / "f2.las", [1.0], [1.0], [1.0], [5.0], point_format=2)


def test_empty_strip(tmp_path):
    p = tmp_path / "empty.las"
    write_las(p, [], [], [], [], crs_wkt="EPSG:32632")
    assert read_info(p).point_count == 0
    with pytest.raises(LasError, match="holds no points"):
        read_strips([p])


def test_duplicate_strips(tmp_path):
    a = tmp_path / "a.las"
    write(a)
    with pytest.raises(LasError, match="the same file is given twice"):
        read_strips([a, tmp_path / "." / "a.las"])
    b = tmp_path / "copy_of_a.las"
    shutil.copy(a, b)
    with pytest.raises(LasError) as e:
        read_strips([a, b])
    assert "same content" in str(e.value) and str(b) in str(e.value) and str(a) in str(e.value)
    c = tmp_path / "c.las"
    write(c, seed=1)
    assert os.path.getsize(c) == os.path.getsize(a)       # the same size, another content
    assert [s.name for s in read_strips([a, c])] == ["a", "c"]


def test_files_of_different_sizes_are_not_hashed_for_duplicates(tmp_path, monkeypatch):
    from plugin.core.io import las as lasio

    a, b, c = tmp_path / "a.las", tmp_path / "b.las", tmp_path / "c.las"
    write(a)
    write_las(b, [1.0, 2.0, 3.0], [3.0, 4.0, 5.0], [5.0, 6.0, 7.0], [1.0, 2.0, 3.0], crs_wkt="EPSG:32632")
    shutil.copy(a, c)
    hashed = []
    monkeypatch.setattr(lasio, "_checksum", lambda p: hashed.append(p) or "same")
    lasio._check_duplicates([str(a), str(b)])
    assert hashed == []
    with pytest.raises(LasError, match="same content"):
        lasio._check_duplicates([str(a), str(b), str(c)])
    assert hashed == [str(a), str(c)]


def test_mixed_crs(tmp_path):
    a, b = tmp_path / "a.las", tmp_path / "b.las"
    write(a, crs_wkt="EPSG:32632")
    write(b, seed=1, crs_wkt="EPSG:25832")
    with pytest.raises(CrsError) as e:
        read_strips([a, b])
    msg = str(e.value)
    assert "different CRSs" in msg and "32632" in msg and "25832" in msg and "--crs" in msg
    strips = read_strips([a, b], crs="EPSG:25832")
    assert [epsg(s.crs_wkt) for s in strips] == ["25832", "25832"]
    # the same CRS written as different WKT texts is one CRS
    s = osr.SpatialReference()
    s.ImportFromEPSG(32632)
    write(b, seed=1, crs_wkt=s.ExportToPrettyWkt())
    assert len(read_strips([a, b])) == 2
    c = tmp_path / "c.las"
    write(c, seed=2, crs_wkt=None)
    with pytest.raises(CrsError, match="has no CRS while"):
        read_strips([a, c])


def test_no_crs(tmp_path):
    a = tmp_path / "a.las"
    write(a, crs_wkt=None)
    (s,) = read_strips([a])
    assert s.crs_wkt is None
    with pytest.raises(CrsError) as e:
        require_crs([s])
    assert "no CRS" in str(e.value) and "--crs EPSG:XXXX" in str(e.value) and "a" in str(e.value)
    assert same_crs(require_crs([s], "EPSG:32632"), "EPSG:32632")
    with pytest.raises(CrsError, match="cannot understand the CRS"):
        read_strips([a], crs="EPSG:not-a-code")


def test_split_by_point_source(tmp_path):
    a = tmp_path / "flight.laz"
    p = write(a, version="1.4", point_format=6)
    strips = read_strips([a], split_by_point_source=True)
    assert [s.name for s in strips] == ["flight#11", "flight#12"]
    assert [s.point_source_id for s in strips] == [11, 12]
    assert [s.n for s in strips] == [N // 3, N - N // 3]
    for s in strips:
        np.testing.assert_array_equal(s.point_source, s.point_source_id)
        np.testing.assert_array_equal(s.x, np.round(p["x"][s.index] - 500000.0, 3) + 500000.0)
        np.testing.assert_array_equal(s.gps_time, p["gps_time"][s.index])
    np.testing.assert_array_equal(np.concatenate([s.index for s in strips]), np.arange(N))


def test_same_stem_names(tmp_path):
    (tmp_path / "d1").mkdir()
    (tmp_path / "d2").mkdir()
    write(tmp_path / "d1" / "s.las")
    write(tmp_path / "d2" / "s.las", seed=1)
    write(tmp_path / "d2" / "s.laz", seed=2)
    names = [s.name for s in read_strips([tmp_path / "d1" / "s.las", tmp_path / "d2" / "s.las",
                                          tmp_path / "d2" / "s.laz"])]
    assert names == ["d1_s", "d2_s", "s.laz"]   # never a "/" (names make file names)


def test_progress_and_cancel(tmp_path):
    a = tmp_path / "a.las"
    write(a)
    seen = []

    class Rec(Progress):
        def report(self, fraction, message):
            seen.append(fraction)

    read_strips([a], progress=Rec(), chunk_size=500)
    assert len(seen) == 4 and seen[-1] == pytest.approx(1.0) and seen == sorted(seen)

    class Stop(Progress):
        def is_canceled(self):
            return True

    with pytest.raises(Cancelled):
        read_strips([a], progress=Stop(), chunk_size=500)


def test_write_las_overflow_and_bad_dims(tmp_path):
    p = tmp_path / "o.las"
    with pytest.raises(LasError) as e:
        write_las(p, [1.0, 3e6], [0.0, 0.0], [0.0, 0.0], [1.0, 2.0], offsets=(0.0, 0.0, 0.0))
    assert "overflows" in str(e.value) and "3000000.0" in str(e.value) and "offset" in str(e.value)
    with pytest.raises(LasError, match="cannot write dimension 'red'"):
        write_las(p, [1.0], [1.0], [1.0], [1.0], extra={"red": [1]})
    assert not p.exists() and not list(tmp_path.iterdir())


def test_pdal_backend_missing(tmp_path):
    try:
        import pdal  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("pdal is installed")
    p = tmp_path / "a.las"
    write(p)
    with pytest.raises(LasError, match="pdal Python module does not import"):
        read_strips([p], backend="pdal")
    (s,) = read_strips([p], backend="auto")  # auto falls back to laspy
    assert s.n == N
    with pytest.raises(LasError, match="not one of auto, pdal, laspy"):
        read_strips([p], backend="gdal")


def test_pdal_backend_matches_laspy(tmp_path):
    pytest.importorskip("pdal")
    for name, version, fmt in (("a.las", "1.2", 1), ("b.laz", "1.4", 6)):
        p = tmp_path / name
        write(p, version=version, point_format=fmt)
        (a,) = read_strips([p], backend="pdal")
        (b,) = read_strips([p], backend="laspy")
        for k in ("x", "y", "z", "gps_time", "intensity", "return_number", "classification", "point_source"):
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
        np.testing.assert_allclose(a.scan_angle_deg, b.scan_angle_deg, atol=1e-4)


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    d = tmp_path_factory.mktemp("pristine")
    out = {}
    for name, kw in (("a.las", {}), ("b.laz", {}), ("c.laz", dict(version="1.4", point_format=6))):
        write(d / name, **kw)
        out[name] = (d / name).read_bytes()
    return out


@pytest.mark.parametrize("name", ["a.las", "b.laz", "c.laz"])
def test_mutated_files_give_clear_errors(tmp_path, pristine, name):
    """Bytes overwritten in the header, VLRs, points or chunk table, or the file cut: the
    reader succeeds or raises LasError/CrsError, never anything else (nor hangs/aborts)."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    src = pristine[name]
    path = tmp_path / name

    @settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(st.integers(0, len(src) - 1), st.binary(min_size=1, max_size=8), st.booleans())
    def check(pos, chunk, cut):
        data = src[:pos] if cut else src[:pos] + chunk + src[pos + len(chunk):]
        path.write_bytes(data[: len(src)])
        try:
            read_strips([path])
        except (LasError, CrsError):
            pass

    check()


def test_a_new_process_reads_without_laspys_http_client_and_pyproj(tmp_path):
    """The command line's laspy comes without requests and pyproj (0.05-0.08 s of its start-up
    each); the file reads, its CRS's small transformations (the tiles' fits) run through osr,
    and both modules import afterwards as usual."""
    import os
    import subprocess
    import sys

    path = tmp_path / "a.las"
    write_las(path, [1.0, 2.0], [3.0, 4.0], [5.0, 6.0], [1.0, 2.0], crs_wkt="EPSG:32632")
    script = ("import sys\n"
              "from plugin.core.io.las import laspy_module, read_info\n"
              f"info = read_info({str(path)!r})\n"
              "from plugin.core.geo.crs import CrsTransformer\n"
              "crs = CrsTransformer(info.crs_wkt)\n"
              "crs.local([500000.0, 500100.0], [5200000.0, 5200100.0])\n"
              "print(info.point_count, 'requests' in sys.modules, 'pyproj' in sys.modules,\n"
              "      sys.modules['laspy'] is laspy_module())\n"
              "import requests, pyproj\n"
              "print(requests.__name__, pyproj.__name__)\n")
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    out = subprocess.run([sys.executable, "-c", script], cwd=root, capture_output=True, text=True, check=True,
                         env=dict(os.environ, PYTHONPATH=root))
    assert out.stdout.split() == ["2", "False", "False", "True", "requests", "pyproj"]


def test_mapped_records_are_the_files_records_window_by_window(tmp_path, monkeypatch):
    """The thinned read's records mapped from the file, a window per chunk (starts off the
    mapping granularity, a short last chunk, a file cut inside a record): byte for byte the
    records a plain read gives, and nothing beyond the file's end; where the file system
    refuses to map, the rest is read."""
    from plugin.core.io.las import mapped_records, record_chunks

    dtype = np.dtype([("X", "<i4"), ("t", "<f8"), ("pad", "V3")])       # 15-byte records
    rng = np.random.default_rng(2)
    body = rng.integers(0, 256, 1000 * dtype.itemsize + 7, dtype=np.uint8).tobytes()
    path = tmp_path / "records.bin"
    path.write_bytes(b"h" * 4099 + body)
    for total, chunk in ((1000, 97), (1000, 1000), (1000, 4096), (1003, 333), (10, 3)):
        got = list(mapped_records(path, 4099, total, dtype, chunk))
        with open(path, "rb") as fh:
            plain = list(record_chunks(fh, 4099, total, dtype.itemsize, chunk))
        assert [g.size for g in got] == [p.size // dtype.itemsize for p in plain]
        assert all(g.tobytes() == p.tobytes() and not g.flags.writeable for g, p in zip(got, plain))
        assert sum(g.size for g in got) == min(total, 1000)
    calls = []

    def refused(*args, **kwargs):          # a file system that cannot map: from the third chunk on
        calls.append(1)
        if len(calls) > 2:
            raise OSError(19, "No such device")
        return real(*args, **kwargs)

    import mmap

    real = mmap.mmap
    monkeypatch.setattr(mmap, "mmap", refused)
    got = list(mapped_records(path, 4099, 1003, dtype, 97))
    with open(path, "rb") as fh:
        plain = list(record_chunks(fh, 4099, 1003, dtype.itemsize, 97))
    assert len(calls) == 3 and [g.tobytes() for g in got] == [p.tobytes() for p in plain]


def test_a_laz_layer_size_damaged_is_refused_before_lazrs_reserves_it(tmp_path):
    """LAZ 1.4 (point formats 6-10) chunks begin with their layers' byte sizes, which lazrs
    reserves before reading them: one damaged to 4 GB took the process's memory (an abort, or
    the kernel's kill of QGIS). Each chunk's layers must end before the chunk table: a damaged
    size is refused by name, in a child process held to 2 GB (a regression crashes it, not the
    suite); an intact file of several chunks and extra bytes (PDAL's corpus has one) reads."""
    import subprocess
    import sys

    path = tmp_path / "six.laz"
    write(path, version="1.4", point_format=6)
    data = bytearray(path.read_bytes())
    with laspy.open(path) as r:
        start, record = int(r.header.offset_to_point_data), int(r.header.point_format.size)
    first = start + 8 + record + 4            # the first chunk's first layer size
    struct.pack_into("<I", data, first + 4 * 3, 0xFFFFFFF0)
    bad = tmp_path / "damaged.laz"
    bad.write_bytes(bytes(data))
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30)); "
            "from plugin.core.io.las import read_strips; from plugin.core.errors import LasError\n"
            "try:\n    read_strips([sys.argv[1]]); print('read')\n"
            "except LasError as e:\n    print('refused:', e)")
    out = subprocess.run([sys.executable, "-c", code, str(bad)], capture_output=True, text=True, timeout=120,
                         cwd=os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    assert out.returncode == 0, out.stderr[-2000:]
    assert "refused:" in out.stdout and "corrupt LAZ: chunk 1 of" in out.stdout and "damaged.laz" in out.stdout
    (s,) = read_strips([path])
    assert s.n == N
    from tests.io.test_corpus import CORPUS

    corpus = os.path.join(CORPUS, "laz", "las_with_several_extra_byte_bloc.laz")
    if os.path.exists(corpus):
        assert sum(x.n for x in read_strips([corpus])) > 0
