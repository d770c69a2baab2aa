"""Issue 8 at the command line: every bad input is met with a message that names the file, the
value and what to do, a non-zero exit status (2 for StripCal errors, 130 cancelled), inputs
left byte-identical and no partial output (the output folder absent, or holding only the
complete results it held before).

Files are made in each test from the simulator's small flight (thinned: ``tiny``) or with
write_las / write_sbet; the CLI runs in-process through ``plugin.cli.main``.
"""

import errno
import json
import os
import shutil
from types import SimpleNamespace

import laspy
import numpy as np
import pytest

from plugin import cli
from plugin.core.errors import Cancelled
from plugin.core.io import las as lasio
from plugin.workflow import pipeline
from tests.conftest import bad_sbet, recording_progress, sbet_records, sha256, write_sbet_records

WEEK = 604800
PARTIAL_MARKS = (".stripcal-staging-", ".stripcal-partial-", ".partial", ".part", ".tmp-")


# --- helpers -------------------------------------------------------------------------------------
def rewrite(src, dst, every=1, crs="keep", offsets=None, dx=0.0, point_format=1, adjusted=False, n=None):
    """A LAS copy of ``src`` made with write_las: every ``every``-th point (or the first ``n``),
    another CRS (None: none), offsets, x shifted by ``dx``, another point format, or the GPS time
    turned into adjusted standard time (global-encoding bit 0 set)."""
    (s,) = lasio.read_strips([src])
    sel = np.arange(0, s.n, every)[:n]
    t = s.gps_time[sel]
    if adjusted:
        t = t + 2300 * WEEK - 1e9
    extra = {"intensity": s.intensity[sel], "return_number": s.return_number[sel],
             "number_of_returns": s.number_of_returns[sel], "classification": s.classification[sel],
             "point_source_id": s.point_source[sel]}
    lasio.write_las(dst, s.x[sel] + dx, s.y[sel], s.z[sel], None if point_format in (0, 2) else t,
                    s.scan_angle_deg[sel], point_format=point_format, extra=extra, offsets=offsets,
                    crs_wkt=s.crs_wkt if crs == "keep" else crs, global_encoding=int(adjusted),
                    creation=(s.info.creation_year, s.info.creation_doy))
    return str(dst)


def leftovers(root):
    """Partial files or staging folders anywhere under root."""
    bad = []
    for folder, dirs, files in os.walk(root):
        bad += [os.path.join(folder, n) for n in dirs + files if any(m in n for m in PARTIAL_MARKS)]
    return bad


def listing(folder):
    """{relative path: sha256} of every file under folder."""
    out = {}
    for root, _dirs, files in os.walk(folder):
        for f in files:
            p = os.path.join(root, f)
            out[os.path.relpath(p, folder)] = sha256(p)
    return out


def assert_no_output(out, root, before=None):
    """No partial file under root, and ``out`` absent (before=None) or exactly as before."""
    assert not leftovers(root), leftovers(root)
    if before is None:
        assert not os.path.exists(out), listing(out) if os.path.isdir(out) else out
    else:
        assert listing(out) == before


def run(capsys, *argv):
    """cli.main in-process: (exit status, stderr, stdout)."""
    code = cli.main([str(a) for a in argv])
    cap = capsys.readouterr()
    return code, cap.err, cap.out


def words_in(text, *words):
    missing = [w for w in words if w not in text]
    assert not missing, f"{missing} not in: {text}"


@pytest.fixture(scope="module")
def tiny(sim_small, tmp_path_factory):
    """The small flight thinned to every third point (~15,000 points per strip: calibrate runs
    through in seconds) with its SBET and set-up (config.json) in a folder of its own."""
    d = tmp_path_factory.mktemp("tiny")
    strips = [rewrite(s, d / os.path.basename(s), every=3) for s in sim_small.strips]
    traj = shutil.copy(sim_small.trajectory, d / "trajectory.out")
    with open(sim_small.config, encoding="utf-8") as fh:
        cfg = json.load(fh)
    cfg.update(strips=[os.path.basename(s) for s in strips], trajectory="trajectory.out")
    del cfg["out"]
    config = d / "config.json"
    config.write_text(json.dumps(cfg, indent=1))
    files = strips + [str(traj), str(config)]
    return SimpleNamespace(dir=str(d), strips=strips, trajectory=str(traj), config=str(config),
                           cfg=cfg, sums={f: sha256(f) for f in files}, sim=sim_small)


@pytest.fixture
def unchanged(tiny, sim_small):
    """Asserts after the test that the shared inputs (tiny and the fixture's files) are untouched."""
    fixture = {f: sha256(f) for f in list(sim_small.strips) + [sim_small.trajectory]}
    yield
    assert {f: sha256(f) for f in tiny.sums} == tiny.sums
    assert {f: sha256(f) for f in fixture} == fixture


@pytest.fixture
def indir(tmp_path):
    """The test's input folder (outputs go beside it: StripCal never writes into an input folder)."""
    d = tmp_path / "in"
    d.mkdir()
    return d


def calibrate(tiny, out, *extra):
    return [str(a) for a in ("calibrate", "--quiet", "--config", tiny.config, "--out", out, *extra)]


def calibration_json(tmp_path):
    """A calibration.json as calibrate writes it (the sections apply reads): the simulator's a
    priori model and its true errors as the estimate."""
    from plugin.core.geo.sensor import SensorModel
    from plugin.workflow.calibration_file import sensor_json

    apriori = SensorModel.from_degrees(lever_arm=[0.2, 0.0, -0.3])
    est = SensorModel.from_degrees(lever_arm=[0.2, 0.0, -0.3], boresight_deg=[0.05, -0.08, 0.12], range_bias=0.06)
    path = tmp_path / "calibration" / "calibration.json"
    path.parent.mkdir()
    path.write_text(json.dumps({"sensor_apriori": sensor_json(apriori), "sensor_estimated": sensor_json(est)}))
    return str(path)


def apply_args(tiny, cal, out, strips, *extra):
    return ["apply", "--quiet", "--calibration", cal, "--strips", *strips, "--trajectory", tiny.trajectory,
            "--out", out, *extra]


def ints(path):
    las = laspy.read(path)
    return np.column_stack([np.asarray(las.X), np.asarray(las.Y), np.asarray(las.Z)]), las


# --- LAS ------------------------------------------------------------------------------------------
def test_not_a_las_file(tiny, tmp_path, indir, capsys, unchanged):
    bad = indir / "notes.las"
    bad.write_text("x,y,z\n1,2,3\n")
    before = sha256(bad)
    out = tmp_path / "out"
    code, err, _ = run(capsys, *calibrate(tiny, out, "--strips", tiny.strips[0], bad))
    assert code == 2
    words_in(err, str(bad), "not a LAS/LAZ file", "b'x,y,'", "b'LASF'")
    assert sha256(bad) == before
    assert_no_output(out, tmp_path)


def test_truncated_las(tiny, tmp_path, indir, capsys, unchanged):
    cut = indir / "cut.las"
    data = open(tiny.strips[1], "rb").read()
    cut.write_bytes(data[:-1000])
    before = sha256(cut)
    n = laspy.open(tiny.strips[1]).header.point_count
    out = tmp_path / "out"
    code, err, _ = run(capsys, *calibrate(tiny, out, "--strips", tiny.strips[0], cut))
    assert code == 2
    words_in(err, str(cut), "truncated", f"header claims {n} points", f"{len(data) - 1000} bytes",
             "copy the file again")
    assert sha256(cut) == before
    assert_no_output(out, tmp_path)


def test_las_without_gps_time(tiny, tmp_path, indir, capsys, unchanged):
    f0 = rewrite(tiny.strips[1], indir / "format0.las", point_format=0)
    before = sha256(f0)
    out = tmp_path / "out"
    code, err, _ = run(capsys, *calibrate(tiny, out, "--strips", tiny.strips[0], f0))
    assert code == 2
    words_in(err, f0, "point format 0 has no GPS time", "point format 1, 3, 6")
    assert sha256(f0) == before
    assert_no_output(out, tmp_path)


def test_empty_strip(tiny, tmp_path, indir, capsys, unchanged):
    empty = str(indir / "empty.las")
    lasio.write_las(empty, [], [], [], [], crs_wkt="EPSG:32632")
    before = sha256(empty)
    out = tmp_path / "out"
    code, err, _ = run(capsys, *calibrate(tiny, out, "--strips", tiny.strips[0], empty))
    assert code == 2
    words_in(err, empty, "holds no points (empty strip)")
    assert sha256(empty) == before
    assert_no_output(out, tmp_path)


def test_duplicate_strip_given_twice(tiny, tmp_path, indir, capsys, unchanged):
    out = tmp_path / "out"
    code, err, _ = run(capsys, *calibrate(tiny, out, "--strips", tiny.strips[0], tiny.strips[1], tiny.strips[0]))
    assert code == 2
    words_in(err, tiny.strips[0], "given twice", "give each strip once")
    copy = shutil.copy(tiny.strips[1], indir / "copy_of_02.las")
    code, err, _ = run(capsys, *calibrate(tiny, out, "--strips", tiny.strips[0], tiny.strips[1], copy))
    assert code == 2
    words_in(err, str(copy), tiny.strips[1], "same content", "give each strip once")
    assert_no_output(out, tmp_path)


def test_strips_in_different_crss(tiny, tmp_path, indir, capsys, unchanged):
    other = rewrite(tiny.strips[1], indir / "etrs89.las", crs="EPSG:25832")
    before = sha256(other)
    out = tmp_path / "out"
    code, err, _ = run(capsys, *calibrate(tiny, out, "--strips", tiny.strips[0], other))
    assert code == 2
    words_in(err, "different CRSs", tiny.strips[0], other, "WGS 84 / UTM zone 32N", "ETRS89 / UTM zone 32N",
             "reproject them or give --crs")
    assert sha256(other) == before
    assert_no_output(out, tmp_path)


def test_no_crs_is_an_error_for_calibrate_and_a_warning_for_qc(tiny, tmp_path, indir, capsys, unchanged):
    from osgeo import gdal

    a = rewrite(tiny.strips[0], indir / "a.las", crs=None)
    b = rewrite(tiny.strips[2], indir / "b.las", crs=None)
    sums = {f: sha256(f) for f in (a, b)}
    out = tmp_path / "cal"
    code, err, _ = run(capsys, *calibrate(tiny, out, "--strips", a, b))
    assert code == 2
    words_in(err, "no CRS", "a, b carry none", "--crs EPSG:XXXX")
    assert_no_output(out, tmp_path)
    # qc compares heights in the files' own coordinates: it warns and writes
    qc_out = tmp_path / "qc"
    code, err, printed = run(capsys, "qc", "--quiet", "--strips", a, b, "--out", qc_out)
    assert code == 0, err
    words_in(printed, "warning: the strips carry no CRS", "rasters written without a CRS", "a / b")
    tifs = sorted(os.listdir(qc_out / "qc"))
    assert tifs == ["dz_before_a__b.tif"]
    ds = gdal.Open(str(qc_out / "qc" / tifs[0]))
    assert ds.GetProjection() == "" and ds.RasterXSize > 10
    band = ds.GetRasterBand(1).ReadAsArray()
    nodata = ds.GetRasterBand(1).GetNoDataValue()
    assert np.count_nonzero(np.isfinite(band) & (band != nodata)) > 50
    assert not leftovers(tmp_path)
    assert {f: sha256(f) for f in sums} == sums


def test_coordinates_overflowing_the_offsets_after_correction_are_re_offset(tiny, tmp_path, indir, capsys,
                                                                            unchanged):
    """Offsets that leave the corrected coordinates no room in the int32 range: the correction
    moves them to the centre of the bounds, says so, and writes the same coordinates."""
    (s,) = lasio.read_strips([tiny.strips[0]])
    # |(x - offset) / 0.001| within 100 m of 2^31: the correction's shifts would not fit
    offsets = (float(np.floor(s.x.max())) - 2_147_383.0, float(np.floor(s.y.min())) + 2_147_383.0, 0.0)
    tight = rewrite(tiny.strips[0], indir / "tight.las", offsets=offsets)
    assert laspy.read(tight).X.max() > 2 ** 31 - 1 - 200_000           # really near the limit
    before = sha256(tight)
    cal = calibration_json(tmp_path)
    out = tmp_path / "out"
    code, err, printed = run(capsys, *apply_args(tiny, cal, out, [tight]))
    assert code == 0, err
    words_in(printed, "tight.las: the corrected coordinates do not fit the LAS integer range of the input offsets",
             "written with the offsets")
    got, las = ints(out / "corrected" / "tight.las")
    assert not np.allclose(las.header.offsets[:2], offsets[:2])
    assert got.min() > -(2 ** 31) and got.max() < 2 ** 31 - 1
    # the same correction as the strip with ordinary offsets gets
    ref_out = tmp_path / "ref"
    assert run(capsys, *apply_args(tiny, cal, ref_out, [tiny.strips[0]]))[0] == 0
    ref = laspy.read(ref_out / "corrected" / os.path.basename(tiny.strips[0]))
    for ax in "xyz":
        assert np.max(np.abs(np.asarray(las[ax]) - np.asarray(ref[ax]))) < 0.0011, ax
    assert np.max(np.abs(np.asarray(ref.z) - s.z)) > 0.05                 # it was corrected
    assert sha256(tight) == before and not leftovers(tmp_path)


# --- trajectory -----------------------------------------------------------------------------------
@pytest.mark.parametrize("kind, words", [
    ("truncated", ["is not a multiple of the 136-byte SBET record", "96 bytes left over",
                   "the file is truncated or not an SBET"]),
    ("nan", ["record 501", "field h is nan", "non-finite", "repair or cut the records"]),
    ("inf", ["record 901", "field roll is inf", "non-finite"]),
    ("non_monotonic", ["time is not strictly increasing", "record 702", "sort the records and remove duplicates"]),
    ("degrees", ["looks like degrees where radians are expected", "SBET angles are radians"]),
])
def test_bad_sbet(tiny, tmp_path, indir, capsys, unchanged, kind, words):
    traj = bad_sbet(tiny.trajectory, indir / f"{kind}.out", kind)
    before = sha256(traj)
    out = tmp_path / "out"
    code, err, _ = run(capsys, *calibrate(tiny, out, "--trajectory", traj))
    assert code == 2
    words_in(err, traj, *words)
    assert sha256(traj) == before
    assert_no_output(out, tmp_path)


def test_ascii_trajectory_in_degrees_read_as_radians(tiny, tmp_path, indir, capsys, unchanged):
    rec = sbet_records(tiny.trajectory)[::20]
    txt = indir / "trajectory.txt"
    cols = np.column_stack([rec[:, 0], np.degrees(rec[:, 1]), np.degrees(rec[:, 2]), rec[:, 3],
                            np.degrees(rec[:, 7]), np.degrees(rec[:, 8]), np.degrees(rec[:, 9])])
    np.savetxt(txt, cols, fmt="%.9f", header="time lat lon h roll pitch heading (degrees)")
    before = sha256(txt)
    setup = tmp_path / "ascii.json"
    setup.write_text(json.dumps({"trajectory_format": "ascii", "trajectory_ascii": {"angle_units": "rad"}}))
    out = tmp_path / "out"
    code, err, _ = run(capsys, "calibrate", "--quiet", "--config", setup, "--strips", *tiny.strips[:2],
                       "--trajectory", txt, "--out", out)
    assert code == 2
    words_in(err, str(txt), "field lat is 47.", "looks like degrees where radians are expected",
             "set angle_units to 'deg'")
    assert sha256(txt) == before
    assert_no_output(out, tmp_path)


@pytest.fixture(scope="module")
def partly_covered(tiny, tmp_path_factory):
    """calibrate on the tiny flight with a trajectory that has a 1 s hole in strip_01 (longer than
    --max-gap 0.5) and ends half-way through strip_04."""
    d = tmp_path_factory.mktemp("partly")
    rec = sbet_records(tiny.trajectory)
    s1, s4 = (lasio.read_strips([tiny.strips[k]])[0] for k in (0, 3))
    t_mid1, t_mid4 = float(np.median(s1.gps_time)), float(np.median(s4.gps_time))
    hole = (rec[:, 0] > t_mid1 - 1.2) & (rec[:, 0] < t_mid1 - 0.2)
    (d / "in").mkdir()
    traj = write_sbet_records(rec[~hole & (rec[:, 0] < t_mid4)], d / "in" / "partial.out")
    kept = sbet_records(traj)[:, 0]
    gaps = np.flatnonzero(np.diff(kept) > 0.5)
    (k,) = [i for i in gaps if s1.gps_time.min() < kept[i + 1] and kept[i] < s1.gps_time.max()]
    outside1 = (s1.gps_time >= kept[k]) & (s1.gps_time < kept[k + 1])     # a gap owns the record it starts at
    outside4 = s4.gps_time > kept[-1]
    out = d / "out"
    argv = calibrate(tiny, out, "--trajectory", traj, "--max-gap", "0.5")
    code = cli.main(argv)
    return SimpleNamespace(code=code, out=out, traj=traj, outside={0: outside1, 3: outside4}, s={0: s1, 3: s4},
                           sha=sha256(traj), argv=argv, root=d)


def test_trajectory_gap_longer_than_max_gap_inside_a_strip(tiny, partly_covered, unchanged):
    p = partly_covered
    assert p.code == 0
    cal = json.load(open(p.out / "calibration.json"))
    n1 = int(p.outside[0].sum())
    duration = np.ptp(p.s[0].gps_time)
    assert n1 == pytest.approx(p.s[0].n / duration, rel=0.1)    # the 1 s hole
    # the strips are read thinned: the count is the kept points' share of the points read
    assert cal["inputs"]["strips"][0]["n_outside_trajectory"] == pytest.approx(n1, rel=0.05)
    said = [w for w in cal["warnings"] if w.startswith("strip_01: about ") and "gaps longer than 0.5 s" in w]
    assert said and f" of {p.s[0].n:,} points lie outside the trajectory" in said[0]
    assert int(said[0].split()[2].replace(",", "")) == pytest.approx(n1, rel=0.05)
    # the points in the gap are copied unchanged, the others corrected
    a, _ = ints(tiny.strips[0])
    b, _ = ints(p.out / "corrected" / "strip_01.las")
    same = np.all(a == b, axis=1)
    np.testing.assert_array_equal(same[p.outside[0]], True)
    assert np.mean(same[~p.outside[0]]) < 0.01
    assert sha256(p.traj) == p.sha and not leftovers(p.root)


def test_trajectory_covering_part_of_a_strip(tiny, partly_covered, capsys, unchanged):
    p = partly_covered
    assert p.code == 0
    cal = json.load(open(p.out / "calibration.json"))
    n4 = int(p.outside[3].sum())
    assert 0.4 < n4 / p.s[3].n < 0.6
    assert cal["inputs"]["strips"][3]["n_outside_trajectory"] == pytest.approx(n4, rel=0.05)
    # exact when every point was kept, "about" (scaled from the kept points) when the read thinned
    said = [w for w in cal["warnings"] if w.startswith("strip_04: ") and "lie outside the trajectory" in w]
    assert said and f" of {p.s[3].n:,} points lie outside the trajectory" in said[0]
    count = said[0].split()[2 if said[0].startswith("strip_04: about ") else 1]
    assert int(count.replace(",", "")) == pytest.approx(n4, rel=0.05)
    assert any(w.startswith("strip_01: about ") for w in cal["warnings"])     # strip_01 is thinned
    a, _ = ints(tiny.strips[3])
    b, _ = ints(p.out / "corrected" / "strip_04.las")
    same = np.all(a == b, axis=1)
    np.testing.assert_array_equal(same[p.outside[3]], True)
    assert np.mean(same[~p.outside[3]]) < 0.01
    # a strip entirely outside it is an error naming the strip and both time ranges
    rec = sbet_records(p.traj)
    only_01 = write_sbet_records(rec[rec[:, 0] < p.s[0].gps_time.max() + 2], p.root / "in" / "only_01.out")
    out = p.root / "none"
    code, err, _ = run(capsys, *calibrate(tiny, out, "--trajectory", only_01, "--strips", tiny.strips[0],
                                           tiny.strips[3]))
    assert code == 2
    words_in(err, tiny.strips[3], "no time overlap with the trajectory", f"{p.s[3].gps_time.min():.3f}",
             f"{rec[0, 0]:.3f}")
    assert_no_output(out, p.root)


def test_adjusted_standard_time_against_week_seconds(tiny, tmp_path, indir, capsys, unchanged):
    adj = [rewrite(s, indir / os.path.basename(s), adjusted=True) for s in tiny.strips[:2]]
    sums = {f: sha256(f) for f in adj}
    out = tmp_path / "out"
    # the set-up says week seconds: the LAS times are adjusted standard
    code, err, _ = run(capsys, *calibrate(tiny, out, "--strips", *adj))
    assert code == 2
    words_in(err, adj[0], "look like adjusted standard GPS time but --time-system week_seconds was given",
             "use --time-system adjusted_standard or auto")
    # the other way round
    code, err, _ = run(capsys, *calibrate(tiny, out, "--strips", *tiny.strips[:2], "--time-system",
                                           "adjusted_standard"))
    assert code == 2
    words_in(err, tiny.strips[0], "look like GPS seconds of week but are taken as adjusted standard",
             "use --time-system week_seconds")
    # adjusted standard times in week 2300 with the wrong week given
    code, err, _ = run(capsys, *calibrate(tiny, out, "--strips", *adj, "--time-system", "auto", "--gps-week", "2301"))
    assert code == 2
    words_in(err, adj[0], "no time overlap", "the wrong GPS week", "give --gps-week 2300")
    assert_no_output(out, tmp_path)
    assert {f: sha256(f) for f in sums} == sums


def test_week_rollover_is_completed_and_said(tiny, tmp_path, indir, capsys, unchanged):
    """A 10-bit GPS week (2300 - 2 x 1024 = 252) with adjusted standard times: taken as week 2300."""
    adj = rewrite(tiny.strips[0], indir / "adjusted.las", adjusted=True)
    cal = calibration_json(tmp_path)
    code, err, printed = run(capsys, *apply_args(tiny, cal, tmp_path / "o252", [adj], "--gps-week", "252"))
    assert code == 0, err
    words_in(printed, "GPS week 252 taken as week 2300", "1024-week rollover")
    code, err, _ = run(capsys, *apply_args(tiny, cal, tmp_path / "o2300", [adj], "--gps-week", "2300"))
    assert code == 0, err
    a, _ = ints(tmp_path / "o252" / "corrected" / "adjusted.las")
    b, _ = ints(tmp_path / "o2300" / "corrected" / "adjusted.las")
    c, _ = ints(adj)
    np.testing.assert_array_equal(a, b)
    assert np.mean(np.all(a == c, axis=1)) < 0.01


# --- geometry -------------------------------------------------------------------------------------
def test_no_planes_found(tiny, tmp_path, indir, capsys, unchanged):
    setup = indir / "strict.json"
    setup.write_text(json.dumps(dict(tiny.cfg, strips=tiny.strips, trajectory=tiny.trajectory,
                                     planes={"max_sigma_m": 0.001})))
    out = tmp_path / "out"
    code, err, _ = run(capsys, "calibrate", "--quiet", "--config", setup, "--out", out)
    assert code == 2
    words_in(err, "no tie planes found", "planes.max_sigma_m = 0.001 m", "draw regions or relax it")
    assert_no_output(out, tmp_path)


@pytest.fixture(scope="module")
def flat(tmp_path_factory):
    """The simulator's "flat" preset (flat terrain and flat roofs only), 6000 pulses/s, calibrated."""
    from plugin.core.sim.simulator import simulate

    d = tmp_path_factory.mktemp("flat")
    sim = simulate(str(d / "data"), preset="flat", seed=1, overrides={"pulse_rate_hz": 6000.0})
    sums = {f: sha256(f) for f in sim.strips + [sim.trajectory]}
    out = d / "cal"
    code = cli.main(["calibrate", "--quiet", "--config", sim.config, "--out", str(out)])
    return SimpleNamespace(code=code, out=out, sim=sim, sums=sums, root=d)


def test_only_horizontal_planes(flat, capsys):
    assert flat.code == 0
    cal = json.load(open(flat.out / "calibration.json"))
    p = cal["parameters"]
    for name in ("boresight_pitch_deg", "boresight_heading_deg"):
        assert p[name]["fixed"] is True and p[name]["sigma"] is None, name
        assert p[name]["value"] == p[name]["apriori"] == 0.0
        words_in(p[name]["reason"], "not determinable", "flat terrain")
    roll = p["boresight_roll_effective_deg"]
    assert not roll["fixed"] and 0 < roll["sigma"] < 0.01
    flat_msg = [w for w in cal["warnings"] if w.startswith("flat ground only")]
    assert flat_msg
    words_in(flat_msg[0], "pitch and heading bore-sight angles cannot be determined", "add sloped roofs")
    assert {f: sha256(f) for f in flat.sums} == flat.sums and not leftovers(flat.root)


def test_a_single_strip(tiny, tmp_path, capsys, unchanged):
    out = tmp_path / "out"
    code, err, _ = run(capsys, *calibrate(tiny, out, "--strips", tiny.strips[0]))
    assert code == 2
    words_in(err, "a single strip (strip_01)", "at least two overlapping strips")
    assert_no_output(out, tmp_path)


def test_strips_that_do_not_overlap(tiny, tmp_path, indir, capsys, unchanged):
    far = rewrite(tiny.strips[2], indir / "far_away.las", dx=5000.0)
    out = tmp_path / "out"
    code, err, _ = run(capsys, *calibrate(tiny, out, "--strips", tiny.strips[0], far))
    assert code == 2
    (s,) = lasio.read_strips([far])
    words_in(err, "the strips do not overlap", "strip_01 x", f"far_away x {s.x.min():.1f}..{s.x.max():.1f}",
             "no surface is seen by two strips")
    assert_no_output(out, tmp_path)


def test_a_region_polygon_outside_every_strip(tiny, tmp_path, indir, capsys, unchanged):
    from osgeo import ogr, osr

    (s,) = lasio.read_strips([tiny.strips[0]])
    x0, y0 = s.x.max() + 5000, s.y.mean()
    path = str(indir / "regions.gpkg")
    srs = osr.SpatialReference()
    srs.ImportFromEPSG(32632)
    ds = ogr.GetDriverByName("GPKG").CreateDataSource(path)
    layer = ds.CreateLayer("regions", srs, ogr.wkbPolygon)
    feat = ogr.Feature(layer.GetLayerDefn())
    feat.SetGeometry(ogr.CreateGeometryFromWkt(
        f"POLYGON(({x0} {y0},{x0 + 20} {y0},{x0 + 20} {y0 + 20},{x0} {y0 + 20},{x0} {y0}))"))
    layer.CreateFeature(feat)
    ds = layer = feat = None
    before = sha256(path)
    out = tmp_path / "out"
    code, err, _ = run(capsys, *calibrate(tiny, out, "--planes", "regions", "--regions", path))
    assert code == 2
    words_in(err, "regions.gpkg: polygon fid 1 lies outside every strip", "the strips cover x")
    assert sha256(path) == before
    assert_no_output(out, tmp_path)


# --- the run --------------------------------------------------------------------------------------
def test_output_folder_inside_the_input_folder(tiny, tmp_path, capsys, unchanged):
    src = tmp_path / "project"
    src.mkdir()
    strips = [shutil.copy(s, src / os.path.basename(s)) for s in tiny.strips[:2]]
    before = listing(src)
    code, err, _ = run(capsys, *calibrate(tiny, src / "out", "--strips", *strips))
    assert code == 2
    words_in(err, f"output folder {src / 'out'} is inside the input folder {src}", "choose a folder outside it")
    code, err, _ = run(capsys, *calibrate(tiny, tmp_path, "--strips", *strips))
    assert code == 2
    words_in(err, f"output folder {tmp_path} contains the input", "choose a folder outside the inputs")
    assert listing(src) == before and not leftovers(tmp_path)


def test_output_folder_not_writable(tiny, tmp_path, capsys, unchanged):
    if os.geteuid() == 0:        # root ignores permission bits; sysfs refuses new entries even to root
        out, parent_before = "/sys/kernel", sorted(os.listdir("/sys/kernel"))
        words = ["cannot write in the output folder /sys/kernel", "choose another folder or fix its permissions"]
    else:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        out, parent_before = str(ro), []
        words = [f"output folder {ro} is not writable", "choose another folder or fix its permissions"]
    try:
        code, err, _ = run(capsys, *calibrate(tiny, out, "--strips", *tiny.strips[:2]))
    finally:
        if os.geteuid() != 0:
            (tmp_path / "ro").chmod(0o755)
    assert code == 2
    words_in(err, *words)
    assert sorted(os.listdir(out)) == parent_before


def test_a_users_empty_output_folder_stays_after_an_error(tiny, tmp_path, capsys, unchanged):
    out = tmp_path / "mine"
    out.mkdir()
    code, err, _ = run(capsys, *calibrate(tiny, out, "--strips", tiny.strips[0]))
    assert code == 2 and "a single strip" in err
    assert out.is_dir() and os.listdir(out) == []


def test_disk_full_while_correcting_keeps_the_previous_results(tiny, tmp_path, indir, capsys, monkeypatch,
                                                               unchanged):
    cal = calibration_json(tmp_path)
    setup = indir / "chunks.json"
    # one process: the counting write below sees every file's chunks
    setup.write_text(json.dumps({"output": {"chunk_size": 2000, "workers": 1}}))
    out = tmp_path / "out"
    args = apply_args(tiny, cal, out, tiny.strips[:3], "--config", setup)
    assert run(capsys, *args)[0] == 0
    previous = listing(out)
    assert sorted(previous) == [".stripcal-manifest.json"] + [f"corrected/strip_0{k}.las" for k in (1, 2, 3)]
    from plugin.core.correction.rawlas import _RawLas

    calls = {"n": 0}
    real = _RawLas.write_part   # LAS to LAS: the points are copied as records, block by block

    def full(self, *args):
        calls["n"] += 1
        if calls["n"] == 12:              # in the second file, after a few chunks (a block each)
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, *args)

    monkeypatch.setattr(_RawLas, "write_part", full)
    code, err, _ = run(capsys, *args, "--overwrite")
    assert calls["n"] == 12 and code == 2
    words_in(err, "disk full while writing", "nothing was kept", "free space and run again")
    assert_no_output(out, tmp_path, before=previous)


def test_disk_full_while_writing_qc_rasters(tiny, tmp_path, capsys, monkeypatch, unchanged):
    from plugin.core import qc

    real = qc.height_difference
    calls = {"n": 0}

    def full(a, b, cell, path, crs_wkt, **kw):
        calls["n"] += 1
        if calls["n"] == 2:
            open(path, "wb").write(b"II*\0half a GeoTIFF")
            raise OSError(errno.ENOSPC, "No space left on device", path)
        return real(a, b, cell, path, crs_wkt, **kw)

    monkeypatch.setattr(qc, "height_difference", full)
    out = tmp_path / "out"
    code, err, _ = run(capsys, "qc", "--quiet", "--strips", *tiny.strips[:3], "--out", out)
    assert 2 <= calls["n"] <= 3 and code == 2       # pairs run on threads: one more may be under way
    words_in(err, f"disk full while writing in {out}", "free space and run again")
    assert_no_output(out, tmp_path)


def cancel_while_correcting():
    """A recording progress that cancels once the correction has written a chunk of the second file."""
    return recording_progress(stop_when=lambda p: sum(m.startswith("correcting strip_02.las") for m in p.messages) >= 2)


def test_cancel_in_the_middle_of_the_correction(tiny, tmp_path, unchanged):
    cfg = dict(tiny.cfg, command="calibrate", out=str(tmp_path / "out"), output={"chunk_size": 1000, "workers": 1},
               strips=tiny.strips, trajectory=tiny.trajectory)
    prog = cancel_while_correcting()
    with pytest.raises(Cancelled, match="cancelled while correcting strip_02.las: the partial strip_02.las "
                                        "was removed"):
        pipeline.run(cfg, prog)
    assert any(m.startswith("correcting strip_01.las") for m in prog.messages)     # one file was done
    assert not any(m.startswith("correcting strip_03") for m in prog.messages)
    assert_no_output(tmp_path / "out", tmp_path)


def test_interrupt_at_the_command_line_exits_130(tiny, tmp_path, indir, capsys, monkeypatch, unchanged):
    from plugin.core.correction.engine import _correct_chunk

    real = _correct_chunk
    calls = {"n": 0}

    def interrupted(*a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*a, **k)

    from plugin.core.correction import engine

    monkeypatch.setattr(engine, "_correct_chunk", interrupted)
    cal = calibration_json(tmp_path)
    setup = indir / "chunks.json"
    # one process: the interrupting chunk function is this process's
    setup.write_text(json.dumps({"output": {"chunk_size": 2000, "workers": 1}}))
    out = tmp_path / "out"
    code, err, _ = run(capsys, *apply_args(tiny, cal, out, tiny.strips[:2], "--config", setup))
    assert code == 130
    words_in(err, "stripcal apply: interrupted", "nothing of this run was written")
    assert_no_output(out, tmp_path)


# --- configuration --------------------------------------------------------------------------------
@pytest.mark.parametrize("given, words", [
    ({"strip": ["a.las"]}, ["config key 'strip'", "unknown key", "did you mean 'strips'?"]),
    ({"sigmas": {"range": 0.02}}, ["config key 'sigmas.range'", "unknown key", "did you mean 'range_m'?"]),
    ({"trajectory_ascii": {"angle_unit": "rad"}},
     ["config key 'trajectory_ascii.angle_unit'", "did you mean 'angle_units'?"]),
    ({"estimate": {"boresight_yaw": "free"}}, ["config key 'estimate.boresight_yaw'", "unknown parameter"]),
    ({"sigmas": {"attitude_deg": 18.0}}, ["config key 'sigmas.attitude_deg'", "the unit is degrees"]),
    ({"lever_arm": [200, 0, 0]}, ["config key 'lever_arm'", "beyond 50 m", "the lever arm is in metres"]),
    ({"boresight_deg": [0, 0, 90]}, ["config key 'boresight_deg'", "put it in mounting_deg"]),
    ({"max_gap_s": "1"}, ["config key 'max_gap_s'", "expected a finite number s, got '1'"]),
    ({"planes": {"min_points": 2.5}}, ["config key 'planes.min_points'", "expected an integer >= 3, got 2.5"]),
    ({"planes": "auto"}, ["config key 'planes'", "expected an object, got str"]),
    ({"trajectory_ascii": {"skip_rows": "2"}}, ["config key 'trajectory_ascii.skip_rows'", "an integer, got '2'"]),
    ({"estimate": {"range_bias": {"prior": 0}}}, ["config key 'estimate.range_bias'", "\"sigma\": s"]),
    ({"strips": []}, ["config key 'strips'", "missing: give --strips"]),
    ({"trajectory": None}, ["config key 'trajectory'", "missing: give --trajectory"]),
])
def test_bad_config_file_names_the_key(tiny, tmp_path, indir, capsys, unchanged, given, words):
    cfg = dict(tiny.cfg, strips=tiny.strips, trajectory=tiny.trajectory)
    for k, v in given.items():
        if isinstance(v, dict) and isinstance(cfg.get(k), dict):
            v = dict(cfg[k], **v)
        cfg[k] = v
    path = indir / "setup.json"
    path.write_text(json.dumps(cfg))
    out = tmp_path / "out"
    code, err, _ = run(capsys, "calibrate", "--quiet", "--config", path, "--out", out)
    assert code == 2
    words_in(err, "stripcal calibrate: error:", *words)
    assert_no_output(out, tmp_path)


@pytest.mark.parametrize("argv, words", [
    (["--estimate", "boresight_yaw=free"], ["config key 'estimate.boresight_yaw'", "unknown parameter; known:"]),
    (["--estimate", "range_bias=prior:0.1"], ["config key 'estimate.range_bias'", "expected prior:VALUE:SIGMA"]),
    (["--estimate", "range_bias"], ["config key 'estimate'", "expected PARAM=free|fixed|prior:VALUE:SIGMA"]),
    (["--lever-arm", "200", "0", "0"], ["config key 'lever_arm'", "the lever arm is in metres"]),
    (["--sigma-attitude", "3"], ["config key 'sigmas.attitude_deg'", "the unit is degrees"]),
    (["--max-gap", "-1"], ["config key 'max_gap_s'", "below the minimum 0.0 s"]),
    (["--gps-week", "0"], ["config key 'gps_week'", "expected a GPS week number"]),
    (["--cell-size-typo"], None),
])
def test_bad_options_name_the_key(tiny, tmp_path, capsys, unchanged, argv, words):
    out = tmp_path / "out"
    if words is None:                    # argparse's own refusal: exit 2 with the option named
        with pytest.raises(SystemExit) as exc:
            cli.main(calibrate(tiny, out) + argv)
        assert exc.value.code == 2
        words_in(capsys.readouterr().err, "unrecognized arguments: --cell-size-typo")
    else:
        code, err, _ = run(capsys, *calibrate(tiny, out, *argv))
        assert code == 2
        words_in(err, *words)
    assert_no_output(out, tmp_path)


@pytest.mark.parametrize("argv, key, flag", [
    (["calibrate", "--strips", "a.las", "--out", "o"], "trajectory", "--trajectory"),
    (["calibrate", "--trajectory", "t.out", "--out", "o"], "strips", "--strips"),
    (["calibrate", "--strips", "a.las", "--trajectory", "t.out"], "out", "--out"),
    (["apply", "--strips", "a.las", "--trajectory", "t.out", "--out", "o"], "calibration", "--calibration"),
    (["qc", "--strips", "a.las"], "out", "--out"),
])
def test_missing_required_values_name_the_key(tmp_path, capsys, monkeypatch, argv, key, flag):
    monkeypatch.chdir(tmp_path)
    code, err, _ = run(capsys, argv[0], "--quiet", *argv[1:])
    assert code == 2
    words_in(err, f"config key '{key}': missing: give {flag}")
    assert os.listdir(tmp_path) == []


def test_relative_options_are_taken_from_the_working_folder(tiny, tmp_path, indir, capsys, monkeypatch,
                                                          unchanged):
    """A set-up file's own relative paths are taken from its folder, relative options from the
    working folder (not the set-up's: the output would land beside the set-up)."""
    setups = tmp_path / "setups"
    setups.mkdir()
    (setups / "qc.json").write_text(json.dumps({"qc": {"cell_size_m": 5.0}, "strips": ["nowhere.las"]}))
    for s in tiny.strips[:2]:
        shutil.copy(s, indir / os.path.basename(s))
    monkeypatch.chdir(tmp_path)
    code, err, _ = run(capsys, "qc", "--quiet", "--config", "setups/qc.json", "--strips", "in/strip_01.las",
                       "in/strip_02.las", "--out", "results")
    assert code == 0, err
    assert sorted(os.listdir(tmp_path / "results" / "qc")) == ["dz_before_strip_01__strip_02.tif"]
    assert sorted(os.listdir(setups)) == ["qc.json"]
    code, err, _ = run(capsys, "qc", "--quiet", "--config", "setups/qc.json", "--out", "results2")
    assert code == 2
    words_in(err, str(setups / "nowhere.las"), "no such file")
    assert not leftovers(tmp_path) and not os.path.exists(tmp_path / "results2")


def test_broken_config_file(tmp_path, capsys):
    path = tmp_path / "setup.json"
    path.write_text('{"strips": ["a.las"],\n "max_gap_s": 1,,}')
    code, err, _ = run(capsys, "calibrate", "--quiet", "--config", path)
    assert code == 2
    words_in(err, "config key 'config'", str(path), "not valid JSON", "at line 2")
    code, err, _ = run(capsys, "calibrate", "--quiet", "--config", tmp_path / "nope.json")
    assert code == 2
    words_in(err, "nope.json: no such file")
    assert os.listdir(tmp_path) == ["setup.json"]


def test_an_internal_error_has_its_own_exit_status(monkeypatch, capsys, tmp_path):
    """A bug (not a bad input) exits 3 with a traceback, never 1 (check's 'inconsistent')."""
    from plugin import cli
    from plugin.workflow.commands import qc

    def broken(cfg, progress):
        raise ZeroDivisionError("boom")

    monkeypatch.setattr(qc, "run", broken)
    code = cli.main(["qc", "--quiet", "--strips", str(tmp_path / "a.las"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 3
    assert "internal error" in err and "ZeroDivisionError: boom" in err


EXIT_PROBE = """
import atexit, sys, threading, time
from plugin import cli
atexit.register(lambda: print("exit handler ran", flush=True))
print("x" * 200_000)                      # buffered: a pipe is not a terminal
sys.stderr.write("said on stderr")
if sys.argv[1] == "thread":               # a thread still working: the normal exit waits for it
    threading.Thread(target=lambda: (time.sleep(0.3), print("thread done"))).start()
cli._exit(int(sys.argv[2]))
"""


@pytest.mark.parametrize("how, code", [("plain", 0), ("plain", 2), ("thread", 3)])
def test_the_command_line_ends_with_its_output_flushed_and_its_exit_handlers_run(how, code):
    """The command line skips Python's teardown of its modules at the end (a tenth of a second
    after a correction) but not what a normal exit does that the user sees: the buffered
    output, the exit handlers, the exit status, the threads still running."""
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    proc = subprocess.run([sys.executable, "-c", EXIT_PROBE, how, str(code)], cwd=root, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == code
    lines = proc.stdout.splitlines()
    assert lines[0] == "x" * 200_000 and "exit handler ran" in lines
    assert proc.stderr == "said on stderr"
    if how == "thread":
        assert lines.index("thread done") < lines.index("exit handler ran")



MALLOC_PROBE = """
import sys
import numpy as np
from plugin.core import memory
def rss():
    return next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmRSS")) / 1024
import ctypes
libc = ctypes.CDLL(None)
libc.mallopt(-3, 64 << 20)             # M_MMAP_THRESHOLD: 8 MB arrays from the heap, as glibc does
libc.mallopt(-1, 1 << 40)              # M_TRIM_THRESHOLD: after its first large frees (fixed here:
base = rss()                           # the environment may tune glibc otherwise)
big, small = [], []
for _ in range(50):
    big.append(np.ones(1_000_000))
    small.append(np.ones(1000))        # small blocks between the large ones
del big
if sys.argv[1] == "trimmed":
    assert memory.trim()
print(rss() - base)
"""


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="Linux /proc")
def test_freed_arrays_go_back_to_the_system_between_stages():
    """calibrate's peak memory: glibc keeps 400 MB of freed 8 MB arrays in its heap (its default
    behaviour after the first large frees, fixed in the probe); the trim calibrate runs after
    each stage gives them back."""
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    kept = {how: float(subprocess.run([sys.executable, "-c", MALLOC_PROBE, how], cwd=root, capture_output=True,
                                      text=True, check=True).stdout) for how in ("kept", "trimmed")}
    assert kept["trimmed"] < 40.0 and kept["kept"] > kept["trimmed"] + 200.0, kept
