"""Output staging: nothing partial stays, inputs are never written, clashes are refused."""

import errno
import os

import pytest

from plugin.core.errors import OutputError
from plugin.core.io.staging import OutputStaging, check_output_folder


def _inputs(tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    f = d / "a.las"
    f.write_bytes(b"LASF" + b"\0" * 100)
    return d, f


def test_commit_moves_everything_and_removes_staging(tmp_path):
    _, f = _inputs(tmp_path)
    out = tmp_path / "out"
    with OutputStaging(str(out), inputs=[str(f)]) as st:
        open(st.path("calibration.json"), "w").write("{}")
        open(st.path("corrected/a.las"), "w").write("x")
        assert not (out / "calibration.json").exists()
    assert (out / "calibration.json").exists() and (out / "corrected" / "a.las").exists()
    assert [p for p in os.listdir(out) if p.startswith(".stripcal-partial")] == []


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


@pytest.mark.parametrize("where", ["same", "inside", "contains"])
def test_output_folder_overlapping_inputs_is_refused(tmp_path, where):
    d, f = _inputs(tmp_path)
    out = {"same": d, "inside": d / "results", "contains": tmp_path}[where]
    with pytest.raises(OutputError, match="input"):
        check_output_folder(str(out), [str(f)])
    assert f.read_bytes() == b"LASF" + b"\0" * 100


def test_existing_results_need_overwrite(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "report.pdf").write_text("old")
    with pytest.raises(OutputError, match="already holds report.pdf"):
        with OutputStaging(str(out)) as st:
            open(st.path("report.pdf"), "w").write("new")
    assert (out / "report.pdf").read_text() == "old"
    with OutputStaging(str(out), overwrite=True) as st:
        open(st.path("report.pdf"), "w").write("new")
    assert (out / "report.pdf").read_text() == "new"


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
