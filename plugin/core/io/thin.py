"""Grid thinning at reading: one point per square cell of each chunk, chosen without sorting."""

from dataclasses import dataclass

import numpy as np

#: the owner table of a chunk may hold this many entries per point before sorting is cheaper
MAX_TABLE_PER_POINT = 16


@dataclass
class GridThinner:
    """Keeps one point per ``cell_m`` x ``cell_m`` column (east, north) of each chunk of points:
    the last one in file order.

    The cells are on a grid of multiples of ``cell_m`` in the points' own coordinates, so a
    chunk's result does not depend on the other chunks; a cell cut by a chunk boundary keeps a
    point on each side. Columns, not cubes: a cube's membership would depend on the height
    noise, and at high densities a flat roof near a cube's face would keep the noise's tail on
    both sides (a bias of a third of the noise that differs from strip to strip); with the
    points spread evenly across a cell, the kept point's noise is unbiased. Where a column holds
    several surfaces (a wall, ground under trees) one of them is kept. ``cell_m`` 0 keeps every
    point."""

    cell_m: float

    def in_units(self, unit_m):
        """The same thinning on coordinates in a unit of ``unit_m`` metres (US feet, degrees)."""
        return GridThinner(self.cell_m / float(unit_m)) if unit_m != 1.0 else self

    def select(self, x, y, z=None):
        """Indices (ascending) of the points kept among x, y (float arrays of one chunk)."""
        n = int(np.size(x))
        if n == 0 or not self.cell_m > 0:
            return np.arange(n)
        return _one_per_cell(*(self._cells(np.array(v, dtype=float)) for v in (x, y)))

    def select_raw(self, xi, yi, scales, offsets):
        """:meth:`select` on a LAS chunk's integer coordinates (coordinate = integer * scale +
        offset), before any other field of the chunk is decoded (the heights are not needed:
        columns)."""
        n = int(np.size(xi))
        if n == 0 or not self.cell_m > 0:
            return np.arange(n)
        cells = []
        for v, sc, off in zip((xi, yi), scales, offsets):
            f = np.multiply(v, float(sc))        # float64, then in place: the same values as x, y
            f += off
            cells.append(self._cells(f))
        return _one_per_cell(*cells)

    def _cells(self, f):
        """The cell numbers of coordinates ``f`` (a float64 array, overwritten) less their smallest."""
        f *= 1.0 / float(self.cell_m)
        np.floor(f, out=f)
        f -= f.min()
        return f


def _one_per_cell(fx, fy):
    """Indices of the last point of each cell, ascending; the cell numbers per axis minus the
    chunk's smallest, as floats."""
    n = fx.size
    nx, ny = int(fx.max()) + 1, int(fy.max()) + 1
    if nx * ny <= MAX_TABLE_PER_POINT * n and nx * ny < 2 ** 31:
        key = fx.astype(np.int32)
        key *= ny
        np.add(key, fy, out=key, casting="unsafe")      # whole numbers: exact
        owner = np.empty(nx * ny, np.int32)
        idx = np.arange(n, dtype=np.int32)
        owner[key] = idx                 # the last point of each cell owns it
        return np.flatnonzero(owner[key] == idx)
    # sparse or diagonal chunks: the owner table would be large, sort the cells instead
    key = fx.astype(np.int64) * ny + fy.astype(np.int64)
    _, first = np.unique(key[::-1], return_index=True)
    return np.sort(n - 1 - first)
