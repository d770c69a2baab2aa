"""The StripCal Processing provider (id ``stripcal``)."""

import os

from qgis.core import QgsProcessingProvider
from qgis.PyQt.QtGui import QIcon

from .algorithms import ALGORITHMS
from .precision import PrecisionAlgorithm

ICON = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
                    "resources", "icons", "stripcal.svg")


class StripCalProvider(QgsProcessingProvider):
    def id(self):
        return "stripcal"

    def name(self):
        return "StripCal"

    def longName(self):  # noqa: N802
        from .. import __version__

        return f"StripCal {__version__} – laser scanner strip calibration"

    def icon(self):
        return QIcon(ICON)

    def svgIconPath(self):  # noqa: N802
        return ICON

    def loadAlgorithms(self):  # noqa: N802
        for cls in ALGORITHMS + (PrecisionAlgorithm,):
            self.addAlgorithm(cls())
