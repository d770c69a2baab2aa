"""Overlap quality control: which strips overlap, and their height differences as GeoTIFFs.

Heights are compared in the strips' own CRS (easting, northing, height as stored): no
trajectory is needed and a strip without a CRS still gives a raster (without georeference).

Local surface height of a strip in a cell: a least-squares plane through the strip's points
in the cell and its eight neighbours (a 3 x 3 cell window), evaluated at the cell centre. A
plane, not a mean, so a slope gives no bias where the two strips' points are distributed
differently. Robust: ``rounds`` times, the points further than ``reject_k`` times the
window fit's RMS (at least ``REJECT_FLOOR_M``) from their own cell's plane are set aside
and the planes fitted again from the rest. A cell is NaN when the window holds fewer than ``min_points`` points, when
they do not span an area (collinear, e.g. one scan line), or when the fit's RMS exceeds
``max_rms_m`` (not a smooth surface: vegetation, edges, walls).
"""

import os
from dataclasses import dataclass

import numpy as np

from .errors import Cancelled, GeometryError, OutputError
from .io.staging import finish_partial, partial_path, wrap_os_error
from .progress import ensure

REJECT_FLOOR_M = 0.02
#: cells per processing band (memory stays bounded for any overlap size)
BAND_CELLS = 1 << 18


@dataclass
class OverlapPair:
    """Strips i and j (indices into the input lists) share ``area_m2`` of occupied cells."""

    i: int
    j: int
    name_a: str
    name_b: str
    area_m2: float
    n_cells: int


#: occupancy grids up to this many cells are boolean tables; larger ones sorted cell lists
DENSE_GRID_CELLS = 1 << 22


def _cells(xy, x0, y0, cell, ny):
    """Cell numbers (ix * ny + iy) of the rows of an (N, 2) array of finite points."""
    ix = np.floor((xy[:, 0] - x0) / cell).astype(np.int64)
    iy = np.floor((xy[:, 1] - y0) / cell).astype(np.int64)
    return ix * ny + iy


def overlap_pairs(xy_list, names=None, cell_size=10.0, min_overlap_m2=500.0):
    """Pairs of strips whose points overlap, from a coarse occupancy grid of the points.

    xy_list: one (N, 2) array of x, y per strip (a thinned sample is enough); cell_size and
    min_overlap_m2 in CRS units (metres for a projected CRS). Two strips overlap when the
    cells occupied by both cover at least min_overlap_m2, so strips whose bounding boxes
    overlap but whose points do not (diagonal lines) are not paired. Returns a list of
    :class:`OverlapPair`, largest overlap first."""
    names = list(names) if names is not None else [str(k) for k in range(len(xy_list))]
    arrays = [np.asarray(a, dtype=float).reshape(-1, 2) for a in xy_list]
    finite = [a if np.isfinite(a).all() else a[np.isfinite(a).all(axis=1)] for a in arrays]
    nonempty = [a for a in finite if a.size]
    if not nonempty:
        return []
    # per column: numpy reduces an (N, 2) array along its long axis 2 values at a time
    allmin = np.array([min(a[:, k].min() for a in nonempty) for k in (0, 1)])
    allmax = np.array([max(a[:, k].max() for a in nonempty) for k in (0, 1)])
    ny = int(np.floor((allmax[1] - allmin[1]) / cell_size)) + 2
    nx = int(np.floor((allmax[0] - allmin[0]) / cell_size)) + 2
    dense = nx * ny <= DENSE_GRID_CELLS
    cells = []
    for a in finite:
        key = _cells(a, allmin[0], allmin[1], cell_size, ny) if a.size else np.empty(0, np.int64)
        if dense:
            occupied = np.zeros(nx * ny, bool)
            occupied[key] = True
            cells.append(occupied)
        else:
            cells.append(np.unique(key))
    out = []
    for i in range(len(cells)):
        for j in range(i + 1, len(cells)):
            if dense:
                n = int(np.count_nonzero(cells[i] & cells[j]))
            else:
                n = np.intersect1d(cells[i], cells[j], assume_unique=True).size
            area = n * cell_size * cell_size
            if n and area >= min_overlap_m2:
                out.append(OverlapPair(i, j, names[i], names[j], float(area), int(n)))
    out.sort(key=lambda p: -p.area_m2)
    return out


def difference_stats(values):
    """{"mean_m", "rms_m", "sigma_mad_m", "median_m", "n_cells", "p05", "p95"} of the finite values.

    sigma_mad_m = 1.4826 * median(|d - median(d)|) (the standard deviation for normal data,
    insensitive to outliers)."""
    d = np.asarray(values, dtype=float).ravel()
    d = d[np.isfinite(d)]
    if d.size == 0:
        nan = float("nan")
        return {"mean_m": nan, "rms_m": nan, "sigma_mad_m": nan, "median_m": nan, "n_cells": 0,
                "p05": nan, "p95": nan}
    med = float(np.median(d))
    p05, p95 = np.percentile(d, [5, 95])
    return {
        "mean_m": float(d.mean()),
        "rms_m": float(np.sqrt(np.mean(d * d))),
        "sigma_mad_m": float(1.4826 * np.median(np.abs(d - med))),
        "median_m": med,
        "n_cells": int(d.size),
        "p05": float(p05),
        "p95": float(p95),
    }


# --- local surface heights ---------------------------------------------------------------
class _Strip:
    """A strip's points in grid coordinates, sorted by row: row, col, dx, dy (to the own cell
    centre) and z (relative to zref)."""

    def __init__(self, xyz, x0, ytop, cell, width, height, margin):
        x, y, z = _columns(xyz)
        fc, fr = np.floor((x - x0) / cell), np.floor((ytop - y) / cell)     # NaN for non-finite points
        keep = np.flatnonzero((fc >= -margin) & (fc < width + margin) & (fr >= -margin) & (fr < height + margin)
                              & np.isfinite(z))
        row = fr[keep].astype(np.int32)          # rows and columns of a grid: int32 (k stays in a band)
        del fc, fr
        keep = keep[np.argsort(row, kind="stable")]       # the points by row, in file order within a row
        self.row = np.sort(row, kind="stable")
        self.col = np.floor((x[keep] - x0) / cell).astype(np.int32)
        self.dx = x[keep] - (x0 + (self.col + 0.5) * cell)
        self.dy = y[keep] - (ytop - (self.row + 0.5) * cell)
        z = z[keep]
        self.zref = float(np.median(z)) if z.size else 0.0
        self.z = z - self.zref

    def rows(self, r_from, r_to):
        """Slice of the points with r_from <= row < r_to."""
        return slice(int(np.searchsorted(self.row, r_from, "left")), int(np.searchsorted(self.row, r_to, "left")))


def _cell_sums(k, dx, dy, z, ncell):
    """Per-cell sums (10, ncell): n, x, y, xx, xy, yy, z, xz, yz, zz."""
    w = (None, dx, dy, dx * dx, dx * dy, dy * dy, z, dx * z, dy * z, z * z)
    return np.stack([np.bincount(k, weights=v, minlength=ncell) for v in w])


def _filt(q, wr, wc):
    """Separable 3 x 3 weighted sum over each inner cell's window: (R, C) -> (R-2, C-2)."""
    c = sum(w * q[:, k:q.shape[1] - 2 + k] for k, w in enumerate(wc) if w)
    return sum(w * c[k:c.shape[0] - 2 + k] for k, w in enumerate(wr) if w)


_W0, _W1, _W2 = (1, 1, 1), (-1, 0, 1), (1, 0, 1)


def _window_sums(s, cell):
    """Sums over each cell's 3 x 3 window about the window's centre cell: (10, R-2, C-2).

    A neighbour (row +a, column +b) has its centre at (b * cell, -a * cell) from the target's,
    so its sums shift by those offsets (separable filters in a and b)."""
    n, sx, sy, sxx, sxy, syy, sz, sxz, syz, szz = s
    f = _filt
    return np.stack([
        f(n, _W0, _W0),
        f(sx, _W0, _W0) + cell * f(n, _W0, _W1),
        f(sy, _W0, _W0) - cell * f(n, _W1, _W0),
        f(sxx, _W0, _W0) + 2 * cell * f(sx, _W0, _W1) + cell * cell * f(n, _W0, _W2),
        f(sxy, _W0, _W0) + cell * f(sy, _W0, _W1) - cell * f(sx, _W1, _W0) - cell * cell * f(n, _W1, _W1),
        f(syy, _W0, _W0) - 2 * cell * f(sy, _W1, _W0) + cell * cell * f(n, _W2, _W0),
        f(sz, _W0, _W0),
        f(sxz, _W0, _W0) + cell * f(sz, _W0, _W1),
        f(syz, _W0, _W0) - cell * f(sz, _W1, _W0),
        f(szz, _W0, _W0),
    ])


def _plane_fit(t, cell, min_points):
    """Plane z = a + b x + c y per window: (a, b, c, rms, ok), each of the window grid's shape.

    Solved about the points' centroid (closed form), so no 3 x 3 system per cell."""
    n, sx, sy, sxx, sxy, syy, sz, sxz, syz, szz = t
    with np.errstate(invalid="ignore", divide="ignore"):
        mx, my, mz = sx / n, sy / n, sz / n
        cxx, cxy, cyy = sxx - n * mx * mx, sxy - n * mx * my, syy - n * my * my
        cxz, cyz, czz = sxz - n * mx * mz, syz - n * my * mz, szz - n * mz * mz
        lam_min = 0.5 * (cxx + cyy) - np.sqrt(0.25 * (cxx - cyy) ** 2 + cxy * cxy)
        ok = (n >= max(min_points, 4)) & (lam_min >= n * (0.1 * cell) ** 2)
        det = np.where(ok, cxx * cyy - cxy * cxy, 1.0)
        b = (cyy * cxz - cxy * cyz) / det
        c = (cxx * cyz - cxy * cxz) / det
        a = mz - b * mx - c * my
        rms = np.sqrt(np.maximum(czz - b * cxz - c * cyz, 0.0) / np.maximum(n - 3, 1))
    nan = np.nan
    return np.where(ok, a, nan), np.where(ok, b, nan), np.where(ok, c, nan), np.where(ok, rms, nan), ok


def _band_heights(st, r0, nr, width, cell, min_points, max_rms_m, reject_k, rounds):
    """Heights (nr, width) of one strip for target rows r0..r0+nr-1 (NaN where not determined).

    Each rejection round needs one more ring of cells around the band: with ``rounds``
    rounds and margin rounds + 1 the result does not depend on how the grid is banded."""
    m = rounds + 1
    big_r, big_c = nr + 2 * m, width + 2 * m
    sl = st.rows(r0 - m, r0 + nr + m)
    rr, cc = st.row[sl] - (r0 - m), st.col[sl] + m
    dx, dy, z = st.dx[sl], st.dy[sl], st.z[sl]
    k = rr * big_c + cc
    inner = (rr >= 1) & (rr < big_r - 1) & (cc >= 1) & (cc < big_c - 1)
    ki = (rr[inner] - 1) * (big_c - 2) + (cc[inner] - 1)
    zi, dxi, dyi = z[inner], dx[inner], dy[inner]
    keep = np.ones(k.size, dtype=bool)
    for _ in range(rounds + 1):
        s = _cell_sums(k[keep], dx[keep], dy[keep], z[keep], big_r * big_c).reshape(10, big_r, big_c)
        a, b, c, rms, ok = _plane_fit(_window_sums(s, cell), cell, min_points)
        if _ == rounds:
            break
        af, bf, cf, rf, okf = (v.ravel()[ki] for v in (a, b, c, rms, ok))
        with np.errstate(invalid="ignore"):
            res = np.abs(zi - (af + bf * dxi + cf * dyi))
            keep[inner] = ~okf | (res <= reject_k * np.maximum(rf, REJECT_FLOOR_M))
    if max_rms_m is not None:
        ok &= rms <= max_rms_m
    h = np.where(ok, a + st.zref, np.nan)
    return h[m - 1:m - 1 + nr, m - 1:m - 1 + width]


def _columns(xyz):
    """x, y, z (float arrays) of an (N, 3) array or of three arrays (no copy of the points)."""
    if isinstance(xyz, (tuple, list)) and len(xyz) == 3:
        return tuple(np.asarray(v, dtype=float).ravel() for v in xyz)
    xyz = np.asarray(xyz, dtype=float).reshape(-1, 3)
    return xyz[:, 0], xyz[:, 1], xyz[:, 2]


def _grid(xyz_a, xyz_b, cell):
    def bounds(p):
        x, y, z = _columns(p)
        ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
        if not ok.any():
            raise GeometryError("height difference: a strip has no finite points")
        return (x.min(where=ok, initial=np.inf), y.min(where=ok, initial=np.inf),
                x.max(where=ok, initial=-np.inf), y.max(where=ok, initial=-np.inf))

    ba, bb = bounds(xyz_a), bounds(xyz_b)
    x0 = np.floor(max(ba[0], bb[0]) / cell) * cell
    x1 = np.ceil(min(ba[2], bb[2]) / cell) * cell
    y0 = np.floor(max(ba[1], bb[1]) / cell) * cell
    ytop = np.ceil(min(ba[3], bb[3]) / cell) * cell
    width, height = int(round((x1 - x0) / cell)), int(round((ytop - y0) / cell))
    if width <= 0 or height <= 0:
        raise GeometryError(f"height difference: the strips' extents {np.round(ba, 1).tolist()} and "
                            f"{np.round(bb, 1).tolist()} do not overlap")
    return float(x0), float(ytop), width, height


def height_difference(xyz_a, xyz_b, cell_size, out_tif, crs_wkt, progress=None, *, min_points=8,
                      max_rms_m=0.2, reject_k=3.0, rounds=3):
    """GeoTIFF of strip a's local surface height minus strip b's, and its statistics.

    xyz_a, xyz_b: (N, 3) coordinates in the strips' CRS (the same for both), or each the three
    arrays x, y, z; cell_size in CRS units. Cells on a grid aligned to multiples of cell_size
    over the common extent.
    The raster (float32, nodata NaN, DEFLATE, the CRS when crs_wkt is given) is written to
    a hidden partial_path() and renamed when complete. Returns difference_stats() of the
    cells plus path, cell_size, width, height, geotransform and warning (None, or why the
    raster carries no CRS)."""
    from osgeo import gdal

    progress = ensure(progress)
    cell = float(cell_size)
    if not cell > 0:
        raise ValueError(f"cell_size must be > 0, got {cell_size}")
    x0, ytop, width, height = _grid(xyz_a, xyz_b, cell)
    strips = [_Strip(p, x0, ytop, cell, width, height, rounds + 1) for p in (xyz_a, xyz_b)]
    out_tif = os.fspath(out_tif)
    base = os.path.basename(out_tif)
    tmp = partial_path(out_tif)
    gt = (x0, cell, 0.0, ytop, 0.0, -cell)
    warning = None if crs_wkt else "no CRS: the raster carries no georeference (heights compared as stored)"
    gdal.ErrorReset()
    gdal.PushErrorHandler("CPLQuietErrorHandler")  # failures are raised below with GDAL's message
    ds = None
    try:
        try:
            ds = gdal.GetDriverByName("GTiff").Create(
                tmp, width, height, 1, gdal.GDT_Float32,
                options=["COMPRESS=DEFLATE", "PREDICTOR=3", "TILED=YES", "BIGTIFF=IF_SAFER"])
        except RuntimeError as exc:
            raise OutputError(f"{out_tif}: cannot create the GeoTIFF ({exc})") from exc
        if ds is None:
            raise OutputError(f"{out_tif}: cannot create the GeoTIFF ({gdal.GetLastErrorMsg()})")
        ds.SetGeoTransform(gt)
        if crs_wkt:
            ds.SetProjection(crs_wkt)
        band = ds.GetRasterBand(1)
        band.SetNoDataValue(float("nan"))
        rows_per_band = max(1, BAND_CELLS // max(width, 1))
        diffs = []
        for r0 in range(0, height, rows_per_band):
            progress.check()
            nr = min(rows_per_band, height - r0)
            ha, hb = (_band_heights(st, r0, nr, width, cell, min_points, max_rms_m, reject_k, rounds)
                      for st in strips)
            diff = ha - hb
            diffs.append(diff[np.isfinite(diff)])
            try:
                failed = band.WriteArray(diff.astype(np.float32), 0, r0) != 0
            except RuntimeError as exc:  # GDAL with exceptions enabled
                raise OutputError(f"{out_tif}: writing the GeoTIFF failed ({exc}); is the disk full?") from exc
            if failed:
                raise OutputError(f"{out_tif}: writing the GeoTIFF failed ({gdal.GetLastErrorMsg()}); "
                                  "is the disk full?")
            progress.update((r0 + nr) / height, f"height differences: {r0 + nr} of {height} rows")
        band = None
        try:
            ds.FlushCache()
            ds = None
        except RuntimeError as exc:  # GDAL with exceptions enabled
            raise OutputError(f"{out_tif}: writing the GeoTIFF failed ({exc}); is the disk full?") from exc
        if gdal.GetLastErrorType() >= gdal.CE_Failure:
            raise OutputError(f"{out_tif}: writing the GeoTIFF failed ({gdal.GetLastErrorMsg()}); "
                              "is the disk full?")
        try:
            finish_partial(tmp, out_tif)
        except OSError as exc:
            raise wrap_os_error(exc, out_tif) from exc
    except BaseException as exc:
        band = ds = None
        try:
            os.remove(tmp)
        except OSError:
            pass
        if isinstance(exc, Cancelled):
            raise Cancelled(f"cancelled while writing {base}: the partial raster was removed") from None
        raise
    finally:
        gdal.PopErrorHandler()
    stats = difference_stats(np.concatenate(diffs) if diffs else [])
    stats.update(path=out_tif, cell_size=cell, width=width, height=height, geotransform=gt, warning=warning)
    return stats
