"""The adjustment's data model: the problem, its parameters and options, and the result."""

import math
from dataclasses import dataclass, field

import numpy as np

from ..config import DEFAULT_ESTIMATE, PARAMETERS
from ..options import EFFECTIVE_ROLL_KEY
from ..geo.sensor import SensorModel
from ..planes.check import FLAT_SLOPE_DEG, SLOPE_CLASSES_DEG

#: the meaning of a tilted scanner's bore-sight pitch or heading that carries part of the held offset
CARRIES_OFFSET = "carries part of the held scan-angle offset"

#: the eight observations of a point, in the columns of A
OBSERVATIONS = ("position_n", "position_e", "position_d", "roll", "pitch", "heading", "range", "scan_angle")
#: rejection reason codes in AdjustmentResult.rejection_reason
REJECTION_REASONS = ("", "w-test", "plane/strip mismatch", "plane dropped")
#: the trajectory's slowly varying error (offset and drift over minutes: the prior of the
#: corrections' slow part) and the per-pulse range and scan-angle noise
SIGMA_KEYS = ("position_h", "position_v", "roll_pitch", "heading", "range", "scan_angle")
#: optional per-pulse (white) trajectory noise; without them the SIGMA_KEYS' trajectory part is
#: per-pulse noise too and the corrections are free (no priors)
NOISE_KEYS = ("position_noise", "attitude_noise")
#: optional: the part of the trajectory error that wanders within a strip (correlation time
#: TrajectoryModel.wander_time_s); heading_wander defaults to attitude_wander scaled as heading / roll_pitch
WANDER_KEYS = ("position_wander", "attitude_wander", "heading_wander")
#: optional: how far one strip's points on a plane may sit off it beyond their noise (m; 0: not
#: modelled): a random offset per (plane, strip, interval) group, its variance estimated
PLANE_KEYS = ("plane_strip",)
#: the offsets' variance is estimated apart for gentle planes (terrain, mostly: less planar) and
#: the steeper ones (roofs); the gentle ones up to the planes' "gentle" slope class
GENTLE_SLOPE_DEG = SLOPE_CLASSES_DEG[1][2]
OFFSET_CLASSES = (f"gentle planes (under {GENTLE_SLOPE_DEG:g} deg)", "steeper planes")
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
#: trajectory-correction components: 0-2 position (frame L east, north, up), 3-5 attitude (roll, pitch, heading)
COMPONENTS = {"none": (), "z": (2,), "xyz": (0, 1, 2), "full": (0, 1, 2, 3, 4, 5)}
COMPONENT_NAMES = ("east", "north", "up", "roll", "pitch", "heading")


# --- the public data model -------------------------------------------------------------
@dataclass
class ParamSpec:
    """One calibration parameter: "free", "fixed" (at value) or "prior" (value, sigma); core units.
    value None = the a priori value of the problem's sensor. by_default: the mode is the
    set-up's default, not the user's choice (said so in the reasons)."""

    mode: str = "free"
    value: float | None = None
    sigma: float | None = None
    by_default: bool = False


@dataclass
class PlaneInit:
    """Start values of a plane in frame L (n . p + d = 0, unit normal pointing up).
    control None: tie plane; {"fixed": bool, "sigma_angle": rad, "sigma_d": m}: control plane."""

    normal: np.ndarray
    d: float
    control: dict | None = None
    plane_id: int = 0


@dataclass
class TrajectoryModel:
    """The per-strip trajectory corrections (docs/ARCHITECTURE.md, Adjustment).

    components: none | z | xyz | full (east, north, up in frame L and roll, pitch, heading).
    knot_spacing_s: the corrections are piecewise linear in time with knots about this far
    apart where the strip has points of at least min_planes_per_interval planes between two
    knots; None: one constant correction per strip. free: no priors (the datum by minimal
    constraints); else the prior is the trajectory's error as processes in time over the whole
    flight: the slow part (the problem's trajectory sigmas) a constant offset per strip (its
    variance share position_offset_share, attitude_offset_share) plus a first-order Gauss-Markov
    drift (drift_time_s), and the wander (WANDER_KEYS, wander_time_s). accuracy: optional
    per-epoch sigmas (an object with ``at(t) -> (position NED (N, 3), attitude (N, 3))``, e.g.
    io.trajectory.TrajectoryAccuracy) that scale them over time. max_parameters: above it the
    knot spacing grows. attitude_frame: "navigation" (roll's and pitch's drift and wander one
    tilt of the navigation frame, seen along each strip's heading) or "body" (each its own
    process)."""

    components: str = "full"
    knot_spacing_s: float | None = 1.0
    free: bool = False
    drift_time_s: float = 300.0
    wander_time_s: float = 10.0
    position_offset_share: float = 0.5
    attitude_offset_share: float = 0.1
    accuracy: object | None = None
    min_planes_per_interval: int = 3
    max_parameters: int = 4000
    attitude_frame: str = "navigation"


@dataclass
class AdjustmentProblem:
    """Everything the adjustment needs, per point (N) in frame L; see docs/ARCHITECTURE.md.

    params: {name: ParamSpec}; a missing name takes config.DEFAULT_ESTIMATE's mode.
    time: (N,) GPS seconds of the pulses (needed by time-varying corrections; None: constant).
    trajectory: the trajectory-correction model (None: TrajectoryModel() when the noise keys
    are given, else free constant height offsets). sigmas: SIGMA_KEYS, optionally NOISE_KEYS
    and WANDER_KEYS (metres, radians)."""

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
    time: np.ndarray | None = None
    trajectory: TrajectoryModel | None = None
    n_strips: int | None = None
    point_id: np.ndarray | None = None
    strip_names: list | None = None


@dataclass
class AdjustOptions:
    """tolerance: corrections < sqrt(tolerance) sigma and relative change of v^T P v < tolerance.
    alpha: w-tests of points; alpha_group: w-tests of (plane, strip) groups and the planes'
    variance tests (stricter: a false alarm there discards a whole group); alpha_global:
    chi-square test of sigma0, parameter significance and the variance-component tests.
    condition_limit / max_sigma_m: a combination of calibration parameters counts as not
    determinable when the eigenvalue ratio of the reduced normal matrix exceeds condition_limit
    or its predicted sigma, expressed as a displacement at the median range (angles x range),
    exceeds max_sigma_m metres. flat_slope_limit (rad): below it for every plane the terrain is
    flat. rejection_ratio: the batch size of a snooping round. variance_components: estimate a
    variance factor per observation group (points per strip and plane kind, the trajectory
    priors); vce_tolerance: stop when every factor changes by less; vce_min_redundancy: groups
    with less redundancy keep their factor; vce_warn: the factor range outside which the report
    warns."""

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
    variance_components: bool = True
    vce_tolerance: float = 0.05
    vce_max_iterations: int = 8
    vce_min_redundancy: float = 10.0
    vce_warn: tuple = (0.8, 1.25)


@dataclass
class Estimability:
    """What the geometry can determine, at the start values (sigma0 = 1, core units)."""

    candidates: list            # parameters asked for (free or prior)
    estimable: list             # those that will be estimated
    not_determinable: dict      # name -> reason (these are fixed)
    user_fixed: dict            # name -> reason (fixed by the set-up: the user's or the default)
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
    trajectory_correlations: dict = field(default_factory=dict)   # bore-sight angle -> r with the mean correction

    @property
    def effective_roll(self):
        """True when only omega - scan_angle_bias is determined and the roll carries it."""
        d = self.degeneracy
        return bool(d and d.get("exact") and "scan_angle_bias" not in self.estimable
                    and "boresight_roll" in self.estimable)

    def to_dict(self):
        return {
            "candidates": list(self.candidates), "estimable": list(self.estimable),
            "not_determinable": dict(self.not_determinable), "fixed_by_setup": dict(self.user_fixed),
            "degeneracy": self.degeneracy, "eigenvalues_m2": [float(v) for v in self.eigenvalues],
            "condition": _finite_or_none(self.condition),
            "condition_estimable": _finite_or_none(self.condition_estimable), "rank": int(self.rank),
            "weak_directions": self.weak_directions,
            "predicted_sigmas": user_units(self.predicted_sigmas, self.effective_roll),
            "correlation": {"names": list(self.estimable), "matrix": np.round(self.correlation, 6).tolist()},
            "high_correlations": [[a, b, float(r)] for a, b, r in self.high_correlations],
            "boresight_vs_mean_trajectory_correction": {k: float(v) for k, v in self.trajectory_correlations.items()},
            "messages": list(self.messages), "flat_terrain": bool(self.flat_terrain),
        }


@dataclass
class VarianceComponent:
    """One observation group's variance factor (estimated sigma^2 / a priori sigma^2)."""

    name: str
    kind: str                   # "points" | "trajectory prior" | "plane offsets"
    n: int                      # observations (points, or prior pseudo-observations)
    redundancy: float           # its share of the degrees of freedom
    factor: float               # the variance factor applied (1 = the a priori sigmas hold)
    estimated: bool             # False: too little redundancy, never moved from 1
    strip: int | None = None
    p_value: float | None = None   # two-sided test of the group's last factor against the others'

    @property
    def sigma_factor(self):
        return math.sqrt(self.factor)

    def to_dict(self):
        return {"name": self.name, "kind": self.kind, "n": int(self.n), "redundancy": float(self.redundancy),
                "variance_factor": float(self.factor), "sigma_factor": float(self.sigma_factor),
                "estimated": bool(self.estimated), "strip": self.strip, "p_value": self.p_value}


@dataclass
class Datum:
    """How the directions tie planes cannot see (a common shift or rotation of all strips) are fixed.

    directions: [{"direction": "shift east" ..., "fixed_by": "control planes" | "trajectory
    priors" | "minimal constraints" | "not corrected", "sigma": m or rad at the block}]."""

    directions: list
    summary: str

    def to_dict(self):
        return {"summary": self.summary, "directions": self.directions}


@dataclass
class AdjustmentResult:
    """The estimates and every statistic; per-point arrays in the problem's point order.

    values/sigmas: core units, over `names` (the estimated calibration parameters); covariance
    and correlation over `names`. trajectory_corrections: one geo.TrajectoryCorrection per
    strip (knots in the problem's time, sigmas included); strip_offsets (n_strips, 3) and
    strip_attitude_offsets (n_strips, 3): their mean over each strip's points (frame L m, rad),
    with sigmas. residual: condition residual e_i = -A_i v_i (m; for rejected points the
    misclosure with their own observations); w: normalised residual; redundancy: r_i (NaN for
    rejected points); rejection_round: 0 = kept, k = rejected in round k; rejection_reason:
    REJECTION_REASONS code. history: one dict per iteration over all rounds: round, iteration
    (from 1 in each round), max_correction_sigma, sigma0, vtpv, seconds (linearisation,
    reduction, solve and update). variance_components: per group; sigma0_apriori_model: sigma0
    before the variance factors (the a priori sigmas' own chi-square test is on it)."""

    names: list
    values: dict
    sigmas: dict
    apriori: dict
    sensor: SensorModel
    fixed: dict
    trajectory_corrections: list
    strip_offsets: np.ndarray
    strip_offset_sigmas: np.ndarray
    strip_attitude_offsets: np.ndarray
    strip_attitude_offset_sigmas: np.ndarray
    strip_offsets_weighted: bool
    trajectory_components: tuple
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
    variance_components: list = field(default_factory=list)
    sigma0_apriori_model: float | None = None
    datum: Datum | None = None
    range_bias_note: str | None = None
    range_bias_sigma_tie_planes: float | None = None   # m: its sigma with the trajectory priors ten times looser
    boresight_note: str | None = None     # when the bore-sight rests on the trajectory's attitude priors
    notes: list = field(default_factory=list)

    @property
    def effective_roll(self):
        """True when only omega - scan_angle_bias is determined and the roll carries it."""
        return self.estimability.effective_roll

    def parameters_json(self):
        """All nine calibration parameters at the user boundary (degrees / metres). With the
        scan-angle offset held, the roll is the effective roll (key EFFECTIVE_ROLL_KEY)."""
        out = {}
        for name in PARAMETERS:
            key, f = _JSON[name]
            fixed = name in self.fixed
            sig = None if fixed else float(self.sigmas[name]) * f
            t = None if fixed else float(self.tests[name]["t"])
            entry = {
                "value": float(_param_value(self.sensor, name)) * f,
                "sigma": sig,
                "apriori": float(self.apriori[name]) * f,
                "fixed": fixed,
                "reason": self.fixed.get(name),
                "t": t,
                "significant": None if fixed else bool(self.tests[name]["significant"]),
            }
            held = f"the scan-angle offset is held at {self.apriori['scan_angle_bias'] * 180 / math.pi:g} deg"
            if name == "boresight_roll" and self.effective_roll:
                key = EFFECTIVE_ROLL_KEY
                entry["meaning"] = (f"the effective bore-sight roll, {self.estimability.degeneracy['determined']}: "
                                    "only their difference is determined (one degree of freedom); " + held)
            elif (self.effective_roll and name != "scan_angle_bias"
                  and name in self.estimability.degeneracy["parameters"]):
                entry["meaning"] = (f"{CARRIES_OFFSET} (the scanner is mounted tilted): "
                                    f"only {self.estimability.degeneracy['determined']} are determined; " + held)
            out[key] = entry
        return out

    def rejected_points(self):
        """One dict per rejected point: id, plane id, strip, residual, w, round, reason."""
        idx = np.flatnonzero(self.rejected)
        return [{"point_id": int(self.point_id[i]), "plane_id": int(self.plane_ids[self.point_plane[i]]),
                 "strip": int(self.point_strip[i]), "residual_m": float(self.residual[i]),
                 "w": _finite_or_none(self.w[i]), "round": int(self.rejection_round[i]),
                 "reason": REJECTION_REASONS[int(self.rejection_reason[i])]} for i in idx]

    def corrections_json(self):
        """{strip name: TrajectoryCorrection.to_json()} (seconds, metres, degrees)."""
        return {name: tc.to_json() for name, tc in zip(self.strip_names, self.trajectory_corrections)}

    def to_dict(self):
        """A JSON-able summary (no per-point arrays except the rejected points); user units."""
        comps = [COMPONENT_NAMES[c] for c in self.trajectory_components]
        return {
            "parameters": self.parameters_json(),
            "fixed": dict(self.fixed),
            "trajectory_corrections": self.corrections_json(),
            "trajectory_model": {"components": comps, "weighted": bool(self.strip_offsets_weighted),
                                 "knots_per_strip": [int(tc.knots.size) for tc in self.trajectory_corrections]},
            "strip_mean_offsets_m": {"names": list(self.strip_names), "values": self.strip_offsets.tolist(),
                                     "sigmas": self.strip_offset_sigmas.tolist()},
            "strip_mean_attitude_offsets_deg": {"values": np.degrees(self.strip_attitude_offsets).tolist(),
                                                "sigmas": np.degrees(self.strip_attitude_offset_sigmas).tolist()},
            "sigma0": float(self.sigma0), "sigma0_apriori_model": _finite_or_none(self.sigma0_apriori_model),
            "dof": int(self.dof), "chi2": dict(self.chi2),
            "variance_components": [v.to_dict() for v in self.variance_components],
            "datum": self.datum.to_dict() if self.datum else None,
            "range_bias_note": self.range_bias_note,
            "range_bias_sigma_tie_planes_m": _finite_or_none(self.range_bias_sigma_tie_planes),
            "boresight_note": self.boresight_note,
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


def user_units(values, effective_roll=False):
    """{core name: value} -> {user key (``_deg`` / ``_m``; the effective roll's key when the roll
    is the effective roll): value in degrees / metres}."""
    out = {}
    for name, v in values.items():
        key, f = _JSON.get(name, (name, 1.0))
        if name == "boresight_roll" and effective_roll:
            key = EFFECTIVE_ROLL_KEY
        out[key] = float(v) * f
    return out


def _finite_or_none(v):
    if v is None:
        return None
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


def default_spec(name):
    """The ParamSpec of a parameter the problem does not name: the set-up's default mode."""
    return ParamSpec(mode=DEFAULT_ESTIMATE[name], by_default=True)


def plane_basis(normals):
    """Orthonormal tangent vectors e1, e2 (each (J, 3)) of unit normals (J, 3), n = e1 x e2."""
    n = np.atleast_2d(np.asarray(normals, dtype=float))
    a = np.zeros_like(n)
    a[np.arange(len(n)), np.argmin(np.abs(n), axis=1)] = 1.0
    e1 = np.cross(a, n)
    e1 /= np.linalg.norm(e1, axis=1)[:, None]
    return e1, np.cross(n, e1)
