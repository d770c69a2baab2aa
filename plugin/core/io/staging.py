"""Safe outputs: never write into inputs, never leave partial files.

Every command that writes stages its outputs in a hidden folder inside the output folder
(``DIR/.stripcal-partial-<pid>/``) and moves them into place only when the whole job
succeeded; on an error or a cancel the staging folder is removed, so DIR holds either the
complete new results or what it held before.

    with OutputStaging(out_dir, inputs=[...], overwrite=False) as st:
        write(st.path("calibration.json"))
        write(st.path("corrected/strip_01.las"))
    # here everything is in out_dir
"""

import errno
import os
import shutil
import tempfile

from ..errors import OutputError


def _real(p):
    return os.path.realpath(os.path.abspath(os.fspath(p)))


def _inside(path, folder):
    path, folder = _real(path), _real(folder)
    return path == folder or path.startswith(folder.rstrip(os.sep) + os.sep)


def check_output_folder(out_dir, inputs):
    """Refuse an output folder that is, contains, or lies inside a folder of an input file."""
    if not out_dir:
        raise OutputError("no output folder given (--out DIR)")
    for src in inputs:
        if not src:
            continue
        folder = os.path.dirname(_real(src))
        if _inside(src, out_dir):
            raise OutputError(f"output folder {out_dir} contains the input {src}: choose a folder outside the inputs")
        if _inside(out_dir, folder):
            raise OutputError(
                f"output folder {out_dir} is inside the input folder {folder} (of {os.path.basename(src)}): "
                "StripCal never writes into an input folder; choose a folder outside it")


def partial_path(out_path):
    """The temporary name an output is written under: ``.NAME.partial`` beside it."""
    d, b = os.path.split(os.path.abspath(os.fspath(out_path)))
    return os.path.join(d, f".{b}.partial")


class OutputStaging:
    """Stage a command's outputs and commit them atomically-per-file at the end."""

    def __init__(self, out_dir, inputs=(), overwrite=False):
        check_output_folder(out_dir, inputs)
        self.out_dir = _real(out_dir)
        self.overwrite = bool(overwrite)
        self.staging = os.path.join(self.out_dir, f".stripcal-partial-{os.getpid()}")
        self._committed = False
        self._created = False

    def __enter__(self):
        fix = "choose another folder or fix its permissions"
        self._created = not os.path.isdir(self.out_dir)
        try:
            os.makedirs(self.out_dir, exist_ok=True)
        except OSError as exc:
            self._created = False
            raise OutputError(f"cannot create the output folder {self.out_dir}: {exc.strerror}; {fix}") from exc
        if not os.access(self.out_dir, os.W_OK | os.X_OK):
            self.abort()
            raise OutputError(f"output folder {self.out_dir} is not writable: {fix}")
        shutil.rmtree(self.staging, ignore_errors=True)
        try:
            os.makedirs(self.staging)
        except OSError as exc:
            self.abort()
            raise OutputError(f"cannot write in the output folder {self.out_dir}: {exc.strerror}; {fix}") from exc
        return self

    def path(self, rel):
        """Staging path for an output named ``rel`` (relative to the output folder)."""
        p = os.path.join(self.staging, rel)
        os.makedirs(os.path.dirname(p), exist_ok=True)
        return p

    def final(self, rel):
        """Where ``rel`` will be after commit."""
        return os.path.join(self.out_dir, rel)

    def existing(self, rels):
        return [r for r in rels if os.path.exists(self.final(r))]

    def refuse_existing(self, rels):
        """OutputError now, before the work, when outputs named ``rels`` exist already and may
        not be overwritten (commit() checks every output again at the end)."""
        clash = self.existing(rels)
        if clash and not self.overwrite:
            raise OutputError(
                f"output folder {self.out_dir} already holds {', '.join(sorted(clash)[:3])}"
                f"{' and more' if len(clash) > 3 else ''}: use --overwrite (overwrite: true) or another folder")

    def commit(self):
        rels = []
        for root, _dirs, files in os.walk(self.staging):
            for f in files:
                rels.append(os.path.relpath(os.path.join(root, f), self.staging))
        self.refuse_existing(rels)
        for rel in sorted(rels):
            dst = self.final(rel)
            os.makedirs(os.path.dirname(dst), exist_ok=True)
            os.replace(os.path.join(self.staging, rel), dst)
        shutil.rmtree(self.staging, ignore_errors=True)
        self._committed = True

    def abort(self):
        shutil.rmtree(self.staging, ignore_errors=True)
        if self._created:  # leave no empty output folder we created (a user's own stays)
            try:
                os.rmdir(self.out_dir)
            except OSError:
                pass

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            try:
                self.commit()
            except OSError as err:
                self.abort()
                raise wrap_os_error(err, self.out_dir) from err
            except BaseException:
                self.abort()
                raise
            return False
        self.abort()
        if isinstance(exc, OSError):
            raise wrap_os_error(exc, self.out_dir) from exc
        return False


def wrap_os_error(exc, where):
    """An OSError while writing as an OutputError that says what happened."""
    if exc.errno == errno.ENOSPC:
        return OutputError(f"disk full while writing in {where}: nothing was kept; free space and run again")
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return OutputError(f"not allowed to write in {where}: {exc.strerror}")
    return OutputError(f"writing in {where} failed: {exc}; nothing partial was kept")


def atomic_write(path, write):
    """Write one file through ``write(binary_file)`` under a hidden temporary name beside it,
    then rename it into place; on any error the temporary file is removed. Returns path."""
    path = os.fspath(path)
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".part",
                               dir=os.path.dirname(os.path.abspath(path)))
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path
