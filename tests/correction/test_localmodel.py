"""The correction's default method (plugin.core.correction.localmodel) against the exact chain,
on a smooth flight and on one as rough as a real 200 Hz SBET."""

import os

import laspy
import numpy as np
import pytest
from plugin.core.correction import engine
from plugin.core.correction import localmodel as L
from plugin.core.correction.engine import correct_strip
from plugin.core.correction.exact import shifted
from plugin.core.geo.crs import CrsTransformer
from plugin.core.geo.sensor import SensorModel
from plugin.core.geo.trajectory_correction import TrajectoryCorrection
from tests.conftest import sha256
from tests.correction.conftest import (
    APRIORI,
    APRIORI_X,
    CRS,
    FRAME,
    NEW_X,
    SBET_ROUGHNESS_DEG,
    TRUE,
    flight,
    make_las,
    rough_flight,
    week_seconds,
)

RECORD = np.dtype([("X", "<i4"), ("Y", "<i4"), ("Z", "<i4"), ("gps_time", "<f8")])
#: 0.5 deg in every angle and 20 cm in every length, under an a priori model with decimetre
#: along-track residuals
BIG_NEW = SensorModel.from_degrees(lever_arm=(0.3, -0.4, 0.5), mounting_deg=(0.2, -0.1, 0.3),
                                   boresight_deg=(0.51, -0.48, 0.5), range_bias=0.22, range_scale=-2e-5,
                                   scan_angle_bias_deg=-0.5)


def micrometre_records(xyz, t, crs):
    """Points as LAS records at a 1 micrometre scale (so the rounding adds only 0.5 um)."""
    scales = np.array([1e-6 / crs.unit_m] * 2 + [1e-6])
    off = np.round(xyz.mean(axis=0), 2)
    arr = np.zeros(t.size, RECORD)
    for i, ax in enumerate("XYZ"):
        arr[ax] = np.round((xyz[:, i] - off[i]) / scales[i])
    arr["gps_time"] = t
    return arr, scales, off


def errors_um(traj, t, xyz, crs, apriori, new, correction=None, order=None):
    """Largest distance (micrometres, 0.5 of it the records' rounding) between the local model's
    and the exact chain's corrected points, and the model."""
    arr, scales, off = micrometre_records(xyz, t, crs)
    if order is not None:
        arr = arr[order]
    q = np.column_stack([arr[ax] * scales[i] + off[i] for i, ax in enumerate("XYZ")])
    change = L.Change(apriori, new, correction, FRAME)
    model = L.LocalModel(traj.interpolate, crs, change)
    ctx = engine._Context(interpolate=traj.interpolate, to_week_seconds=week_seconds, crs=crs, in_off=off,
                          out_off=off, scales=scales, models={None: model})
    res = engine._correct_block(slice(0, t.size), arr, engine.Group(None, change), ctx)
    assert res.n_changed == t.size
    got = np.column_stack([arr[ax] * scales[i] + off[i] for i, ax in enumerate("XYZ")])
    tw = week_seconds(arr["gps_time"])
    x, y, z, _ = shifted(q[:, 0], q[:, 1], q[:, 2], traj.interpolate(tw), change, crs, t=tw)
    err = (got - np.column_stack([x, y, z])) * np.array([crs.unit_m, crs.unit_m, 1.0])
    return np.abs(err).max() * 1e6, model


def test_the_flight_is_as_rough_as_a_real_sbet():
    traj = rough_flight(np.random.default_rng(1), n=10)[0]
    d2 = np.degrees(np.diff(np.column_stack([traj.roll, traj.pitch, traj.heading]), 2, axis=0)).std(axis=0)
    assert np.allclose(d2, SBET_ROUGHNESS_DEG, rtol=0.1)


@pytest.mark.parametrize("make_flight", [flight, rough_flight], ids=["smooth", "rough"])
@pytest.mark.parametrize("crs_def", ["EPSG:32632", "EPSG:4326"])
@pytest.mark.parametrize("apriori,new,bound_um", [(APRIORI, TRUE, 1.0), (APRIORI_X, NEW_X, 1.0),
                                                   (APRIORI_X, BIG_NEW, 5.0)], ids=["typical", "every", "big"])
def test_the_model_follows_the_exact_chain(make_flight, crs_def, apriori, new, bound_um):
    """Typical changes (0.1 deg, 8 cm) within a micrometre of the exact chain, 0.5 deg / 20 cm in
    every parameter within 5 (0.5 um of it the micrometre records' rounding), on the smooth and
    the rough trajectory, in UTM and a geographic CRS."""
    rng = np.random.default_rng(30)
    traj, t, _truth, las_xyz = make_flight(rng, n=6000)
    crs = CrsTransformer(crs_def)
    xyz = np.column_stack(crs.from_ecef(CRS.to_ecef(*las_xyz.T)))
    err, model = errors_um(traj, t, xyz, crs, apriori, new)
    assert err < bound_um
    assert model.levels.get(-1, 0) <= 2     # all served by the model but the two ends' cells


@pytest.mark.parametrize("make_flight", [flight, rough_flight], ids=["smooth", "rough"])
def test_trajectory_corrections_follow_the_exact_chain(make_flight):
    """A time-varying trajectory correction (decimetres, 0.05 deg) applied per point."""
    rng = np.random.default_rng(35)
    traj, t, _truth, xyz = make_flight(rng, n=6000)
    knots = np.linspace(t[0], t[-1], 5)
    corr = TrajectoryCorrection(knots, rng.normal(0.0, 0.2, (5, 3)), np.radians(rng.normal(0.0, 0.05, (5, 3))))
    err, _ = errors_um(traj, t, xyz, CRS, APRIORI, TRUE, corr)
    assert err < 1.0


def test_point_order_does_not_matter():
    rng = np.random.default_rng(31)
    traj, t, _truth, xyz = rough_flight(rng, n=4000)
    order = rng.permutation(t.size)
    e_sorted, _ = errors_um(traj, t, xyz, CRS, APRIORI, TRUE)
    e_shuffled, _ = errors_um(traj, t, xyz, CRS, APRIORI, TRUE, order=order)
    assert e_shuffled < 1.0 and e_sorted < 1.0


def test_files_do_not_depend_on_threads_or_chunks(tmp_path, monkeypatch):
    rng = np.random.default_rng(32)
    traj, t, _truth, xyz = rough_flight(rng, n=6000)
    src, ref = tmp_path / "in.las", tmp_path / "ref.las"
    make_las(src, xyz, t, rng, "1.4", 6)
    correct_strip(src, ref, traj.interpolate, week_seconds, APRIORI_X, NEW_X, CRS, threads=1)
    for k, threads in enumerate((2, 3)):     # the same blocks on more threads: the same bytes
        out = tmp_path / f"out{k}.las"
        correct_strip(src, out, traj.interpolate, week_seconds, APRIORI_X, NEW_X, CRS, threads=threads)
        assert sha256(out) == sha256(ref), threads
    monkeypatch.setattr(engine, "BLOCK", 64)
    monkeypatch.setattr(L, "PIECE", 16)
    out = tmp_path / "small.las"
    correct_strip(src, out, traj.interpolate, week_seconds, APRIORI_X, NEW_X, CRS, threads=2, chunk_size=999)
    a, b = laspy.read(ref), laspy.read(out)
    for ax in "XYZ":   # another order of the matrix products' sums: at most a rare tie
        assert np.abs(np.asarray(a[ax]).astype(np.int64) - np.asarray(b[ax])).max() <= 1
        assert np.mean(np.asarray(a[ax]) != np.asarray(b[ax])) < 1e-3


def test_records_go_to_the_file_block_by_block(tmp_path, monkeypatch):
    """LAS to LAS, each block's records are written as soon as it and those before it are done
    (not the chunk's at its end); the header's bounds are still its points'."""
    from plugin.core.correction import rawlas

    rng = np.random.default_rng(33)
    traj, t, _truth, xyz = rough_flight(rng, n=6000)
    src, ref = tmp_path / "in.las", tmp_path / "ref.las"
    make_las(src, xyz, t, rng, "1.4", 6)
    correct_strip(src, ref, traj.interpolate, week_seconds, APRIORI_X, NEW_X, CRS, threads=2)
    monkeypatch.setattr(engine, "BLOCK", 500)
    parts, real = [], rawlas._RawLas.write_part

    def spy(self, chunk, rows, lo, hi):
        parts.append((rows.start, rows.stop))
        return real(self, chunk, rows, lo, hi)

    monkeypatch.setattr(rawlas._RawLas, "write_part", spy)
    out = tmp_path / "out.las"
    correct_strip(src, out, traj.interpolate, week_seconds, APRIORI_X, NEW_X, CRS, threads=2, chunk_size=2000)
    assert parts == [(a, a + 500) for _chunk in range(3) for a in range(0, 2000, 500)]
    a, b = laspy.read(ref), laspy.read(out)
    for ax in "XYZ":
        assert np.abs(np.asarray(a[ax]).astype(np.int64) - np.asarray(b[ax])).max() <= 1
    got = np.array([[np.asarray(b[ax]).min(), np.asarray(b[ax]).max()] for ax in "XYZ"], dtype=float)
    scales, offsets = np.asarray(b.header.scales), np.asarray(b.header.offsets)
    assert np.array_equal(b.header.mins, got[:, 0] * scales + offsets)
    assert np.array_equal(b.header.maxs, got[:, 1] * scales + offsets)


def test_trajectory_ends_and_gaps_go_to_the_exact_chain(tmp_path):
    """Points near the ends of the trajectory and of a gap in it: the valid ones corrected (by
    the exact chain where a cell or node is not covered), the others copied."""
    rng = np.random.default_rng(33)
    traj, t, _truth, xyz = rough_flight(rng, n=6000)
    src = tmp_path / "in.las"
    make_las(src, xyz, t, rng)
    tw = week_seconds(t)
    t0, t1 = np.quantile(tw, [0.05, 0.95])
    g0, g1 = np.quantile(tw, [0.45, 0.5])

    def interpolate(tt):
        st = traj.interpolate(tt)
        tt = np.asarray(tt, dtype=float)
        st.valid = st.valid & (tt >= t0) & (tt <= t1) & ~((tt > g0) & (tt < g1))
        return st

    fast, exact = tmp_path / "fast.las", tmp_path / "exact.las"
    rf = correct_strip(src, fast, interpolate, week_seconds, APRIORI, TRUE, CRS)
    re = correct_strip(src, exact, interpolate, week_seconds, APRIORI, TRUE, CRS, method="exact")
    assert rf["n_changed"] == re["n_changed"] and rf["n_outside"] == re["n_outside"] > 0
    a, b, i = laspy.read(exact), laspy.read(fast), laspy.read(src)
    outside = ~interpolate(tw).valid
    for ax in "XYZ":
        assert np.array_equal(np.asarray(b[ax])[outside], np.asarray(i[ax])[outside])
        assert np.abs(np.asarray(a[ax]).astype(np.int64) - np.asarray(b[ax])).max() <= 1
    assert np.abs(rf["shift_rms_m"] - re["shift_rms_m"]) < 1e-6 * re["shift_rms_m"]


def test_a_rougher_attitude_gets_denser_nodes():
    """Ten times the SBET's roughness: denser nodes (the exact chain where even the densest would
    not do), still within a micrometre."""
    rng = np.random.default_rng(34)
    smooth, coarse = errors_um(*(lambda f: (f[0], f[1], f[3]))(flight(rng, n=3000)), CRS, APRIORI, TRUE)
    from tests.correction.conftest import Line, georef, observe, sbet_like

    line = Line(np.radians(30.0), 1000.0, 1020.0)
    traj = sbet_like(line, roughness_deg=[10 * r for r in SBET_ROUGHNESS_DEG], seed=3)
    t = np.sort(rng.uniform(line.t0, line.t1, 3000))
    rho, theta, st = observe(traj, t, rng)
    err, model = errors_um(traj, t, georef(st, rho, theta, APRIORI), CRS, APRIORI, TRUE)
    assert err < 1.0 and smooth < 1.0
    assert max(coarse.levels) == L.MIN_LEVEL
    assert min(k for k in model.levels if k >= 0) > L.MIN_LEVEL + 3


def test_numba_and_numpy_kernels_write_the_same_file(tmp_path):
    """The compiled chain is the numpy chain: the same bytes (numba optional: skipped without)."""
    pytest.importorskip("numba")
    from plugin.core.compiled import kernel

    rng = np.random.default_rng(36)
    traj, t, _truth, xyz = rough_flight(rng, n=6000)
    src = tmp_path / "in.las"
    make_las(src, xyz, t, rng)
    knots = np.linspace(t[0], t[-1], 4)
    corr = TrajectoryCorrection(knots, rng.normal(0.0, 0.2, (4, 3)), np.radians(rng.normal(0.0, 0.05, (4, 3))))
    for k, c in enumerate((None, corr)):
        outs = {}
        for name in ("numpy", "numba"):
            outs[name] = tmp_path / f"{name}{k}.las"
            res = correct_strip(src, outs[name], traj.interpolate, week_seconds, APRIORI_X, NEW_X, CRS,
                                corrections=c, frame=FRAME, kernel=name)
            assert res["kernel"] == name
        assert sha256(outs["numpy"]) == sha256(outs["numba"])
    assert kernel.choose("auto", 1000) == "numpy"
    assert kernel.choose("auto", kernel.AUTO_MIN_POINTS) == "numba"


def test_the_compiled_block_pass_writes_the_numpy_bytes(tmp_path):
    """Points denser than the nodes (a real scanner's): the compiled whole-block pass, which
    shifts the record in place without sorting, writes the numpy chain's bytes; points beyond
    the trajectory's end go to the exact chain in both."""
    pytest.importorskip("numba")
    src, traj = _dense_case(tmp_path)
    outs = {}
    for name in ("numpy", "numba"):
        outs[name] = tmp_path / f"{name}.las"
        res = correct_strip(src, outs[name], traj.interpolate, week_seconds, APRIORI, TRUE, CRS, kernel=name)
        assert res["n_outside"] > 0 and res["n_changed"] > 50000
    assert sha256(outs["numpy"]) == sha256(outs["numba"])


def _count_block_passes(monkeypatch):
    """A list that receives, per compiled block pass, whether it served any point."""
    served = []
    real = L.LocalModel.apply_block

    def counted(self, *args):
        out = real(self, *args)
        served.append(out is not None and bool(out[0].any()))
        return out

    monkeypatch.setattr(L.LocalModel, "apply_block", counted)
    return served


def test_the_compiled_block_pass_serves_one_channels_points_with_the_numpy_bytes(tmp_path, monkeypatch):
    """A channel's points (every other record of a dual-channel file: index blocks, not slices)
    go through the compiled pass too, gathered and put back: the numpy chain's bytes, and the
    other channel's records as they were."""
    pytest.importorskip("numba")
    import laspy

    src, traj = _dense_case(tmp_path)
    las = laspy.convert(laspy.read(src), point_format_id=6, file_version="1.4")
    las.scanner_channel = (np.arange(len(las.points)) % 2).astype(np.uint8)
    dual = tmp_path / "dual.las"
    las.write(str(dual))
    served = _count_block_passes(monkeypatch)
    outs = {}
    for name in ("numpy", "numba"):
        outs[name] = tmp_path / f"{name}.las"
        res = correct_strip(dual, outs[name], traj.interpolate, week_seconds, APRIORI, TRUE, CRS, kernel=name,
                            scanner_channel=1)
        assert res["n_selected"] == len(las.points) // 2 and res["n_changed"] > 25000
    assert any(served)
    assert sha256(outs["numpy"]) == sha256(outs["numba"])
    zero = np.asarray(las.scanner_channel) == 0
    assert np.array_equal(laspy.read(dual).points.array[zero], laspy.read(outs["numba"]).points.array[zero])


@pytest.mark.parametrize("attitude", [False, True], ids=["position", "position-and-attitude"])
def test_the_block_pass_with_a_constant_correction_writes_the_numpy_bytes(tmp_path, monkeypatch, attitude):
    """A one-knot (constant) trajectory correction goes through the block pass too: its node rows
    L are not zero (the pass interpolates every row there, not the 12 of an uncorrected table),
    and with an attitude correction the table has 24 rows: the numpy chain's bytes either way."""
    pytest.importorskip("numba")
    src, traj = _dense_case(tmp_path)
    att = np.radians([[0.004, -0.003, 0.006]]) if attitude else np.zeros((1, 3))
    corr = TrajectoryCorrection(np.array([1000.75]), np.array([[0.05, -0.03, 0.02]]), att)  # mid-line
    served = _count_block_passes(monkeypatch)
    outs = {}
    for name in ("numpy", "numba"):
        outs[name] = tmp_path / f"{name}.las"
        res = correct_strip(src, outs[name], traj.interpolate, week_seconds, APRIORI, TRUE, CRS,
                            corrections=corr, frame=FRAME, kernel=name)
        assert res["n_changed"] > 50000
    assert any(served)          # the compiled pass served points
    assert sha256(outs["numpy"]) == sha256(outs["numba"])


def test_the_compiled_cell_scan_counts_as_numpy():
    """The block pass's scan of a block's cells: numpy's floor of t / CELL_S over the finite times,
    the points of each cell from the first to the last; None without a finite time or over more
    than CELL_SPAN cells (NaN and infinities left out, negative times floored down)."""
    pytest.importorskip("numba")
    from plugin.core.compiled import kernel

    block = kernel.shift_points()[1]
    rng = np.random.default_rng(41)

    def numpy_cells(t):
        fin = t[np.isfinite(t)]
        if not fin.size:
            return None
        ks = np.floor(fin * (1.0 / L.CELL_S)).astype(np.int64)
        if ks.max() - ks.min() > kernel.CELL_SPAN:
            return None
        return int(ks.min()), np.bincount(ks - ks.min())

    cases = [rng.uniform(1000.0, 1000.0 + 16.0, 5000),             # 64 cells and a bit: either way
             rng.uniform(1000.0, 1010.0, 5000), rng.uniform(-3.0, 2.0, 700),
             np.array([np.nan, np.inf, -np.inf]), np.array([]), np.array([5.0, np.nan, 5.2, -np.inf, 20.9])]
    cases[1][::17] = np.nan
    cases[1][5] = np.inf
    cases.append(np.array([3.0, 3.0 + kernel.CELL_SPAN * L.CELL_S]))     # exactly CELL_SPAN apart
    cases.append(np.array([3.0, 3.0 + (kernel.CELL_SPAN + 1) * L.CELL_S]))
    cases.append(np.array([3.0 + kernel.CELL_SPAN * L.CELL_S, 3.0 - kernel.CELL_SPAN * L.CELL_S]))  # wide of the first
    kinds = set()
    for t in cases:
        got, want = block.cells(t), numpy_cells(t)
        kinds.add(want is None)
        if want is None:
            assert got is None
        else:
            assert got[0] == want[0] and np.array_equal(got[1], want[1]), t
    assert kinds == {True, False}       # blocks the pass takes and blocks it leaves


def test_asking_for_numba_without_it_says_how_to_install(monkeypatch):
    from plugin.core.compiled import kernel

    monkeypatch.setattr(kernel, "_loaded", {"error": "ModuleNotFoundError: No module named 'numba'"})
    monkeypatch.setattr(kernel, "_installed", lambda: False)
    assert kernel.choose("auto", 10 ** 9) == "numpy"
    with pytest.raises(ImportError, match="pip install numba"):
        kernel.choose("numba", 10)


def _dense_case(tmp_path):
    """A strip denser than the nodes, partly beyond the trajectory's end and out of time order."""
    from tests.correction.conftest import Line, georef, observe, sbet_like

    rng = np.random.default_rng(37)
    line = Line(np.radians(30.0), 1000.0, 1001.5)
    traj = sbet_like(line, seed=7)
    t = np.sort(rng.uniform(line.t0 - 0.5, line.t1 + 1.3, 60000))   # the trajectory ends at t1 + 1
    t[::7] = t[::7][::-1]                                   # not in time order
    rho, theta, st = observe(traj, np.clip(t, line.t0 - 0.9, line.t1 + 0.9), rng)
    src = tmp_path / "in.las"
    make_las(src, georef(st, rho, theta, APRIORI), t, rng)
    return src, traj


_KEPT_SCRIPT = """
import sys, pathlib
sys.path.insert(0, sys.argv[1])
from plugin.core.compiled import kernel
from plugin.core.correction.engine import correct_strip
from tests.correction.conftest import APRIORI, CRS, TRUE, week_seconds
from tests.correction.test_localmodel import _dense_case
tmp = pathlib.Path(sys.argv[2])
src, traj = _dense_case(tmp)
correct_strip(src, tmp / "kept.las", traj.interpolate, week_seconds, APRIORI, TRUE, CRS, kernel="numba")
print(kernel.loaded_from(), "numba" in sys.modules, kernel.loader(), "llvmlite.binding" in sys.modules)
"""


def test_a_new_process_runs_the_kept_machine_code_without_numba(tmp_path):
    """The machine code compiled once is kept: a new process loads it without numba (on Linux
    x86-64 without LLVM at all, elsewhere with llvmlite) and writes the numpy chain's bytes."""
    pytest.importorskip("numba")
    import subprocess
    import sys
    from pathlib import Path

    from plugin.core.compiled import kernel

    src, traj = _dense_case(tmp_path)
    out = tmp_path / "numpy.las"
    correct_strip(src, out, traj.interpolate, week_seconds, APRIORI, TRUE, CRS, kernel="numpy")
    kernel.shift_points()
    assert kernel.loaded_from() in ("kept", "compiled") and kernel._kept()
    root = str(Path(__file__).resolve().parents[2])
    (tmp_path / "child").mkdir()
    run = subprocess.run([sys.executable, "-c", _KEPT_SCRIPT, root, str(tmp_path / "child")], capture_output=True,
                         text=True, timeout=300, check=False)
    assert run.returncode == 0, run.stderr
    from plugin.core.compiled import elfload

    expected = ["kept", "False"] + (["elf", "False"] if elfload.supported() else ["mcjit", "True"])
    assert run.stdout.split() == expected
    assert sha256(tmp_path / "child" / "kept.las") == sha256(out)


def _libm_trig():
    """True when numpy's sine and cosine are the C library's (the compiled kernel's), value for value."""
    import math

    x = np.random.default_rng(5).uniform(-4.0, 4.0, 20000)
    return (np.array_equal(np.sin(x), [math.sin(v) for v in x])
            and np.array_equal(np.cos(x), [math.cos(v) for v in x]))


def test_compiled_node_tables_are_the_numpy_tables():
    """The block pass's node tables built by the compiled kernel hold numpy's values exactly (the
    same operations in the same order), nodes beyond the trajectory's end included."""
    pytest.importorskip("numba")
    from dataclasses import replace

    from plugin.core.compiled import kernel

    rng = np.random.default_rng(41)
    traj, t, _truth, _xyz = rough_flight(rng, n=2000)
    model = L.LocalModel(traj.interpolate, CRS, L.Change(APRIORI_X, NEW_X), kernel="numba")
    k = int(np.floor(t[len(t) // 2] / L.CELL_S))
    model.prepare(np.array([(k + 0.5) * L.CELL_S]))
    inside = model.cell(k)
    past_the_end = replace(inside, t0=float(traj.time[-1]) - 0.1)
    for cell in (inside, past_the_end):
        nn = int(round(cell.inv_h * L.CELL_S))
        table, ok = model.nodes(cell, np.arange(nn + 1))
        want = (table[:, :-1].T, np.diff(table, axis=1).T, ok[:-1] & ok[1:])
        pos, att, ok = model.kinematics(cell.t0 + np.arange(nn + 1) / cell.inv_h)
        got = model._node_table(pos, att, ok, cell.x0, cell.lat0, cell.lon0, cell.grad, model.change.r_o)
        for a, b in zip(want, got):
            assert a.shape == b.shape and a.dtype == b.dtype
            if a.dtype == bool or _libm_trig():
                assert np.array_equal(a, b)
            else:   # numpy's own SIMD sine (AVX-512 builds) may differ from the C library's in the last bit
                assert np.allclose(a, b, rtol=0.0, atol=1e-15 * max(1.0, float(np.abs(a).max())))
    assert 0 < np.count_nonzero(want[2]) < want[2].size     # the second cell runs past the end
    with pytest.raises(ValueError, match="two nodes"):
        kernel.shift_points()[2](np.zeros((1, 3)), np.zeros((1, 3)), np.ones(1, bool), np.zeros(3), 0.0, 0.0,
                                 np.zeros((2, 3)), np.eye(3))


def test_the_elf_loader_runs_the_code_llvm_would(tmp_path, monkeypatch):
    """The kept object loaded by elfload.py and by llvmlite's MCJIT: the same bytes as the numpy
    chain from both."""
    pytest.importorskip("numba")
    from plugin.core.compiled import elfload, kernel, objcode

    if not elfload.supported():
        pytest.skip("the ELF loader serves Linux x86-64 only")
    kernel.shift_points()
    data = objcode.read_cached(kernel._kept_path())
    assert data is not None
    src, traj = _dense_case(tmp_path)
    ref = tmp_path / "numpy.las"
    correct_strip(src, ref, traj.interpolate, week_seconds, APRIORI, TRUE, CRS, kernel="numpy")
    for name, load in (("elf", elfload.load), ("mcjit", objcode._mcjit)):
        chain, block, nodes = kernel.callers(load(data, kernel._ENTRIES))
        monkeypatch.setattr(kernel, "_loaded", {"fn": chain, "block": block, "nodes": nodes, "from": "kept",
                                                "loader": name})
        out = tmp_path / f"{name}.las"
        correct_strip(src, out, traj.interpolate, week_seconds, APRIORI, TRUE, CRS, kernel="numba")
        assert sha256(out) == sha256(ref), name
    # the thinned reading's passes from both loaders: numpy's strip
    from plugin.core.io import las as lasio
    from plugin.core.io.thin import GridThinner

    monkeypatch.setattr(lasio, "THIN_KERNEL", "numpy")
    (want,) = lasio.read_strips([src], thin=GridThinner(2.0))
    monkeypatch.setattr(lasio, "THIN_KERNEL", "numba")
    for name, load in (("elf", elfload.load), ("mcjit", objcode._mcjit)):
        caller = kernel.thin_caller(load(data, kernel._ENTRIES))
        monkeypatch.setattr(kernel, "thinning", lambda _kernel, _n, c=caller: c)
        (got,) = lasio.read_strips([src], thin=GridThinner(2.0))
        assert got.n == want.n < 0.9 * got.extra["points_read"]
        for f in ("x", "y", "z", "gps_time", "scan_angle_deg", "point_source", "index"):
            assert np.array_equal(getattr(got, f), getattr(want, f)), (name, f)


def test_the_elf_loader_refuses_what_it_does_not_know(monkeypatch):
    """Not ELF, writable data, an unknown relocation, a symbol this process lacks: Unsupported
    (never a guess); objcode then loads with MCJIT."""
    pytest.importorskip("numba")
    import struct

    from plugin.core.compiled import elfload, kernel, objcode

    if not elfload.supported():
        pytest.skip("the ELF loader serves Linux x86-64 only")
    kernel.shift_points()
    data = objcode.read_cached(kernel._kept_path())
    with pytest.raises(elfload.Unsupported, match="not a little-endian"):
        elfload.load(b"MZ" + data[2:], kernel._ENTRIES)
    shoff, = struct.unpack_from("<Q", data, 0x28)
    entsize, count = struct.unpack_from("<HH", data, 0x3A)
    heads = [shoff + k * entsize for k in range(count)]
    kinds = [struct.unpack_from("<I", data, h + 4)[0] for h in heads]
    flags = [struct.unpack_from("<Q", data, h + 8)[0] for h in heads]
    alloc = next(h for h, f in zip(heads, flags) if f & 2 and struct.unpack_from("<Q", data, h + 32)[0])
    writable = bytearray(data)
    struct.pack_into("<Q", writable, alloc + 8, struct.unpack_from("<Q", data, alloc + 8)[0] | 1)
    with pytest.raises(elfload.Unsupported, match="writable"):
        elfload.load(bytes(writable), kernel._ENTRIES)
    rela = next(h for h, k in zip(heads, kinds) if k == 4 and struct.unpack_from("<I", data, h + 44)[0] in
                [i for i, f in enumerate(flags) if f & 4])
    first = struct.unpack_from("<Q", data, rela + 24)[0]
    unknown = bytearray(data)
    struct.pack_into("<I", unknown, first + 8, 99)
    with pytest.raises(elfload.Unsupported, match="relocation type 99"):
        elfload.load(bytes(unknown), kernel._ENTRIES)
    monkeypatch.setattr(elfload, "process_symbol", lambda name: None)
    with pytest.raises(elfload.Unsupported, match="no symbol"):
        elfload.load(data, kernel._ENTRIES)
    addresses, how = objcode.load(data, kernel._ENTRIES)
    assert how == "mcjit" and set(addresses) == set(kernel._ENTRIES)


def test_damaged_kept_machine_code_is_compiled_again(tmp_path, monkeypatch):
    """A damaged kept file is never loaded (LLVM would crash on it): it is compiled again (here
    the compiler fails too, so the numpy chain runs, and asking for numba says why)."""
    from plugin.core.compiled import kernel, objcode

    pytest.importorskip("llvmlite")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(kernel, "_loaded", {})
    monkeypatch.setattr(kernel, "_installed", lambda: True)

    def no_compiler(numba_cache=False):
        raise RuntimeError("no compiler here")

    monkeypatch.setattr(kernel, "_compile", no_compiler)
    path = kernel._kept_path()
    assert path.startswith(str(tmp_path))
    assert objcode.keep(path, b"\x7fELF not really")
    assert objcode.read_cached(path) == b"\x7fELF not really"
    with open(path, "r+b") as fh:      # one byte changed on the disk
        fh.seek(-3, 2)
        fh.write(b"X")
    assert objcode.read_cached(path) is None
    assert kernel.choose("auto", 10 ** 9) == "numpy"
    assert "no compiler here" in kernel.missing_reason()
    with pytest.raises(ImportError, match="no compiler here"):
        kernel.choose("numba", 10 ** 9)


def test_auto_compiles_only_for_large_files(monkeypatch):
    """auto: kept machine code runs from AUTO_MIN_POINTS; without it, numpy until a file (or a
    run's files together) is large enough to be worth the compile."""
    from plugin.core.compiled import kernel

    monkeypatch.setattr(kernel, "_loaded", {"fn": object(), "block": object(), "from": "kept"})
    monkeypatch.setattr(kernel, "_installed", lambda: True)
    monkeypatch.setattr(kernel, "_kept", lambda: True)
    assert kernel.choose("auto", kernel.AUTO_MIN_POINTS - 1) == "numpy"
    assert kernel.choose("auto", kernel.AUTO_MIN_POINTS) == "numba"
    monkeypatch.setattr(kernel, "_kept", lambda: False)
    assert kernel.choose("auto", kernel.AUTO_MIN_POINTS) == "numpy"
    assert kernel.choose("auto", kernel.COMPILE_MIN_POINTS - 1) == "numpy"
    assert kernel.choose("auto", kernel.COMPILE_MIN_POINTS) == "numba"
    assert kernel.choose("numba", 10) == "numba"
    # a run of many smaller files compiles once before its first file (then every file loads it)
    compiled, said = [], []
    monkeypatch.setattr(kernel, "_load", lambda: compiled.append(1))
    progress = type("P", (), {"info": lambda self, text: said.append(text)})()
    kernel.prepare("auto", kernel.COMPILE_MIN_POINTS - 1, progress)
    kernel.prepare("numpy", 10 ** 9, progress)
    assert not compiled and not said
    kernel.prepare("auto", kernel.COMPILE_MIN_POINTS, progress)
    assert compiled == [1] and "once on this machine" in said[0]
    monkeypatch.setattr(kernel, "_kept", lambda: True)
    kernel.prepare("auto", 10 ** 9, progress)
    assert compiled == [1]


def test_the_support_code_reads_in_either_pointer_syntax():
    """The symbols the kept code needs besides Python's, for LLVM with opaque pointers (15 and
    later) and with typed ones; the one this llvmlite reads parses."""
    llvm = pytest.importorskip("llvmlite.binding")
    from plugin.core.compiled import objcode

    typed = type("Old", (), {"llvm_version_info": (14, 0, 6)})
    opaque = type("New", (), {"llvm_version_info": (15, 0, 0)})
    assert "i32* %state" in objcode._support_ir(typed) and "ptr" not in objcode._support_ir(typed)
    assert "ptr %state" in objcode._support_ir(opaque) and "i32*" not in objcode._support_ir(opaque)
    mod = llvm.parse_assembly(objcode._support_ir(llvm))
    assert {f.name for f in mod.functions} >= {"numba_gil_ensure", "numba_gil_release", "NRT_MemInfo_call_dtor"}


def test_where_object_code_does_not_load_numbas_cache_serves(tmp_path, monkeypatch):
    """Compiled code whose object code does not load on this machine is not kept; the folder
    says so, and the next process takes numba's own cache instead of compiling again."""
    from plugin.core.compiled import kernel, objcode

    pytest.importorskip("llvmlite")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(kernel, "_installed", lambda: True)
    asked = []

    class Compiled:
        def __init__(self, name):
            self.native_name, self.address = f"native_{name}", 1000 + len(name)

        def inspect_llvm(self):
            return "; no code"

    def compile_(numba_cache=False):
        asked.append(numba_cache)
        return {name: Compiled(name) for name in kernel._ENTRIES}

    def no_loading(data, names):
        raise OSError("this platform's loader refuses object code")

    monkeypatch.setattr(kernel, "_compile", compile_)
    monkeypatch.setattr(objcode, "object_code", lambda texts, names: b"object code")
    monkeypatch.setattr(objcode, "load", no_loading)
    for _ in range(2):
        addresses, how, loader = kernel._addresses()
        assert how == "compiled" and loader == "numba"
        assert addresses == {name: 1000 + len(name) for name in kernel._ENTRIES}
    assert asked == [False, True]
    assert not kernel._kept() and os.path.exists(kernel._kept_path() + ".unloadable")


def test_the_compiled_chain_refuses_arrays_it_would_overrun():
    """Its C entry points read as far as the sizes say: arrays of other sizes, nodes beyond the
    tables or read-only points are refused before the call (never memory beyond them)."""
    pytest.importorskip("numba")
    from plugin.core.compiled import kernel

    chain, block, _nodes = kernel.shift_points()
    n, nnode, nrow = 4, 3, 15
    t = np.full(n, 0.1)
    xyz = [np.zeros(n, dtype=np.int32) for _ in range(3)]
    good = dict(k0=0, cell_ok=np.ones(1, bool), t0=np.zeros(1), inv_h=np.ones(1), node_start=np.zeros(1, np.int64),
                node_count=np.full(1, nnode, np.int64), base=np.zeros((1, 3)), w1=np.zeros((1, 3, 10)),
                w2=np.zeros((1, 3, 18)), table=np.zeros((nnode, nrow)), diff=np.zeros((nnode, nrow)),
                ok=np.ones(nnode, bool), scales=np.ones(3), so=np.zeros(3), sn=np.zeros(3), m=np.eye(3), alpha=1.0,
                beta=0.0, cos_dth=1.0, sin_dth=0.0, moves_attitude=False, max_r2=1.0)

    def run(**change):
        args = dict(good, **change)
        block(t, *xyz, *args.values(), np.zeros(n, bool), np.zeros(8))

    run()
    for change in ({"w1": np.zeros((1, 3, 9))}, {"diff": np.zeros((nnode - 1, nrow))},
                   {"node_count": np.full(1, nnode + 1, np.int64)}, {"m": np.eye(2)}):
        with pytest.raises(ValueError, match="compiled chain"):
            run(**change)
    frozen = xyz[0].copy()
    frozen.flags.writeable = False
    with pytest.raises(ValueError, match="writable"):
        block(t, frozen, xyz[1], xyz[2], *good.values(), np.zeros(n, bool), np.zeros(8))
    with pytest.raises(ValueError, match="outside"):
        chain(np.array([nnode]), np.zeros(1), good["table"], good["diff"], good["ok"], *(np.zeros(n, np.int64),) * 3,
              np.zeros(1, np.int64), np.zeros(3), np.ones(3), np.zeros((1, 3, 10)), np.zeros((1, 3, 18)),
              np.zeros(3), np.zeros(3), np.eye(3), 1.0, 0.0, 1.0, 0.0, False, 1.0, np.zeros(n, bool), np.zeros(n))
