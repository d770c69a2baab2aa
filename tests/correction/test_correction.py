"""correct_strip: round trip against known true points, everything but X/Y/Z kept, safe writing."""

import errno
import os
from types import SimpleNamespace

import laspy
import numpy as np
import pytest
from plugin.core.correction.engine import correct_strip
from plugin.core.errors import Cancelled, LasError, OutputError, TrajectoryError
from plugin.core.geo.crs import CrsTransformer
from plugin.core.geo.rotations import r_b2n, r_n2e
from plugin.core.geo.sensor import forward_ecef, inverse_ecef, reapply_shift
from plugin.core.geo.trajectory_correction import TrajectoryCorrection
from plugin.core.io.staging import partial_path
from plugin.core.progress import Progress
from tests.conftest import sha256
from tests.correction.conftest import (
    APRIORI,
    APRIORI_X,
    CRS,
    FRAME,
    GPS_WEEK,
    NEW_X,
    TRUE,
    TRUE2,
    Line,
    flight,
    georef,
    make_las,
    observe,
    rough_flight,
    week_seconds,
)


def vlr_key(v):
    data = v.record_data_bytes() if hasattr(v, "record_data_bytes") else bytes(v.record_data)
    return (v.user_id, v.record_id, v.description, data)


def assert_same_except_xyz(a_path, b_path):
    a, b = laspy.read(a_path), laspy.read(b_path)
    assert a.header.point_count == b.header.point_count
    assert a.point_format.id == b.point_format.id
    assert list(a.point_format.dimension_names) == list(b.point_format.dimension_names)
    for name in a.point_format.dimension_names:
        if name not in ("X", "Y", "Z"):
            assert np.array_equal(np.asarray(a[name]), np.asarray(b[name])), name
    ha, hb = a.header, b.header
    for attr in ("version", "system_identifier", "generating_software", "creation_date", "file_source_id",
                 "uuid", "point_count"):
        assert getattr(ha, attr) == getattr(hb, attr), attr
    assert ha.global_encoding.value == hb.global_encoding.value
    assert np.array_equal(ha.scales, hb.scales)
    assert np.array_equal(ha.number_of_points_by_return, hb.number_of_points_by_return)
    keep = [v for v in ha.vlrs if v.user_id != "laszip encoded"]
    assert [vlr_key(v) for v in keep] == [vlr_key(v) for v in hb.vlrs if v.user_id != "laszip encoded"]
    assert [vlr_key(v) for v in (ha.evlrs or [])] == [vlr_key(v) for v in (hb.evlrs or [])]
    assert [v.string for v in hb.vlrs if isinstance(v, laspy.vlrs.known.WktCoordinateSystemVlr)] == [CRS.wkt]
    return a, b


def check_bounds(las):
    xyz = np.column_stack([las.x, las.y, las.z])
    assert np.allclose(las.header.mins, xyz.min(axis=0), atol=1e-9)
    assert np.allclose(las.header.maxs, xyz.max(axis=0), atol=1e-9)


@pytest.mark.parametrize("version,fmt,compress,adjusted", [
    ("1.2", 1, False, False), ("1.2", 3, False, True), ("1.4", 6, False, True), ("1.4", 6, True, False),
    ("1.2", 1, True, False)])
def test_round_trip_recovers_the_true_points(tmp_path, version, fmt, compress, adjusted):
    rng = np.random.default_rng(fmt + 10 * compress)
    traj, t, truth, las_xyz = flight(rng)
    gps = t - 1e9 + 604800 * GPS_WEEK if adjusted else t
    ext = ".laz" if compress else ".las"
    src = tmp_path / f"in{ext}"
    make_las(src, las_xyz, gps, rng, version, fmt, compress, adjusted=adjusted)
    before = sha256(src)
    out = tmp_path / "out" / f"in{ext}"
    out.parent.mkdir()
    to_week = (lambda x: x + 1e9 - 604800 * GPS_WEEK) if adjusted else week_seconds
    res = correct_strip(src, out, traj.interpolate, to_week, APRIORI, TRUE, CRS)
    assert sha256(src) == before
    assert res["n_points"] == res["n_changed"] == t.size and res["n_outside"] == 0
    assert not res["offset_changed"] and res["compressed"] == compress
    inp, cor = assert_same_except_xyz(src, out)
    assert cor.header.are_points_compressed == compress
    xyz_in = np.column_stack([inp.x, inp.y, inp.z])
    xyz = np.column_stack([cor.x, cor.y, cor.z])
    err_in = np.abs(xyz_in - truth)
    err = np.abs(xyz - truth)
    # the inputs are decimetres off; the corrected points carry only the two quantisations
    # (input and output, half a 1 mm step each, the first slightly rotated by the correction)
    assert np.sqrt(np.mean(err_in ** 2)) > 0.3
    assert err.max() <= 1.0e-3 + 1e-5
    assert np.sqrt(np.mean(err ** 2)) < 0.5e-3
    shift = np.linalg.norm(xyz - xyz_in, axis=1)
    assert abs(res["shift_rms_m"] - np.sqrt(np.mean(shift ** 2))) < 2e-3
    assert abs(res["shift_max_m"] - shift.max()) < 2e-3
    check_bounds(cor)
    assert np.array_equal(cor.header.offsets, inp.header.offsets)
    assert not os.path.exists(partial_path(out))


def test_same_sensor_leaves_every_integer_unchanged(tmp_path):
    rng = np.random.default_rng(5)
    traj, t, _truth, las_xyz = flight(rng, n=3000)
    src, out = tmp_path / "a.las", tmp_path / "b.las"
    make_las(src, las_xyz, t, rng)
    res = correct_strip(src, out, traj.interpolate, week_seconds, APRIORI, APRIORI, CRS)
    a, b = laspy.read(src), laspy.read(out)
    for ax in "XYZ":
        assert np.array_equal(np.asarray(a[ax]), np.asarray(b[ax]))
    assert res["shift_max_m"] < 1e-6 and res["n_changed"] == 3000


def test_small_chunks_give_the_same_file(tmp_path):
    rng = np.random.default_rng(6)
    traj, t, _truth, las_xyz = flight(rng, n=5000)
    src = tmp_path / "in.las"
    make_las(src, las_xyz, t, rng, "1.4", 6)
    one, many = tmp_path / "one.las", tmp_path / "many.las"
    correct_strip(src, one, traj.interpolate, week_seconds, APRIORI, TRUE, CRS)
    correct_strip(src, many, traj.interpolate, week_seconds, APRIORI, TRUE, CRS, chunk_size=777)
    assert sha256(one) == sha256(many)
    zin, zout = tmp_path / "in.laz", tmp_path / "out.laz"
    make_las(zin, las_xyz, t, rng, "1.4", 6, compress=True)
    correct_strip(zin, zout, traj.interpolate, week_seconds, APRIORI, TRUE, CRS, chunk_size=999)
    a, b = laspy.read(one), laspy.read(zout)
    for ax in "XYZ":
        assert np.array_equal(np.asarray(a[ax]), np.asarray(b[ax]))


def test_laz_to_las_on_request_and_points_outside_the_trajectory(tmp_path):
    rng = np.random.default_rng(7)
    traj, t, truth, las_xyz = flight(rng, n=4000)
    short = Line(traj.h0, traj.t0, traj.t0 + 12.0)  # covers 60 % of the strip
    src = tmp_path / "in.laz"
    make_las(src, las_xyz, t, rng, compress=True)
    out = tmp_path / "out.las"
    res = correct_strip(src, out, short.interpolate, week_seconds, APRIORI, TRUE, CRS, laz=False)
    inside = t <= short.t1
    assert res["n_outside"] == int((~inside).sum()) and res["n_changed"] == int(inside.sum())
    a, b = laspy.read(src), laspy.read(out)
    assert not b.header.are_points_compressed
    for ax in "XYZ":
        assert np.array_equal(np.asarray(a[ax])[~inside], np.asarray(b[ax])[~inside])
    xyz = np.column_stack([b.x, b.y, b.z])[inside]
    assert np.abs(xyz - truth[inside]).max() <= 1.0e-3 + 1e-5
    never = Line(traj.h0, 0.0, 10.0)
    with pytest.raises(TrajectoryError, match="none of its 4000 points"):
        correct_strip(src, tmp_path / "never.laz", never.interpolate, week_seconds, APRIORI, TRUE, CRS)
    assert not os.path.exists(tmp_path / "never.laz") and not os.path.exists(partial_path(tmp_path / "never.laz"))


def test_point_source_subsets_and_per_source_models(tmp_path):
    rng = np.random.default_rng(8)
    traj1, t1, truth1, las1 = flight(rng, n=2000, heading=np.radians(30.0))
    traj2 = Line(np.radians(210.0), 2000.0, 2020.0, start=(300.0, 300.0))
    t2 = np.sort(rng.uniform(traj2.t0, traj2.t1, 2000))
    rho, theta, st = observe(traj2, t2, rng)
    truth2, las2 = georef(st, rho, theta, TRUE2), georef(st, rho, theta, APRIORI)

    def interpolate(t):  # one trajectory file holding both lines
        a, b = traj1.interpolate(t), traj2.interpolate(t)
        use_b = t >= 1500.0
        return SimpleNamespace(**{k: np.where(use_b if np.ndim(getattr(a, k)) == 1 else use_b[:, None],
                                              getattr(b, k), getattr(a, k))
                                  for k in ("lat", "lon", "h", "pos_ecef", "roll", "pitch", "heading", "valid")})

    t = np.concatenate([t1, t2])
    psid = np.repeat([1, 2], 2000)
    src = tmp_path / "both.las"
    make_las(src, np.vstack([las1, las2]), t, rng, psid=psid)
    only1 = tmp_path / "only1.las"
    res = correct_strip(src, only1, interpolate, week_seconds, APRIORI, TRUE, CRS, point_source_id=1)
    assert res["n_selected"] == res["n_changed"] == 2000
    a, b = laspy.read(src), laspy.read(only1)
    for ax in "XYZ":
        assert np.array_equal(np.asarray(a[ax])[2000:], np.asarray(b[ax])[2000:])
    assert np.abs(np.column_stack([b.x, b.y, b.z])[:2000] - truth1).max() <= 1.0e-3 + 1e-5
    both = tmp_path / "both_out.las"
    offset = np.array([0.0, 0.0, 0.25])
    res = correct_strip(src, both, interpolate, week_seconds, APRIORI, {1: TRUE, 2: TRUE2}, CRS,
                        corrections={2: TrajectoryCorrection.constant(position=offset)}, frame=FRAME)
    assert res["n_changed"] == 4000
    c = laspy.read(both)
    xyz = np.column_stack([c.x, c.y, c.z])
    assert np.abs(xyz[:2000] - truth1).max() <= 1.0e-3 + 1e-5
    # the 25 cm up in frame L is 25 cm of ellipsoidal height here (the block is 1 km across)
    d = xyz[2000:] - truth2
    assert np.abs(d[:, 2] - 0.25).max() < 1.5e-3 and np.abs(d[:, :2]).max() < 1.5e-3


@pytest.mark.parametrize("compress", [False, True])
def test_a_dual_channel_strip_is_corrected_one_channel_at_a_time(tmp_path, compress):
    """Two scanners in one file (channels 0 and 1 interleaved, each its own bore-sight): each
    channel's correction changes its points only and copies the other's bytes; the two in turn
    put every point where the truth is."""
    rng = np.random.default_rng(12)
    traj, t, _, _ = flight(rng, n=4000)
    rho, theta, st = observe(traj, t, rng)
    channel = (np.arange(t.size) % 2).astype(np.uint8)
    truth = np.where(channel[:, None] == 0, georef(st, rho, theta, TRUE), georef(st, rho, theta, TRUE2))
    ext = ".laz" if compress else ".las"
    src = tmp_path / f"dual{ext}"
    make_las(src, georef(st, rho, theta, APRIORI), t, rng, version="1.4", fmt=6, compress=compress)
    las = laspy.read(src)
    las.scanner_channel = channel
    las.write(str(src), do_compress=compress)
    first, both = tmp_path / f"ch0{ext}", tmp_path / f"both{ext}"
    res = correct_strip(src, first, traj.interpolate, week_seconds, APRIORI, TRUE, CRS, scanner_channel=0)
    assert res["n_points"] == 4000 and res["n_selected"] == res["n_changed"] == 2000
    a, b = laspy.read(src), laspy.read(first)
    other = channel == 1
    assert np.array_equal(a.points.array[other], b.points.array[other])     # channel 1's records as they were
    assert np.array_equal(np.asarray(b.scanner_channel), channel)
    correct_strip(first, both, traj.interpolate, week_seconds, APRIORI, TRUE2, CRS, scanner_channel=1)
    c = laspy.read(both)
    assert np.abs(np.column_stack([c.x, c.y, c.z]) - truth).max() <= 1.0e-3 + 1e-5
    before = laspy.read(first)
    assert np.array_equal(np.asarray(c.X)[~other], np.asarray(before.X)[~other])
    make_las(tmp_path / "one.las", truth, t, rng)
    with pytest.raises(LasError, match="point format 1 names no scanner channel"):
        correct_strip(tmp_path / "one.las", tmp_path / "x.las", traj.interpolate, week_seconds, APRIORI, TRUE, CRS,
                      scanner_channel=0)


def test_offsets_move_when_the_corrected_coordinates_do_not_fit(tmp_path):
    rng = np.random.default_rng(9)
    traj, t, truth, las_xyz = flight(rng, n=2000)
    # integers within 20 cm of the int32 limit: the ~1 m correction would overflow
    off = las_xyz.max(axis=0) - (2 ** 31 - 1 - 200) * 0.001
    src, out = tmp_path / "edge.las", tmp_path / "out.las"
    make_las(src, las_xyz, t, rng, offsets=off)
    assert np.asarray(laspy.read(src).X).max() > 2 ** 31 - 300
    res = correct_strip(src, out, traj.interpolate, week_seconds, APRIORI, TRUE, CRS)
    assert res["offset_changed"]
    b = laspy.read(out)
    assert not np.array_equal(b.header.offsets, off)
    steps = (b.header.offsets - off) / 0.001
    assert np.allclose(steps, np.round(steps), atol=1e-3)  # moved by whole scale steps
    assert np.abs(np.column_stack([b.x, b.y, b.z]) - truth).max() <= 1.0e-3 + 1e-5
    assert_same_except_xyz(src, out)


class CancelAfterFirst(Progress):
    def __init__(self):
        super().__init__()
        self.updates = 0

    def report(self, fraction, message):
        self.updates += 1

    def is_canceled(self):
        return self.updates >= 1


def test_cancel_in_the_middle_leaves_nothing(tmp_path):
    rng = np.random.default_rng(10)
    traj, t, _truth, las_xyz = flight(rng, n=5000)
    src = tmp_path / "in.laz"
    make_las(src, las_xyz, t, rng, "1.4", 6, compress=True)
    before = sha256(src)
    out = tmp_path / "out" / "in.laz"
    out.parent.mkdir()
    prog = CancelAfterFirst()
    with pytest.raises(Cancelled, match="partial in.laz was removed"):
        correct_strip(src, out, traj.interpolate, week_seconds, APRIORI, TRUE, CRS, chunk_size=1000,
                      progress=prog)
    assert prog.updates == 1
    assert os.listdir(out.parent) == []
    assert sha256(src) == before


def _disk_full(tmp_path, seed, name, fill, **make):
    """correct_strip into a folder where ``fill(partial path)`` makes the writes fail: an
    OutputError saying the disk is full, nothing left beside, the input untouched."""
    rng = np.random.default_rng(seed)
    traj, t, _truth, las_xyz = flight(rng, n=3000)
    src = tmp_path / name
    make_las(src, las_xyz, t, rng, **make)
    before = sha256(src)
    out = tmp_path / "out" / name
    out.parent.mkdir()
    fill(partial_path(out))
    with pytest.raises(OutputError, match="disk full"):
        correct_strip(src, out, traj.interpolate, week_seconds, APRIORI, TRUE, CRS, chunk_size=1000)
    assert os.listdir(out.parent) == []
    assert sha256(src) == before


def test_disk_full_is_an_output_error_and_leaves_nothing(tmp_path, monkeypatch):
    from plugin.core.correction.rawlas import _RecordingFile

    calls = {"n": 0}
    real = _RecordingFile.write

    def full(self, b):  # the file system refuses the second chunk (header, chunk 1, chunk 2)
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, b)

    monkeypatch.setattr(_RecordingFile, "write", full)
    _disk_full(tmp_path, 11, "in.las", lambda partial: None)


def test_a_really_full_disk(tmp_path):
    # every write fails with ENOSPC
    _disk_full(tmp_path, 14, "in.laz", lambda partial: os.symlink("/dev/full", partial),
               version="1.4", fmt=6, compress=True)


def test_refuses_to_write_into_the_input(tmp_path):
    rng = np.random.default_rng(12)
    traj, t, _truth, las_xyz = flight(rng, n=500)
    src = tmp_path / "in.las"
    make_las(src, las_xyz, t, rng)
    before = sha256(src)
    with pytest.raises(OutputError, match="is the input file itself"):
        correct_strip(src, tmp_path / "." / "in.las", traj.interpolate, week_seconds, APRIORI, TRUE, CRS)
    os.link(src, tmp_path / "hard.las")
    with pytest.raises(OutputError, match="is the input file itself"):
        correct_strip(src, tmp_path / "hard.las", traj.interpolate, week_seconds, APRIORI, TRUE, CRS)
    assert sha256(src) == before


def test_unwritable_folder_is_an_output_error(tmp_path):
    rng = np.random.default_rng(13)
    traj, t, _truth, las_xyz = flight(rng, n=500)
    src = tmp_path / "in.las"
    make_las(src, las_xyz, t, rng)
    # /sys refuses new files even to root; a folder without write permission does for others
    with pytest.raises(OutputError, match="not allowed to write"):
        correct_strip(src, "/sys/in.las", traj.interpolate, week_seconds, APRIORI, TRUE, CRS)
    assert not os.path.exists("/sys/in.las")
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        try:
            with pytest.raises(OutputError, match="not allowed to write"):
                correct_strip(src, ro / "in.las", traj.interpolate, week_seconds, APRIORI, TRUE, CRS)
        finally:
            ro.chmod(0o755)
        assert os.listdir(ro) == []


def reference_path(xyz, st, apriori, new, crs):
    """The reference: exact PROJ to ECEF, inverse_ecef, forward_ecef with the along-track residual
    along the new scanner x axis, exact PROJ back. (N, 3) CRS coordinates and the ECEF shifts."""
    p = crs.to_ecef(xyz[:, 0], xyz[:, 1], xyz[:, 2])
    att = (st.roll, st.pitch, st.heading)
    rho, theta, along = inverse_ecef(p, st.pos_ecef, st.lat, st.lon, *att, apriori)
    q = forward_ecef(st.pos_ecef, st.lat, st.lon, *att, rho, theta, new)
    vb = along[:, None] * new.r_scanner_to_body()[:, 0]
    q += np.einsum("nij,nj->ni", r_n2e(st.lat, st.lon), np.einsum("nij,nj->ni", r_b2n(*att), vb))
    return np.column_stack(crs.from_ecef(q)), q - p


def test_reapply_shift_is_the_reference_model():
    rng = np.random.default_rng(20)
    traj, t, _truth, las_xyz = flight(rng, n=4000)
    st = traj.interpolate(t)
    p = CRS.to_ecef(las_xyz[:, 0], las_xyz[:, 1], las_xyz[:, 2])
    _, ref = reference_path(las_xyz, st, APRIORI_X, NEW_X, CRS)
    along = inverse_ecef(p, st.pos_ecef, st.lat, st.lon, st.roll, st.pitch, st.heading, APRIORI_X)[2]
    assert np.abs(along).max() > 0.1   # the a priori model does not fit: residuals are carried over
    for apriori, new in ((APRIORI_X, NEW_X), (APRIORI, TRUE), (NEW_X, APRIORI)):
        _, ref = reference_path(las_xyz, st, apriori, new, CRS)
        shift = reapply_shift(p, st.pos_ecef, st.lat, st.lon, st.roll, st.pitch, st.heading, apriori, new)
        assert np.linalg.norm(ref, axis=1).min() > 0.01
        assert np.abs(shift - ref).max() < 1e-8
    same = reapply_shift(p, st.pos_ecef, st.lat, st.lon, st.roll, st.pitch, st.heading, APRIORI_X, APRIORI_X)
    assert np.abs(same).max() < 1e-11


@pytest.mark.parametrize("crs_def,scales", [("EPSG:32632", (0.001, 0.001, 0.001)), ("EPSG:4326", (1e-8, 1e-8, 0.001))])
def test_fast_path_agrees_with_the_reference_path(tmp_path, crs_def, scales):
    from plugin.core.correction.exact import shifted
    from plugin.core.correction.localmodel import Change

    rng = np.random.default_rng(21)
    traj, t, _truth, las_xyz = flight(rng, n=5000)
    crs = CrsTransformer(crs_def)
    xyz = np.column_stack(crs.from_ecef(CRS.to_ecef(*las_xyz.T)))
    st = traj.interpolate(t)
    ref, ref_shift = reference_path(xyz, st, APRIORI_X, NEW_X, crs)
    x, y, z, length = shifted(xyz[:, 0], xyz[:, 1], xyz[:, 2], st, Change(APRIORI_X, NEW_X), crs)
    assert np.abs(length - np.linalg.norm(ref_shift, axis=1)).max() < 1e-8
    # far below the 0.1 mm asked for (metres; a geographic CRS's x, y are degrees)
    assert np.hypot(x - ref[:, 0], y - ref[:, 1]).max() * crs.unit_m < 1e-7
    assert np.abs(z - ref[:, 2]).max() < 1e-7
    # in the file every coordinate is the reference's, rounded (but within 1e-7 m of a tie)
    src, out = tmp_path / "in.las", tmp_path / "out.las"
    make_las(src, xyz, t, rng, scales=scales, crs_wkt=crs.wkt, offsets=np.floor(xyz.min(axis=0)))
    inp = laspy.read(src)
    ref, _ = reference_path(np.column_stack([inp.x, inp.y, inp.z]), st, APRIORI_X, NEW_X, crs)
    for method, tol_m, share in (("exact", 1e-7, 0.999), ("fast", 1e-6, 0.998)):
        res = correct_strip(src, out, traj.interpolate, week_seconds, APRIORI_X, NEW_X, crs, method=method)
        assert res["method"] == method
        cor = laspy.read(out)
        steps = (ref - cor.header.offsets) / cor.header.scales
        got = np.column_stack([np.asarray(cor.X), np.asarray(cor.Y), np.asarray(cor.Z)])
        # exact: every coordinate is the reference's, rounded (but within 1e-7 m of a tie);
        # fast (the local model): within a micrometre of the reference before rounding
        tie = np.array([tol_m / crs.unit_m, tol_m / crs.unit_m, tol_m]) / cor.header.scales
        assert np.all(np.abs(got - steps) <= 0.5 + tie), method
        assert np.mean(got == np.round(steps)) > share, method


def test_the_output_depends_on_nothing_but_the_points(tmp_path, monkeypatch):
    """Exact chain: threads, chunks and the CRS backend change no byte; other tiles no more
    than a rare tie."""
    from functools import partial

    from plugin.core.correction import engine
    from plugin.core.geo import crs as crs_module

    correct = partial(correct_strip, method="exact")
    rng = np.random.default_rng(22)
    traj, t, _truth, las_xyz = flight(rng, n=6000)
    src, ref = tmp_path / "in.las", tmp_path / "ref.las"
    make_las(src, las_xyz, t, rng, "1.4", 6)
    correct(src, ref, traj.interpolate, week_seconds, APRIORI_X, NEW_X, CRS, threads=1)
    osr = CrsTransformer(CRS.wkt, backend="osr")
    for k, (crs, kw) in enumerate([(CRS, dict(threads=2)), (CRS, dict(threads=3, chunk_size=1001)),
                                   (osr, dict(threads=2, chunk_size=2500))]):
        out = tmp_path / f"out{k}.las"
        correct(src, out, traj.interpolate, week_seconds, APRIORI_X, NEW_X, crs, **kw)
        assert sha256(out) == sha256(ref), (crs.backend, kw)
    # blocks of 64 points on 250 m tiles: most blocks fall on two tiles or more
    monkeypatch.setattr(engine, "BLOCK", 64)
    monkeypatch.setattr(crs_module, "TILE_M", 250.0)
    small = CrsTransformer(CRS.wkt)
    out = tmp_path / "small_tiles.las"
    correct(src, out, traj.interpolate, week_seconds, APRIORI_X, NEW_X, small, threads=2, chunk_size=999)
    assert len(small._tiles) > 12 and all(m is not None for m in small._tiles.values())
    a, b = laspy.read(ref), laspy.read(out)
    for ax in "XYZ":
        assert np.abs(np.asarray(a[ax]).astype(np.int64) - np.asarray(b[ax])).max() <= 1
        assert np.mean(np.asarray(a[ax]) != np.asarray(b[ax])) < 1e-3


def test_the_time_check_counts_every_kind_of_bad_time_over_the_chunks():
    """Chunks whose times are all finite pass on their minimum and maximum; a NaN, a +inf or a
    -inf alone in a chunk is counted, with the index of the first in the file."""
    from plugin.core.correction.engine import _TimeCheck

    records = np.zeros(1000, [("X", "<i4"), ("gps_time", "<f8")])       # strided, as the chunks are
    t = records["gps_time"]
    t[:] = np.linspace(0, 10, t.size)
    check = _TimeCheck()
    check.count(t[:100])
    for k, bad in ((150, np.inf), (420, -np.inf), (777, np.nan)):
        t[k] = bad
    for a in range(100, 1000, 300):
        check.count(t[a:a + 300])
    check.count(t[:0])
    assert (check.seen, check.bad, check.nan, check.first) == (1000, 3, 1, 150)
    clean = _TimeCheck()
    clean.count(np.linspace(0, 1, 50))
    clean.check("x.las")
    with pytest.raises(LasError, match=r"3 of 1,000 points .* \(1 NaN, 2 infinite; the first is point 150\)"):
        check.check("x.las")
    # the blocks count on the pool's threads, in any order, from their first point's index;
    # their week seconds (finite where the times are) give the quick sum
    blocks = _TimeCheck()
    for a in (700, 100, 0, 400):
        part = t[a:a + 300] if a else t[:100]
        blocks.count(part, a, np.asarray(part) - 5.0)
    assert (blocks.seen, blocks.bad, blocks.nan, blocks.first) == (1000, 3, 1, 150)


def test_the_blocks_count_bad_times_with_their_index_in_the_file(tmp_path):
    """NaN and infinite GPS times in several chunks, computed on two threads: the file is refused
    with the count of each kind and the index of the first in the file (not in its chunk)."""
    rng = np.random.default_rng(8)
    traj, t, _truth, xyz = rough_flight(rng, n=5000)
    t = t.copy()
    t[[1234, 3100]], t[[2222, 4800]] = np.nan, np.inf
    src = tmp_path / "bad_times.las"
    make_las(src, xyz, t, rng)
    with pytest.raises(LasError, match=r"4 of 5,000 points .* \(2 NaN, 2 infinite; the first is point 1,234\)"):
        correct_strip(src, tmp_path / "out.las", traj.interpolate, week_seconds, APRIORI_X, NEW_X, CRS, threads=2,
                      chunk_size=1000)
    assert not (tmp_path / "out.las").exists()
