"""Map tool that draws candidate tie-plane regions (polygons) on the canvas.

Left click adds a corner, moving the mouse shows the closing edge, right click (or Enter)
closes the polygon, Backspace removes the last corner, Esc starts again.
Each closed polygon is emitted with :attr:`RegionMapTool.regionDrawn` in the canvas CRS;
the dock adds it to the regions layer.
"""

from qgis.core import QgsGeometry, QgsPointXY, QgsWkbTypes
from qgis.gui import QgsMapTool, QgsRubberBand
from qgis.PyQt.QtCore import Qt, pyqtSignal
from qgis.PyQt.QtGui import QColor


class RegionMapTool(QgsMapTool):
    regionDrawn = pyqtSignal(QgsGeometry)  # noqa: N815 - Qt naming

    def __init__(self, canvas):
        super().__init__(canvas)
        self.setObjectName("StripCalRegionTool")
        self.points = []
        self._band = QgsRubberBand(canvas, QgsWkbTypes.GeometryType.PolygonGeometry)
        self._band.setColor(QColor(230, 120, 0, 200))
        self._band.setFillColor(QColor(230, 120, 0, 60))
        self._band.setWidth(2)
        self.setCursor(Qt.CursorShape.CrossCursor)

    # -- drawing ---------------------------------------------------------------------
    def _redraw(self, floating=None):
        if self._band is None:
            return
        pts = list(self.points) + ([floating] if floating is not None else [])
        self._band.reset(QgsWkbTypes.GeometryType.PolygonGeometry)
        for i, p in enumerate(pts):
            self._band.addPoint(p, i == len(pts) - 1)

    def add_point(self, point):
        self.points.append(QgsPointXY(point))
        self._redraw()

    def undo_point(self):
        if self.points:
            self.points.pop()
        self._redraw()

    def reset(self):
        self.points = []
        if self._band is not None:
            self._band.reset(QgsWkbTypes.GeometryType.PolygonGeometry)

    def finish(self):
        """Close the polygon (>= 3 distinct corners) and emit it; returns the geometry or None."""
        pts = []
        for p in self.points:
            if not pts or p != pts[-1]:
                pts.append(p)
        self.reset()
        if len(pts) < 3:
            return None
        geom = QgsGeometry.fromPolygonXY([pts + [pts[0]]])
        if geom.isEmpty() or geom.area() <= 0:
            return None
        geom = geom.makeValid() if not geom.isGeosValid() else geom
        self.regionDrawn.emit(geom)
        return geom

    # -- events ----------------------------------------------------------------------
    def canvasReleaseEvent(self, event):  # noqa: N802
        if event.button() == Qt.MouseButton.LeftButton:
            self.add_point(event.mapPoint())
        elif event.button() == Qt.MouseButton.RightButton:
            self.finish()

    def canvasMoveEvent(self, event):  # noqa: N802
        if self.points:
            self._redraw(event.mapPoint())

    def keyPressEvent(self, event):  # noqa: N802
        if event.key() == Qt.Key.Key_Escape:
            self.reset()
        elif event.key() in (Qt.Key.Key_Backspace, Qt.Key.Key_Delete):
            self.undo_point()
        elif event.key() in (Qt.Key.Key_Return, Qt.Key.Key_Enter):
            self.finish()
        else:
            event.ignore()

    def deactivate(self):
        self.reset()
        super().deactivate()

    def remove(self):
        """Remove the rubber band from the canvas (at unload)."""
        self.reset()
        if self._band is not None:
            self.canvas().scene().removeItem(self._band)
            self._band = None
