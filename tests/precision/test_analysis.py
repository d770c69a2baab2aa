"""The precision analysis against simulated static scans with known noise (core/precision.py)."""

import numpy as np
import pytest

from plugin.core.errors import GeometryError, InputError
from plugin.core.io.observations import RawObservations, read_observations
from plugin.core.precision import PrecisionOptions, analyse, assign_targets, cluster_targets, outlier_k, trend


def _rows_of(truth):
    """Each target's first row in the file (the simulator writes the targets one after another)."""
    start, out = 0, []
    for t in truth:
        out.append(start)
        start += t["n"]
    return out


def _check_against_truth(res, truth, tol=0.05):
    assert [t.id for t in res.targets] == [t["id"] for t in truth]
    worst = 0.0
    for t, tt, first in zip(res.targets, truth, _rows_of(truth)):
        assert t.n == tt["n"]
        for got, want in ((t.range.std, tt["range_std_m"]), (t.angle.std, tt["angle_std_deg"])):
            worst = max(worst, abs(got / want - 1.0))
            assert abs(got / want - 1.0) < tol, (t.id, got, want)
        # the outliers: as many as were made, and the very samples
        assert t.outliers == tt["outliers"]
        assert (first + np.flatnonzero(t.samples.outlier)).tolist() == tt["outlier_rows"]
        assert (t.range.outliers, t.angle.outliers) == (tt["range_outliers"], tt["angle_outliers"])
        assert t.range.n == tt["n"] - tt["outliers"]
    return worst


def test_seed_experiment_every_target_within_5_percent_and_every_outlier_found(static_scan):
    truth = static_scan.truth_data["targets"]
    assert {t["n"] for t in truth} == {1355}
    assert sum(t["outliers"] for t in truth) > 30          # outliers are there to be found
    res = analyse(read_observations(static_scan.observations))
    assert res.targets_from == "column"
    worst = _check_against_truth(res, truth)
    assert worst < 0.03                                     # this seed: 2.1 % at most
    means = static_scan.truth_data["mean"]
    assert res.mean_range_std_m == pytest.approx(means["range_std_m"], rel=0.02)
    assert res.mean_angle_std_deg == pytest.approx(means["angle_std_deg"], rel=0.02)
    assert res.n_unassigned == 0 and not res.warnings
    # the seed's conclusions follow from the seed's noise
    assert res.conclusion.model_range_bias is True
    assert res.conclusion.neglect_scan_angle_noise is True
    assert res.fragment == {"sigmas": {"range_m": pytest.approx(res.mean_range_std_m, rel=1e-3),
                                       "scan_angle_deg": pytest.approx(res.mean_angle_std_deg, rel=1e-3)}}


def test_clusters_are_the_targets_even_where_two_share_a_scan_angle(static_scan):
    """Targets 1 and 5 (1.400 / 1.399 deg) and 4 and 8 (4.699 deg) differ only in range (~9 sigma):
    the clustering in (range, scan angle) still finds each sample's target, outliers included."""
    obs = read_observations(static_scan.observations)
    labels, ids, how, _ = assign_targets(obs, PrecisionOptions(targets="cluster"))
    assert how == "cluster" and ids == list(range(1, 10))
    true_ids = np.array(obs.target_ids)[obs.target]
    assert np.array_equal(np.array(ids)[labels], true_ids)
    res = analyse(obs, PrecisionOptions(targets="cluster"))
    _check_against_truth(res, static_scan.truth_data["targets"])


def test_clustering_does_not_need_the_rows_in_time_order(static_scan):
    obs = read_observations(static_scan.observations)
    perm = np.random.default_rng(5).permutation(obs.n)
    labels, _ = cluster_targets(obs.time[perm], obs.range_m[perm], obs.scan_angle_deg[perm])
    assert np.array_equal(labels + 1, np.array(obs.target_ids)[obs.target][perm])


def test_range_dependent_noise_is_found_and_measured(static_range_scan):
    truth = static_range_scan.truth_data["targets"]
    res = analyse(read_observations(static_range_scan.observations))
    _check_against_truth(res, truth)
    rt, it = res.range_trend, res.intensity_trend
    assert rt.significant and rt.rests_on is None and rt.slope > 0
    assert it.significant and it.slope < 0
    # the fitted change over the span is the simulated one (a line through a convex curve: within 20 %)
    want = truth[-1]["range_std_m"] - truth[0]["range_std_m"]
    assert rt.change == pytest.approx(want, rel=0.2)
    assert "grows with range" in res.conclusion.trend_texts[0]
    # 1 sigma 2.5 cm is exceeded by the mean: the far targets are noisy
    assert res.conclusion.model_range_bias is True
    assert res.fragment["sigmas"]["range_m"] == pytest.approx(res.mean_range_std_m, rel=1e-3)
    # flown at 1,000 m the calibration takes the range noise there (the trend holds), not the mean
    at = analyse(read_observations(static_range_scan.observations), PrecisionOptions(operating_range_m=1000.0))
    line = at.range_trend.intercept + at.range_trend.slope * 1000.0
    assert at.fragment["sigmas"]["range_m"] == pytest.approx(line, rel=1e-3)
    assert "operating range 1000 m" in at.conclusion.range_text and line > 1.3 * res.mean_range_std_m


def test_a_trend_resting_on_one_target_says_so():
    x = [151.4, 153.2, 154.2, 156.7, 161.2, 162.2, 165.5, 167.1, 230.8]      # the seed's ranges
    y = [0.177, 0.171, 0.182, 0.173, 0.196, 0.182, 0.187, 0.185, 0.230]      # and STD_R
    tr = trend("range", x, y, ids=list(range(1, 10)))
    assert tr.significant and tr.rests_on == 9 and abs(tr.t_without) < 2.4
    assert trend("range", [1.0, 1.0, 1.0], [1, 2, 3]) is None                # no spread
    assert trend("range", [1.0, 2.0], [1, 2]) is None                        # too few


def _obs(r, a, t=None, target=None, ids=()):
    r = np.asarray(r, float)
    return RawObservations(time=np.arange(r.size, dtype=float) if t is None else t, range_m=r,
                           scan_angle_deg=np.asarray(a, float), target=target, target_ids=list(ids),
                           sources=["test.csv"])


def test_outlier_threshold_and_quantised_values():
    assert outlier_k(1355, 0.01) == pytest.approx(4.48, abs=0.01)
    rng = np.random.default_rng(3)
    n = 2000
    # a scan angle rounded to 0.001 deg with sigma 0.0003: most samples equal, the plain MAD is 0;
    # taken as grouped data it is not, and only the glitch is an outlier
    a = np.round((2.0 + rng.normal(0, 0.0003, n)) / 0.001) * 0.001
    a[100] += 0.02
    r = 100.0 + rng.normal(0, 0.01, n)
    res = analyse(_obs(r, a, target=np.zeros(n, int), ids=["A"]))
    t = res.targets[0]
    assert np.median(np.abs(a - np.median(a))) == 0.0
    assert 0.0002 < t.angle.sigma_mad < 0.0005 and t.outliers == 1 and t.samples.outlier[100]
    assert 0.0 < t.angle.std < 0.0006


def test_sigma_mad_of_quantised_values_is_not_rounded_to_the_step():
    """sigma 0.00067 deg rounded to 0.0001 deg: the plain MAD moves in steps of 0.0001 (up to 11 %
    off); as grouped data it is within its sampling error of the truth."""
    from plugin.core.precision import SIGMA_MAD, robust_centre_scale

    errs_plain, errs_grouped = [], []
    for seed in range(40):
        v = np.round(np.random.default_rng(seed).normal(1.4, 0.00067, 1355) / 1e-4) * 1e-4
        plain = SIGMA_MAD * np.median(np.abs(v - np.median(v)))
        errs_plain.append(plain / 0.00067 - 1)
        errs_grouped.append(robust_centre_scale(v)[1] / np.hypot(0.00067, 1e-4 / np.sqrt(12)) - 1)
    assert np.sqrt(np.mean(np.square(errs_grouped))) < 0.035        # sigma-MAD's own error at n = 1355: 2.9 %
    assert abs(np.mean(errs_grouped)) < 0.01
    assert np.max(np.abs(errs_plain)) > 0.06


def test_too_few_samples_and_no_target():
    few = _obs(np.r_[np.full(40, 100.0) + np.arange(40) * 1e-3, 200.0 + np.arange(10) * 1e-3],
               np.zeros(50), target=np.r_[np.zeros(40, int), np.ones(10, int)], ids=["big", "small"])
    res = analyse(few)
    assert [t.id for t in res.targets] == ["big"]
    assert any("'small' has 10 samples" in w for w in res.warnings)
    with pytest.raises(GeometryError, match="no target with 30 samples or more"):
        analyse(_obs(np.arange(10.0), np.zeros(10), target=np.zeros(10, int), ids=[1]))
    with pytest.raises(InputError, match="has no target column"):
        analyse(_obs(np.arange(10.0), np.zeros(10)), PrecisionOptions(targets="column"))


def test_the_specification_decides_the_range_bias(static_scan):
    obs = read_observations(static_scan.observations)
    loose = analyse(obs, PrecisionOptions(range_spec_m=0.5))
    assert loose.conclusion.model_range_bias is False and "within the specification" in loose.conclusion.range_text
    assert loose.json()["specification"] == {"range_std_m": 0.5, "angle_std_deg": None, "range_within": True,
                                             "targets_outside_range_spec": 0, "angle_within": None}
    none = analyse(obs, PrecisionOptions(range_spec_m=None, angle_spec_deg=0.0005, operating_range_m=5000.0))
    assert none.conclusion.model_range_bias is None and "no specification" in none.conclusion.range_text
    # 0.00067 deg at 5 km is 5.8 cm across the beam: not negligible against 18.7 cm, and above the stated 0.0005
    assert none.conclusion.neglect_scan_angle_noise is False
    assert none.json()["specification"]["angle_within"] is False


def test_noise_that_follows_the_echo_not_the_distance(tmp_path):
    """Targets all at 150 m with reflectances from 0.05 to 0.9: STD_R follows the intensity, and no
    range trend is claimed (no spread in range)."""
    from plugin.core.sim.static import StaticInstrument, StaticTarget, simulate_static

    targets = [StaticTarget(id=k + 1, range_m=150.0, angle_deg=-6.0 + 1.5 * k, reflectance=f)
               for k, f in enumerate((0.05, 0.1, 0.2, 0.35, 0.5, 0.7, 0.9))]
    sim = simulate_static(str(tmp_path / "snr"), targets=targets, samples=600,
                          instrument=StaticInstrument(snr_exponent=1.0), seed=4)
    res = analyse(read_observations(sim.observations))
    _check_against_truth(res, sim.truth_data["targets"], tol=0.08)   # 600 samples: 8 % is 2.7 standard errors
    assert res.range_trend is None
    assert res.intensity_trend.significant and res.intensity_trend.slope < 0
    assert any("depends on signal strength" in t for t in res.conclusion.trend_texts)
