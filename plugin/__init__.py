"""StripCal: in-flight calibration of airborne laser scanners from overlapping strips."""

__version__ = "0.1.0"
