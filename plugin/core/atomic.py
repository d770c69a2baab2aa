"""One temporary name and one atomic write for every file StripCal writes.

Each file is written under :func:`partial_path` beside its final name, flushed to the disk and
renamed into place (:func:`atomic_output`, :func:`atomic_write`): a reader sees the old file or
the complete new one, never half of it. A command's whole result is committed all at once by
``io.staging.OutputStaging``, which writes through these.
"""

import contextlib
import json
import os

def partial_path(out_path):
    """The temporary name every output is written under before it is renamed into place:
    ``.STEM.partial-PID.EXT`` beside it (hidden; the extension kept for GDAL's drivers)."""
    d, b = os.path.split(os.path.abspath(os.fspath(out_path)))
    stem, ext = os.path.splitext(b)
    if not stem:             # ".name": no extension
        stem, ext = b, ""
    return os.path.join(d, f".{stem}.partial-{os.getpid()}{ext}")


def finish_partial(tmp, path):
    """Flush the complete temporary file ``tmp`` to the disk and rename it to ``path``."""
    fsync_file(tmp)
    os.replace(tmp, path)
    fsync_folder(os.path.dirname(os.path.abspath(path)))
    return path


@contextlib.contextmanager
def atomic_output(path):
    """Yield the temporary path to write ``path`` under (any writer: GDAL, laspy, open());
    when the block ends without an error it is flushed and renamed into place, on any error
    (or cancel, or interrupt) it is removed, and ``path`` is as it was."""
    path = os.fspath(path)
    tmp = partial_path(path)
    remove_quietly(tmp)
    try:
        yield tmp
        finish_partial(tmp, path)
    except BaseException:
        remove_quietly(tmp)
        raise


def atomic_write(path, write):
    """Write one file through ``write(binary_file)`` with :func:`atomic_output`. Returns path."""
    path = os.fspath(path)
    with atomic_output(path) as tmp:
        with open(tmp, "wb") as fh:
            write(fh)
        os.chmod(tmp, 0o644)
    return path


def atomic_write_json(path, doc, **dump_options):
    """A JSON document (UTF-8) written with :func:`atomic_write`."""
    text = json.dumps(doc, **dump_options)
    return atomic_write(path, lambda fh: fh.write(text.encode("utf-8")))


def _fsync(path, flags, passed_over):
    """fsync ``path`` opened with ``flags``; the errors of the ``passed_over`` type are no failure."""
    try:
        fd = os.open(path, flags)
    except passed_over:
        return
    try:
        os.fsync(fd)
    except passed_over:
        pass
    finally:
        os.close(fd)


def fsync_file(path):
    """Flush a written file's data to the disk (opened for writing: Windows needs it)."""
    _fsync(path, os.O_RDWR, IsADirectoryError)


def fsync_folder(path):
    """Flush a folder's entries (renames into it) to the disk, where the system allows it."""
    if os.name == "nt":       # directories cannot be opened for fsync there
        return
    _fsync(path, os.O_RDONLY, OSError)


def remove_quietly(path):
    """Remove a file if it is there; a failure to remove is not an error of its own."""
    try:
        os.remove(path)
    except OSError:
        pass
