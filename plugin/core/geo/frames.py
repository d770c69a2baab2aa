"""Local Cartesian frames: east-north-up at a geodetic origin (frame L of the adjustment)."""

from dataclasses import dataclass

import numpy as np

from ..errors import GeometryError
from .ellipsoid import ecef_to_geodetic, geodetic_to_ecef
from .rotations import matmul, r_enu2e, r_n2e


@dataclass
class LocalFrame:
    """A local east-north-up Cartesian frame at a geodetic origin (the block centre).

    The adjustment works here: Cartesian, so planes stay planes, and axes a user reads
    (slope/aspect of a normal come straight from its components)."""

    lat0: float
    lon0: float
    h0: float = 0.0

    def __post_init__(self):
        self.origin = geodetic_to_ecef(self.lat0, self.lon0, self.h0)
        self.r_l2e = r_enu2e(self.lat0, self.lon0)  # columns E, N, U in ECEF

    def from_ecef(self, xyz):
        return (np.asarray(xyz, dtype=float) - self.origin) @ self.r_l2e

    def to_ecef(self, xyz_local):
        return np.asarray(xyz_local, dtype=float) @ self.r_l2e.T + self.origin

    def rot_from_ecef(self):
        """R_e^L (3, 3)."""
        return self.r_l2e.T

    def r_n2l(self, lat, lon):
        """Rotation from each point's NED frame into this frame, (N, 3, 3)."""
        return matmul(self.r_l2e.T, r_n2e(lat, lon))


def block_frame(points_ecef, empty_message="no points"):
    """Frame L of a block: east-north-up at the mean of the given point sets' centres (ECEF
    (N, 3) arrays, one per strip; empty ones are skipped). GeometryError(empty_message) when
    every set is empty."""
    centres = [np.asarray(p, dtype=float).reshape(-1, 3).mean(axis=0) for p in points_ecef if len(p)]
    if not centres:
        raise GeometryError(empty_message)
    lat, lon, h = ecef_to_geodetic(np.mean(centres, axis=0)[None])
    return LocalFrame(float(lat[0]), float(lon[0]), float(h[0]))
