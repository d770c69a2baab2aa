"""The sensor model and the one geo-referencing model (seed eq. 1 and 6) with its inverse
(docs/CONVENTIONS.md): p_ecef = X_ecef + R_n^e R_b^n (l_b + R_bore R_s^b r_s(rho, theta)).
Angles in radians, lengths in metres."""

from dataclasses import dataclass, field, replace

import numpy as np

from .rotations import r_b2n, r_bore, r_n2e, rpy_matrix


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


def forward(pos, r_nav, roll, pitch, heading, rho_measured, theta_measured, sensor):
    """Seed eq. 6 in any frame F: p = X + R_n^F R_b^n (l_b + R_bore R_s^b r_s(rho, theta)), X in
    F and r_nav = R_n^F (N, 3, 3) or (3, 3): R_n^e for ECEF, R_n^L for a local frame."""
    rb = body_vector(rho_measured, theta_measured, sensor)
    rn = _apply(r_b2n(roll, pitch, heading), rb)
    return np.asarray(pos, dtype=float) + _apply(np.asarray(r_nav, dtype=float), rn)


def forward_ecef(pos_ecef, lat, lon, roll, pitch, heading, rho_measured, theta_measured, sensor):
    """Seed eq. 6 in ECEF: p = X + R_n^e R_b^n (l_b + R_bore R_s^b r_s(rho, theta))."""
    return forward(pos_ecef, r_n2e(lat, lon), roll, pitch, heading, rho_measured, theta_measured, sensor)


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


def _rows(m, x, y, z):
    """The three components of m @ (x, y, z) for a constant (3, 3) m (zero entries skipped;
    a row with a single unit entry returns that input array itself)."""
    out = []
    for row in np.asarray(m, dtype=float):
        acc = None
        for c, v in zip(row, (x, y, z)):
            if c == 0.0:
                continue
            term = v if c == 1.0 else c * v
            acc = term if acc is None else acc + term
        out.append(np.zeros_like(x) if acc is None else acc)
    return out


def _fma(a, x, b, y):
    """a * x + b * y with one temporary."""
    r = a * x
    r += b * y
    return r


def _fms(a, x, b, y):
    """a * x - b * y with one temporary."""
    r = a * x
    r -= b * y
    return r


def reapply_shift(points_ecef, pos_ecef, lat, lon, roll, pitch, heading, sensor_old, sensor_new,
                  corrected=None):
    """p_new - p (N, 3) for points p geo-referenced with ``sensor_old``: each point inverted
    into its measured range, scan angle and along-track residual (as :func:`inverse_ecef`)
    and geo-referenced again with ``sensor_new`` (as :func:`forward_ecef`), the residual
    kept along the new scanner x axis.

    ``corrected``: None, or the corrected trajectory of the new geo-referencing as
    (position offset (N, 3) ECEF metres, d_roll, d_pitch, d_heading (N,) radians) added to the
    recorded trajectory (docs/CONVENTIONS.md, Trajectory corrections; R_n^e stays the
    recorded position's).

    One pass over (N,) component arrays: R_b^e = R_n^e R_z R_y R_x is applied factor by
    factor, both ways, from ten sines/cosines per point; the new scanner vector comes from
    the old one without trigonometry (rho' = alpha rho + beta, theta' = theta + dtheta).
    With sensor_new == sensor_old the shift is zero to 1e-12 m."""
    p = np.asarray(points_ecef, dtype=float).reshape(-1, 3)
    x0 = np.asarray(pos_ecef, dtype=float).reshape(-1, 3)
    d0, d1, d2 = (p[:, k] - x0[:, k] for k in range(3))
    (sl, cl), (so, co), (sh, ch), (sp, cp), (sr, cr) = (
        (np.sin(a), np.cos(a)) for a in (np.asarray(v, dtype=float).ravel() for v in (lat, lon, heading, pitch, roll)))
    # ECEF -> NED -> body: R_x^T R_y^T R_z^T R_n^e^T
    a = _fma(co, d0, so, d1)
    dn = _fms(cl, d2, sl, a)
    de = _fms(co, d1, so, d0)
    dd = _fma(cl, a, sl, d2)
    dd *= -1.0
    x1 = _fma(ch, dn, sh, de)
    y1 = _fms(ch, de, sh, dn)
    bx = _fms(cp, x1, sp, dd)
    z2 = _fma(sp, x1, cp, dd)
    by = _fma(cr, y1, sr, z2)
    bz = _fms(cr, z2, sr, y1)
    # body -> old scanner frame: v = (R_bore R_s^b)^T (r_b - l_b); v_x is the along-track residual
    lo, ln = sensor_old.lever_arm, sensor_new.lever_arm
    vx, vy, vz = _rows(sensor_old.r_scanner_to_body().T, bx - lo[0], by - lo[1], bz - lo[2])
    # the new range/angle from the true old ones: rho' = alpha rho + beta, theta' = theta + dtheta
    alpha = (1.0 + sensor_new.range_scale) / (1.0 + sensor_old.range_scale)
    beta = sensor_new.range_bias - alpha * sensor_old.range_bias
    dth = sensor_new.scan_angle_bias - sensor_old.scan_angle_bias
    k = alpha
    if beta != 0.0:
        r = vy * vy
        r += vz * vz
        np.sqrt(r, out=r)
        np.maximum(r, 1e-9, out=r)
        k = np.divide(beta, r, out=r)
        k += alpha
    if dth != 0.0:
        c, s = np.cos(dth), np.sin(dth)
        vy, vz = _fma(c, vy, s, vz), _fms(c, vz, s, vy)
    if not (np.isscalar(k) and k == 1.0):
        vy, vz = k * vy, k * vz
    # new body vector minus the old one, then body -> NED -> ECEF: R_n^e R_z R_y R_x
    nx, ny, nz = _rows(sensor_new.r_scanner_to_body(), vx, vy, vz)
    if corrected is not None:
        return _corrected_shift(d0, d1, d2, (sl, cl), (so, co), roll, pitch, heading, nx + ln[0], ny + ln[1],
                                nz + ln[2], corrected)
    gx = nx - bx
    gx += ln[0]
    gy = ny - by
    gy += ln[1]
    gz = nz - bz
    gz += ln[2]
    out = np.empty((p.shape[0], 3))
    out[:, 0], out[:, 1], out[:, 2] = _body_to_ecef(gx, gy, gz, (sr, cr), (sp, cp), (sh, ch), (sl, cl), (so, co))
    return out


def _body_to_ecef(gx, gy, gz, roll_sc, pitch_sc, heading_sc, lat_sc, lon_sc):
    """R_n^e R_z R_y R_x (gx, gy, gz), factor by factor from the (sin, cos) pairs."""
    (sr, cr), (sp, cp), (sh, ch), (sl, cl), (so, co) = roll_sc, pitch_sc, heading_sc, lat_sc, lon_sc
    y3 = _fms(cr, gy, sr, gz)
    z3 = _fma(sr, gy, cr, gz)
    x4 = _fma(cp, gx, sp, z3)
    z4 = _fms(cp, z3, sp, gx)
    n5 = _fms(ch, x4, sh, y3)
    e5 = _fma(sh, x4, ch, y3)
    r = _fma(sl, n5, cl, z4)
    r *= -1.0
    return co * r - so * e5, so * r + co * e5, cl * n5 - sl * z4


def _corrected_shift(d0, d1, d2, lat_sc, lon_sc, roll, pitch, heading, gx, gy, gz, corrected):
    """reapply_shift's last step with a corrected trajectory: p_new - p = dX + R_b^e(att + datt)
    b_new - (p - X), b_new the new body vector (gx, gy, gz)."""
    dpos, droll, dpitch, dheading = corrected
    (sh, ch), (sp, cp), (sr, cr) = (
        (np.sin(a), np.cos(a)) for a in (np.asarray(v, dtype=float).ravel() + np.asarray(dv, dtype=float).ravel()
                                         for v, dv in ((heading, dheading), (pitch, dpitch), (roll, droll))))
    ex, ey, ez = _body_to_ecef(gx, gy, gz, (sr, cr), (sp, cp), (sh, ch), lat_sc, lon_sc)
    dpos = np.asarray(dpos, dtype=float).reshape(-1, 3)
    out = np.empty((d0.shape[0], 3))
    out[:, 0] = ex - d0 + dpos[:, 0]
    out[:, 1] = ey - d1 + dpos[:, 1]
    out[:, 2] = ez - d2 + dpos[:, 2]
    return out
