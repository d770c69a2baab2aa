"""Benchmark 1: correction throughput against the I/O floor (a plain laspy chunked copy).

In process: the same file read and written chunk by chunk with laspy (same chunk size and
compression) against correct_strip, on a trajectory as rough as a real 200 Hz SBET and on a
smooth one, for the default method (the local model; its kernel said) and the exact chain.
Whole process: ``python -m plugin.cli apply`` in a new process (imports, reading the SBET,
everything) against a new process doing the laspy read+write copy, on the rough trajectory,
for LAS at two sizes (and ten times the larger one in the full run) and LAZ (and ten times it). Workers: apply of
8 files with ``--workers 2`` against ``--workers 1``. Every pair is timed in turns (best of
``repeats`` each; wall and CPU seconds), each run writing a new file. Ratio = floor time /
correction time.
"""

import copy
import json
import os
import resource
import shutil
import subprocess
import sys
import time

import numpy as np

from plugin.core.correction.engine import correct_strip
from plugin.core.compiled.kernel import choose
from plugin.core.geo.crs import CrsTransformer
from plugin.core.io.trajectory import write_sbet

from . import synth
from .common import ROOT

TARGET_RATIO = 0.7
#: whole-process targets (issue 15): LAS at the larger size, at the smaller, LAZ, workers
TARGETS = {"las_large": 0.8, "las_small": 0.5, "laz": 0.9, "workers": 1.7}
#: the laspy read+write floor as its own process: nothing but laspy; ``fsync`` or ``-`` first,
#: then pairs src dst copied one after the other. With "fsync" each output is on the disk at the
#: end, as apply leaves its own (the durable floor: a copy larger than the page cache's dirty
#: share, or read soon after, pays the disk's time too); the workers pair's floor copies several
#: files, in one process or split over two run at once
FLOOR_SCRIPT = """import copy, os, sys, laspy
for src, dst in zip(sys.argv[2::2], sys.argv[3::2]):
    with laspy.open(src) as r:
        h = copy.deepcopy(r.header)
        with open(dst, "wb") as fh:
            with laspy.open(fh, mode="w", header=h, do_compress=r.header.are_points_compressed, closefd=False) as w:
                for c in r.chunk_iterator(1_000_000):
                    w.write_points(c)
            if sys.argv[1] == "fsync":
                fh.flush()
                os.fsync(fh.fileno())
"""


def _durable_copies(paths, out_dir, processes):
    """Wall time of copying ``paths`` durably (laspy, fsync) into out_dir with ``processes``
    processes at once, the files dealt out in turn."""
    if os.path.isdir(out_dir):
        shutil.rmtree(out_dir)
    os.makedirs(out_dir)
    subprocess.run(["sync"], check=False)
    shares = [[a for k, p in enumerate(paths) if k % processes == w
               for a in (p, os.path.join(out_dir, os.path.basename(p)))] for w in range(processes)]
    t = time.perf_counter()
    procs = [subprocess.Popen([sys.executable, "-c", FLOOR_SCRIPT, "fsync", *share], cwd=ROOT, env=_env(),
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE) for share in shares]
    errors = [p.communicate()[1] for p in procs]
    wall = time.perf_counter() - t
    if any(p.returncode for p in procs):
        raise RuntimeError("the durable copy failed: " + b"".join(errors).decode(errors="replace")[-800:])
    shutil.rmtree(out_dir)
    return wall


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


def strips(work, n_points, rough=True, laz=True):
    """A LAS strip of n_points, its LAZ twin and the trajectory (made once per size)."""
    tag = "rough" if rough else "smooth"
    las = os.path.join(work, f"strip_{tag}_{n_points}.las")
    laz_path = os.path.join(work, f"strip_{tag}_{n_points}.laz")
    _, traj = synth.write_strip(las, n_points, rough=rough)
    files = {"las": las}
    if laz:
        laspy_copy(las, laz_path, 1_000_000, compress=True)
        files["laz"] = laz_path
    return files, traj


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
    if os.path.isdir(path):
        shutil.rmtree(path)
    elif os.path.exists(path):
        os.remove(path)
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def in_process(work, n_points, chunk_size, repeats, progress, rough):
    files, traj = strips(work, n_points, rough=rough)
    crs = CrsTransformer(synth.CRS)
    kernels = ["numpy"] + (["numba"] if _has("numba") else [])
    rows = []
    for fmt, src in files.items():
        copy_path, dst = os.path.join(work, f"copy.{fmt}"), os.path.join(work, f"corrected.{fmt}")
        runs = [("fast", k) for k in kernels] + [("exact", None)]
        times = {"floor": []}
        res = {}
        for _ in range(max(int(repeats), 2)):
            times["floor"].append(_fresh(lambda: laspy_copy(src, copy_path, chunk_size), copy_path)[0])
            for method, kernel in runs:
                dt, res[(method, kernel)] = _fresh(lambda: correct_strip(
                    src, dst, traj.interpolate, np.asarray, synth.SENSOR_APRIORI, synth.SENSOR_NEW, crs,
                    chunk_size=chunk_size, method=method, kernel=kernel or "auto"), dst)
                times.setdefault((method, kernel), []).append(dt)
        for key, r in res.items():
            if r["n_changed"] != n_points:
                raise RuntimeError(f"correct_strip {key} changed {r['n_changed']} of {n_points} points")
        floor_s = min(times["floor"])
        # the default (auto) kernel's time is the row's; the other kernel is shown beside it
        default = choose("auto", n_points) if ("fast", "numba") in times else "numpy"
        fast_s = min(times[("fast", default)])
        row = {"format": fmt.upper(), "trajectory": "rough" if rough else "smooth", "n_points": n_points,
               "chunk_size": chunk_size, "file_mb": os.path.getsize(src) / 1e6, "floor_s": floor_s,
               "correction_s": fast_s, "ratio": floor_s / fast_s, "floor_points_per_s": n_points / floor_s,
               "correction_points_per_s": n_points / fast_s, "method": "fast", "kernel": default,
               "numpy_s": min(times[("fast", "numpy")]), "shift_rms_m": res[("fast", default)]["shift_rms_m"],
               "exact_s": min(times[("exact", None)]), "repeats": len(times["floor"])}
        row["exact_ratio"] = floor_s / row["exact_s"]
        row["numpy_ratio"] = floor_s / row["numpy_s"]
        if ("fast", "numba") in times:
            row["numba_s"] = min(times[("fast", "numba")])
            row["numba_ratio"] = floor_s / row["numba_s"]
        rows.append(row)
        progress(f"  correction {fmt.upper()} {n_points:,} points ({row['trajectory']}): floor {floor_s:.2f} s, "
                 f"local model ({default}) {fast_s:.2f} s (ratio {row['ratio']:.3f}), numpy {row['numpy_s']:.2f} s"
                 + (f", numba {row['numba_s']:.2f} s ({row['numba_ratio']:.3f})" if "numba_s" in row else "")
                 + f", exact chain {row['exact_s']:.2f} s ({row['exact_ratio']:.3f})")
        for p in (dst, copy_path):
            os.remove(p)
    return rows


def _has(module):
    import importlib.util

    return importlib.util.find_spec(module) is not None


def _env():
    """The children's environment: bytecode cached as in an installed plugin (scripts/env.sh
    turns that off for the tests)."""
    env = dict(os.environ, PYTHONPATH=ROOT, PROJ_DATA=os.environ.get("PROJ_DATA", "/usr/share/proj"))
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def _timed_process(args, cwd):
    """(wall s, CPU s of the child) of one new process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    proc = subprocess.run(args, cwd=cwd, capture_output=True, text=True, env=_env())
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, args[:4]))} ... failed ({proc.returncode}): "
                           + (proc.stderr or proc.stdout).strip()[-800:])
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def _project(work, name, paths, traj):
    """An input folder with the strips (hard links), the SBET and a calibration.json."""
    from plugin.workflow.calibration_file import sensor_json

    d = os.path.join(work, name)
    os.makedirs(d, exist_ok=True)
    inputs = []
    for p in paths:
        q = os.path.join(d, os.path.basename(p))
        if not os.path.exists(q):
            try:
                os.link(p, q)
            except OSError:
                shutil.copyfile(p, q)
        inputs.append(q)
    sbet = os.path.join(d, "trajectory.out")
    write_sbet(sbet, traj)
    cal = os.path.join(d, "calibration.json")
    with open(cal, "w", encoding="utf-8") as fh:
        json.dump({"sensor_apriori": sensor_json(synth.SENSOR_APRIORI),
                   "sensor_estimated": sensor_json(synth.SENSOR_NEW)}, fh)
    return inputs, sbet, cal


def _apply_args(inputs, sbet, cal, out, extra=()):
    return [sys.executable, "-m", "plugin.cli", "apply", "--quiet", "--calibration", cal, "--strips", *inputs,
            "--trajectory", sbet, "--out", out, "--overwrite", *extra]


def whole_process(work, sizes, repeats, progress, laz_sizes=(), worker_files=None):
    """Rows of whole-process apply against the whole-process floor (and the workers pair)."""
    out_dir = os.path.join(work, "out")
    rows = []
    cases = [("LAS", n) for n in sizes] + [("LAZ", n) for n in laz_sizes]
    made = {}
    for fmt, n in cases:
        if n not in made:
            made[n] = strips(work, n, rough=True, laz=n in laz_sizes)
        files, traj = made[n]
        src = files[fmt.lower()]
        inputs, sbet, cal = _project(work, f"in_{fmt}_{n}", [src], traj)
        copy_to = os.path.join(work, f"floor.{fmt.lower()}")
        floor = [sys.executable, "-c", FLOOR_SCRIPT, "-", inputs[0], copy_to]
        durable = [sys.executable, "-c", FLOOR_SCRIPT, "fsync", inputs[0], copy_to]
        apply = _apply_args(inputs, sbet, cal, out_dir)
        t = {"floor": [], "durable": [], "apply": []}
        _fresh(lambda: _timed_process(apply, ROOT), out_dir)    # warm-up (bytecode, page cache), untimed
        for _ in range(max(int(repeats), 2)):
            t["floor"].append(_fresh(lambda: _timed_process(floor, ROOT), copy_to)[1])
            t["durable"].append(_fresh(lambda: _timed_process(durable, ROOT), copy_to)[1])
            t["apply"].append(_fresh(lambda: _timed_process(apply, ROOT), out_dir)[1])
        fw, fc = min(x[0] for x in t["floor"]), min(x[1] for x in t["floor"])
        dw = min(x[0] for x in t["durable"])
        aw, ac = min(x[0] for x in t["apply"]), min(x[1] for x in t["apply"])
        row = {"format": fmt, "n_points": n, "trajectory": "rough", "floor_wall_s": fw, "floor_cpu_s": fc,
               "durable_floor_wall_s": dw, "durable_ratio": dw / aw,
               "apply_wall_s": aw, "apply_cpu_s": ac, "ratio": fw / aw, "cpu_ratio": fc / ac,
               "repeats": len(t["floor"])}
        rows.append(row)
        progress(f"  whole-process apply {fmt} {n:,} points: floor {fw:.2f} s wall ({fc:.2f} s CPU; with fsync "
                 f"{dw:.2f} s), apply {aw:.2f} s wall ({ac:.2f} s CPU): ratio {fw / aw:.3f} (CPU {fc / ac:.3f}, "
                 f"against the durable floor {dw / aw:.3f})")
    workers = None
    if worker_files:
        n, count = worker_files
        files, traj = strips(work, n, rough=True, laz=False)
        copies = []
        for k in range(count):
            q = os.path.join(work, f"w_{k}.las")
            if not os.path.exists(q):
                shutil.copyfile(files["las"], q)
                _mark(q, k)     # eight different files (apply refuses a strip given twice)
            copies.append(q)
        inputs, sbet, cal = _project(work, "in_workers", copies, traj)
        t = {1: [], 2: []}
        copies_t = {1: [], 2: []}
        for _ in range(max(int(repeats), 2)):
            for w in (1, 2):
                t[w].append(_fresh(lambda: _timed_process(_apply_args(inputs, sbet, cal, out_dir,
                                                                      ("--workers", str(w))), ROOT), out_dir)[1])
                copies_t[w].append(_durable_copies(inputs, os.path.join(work, "durable_copies"), w))
        one, two = min(x[0] for x in t[1]), min(x[0] for x in t[2])
        c1, c2 = min(copies_t[1]), min(copies_t[2])
        workers = {"files": count, "n_points_each": n, "workers_1_s": one, "workers_2_s": two,
                   "speedup": one / two, "cores": os.cpu_count(), "repeats": len(t[1]),
                   # the disk's floor: laspy copying the same files durably, one process or two at once
                   "durable_copy_1_s": c1, "durable_copy_2_s": c2, "durable_copy_speedup": c1 / c2}
        progress(f"  apply of {count} files: --workers 1 {one:.2f} s, --workers 2 {two:.2f} s: x{one / two:.2f}; "
                 f"laspy's durable copy of them: 1 process {c1:.2f} s, 2 at once {c2:.2f} s: x{c1 / c2:.2f}")
    if os.path.isdir(out_dir):
        shutil.rmtree(out_dir)
    return rows, workers


def _mark(path, k):
    """Make the copy ``path`` differ from the others: the first point's intensity set to k."""
    import laspy

    with laspy.open(path) as r:
        at = int(r.header.offset_to_point_data) + 12     # X, Y, Z (3 x int32), then the intensity
    with open(path, "r+b") as fh:
        fh.seek(at)
        fh.write(int(k).to_bytes(2, "little"))


def run(work, n_points, chunk_size=1_000_000, repeats=1, progress=print, whole=None):
    """Floor and correction times (in process, rough and smooth; whole process); the dict."""
    rows = []
    for rough in (True, False):
        rows += in_process(work, n_points, chunk_size, repeats, progress, rough)
    out = {"reference": "laspy chunked read+write copy of the same file (I/O floor)",
           "ratio_definition": "floor time / correction time", "target": f"ratio >= {TARGET_RATIO}",
           "trajectory_roughness_deg": list(synth.SBET_ROUGHNESS_DEG), "rows": rows,
           "numba": _has("numba"), "meets_target": all(r["ratio"] >= TARGET_RATIO for r in rows)}
    crs = CrsTransformer(synth.CRS)
    out["crs_backend"] = crs.backend
    files, traj = strips(work, min(n_points, 1_000_000), rough=True, laz=False)
    out["profile_one_thread_s_per_million"] = profile(files["las"], traj, crs)
    if whole:
        wrows, workers = whole_process(work, whole["sizes"], repeats, progress, whole.get("laz_sizes", ()),
                                       whole.get("workers"))
        out["whole_process"] = wrows
        out["workers"] = workers
        big, small = max(whole["sizes"]), min(whole["sizes"])
        met = []
        for r in wrows:
            key = "laz" if r["format"] == "LAZ" else ("las_large" if r["n_points"] >= big else "las_small")
            r["target"] = TARGETS[key] if r["n_points"] in (big, small) or r["format"] == "LAZ" else TARGETS["las_large"]
            r["meets_target"] = r["ratio"] >= r["target"]
            met.append(r["meets_target"])
        if workers:
            workers["target"] = TARGETS["workers"]
            workers["meets_target"] = workers["speedup"] >= TARGETS["workers"]
            met.append(workers["meets_target"])
        out["whole_process_meets_target"] = all(met)
    return out
