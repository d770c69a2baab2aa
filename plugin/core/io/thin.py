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

    def select_raw(self, xi, yi, scales, offsets, boxes=None):
        """:meth:`select` on a LAS chunk's integer coordinates (coordinate = integer * scale +
        offset), before any other field of the chunk is decoded (the heights are not needed:
        columns). The cells are computed block by block (:data:`BLOCK` points, in a scratch
        that stays in the core's cache) straight into their keys: the same values as
        :meth:`select` of x, y, without float arrays of the whole chunk. ``boxes`` (K, 4:
        xmin, ymin, xmax, ymax, in the coordinates): only the points of the cells that meet
        one of them (every point inside a box, and the others of its edge cells)."""
        n = int(np.size(xi))
        rows, boxed = ((np.arange(n), False) if n == 0 or not self.cell_m > 0
                       else self._select_raw(xi, yi, scales, offsets, boxes))
        if boxes is None or boxed or not rows.size:
            return rows
        x, y = (np.asarray(v)[rows] * float(sc) + float(off) for v, sc, off in zip((xi, yi), scales, offsets))
        return rows[inside_any(x, y, boxes)]

    def _select_raw(self, xi, yi, scales, offsets, boxes):
        """(the rows kept, whether ``boxes`` are applied): on the owner table's cells they are;
        not with a sparse chunk's sorted cells or a scale that is not positive."""
        n = int(np.size(xi))
        axes = tuple(zip((xi, yi), (float(s) for s in scales[:2]), (float(o) for o in offsets[:2])))
        if all(sc > 0 for _, sc, _ in axes):
            plan = self.table([e for v in (xi, yi) for e in (v.min(), v.max())], scales, offsets, n, boxes)
            if plan is not None:
                lo, (nx, ny), cell_ok = plan
                key = np.empty(n, np.int32)
                fx, fy = np.empty(min(n, BLOCK)), np.empty(min(n, BLOCK))
                for start in range(0, n, BLOCK):
                    part = slice(start, min(start + BLOCK, n))
                    m = part.stop - start
                    for f, (v, sc, off), c in zip((fx[:m], fy[:m]), axes, lo):
                        np.multiply(v[part], sc, out=f)      # as x = integer * scale + offset
                        f += off
                        self._cells(f, c)
                    fx[:m] *= ny
                    fx[:m] += fy[:m]                        # whole numbers below 2**31: exact
                    key[part] = fx[:m]
                return _last_of_each(key, nx * ny, cell_ok), True
        cells = []
        for v, sc, off in axes:
            f = np.multiply(v, sc)        # float64, then in place: the same values as x, y
            f += off
            cells.append(self._cells(f))
        return _one_per_cell(*cells), False

    def inverse(self):
        """1 / cell_m, as the cells are computed: cell = floor(coordinate * inverse)."""
        return 1.0 / float(self.cell_m)

    def table(self, ends, scales, offsets, n, boxes=None):
        """The owner table of a chunk of ``n`` points whose integer coordinates span ``ends``
        (smallest X, largest X, smallest Y, largest Y): (the cell numbers ``lo`` of its first
        cell, its shape (nx, ny), the flat mask of its cells that meet ``boxes`` or None), or
        None where sorting the cells is cheaper or a scale is not positive."""
        inv = self.inverse()
        axes = tuple(zip((float(s) for s in scales[:2]), (float(o) for o in offsets[:2])))
        if not all(sc > 0 for sc, _ in axes):
            return None
        # with a positive scale the cell grows with the integer: the smallest and largest cells
        # are those of the smallest and largest integers
        lo = [_cell(ends[2 * k], sc, off, inv) for k, (sc, off) in enumerate(axes)]
        nx, ny = (int(_cell(ends[2 * k + 1], sc, off, inv) - c) + 1 for k, ((sc, off), c) in enumerate(zip(axes, lo)))
        if not _table_fits(nx, ny, n):
            return None
        return lo, (nx, ny), None if boxes is None else _cells_meeting(boxes, lo, (nx, ny), inv)

    def _cells(self, f, lo=None):
        """The cell numbers of coordinates ``f`` (a float64 array, overwritten) less ``lo`` (by
        default their smallest)."""
        f *= self.inverse()
        np.floor(f, out=f)
        f -= f.min() if lo is None else lo
        return f


#: points per block of :meth:`GridThinner.select_raw`'s cell computation
BLOCK = 1 << 16


def _cell(v, scale, offset, inv):
    """The cell number of the integer coordinate ``v``, computed as the arrays' are."""
    return np.floor((float(v) * scale + offset) * inv)


def _cells_meeting(boxes, lo, shape, inv):
    """Flat mask of the nx x ny cells (the first at cell numbers ``lo``) that meet at least
    one of ``boxes``: every cell a point inside a box is in (the cells grow with the
    coordinates)."""
    ok = np.zeros(shape, bool)
    for box in np.asarray(boxes, float):
        first = [int(np.floor(box[k] * inv) - lo[k]) for k in (0, 1)]
        last = [int(np.floor(box[k + 2] * inv) - lo[k]) for k in (0, 1)]
        if all(a <= size - 1 and b >= 0 for a, b, size in zip(first, last, shape)):
            ok[max(first[0], 0):last[0] + 1, max(first[1], 0):last[1] + 1] = True
    return ok.ravel()


def inside_any(x, y, boxes):
    """Mask of the points inside at least one of ``boxes`` (K, 4: xmin, ymin, xmax, ymax, edges
    included)."""
    inside = np.zeros(x.size, bool)
    if not x.size:
        return inside
    xlo, xhi, ylo, yhi = x.min(), x.max(), y.min(), y.max()
    for x0, y0, x1, y1 in boxes:
        if x0 > xhi or x1 < xlo or y0 > yhi or y1 < ylo:
            continue                                  # holds no point
        box = np.ones(x.size, bool)
        for v, test, edge, cuts in ((x, np.greater_equal, x0, x0 > xlo), (x, np.less_equal, x1, x1 < xhi),
                                    (y, np.greater_equal, y0, y0 > ylo), (y, np.less_equal, y1, y1 < yhi)):
            if cuts:        # a side beyond every point is not compared (parallel strips' boxes span their length)
                box &= test(v, edge)
        inside |= box
    return inside


def _table_fits(nx, ny, n):
    """Whether an owner table of nx x ny cells is cheaper than sorting n points' cells."""
    return nx * ny <= MAX_TABLE_PER_POINT * n and nx * ny < 2 ** 31


def _last_of_each(key, size, cell_ok=None):
    """Indices (ascending) of the last point of each cell, the cells numbered 0..size - 1 in
    ``key`` (int32); with ``cell_ok`` (a mask of the cells) only those of the cells it holds.
    A block of :data:`BLOCK` points at a time: no index or mask arrays of the whole chunk."""
    n = key.size
    owner = np.empty(size, np.int32)
    step = np.arange(min(n, BLOCK), dtype=np.int32)
    idx, got, hit = np.empty_like(step), np.empty_like(step), np.empty(step.size, bool)
    for start in range(0, n, BLOCK):
        m = min(BLOCK, n - start)
        np.add(step[:m], start, out=idx[:m])
        owner[key[start:start + m]] = idx[:m]        # the last point of each cell owns it
    found = []
    for start in range(0, n, BLOCK):
        m = min(BLOCK, n - start)
        k = key[start:start + m]
        np.take(owner, k, out=got[:m], mode="clip")
        got[:m] -= start
        np.equal(got[:m], step[:m], out=hit[:m])
        if cell_ok is not None:
            hit[:m] &= cell_ok[k]
        rows = np.flatnonzero(hit[:m])
        rows += start
        found.append(rows)
    return np.concatenate(found) if len(found) != 1 else found[0]


def _one_per_cell(fx, fy):
    """Indices of the last point of each cell, ascending; the cell numbers per axis minus the
    chunk's smallest, as floats."""
    n = fx.size
    nx, ny = int(fx.max()) + 1, int(fy.max()) + 1
    if _table_fits(nx, ny, n):
        key = fx.astype(np.int32)
        key *= ny
        np.add(key, fy, out=key, casting="unsafe")      # whole numbers: exact
        return _last_of_each(key, nx * ny)
    # sparse or diagonal chunks: the owner table would be large, sort the cells instead
    key = fx.astype(np.int64) * ny + fy.astype(np.int64)
    _, first = np.unique(key[::-1], return_index=True)
    return np.sort(n - 1 - first)
