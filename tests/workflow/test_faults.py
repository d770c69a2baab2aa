"""Fault injection on `calibrate` (issue 17): an error at each file move of the commit, a full
disk at each stage, SIGTERM and SIGKILL at chosen and at random moments of a subprocess. After
each, --out holds the complete previous result (a 4-strip run) or the complete new one (a
2-strip run), never a mix; the message says which; and a rerun succeeds.

The previous and the new result are made once by real runs; the in-process reruns reuse the
adjustment of those runs and write a stand-in for the PDF report (``quick``: the report's 8 pages
are most of the run's time, and test_robustness / tests/report cover them) except where the
fault is in the report; the subprocesses run everything for real.
"""

import copy
import errno
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
from types import SimpleNamespace

import pytest

from plugin import cli
from plugin.core.io import staging
from plugin.core.io.staging import MANIFEST, OutputStaging
from plugin.core.io.staging import atomic_write
from plugin.workflow import reporting
from plugin.workflow.commands import calibrate as calibrate_cmd
from tests.conftest import sha256
from tests.workflow.test_robustness import rewrite

REAL_REPORT = reporting.write
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
HIDDEN = (".stripcal-staging-", ".stripcal-partial-")


def visible(folder):
    """{relative path: sha256} of the result in folder (a dead run's hidden staging left out)."""
    out = {}
    for root, dirs, files in os.walk(folder):
        dirs[:] = [d for d in dirs if not d.startswith(HIDDEN)]
        for f in files:
            if not f.startswith(HIDDEN):
                p = os.path.join(root, f)
                out[os.path.relpath(p, folder)] = sha256(p)
    return out


def leftovers(folder):
    found = []
    for root, dirs, files in os.walk(folder):
        found += [n for n in dirs + files if n.startswith(HIDDEN) or ".partial-" in n]
    return found


#: files whose bytes a rerun reproduces (calibration.json has timings, report.pdf and
#: planes.gpkg dates)
REPRODUCIBLE = ("corrected" + os.sep, "qc" + os.sep)


def whole(folder, result):
    """True when folder holds exactly ``result`` (a template's visible files): the same names,
    the same bytes where a rerun reproduces them, and a manifest that lists them."""
    got = visible(folder)
    if sorted(got) != sorted(result):
        return False
    files = json.load(open(os.path.join(folder, MANIFEST)))["files"]
    if sorted(f.replace("/", os.sep) for f in files) != sorted(k for k in got if k != MANIFEST):
        return False
    return all(got[k] == result[k] for k in got if k.startswith(REPRODUCIBLE))


def which(folder, runs):
    """'previous' or 'new' (the one the folder wholly holds), else the listing (a mix)."""
    for name in ("previous", "new"):
        if whole(folder, runs.results[name]):
            return name
    return sorted(visible(folder))


@pytest.fixture(scope="module")
def runs(sim_small, tmp_path_factory):
    """A small flight (every third point), a previous result of its 4 strips and a new result
    of 2 of them (both by real calibrate runs), and each run's adjustment for the reruns."""
    d = tmp_path_factory.mktemp("faults")
    data = d / "data"
    data.mkdir()
    strips = [rewrite(s, data / os.path.basename(s), every=3) for s in sim_small.strips]
    shutil.copy(sim_small.trajectory, data / "trajectory.out")
    with open(sim_small.config, encoding="utf-8") as fh:
        cfg = json.load(fh)
    cfg.update(strips=[os.path.basename(s) for s in strips], trajectory="trajectory.out")
    del cfg["out"]
    (data / "config.json").write_text(json.dumps(cfg))
    argv = {"previous": ["calibrate", "--quiet", "--config", str(data / "config.json")],
            "new": ["calibrate", "--quiet", "--config", str(data / "config.json"), "--strips", *strips[:2]]}
    adjustments, results = {}, {}
    real = calibrate_cmd.calibrate_inputs

    def recording(cfg, inputs, progress, timings):
        cal = real(cfg, inputs, progress, timings)
        adjustments[tuple(s.name for s in inputs.strips)] = dict(cal, json=copy.deepcopy(cal["json"]))
        return cal

    calibrate_cmd.calibrate_inputs = recording
    real_report, reporting.write = reporting.write, quick_report
    try:
        started = time.time()
        for name in ("previous", "new"):
            out = d / name
            assert cli.main(argv[name] + ["--out", str(out)]) == 0
            results[name] = visible(out)
        seconds = (time.time() - started) / 2
    finally:
        calibrate_cmd.calibrate_inputs = real
        reporting.write = real_report
    assert sorted(results["previous"]) != sorted(results["new"])
    return SimpleNamespace(root=d, data=data, argv=argv, results=results, adjustments=adjustments,
                           seconds=seconds, templates={n: d / n for n in results})


def quick_report(path, *_args):
    """A stand-in for the PDF report, written the way every output is."""
    atomic_write(path, lambda fh: fh.write(b"%PDF-1.4 a stand-in for the report of the fault tests\n"))


@pytest.fixture
def quick(runs, monkeypatch):
    """calibrate reruns in-process reuse the recorded adjustment and write a stand-in report
    (the corrected strips, planes, QC rasters and calibration.json are written for real)."""
    def cached(cfg, inputs, progress, timings):
        cal = runs.adjustments[tuple(s.name for s in inputs.strips)]
        return dict(cal, json=copy.deepcopy(cal["json"]))

    monkeypatch.setattr(calibrate_cmd, "calibrate_inputs", cached)
    monkeypatch.setattr(reporting, "write", quick_report)


def previous_result(runs, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(runs.templates["previous"], out)
    return out


def rerun(runs, out, capsys, what="new"):
    code = cli.main(runs.argv[what] + ["--out", str(out), "--overwrite"])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    assert which(out, runs) == what and not leftovers(out)
    return cap.out


# --- the stale --overwrite case -------------------------------------------------------------------
def test_a_2_strip_run_after_a_4_strip_run_leaves_nothing_of_it(runs, tmp_path, capsys, quick):
    out = previous_result(runs, tmp_path)
    (out / "corrected" / "my_notes.txt").write_text("the user's")
    code = cli.main(runs.argv["new"] + ["--out", str(out), "--overwrite"])
    printed = capsys.readouterr().out
    assert code == 0
    got = visible(out)
    assert not [k for k in got if "strip_03" in k or "strip_04" in k], sorted(got)
    assert (out / "corrected" / "my_notes.txt").read_text() == "the user's"
    del got[os.path.join("corrected", "my_notes.txt")]
    assert sorted(got) == sorted(runs.results["new"])
    removed = len(runs.results["previous"]) - len(runs.results["new"])
    assert (f"note: replaced the previous StripCal results in {out}: {len(runs.results['new']) - 1} files "
            f"replaced, {removed} that this run does not write removed (corrected/strip_03.las") in printed


# --- an error at each file move -------------------------------------------------------------------
def test_an_error_at_each_file_move_of_the_commit(runs, tmp_path, monkeypatch):
    """The new result's real files committed over the previous one, with an I/O error at the
    first, second, ... last move (including the manifest, the commit point)."""
    new = runs.templates["new"]
    files = [k for k in runs.results["new"] if k != MANIFEST]
    n_moves = len(runs.results["previous"]) + len(files) + 1
    real = os.replace
    for fail_at in range(1, n_moves + 1):
        out = tmp_path / f"out{fail_at}"
        shutil.copytree(runs.templates["previous"], out)
        count = {"n": 0}

        def replace(src, dst, fail_at=fail_at, count=count):
            src, dst = os.fspath(src), os.fspath(dst)
            if (".stripcal-staging-" in src) != (".stripcal-staging-" in dst):
                count["n"] += 1
                if count["n"] == fail_at:
                    raise OSError(errno.EIO, "Input/output error", dst)
            return real(src, dst)

        monkeypatch.setattr(os, "replace", replace)
        with pytest.raises(Exception) as err:
            with OutputStaging(str(out), overwrite=True) as st:
                for rel in files:
                    shutil.copyfile(new / rel, st.path(rel))
        monkeypatch.setattr(os, "replace", real)
        assert which(out, runs) == "previous", (fail_at, which(out, runs))
        assert not leftovers(out)
        assert (f"failed at" in str(err.value) and "the folder holds its previous contents again and nothing of "
                "this run was kept" in str(err.value)), str(err.value)
        assert ".stripcal-staging" not in str(err.value)
    assert f"failed at {MANIFEST}" in str(err.value)                       # the last one: the commit point
    with OutputStaging(str(out), overwrite=True) as st:                      # and then it goes through
        for rel in files:
            shutil.copyfile(new / rel, st.path(rel))
    assert which(out, runs) == "new"


def test_an_error_moving_a_corrected_strip_at_the_command_line(runs, tmp_path, capsys, monkeypatch,
                                                              quick):
    out = previous_result(runs, tmp_path)
    real = os.replace

    def replace(src, dst):
        src, dst = os.fspath(src), os.fspath(dst)
        moved_in = ".stripcal-staging-" in src and os.sep + "new" + os.sep in src and ".stripcal-staging-" not in dst
        if moved_in and dst.endswith("strip_02.las"):
            raise OSError(errno.EIO, "Input/output error", dst)
        return real(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    code = cli.main(runs.argv["new"] + ["--out", str(out), "--overwrite"])
    err = capsys.readouterr().err
    assert code == 2
    assert (f"stripcal calibrate: error: moving the results into {out} failed at corrected/strip_02.las "
            "(Input/output error): the folder holds its previous contents again and nothing of this run was kept; "
            "fix the cause and run again") in err
    assert which(out, runs) == "previous" and not leftovers(out)     # as before it: a rerun is as above


# --- a full disk at each stage ----------------------------------------------------------------------
STAGES = {                      # the file being finished when the disk is full, in the order of the run
    "correction": os.path.join("corrected", ".strip_02.partial-"),
    "planes": ".planes.partial-",
    "qc rasters": os.path.join("qc", ".dz_after_strip_01__strip_02.partial-"),
    "report": ".report.partial-",
    "commit": ".journal.partial-",          # calibration.json's failure takes the same way
}


def test_a_full_disk_at_each_stage(runs, tmp_path, capsys, monkeypatch, quick):
    """ENOSPC when a file of each stage is flushed (where a full disk shows at the latest);
    after each the folder is exactly the previous result, so one rerun shows they all go on."""
    if not os.path.isdir("/proc/self/fd"):
        pytest.skip("needs /proc to tell which file is flushed")
    out = previous_result(runs, tmp_path)
    real = os.fsync
    for stage, name in STAGES.items():
        monkeypatch.setattr(reporting, "write", REAL_REPORT if stage == "report" else quick_report)
        hit = []

        def fsync(fd, name=name, hit=hit):
            path = os.readlink(f"/proc/self/fd/{fd}")
            if name in path:
                hit.append(path)
                raise OSError(errno.ENOSPC, "No space left on device")
            return real(fd)

        monkeypatch.setattr(os, "fsync", fsync)
        code = cli.main(runs.argv["new"] + ["--out", str(out), "--overwrite"])
        err = capsys.readouterr().err
        assert hit and code == 2, (stage, err)
        assert "disk full while writing in " + str(out) in err and "nothing was kept" in err, (stage, err)
        assert "free space and run again" in err and ".stripcal-staging" not in err and ".partial-" not in err
        assert which(out, runs) == "previous" and not leftovers(out), stage
    monkeypatch.setattr(os, "fsync", real)
    rerun(runs, out, capsys)


# --- SIGTERM and SIGKILL of a calibrate subprocess ------------------------------------------------
def start(runs, out, wrapper=None):
    argv = runs.argv["new"][:1] + runs.argv["new"][2:] + ["--out", str(out), "--overwrite"]   # not --quiet
    code = wrapper or "import sys; from plugin.cli import main; sys.exit(main(sys.argv[1:]))"
    env = dict(os.environ, PYTHONPATH=ROOT)
    proc = subprocess.Popen([sys.executable, "-c", code, *argv], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    lines = []
    seen = threading.Event()
    reader = threading.Thread(target=lambda: [lines.append(ln) or seen.set() for ln in proc.stderr], daemon=True)
    reader.start()
    return SimpleNamespace(proc=proc, lines=lines, seen=seen, reader=reader)


def stop(run, sig, trigger=None, delay=None):
    """Send sig when a progress line contains trigger, or after delay seconds."""
    deadline = time.time() + 300
    t0 = time.time()
    while run.proc.poll() is None and time.time() < deadline:
        if trigger is not None and any(trigger in ln for ln in list(run.lines)):
            break
        if delay is not None and time.time() - t0 >= delay:
            break
        run.seen.wait(0.01)
        run.seen.clear()
    if run.proc.poll() is None:
        run.proc.send_signal(sig)
    code = run.proc.wait(timeout=300)
    run.reader.join(timeout=10)
    return code, "".join(run.lines)


def after_the_signal(runs, out, capsys, code, err, sig):
    """The folder is whole, the message true; then a rerun finishes the job and says what it found."""
    state = which(out, runs)
    if state not in ("previous", "new"):       # killed inside the commit's few renames: the folder has no
        assert sig == signal.SIGKILL and not os.path.exists(os.path.join(out, MANIFEST)), state   # manifest,
        with OutputStaging(str(out), overwrite=True):       # and the next run in it rolls back (or forward)
            pass
        state = which(out, runs)
    assert state in ("previous", "new"), f"a mix after {sig.name}: {state}"
    if sig == signal.SIGTERM and code == 130:
        if state == "previous":
            assert "stripcal calibrate: interrupted (SIGTERM); nothing of this run was written" in err, err
        else:
            assert f"interrupted (SIGTERM); the results in {out} were complete before it stopped" in err, err
        assert not leftovers(out)          # cleaned up on the way out
    elif sig == signal.SIGKILL and code == -9:
        pass                               # nothing runs after SIGKILL: the next run cleans up
    else:
        assert code == 0 and state == "new", (code, err[-2000:])        # it finished before the signal
    dead = leftovers(out)
    printed = rerun(runs, out, capsys)
    if dead:
        assert "note: " in printed and ("earlier StripCal run (process" in printed), printed
    return state


def test_sigterm_is_handled_like_ctrl_c(runs, tmp_path):
    """SIGTERM while correcting: exit 130, a true message, the staging removed on the way out."""
    out = previous_result(runs, tmp_path)
    code, err = stop(start(runs, out), signal.SIGTERM, trigger="correcting strip_01")
    assert code == 130, err[-3000:]
    assert "stripcal calibrate: interrupted (SIGTERM); nothing of this run was written" in err
    assert which(out, runs) == "previous" and not leftovers(out)         # as before it: a rerun is as above


def test_the_leftover_of_kill_9_is_removed_by_the_next_run_which_says_so(runs, tmp_path, capsys,
                                                                         quick):
    out = previous_result(runs, tmp_path)
    code, err = stop(start(runs, out), signal.SIGKILL, trigger="adjustment round 1")
    assert code == -9, err[-3000:]
    assert which(out, runs) == "previous"
    (dead,) = [n for n in os.listdir(out) if n.startswith(".stripcal-staging-") and not n.endswith(".lock")]
    printed = rerun(runs, out, capsys)
    assert (f"note: removed the hidden unfinished outputs {dead} of an earlier StripCal run (process "
            f"{dead.split('-')[2]}) that was stopped before it finished") in printed


@pytest.mark.parametrize("seed", [3])
def test_a_signal_at_a_random_moment(runs, tmp_path, capsys, quick, seed):
    rng = random.Random(seed)
    sig = rng.choice([signal.SIGTERM, signal.SIGKILL])
    out = previous_result(runs, tmp_path)
    delay = rng.uniform(0.1, 1.0) * (runs.seconds + 1.0)        # within the run (start-up included)
    code, err = stop(start(runs, out), sig, delay=delay)
    after_the_signal(runs, out, capsys, code, err, sig)


KILL_IN_THE_COMMIT = """
import os, signal, sys
from plugin.cli import main
from plugin.core.io.staging import atomic_write
from plugin.workflow import reporting
reporting.write = lambda path, *a: atomic_write(path, lambda fh: fh.write(b"%PDF-1.4 stand-in"))
real, n = os.replace, [0]
def replace(src, dst):
    src, dst = os.fspath(src), os.fspath(dst)
    if ".stripcal-staging-" in src and ".stripcal-staging-" not in dst:
        n[0] += 1
        if n[0] == 3:                         # the third file moved into the folder
            os.kill(os.getpid(), signal.SIGKILL)
    return real(src, dst)
os.replace = replace
sys.exit(main(sys.argv[1:]))
"""


def test_sigkill_in_the_middle_of_the_commit(runs, tmp_path):
    """Killed with the previous result half moved aside and the new one half moved in: the next
    run takes the new files out again and puts the previous ones back before it starts."""
    out = previous_result(runs, tmp_path)
    code, err = stop(start(runs, out, wrapper=KILL_IN_THE_COMMIT), signal.SIGKILL, trigger="never")
    assert code == -9, err[-3000:]
    assert which(out, runs) != "previous" and leftovers(out)            # really in the middle
    with OutputStaging(str(out), overwrite=True) as st:
        assert which(out, runs) == "previous"                            # restored on entry
    (note,) = st.notes
    assert "was stopped while moving its results into" in note and "the previous results restored" in note
    assert not leftovers(out)                                            # as before it: a rerun is as above


def test_a_users_file_in_the_way_is_refused_before_the_adjustment(runs, tmp_path, capsys, monkeypatch):
    """--overwrite over a folder whose corrected/strip_01.las is the user's (not in the manifest):
    refused before any work, the file untouched."""
    out = tmp_path / "out"
    (out / "corrected").mkdir(parents=True)
    (out / "corrected" / "strip_01.las").write_bytes(b"the user's own")
    monkeypatch.setattr(calibrate_cmd, "calibrate_inputs", lambda *a: pytest.fail("the adjustment ran"))
    code = cli.main(runs.argv["new"] + ["--out", str(out), "--overwrite"])
    err = capsys.readouterr().err
    assert code == 2 and f"output folder {out} holds corrected/strip_01.las, which no StripCal run recorded" in err
    assert visible(out) == {os.path.join("corrected", "strip_01.las"): sha256(out / "corrected" / "strip_01.las")}
    assert (out / "corrected" / "strip_01.las").read_bytes() == b"the user's own" and not leftovers(out)
