"""Validation of an AdjustmentProblem and the sorted working state of one adjustment."""

import math
from dataclasses import dataclass, field

import numpy as np

from ..config import PARAMETERS
from ..errors import AdjustmentError, ConfigError
from ..geo.rotations import rpy_matrix
from ..geo.sensor import SensorModel
from . import trajectory as tmod
from .problem import (
    GENTLE_SLOPE_DEG,
    NOISE_KEYS,
    PLANE_KEYS,
    SIGMA_KEYS,
    WANDER_KEYS,
    AdjustmentProblem,
    AdjustOptions,
    ParamSpec,
    PlaneInit,
    TrajectoryModel,
    _sensor_vector,
    default_spec,
    plane_basis,
)

PLANE_KINDS = ("tie", "weighted control", "fixed control")


@dataclass
class PlaneSet:
    """The planes: start normals and d, kind (0 tie, 1 weighted control, 2 fixed control),
    control sigmas (angle, d; angle infinite for a control point: the tilt of its surface is
    not surveyed), ids, the control planes' tangent basis and the point of each
    weighted control plane where its sigma d holds (frame L; the surveyed points' centroid,
    NaN until the adjustment's start takes the centroid of the plane's points)."""

    normals: np.ndarray
    d: np.ndarray
    kind: np.ndarray
    ctrl_sigma: np.ndarray
    ids: list
    ctrl_e1: np.ndarray
    ctrl_e2: np.ndarray
    ctrl_point: np.ndarray
    ctrl_names: list            # each control plane's or point's own id (the survey's), else None

    @property
    def n(self):
        return len(self.ids)

    @property
    def points(self):
        """Per plane: a weighted control point (its surface's tilt not surveyed: sigma angle
        infinite, the offset row alone)."""
        return (self.kind == 1) & ~np.isfinite(self.ctrl_sigma[:, 0])


@dataclass
class Calibration:
    """The nine calibration parameters (PARAMETERS order): mode, prior, a priori and start values."""

    mode: list
    by_default: list
    prior: np.ndarray
    prior_sigma: np.ndarray
    apriori: np.ndarray
    x0: np.ndarray
    mounting: np.ndarray
    rsb: np.ndarray


@dataclass
class Groups:
    """Points sorted by (plane, strip, knot interval) group: contiguous ranges ``start``,
    ``count``; per point its group ``of_point``; per group plane, strip, knots a and b, the
    trajectory parameters of both knots ``rows`` (G, 2 n_comp) and their places ``local`` in
    the plane's trajectory columns (Prepared.plane_tcols)."""

    start: np.ndarray
    count: np.ndarray
    of_point: np.ndarray
    plane: np.ndarray
    strip: np.ndarray
    knot_a: np.ndarray
    knot_b: np.ndarray
    rows: np.ndarray
    local: np.ndarray

    @property
    def n(self):
        return self.start.size


@dataclass
class Prepared:
    """The validated problem in the sorted working order (``order``: problem index of each).

    pos (3, N) frame L, rnl (9, N) (row 3 k + m = r_nl[:, k, m]), att (3, N) roll, pitch,
    heading, rho, theta, time, strip, plane, point_id, lam (N,) the place between the group's
    knots. var (8,): the per-point observation variances (OBSERVATIONS order). slow, fast (6,):
    the trajectory priors' sigmas (None when the corrections are free)."""

    n: int
    pos: np.ndarray
    rnl: np.ndarray
    att: np.ndarray
    rho: np.ndarray
    theta: np.ndarray
    time: np.ndarray | None
    strip: np.ndarray
    plane: np.ndarray
    point_id: np.ndarray
    lam: np.ndarray
    order: np.ndarray
    var: np.ndarray
    n_strips: int
    strip_names: list
    rho_median: float
    planes: PlaneSet
    cal: Calibration
    groups: Groups
    layout: tmod.KnotLayout
    model: TrajectoryModel
    weighted: bool
    slow: np.ndarray | None
    fast: np.ndarray | None
    priors: list
    plane_tcols: np.ndarray     # (J, lt): each plane's trajectory parameters (-1 pads)
    group_var: float = 0.0      # a priori variance of a group's offset (m^2; 0: none), problem.sigmas plane_strip
    group_class: np.ndarray | None = None   # per group its offsets' class (problem.OFFSET_CLASSES)
    cache: dict = field(default_factory=dict, repr=False)

    @property
    def n_planes(self):
        return self.planes.n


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
    if not isinstance(o.vce_max_iterations, int) or o.vce_max_iterations < 0:
        raise ConfigError("adjustment.vce_max_iterations", f"expected an integer >= 0, got {o.vce_max_iterations!r}")


def _planes(planes, options):
    if len(planes) < options.min_planes:
        raise AdjustmentError(f"problem.planes: {len(planes)} planes, at least {options.min_planes} "
                              "of different orientations are needed")
    J = len(planes)
    normals, d = np.empty((J, 3)), np.empty(J)
    kind, ctrl_sigma, ids = np.zeros(J, dtype=np.int8), np.zeros((J, 2)), []
    ctrl_point = np.full((J, 3), np.nan)
    for j, pl in enumerate(planes):
        if not isinstance(pl, PlaneInit):
            raise AdjustmentError(f"problem.planes[{j}]: expected a PlaneInit, got {type(pl).__name__}")
        nv = np.asarray(pl.normal, dtype=float)
        if nv.shape != (3,) or not np.all(np.isfinite(nv)) or abs(np.linalg.norm(nv) - 1) > 1e-6:
            raise AdjustmentError(f"plane {pl.plane_id}: normal {pl.normal!r} is not a finite unit vector (3,)")
        if not math.isfinite(float(pl.d)):
            raise AdjustmentError(f"plane {pl.plane_id}: d = {pl.d!r} is not finite")
        normals[j] = nv / np.linalg.norm(nv)
        d[j] = float(pl.d)
        ids.append(int(pl.plane_id))
        if pl.control is not None:
            c = pl.control
            if not isinstance(c, dict):
                raise AdjustmentError(f"plane {pl.plane_id}: control must be a dict or None, got {c!r}")
            if c.get("fixed", False):
                kind[j] = 2
            else:
                sa, sd = c.get("sigma_angle"), c.get("sigma_d")
                point = bool(c.get("point"))            # a control point: its surface's tilt is free
                if point and sa is None:
                    sa = math.inf
                for key, v in (("sigma_angle", sa), ("sigma_d", sd)):
                    if point and key == "sigma_angle":
                        continue
                    if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                        raise AdjustmentError(f"plane {pl.plane_id}: weighted control needs {key} > 0 "
                                              f"(core units), got {v!r}")
                kind[j] = 1
                ctrl_sigma[j] = (sa, sd)
                if c.get("centroid") is not None:
                    q = np.asarray(c["centroid"], dtype=float)
                    if q.shape != (3,) or not np.all(np.isfinite(q)):
                        raise AdjustmentError(f"plane {pl.plane_id}: control centroid {c['centroid']!r} is not "
                                              "three finite coordinates (frame L, m)")
                    ctrl_point[j] = q
    e1, e2 = plane_basis(normals)
    names = [None if pl.control is None or pl.control.get("id") is None else str(pl.control["id"]) for pl in planes]
    return PlaneSet(normals=normals, d=d, kind=kind, ctrl_sigma=ctrl_sigma, ids=ids, ctrl_e1=e1, ctrl_e2=e2,
                    ctrl_point=ctrl_point, ctrl_names=names)


def _sigmas(sig):
    """(per-point variances (8,), slow (6,), fast (6,) or None, noise given) from problem.sigmas."""
    sig = sig if isinstance(sig, dict) else {}
    unknown = set(sig) - set(SIGMA_KEYS) - set(NOISE_KEYS) - set(WANDER_KEYS) - set(PLANE_KEYS)
    if unknown:
        raise AdjustmentError(f"problem.sigmas: unknown key(s) {sorted(unknown)}; known: "
                              f"{', '.join(SIGMA_KEYS + NOISE_KEYS + WANDER_KEYS + PLANE_KEYS)}")
    vals = {}
    for k in SIGMA_KEYS + NOISE_KEYS + WANDER_KEYS:
        v = sig.get(k)
        if v is None and k not in SIGMA_KEYS:
            continue
        if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise AdjustmentError(f"problem.sigmas[{k!r}] = {v!r}: expected a finite number > 0 "
                                  f"(keys {', '.join(SIGMA_KEYS)}, optional {', '.join(NOISE_KEYS + WANDER_KEYS)}; "
                                  "metres and radians)")
        vals[k] = float(v)
    if (NOISE_KEYS[0] in vals) != (NOISE_KEYS[1] in vals):
        raise AdjustmentError(f"problem.sigmas: give both {NOISE_KEYS[0]!r} and {NOISE_KEYS[1]!r} or neither")
    slow = np.array([vals["position_h"], vals["position_h"], vals["position_v"],
                     vals["roll_pitch"], vals["roll_pitch"], vals["heading"]])
    noise = NOISE_KEYS[0] in vals
    per_pulse = np.array([vals["position_noise"]] * 3 + [vals["attitude_noise"]] * 3) if noise else slow
    var = np.concatenate([per_pulse, [vals["range"], vals["scan_angle"]]]) ** 2
    fast = None
    if "position_wander" in vals or "attitude_wander" in vals:
        pw = vals.get("position_wander", 0.0)
        aw = vals.get("attitude_wander", 0.0)
        hw = vals.get("heading_wander", aw * vals["heading"] / vals["roll_pitch"])
        fast = np.array([pw, pw, pw, aw, aw, hw])
    ps = sig.get("plane_strip", 0.0)
    if not isinstance(ps, (int, float)) or not math.isfinite(ps) or ps < 0:
        raise AdjustmentError(f"problem.sigmas['plane_strip'] = {ps!r}: expected a finite number >= 0 (metres; 0: "
                              "no offset per plane and strip)")
    return var, slow, fast, noise, float(ps) ** 2


def _calibration(P):
    params = P.params if P.params is not None else {}
    if not isinstance(params, dict):
        raise ConfigError("estimate", f"expected a dict of ParamSpec, got {type(params).__name__}")
    for name in params:
        if name not in PARAMETERS:
            raise ConfigError(f"estimate.{name}", f"unknown parameter; known: {', '.join(PARAMETERS)}")
    apriori = _sensor_vector(P.sensor)
    mounting = P.sensor.mounting.copy()
    mode, by_default, prior, prior_sigma = [], [], np.zeros(9), np.zeros(9)
    x0 = apriori.copy()
    for i, name in enumerate(PARAMETERS):
        spec = params.get(name, default_spec(name))
        if isinstance(spec, str):
            spec = ParamSpec(mode=spec)
        if not isinstance(spec, ParamSpec) or spec.mode not in ("free", "fixed", "prior"):
            raise ConfigError(f"estimate.{name}", f"expected ParamSpec with mode free, fixed or prior, got {spec!r}")
        if spec.value is not None and not (isinstance(spec.value, (int, float, np.floating)) and math.isfinite(spec.value)):
            raise ConfigError(f"estimate.{name}", f"value {spec.value!r} is not a finite number")
        if spec.mode == "prior":
            if not (isinstance(spec.sigma, (int, float, np.floating)) and math.isfinite(spec.sigma) and spec.sigma > 0):
                raise ConfigError(f"estimate.{name}", f"a prior needs sigma > 0 (core units), got {spec.sigma!r}")
            prior[i] = apriori[i] if spec.value is None else float(spec.value)
            prior_sigma[i] = float(spec.sigma)
        if spec.mode == "fixed" and spec.value is not None:
            x0[i] = float(spec.value)
        mode.append(spec.mode)
        by_default.append(bool(spec.by_default))
    return Calibration(mode=mode, by_default=by_default, prior=prior, prior_sigma=prior_sigma, apriori=apriori,
                       x0=x0, mounting=mounting, rsb=rpy_matrix(*mounting))


def _prepare(problem, options):
    """Validate the problem (before any iteration) and return the Prepared working data."""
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
    att = np.vstack([_float_array(k, getattr(P, k), (n,)) for k in ("roll", "pitch", "heading")])
    rho = _float_array("rho", P.rho, (n,))
    theta = _float_array("theta", P.theta, (n,))
    time = None if P.time is None else _float_array("time", P.time, (n,))
    if np.any(rho <= 0):
        i = int(np.flatnonzero(rho <= 0)[0])
        raise AdjustmentError(f"problem.rho[{i}] = {rho[i]} m: ranges must be positive")
    planes = _planes(list(P.planes) if P.planes is not None else [], options)
    if P.n_strips is not None and (not isinstance(P.n_strips, (int, np.integer)) or P.n_strips < 1):
        raise AdjustmentError(f"problem.n_strips = {P.n_strips!r}: expected a positive integer")
    strip_raw = np.asarray(P.strip)
    upper = int(P.n_strips) if P.n_strips is not None else (int(np.max(strip_raw)) + 1 if strip_raw.size else 1)
    strip = _int_array("strip", P.strip, n, upper)
    plane = _int_array("plane", P.plane, n, planes.n)
    S = upper
    counts = np.bincount(plane, minlength=planes.n)
    few = np.flatnonzero(counts < options.min_plane_points)
    if few.size:
        j = int(few[0])
        raise AdjustmentError(f"plane {planes.ids[j]}: {counts[j]} points, each plane needs at least "
                              f"{options.min_plane_points} ({few.size} planes below)")
    var, slow, fast, noise, group_var = _sigmas(P.sigmas)
    model = P.trajectory
    if model is None:
        model = TrajectoryModel() if noise else TrajectoryModel(components="z", knot_spacing_s=None, free=True)
    tmod.check_model(model)
    weighted = not model.free
    if weighted and not noise:
        raise AdjustmentError("problem.sigmas: weighted trajectory corrections need the per-pulse noise sigmas "
                              f"{NOISE_KEYS} (the trajectory sigmas are then their priors); or set trajectory.free")
    cal = _calibration(P)
    if P.point_id is None:
        point_id = np.arange(n, dtype=np.int64)
    else:
        point_id = np.asarray(P.point_id)
        if point_id.shape != (n,):
            raise AdjustmentError(f"problem.point_id: shape {point_id.shape}, expected ({n},)")
    if P.strip_names is None:
        names = [f"strip {k}" for k in range(S)]
    else:
        if len(P.strip_names) != S:
            raise AdjustmentError(f"problem.strip_names: {len(P.strip_names)} names for {S} strips")
        names = [str(s) for s in P.strip_names]
    lay = tmod.layout(model, time, strip, plane, S, pos.T, att, r_nl.reshape(n, 9).T)
    a, b, lam = lay.place(strip, np.zeros(n) if time is None else time)
    # sort the points by (plane, strip, interval) group: group sums are contiguous
    n_int = max(1, max(k.size for k in lay.knots))
    key = (plane * S + strip) * n_int + a
    order = np.argsort(key, kind="stable")
    key = key[order]
    g_start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    g_count = np.diff(np.r_[g_start, n])
    gkey = key[g_start]
    ga = gkey % n_int
    gps = gkey // n_int
    g_plane, g_strip = gps // S, gps % S
    gb = np.minimum(ga + 1, np.array([k.size - 1 for k in lay.knots])[g_strip])
    rows, local, tcols = _plane_columns(lay, g_plane, g_strip, ga, gb, planes.n)
    groups = Groups(start=g_start, count=g_count, of_point=np.repeat(np.arange(g_start.size), g_count),
                    plane=g_plane, strip=g_strip, knot_a=ga, knot_b=gb, rows=rows, local=local)
    priors = []
    if weighted and lay.n_comp:
        priors = tmod.prior_blocks(lay, slow, np.zeros(6) if fast is None else fast, model)
    return Prepared(
        n=n, pos=np.ascontiguousarray(pos.T[:, order]), rnl=np.ascontiguousarray(r_nl.reshape(n, 9)[order].T),
        att=att[:, order], rho=rho[order], theta=theta[order], time=None if time is None else time[order],
        strip=strip[order], plane=plane[order], point_id=point_id[order], lam=lam[order], order=order, var=var,
        n_strips=S, strip_names=names, rho_median=float(np.median(rho)), planes=planes, cal=cal, groups=groups,
        layout=lay, model=model, weighted=weighted, slow=slow if weighted else None,
        fast=(np.zeros(6) if fast is None else fast) if weighted else None, priors=priors, plane_tcols=tcols,
        group_var=group_var, group_class=_offset_classes(planes.normals, g_plane))


def _offset_classes(normals, g_plane):
    """Per group its offsets' class (OFFSET_CLASSES): 0 on a gentle plane, 1 on a steeper one."""
    slope = np.degrees(np.arccos(np.clip(np.abs(normals[g_plane, 2]), 0.0, 1.0)))
    return (slope >= GENTLE_SLOPE_DEG).astype(np.int64)


def _plane_columns(lay, g_plane, g_strip, ga, gb, J):
    """Per group the trajectory parameters of its two knots (G, 2 n_comp); per plane the
    sorted union of its groups' (J, lt, -1 padded) and each group's places in it."""
    nc, G = lay.n_comp, g_plane.size
    if nc == 0:
        return np.zeros((G, 0), np.int64), np.zeros((G, 0), np.int64), np.zeros((J, 0), np.int64)
    base = lay.start[g_strip]
    rows = np.concatenate([(base + ga * nc)[:, None] + np.arange(nc), (base + gb * nc)[:, None] + np.arange(nc)], 1)
    mt = max(lay.size, 1)
    key = g_plane[:, None] * mt + rows
    uk, inv = np.unique(key.ravel(), return_inverse=True)
    up, ur = uk // mt, uk % mt
    first = np.searchsorted(up, np.arange(J))
    rank = np.arange(uk.size) - first[up]
    tcols = np.full((J, int(np.bincount(up, minlength=J).max(initial=0))), -1, dtype=np.int64)
    tcols[up, rank] = ur
    return rows.astype(np.int64), rank[inv].reshape(G, 2 * nc), tcols


def _unsort(D, a):
    """Per-point array(s) (last axis) back into the problem's point order."""
    out = np.empty_like(a)
    out[..., D.order] = a
    return out
