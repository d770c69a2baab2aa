"""The contract of `make accuracy` (bench/accuracy.py) on two small flights: it runs, its table has
every column, and its point-to-plane reference recovers a known bore-sight exactly."""

import json

import numpy as np
import pytest

from bench import accuracy

SMALL = accuracy.SIZES["quick"]


@pytest.fixture(scope="module")
def rows(tmp_path_factory):
    work = str(tmp_path_factory.mktemp("accuracy"))
    # seed 1001 is odd: the realistic flight has control planes
    return [accuracy.run_seed(work, 1001, "realistic", SMALL), accuracy.run_seed(work, 1500, "constant", SMALL),
            accuracy.run_seed(work, 1001, "gcp", SMALL)]


def test_a_seed_is_simulated_calibrated_and_compared(rows):
    real, const, _gcp = rows
    rows = rows[:2]
    for r in rows:
        assert r["status"] == "ok", (r["status"], r.get("traceback"))
        assert r["n_strips"] == 5 and r["n_points"] > 10_000 and r["n_planes"] >= 10
        # the default set-up estimates the bore-sight and the range bias; the roll is the effective one
        assert set(accuracy.BORESIGHT) | {"range_bias_m"} <= set(r["estimates"])
        for e in r["estimates"].values():
            assert e["error"] == pytest.approx(e["value"] - e["truth"])
            if e["fixed"]:         # StripCal may fix what a small flight cannot determine, and says why
                assert e["sigma"] is None and e["z"] is None and "determinable" in e["reason"]
            else:
                assert e["sigma"] > 0 and e["z"] == pytest.approx(e["error"] / e["sigma"])
        roll = r["estimates"]["boresight_roll_deg"]
        assert roll["truth"] == pytest.approx(r["true"]["boresight_roll_deg"] - r["true"]["scan_angle_bias_deg"])
        rms = r["rms"]
        assert rms["true_parameters"] < rms["delivered"] and rms["corrected"] < rms["delivered"]
        assert rms["ratio"] == pytest.approx(rms["corrected"] / rms["true_parameters"])
        assert len(r["trajectory"]["true_rms"]) == 6 and len(r["trajectory"]["residual_rms"]) == 6
        assert len(r["attitude_mean_deg"]) == 3 and np.all(np.isfinite(r["attitude_mean_deg"]))
    # the realistic flight's corrections have sigmas at their knots: error/sigma per component
    knot_z = real["trajectory"]["knot_z"]
    assert len(knot_z) == 6 and all(len(z) == len(knot_z[0]) > 0 and np.all(np.isfinite(z)) for z in knot_z)
    assert real["control_planes"] == accuracy.CONTROL_PLANES
    # its surveys are right: the strips' planes end where they were surveyed (none flagged)
    assert not [w for w in real["warnings"] if "off its survey" in w]
    assert const["control_planes"] == 0 and "reference" not in real
    ref = const["reference"]
    assert ref["n_planes"] >= 5 and set(ref["errors"]) == set(accuracy.BORESIGHT) | {"range_bias_m"}
    # both solvers land near the truth on the same planes (their errors: milli-degrees)
    for p in accuracy.BORESIGHT:
        assert abs(ref["errors"][p]) < 0.05
        assert abs(const["estimates"][p]["error"]) < 0.05 or const["estimates"][p]["fixed"]


def test_the_ground_control_points_fly_the_control_planes_seed_again(rows, monkeypatch):
    """The gcp kind: the realistic seed with control planes, its control surveyed as points
    (the small flight's sparse strips: the points' discs grow until two strips hold one)."""
    _real, _const, gcp = rows
    assert gcp["status"] == "ok", (gcp["status"], gcp.get("traceback"))
    assert gcp["kind"] == "gcp" and gcp["control_planes"] == accuracy.CONTROL_PLANES
    assert gcp["control_used"] == accuracy.CONTROL_PLANES       # every point held the strips' surface
    rb = gcp["estimates"]["range_bias_m"]
    assert abs(rb["z"]) < 4.0 and rb["sigma"] < 0.03
    cp = accuracy.control_points(rows)
    assert cp["n"] == 1 and cp["control_used"] == [accuracy.CONTROL_PLANES]
    assert cp["rms_error"] == pytest.approx(abs(rb["error"])) and cp["planes_same_seeds"]["n"] == 1
    # run() flies exactly the seeds with control planes again
    tasks = []
    monkeypatch.setattr(accuracy, "run_seed", lambda *task: tasks.append(task) or {"kind": task[2], "seed": task[1],
                                                                                  "status": "-"})
    accuracy.run("work", accuracy.SIZES["full"], seeds=4, constant_seeds=0, progress=lambda _m: None)
    assert [t[1] for t in tasks if t[2] == "gcp"] == [1001, 1003]


def test_the_table_has_every_column(rows, tmp_path):
    rows = rows[:2]
    summary = accuracy.summarize(rows)
    doc = {"meta": {"date": "today", "command": "test", "duration_s": 1.0, "commit": None, "jobs": 1,
                    "machine": {"cores": 2, "cpu": "cpu"}, "loadavg_start": [0.0], "loadavg_end": [0.0],
                    "n_realistic": 1, "n_with_control": 1, "n_constant": 1, "flight": "5 strips"},
           "summary": summary, "rows": rows}
    text = accuracy.markdown(doc)
    for col in ("RMS error", "Max abs error", "Median sigma", "RMS error/sigma", "Max abs error/sigma",
                "Within 4 sigma", "Target met"):
        assert col in text
    for row in ("boresight_roll_deg", "boresight_pitch_deg", "boresight_heading_deg", "range_bias_m with 4 control",
                "True calibration alone", "StripCal's corrected strips", "Left after StripCal's correction",
                "Point-to-plane RMS error", "mean +- its standard error over the seeds", "Targets met"):
        assert row in text
    # the flight's mean attitude error beside the bore-sight's (two realistic seeds: a correlation)
    two = accuracy.summarize([rows[0], dict(rows[0], seed=1003, attitude_mean_deg=[0.001, -0.002, 0.0005])])
    a = two["parameters"]["boresight_roll_deg"]["attitude_mean"]
    e, m = rows[0]["estimates"]["boresight_roll_deg"]["error"], rows[0]["attitude_mean_deg"][0]
    assert a["n"] == 2 and a["rms_error_less_mean_deg"] == pytest.approx(np.sqrt(((e + m) ** 2 + (e + 0.001) ** 2) / 2))
    assert "the flight's mean attitude error" in accuracy.markdown(dict(doc, summary=two))
    kz = summary["trajectory"]["knot_z"]
    assert [c["n"] for c in kz] == [len(z) for z in rows[0]["trajectory"]["knot_z"]]
    assert kz[5]["rms_z"] == pytest.approx(np.sqrt(np.mean(np.square(rows[0]["trajectory"]["knot_z"][5]))))
    assert "At the corrections' knots" in text
    assert set(summary["met"]) == {"boresight_within_0.002deg", "boresight_within_4sigma", "rms_z_0.65_to_1.5",
                                   "trajectory_corrections_rms_z_0.65_to_1.5",
                                   "range_bias_1cm_with_control", "corrected_no_further_than_truth",
                                   "constant_errors_no_worse_than_reference"}
    json.dumps(doc, default=float)
    per_seed = accuracy.seed_table(doc)
    assert per_seed.count("\n") == 2 + len(rows) and "| realistic | 1001 | 4 |" in per_seed
    readme = tmp_path / "README.md"
    readme.write_text(f"a\n{accuracy.TABLE_START}\nold\n{accuracy.TABLE_END}\nb\n")
    assert accuracy.write_readme(text, str(readme))
    assert readme.read_text() == f"a\n{accuracy.TABLE_START}\n{text}{accuracy.TABLE_END}\nb\n"


def test_the_paired_difference_says_whether_the_seeds_show_it():
    """StripCal's squared errors less the reference's, seed by seed: a difference larger than two
    standard errors is one the seeds show; a tie of RMS errors is noise."""
    same = accuracy.paired_difference([1e-4, -2e-4, 3e-4], [1e-4, -2e-4, 3e-4], "deg")
    assert same.startswith("+0 +- 0 deg^2") and same.endswith("within 2 s.e.")
    rng = np.random.default_rng(4)
    ref = rng.normal(0.0, 1e-4, 40)
    assert accuracy.paired_difference(3.0 * ref, ref, "deg").endswith("larger beyond 2 s.e.")
    assert accuracy.paired_difference(0.2 * ref, ref, "deg").endswith("smaller beyond 2 s.e.")
    noisy = accuracy.paired_difference(rng.normal(0.0, 1e-4, 8), rng.normal(0.0, 1e-4, 8), "deg")
    assert "deg^2" in noisy
    assert accuracy.paired_difference([1e-4], [2e-4], "deg") == "-"


def test_reference_recovers_a_known_boresight_on_a_noise_free_flight(tmp_path):
    from plugin.core.sim.simulator import simulate

    truth = accuracy.true_calibration(5)
    sim = simulate(str(tmp_path / "exact"), preset="realistic", seed=5,
                   overrides=dict(truth, pulse_rate_hz=1500.0, n_buildings=30, trajectory_errors="none",
                                  range_noise_m=0.0, scan_angle_noise_deg=0.0))
    ids = [p["id"] for p in sim.truth_data["planes"] if p["kind"] != "wall"]
    ref = accuracy.reference_solution(sim, ids, 5)
    assert ref["n_planes"] >= 5
    for p in accuracy.BORESIGHT:
        assert abs(ref["errors"][p]) < 1e-6                  # degrees
    assert abs(ref["errors"]["range_bias_m"]) < 1e-6 and ref["rms_m"] < 1e-6
    assert np.isfinite(list(ref["sigma"].values())).all()


def test_the_knots_truth_is_the_true_errors_fit_on_the_same_knots():
    """What the corrections' sigmas are compared with: a true error the model can hold is
    returned at its knots; a faster wander only as its least-squares fit; one knot: the mean."""
    from plugin.core.geo.trajectory_correction import TrajectoryCorrection

    knots = np.array([10.0, 20.0, 35.0, 50.0])
    values = np.random.default_rng(3).normal(0.0, 0.01, (4, 6))
    est = TrajectoryCorrection(knots, values[:, :3], values[:, 3:])
    t = np.linspace(10.0, 50.0, 401)
    held = np.column_stack([np.interp(t, knots, values[:, j]) for j in range(6)])
    assert accuracy.knot_truth(est, t, held) == pytest.approx(values, abs=1e-12)
    fast = held + 0.003 * np.sin(2 * np.pi * t / 3.0)[:, None]
    fit = accuracy.knot_truth(est, t, fast)
    basis = np.column_stack([np.interp(t, knots, np.eye(4)[j]) for j in range(4)])
    assert np.abs(fit - values).max() < 0.003           # the wander mostly averages out ...
    resid = fast - basis @ fit                           # ... and what is left is orthogonal to the model
    assert np.abs(basis.T @ resid).max() < 1e-9
    one = TrajectoryCorrection.constant()
    assert accuracy.knot_truth(one, t, fast) == pytest.approx(fast.mean(axis=0, keepdims=True))
