"""StripCal: in-flight calibration of airborne laser scanners from overlapping strips."""

from .core.version import __version__  # noqa: F401
