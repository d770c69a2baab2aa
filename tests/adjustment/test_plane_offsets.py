"""The offsets of the strips on the planes (problem.sigmas plane_strip): a strip's points on a
plane may sit off it by a random offset beyond their noise (a surface not quite planar, trajectory
jitter between the knots). One offset per (plane, strip, interval) group, eliminated per group,
its variance estimated with the variance components: the sigmas stay honest where the points'
noise alone would make them optimistic, and the redundancy still adds up to the degrees of freedom."""

import types

import numpy as np
import pytest
from plugin.core.adjustment.normals import eliminate_offsets
from plugin.core.adjustment.problem import OFFSET_CLASSES
from plugin.core.adjustment.solve import adjust

from tests.adjustment import flights

TRUE = {"boresight_roll": flights.TRUE.boresight[0] - flights.TRUE.scan_angle_bias,
        "boresight_pitch": flights.TRUE.boresight[1], "boresight_heading": flights.TRUE.boresight[2],
        "range_bias": flights.TRUE.range_bias}


def test_eliminating_a_groups_offset_is_the_schur_complement_of_the_offset_as_a_parameter():
    rng = np.random.default_rng(3)
    n, nv, nc, one, k, u = 40, 5, 3, 2, 1.0 / 0.004 ** 2, 0.0013
    V = rng.normal(size=(nv, n))
    V[one] = 1.0
    Bc, W, w = rng.normal(size=(nc, n)), rng.uniform(500, 2000, n), rng.normal(0, 0.01, n)
    Gam, GB, gam = (V * W) @ V.T, (Bc * W) @ V.T, (V * W) @ w
    Z = np.vstack([Bc, V, np.ones(n)])       # explicit: the offset as one more parameter, its prior 0 +- 1/sqrt(k)
    M = (Z * W) @ Z.T
    M[-1, -1] += k
    rhs = -(Z * W) @ w
    rhs[-1] -= k * u
    schur = M[:-1, :-1] - np.outer(M[:-1, -1], M[-1, :-1]) / M[-1, -1]
    r_schur = rhs[:-1] - M[:-1, -1] * rhs[-1] / M[-1, -1]
    G2, GB2, g2, (cal_down, cal_rhs) = eliminate_offsets(types.SimpleNamespace(u=np.array([u])), k, Gam[None],
                                                         GB[None], gam[None], one)
    assert np.allclose(G2[0], schur[nc:, nc:], rtol=1e-10, atol=1e-6)
    assert np.allclose(GB2[0], schur[:nc, nc:], rtol=1e-10, atol=1e-6)
    assert np.allclose((Bc * W) @ Bc.T - cal_down, schur[:nc, :nc], rtol=1e-10, atol=1e-6)
    assert np.allclose(-g2[0], r_schur[nc:], rtol=1e-10, atol=1e-9)
    assert np.allclose(-(Bc @ (W * w)) + cal_rhs, r_schur[:nc], rtol=1e-10, atol=1e-9)


def _adjust(seed, plane_strip):
    problem, _ = flights.simulate(seed, n_per_group=200, group_offsets_m=0.005)
    problem.sigmas = dict(problem.sigmas, plane_strip=plane_strip)
    return adjust(problem)


def test_the_redundancy_adds_up_and_the_offsets_variance_is_the_datas():
    res = _adjust(11, 0.002)
    offsets = {c.name: c for c in res.variance_components if c.kind == "plane offsets"}
    assert list(offsets) == [f"offsets of the strips on {c}" for c in OFFSET_CLASSES]   # the two flat patches, the roofs
    r_points = float(np.nansum(np.where(res.rejected, np.nan, res.redundancy)))
    r_rest = sum(c.redundancy for c in res.variance_components if c.kind != "points")
    assert r_points + r_rest == pytest.approx(res.dof, rel=1e-6)
    roofs = offsets[f"offsets of the strips on {OFFSET_CLASSES[1]}"]
    assert roofs.estimated and 0.002 * np.sqrt(roofs.factor) * res.sigma0 == pytest.approx(0.005, rel=0.3)


def test_with_offsets_on_the_planes_the_sigmas_are_honest_only_when_modelled():
    z = {0.0: [], 0.003: []}
    for seed in range(20, 26):
        for ps in z:
            res = _adjust(seed, ps)
            z[ps] += [(res.values[n] - TRUE[n]) / res.sigmas[n] for n in TRUE]
    rms = {ps: float(np.sqrt(np.mean(np.square(v)))) for ps, v in z.items()}
    assert rms[0.003] < 1.5 < 2.0 < rms[0.0], rms


def test_the_offsets_factors_steps_are_extrapolated_where_they_shrink_steadily():
    """Foerstner's step of the offsets shrinks by a steady ratio: after two steps of one way the
    extrapolation lands where the steps lead (in the logarithm); a step that turns back, or the
    first one, is taken as it is."""
    from plugin.core.adjustment.vce import accelerate

    target, rho = np.array([0.2, 3.0]), 0.7
    f0 = np.ones(2)
    steps = np.log(target / f0) * (1 - rho) * rho ** np.arange(3)[:, None]   # Foerstner's: the rest shrinks by rho
    f1, s1 = accelerate(f0, f0 * np.exp(steps[0]), np.zeros(2), 0.01)
    assert np.allclose(f1, f0 * np.exp(steps[0]))                            # the first step: as it is
    f2, _ = accelerate(f1, f1 * np.exp(steps[1]), s1, 0.01)
    assert np.allclose(f2, target, rtol=1e-9)
    back, _ = accelerate(f1, f1 * np.exp(-steps[1]), s1, 0.01)
    assert np.allclose(back, f1 * np.exp(-steps[1]))
