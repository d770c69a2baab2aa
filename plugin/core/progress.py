"""Progress reporting and cancellation shared by the CLI, QgsTask and Processing.

Core code receives a :class:`Progress` (or None) and calls ``progress.update(fraction,
message)`` in its loops and ``progress.check()`` between chunks; ``check`` raises
:class:`~.errors.Cancelled` once the front end asked to cancel. ``progress.sub(a, b)``
maps a sub-step's 0..1 onto a..b of the parent. :class:`TimeLeft` estimates the time left;
:func:`threaded` runs jobs on threads with one progress.
"""

import time

from .errors import Cancelled


class Progress:
    """Base progress sink. Front ends override :meth:`report` and :meth:`is_canceled`."""

    def __init__(self, parent=None, start=0.0, end=1.0):
        self._parent = parent
        self._start = float(start)
        self._end = float(end)

    # -- to override in front ends ------------------------------------------------
    def report(self, fraction, message):  # pragma: no cover - default is silent
        """Receive an overall fraction in 0..1 and a message (may be '')."""

    def is_canceled(self):
        return False

    def log(self, message):  # pragma: no cover - default is silent
        """A line for the log panel / console."""

    # -- used by core code ----------------------------------------------------------
    def update(self, fraction, message=""):
        f = self._start + (self._end - self._start) * min(max(float(fraction), 0.0), 1.0)
        if self._parent is not None:
            self._parent.update(f, message)
        else:
            self.report(f, message)

    def info(self, message):
        if self._parent is not None:
            self._parent.info(message)
        else:
            self.log(message)

    def canceled(self):
        if self._parent is not None:
            return self._parent.canceled()
        return bool(self.is_canceled())

    def check(self):
        """Raise Cancelled when the user asked to stop."""
        if self.canceled():
            raise Cancelled("cancelled by the user")

    def sub(self, start, end):
        """A child whose 0..1 maps to start..end of this one."""
        return Progress(parent=self, start=start, end=end)


class NullProgress(Progress):
    """Silent, never cancelled."""


class TimeLeft:
    """The time left from the progress so far: the rate over the last ``window_s`` seconds (the
    stages run at different speeds, so the whole run's average misleads), only after ``min_s``
    seconds and 1 % of the work (before that, None)."""

    def __init__(self, window_s=30.0, min_s=3.0, clock=time.monotonic):
        self.window_s, self.min_s, self.clock = float(window_s), float(min_s), clock
        self.t0 = clock()
        self.samples = []          # (time, fraction)
        self.estimate = None

    def update(self, fraction):
        """Record the overall fraction done; returns the seconds left (None: not known yet)."""
        now = self.clock()
        f = min(max(float(fraction), 0.0), 1.0)
        if self.samples and f < self.samples[-1][1]:
            self.samples = []      # progress went back (a new run): start again
        self.samples.append((now, f))
        while len(self.samples) > 2 and now - self.samples[1][0] >= self.window_s:
            self.samples.pop(0)
        t_first, f_first = self.samples[0]
        if now - self.t0 < self.min_s or f < 0.01 or now <= t_first or f <= f_first:
            return self.estimate
        self.estimate = (1.0 - f) * (now - t_first) / (f - f_first)
        return self.estimate


def format_seconds(s):
    """'about 40 s', 'about 3 min', 'about 1 h 20 min'."""
    if s is None:
        return ""
    s = max(0.0, float(s))
    if s < 60:
        return f"about {max(5, int(round(s / 5.0)) * 5)} s"
    if s < 3600:
        return f"about {int(round(s / 60.0))} min"
    return f"about {int(s // 3600)} h {int(round((s % 3600) / 60.0))} min"


class PrintProgress(Progress):
    """Console progress for the CLI: prints a line whenever the message changes or every 10 %,
    with the time left once it can be estimated."""

    def __init__(self, stream=None):
        super().__init__()
        import sys

        self._stream = stream or sys.stderr
        self._last = (None, -1)
        self._left = TimeLeft()

    def report(self, fraction, message):
        step = int(fraction * 10)
        left = self._left.update(fraction)
        if message != self._last[0] or step != self._last[1]:
            tail = f" ({format_seconds(left)} left)" if left is not None and fraction < 1.0 else ""
            self._stream.write(f"[{fraction * 100:5.1f} %] {message}{tail}\n")
            self._stream.flush()
            self._last = (message, step)

    def log(self, message):
        self._stream.write(message + "\n")
        self._stream.flush()


def ensure(progress):
    """Return progress or a NullProgress."""
    return progress if progress is not None else NullProgress()


class _Sink(Progress):
    """A worker thread's progress: records its fraction, stops when the caller cancels (the
    front end's progress is only ever called from the calling thread)."""

    def __init__(self, cancel):
        super().__init__()
        self.fraction, self.message, self.cancel = 0.0, "", cancel

    def update(self, fraction, message=""):
        self.fraction = min(max(float(fraction), 0.0), 1.0)
        self.message = message or self.message

    def info(self, message):
        pass

    def canceled(self):
        return self.cancel.is_set()


def threaded(jobs, progress, weights=None, workers=None, message="working", poll_s=0.25):
    """Run ``jobs`` (callables taking a Progress) on up to ``workers`` threads (default the
    cores, at most 4), the heaviest first; the calling thread forwards their progress (weighted
    by ``weights``) and the user's cancel. Returns the results in the jobs' order; the first
    error is raised once the others stopped. One worker: plain calls, in order."""
    import os
    import threading
    from concurrent.futures import ThreadPoolExecutor, wait

    progress = ensure(progress)
    n = len(jobs)
    w = [1.0] * n if weights is None else [max(float(x), 0.0) for x in weights]
    total = sum(w) or 1.0
    share = [x / total for x in w]
    workers = min(n, workers or min(os.cpu_count() or 1, 4))
    if workers <= 1:
        out, done = [], 0.0
        for job, sh in zip(jobs, share):
            out.append(job(progress.sub(done, done + sh)))
            done += sh
        return out
    cancel = threading.Event()
    sinks = [_Sink(cancel) for _ in jobs]
    futs = [None] * n
    with ThreadPoolExecutor(workers) as ex:
        for i in sorted(range(n), key=lambda i: -w[i]):
            futs[i] = ex.submit(jobs[i], sinks[i])
        pending = futs
        while pending:
            _, pending = wait(futs, timeout=poll_s)
            busy = [s.message for s, f in zip(sinks, futs) if not f.done() and s.message]
            progress.update(sum(sh * s.fraction for sh, s in zip(share, sinks)),
                            f"{message}: {n - len(pending)}/{n} done" + (f"; {busy[0]}" if busy else ""))
            failed = [f for f in futs if f.done() and f.exception() is not None]
            try:
                progress.check()
                if failed:
                    raise failed[0].exception()
            except BaseException:
                cancel.set()
                wait(futs)
                raise
    return [f.result() for f in futs]
