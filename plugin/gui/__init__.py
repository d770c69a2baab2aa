"""QGIS glue: the plugin, its dock, the background task, the map tool and layer helpers."""
