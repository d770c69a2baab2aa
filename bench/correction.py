"""Benchmark 1: correction throughput against the I/O floor (a plain laspy chunked copy).

Reference: the same file read and written chunk by chunk with laspy, same chunk size and
compression. Ratio = floor time / correction time (target >= 0.7). The floor and the
correction are timed in turns (best of ``repeats`` each), each writing a new file (an
existing one is removed before, untimed: freeing its blocks is not part of either).
The default method (the shift model of plugin.core.shiftmodel) and the exact chain
(method="exact") are both reported; the ratio and the target are the default's.
"""

import copy
import os
import time

import numpy as np

from plugin.core.correction.engine import correct_strip
from plugin.core.geo.crs import CrsTransformer

from . import synth

TARGET_RATIO = 0.7


def laspy_copy(src, dst, chunk_size, compress=None):
    """The I/O floor: read ``src`` and write ``dst`` chunk by chunk, nothing else."""
    import laspy

    with laspy.open(src) as reader:
        header = copy.deepcopy(reader.header)
        comp = reader.header.are_points_compressed if compress is None else compress
        with laspy.open(dst, mode="w", header=header, do_compress=comp) as writer:
            for chunk in reader.chunk_iterator(chunk_size):
                writer.write_points(chunk)
    return dst


def strips(work, n_points):
    """A LAS strip of n_points, its LAZ twin and the trajectory (made once per size)."""
    las = os.path.join(work, f"strip_{n_points}.las")
    laz = os.path.join(work, f"strip_{n_points}.laz")
    _, traj = synth.write_strip(las, n_points)
    laspy_copy(las, laz, 1_000_000, compress=True)
    return {"las": las, "laz": laz}, traj


def profile(path, traj, crs, top=8):
    """Where a correction's time goes: correct_strip on one thread under cProfile, the
    functions with the most own time, in seconds per million points (profiler overhead
    included; "total" is the whole call)."""
    import cProfile
    import pstats

    dst = path + ".profiled" + os.path.splitext(path)[1]
    prof = cProfile.Profile()
    prof.enable()
    res = correct_strip(path, dst, traj.interpolate, np.asarray, synth.SENSOR_APRIORI, synth.SENSOR_NEW, crs,
                        threads=1)
    prof.disable()
    os.remove(dst)
    stats = pstats.Stats(prof).stats
    per_m = 1e6 / res["n_points"]
    rows = sorted(((v[2], f"{os.path.basename(k[0])}:{k[2]}") for k, v in stats.items()), reverse=True)[:top]
    out = {name: t * per_m for t, name in rows}
    out["total"] = max(v[3] for v in stats.values()) * per_m
    return out


def _fresh(fn, path):
    """fn() timed, ``path`` removed before (untimed)."""
    if os.path.exists(path):
        os.remove(path)
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def run(work, n_points, chunk_size=1_000_000, repeats=1, progress=print):
    """Floor and correction times for LAS and LAZ; returns the benchmark's dict."""
    files, traj = strips(work, n_points)
    crs = CrsTransformer(synth.CRS)
    rows = []
    for fmt, src in files.items():
        copy_path, dst = os.path.join(work, f"copy.{fmt}"), os.path.join(work, f"corrected.{fmt}")
        times = {"floor": [], "fast": [], "exact": []}
        res = {}
        for _ in range(max(int(repeats), 2)):
            times["floor"].append(_fresh(lambda: laspy_copy(src, copy_path, chunk_size), copy_path)[0])
            for method in ("fast", "exact"):
                dt, res[method] = _fresh(lambda: correct_strip(
                    src, dst, traj.interpolate, np.asarray, synth.SENSOR_APRIORI, synth.SENSOR_NEW, crs,
                    chunk_size=chunk_size, method=method), dst)
                times[method].append(dt)
        floor_s, corr_s, exact_s = (min(times[k]) for k in ("floor", "fast", "exact"))
        for method, r in res.items():
            if r["n_changed"] != n_points:
                raise RuntimeError(f"correct_strip ({method}) changed {r['n_changed']} of {n_points} points")
        rows.append({"format": fmt.upper(), "n_points": n_points, "chunk_size": chunk_size,
                     "file_mb": os.path.getsize(src) / 1e6, "floor_s": floor_s, "correction_s": corr_s,
                     "ratio": floor_s / corr_s, "floor_points_per_s": n_points / floor_s,
                     "correction_points_per_s": n_points / corr_s, "shift_rms_m": res["fast"]["shift_rms_m"],
                     "method": res["fast"]["method"], "exact_s": exact_s, "exact_ratio": floor_s / exact_s,
                     "repeats": len(times["floor"])})
        progress(f"  correction {fmt.upper()} {n_points:,} points: floor {floor_s:.2f} s, correction "
                 f"{corr_s:.2f} s, ratio {floor_s / corr_s:.3f} (exact chain {exact_s:.2f} s, "
                 f"ratio {floor_s / exact_s:.3f})")
        for p in (dst, copy_path):
            os.remove(p)
    return {"reference": "laspy chunked read+write copy of the same file (I/O floor)",
            "ratio_definition": "floor time / correction time", "target": f"ratio >= {TARGET_RATIO}",
            "rows": rows, "crs_backend": getattr(crs, "backend", None),
            "profile_one_thread_s_per_million": profile(files["las"], traj, crs),
            "meets_target": all(r["ratio"] >= TARGET_RATIO for r in rows)}
