"""Safe outputs: never write into inputs; a command's results appear all at once or not at all.

    with OutputStaging(out_dir, inputs=[...], overwrite=False) as st:
        st.refuse_existing(["calibration.json"])          # before the work
        write(st.path("calibration.json"))
        write(st.path("corrected/strip_01.las"))
    # here the whole result is in out_dir, and out_dir/.stripcal-manifest.json lists it

Files are written through ``core.atomic`` (one temporary name, one atomic write; re-exported
here). The commit protocol (staging folder, lock, journal, manifest, roll-back, recovery after a
kill) is described in docs/ARCHITECTURE.md.
"""

import contextlib
import datetime
import errno
import json
import os
import re
import shutil
import signal
import threading
import uuid

from ..atomic import atomic_output, atomic_write, atomic_write_json, finish_partial, partial_path  # noqa: F401
from ..atomic import fsync_file, fsync_folder, remove_quietly
from ..errors import OutputError, StripCalError

MANIFEST = ".stripcal-manifest.json"
MANIFEST_FORMAT = 1
MANIFEST_MAX_BYTES = 64 << 20       # a million files; a larger one is not StripCal's
STAGING_PREFIX = ".stripcal-staging-"
LEGACY_STAGING_PREFIX = ".stripcal-partial-"     # StripCal before the manifest: no lock, no journal
RESERVED = (MANIFEST, STAGING_PREFIX, LEGACY_STAGING_PREFIX)
_PARTIAL = re.compile(r"\.([^/\\]+?)\.partial-\d+((?:\.[^./\\]+)?)(?![^/\\\s'\"])")
_COMMITTED = []     # output folders whose results this process committed (the CLI's interrupt message)


def wrap_os_error(exc, where):
    """An OSError while writing as an OutputError that says what happened."""
    if exc.errno == errno.ENOSPC:
        return OutputError(f"disk full while writing in {where}: nothing was kept; free space and run again")
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return OutputError(f"not allowed to write in {where}: {exc.strerror}")
    return OutputError(f"writing in {where} failed: {exc}; nothing partial was kept")


# --- the output folder --------------------------------------------------------------------------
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


def committed_folders():
    """The output folders whose results this process has committed, oldest first."""
    return list(_COMMITTED)


def read_manifest(out_dir):
    """(files, problem): the relative paths (with '/') the last StripCal run in out_dir recorded
    writing, and None; or ([], why) when there is no manifest or it cannot be trusted."""
    path = os.path.join(out_dir, MANIFEST)
    if not os.path.lexists(path):
        return [], None
    try:
        if os.path.getsize(path) > MANIFEST_MAX_BYTES:
            raise ValueError(f"{os.path.getsize(path)} bytes, more than a manifest's {MANIFEST_MAX_BYTES}")
        with open(path, encoding="utf-8") as fh:
            doc = json.load(fh)
        files = doc["files"]
        if not isinstance(files, list) or doc.get("format") != MANIFEST_FORMAT:
            raise ValueError(f"format {doc.get('format')!r}, expected {MANIFEST_FORMAT}")
        bad = [f for f in files if not _safe_rel(f) or not _inside(os.path.join(out_dir, f), out_dir)]
        if bad:
            raise ValueError(f"it names {str(bad[0])[:80]!r}, outside the folder")
        return sorted(set(files)), None
    except (OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError) as exc:
        return [], f"{path} cannot be read ({str(exc)[:200]})"


def _safe_rel(rel):
    if not isinstance(rel, str) or not rel or "\\" in rel or "\0" in rel or rel.startswith("/"):
        return False
    parts = rel.split("/")
    return (all(p not in ("", ".", "..") for p in parts) and os.path.normpath(rel) == os.path.join(*parts)
            and not any(parts[0].startswith(r) for r in RESERVED) and not os.path.isabs(rel))


def _rel_list(names, limit=4):
    names = sorted(names)
    more = f" and {len(names) - limit} more" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


# --- the staging's lock: held while the run lives, released by the OS when it dies ----------------
def _try_lock(fd):
    """True when the exclusive lock on fd was taken, False when another process holds it."""
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        if os.name == "nt":
            import msvcrt

            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
        else:
            import fcntl

            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False
    except OSError as exc:
        if exc.errno in (errno.EACCES, errno.EAGAIN, errno.EDEADLK):
            return False
        raise


def _pid_alive(pid):
    if pid == os.getpid():
        return True
    if os.name == "nt":
        import ctypes

        kernel32 = ctypes.windll.kernel32
        handle = kernel32.OpenProcess(0x1000, False, pid)   # PROCESS_QUERY_LIMITED_INFORMATION
        if not handle:
            return ctypes.GetLastError() == 5               # access denied: it exists
        code = ctypes.c_ulong()
        kernel32.GetExitCodeProcess(handle, ctypes.byref(code))
        kernel32.CloseHandle(handle)
        return code.value == 259                            # STILL_ACTIVE
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _pid_of(name):
    m = re.match(r"\.stripcal-(?:staging|partial)-(\d+)", name)
    return int(m.group(1)) if m else None


def _run_of(name):
    m = re.match(r"\.stripcal-staging-\d+-([0-9a-f]+)$", name)
    return m.group(1) if m else None


@contextlib.contextmanager
def _signals_deferred():
    """SIGINT, SIGTERM and SIGHUP held back (in the main thread) while files are moved; one that
    arrived is delivered when the block ends (so a commit or roll-back is never cut in half)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    saved = {}
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is None:
            continue
        old = signal.getsignal(sig)
        if old is None or old == signal.SIG_IGN:    # installed outside Python, or ignored: leave it
            continue
        try:
            signal.signal(sig, lambda signum, _frame: caught.append(signum))
        except (ValueError, OSError):
            continue
        saved[sig] = old
    try:
        yield
    finally:
        for sig, old in saved.items():
            signal.signal(sig, old)
        if caught:
            signal.raise_signal(caught[0])


# --- the commit protocol ----------------------------------------------------------------------
class OutputStaging:
    """Stage a command's outputs in a hidden folder of the output folder and commit them all at
    once: the previous result (the files of its manifest) is moved aside, the new files moved in,
    the new manifest moved in last (the commit point); any failure before that moves everything
    back. A later run finishes or rolls back what a killed one left (it says so in ``notes``)."""

    def __init__(self, out_dir, inputs=(), overwrite=False):
        check_output_folder(out_dir, inputs)
        self.out_dir = _real(out_dir)
        self.overwrite = bool(overwrite)
        self.run_id = uuid.uuid4().hex
        self.name = f"{STAGING_PREFIX}{os.getpid()}-{self.run_id}"
        self.root = os.path.join(self.out_dir, self.name)
        self.staging = os.path.join(self.root, "new")       # the new result's tree
        self.notes = []          # what happened to the folder, in words for the operator
        self.previous = []       # the files of the previous result (its manifest)
        self._lock_fd = None
        self._created = False
        self._committed = False
        self._keep_root = False  # a failed roll-back: the next run restores from the journal

    # -- set-up --------------------------------------------------------------------------------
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
        try:
            self._lock()
            self._recover_others()
            os.makedirs(self.staging)
        except OSError as exc:
            self.abort()
            raise OutputError(f"cannot write in the output folder {self.out_dir}: {exc.strerror}; {fix}") from exc
        except BaseException:
            self.abort()
            raise
        self.previous, problem = read_manifest(self.out_dir)
        if problem:
            self.notes.append(f"{problem}: the files in {self.out_dir} are treated as yours and left untouched")
        return self

    def _lock(self):
        """Create and lock this run's lock file (before its staging folder exists)."""
        path = self.root + ".lock"
        for _attempt in range(3):
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o644)
            try:
                os.write(fd, f"{os.getpid()}\n".encode())
                locked = _try_lock(fd)
            except OSError as exc:
                if exc.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS):
                    os.close(fd)
                    raise
                locked = True           # a file system without locks: liveness by the process id
            try:
                mine = locked and os.stat(path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:   # another run took it for a dead one's in the instant before the lock
                mine = False
            if mine:
                self._lock_fd = fd
                return
            os.close(fd)
        raise OutputError(f"{self.out_dir}: cannot lock the staging folder {self.name}; run again")

    def _recover_others(self):
        """Refuse when another live run writes here; clean up after dead ones."""
        try:
            names = os.listdir(self.out_dir)
        except OSError:
            return
        bases = sorted({n[:-5] if n.endswith(".lock") else n for n in names
                        if n.startswith(STAGING_PREFIX) or n.startswith(LEGACY_STAGING_PREFIX)} - {self.name})
        for base in bases:
            root = os.path.join(self.out_dir, base)
            pid = _pid_of(base)
            if base.startswith(LEGACY_STAGING_PREFIX):
                if os.path.isdir(root) and not (pid and _pid_alive(pid)):
                    shutil.rmtree(root, ignore_errors=True)
                    self.notes.append(f"removed the hidden unfinished outputs {base} of an earlier StripCal run "
                                      f"(process {pid}) that was stopped before it finished")
                continue
            lock = root + ".lock"
            fd = None
            try:
                alive = False         # a staging without its lock file: its run died while cleaning up
                if os.path.exists(lock):
                    try:
                        fd = os.open(lock, os.O_RDWR)
                    except FileNotFoundError:
                        continue          # its run just finished
                    try:
                        alive = not _try_lock(fd)
                    except OSError:       # a file system without locks: by the process id
                        alive = bool(pid and _pid_alive(pid))
                if alive:
                    raise OutputError(
                        f"another StripCal run (process {pid}) is writing into {self.out_dir} now: wait for it "
                        "to finish or choose another folder")
                if os.path.isdir(root):
                    self.notes.append(_recover(self.out_dir, base))
                remove_quietly(lock)
            finally:
                if fd is not None:
                    os.close(fd)

    # -- while the command works -----------------------------------------------------------------
    def path(self, rel):
        """Staging path for an output named ``rel`` (relative to the output folder)."""
        norm = os.path.normpath(rel)
        if os.path.isabs(norm) or norm.split(os.sep)[0] in ("..", ".") or not _safe_rel(norm.replace(os.sep, "/")):
            raise ValueError(f"output name {rel!r} is not a plain relative path")
        p = os.path.join(self.staging, norm)
        os.makedirs(os.path.dirname(p), exist_ok=True)
        return p

    def final(self, rel):
        """Where ``rel`` will be after commit."""
        return os.path.join(self.out_dir, rel)

    def existing(self, rels):
        return [r for r in rels if os.path.lexists(self.final(r))]

    def refuse_existing(self, rels):
        """OutputError now, before the work, when outputs named ``rels`` exist already and may
        not be replaced: without overwrite any of them; with overwrite those that no StripCal
        run recorded writing (commit() checks every output again at the end)."""
        clash = [r.replace(os.sep, "/") for r in self.existing(rels)]
        if not clash:
            return
        if not self.overwrite:
            raise OutputError(
                f"output folder {self.out_dir} already holds {_rel_list(clash, 3)}: use --overwrite "
                "(overwrite: true) or another folder")
        foreign = [r for r in clash if r not in self.previous or os.path.isdir(self.final(r))]
        if foreign:
            why = (f"its {MANIFEST} does not list them" if os.path.lexists(self.final(MANIFEST)) else
                   f"the folder has no {MANIFEST}: your own files, or results of an older StripCal")
            raise OutputError(
                f"output folder {self.out_dir} holds {_rel_list(foreign, 3)}, which no StripCal run recorded "
                f"writing there ({why}): --overwrite replaces only StripCal's own results, never your files; "
                "move them away or choose another folder")

    # -- the end ---------------------------------------------------------------------------------
    def _new_files(self):
        rels = []
        for root, _dirs, files in os.walk(self.staging):
            for f in files:
                rels.append(os.path.relpath(os.path.join(root, f), self.staging).replace(os.sep, "/"))
        return sorted(rels)

    def commit(self):
        if not os.path.isdir(self.staging):
            raise OutputError(f"the hidden staging folder {self.name} in {self.out_dir} was removed while StripCal "
                              "was writing into it: nothing of this run was kept; run again")
        new = self._new_files()
        if not new:                 # nothing written: the folder stays as it is
            self._committed = True
            self._cleanup()
            return
        self.previous, _ = read_manifest(self.out_dir)
        self.refuse_existing(new)
        present = [p for p in self.previous if os.path.lexists(self.final(p)) and not os.path.isdir(self.final(p))]
        aside = present if self.overwrite else []
        kept = [] if self.overwrite else present
        if os.path.lexists(os.path.join(self.out_dir, MANIFEST)):
            aside = aside + [MANIFEST]
        creates = [d for d in sorted({d for r in new for d in _parents(r)}) if not os.path.isdir(self.final(d))]
        manifest = {"format": MANIFEST_FORMAT, "run": self.run_id, "pid": os.getpid(),
                    "written": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                    "files": sorted(set(new) | set(kept))}
        for rel in new:
            fsync_file(os.path.join(self.staging, rel))
        atomic_write_json(os.path.join(self.root, "manifest.json"), manifest, indent=1)
        atomic_write_json(os.path.join(self.root, "journal.json"),
                          {"format": MANIFEST_FORMAT, "run": self.run_id, "new": new, "aside": aside,
                           "creates": creates}, indent=1)
        with _signals_deferred():
            try:
                _move_in(self.out_dir, self.root, new, aside, creates)
            except _MoveFailed as failed:
                self._keep_root = failed.kept_staging     # the previous results are in there
                raise
            self._committed = True
            _COMMITTED.append(self.out_dir)
            self._cleanup()
            for rel in aside:
                if rel not in new:
                    _remove_empty_parents(self.out_dir, rel)
            fsync_folder(self.out_dir)
        replaced = [r for r in aside if r in new]
        removed = [r for r in aside if r not in new and r != MANIFEST]
        if replaced or removed:
            text = f"replaced the previous StripCal results in {self.out_dir}: {len(replaced)} files replaced"
            if removed:
                text += f", {len(removed)} that this run does not write removed ({_rel_list(removed)})"
            self.notes.append(text)

    def abort(self):
        """Remove the staging (nothing of this run reaches the folder); a folder this run created
        is removed again, a user's own stays."""
        with _signals_deferred():
            if not self._keep_root:
                shutil.rmtree(self.root, ignore_errors=True)
            self._cleanup()
            if self._created:
                try:
                    os.rmdir(self.out_dir)
                except OSError:
                    pass

    def _cleanup(self):
        if not self._keep_root:
            shutil.rmtree(self.root, ignore_errors=True)
        if self._lock_fd is not None:
            os.close(self._lock_fd)       # first: an open file cannot be removed on Windows
            self._lock_fd = None
            if not (self._keep_root or os.path.isdir(self.root)):
                remove_quietly(self.root + ".lock")

    def user_paths(self, text):
        """text with staging paths turned into the paths the user will see."""
        text = text.replace(self.staging + os.sep, self.out_dir + os.sep).replace(self.staging, self.out_dir)
        text = text.replace(self.root + os.sep, self.out_dir + os.sep).replace(self.root, self.out_dir)
        return _PARTIAL.sub(r"\1\2", text)

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            try:
                self.commit()
            except _MoveFailed as failed:
                self.abort()
                raise OutputError(self.user_paths(str(failed))) from failed.__cause__
            except OSError as err:
                self.abort()
                raise OutputError(self.user_paths(str(wrap_os_error(err, self.out_dir)))) from err
            except BaseException:
                self.abort()
                raise
            return False
        self.abort()
        if isinstance(exc, OSError):
            raise OutputError(self.user_paths(str(wrap_os_error(exc, self.out_dir)))) from exc
        if isinstance(exc, StripCalError) and exc.args and isinstance(exc.args[0], str):
            exc.args = (self.user_paths(exc.args[0]),) + exc.args[1:]
        return False


class _MoveFailed(Exception):
    """A file move of the commit failed; the message says what the folder holds now."""

    def __init__(self, message, kept_staging):
        super().__init__(message)
        self.kept_staging = kept_staging


def _parents(rel):
    parts = rel.split("/")[:-1]
    return ["/".join(parts[:k]) for k in range(1, len(parts) + 1)]


def _local(rel):
    return rel.replace("/", os.sep)


def _move_in(out_dir, root, new, aside, creates):
    """The commit's file moves; on a failure every move done is undone (in reverse)."""
    done = []      # (src, dst) renames done
    made = []      # folders made in out_dir
    step = "?"
    try:
        for rel in aside:
            step = rel
            dst = os.path.join(root, "old", _local(rel))
            os.makedirs(os.path.dirname(dst), exist_ok=True)
            os.replace(os.path.join(out_dir, _local(rel)), dst)
            done.append((os.path.join(out_dir, _local(rel)), dst))
        for d in creates:
            step = d + "/"
            os.mkdir(os.path.join(out_dir, _local(d)))
            made.append(os.path.join(out_dir, _local(d)))
        for rel in new:
            step = rel
            src, dst = os.path.join(root, "new", _local(rel)), os.path.join(out_dir, _local(rel))
            os.replace(src, dst)
            done.append((src, dst))
        step = MANIFEST
        os.replace(os.path.join(root, "manifest.json"), os.path.join(out_dir, MANIFEST))   # the commit point
    except BaseException as exc:
        what = exc.strerror if isinstance(exc, OSError) and exc.strerror else type(exc).__name__
        try:
            for src, dst in reversed(done):
                os.replace(dst, src)
            for d in reversed(made):
                os.rmdir(d)
        except OSError as undo:
            raise _MoveFailed(
                f"moving the results into {out_dir} failed at {step} ({what}), and so did moving the "
                f"previous results back ({undo.strerror or undo}): the next StripCal run in {out_dir} restores "
                "them (they are kept in a hidden folder there); fix the disk or the permissions and run again",
                kept_staging=True) from exc
        raise _MoveFailed(
            f"moving the results into {out_dir} failed at {step} ({what}): the folder holds its previous "
            "contents again and nothing of this run was kept; fix the cause and run again",
            kept_staging=False) from exc


def _recover(out_dir, base):
    """Finish or roll back what a dead run left in its staging folder; returns the note."""
    root = os.path.join(out_dir, base)
    pid = _pid_of(base)
    committed = False
    try:
        with open(os.path.join(out_dir, MANIFEST), encoding="utf-8") as fh:
            committed = json.load(fh).get("run") == _run_of(base)
    except (OSError, ValueError, AttributeError, RecursionError):
        pass
    if committed:       # killed after the commit point: only the previous result's files are left to delete
        shutil.rmtree(root, ignore_errors=True)
        return (f"an earlier StripCal run (process {pid}) was stopped just after its results were complete in "
                f"{out_dir}: its results are kept and its leftovers removed")
    journal_path = os.path.join(root, "journal.json")
    if not os.path.exists(journal_path):
        shutil.rmtree(root, ignore_errors=True)
        return (f"removed the hidden unfinished outputs {base} of an earlier StripCal run (process {pid}) that "
                f"was stopped before it finished; {out_dir} holds what it held before that run")
    try:
        with open(journal_path, encoding="utf-8") as fh:
            journal = json.load(fh)
        new, aside, creates = journal["new"], journal["aside"], journal["creates"]
        if not all(_safe_rel(r) or r == MANIFEST for r in list(new) + list(aside) + list(creates)):
            raise ValueError("it names paths outside the folder")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise OutputError(
            f"{out_dir} holds the unfinished commit of an earlier StripCal run ({base}) whose journal cannot be "
            f"read ({exc}): StripCal cannot tell which files are whose; look at that hidden folder, move it "
            "away, and run again") from exc
    try:
        for rel in new:   # moved in: take it out again
            staged, final = os.path.join(root, "new", _local(rel)), os.path.join(out_dir, _local(rel))
            if not os.path.lexists(staged) and os.path.lexists(final):
                os.remove(final)
        for d in reversed(creates):
            try:
                os.rmdir(os.path.join(out_dir, _local(d)))
            except OSError:
                pass
        restored = 0
        for rel in aside:
            old = os.path.join(root, "old", _local(rel))
            if os.path.lexists(old):
                os.makedirs(os.path.dirname(os.path.join(out_dir, _local(rel))), exist_ok=True)
                os.replace(old, os.path.join(out_dir, _local(rel)))
                restored += rel != MANIFEST
    except OSError as exc:
        raise OutputError(
            f"{out_dir}: an earlier StripCal run (process {pid}) was stopped while moving its results in, and "
            f"restoring the previous results failed ({exc.strerror or exc}); they are kept in the hidden folder "
            f"{base}/old; fix the disk or the permissions and run again") from exc
    shutil.rmtree(root, ignore_errors=True)
    return (f"an earlier StripCal run (process {pid}) was stopped while moving its results into {out_dir}: "
            f"its files were taken out again and the previous results restored ({restored} files)")


def _remove_empty_parents(out_dir, rel):
    parts = rel.split("/")[:-1]
    while parts:
        try:
            os.rmdir(os.path.join(out_dir, *parts))
        except OSError:
            return
        parts.pop()
