"""What the dock tells the operator: the status line (the set-up's readiness, or the outcome
of the last run until the set-up changes), the Log tab (follows new lines), the message bar
(one sentence; an action button where there is something to click) and QGIS's log panel
(tracebacks of unexpected errors; of the user's errors only with the debug setting).

A part of :class:`~.dock.StripCalDock`."""

import datetime

from qgis.core import Qgis, QgsMessageLog
from qgis.PyQt.QtWidgets import QPushButton

from ..core import options as schema
from .messages import OperatorMessage, operator_message

LOG_TAG = "StripCal"
LONG_MESSAGE = 110  # characters the message bar shows in two lines of a narrow window
DEBUG_SETTING = "debug"  # StripCal/debug = true: tracebacks of user errors too, in QGIS's log panel


class NoticesPart:
    """Status line, Log tab and message bar of the dock."""

    _run_outcome = None  # (text, is_error) of the last run, shown until the set-up changes

    def tab_of(self, key):
        """The title of the tab that shows option ``key`` (found from its widget), or None."""
        try:
            o = schema.option(key)
        except KeyError:
            return None
        for name in o.dock_widgets + ((o.dock_check,) if o.dock_check else ()):
            w = getattr(self, name, None)
            while w is not None:
                index = self.tabs.indexOf(w)
                if index >= 0:
                    return self.tabs.tabText(index)
                w = w.parentWidget()
        return None

    def set_status(self, text, error=False):
        self.statusLabel.setText(text)
        self.statusLabel.setStyleSheet("color: #b00020" if error else "")

    def set_run_outcome(self, text, error=False):
        """The outcome of a run: on the status line until the next change of the set-up."""
        self._run_outcome = (text, error)
        self.set_status(text, error)

    def refresh_status(self):
        """The status line from the set-up as it is now (a stale error never stays)."""
        if self._task is not None:
            return
        if self._run_outcome is not None:
            self.set_status(*self._run_outcome)
            return
        problem = self.readiness()
        self.set_status(problem.text if problem else self.ready_text())

    def log(self, text):
        """A line in the Log tab, which keeps following new lines unless scrolled up."""
        bar = self.logText.verticalScrollBar()
        follow = bar.value() >= bar.maximum() - 2 or not self.logText.isVisible()
        stamp = datetime.datetime.now().strftime("%H:%M:%S")
        self.logText.appendPlainText(f"{stamp}  {text}")
        if follow:
            bar.setValue(bar.maximum())

    def message(self, text, level=Qgis.MessageLevel.Info, action=None):
        """The message bar: one sentence; ``action`` = (button text, slot) adds a button."""
        bar = self.iface.messageBar()
        duration = 8 if level == Qgis.MessageLevel.Info else 0
        if action is None and len(text) > LONG_MESSAGE:  # the bar shows two lines: all of it behind Show more
            return bar.pushMessage("StripCal", text, text, level, duration)
        if action is None:
            return bar.pushMessage("StripCal", text, level, duration)
        item = bar.createMessage("StripCal", text)
        button = QPushButton(action[0], item)
        button.clicked.connect(action[1])
        button.clicked.connect(lambda: bar.popWidget(item))
        item.layout().addWidget(button)
        bar.pushWidget(item, level, duration)
        return item

    def error(self, exc, command=None, details=None, action=None):
        """An error for the operator: one sentence in the message bar, the status line and the
        Log tab; a traceback goes to QGIS's log panel only (see :data:`DEBUG_SETTING`)."""
        if isinstance(exc, str):
            exc = OperatorMessage(exc)
        msg = exc if isinstance(exc, OperatorMessage) else operator_message(exc, command, details, self.tab_of)
        self.log(f"error: {msg.text}")
        self.message(msg.text, Qgis.MessageLevel.Critical, action=action)
        self.set_run_outcome(msg.text, error=True)
        already = details is not None  # a task's traceback: StripCalTask.finished logged it
        if msg.details and not already and (msg.bug or self.settings.value(DEBUG_SETTING, False, bool)):
            QgsMessageLog.logMessage(f"{msg.text}\n{msg.details}", LOG_TAG,
                                     Qgis.MessageLevel.Critical if msg.bug else Qgis.MessageLevel.Info)
        return msg
