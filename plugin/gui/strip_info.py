"""The dock's Info button: what StripCal reads in the strip files (the `info` command), in the
Log tab. A part of :class:`~.dock.StripCalDock` (it uses the form's ``stripsList`` and
``removeStripsButton``)."""

from qgis.core import Qgis
from qgis.PyQt import sip
from qgis.PyQt.QtCore import Qt
from qgis.PyQt.QtWidgets import QBoxLayout, QLayout, QPushButton

from .task import StripCalTask, start


class StripInfoPart:
    """An "Info" button after the strip list's Remove button."""

    _info_task = None

    def init_info_button(self):
        self.infoStripsButton = QPushButton("Info", self)
        self.infoStripsButton.setObjectName("infoStripsButton")
        self.infoStripsButton.setToolTip("What StripCal reads in the selected (or all) strip files: LAS version, "
                                         "point format and count, CRS and units, GPS times, flight lines "
                                         "(point source ids), extent, scan angles, density")
        for layout in self.findChildren(QLayout):
            if isinstance(layout, QBoxLayout) and layout.indexOf(self.removeStripsButton) >= 0:
                layout.insertWidget(layout.indexOf(self.removeStripsButton) + 1, self.infoStripsButton)
                break
        self.infoStripsButton.clicked.connect(self.show_strip_info)

    def show_strip_info(self):
        """Start the `info` command on the selected (or all) strips; returns its task (None when busy)."""
        if self._info_task is not None:
            return None
        paths = [i.data(Qt.ItemDataRole.UserRole) for i in self.stripsList.selectedItems()] or self.strips()
        if not paths:
            self.error("Info: no strips: add LAS/LAZ files first")
            return None
        self._info_task = StripCalTask({"command": "info", "strips": paths}, self._info_finished,
                                       description="StripCal info")
        self.set_status(f"info: reading {len(paths)} file{'s' if len(paths) != 1 else ''}…")
        return start(self._info_task)

    def _info_finished(self, task):
        self._info_task = None
        if sip.isdeleted(self):
            return
        if task.result is None:
            self.error(task.error or task.message, "info", task.details or None)
            return
        from ..workflow.commands import info

        for line in info.summary(task.result).splitlines():
            self.log(line)
        bad = sum("error" in f for f in task.result["files"])
        text = f"info: {len(task.result['files'])} file(s) read" + (f", {bad} unreadable" if bad else "")
        self.set_status(text + " (details in the Log tab)")
        self.message(text + " (details in the Log tab)",
                     Qgis.MessageLevel.Warning if bad else Qgis.MessageLevel.Info)
