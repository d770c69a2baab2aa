"""The pipeline in a QgsTask: progress and cancel forwarded, errors reported on the main thread.

Pattern of qgis_plugin_tools' ``tasks.py``: :meth:`StripCalTask.run` never raises; it keeps
the exception and its traceback, and :meth:`finished` (main thread) hands the outcome to a
callback. Python references to running tasks are kept in :data:`RUNNING` until they finish,
as QGIS deletes a task whose wrapper was garbage-collected.
"""

import copy
import traceback

from qgis.core import Qgis, QgsApplication, QgsMessageLog, QgsSettings, QgsTask
from qgis.PyQt.QtCore import pyqtSignal

from ..core.errors import Cancelled, StripCalError
from ..core.progress import Progress, TimeLeft, format_seconds
from ..workflow import pipeline
from .messages import operator_message

LOG_TAG = "StripCal"

#: tasks started by :func:`start` and not yet finished
RUNNING = set()


class TaskProgress(Progress):
    """Progress sink of the core that drives a QgsTask (worker thread)."""

    def __init__(self, task):
        super().__init__()
        self._task = task
        self._message = None
        self._left = TimeLeft()
        self._said = None

    def report(self, fraction, message):
        self._task.setProgress(100.0 * fraction)
        left = self._left.update(fraction)
        said = format_seconds(left) if left is not None and fraction < 1.0 else ""
        if message and (message != self._message or said != self._said):
            self._message, self._said = message, said
            self._task.status.emit(f"{message} ({said} left)" if said else message)

    def log(self, message):
        self._task.logged.emit(message)

    def is_canceled(self):
        return self._task.isCanceled()


class StripCalTask(QgsTask):
    """Runs ``job(config, progress)`` (default ``pipeline.run``) in the background.

    After it finished, exactly one of ``result`` (the pipeline's dict), ``error`` (a
    StripCalError or unexpected exception, with ``details`` = traceback) or ``cancelled``
    is set, and ``on_finished(task)`` is called on the main thread."""

    status = pyqtSignal(str)   # progress message, from the worker thread (queued to the GUI)
    logged = pyqtSignal(str)   # log line, idem

    def __init__(self, config, on_finished=None, job=None, description=None):
        command = config.get("command", "calibrate")
        super().__init__(description or f"StripCal {command}", QgsTask.Flag.CanCancel)
        self.config = copy.deepcopy(config)
        self.job = job or pipeline.run
        self.on_finished = on_finished
        self.result = None
        self.error = None
        self.details = ""
        self.cancelled = False

    def run(self):
        try:
            self.result = self.job(self.config, TaskProgress(self))
            return True
        except Cancelled as exc:
            self.cancelled = True
            self.error = exc
        except Exception as exc:  # noqa: BLE001 - reported by finished() on the main thread
            self.error = exc
            self.details = traceback.format_exc()
        return False

    def finished(self, ok):
        if not ok and self.error is None:
            self.cancelled = True  # cancelled before run() started
        if self.cancelled:
            QgsMessageLog.logMessage(f"{self.description()}: cancelled", LOG_TAG, Qgis.MessageLevel.Warning)
        elif isinstance(self.error, StripCalError):  # the user's to fix: one line, the traceback only
            debug = QgsSettings().value("StripCal/debug", False, bool)  # with the debug setting
            text = operator_message(self.error).text  # in the dock's words, as the message bar says it
            QgsMessageLog.logMessage(f"{self.description()}: {text}" + (f"\n{self.details}" if debug else ""),
                                     LOG_TAG, Qgis.MessageLevel.Info if debug else Qgis.MessageLevel.Warning)
        elif self.error is not None:  # a bug: the traceback is what a report needs
            QgsMessageLog.logMessage(f"{self.description()}: {self.error}\n{self.details}", LOG_TAG,
                                     Qgis.MessageLevel.Critical)
        try:
            if self.on_finished is not None:
                self.on_finished(self)
        finally:
            RUNNING.discard(self)

    @property
    def message(self):
        """One line for the message bar."""
        if self.cancelled:
            return "cancelled; no partial output was kept"
        if isinstance(self.error, StripCalError):
            return str(self.error)
        if self.error is not None:
            return f"unexpected {type(self.error).__name__}: {self.error} (details in the log panel)"
        return "finished"


def start(task):
    """Hand a task to QGIS's task manager, keeping a Python reference until it finished."""
    RUNNING.add(task)
    QgsApplication.taskManager().addTask(task)
    return task
