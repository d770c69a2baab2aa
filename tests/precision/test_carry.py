"""Carrying the precision into a calibration set-up changes the adjustment's a priori sigmas, and
nothing else: a static scan of the flight's own instrument keeps sigma0 at 1, the seed's 18.7 cm
(Table 1) on a flight whose noise is 2.5 cm drives it to about 2.5 / 18.7."""

import json

import numpy as np
import pytest

from plugin.cli import main
from plugin.core.adjustment.solve import adjust
from plugin.core.config import load_config
from plugin.core.io.observations import read_observations, read_target_table
from plugin.core.options import option
from plugin.core.precision import analyse, carry_into, from_table
from plugin.core.sim.static import StaticInstrument, range_targets, simulate_static
from plugin.workflow.inputs import load_inputs
from plugin.workflow.stages import build_problem, find_planes, reconstruct_all, sample_observations, strips_frame
from tests.precision.conftest import SEED_TABLE


@pytest.fixture(scope="module")
def flight(sim_small):
    """The small flight reconstructed and its planes found once, with the default set-up's sigmas."""
    cfg = load_config(sim_small.config)
    inputs = load_inputs(cfg)
    frame = strips_frame(inputs.strips, inputs.crs)
    points = reconstruct_all(cfg, inputs, frame)
    return cfg, inputs, points, frame, find_planes(cfg, inputs, points, frame)


def _adjusted(flight, cfg):
    _, inputs, points, frame, planes = flight
    obs, sample = sample_observations(cfg, inputs, planes, seed=cfg["seed"], points=points)
    problem, _ = build_problem(cfg, inputs, obs, sample, frame, seed=cfg["seed"])
    return problem, adjust(problem)


def test_the_flights_instrument_measured_on_the_stand_keeps_sigma0(flight, sim_small, tmp_path):
    base_cfg = flight[0]
    noise = sim_small.truth_data["noise"]                # 2.5 cm and 0.00067 deg per pulse
    # the same instrument on the stand: its noise, not the SNR model's (snr_exponent 0)
    inst = StaticInstrument(range_sigma_m=noise["range_m"], angle_sigma_deg=noise["scan_angle_deg"], snr_exponent=0.0)
    lab = simulate_static(str(tmp_path / "lab"), targets=range_targets()[:6], instrument=inst, seed=11)
    frag = analyse(read_observations(lab.observations)).fragment
    assert frag["sigmas"]["range_m"] == pytest.approx(noise["range_m"], rel=0.03)
    assert frag["sigmas"]["scan_angle_deg"] == pytest.approx(noise["scan_angle_deg"], rel=0.03)
    seed = from_table(read_target_table(SEED_TABLE)).fragment
    assert seed == {"sigmas": {"range_m": 0.187, "scan_angle_deg": 0.0006689}}

    base_problem, base = _adjusted(flight, base_cfg)
    results = {}
    for name, fragment in (("stand", frag), ("seed", seed)):
        cfg = load_config(carry_into(base_cfg, fragment))
        problem, res = _adjusted(flight, cfg)
        # exactly the two sigmas change, in the adjustment's units
        assert problem.sigmas["range"] == fragment["sigmas"]["range_m"]
        assert problem.sigmas["scan_angle"] == pytest.approx(np.radians(fragment["sigmas"]["scan_angle_deg"]),
                                                             rel=1e-12)
        assert {k: v for k, v in problem.sigmas.items() if k not in ("range", "scan_angle")} == \
            {k: v for k, v in base_problem.sigmas.items() if k not in ("range", "scan_angle")}
        assert {k: v for k, v in cfg.items() if k != "sigmas"} == {k: v for k, v in base_cfg.items() if k != "sigmas"}
        results[name] = res
    assert base.sigma0 == pytest.approx(1.0, abs=0.05) and base.chi2["passed"]
    assert results["stand"].sigma0_apriori_model == pytest.approx(base.sigma0_apriori_model, rel=0.03)
    assert results["stand"].chi2["passed"]
    # the seed's lab noise is 7.5 times this flight's: the a priori sigmas' sigma0 about 2.5 / 18.7 = 0.134
    # (a little more: the scan-angle and trajectory noise are part of the flight's point variance too) and
    # their chi-square test fails: a lab value is no flight's noise. The variance components then take the
    # points' sigmas from the data (sigma0 1 again), so blunder detection keeps working.
    assert 0.12 < results["seed"].sigma0_apriori_model < 0.16
    assert not results["seed"].chi2["passed"]
    assert results["seed"].sigma0 == pytest.approx(1.0, abs=0.05)
    assert abs(results["seed"].n_rejected - base.n_rejected) <= max(2, base.n_rejected // 5)


def test_precision_setup_writes_the_set_up_with_the_sigmas(sim_small, tmp_path, capsys):
    out = tmp_path / "seed"
    code = main(["precision", "--quiet", "--input", SEED_TABLE, "--setup", sim_small.config, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 0, err
    with open(out / "setup_with_precision.json", encoding="utf-8") as fh:
        merged = json.load(fh)
    base = load_config(sim_small.config)
    again = load_config(str(out / "setup_with_precision.json"))      # a valid set-up; its paths absolute
    assert again["sigmas"] == dict(base["sigmas"], range_m=0.187, scan_angle_deg=0.0006689)
    assert {k: v for k, v in again.items() if k != "sigmas"} == {k: v for k, v in base.items() if k != "sigmas"}
    assert merged["strips"] == base["strips"]
    # the fragment alone is a set-up too: the defaults with the two sigmas
    frag = load_config(str(out / "precision_setup.json"))
    assert frag["sigmas"]["range_m"] == 0.187 and frag["sigmas"]["position_m"] == option("sigmas.position_m").default
