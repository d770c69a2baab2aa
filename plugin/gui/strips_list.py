"""The dock's strips list: LAS/LAZ files added by dialog, from the project's point-cloud
layers or by drag and drop, with a line saying how many and which are missing.

A part of :class:`~.dock.StripCalDock` (it uses the form's ``stripsList`` and
``stripsInfoLabel`` and the dock's ``_inputs_changed``)."""

import os

from qgis.core import Qgis
from qgis.PyQt.QtCore import Qt
from qgis.PyQt.QtWidgets import QFileDialog, QListWidgetItem

from . import layers


class StripsPart:
    """The strips list of the dock."""

    def strips(self):
        return [self.stripsList.item(i).data(Qt.ItemDataRole.UserRole) for i in range(self.stripsList.count())]

    def set_strips(self, paths):
        self.stripsList.clear()
        self.add_strips(paths)
        if not paths:
            self._inputs_changed()

    def add_strips(self, paths):
        """Append LAS/LAZ files not yet in the list; returns how many were added."""
        have = {os.path.realpath(p) for p in self.strips()}
        added = 0
        for p in paths:
            p = os.path.abspath(p)
            if not p.lower().endswith(layers.LAS_SUFFIXES) or os.path.realpath(p) in have:
                continue
            item = QListWidgetItem(os.path.basename(p))
            item.setData(Qt.ItemDataRole.UserRole, p)
            item.setToolTip(p)
            self.stripsList.addItem(item)
            have.add(os.path.realpath(p))
            added += 1
        self._update_strips_info()
        if added:
            self._inputs_changed()
        return added

    def _update_strips_info(self):
        n = self.stripsList.count()
        missing = [p for p in self.strips() if not os.path.isfile(p)]
        text = f"{n} strip file{'s' if n != 1 else ''}." if n else "No strips: add or drop LAS/LAZ files."
        if missing:
            text += f" Missing: {', '.join(os.path.basename(p) for p in missing)}"
        self.stripsInfoLabel.setText(text)

    def add_strips_dialog(self):
        paths, _ = QFileDialog.getOpenFileNames(self, "Add strips", self.settings.last_dir,
                                                "LAS/LAZ point clouds (*.las *.laz *.LAS *.LAZ)")
        if paths:
            self.settings.last_dir = os.path.dirname(paths[0])
            self.add_strips(paths)

    def add_strips_from_layers(self):
        paths = layers.project_point_cloud_files()
        if not paths:
            self.message("The project has no LAS/LAZ point-cloud layers.", Qgis.MessageLevel.Info)
            return
        self.add_strips(paths)

    def remove_selected_strips(self):
        for item in self.stripsList.selectedItems():
            self.stripsList.takeItem(self.stripsList.row(item))
        self._update_strips_info()
        self._inputs_changed()

    @staticmethod
    def _dropped_las(event):
        md = event.mimeData()
        if not md.hasUrls():
            return []
        return [u.toLocalFile() for u in md.urls()
                if u.isLocalFile() and u.toLocalFile().lower().endswith(layers.LAS_SUFFIXES)]

    def dragEnterEvent(self, event):  # noqa: N802
        if self._dropped_las(event):
            event.acceptProposedAction()
        else:
            event.ignore()

    dragMoveEvent = dragEnterEvent  # noqa: N815

    def dropEvent(self, event):  # noqa: N802
        paths = self._dropped_las(event)
        if paths:
            self.add_strips(paths)
            event.acceptProposedAction()
