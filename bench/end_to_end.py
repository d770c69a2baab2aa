"""Benchmark 4: the demo from reading to report (time per stage), and the peak RSS of
correcting large strips in a fresh process (core ``correct_strip`` and the ``apply``
command), which must stay bounded: under 1.5 GB and flat per point from 1 M to 10 M.
"""

import json
import os
import shutil

from plugin.core.io.trajectory import write_sbet

from . import synth
from .common import error_summary, run_child

RSS_LIMIT_MB = 1500.0


def demo(work, preset):
    """``python -m plugin.cli demo`` in a child; stage times from calibration.json."""
    out = os.path.join(work, f"demo_{preset}")
    # --overwrite: with --keep the folder holds the previous run's demo (the bench's own work)
    res = run_child(["cli", "demo", "--out", out, "--preset", preset, "--quiet", "--overwrite"], timeout=3600)
    with open(os.path.join(out, "calibration", "calibration.json"), encoding="utf-8") as fh:
        cal = json.load(fh)
    stages = dict(cal.get("timings_s", {}))
    calibrate_total = stages.pop("total_s", None)
    total = res["seconds"]
    if calibrate_total is not None:
        stages = {"simulate_s": max(total - calibrate_total, 0.0), **stages}
    n_points = sum(s.get("n_points", 0) for s in cal.get("inputs", {}).get("strips", []))
    return {"preset": preset, "n_strips": len(cal.get("inputs", {}).get("strips", [])), "n_points": n_points,
            "total_s": total, "calibrate_s": calibrate_total, "stages_s": stages,
            "stage_share": {k: v / total for k, v in stages.items()} if total else {},
            "peak_rss_mb": res["peak_rss_kb"] / 1024, "n_planes": cal.get("n_planes"),
            "sigma0": cal.get("sigma0")}


def _calibration_json(path):
    from plugin.workflow.calibration_file import sensor_json

    with open(path, "w", encoding="utf-8") as fh:
        json.dump({"sensor_apriori": sensor_json(synth.SENSOR_APRIORI),
                   "sensor_estimated": sensor_json(synth.SENSOR_NEW)}, fh)
    return path


def _rss_row(what, n, res):
    peak = res["peak_rss_kb"] / 1024
    extra = (res["peak_rss_kb"] - res["baseline_rss_kb"]) / 1024
    return {"what": what, "n_points": n, "seconds": res["seconds"], "peak_rss_mb": peak,
            "baseline_rss_mb": res["baseline_rss_kb"] / 1024, "work_rss_mb": extra,
            "bytes_per_point": extra * 2 ** 20 / n, "ratio": RSS_LIMIT_MB / peak, "below_limit": peak < RSS_LIMIT_MB}


def rss(work, sizes, chunk_size=1_000_000, with_apply=True, progress=print):
    """Peak RSS of correcting a strip of each size in a child process."""
    rows = []
    inputs, outputs = os.path.join(work, "rss_inputs"), os.path.join(work, "rss_outputs")
    os.makedirs(inputs, exist_ok=True)
    os.makedirs(outputs, exist_ok=True)
    for n in sizes:
        src = os.path.join(inputs, f"rss_{n}.las")
        _, traj = synth.write_strip(src, n)
        sbet = write_sbet(os.path.join(inputs, f"rss_{n}.out"), traj)
        dst = os.path.join(outputs, f"rss_{n}_corrected.las")
        res = run_child(["correct", src, dst, sbet, chunk_size])
        rows.append(_rss_row("correct_strip", n, res))
        progress(f"  RSS correct_strip {n:,} points: peak {rows[-1]['peak_rss_mb']:.0f} MB "
                 f"({rows[-1]['bytes_per_point']:.1f} B/point above the baseline), {res['seconds']:.1f} s")
        os.remove(dst)
        if with_apply:
            cal = _calibration_json(os.path.join(inputs, "calibration.json"))
            out = os.path.join(outputs, f"apply_{n}")
            try:
                res = run_child(["cli", "apply", "--calibration", cal, "--strips", src, "--trajectory", sbet,
                                 "--out", out, "--quiet"])
                rows.append(_rss_row("apply command", n, res))
                progress(f"  RSS apply command {n:,} points: peak {rows[-1]['peak_rss_mb']:.0f} MB, "
                         f"{res['seconds']:.1f} s")
            except RuntimeError as exc:
                rows.append({"what": "apply command", "n_points": n, "error": error_summary(exc)})
                progress(f"  RSS apply command {n:,} points: failed: {rows[-1]['error']}")
            shutil.rmtree(out, ignore_errors=True)
        os.remove(src)
    growth = {}
    for what in ("correct_strip", "apply command"):
        ok = [r for r in rows if r["what"] == what and "error" not in r]
        if len(ok) > 1:
            growth[what] = {"size_ratio": ok[-1]["n_points"] / ok[0]["n_points"],
                            "work_rss_ratio": ok[-1]["work_rss_mb"] / ok[0]["work_rss_mb"]}
    return {"reference": f"limit {RSS_LIMIT_MB:.0f} MB; the smallest size (bounded: work RSS ratio ~1, "
                         "not the size ratio)",
            "ratio_definition": "limit / peak RSS", "chunk_size": chunk_size, "rows": rows,
            "growth": growth, "meets_target": all(r.get("below_limit", False) for r in rows)}
