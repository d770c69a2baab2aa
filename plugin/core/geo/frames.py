"""Local Cartesian frames: east-north-up at a geodetic origin (frame L of the adjustment)."""

from dataclasses import dataclass

import numpy as np

from .ellipsoid import geodetic_to_ecef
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
