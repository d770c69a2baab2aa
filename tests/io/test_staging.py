"""Output staging: inputs are never written; a result appears whole or not at all; --overwrite
replaces exactly the previous result's files (its manifest); a killed run is finished or rolled
back by the next one, which says so; messages name the user's paths."""

import errno
import json
import os
import shutil
import signal
import subprocess
import sys

import pytest

from plugin.core import atomic
from plugin.core.errors import OutputError
from plugin.core.io import staging
from plugin.core.io.staging import MANIFEST, OutputStaging, atomic_write, check_output_folder, partial_path

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _inputs(tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    f = d / "a.las"
    f.write_bytes(b"LASF" + b"\0" * 100)
    return d, f


def listing(folder):
    """{relative path: content} of every file under folder (hidden ones too)."""
    out = {}
    for root, dirs, files in os.walk(folder):
        dirs[:] = [d for d in dirs if not d.startswith(".stripcal-staging-")]     # a live run's own
        for f in files:
            if f.startswith(".stripcal-staging-"):
                continue
            p = os.path.join(root, f)
            out[os.path.relpath(p, folder)] = open(p, "rb").read()
    return out


def hidden_leftovers(folder):
    return [n for n in os.listdir(folder) if n.startswith((".stripcal-staging-", ".stripcal-partial-"))
            or ".partial-" in n]


def write_result(out, files, overwrite=False):
    """One staged 'run' writing {rel: text}; returns the staging (its notes)."""
    with OutputStaging(str(out), overwrite=overwrite) as st:
        for rel, text in files.items():
            with open(st.path(rel), "w") as fh:
                fh.write(text)
    return st


def manifest_files(out):
    return json.load(open(os.path.join(out, MANIFEST)))["files"]


FIRST = {"calibration.json": "cal 1", "report.pdf": "pdf 1", "corrected/strip_01.las": "s1 1",
         "corrected/strip_02.las": "s2 1", "corrected/strip_03.las": "s3 1", "qc/dz_03__04.tif": "qc 1"}
SECOND = {"calibration.json": "cal 2", "report.pdf": "pdf 2", "corrected/strip_01.las": "s1 2",
          "corrected/strip_02.las": "s2 2"}


def test_commit_moves_everything_and_records_a_manifest(tmp_path):
    _, f = _inputs(tmp_path)
    out = tmp_path / "out"
    with OutputStaging(str(out), inputs=[str(f)]) as st:
        open(st.path("calibration.json"), "w").write("{}")
        open(st.path("corrected/a.las"), "w").write("x")
        assert not (out / "calibration.json").exists()
    assert (out / "calibration.json").exists() and (out / "corrected" / "a.las").exists()
    assert manifest_files(out) == ["calibration.json", "corrected/a.las"]
    assert hidden_leftovers(out) == [] and st.notes == []


def test_error_leaves_no_partial_output(tmp_path):
    _, f = _inputs(tmp_path)
    out = tmp_path / "out"
    with pytest.raises(RuntimeError):
        with OutputStaging(str(out), inputs=[str(f)]) as st:
            open(st.path("report.pdf"), "w").write("half")
            raise RuntimeError("boom")
    assert not out.exists()


def test_disk_full_becomes_a_clear_error(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(OutputError, match="disk full"):
        with OutputStaging(str(out)) as st:
            open(st.path("x.tif"), "w").write("half")
            raise OSError(errno.ENOSPC, "No space left on device")
    assert not out.exists()


def test_errors_name_the_users_paths_never_the_staging(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(OutputError) as err:
        with OutputStaging(str(out)) as st:
            tif = st.path("qc/dz.tif")
            raise OSError(errno.EIO, "Input/output error", partial_path(tif))
    assert str(out / "qc" / "dz.tif") in str(err.value) and ".stripcal-staging" not in str(err.value)
    assert ".partial-" not in str(err.value)
    with pytest.raises(OutputError) as err:
        with OutputStaging(str(out)) as st:
            raise OutputError(f"{st.path('report.pdf')}: writing the PDF failed")
    assert str(err.value) == f"{out / 'report.pdf'}: writing the PDF failed"


@pytest.mark.parametrize("where", ["same", "inside", "contains"])
def test_output_folder_overlapping_inputs_is_refused(tmp_path, where):
    d, f = _inputs(tmp_path)
    out = {"same": d, "inside": d / "results", "contains": tmp_path}[where]
    with pytest.raises(OutputError, match="input"):
        check_output_folder(str(out), [str(f)])
    assert f.read_bytes() == b"LASF" + b"\0" * 100


def test_existing_results_need_overwrite(tmp_path):
    out = tmp_path / "out"
    write_result(out, {"report.pdf": "old"})
    with pytest.raises(OutputError, match="already holds report.pdf: use --overwrite"):
        write_result(out, {"report.pdf": "new"})
    assert (out / "report.pdf").read_text() == "old"
    write_result(out, {"report.pdf": "new"}, overwrite=True)
    assert (out / "report.pdf").read_text() == "new" and hidden_leftovers(out) == []


def test_overwrite_never_touches_the_users_own_files(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "report.pdf").write_text("the user's own")
    with pytest.raises(OutputError) as err:
        write_result(out, {"report.pdf": "new"}, overwrite=True)
    for words in (f"output folder {out} holds report.pdf, which no StripCal run recorded writing there",
                  f"the folder has no {MANIFEST}", "never your files", "move them away or choose another folder"):
        assert words in str(err.value)
    assert listing(out) == {"report.pdf": b"the user's own"}
    # refused before any work, too
    with OutputStaging(str(out), overwrite=True) as st:
        with pytest.raises(OutputError, match="no StripCal run recorded"):
            st.refuse_existing(["report.pdf"])


def test_overwrite_replaces_exactly_the_previous_result(tmp_path):
    """A 2-strip run after a 4-strip one: the previous run's strip_03 and its QC raster go, the
    user's notes.txt (also in corrected/) stays."""
    out = tmp_path / "out"
    write_result(out, FIRST)
    (out / "corrected" / "notes.txt").write_text("mine")
    (out / "mine.txt").write_text("mine too")
    st = write_result(out, SECOND, overwrite=True)
    expected = {k.replace("/", os.sep): v.encode() for k, v in SECOND.items()}
    expected.update({os.path.join("corrected", "notes.txt"): b"mine", "mine.txt": b"mine too"})
    got = listing(out)
    del got[MANIFEST]
    assert got == expected
    assert not (out / "qc").exists()                       # emptied by the removal
    assert manifest_files(out) == sorted(SECOND)
    (note,) = st.notes
    assert note.startswith(f"replaced the previous StripCal results in {out}: 4 files replaced, 2 that this run "
                           "does not write removed (corrected/strip_03.las, qc/dz_03__04.tif)")


def test_without_overwrite_new_files_join_the_previous_result(tmp_path):
    out = tmp_path / "out"
    write_result(out, {"calibration.json": "cal"})
    write_result(out, {"qc/dz.tif": "qc"})
    assert manifest_files(out) == ["calibration.json", "qc/dz.tif"]
    write_result(out, {"calibration.json": "cal 2"}, overwrite=True)
    assert sorted(listing(out)) == [MANIFEST, "calibration.json"]


def test_a_hostile_manifest_is_not_trusted(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    (out / "report.pdf").write_text("mine")
    (out / MANIFEST).write_text(json.dumps({"format": 1, "files": ["../victim.txt", "report.pdf"]}))
    with pytest.raises(OutputError, match="no StripCal run recorded"):
        write_result(out, {"report.pdf": "new"}, overwrite=True)
    st = write_result(out, {"calibration.json": "new"}, overwrite=True)
    assert victim.read_text() == "keep me" and (out / "report.pdf").read_text() == "mine"
    assert any("cannot be read" in n and "treated as yours" in n for n in st.notes)
    for k, garbage in enumerate((b"\xff\xfe{", b"[" * 100000, b'{"format": 1, "files": {"a": 1}}')):
        (out / MANIFEST).write_bytes(garbage)
        st = write_result(out, {f"new_{k}.json": "newer"}, overwrite=True)
        assert any("cannot be read" in n for n in st.notes)
        assert (out / "report.pdf").read_text() == "mine" and victim.read_text() == "keep me"
        assert (out / "calibration.json").read_text() == "new"


def _commit_moves(monkeypatch, st_holder, fail_at, undo_fails=False):
    """os.replace that fails at the fail_at-th move of a commit (a move between the staging and
    the output folder), and optionally at every move back."""
    real = os.replace
    calls = {"n": 0, "failed": False}

    def replace(src, dst):
        src, dst = os.fspath(src), os.fspath(dst)
        st = st_holder[0]
        moves = (st.root in src) != (st.root in dst)
        if moves:
            if calls["failed"] and undo_fails:
                raise OSError(errno.EIO, "Input/output error", dst)
            calls["n"] += 1
            if calls["n"] == fail_at:
                calls["failed"] = True
                raise OSError(errno.EIO, "Input/output error", dst)
        return real(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    return calls


#: FIRST -> SECOND with overwrite: moves 1-7 the previous files and manifest aside, 8-11 the new
#: files in, 12 the new manifest (the commit point)
MOVES = 12


@pytest.mark.parametrize("fail_at", range(1, MOVES + 1))
def test_an_error_at_any_move_of_the_commit_restores_the_previous_result(tmp_path, monkeypatch, fail_at):
    out = tmp_path / "out"
    write_result(out, FIRST)
    before = listing(out)
    holder = []
    calls = _commit_moves(monkeypatch, holder, fail_at)
    with pytest.raises(OutputError) as err:
        with OutputStaging(str(out), overwrite=True) as st:
            holder.append(st)
            for rel, text in SECOND.items():
                open(st.path(rel), "w").write(text)
    assert calls["failed"]
    assert listing(out) == before and hidden_leftovers(out) == []
    assert f"moving the results into {out} failed at" in str(err.value)
    assert "the folder holds its previous contents again and nothing of this run was kept" in str(err.value)
    assert ".stripcal-staging" not in str(err.value)


def test_a_failed_roll_back_is_finished_by_the_next_run(tmp_path, monkeypatch):
    out = tmp_path / "out"
    write_result(out, FIRST)
    before = listing(out)
    holder = []
    _commit_moves(monkeypatch, holder, fail_at=8, undo_fails=True)
    with pytest.raises(OutputError) as err:
        with OutputStaging(str(out), overwrite=True) as st:
            holder.append(st)
            for rel, text in SECOND.items():
                open(st.path(rel), "w").write(text)
    assert f"the next StripCal run in {out} restores them" in str(err.value)
    monkeypatch.undo()
    with OutputStaging(str(out), overwrite=True) as st:
        assert listing(out) == {k: v for k, v in before.items()}      # restored before this run's work
    assert any("stopped while moving its results" in n and "previous results restored (6 files)" in n
               for n in st.notes)
    assert hidden_leftovers(out) == []


KILLER = r"""
import os, sys
sys.path.insert(0, {root!r})
from plugin.core.io import staging
kill_at, out, overwrite = int(sys.argv[1]), sys.argv[2], sys.argv[3] == "1"
files = {files!r}
real, n = os.replace, [0]
def replace(src, dst):
    if (".stripcal-staging-" in os.fspath(src)) != (".stripcal-staging-" in os.fspath(dst)):
        n[0] += 1
        if n[0] == kill_at:
            os._exit(9)               # as SIGKILL: nothing of Python runs
    return real(src, dst)
os.replace = replace
real_rmtree = staging.shutil.rmtree
def rmtree(path, *a, **k):
    if kill_at == -1 and os.path.exists(os.path.join(out, staging.MANIFEST)) and ".stripcal-staging-" in path:
        os._exit(9)                   # killed just after the commit point, while cleaning up
    return real_rmtree(path, *a, **k)
staging.shutil.rmtree = rmtree
with staging.OutputStaging(out, overwrite=overwrite) as st:
    for rel, text in files.items():
        open(st.path(rel), "w").write(text)
    if kill_at == 0:
        os._exit(9)                   # killed while working
"""


@pytest.mark.parametrize("kill_at", [0, 1, 4, 7, 8, 10, 12, -1])
def test_a_run_killed_at_any_moment_of_its_commit_is_finished_or_rolled_back(tmp_path, kill_at):
    out = tmp_path / "out"
    write_result(out, FIRST)
    before = listing(out)
    script = KILLER.format(root=ROOT, files=SECOND)
    proc = subprocess.run([sys.executable, "-c", script, str(kill_at), str(out), "1"], capture_output=True)
    assert proc.returncode == 9, proc.stderr.decode()
    assert hidden_leftovers(out)                      # the dead run's staging and lock are there
    with OutputStaging(str(out), overwrite=True) as st:
        after = listing(out)
    new = {k.replace("/", os.sep): v.encode() for k, v in SECOND.items()}
    assert len(st.notes) == 1, st.notes
    (note,) = st.notes
    if kill_at == -1:       # after the commit point (the manifest moved): the new result, complete
        assert {k: v for k, v in after.items() if k != MANIFEST} == new
        assert "just after its results were complete" in note and "its results are kept" in note
    else:
        assert after == before
        assert ("stopped while moving its results" in note) if kill_at else ("stopped before it finished" in note)
    assert hidden_leftovers(out) == []


def test_a_live_run_in_the_same_folder_is_refused(tmp_path):
    out = tmp_path / "out"
    with OutputStaging(str(out)) as first:
        open(first.path("a.txt"), "w").write("a")
        with pytest.raises(OutputError, match=f"another StripCal run \\(process {os.getpid()}\\) is writing into "
                                              f"{out} now: wait for it to finish or choose another folder"):
            with OutputStaging(str(out)):
                pass
        assert os.path.isdir(first.staging)
    assert (out / "a.txt").read_text() == "a" and hidden_leftovers(out) == []


def test_leftovers_of_older_versions_are_removed_and_said(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    legacy = out / f".stripcal-partial-{int(dead.stdout)}"
    (legacy / "corrected").mkdir(parents=True)
    (legacy / "corrected" / "strip_01.las").write_text("half")
    st = write_result(out, {"a.txt": "a"})
    assert hidden_leftovers(out) == [] and sorted(os.listdir(out)) == [MANIFEST, "a.txt"]
    assert any(legacy.name in n and "stopped before it finished" in n for n in st.notes)


def test_sigterm_during_the_commit_waits_for_its_end(tmp_path, monkeypatch):
    out = tmp_path / "out"
    write_result(out, FIRST)
    real = os.replace
    sent = []

    def replace(src, dst):
        if ".stripcal-staging-" in os.fspath(dst) and ".stripcal-staging-" not in os.fspath(src) and not sent:
            sent.append(signal.SIGTERM)                               # at the first move aside
            os.kill(os.getpid(), signal.SIGTERM)
        return real(src, dst)

    def interrupt(signum, frame):
        raise KeyboardInterrupt("SIGTERM")

    old = signal.signal(signal.SIGTERM, interrupt)
    try:
        monkeypatch.setattr(os, "replace", replace)
        with pytest.raises(KeyboardInterrupt):
            write_result(out, SECOND, overwrite=True)
    finally:
        signal.signal(signal.SIGTERM, old)
    assert sent
    got = listing(out)
    assert {k: v for k, v in got.items() if k != MANIFEST} == {k.replace("/", os.sep): v.encode()
                                                               for k, v in SECOND.items()}
    assert hidden_leftovers(out) == [] and str(out) in staging.committed_folders()


def test_atomic_write_keeps_the_old_file_on_an_error(tmp_path):
    path = tmp_path / "setup.json"
    path.write_text("old")

    def half(fh):
        fh.write(b"half")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError):
        atomic_write(path, half)
    assert path.read_text() == "old" and os.listdir(tmp_path) == ["setup.json"]
    atomic.atomic_write_json(path, {"a": 1})
    assert json.loads(path.read_text()) == {"a": 1} and os.listdir(tmp_path) == ["setup.json"]
    assert os.path.basename(partial_path(tmp_path / "planes.gpkg")) == f".planes.partial-{os.getpid()}.gpkg"


def test_unwritable_output_folder(tmp_path):
    if os.geteuid() == 0:
        # root ignores permission bits: a path under a regular file cannot be created either way
        blocker = tmp_path / "file"
        blocker.write_text("x")
        with pytest.raises(OutputError, match="cannot create the output folder"):
            with OutputStaging(str(blocker / "out")):
                pass
    else:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        with pytest.raises(OutputError, match="not writable|cannot"):
            with OutputStaging(str(ro / "out")):
                pass


def test_a_staging_removed_under_the_run_is_an_error_not_an_empty_success(tmp_path):
    out = tmp_path / "out"
    write_result(out, {"a.txt": "a"})
    with pytest.raises(OutputError, match="was removed while StripCal was writing into it: nothing of this run"):
        with OutputStaging(str(out), overwrite=True) as st:
            open(st.path("a.txt"), "w").write("new")
            shutil.rmtree(st.root)
    assert (out / "a.txt").read_text() == "a" and hidden_leftovers(out) == []


def test_a_live_run_of_another_process_is_refused_and_its_staging_left_alone(tmp_path):
    out = tmp_path / "out"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; sys.path.insert(0, sys.argv[1]); "
         "from plugin.core.io.staging import OutputStaging\n"
         "with OutputStaging(sys.argv[2]) as st:\n"
         "    open(st.path('a.txt'), 'w').write('a'); print('ready', flush=True); sys.stdin.readline()",
         ROOT, str(out)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "ready"
        with pytest.raises(OutputError, match=f"another StripCal run \\(process {holder.pid}\\) is writing"):
            write_result(out, {"b.txt": "b"})
        assert len(hidden_leftovers(out)) == 2                     # its staging and lock, untouched
    finally:
        holder.communicate("go\n", timeout=30)
    assert holder.returncode == 0 and sorted(os.listdir(out)) == [MANIFEST, "a.txt"]
