"""Validation of an AdjustmentProblem and the sorted working state of one adjustment."""

import math
from types import SimpleNamespace

import numpy as np

from ..config import DEFAULT_ESTIMATE, PARAMETERS
from ..errors import AdjustmentError, ConfigError
from ..geo.rotations import rpy_matrix
from ..geo.sensor import SensorModel
from .problem import (
    _OFFSET_COMPONENTS,
    NOISE_KEYS,
    SIGMA_KEYS,
    AdjustmentProblem,
    AdjustOptions,
    ParamSpec,
    PlaneInit,
    _sensor_vector,
    plane_basis,
)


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


def _unsort(D, a):
    """Per-point array(s) (last axis) back into the problem's point order."""
    out = np.empty_like(a)
    out[..., D.order] = a
    return out
