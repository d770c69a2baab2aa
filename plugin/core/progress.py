"""Progress reporting and cancellation shared by the CLI, QgsTask and Processing.

Core code receives a :class:`Progress` (or None) and calls ``progress.update(fraction,
message)`` in its loops and ``progress.check()`` between chunks; ``check`` raises
:class:`~.errors.Cancelled` once the front end asked to cancel. ``progress.sub(a, b)``
maps a sub-step's 0..1 onto a..b of the parent.
"""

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


class PrintProgress(Progress):
    """Console progress for the CLI: prints a line whenever the message changes or every 10 %."""

    def __init__(self, stream=None):
        super().__init__()
        import sys

        self._stream = stream or sys.stderr
        self._last = (None, -1)

    def report(self, fraction, message):
        step = int(fraction * 10)
        if message != self._last[0] or step != self._last[1]:
            self._stream.write(f"[{fraction * 100:5.1f} %] {message}\n")
            self._stream.flush()
            self._last = (message, step)

    def log(self, message):
        self._stream.write(message + "\n")
        self._stream.flush()


def ensure(progress):
    """Return progress or a NullProgress."""
    return progress if progress is not None else NullProgress()
