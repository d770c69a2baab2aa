"""apply over several files: local processes and a Dask cluster write the bytes of a run in
one process; a Dask worker killed mid-run is survived (its task runs again)."""

import json
import os
import signal
import threading

import numpy as np
import pytest
from plugin.core.io.trajectory import write_sbet
from plugin.core.progress import Progress
from plugin.workflow import pipeline
from plugin.workflow.calibration_file import sensor_json
from tests.conftest import sha256
from tests.correction.conftest import APRIORI, TRUE, Line, georef, make_las, observe, sbet_like

N_FILES = 6


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    """Six LAS strips of one rough flight (as a real SBET), its SBET and a calibration.json."""
    d = tmp_path_factory.mktemp("parallel_apply")
    rng = np.random.default_rng(50)
    line = Line(np.radians(30.0), 300000.0, 300000.0 + 6 * 4.0)
    traj = sbet_like(line, seed=5)
    write_sbet(d / "trajectory.out", traj)
    strips = []
    for k in range(N_FILES):
        t = np.sort(rng.uniform(line.t0 + 4.0 * k, line.t0 + 4.0 * (k + 1), 30000))
        rho, theta, st = observe(traj, t, rng)
        path = d / f"strip_{k}.las"
        make_las(path, georef(st, rho, theta, APRIORI), t, rng)
        strips.append(str(path))
    cal = d / "calibration.json"
    cal.write_text(json.dumps({"sensor_apriori": sensor_json(APRIORI), "sensor_estimated": sensor_json(TRUE)}))
    return {"strips": strips, "trajectory": str(d / "trajectory.out"), "calibration": str(cal), "dir": d}


def apply(project, out, progress=None, **output):
    cfg = {"command": "apply", "strips": project["strips"], "trajectory": project["trajectory"],
           "calibration": project["calibration"], "out": str(out), "gps_week": 2250, "output": output}
    return pipeline.run(cfg, progress)


def digests(result):
    return [sha256(p) for p in result["outputs"]["corrected"]]


@pytest.fixture(scope="module")
def local(project, tmp_path_factory):
    return digests(apply(project, tmp_path_factory.mktemp("one") / "out", workers=1))


@pytest.mark.parametrize("workers, files, processes, threads", [(1, 6, 1, 1), (2, 6, 2, 1), (4, 2, 2, 2),
                                                                (2, 1, 1, 2)])
def test_workers_is_the_number_of_cores_apply_uses(project, tmp_path, monkeypatch, workers, files, processes,
                                                   threads):
    """--workers N: N processes at most one per file, the rest of the N cores as each file's threads
    (--workers 1 leaves the other cores free)."""
    from plugin.core import parallel

    seen = {}

    def run(func, jobs, plan, progress=None, names=None, preload=()):
        seen["processes"], seen["threads"] = plan.workers, {job.threads for job in jobs}
        raise parallel.ParallelError("stopped here")

    monkeypatch.setattr(parallel, "run", run)
    with pytest.raises(Exception, match="stopped here"):
        apply(dict(project, strips=project["strips"][:files]), tmp_path / "out", workers=workers)
    assert seen == {"processes": processes, "threads": {threads}}


def test_local_processes_write_the_same_bytes(project, local, tmp_path):
    res = apply(project, tmp_path / "out", workers=2)
    assert digests(res) == local
    assert all(f["kernel"] in ("numpy", "numba") and f["n_changed"] == f["n_points"] for f in res["files"])


def test_a_dask_cluster_writes_the_same_bytes_and_survives_a_killed_worker(project, local, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None, silence_logs=40) as cluster:
        address = cluster.scheduler_address
        assert digests(apply(project, tmp_path / "a", scheduler=address)) == local

        with distributed.Client(address) as client:
            pids = client.run(os.getpid)
            killed = {}

            class KillABusyWorker(Progress):
                """At the first finished file, kill a worker that is correcting another one."""

                def update(self, fraction, message=""):
                    if "done on the cluster" in message and not killed:
                        busy = [w for w, keys in client.processing().items() if keys and w in pids]
                        if busy:
                            killed["worker"], killed["tasks"] = busy[0], client.processing()[busy[0]]
                            os.kill(pids[busy[0]], signal.SIGKILL)

            timer = threading.Timer(120.0, lambda: None)
            timer.start()
            try:
                res = apply(project, tmp_path / "b", progress=KillABusyWorker(), scheduler=address)
            finally:
                timer.cancel()
        assert killed, "no worker was busy when the first file was done"
        assert digests(res) == local     # the killed worker's file was corrected again, elsewhere


def test_an_unreachable_scheduler_is_a_clear_error(project, tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    from plugin.core import parallel
    from plugin.core.parallel import ParallelError

    monkeypatch.setattr(parallel, "CONNECT_TIMEOUT_S", 1)
    with pytest.raises(ParallelError, match="cannot reach the Dask scheduler.*dask scheduler"):
        apply(project, tmp_path / "out", scheduler="tcp://127.0.0.1:9")
    assert not (tmp_path / "out").exists()


def test_apply_reads_the_points_once_in_any_order(project, tmp_path, monkeypatch):
    """apply streams each file once (no scan of its times first): a strip whose points are out of
    time order, its extreme times in the middle of the file, is corrected whole, as the same
    points in time order are."""
    import laspy
    from plugin.core.io import las as lasio

    src = laspy.read(project["strips"][2])
    order = np.random.default_rng(3).permutation(len(src.points))
    t = np.asarray(src.gps_time)[order]
    order = np.concatenate([order[t > t.min() + 0.5], order[t <= t.min() + 0.5]])     # earliest last
    order = np.concatenate([order[:100], order[100:][::-1]])
    shuffled = laspy.LasData(src.header, src.points[order])
    (tmp_path / "in").mkdir()
    path = str(tmp_path / "in" / "shuffled.las")
    shuffled.write(path)
    monkeypatch.setattr(lasio, "read_time_ranges", lambda *a, **k: pytest.fail("apply scanned the file's times"))
    res = apply(dict(project, strips=[path, project["strips"][2]]), tmp_path / "out", workers=1)
    assert [f["n_changed"] for f in res["files"]] == [len(order)] * 2
    a, b = (laspy.read(p) for p in res["outputs"]["corrected"])
    assert np.array_equal(np.asarray(a.X), np.asarray(b.X)[order])
    assert np.array_equal(np.asarray(a.Z), np.asarray(b.Z)[order])


_IMPORTS_SCRIPT = """
import os, sys
sys.path.insert(0, sys.argv[1])
def report():
    print("imported:", " ".join(sorted(m for m in sys.modules if m.split(".")[0] in ("scipy", "matplotlib", "numba")
                          or ".core.sim" in m or ".core.adjustment" in m or ".core.planes" in m
                          or ".core.report" in m or ".core.qc" in m)))
from plugin import cli
code = cli.main(sys.argv[2:])
report()
sys.exit(code)
"""


def test_apply_imports_nothing_it_does_not_need(project, tmp_path):
    """A new process applying a calibration imports no scipy, matplotlib or numba, nor the
    simulator, the adjustment, the plane search, the QC or the report (their import time is
    not the correction's)."""
    import subprocess
    import sys
    from pathlib import Path

    root = str(Path(__file__).resolve().parents[2])
    args = ["apply", "--quiet", "--calibration", project["calibration"], "--strips", project["strips"][0],
            "--trajectory", project["trajectory"], "--gps-week", "2250", "--out", str(tmp_path / "out")]
    run = subprocess.run([sys.executable, "-c", _IMPORTS_SCRIPT, root, *args], capture_output=True, text=True,
                         timeout=300, check=False)
    assert run.returncode == 0, run.stderr
    assert [line for line in run.stdout.splitlines() if line.startswith("imported:")] == ["imported: "]
    assert (tmp_path / "out" / "corrected" / "strip_0.las").exists()
