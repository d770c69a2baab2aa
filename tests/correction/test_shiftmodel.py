"""The correction's shift model (plugin.core.correction.shiftmodel) against the exact chain."""

from types import SimpleNamespace

import laspy
import numpy as np
import pytest
from plugin.core.correction import engine
from plugin.core.correction import shiftmodel as S
from plugin.core.correction.engine import _correct_block_fast, _margin, correct_strip
from plugin.core.correction.exact import _shifted
from plugin.core.geo.crs import CrsTransformer
from tests.conftest import sha256
from tests.correction.conftest import APRIORI, APRIORI_X, CRS, NEW_X, TRUE, flight, make_las, week_seconds

RECORD = np.dtype([("X", "<i4"), ("Y", "<i4"), ("Z", "<i4"), ("gps_time", "<f8")])


def micrometre_records(xyz, t, crs):
    """Points as LAS records at a 1 micrometre scale (so the rounding adds only 0.5 um)."""
    scales = np.array([1e-6 / crs.unit_m] * 2 + [1e-6])
    off = np.round(xyz.mean(axis=0), 2)
    arr = np.zeros(t.size, RECORD)
    for i, ax in enumerate("XYZ"):
        arr[ax] = np.round((xyz[:, i] - off[i]) / scales[i])
    arr["gps_time"] = t
    return arr, scales, off


def errors_um(traj, t, xyz, crs, apriori, new, order=None):
    """Largest distance (micrometres) between the shift model's and the exact chain's corrected
    points, and the model."""
    arr, scales, off = micrometre_records(xyz, t, crs)
    if order is not None:
        arr = arr[order]
    q = np.column_stack([arr[ax] * scales[i] + off[i] for i, ax in enumerate("XYZ")])
    model = S.ShiftModel(traj.interpolate, crs, apriori, new)
    ctx = SimpleNamespace(to_week_seconds=week_seconds, scales=scales, out_off=off, interpolate=traj.interpolate,
                          frame=None, crs=crs, margin=_margin(crs))
    n = _correct_block_fast(slice(0, t.size), arr, model, apriori, new, None, ctx)[0]
    assert n == t.size
    got = np.column_stack([arr[ax] * scales[i] + off[i] for i, ax in enumerate("XYZ")])
    tw = week_seconds(arr["gps_time"])
    x, y, z, _ = _shifted(q[:, 0], q[:, 1], q[:, 2], traj.interpolate(tw), apriori, new, None, crs)
    err = (got - np.column_stack([x, y, z])) * np.array([crs.unit_m, crs.unit_m, 1.0])
    return np.abs(err).max() * 1e6, model


@pytest.mark.parametrize("crs_def", ["EPSG:32632", "EPSG:4326"])
@pytest.mark.parametrize("apriori,new,bound_um", [(APRIORI, TRUE, 4.0), (APRIORI_X, NEW_X, 15.0)])
def test_the_model_follows_the_exact_chain(crs_def, apriori, new, bound_um):
    """0.1 deg bore-sight and 8 cm range changes within 4 um; an a priori model with metre
    along-track residuals and a new one changing every parameter by up to 0.5 deg within 15 um
    (the exact chain itself: tests/correction/test_correction.py)."""
    rng = np.random.default_rng(30)
    traj, t, _truth, las_xyz = flight(rng, n=6000)
    crs = CrsTransformer(crs_def)
    xyz = np.column_stack(crs.from_ecef(CRS.to_ecef(*las_xyz.T)))
    err, model = errors_um(traj, t, xyz, crs, apriori, new)
    assert err < bound_um
    assert min(model.levels) <= 1          # smooth attitude: long segments


def test_point_order_does_not_matter():
    rng = np.random.default_rng(31)
    traj, t, _truth, xyz = flight(rng, n=4000)
    order = rng.permutation(t.size)
    e_sorted, _ = errors_um(traj, t, xyz, CRS, APRIORI, TRUE)
    e_shuffled, _ = errors_um(traj, t, xyz, CRS, APRIORI, TRUE, order=order)
    assert e_shuffled < 4.0 and e_sorted < 4.0


def test_files_do_not_depend_on_threads_and_hardly_on_chunks(tmp_path, monkeypatch):
    rng = np.random.default_rng(32)
    traj, t, _truth, xyz = flight(rng, n=6000)
    src, ref = tmp_path / "in.las", tmp_path / "ref.las"
    make_las(src, xyz, t, rng, "1.4", 6)
    correct_strip(src, ref, traj.interpolate, week_seconds, APRIORI_X, NEW_X, CRS, threads=1)
    for k, threads in enumerate((2, 3)):     # the same blocks on more threads: the same bytes
        out = tmp_path / f"out{k}.las"
        correct_strip(src, out, traj.interpolate, week_seconds, APRIORI_X, NEW_X, CRS, threads=threads)
        assert sha256(out) == sha256(ref), threads
    # other chunks and blocks: other matrix-product sizes, float32 sums in another order
    monkeypatch.setattr(engine, "BLOCK", 64)
    monkeypatch.setattr(S, "RUN", 16)
    monkeypatch.setattr(S, "_WS", S._Workspace())
    out = tmp_path / "small.las"
    correct_strip(src, out, traj.interpolate, week_seconds, APRIORI_X, NEW_X, CRS, threads=2, chunk_size=999)
    a, b = laspy.read(ref), laspy.read(out)
    for ax in "XYZ":   # float32 sums in other blocks: at most a rare tie
        assert np.abs(np.asarray(a[ax]).astype(np.int64) - np.asarray(b[ax])).max() <= 1
        assert np.mean(np.asarray(a[ax]) != np.asarray(b[ax])) < 1e-3


def test_trajectory_ends_and_gaps_go_to_the_exact_chain(tmp_path):
    """Points near the ends of the trajectory and of a gap in it: the valid ones corrected (by
    the exact chain where a segment is not whole), the others copied."""
    rng = np.random.default_rng(33)
    traj, t, _truth, xyz = flight(rng, n=6000)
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
    # the report's shift statistics: lengths with the CRS metric at the points' height
    assert np.abs(rf["shift_rms_m"] - re["shift_rms_m"]) < 2e-5 * re["shift_rms_m"]


def test_a_lively_attitude_gets_short_segments_or_the_exact_chain():
    """Attitude wobbling at 2 and 12 Hz: the model halves its segments, and where even the
    shortest would not be accurate the points go to the exact chain; within 4 um throughout."""
    rng = np.random.default_rng(34)
    traj, t, _truth, xyz = flight(rng, n=6000)

    class Lively:
        def interpolate(self, tt):
            st = traj.interpolate(tt)
            tt = np.asarray(tt, dtype=float)
            st.roll = st.roll + 0.02 * np.sin(2 * np.pi * 2.0 * tt) + 0.01 * np.sin(2 * np.pi * 12.0 * tt)
            st.pitch = st.pitch + 0.01 * np.cos(2 * np.pi * 3.0 * tt)
            return st

    err, model = errors_um(Lively(), t, xyz, CRS, APRIORI, TRUE)
    assert err < 4.0
    assert max(model.levels) >= 3 or -1 in model.levels
