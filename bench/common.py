"""Shared benchmark helpers: machine description, timing, child processes, fits."""

import datetime
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULT_TAG = "BENCH_RESULT "


def _read(path):
    try:
        with open(path, encoding="utf-8") as fh:
            return fh.read()
    except OSError:
        return ""


def cpu_model():
    for line in _read("/proc/cpuinfo").splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def memory_gb():
    for line in _read("/proc/meminfo").splitlines():
        if line.startswith("MemTotal:"):
            return round(int(line.split()[1]) / 1024 ** 2, 1)
    return None


def blas_info():
    """numpy's BLAS: threadpoolctl's view when installed, else numpy's build config."""
    try:
        from threadpoolctl import threadpool_info

        return [{k: d.get(k) for k in ("internal_api", "version", "num_threads", "threading_layer")}
                for d in threadpool_info() if d.get("user_api") == "blas"]
    except ImportError:
        pass
    try:
        cfg = np.__config__
        for name in ("blas_opt_info", "openblas_info", "blas_ilp64_opt_info", "blas_mkl_info"):
            info = getattr(cfg, name, None)
            if info:
                return [{"internal_api": name, "libraries": info.get("libraries")}]
    except Exception:  # noqa: BLE001 - purely informative
        pass
    return []


def versions():
    out = {"python": platform.python_version(), "numpy": np.__version__}
    for name in ("scipy", "laspy", "lazrs", "open3d"):
        try:
            mod = __import__(name)
            out[name] = getattr(mod, "__version__", "yes")
        except ImportError:
            out[name] = None
    try:
        from osgeo import gdal

        out["gdal"] = gdal.__version__
    except ImportError:
        out["gdal"] = None
    return out


def git_commit():
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                             text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return f"{rev}{'+dirty' if dirty else ''}" if rev else None
    except (OSError, subprocess.SubprocessError):
        return None


def machine():
    return {"cores": os.cpu_count(), "cpu": cpu_model(), "memory_gb": memory_gb(),
            "platform": platform.platform(), "blas": blas_info(), "versions": versions()}


def now_iso():
    return datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0).isoformat()


def best_time(fn, repeats=1):
    """(best wall time in s, last return value) over ``repeats`` calls."""
    best, out = float("inf"), None
    for _ in range(max(int(repeats), 1)):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def proc_status_kb(field):
    """A /proc/self/status field in kB (VmHWM: peak RSS, VmRSS: current RSS)."""
    for line in _read("/proc/self/status").splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return None


def report_child(result):
    """Called in a child: print the result line the parent parses."""
    sys.stdout.write(RESULT_TAG + json.dumps(result) + "\n")
    sys.stdout.flush()


def run_child(args, timeout=3600):
    """Run ``python -m bench.child ARGS`` in a fresh interpreter; its result dict plus
    ``wall_s``. A fresh process (not a fork) so its peak RSS is its own."""
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "bench.child"] + [str(a) for a in args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - t
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(RESULT_TAG)]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-15:]
        raise RuntimeError(f"child {' '.join(map(str, args[:2]))} failed (exit {proc.returncode}):\n"
                           + "\n".join(tail))
    out = json.loads(lines[-1][len(RESULT_TAG):])
    out["wall_s"] = wall
    return out


def error_summary(exc):
    """One line for a failure: the last line naming an error, else the last line."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()] or [type(exc).__name__]
    named = [ln for ln in lines if "error" in ln.lower()]
    return (named or lines)[-1]


def fit_exponent(n, t):
    """Exponent b of t = a n^b by least squares in log-log (None with fewer than 2 sizes)."""
    n, t = np.asarray(n, float), np.asarray(t, float)
    ok = (n > 0) & (t > 0)
    if ok.sum() < 2:
        return None
    return float(np.polyfit(np.log(n[ok]), np.log(t[ok]), 1)[0])
