"""The `check` preflight on the simulator's flight and on wrong variants of it made in tmp_path."""

import json
import os

import numpy as np
import pytest

from plugin import cli
from plugin.workflow import pipeline
from plugin.workflow.commands import check
from tests.conftest import bad_sbet, sbet_records, sha256, write_sbet_records

WEEK = 604800


def _cfg(sim, strips=None, trajectory=None, **kw):
    with open(sim.config, encoding="utf-8") as fh:
        base = json.load(fh)
    cfg = {"command": "check", "strips": strips or list(sim.strips), "trajectory": trajectory or sim.trajectory,
           "lever_arm": base["lever_arm"], "mounting_deg": base["mounting_deg"]}
    cfg.update(kw)
    return cfg


def _run(cfg):
    result = pipeline.run(cfg)
    json.dumps(result)                        # JSON-able
    return result, check.summary(result)


def _sbet(src, dst, dt=0.0, keep=None):
    rec = sbet_records(src)
    rec[:, 0] += dt
    if keep is not None:
        rec = rec[keep(rec[:, 0])]
    return write_sbet_records(rec, dst)


def _las(src, dst, to_adjusted=False, bit=None):
    """Copy a LAS file, its GPS time turned into adjusted standard time and/or bit 0 set/cleared."""
    import laspy

    las = laspy.read(src)
    if to_adjusted:
        las.gps_time = las.gps_time + WEEK * 2300 - 1e9
    if bit is not None:
        las.header.global_encoding.value = (las.header.global_encoding.value & ~1) | int(bit)
    las.write(str(dst))
    return str(dst)


@pytest.fixture
def sums(sim_small):
    """The fixture's checksums before a test; the test asserts them after."""
    files = list(sim_small.strips) + [sim_small.trajectory]
    return {f: sha256(f) for f in files}


def _unchanged(sums):
    return all(sha256(f) == h for f, h in sums.items())


def test_check_passes_on_the_simulated_flight(sim_small, sums):
    result, text = _run(_cfg(sim_small))
    assert result["exit_code"] == 0 and result["consistent"] and not result["problems"]
    assert len(result["strips"]) == len(sim_small.strips)
    n_truth = [ln["n_points"] for ln in sim_small.truth_data["flight_lines"]]
    for s, n in zip(result["strips"], n_truth):
        c = s["consistency"]
        assert s["n_points"] == s["n_inside"] == n and s["n_outside"] == 0
        assert s["time_system"]["system"] == "week_seconds" and "bit 0 clear" in s["time_system"]["reason"]
        assert s["time_overlap"]["overlap_fraction"] == 1.0
        assert c["along_rms_m"] < 1e-3 and c["angle_rms_deg"] < 1e-4
        assert -20.5 < c["scan_angle_deg"]["min"] < -19 and 19 < c["scan_angle_deg"]["max"] < 20.5
        assert 400 < c["range_m"]["min"] < c["range_m"]["mean"] < c["range_m"]["max"] < 1000
    assert "32632" in result["crs"]["name"]
    assert result["trajectory"]["rate_hz"] == pytest.approx(200.0)
    # every strip of the calibration flight overlaps every other
    assert len(result["footprint_overlap"]["pairs"]) == 6
    assert all(p["grid_overlap_fraction"] > 0.3 for p in result["footprint_overlap"]["pairs"])
    assert "consistent" in text and "strip_01" in text and "UTM zone 32N" in text
    assert _unchanged(sums)


def test_check_cli_exit_codes_and_printed_table(sim_small, capsys):
    args = ["check", "--quiet", "--strips", *sim_small.strips, "--trajectory", sim_small.trajectory,
            "--lever-arm", "0.2", "0", "-0.3"]
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    assert "along RMS" in out and "ready to calibrate" in out
    assert cli.main(args + ["--mounting", "0", "0", "90"]) == 1
    out = capsys.readouterr().out
    assert "suggested mounting: --mounting 0.000 0.000 0.000" in out and "NOT consistent" in out


def test_trajectory_shifted_by_one_second(sim_small, sums, tmp_path):
    traj = _sbet(sim_small.trajectory, tmp_path / "shifted.out", dt=1.0)
    strips = [sim_small.strips[0], sim_small.strips[2]]          # two altitudes
    result, text = _run(_cfg(sim_small, strips=strips, trajectory=traj))
    assert result["exit_code"] == 1 and len(result["problems"]) == 2
    for s in result["strips"]:
        d = s["diagnosis"]
        assert d["diagnosis"] == "time_offset"
        assert d["time_offset"]["time_offset_s"] == pytest.approx(1.0, abs=2e-3)
        assert d["time_offset"]["forward_speed_mps"] == pytest.approx(60.0, rel=0.05)
        assert s["consistency"]["along_rms_m"] > 30        # ~ 60 m/s x 1 s
    msg = result["problems"][0]
    assert "offset in time" in msg and "+1.000" in msg and "whole number of seconds" in msg
    assert "--time-offset 1.000" in msg
    assert result["suggested"]["total_time_offset_s"] == pytest.approx(1.0, abs=2e-3)
    assert "suggested time offset: --time-offset 1.00" in text
    # the suggested offset makes the data consistent
    fixed, _ = _run(_cfg(sim_small, strips=strips, trajectory=traj,
                         time_offset_s=round(result["suggested"]["total_time_offset_s"], 4)))
    assert fixed["exit_code"] == 0
    assert _unchanged(sums)


def test_adjusted_standard_time_treated_as_week_seconds(sim_small, sums, tmp_path):
    strips = [_las(p, tmp_path / os.path.basename(p), to_adjusted=True, bit=1) for p in sim_small.strips[:2]]
    result, text = _run(_cfg(sim_small, strips=strips, time_system="week_seconds"))
    assert result["exit_code"] == 1 and len(result["problems"]) == 2
    for s, msg in zip(result["strips"], result["problems"]):
        assert "error" in s and not s["consistent"]
        assert "adjusted standard" in msg and "--time-system week_seconds" in msg and "trajectory" in msg
        assert os.path.basename(s["path"]) in msg
    assert "ERROR" in text and "PROBLEM" in text
    # with the header's bit (auto) the same files are fine, in GPS week 2300
    ok, text = _run(_cfg(sim_small, strips=strips))
    assert ok["exit_code"] == 0
    assert all(s["time_system"]["system"] == "adjusted_standard" and s["time_system"]["gps_week"] == 2300
               and "bit 0 set" in s["time_system"]["reason"] for s in ok["strips"])
    assert "adjusted_standard, GPS week 2300 (global-encoding bit 0 set)" in text
    assert _unchanged(sums)


def test_week_seconds_treated_as_adjusted_standard(sim_small, sums):
    result, _ = _run(_cfg(sim_small, strips=list(sim_small.strips[:2]), time_system="adjusted_standard"))
    assert result["exit_code"] == 1 and len(result["problems"]) == 2
    for msg in result["problems"]:
        assert "no time overlap" in msg and "seconds of week" in msg and "--time-system week_seconds" in msg
    assert _unchanged(sums)


def test_a_wrong_global_encoding_bit_is_overridden_by_the_values_and_said(sim_small, sums, tmp_path):
    strips = [_las(sim_small.strips[0], tmp_path / "bit_set.las", bit=1),
              _las(sim_small.strips[1], tmp_path / "bit_clear.las", to_adjusted=True, bit=0)]
    result, text = _run(_cfg(sim_small, strips=strips))
    assert result["exit_code"] == 0
    assert [s["time_system"]["system"] for s in result["strips"]] == ["week_seconds", "adjusted_standard"]
    assert any("bit_set.las" in w and "taken as seconds of week" in w for w in result["warnings"])
    assert any("bit_clear.las" in w and "taken as adjusted standard" in w for w in result["warnings"])
    assert _unchanged(sums)


def test_ten_bit_gps_week_is_completed(sim_small, tmp_path):
    strips = [_las(sim_small.strips[0], tmp_path / "adj.las", to_adjusted=True, bit=1)]
    result, _ = _run(_cfg(sim_small, strips=strips, gps_week=2300 - 2048))
    assert result["exit_code"] == 0 and result["strips"][0]["time_system"]["gps_week"] == 2300
    assert any("rollover" in w for w in result["warnings"])


def test_mounting_wrong_by_90_degrees_is_diagnosed_and_the_right_one_suggested(sim_small, sums):
    strips = [sim_small.strips[1], sim_small.strips[3]]          # opposite direction and the cross line
    result, text = _run(_cfg(sim_small, strips=strips, mounting_deg=[0.0, 0.0, 90.0]))
    assert result["exit_code"] == 1 and len(result["problems"]) == 2
    for s in result["strips"]:
        d = s["diagnosis"]
        assert d["diagnosis"] == "mounting" and d["mounting"]["right_angle_candidate"]
        assert np.allclose(d["mounting"]["mounting_deg"], sim_small.truth_data["mounting_deg"], atol=0.01)
        # a scan plane turned 90 deg in heading: theta collapses to ~0 and along = rho sin(theta)
        assert s["consistency"]["angle_rms_deg"] > 5
    assert "mounting looks wrong" in result["problems"][0] and "right-angle" in result["problems"][0]
    assert np.allclose(result["suggested"]["mounting_deg"], [0, 0, 0], atol=0.01)
    assert "suggested mounting: --mounting 0.000 0.000 0.000" in text
    fixed, _ = _run(_cfg(sim_small, strips=strips, mounting_deg=result["suggested"]["mounting_deg"]))
    assert fixed["exit_code"] == 0
    assert _unchanged(sums)


def test_flipped_scan_direction_is_caught_by_the_scan_angle_field(sim_small):
    # 180 deg in heading: the along-track residual stays zero, theta changes sign
    result, _ = _run(_cfg(sim_small, strips=list(sim_small.strips[:1]), mounting_deg=[0.0, 0.0, 180.0]))
    s = result["strips"][0]
    assert result["exit_code"] == 1 and s["consistency"]["angle_rms_deg"] < 1e-4
    assert s["consistency"]["scan_field_rms_deg"] > 10
    assert "scan-angle field" in result["problems"][0]
    assert np.allclose(s["diagnosis"]["mounting"]["mounting_deg"], [0, 0, 0], atol=0.01)


def test_trajectory_covering_part_of_a_strip_and_a_gap(sim_small, tmp_path):
    strip = sim_small.strips[0]
    t = sim_small.points(0)["time"]
    t_mid = float(np.median(t))
    gap = (t_mid - 1.2, t_mid - 0.2)                 # a 1 s hole, then the trajectory ends at t_mid
    traj = _sbet(sim_small.trajectory, tmp_path / "part.out",
                 keep=lambda tt: (tt < t_mid) & ~((tt > gap[0]) & (tt < gap[1])))
    rec = sbet_records(traj)[:, 0]
    k = int(np.searchsorted(rec, gap[0]))            # first record after the hole
    hole = (t >= rec[k - 1]) & (t < rec[k])          # a gap owns the record time it starts at
    after = t > rec[rec < t_mid + 1][-1]
    result, text = _run(_cfg(sim_small, strips=[strip], trajectory=traj, max_gap_s=0.5))
    s = result["strips"][0]
    assert result["exit_code"] == 0                  # what is covered is consistent
    assert s["n_outside"] == int(np.count_nonzero(hole | after)) and s["n_inside"] == int(np.count_nonzero(~(hole | after)))
    assert any(f"{s['n_outside']:,} of {t.size:,} points lie outside the trajectory" in w for w in result["warnings"])
    assert "0.5 s" in result["warnings"][0] and "warning:" in text


def test_no_overlap_at_all_is_a_time_system_problem_with_both_ranges(sim_small, tmp_path):
    traj = _sbet(sim_small.trajectory, tmp_path / "other_day.out", dt=86400.0)
    result, _ = _run(_cfg(sim_small, strips=list(sim_small.strips[:1]), trajectory=traj))
    assert result["exit_code"] == 1
    msg = result["problems"][0]
    t = sim_small.points(0)["time"]
    assert "no time overlap" in msg and f"{t.min():.3f}" in msg and "day" in msg
    rec = sbet_records(traj)[:, 0]
    assert f"{rec[0]:.3f}" in msg


def test_footprint_overlap_on_a_coarse_grid():
    from plugin.core.io.pointcloud import LasInfo, Strip

    rng = np.random.default_rng(0)

    def rect(name, x0, x1, y0, y1, n=4000):
        x, y = rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)
        return Strip(name=name, path=name + ".las", x=x, y=y, z=np.zeros(n), gps_time=np.zeros(n),
                     index=np.arange(n), info=LasInfo(path=name + ".las"))

    a = rect("a", 0, 400, 0, 100)
    b = rect("b", 200, 600, 0, 100)          # half of a
    c = rect("c", 1000, 1400, 0, 100)        # apart
    ov = check.footprint_overlap([a, b, c])
    assert len(ov["pairs"]) == 1 and ov["pairs"][0]["strips"] == ["a", "b"]
    p = ov["pairs"][0]
    assert p["bbox_overlap_m2"] == pytest.approx(200 * 100, rel=0.02)
    assert p["grid_overlap_fraction"] == pytest.approx(0.5, abs=0.05)


@pytest.mark.parametrize("kind, words", [
    ("truncated", ["not a multiple of the 136-byte"]),
    ("nan", ["record 501", "non-finite"]),
    ("non_monotonic", ["not strictly increasing", "record 702"]),
    ("degrees", ["degrees where radians are expected"]),
])
def test_bad_trajectory_files_stop_check_with_exit_2_and_the_reason(sim_small, tmp_path, capsys, kind, words):
    traj = str(tmp_path / f"{kind}.out")
    bad_sbet(sim_small.trajectory, traj, kind)
    before = sha256(traj)
    code = cli.main(["check", "--quiet", "--strips", sim_small.strips[0], "--trajectory", traj,
                     "--lever-arm", "0.2", "0", "-0.3"])
    err = capsys.readouterr().err
    assert code == 2 and traj in err and all(w in err for w in words), err
    assert sha256(traj) == before and sorted(os.listdir(tmp_path)) == [f"{kind}.out"]
