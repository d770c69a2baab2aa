"""Piecewise cubics in numpy alone (the trajectory's interpolant, without scipy's import time):
cubic Hermite through values and derivatives, and the not-a-knot cubic spline, both as scipy's
CubicHermiteSpline / CubicSpline define them (tests/io/test_spline.py holds them to scipy)."""

import numpy as np

#: from this many times on, an evaluation goes to the compiled kernel where this process has
#: loaded it already (compiled.kernel.loaded_cubic: the same values; a correction's node tables)
COMPILED_MIN_TIMES = 64


class Cubic:
    """Piecewise cubic on breakpoints ``x`` (n,) with coefficients ``c`` (4, n - 1, k): on
    [x_i, x_i+1] the value is c0 dt^3 + c1 dt^2 + c2 dt + c3, dt = t - x_i (scipy's PPoly
    layout). NaN outside [x_0, x_n-1]."""

    def __init__(self, x, c):
        self.x = np.ascontiguousarray(x, dtype=float)
        self.c = np.ascontiguousarray(c, dtype=float)

    def __call__(self, t):
        """(len(t), k) values at ``t``."""
        t = np.asarray(t, dtype=float).ravel()
        if t.size >= COMPILED_MIN_TIMES:
            from ..compiled.kernel import loaded_cubic

            compiled = loaded_cubic()
            if compiled is not None:
                return compiled(t, self.x, self.c)
        x = self.x
        i = np.clip(np.searchsorted(x, t, side="right") - 1, 0, x.size - 2)
        dt = (t - x[i])[:, None]
        c = self.c[:, i]
        out = c[0] * dt
        out += c[1]
        out *= dt
        out += c[2]
        out *= dt
        out += c[3]
        out[~((t >= x[0]) & (t <= x[-1]))] = np.nan
        return out

    def derivative_at_breakpoints(self):
        """(n, k) first derivatives at the breakpoints."""
        h = (self.x[-1] - self.x[-2])
        last = 3.0 * self.c[0, -1] * h * h + 2.0 * self.c[1, -1] * h + self.c[2, -1]
        return np.vstack([self.c[2], last[None]])


def hermite(x, y, dydx):
    """The cubic Hermite through values ``y`` (n, k) and derivatives ``dydx`` (n, k) at ``x``."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float).reshape(x.size, -1)
    dydx = np.asarray(dydx, dtype=float).reshape(x.size, -1)
    dx = np.diff(x)[:, None]
    slope = np.diff(y, axis=0) / dx
    t = (dydx[:-1] + dydx[1:] - 2.0 * slope) / dx
    c = np.empty((4, x.size - 1, y.shape[1]))
    c[0] = t / dx
    c[1] = (slope - dydx[:-1]) / dx - t
    c[2] = dydx[:-1]
    c[3] = y[:-1]
    return Cubic(x, c)


def not_a_knot(x, y):
    """The not-a-knot cubic spline through ``y`` (n, k) at ``x`` (n >= 2)."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float).reshape(x.size, -1)
    n = x.size
    dx = np.diff(x)
    slope = np.diff(y, axis=0) / dx[:, None]
    if n == 2:
        return hermite(x, y, np.vstack([slope, slope]))
    if n == 3:   # the parabola through the three points
        a = (slope[1] - slope[0]) / (x[2] - x[0])
        s = np.vstack([slope[0] - a * dx[0], slope[0] + a * dx[0], slope[1] + a * dx[1]])
        return hermite(x, y, s)
    # the tridiagonal system of scipy's CubicSpline for the derivatives s
    lower = np.zeros(n)
    diag = np.zeros(n)
    upper = np.zeros(n)
    rhs = np.zeros((n, y.shape[1]))
    diag[1:-1] = 2.0 * (dx[:-1] + dx[1:])
    upper[1:-1] = dx[:-1]
    lower[1:-1] = dx[1:]
    rhs[1:-1] = 3.0 * (dx[1:, None] * slope[:-1] + dx[:-1, None] * slope[1:])
    d0 = x[2] - x[0]
    diag[0], upper[0] = dx[1], d0
    rhs[0] = ((dx[0] + 2.0 * d0) * dx[1] * slope[0] + dx[0] ** 2 * slope[1]) / d0
    d1 = x[-1] - x[-3]
    diag[-1], lower[-1] = dx[-2], d1
    rhs[-1] = (dx[-1] ** 2 * slope[-2] + (2.0 * d1 + dx[-1]) * dx[-2] * slope[-1]) / d1
    # rows 0 and n - 1 are not diagonally dominant: take them out of rows 1 and n - 2 (which then
    # no longer hold s_0, s_n-1), solve the dominant inner system, then s_0 and s_n-1 from them
    f = lower[1] / diag[0]
    diag[1] -= f * upper[0]
    rhs[1] -= f * rhs[0]
    g = upper[-2] / diag[-1]
    diag[-2] -= g * lower[-1]
    rhs[-2] -= g * rhs[-1]
    inner = _tridiagonal(lower[1:-1].copy(), diag[1:-1].copy(), upper[1:-1].copy(), rhs[1:-1].copy())
    s = np.empty_like(rhs)
    s[1:-1] = inner
    s[0] = (rhs[0] - upper[0] * s[1]) / diag[0]
    s[-1] = (rhs[-1] - lower[-1] * s[-2]) / diag[-1]
    return hermite(x, y, s)


def _tridiagonal(a, b, c, d):
    """Solve the diagonally dominant tridiagonal system a_i x_i-1 + b_i x_i + c_i x_i+1 = d_i
    (a_0 and c_m-1 ignored; d (m, k)) by cyclic reduction: a few numpy passes per halving."""
    m = b.size
    a[0] = 0.0
    c[-1] = 0.0
    if m == 1:
        return d / b[:, None]
    if m == 2:
        det = b[0] * b[1] - c[0] * a[1]
        return np.vstack([(d[0] * b[1] - c[0] * d[1]) / det, (b[0] * d[1] - a[1] * d[0]) / det])
    # eliminate the odd unknowns from the even rows
    ev = np.arange(0, m, 2)
    od = np.arange(1, m, 2)
    alpha = np.zeros(ev.size)
    gamma = np.zeros(ev.size)
    has_left = ev - 1 >= 0
    has_right = ev + 1 < m
    alpha[has_left] = -a[ev[has_left]] / b[ev[has_left] - 1]
    gamma[has_right] = -c[ev[has_right]] / b[ev[has_right] + 1]
    left = np.where(has_left, ev - 1, 0)
    right = np.where(has_right, ev + 1, 0)
    a2 = np.where(has_left, alpha * a[left], 0.0)
    c2 = np.where(has_right, gamma * c[right], 0.0)
    b2 = b[ev] + np.where(has_left, alpha * c[left], 0.0) + np.where(has_right, gamma * a[right], 0.0)
    d2 = d[ev] + np.where(has_left, alpha, 0.0)[:, None] * d[left] + np.where(has_right, gamma, 0.0)[:, None] * d[right]
    x = np.empty_like(d)
    x[ev] = _tridiagonal(a2, b2, c2, d2)
    nxt = np.minimum(od + 1, m - 1)
    right_x = np.where((od + 1 < m)[:, None], x[nxt], 0.0)
    x[od] = (d[od] - a[od][:, None] * x[od - 1] - c[od][:, None] * right_x) / b[od][:, None]
    return x
