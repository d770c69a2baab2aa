"""The trajectory's numpy cubics against scipy's CubicHermiteSpline and not-a-knot CubicSpline."""

import numpy as np
import pytest
from plugin.core.io.spline import hermite, not_a_knot
from scipy.interpolate import CubicHermiteSpline, CubicSpline


@pytest.mark.parametrize("n", [2, 3, 4, 5, 17, 1000, 40001])
def test_not_a_knot_is_scipys(n):
    rng = np.random.default_rng(n)
    x = np.cumsum(rng.uniform(0.002, 0.008, n)) + 3e5       # uneven record spacing, GPS week seconds
    y = np.column_stack([np.sin(x * 3.0) + rng.normal(0, 1e-4, n), rng.normal(0, 1, n), 2e6 + x])
    t = np.concatenate([np.linspace(x[0], x[-1], 5 * n), x])
    ours, ref = not_a_knot(x, y)(t), CubicSpline(x, y, axis=0)(t)
    assert np.abs(ours - ref).max() <= 1e-9 * max(1.0, np.abs(ref).max()) * 1e-3


def test_hermite_is_scipys_and_nan_outside():
    rng = np.random.default_rng(1)
    x = np.cumsum(rng.uniform(0.004, 0.006, 500))
    y, dy = rng.normal(0, 1, (500, 3)), rng.normal(0, 1, (500, 3))
    t = np.linspace(x[0] - 0.1, x[-1] + 0.1, 3001)
    ours, ref = hermite(x, y, dy)(t), CubicHermiteSpline(x, y, dy, axis=0, extrapolate=False)(t)
    inside = (t >= x[0]) & (t <= x[-1])
    assert np.abs(ours[inside] - ref[inside]).max() < 1e-12
    assert np.isnan(ours[~inside]).all()
    assert np.abs(hermite(x, y, dy).derivative_at_breakpoints() - dy).max() < 1e-9
