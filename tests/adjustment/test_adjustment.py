"""The Gauss-Helmert adjustment on synthetic flights made here with the geo-referencing model:
rays of a TRUE sensor model intersect known planes, noise is added to the observations, and the
adjustment starts from the a priori (zero) values."""

import math

import numpy as np
import pytest

from plugin.core.adjustment.estimability import estimability
from plugin.core.adjustment.linearize import condition
from plugin.core.adjustment.problem import (
    _OFFSET_COMPONENTS,
    _OFFSET_NAMES,
    OBSERVATIONS,
    AdjustmentProblem,
    AdjustOptions,
    ParamSpec,
    PlaneInit,
    _sensor_vector,
    _vector_sensor,
    plane_basis,
)
from plugin.core.adjustment.solve import adjust
from plugin.core.config import PARAMETERS
from plugin.core.errors import AdjustmentError, ConfigError
from plugin.core.geo.ellipsoid import ecef_to_geodetic
from plugin.core.geo.frames import LocalFrame
from plugin.core.geo.rotations import r_b2n
from plugin.core.geo.sensor import SensorModel, body_vector

FRAME = LocalFrame(math.radians(47.0), math.radians(8.0), 400.0)
SIGMAS = {"position_h": 0.01, "position_v": 0.01, "roll_pitch": math.radians(0.0007),
          "heading": math.radians(0.0015), "range": 0.01, "scan_angle": math.radians(0.0005)}
TRUE = SensorModel.from_degrees(lever_arm=(0.1, 0.0, -0.2), boresight_deg=(0.05, -0.04, 0.08),
                                    range_bias=0.05, scan_angle_bias_deg=0.01)
APRIORI = SensorModel(lever_arm=np.array([0.1, 0.0, -0.2]))
#: (east, north, half size, slope deg, aspect deg) of the plane patches in frame L
ROOFS = [(-250, 350, 15, 35, 90), (-100, 350, 15, 30, 0), (100, 350, 15, 40, 270), (250, 350, 15, 30, 180),
         (-250, 120, 15, 40, 270), (-100, 120, 15, 30, 45), (100, 120, 15, 35, 90), (250, 120, 15, 25, 315),
         (-250, -150, 15, 30, 180), (-100, -150, 15, 40, 90), (100, -150, 15, 30, 225), (250, -150, 15, 40, 270),
         (0, 0, 20, 0, 0), (-150, -380, 20, 2, 60), (150, -380, 15, 35, 135)]
FLAT = [(x, y, s, 0.0, 0.0) for x, y, s, _, _ in ROOFS]
#: (start east, start north, course deg, height, length): opposite directions, two heights, a cross line
STRIPS = [(-400, -600, 0, 1000, 1200), (400, 600, 180, 1000, 1200), (0, -600, 0, 1500, 1200),
          (-600, 0, 90, 1100, 1200)]
SPEED = 60.0


def plane_normal(slope_deg, aspect_deg):
    s, a = math.radians(slope_deg), math.radians(aspect_deg)
    return np.array([math.sin(s) * math.sin(a), math.sin(s) * math.cos(a), math.cos(s)])


def trajectory(spec, t, phase, wiggle=1.0):
    """Positions in L and attitude of strip `spec` at times t (s); wiggle scales the attitude motion."""
    e0, n0, course, height, _ = spec
    c = math.radians(course)
    u = np.array([math.sin(c), math.cos(c), 0.0])
    pos = np.array([e0, n0, height]) + SPEED * t[:, None] * u
    pos[:, 2] += 0.5 * np.sin(0.05 * t + phase)
    roll = wiggle * np.radians(1.5) * np.sin(0.4 * t + phase)
    pitch = np.radians(1.0) + wiggle * np.radians(0.8) * np.sin(0.25 * t + 2 * phase)
    heading = c + wiggle * np.radians(1.0) * np.sin(0.1 * t + 3 * phase)
    return pos, roll, pitch, heading


def r_nl_at(pos_l):
    lat, lon, _ = ecef_to_geodetic(FRAME.to_ecef(pos_l))
    return FRAME.r_n2l(lat, lon)


def look(x, spec, t, phase, sensor, wiggle):
    """Scanner-frame vector u of targets x (N, 3) seen at times t."""
    pos, roll, pitch, heading = trajectory(spec, t, phase, wiggle)
    rnl = r_nl_at(pos)
    m = rnl @ r_b2n(roll, pitch, heading)
    rb = np.einsum("nji,nj->ni", m, x - pos)
    return (rb - sensor.lever_arm) @ sensor.r_scanner_to_body(), pos, roll, pitch, heading, rnl


HEIGHT_ERRORS = np.array([[0, 0, dz, 0, 0, 0] for dz in (0.03, -0.02, 0.01, 0.0)])


def simulate(seed, n_per_group=50, planes=ROOFS, strips=STRIPS, true=TRUE, apriori=APRIORI, sigmas=SIGMAS,
             errors=HEIGHT_ERRORS, strip_offsets="z", blunders=0.0, shift=None, params=None, fov_deg=40,
             wiggle=1.0, **problem_kw):
    """A synthetic AdjustmentProblem and its truth. errors (strips, 6): each strip's constant
    trajectory error (position in L, roll, pitch, heading), the true strip offsets; per-pulse
    noise at the sigmas (the noise keys when given). shift = (plane, strip, metres) moves one
    strip's points of one plane along the plane normal (a plane that does not match)."""
    rng = np.random.default_rng(seed)
    errors = np.asarray(errors, dtype=float)
    cols = {k: [] for k in ("pos", "rnl", "roll", "pitch", "heading", "rho", "theta", "strip", "plane", "x")}
    for k, spec in enumerate(strips):
        phase = 0.7 * k
        for j, (e, n, half, slope, aspect) in enumerate(planes):
            nv = plane_normal(slope, aspect)
            xy = np.array([e, n]) + rng.uniform(-half, half, (n_per_group, 2))
            z = -(nv[0] * (xy[:, 0] - e) + nv[1] * (xy[:, 1] - n)) / nv[2]
            x = np.column_stack([xy, z])
            if shift is not None and shift[0] == j and shift[1] == k:
                x = x + shift[2] * nv
            c = math.radians(spec[2])
            t = ((x[:, 0] - spec[0]) * math.sin(c) + (x[:, 1] - spec[1]) * math.cos(c)) / SPEED
            for _ in range(8):   # Newton on the along-track component
                u0 = look(x, spec, t, phase, true, wiggle)[0][:, 0]
                u1 = look(x, spec, t + 1e-3, phase, true, wiggle)[0][:, 0]
                t = t - u0 / ((u1 - u0) / 1e-3)
            u, pos, roll, pitch, heading, rnl = look(x, spec, t, phase, true, wiggle)
            assert np.abs(u[:, 0]).max() < 1e-6
            theta = np.arctan2(u[:, 1], u[:, 2])
            ok = (np.abs(theta) < math.radians(fov_deg)) & (t > 0) & (t < spec[4] / SPEED)
            rho = np.hypot(u[:, 1], u[:, 2])
            cols["pos"].append(pos[ok] - errors[k, :3])
            for name, val in (("rnl", rnl), ("roll", roll - errors[k, 3]), ("pitch", pitch - errors[k, 4]),
                              ("heading", heading - errors[k, 5]),
                              ("rho", (rho - true.range_bias) / (1 + true.range_scale)),
                              ("theta", theta - true.scan_angle_bias), ("x", x)):
                cols[name].append(val[ok])
            cols["strip"].append(np.full(ok.sum(), k))
            cols["plane"].append(np.full(ok.sum(), j))
    a = {k: np.concatenate(v) for k, v in cols.items()}
    n = a["rho"].size
    s = sigmas
    if "position_noise" in s:
        sp, sa = [s["position_noise"]] * 3, [s["attitude_noise"]] * 3
    else:
        sp, sa = [s["position_h"], s["position_h"], s["position_v"]], [s["roll_pitch"], s["roll_pitch"], s["heading"]]
    a["pos"] = a["pos"] + np.einsum("nij,nj->ni", a["rnl"], rng.normal(0, 1, (n, 3)) * sp)
    a["roll"] = a["roll"] + rng.normal(0, sa[0], n)
    a["pitch"] = a["pitch"] + rng.normal(0, sa[1], n)
    a["heading"] = a["heading"] + rng.normal(0, sa[2], n)
    a["rho"] = a["rho"] + rng.normal(0, s["range"], n)
    a["theta"] = a["theta"] + rng.normal(0, s["scan_angle"], n)
    bad = np.zeros(n, dtype=bool)
    if blunders:
        bad[rng.choice(n, int(round(blunders * n)), replace=False)] = True
        a["rho"][bad] += rng.choice([-1, 1], bad.sum()) * rng.uniform(0.5, 2.0, bad.sum())
    problem = AdjustmentProblem(
        sensor=apriori, pos=a["pos"], r_nl=a["rnl"], roll=a["roll"], pitch=a["pitch"], heading=a["heading"],
        rho=a["rho"], theta=a["theta"], strip=a["strip"], plane=a["plane"], planes=[],
        sigmas=dict(sigmas), params=params if params is not None else default_params(),
        strip_offsets=strip_offsets, n_strips=len(strips), point_id=np.arange(n) + 1000, **problem_kw)
    problem.planes = fit_planes(problem, len(planes))
    return problem, {"bad": bad, "x": a["x"], "errors": errors}


def default_params(**kw):
    p = {n: ParamSpec("fixed") for n in PARAMETERS}
    for n in ("boresight_roll", "boresight_pitch", "boresight_heading", "range_bias", "scan_angle_bias"):
        p[n] = ParamSpec("free")
    p.update(kw)
    return p


def fit_planes(problem, n_planes):
    """Start planes: least-squares fits of the points georeferenced with the a priori sensor."""
    rb = body_vector(problem.rho, problem.theta, problem.sensor)
    rn = np.einsum("nij,nj->ni", r_b2n(problem.roll, problem.pitch, problem.heading), rb)
    p = problem.pos + np.einsum("nij,nj->ni", problem.r_nl, rn)
    out = []
    for j in range(n_planes):
        q = p[problem.plane == j]
        c = q.mean(axis=0)
        nv = np.linalg.svd(q - c, full_matrices=False)[2][-1]
        nv = nv if nv[2] >= 0 else -nv
        out.append(PlaneInit(normal=nv, d=float(-nv @ c), plane_id=100 + j))
    return out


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
    problem, _ = simulate(2, n_per_group=3, strips=STRIPS[:2], apriori=sensor, strip_offsets="xyz",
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
    # strip attitude offsets ("full"): their columns are A's attitude columns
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
    for key in ("boresight_roll_deg", "boresight_pitch_deg", "boresight_heading_deg", "range_bias_m"):
        assert not pj[key]["fixed"] and math.isfinite(pj[key]["sigma"]) and pj[key]["significant"]
    assert np.isclose(pj["boresight_pitch_deg"]["value"], math.degrees(res.sensor.boresight[1]))
    for key in ("lever_x_m", "lever_y_m", "lever_z_m", "range_scale"):
        assert pj[key]["fixed"] and "user" in pj[key]["reason"]
    # strip height offsets are relative to the block mean (zero-sum datum)
    true_rel = truth["errors"][:, 2] - truth["errors"][:, 2].mean()
    assert np.isclose(res.strip_offsets[:, 2].sum(), 0, atol=1e-9)
    assert np.all(np.abs(res.strip_offsets[:, 2] - true_rel) < 4 * res.strip_offset_sigmas[:, 2] + 1e-3)
    # history and JSON summary
    assert res.history[-1]["max_correction_sigma"] < 1e-4 and len(res.history) == res.iterations
    import json
    doc = json.loads(json.dumps(res.to_dict()))
    assert doc["correlation"]["names"] == res.names and len(doc["planes"]) == len(problem.planes)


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
    assert res.parameters_json()["scan_angle_bias_deg"]["fixed"] is False


def test_weighted_trajectory_offsets_per_strip():
    """strip_offsets "full" with per-pulse noise sigmas: position and attitude errors constant per
    strip, weighted by the trajectory accuracy; the bore-sight rests on their priors."""
    errs = trajectory_errors(np.random.default_rng(31), 4)
    problem, _ = simulate(31, n_per_group=50, strip_offsets="full", sigmas=NOISY, errors=errs)
    res = adjust(problem)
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
    # free roll offsets absorb the bore-sight roll (R_b^n R_x(d) = body-frame roll): reported, not a number
    free = estimability(_replace(problem, strip_offsets_free=True))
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
    assert raw.sigma0 > 3 and not raw.chi2["passed"] and raw.n_rejected == 0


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
    parameters, the planes and the other 7 residuals per point."""
    from scipy.optimize import least_squares

    n, S = problem.rho.size, problem.n_strips
    sig = problem.sigmas
    trajectory = np.array([sig["position_h"], sig["position_h"], sig["position_v"], sig["roll_pitch"],
                           sig["roll_pitch"], sig["heading"]])
    pulse = (np.array([sig["position_noise"]] * 3 + [sig["attitude_noise"]] * 3) if "position_noise" in sig
             else trajectory)
    s7 = np.append(pulse, sig["scan_angle"])
    x0 = _sensor_vector(problem.sensor)
    cal = [PARAMETERS.index(k) for k in res.names if k in PARAMETERS]
    priors = [(c, problem.params[PARAMETERS[i]]) for c, i in enumerate(cal)
              if problem.params[PARAMETERS[i]].mode == "prior"]
    comps = list(_OFFSET_COMPONENTS[problem.strip_offsets])
    if res.strip_offsets_weighted:          # every strip offset, with its prior
        n_off = S * len(comps)
    else:                                   # free height offsets with the zero-sum datum, or none
        assert comps in ([], [2])
        n_off = S - 1 if comps else 0
    kinds = [0 if p.control is None else (2 if p.control.get("fixed") else 1) for p in problem.planes]
    est_planes = [j for j, k in enumerate(kinds) if k != 2]
    n0 = np.array([p.normal for p in problem.planes])
    e1, e2 = plane_basis(n0)
    nx = len(cal) + n_off + 3 * len(est_planes)

    def unpack(z):
        x = x0.copy()
        x[cal] = z[:len(cal)]
        off = np.zeros((S, 6))
        zo = z[len(cal):len(cal) + n_off]
        if res.strip_offsets_weighted:
            off[:, comps] = zo.reshape(S, len(comps))
        elif n_off:
            off[:-1, 2] = zo
            off[-1, 2] = -zo.sum()            # the zero-sum datum of the adjustment
        normals, ds = n0.copy(), np.array([p.d for p in problem.planes])
        q = z[len(cal) + n_off:nx].reshape(-1, 3)
        for (a, b, d), j in zip(q, est_planes):
            nn = n0[j] + a * e1[j] + b * e2[j]
            normals[j], ds[j] = nn / np.linalg.norm(nn), d
        return x, off, normals, ds, z[nx:].reshape(n, 7)

    def residuals(z):
        x, off, normals, ds, v = unpack(z)
        sensor = _vector_sensor(x, problem.sensor.mounting)
        nrm = normals[problem.plane]
        o = off[problem.strip]
        pos = problem.pos + np.einsum("nij,nj->ni", problem.r_nl, v[:, :3]) + o[:, :3]
        m = problem.r_nl @ r_b2n(problem.roll + v[:, 3] + o[:, 3], problem.pitch + v[:, 4] + o[:, 4],
                                     problem.heading + v[:, 5] + o[:, 5])
        th = problem.theta + v[:, 6] + sensor.scan_angle_bias
        u = np.column_stack([np.zeros(n), np.sin(th), np.cos(th)]) @ sensor.r_scanner_to_body().T
        p0 = pos + np.einsum("nij,j->ni", m, sensor.lever_arm)
        ray = np.einsum("nij,nj->ni", m, u)
        rho_true = -(np.einsum("ni,ni->n", nrm, p0) + ds[problem.plane]) / np.einsum("ni,ni->n", nrm, ray)
        v_rho = (rho_true - sensor.range_bias) / (1 + sensor.range_scale) - problem.rho
        out = [(v / s7).ravel(), v_rho / sig["range"]]
        out.append(np.array([(x[cal[c]] - (p.value if p.value is not None else x0[cal[c]])) / p.sigma
                             for c, p in priors]))
        for j, k in enumerate(kinds):
            if k == 1:
                c = problem.planes[j].control
                out.append(np.array([e1[j] @ normals[j] / c["sigma_angle"], e2[j] @ normals[j] / c["sigma_angle"],
                                     (ds[j] - problem.planes[j].d) / c["sigma_d"]]))
        if res.strip_offsets_weighted:
            out.append((off[:, comps] / trajectory[comps]).ravel())
        return np.concatenate(out)

    groups = [[k] for k in range(len(cal) + n_off)]          # columns sharing no residual row
    groups += [list(len(cal) + n_off + 3 * np.arange(len(est_planes)) + a) for a in range(3)]
    groups += [list(nx + 7 * np.arange(n) + a) for a in range(7)]
    off_steps = np.tile([1e-4 if c < 3 else 1e-7 for c in comps], S) if res.strip_offsets_weighted else np.full(n_off, 1e-4)
    steps = np.concatenate([[1e-4 if PARAMETERS[i] == "range_bias" else 1e-8 for i in cal], off_steps,
                            np.tile([1e-7, 1e-7, 1e-4], len(est_planes)), np.tile(1e-4 * s7, n)])

    def jac(z):
        """Central differences, grouped: the columns of a group touch disjoint rows."""
        r0 = residuals(z)
        jm = np.zeros((r0.size, z.size))
        for g in groups:
            dzp = np.zeros_like(z)
            dzp[g] = steps[g]
            col = (residuals(z + dzp) - residuals(z - dzp)) / (2 * steps[g[0]])
            if len(g) == 1:
                jm[:, g[0]] = col
                continue
            owner = np.full(r0.size, -1)          # the column of each touched row
            if g[0] >= nx:                        # point residuals: rows 7 i + a and 7 n + i
                i = (np.asarray(g) - nx) // 7
                owner[7 * i + (g[0] - nx) % 7] = g
                owner[7 * n + i] = g
            else:                                 # plane parameters: the rows of the plane's points and pseudo-obs
                j = np.array(est_planes)
                pts = np.flatnonzero(np.isin(problem.plane, j))
                col_of_plane = dict(zip(j, g))
                owner[7 * n + pts] = [col_of_plane[q] for q in problem.plane[pts]]
                base = 8 * n + len(priors)
                for q in [jj for jj, k in enumerate(kinds) if k == 1]:
                    owner[base:base + 3] = col_of_plane[q]
                    base += 3
            rows = np.flatnonzero(owner >= 0)
            jm[rows, owner[rows]] = col[rows]
        return jm

    zs = np.concatenate([x0[cal], np.zeros(n_off), np.column_stack([np.zeros(len(est_planes)), np.zeros(len(est_planes)),
                         [problem.planes[j].d for j in est_planes]]).ravel(), np.zeros(7 * n)])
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
                                  "weighted full strip offsets"])
def test_same_estimates_as_a_direct_least_squares_solution(case):
    if case.startswith("weighted"):
        problem, _ = simulate(18, n_per_group=3, planes=ROOFS[:6], strips=STRIPS[:3], strip_offsets="full",
                              sigmas=NOISY, errors=trajectory_errors(np.random.default_rng(3), 3))
    elif case.startswith("tie"):
        problem, _ = simulate(16, n_per_group=3, planes=ROOFS[:6], strips=STRIPS[:3],
                              params=default_params(scan_angle_bias=ParamSpec("prior", 0.0, math.radians(0.005))))
    else:
        problem, _ = simulate(17, n_per_group=3, planes=ROOFS[:6], strips=STRIPS[:3], strip_offsets="none",
                              errors=np.zeros((3, 6)), params=default_params(range_scale=ParamSpec("prior", 0.0, 1e-4)))
        problem.planes[0] = PlaneInit(plane_normal(35, 90), float(-plane_normal(35, 90) @ [-250, 350, 0]),
                                          {"fixed": True}, 100)
        problem.planes[5] = PlaneInit(plane_normal(30, 45), float(-plane_normal(30, 45) @ [-100, 120, 0]),
                                          {"fixed": False, "sigma_angle": math.radians(0.05), "sigma_d": 0.01}, 105)
    res = adjust(problem, AdjustOptions(snooping=False, tolerance=1e-14, max_iterations=12))
    (x, off, normals, ds, _), vtpv = direct_solution(problem, res)
    for name in res.names:
        if name in PARAMETERS:
            got, want = res.values[name], x[PARAMETERS.index(name)]
        else:
            kind, k = name[:-1].split("[")
            got, want = res.values[name], off[int(k), _OFFSET_NAMES.index(kind)]
        assert abs(got - want) < 1e-6 * res.sigmas[name], (name, got, want, res.sigmas[name])
    tilt = np.linalg.norm(res.plane_normals - normals, axis=1)
    live = res.plane_sigma_angle > 0
    assert np.all(tilt[live] < 1e-6 * res.plane_sigma_angle[live]) and np.all(tilt[~live] < 1e-14)
    assert np.all(np.abs(res.plane_d - ds) <= 1e-6 * res.plane_sigma_d + 1e-12)
    assert np.isclose(res.history[-1]["vtpv"], vtpv, rtol=1e-9)
    if case.startswith("weighted"):
        assert res.strip_offsets_weighted and {"strip_dx[0]", "strip_dheading[2]"} <= set(res.names)
    elif case.startswith("tie"):
        assert {"boresight_roll", "scan_angle_bias", "strip_dz[0]"} <= set(res.names)
    else:
        assert "range_scale" in res.names and not any(k.startswith("strip") for k in res.names)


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
    (dict(strip_offsets="zz"), ConfigError, "strip_offsets"),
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
