"""The geo-referencing model (seed eq. 1 and 6) under StripCal's frame conventions.

The conventions are a contract, written once in docs/CONVENTIONS.md; everything here
follows them and every other module uses these functions rather than its own rotations.

* Body frame b (IMU): x forward, y right, z down. Navigation frame n: local NED.
* R_b^n = R_z(heading) R_y(pitch) R_x(roll), right-handed elementary rotations.
* R_n^e(lat, lon) as in :func:`r_n2e`.
* Scanner: r_s = rho [0, sin(theta), cos(theta)], theta positive to starboard.
* r_b = l_b + R_bore R_s^b r_s with R_bore = R_z(kappa) R_y(phi) R_x(omega).
* p_ecef = X_ecef + R_n^e R_b^n r_b.
* rho = rho_measured * (1 + range_scale) + range_bias; theta = theta_measured + scan_angle_bias.

All angles in radians inside the core; degrees only at the user boundary (config, CLI,
JSON, report). Arrays are vectorised over a leading point axis: rotations are (N, 3, 3).
"""

from dataclasses import dataclass, field, replace

import numpy as np

# --- WGS84 -----------------------------------------------------------------------
WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
WGS84_B = WGS84_A * (1.0 - WGS84_F)
WGS84_EP2 = WGS84_E2 / (1.0 - WGS84_E2)


# --- elementary rotations ------------------------------------------------------------
def _stack(rows, shape):
    out = np.empty(shape + (3, 3))
    for i in range(3):
        for j in range(3):
            out[..., i, j] = rows[i][j]
    return out


def rot_x(a):
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return _stack(((o, z, z), (z, c, -s), (z, s, c)), a.shape)


def rot_y(a):
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return _stack(((c, z, s), (z, o, z), (-s, z, c)), a.shape)


def rot_z(a):
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return _stack(((c, -s, z), (s, c, z), (z, z, o)), a.shape)


def matmul(a, b):
    """Batched a @ b for (..., 3, 3) stacks, bit-reproducible (einsum, not BLAS)."""
    return np.einsum("...ij,...jk->...ik", a, b)


def rpy_matrix(roll, pitch, heading):
    """R = R_z(heading) R_y(pitch) R_x(roll): R_b^n, R_s^b and R_bore all use it."""
    return matmul(matmul(rot_z(heading), rot_y(pitch)), rot_x(roll))


def r_b2n(roll, pitch, heading):
    """Body to navigation (NED) rotation R_b^n."""
    return rpy_matrix(roll, pitch, heading)


def r_bore(omega, phi, kappa):
    """Bore-sight rotation R_bore = R_z(kappa) R_y(phi) R_x(omega)."""
    return rpy_matrix(omega, phi, kappa)


def rpy_from_matrix(r):
    """Inverse of :func:`rpy_matrix`: (roll, pitch, heading) in radians."""
    r = np.asarray(r, dtype=float)
    roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    pitch = -np.arcsin(np.clip(r[..., 2, 0], -1.0, 1.0))
    heading = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    return roll, pitch, heading


def r_n2e(lat, lon):
    """NED navigation frame to ECEF at geodetic latitude/longitude (radians)."""
    lat = np.asarray(lat, dtype=float)
    lon = np.asarray(lon, dtype=float)
    sl, cl = np.sin(lat), np.cos(lat)
    so, co = np.sin(lon), np.cos(lon)
    z = np.zeros_like(lat)
    return _stack(
        (
            (-sl * co, -so, -cl * co),
            (-sl * so, co, -cl * so),
            (cl, z, -sl),
        ),
        lat.shape,
    )


def r_enu2e(lat, lon):
    """Local east-north-up to ECEF (columns: east, north, up)."""
    rn = r_n2e(lat, lon)
    out = np.empty_like(rn)
    out[..., :, 0] = rn[..., :, 1]
    out[..., :, 1] = rn[..., :, 0]
    out[..., :, 2] = -rn[..., :, 2]
    return out


# --- geodesy -----------------------------------------------------------------------
def geodetic_to_ecef(lat, lon, h):
    """WGS84 geodetic (radians, metres) to ECEF (N, 3)."""
    lat = np.asarray(lat, dtype=float)
    lon = np.asarray(lon, dtype=float)
    h = np.asarray(h, dtype=float)
    sl = np.sin(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sl * sl)
    x = (n + h) * np.cos(lat) * np.cos(lon)
    y = (n + h) * np.cos(lat) * np.sin(lon)
    z = (n * (1.0 - WGS84_E2) + h) * sl
    return np.stack([x, y, z], axis=-1)


def ecef_to_geodetic(xyz):
    """ECEF (N, 3) to WGS84 geodetic (lat, lon in radians, h in metres).

    Bowring's initial value and two Newton refinements: better than 1e-9 m in height
    anywhere near the Earth's surface."""
    xyz = np.asarray(xyz, dtype=float)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    th = np.arctan2(z * WGS84_A, p * WGS84_B)
    lat = np.arctan2(z + WGS84_EP2 * WGS84_B * np.sin(th) ** 3, p - WGS84_E2 * WGS84_A * np.cos(th) ** 3)
    for _ in range(2):
        sl = np.sin(lat)
        n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sl * sl)
        h = p / np.cos(lat) - n
        lat = np.arctan2(z, p * (1.0 - WGS84_E2 * n / (n + h)))
    sl = np.sin(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sl * sl)
    # height formula stable at all latitudes
    h = p * np.cos(lat) + z * sl - WGS84_A * np.sqrt(1.0 - WGS84_E2 * sl * sl)
    return lat, lon, h


class CrsTransformer:
    """Projected (or geographic) CRS with ellipsoidal heights <-> ECEF, through GDAL/osr.

    Heights in the LAS files are taken as ellipsoidal (WGS84 or the datum's ellipsoid,
    which for ETRS89/NAD83(2011)-class datums differs from WGS84 by centimetres at most).
    Only the horizontal part of the CRS is used; a compound CRS's vertical part is ignored
    and said so in ``warning``.
    """

    def __init__(self, crs_wkt):
        from osgeo import osr

        from .errors import CrsError

        if not crs_wkt:
            raise CrsError("no CRS: the strips carry none and none was given (use --crs EPSG:XXXX)")
        src = osr.SpatialReference()
        try:
            ok = src.SetFromUserInput(str(crs_wkt))
        except RuntimeError as exc:  # osr raises when exceptions are enabled
            raise CrsError(f"cannot understand the CRS {str(crs_wkt)[:80]!r}: {exc}") from exc
        if ok != 0:
            raise CrsError(f"cannot understand the CRS {str(crs_wkt)[:80]!r}")
        self.warning = None
        if src.IsCompound():
            self.warning = "compound CRS: vertical part ignored, heights taken as ellipsoidal"
            src = src.Clone()
            src.StripVertical()
        src.SetAxisMappingStrategy(osr.OAMS_TRADITIONAL_GIS_ORDER)
        geo = osr.SpatialReference()
        geo.SetWellKnownGeogCS("WGS84")
        geo.SetAxisMappingStrategy(osr.OAMS_TRADITIONAL_GIS_ORDER)
        self.srs = src
        self.wkt = src.ExportToWkt()
        self.is_geographic = bool(src.IsGeographic())
        self._to_geo = osr.CoordinateTransformation(src, geo)
        self._from_geo = osr.CoordinateTransformation(geo, src)

    def to_geodetic(self, x, y):
        """Easting/northing (or lon/lat degrees) to lat, lon in radians."""
        x = np.asarray(x, dtype=float).ravel()
        y = np.asarray(y, dtype=float).ravel()
        if x.size == 0:
            return np.empty(0), np.empty(0)
        pts = np.column_stack([x, y])
        out = np.asarray(self._to_geo.TransformPoints(pts))
        return np.radians(out[:, 1]), np.radians(out[:, 0])

    def from_geodetic(self, lat, lon):
        lat = np.asarray(lat, dtype=float).ravel()
        lon = np.asarray(lon, dtype=float).ravel()
        if lat.size == 0:
            return np.empty(0), np.empty(0)
        pts = np.column_stack([np.degrees(lon), np.degrees(lat)])
        out = np.asarray(self._from_geo.TransformPoints(pts))
        return out[:, 0], out[:, 1]

    def to_ecef(self, x, y, z):
        lat, lon = self.to_geodetic(x, y)
        return geodetic_to_ecef(lat, lon, np.asarray(z, dtype=float).ravel())

    def from_ecef(self, xyz):
        lat, lon, h = ecef_to_geodetic(xyz)
        e, n = self.from_geodetic(lat, lon)
        return e, n, h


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


# --- sensor model ------------------------------------------------------------------
@dataclass
class SensorModel:
    """Mounting, lever arm and the systematic-error parameters, in core units.

    lever_arm: body frame, metres. mounting: R_s^b as (roll, pitch, heading) radians.
    boresight: (omega, phi, kappa) radians. range_bias metres, range_scale unitless,
    scan_angle_bias radians."""

    lever_arm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    mounting: np.ndarray = field(default_factory=lambda: np.zeros(3))
    boresight: np.ndarray = field(default_factory=lambda: np.zeros(3))
    range_bias: float = 0.0
    range_scale: float = 0.0
    scan_angle_bias: float = 0.0

    def __post_init__(self):
        self.lever_arm = np.asarray(self.lever_arm, dtype=float).reshape(3)
        self.mounting = np.asarray(self.mounting, dtype=float).reshape(3)
        self.boresight = np.asarray(self.boresight, dtype=float).reshape(3)
        self.range_bias = float(self.range_bias)
        self.range_scale = float(self.range_scale)
        self.scan_angle_bias = float(self.scan_angle_bias)

    def r_sb(self):
        return rpy_matrix(*self.mounting)

    def r_bore(self):
        return r_bore(*self.boresight)

    def r_scanner_to_body(self):
        """R_bore R_s^b (3, 3)."""
        return self.r_bore() @ self.r_sb()

    def replace(self, **kw):
        return replace(self, **kw)

    @classmethod
    def from_degrees(cls, lever_arm=(0, 0, 0), mounting_deg=(0, 0, 0), boresight_deg=(0, 0, 0),
                     range_bias=0.0, range_scale=0.0, scan_angle_bias_deg=0.0):
        return cls(
            lever_arm=np.asarray(lever_arm, dtype=float),
            mounting=np.radians(np.asarray(mounting_deg, dtype=float)),
            boresight=np.radians(np.asarray(boresight_deg, dtype=float)),
            range_bias=range_bias,
            range_scale=range_scale,
            scan_angle_bias=np.radians(scan_angle_bias_deg),
        )


def scanner_vector(rho, theta):
    """r_s = rho [0, sin(theta), cos(theta)] (N, 3)."""
    rho = np.asarray(rho, dtype=float)
    theta = np.asarray(theta, dtype=float)
    return np.stack([np.zeros_like(rho), rho * np.sin(theta), rho * np.cos(theta)], axis=-1)


def true_range_angle(rho_measured, theta_measured, sensor):
    """Apply the systematic errors: (rho, theta) actually flown along."""
    rho = np.asarray(rho_measured, dtype=float) * (1.0 + sensor.range_scale) + sensor.range_bias
    theta = np.asarray(theta_measured, dtype=float) + sensor.scan_angle_bias
    return rho, theta


def body_vector(rho_measured, theta_measured, sensor):
    """r_b = l_b + R_bore R_s^b r_s(rho, theta) (N, 3)."""
    rho, theta = true_range_angle(rho_measured, theta_measured, sensor)
    rs = scanner_vector(rho, theta)
    return sensor.lever_arm + rs @ sensor.r_scanner_to_body().T


def _apply(r, v):
    """Batched r @ v for r (N,3,3) or (3,3), v (N,3)."""
    if r.ndim == 2:
        return v @ r.T
    return np.einsum("nij,nj->ni", r, v)


def _apply_t(r, v):
    """Batched r^T @ v."""
    if r.ndim == 2:
        return v @ r
    return np.einsum("nji,nj->ni", r, v)


def forward_ecef(pos_ecef, lat, lon, roll, pitch, heading, rho_measured, theta_measured, sensor):
    """Seed eq. 6 in ECEF: p = X + R_n^e R_b^n (l_b + R_bore R_s^b r_s(rho, theta))."""
    rb = body_vector(rho_measured, theta_measured, sensor)
    rn = _apply(r_b2n(roll, pitch, heading), rb)
    return np.asarray(pos_ecef, dtype=float) + _apply(r_n2e(lat, lon), rn)


def inverse_ecef(points_ecef, pos_ecef, lat, lon, roll, pitch, heading, sensor):
    """Invert eq. 6: the measured (rho, theta) and the along-track residual of each point.

    r_b = R_b^n^T R_n^e^T (p - X); u = (R_bore R_s^b)^T (r_b - l_b) is r_s, whose x
    component is zero for consistent data (the along-track residual, metres). Returns
    rho_measured, theta_measured (radians) and the along-track residual; the range
    bias/scale and scan-angle bias of ``sensor`` are removed, so forward_ecef of the
    result gives back the point when the residual is zero."""
    d = np.asarray(points_ecef, dtype=float) - np.asarray(pos_ecef, dtype=float)
    rn = _apply_t(r_n2e(lat, lon), d)
    rb = _apply_t(r_b2n(roll, pitch, heading), rn)
    u = (rb - sensor.lever_arm) @ sensor.r_scanner_to_body()
    along = u[:, 0]
    rho_true = np.hypot(u[:, 1], u[:, 2])
    theta_true = np.arctan2(u[:, 1], u[:, 2])
    rho_measured = (rho_true - sensor.range_bias) / (1.0 + sensor.range_scale)
    theta_measured = theta_true - sensor.scan_angle_bias
    return rho_measured, theta_measured, along
