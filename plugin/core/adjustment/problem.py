"""The adjustment's data model: the problem, its parameters and options, and the result."""

import math
from dataclasses import dataclass, field

import numpy as np

from ..config import PARAMETERS
from ..geo.sensor import SensorModel
from ..planes.check import FLAT_SLOPE_DEG

#: the eight observations of a point, in the columns of A
OBSERVATIONS = ("position_n", "position_e", "position_d", "roll", "pitch", "heading", "range", "scan_angle")
#: rejection reason codes in AdjustmentResult.rejection_reason
REJECTION_REASONS = ("", "w-test", "plane/strip mismatch", "plane dropped")
SIGMA_KEYS = ("position_h", "position_v", "roll_pitch", "heading", "range", "scan_angle")
#: optional per-pulse (white) trajectory noise; with them the SIGMA_KEYS' trajectory part is the
#: strip-constant trajectory accuracy, the prior of the strip offsets
NOISE_KEYS = ("position_noise", "attitude_noise")
_ANGLES = ("boresight_roll", "boresight_pitch", "boresight_heading", "scan_angle_bias")
#: user-boundary keys and factors core -> user of parameters_json()
_JSON = {
    "boresight_roll": ("boresight_roll_deg", 180 / math.pi), "boresight_pitch": ("boresight_pitch_deg", 180 / math.pi),
    "boresight_heading": ("boresight_heading_deg", 180 / math.pi), "range_bias": ("range_bias_m", 1.0),
    "scan_angle_bias": ("scan_angle_bias_deg", 180 / math.pi), "lever_x": ("lever_x_m", 1.0),
    "lever_y": ("lever_y_m", 1.0), "lever_z": ("lever_z_m", 1.0), "range_scale": ("range_scale", 1.0),
}
#: which parameter of a degenerate combination to fix first
_FIX_PREFERENCE = ("scan_angle_bias", "range_scale", "lever_z", "lever_y", "lever_x", "range_bias",
                   "boresight_heading", "boresight_pitch", "boresight_roll")
#: strip offset components: 0-2 position (frame L), 3-5 attitude (roll, pitch, heading)
_OFFSET_COMPONENTS = {"none": (), "z": (2,), "xyz": (0, 1, 2), "full": (0, 1, 2, 3, 4, 5)}
_OFFSET_NAMES = ("strip_dx", "strip_dy", "strip_dz", "strip_droll", "strip_dpitch", "strip_dheading")


# --- the public data model -------------------------------------------------------------
@dataclass
class ParamSpec:
    """One calibration parameter: "free", "fixed" (at value) or "prior" (value, sigma); core units.
    value None = the a priori value of the problem's sensor."""

    mode: str = "free"
    value: float | None = None
    sigma: float | None = None


@dataclass
class PlaneInit:
    """Start values of a plane in frame L (n . p + d = 0, unit normal pointing up).
    control None: tie plane; {"fixed": bool, "sigma_angle": rad, "sigma_d": m}: control plane."""

    normal: np.ndarray
    d: float
    control: dict | None = None
    plane_id: int = 0


@dataclass
class AdjustmentProblem:
    """Everything the adjustment needs, per point (N) in frame L; see the module docstring.
    params: {name: ParamSpec}; a missing name takes config.DEFAULT_ESTIMATE's mode.
    strip_offsets: none | z | xyz | full (xyz and roll, pitch, heading offsets per strip).
    sigmas: SIGMA_KEYS, optionally NOISE_KEYS. Without the noise keys the trajectory sigmas are
    the per-pulse sigmas of the observations. With them, the noise keys are the per-pulse
    sigmas and the trajectory sigmas the strip-constant accuracy: the priors of the strip
    offsets. strip_offsets_free: None = free without the noise keys, weighted with them."""

    sensor: SensorModel
    pos: np.ndarray
    r_nl: np.ndarray
    roll: np.ndarray
    pitch: np.ndarray
    heading: np.ndarray
    rho: np.ndarray
    theta: np.ndarray
    strip: np.ndarray
    plane: np.ndarray
    planes: list
    sigmas: dict
    params: dict
    strip_offsets: str = "z"
    n_strips: int | None = None
    point_id: np.ndarray | None = None
    strip_names: list | None = None
    strip_offsets_free: bool | None = None


@dataclass
class AdjustOptions:
    """tolerance: see the module docstring (corrections < sqrt(tolerance) sigma and relative
    change of v^T P v < tolerance). alpha: w-tests of points; alpha_group: w-tests of (plane,
    strip) groups and the planes' variance tests (stricter: a false alarm there discards a whole
    group); alpha_global: chi-square test of sigma0 and parameter significance.
    condition_limit / max_sigma_m: a combination of calibration parameters counts as not
    determinable when the eigenvalue ratio of the reduced normal matrix exceeds condition_limit
    or its predicted sigma, expressed as a displacement at the median range (angles x range),
    exceeds max_sigma_m metres. flat_slope_limit (rad): below it for every plane the terrain is
    flat. rejection_ratio: the batch size of a snooping round (see the module docstring)."""

    max_iterations: int = 20
    tolerance: float = 1e-10
    snooping: bool = True
    alpha: float = 0.001
    max_rejection_rounds: int = 10
    correlation_limit: float = 0.9
    condition_limit: float = 1e10
    alpha_global: float = 0.05
    alpha_group: float = 1e-5
    rejection_ratio: float = 0.5
    max_sigma_m: float = 0.1
    flat_slope_limit: float = math.radians(FLAT_SLOPE_DEG)
    min_plane_points: int = 4
    min_planes: int = 3


@dataclass
class Estimability:
    """What the geometry can determine, at the start values (sigma0 = 1, core units)."""

    candidates: list            # parameters asked for (free or prior)
    estimable: list             # those that will be estimated
    not_determinable: dict      # name -> reason (these are fixed)
    user_fixed: dict            # name -> reason
    degeneracy: dict | None     # the roll / scan-angle offset degree of freedom
    eigenvalues: np.ndarray     # reduced normal matrix of the candidates, metres-equivalent units
    eigenvectors: np.ndarray    # columns, over `candidates`
    condition: float            # of all candidates (inf when degenerate)
    condition_estimable: float  # of the estimable ones
    rank: int
    weak_directions: list       # [{"sigma_m", "composition": {name: component}}], weakest first
    predicted_sigmas: dict      # estimable name -> sigma (core units)
    correlation: np.ndarray     # over `estimable`
    high_correlations: list     # [(a, b, r)] with |r| > correlation_limit
    messages: list = field(default_factory=list)
    flat_terrain: bool = False

    def to_dict(self):
        return {
            "candidates": list(self.candidates), "estimable": list(self.estimable),
            "not_determinable": dict(self.not_determinable), "user_fixed": dict(self.user_fixed),
            "degeneracy": self.degeneracy, "eigenvalues": [float(v) for v in self.eigenvalues],
            "condition": _finite_or_none(self.condition),
            "condition_estimable": _finite_or_none(self.condition_estimable), "rank": int(self.rank),
            "weak_directions": self.weak_directions,
            "predicted_sigmas": {k: float(v) for k, v in self.predicted_sigmas.items()},
            "correlation": {"names": list(self.estimable), "matrix": np.round(self.correlation, 6).tolist()},
            "high_correlations": [[a, b, float(r)] for a, b, r in self.high_correlations],
            "messages": list(self.messages), "flat_terrain": bool(self.flat_terrain),
        }


@dataclass
class AdjustmentResult:
    """The estimates and every statistic; per-point arrays in the problem's point order.

    values/sigmas: core units, over `names` (estimated calibration parameters and strip offsets).
    strip_offsets (n_strips, 3): position offsets in frame L (m); strip_attitude_offsets
    (n_strips, 3): roll, pitch, heading offsets (rad) of strip_offsets "full"; zero when not estimated.
    residual: condition residual e_i = -A_i v_i (m; for rejected points the misclosure with their
    own observations); w: normalised residual; redundancy: r_i (NaN for rejected points);
    rejection_round: 0 = kept, k = rejected in round k; rejection_reason: REJECTION_REASONS code.
    history: one dict per iteration, in order over all snooping rounds: round (0 = before any
    rejection), iteration (from 1 in each round), max_correction_sigma (largest |correction| /
    its sigma), sigma0 and vtpv after the iteration, seconds (wall time of the iteration's
    linearisation, reduction, solve and update; the statistics after it are not included).
    """

    names: list
    values: dict
    sigmas: dict
    apriori: dict
    sensor: SensorModel
    fixed: dict
    strip_offsets: np.ndarray
    strip_offset_sigmas: np.ndarray
    strip_attitude_offsets: np.ndarray
    strip_attitude_offset_sigmas: np.ndarray
    strip_offsets_weighted: bool
    sigma0: float
    dof: int
    chi2: dict
    covariance: np.ndarray
    correlation: np.ndarray
    tests: dict
    iterations: int
    converged: bool
    history: list
    plane_ids: list
    plane_normals: np.ndarray
    plane_d: np.ndarray
    plane_sigma_angle: np.ndarray
    plane_sigma_d: np.ndarray
    residual: np.ndarray
    w: np.ndarray
    redundancy: np.ndarray
    rejected: np.ndarray
    rejection_round: np.ndarray
    rejection_reason: np.ndarray
    point_id: np.ndarray
    plane_tests: list
    group_tests: list
    warnings: list
    estimability: Estimability
    n_points: int
    n_planes: int
    n_rejected: int
    rounds: int
    strip_names: list
    point_plane: np.ndarray
    point_strip: np.ndarray
    notes: list = field(default_factory=list)

    def parameters_json(self):
        """All nine calibration parameters at the user boundary (degrees / metres)."""
        out = {}
        for name in PARAMETERS:
            key, f = _JSON[name]
            fixed = name in self.fixed
            sig = None if fixed else float(self.sigmas[name]) * f
            t = None if fixed else float(self.tests[name]["t"])
            out[key] = {
                "value": float(_param_value(self.sensor, name)) * f,
                "sigma": sig,
                "apriori": float(self.apriori[name]) * f,
                "fixed": fixed,
                "reason": self.fixed.get(name),
                "t": t,
                "significant": None if fixed else bool(self.tests[name]["significant"]),
            }
        return out

    def rejected_points(self):
        """One dict per rejected point: id, plane id, strip, residual, w, round, reason."""
        idx = np.flatnonzero(self.rejected)
        return [{"point_id": int(self.point_id[i]), "plane_id": int(self.plane_ids[self.point_plane[i]]),
                 "strip": int(self.point_strip[i]), "residual_m": float(self.residual[i]),
                 "w": _finite_or_none(self.w[i]), "round": int(self.rejection_round[i]),
                 "reason": REJECTION_REASONS[int(self.rejection_reason[i])]} for i in idx]

    def to_dict(self):
        """A JSON-able summary (no per-point arrays except the rejected points)."""
        return {
            "parameters": self.parameters_json(),
            "estimated": {n: {"value": float(self.values[n]), "sigma": float(self.sigmas[n])} for n in self.names},
            "fixed": dict(self.fixed),
            "strip_offsets_m": {"names": list(self.strip_names), "values": self.strip_offsets.tolist(),
                                "sigmas": self.strip_offset_sigmas.tolist(), "weighted": bool(self.strip_offsets_weighted)},
            "strip_attitude_offsets_deg": {"values": np.degrees(self.strip_attitude_offsets).tolist(),
                                           "sigmas": np.degrees(self.strip_attitude_offset_sigmas).tolist()},
            "sigma0": float(self.sigma0), "dof": int(self.dof), "chi2": dict(self.chi2),
            "correlation": {"names": list(self.names), "matrix": np.round(self.correlation, 6).tolist()},
            "high_correlations": _high_correlations(self.names, self.correlation, 0.9),
            "iterations": int(self.iterations), "converged": bool(self.converged), "rounds": int(self.rounds),
            "history": self.history,
            "n_points": int(self.n_points), "n_planes": int(self.n_planes), "n_rejected": int(self.n_rejected),
            "planes": self.plane_tests, "plane_strip_tests": self.group_tests,
            "rejected_points": self.rejected_points(),
            "estimability": self.estimability.to_dict(),
            "warnings": list(self.warnings), "notes": list(self.notes),
        }


def _finite_or_none(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _high_correlations(names, corr, limit):
    out = []
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            if abs(corr[a, b]) > limit:
                out.append([names[a], names[b], float(corr[a, b])])
    return out


def _param_value(sensor, name):
    return _sensor_vector(sensor)[PARAMETERS.index(name)]


def _sensor_vector(s):
    """PARAMETERS order: omega, phi, kappa, range_bias, scan_angle_bias, lever x/y/z, range_scale."""
    return np.array([s.boresight[0], s.boresight[1], s.boresight[2], s.range_bias, s.scan_angle_bias,
                     s.lever_arm[0], s.lever_arm[1], s.lever_arm[2], s.range_scale], dtype=float)


def _vector_sensor(x, mounting):
    return SensorModel(lever_arm=x[5:8].copy(), mounting=np.array(mounting, dtype=float),
                       boresight=x[0:3].copy(), range_bias=x[3], range_scale=x[8], scan_angle_bias=x[4])


def plane_basis(normals):
    """Orthonormal tangent vectors e1, e2 (each (J, 3)) of unit normals (J, 3), n = e1 x e2."""
    n = np.atleast_2d(np.asarray(normals, dtype=float))
    a = np.zeros_like(n)
    a[np.arange(len(n)), np.argmin(np.abs(n), axis=1)] = 1.0
    e1 = np.cross(a, n)
    e1 /= np.linalg.norm(e1, axis=1)[:, None]
    return e1, np.cross(n, e1)
