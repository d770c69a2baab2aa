"""Synthetic calibration flights made here with the geo-referencing model: rays of a TRUE sensor
model intersect known planes, the recorded trajectory is the true one minus its errors (constant
per strip, or wandering within a strip), noise is added to the observations, and the adjustment
starts from the a priori (zero) values."""

import math

import numpy as np

from plugin.core.adjustment.problem import AdjustmentProblem, ParamSpec, PlaneInit, TrajectoryModel
from plugin.core.config import PARAMETERS
from plugin.core.geo.ellipsoid import ecef_to_geodetic
from plugin.core.geo.frames import LocalFrame
from plugin.core.geo.rotations import r_b2n
from plugin.core.geo.sensor import SensorModel, body_vector

FRAME = LocalFrame(math.radians(47.0), math.radians(8.0), 400.0)
SIGMAS = {"position_h": 0.01, "position_v": 0.01, "roll_pitch": math.radians(0.0007),
          "heading": math.radians(0.0015), "range": 0.01, "scan_angle": math.radians(0.0005)}
TRUE = SensorModel.from_degrees(lever_arm=(0.1, 0.0, -0.2), boresight_deg=(0.05, -0.04, 0.08),
                                range_bias=0.05, scan_angle_bias_deg=0.01)
APRIORI = SensorModel(lever_arm=np.array([0.1, 0.0, -0.2]))
#: (east, north, half size, slope deg, aspect deg) of the plane patches in frame L
ROOFS = [(-250, 350, 15, 35, 90), (-100, 350, 15, 30, 0), (100, 350, 15, 40, 270), (250, 350, 15, 30, 180),
         (-250, 120, 15, 40, 270), (-100, 120, 15, 30, 45), (100, 120, 15, 35, 90), (250, 120, 15, 25, 315),
         (-250, -150, 15, 30, 180), (-100, -150, 15, 40, 90), (100, -150, 15, 30, 225), (250, -150, 15, 40, 270),
         (0, 0, 20, 0, 0), (-150, -380, 20, 2, 60), (150, -380, 15, 35, 135)]
FLAT = [(x, y, s, 0.0, 0.0) for x, y, s, _, _ in ROOFS]
#: (start east, start north, course deg, height, length): opposite directions, two heights, a cross line
STRIPS = [(-400, -600, 0, 1000, 1200), (400, 600, 180, 1000, 1200), (0, -600, 0, 1500, 1200),
          (-600, 0, 90, 1100, 1200)]
SPEED = 60.0
T0 = 300000.0          # GPS seconds of week of the first strip
STRIP_GAP_S = 100.0    # between the starts of two strips (beyond their length)


def plane_normal(slope_deg, aspect_deg):
    s, a = math.radians(slope_deg), math.radians(aspect_deg)
    return np.array([math.sin(s) * math.sin(a), math.sin(s) * math.cos(a), math.cos(s)])


def town(rng, half=700.0, step=55.0, half_size=(8.0, 14.0)):
    """A block of roof faces and a few flat patches on a jittered grid: planes all along the strips."""
    out = []
    for e in np.arange(-half, half + 1, step):
        for n in np.arange(-half, half + 1, step):
            u = rng.uniform()
            slope = rng.uniform(0.0, 3.0) if u < 0.15 else rng.uniform(20.0, 45.0)
            out.append((e + rng.uniform(-10, 10), n + rng.uniform(-10, 10), rng.uniform(*half_size), slope,
                        rng.uniform(0, 360)))
    return out


def long_strips(length=1600.0, heights=(700.0, 900.0)):
    """Six strips over town(): two opposite pairs, a third along-track line and two cross lines."""
    h1, h2 = heights
    return [(-250, -length / 2, 0, h1, length), (250, length / 2, 180, h1, length),
            (0, -length / 2, 0, h2, length), (-length / 2, -200, 90, h1, length),
            (length / 2, 200, 270, h1, length), (-length / 2, 250, 90, h2, length)]


def trajectory(spec, t, phase, wiggle=1.0):
    """Positions in L and attitude of strip `spec` at times t (s since its start)."""
    e0, n0, course, height, _ = spec
    c = math.radians(course)
    u = np.array([math.sin(c), math.cos(c), 0.0])
    pos = np.array([e0, n0, height]) + SPEED * t[:, None] * u
    pos[:, 2] += 0.5 * np.sin(0.05 * t + phase)
    roll = wiggle * np.radians(1.5) * np.sin(0.4 * t + phase)
    pitch = np.radians(1.0) + wiggle * np.radians(0.8) * np.sin(0.25 * t + 2 * phase)
    heading = c + wiggle * np.radians(1.0) * np.sin(0.1 * t + 3 * phase)
    return pos, roll, pitch, heading


def r_nl_at(pos_l):
    lat, lon, _ = ecef_to_geodetic(FRAME.to_ecef(pos_l))
    return FRAME.r_n2l(lat, lon)


def look(x, spec, t, phase, sensor, wiggle):
    """Scanner-frame vector u of targets x (N, 3) seen at times t."""
    pos, roll, pitch, heading = trajectory(spec, t, phase, wiggle)
    rnl = r_nl_at(pos)
    m = rnl @ r_b2n(roll, pitch, heading)
    rb = np.einsum("nji,nj->ni", m, x - pos)
    return (rb - sensor.lever_arm) @ sensor.r_scanner_to_body(), pos, roll, pitch, heading, rnl


HEIGHT_ERRORS = np.array([[0, 0, dz, 0, 0, 0] for dz in (0.03, -0.02, 0.01, 0.0)])


def strip_start(k, strips):
    return T0 + sum(s[4] / SPEED + STRIP_GAP_S for s in strips[:k])


def simulate(seed, n_per_group=50, planes=ROOFS, strips=STRIPS, true=TRUE, apriori=APRIORI, sigmas=SIGMAS,
             errors=HEIGHT_ERRORS, trajectory_model=None, blunders=0.0, shift=None, params=None, fov_deg=40,
             wiggle=1.0, noise=None, group_offsets_m=None, **problem_kw):
    """A synthetic AdjustmentProblem and its truth. errors: (strips, 6) each strip's constant
    trajectory error (position in L, roll, pitch, heading), or a callable errors(k, t) -> (N, 6)
    of strip k at GPS times t: recorded = true - error, so the correction to estimate is +error.
    Per-pulse noise at the sigmas (the noise keys when given; ``noise`` overrides them: a dict of
    the sigmas actually drawn). shift = (plane, strip, metres) moves one strip's points of one plane
    along the plane normal (a plane that does not match); group_offsets_m moves every strip's points
    of every plane by an offset of that sigma (surfaces a little off their planes)."""
    rng = np.random.default_rng(seed)
    rng_offsets = np.random.default_rng([seed, 77])
    if not callable(errors):
        const = np.asarray(errors, dtype=float)

        def errors(k, t, const=const):
            return np.broadcast_to(const[k], (t.size, 6))
    cols = {k: [] for k in ("pos", "rnl", "roll", "pitch", "heading", "rho", "theta", "strip", "plane", "x", "time")}
    for k, spec in enumerate(strips):
        phase = 0.7 * k
        t_start = strip_start(k, strips)
        xs, js = [], []
        for j, (e, n, half, slope, aspect) in enumerate(planes):
            nv = plane_normal(slope, aspect)
            xy = np.array([e, n]) + rng.uniform(-half, half, (n_per_group, 2))
            z = -(nv[0] * (xy[:, 0] - e) + nv[1] * (xy[:, 1] - n)) / nv[2]
            x = np.column_stack([xy, z])
            if shift is not None and shift[0] == j and shift[1] == k:
                x = x + shift[2] * nv
            if group_offsets_m:
                x = x + rng_offsets.normal(0.0, group_offsets_m) * nv
            xs.append(x)
            js.append(np.full(n_per_group, j))
        x, jj = np.concatenate(xs), np.concatenate(js)
        c = math.radians(spec[2])
        t = ((x[:, 0] - spec[0]) * math.sin(c) + (x[:, 1] - spec[1]) * math.cos(c)) / SPEED
        near = (t > -5) & (t < spec[4] / SPEED + 5)
        x, jj, t = x[near], jj[near], t[near]
        for _ in range(8):   # Newton on the along-track component
            u0 = look(x, spec, t, phase, true, wiggle)[0][:, 0]
            u1 = look(x, spec, t + 1e-3, phase, true, wiggle)[0][:, 0]
            t = t - u0 / ((u1 - u0) / 1e-3)
        u, pos, roll, pitch, heading, rnl = look(x, spec, t, phase, true, wiggle)
        assert np.abs(u[:, 0]).max() < 1e-6
        theta = np.arctan2(u[:, 1], u[:, 2])
        ok = (np.abs(theta) < math.radians(fov_deg)) & (t > 0) & (t < spec[4] / SPEED)
        rho = np.hypot(u[:, 1], u[:, 2])
        err = np.asarray(errors(k, t_start + t[ok]), dtype=float)
        cols["pos"].append(pos[ok] - err[:, :3])
        for name, val in (("rnl", rnl[ok]), ("roll", roll[ok] - err[:, 3]), ("pitch", pitch[ok] - err[:, 4]),
                          ("heading", heading[ok] - err[:, 5]),
                          ("rho", ((rho - true.range_bias) / (1 + true.range_scale))[ok]),
                          ("theta", (theta - true.scan_angle_bias)[ok]), ("x", x[ok]), ("time", t_start + t[ok]),
                          ("plane", jj[ok])):
            cols[name].append(val)
        cols["strip"].append(np.full(ok.sum(), k))
    a = {k: np.concatenate(v) for k, v in cols.items()}
    n = a["rho"].size
    s = dict(sigmas, **(noise or {}))
    if "position_noise" in s:
        sp, sa = [s["position_noise"]] * 3, [s["attitude_noise"]] * 3
    else:
        sp, sa = [s["position_h"], s["position_h"], s["position_v"]], [s["roll_pitch"], s["roll_pitch"], s["heading"]]
    a["pos"] = a["pos"] + np.einsum("nij,nj->ni", a["rnl"], rng.normal(0, 1, (n, 3)) * sp)
    a["roll"] = a["roll"] + rng.normal(0, sa[0], n)
    a["pitch"] = a["pitch"] + rng.normal(0, sa[1], n)
    a["heading"] = a["heading"] + rng.normal(0, sa[2], n)
    a["rho"] = a["rho"] + rng.normal(0, s["range"], n)
    a["theta"] = a["theta"] + rng.normal(0, s["scan_angle"], n)
    bad = np.zeros(n, dtype=bool)
    if blunders:
        bad[rng.choice(n, int(round(blunders * n)), replace=False)] = True
        a["rho"][bad] += rng.choice([-1, 1], bad.sum()) * rng.uniform(0.5, 2.0, bad.sum())
    if trajectory_model is None:
        trajectory_model = TrajectoryModel(components="z", knot_spacing_s=None, free=True)
    problem = AdjustmentProblem(
        sensor=apriori, pos=a["pos"], r_nl=a["rnl"], roll=a["roll"], pitch=a["pitch"], heading=a["heading"],
        rho=a["rho"], theta=a["theta"], strip=a["strip"], plane=a["plane"], planes=[], time=a["time"],
        sigmas=dict(sigmas), params=params if params is not None else default_params(),
        trajectory=trajectory_model, n_strips=len(strips), point_id=np.arange(n) + 1000, **problem_kw)
    problem.planes = fit_planes(problem, len(planes))
    keep = np.bincount(problem.plane, minlength=len(planes)) > 0
    if not keep.all():        # planes no strip saw
        new = np.cumsum(keep) - 1
        problem.plane = new[problem.plane]
        problem.planes = [p for p, k in zip(problem.planes, keep) if k]
    return problem, {"bad": bad, "x": a["x"], "errors": errors}


def default_params(**kw):
    p = {n: ParamSpec("fixed") for n in PARAMETERS}
    for n in ("boresight_roll", "boresight_pitch", "boresight_heading", "range_bias", "scan_angle_bias"):
        p[n] = ParamSpec("free")
    p.update(kw)
    return p


def fit_planes(problem, n_planes):
    """Start planes: least-squares fits of the points georeferenced with the a priori sensor."""
    rb = body_vector(problem.rho, problem.theta, problem.sensor)
    rn = np.einsum("nij,nj->ni", r_b2n(problem.roll, problem.pitch, problem.heading), rb)
    p = problem.pos + np.einsum("nij,nj->ni", problem.r_nl, rn)
    out = []
    for j in range(n_planes):
        q = p[problem.plane == j]
        if q.shape[0] < 3:
            out.append(PlaneInit(normal=np.array([0.0, 0.0, 1.0]), d=0.0, plane_id=100 + j))
            continue
        c = q.mean(axis=0)
        nv = np.linalg.svd(q - c, full_matrices=False)[2][-1]
        nv = nv if nv[2] >= 0 else -nv
        out.append(PlaneInit(normal=nv, d=float(-nv @ c), plane_id=100 + j))
    return out


# --- realistic trajectory errors (issue 13's profile) -------------------------------------------
#: issue 13's realistic profile as the simulator draws it: a constant offset per strip, two
#: Gauss-Markov wanders continuous over the whole flight (correlation times drawn per component in
#: the two bands), white noise per pulse (simulate's noise); heading 1.5 times the roll and pitch
GM_PROFILE = {"constant_m": (0.01, 0.02), "constant_deg": (0.0003, 0.0005), "wander_m": (0.01, 0.015),
              "wander_deg": (0.0015, 0.0025), "tau_s": ((3.0, 30.0), (60.0, 600.0)), "heading_factor": 1.5}


def _gauss_markov(rng, n, step, tau, sigma):
    phi = math.exp(-step / tau)
    x = np.empty(n)
    x[0] = rng.normal(0.0, sigma)
    e = rng.normal(0.0, sigma * math.sqrt(1 - phi ** 2), n)
    for i in range(1, n):
        x[i] = phi * x[i - 1] + e[i]
    return x


def gauss_markov_errors(rng, strips, profile=GM_PROFILE, constant_only=False, step=1.0, frame="navigation"):
    """errors(k, t) -> (N, 6) for simulate: per strip constants (sigma drawn once per flight),
    and (unless constant_only) two Gauss-Markov wanders on one grid over the whole flight,
    cubic spline between the grid points. frame "navigation": the wanders' roll and pitch are
    an INS's tilt about north and east, which strip k sees along its course h (roll = cos h N +
    sin h E, pitch = -sin h N + cos h E); "body": roll and pitch as drawn on every course."""
    from scipy.interpolate import CubicSpline

    factor = np.array([1.0, 1.0, 1.0, 1.0, 1.0, profile["heading_factor"]])
    unit = np.array([1.0, 1.0, 1.0] + [math.pi / 180] * 3)
    sc = np.array([rng.uniform(*profile["constant_m"])] * 3 + [rng.uniform(*profile["constant_deg"])] * 3)
    const = rng.normal(0.0, 1.0, (len(strips), 6)) * sc * factor * unit
    t_end = strip_start(len(strips), strips)
    n = int(math.ceil((t_end - T0 + 20.0) / step)) + 1
    grid_t = T0 - 10.0 + np.arange(n) * step
    grid = np.zeros((n, 6))
    if not constant_only:
        for band in profile["tau_s"]:
            sm, sd = rng.uniform(*profile["wander_m"]), rng.uniform(*profile["wander_deg"])
            sig = np.array([sm] * 3 + [sd] * 3) * factor * unit
            for c in range(6):
                grid[:, c] += _gauss_markov(rng, n, step, rng.uniform(*band), sig[c])
    spline = CubicSpline(grid_t, grid, axis=0)

    def errors(k, t):
        w = spline(np.asarray(t, float))
        if frame == "navigation":
            h = math.radians(strips[k][2])
            north, east = w[:, 3].copy(), w[:, 4].copy()
            w[:, 3], w[:, 4] = math.cos(h) * north + math.sin(h) * east, -math.sin(h) * north + math.cos(h) * east
        return const[k] + w
    return errors


def gauss_markov_sigmas(profile=GM_PROFILE):
    """The adjustment's sigmas for GM_PROFILE: slow part = the offset and the 60-600 s wander,
    wander = the 3-30 s one, per-pulse noise = the white noise, heading 1.5 times."""
    cm, cd = np.mean(profile["constant_m"]), math.radians(np.mean(profile["constant_deg"]))
    wm, wd = np.mean(profile["wander_m"]), math.radians(np.mean(profile["wander_deg"]))
    hf = profile["heading_factor"]
    return {"position_h": math.hypot(cm, wm), "position_v": math.hypot(cm, wm), "roll_pitch": math.hypot(cd, wd),
            "heading": hf * math.hypot(cd, wd), "position_wander": wm, "attitude_wander": wd, "heading_wander": hf * wd,
            "position_noise": 0.002, "attitude_noise": math.radians(0.0003), "range": 0.02,
            "scan_angle": math.radians(0.0007)}
