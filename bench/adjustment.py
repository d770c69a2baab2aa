"""Benchmark 2: the Gauss-Helmert adjustment for 10^4 .. 10^6 observations.

Synthetic block: four crossing flight lines 800 m up, planes (terrain facets and roof faces)
spread over the block, every observation a pulse of one line hitting one plane, cast with
the TRUE sensor (bore-sight and range bias errors) through plugin.core.georeferencing; the
problem carries the a priori sensor (zero errors), as the pipeline gives it, and the default
trajectory model (per-strip corrections varying in time, knots 1 s apart, Gauss-Markov priors,
variance components).

Reference: linear extrapolation from the smallest size (ratio = extrapolated / measured,
1 = linear, < 1 super-linear), the fitted exponent of time vs N, and the target of one
iteration with 10^6 observations under 1 s. "Iteration" is one call of the module's
iteration step as the adjustment itself times it (result.history[i]["seconds"]: linearise,
reduce, solve, update); the 1-iteration adjust() call adds validation, the estimability check
and the statistics. Peak memory by tracemalloc (numpy's allocations included) in separate,
untimed runs.
"""

import time
import tracemalloc

import numpy as np

from plugin.core.adjustment.problem import AdjustmentProblem, AdjustOptions, PlaneInit, TrajectoryModel, plane_basis
from plugin.core.adjustment.solve import adjust
from plugin.core.geo.ellipsoid import ecef_to_geodetic
from plugin.core.geo.sensor import SensorModel, inverse_ecef

from . import synth
from .common import fit_exponent

TARGET_ITERATION_S = 1.0
TARGET_N = 1_000_000
TRUE_SENSOR = SensorModel.from_degrees(lever_arm=(0.2, 0.0, -0.3), boresight_deg=(0.05, -0.08, 0.12),
                                           range_bias=0.06)
APRIORI_SENSOR = SensorModel.from_degrees(lever_arm=(0.2, 0.0, -0.3))
#: the per-pulse noise drawn; the adjustment's sigmas add the trajectory's slow and wandering
#: errors (the default model: time-varying corrections with Gauss-Markov priors)
SIGMAS = {"position_h": 0.05, "position_v": 0.05, "roll_pitch": np.radians(0.005), "heading": np.radians(0.005),
          "range": 0.025, "scan_angle": np.radians(0.001)}
MODEL_SIGMAS = {"position_h": 0.02, "position_v": 0.02, "roll_pitch": np.radians(0.002), "heading": np.radians(0.002),
                "position_wander": 0.0125, "attitude_wander": np.radians(0.002), "position_noise": 0.05,
                "attitude_noise": np.radians(0.005), "range": 0.025, "scan_angle": np.radians(0.001)}
SPEED = 60.0          # m/s along the lines
LINE_GAP_S = 60.0     # between the starts of two lines
# (heading of the line in degrees, start point east, north in frame L)
LINES = ((90.0, -400.0, -150.0), (270.0, 400.0, 150.0), (0.0, -100.0, -400.0), (180.0, 100.0, 400.0))
FLY_HEIGHT = 800.0
PLANE_RADIUS = 6.0
POINTS_PER_PLANE = 1600


def _line_state(k, s):
    """Aircraft position (frame L) and attitude at along-track distance s on line k."""
    h, x0, y0 = LINES[k]
    u = np.array([np.sin(np.radians(h)), np.cos(np.radians(h)), 0.0])
    pos = np.array([x0, y0, FLY_HEIGHT]) + s[:, None] * u + np.column_stack(
        [np.zeros_like(s), np.zeros_like(s), 1.5 * np.sin(s / 300.0)])
    att = (np.radians(1.5) * np.sin(s / 200.0), np.radians(1.0) + np.radians(0.5) * np.cos(s / 300.0),
           np.radians(h) + np.radians(1.0) * np.sin(s / 250.0))
    return pos, att, u


def make_problem(n_obs, seed=0):
    """An AdjustmentProblem with n_obs observations (4 strips) and its true sensor."""
    rng = np.random.default_rng(seed)
    frame = synth.frame()
    n_planes = max(20, n_obs // POINTS_PER_PLANE)
    slope = np.where(np.arange(n_planes) % 3 == 0, rng.uniform(0.0, 5.0, n_planes), rng.uniform(15.0, 45.0, n_planes))
    az = rng.uniform(0.0, 2 * np.pi, n_planes)
    sl = np.radians(slope)
    normals = np.column_stack([np.sin(sl) * np.sin(az), np.sin(sl) * np.cos(az), np.cos(sl)])
    centres = np.column_stack([rng.uniform(-250, 250, (n_planes, 2)), rng.uniform(0, 15, n_planes)])
    plane = rng.integers(0, n_planes, n_obs)
    strip = rng.integers(0, len(LINES), n_obs)
    e1, e2 = plane_basis(normals)
    ab = rng.uniform(-PLANE_RADIUS, PLANE_RADIUS, (n_obs, 2))
    target = centres[plane] + ab[:, :1] * e1[plane] + ab[:, 1:] * e2[plane]
    target_ecef = frame.to_ecef(target)
    pos = np.empty((n_obs, 3))
    att = np.empty((3, n_obs))
    s = np.empty(n_obs)
    for k in range(len(LINES)):
        m = strip == k
        _, x0, y0 = LINES[k]
        _, _, u = _line_state(k, np.zeros(1))
        s[m] = (target[m] - np.array([x0, y0, 0.0])) @ u
    for _ in range(4):   # move each pulse along its line until the scan plane holds its target
        for k in range(len(LINES)):
            m = strip == k
            p, a, _ = _line_state(k, s[m])
            pos[m] = p
            att[:, m] = a
        pe = frame.to_ecef(pos)
        lat, lon, _ = ecef_to_geodetic(pe)
        rho, theta, along = inverse_ecef(target_ecef, pe, lat, lon, *att, TRUE_SENSOR)
        s += along
    # observation noise at the a priori sigmas: position (NED), attitude, range, scan angle
    r_nl = frame.r_n2l(lat, lon)
    ned = rng.normal(0.0, 1.0, (n_obs, 3)) * [SIGMAS["position_h"], SIGMAS["position_h"], SIGMAS["position_v"]]
    pos_l = frame.from_ecef(pe) + np.einsum("nij,nj->ni", r_nl, ned)
    att += rng.normal(0.0, 1.0, (3, n_obs)) * np.array([SIGMAS["roll_pitch"], SIGMAS["roll_pitch"],
                                                         SIGMAS["heading"]])[:, None]
    rho = rho + rng.normal(0.0, SIGMAS["range"], n_obs)
    theta = theta + rng.normal(0.0, SIGMAS["scan_angle"], n_obs)
    d = -np.einsum("ij,ij->i", normals, centres)
    inits = []
    for j in range(n_planes):   # start planes as the a priori data would give them
        nj = normals[j] + rng.normal(0.0, 0.002, 3)
        nj /= np.linalg.norm(nj)
        inits.append(PlaneInit(normal=nj, d=float(d[j] + rng.normal(0.0, 0.2)), plane_id=j + 1))
    problem = AdjustmentProblem(
        sensor=APRIORI_SENSOR, pos=pos_l, r_nl=r_nl, roll=att[0], pitch=att[1],
        heading=att[2], rho=rho, theta=theta, strip=strip, plane=plane, planes=inits, sigmas=dict(MODEL_SIGMAS),
        params={}, time=300000.0 + strip * LINE_GAP_S + (s + 600.0) / SPEED, trajectory=TrajectoryModel(),
        n_strips=len(LINES), point_id=np.arange(n_obs))
    return problem


def _timed_adjust(problem, repeats=1, **options):
    """adjust() ``repeats`` times: (best wall time, shortest first iteration, iteration times of
    the best call, its result). The iteration times are the adjustment's own (result.history's
    "seconds": linearise, reduce, solve, update)."""
    best, first = None, float("inf")
    for _ in range(max(int(repeats), 1)):
        t = time.perf_counter()
        res = adjust(problem, AdjustOptions(**options))
        t = time.perf_counter() - t
        times = [h["seconds"] for h in res.history]
        first = min(first, times[0])
        if best is None or t < best[0]:
            best = (t, times, res)
    return best[0], first, best[1], best[2]


def _repeats(n, repeats):
    """More repeats for the small sizes, whose times are a few milliseconds."""
    return max(int(repeats), min(10, 200_000 // n))


def _peak_mb(problem, **options):
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        base = tracemalloc.get_traced_memory()[0]
        adjust(problem, AdjustOptions(**options))
        return (tracemalloc.get_traced_memory()[1] - base) / 2 ** 20
    finally:
        tracemalloc.stop()


def _errors(res):
    """Estimate minus truth of the determinable quantities (deg, m)."""
    sab = TRUE_SENSOR.scan_angle_bias
    return {"boresight_roll_minus_scan_offset_deg": float(np.degrees(
                (res.sensor.boresight[0] - res.sensor.scan_angle_bias) - (TRUE_SENSOR.boresight[0] - sab))),
            "boresight_pitch_deg": float(np.degrees(res.sensor.boresight[1] - TRUE_SENSOR.boresight[1])),
            "boresight_heading_deg": float(np.degrees(res.sensor.boresight[2] - TRUE_SENSOR.boresight[2])),
            "range_bias_m": float(res.sensor.range_bias - TRUE_SENSOR.range_bias)}


def run(sizes, repeats=1, progress=print):
    rows = []
    adjust(make_problem(2000, seed=1))   # warm-up: lazy imports (scipy.stats) out of the timings
    for n in sizes:
        t = time.perf_counter()
        problem = make_problem(n)
        build_s = time.perf_counter() - t
        one_s, iteration_s, _, _ = _timed_adjust(problem, _repeats(n, repeats), max_iterations=1, snooping=False)
        solve_s, _, its, res = _timed_adjust(problem, _repeats(n, 1))
        row = {"n_obs": n, "n_planes": len(problem.planes), "n_strips": len(LINES), "build_s": build_s,
               "iteration_s": iteration_s, "one_iteration_call_s": one_s, "solve_s": solve_s,
               "solve_iteration_mean_s": float(np.mean(its)), "iterations": res.iterations, "rounds": res.rounds,
               "n_rejected": res.n_rejected, "converged": res.converged, "sigma0": res.sigma0,
               "errors": _errors(res),
               "peak_mb_one_iteration": _peak_mb(problem, max_iterations=1, snooping=False),
               "peak_mb_solve": _peak_mb(problem)}
        rows.append(row)
        progress(f"  adjustment {n:,} observations: iteration {row['iteration_s']:.2f} s, 1-iteration adjust() "
                 f"{one_s:.2f} s, solve {solve_s:.2f} s ({res.iterations} iterations, {res.rounds} snooping "
                 f"rounds), peak {row['peak_mb_solve']:.0f} MB")
    n0 = rows[0]
    for r in rows:
        f = r["n_obs"] / n0["n_obs"]
        r["us_per_obs_iteration"] = r["iteration_s"] / r["n_obs"] * 1e6
        r["us_per_obs_one_iteration_call"] = r["one_iteration_call_s"] / r["n_obs"] * 1e6
        r["us_per_obs_solve"] = r["solve_s"] / r["n_obs"] * 1e6
        r["bytes_per_obs_solve"] = r["peak_mb_solve"] * 2 ** 20 / r["n_obs"]
        r["ratio_iteration"] = n0["iteration_s"] * f / r["iteration_s"]
        r["ratio_one_iteration_call"] = n0["one_iteration_call_s"] * f / r["one_iteration_call_s"]
        r["ratio_solve"] = n0["solve_s"] * f / r["solve_s"]
    ns = [r["n_obs"] for r in rows]
    big = [r for r in rows if r["n_obs"] == TARGET_N]
    return {"reference": "linear extrapolation from the smallest size",
            "ratio_definition": "extrapolated time / measured time (1 = linear, < 1 super-linear)",
            "target": f"one iteration with {TARGET_N:,} observations < {TARGET_ITERATION_S} s; linear growth",
            "rows": rows,
            "exponent_one_iteration_call": fit_exponent(ns, [r["one_iteration_call_s"] for r in rows]),
            "exponent_iteration": fit_exponent(ns, [r["iteration_s"] for r in rows]),
            "exponent_solve": fit_exponent(ns, [r["solve_s"] for r in rows]),
            "exponent_memory": fit_exponent(ns, [r["peak_mb_solve"] for r in rows]),
            "meets_target": (big[0]["iteration_s"] < TARGET_ITERATION_S) if big else None}
