"""StripCal QGIS plugin entry point (QGIS calls classFactory with its iface)."""


def classFactory(iface):  # noqa: N802 - name fixed by QGIS
    from .plugin.gui.plugin import StripCalPlugin

    return StripCalPlugin(iface)
