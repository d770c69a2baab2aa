"""The Gauss-Helmert adjustment on synthetic flights (tests/adjustment/flights.py): rays of a
TRUE sensor model intersect known planes, the recorded trajectory carries errors, noise is added
to the observations, and the adjustment starts from the a priori (zero) values."""

import math

import numpy as np
import pytest

from plugin.core.adjustment.estimability import estimability
from plugin.core.adjustment.linearize import condition
from plugin.core.adjustment.prepare import _prepare
from plugin.core.adjustment.problem import (
    EFFECTIVE_ROLL_KEY,
    OBSERVATIONS,
    AdjustOptions,
    ParamSpec,
    PlaneInit,
    TrajectoryModel,
    _sensor_vector,
    _vector_sensor,
    plane_basis,
)
from plugin.core.adjustment.solve import adjust
from plugin.core.config import PARAMETERS
from plugin.core.errors import AdjustmentError, ConfigError
from plugin.core.geo.rotations import r_b2n
from plugin.core.geo.sensor import SensorModel

from .flights import (
    FLAT,
    HEIGHT_ERRORS,
    ROOFS,
    SIGMAS,
    STRIPS,
    TRUE,
    default_params,
    plane_normal,
    simulate,
)

FREE_XYZ = TrajectoryModel(components="xyz", knot_spacing_s=None, free=True)
FREE_NONE = TrajectoryModel(components="none", knot_spacing_s=None, free=True)


def omega_minus_offset(sensor):
    return sensor.boresight[0] - sensor.scan_angle_bias



def errors(res, true=TRUE):
    """Estimate minus truth of the determinable quantities (radians, metres) and their sigmas."""
    v, s = res.values, res.sigmas
    err = {"boresight_pitch": v["boresight_pitch"] - true.boresight[1],
           "boresight_heading": v["boresight_heading"] - true.boresight[2],
           "range_bias": v["range_bias"] - true.range_bias,
           "omega_minus_offset": omega_minus_offset(res.sensor) - omega_minus_offset(true)}
    sig = {"boresight_pitch": s["boresight_pitch"], "boresight_heading": s["boresight_heading"],
           "range_bias": s["range_bias"], "omega_minus_offset": s["boresight_roll"]}
    return err, sig


def assert_recovered(res):
    err, sig = errors(res)
    for name in err:
        limit = 0.01 if name == "range_bias" else math.radians(0.003)
        assert abs(err[name]) <= 3 * sig[name], (name, err[name], sig[name])
        assert abs(err[name]) <= limit, (name, err[name])


@pytest.fixture(scope="module")
def flight():
    return simulate(12, n_per_group=70)


# --- the model's partial derivatives ---------------------------------------------------------
def test_partials_match_central_differences():
    sensor = SensorModel.from_degrees(lever_arm=(0.3, -0.2, -0.5), mounting_deg=(0.4, -0.3, 1.5),
                                          boresight_deg=(0.2, -0.1, 0.3), range_bias=0.1, range_scale=2e-4,
                                          scan_angle_bias_deg=0.02)
    problem, _ = simulate(2, n_per_group=3, strips=STRIPS[:2], apriori=sensor, trajectory_model=FREE_XYZ,
                          errors=HEIGHT_ERRORS[:2])
    rng = np.random.default_rng(5)
    n = problem.rho.size
    corr = rng.normal(0, 1e-3, (n, 8))
    offs = rng.normal(0, 0.05, (2, 3))
    normals = np.array([p.normal for p in problem.planes])
    ds = np.array([p.d for p in problem.planes])
    _, A, B = condition(problem, corr, sensor, offs, normals, ds)
    assert A.shape == (n, 8) and B.shape == (n, 15)
    for k, h in enumerate([1e-4, 1e-4, 1e-4, 1e-7, 1e-7, 1e-7, 1e-4, 1e-7]):
        dc = np.zeros((n, 8))
        dc[:, k] = h
        num = (condition(problem, corr + dc, sensor, offs, normals, ds)[0]
               - condition(problem, corr - dc, sensor, offs, normals, ds)[0]) / (2 * h)
        np.testing.assert_allclose(A[:, k], num, rtol=1e-6, atol=1e-6 * np.abs(num).max(), err_msg=OBSERVATIONS[k])
    x0 = _sensor_vector(sensor)
    for k, name in enumerate(PARAMETERS):
        h = 1e-4 if name in ("range_bias", "lever_x", "lever_y", "lever_z") else 1e-7
        x1, x2 = x0.copy(), x0.copy()
        x1[k] += h
        x2[k] -= h
        num = (condition(problem, corr, _vector_sensor(x1, sensor.mounting), offs, normals, ds)[0]
               - condition(problem, corr, _vector_sensor(x2, sensor.mounting), offs, normals, ds)[0]) / (2 * h)
        np.testing.assert_allclose(B[:, k], num, rtol=1e-6, atol=1e-6 * np.abs(num).max(), err_msg=name)
    for a in range(3):
        o1, o2 = offs.copy(), offs.copy()
        o1[:, a] += 1e-3
        o2[:, a] -= 1e-3
        num = (condition(problem, corr, sensor, o1, normals, ds)[0]
               - condition(problem, corr, sensor, o2, normals, ds)[0]) / 2e-3
        np.testing.assert_allclose(B[:, 9 + a], num, rtol=1e-8, atol=1e-10)
    # attitude corrections: their columns are A's attitude columns
    for a in range(3):
        o1, o2 = np.hstack([offs, np.zeros((2, 3))]), np.hstack([offs, np.zeros((2, 3))])
        o1[:, 3 + a] += 1e-7
        o2[:, 3 + a] -= 1e-7
        num = (condition(problem, corr, sensor, o1, normals, ds)[0]
               - condition(problem, corr, sensor, o2, normals, ds)[0]) / 2e-7
        np.testing.assert_allclose(A[:, 3 + a], num, rtol=1e-6, atol=1e-6 * np.abs(num).max())
    e1, e2 = plane_basis(normals)
    for col, e in ((12, e1), (13, e2)):
        h = 1e-7
        n1 = normals + h * e
        n2 = normals - h * e
        n1 /= np.linalg.norm(n1, axis=1)[:, None]
        n2 /= np.linalg.norm(n2, axis=1)[:, None]
        num = (condition(problem, corr, sensor, offs, n1, ds)[0]
               - condition(problem, corr, sensor, offs, n2, ds)[0]) / (2 * h)
        np.testing.assert_allclose(B[:, col], num, rtol=1e-6, atol=1e-6 * np.abs(num).max())
    num = (condition(problem, corr, sensor, offs, normals, ds + 1e-3)[0]
           - condition(problem, corr, sensor, offs, normals, ds - 1e-3)[0]) / 2e-3
    np.testing.assert_allclose(B[:, 14], num, rtol=1e-9)
    # the degeneracy of the model: roll and scan-angle offset columns are proportional only for R_s^b = I
    flat_mount = sensor.replace(mounting=np.zeros(3))
    _, _, B0 = condition(_replace(problem, sensor=flat_mount), corr, None, offs, normals, ds)
    np.testing.assert_allclose(B0[:, 0], -B0[:, 4], rtol=1e-9, atol=1e-9 * np.abs(B0[:, 4]).max())
    assert np.abs(B[:, 0] + B[:, 4]).max() > 1e-4 * np.abs(B[:, 4]).max()


# --- recovery, statistics, degeneracy ----------------------------------------------------------
def test_recovers_the_determinable_parameters(flight):
    problem, truth = flight
    res = adjust(problem)
    assert res.converged and 3 <= res.iterations <= 30
    assert_recovered(res)
    # sigma0 consistent with the noise; the chi-square test passes
    assert 0.95 < res.sigma0 < 1.05 and res.chi2["passed"]
    # the redundancy numbers add up to the degrees of freedom (no priors here)
    kept = ~res.rejected
    assert np.isclose(res.redundancy[kept].sum(), res.dof, rtol=1e-8)
    assert np.all((res.redundancy[kept] > 0) & (res.redundancy[kept] < 1))
    assert abs(np.std(res.w[kept]) - 1) < 0.05
    assert res.n_rejected <= 0.003 * problem.rho.size
    # the roll / scan-angle degeneracy is reported with its reason, not hidden
    est = res.estimability
    assert est.degeneracy is not None and est.degeneracy["exact"]
    assert "scan_angle_bias" in est.not_determinable and "scan_angle_bias" not in res.names
    pj = res.parameters_json()
    sab = pj["scan_angle_bias_deg"]
    assert sab["fixed"] and sab["sigma"] is None and "roll" in sab["reason"] and sab["value"] == 0.0
    # with the scan-angle offset held the roll is the effective roll, and named so
    assert "boresight_roll_deg" not in pj and "effective" in pj[EFFECTIVE_ROLL_KEY]["meaning"]
    assert "boresight_roll - scan_angle_bias" in pj[EFFECTIVE_ROLL_KEY]["meaning"]
    for key in (EFFECTIVE_ROLL_KEY, "boresight_pitch_deg", "boresight_heading_deg", "range_bias_m"):
        assert not pj[key]["fixed"] and math.isfinite(pj[key]["sigma"]) and pj[key]["significant"]
    assert np.isclose(pj["boresight_pitch_deg"]["value"], math.degrees(res.sensor.boresight[1]))
    for key in ("lever_x_m", "lever_y_m", "lever_z_m", "range_scale"):
        assert pj[key]["fixed"] and "user" in pj[key]["reason"]
    # strip height offsets are relative to the block mean (zero-sum datum)
    dz = HEIGHT_ERRORS[:, 2]
    true_rel = dz - dz.mean()
    assert np.isclose(res.strip_offsets[:, 2].sum(), 0, atol=1e-9)
    assert np.all(np.abs(res.strip_offsets[:, 2] - true_rel) < 4 * res.strip_offset_sigmas[:, 2] + 1e-3)
    # history and JSON summary
    assert res.history[-1]["max_correction_sigma"] < 1e-4 and len(res.history) == res.iterations
    import json
    doc = json.loads(json.dumps(res.to_dict()))
    assert doc["correlation"]["names"] == res.names and len(doc["planes"]) == len(problem.planes)


def test_a_tilted_scanner_names_what_its_bore_sight_carries():
    """A scanner mounted 14 deg forward (a channel of a dual-channel system): the scan-angle
    offset turns the beam about the scanner's tilted x-axis, a bore-sight rotation about it, so
    the roll and the heading carry it (cos 14 and -sin 14 of it). Held, they are the effective
    values and named so, and recovered as such; with the offset free it is held for that reason,
    not as an unexplained singularity."""
    from plugin.core.geo.rotations import rpy_matrix

    mounting = np.radians([0.0, 14.0, 0.0])
    true, apriori = (s.replace(mounting=mounting) for s in (TRUE, SensorModel(lever_arm=TRUE.lever_arm)))
    problem, _ = simulate(12, n_per_group=50, true=true, apriori=apriori,
                          params=default_params(scan_angle_bias=ParamSpec("fixed")))
    ex = rpy_matrix(*mounting)[:, 0]
    res = adjust(problem)
    d = res.estimability.degeneracy
    assert d["exact"] and d["parameters"] == ["boresight_roll", "boresight_heading", "scan_angle_bias"]
    assert d["determined"] == (f"boresight_roll - {ex[0]:.3f} scan_angle_bias and "
                               f"boresight_heading + {-ex[2]:.3f} scan_angle_bias") and -ex[2] > 0.2
    pj = res.parameters_json()
    assert "boresight_roll_deg" not in pj and d["determined"] in pj[EFFECTIVE_ROLL_KEY]["meaning"]
    assert "the effective bore-sight roll" in pj[EFFECTIVE_ROLL_KEY]["meaning"]
    assert "carries part of the held scan-angle offset" in pj["boresight_heading_deg"]["meaning"]
    assert "meaning" not in pj["boresight_pitch_deg"] and "meaning" not in pj["scan_angle_bias_deg"]
    from plugin.workflow.reporting import parameter_rows
    assert "boresight heading (with part of the scan-angle offset)" in {r.name for r in parameter_rows(pj)}
    for k, name in enumerate(("boresight_roll", "boresight_pitch", "boresight_heading")):
        effective = true.boresight[k] - ex[k] * true.scan_angle_bias
        assert abs(res.values[name] - effective) < 4 * res.sigmas[name], (name, res.values[name], effective)
    free = adjust(_replace(problem, params=default_params()))
    why = free.estimability.not_determinable["scan_angle_bias"]
    assert "the bore-sight roll and heading" in why and "singular" not in why


def test_prior_on_scan_angle_offset_estimates_both(flight):
    problem, _ = flight
    prior = math.radians(0.004)
    problem = _replace(problem, params=default_params(scan_angle_bias=ParamSpec("prior", 0.0, prior)))
    res = adjust(problem, AdjustOptions(snooping=False))
    assert "boresight_roll" in res.names and "scan_angle_bias" in res.names
    assert "both estimated" in res.estimability.degeneracy["resolution"]
    # the separation rests on the prior: the offset's sigma is the prior's, roll and offset correlate
    assert 0.99 * prior < res.sigmas["scan_angle_bias"] / res.sigma0 <= prior * 1.0001
    i, j = res.names.index("boresight_roll"), res.names.index("scan_angle_bias")
    assert res.correlation[i, j] > 0.99
    err, _ = errors(res)
    assert abs(err["omega_minus_offset"]) < math.radians(0.003)
    pj = res.parameters_json()
    assert pj["scan_angle_bias_deg"]["fixed"] is False and "meaning" not in pj["boresight_roll_deg"]


def test_weighted_constant_trajectory_offsets_per_strip():
    """Constant position and attitude corrections per strip (asked for: not the default), weighted
    by the trajectory accuracy; the bore-sight rests on their priors, and the check says so."""
    errs = trajectory_errors(np.random.default_rng(31), 4)
    model = TrajectoryModel(components="full", knot_spacing_s=None, position_offset_share=0.99,
                            attitude_offset_share=0.99)        # the errors: independent per strip
    problem, _ = simulate(31, n_per_group=50, trajectory_model=model, sigmas=NOISY, errors=errs)
    res = adjust(problem, AdjustOptions(vce_min_redundancy=1e9))
    assert res.strip_offsets_weighted and res.converged and res.chi2["passed"]
    err, sig = errors(res)
    for name in err:
        assert abs(err[name]) <= 3 * sig[name], (name, err[name], sig[name])
    # a common attitude error of all strips is the bore-sight: its sigma is the accuracy / sqrt(strips)
    for name in ("boresight_pitch", "omega_minus_offset"):
        assert 0.7 < sig[name] / (NOISY["roll_pitch"] / 2) < 1.2
    got = np.hstack([res.strip_offsets, res.strip_attitude_offsets])
    sd = np.hstack([res.strip_offset_sigmas, res.strip_attitude_offset_sigmas])
    assert np.all(np.abs(got - errs) < 4 * sd)
    assert not any("zero sum" in n for n in res.notes)
    # the degeneracy of constant attitude offsets with the bore-sight is named
    said = [m for m in res.estimability.messages if "constant per-strip attitude offsets are a per-strip bore-sight" in m]
    assert any("boresight_roll" in m and "trajectory attitude prior" in m for m in said), said
    assert abs(res.estimability.trajectory_correlations["boresight_roll"]) > 0.9
    # free roll offsets absorb the bore-sight roll (R_b^n R_x(d) = body-frame roll): reported, not a number
    free = estimability(_replace(problem, trajectory=TrajectoryModel(components="full", knot_spacing_s=None, free=True)))
    assert "boresight_roll" in free.not_determinable and "boresight_roll" not in free.estimable


def _replace(problem, **kw):
    import dataclasses
    return dataclasses.replace(problem, **kw)


# --- blunders and mismatching planes ----------------------------------------------------------
def test_data_snooping_rejects_gross_range_errors():
    problem, truth = simulate(21, n_per_group=70, blunders=0.01)
    res = adjust(problem)
    bad, rej = truth["bad"], res.rejected
    precision = (rej & bad).sum() / rej.sum()
    recall = (rej & bad).sum() / bad.sum()
    assert precision >= 0.8 and recall >= 0.8, (precision, recall)
    assert_recovered(res)
    assert res.chi2["passed"] and res.rounds >= 1
    # reported point by point and per plane
    listed = res.rejected_points()
    assert len(listed) == res.n_rejected and {p["reason"] for p in listed} <= {"w-test", "plane dropped"}
    assert {p["point_id"] for p in listed} == set(problem.point_id[rej].tolist())
    assert all(abs(p["w"]) > 3.29 for p in listed)
    assert sum(p["n_rejected_w"] for p in res.plane_tests) == int((res.rejection_reason == 1).sum())
    # without snooping the blunders inflate sigma0
    raw = adjust(problem, AdjustOptions(snooping=False))
    assert raw.sigma0_apriori_model > 3 and not raw.chi2["passed"] and raw.n_rejected == 0
    assert any("too optimistic" in w for w in raw.warnings)


def test_the_variance_components_settle_again_after_a_snooping_round(monkeypatch):
    """A snooping round's rejections change what the variance factors settle to: each round has
    its own vce_max_iterations, and the warning says what the last round left unsettled (the
    demo's flight spent 7 of 8 settling its plane offsets and warned after its one rejection
    round)."""
    from plugin.core.adjustment import vce

    problem, _ = simulate(21, n_per_group=70, blunders=0.01)
    real, seen = vce.converged, []

    def not_in_the_first_round(st, *args, **kw):        # the first round runs out of iterations
        seen.append(int(st.active.sum()))
        return real(st, *args, **kw) and seen[-1] != seen[0]

    monkeypatch.setattr(vce, "converged", not_in_the_first_round)
    res = adjust(problem, AdjustOptions(vce_max_iterations=3))
    assert res.rounds >= 1 and len(set(seen)) > 1
    first = max(h["vce"] for h in res.history if h["round"] == 0)
    assert max(h["vce"] for h in res.history if h["round"] >= 1) > first == 3
    assert not any("did not settle" in w for w in res.warnings), res.warnings
    monkeypatch.setattr(vce, "converged", lambda *args, **kw: False)
    res = adjust(problem, AdjustOptions(vce_max_iterations=3))
    assert any("did not settle within 3 iterations" in w for w in res.warnings)


def test_history_records_every_iteration_with_its_wall_time():
    """One history entry per iteration over all snooping rounds, each with its own wall time."""
    problem, _ = simulate(21, n_per_group=70, blunders=0.01)
    res = adjust(problem)
    assert res.rounds >= 1
    assert [h["round"] for h in res.history] == sorted(h["round"] for h in res.history)
    assert {h["round"] for h in res.history} == set(range(res.rounds + 1))
    for rnd in range(res.rounds + 1):
        its = [h["iteration"] for h in res.history if h["round"] == rnd]
        assert its == list(range(1, len(its) + 1))
    for h in res.history:
        assert isinstance(h["seconds"], float) and math.isfinite(h["seconds"]) and h["seconds"] >= 0
    one = adjust(problem, AdjustOptions(max_iterations=1, snooping=False))
    assert len(one.history) == 1 and math.isfinite(one.history[0]["seconds"]) and one.history[0]["seconds"] >= 0
    # the JSON summary carries the times
    import json
    doc = json.loads(json.dumps(res.to_dict()))
    assert [h["seconds"] for h in doc["history"]] == [h["seconds"] for h in res.history]

def test_a_plane_that_does_not_match_across_strips_is_flagged():
    problem, _ = simulate(13, n_per_group=70, shift=(3, 1, 0.20))
    res = adjust(problem)
    flagged = [p for p in res.plane_tests if p["flagged"]]
    assert [p["plane_id"] for p in flagged] == [103]
    assert "strip 1" in flagged[0]["flag_reason"]
    g = [g for g in res.group_tests if g["plane_id"] == 103 and g["strip"] == 1][0]
    assert g["flagged"] and g["excluded"] and abs(g["shift_m"] - 0.20) < 0.02
    assert_recovered(res)
    # also without snooping the per-plane test shows it, as the largest group statistic
    raw = adjust(problem, AdjustOptions(snooping=False))
    worst = max(raw.group_tests, key=lambda g: abs(g["w"] or 0))
    assert (worst["plane_id"], worst["strip"]) == (103, 1) and worst["w"] > 20
    assert [p for p in raw.plane_tests if p["plane_id"] == 103][0]["flagged"]


# --- estimability ---------------------------------------------------------------------------
def test_flat_terrain_cannot_determine_pitch_and_heading():
    problem, _ = simulate(14, n_per_group=30, planes=FLAT)
    est = estimability(problem)
    assert est.flat_terrain
    for name in ("boresight_pitch", "boresight_heading"):
        assert "flat terrain" in est.not_determinable[name]
    assert "boresight_roll" in est.estimable and "range_bias" in est.estimable
    res = adjust(problem)
    pj = res.parameters_json()
    for key in ("boresight_pitch_deg", "boresight_heading_deg"):
        assert pj[key]["fixed"] and pj[key]["sigma"] is None and "flat terrain" in pj[key]["reason"]
    assert any("flat terrain" in w for w in res.warnings)
    assert abs(omega_minus_offset(res.sensor) - omega_minus_offset(TRUE)) < math.radians(0.003)


def test_undeterminable_parameters_are_fixed_with_a_reason():
    # steady flight over flat terrain: a horizontal lever-arm error moves the points along the
    # surface (and, through the constant pitch, shifts each strip vertically as its offset does)
    problem, _ = simulate(15, n_per_group=20, planes=FLAT, wiggle=0.0)
    p = default_params(lever_x=ParamSpec("free"), lever_y=ParamSpec("free"))
    res = adjust(_replace(problem, params=p), AdjustOptions(snooping=False))
    est = res.estimability
    for name in ("lever_x", "lever_y"):
        assert est.not_determinable[name].startswith("not determinable: ")
        assert "lever" in est.not_determinable[name] and name not in res.names
        assert res.parameters_json()[name + "_m"]["sigma"] is None
    assert est.weak_directions[0]["sigma_m"] is None or est.weak_directions[0]["sigma_m"] > 0.1
    assert res.converged and "boresight_roll" in res.names


# --- the same solution as a direct least-squares solve of the same model ---------------------
def direct_solution(problem, res):
    """min v^T P v s.t. f(l0 + v, x) = 0 with scipy.optimize.least_squares: the range residual of
    each point is solved from its plane condition along the ray, the unknowns are the estimated
    parameters, the trajectory corrections' knot values (the adjustment's knots and priors), the
    planes and the other 7 residuals per point."""
    from scipy.optimize import least_squares

    D = _prepare(problem, AdjustOptions())
    lay = D.layout
    n, S = problem.rho.size, problem.n_strips
    s7 = np.sqrt(np.append(D.var[:6], D.var[7]))
    sig_range = math.sqrt(D.var[6])
    x0 = _sensor_vector(problem.sensor)
    cal = [PARAMETERS.index(k) for k in res.names]
    priors = [(c, problem.params[PARAMETERS[i]]) for c, i in enumerate(cal)
              if problem.params[PARAMETERS[i]].mode == "prior"]
    comps = list(lay.components)
    if D.weighted:                          # every knot value, with its prior
        n_off = lay.size
        chol = [(pb.index, np.linalg.cholesky(pb.precision(np.ones(6)))) for pb in D.priors]
    else:                                   # free one-knot height offsets with the zero-sum datum, or none
        assert comps in ([], [2]) and lay.size in (0, S)
        n_off = S - 1 if comps else 0
    a_knot, b_knot, lam = lay.place(np.asarray(problem.strip), problem.time)
    ia = lay.start[problem.strip] + a_knot * lay.n_comp
    ib = lay.start[problem.strip] + b_knot * lay.n_comp
    kinds = [0 if p.control is None else (2 if p.control.get("fixed") else 1) for p in problem.planes]
    est_planes = [j for j, k in enumerate(kinds) if k != 2]
    n0 = np.array([p.normal for p in problem.planes])
    e1, e2 = plane_basis(n0)
    nx = len(cal) + n_off + 3 * len(est_planes)

    def unpack(z):
        x = x0.copy()
        x[cal] = z[:len(cal)]
        t = np.zeros(lay.size)
        zo = z[len(cal):len(cal) + n_off]
        if D.weighted:
            t[:] = zo
        elif n_off:
            t[:-1] = zo
            t[-1] = -zo.sum()                 # the zero-sum datum of the adjustment
        normals, ds = n0.copy(), np.array([p.d for p in problem.planes])
        q = z[len(cal) + n_off:nx].reshape(-1, 3)
        for (a, b, d), j in zip(q, est_planes):
            nn = n0[j] + a * e1[j] + b * e2[j]
            normals[j], ds[j] = nn / np.linalg.norm(nn), d
        return x, t, normals, ds, z[nx:].reshape(n, 7)

    def corrections(t):
        o = np.zeros((n, 6))
        for ci, c in enumerate(comps):
            o[:, c] = (1 - lam) * t[ia + ci] + lam * t[ib + ci]
        return o

    def residuals(z):
        x, t, normals, ds, v = unpack(z)
        sensor = _vector_sensor(x, problem.sensor.mounting)
        nrm = normals[problem.plane]
        o = corrections(t)
        pos = problem.pos + np.einsum("nij,nj->ni", problem.r_nl, v[:, :3]) + o[:, :3]
        m = problem.r_nl @ r_b2n(problem.roll + v[:, 3] + o[:, 3], problem.pitch + v[:, 4] + o[:, 4],
                                 problem.heading + v[:, 5] + o[:, 5])
        th = problem.theta + v[:, 6] + sensor.scan_angle_bias
        u = np.column_stack([np.zeros(n), np.sin(th), np.cos(th)]) @ sensor.r_scanner_to_body().T
        p0 = pos + np.einsum("nij,j->ni", m, sensor.lever_arm)
        ray = np.einsum("nij,nj->ni", m, u)
        rho_true = -(np.einsum("ni,ni->n", nrm, p0) + ds[problem.plane]) / np.einsum("ni,ni->n", nrm, ray)
        v_rho = (rho_true - sensor.range_bias) / (1 + sensor.range_scale) - problem.rho
        out = [(v / s7).ravel(), v_rho / sig_range]
        out.append(np.array([(x[cal[c]] - (p.value if p.value is not None else x0[cal[c]])) / p.sigma
                             for c, p in priors]))
        for j, k in enumerate(kinds):
            if k == 1:
                c = problem.planes[j].control
                q = c["centroid"]          # the control's offset is the distance at its surveyed centroid
                out.append(np.array([e1[j] @ normals[j] / c["sigma_angle"], e2[j] @ normals[j] / c["sigma_angle"],
                                     (normals[j] @ q + ds[j] - problem.planes[j].normal @ q - problem.planes[j].d)
                                     / c["sigma_d"]]))
        if D.weighted:
            out += [L.T @ t[idx] for idx, L in chol]
        return np.concatenate(out)

    zs = np.concatenate([x0[cal], np.zeros(n_off), np.column_stack([np.zeros(len(est_planes)), np.zeros(len(est_planes)),
                         [problem.planes[j].d for j in est_planes]]).ravel(), np.zeros(7 * n)])
    steps = np.concatenate([[1e-4 if PARAMETERS[i] == "range_bias" else 1e-8 for i in cal],
                            np.full(n_off, 1e-6), np.tile([1e-7, 1e-7, 1e-4], len(est_planes)), np.tile(1e-4 * s7, n)])

    # the residual rows: 7 n observation residuals, n range residuals (nonlinear), the calibration
    # priors, 3 per weighted control plane (nonlinear), the trajectory priors (linear)
    n_cal_prior = len(priors)
    ctrl_planes = [j for j, k in enumerate(kinds) if k == 1]
    first_ctrl = 8 * n + n_cal_prior
    first_traj = first_ctrl + 3 * len(ctrl_planes)
    # column groups whose nonlinear rows are disjoint: one per calibration parameter; knots of one
    # component and parity (a point depends on two neighbouring knots); a, b, d of every plane; the
    # point residuals by kind
    groups = [[c] for c in range(len(cal))]
    if D.weighted and n_off:
        knot_of = np.zeros(lay.size, int)
        comp_of = np.zeros(lay.size, int)
        for s_ in range(S):
            for ci in range(lay.n_comp):
                idx = lay.comp_index(s_, ci)
                knot_of[idx], comp_of[idx] = np.arange(idx.size), ci
        for ci in range(lay.n_comp):
            for parity in (0, 1):
                g = list(len(cal) + np.flatnonzero((comp_of == ci) & (knot_of % 2 == parity)))
                if g:
                    groups.append(g)
    else:
        groups += [[len(cal) + k] for k in range(n_off)]
    groups += [list(len(cal) + n_off + 3 * np.arange(len(est_planes)) + a) for a in range(3)]
    col_plane = {}
    for q, j in enumerate(est_planes):
        for a in range(3):
            col_plane[len(cal) + n_off + 3 * q + a] = j

    def owner_rows(col):
        """The nonlinear rows column ``col`` can change."""
        if col < len(cal):
            return np.r_[7 * n + np.arange(n), first_ctrl + np.arange(3 * len(ctrl_planes))]
        if col < len(cal) + n_off:
            if not D.weighted:
                return 7 * n + np.arange(n)
            return 7 * n + np.flatnonzero((ia // lay.n_comp == (col - len(cal)) // lay.n_comp)
                                          | (ib // lay.n_comp == (col - len(cal)) // lay.n_comp))
        j = col_plane[col]
        rows = 7 * n + np.flatnonzero(problem.plane == j)
        if j in ctrl_planes:
            rows = np.r_[rows, first_ctrl + 3 * ctrl_planes.index(j) + np.arange(3)]
        return rows

    def jac(z):
        """Central differences of the nonlinear rows by column groups; the linear rows (the
        observation residuals and the priors) exactly."""
        r0 = residuals(z)
        jm = np.zeros((r0.size, z.size))
        for g in groups:
            dzp = np.zeros_like(z)
            dzp[g] = steps[g]
            col = (residuals(z + dzp) - residuals(z - dzp)) / (2 * steps[g[0]])
            for c in g:
                rows = owner_rows(c)
                jm[rows, c] = col[rows]
        for a in range(7):                      # the point residuals: v / s7 and the range rows
            g = nx + 7 * np.arange(n) + a
            dzp = np.zeros_like(z)
            dzp[g] = steps[g]
            col = (residuals(z + dzp) - residuals(z - dzp)) / (2 * steps[g[0]])
            jm[7 * n + np.arange(n), g] = col[7 * n + np.arange(n)]
            jm[7 * np.arange(n) + a, g] = 1.0 / s7[a]
        for r, (c, p) in enumerate(priors):
            jm[8 * n + r, c] = 1.0 / p.sigma
        if D.weighted:
            row = first_traj
            for idx, L in chol:
                jm[row:row + idx.size, len(cal) + idx] = L.T
                row += idx.size
        return jm

    sol = least_squares(residuals, zs, jac=jac, method="trf", tr_solver="exact", x_scale="jac", xtol=1e-15, ftol=1e-15,
                        gtol=1e-15, max_nfev=100)
    return unpack(sol.x), float(np.sum(sol.fun ** 2))


NOISY = {**SIGMAS, "position_h": 0.03, "position_v": 0.05, "roll_pitch": math.radians(0.003),
         "heading": math.radians(0.005), "position_noise": 0.01, "attitude_noise": math.radians(0.0007)}


def trajectory_errors(rng, n_strips, sig=NOISY):
    """Strip-constant trajectory errors drawn from the trajectory accuracy."""
    return rng.normal(0, 1, (n_strips, 6)) * [sig["position_h"], sig["position_h"], sig["position_v"],
                                               sig["roll_pitch"], sig["roll_pitch"], sig["heading"]]


@pytest.mark.parametrize("case", ["tie planes, zero-sum height offsets, prior", "control planes",
                                  "weighted constant offsets", "weighted time-varying corrections"])
def test_same_estimates_as_a_direct_least_squares_solution(case):
    if case.startswith("weighted constant"):
        problem, _ = simulate(18, n_per_group=3, planes=ROOFS[:6], strips=STRIPS[:3], sigmas=NOISY,
                              trajectory_model=TrajectoryModel(components="full", knot_spacing_s=None),
                              errors=trajectory_errors(np.random.default_rng(3), 3))
    elif case.startswith("weighted time"):
        sig = dict(NOISY, position_wander=0.01, attitude_wander=math.radians(0.002))
        problem, _ = simulate(19, n_per_group=3, planes=ROOFS[:8], strips=STRIPS[:3], sigmas=sig,
                              trajectory_model=TrajectoryModel(components="full", knot_spacing_s=6.0,
                                                               min_planes_per_interval=2),
                              errors=trajectory_errors(np.random.default_rng(4), 3))
    elif case.startswith("tie"):
        problem, _ = simulate(16, n_per_group=3, planes=ROOFS[:6], strips=STRIPS[:3],
                              params=default_params(scan_angle_bias=ParamSpec("prior", 0.0, math.radians(0.005))))
    else:
        problem, _ = simulate(17, n_per_group=3, planes=ROOFS[:6], strips=STRIPS[:3], trajectory_model=FREE_NONE,
                              errors=np.zeros((3, 6)), params=default_params(range_scale=ParamSpec("prior", 0.0, 1e-4)))
        problem.planes[0] = PlaneInit(plane_normal(35, 90), float(-plane_normal(35, 90) @ [-250, 350, 0]),
                                      {"fixed": True}, 100)
        problem.planes[5] = PlaneInit(plane_normal(30, 45), float(-plane_normal(30, 45) @ [-100, 120, 0]),
                                      {"fixed": False, "sigma_angle": math.radians(0.05), "sigma_d": 0.01,
                                       "centroid": np.array([-100.0, 120.0, 0.0])}, 105)
    res = adjust(problem, AdjustOptions(snooping=False, tolerance=1e-14, max_iterations=12, variance_components=False))
    (x, t, normals, ds, _), vtpv = direct_solution(problem, res)
    for name in res.names:
        got, want = res.values[name], x[PARAMETERS.index(name)]
        assert abs(got - want) < 1e-6 * res.sigmas[name], (name, got, want, res.sigmas[name])
    lay = _prepare(problem, AdjustOptions()).layout
    for s, tc in enumerate(res.trajectory_corrections):
        assert np.array_equal(tc.knots, lay.knots[s])
        for ci, c in enumerate(lay.components):
            want = t[lay.comp_index(s, ci)]
            got = tc.position[:, c] if c < 3 else tc.attitude[:, c - 3]
            sd = tc.position_sigma[:, c] if c < 3 else tc.attitude_sigma[:, c - 3]
            # the direct solver's difference quotients limit it (its v^T P v is the larger one)
            assert np.all(np.abs(got - want) <= 1e-5 * sd + 1e-12), (s, c, got, want)
    tilt = np.linalg.norm(res.plane_normals - normals, axis=1)
    live = res.plane_sigma_angle > 0
    assert np.all(tilt[live] < 1e-6 * res.plane_sigma_angle[live]) and np.all(tilt[~live] < 1e-14)
    assert np.all(np.abs(res.plane_d - ds) <= 1e-6 * res.plane_sigma_d + 1e-12)
    assert np.isclose(res.history[-1]["vtpv"], vtpv, rtol=1e-9)
    if case.startswith("weighted time"):
        assert res.strip_offsets_weighted and all(tc.knots.size >= 2 for tc in res.trajectory_corrections)
    elif case.startswith("weighted"):
        assert res.strip_offsets_weighted and all(tc.knots.size == 1 for tc in res.trajectory_corrections)
    elif case.startswith("tie"):
        assert {"boresight_roll", "scan_angle_bias"} <= set(res.names) and res.trajectory_components == (2,)
    else:
        assert "range_scale" in res.names and res.trajectory_components == ()


def test_progress_is_reported_and_cancel_stops_the_adjustment(flight):
    from plugin.core.errors import Cancelled
    from plugin.core.progress import Progress

    class Recorder(Progress):
        def __init__(self, stop_after):
            super().__init__()
            self.seen, self.stop_after = [], stop_after

        def report(self, fraction, message):
            self.seen.append((fraction, message))

        def is_canceled(self):
            return len(self.seen) > self.stop_after

    problem, _ = flight
    rec = Recorder(stop_after=10 ** 6)
    res = adjust(problem, progress=rec)
    fractions = [f for f, _ in rec.seen]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert sum("iteration" in m for _, m in rec.seen) == res.iterations
    with pytest.raises(Cancelled):
        adjust(problem, progress=Recorder(stop_after=2))


# --- validation -----------------------------------------------------------------------------
@pytest.mark.parametrize("change, error, words", [
    (dict(pos=np.zeros((5, 2))), AdjustmentError, "pos: shape"),
    (dict(rho="nan"), AdjustmentError, "rho: non-finite value at point 7"),
    (dict(strip="big"), AdjustmentError, "strip[0] = 9 is outside 0..3"),
    (dict(params={"boresight_yaw": ParamSpec()}), ConfigError, "estimate.boresight_yaw"),
    (dict(params={"range_bias": ParamSpec("prior", 0.0, -1.0)}), ConfigError, "sigma > 0"),
    (dict(sigmas={**SIGMAS, "range": 0.0}), AdjustmentError, "sigmas['range'] = 0.0"),
    (dict(trajectory=TrajectoryModel(components="zz")), ConfigError, "strip_offsets"),
    (dict(planes="two"), AdjustmentError, "2 planes"),
    (dict(plane="few"), AdjustmentError, "plane 101: 2 points"),
])
def test_invalid_input_is_refused_before_iterating(flight, change, error, words):
    problem, _ = flight
    kw = dict(change)
    if kw.get("rho") == "nan":
        rho = problem.rho.copy()
        rho[7] = np.nan
        kw["rho"] = rho
    if kw.get("strip") == "big":
        s = problem.strip.copy()
        s[0] = 9
        kw["strip"] = s
    if kw.get("planes") == "two":
        kw = dict(planes=problem.planes[:2], plane=np.minimum(problem.plane, 1))
    if isinstance(kw.get("plane"), str):
        pl = problem.plane.copy()
        pl[pl == 1] = 0
        pl[:2] = 1
        kw["plane"] = pl
    with pytest.raises(error) as exc:
        adjust(_replace(problem, **kw))
    assert words in str(exc.value)
