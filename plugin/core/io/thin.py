"""Voxel thinning at reading: one point per cubic cell, chosen without sorting."""

from dataclasses import dataclass

import numpy as np

#: the owner table of a chunk may hold this many entries per point before sorting is cheaper
MAX_TABLE_PER_POINT = 16
#: vertical cells per column of the owner table (levels further apart share an entry)
Z_LEVELS = 8


@dataclass
class VoxelThinner:
    """Keeps one point per ``cell_m`` cube of each chunk of points (the last one in file order).

    The cells are on a grid of multiples of ``cell_m`` in the points' own coordinates, so a
    chunk's result does not depend on the other chunks; a cell cut by a chunk boundary keeps a
    point on each side. Vertically, cells more than ``Z_LEVELS`` cells apart in one column share
    an entry of the table (one point for both): a wall keeps a point every ``Z_LEVELS * cell_m``
    metres at most per chunk, enough for a search that needs surfaces. ``cell_m`` 0 keeps
    every point."""

    cell_m: float

    def select(self, x, y, z):
        """Indices (ascending) of the points kept among x, y, z (float arrays of one chunk)."""
        n = int(np.size(x))
        if n == 0 or not self.cell_m > 0:
            return np.arange(n)
        inv = 1.0 / float(self.cell_m)
        cells = []
        for v in (x, y, z):
            f = np.floor(np.asarray(v, dtype=float) * inv)
            lo = f.min()
            f -= lo
            cells.append((f, lo))
        return _one_per_cell(cells)

    def select_raw(self, xi, yi, zi, scales, offsets):
        """:meth:`select` on a LAS chunk's integer coordinates (coordinate = integer * scale +
        offset), before any other field of the chunk is decoded."""
        return self.select(*(np.asarray(v) * sc + off for v, sc, off in zip((xi, yi, zi), scales, offsets)))


def _one_per_cell(cells):
    """Indices of the last point of each cell, ascending; ``cells`` are per axis (cell number
    minus the chunk's smallest, as floats; the smallest): z levels are taken modulo Z_LEVELS of
    the absolute cell number."""
    (fx, _), (fy, _), (fz, zlo) = cells
    n = fx.size
    nx, ny = int(fx.max()) + 1, int(fy.max()) + 1
    if nx * ny * Z_LEVELS <= MAX_TABLE_PER_POINT * n and nx * ny * Z_LEVELS < 2 ** 31:
        key = fx.astype(np.int32)
        key *= ny
        key += fy.astype(np.int32)
        key *= Z_LEVELS
        key += (fz.astype(np.int64) + int(zlo)).astype(np.int32) & (Z_LEVELS - 1)
        owner = np.empty(nx * ny * Z_LEVELS, np.int32)
        idx = np.arange(n, dtype=np.int32)
        owner[key] = idx                 # the last point of each cell owns it
        return np.flatnonzero(owner[key] == idx)
    # sparse or diagonal chunks: the owner table would be large, sort the cells instead
    key = (fx.astype(np.int64) * ny + fy.astype(np.int64)) * (int(fz.max()) + 1) + fz.astype(np.int64)
    _, first = np.unique(key[::-1], return_index=True)
    return np.sort(n - 1 - first)
