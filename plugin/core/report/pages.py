"""The PDF quality report a client receives with the corrected strips.

matplotlib's object API only (``matplotlib.figure.Figure`` + ``backend_pdf.PdfPages``; no
pyplot, no rcParams: every size and font is passed explicitly). A4 portrait, fonts of 8 pt
or more, units on every number. Pages, each section starting a new one: title page
(results summary, software, inputs, settings); parameters; correlations and the sigma0
test; residual histograms; overlap height-difference maps before/after (swath separation
images); a cross-section through a roof seen by two strips before/after; a map of the tie
planes and flight lines; warnings, rejected observations and plane flags. Long tables and
texts continue on further pages with the header row repeated.

The lead fills a :class:`ReportContext`; :func:`write_report` writes a hidden partial_path() and
renames it when complete."""

import datetime
import math
import os

import numpy as np

from ..errors import OutputError
from ..io.staging import finish_partial, partial_path, wrap_os_error
from ..progress import ensure
from .layout import (
    CONTENT_W,
    DIVERGING,
    MARGIN_L,
    MARGIN_R,
    MONO,
    PAGE_H,
    PAGE_W,
    SANS,
    SIZE_BODY,
    SIZE_H1,
    SIZE_H2,
    SIZE_SMALL,
    SIZE_TITLE,
    _axes,
    _cm,
    _Col,
    _Doc,
    _esc,
    _fixed,
    _hline,
    _label,
    _nice_ceil,
    _num,
    _plain_ticks,
    _s0,
    _text,
    _width_pt,
    _wrap,
)
from .trajectory_page import trajectory_section


#: the smallest colour limit of the height-difference maps (m): below, noise fills the scale
DZ_LIMIT_MIN_M = 0.02


def dz_colour_limit(dz, floor=DZ_LIMIT_MIN_M):
    """The symmetric colour limit of height-difference maps (same unit as ``dz``, metres for
    ``floor``): |median| + 2.5 σMAD of the finite values, rounded up to 1, 2, 2.5 or 5 x 10^k.
    Robust: the vegetation and edge cells that dominate a high percentile of real overlaps do
    not wash out the few-centimetre differences a calibration removes."""
    v = np.asarray(dz, float).ravel()
    v = v[np.isfinite(v)]
    if not v.size:
        return _nice_ceil(floor)
    med = float(np.median(v))
    sigma = 1.4826 * float(np.median(np.abs(v - med)))
    return _nice_ceil(max(abs(med) + 2.5 * sigma, floor))


# --- sections ---------------------------------------------------------------------------
def _summary_rows(ctx):
    rows = [
        ("Adjustment", f"{'converged' if ctx.converged else 'NOT converged'} after {ctx.iterations} iterations"),
        ("Variance factor σ0", f"{_s0(ctx.sigma0_aposteriori)} a posteriori (a priori {_s0(ctx.sigma0_apriori)})"),
    ]
    if ctx.global_test is not None:
        t = ctx.global_test
        rows.append(("χ² test of σ0", f"{'passed' if t.passed else 'FAILED'} (α = {t.alpha:g})"))
    rows.append(("Tie planes / tie points / strips", f"{ctx.n_planes} / {ctx.n_points:,} / {ctx.n_strips}"))
    if ctx.qc:
        rb, ra = (_finite_median([getattr(p, f"stats_{when}").get("rms_m", np.nan) for p in ctx.qc]) * 100.0
                  for when in ("before", "after"))
        rows.append(("Overlap height differences", f"median RMS over {len(ctx.qc)} strip pairs: "
                     f"{_num(rb, 'cm')} cm before, {_num(ra, 'cm')} cm after"))
    n_rejected = ctx.n_rejected if ctx.n_rejected is not None else len(ctx.blunders)
    rows.append(("Rejected observations", f"{n_rejected:,}"))
    if ctx.warnings:
        rows.append(("Warnings", f"{len(ctx.warnings)} (see the last section)"))
    rows.extend((str(a), str(b)) for a, b in ctx.summary_extra)
    return rows


def _finite_median(values):
    """The median of the finite values; NaN where there are none (pairs whose overlap held no
    cell with enough points)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else float("nan")


def _title_page(doc, ctx):
    doc.section = "Title page"
    doc.new_page()
    created = ctx.created or datetime.datetime.now().replace(microsecond=0).isoformat(sep=" ")
    title_lines = _wrap(ctx.title, CONTENT_W, SIZE_TITLE, SANS, "bold")
    proj_lines = _wrap(ctx.project, CONTENT_W, SIZE_H1) if ctx.project else []
    h = len(title_lines) * SIZE_TITLE * 1.3 / 72 + len(proj_lines) * SIZE_H1 * 1.4 / 72 + 0.55

    def draw(fig, y):
        yy = y - 0.35
        for line in title_lines:
            _text(fig, MARGIN_L, yy, line, SIZE_TITLE, weight="bold", va="top")
            yy -= SIZE_TITLE * 1.3 / 72
        for line in proj_lines:
            _text(fig, MARGIN_L, yy, line, SIZE_H1, va="top", color="0.25")
            yy -= SIZE_H1 * 1.4 / 72
        _text(fig, MARGIN_L, yy - 0.05, f"created {created}", SIZE_BODY, va="top", color="0.35")

    doc.place(h + 0.1, draw)
    if ctx.description:
        doc.paragraph(ctx.description)
    doc.gap(0.1)
    doc.subheading("Results summary")
    doc.table([_Col("Item", 0.34), _Col("Result", 0.66)], _summary_rows(ctx), size=SIZE_BODY)
    doc.gap()
    doc.subheading("Software")
    items = list(ctx.software.items())
    half = (len(items) + 1) // 2
    rows = []
    for k in range(half):
        a = items[k]
        b = items[k + half] if k + half < len(items) else ("", "")
        rows.append((a[0], a[1], b[0], b[1]))
    doc.table([_Col("Component", 0.22), _Col("Version", 0.28), _Col("Component", 0.22), _Col("Version", 0.28)], rows)
    doc.gap()
    doc.section = "Inputs"
    doc.subheading("Inputs")
    crss = sorted({f.crs for f in ctx.inputs if f.crs})
    one_crs = len(crss) <= 1
    rows = [(f.role, os.path.basename(f.path) + (f"\n{f.note}" if f.note else ""),
             "–" if f.n_points is None else f"{f.n_points:,}") + (() if one_crs else (f.crs or "–",))
            + (f.sha256 or "–",) for f in ctx.inputs]
    cols = [_Col("Role", 0.12), _Col("File", 0.38 if one_crs else 0.24), _Col("Points", 0.13, "right")]
    if not one_crs:
        cols.append(_Col("CRS", 0.14))
    doc.table(cols + [_Col("SHA-256", 0.37, family=MONO)], rows)
    if ctx.inputs:
        folders = sorted({os.path.dirname(os.path.abspath(f.path)) for f in ctx.inputs})
        doc.paragraph(("" if not crss or not one_crs else f"CRS: {crss[0]}. ") + "Folders: " + "; ".join(folders),
                      size=SIZE_SMALL, color="0.3")


def _t_value(t):
    """t to one decimal, whole numbers from 100 on (the column stays one line)."""
    return f"{t:.0f}" if abs(t) >= 100 else f"{t:.1f}"


def _parameters(doc, ctx):
    doc.start_section("Calibration parameters")
    doc.paragraph("Estimate: the value to use (a priori value plus the estimated correction; for a fixed "
                  "parameter the value held). σ: a posteriori standard deviation. t = (estimate − a priori) / σ; "
                  "'significant' means the correction differs from zero at the test level"
                  + (f" ({ctx.significance_note})." if ctx.significance_note else "."))
    doc.gap(0.06)
    rows = []
    for p in ctx.parameters:
        status = ((p.reason if p.reason.lower().startswith("fixed") else f"fixed: {p.reason}")
                  if p.fixed and p.reason else ("fixed" if p.fixed else "estimated"))
        sig = "–" if p.significant is None or p.fixed else ("yes" if p.significant else "no")
        rows.append((p.name, p.unit, _num(p.apriori, p.unit), _num(p.estimate, p.unit),
                     "–" if p.fixed else _num(p.sigma, p.unit),
                     "–" if p.fixed or p.t_statistic is None else _t_value(p.t_statistic), sig, status))
    doc.table([_Col("Parameter", 0.19), _Col("Unit", 0.06), _Col("A priori", 0.11, "right"),
               _Col("Estimate", 0.12, "right"), _Col("σ", 0.1, "right"), _Col("t", 0.09, "right"),
               _Col("Signif.", 0.08, "center"), _Col("Status", 0.25)], rows)
    if ctx.settings:
        doc.gap(0.2)
        doc.subheading("Set-up")
        doc.table([_Col("Setting", 0.4), _Col("Value", 0.6)], [(str(a), str(b)) for a, b in ctx.settings])


def _correlations(doc, ctx):
    doc.start_section("Correlations and variance test")
    c = None if ctx.correlation is None else np.asarray(ctx.correlation, dtype=float)
    names = [str(n) for n in ctx.correlation_names]
    if c is None or c.size == 0:
        doc.paragraph("No correlation matrix: no parameter was estimated.")
    else:
        k = c.shape[0]
        label_w = max(_width_pt(n, SIZE_SMALL) for n in names) / 72.0 + 0.15 if names else 0.3
        side = min(CONTENT_W - label_w - 1.2, 3.5)
        h = side + label_w + 0.25
        step = max(1, math.ceil(k * 10.0 / (side * 72.0)))  # >= 10 pt per label
        ticks = list(range(0, k, step))

        def draw(fig, y):
            left = MARGIN_L + (CONTENT_W - side - label_w - 1.0) / 2 + label_w
            ax = _axes(fig, left, y - side - 0.05, side, side)
            im = ax.imshow(c, cmap=DIVERGING, vmin=-1.0, vmax=1.0, interpolation="nearest")
            ax.set_xticks(ticks)
            ax.set_yticks(ticks)
            ax.set_xticklabels([_esc(names[i]) for i in ticks], rotation=90, fontsize=SIZE_SMALL)
            ax.set_yticklabels([_esc(names[i]) for i in ticks], fontsize=SIZE_SMALL)
            if k <= 12:
                for i in range(k):
                    for j in range(k):
                        ax.text(j, i, f"{c[i, j]:.2f}", ha="center", va="center", fontsize=SIZE_SMALL,
                                color="white" if abs(c[i, j]) > 0.6 else "black")
            cax = _axes(fig, left + side + 0.15, y - side - 0.05, 0.15, side)
            cb = fig.colorbar(im, cax=cax)
            cb.set_label("correlation coefficient (unitless)", fontsize=SIZE_SMALL)
            cb.ax.tick_params(labelsize=SIZE_SMALL)

        doc.place(h, draw)
        pairs = [(abs(c[i, j]), names[i], names[j], c[i, j]) for i in range(k) for j in range(i + 1, k)
                 if math.isfinite(c[i, j]) and abs(c[i, j]) >= 0.5]
        pairs.sort(reverse=True)
        if pairs:
            doc.subheading("Strongest correlations (|r| ≥ 0.5)")
            doc.table([_Col("Parameter", 0.4), _Col("Parameter", 0.4), _Col("r", 0.2, "right")],
                      [(a, b, f"{r:+.3f}") for _, a, b, r in pairs[:8]])
            if len(pairs) > 8:
                doc.paragraph(f"… and {len(pairs) - 8} more pairs with |r| ≥ 0.5 (see calibration.json).",
                              size=SIZE_SMALL)
        else:
            doc.paragraph("No pair of estimated parameters is correlated beyond |r| = 0.5.")
    doc.gap()
    doc.subheading("Variance factor test")
    rows = [("σ0 a priori (unitless)", _s0(ctx.sigma0_apriori)),
            ("σ0 a posteriori (unitless)", _s0(ctx.sigma0_aposteriori)),
            ("Redundancy (degrees of freedom)", f"{ctx.dof:,}")]
    t = ctx.global_test
    if t is not None:
        rows += [("χ² statistic: dof · σ0,post² / σ0,prior²", _num(t.statistic)),
                 (f"Acceptance interval (α = {t.alpha:g})", f"[{_num(t.lower)}, {_num(t.upper)}]"),
                 ("Result", "passed: the observation accuracies are consistent with the residuals" if t.passed
                  else "FAILED: the residuals do not match the assumed observation accuracies")]
    rows += [("Iterations", f"{ctx.iterations} ({'converged' if ctx.converged else 'NOT converged'})"),
             ("Tie planes / tie points", f"{ctx.n_planes} / {ctx.n_points:,}")]
    doc.table([_Col("Quantity", 0.45), _Col("Value", 0.55)], rows)
    if t is not None and t.note:
        doc.paragraph(t.note, size=SIZE_SMALL)


def _hist_panel(ax, r, title):
    r = np.asarray(r, dtype=float).ravel() * 100.0 if r is not None else np.empty(0)
    r = r[np.isfinite(r)]
    if r.size == 0:
        ax.text(0.5, 0.5, "no residuals", transform=ax.transAxes, ha="center", fontsize=SIZE_BODY)
        _label(ax, "residual (cm)", "tie points", title)
        return
    lo, hi = np.percentile(r, [0.5, 99.5])
    if hi - lo <= 0:
        lo, hi = lo - 1.0, hi + 1.0
    counts, _edges, _patches = ax.hist(r, bins=60, range=(lo, hi), color="#4477aa", edgecolor="white",
                                       linewidth=0.3)
    ax.set_ylim(0, 1.5 * max(counts.max(), 1))  # headroom: the statistics box never covers a bar
    med = np.median(r)
    s = 1.4826 * np.median(np.abs(r - med))
    out = int(np.sum((r < lo) | (r > hi)))
    txt = (f"n = {r.size:,}\nmean = {_fixed(r.mean(), 2)} cm\nRMS = {_fixed(np.sqrt(np.mean(r * r)), 2)} cm\n"
           f"σMAD = {_fixed(s, 2)} cm\n{out:,} outside the plotted range")
    ax.text(0.98, 0.95, _esc(txt), transform=ax.transAxes, ha="right", va="top", fontsize=SIZE_SMALL,
            bbox=dict(facecolor="white", edgecolor="0.7", boxstyle="round,pad=0.3"))
    ax.axvline(0.0, color="0.2", lw=0.8)
    _label(ax, "plane-orthogonal residual (cm)", "tie points (count)", title)


def _residuals(doc, ctx):
    doc.start_section("Residuals at the tie planes")
    doc.paragraph("Orthogonal distances of the tie points from their planes, with the a priori parameters "
                  "(before) and with the estimated parameters (after). Note the different horizontal scales.")
    h = 3.9

    def panel(r, title):
        def draw(fig, y):
            ax = _axes(fig, MARGIN_L + 0.65, y - h + 0.55, CONTENT_W - 0.75, h - 0.85)
            _hist_panel(ax, r, title)
        return draw

    doc.place(h, panel(ctx.residuals_before, "Before calibration (a priori parameters)"))
    doc.place(h, panel(ctx.residuals_after, "After calibration (estimated parameters)"))


def _open_raster(path):
    """The GDAL dataset of a QC GeoTIFF; OutputError when it cannot be read."""
    from osgeo import gdal

    try:
        ds = gdal.Open(os.fspath(path))
    except RuntimeError:
        ds = None
    if ds is None:
        raise OutputError(f"report: cannot read the QC raster {path}; run the QC again")
    return ds


def _read_raster(path, max_px=500):
    """(array in cm, extent) of a QC GeoTIFF, averaged down to at most max_px per side."""
    from osgeo import gdal

    ds = _open_raster(path)
    w, h = ds.RasterXSize, ds.RasterYSize
    f = max(1, math.ceil(max(w, h) / max_px))
    band = ds.GetRasterBand(1)
    arr = band.ReadAsArray(buf_xsize=max(1, w // f), buf_ysize=max(1, h // f),
                           resample_alg=gdal.GRIORA_Average if f > 1 else gdal.GRIORA_NearestNeighbour)
    gt = ds.GetGeoTransform()
    band = ds = None
    arr = np.asarray(arr, dtype=float) * 100.0
    extent = (gt[0], gt[0] + w * gt[1], gt[3] + h * gt[5], gt[3])
    return arr, extent


def _qc(doc, ctx):
    doc.start_section("Overlap height differences")
    cell = f"{ctx.qc_cell_size_m:g} m cells" if ctx.qc_cell_size_m else "cells"
    doc.paragraph(f"Per overlapping strip pair, the height of strip A minus strip B in {cell} (each strip's "
                  "local surface: a least-squares plane through its points in the cell and its neighbours; "
                  "rough cells such as vegetation and edges are left empty). Systematic errors show as "
                  "patterns: a roll error as a tilt across the overlap, a pitch or heading error on slopes. "
                  "Both maps of a pair share one colour scale, symmetric about zero.")
    if not ctx.qc:
        doc.paragraph("No overlapping strip pair: no height-difference maps.")
        return
    rows = []
    for p in ctx.qc:
        b, a = p.stats_before, p.stats_after
        rows.append((f"{p.name_a} − {p.name_b}", f"{a.get('n_cells', 0):,}",
                     _cm(b, "mean_m"), _cm(b, "rms_m"), _cm(b, "sigma_mad_m"),
                     _cm(a, "mean_m"), _cm(a, "rms_m"), _cm(a, "sigma_mad_m")))
    doc.table([_Col("Pair A − B", 0.28), _Col("Cells", 0.1, "right"), _Col("Before mean (cm)", 0.105, "right"),
               _Col("Before RMS (cm)", 0.1, "right"), _Col("Before σMAD (cm)", 0.105, "right"),
               _Col("After mean (cm)", 0.105, "right"), _Col("After RMS (cm)", 0.1, "right"),
               _Col("After σMAD (cm)", 0.105, "right")], rows)
    doc.gap(0.1)
    for p in ctx.qc:
        h, draw = _qc_pair_block(p, ctx.crs_name)
        doc.place(h, draw)


def _raster_size(path):
    """(width, height) in CRS units of a GeoTIFF's extent."""
    ds = _open_raster(path)
    gt = ds.GetGeoTransform()
    return abs(ds.RasterXSize * gt[1]), abs(ds.RasterYSize * gt[5])


def _qc_pair_block(p, crs_name):
    """(height, draw) of one pair's before/after maps: side by side for compact or tall overlaps,
    one above the other (full width) for long ones; very long ones are stretched across and
    say so."""
    w_m, h_m = _raster_size(p.before_tif)
    _raster_size(p.after_tif)  # fail now, before any page is drawn
    aspect = h_m / w_m if w_m > 0 else 1.0
    stacked = aspect < 0.6
    pw = CONTENT_W - 1.0 if stacked else (CONTENT_W - 1.7) / 2
    ph = pw * aspect
    stretch = None
    if ph < 0.8:
        stretch, ph = 0.8 / ph, 0.8
    ph = min(ph, 3.3 if stacked else 4.0)
    panel_h = ph + (0.55 if stacked else 0.75)  # title above, ticks (and statistics) below
    h = 0.3 + (2 * panel_h if stacked else panel_h) + 0.6

    def draw(fig, y):
        before, ext_b = _read_raster(p.before_tif)
        after, ext_a = _read_raster(p.after_tif)
        _text(fig, MARGIN_L, y - 0.2, f"{p.name_a} − {p.name_b}", SIZE_H2, weight="bold")
        ref = before[np.isfinite(before)]
        if not ref.size:
            ref = after[np.isfinite(after)]
        vmax = dz_colour_limit(ref, floor=100.0 * DZ_LIMIT_MIN_M)  # cm
        im = None
        for k, (arr, ext, stats, label) in enumerate(((before, ext_b, p.stats_before, "before"),
                                                       (after, ext_a, p.stats_after, "after"))):
            if stacked:
                left, top = MARGIN_L + 0.8, y - 0.3 - k * panel_h
            else:
                left, top = MARGIN_L + 0.8 + k * (pw + 0.9), y - 0.3
            ax = _axes(fig, left, top - 0.25 - ph, pw, ph)
            im = ax.imshow(arr, extent=ext, cmap=DIVERGING, vmin=-vmax, vmax=vmax, interpolation="nearest",
                           origin="upper", aspect="auto" if stretch else "equal")
            ax.set_facecolor("0.88")
            _plain_ticks(ax, 4 if stacked else 3)
            numbers = (f"mean {_cm(stats, 'mean_m')} cm, RMS {_cm(stats, 'rms_m')} cm, "
                       f"σMAD {_cm(stats, 'sigma_mad_m')} cm, {stats.get('n_cells', 0):,} cells")
            title = f"{label.capitalize()} calibration" + (f":  {numbers}" if stacked else "")
            if stretch:
                title += f"  (stretched {stretch:.1f}× across)"
            _label(ax, title=title)
            if not stacked:
                _text(fig, left, top - 0.25 - ph - 0.3, numbers, SIZE_SMALL, va="top")
        cax = _axes(fig, MARGIN_L + CONTENT_W * 0.2, y - h + 0.42, CONTENT_W * 0.6, 0.1)
        cb = fig.colorbar(im, cax=cax, orientation="horizontal")
        axes = f"; axes: {crs_name}" if crs_name else ""
        cb.set_label(_esc(f"height difference A − B (cm); grey: no data{axes}"),
                     fontsize=SIZE_SMALL)
        cb.ax.tick_params(labelsize=SIZE_SMALL)

    return h, draw


def _cross_section(doc, ctx):
    doc.start_section("Cross-section through a roof")
    cs = ctx.cross_section
    if cs is None or not cs.profiles:
        doc.paragraph(f"No cross-section: {ctx.cross_section_missing}.")
        return
    doc.paragraph(cs.description.rstrip(".") + ". Before calibration the strips, flown in different directions, show the "
                  "roof displaced against each other (the effect of bore-sight errors, seed Fig. 2); after "
                  "calibration they coincide.")
    pts = [np.asarray(a, dtype=float).reshape(-1, 2) for pr in cs.profiles for a in (pr.before, pr.after)]
    pts = np.vstack([p for p in pts if p.size] or [np.zeros((1, 2))])
    xlo, xhi = pts[:, 0].min(), pts[:, 0].max()
    ylo, yhi = pts[:, 1].min(), pts[:, 1].max()
    padx, pady = 0.03 * (xhi - xlo + 1e-6), 0.08 * (yhi - ylo + 1e-6)
    colours = ["#d55e00", "#0072b2", "#009e73", "#cc79a7", "#e69f00", "#56b4e9"]
    markers = ["o", "^", "s", "D", "v", "P"]
    h = 4.0

    def panel(which, title):
        def draw(fig, y):
            ax = _axes(fig, MARGIN_L + 0.7, y - h + 0.55, CONTENT_W - 0.8, h - 0.85)
            for k, pr in enumerate(cs.profiles):
                a = np.asarray(getattr(pr, which), dtype=float).reshape(-1, 2)
                lab = pr.strip + (f" (flown towards {pr.heading_deg % 360:.0f}°)" if pr.heading_deg is not None
                                  else "")
                ax.scatter(a[:, 0], a[:, 1], s=6, marker=markers[k % 6], color=colours[k % 6], label=_esc(lab),
                           linewidths=0, alpha=0.85)
            if cs.reference is not None:
                r = np.asarray(cs.reference, dtype=float).reshape(-1, 2)
                ax.plot(r[:, 0], r[:, 1], color="0.2", lw=0.9, ls="--", label="adjusted roof planes")
            ax.set_xlim(xlo - padx, xhi + padx)
            ax.set_ylim(ylo - pady, yhi + pady)
            ax.grid(True, color="0.9", lw=0.5)
            ax.legend(fontsize=SIZE_SMALL, loc="best", framealpha=0.9, markerscale=2.5)
            _label(ax, "distance along the section (m)", "ellipsoidal height (m)", title)
        return draw

    doc.place(h, panel("before", "Before calibration"))
    doc.place(h, panel("after", "After calibration"))


def _planes_map(doc, ctx):
    doc.start_section("Tie planes and flight lines")
    if not ctx.planes and not ctx.flight_lines:
        doc.paragraph("No tie planes to show.")
        return
    by_sigma = ctx.plane_colour == "sigma0"
    n_flag = sum(1 for p in ctx.planes if p.flagged)
    doc.paragraph(f"{len(ctx.planes)} tie planes (footprints coloured by "
                  f"{'the σ0 of their points before calibration (cm)' if by_sigma else 'slope (deg)'}) and the "
                  "flight lines (arrow: flight direction)."
                  + (f" Outlined in red: the {n_flag} plane{'s' if n_flag != 1 else ''} with a diagnostic flag "
                     "(see 'Plane flags' at the end)." if n_flag else "")
                  + (f" Coordinates: {ctx.crs_name}." if ctx.crs_name else ""))
    xy = [np.asarray(p.polygon, dtype=float).reshape(-1, 2) for p in ctx.planes]
    xy += [np.asarray(f.xy, dtype=float).reshape(-1, 2) for f in ctx.flight_lines]
    allxy = np.vstack([a for a in xy if a.size])
    x0, y0 = allxy.min(axis=0)
    x1, y1 = allxy.max(axis=0)
    span = max(x1 - x0, y1 - y0, 1.0)
    x0, x1, y0, y1 = x0 - 0.04 * span, x1 + 0.04 * span, y0 - 0.04 * span, y1 + 0.04 * span
    w = CONTENT_W - 1.0
    hmap = min(max(w * (y1 - y0) / (x1 - x0), 2.5), doc.space() - 1.9)
    h = hmap + 1.5

    def draw(fig, y):
        from matplotlib.collections import PolyCollection

        ax = _axes(fig, MARGIN_L + 0.9, y - hmap - 0.1, w, hmap)
        vals = np.array([p.sigma0_m * 100.0 if by_sigma else p.slope_deg for p in ctx.planes], dtype=float)
        if ctx.planes:
            pc = PolyCollection([np.asarray(p.polygon, dtype=float).reshape(-1, 2) for p in ctx.planes],
                                array=vals, cmap="magma_r" if by_sigma else "viridis",
                                edgecolors=["#cc0000" if p.flagged else "0.3" for p in ctx.planes],
                                linewidths=[1.2 if p.flagged else 0.3 for p in ctx.planes], zorder=2)
            ax.add_collection(pc)
        for k, f in enumerate(ctx.flight_lines):
            a = np.asarray(f.xy, dtype=float).reshape(-1, 2)
            if len(a) < 2:
                continue
            ax.plot(a[:, 0], a[:, 1], color="0.15", lw=0.8, zorder=3)
            ax.annotate("", xy=a[-1], xytext=a[max(0, len(a) - max(2, len(a) // 8))],
                        arrowprops=dict(arrowstyle="-|>", color="0.15", lw=0.8), zorder=3)
            d = a[-1] - a[0]
            ha = "left" if d[0] >= -abs(d[1]) else "right"  # the label runs along the line, inside it
            ax.annotate(_esc(f.name), xy=a[0], xytext=(4 if ha == "left" else -4, 4), textcoords="offset points",
                        fontsize=SIZE_SMALL, ha=ha, va="bottom", zorder=4,
                        bbox=dict(facecolor="white", edgecolor="none", alpha=0.75, pad=0.5))
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_aspect("equal", adjustable="box")
        _plain_ticks(ax, 5)
        _label(ax, "easting (m)", "northing (m)")
        if ctx.planes:
            cax = _axes(fig, MARGIN_L + 0.9 + w * 0.15, y - hmap - 0.95, w * 0.7, 0.1)
            cb = fig.colorbar(pc, cax=cax, orientation="horizontal")
            cb.set_label("plane σ0 (cm)" if by_sigma else "plane slope (deg)", fontsize=SIZE_SMALL)
            cb.ax.tick_params(labelsize=SIZE_SMALL)

    doc.place(h, draw)
    if ctx.planes:
        slopes = np.array([p.slope_deg for p in ctx.planes], dtype=float)
        mid = int(np.sum((slopes >= 5) & (slopes < 30)))
        doc.paragraph(f"Slopes: {int(np.sum(slopes < 5))} planes below 5°, {mid} "
                      f"between 5° and 30°, {int(np.sum(slopes >= 30))} at 30° or more. "
                      f"Median plane σ0 {np.median([p.sigma0_m for p in ctx.planes]) * 100:.1f} cm (the RMS distance of all "
                      "strips' points to the plane, before calibration).", size=SIZE_SMALL)


def _blunders(doc, ctx):
    doc.start_section("Warnings and rejected observations")
    doc.subheading("Warnings")
    if ctx.warnings:
        for w in ctx.warnings:
            doc.paragraph(str(w), bullet=True)
    else:
        doc.paragraph("None.")
    doc.gap()
    doc.subheading("Rejected observations (data snooping)")
    n_rejected = ctx.n_rejected if ctx.n_rejected is not None else len(ctx.blunders)
    if n_rejected and ctx.rejected_by_strip:
        doc.paragraph("By strip (one with a far larger share than the others is worth a look: its trajectory, "
                      "its time system or what it saw):", size=SIZE_SMALL)
        doc.table([_Col("Strip", 0.4), _Col("Rejected", 0.2, "right"), _Col("Observations", 0.2, "right"),
                   _Col("Share", 0.2, "right")],
                  [(name, f"{k:,}", f"{m:,}", f"{100.0 * k / max(m, 1):.2f} %") for name, k, m in ctx.rejected_by_strip])
        doc.gap()
    if ctx.blunders and n_rejected > len(ctx.blunders):
        doc.paragraph(f"{n_rejected:,} observations were rejected; the {len(ctx.blunders):,} with the largest "
                      "|w| are listed (all of them are in calibration.json, adjustment.rejected_points).",
                      size=SIZE_SMALL)
    if ctx.blunders:
        doc.table([_Col("Strip", 0.34), _Col("Point", 0.16, "right"), _Col("Plane", 0.14, "right"),
                   _Col("w-statistic", 0.18, "right"), _Col("Residual (cm)", 0.18, "right")],
                  [(b.strip, f"{int(b.point):,}", str(b.plane_id), f"{b.w_statistic:.2f}",
                    f"{b.residual_m * 100.0:.1f}") for b in ctx.blunders])
    else:
        doc.paragraph("No observation was rejected.")
    doc.gap()
    doc.subheading("Plane flags")
    if ctx.plane_flags:
        doc.paragraph("Diagnostics, not errors of the calibration: a plane seen differently by one strip "
                      "(vegetation, a moving or non-planar surface, a local trajectory error) or fitting worse than "
                      "the a priori sigmas. Such a plane keeps its place in the adjustment unless its flag says "
                      "'excluded'; its residuals are in the statistics above.", size=SIZE_SMALL)
        doc.table([_Col("Plane", 0.14, "right"), _Col("Flag", 0.86)], [(str(a), str(b)) for a, b in ctx.plane_flags])
    else:
        doc.paragraph("No plane was flagged.")


def _frame(fig, ctx, page, n, version):
    head = ctx.title + (f" — {ctx.project}" if ctx.project else "")
    lines = _wrap(head, CONTENT_W - 1.6, SIZE_SMALL)
    head = lines[0] + (" …" if len(lines) > 1 else "")
    _text(fig, MARGIN_L, PAGE_H - 0.5, head, SIZE_SMALL, color="0.35")
    _text(fig, PAGE_W - MARGIN_R, PAGE_H - 0.5, (ctx.created or "")[:10], SIZE_SMALL, ha="right", color="0.35")
    _hline(fig, MARGIN_L, PAGE_W - MARGIN_R, PAGE_H - 0.58, lw=0.5, color="0.6")
    _hline(fig, MARGIN_L, PAGE_W - MARGIN_R, 0.55, lw=0.5, color="0.6")
    _text(fig, MARGIN_L, 0.38, f"StripCal {version}", SIZE_SMALL, color="0.35")
    _text(fig, PAGE_W - MARGIN_R, 0.38, f"page {page} of {n}", SIZE_SMALL, ha="right", color="0.35")


def write_report(path, ctx, progress=None):
    """Write the PDF report of ``ctx`` (a ReportContext) to ``path``; returns the page count.

    progress (optional): updated per page, and a cancel between pages removes the partial file."""
    if not ctx.created:
        ctx = _with_created(ctx)
    doc = _Doc()
    for section in (_title_page, _parameters, _correlations, trajectory_section, _residuals, _qc, _cross_section,
                    _planes_map, _blunders):
        section(doc, ctx)
    return render_pages(path, doc, ctx, progress)


def render_pages(path, doc, ctx, progress=None):
    """Draw the laid-out pages of ``doc`` (a layout._Doc) with the report's frame (``ctx.title``,
    ``project``, ``created``) into the PDF ``path``, through a partial file renamed when complete;
    returns the page count. A cancel between pages removes the partial file."""
    from matplotlib.backends.backend_pdf import PdfPages
    from matplotlib.figure import Figure

    from ..version import __version__

    path = os.fspath(path)
    progress = ensure(progress)
    tmp = partial_path(path)
    n = len(doc.pages)
    pdf = None
    try:
        pdf = PdfPages(tmp, metadata={"Title": ctx.title, "Subject": ctx.project,
                                      "Creator": f"StripCal {__version__}"})
        for i, blocks in enumerate(doc.pages):
            fig = Figure(figsize=(PAGE_W, PAGE_H))
            _frame(fig, ctx, i + 1, n, __version__)
            for top, _h, draw in blocks:
                draw(fig, top)
            pdf.savefig(fig)
            progress.update((i + 1) / n, f"report: page {i + 1} of {n}")
            progress.check()
        pdf.close()
        pdf = None
        finish_partial(tmp, path)
    except BaseException as exc:
        if pdf is not None:
            try:  # a failed write leaves the PDF writer unusable: its close fails too
                pdf.close()
            except Exception:  # noqa: BLE001 - the first error is the one to report
                pass
        _remove(tmp)
        err = next((e for e in _chain(exc) if isinstance(e, OSError)), None)
        if err is not None:
            raise wrap_os_error(err, path) from exc
        raise
    return n


def _with_created(ctx):
    from dataclasses import replace

    return replace(ctx, created=datetime.datetime.now().replace(microsecond=0).isoformat(sep=" "))


def _chain(exc):
    while exc is not None:
        yield exc
        exc = exc.__cause__ or exc.__context__


def _remove(p):
    try:
        os.remove(p)
    except OSError:
        pass
