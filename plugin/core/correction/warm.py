"""Imported by the worker processes' forkserver before it forks them (parallel.prestart): what
each worker's first file would load (laspy with its LAZ and GeoTIFF parts, osr for the CRS, the
correction's modules, the kept machine code), loaded once for all the workers."""

from ..compiled import kernel
from ..geo import crs  # noqa: F401
from ..io.las import load_reader
from . import engine, localmodel, windows  # noqa: F401

load_reader()           # laspy with its LAZ and GeoTIFF parts, GDAL's osr
if kernel._kept():      # only kept code (the command compiles before the workers start); a kept
    kernel._load()      # file that does not load is compiled again here, once for all the workers
