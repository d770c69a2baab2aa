"""The object QGIS loads (``classFactory``): menu, toolbar, dock, map tool, Processing provider.

``__init__`` touches nothing of QGIS (qgis_process creates it with ``iface=None`` and only
calls :meth:`initProcessing`); :meth:`initGui` builds the interface and :meth:`unload`
removes every piece of it.
"""

import os

from qgis.core import QgsApplication, QgsProject
from qgis.PyQt.QtCore import Qt
from qgis.PyQt.QtGui import QIcon

from . import installer

try:  # Qt 6 (QGIS 4): QAction lives in QtGui
    from qgis.PyQt.QtGui import QAction
except ImportError:  # Qt 5
    from qgis.PyQt.QtWidgets import QAction  # qt5-compat

MENU = "&StripCal"
ICON_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
                        "resources", "icons")


class StripCalPlugin:
    def __init__(self, iface):
        installer.activate(installer.profile_packages_dir())  # packages the dock installed earlier
        self.iface = iface
        self.provider = None
        self.dock = None
        self.toolbar = None
        self.actions = []
        self._project_signals = []

    # -- Processing (also used by qgis_process) -----------------------------------------
    def initProcessing(self):  # noqa: N802 - name fixed by QGIS
        from ..processing_provider.provider import StripCalProvider

        if self.provider is None:
            self.provider = StripCalProvider()
            QgsApplication.processingRegistry().addProvider(self.provider)

    # -- GUI -------------------------------------------------------------------------
    def _action(self, name, text, icon, slot, checkable=False, tip=None):
        action = QAction(QIcon(os.path.join(ICON_DIR, icon)), text, self.iface.mainWindow())
        action.setObjectName(name)
        action.setCheckable(checkable)
        action.setToolTip(tip or text)
        action.setStatusTip(tip or text)
        (action.toggled if checkable else action.triggered).connect(slot)
        self.iface.addPluginToMenu(MENU, action)
        self.actions.append(action)
        return action

    def initGui(self):  # noqa: N802 - name fixed by QGIS
        from .dock import StripCalDock

        self.initProcessing()
        self.dock = StripCalDock(self.iface, self.iface.mainWindow())
        self.dock.hide()
        self.toolbar = self.iface.addToolBar("StripCal")
        self.toolbar.setObjectName("StripCalToolbar")
        self.dock_action = self._action("StripCalShowDock", "StripCal calibration", "stripcal.svg",
                                        self.dock.setVisible, checkable=True,
                                        tip="Calibrate the laser scanner from overlapping strips")
        self.draw_action = self._action("StripCalDrawRegions", "Draw tie-plane regions", "regions.svg",
                                        self._draw, checkable=True,
                                        tip="Draw candidate plane regions on the map (right-click closes a polygon)")
        # connected before the dock joins the window: QGIS may show it there (a restored layout)
        self.dock.visibilityChanged.connect(self._sync_dock_action)
        self.iface.addDockWidget(Qt.DockWidgetArea.RightDockWidgetArea, self.dock)
        self._sync_dock_action(self.dock.isVisible())
        self.dock.drawingChanged.connect(self._sync_draw_action)
        for action in (self.dock_action, self.draw_action):
            self.toolbar.addAction(action)
        project = QgsProject.instance()
        for signal, slot in ((project.readProject, self.dock.load_from_project),
                             (project.writeProject, self.dock.store_in_project)):
            signal.connect(slot)
            self._project_signals.append((signal, slot))
        # layers only once QGIS has started (its start-up project would drop them, or ask about them)
        if self.iface.mainWindow().isVisible():
            self.dock.restore_layers()
        else:
            self.iface.initializationCompleted.connect(self.dock.restore_layers)
            self._project_signals.append((self.iface.initializationCompleted, self.dock.restore_layers))

    def _draw(self, on):
        if on:
            self.dock.show()
        self.dock.set_drawing(on)

    def _sync_dock_action(self, visible):
        """The toolbar button shows whether the dock is open (without toggling it again)."""
        self.dock_action.blockSignals(True)
        self.dock_action.setChecked(bool(visible))
        self.dock_action.blockSignals(False)

    def _sync_draw_action(self, on):
        self.draw_action.blockSignals(True)
        self.draw_action.setChecked(on)
        self.draw_action.blockSignals(False)

    def unload(self):
        for signal, slot in self._project_signals:
            try:
                signal.disconnect(slot)
            except TypeError:
                pass
        self._project_signals = []
        if self.dock is not None:
            self.dock.cleanup()
            self.iface.removeDockWidget(self.dock)
            self.dock.setParent(None)
            self.dock.deleteLater()
            self.dock = None
        for action in self.actions:
            self.iface.removePluginMenu(MENU, action)
            action.setParent(None)
            action.deleteLater()
        self.actions = []
        if self.toolbar is not None:
            self.toolbar.setParent(None)
            self.toolbar.deleteLater()
            self.toolbar = None
        if self.provider is not None:
            QgsApplication.processingRegistry().removeProvider(self.provider)
            self.provider = None
