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
        c = float(self.cell_m)
        ix = np.floor(np.asarray(x) / c).astype(np.int64)
        iy = np.floor(np.asarray(y) / c).astype(np.int64)
        iz = np.floor(np.asarray(z) / c).astype(np.int64)
        ix -= ix.min()
        iy -= iy.min()
        nx, ny = int(ix.max()) + 1, int(iy.max()) + 1
        if nx * ny * Z_LEVELS <= MAX_TABLE_PER_POINT * n:
            key = (ix * ny + iy) * Z_LEVELS + (iz & (Z_LEVELS - 1))
            owner = np.empty(nx * ny * Z_LEVELS, np.int64)
            idx = np.arange(n)
            owner[key] = idx                 # the last point of each cell owns it
            return np.flatnonzero(owner[key] == idx)
        # sparse or diagonal chunks: the owner table would be large, sort the cells instead
        iz -= iz.min()
        key = (ix * ny + iy) * (int(iz.max()) + 1) + iz
        rev = key[::-1]
        _, first = np.unique(rev, return_index=True)
        return np.sort(n - 1 - first)
