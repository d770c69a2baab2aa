"""The one internal point model, at the loader boundary.

PDAL names dimensions X/Y/Z/GpsTime/ScanAngleRank, laspy x/y/z/gps_time/scan_angle; both
loaders fill this model and nothing downstream sees either library's names.
"""

from dataclasses import dataclass, field, fields
from typing import Optional

import numpy as np


@dataclass
class LasInfo:
    """Header facts of one LAS/LAZ file."""

    path: str
    version: str = "1.2"
    point_format: int = 1
    point_count: int = 0
    scales: tuple = (0.001, 0.001, 0.001)
    offsets: tuple = (0.0, 0.0, 0.0)
    mins: tuple = (0.0, 0.0, 0.0)
    maxs: tuple = (0.0, 0.0, 0.0)
    global_encoding: int = 0
    creation_year: int = 0
    creation_doy: int = 0
    system_identifier: str = ""
    generating_software: str = ""
    crs_wkt: Optional[str] = None
    compressed: bool = False
    #: where the CRS came from: "WKT VLR", "GeoTIFF keys", "" (none); "--crs" when overridden
    crs_source: str = ""
    #: remarks on the file (a CRS fallback, records beyond the point count, a split...)
    warnings: list = field(default_factory=list)
    #: laspy's LAZ backend for this file ("lazrs", or "laszip" for what lazrs cannot decode)
    laz_backend: str = ""
    #: what read the points: "laspy" or "pdal" (empty until they are read)
    reader: str = ""
    #: the first and last points' fields as io.las.probe_points read them (n, {field: array})
    probe: Optional[tuple] = None

    @property
    def scanner_channels(self):
        """Point formats 6-10: {channel: points} among the probed first and last points (None
        before they were probed)."""
        if self.probe is None or "scanner_channel" not in self.probe[1]:
            return None
        ids, counts = np.unique(self.probe[1]["scanner_channel"], return_counts=True)
        return {int(i): int(c) for i, c in zip(ids, counts)}

    @property
    def adjusted_standard_time(self):
        """Global encoding bit 0: GPS time is adjusted standard GPS time."""
        return bool(self.global_encoding & 1)

    @property
    def has_gps_time(self):
        return self.point_format not in (0, 2)


ARRAY_FIELDS = (
    "x", "y", "z", "gps_time", "scan_angle_deg", "intensity", "return_number",
    "number_of_returns", "classification", "point_source", "index",
)


def select_points(record, mask, array_fields):
    """A new record of the same dataclass with only the points selected by a boolean mask or
    index array in its per-point arrays (the fields named in ``array_fields`` that are not None);
    the other fields are shared."""
    kw = {}
    for f in fields(record):
        v = getattr(record, f.name)
        if f.name in array_fields and v is not None:
            v = v[mask]
        kw[f.name] = v
    return type(record)(**kw)


@dataclass
class Strip:
    """One calibration strip: a file, or the points of one point_source_id in a file."""

    name: str
    path: str
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    gps_time: np.ndarray
    index: np.ndarray
    info: LasInfo
    crs_wkt: Optional[str] = None
    point_source_id: Optional[int] = None
    scan_angle_deg: Optional[np.ndarray] = None
    intensity: Optional[np.ndarray] = None
    return_number: Optional[np.ndarray] = None
    number_of_returns: Optional[np.ndarray] = None
    classification: Optional[np.ndarray] = None
    point_source: Optional[np.ndarray] = None
    #: 1, 2, ... when the strip is one of the flight lines of a file split at time gaps
    line: Optional[int] = None
    extra: dict = field(default_factory=dict)

    @property
    def n(self):
        return int(self.index.shape[0])

    def xyz(self):
        return np.column_stack([self.x, self.y, self.z])

    def subset(self, mask):
        """A new Strip with only the points selected by a boolean mask or index array."""
        return select_points(self, mask, ARRAY_FIELDS)

    def bounds(self):
        if self.n == 0:
            return (np.nan,) * 4
        return (float(self.x.min()), float(self.y.min()), float(self.x.max()), float(self.y.max()))


@dataclass
class LasSummary:
    """What :func:`~.las.summarize` finds in one file, reading every point (the facts of ``info``)."""

    info: LasInfo
    n_points: int = 0
    gps_time: Optional[tuple] = None          # (min, max) of the finite times, as stored
    time_system: Optional[str] = None         # "week_seconds" | "adjusted_standard" | None (no time)
    non_finite_times: int = 0
    point_source_ids: dict = field(default_factory=dict)   # id -> count
    scanner_channels: Optional[dict] = None   # channel -> count (point formats 6-10)
    bounds: Optional[tuple] = None            # (minx, miny, minz, maxx, maxy, maxz) of the points
    scan_angle_deg: Optional[tuple] = None    # (min, max)
    density_per_m2: Optional[float] = None    # points per occupied square metre
    density_cell_m: Optional[float] = None    # side of the occupancy cells it was counted on
    outside_bounds: int = 0                   # points outside the header's bounds
