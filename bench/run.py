"""Run every benchmark in one process and write bench/results.json and bench/results.md.

    python -m bench.run [--quick] [--out bench/results.json] [--only correction,planes] [--keep DIR]

Each figure is a ratio against a reference measured in the same run (laspy copy, Open3D,
linear extrapolation from the smallest size, the memory limit) plus the absolute numbers,
the machine, the date and the command. Work files go to a temporary folder (--keep: a
folder that is kept). Peak RSS is measured in fresh child processes (bench.child).
"""

import argparse
import os
import subprocess
import sys
import tempfile
import time
import traceback

from .common import ROOT, error_summary, git_commit, machine, now_iso

BENCHMARKS = ("correction", "adjustment", "planes", "end_to_end", "densities", "memory")

SIZES = {
    "quick": {"correction_points": 300_000, "adjust_obs": [10_000, 100_000], "plane_points": [250_000],
              "rss_points": [1_000_000], "rss_apply": False, "demo_preset": "small", "repeats": 1,
              "chunk_size": 1_000_000, "densities": [1, 4, 17], "calibrate_points": [250_000, 1_000_000],
              "calibrate_block": None, "calibrate_flight": {"points": 1_000_000},
              "correction_whole": {"sizes": [300_000, 1_500_000], "laz_sizes": [300_000], "workers": (300_000, 8)}},
    "full": {"correction_points": 3_000_000, "adjust_obs": [10_000, 100_000, 1_000_000],
             "plane_points": [1_000_000], "rss_points": [1_000_000, 10_000_000], "rss_apply": True,
             "demo_preset": "medium", "repeats": 3, "chunk_size": 1_000_000,
             "densities": [1, 4, 17, 50, 200], "calibrate_points": [500_000, 2_000_000, 8_000_000],
             "calibrate_block": None,
             # the adjustment issue's flight: 6 strips, 40 kHz, 600-900 m, about 5 M points, <= 60 s
             "calibrate_flight": {"points": 5_000_000},
             # whole-process apply (issue 15): 1.5 M and 6 M point LAS, 10 x 6 M, LAZ and 10 x it,
             # 8 files on 2 workers
             "correction_whole": {"sizes": [1_500_000, 6_000_000, 60_000_000], "laz_sizes": [1_500_000, 15_000_000],
                                  "workers": (1_500_000, 8)}},
}
REQUIREMENTS = os.path.join(ROOT, "bench", "requirements.txt")
#: Debian 12 packages of the shared libraries open3d 0.20's wheel links to but does not ship
#: (readelf NEEDED of open3d/pybind*.so and libOpen3D.so.0.20: libusb-1.0.so.0, libudev.so.1,
#: libGL.so.1, libEGL.so.1, libX11.so.6, libidn2.so.0; its libtbb is in the wheel). QGIS
#: (scripts/setup.sh) brings the GL/X11 ones; a fresh machine lacks libusb-1.0-0.
OPEN3D_APT_PACKAGES = ("libusb-1.0-0", "libudev1", "libgl1", "libegl1", "libx11-6", "libidn2-0")


def _import_error(mod):
    """None when ``mod`` imports in a fresh interpreter (a failed extension import is not
    retried cleanly in-process), else the error's last line."""
    proc = subprocess.run([sys.executable, "-c", f"import {mod}"], capture_output=True, text=True)
    if proc.returncode == 0:
        return None
    return ((proc.stderr or proc.stdout).strip().splitlines() or ["unknown error"])[-1]


def _apt_missing(packages):
    """The Debian packages of ``packages`` that dpkg does not have installed."""
    out = []
    for pkg in packages:
        proc = subprocess.run(["dpkg-query", "-W", "-f=${Status}", pkg], capture_output=True, text=True)
        if proc.returncode != 0 or not proc.stdout.strip().endswith(" installed"):
            out.append(pkg)
    return out


def ensure_open3d_libraries(progress=print):
    """apt-install the missing OPEN3D_APT_PACKAGES (sudo when not root, as scripts/setup.sh)
    when open3d is installed but fails to load a shared library. None when open3d imports
    (now), else why not."""
    err = _import_error("open3d")
    if err is None or "No module named" in err:
        return err
    if "cannot open shared object file" not in err:
        return f"open3d does not import: {err}"
    import shutil

    if not (shutil.which("dpkg-query") and shutil.which("apt-get")):
        return f"open3d does not import ({err}) and this is not a Debian system: install the library by hand"
    missing = _apt_missing(OPEN3D_APT_PACKAGES)
    if not missing:
        return f"open3d does not import ({err}) though {', '.join(OPEN3D_APT_PACKAGES)} are installed"
    sudo = [] if os.geteuid() == 0 else ["sudo"]
    if sudo and not shutil.which("sudo"):
        return f"open3d needs apt packages {', '.join(missing)} ({err}): not root and no sudo"
    progress(f"bench: open3d cannot load a shared library ({err}): apt-installing {', '.join(missing)}")
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    for cmd in (["apt-get", "update", "-qq"],
                ["apt-get", "install", "-y", "-qq", "--no-install-recommends", *missing]):
        proc = subprocess.run(sudo + cmd, capture_output=True, text=True, env=env)
        if proc.returncode != 0:
            msg = ((proc.stderr or proc.stdout).strip().splitlines() or ["unknown error"])[-1]
            progress(f"bench: {' '.join(cmd[:2])} failed ({msg}); the plane benchmark runs without Open3D")
            return f"apt-get install {' '.join(missing)} failed: {msg}"
    err = _import_error("open3d")
    if err:
        progress(f"bench: open3d still does not import ({err}); the plane benchmark runs without Open3D")
        return f"open3d does not import after installing {', '.join(missing)}: {err}"
    return None


def ensure_requirements(progress=print):
    """pip-install bench/requirements.txt into this interpreter when open3d or threadpoolctl is
    missing, then the apt packages of the shared libraries open3d links to when it cannot load
    one (ensure_open3d_libraries); on failure the benchmarks run without them (reported as
    unavailable). None when all is there, else what failed."""
    missing = [mod for mod in ("open3d", "threadpoolctl")
               if (_import_error(mod) or "").startswith("ModuleNotFoundError")]
    if missing:
        progress(f"bench: {', '.join(missing)} missing: installing the benchmark-only extras "
                 f"(pip install -r bench/requirements.txt into {sys.prefix}; open3d is ~400 MB)")
        proc = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "-r", REQUIREMENTS],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            msg = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["unknown error"]
            progress(f"bench: could not install {', '.join(missing)} ({msg[0]}); continuing without")
            return f"pip install failed: {msg[0]}"
        import importlib

        importlib.invalidate_caches()
    return ensure_open3d_libraries(progress)


def _guarded(name, fn, progress):
    """Run one benchmark; an exception becomes {"status": "error", ...} and the run goes on."""
    progress(f"[{name}]")
    load = os.getloadavg()[0]
    t = time.perf_counter()
    try:
        out = fn()
        out["status"] = "ok"
    except ImportError as exc:
        out = {"status": f"unavailable: {exc}"}
    except Exception as exc:  # noqa: BLE001 - one failing benchmark must not lose the others
        out = {"status": f"error: {type(exc).__name__}: {error_summary(exc)}",
               "traceback": traceback.format_exc()}
        progress(f"  {name} failed: {out['status']}")
    out["seconds"] = time.perf_counter() - t
    out["loadavg_1min_start"] = load
    return out


def run_all(sizes, work, only=None, progress=print):
    """The results dict for ``sizes`` (a SIZES entry or the like); work files in ``work``."""
    only = tuple(only or BENCHMARKS)
    res = {}

    def correction():
        from . import correction as b

        return b.run(work, sizes["correction_points"], sizes["chunk_size"], sizes["repeats"], progress,
                     sizes.get("correction_whole"))

    def adjustment():
        from . import adjustment as b

        return b.run(sizes["adjust_obs"], sizes["repeats"], progress)

    def planes():
        from . import planes as b

        return b.run(sizes["plane_points"], progress, sizes.get("plane_scene_scale", 1.0))

    def end_to_end():
        from . import end_to_end as b

        out = {"rss": b.rss(work, sizes["rss_points"], sizes["chunk_size"], sizes["rss_apply"], progress)}
        if sizes.get("demo_preset"):
            try:
                out["demo"] = b.demo(work, sizes["demo_preset"])
                progress(f"  demo ({sizes['demo_preset']}): {out['demo']['total_s']:.1f} s")
            except Exception as exc:  # noqa: BLE001 - keep the RSS figures
                out["demo"] = {"status": f"error: {error_summary(exc)}",
                               "traceback": traceback.format_exc()}
                progress(f"  demo failed: {out['demo']['status']}")
        out["meets_target"] = out["rss"]["meets_target"]
        return out

    def densities():
        from . import densities as b

        return b.run(work, sizes["densities"], progress)

    def memory():
        from . import memory as b

        return b.run(work, sizes["calibrate_points"], sizes.get("calibrate_block"), progress,
                     preset=sizes.get("calibrate_preset", "medium"), flight=sizes.get("calibrate_flight"))

    funcs = {"correction": correction, "adjustment": adjustment, "planes": planes, "end_to_end": end_to_end,
             "densities": densities, "memory": memory}
    for name in BENCHMARKS:
        if name in only:
            res[name] = _guarded(name, funcs[name], progress)
    return res


# --- Markdown ----------------------------------------------------------------------------
def _n(v):
    """Point/observation counts, short: 1 M, 250 k, 667 k."""
    if v >= 1_000_000:
        return f"{v / 1e6:.3g} M"
    if v >= 1000:
        return f"{v / 1e3:.3g} k"
    return str(v)


def _f(v, digits=3):
    if v is None:
        return "-"
    a = abs(v)
    if a == 0:
        return "0"
    if a >= 1000:
        return f"{v:,.0f}"
    if a < 1e-3:
        return f"{v:.1e}"
    return f"{v:.{digits}g}"


def _met(ok):
    return "-" if ok is None else ("yes" if ok else "**no**")


def _stages(st):
    """calibrate's stage times (calibration.json's timings_s) in words."""
    return ", ".join(f"{name} {_f(st.get(key))}" for name, key in (
        ("read", "read_strips_s"), ("reconstruct", "reconstruct_s"), ("planes", "planes_s"),
        ("adjust", "adjust_s"), ("correct", "correct_s"), ("qc", "qc_s")))


def _rows(results):
    out = []
    b = results.get("correction", {})
    if b.get("status") == "ok":
        for r in b["rows"]:
            kernel = r.get("kernel", "numpy")
            if kernel == "numpy":
                other = f"; numba {_f(r['numba_s'])} s (ratio {_f(r['numba_ratio'])})" if "numba_s" in r else ""
            else:
                other = f"; numpy {_f(r['numpy_s'])} s (ratio {_f(r['numpy_ratio'])})"
            out.append([f"Correction {r['format']}, {r.get('trajectory', 'smooth')} trajectory",
                        f"{_n(r['n_points'])} points",
                        f"{_f(r['correction_s'])} s ({_f(r['correction_points_per_s'] / 1e6)} M pts/s, local model, "
                        f"{kernel}, the default){other}; exact chain {_f(r['exact_s'])} s (ratio {_f(r['exact_ratio'])})",
                        f"laspy copy {_f(r['floor_s'])} s ({_f(r['floor_points_per_s'] / 1e6)} M pts/s)",
                        _f(r["ratio"]), ">= 0.7", _met(r["ratio"] >= 0.7)])
        for r in b.get("whole_process", []):
            out.append([f"apply, whole process, {r['format']}", f"{_n(r['n_points'])} points, rough",
                        f"{_f(r['apply_wall_s'])} s wall, {_f(r['apply_cpu_s'])} s CPU (CPU ratio {_f(r['cpu_ratio'])})",
                        f"laspy copy process {_f(r['floor_wall_s'])} s wall, {_f(r['floor_cpu_s'])} s CPU"
                        + (f"; with its output fsynced as apply's {_f(r['durable_floor_wall_s'])} s (ratio "
                           f"{_f(r['durable_ratio'])})" if r.get("durable_floor_wall_s") else ""),
                        _f(r["ratio"]), f">= {r.get('target', '')}", _met(r.get("meets_target"))])
        w = b.get("workers")
        if w:
            out.append([f"apply, {w['files']} files", f"{_n(w['n_points_each'])} points each",
                        f"--workers 2 {_f(w['workers_2_s'])} s",
                        f"--workers 1 {_f(w['workers_1_s'])} s"
                        + (f"; laspy's copy of the files with fsync (the disk's floor): 1 process "
                           f"{_f(w['durable_copy_1_s'])} s, 2 at once {_f(w['durable_copy_2_s'])} s "
                           f"(x{_f(w['durable_copy_speedup'])})" if w.get("durable_copy_2_s") else ""),
                        _f(w["speedup"]), f">= {w['target']}x on {w['cores']} cores", _met(w["meets_target"])])
    elif b:
        out.append(["Correction", "", b.get("status"), "", "", "", ""])
    b = results.get("adjustment", {})
    if b.get("status") == "ok":
        for r in b["rows"]:
            big = r["n_obs"] == 1_000_000
            out.append(["Adjustment, 1 iteration", f"{_n(r['n_obs'])} obs",
                        f"{_f(r['iteration_s'])} s ({_f(r['us_per_obs_iteration'])} us/obs); whole 1-iteration "
                        f"adjust() {_f(r['one_iteration_call_s'])} s, {_f(r['peak_mb_one_iteration'])} MB",
                        "linear from smallest", _f(r["ratio_iteration"]), "< 1 s at 1 M" if big else "",
                        _met(r["iteration_s"] < 1.0) if big else "-"])
        for r in b["rows"]:
            out.append(["Adjustment, whole solve", f"{_n(r['n_obs'])} obs",
                        f"{_f(r['solve_s'])} s, {r['iterations']} it., {r['rounds']} snooping rounds, "
                        f"{_f(r['peak_mb_solve'])} MB", "linear from smallest", _f(r["ratio_solve"]), "", "-"])
        exps = [b.get("exponent_iteration"), b.get("exponent_solve"), b.get("exponent_memory")]
        out.append(["Adjustment growth", "exponent of N", f"1 it. {_f(exps[0])}, solve {_f(exps[1])}, "
                    f"memory {_f(exps[2])}", "1 = linear", "", "<= 1.1",
                    _met(all(e is not None and e <= 1.1 for e in exps)) if all(e is not None for e in exps) else "-"])
    elif b:
        out.append(["Adjustment", "", b.get("status"), "", "", "", ""])
    b = results.get("planes", {})
    if b.get("status") == "ok":
        for r in b["rows"]:
            s, o = r["stripcal"], r["open3d"]

            def desc(q):
                return (f"{_f(q['seconds'])} s ({_f(q['s_per_million'])} s/M), {q['n_planes']} planes, "
                        f"{q['true_planes_recovered']}/{q['true_planes']} true, RMS {_f(q['rms_m'])} m, "
                        f"{_f(100 * q['assigned_share'], 2)} % assigned, purity {_f(q['purity'])}")
            ref = desc(o) if "seconds" in o else o.get("status")
            ok = s["s_per_million"] <= 10.0 and r.get("quality_no_worse", True)
            out.append(["Plane extraction", f"{_n(r['n_points'])} points", desc(s), f"Open3D {ref}",
                        _f(r.get("ratio_time")), "<= 10 s/M, quality >= Open3D", _met(ok)])
    elif b:
        out.append(["Plane extraction", "", b.get("status"), "", "", "", ""])
    b = results.get("end_to_end", {})
    if b.get("status") == "ok":
        d = b.get("demo")
        if d and "total_s" in d:
            stages = ", ".join(f"{k[:-2]} {_f(v)}" for k, v in d["stages_s"].items())
            out.append([f"Demo ({d['preset']})", f"{d['n_strips']} strips, {_n(d['n_points'])} points",
                        f"{_f(d['total_s'])} s: {stages}; peak {_f(d['peak_rss_mb'])} MB", "-", "", "", "-"])
        elif d:
            out.append(["Demo", "", d.get("status"), "", "", "", ""])
        g = b["rss"].get("growth")
        for r in b["rss"]["rows"]:
            if "error" in r:
                out.append([f"Peak RSS, {r['what']}", f"{_n(r['n_points'])} points",
                            f"error: {r['error']}", "", "", "", ""])
                continue
            out.append([f"Peak RSS, {r['what']}", f"{_n(r['n_points'])} points",
                        f"{_f(r['peak_rss_mb'])} MB ({_f(r['work_rss_mb'])} MB above import baseline, "
                        f"{_f(r['bytes_per_point'])} B/point), {_f(r['seconds'])} s",
                        "limit 1500 MB", _f(r["ratio"]), "< 1500 MB", _met(r["below_limit"])])
        for what, gr in (g or {}).items():
            out.append([f"RSS growth, {what}", f"{_f(gr['size_ratio'])}x points",
                        f"work RSS x{_f(gr['work_rss_ratio'])}", f"bounded ~x1, linear x{_f(gr['size_ratio'])}",
                        "", "< x2", _met(gr["work_rss_ratio"] < 2.0)])
    elif b:
        out.append(["End to end", "", b.get("status"), "", "", "", ""])
    b = results.get("densities", {})
    if b.get("status") == "ok":
        ref = next((r for r in b["rows"] if r["density_pts_m2"] == 4), None)
        for r in b["rows"]:
            ok = None if ref is None or r["density_pts_m2"] <= 4 else (
                r["recall"] >= ref["recall"] - 0.02 and (r["normal_sigma_deg"] or 9) <= 1.1 * (ref["normal_sigma_deg"] or 9))
            out.append([f"Planes at {_f(r['density_pts_m2'])} pts/m2", f"{_n(r['n_points'])} points "
                        f"({_n(r['n_kept'])} kept)", f"{r['recovered']}/{r['roof_faces_seen']} roof faces, "
                        f"normal sigma {_f(r['normal_sigma_deg'])} deg, {r['n_planes']} planes, {r['mixed_planes']} mixed; "
                        f"read {_f(r['read_s'])} s, reconstruct {_f(r['reconstruct_s'])} s, planes {_f(r['planes_s'])} s",
                        "4 pts/m2" if ref else "-", _f(r["recall"] / ref["recall"]) if ref and ref["recall"] else "",
                        "recall, sigma no worse than at 4", _met(ok)])
    elif b:
        out.append(["Planes by density", "", b.get("status"), "", "", "", ""])
    b = results.get("memory", {})
    if b.get("status") == "ok":
        rows = b["rows"] + ([b["block"]] if b.get("block") else [])
        for r in rows:
            st = r["stages_s"]
            out.append([f"calibrate {r['flight']}", f"{_n(r['n_points'])} points ({_n(r['kept_points'])} kept)",
                        f"peak {_f(r['peak_rss_mb'])} MB, {_f(r['seconds'])} s ({_stages(st)}), {r['n_planes']} planes", f"laspy read {_f(r['laspy_read_s'])} s",
                        _f(r.get("read_ratio")), "read >= 0.7, < 2048 MB",
                        _met((r.get("read_ratio") or 0) >= 0.7 and r["peak_rss_mb"] < 2048)])
        f = b.get("flight")
        if f:
            st = f["stages_s"]
            z = ", ".join(f"{k} {v:+.1f}" for k, v in f.get("error_sigmas", {}).items())
            out.append([f"calibrate, {f['flight']}", f"{_n(f['n_points'])} points, {f['control_planes']} control planes",
                        f"{_f(f['seconds'])} s, peak {_f(f['peak_rss_mb'])} MB ({_stages(st)}), "
                        f"{f['n_planes']} planes; error / sigma against the truth: {z}",
                        f"target {_f(f['target_s'])} s", _f(f["target_s"] / f["seconds"]),
                        f"<= {_f(f['target_s'])} s on 2 cores", _met(f["meets_target"])])
        g = b.get("growth")
        if g:
            out.append(["calibrate growth", f"{_f(g['size_ratio'])}x points", f"peak RSS x{_f(g['rss_ratio'])}, "
                        f"time x{_f(g['time_ratio'])}", "bounded: ~x1", "", "RSS < x1.5", _met(g["rss_ratio"] < 1.5)])
        if b.get("parameters"):
            c = b["parameters"]
            out.append(["calibrate: parameters vs density", c["what"], c["text"], "smallest", "", "within 2 sigma",
                        _met(c["agree"])])
    elif b:
        out.append(["calibrate memory", "", b.get("status"), "", "", "", ""])
    return out


def _cpu_seconds():
    """(CPU seconds all processes spent busy, CPU seconds this process and its children spent),
    or None without /proc/stat."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    hz = os.sysconf("SC_CLK_TCK")
    busy = (sum(v[:8]) - v[3] - (v[4] if len(v) > 4 else 0)) / hz    # all but idle and iowait
    t = os.times()
    return busy, t.user + t.system + t.children_user + t.children_system


def _other_cores(cpu0, wall):
    """How many cores other processes kept busy on average during the run (None if unknown)."""
    cpu1 = _cpu_seconds()
    if cpu0 is None or cpu1 is None or wall <= 0:
        return None
    return max(0.0, ((cpu1[0] - cpu0[0]) - (cpu1[1] - cpu0[1])) / wall)


def _busy_note(doc):
    """A warning line when other work shared the machine (absolute times then run long)."""
    meta = doc["meta"]
    cores = meta["machine"]["cores"] or 1
    other = meta.get("other_cores")
    if other is not None:   # what other processes used, not the load this run causes itself
        if other <= 0.25:
            return []
        return [f"**The machine was busy**: other processes kept {_f(other)} of the {cores} cores busy on "
                "average; absolute times are inflated and vary between runs; the ratios against references "
                "measured in the same run hold better.", ""]
    load = max([meta["loadavg_start"][0], meta["loadavg_end"][0]]
               + [r.get("loadavg_1min_start", 0.0) for r in doc["results"].values()])
    if load <= 0.5 * cores:
        return []
    return [f"**The machine was busy** (load average up to {_f(load)} on {cores} cores): absolute times are "
            "inflated and vary between runs; the ratios against references measured in the same run hold "
            "better.", ""]


def markdown(doc):
    m = doc["meta"]
    mc = m["machine"]
    blas = ", ".join(f"{b.get('internal_api')} {b.get('version') or ''} ({b.get('num_threads')} threads)".strip()
                     for b in mc["blas"]) or "unknown"
    lines = [f"Measured {m['date']} with `{m['command']}` ({'quick' if m['quick'] else 'full'} run, "
             f"{_f(m['duration_s'])} s, commit {m['commit'] or '?'}) on {mc['cores']} cores "
             f"{mc['cpu']}, {mc['memory_gb']} GB, numpy {mc['versions']['numpy']} ({blas}), "
             f"open3d {mc['versions'].get('open3d') or 'unavailable'}; load average "
             f"{_f(m['loadavg_start'][0])} at the start, {_f(m['loadavg_end'][0])} at the end"
             + (f"; other processes used {_f(m['other_cores'])} cores on average." if m.get("other_cores") is not None
                else "."),
             *(f"The {r['only']} rows were run again on their own at {r['date']} (`--only {r['only']}`, "
               f"{_f(r['duration_s'])} s, commit {r['commit'] or '?'}; other processes used "
               f"{_f(r.get('other_cores'))} cores on average): their figures are that run's." for r in m.get("reruns", [])),
             "", *_busy_note(doc),
             "| Benchmark | Size | StripCal | Reference | Ratio | Target | Met |",
             "|---|---|---|---|---|---|---|"]
    for r in _rows(doc["results"]):
        lines.append("| " + " | ".join(str(c).replace("|", "/") for c in r) + " |")
    lines += ["", "Ratios: correction = copy time / correction time; adjustment = time linearly extrapolated "
              "from the smallest size / measured; planes = Open3D time / StripCal time; RSS = limit / peak; "
              "planes by density = recall / recall at 4 pts/m2; calibrate = laspy read time / calibrate's "
              "reading of the strips (thinning included; both in a new process, without laspy's import); "
              "the 6-strip flight = its target time / calibrate's whole time in a new process."]
    return "\n".join(lines) + "\n"


def write_results(doc, out_json):
    import json

    md_path = os.path.splitext(out_json)[0] + ".md"
    os.makedirs(os.path.dirname(os.path.abspath(out_json)), exist_ok=True)
    text = markdown(doc)
    with open(out_json, "w", encoding="utf-8") as fh:
        json.dump(doc, fh, indent=2, default=float)
    with open(md_path, "w", encoding="utf-8") as fh:
        fh.write(text)
    return md_path, text


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m bench.run", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="smaller sizes (about a minute)")
    p.add_argument("--out", default=None,
                   help="results JSON (the Markdown table goes beside it, .md); default bench/results.json, "
                        "bench/results-quick.json with --quick (the full run's table is the README's)")
    p.add_argument("--only", help=f"comma-separated subset of {','.join(BENCHMARKS)}")
    p.add_argument("--keep", metavar="DIR", help="keep the work files in DIR")
    p.add_argument("--block", metavar="STRIPS,POINTS",
                   help="with the memory benchmark, also calibrate a block of STRIPS parallel lines of POINTS "
                        "points each (the issue's size: 8,20000000; about 40 minutes to simulate on 2 cores)")
    p.add_argument("--no-install", action="store_true",
                   help="do not pip-install bench/requirements.txt nor apt-install the libraries open3d needs")
    args = p.parse_args(argv)
    only = [s.strip() for s in args.only.split(",")] if args.only else None
    unknown = set(only or ()) - set(BENCHMARKS)
    if unknown:
        p.error(f"unknown benchmark(s) {sorted(unknown)}; choose from {', '.join(BENCHMARKS)}")
    install = None if args.no_install else ensure_requirements()
    sizes = dict(SIZES["quick" if args.quick else "full"])
    if args.block:
        try:
            strips, points = (int(v) for v in args.block.split(","))
        except ValueError:
            p.error(f"--block {args.block!r}: give STRIPS,POINTS, e.g. 8,20000000")
        sizes["calibrate_block"] = (strips, points)
    t0 = time.perf_counter()
    date = now_iso()
    load0 = os.getloadavg()
    cpu0 = _cpu_seconds()
    if args.keep:
        os.makedirs(args.keep, exist_ok=True)
        results = run_all(sizes, args.keep, only)
    else:
        with tempfile.TemporaryDirectory(prefix="stripcal_bench_") as work:
            results = run_all(sizes, work, only)
    doc = {"meta": {"date": date, "command": "python -m bench.run" + ("".join(f" {a}" for a in (argv or sys.argv[1:]))),
                    "quick": bool(args.quick), "sizes": sizes, "duration_s": time.perf_counter() - t0,
                    "commit": git_commit(), "machine": machine(), "requirements_install": install,
                    "loadavg_start": load0, "loadavg_end": os.getloadavg(),
                    "other_cores": _other_cores(cpu0, time.perf_counter() - t0)},
           "results": results}
    if args.out is None:
        args.out = os.path.join(ROOT, "bench", "results-quick.json" if args.quick else "results.json")
    md_path, text = write_results(doc, args.out)
    print()
    print(text)
    print(f"written: {args.out}, {md_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
