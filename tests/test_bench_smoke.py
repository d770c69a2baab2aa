"""Smoke run of the benchmark code on tiny sizes: the results' structure, not the timings."""

import json

import numpy as np
import pytest

from bench import planes as bench_planes
from bench import run as bench_run
from bench import synth

TINY = {"correction_points": 20_000, "adjust_obs": [2_000, 4_000], "plane_points": [40_000], "plane_scene_scale": 0.5,
        "rss_points": [30_000], "rss_apply": False, "demo_preset": None, "repeats": 1, "chunk_size": 8_000,
        "densities": [1], "calibrate_points": [25_000], "calibrate_preset": "small", "calibrate_block": None,
        "calibrate_flight": {"points": 20_000, "pulse_hz": 1_000.0}}


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    work = tmp_path_factory.mktemp("bench_work")
    return bench_run.run_all(TINY, str(work), progress=lambda msg: None)


def _positive(*values):
    return all(isinstance(v, (int, float)) and np.isfinite(v) and v > 0 for v in values)


def test_every_benchmark_ran(results):
    assert set(results) == set(bench_run.BENCHMARKS)
    for name, r in results.items():
        assert r["status"] == "ok", (name, r.get("status"), r.get("traceback"))
        assert _positive(r["seconds"])


def test_correction_rows(results):
    rows = results["correction"]["rows"]
    assert [(r["format"], r["trajectory"]) for r in rows] == [("LAS", "rough"), ("LAZ", "rough"), ("LAS", "smooth"),
                                                               ("LAZ", "smooth")]
    for r in rows:
        assert r["n_points"] == TINY["correction_points"]
        assert _positive(r["floor_s"], r["correction_s"], r["correction_points_per_s"], r["floor_points_per_s"])
        assert r["ratio"] == pytest.approx(r["floor_s"] / r["correction_s"])
        # the new sensor model (0.02 deg bore-sight, 5 cm range bias, ~700 m range) moves points by decimetres
        assert 0.05 < r["shift_rms_m"] < 1.0
    prof = results["correction"]["profile_one_thread_s_per_million"]
    assert _positive(*prof.values()) and prof["total"] >= max(v for k, v in prof.items() if k != "total")


def test_adjustment_rows(results):
    b = results["adjustment"]
    assert [r["n_obs"] for r in b["rows"]] == TINY["adjust_obs"]
    for r in b["rows"]:
        assert _positive(r["iteration_s"], r["one_iteration_call_s"], r["solve_s"], r["peak_mb_solve"],
                         r["ratio_iteration"], r["ratio_solve"], r["us_per_obs_solve"])
        assert r["iterations"] >= 2 and r["converged"]
        # the synthetic block is consistent: the determinable quantities come back
        assert abs(r["errors"]["boresight_pitch_deg"]) < 0.005
        assert abs(r["errors"]["boresight_heading_deg"]) < 0.02
        assert abs(r["errors"]["range_bias_m"]) < 0.05
    assert b["rows"][0]["ratio_iteration"] == pytest.approx(1.0)
    assert b["exponent_iteration"] is not None and b["exponent_memory"] is not None


def test_planes_rows(results):
    b = results["planes"]
    (row,) = b["rows"]
    s = row["stripcal"]
    assert _positive(s["seconds"], s["s_per_million"])
    assert s["n_planes"] > 0 and 0 < s["assigned_share"] <= 1 and 0 < s["purity"] <= 1
    assert 0 <= s["true_planes_recovered"] <= s["true_planes"]
    if b["open3d"] == "ok":
        assert _positive(row["open3d"]["seconds"], row["ratio_time"])
        assert row["ratio_time"] == pytest.approx(row["open3d"]["seconds"] / s["seconds"])
    else:
        assert row["open3d"]["status"].startswith("open3d unavailable")


def test_rss_rows(results):
    rows = results["end_to_end"]["rss"]["rows"]
    (r,) = rows
    assert r["what"] == "correct_strip" and r["n_points"] == TINY["rss_points"][0]
    assert _positive(r["peak_rss_mb"], r["baseline_rss_mb"], r["seconds"], r["ratio"])
    assert r["peak_rss_mb"] >= r["baseline_rss_mb"]


def test_results_files(results, tmp_path):
    doc = {"meta": {"date": "2026-01-01T00:00:00+00:00", "command": "python -m bench.run --tiny", "quick": True,
                    "duration_s": 1.0, "commit": "abc", "loadavg_start": (0.5, 0, 0), "loadavg_end": (0.5, 0, 0),
                    "machine": bench_run.machine()}, "results": results}
    md_path, text = bench_run.write_results(doc, str(tmp_path / "results.json"))
    back = json.loads((tmp_path / "results.json").read_text())
    assert set(back["results"]) == set(bench_run.BENCHMARKS)
    assert back["meta"]["machine"]["cores"] >= 1 and back["meta"]["machine"]["cpu"]
    assert open(md_path).read() == text
    assert "| Benchmark | Size | StripCal | Reference | Ratio | Target | Met |" in text
    for label in ("Correction LAS", "Correction LAZ", "Adjustment, 1 iteration", "Plane extraction",
                  "Peak RSS, correct_strip"):
        assert label in text


def test_plane_scoring_against_truth():
    """The truth itself scores perfectly; one plane glued from two roof faces is counted as mixed."""
    xyz, label, true_planes = synth.plane_scene(30_000, seed=3)
    found = [(true_planes[j, :3], true_planes[j, 3], np.flatnonzero(label == j)) for j in range(len(true_planes))]
    q = bench_planes.quality(xyz, label, true_planes, found)
    assert q["true_planes_recovered"] == q["true_planes"] == len(true_planes)
    assert q["purity"] == 1.0 and q["mixed_planes"] == 0
    assert q["structured_assigned_share"] == 1.0
    assert 0.01 < q["rms_m"] < 0.04      # 3 cm height noise, 1.5 cm in position
    roof_a, roof_b = len(true_planes) - 2, len(true_planes) - 1   # the two faces of the last gable roof
    glued = np.flatnonzero((label == roof_a) | (label == roof_b))
    q2 = bench_planes.quality(xyz, label, true_planes, found[:roof_a] + [(true_planes[roof_a, :3],
                                                                          true_planes[roof_a, 3], glued)])
    assert q2["mixed_planes"] == 1 and q2["true_planes_recovered"] == q["true_planes"] - 2


def test_density_and_calibrate_memory_rows(results):
    (d,) = results["densities"]["rows"]
    assert d["density_pts_m2"] == 1 and d["n_points"] >= d["n_kept"] > 0
    assert 0 < d["recall"] <= 1 and d["roof_faces_seen"] > 0 and d["n_planes"] > 0
    assert _positive(d["read_s"], d["reconstruct_s"], d["planes_s"], d["normal_sigma_deg"])
    (m,) = results["memory"]["rows"]
    assert m["n_strips"] == 4 and m["n_points"] > 0 and m["kept_points"] > 0
    assert _positive(m["peak_rss_mb"], m["seconds"], m["laspy_read_s"], m["read_ratio"])
    assert m["peak_rss_mb"] >= m["baseline_rss_mb"] and m["n_planes"] > 0
    assert {"boresight_roll_deg", "boresight_roll_effective_deg"} & set(m["parameters"])
    text = bench_run.markdown({"meta": {"date": "now", "command": "x", "quick": True, "duration_s": 1.0, "commit": "c",
                                        "machine": {"cpu": "c", "cores": 2, "memory_gb": 1,
                                                    "versions": {"numpy": "1"}, "blas": []},
                                        "loadavg_start": [0, 0, 0], "loadavg_end": [0, 0, 0]},
                               "results": results})
    assert "Planes at 1 pts/m2" in text and "calibrate 4 x 0.025 M" in text
    f = results["memory"]["flight"]
    assert f["n_strips"] == 6 and f["n_points"] > 0 and f["n_planes"] > 0 and f["control_planes"] > 0
    assert _positive(f["seconds"]) and f["target_s"] == 60.0 and f["meets_target"] == (f["seconds"] <= 60.0)
    assert "boresight_pitch_deg" in f["error_sigmas"]      # (too few planes here for the heading)
    assert "calibrate, 6 strips, 1 kHz, 600-900 m" in text


def test_the_workers_pair_has_the_disks_floor_beside_it(tmp_path):
    """The 8-file pair (here 2 tiny files) times apply on 1 and 2 workers and laspy's durable
    copy of the same files by 1 and by 2 processes at once (the floor the disk sets); a LAZ
    row beside it (the LAZ sizes are a list: the full run has ten times its LAZ too)."""
    from bench import correction

    rows, w = correction.whole_process(str(tmp_path), [], 1, lambda msg: None, laz_sizes=[20_000],
                                       worker_files=(20_000, 2))
    (laz,) = rows
    assert laz["format"] == "LAZ" and laz["n_points"] == 20_000
    assert _positive(laz["apply_wall_s"], laz["floor_wall_s"], laz["durable_floor_wall_s"], laz["ratio"])
    assert w["files"] == 2 and w["n_points_each"] == 20_000
    assert _positive(w["workers_1_s"], w["workers_2_s"], w["durable_copy_1_s"], w["durable_copy_2_s"])
    assert w["durable_copy_speedup"] == pytest.approx(w["durable_copy_1_s"] / w["durable_copy_2_s"])
    assert not (tmp_path / "durable_copies").exists()
    row = bench_run._rows({"correction": {"status": "ok", "rows": [], "workers": dict(w, target=1.7,
                                                                                  meets_target=False)}})
    assert any("laspy's copy of the files with fsync" in " ".join(map(str, r)) for r in row)
