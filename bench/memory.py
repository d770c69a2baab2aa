"""Benchmark: calibrate's peak memory and time as the points grow.

Two series of simulated flights (the simulator, streamed to disk: bench flights are too big
for truth_points):

- density: the "medium" scene flown by 4 lines, 0.5 M, 2 M and 8 M points per strip (4, 16
  and 62 pts/m2): the same area, so peak RSS should hardly grow (target below x1.5 for 16x
  the points);
- block: ``n_strips`` parallel lines with 30 % side overlap over a larger scene, ``points``
  per strip (the issue's 8 x 20 M points is the target size; the largest the machine allows
  is measured): peak RSS under 2 GB.

Each flight is calibrated by ``python -m plugin.cli calibrate`` in a fresh process (peak RSS =
its VmHWM); beside it a plain laspy read of the same files (laspy.read and the x, y, z, GPS
time arrays: the floor of any reader) for the read ratio against calibrate's ``read_strips_s``
(both without laspy's import, which calibrate times as ``read_imports_s``), and the stage
times from calibration.json. Wall time should grow linearly with the points.
"""

import json
import os
import shutil
import time

import numpy as np

from .common import run_child

RSS_TARGET_GROWTH = 1.5
RSS_LIMIT_MB = 2048.0
DENSITY_LINES = 4


def _density_flight(work, points_per_strip, preset="medium", workers=2):
    """The preset's scene by its first four lines at the pulse rate giving ``points_per_strip``."""
    from plugin.core.sim.simulator import PRESETS, open_simulation, simulate

    p = PRESETS[preset]
    lines = p["lines"][:DENSITY_LINES]
    u = 2.0 * (max(p["block_half_m"]) + p["line_extra_m"])          # the longest line's length
    rate = points_per_strip / (u / p["speed_m_s"])
    out = os.path.join(work, f"{preset}_{points_per_strip}")
    if os.path.isfile(os.path.join(out, "truth.json")):
        return open_simulation(out)
    return simulate(out, preset, seed=11, overrides={"pulse_rate_hz": rate, "lines": lines},
                    truth_points=False, workers=workers)


def block_lines(n_strips, length_m, altitude_m=700.0, half_fov_deg=20.0, side_overlap=0.3):
    """Parallel east-west lines (alternating directions) with ``side_overlap``, centred on 0."""
    swath = 2.0 * altitude_m * np.tan(np.radians(half_fov_deg))
    step = swath * (1.0 - side_overlap)
    ys = (np.arange(n_strips) - (n_strips - 1) / 2.0) * step
    return tuple((90.0 if k % 2 == 0 else 270.0, 0.0, float(y), altitude_m, 0.0) for k, y in enumerate(ys)), swath


#: the block flight's trajectory as a real one: GNSS/INS errors that wander within and across
#: the strips, the attitude as rough as a real 200 Hz SBET (the realistic preset's)
BLOCK_TRAJECTORY = ("trajectory_errors", "attitude_roughness_deg")


def _block_flight(work, n_strips, points_per_strip, density=20.0, workers=2):
    """``n_strips`` lines of ``points_per_strip`` points at about ``density`` pts/m2 over a block
    of buildings as long as the lines need, the trajectory as the realistic preset's."""
    from plugin.core.sim.simulator import PRESETS, open_simulation, simulate

    p = PRESETS["medium"]
    lines, swath = block_lines(n_strips, 0.0)
    rate = density * p["speed_m_s"] * swath
    length = points_per_strip / rate * p["speed_m_s"]
    half_x = max(length / 2.0 - p["line_extra_m"], 50.0)
    half_y = abs(lines[-1][2]) + 0.3 * swath
    out = os.path.join(work, f"block_{n_strips}x{points_per_strip}_realistic")
    if os.path.isfile(os.path.join(out, "truth.json")):
        return open_simulation(out)
    area = 4 * half_x * half_y
    return simulate(out, "medium", seed=12, truth_points=False, workers=workers,
                    overrides={"pulse_rate_hz": rate, "lines": lines, "block_half_m": (half_x, half_y),
                               "n_buildings": int(area / 2500.0), "n_patches": int(area / 40000.0) + 2,
                               **{k: PRESETS["realistic"][k] for k in BLOCK_TRAJECTORY}})


#: the adjustment issue's flight: 6 strips at 40 kHz, 600-900 m above the ground (an opposite
#: pair, a higher line and a fourth over it the other way, two opposite cross lines), the
#: realistic profile's trajectory (errors that wander, attitude as rough as a real SBET) and 4
#: control planes, over a block twice as long as wide and as large as the points ask.
#: calibrate must take at most 60 s on 2 cores.
FLIGHT_PULSE_HZ = 40_000.0
FLIGHT_TARGET_S = 60.0
FLIGHT_CONTROL_PLANES = 4
FLIGHT_MIN_HALF_Y_M = 25.0


def _issue_flight(work, n_points, pulse_hz=FLIGHT_PULSE_HZ, workers=2):
    from plugin.core.sim.simulator import PRESETS, open_simulation, simulate

    p = PRESETS["realistic"]
    extra = p["line_extra_m"]
    # four east-west lines of 2 (half_x + extra) metres, two cross lines of 2 (half_y + extra);
    # half_x = 2 half_y
    metres = n_points / pulse_hz * p["speed_m_s"]
    half_y = (metres - 12.0 * extra) / 20.0
    if half_y < FLIGHT_MIN_HALF_Y_M:
        least = (20.0 * FLIGHT_MIN_HALF_Y_M + 12.0 * extra) * pulse_hz / p["speed_m_s"]
        raise ValueError(f"n_points {n_points:,}: too few for the 6-strip flight at {pulse_hz:g} Hz "
                         f"(at least {least:,.0f})")
    half_x = 2.0 * half_y
    lines = ((90.0, 0.0, 0.4 * half_y, 600.0, 2.5), (270.0, 0.0, -0.4 * half_y, 600.0, -1.8),
             (90.0, 0.0, 0.0, 900.0, 3.0), (270.0, 0.0, 0.0, 750.0, -0.8),
             (0.0, -0.5 * half_x, 0.0, 650.0, 0.1), (180.0, 0.5 * half_x, 0.0, 650.0, -1.2))
    out = os.path.join(work, f"flight6_{n_points}_{pulse_hz:g}_realistic")
    if os.path.isfile(os.path.join(out, "truth.json")):
        return open_simulation(out)
    area = 4 * half_x * half_y
    density = p["n_buildings"] / (4 * p["block_half_m"][0] * p["block_half_m"][1])
    return simulate(out, "realistic", seed=13, truth_points=False, workers=workers,
                    overrides={"pulse_rate_hz": pulse_hz, "lines": lines, "block_half_m": (half_x, half_y),
                               "n_buildings": max(int(area * density), 4), "n_patches": int(area / 40000.0) + 2,
                               "n_control_planes": FLIGHT_CONTROL_PLANES})


_FLOOR_SCRIPT = """
import sys, time
import laspy
import numpy as np
t = time.perf_counter()
for path in sys.argv[1:]:
    las = laspy.read(path)
    for a in (las.x, las.y, las.z, las.gps_time):
        np.asarray(a)
    del las
print(time.perf_counter() - t)
"""


def laspy_read_s(paths, repeats=5):
    """Seconds of a plain laspy read of the files (the points and their scaled coordinates) in
    a new process, as calibrate reads them, laspy's import apart (calibrate's ``read_strips_s``
    leaves its imports out too): a process that has read before reads faster (its memory is
    mapped), which made the floor 0.04 s or 0.13 s for the same files. The median of
    ``repeats`` processes: one run of the same files on this machine ranged 0.07 to 0.12 s."""
    import statistics
    import subprocess
    import sys

    runs = []
    for _ in range(repeats):
        out = subprocess.run([sys.executable, "-c", _FLOOR_SCRIPT, *map(os.fspath, paths)], check=True,
                             capture_output=True, text=True)
        runs.append(float(out.stdout.strip().splitlines()[-1]))
    return statistics.median(runs)


def _calibrate(sim, work, tag):
    out = os.path.join(work, f"cal_{tag}")
    shutil.rmtree(out, ignore_errors=True)
    res = run_child(["cli", "calibrate", "--config", sim.config, "--out", out, "--quiet"], timeout=6 * 3600)
    with open(os.path.join(out, "calibration.json"), encoding="utf-8") as fh:
        cal = json.load(fh)
    shutil.rmtree(out, ignore_errors=True)
    return res, cal


def _row(sim, work, tag, progress):
    n = sum(ln["n_points"] for ln in sim.truth_data["flight_lines"])
    floor = laspy_read_s(sim.strips)
    res, cal = _calibrate(sim, work, tag)
    t = cal.get("timings_s", {})
    row = {"flight": tag, "n_strips": len(sim.strips), "n_points": n, "peak_rss_mb": res["peak_rss_kb"] / 1024,
           "baseline_rss_mb": res["baseline_rss_kb"] / 1024, "seconds": res["seconds"], "stages_s": t,
           "laspy_read_s": floor, "read_ratio": floor / t["read_strips_s"] if t.get("read_strips_s") else None,
           "n_planes": cal.get("n_planes"), "kept_points": sum(s.get("n_points_kept", 0)
                                                               for s in cal["inputs"]["strips"]),
           "parameters": {k: [v["value"], v["sigma"]] for k, v in cal["parameters"].items()},
           "error_sigmas": errors_in_sigmas(sim, cal),
           # what calibrate said of how far to trust it (a wrong answer must not come silently)
           "range_bias_sigma_tie_planes_m": cal.get("range_bias_sigma_tie_planes_m"),
           "warnings": cal.get("warnings", [])}
    progress(f"  calibrate {tag}: {n:,} points, peak {row['peak_rss_mb']:.0f} MB, {row['seconds']:.0f} s "
             f"(reading the strips {t.get('read_strips_s', 0):.1f} s, laspy {floor:.1f} s), {row['n_planes']} planes")
    return row


def errors_in_sigmas(sim, cal):
    """(estimate - truth) / sigma of each free parameter (the simulator's truth; the effective
    roll against the true roll minus the true scan-angle offset)."""
    true = sim.truth_data.get("true", {})
    out = {}
    for name, v in cal["parameters"].items():
        if v.get("sigma") is None:
            continue
        if name == "boresight_roll_effective_deg":
            t = true.get("boresight_roll_deg", 0.0) - true.get("scan_angle_bias_deg", 0.0)
        elif name in true:
            t = true[name]
        else:
            continue
        out[name] = (v["value"] - t) / v["sigma"]
    return out


def compare_parameters(a, b, k=2.0):
    """The free parameters of two calibrations of the same scene: agree when every difference is
    within ``k`` times the two sigmas combined."""
    parts, agree = [], True
    for name, (va, sa) in a["parameters"].items():
        vb, sb = b["parameters"][name]
        if sa is None or sb is None:
            continue
        z = abs(vb - va) / max(np.hypot(sa, sb), 1e-15)
        agree &= z <= k
        parts.append(f"{name} {va:.5f}/{vb:.5f} ({z:.1f} sigma)")
    truth = "; ".join(f"{r['flight']}: " + ", ".join(f"{n} {z:+.1f}" for n, z in r.get("error_sigmas", {}).items())
                      for r in (a, b) if r.get("error_sigmas"))
    text = "; ".join(parts) + (f"; error / sigma against the truth: {truth}" if truth else "")
    return {"what": f"{a['flight']} vs {b['flight']}", "text": text, "agree": bool(agree)}


def run(work, sizes=(500_000, 2_000_000, 8_000_000), block=None, progress=print, keep=False, preset="medium",
        flight=None):
    """Rows of the density series (``sizes`` points per strip of the ``preset``'s scene), with
    ``block`` = (n_strips, points per strip) the block flight, and with ``flight`` ({"points": n,
    "pulse_hz": rate}) the adjustment issue's 6-strip flight. Flight files are deleted unless ``keep``."""
    rows = []
    out = {}
    if flight:
        pulse_hz = flight.get("pulse_hz", FLIGHT_PULSE_HZ)
        sim = _issue_flight(work, flight["points"], pulse_hz)
        row = _row(sim, work, f"6 strips, {pulse_hz / 1e3:g} kHz, 600-900 m", progress)
        row.update(target_s=FLIGHT_TARGET_S, meets_target=row["seconds"] <= FLIGHT_TARGET_S,
                   control_planes=len(sim.truth_data.get("control", {}).get("plane_ids", [])))
        out["flight"] = row
        if not keep:
            shutil.rmtree(sim.out_dir, ignore_errors=True)
    for n in sizes:
        sim = _density_flight(work, n, preset)
        rows.append(_row(sim, work, f"4 x {n / 1e6:g} M", progress))
        if not keep:
            shutil.rmtree(sim.out_dir, ignore_errors=True)
    out.update({"rows": rows, "target": f"peak RSS growth < x{RSS_TARGET_GROWTH} for 16x the points; "
                                   f"< {RSS_LIMIT_MB:.0f} MB at 8 x 20 M points; time linear"})
    if len(rows) > 1:
        a, b = rows[0], rows[-1]
        out["growth"] = {"size_ratio": b["n_points"] / a["n_points"],
                         "rss_ratio": b["peak_rss_mb"] / a["peak_rss_mb"],
                         "work_rss_ratio": (b["peak_rss_mb"] - b["baseline_rss_mb"])
                         / max(a["peak_rss_mb"] - a["baseline_rss_mb"], 1.0),
                         "time_ratio": b["seconds"] / a["seconds"]}
    if len(rows) > 1:
        out["parameters"] = compare_parameters(rows[0], rows[-1])
    if block:
        sim = _block_flight(work, *block)
        out["block"] = _row(sim, work, f"{block[0]} x {block[1] / 1e6:g} M", progress)
        if not keep:
            shutil.rmtree(sim.out_dir, ignore_errors=True)
    g = out.get("growth")
    out["meets_target"] = bool((g is None or g["rss_ratio"] < RSS_TARGET_GROWTH)
                               and all(r["peak_rss_mb"] < RSS_LIMIT_MB
                                   for r in rows + [out[k] for k in ("block", "flight") if out.get(k)])
                               and out.get("flight", {}).get("meets_target", True))
    return out
