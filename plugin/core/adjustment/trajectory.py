"""The per-strip trajectory corrections: knots where a strip has planes, each point's place
between two knots, and the Gauss-Markov priors of the knot values."""

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import AdjustmentError, ConfigError
from ..geo.trajectory_correction import TrajectoryCorrection
from .problem import COMPONENT_NAMES, COMPONENTS, TrajectoryModel


@dataclass
class KnotLayout:
    """Where the trajectory parameters are: per strip its knot times, the parameters of knot k,
    component c at ``start[s] + k * n_comp + c`` (within the trajectory block).

    span: per strip (first, last) time of its points; state: per strip and knot the aircraft
    (position in L (K, 3), roll, pitch, heading (K, 3), R_n^L (K, 3, 3)) at the nearest point."""

    components: tuple
    knots: list
    start: np.ndarray
    span: list
    spacing_s: float | None
    state: list
    notes: list = field(default_factory=list)

    @property
    def n_comp(self):
        return len(self.components)

    @property
    def size(self):
        return int(self.start[-1])

    def place(self, strip, time):
        """Per point: the first knot a of its interval, the second b (= a for a one-knot strip)
        and lambda in [0, 1] (the correction is (1 - lambda) x_a + lambda x_b)."""
        a = np.zeros(strip.size, dtype=np.int64)
        lam = np.zeros(strip.size)
        for s, kn in enumerate(self.knots):
            m = strip == s
            if kn.size < 2 or not m.any():
                continue
            t = time[m]
            i = np.clip(np.searchsorted(kn, t, side="right") - 1, 0, kn.size - 2)
            a[m] = i
            lam[m] = np.clip((t - kn[i]) / (kn[i + 1] - kn[i]), 0.0, 1.0)
        b = np.minimum(a + 1, np.array([k.size - 1 for k in self.knots])[strip])
        return a, b, lam

    def rows(self, strip, knot):
        """Parameter indices (n, n_comp) of the components of knot ``knot`` of strip ``strip``."""
        return (self.start[strip] + knot * self.n_comp)[:, None] + np.arange(self.n_comp)

    def comp_index(self, s, c):
        """Indices (K_s,) of component position c (0..n_comp - 1) over the knots of strip s."""
        return self.start[s] + np.arange(self.knots[s].size) * self.n_comp + c

    def corrections(self, values, sigmas=None):
        """One TrajectoryCorrection per strip from parameter values (and sigmas), zero where a
        component is not estimated."""
        out = []
        for s, kn in enumerate(self.knots):
            full = np.zeros((kn.size, 6))
            sig = np.zeros((kn.size, 6))
            for ci, c in enumerate(self.components):
                idx = self.comp_index(s, ci)
                full[:, c] = values[idx]
                if sigmas is not None:
                    sig[:, c] = sigmas[idx]
            out.append(TrajectoryCorrection(kn.copy(), full[:, :3], full[:, 3:],
                                            sig[:, :3] if sigmas is not None else None,
                                            sig[:, 3:] if sigmas is not None else None))
        return out


def place_knots(times, planes, spacing, min_planes):
    """Knot times of one strip: at its first and last point and about ``spacing`` apart
    between, each interval holding points of at least ``min_planes`` planes (an interval
    with fewer grows to the point where it has them). None or a short strip: one knot."""
    order = np.argsort(times, kind="stable")
    ts, ps = times[order], planes[order]
    t0, t1 = float(ts[0]), float(ts[-1])
    if spacing is None or t1 - t0 < 0.5 * spacing or np.unique(ps).size < 2 * min_planes:
        return np.array([0.5 * (t0 + t1)])
    knots, i = [t0], 0
    while True:
        target = knots[-1] + spacing
        if target >= t1 - 0.5 * spacing:
            break
        j = int(np.searchsorted(ts, target))
        if np.unique(ps[i:j]).size < min_planes:
            _, first = np.unique(ps[i:], return_index=True)
            first.sort()
            if first.size <= min_planes:
                break
            j = i + int(first[min_planes - 1]) + 1
            target = 0.5 * (ts[j - 1] + ts[j])
            if target >= t1 - 0.5 * spacing:
                break
        knots.append(float(target))
        i = j
    if len(knots) > 1:
        i_last = int(np.searchsorted(ts, knots[-1]))
        if np.unique(ps[i_last:]).size < min_planes:
            knots.pop()
    knots.append(t1)
    return np.asarray(knots)


def layout(model, time, strip, plane, n_strips, pos, att, rnl):
    """The KnotLayout of a TrajectoryModel for the points (strip, time, plane), growing the
    spacing while the parameters would exceed model.max_parameters."""
    comps = COMPONENTS.get(model.components)
    if comps is None:
        raise ConfigError("strip_offsets", f"{model.components!r} is not one of {', '.join(COMPONENTS)}")
    spacing = model.knot_spacing_s
    if spacing is not None and not (isinstance(spacing, (int, float)) and math.isfinite(spacing) and spacing > 0):
        raise ConfigError("trajectory_model.knot_spacing_s", f"expected a number of seconds > 0 or null, got {spacing!r}")
    if time is None and spacing is not None:
        spacing = None
    t = np.zeros(strip.size) if time is None else time
    notes = []
    while True:
        knots, span = [], []
        for s in range(n_strips):
            m = strip == s
            if not m.any():
                knots.append(np.zeros(1))
                span.append((0.0, 0.0))
                continue
            knots.append(place_knots(t[m], plane[m], spacing, model.min_planes_per_interval) if comps else
                         np.array([float(np.mean(t[m]))]))
            span.append((float(t[m].min()), float(t[m].max())))
        total = len(comps) * sum(k.size for k in knots)
        if spacing is None or total <= model.max_parameters:
            break
        spacing *= 1.25 * total / model.max_parameters
        notes.append(f"trajectory corrections: the knot spacing grew to {spacing:.3g} s to keep the "
                     f"parameters below {model.max_parameters}")
    start = np.concatenate([[0], np.cumsum([len(comps) * k.size for k in knots])]).astype(np.int64)
    state = []
    for s, kn in enumerate(knots):
        idx = np.flatnonzero(strip == s)
        if idx.size == 0:
            state.append((np.zeros((kn.size, 3)), np.zeros((kn.size, 3)), np.tile(np.eye(3), (kn.size, 1, 1))))
            continue
        o = idx[np.argsort(t[idx])]
        near = o[np.clip(np.searchsorted(t[o], kn), 0, o.size - 1)]
        state.append((pos[:, near].T.copy(), att[:, near].T.copy(), rnl[:, near].T.reshape(-1, 3, 3).copy()))
    return KnotLayout(components=comps, knots=knots, start=start, span=span, spacing_s=spacing, state=state,
                      notes=notes)


# --- priors ------------------------------------------------------------------------------
#: the six trajectory-prior variance components: (kind, part) with kind 0 position, 1 attitude
#: and part 0 the offset (constant over a strip), 1 the drift, 2 the wander; index = 3 kind + part
PRIOR_PARTS = ("position offset", "position drift", "position wander",
               "attitude offset", "attitude drift", "attitude wander")
#: the frames of the attitude corrections' slow parts (TrajectoryModel.attitude_frame)
ATTITUDE_FRAMES = ("navigation", "body")



@dataclass
class PriorBlock:
    """The prior of one component over the knots of all strips (strip -1; or one strip's), or
    of roll and pitch together (their slow parts are one tilt of the navigation frame):
    parameter indices, the component of each, and the covariance's three parts (offset, drift,
    wander), each (K, K); kind 0 position, 1 attitude. The precision with variance factors f is
    (sum_k f_k C_k)^-1."""

    strip: int
    components: tuple       # of COMPONENT_NAMES' numbers, in the order of ``index`` (equal runs)
    index: np.ndarray       # (K,) into the trajectory block
    parts: tuple            # (C_offset, C_drift, C_wander)
    kind: int

    @property
    def of_entry(self):
        """(K,) the component of each entry of ``index``."""
        return np.repeat(np.array(self.components), self.index.size // len(self.components))

    @property
    def name(self):
        return " and ".join(COMPONENT_NAMES[c] for c in self.components)

    def factor_index(self, part):
        return 3 * self.kind + part

    def covariance(self, factors):
        return sum(factors[self.factor_index(k)] * c for k, c in enumerate(self.parts))

    def precision(self, factors):
        try:
            P = np.linalg.inv(self.covariance(factors))
        except np.linalg.LinAlgError:
            raise AdjustmentError(f"trajectory prior of {self.name}: the covariance of the knots is singular; "
                                  "check the trajectory sigmas and correlation times") from None
        return 0.5 * (P + P.T)


def _mean_variance_factor(span, tau):
    """Variance of the mean of a unit Gauss-Markov process (time constant tau) over span."""
    x = span / tau if tau > 0 else math.inf
    if x < 1e-6:
        return 1.0
    return 2.0 / x * (1.0 - (1.0 - math.exp(-x)) / x)


def prior_blocks(lay, slow, fast, model):
    """One PriorBlock per component over the knots of all strips: the trajectory's error is one
    process in time, so the drift and the wander are Gauss-Markov processes over the whole
    flight (strips flown close in time share them), the offset is constant per strip:

        C(t, t') = s(t) s(t') (sigma_slow^2 (a [same strip] + (1 - a) exp(-|t - t'| / drift_time))
                   + sigma_wander^2 exp(-|t - t'| / wander_time)),

    a the model's offset share (position or attitude), s the trajectory's own accuracy over the
    configured one (1 without it). slow, fast: (6,)
    sigmas (east, north, up, roll, pitch, heading). A one-knot strip's own variance is that of
    the processes' mean over its span.

    With model.attitude_frame "navigation" roll and pitch share one block: their drift and
    wander are an INS's tilt of the navigation frame (north, east; independent processes of
    that covariance), which a knot at heading h sees as roll = cos h N + sin h E, pitch =
    -sin h N + cos h E: cov(roll_i, roll_j) = cov(pitch_i, pitch_j) = C cos(h_i - h_j),
    cov(roll_i, pitch_j) = C sin(h_i - h_j), so strips flown the other way share the tilt with
    the opposite sign (the offsets stay per strip and axis)."""
    strips = [s for s, kn in enumerate(lay.knots) if kn.size]
    times = np.concatenate([lay.knots[s] for s in strips])
    which = np.concatenate([np.full(lay.knots[s].size, s) for s in strips])
    scale = np.ones((times.size, 6))
    if model.accuracy is not None:
        try:
            pos_ned, att = model.accuracy.at(times)
        except Exception as exc:   # a reader's object: say what failed
            raise AdjustmentError(f"trajectory accuracy: cannot evaluate at the knots ({exc})") from None
        acc = np.column_stack([pos_ned[:, 1], pos_ned[:, 0], pos_ned[:, 2], att])
        total = np.hypot(slow, fast)
        good = np.isfinite(acc) & (acc > 0)
        scale = np.where(good, acc / np.where(total > 0, total, 1.0), 1.0)
    dt = np.abs(times[:, None] - times[None, :])
    same = which[:, None] == which[None, :]
    drift_corr = np.exp(-dt / model.drift_time_s)
    wander_corr = np.exp(-dt / model.wander_time_s)
    for s in strips:            # a one-knot strip stands for its mean over the strip
        if lay.knots[s].size == 1:
            i = int(np.flatnonzero(which == s)[0])
            L = lay.span[s][1] - lay.span[s][0]
            drift_corr[i, i] = _mean_variance_factor(L, model.drift_time_s)
            wander_corr[i, i] = _mean_variance_factor(L, model.wander_time_s)
    out = []
    tilt = model.attitude_frame == "navigation" and {3, 4} <= set(lay.components)
    heading = np.concatenate([lay.state[s][1][:, 2] for s in strips]) if tilt else None
    for ci, c in enumerate(lay.components):
        if tilt and c == 4:
            continue
        comps = (3, 4) if tilt and c == 3 else (c,)
        cols = [lay.components.index(k) for k in comps]
        amp = np.concatenate([scale[:, k] for k in comps])
        sc = np.outer(amp, amp)
        share = model.position_offset_share if c < 3 else model.attitude_offset_share
        if len(comps) == 2:   # one tilt (north, east) of the navigation frame seen along each knot's heading
            if slow[4] != slow[3] or fast[4] != fast[3]:
                raise AdjustmentError("trajectory prior in the navigation frame: roll and pitch need one accuracy "
                                      f"(got {math.degrees(slow[3]):.3g} and {math.degrees(slow[4]):.3g} deg); "
                                      "or set trajectory_model.attitude_frame to body")
            same_c, drift_c, wander_c = np.kron(np.eye(2), same), _tilt(drift_corr, heading), _tilt(wander_corr, heading)
        else:
            same_c, drift_c, wander_c = same, drift_corr, wander_corr
        parts = (sc * slow[c] ** 2 * share * same_c,
                 sc * slow[c] ** 2 * (1 - share) * drift_c,
                 sc * fast[c] ** 2 * wander_c)
        index = np.concatenate([lay.comp_index(s, ci2) for ci2 in cols for s in strips])
        pb = PriorBlock(strip=-1, components=comps, index=index, parts=parts, kind=0 if c < 3 else 1)
        pb.precision(np.ones(len(PRIOR_PARTS)))    # refuses a singular covariance before any work
        out.append(pb)
    return out


def _tilt(base, heading):
    """The (2K, 2K) covariance of roll and pitch at knots of ``heading`` (K,) when they are one
    tilt (north, east) of the navigation frame, each axis of correlation ``base`` (K, K)."""
    dh = heading[:, None] - heading[None, :]
    cos, sin = np.cos(dh), np.sin(dh)
    return np.block([[base * cos, base * sin], [-base * sin, base * cos]])


def check_model(model):
    """Validate a TrajectoryModel (ConfigError naming the set-up key)."""
    if not isinstance(model, TrajectoryModel):
        raise AdjustmentError(f"problem.trajectory: expected a TrajectoryModel, got {type(model).__name__}")
    if model.components not in COMPONENTS:
        raise ConfigError("strip_offsets", f"{model.components!r} is not one of {', '.join(COMPONENTS)}")
    for key in ("drift_time_s", "wander_time_s"):
        v = getattr(model, key)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ConfigError(f"trajectory_model.{key}", f"expected a number of seconds > 0, got {v!r}")
    if model.attitude_frame not in ATTITUDE_FRAMES:
        raise ConfigError("trajectory_model.attitude_frame",
                          f"{model.attitude_frame!r} is not one of {', '.join(ATTITUDE_FRAMES)}")
    for key in ("position_offset_share", "attitude_offset_share"):
        v = getattr(model, key)
        if not (isinstance(v, (int, float)) and 0.0 <= v < 1.0):
            raise ConfigError(f"trajectory_model.{key}", f"expected a fraction in [0, 1), got {v!r}")
    if not isinstance(model.min_planes_per_interval, int) or model.min_planes_per_interval < 1:
        raise ConfigError("trajectory_model.min_planes_per_interval",
                          f"expected an integer >= 1, got {model.min_planes_per_interval!r}")
