"""The time-varying trajectory corrections, the variance components and what the result says
(datum, range bias, held parameters), on synthetic flights (tests/adjustment/flights.py)."""

import dataclasses
import math

import numpy as np
import pytest

from plugin.core.adjustment.linearize import points_local
from plugin.core.adjustment.problem import AdjustOptions, ParamSpec, PlaneInit, TrajectoryModel
from plugin.core.adjustment.solve import adjust
from plugin.core.adjustment.trajectory import place_knots
from plugin.core.geo.sensor import forward
from plugin.core.geo.trajectory_correction import TrajectoryCorrection
from plugin.workflow.commands.calibrate import corrected_local

from . import flights as F

TRUE_EFFECTIVE = {"boresight_roll": F.TRUE.boresight[0] - F.TRUE.scan_angle_bias, "boresight_pitch": F.TRUE.boresight[1],
                  "boresight_heading": F.TRUE.boresight[2], "range_bias": F.TRUE.range_bias}
NOISY = {**F.SIGMAS, "position_h": 0.03, "position_v": 0.05, "roll_pitch": math.radians(0.003),
         "heading": math.radians(0.005), "position_noise": 0.01, "attitude_noise": math.radians(0.0007)}
CONSTANT = TrajectoryModel(components="full", knot_spacing_s=None)


def test_knots_are_placed_where_the_strip_has_planes():
    rng = np.random.default_rng(0)
    t = np.sort(rng.uniform(0.0, 20.0, 4000))
    planes = (t * 3).astype(int)                       # a new plane every third of a second
    gap = (t > 8.0) & (t < 12.0)
    planes[gap] = 999                                  # one plane only for four seconds
    knots = place_knots(t, planes, 1.0, 3)
    assert knots[0] == t[0] and knots[-1] == t[-1] and np.all(np.diff(knots) > 0)
    steps = np.diff(knots)
    assert np.all(steps[(knots[:-1] < 7.0)] < 1.2)     # one second apart where planes are dense
    across = steps[(knots[:-1] <= 8.5) & (knots[1:] >= 11.5)]
    assert across.size == 1 and across[0] > 3.0        # the interval grows over the gap to hold 3 planes
    assert place_knots(t, planes, None, 3).tolist() == [0.5 * (t[0] + t[-1])]


def test_the_adjustment_puts_the_points_where_the_forward_model_does():
    """linearize's component-wise model equals geo.sensor's forward model, with trajectory corrections."""
    problem, _ = F.simulate(3, n_per_group=6, strips=F.STRIPS[:2], planes=F.ROOFS[:5])
    rng = np.random.default_rng(1)
    sensor = F.TRUE.replace(range_scale=1e-4)
    corr = []
    for k in range(2):
        t = problem.time[problem.strip == k]
        kn = np.linspace(t.min(), t.max(), 4)
        corr.append(TrajectoryCorrection(kn, rng.normal(0, 0.05, (4, 3)), rng.normal(0, 1e-4, (4, 3))))
    got = points_local(problem, sensor=sensor, trajectory=corr)
    want = corrected_local(problem, sensor, corr)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    plain = forward(problem.pos, problem.r_nl, problem.roll, problem.pitch, problem.heading, problem.rho,
                    problem.theta, sensor)
    np.testing.assert_allclose(points_local(problem, sensor=sensor), plain, rtol=0, atol=1e-9)
    assert np.abs(got - plain).max() > 0.01


@pytest.fixture(scope="module")
def wandering():
    """Four strips (an opposite pair, a higher line, a cross line) over a town, the trajectory
    errors of issue 13's realistic profile (offsets per strip, Gauss-Markov wanders of 3-30 s and
    60-600 s continuous over the flight, white noise)."""
    rng = np.random.default_rng(7)
    planes = F.town(rng, half=450.0, step=50.0)
    strips = F.long_strips(length=1100.0)[:4]
    errors = F.gauss_markov_errors(rng, strips)
    problem, truth = F.simulate(7, n_per_group=12, planes=planes, strips=strips, errors=errors,
                                sigmas=F.gauss_markov_sigmas(), trajectory_model=TrajectoryModel(),
                                noise={"range": 0.02})
    return problem, truth, adjust(problem)


def test_time_varying_corrections_follow_wandering_trajectory_errors(wandering):
    problem, truth, res = wandering
    assert res.converged and res.strip_offsets_weighted
    # a slow attitude error shared by the strips is a bore-sight: the bore-sight takes the
    # trajectory's mean attitude error over the points, and its sigma says so
    true_err = np.vstack([truth["errors"](k, problem.time[problem.strip == k]) for k in range(problem.n_strips)])
    for name, true in TRUE_EFFECTIVE.items():
        err, sig = res.values[name] - true, res.sigmas[name]
        assert abs(err) <= 4 * sig, (name, err, sig)
        if name != "range_bias":
            axis = 3 + ("boresight_roll", "boresight_pitch", "boresight_heading").index(name)
            common = true_err[:, axis].mean()
            assert abs(err - common) <= math.radians(0.0015) and sig < math.radians(0.004), (name, err, common, sig)
    # the corrections: functions of time with knots about a second apart, with sigmas
    for tc in res.trajectory_corrections:
        assert tc.knots.size >= 10 and np.all(np.diff(tc.knots) < 3.0)
        assert tc.position_sigma is not None and np.all(tc.attitude_sigma > 0)
        back = TrajectoryCorrection.from_json(tc.to_json())
        np.testing.assert_allclose(back.attitude, tc.attitude, rtol=1e-12, atol=1e-15)
    # the corrected points are much nearer the truth than the true calibration alone puts them
    # (the common shift of all strips is invisible to tie planes: compared with it removed)
    keep = ~res.rejected
    est = corrected_local(problem, res.sensor, res.trajectory_corrections) - truth["x"]
    alone = corrected_local(problem, F.TRUE) - truth["x"]
    rms = [np.sqrt(np.mean(np.sum((d[keep] - d[keep].mean(0)) ** 2, 1))) for d in (est, alone)]
    assert rms[0] < 0.6 * rms[1], rms
    # the variance components: every strip's points near 1; the trajectory's drift and wander of
    # position and attitude each its own (the wander at least is seen by the data)
    groups = {v.name: v for v in res.variance_components}
    assert {f"trajectory {k} {p} prior" for k in ("position", "attitude") for p in ("offset", "drift", "wander")} \
        == {v.name for v in groups.values() if v.kind == "trajectory prior"}
    assert all(0.8 < v.factor < 1.25 for v in groups.values() if v.kind == "points" and v.estimated)
    for name in ("trajectory position wander prior", "trajectory attitude wander prior"):
        assert groups[name].estimated and 0.2 < groups[name].factor < 5.0, groups[name]
    # and the datum: the priors hold what the tie planes cannot see
    assert all("trajectory priors" in d["fixed_by"] for d in res.datum.directions)
    assert "one surveyed plane" in res.range_bias_note


def test_variance_components_make_the_sigmas_the_datas():
    """The noise is twice the configured sigmas: the factors say so, sigma0 and the parameters'
    sigmas are the same as with the right sigmas, and the report warns once."""
    double = {k: 2 * v for k, v in F.SIGMAS.items()}
    wrong, _ = F.simulate(21, n_per_group=60, noise=double)
    right = dataclasses.replace(wrong, sigmas=double)
    res_w, res_r = adjust(wrong), adjust(right)
    assert 1.8 < res_w.sigma0_apriori_model < 2.2 and not res_w.chi2["passed"]
    assert 0.9 < res_r.sigma0_apriori_model < 1.1
    assert 0.95 < res_w.sigma0 < 1.05
    f = [v.factor for v in res_w.variance_components if v.kind == "points"]
    assert all(3.4 < x < 4.6 for x in f), f
    for name in res_r.names:
        assert 0.97 < res_w.sigmas[name] / res_r.sigmas[name] < 1.03, name
        assert abs(res_w.values[name] - res_r.values[name]) < 0.05 * res_r.sigmas[name], name
    said = [w for w in res_w.warnings if "too optimistic" in w]
    assert len(said) == 1 and "multiply the range" in said[0]
    assert not any("sigmas are too" in w for w in res_r.warnings)
    # without the variance components the sigmas stay the a priori ones scaled by sigma0 only
    plain = adjust(wrong, AdjustOptions(variance_components=False))
    assert plain.variance_components and all(v.factor == 1.0 for v in plain.variance_components)


def test_a_strip_that_disagrees_with_the_others_is_named():
    problem, _ = F.simulate(22, n_per_group=60)
    rng = np.random.default_rng(5)
    m = problem.strip == 2
    rho = problem.rho.copy()
    rho[m] += rng.normal(0, 2.0 * F.SIGMAS["range"], m.sum())        # strip 2 scatters more
    res = adjust(dataclasses.replace(problem, rho=rho))
    comps = {v.strip: v for v in res.variance_components if v.kind == "points"}
    assert comps[2].factor > 1.6 and all(0.8 < comps[k].factor < 1.25 for k in (0, 1, 3))
    said = [w for w in res.warnings if "strip 2" in w and "other strips" in w]
    assert len(said) == 1 and comps[2].p_value < 1e-6
    assert not any("strip 0" in w or "strip 1" in w for w in res.warnings)


def test_control_planes_fix_the_height_and_the_result_says_what_fixes_what():
    problem, _ = F.simulate(23, n_per_group=40, sigmas=NOISY, trajectory_model=CONSTANT,
                            errors=np.zeros((4, 6)), params=F.default_params())
    res = adjust(problem)
    assert {d["fixed_by"].split(" ")[0] for d in res.datum.directions} == {"trajectory"}
    assert "one surveyed plane" in res.range_bias_note and "cm" in res.range_bias_note
    # the flat plane (index 12, at the origin) surveyed: height fixed by control
    planes = list(problem.planes)
    planes[12] = PlaneInit(np.array([0.0, 0.0, 1.0]), 0.0, {"fixed": False, "sigma_angle": math.radians(0.01),
                                                          "sigma_d": 0.01}, planes[12].plane_id)
    res_c = adjust(dataclasses.replace(problem, planes=planes))
    by = {d["direction"]: d["fixed_by"] for d in res_c.datum.directions}
    assert by["shift up"] == "control planes" and "trajectory priors" in by["shift east"]
    assert res_c.range_bias_note.startswith("control planes fix the height datum")
    assert res_c.sigmas["range_bias"] < res.sigmas["range_bias"]


def test_a_control_point_fixes_the_height_with_its_offset_alone():
    """The flat plane at the origin surveyed as one point (a GCP): its tilt is the strips', its
    height the point's; the height is fixed by it as by the surveyed plane, it counts one
    observation where the plane counts three; of three points, one surveyed 10 cm high is
    flagged by its id."""
    problem, _ = F.simulate(23, n_per_group=40, sigmas=NOISY, trajectory_model=CONSTANT,
                            errors=np.zeros((4, 6)), params=F.default_params())
    res = adjust(problem)
    up = np.array([0.0, 0.0, 1.0])
    as_plane, as_point, lifted = list(problem.planes), list(problem.planes), list(problem.planes)
    as_plane[12] = PlaneInit(up, 0.0, {"fixed": False, "sigma_angle": math.radians(0.01), "sigma_d": 0.01},
                             problem.planes[12].plane_id)
    point = {"fixed": False, "point": True, "sigma_angle": None, "sigma_d": 0.01, "centroid": np.zeros(3), "id": "G12"}
    as_point[12] = PlaneInit(up, 0.0, point, problem.planes[12].plane_id)
    for j, lift in ((9, 0.0), (12, 0.0), (13, 0.10)):         # three points, one surveyed 10 cm high
        e, n_, _, slope, aspect = F.ROOFS[j]
        normal = F.plane_normal(slope, aspect)
        at = np.array([e, n_, lift])
        lifted[j] = PlaneInit(normal, float(-normal @ at), dict(point, centroid=at, id=f"G{j}"),
                              problem.planes[j].plane_id)
    res_plane = adjust(dataclasses.replace(problem, planes=as_plane))
    res_point = adjust(dataclasses.replace(problem, planes=as_point))
    by = {d["direction"]: d["fixed_by"] for d in res_point.datum.directions}
    assert by["shift up"] == "control points" and "trajectory priors" in by["shift east"]
    assert res_point.range_bias_note.startswith("control points fix the height datum")
    assert res_point.sigmas["range_bias"] < res.sigmas["range_bias"]
    assert res_point.sigmas["range_bias"] == pytest.approx(res_plane.sigmas["range_bias"], rel=0.05)
    assert res_plane.dof - res_point.dof == 2                  # the tilt's two rows are not there
    said = {p["plane_id"]: p for p in res_point.to_dict()["planes"]}[problem.planes[12].plane_id]
    assert said["kind"] == "weighted control" and not said["flagged"]
    assert said["control"]["point"] is True and said["control"]["tilt_deg"] is None
    assert abs(said["control"]["offset_sigmas"]) < 3
    off = {p["plane_id"]: p for p in adjust(dataclasses.replace(problem, planes=lifted)).to_dict()["planes"]}
    bad = off[problem.planes[13].plane_id]
    assert bad["flagged"] and "control point 'G13' off its survey" in bad["flag_reason"]
    assert bad["control"]["offset_m"] < -0.05 and bad["control"]["tilt_sigmas"] is None
    # the variance components say what the strips' control points lie on
    mixed = list(as_plane)
    mixed[9] = lifted[9]
    for r, on in ((res_plane, "on control planes"), (res_point, "around control points"),
                  (adjust(dataclasses.replace(problem, planes=mixed)), "on control planes and around control points")):
        names = {v.name for v in r.variance_components if v.kind == "points"}
        control = {n for n in names if "control" in n}
        assert control and control <= {f"points of {s} {on}" for s in r.strip_names}, names


@pytest.mark.parametrize("surveyed", [True, False])
def test_a_control_plane_far_from_the_origin_holds_the_block_where_it_lies(surveyed):
    """A height error common to every strip (invisible to tie planes) and one surveyed flat roof
    400 m from the origin of frame L: the control's sigma d holds at the roof (at the surveyed
    points' centroid, or where the plane's points are), not at the origin, where a tilt within
    its sigma angle (0.01 deg) would let the roof move by 7 cm."""
    errors = np.tile([0.0, 0.0, 0.04, 0.0, 0.0, 0.0], (4, 1))
    problem, truth = F.simulate(26, n_per_group=40, sigmas=NOISY, trajectory_model=CONSTANT, errors=errors,
                                params=F.default_params())
    e, n_, _, slope, aspect = F.ROOFS[13]
    normal = F.plane_normal(slope, aspect)
    centre = np.array([e, n_, 0.0])
    control = {"fixed": False, "sigma_angle": math.radians(0.01), "sigma_d": 0.005}
    if surveyed:
        control["centroid"] = centre
    planes = list(problem.planes)
    planes[13] = PlaneInit(normal, float(-normal @ centre), control, planes[13].plane_id)
    res = adjust(dataclasses.replace(problem, planes=planes))
    at_roof = float(res.plane_normals[13] @ centre + res.plane_d[13])
    assert abs(at_roof) < 3 * 0.005, at_roof
    said = {p["plane_id"]: p["control"] for p in res.to_dict()["planes"]}
    assert said[planes[13].plane_id]["offset_m"] == pytest.approx(-at_roof, abs=1e-4 if surveyed else 2e-3)
    assert said[planes[13].plane_id]["offset_sigmas"] == pytest.approx(said[planes[13].plane_id]["offset_m"] / 0.005)
    assert said[planes[0].plane_id] is None                          # a tie plane
    up = np.array([tc.position[0, 2] for tc in res.trajectory_corrections])
    sig = np.array([tc.position_sigma[0, 2] for tc in res.trajectory_corrections])
    assert np.all(np.abs(up - 0.04) < 3 * sig) and np.all(sig < 0.015), (up, sig)
    pts = corrected_local(problem, res.sensor, res.trajectory_corrections)
    assert abs(float(np.mean(pts[:, 2] - truth["x"][:, 2]))) < 0.01


def test_a_control_plane_off_its_survey_is_flagged_by_name():
    """Three surveyed planes, one 10 cm off (a wrong height): it is flagged, with a warning
    naming it, and it is the furthest off in its sigmas (the one flat plane beside it, pulled
    towards it, may be flagged too: two flat planes alone cannot say which is wrong)."""
    problem, _ = F.simulate(27, n_per_group=40, sigmas=NOISY, trajectory_model=CONSTANT,
                            errors=np.zeros((4, 6)), params=F.default_params())
    planes = list(problem.planes)
    for j, lift in ((9, 0.0), (12, 0.0), (13, 0.10)):
        e, n_, _, slope, aspect = F.ROOFS[j]
        normal = F.plane_normal(slope, aspect)
        centre = np.array([e, n_, 0.0]) + lift * np.array([0.0, 0.0, 1.0])
        planes[j] = PlaneInit(normal, float(-normal @ centre), {"fixed": False, "sigma_angle": math.radians(0.01),
                                                              "sigma_d": 0.005, "centroid": centre,
                                                              "id": f"roof {j}"},
                              planes[j].plane_id)
    res = adjust(dataclasses.replace(problem, planes=planes))
    tests = {p["plane_id"]: p for p in res.to_dict()["planes"]}
    bad = tests[planes[13].plane_id]
    assert bad["flagged"] and "control plane 'roof 13' off its survey" in bad["flag_reason"]
    assert bad["control"]["offset_m"] < -0.05 and bad["control"]["offset_sigmas"] < -4
    assert any(w.startswith(f"plane {planes[13].plane_id}:") and "off its survey" in w for w in res.warnings)
    for j in (9, 12):
        assert abs(tests[planes[j].plane_id]["control"]["offset_sigmas"]) < abs(bad["control"]["offset_sigmas"])
    assert abs(tests[planes[9].plane_id]["control"]["offset_sigmas"]) < 4      # the sloped one holds


def test_held_parameters_say_whether_the_user_or_the_default_held_them():
    problem, _ = F.simulate(24, n_per_group=20)
    params = F.default_params(lever_x=ParamSpec("fixed", by_default=True))
    res = adjust(dataclasses.replace(problem, params=params))
    pj = res.parameters_json()
    assert pj["lever_x_m"]["reason"].startswith("fixed by default") and "user" not in pj["lever_x_m"]["reason"]
    assert "fixed by the user" in pj["lever_y_m"]["reason"]
    # no value in radians under a key that reads as degrees
    doc = res.to_dict()
    assert set(doc["estimability"]["predicted_sigmas"]) <= set(pj)
    roll = pj["boresight_roll_effective_deg"]
    assert abs(doc["estimability"]["predicted_sigmas"]["boresight_roll_effective_deg"] - roll["sigma"]) < 0.5 * roll["sigma"]


def test_the_trajectory_accuracy_file_scales_the_prior_over_time():
    """An SBET's own accuracy (smrmsg: io.trajectory.TrajectoryAccuracy) scales the prior knot by
    knot: twice the configured sigmas in the second half of the flight, four times the variance
    there, and the bore-sight's sigma grows with it."""
    from plugin.core.adjustment.prepare import _prepare
    from plugin.core.io.trajectory import TrajectoryAccuracy

    sig = dict(NOISY, position_wander=0.01, attitude_wander=math.radians(0.002))
    model = TrajectoryModel(knot_spacing_s=4.0)
    problem, _ = F.simulate(25, n_per_group=10, sigmas=sig, trajectory_model=model, errors=np.zeros((4, 6)))
    t = np.linspace(problem.time.min() - 10, problem.time.max() + 10, 400)
    mid = np.median(problem.time)
    f = np.where(t > mid, 2.0, 1.0)[:, None]
    total_pos = np.hypot([NOISY["position_h"], NOISY["position_h"], NOISY["position_v"]], 0.01)
    total_att = np.hypot([NOISY["roll_pitch"], NOISY["roll_pitch"], NOISY["heading"]],
                         [math.radians(0.002), math.radians(0.002), math.radians(0.002) * NOISY["heading"] / NOISY["roll_pitch"]])
    acc = TrajectoryAccuracy(time=t, position=f * total_pos[[1, 0, 2]], attitude=f * total_att, source="test.smrmsg")
    plain = _prepare(problem, AdjustOptions())
    scaled = _prepare(dataclasses.replace(problem, trajectory=dataclasses.replace(model, accuracy=acc)), AdjustOptions())
    for a, b in zip(plain.priors, scaled.priors):
        times = np.tile(np.concatenate([kn for kn in plain.layout.knots]), len(a.components))   # roll and pitch: one block
        late = times > mid + 5.0
        early = times < mid - 5.0
        for pa, pb in zip(a.parts, b.parts):
            d_a, d_b = np.diag(pa), np.diag(pb)
            if not d_a.any():
                continue
            np.testing.assert_allclose(d_b[early], d_a[early], rtol=1e-9)
            np.testing.assert_allclose(d_b[late], 4.0 * d_a[late], rtol=1e-9)
    options = AdjustOptions(variance_components=False)
    r0 = adjust(problem, options)
    r1 = adjust(dataclasses.replace(problem, trajectory=dataclasses.replace(model, accuracy=acc)), options)
    for name in ("boresight_roll", "boresight_pitch"):
        assert r1.sigmas[name] > 1.2 * r0.sigmas[name], name


def test_a_trajectory_priors_factor_is_warned_about_only_when_significant():
    """A prior seen by a few strips (redundancy 8) scatters by tens of percent: a factor of 0.5
    there is chance, not news; the same factor on a redundancy of 400 is the data's word."""
    from plugin.core.adjustment.problem import AdjustOptions, VarianceComponent
    from plugin.core.adjustment.vce import messages

    def said(redundancy, factor=0.5):
        c = VarianceComponent(name="trajectory position drift prior", kind="trajectory prior", n=40,
                              redundancy=redundancy, factor=factor, estimated=True)
        return [m for m in messages([c], 1.0, AdjustOptions()) if "position drift" in m]

    assert said(8) == []
    (text,) = said(400)
    assert "0.71 times the configured sigma" in text and "sigmas.position_m" in text
    assert said(400, factor=1.1) == []          # inside the 0.8-1.25 range: never warned


def test_lines_side_by_side_at_one_height_say_the_range_bias_rests_on_the_trajectory_priors(wandering):
    """Parallel lines at one height, no control: a range bias shows only as a tilt between
    neighbouring strips, which the strips' roll errors make too. The tie planes alone hardly
    determine it, and the result says so in a warning and on the report's title page; the
    flight with an opposite pair, a higher line and a cross line (the fixture) does not."""
    from plugin.core.adjustment.solve import RANGE_BIAS_RELIANCE, range_bias_rests_on_priors
    from plugin.workflow.reporting import range_bias_rows

    rng = np.random.default_rng(8)
    planes = F.town(rng, half=500.0, step=50.0)
    strips = [(280.0 * (k - 2), -550.0 if k % 2 == 0 else 550.0, 0 if k % 2 == 0 else 180, 700.0, 1100.0)
              for k in range(5)]          # 5 lines 280 m apart, alternating, +-20 deg: 45 % side lap
    problem, _ = F.simulate(8, n_per_group=12, planes=planes, strips=strips, fov_deg=20,
                            errors=F.gauss_markov_errors(rng, strips), sigmas=F.gauss_markov_sigmas(),
                            trajectory_model=TrajectoryModel(), noise={"range": 0.02})
    res = adjust(problem)
    s_now, s_data = res.sigmas["range_bias"], res.range_bias_sigma_tie_planes
    assert range_bias_rests_on_priors(s_data, s_now) and s_data > 1.25 * RANGE_BIAS_RELIANCE * s_now, (s_data, s_now)
    (warning,) = [w for w in res.warnings if w.startswith("range_bias rests on the trajectory priors")]
    assert res.warnings[0] == warning       # first: the dock shows the first three
    assert f"determine it to {100 * s_data:.2f} cm" in warning
    assert "control planes, a cross line" in warning
    assert f"the tie planes alone: {100 * s_data:.2f} cm" in res.range_bias_note
    # what one surveyed plane would bring, also without the priors that carry the range bias now
    alone_ctrl = float(res.range_bias_note.split(" cm from the planes alone")[0].rsplit("(", 1)[1])
    assert alone_ctrl < 100 * s_data, res.range_bias_note
    (row,) = range_bias_rows(res)
    assert row[0] == "Range bias" and "tie planes alone" in row[1]
    # the fixture's flight: the tie planes carry the range bias themselves, nothing to warn
    _, _, good = wandering
    assert not range_bias_rests_on_priors(good.range_bias_sigma_tie_planes, good.sigmas["range_bias"])
    assert not [w for w in good.warnings if w.startswith("range_bias rests")] and range_bias_rows(good) == []


def test_the_result_says_the_bore_sight_rests_on_the_trajectory_attitude_accuracy(wandering):
    """A rotation of the body held through the flight is a bore-sight to the tie planes: the
    planes alone hardly determine the angles, the trajectory's stated attitude accuracy does,
    and the result says so with the mean attitude error that accuracy allows."""
    from plugin.core.adjustment.solve import PRIOR_RELIANCE

    _, _, res = wandering
    note = res.boresight_note
    assert note and note.startswith("the bore-sight rests on the trajectory's attitude accuracy")
    for name in ("roll", "pitch", "heading"):
        s_now = float(note.split(f"{name} +-")[1].split(" deg")[0])
        s_alone = float(note.split(f"{name} +-")[1].split("the tie planes alone +-")[1].split(")")[0])
        allowed = float(note.split(f"{name} of +-")[1].split(" deg")[0])
        assert s_now == pytest.approx(math.degrees(res.sigmas[f"boresight_{name}"]), abs=1e-4)
        assert s_alone > PRIOR_RELIANCE * s_now
        # the bore-sight is about as uncertain as the flight's mean attitude error under the priors
        assert 0.3 * allowed < s_now < 1.5 * allowed, (name, s_now, allowed)
    assert res.to_dict()["boresight_note"] == note


def test_roll_and_pitch_priors_are_one_tilt_of_the_navigation_frame():
    """The default prior: the slow roll and pitch errors are an INS's tilt of its navigation
    frame, so a strip flown the other way shares them with the opposite sign and a cross strip
    sees the roll of one as the pitch of the other; each strip's offset stays its own. "body"
    keeps each angle its own process (the same sign on every heading)."""
    from plugin.core.adjustment.prepare import _prepare
    from plugin.core.adjustment.trajectory import check_model
    from plugin.core.errors import ConfigError

    problem, _ = F.simulate(3, n_per_group=6, strips=F.long_strips(length=600.0)[:4],     # courses 0, 180, 0, 90
                            trajectory_model=TrajectoryModel(knot_spacing_s=None), errors=np.zeros((4, 6)),
                            sigmas=F.gauss_markov_sigmas())
    D = _prepare(problem, AdjustOptions())
    blocks = {pb.components: pb for pb in D.priors}
    assert (3, 4) in blocks and (3,) not in blocks and (4,) not in blocks and (5,) in blocks
    pb = blocks[(3, 4)]
    ones = np.ones(6)
    C = pb.covariance(ones)
    assert np.allclose(C, C.T) and np.linalg.eigvalsh(C).min() > 0
    heading = np.array([st[1][0, 2] for st in D.layout.state])
    k = len(D.layout.knots)              # one knot per strip: roll entries 0..k-1, pitch k..2k-1
    drift = pb.parts[1]
    for i in range(k):
        for j in range(k):
            dh = heading[i] - heading[j]
            base = drift[i, j] / math.cos(dh) if abs(math.cos(dh)) > 0.5 else None
            if base is not None:
                assert drift[k + i, k + j] == pytest.approx(drift[i, j], rel=1e-12)        # pitch as roll
                assert drift[i, k + j] == pytest.approx(base * math.sin(dh), rel=1e-9, abs=1e-30)
    opposite = [(i, j) for i in range(k) for j in range(k) if abs(abs(heading[i] - heading[j]) - math.pi) < 0.1]
    assert opposite and all(drift[i, j] < 0 for i, j in opposite)
    assert np.count_nonzero(pb.parts[0][:k, k:]) == 0                # the offsets: per strip and angle
    body = _prepare(dataclasses.replace(problem, trajectory=TrajectoryModel(knot_spacing_s=None,
                                                                           attitude_frame="body")), AdjustOptions())
    assert {pb.components for pb in body.priors} == {(c,) for c in range(6)}
    roll = next(pb for pb in body.priors if pb.components == (3,))
    assert all(roll.parts[1][i, j] > 0 for i, j in opposite)
    with pytest.raises(ConfigError, match="attitude_frame"):
        check_model(TrajectoryModel(attitude_frame="north-up"))
