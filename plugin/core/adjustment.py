"""Gauss-Helmert adjustment of the calibration on tie planes (seed eq. 5-10), with statistics,
data snooping and an estimability check.

Model (docs/CONVENTIONS.md). Point i of strip k on plane j gives the condition

    f_i = n_j . p_i + d_j = 0,
    p_i = pos_i + t_k + R_n^L_i R_b^n(roll + dr_k, pitch + dp_k, heading + dh_k) (l_b + R_bore R_s^b r_s(rho', theta')),
    rho' = rho (1 + range_scale) + range_bias,  theta' = theta + scan_angle_bias.

Observations per point (8, uncorrelated): a position perturbation in the aircraft's NED frame
(sigmas h, h, v), roll, pitch, heading, range, scan angle (sigmas: see AdjustmentProblem). ``A = df/dl`` is one analytic row
per point, so ``A Cvv A^T`` is diagonal (q_i). Unknowns: the free calibration parameters, the
per-strip trajectory offsets t_k (frame L, nuisance) and three parameters per plane.

Plane parametrisation (minimal, the unit length holds exactly): about the current normal n
with an orthonormal tangent basis (e1, e2) (:func:`plane_basis`), the unknowns are two tangent
rotations (a, b) and d' = d + n . c_j, the plane's offset at the fixed centroid c_j of its
points: ``f = n(a, b) . (p - c_j) + d'`` with ``n(a, b) = (n + a e1 + b e2) / |.|``. After each
iteration the normal is renormalised and (a, b) restart at zero.

Solution. Linearised at the current observations l^ = l0 + v^ and parameters,
``A v + B dx + w = 0`` with the rigorous misclosure ``w = f(l^, x^) + A (l0 - l^)``;
``min v^T P v`` gives the normal equations ``B^T W B dx = -B^T W w`` (W = diag(1/q_i)), plus
the priors on calibration parameters and the weighted control planes as pseudo-observations.
The plane unknowns are eliminated plane by plane (Schur complement, 3x3 blocks). The points are
sorted by (plane, strip) group once; every sum is a contiguous ``np.add.reduceat`` per group, so
one iteration costs O(N) and memory stays linear (no N x N or (N, 3, 3) arrays). Then
``v = -Cvv A^T W (B dx + w)``, re-linearise, repeat. Converged when every correction is below
sqrt(tolerance) times its standard deviation and v^T P v changed by less than tolerance
(relative) - defaults 1e-5 sigma and 1e-10.

Strip offsets (strip_offsets none | z | xyz | full): constant trajectory errors per strip,
position (frame L) and, with "full", roll/pitch/heading added to the strip's attitude (their B
columns are A's attitude columns). Weighted (the trajectory accuracy sigmas as priors, when the
per-pulse noise sigmas are given) or free. A bore-sight angle and the same attitude offset on
every strip are one effect: with weighted offsets the bore-sight is separated through the
priors (its sigma reflects the trajectory accuracy), with free attitude offsets it is not
determinable (reported).

Datum of free offsets. Tie planes float. A common shift of all strip offsets is absorbed by the
tie planes' d: for every group of strips connected through tie planes, the position directions
that no control plane fixes are constrained to a zero *sum* (the offsets are relative to the
block mean). Free offset combinations the planes cannot see (e.g. horizontal offsets over flat
terrain) are constrained to zero too, with a message. Weighted offsets need no datum.

Range bias without control: a range bias moves every point along its ray; the common part is
absorbed by the tie planes and the strip height offsets, only the "smile" d_rho (1 - cos theta)
and a small cross-track scale remain. Per-strip height offsets remove most of the sensitivity
to trajectory height errors; control planes fix the level.

Estimability (at the start values, before iterating): (1) the roll / scan-angle offset: with
R_s^b e_x = +-e_x, R_x(omega) r_s(theta) = r_s(theta - omega) exactly, one degree of freedom;
unless one of them has a prior, the scan-angle offset is fixed at its a priori value and the roll
absorbs it (only omega - scan_angle_bias is determined). (2) Flat terrain (every plane below
flat_slope_limit): bore-sight pitch and heading are fixed. (3) The reduced normal matrix of the
calibration parameters (planes and strip offsets eliminated), scaled to metres at the median
range: while its weakest eigen-direction is (nearly) singular or has a predicted sigma above
max_sigma_m, the dominant free parameter of that direction is fixed with the reason; directions
carried by priors are kept. Correlations above correlation_limit are reported.

Statistics: sigma0^2 = v^T P v / dof (eq. 9, priors and control pseudo-observations included),
two-sided chi-square test against 1; Dxx = sigma0^2 Qxx (eq. 10); redundancy numbers
r_i = 1 - p_i B_i Q B_i^T (B_i with the point's plane columns, the plane blocks of Q from the
Schur elimination); Baarda's w-test w_i = e_i / (sigma0_apriori sqrt(q_ee,i)) with e_i = -A_i v_i.
Each (plane, strip) group gets the w-test of a common shift of its points along the normal (the
hypothesis "this strip's part of the plane does not match"), at the stricter level alpha_group.
Data snooping, per round: the hypothesis type with the largest |w| wins (Baarda): either the
groups with |w| > max(critical, rejection_ratio * max group |w|), one per plane, or the points
with |w| > max(critical, rejection_ratio * max point |w|); re-adjust; repeat until nothing
exceeds its critical value or max_rejection_rounds. Snooping truncates the w's at +-k, so the
chi-square test compares v^T P v / c with c = E[w^2 | |w| < k] / (1 - alpha).
"""

import math
import time
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from .config import DEFAULT_ESTIMATE, PARAMETERS
from .errors import AdjustmentError, ConfigError
from .georeferencing import SensorModel, r_bore, rpy_matrix
from .planes import FLAT_SLOPE_DEG   # one limit for "flat" in the geometry check and here
from .progress import ensure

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


# --- validation and set-up -------------------------------------------------------------
def _float_array(name, value, shape):
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise AdjustmentError(f"problem.{name}: not a numeric array ({exc})") from None
    if a.ndim != len(shape) or any(s is not None and a.shape[i] != s for i, s in enumerate(shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise AdjustmentError(f"problem.{name}: shape {a.shape}, expected {want}")
    bad = ~np.isfinite(a)
    if bad.any():
        i = int(np.flatnonzero(bad.reshape(a.shape[0], -1).any(axis=1))[0])
        raise AdjustmentError(f"problem.{name}: non-finite value at point {i} ({a[i]!r}); remove or repair it")
    return a


def _int_array(name, value, n, upper):
    a = np.asarray(value)
    if a.shape != (n,):
        raise AdjustmentError(f"problem.{name}: shape {a.shape}, expected ({n},)")
    if a.dtype.kind not in "iu":
        if a.dtype.kind != "f" or not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
            raise AdjustmentError(f"problem.{name}: expected integer indices, got dtype {a.dtype}")
    a = a.astype(np.int64)
    bad = (a < 0) | (a >= upper)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise AdjustmentError(f"problem.{name}[{i}] = {a[i]} is outside 0..{upper - 1}")
    return a


def _check_options(o):
    if not isinstance(o, AdjustOptions):
        raise AdjustmentError(f"options: expected AdjustOptions, got {type(o).__name__}")
    if not isinstance(o.max_iterations, int) or o.max_iterations < 1:
        raise ConfigError("adjustment.max_iterations", f"expected an integer >= 1, got {o.max_iterations!r}")
    for key, v, lo, hi in (("alpha", o.alpha, 0.0, 0.5), ("alpha_global", o.alpha_global, 0.0, 0.5),
                           ("rejection_ratio", o.rejection_ratio, 0.0, 1.0),
                           ("correlation_limit", o.correlation_limit, 0.0, 1.0)):
        if not (isinstance(v, (int, float)) and lo < v <= hi):
            raise ConfigError(f"adjustment.{key}", f"{v!r} is outside ({lo}, {hi}]")
    if not (o.tolerance >= 0 and math.isfinite(o.tolerance)):
        raise ConfigError("adjustment.tolerance", f"expected a finite number >= 0, got {o.tolerance!r}")
    if not isinstance(o.max_rejection_rounds, int) or o.max_rejection_rounds < 0:
        raise ConfigError("adjustment.max_rejection_rounds", f"expected an integer >= 0, got {o.max_rejection_rounds!r}")


def _prepare(problem, options):
    """Validate the problem (before any iteration) and return the internal data D."""
    _check_options(options)
    P = problem
    if not isinstance(P, AdjustmentProblem):
        raise AdjustmentError(f"expected an AdjustmentProblem, got {type(P).__name__}")
    if not isinstance(P.sensor, SensorModel):
        raise AdjustmentError(f"problem.sensor: expected a SensorModel, got {type(P.sensor).__name__}")
    pos = _float_array("pos", P.pos, (None, 3))
    n = pos.shape[0]
    if n == 0:
        raise AdjustmentError("problem.pos: no points; the adjustment needs points on planes")
    r_nl = _float_array("r_nl", P.r_nl, (n, 3, 3))
    orth = np.zeros(n)
    for a in range(3):
        for b in range(a, 3):
            dot = r_nl[:, a, 0] * r_nl[:, b, 0] + r_nl[:, a, 1] * r_nl[:, b, 1] + r_nl[:, a, 2] * r_nl[:, b, 2]
            np.maximum(orth, np.abs(dot - (a == b)), out=orth)
    if orth.max() > 1e-6:
        i = int(np.argmax(orth))
        raise AdjustmentError(f"problem.r_nl[{i}] is not a rotation (|R R^T - I| = {orth[i]:.3g})")
    D = SimpleNamespace(n=n)   # D.rnl row 3 k + m = r_nl[:, k, m]
    D.pos = np.ascontiguousarray(pos.T)
    D.att = np.vstack([_float_array(k, getattr(P, k), (n,)) for k in ("roll", "pitch", "heading")])
    D.rho = _float_array("rho", P.rho, (n,))
    D.theta = _float_array("theta", P.theta, (n,))
    if np.any(D.rho <= 0):
        i = int(np.flatnonzero(D.rho <= 0)[0])
        raise AdjustmentError(f"problem.rho[{i}] = {D.rho[i]} m: ranges must be positive")
    planes = list(P.planes) if P.planes is not None else []
    if len(planes) < options.min_planes:
        raise AdjustmentError(f"problem.planes: {len(planes)} planes, at least {options.min_planes} "
                              "of different orientations are needed")
    if P.n_strips is not None and (not isinstance(P.n_strips, (int, np.integer)) or P.n_strips < 1):
        raise AdjustmentError(f"problem.n_strips = {P.n_strips!r}: expected a positive integer")
    strip_raw = np.asarray(P.strip)
    upper = int(P.n_strips) if P.n_strips is not None else (int(np.max(strip_raw)) + 1 if strip_raw.size else 1)
    D.strip = _int_array("strip", P.strip, n, upper)
    D.plane = _int_array("plane", P.plane, n, len(planes))
    S = D.n_strips = upper
    J = D.n_planes = len(planes)
    D.normals = np.empty((J, 3))
    D.d = np.empty(J)
    D.kind = np.zeros(J, dtype=np.int8)         # 0 tie, 1 weighted control, 2 fixed control
    D.ctrl_sigma = np.zeros((J, 2))
    D.plane_ids = []
    for j, pl in enumerate(planes):
        if not isinstance(pl, PlaneInit):
            raise AdjustmentError(f"problem.planes[{j}]: expected a PlaneInit, got {type(pl).__name__}")
        nv = np.asarray(pl.normal, dtype=float)
        if nv.shape != (3,) or not np.all(np.isfinite(nv)) or abs(np.linalg.norm(nv) - 1) > 1e-6:
            raise AdjustmentError(f"plane {pl.plane_id}: normal {pl.normal!r} is not a finite unit vector (3,)")
        if not math.isfinite(float(pl.d)):
            raise AdjustmentError(f"plane {pl.plane_id}: d = {pl.d!r} is not finite")
        D.normals[j] = nv / np.linalg.norm(nv)
        D.d[j] = float(pl.d)
        D.plane_ids.append(int(pl.plane_id))
        if pl.control is not None:
            c = pl.control
            if not isinstance(c, dict):
                raise AdjustmentError(f"plane {pl.plane_id}: control must be a dict or None, got {c!r}")
            if c.get("fixed", False):
                D.kind[j] = 2
            else:
                sa, sd = c.get("sigma_angle"), c.get("sigma_d")
                for key, v in (("sigma_angle", sa), ("sigma_d", sd)):
                    if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                        raise AdjustmentError(f"plane {pl.plane_id}: weighted control needs {key} > 0 "
                                              f"(core units), got {v!r}")
                D.kind[j] = 1
                D.ctrl_sigma[j] = (sa, sd)
    counts = np.bincount(D.plane, minlength=J)
    few = np.flatnonzero(counts < options.min_plane_points)
    if few.size:
        j = int(few[0])
        raise AdjustmentError(f"plane {D.plane_ids[j]}: {counts[j]} points, each plane needs at least "
                              f"{options.min_plane_points} ({few.size} planes below)")
    sig = P.sigmas if isinstance(P.sigmas, dict) else {}
    unknown = set(sig) - set(SIGMA_KEYS) - set(NOISE_KEYS)
    if unknown:
        raise AdjustmentError(f"problem.sigmas: unknown key(s) {sorted(unknown)}; known: "
                              f"{', '.join(SIGMA_KEYS + NOISE_KEYS)}")
    vals = {}
    for k in SIGMA_KEYS + NOISE_KEYS:
        v = sig.get(k)
        if v is None and k in NOISE_KEYS:
            continue
        if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise AdjustmentError(f"problem.sigmas[{k!r}] = {v!r}: expected a finite number > 0 "
                                  f"(keys {', '.join(SIGMA_KEYS)}, optional {', '.join(NOISE_KEYS)}; metres and radians)")
        vals[k] = float(v)
    if (NOISE_KEYS[0] in vals) != (NOISE_KEYS[1] in vals):
        raise AdjustmentError(f"problem.sigmas: give both {NOISE_KEYS[0]!r} and {NOISE_KEYS[1]!r} or neither")
    trajectory = np.array([vals["position_h"], vals["position_h"], vals["position_v"],
                           vals["roll_pitch"], vals["roll_pitch"], vals["heading"]])
    noise = NOISE_KEYS[0] in vals
    per_pulse = (np.array([vals["position_noise"]] * 3 + [vals["attitude_noise"]] * 3) if noise else trajectory)
    D.var = np.concatenate([per_pulse, [vals["range"], vals["scan_angle"]]]) ** 2
    if P.strip_offsets not in _OFFSET_COMPONENTS:
        raise ConfigError("strip_offsets", f"{P.strip_offsets!r} is not one of {', '.join(_OFFSET_COMPONENTS)}")
    D.ocomps = _OFFSET_COMPONENTS[P.strip_offsets]
    D.comps = tuple(c for c in D.ocomps if c < 3)      # position components
    D.acomps = tuple(c - 3 for c in D.ocomps if c >= 3)  # attitude components
    free = P.strip_offsets_free
    if free not in (None, True, False):
        raise ConfigError("strip_offsets_free", f"expected true, false or None, got {free!r}")
    D.offsets_free = (not noise) if free is None else bool(free)
    D.off_sigma = None if D.offsets_free else trajectory[list(D.ocomps)]
    # parameters
    params = P.params if P.params is not None else {}
    if not isinstance(params, dict):
        raise ConfigError("estimate", f"expected a dict of ParamSpec, got {type(params).__name__}")
    for name in params:
        if name not in PARAMETERS:
            raise ConfigError(f"estimate.{name}", f"unknown parameter; known: {', '.join(PARAMETERS)}")
    D.apriori = _sensor_vector(P.sensor)
    D.mounting = P.sensor.mounting.copy()
    D.rsb = rpy_matrix(*D.mounting)
    D.mode, D.prior, D.prior_sigma = [], np.zeros(9), np.zeros(9)
    x0 = D.apriori.copy()
    for i, name in enumerate(PARAMETERS):
        spec = params.get(name, ParamSpec(mode=DEFAULT_ESTIMATE[name]))
        if isinstance(spec, str):
            spec = ParamSpec(mode=spec)
        if not isinstance(spec, ParamSpec) or spec.mode not in ("free", "fixed", "prior"):
            raise ConfigError(f"estimate.{name}", f"expected ParamSpec with mode free, fixed or prior, got {spec!r}")
        if spec.value is not None and not (isinstance(spec.value, (int, float, np.floating)) and math.isfinite(spec.value)):
            raise ConfigError(f"estimate.{name}", f"value {spec.value!r} is not a finite number")
        if spec.mode == "prior":
            if not (isinstance(spec.sigma, (int, float, np.floating)) and math.isfinite(spec.sigma) and spec.sigma > 0):
                raise ConfigError(f"estimate.{name}", f"a prior needs sigma > 0 (core units), got {spec.sigma!r}")
            D.prior[i] = D.apriori[i] if spec.value is None else float(spec.value)
            D.prior_sigma[i] = float(spec.sigma)
        if spec.mode == "fixed" and spec.value is not None:
            x0[i] = float(spec.value)
        D.mode.append(spec.mode)
    D.x0 = x0
    if P.point_id is None:
        D.point_id = np.arange(n, dtype=np.int64)
    else:
        pid = np.asarray(P.point_id)
        if pid.shape != (n,):
            raise AdjustmentError(f"problem.point_id: shape {pid.shape}, expected ({n},)")
        D.point_id = pid
    if P.strip_names is None:
        D.strip_names = [f"strip {k}" for k in range(S)]
    else:
        if len(P.strip_names) != S:
            raise AdjustmentError(f"problem.strip_names: {len(P.strip_names)} names for {S} strips")
        D.strip_names = [str(s) for s in P.strip_names]
    # sort the points by (plane, strip) group: group sums are contiguous, group values repeat
    key = D.plane * S + D.strip
    order = np.argsort(key, kind="stable")
    D.order = order
    key = key[order]
    D.pos, D.rnl, D.att = D.pos[:, order], np.ascontiguousarray(r_nl.reshape(n, 9)[order].T), D.att[:, order]
    D.rho, D.theta, D.strip, D.plane, D.point_id = (a[order] for a in (D.rho, D.theta, D.strip, D.plane, D.point_id))
    D.g_start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    D.n_groups = D.g_start.size
    D.g_count = np.diff(np.r_[D.g_start, n])
    D.gidx = np.repeat(np.arange(D.n_groups), D.g_count)
    ukey = key[D.g_start]
    D.g_plane, D.g_strip = ukey // S, ukey % S
    D.rho_median = float(np.median(D.rho))
    D.ctrl_e1, D.ctrl_e2 = plane_basis(D.normals)
    return D


def _initial_state(D):
    st = SimpleNamespace()
    st.x = D.x0.copy()
    st.off = np.zeros((D.n_strips, 6))     # strip offsets: position (L, m), attitude (rad)
    st.n = D.normals.copy()
    st.v = np.zeros((8, D.n))
    st.active = np.ones(D.n, dtype=bool)
    st.reason = np.zeros(D.n, dtype=np.int8)
    st.round = np.zeros(D.n, dtype=np.int32)
    st.c = np.zeros((D.n_planes, 3))
    st.dp = D.d.copy()
    p = _linearize(D, st, (), partials=False).p
    cnt = np.bincount(D.plane, minlength=D.n_planes)
    st.c = np.stack([np.bincount(D.plane, weights=p[k], minlength=D.n_planes) for k in range(3)], 1) / cnt[:, None]
    st.dp = D.d + np.einsum("jk,jk->j", D.normals, st.c)
    return st


def _unsort(D, a):
    """Per-point array(s) (last axis) back into the problem's point order."""
    out = np.empty_like(a)
    out[..., D.order] = a
    return out


# --- the model ---------------------------------------------------------------------------
def _linearize(D, st, cal, partials=True):
    """Conditions f, A (8, N), B columns Bc of the parameters `cal` (indices into PARAMETERS),
    the plane columns e1.(p - c), e2.(p - c) and the points p (3, N), at the state st. Written
    out component by component: a few products per point instead of (N, 3, 3) chains."""
    v, x = st.v, st.x

    def rep(a):       # group values -> points
        return np.take(a, D.gidx)

    r, pt, hd = D.att[0] + v[3], D.att[1] + v[4], D.att[2] + v[5]
    g_att = st.off[D.g_strip, 3:]
    for k, a in enumerate((r, pt, hd)):
        if np.any(g_att[:, k]):
            a += rep(g_att[:, k])
    cr, sr, cp, sp, ch, sh = np.cos(r), np.sin(r), np.cos(pt), np.sin(pt), np.cos(hd), np.sin(hd)
    del r, pt, hd
    rho_hat = D.rho + v[6]
    rho_p = rho_hat * (1.0 + x[8])
    rho_p += x[3]
    thp = D.theta + v[7]
    thp += x[4]
    s_t, c_t = np.sin(thp), np.cos(thp)
    del thp
    rs_y, rs_z = rho_p * s_t, rho_p * c_t
    rbore = r_bore(x[0], x[1], x[2])
    rc = rbore @ D.rsb
    rb = []
    for k in range(3):
        b = rc[k, 1] * rs_y
        b += rc[k, 2] * rs_z
        b += x[5 + k]
        rb.append(b)
    # R_b^n r_b = Rz Ry Rx r_b, plus the position perturbation (NED)
    y1 = cr * rb[1] - sr * rb[2]
    z1 = sr * rb[1] + cr * rb[2]
    x2 = cp * rb[0] + sp * z1
    a2 = cp * z1 - sp * rb[0]
    a2 += v[2]
    a0 = ch * x2 - sh * y1
    a0 += v[0]
    a1 = sh * x2 + ch * y1
    a1 += v[1]
    del y1, z1, x2
    R = D.rnl
    gp = D.g_plane
    gn = st.n[gp]
    gc = st.c[gp]
    e1, e2 = plane_basis(st.n)
    ge1, ge2 = e1[gp], e2[gp]
    gt = st.off[D.g_strip, :3] - gc
    # f = n . (p - c) + d', e1p = e1 . (p - c), e2p = e2 . (p - c); p - c = pos + t - c + r_nl a
    f = rep(st.dp[gp] + np.einsum("gk,gk->g", gn, gt))
    e1p = rep(np.einsum("gk,gk->g", ge1, gt))
    e2p = rep(np.einsum("gk,gk->g", ge2, gt))
    p = np.empty((3, D.n)) if not partials else None
    nj = [rep(gn[:, k]) for k in range(3)]
    for k in range(3):
        pk = R[3 * k] * a0
        pk += R[3 * k + 1] * a1
        pk += R[3 * k + 2] * a2
        pk += D.pos[k]
        f += nj[k] * pk
        e1p += rep(ge1[:, k]) * pk
        e2p += rep(ge2[:, k]) * pk
        if p is not None:
            p[k] = pk + rep(gt[:, k] + gc[:, k])
        del pk
    out = SimpleNamespace(f=f, p=p)
    if not partials:
        return out
    m = []
    for k in range(3):                       # m = r_nl^T n
        mk = R[k] * nj[0]
        mk += R[3 + k] * nj[1]
        mk += R[6 + k] * nj[2]
        m.append(mk)
    del nj
    m1x = ch * m[0] + sh * m[1]
    m1y = ch * m[1] - sh * m[0]
    nbx = cp * m1x - sp * m[2]
    m2z = sp * m1x + cp * m[2]
    nb = [nbx, cr * m1y + sr * m2z, cr * m2z - sr * m1y]      # body frame normal
    del m1x, m1y, m2z
    cx = rb[1] * nb[2] - rb[2] * nb[1]                        # c = r_b x nb
    cy = rb[2] * nb[0] - rb[0] * nb[2]
    cz = rb[0] * nb[1] - rb[1] * nb[0]
    ns_y = rc[0, 1] * nb[0] + rc[1, 1] * nb[1] + rc[2, 1] * nb[2]
    ns_z = rc[0, 2] * nb[0] + rc[1, 2] * nb[1] + rc[2, 2] * nb[2]
    g = ns_y * s_t + ns_z * c_t
    h = ns_y * c_t - ns_z * s_t
    h *= rho_p
    A = np.empty((8, D.n))
    A[0], A[1], A[2] = m
    A[3] = cx
    np.multiply(cr, cy, out=A[4])
    A[4] -= sr * cz
    np.multiply(sr, cy, out=A[5])
    A[5] += cr * cz
    A[5] *= cp
    A[5] -= sp * cx
    np.multiply(g, 1.0 + x[8], out=A[6])
    A[7] = h
    Bc = np.empty((len(cal), D.n))
    if any(i < 3 for i in cal):
        # d f / d(omega, phi, kappa) = (R_bore u) . ((r_b - l_b) x nb), u the three rotation axes
        l = x[5:8]
        c0 = cx - (l[1] * nb[2] - l[2] * nb[1])
        c1 = cy - (l[2] * nb[0] - l[0] * nb[2])
        c2 = cz - (l[0] * nb[1] - l[1] * nb[0])
        co, so, cf, sf = math.cos(x[0]), math.sin(x[0]), math.cos(x[1]), math.sin(x[1])
        axes = rbore @ np.array([[1.0, 0.0, -sf], [0.0, co, so * cf], [0.0, -so, co * cf]])
    for col, i in enumerate(cal):
        if i < 3:
            u = axes[:, i]
            np.multiply(c0, u[0], out=Bc[col])
            Bc[col] += u[1] * c1
            Bc[col] += u[2] * c2
        elif i == 3:
            Bc[col] = g
        elif i == 4:
            Bc[col] = h
        elif i in (5, 6, 7):
            Bc[col] = nb[i - 5]
        else:
            np.multiply(g, rho_hat, out=Bc[col])
    out.A, out.Bc, out.e1p, out.e2p, out.e1, out.e2 = A, Bc, e1p, e2p, e1, e2
    return out


def condition(problem, corrections=None, sensor=None, strip_offsets=None, normals=None, d=None):
    """The conditions and their analytic partials at given values (for checks and tests).

    corrections: (N, 8) added to the observations (OBSERVATIONS order); sensor: parameter values
    (default the problem's; the mounting R_s^b is always the problem's); strip_offsets (n_strips,
    3) or (n_strips, 6) with the attitude offsets; normals (J, 3), d (J,): planes. Returns f (N,),
    A (N, 8) and B (N, 15): d f / d (PARAMETERS, the point's strip offset x, y, z, the tangent
    rotations a, b of its plane's normal about plane_basis(normals), its d). The columns of the
    strip attitude offsets equal A's roll, pitch and heading columns."""
    D = _prepare(problem, AdjustOptions(min_planes=1, min_plane_points=1))
    off = np.zeros((D.n_strips, 6))
    if strip_offsets is not None:
        so = np.asarray(strip_offsets, float)
        off[:, :so.shape[1]] = so
    st = SimpleNamespace(x=_sensor_vector(sensor or problem.sensor), v=np.zeros((8, D.n)), off=off,
                         n=D.normals.copy() if normals is None else np.asarray(normals, float),
                         c=np.zeros((D.n_planes, 3)), dp=D.d.copy() if d is None else np.asarray(d, float))
    if corrections is not None:
        st.v = np.asarray(corrections, dtype=float).T[:, D.order].copy()
    lin = _linearize(D, st, tuple(range(9)))
    B = np.vstack([lin.Bc, st.n[D.plane].T, lin.e1p, lin.e2p, np.ones(D.n)])
    return _unsort(D, lin.f), _unsort(D, lin.A).T.copy(), _unsort(D, B).T.copy()


# --- normal equations, Schur elimination of the planes --------------------------------------
def _strip_map(D, st):
    """Per group, the strip-offset columns as combinations of (attitude columns of A, 1):
    E (G, nsb, na + 1); a position offset acts through the plane normal, an attitude offset
    through A's roll/pitch/heading column."""
    na = len(D.acomps)
    E = np.zeros((D.n_groups, len(D.ocomps), na + 1))
    for r, c in enumerate(D.ocomps):
        if c < 3:
            E[:, r, na] = st.n[D.g_plane, c]
        else:
            E[:, r, D.acomps.index(c - 3)] = 1.0
    return E


def _normals(D, st, lin, cal, W):
    """Reduced normal equations over x = (cal, strip offsets) after eliminating the planes.

    Per point the columns are U = (Bc, Sa, e1p, e2p, 1): calibration, the attitude columns of
    A used by attitude strip offsets, and the plane's three. Their weighted Gram matrix per
    (plane, strip) group gives every block: the strip columns through E (_strip_map)."""
    G, J, S = D.n_groups, D.n_planes, D.n_strips
    nc, na, nsb = len(cal), len(D.acomps), len(D.ocomps)
    m = nc + S * nsb
    tmp = np.empty(D.n)

    def gs(a, b):             # group sums of W a b: the points are sorted by group
        np.multiply(a, b, out=tmp)
        return np.add.reduceat(tmp, D.g_start)

    V = [lin.A[3 + a] for a in D.acomps] + [lin.e1p, lin.e2p]      # the non-constant columns besides Bc
    WV = [W * x for x in V] + [W]
    nv = na + 3
    Gam = np.empty((G, nv, nv))                                    # over (Sa, e1p, e2p, 1)
    for i in range(nv):
        for k in range(i, nv):
            Gam[:, i, k] = Gam[:, k, i] = (np.add.reduceat(WV[i], D.g_start) if k == nv - 1
                                           else gs(WV[i], V[k]))
    GB = np.empty((G, nc, nv))                                     # Bc x (Sa, e1p, e2p, 1)
    for c in range(nc):
        for k in range(nv):
            GB[:, c, k] = gs(WV[k], lin.Bc[c])
    gam = np.array([gs(x, lin.w) for x in WV]).T.reshape(G, nv)    # W w (Sa, e1p, e2p, 1)
    del WV
    si = list(range(na)) + [na + 2]                                # strip part: (Sa, 1)
    yi = [na, na + 1, na + 2]                                      # plane part: (e1p, e2p, 1)
    E = _strip_map(D, st)
    Nyy = np.zeros((J, 3, 3))
    np.add.at(Nyy, D.g_plane, Gam[:, yi][:, :, yi])
    ry = np.zeros((J, 3))
    np.add.at(ry, D.g_plane, -gam[:, yi])
    Nxy = np.zeros((J, m, 3))
    cal_y = np.zeros((J, nc, 3))
    np.add.at(cal_y, D.g_plane, GB[:, :, yi])
    Nxy[:, :nc] = cal_y
    rows = nc + D.g_strip[:, None] * nsb + np.arange(nsb)          # (G, nsb) strip slots
    Nxy[D.g_plane[:, None], rows] = np.einsum("gra,gay->gry", E, Gam[:, si][:, :, yi])
    Nxx = np.zeros((m, m))
    rx = np.zeros(m)
    Nxx[:nc, :nc] = (lin.Bc * W) @ lin.Bc.T
    rx[:nc] = -(lin.Bc @ (W * lin.w))
    if nsb:
        ss = np.zeros((S, nsb, nsb))
        np.add.at(ss, D.g_strip, np.einsum("gra,gab,gsb->grs", E, Gam[:, si][:, :, si], E))
        cs = np.zeros((S, nc, nsb))
        np.add.at(cs, D.g_strip, np.einsum("gca,gra->gcr", GB[:, :, si], E))
        rs = np.zeros((S, nsb))
        np.add.at(rs, D.g_strip, -np.einsum("gra,ga->gr", E, gam[:, si]))
        for k in range(S):
            sl = slice(nc + k * nsb, nc + (k + 1) * nsb)
            Nxx[sl, sl] = ss[k]
            Nxx[:nc, sl] = cs[k]
            Nxx[sl, :nc] = cs[k].T
            rx[sl] = rs[k]
        if D.off_sigma is not None:                                # trajectory accuracy: priors
            wo = np.tile(1.0 / D.off_sigma ** 2, S)
            Nxx[nc:, nc:] += np.diag(wo)
            rx[nc:] -= wo * st.off[:, list(D.ocomps)].ravel()
    # control planes
    has_unknowns = (D.kind != 2) & (np.bincount(D.plane[st.active], minlength=J) > 0)
    for j in np.flatnonzero(D.kind == 1):
        Gm, r0 = _control_rows(D, st, lin, j)
        wc = 1.0 / np.array([D.ctrl_sigma[j, 0], D.ctrl_sigma[j, 0], D.ctrl_sigma[j, 1]]) ** 2
        Nyy[j] += Gm.T @ (wc[:, None] * Gm)
        ry[j] -= Gm.T @ (wc * r0)
    off = ~has_unknowns
    Nyy[off] = np.eye(3)
    Nxy[off] = 0.0
    ry[off] = 0.0
    Ninv = np.linalg.inv(Nyy)
    Ninv[off] = 0.0
    K = Ninv @ Nxy.transpose(0, 2, 1)
    Nred = Nxx - np.tensordot(Nxy, K, axes=([0, 2], [0, 1]))
    Nry = np.einsum("jab,jb->ja", Ninv, ry)
    rred = rx - np.einsum("jma,ja->m", Nxy, Nry)
    return SimpleNamespace(Nred=Nred, rred=rred, Ninv=Ninv, K=K, Nry=Nry, Nxy=Nxy, m=m, nc=nc, na=na, nsb=nsb,
                           E=E, has_unknowns=has_unknowns, Nyy=Nyy)


def _control_rows(D, st, lin, j):
    """Pseudo-observations of weighted control plane j: rows G (3x3 over a, b, d') and value r0."""
    e1, e2 = lin.e1[j], lin.e2[j]
    c1, c2 = D.ctrl_e1[j], D.ctrl_e2[j]
    cj = st.c[j]
    Gm = np.array([[c1 @ e1, c1 @ e2, 0.0], [c2 @ e1, c2 @ e2, 0.0], [-(e1 @ cj), -(e2 @ cj), 1.0]])
    r0 = np.array([c1 @ st.n[j], c2 @ st.n[j], st.dp[j] - st.n[j] @ cj - D.d[j]])
    return Gm, r0


def _control_omega(D, st):
    om = 0.0
    live = np.bincount(D.plane[st.active], minlength=D.n_planes) > 0
    for j in np.flatnonzero((D.kind == 1) & live):
        r = np.array([D.ctrl_e1[j] @ st.n[j], D.ctrl_e2[j] @ st.n[j], st.dp[j] - st.n[j] @ st.c[j] - D.d[j]])
        om += float(np.sum(r ** 2 / np.array([D.ctrl_sigma[j, 0], D.ctrl_sigma[j, 0], D.ctrl_sigma[j, 1]]) ** 2))
    return om


# --- datum of the strip offsets --------------------------------------------------------
def _datum(D, st, extra):
    """Basis T_s (S*ns, r) of the strip-offset space left after the datum constraints, and notes."""
    from scipy.linalg import null_space
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    S, J, ns, npos = D.n_strips, D.n_planes, len(D.ocomps), len(D.comps)
    if ns == 0:
        return np.zeros((0, 0)), []
    if D.off_sigma is not None:            # weighted offsets: their priors are the datum
        return np.eye(S * ns), []
    act = st.active
    npts = np.bincount(D.gidx[act], minlength=D.n_groups)
    live = npts > 0
    tie = live & (D.kind[D.g_plane] == 0)
    graph = coo_matrix((np.ones(int(tie.sum())), (D.g_strip[tie], S + D.g_plane[tie])), shape=(S + J, S + J))
    _, label = connected_components(graph, directed=False)
    has = np.bincount(D.g_strip[live], minlength=S) > 0
    cols, notes = [], []
    for k in np.flatnonzero(~has):
        for a in range(ns):
            z = np.zeros(S * ns)
            z[k * ns + a] = 1.0
            cols.append(z)
        notes.append(f"{D.strip_names[k]}: no points on the planes; its offset is not estimated")
    ctrl = live & (D.kind[D.g_plane] != 0)
    for comp in np.unique(label[:S][has]):
        members = np.flatnonzero(has & (label[:S] == comp))
        M = np.zeros((npos, npos))
        for g in np.flatnonzero(ctrl & np.isin(D.g_strip, members)):
            nn = st.n[D.g_plane[g]][list(D.comps)]
            M += np.outer(nn, nn)
        lam, vec = np.linalg.eigh(M)
        for u in vec[:, lam < 0.01].T:
            z = np.zeros(S * ns)
            for k in members:
                z[k * ns:k * ns + npos] = u
            cols.append(z)
            names = ", ".join(D.strip_names[k] for k in members[:5]) + (" ..." if members.size > 5 else "")
            notes.append(f"strip offsets along {np.round(_embed(D.comps, u), 3).tolist()} of the strips "
                         f"connected through tie planes ({names}) constrained to a zero sum: no control plane fixes "
                         "that direction (the tie planes float)")
    cols += list(extra)
    if not cols:
        return np.eye(S * ns), notes
    return null_space(np.column_stack(cols).T), notes


def _embed(comps, u):
    out = np.zeros(3)
    out[list(comps)] = u
    return out


def _expand(nc, Ts):
    T = np.zeros((nc + Ts.shape[0], nc + Ts.shape[1]))
    T[:nc, :nc] = np.eye(nc)
    T[nc:, nc:] = Ts
    return T


def _add_priors(D, cal, st, N, r):
    for c, i in enumerate(cal):
        if D.mode[i] == "prior":
            w = 1.0 / D.prior_sigma[i] ** 2
            N[c, c] += w
            r[c] += w * (D.prior[i] - st.x[i])


# --- estimability ----------------------------------------------------------------------
def estimability(problem, options=None):
    """Which calibration parameters the data determine; see Estimability and the module docstring."""
    options = options or AdjustOptions()
    D = _prepare(problem, options)
    st = _initial_state(D)
    return _estimability(D, st, options)[0]


def _metres_scale(D, names):
    return np.array([D.rho_median if (n in _ANGLES or n == "range_scale") else 1.0 for n in names])


def _estimability(D, st, options):
    cand_idx = [i for i, m in enumerate(D.mode) if m != "fixed"]
    cand = [PARAMETERS[i] for i in cand_idx]
    user_fixed = {PARAMETERS[i]: f"fixed by the user at {_fmt(PARAMETERS[i], st.x[i])}"
                  for i, m in enumerate(D.mode) if m == "fixed"}
    lin = _linearize(D, st, tuple(cand_idx))
    q = np.einsum("kn,k->n", lin.A ** 2, D.var)
    lin.w = lin.f
    W = 1.0 / q
    ne = _normals(D, st, lin, tuple(cand_idx), W)
    lam_p = np.linalg.eigvalsh(ne.Nyy[ne.has_unknowns])
    bad = np.flatnonzero(ne.has_unknowns)[lam_p[:, 0] < 1e-12 * lam_p[:, 2]]
    if bad.size:
        raise AdjustmentError(f"plane {D.plane_ids[bad[0]]}: its points are (nearly) collinear, its orientation "
                              f"cannot be estimated ({bad.size} such planes); remove them")
    messages, extra = [], []
    Ts, notes = _datum(D, st, extra)
    messages += notes
    nc = len(cand_idx)
    # free offset combinations the planes cannot see (cal known; metres at the median range):
    # constrain them to zero
    if Ts.size and D.off_sigma is None:
        from scipy.linalg import eigh

        sd = np.tile([1.0 if c < 3 else D.rho_median for c in D.ocomps], D.n_strips)
        Bm = Ts.T @ (sd[:, None] ** 2 * Ts)
        lam, vec = eigh(Ts.T @ ne.Nred[nc:, nc:] @ Ts, Bm)
        weak = lam < max(1.0 / options.max_sigma_m ** 2, lam.max() / options.condition_limit)
        if weak.any():
            for u in vec[:, weak].T:
                extra.append(Ts @ (Bm @ u))
            messages.append(f"{int(weak.sum())} combination(s) of the free strip offsets are not determined by the "
                            f"planes (sigma above {options.max_sigma_m:g} m at the ground, e.g. horizontal offsets over "
                            "flat terrain); constrained to zero")
            Ts, _ = _datum(D, st, extra)
    T = _expand(nc, Ts)
    N = T.T @ ne.Nred @ T
    r = np.zeros(N.shape[0])
    _add_priors(D, cand_idx, st, N, r)
    A11, A12, A22 = N[:nc, :nc], N[:nc, nc:], N[nc:, nc:]
    Ncal = A11 - A12 @ np.linalg.solve(A22, A12.T) if A22.size else A11.copy()
    # 1. the roll / scan-angle offset degree of freedom
    not_det, degeneracy = {}, None
    ex = D.rsb[:, 0]
    sign = 1.0 if ex[0] > 0 else -1.0
    exact = bool(np.linalg.norm(ex - sign * np.array([1.0, 0, 0])) < 1e-9)
    iw, ia = PARAMETERS.index("boresight_roll"), PARAMETERS.index("scan_angle_bias")
    if exact:
        comb = "boresight_roll - scan_angle_bias" if sign > 0 else "boresight_roll + scan_angle_bias"
        text = ("R_x(omega) r_s(theta) = r_s(theta - omega) for this mounting: the bore-sight roll and the "
                f"scan-angle offset are one degree of freedom; only {comb} is determined")
        mw, ma = D.mode[iw], D.mode[ia]
        if mw == "free" and ma == "free":
            res = "scan_angle_bias fixed at its a priori value, the bore-sight roll absorbs it"
            not_det["scan_angle_bias"] = (f"not determinable: one degree of freedom with the bore-sight roll "
                                          f"({text.split(':')[0]}); fixed at its a priori value "
                                          f"{_fmt('scan_angle_bias', st.x[ia])}, the roll absorbs it")
        elif mw != "fixed" and ma != "fixed":
            res = "both estimated: their separation rests on the prior, their sigmas reflect it"
        elif ma == "fixed" and mw != "fixed":
            res = "scan_angle_bias is fixed (by the user): the bore-sight roll absorbs the scan-angle offset"
        elif mw == "fixed" and ma != "fixed":
            res = "boresight_roll is fixed (by the user): the scan-angle offset absorbs the roll"
        else:
            res = "both fixed by the user"
        degeneracy = {"parameters": ["boresight_roll", "scan_angle_bias"], "exact": True,
                      "determined": comb, "message": text, "resolution": res}
        messages.append(f"{text}; {res}")
    # 2. flat terrain
    live_planes = np.bincount(D.plane, minlength=D.n_planes) > 0
    slopes = np.arccos(np.clip(np.abs(st.n[live_planes, 2]), 0.0, 1.0))
    flat = bool(slopes.size and slopes.max() < options.flat_slope_limit)
    if flat:
        txt = (f"flat terrain: all {slopes.size} planes slope less than {math.degrees(options.flat_slope_limit):.1f} deg "
               f"(steepest {math.degrees(slopes.max()):.2f} deg); a bore-sight pitch or heading error moves the "
               "points along the surface, not off it; add sloped planes (roofs) from different directions")
        for name in ("boresight_pitch", "boresight_heading"):
            i = PARAMETERS.index(name)
            if D.mode[i] == "free":
                not_det[name] = f"not determinable: {txt}; fixed at its a priori value {_fmt(name, st.x[i])}"
            elif D.mode[i] == "prior":
                messages.append(f"{name}: {txt}; it rests on its prior")
        messages.append(txt)
    # 3. numerical rank, weak combinations, insensitive parameters
    scale = _metres_scale(D, cand)
    Nm = Ncal / np.outer(scale, scale)
    lam_all, vec_all = np.linalg.eigh(Nm) if nc else (np.zeros(0), np.zeros((0, 0)))
    keep = [k for k in range(nc) if cand[k] not in not_det]
    while keep:
        sub = Nm[np.ix_(keep, keep)]
        diag = np.diag(sub)
        dead = [keep[k] for k in np.flatnonzero(~(diag > 0) | ~np.isfinite(diag))]
        if dead:
            for k in dead:
                not_det[cand[k]] = "not determinable: the conditions do not depend on it for these data"
                keep.remove(k)
            continue
        lam, vec = np.linalg.eigh(sub)
        lmax = lam[-1]
        prior = np.array([D.mode[cand_idx[k]] == "prior" for k in keep])
        fix = None
        for e in range(len(keep)):           # weakest first
            lmin, u = lam[e], vec[:, e]
            sig_m = 1.0 / math.sqrt(lmin) if lmin > 0 else math.inf
            singular = lmax / max(lmin, 1e-300) > options.condition_limit
            if not singular and sig_m <= options.max_sigma_m:
                break
            comp = ", ".join(f"{u[k]:+.2f} {cand[keep[k]]}" for k in np.argsort(-np.abs(u)) if abs(u[k]) > 0.1)
            if np.sum(u[prior] ** 2) >= 0.25:   # a combination the priors carry: estimated, sigma from them
                note = f"the combination {comp} rests on priors: sigma {sig_m:.3g} m at the ground"
                if note not in messages:
                    messages.append(note)
                continue
            choices = [k for k in range(len(keep)) if not prior[k] and abs(u[k]) >= 0.5 * np.abs(u).max()]
            k = min(choices, key=lambda c: _FIX_PREFERENCE.index(cand[keep[c]]))
            if singular:
                why = f"the normal matrix is (nearly) singular in the combination {comp}"
            else:
                why = (f"the data determine the combination {comp} only to {sig_m:.3g} m at the ground "
                       f"(limit {options.max_sigma_m:g} m)")
            fix = (k, why)
            break
        if fix is None:
            break
        k, why = fix
        name = cand[keep[k]]
        not_det[name] = f"not determinable: {why}; fixed at its a priori value {_fmt(name, st.x[cand_idx[keep[k]]])}"
        messages.append(f"{name}: {not_det[name]}")
        keep.pop(k)
    estimable = [cand[k] for k in keep]
    sub = Ncal[np.ix_(keep, keep)]
    lam_e = np.linalg.eigvalsh(Nm[np.ix_(keep, keep)]) if keep else np.ones(1)
    Q = np.linalg.inv(sub) if keep else np.zeros((0, 0))
    sd = np.sqrt(np.diag(Q))
    corr = Q / np.outer(sd, sd) if keep else Q
    high = [(estimable[a], estimable[b], float(corr[a, b])) for a in range(len(keep)) for b in range(a + 1, len(keep))
            if abs(corr[a, b]) > options.correlation_limit]
    for a, b, rr in high:
        messages.append(f"high correlation {rr:+.3f} between {a} and {b}")
    order = np.argsort(lam_all)
    weak_dirs = [{"sigma_m": _finite_or_none(1 / math.sqrt(lam_all[k]) if lam_all[k] > 0 else math.inf),
                  "composition": {cand[c]: float(vec_all[c, k]) for c in range(nc) if abs(vec_all[c, k]) > 0.05}}
                 for k in order[:3]]
    cond = float(lam_all.max() / lam_all.min()) if nc and lam_all.min() > 0 else math.inf
    rank = int(np.sum(lam_all > lam_all.max() / options.condition_limit)) if nc else 0
    est = Estimability(candidates=cand, estimable=estimable, not_determinable=not_det, user_fixed=user_fixed,
                       degeneracy=degeneracy, eigenvalues=lam_all, eigenvectors=vec_all, condition=cond,
                       condition_estimable=float(lam_e.max() / lam_e.min()) if lam_e.min() > 0 else math.inf, rank=rank,
                       weak_directions=weak_dirs, predicted_sigmas=dict(zip(estimable, sd)), correlation=corr,
                       high_correlations=high, messages=messages, flat_terrain=flat)
    return est, extra


def _fmt(name, value):
    key, f = _JSON[name]
    unit = " deg" if key.endswith("_deg") else (" m" if key.endswith("_m") else "")
    return f"{value * f:.6g}{unit}"


# --- the iteration -----------------------------------------------------------------------
def _omega(D, st, cal):
    act = st.active
    om = float(np.sum((st.v[:, act] ** 2) / D.var[:, None]))
    for i in cal:
        if D.mode[i] == "prior":
            om += ((st.x[i] - D.prior[i]) / D.prior_sigma[i]) ** 2
    if D.off_sigma is not None:
        om += float(np.sum((st.off[:, list(D.ocomps)] / D.off_sigma) ** 2))
    return om + _control_omega(D, st)


def _iterate(D, st, cal, Ts):
    """One Gauss-Helmert iteration: linearise at st, solve, update st. Returns the pieces."""
    from scipy.linalg import cho_factor, cho_solve, LinAlgError

    lin = _linearize(D, st, cal)
    A = lin.A
    q = np.zeros(D.n)
    w = lin.f                          # becomes the misclosure w = f + A (l0 - l^)
    tmp = np.empty(D.n)
    for k in range(8):
        np.multiply(A[k], A[k], out=tmp)
        tmp *= D.var[k]
        q += tmp
        np.multiply(A[k], st.v[k], out=tmp)
        w -= tmp
    lin.w = w
    W = 1.0 / q
    W[~st.active] = 0.0
    ne = _normals(D, st, lin, cal, W)
    nc, nsb = ne.nc, ne.nsb
    T = _expand(nc, Ts)
    N = T.T @ ne.Nred @ T
    r = T.T @ ne.rred
    _add_priors(D, cal, st, N, r)
    Qt = np.zeros_like(N)
    if N.size:
        dsc = np.diag(N).copy()
        if not np.all(dsc > 0) or not np.all(np.isfinite(N)):
            raise AdjustmentError("the reduced normal matrix has a zero or non-finite diagonal: a parameter does not "
                                  "influence the conditions; see the estimability messages")
        dsc = 1.0 / np.sqrt(dsc)
        try:
            cf = cho_factor(N * np.outer(dsc, dsc))
        except LinAlgError:
            raise AdjustmentError("the reduced normal matrix is singular: the planes do not determine the unknowns "
                                  "(see the estimability messages)") from None
        Qt = cho_solve(cf, np.eye(N.shape[0])) * np.outer(dsc, dsc)
    dt = Qt @ r
    dx = T @ dt
    Qxx = T @ Qt @ T.T
    dy = ne.Nry - ne.K @ dx
    # points: v = -Cvv A^T W (B d + w)
    dts = dx[nc:].reshape(D.n_strips, nsb)
    coef = np.einsum("gra,gr->ga", ne.E, dts[D.g_strip])        # per group, on (Sa, 1)
    dyg = dy[D.g_plane]
    e = np.take(coef[:, -1] + dyg[:, 2], D.gidx)                # e = B d + w
    e += lin.w
    if nc:
        e += dx[:nc] @ lin.Bc
    for a, c in enumerate(D.acomps):
        np.multiply(lin.A[3 + c], np.take(coef[:, a], D.gidx), out=tmp)
        e += tmp
    np.multiply(lin.e1p, np.take(dyg[:, 0], D.gidx), out=tmp)
    e += tmp
    np.multiply(lin.e2p, np.take(dyg[:, 1], D.gidx), out=tmp)
    e += tmp
    np.multiply(W, e, out=tmp)                              # k = W (B d + w); v = -Cvv A^T k
    tmp *= -1.0
    np.multiply(A, tmp, out=st.v)
    st.v *= D.var[:, None]
    st.x[list(cal)] += dx[:nc]
    st.off[:, list(D.ocomps)] += dts
    nn = st.n + dy[:, :1] * lin.e1 + dy[:, 1:2] * lin.e2
    st.n = nn / np.linalg.norm(nn, axis=1)[:, None]
    st.dp = st.dp + dy[:, 2]
    if not (np.all(np.isfinite(st.x)) and np.all(np.isfinite(st.v))):
        raise AdjustmentError("the adjustment diverged (non-finite corrections); check the start values and planes")
    Qyy_d = np.einsum("jam,mn,jan->ja", ne.K, Qxx, ne.K) + np.einsum("jaa->ja", ne.Ninv)
    sx = np.sqrt(np.maximum(np.diag(Qxx), 0))
    relx = np.abs(dx) / np.where(sx > 0, sx, np.inf)
    sy = np.sqrt(np.maximum(Qyy_d, 0))
    rely = np.abs(dy) / np.where(sy > 0, sy, np.inf)
    rel = float(max(relx.max(initial=0.0), rely.max(initial=0.0)))
    return SimpleNamespace(lin=lin, q=q, W=W, ne=ne, Qxx=Qxx, e=e, dx=dx, dy=dy, rel=rel, T=T)


def _run(D, st, cal, Ts, options, progress, history, rnd, frac):
    """Iterate to convergence. Returns (last iteration, iterations, converged)."""
    om_prev = None
    it = None
    tol = options.tolerance
    for i in range(1, options.max_iterations + 1):
        progress.check()
        it = None                      # free the previous iteration's arrays first
        t0 = time.perf_counter()
        it = _iterate(D, st, cal, Ts)
        seconds = time.perf_counter() - t0
        om = _omega(D, st, cal)
        dof = _dof(D, st, cal, Ts)
        history.append({"round": rnd, "iteration": i, "max_correction_sigma": it.rel,
                        "sigma0": math.sqrt(om / dof) if dof > 0 else float("nan"), "vtpv": om,
                        "seconds": seconds})
        progress.update(frac(i), f"adjustment round {rnd}, iteration {i}: sigma0 {history[-1]['sigma0']:.4f}")
        if om_prev is not None and it.rel <= math.sqrt(tol) and abs(om - om_prev) <= tol * max(om, 1.0):
            return it, i, True
        om_prev = om
    return it, options.max_iterations, False


def _dof(D, st, cal, Ts):
    act = st.active
    live = np.bincount(D.plane[act], minlength=D.n_planes) > 0
    n_obs = int(act.sum()) + sum(D.mode[i] == "prior" for i in cal) + 3 * int(np.sum(live & (D.kind == 1)))
    if D.off_sigma is not None:
        n_obs += D.n_strips * len(D.ocomps)
    n_unk = len(cal) + Ts.shape[1] + 3 * int(np.sum(live & (D.kind != 2)))
    return n_obs - n_unk


# --- statistics ------------------------------------------------------------------------
def _point_columns(D, it):
    """The per-point columns z = (Bc, Sa, e1.(p - c), e2.(p - c), 1) of the group forms (None = 1)."""
    lin = it.lin
    return list(lin.Bc) + [lin.A[3 + c] for c in D.acomps] + [lin.e1p, lin.e2p, None]


def _group_forms(D, it):
    """Per (plane, strip) group g the matrix H_g with B_i Q B_k^T = z_i^T H_g z_k for two points of
    the group (z from _point_columns): Q the cofactor matrix of all unknowns, the plane blocks from
    the Schur elimination (Q_yy = Ninv + K Qxx K^T, Q_xy = -Qxx K^T)."""
    ne = it.ne
    nc, na, nsb, m = ne.nc, ne.na, ne.nsb, ne.m
    G = D.n_groups
    L = nc + na + 3
    M = np.zeros((G, m, L))                                # z -> (cal, strip offsets, plane) columns
    M[:, np.arange(nc), np.arange(nc)] = 1.0
    rows = nc + D.g_strip[:, None] * nsb + np.arange(nsb)
    Ms = np.zeros((G, nsb, L))
    Ms[:, :, nc:nc + na] = ne.E[:, :, :na]
    Ms[:, :, L - 1] = ne.E[:, :, na]
    M[np.arange(G)[:, None], rows] = Ms
    M[:, :, nc + na:] -= ne.K[D.g_plane].transpose(0, 2, 1)
    H = np.einsum("gml,mn,gnk->glk", M, it.Qxx, M, optimize=True)
    H[:, nc + na:, nc + na:] += ne.Ninv[D.g_plane]
    return H


def _point_quadratic(D, it, H):
    """h_i = B_i Q B_i^T per point, from the group forms."""
    z = _point_columns(D, it)
    h = np.zeros(D.n)
    for a in range(len(z)):
        for b in range(a, len(z)):
            term = np.take(H[:, a, b] * (1.0 if a == b else 2.0), D.gidx)
            if z[a] is not None:
                term *= z[a]
            if z[b] is not None:
                term *= z[b]
            h += term
    return h


def _group_quadratic(D, it, H, wt):
    """Per group: sum p, sum p e and c^T P B Q B^T P c (c the group's indicator) for weights wt."""
    def gs(x):
        return np.add.reduceat(x, D.g_start)

    zeta = np.array([gs(wt) if x is None else gs(wt * x) for x in _point_columns(D, it)])
    return zeta[-1], gs(wt * it.e), np.einsum("lg,glk,kg->g", zeta, H, zeta)


def _statistics(D, st, it, options):
    from scipy.stats import chi2, norm

    act = st.active
    H = _group_forms(D, it)
    h = _point_quadratic(D, it, H)
    p = 1.0 / it.q
    qee = np.where(act, it.q - h, it.q + h)
    red = np.where(act, 1.0 - p * h, np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(qee > 1e-6 * it.q, it.e / np.sqrt(np.maximum(qee, 0)), np.nan)
    crit = float(norm.isf(options.alpha / 2))
    crit_g = float(norm.isf(options.alpha_group / 2))
    # groups: the active part, or (wholly excluded groups) the prediction
    Sp, Pe, quad = _group_quadratic(D, it, H, p * act)
    n_act = np.add.reduceat(act.astype(np.int64), D.g_start)
    excl = (n_act == 0) & (D.g_count > 0)
    var = Sp - quad
    valid = var > 1e-6 * np.maximum(Sp, 1e-300)
    if excl.any():
        Sx, Px, qx = _group_quadratic(D, it, H, p * ~act)
        Sp, Pe = np.where(excl, Sx, Sp), np.where(excl, Px, Pe)
        var = np.where(excl, Sx + qx, var)
        valid = np.where(excl, Sx > 0, valid)
    with np.errstate(invalid="ignore", divide="ignore"):
        wg = np.where(valid, Pe / np.sqrt(np.where(valid, var, 1.0)), np.nan)
        shift = np.where(valid, np.where(excl, Pe / np.where(Sp > 0, Sp, 1), Pe / np.where(valid, var, 1.0)), np.nan)
        sshift = np.where(valid, np.where(excl, np.sqrt(np.abs(var)) / np.where(Sp > 0, Sp, 1),
                                          1 / np.sqrt(np.where(valid, var, 1.0))), np.nan)
    esum = np.bincount(D.gidx, weights=np.where(act | excl[D.gidx], it.e, 0.0), minlength=D.n_groups)
    ecnt = np.where(excl, D.g_count, n_act)
    with np.errstate(invalid="ignore", divide="ignore"):
        gmean = esum / ecnt
    # planes: variance factor from their active points
    J = D.n_planes
    r_sum = np.bincount(D.plane[act], weights=red[act], minlength=J)
    pe2 = np.bincount(D.plane[act], weights=(p * it.e ** 2)[act], minlength=J)
    with np.errstate(invalid="ignore", divide="ignore"):
        s2 = pe2 / r_sum
    pvar = np.where(r_sum > 0.5, chi2.sf(pe2, np.maximum(r_sum, 1e-9)), np.nan)
    return SimpleNamespace(h=h, w=w, red=red, crit=crit, crit_g=crit_g, wg=wg, shift=shift, sshift=sshift, gmean=gmean,
                           excl=excl, n_act=n_act, s2=s2, r_sum=r_sum, pvar=pvar)


# --- adjust ----------------------------------------------------------------------------
def adjust(problem, options=None, progress=None):
    """Validate, check estimability, iterate the Gauss-Helmert adjustment, snoop for blunders
    and mismatching planes, and return an AdjustmentResult."""
    from scipy.stats import chi2, norm, t as tdist

    options = options or AdjustOptions()
    progress = ensure(progress)
    D = _prepare(problem, options)
    st = _initial_state(D)
    progress.update(0.0, "adjustment: estimability")
    est, extra = _estimability(D, st, options)
    warnings = []
    cal = tuple(PARAMETERS.index(n) for n in est.estimable)
    fixed = dict(est.user_fixed)
    fixed.update(est.not_determinable)
    for name, why in est.not_determinable.items():
        if est.degeneracy is not None and name == "scan_angle_bias":
            continue   # the expected resolution of the roll / scan-angle degree of freedom: a note
        warnings.append(f"{name} {why}")
    history = []
    rnd_max = options.max_rejection_rounds if options.snooping else 0
    total_iter = 0
    converged_all = True
    rnd = 0
    while True:
        Ts, dnotes = _datum(D, st, extra)
        if _dof(D, st, cal, Ts) <= 0:
            raise AdjustmentError(f"{int(st.active.sum())} conditions do not give any redundancy for "
                                  f"{len(cal)} calibration parameters, the strip offsets and {D.n_planes} planes")
        span = 1.0 / (rnd_max + 1)

        def frac(i, rnd=rnd):
            return min(0.98, (rnd + min(i, options.max_iterations) / options.max_iterations) * span)

        it, n_it, conv = _run(D, st, cal, Ts, options, progress, history, rnd, frac)
        total_iter += n_it
        converged_all &= conv
        stats = _statistics(D, st, it, options)
        if rnd >= rnd_max:
            break
        rejected = _snoop(D, st, stats, options, rnd + 1)
        if not rejected:
            break
        rnd += 1
    if not converged_all:
        warnings.append(f"the adjustment did not converge within {options.max_iterations} iterations "
                        f"(last correction {history[-1]['max_correction_sigma']:.3g} sigma)")
    if options.snooping and rnd >= rnd_max and rnd_max > 0:
        left = int(np.sum(st.active & (np.abs(np.nan_to_num(stats.w)) > stats.crit)))
        if left:
            warnings.append(f"data snooping stopped after {rnd} rounds with {left} points still above the "
                            f"critical value {stats.crit:.2f}")
    # --- estimates and statistics
    om = _omega(D, st, cal)
    dof = _dof(D, st, cal, Ts)
    sigma0 = math.sqrt(om / dof)
    # snooping truncates the w's at +-k: the kept points' expected sigma0^2 is c < 1
    k = stats.crit
    c_trunc = (1 - 2 * (k * norm.pdf(k) + norm.sf(k))) / (1 - options.alpha) if options.snooping and rnd_max else 1.0
    cdf = float(chi2.cdf(om / c_trunc, dof))
    p_chi = 2 * min(cdf, 1 - cdf)
    chi = {"statistic": om, "dof": dof, "truncation_factor": c_trunc, "p_value": p_chi, "alpha": options.alpha_global,
           "passed": bool(p_chi >= options.alpha_global),
           "interval": [float(c_trunc * chi2.ppf(options.alpha_global / 2, dof)),
                        float(c_trunc * chi2.ppf(1 - options.alpha_global / 2, dof))]}
    if not chi["passed"]:
        warnings.append(f"sigma0 = {sigma0:.3f}: the chi-square test of sigma0^2 against 1 fails (p = {p_chi:.3g}); "
                        "the a priori sigmas do not match the data" + (" (too optimistic)" if sigma0 > 1 else " (too pessimistic)"))
    nc, nsb = len(cal), len(D.ocomps)
    Qxx = it.Qxx
    all_names = [PARAMETERS[i] for i in cal] + [f"{_OFFSET_NAMES[c]}[{k}]" for k in range(D.n_strips) for c in D.ocomps]
    keep = [i for i in range(len(all_names)) if i < nc or Qxx[i, i] > 1e-18 * max(1.0, np.abs(Qxx).max())]
    names = [all_names[i] for i in keep]
    Qk = Qxx[np.ix_(keep, keep)]
    cov = sigma0 ** 2 * Qk
    sd = np.sqrt(np.diag(cov))
    corr = cov / np.outer(sd, sd)
    xall = np.concatenate([st.x[list(cal)], st.off[:, list(D.ocomps)].ravel()])
    values = {n: float(xall[i]) for n, i in zip(names, keep)}
    sigmas = {n: float(s) for n, s in zip(names, sd)}
    tcrit = float(tdist.isf(options.alpha_global / 2, dof))
    tests = {}
    for c, i in enumerate(cal):
        tt = (st.x[i] - D.apriori[i]) / sd[c]
        tests[PARAMETERS[i]] = {"t": float(tt), "critical": tcrit, "significant": bool(abs(tt) > tcrit),
                                "correction": float(st.x[i] - D.apriori[i])}
    offs_sd = np.zeros((D.n_strips, 6))
    offs_sd[:, list(D.ocomps)] = (sigma0 * np.sqrt(np.maximum(np.diag(Qxx)[nc:], 0))).reshape(D.n_strips, nsb)
    # planes: covariance of (a, b, d) = J (Ninv + K Q K^T) J^T with d = d' - n . c
    ne = it.ne
    Qyy = ne.Ninv + np.einsum("jam,mn,jbn->jab", ne.K, Qxx, ne.K)
    e1, e2 = it.lin.e1, it.lin.e2
    Jd = np.stack([-np.einsum("jk,jk->j", e1, st.c), -np.einsum("jk,jk->j", e2, st.c), np.ones(D.n_planes)], axis=1)
    plane_d = st.dp - np.einsum("jk,jk->j", st.n, st.c)
    sig_angle = sigma0 * np.sqrt(np.maximum(Qyy[:, 0, 0] + Qyy[:, 1, 1], 0))
    sig_d = sigma0 * np.sqrt(np.maximum(np.einsum("ja,jab,jb->j", Jd, Qyy, Jd), 0))
    sig_angle[~ne.has_unknowns] = 0.0
    sig_d[~ne.has_unknowns] = 0.0
    plane_tests, group_tests = _plane_reports(D, st, stats, options, plane_d, sig_angle, sig_d)
    for pt_ in plane_tests:
        if pt_["flagged"]:
            warnings.append(f"plane {pt_['plane_id']}: {pt_['flag_reason']}")
    rejected = ~st.active
    red = stats.red
    sensor = _vector_sensor(st.x, D.mounting)
    res = AdjustmentResult(
        names=names, values=values, sigmas=sigmas, apriori={n: float(D.apriori[i]) for i, n in enumerate(PARAMETERS)},
        sensor=sensor, fixed=fixed, strip_offsets=st.off[:, :3].copy(), strip_offset_sigmas=offs_sd[:, :3],
        strip_attitude_offsets=st.off[:, 3:].copy(), strip_attitude_offset_sigmas=offs_sd[:, 3:],
        strip_offsets_weighted=D.off_sigma is not None, sigma0=sigma0, dof=dof,
        chi2=chi, covariance=cov, correlation=corr, tests=tests, iterations=total_iter, converged=converged_all,
        history=history, plane_ids=list(D.plane_ids), plane_normals=st.n.copy(), plane_d=plane_d,
        plane_sigma_angle=sig_angle, plane_sigma_d=sig_d, residual=_unsort(D, it.e), w=_unsort(D, stats.w),
        redundancy=_unsort(D, red), rejected=_unsort(D, rejected), rejection_round=_unsort(D, st.round),
        rejection_reason=_unsort(D, st.reason), point_id=_unsort(D, D.point_id),
        plane_tests=plane_tests, group_tests=group_tests, warnings=warnings, estimability=est,
        n_points=int(st.active.sum()), n_planes=int(np.sum(np.bincount(D.plane[st.active], minlength=D.n_planes) > 0)),
        n_rejected=int(rejected.sum()), rounds=rnd, strip_names=list(D.strip_names), point_plane=_unsort(D, D.plane),
        point_strip=_unsort(D, D.strip), notes=est.messages + [n for n in dnotes if n not in est.messages])
    progress.update(1.0, f"adjustment done: sigma0 {sigma0:.3f}, {res.n_rejected} points rejected")
    return res


def _snoop(D, st, stats, options, rnd):
    """One rejection round. The hypothesis with the largest |w| wins (Baarda): either the
    (plane, strip) groups with |w| > max(critical, ratio * max group |w|), one per plane, or the
    points with |w| > max(critical, ratio * max point |w|). Returns the number rejected."""
    act = st.active
    crit, ratio = stats.crit, options.rejection_ratio
    aw = np.where(act, np.abs(np.nan_to_num(stats.w)), 0.0)
    gw = np.where((stats.n_act > 0) & ~stats.excl, np.abs(np.nan_to_num(stats.wg)), 0.0)
    wmax, gmax = aw.max(initial=0.0), gw.max(initial=0.0)
    if wmax <= crit and gmax <= stats.crit_g:
        return 0
    if gmax > max(wmax, stats.crit_g):
        cand = np.flatnonzero(gw > max(stats.crit_g, ratio * gmax))
        best = {}
        for g in cand[np.argsort(-gw[cand])]:
            best.setdefault(int(D.g_plane[g]), g)
        bad = np.zeros(D.n_groups, dtype=bool)
        bad[list(best.values())] = True
        drop, code = act & bad[D.gidx], 2
    else:
        drop, code = aw > max(crit, ratio * wmax), 1
    st.reason[drop], st.round[drop] = code, rnd
    count = int(drop.sum())
    act = act & ~drop
    counts = np.bincount(D.plane[act], minlength=D.n_planes)
    thin = (counts > 0) & (counts < options.min_plane_points)
    if thin.any():
        gone = act & thin[D.plane]
        st.reason[gone], st.round[gone] = 3, rnd
        act = act & ~gone
    st.active = act
    st.v[:, ~act] = 0.0
    return count


def _plane_reports(D, st, stats, options, plane_d, sig_angle, sig_d):
    from scipy.stats import norm

    act = st.active
    crit = stats.crit_g
    groups = []
    per_plane = {j: [] for j in range(D.n_planes)}
    for g in range(D.n_groups):
        j, k = int(D.g_plane[g]), int(D.g_strip[g])
        wg = stats.wg[g]
        flagged = bool(np.isfinite(wg) and abs(wg) > crit)
        entry = {"plane_id": D.plane_ids[j], "strip": k, "strip_name": D.strip_names[k], "n": int(D.g_count[g]),
                 "n_used": int(stats.n_act[g]), "mean_residual_m": _finite_or_none(stats.gmean[g]),
                 "shift_m": _finite_or_none(stats.shift[g]), "shift_sigma_m": _finite_or_none(stats.sshift[g]),
                 "w": _finite_or_none(wg), "p_value": _finite_or_none(2 * norm.sf(abs(wg))) if np.isfinite(wg) else None,
                 "flagged": flagged, "excluded": bool(stats.excl[g])}
        groups.append(entry)
        per_plane[j].append(entry)
    planes = []
    cnt = np.bincount(D.plane, minlength=D.n_planes)
    cnt_act = np.bincount(D.plane[act], minlength=D.n_planes)
    rej_w = np.bincount(D.plane[st.reason == 1], minlength=D.n_planes)
    rej_g = np.bincount(D.plane[st.reason == 2], minlength=D.n_planes)
    for j in range(D.n_planes):
        gl = per_plane[j]
        bad = [g for g in gl if g["flagged"]]
        pvar = stats.pvar[j]
        var_fail = bool(np.isfinite(pvar) and pvar < options.alpha_group)
        reasons = []
        if bad:
            worst = max(bad, key=lambda g: abs(g["w"]))
            reasons.append(f"does not match across strips: {worst['strip_name']}'s points are off by "
                           f"{worst['shift_m']:+.3f} m (w = {worst['w']:.1f}, critical {crit:.2f})"
                           + (", excluded" if worst["excluded"] else ""))
        if var_fail:
            reasons.append(f"residuals too large for the a priori sigmas (variance factor {stats.s2[j]:.2f}, p = {pvar:.2g})")
        if cnt_act[j] == 0:
            reasons.append("no points left")
        kind = ("tie", "weighted control", "fixed control")[int(D.kind[j])]
        planes.append({"plane_id": D.plane_ids[j], "kind": kind, "normal": st.n[j].tolist(), "d": float(plane_d[j]),
                       "sigma_angle_deg": float(np.degrees(sig_angle[j])), "sigma_d_m": float(sig_d[j]),
                       "slope_deg": float(np.degrees(np.arccos(np.clip(st.n[j, 2], -1, 1)))),
                       "n_points": int(cnt[j]), "n_used": int(cnt_act[j]), "n_rejected_w": int(rej_w[j]),
                       "n_rejected_mismatch": int(rej_g[j]), "n_strips": len(gl),
                       "variance_factor": _finite_or_none(stats.s2[j]), "variance_p_value": _finite_or_none(pvar),
                       "max_abs_w_strip": _finite_or_none(max((abs(g["w"]) for g in gl if g["w"] is not None), default=float("nan"))),
                       "flagged": bool(reasons), "flag_reason": "; ".join(reasons) or None})
    return planes, groups
