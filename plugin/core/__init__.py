"""Pure numerical core of StripCal: numpy, scipy and GDAL only, never qgis or Qt."""
