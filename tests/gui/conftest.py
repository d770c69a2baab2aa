"""The dock on its own (no plugin around it), with StripCal's settings emptied before and after."""

import pytest


@pytest.fixture
def dock(qgis_iface, qgis_new_project):
    from qgis.core import QgsProject, QgsSettings

    from plugin.gui.dock import StripCalDock

    QgsSettings().remove("StripCal")
    qgis_iface.messageBar().clear_messages()
    d = StripCalDock(qgis_iface)
    yield d
    d.cleanup()
    d.deleteLater()
    QgsSettings().remove("StripCal")
    QgsProject.instance().clear()
