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


def test_the_compiled_cubic_gives_numpys_values(monkeypatch):
    """Where the process has loaded the compiled kernels, many times at once go to the compiled
    evaluation: numpy's values to the bit, on sorted and unsorted times, a node table's even
    steps, the breakpoints themselves and a repeated one, NaN, infinities and times outside.
    Without the kernels numpy evaluates: the reference."""
    pytest.importorskip("numba")
    from plugin.core.compiled import kernel
    from plugin.core.io import spline

    kernel.shift_points()       # loads the kernels
    assert kernel.loaded_cubic() is not None
    rng = np.random.default_rng(12)
    x = np.cumsum(rng.uniform(0.004, 0.006, 4000)) + 3e5
    x[700] = x[699]
    cub = spline.Cubic(x, rng.normal(0.0, 1.0, (4, x.size - 1, 6)))
    cases = [np.sort(rng.uniform(x[0] - 1.0, x[-1] + 1.0, 5000)), rng.uniform(x[0], x[-1], 3000), x.copy(),
             x[::-1].copy(), x[100] + np.arange(2049) * (0.25 / 2048),
             np.array([np.nan, np.inf, -np.inf, x[0], x[-1], x[699], x[700], x[0] - 1e-9] * 10)]
    real = kernel.loaded_cubic
    monkeypatch.setattr(kernel, "loaded_cubic", lambda: None)       # numpy evaluates
    with_numpy = [cub(t) for t in cases]
    used = []

    def counted():
        used.append(True)
        return real()

    monkeypatch.setattr(kernel, "loaded_cubic", counted)
    for t, want in zip(cases, with_numpy):
        assert np.array_equal(cub(t), want, equal_nan=True)
    assert len(used) == len(cases)          # each went to the compiled evaluation
    assert np.isnan(with_numpy[-1][:3]).all() and not np.isnan(with_numpy[-1][3:7]).any()
    ro_x, ro_c = x.copy(), cub.c.copy()            # a mapped trajectory's arrays are read-only
    ro_x.flags.writeable = ro_c.flags.writeable = False
    assert np.array_equal(real()(cases[0], ro_x, ro_c), with_numpy[0], equal_nan=True)
    with pytest.raises(ValueError, match=r"coefficients \(4, 3999, k\)"):
        real()(cases[0], x, np.zeros((4, 10, 6)))
