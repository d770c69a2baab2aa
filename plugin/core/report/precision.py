"""The PDF of the precision analysis, in the quality report's style: summary and conclusion, the
seed's Tables 1 and 2, Figures 8 and 9 (range and scan-angle precision per target), STD_R against
range and intensity, method and warnings."""

import datetime
import json
import os
from dataclasses import dataclass, field, replace

import numpy as np

from .layout import CONTENT_W, MARGIN_L, MONO, SIZE_BODY, SIZE_SMALL, SIZE_TITLE, _axes, _Col, _Doc, _esc, _label, _text
from .pages import render_pages

_BLUE, _RED, _GREY = "#0072b2", "#d55e00", "0.45"
_MAX_PLOT_SAMPLES = 3000               # per target in the sample plots


@dataclass
class PrecisionReport:
    """What the precision PDF shows: the analysis (core.precision.PrecisionResult) and its frame."""

    result: object
    title: str = "Range and scan-angle precision"
    project: str = ""
    created: str = ""
    inputs: list = field(default_factory=list)          # [(path, kind, samples)]
    software: dict = field(default_factory=dict)
    outputs: dict = field(default_factory=dict)          # {"fragment": name, "setup": name or None}


def _cm(v, digits=2):
    return "–" if v is None else f"{100.0 * v:.{digits}f}"


def _m(v, digits=3):
    return "–" if v is None else f"{v:.{digits}f}"


def _deg(v, digits=5):
    return "–" if v is None else f"{v:.{digits}f}"


def _count(v):
    return "–" if v is None else f"{v:,}"


# --- sections ------------------------------------------------------------------------------------
def _summary(doc, rep):
    res = rep.result
    o = res.options
    doc.section = "Summary"
    doc.new_page()
    created = rep.created
    def title(fig, y):
        _text(fig, MARGIN_L, y - 0.45, rep.title, SIZE_TITLE, weight="bold")
        _text(fig, MARGIN_L, y - 0.8, f"{rep.project + ' — ' if rep.project else ''}created {created}", SIZE_BODY,
              color="0.35")

    doc.place(1.05, title)
    doc.paragraph("The seed's laboratory test (section 4.1): with the scan mirror fixed the scanner ranges again and "
                  "again to the same targets; the spread of the ranges and scan angles of each target is the "
                  "instrument's precision. It decides whether the calibration models a range bias and whether the "
                  "scan angle's random error can be neglected, and it gives the calibration its a priori sigmas.")
    doc.gap(0.1)
    doc.subheading("Results summary")
    n_per = sorted({t.n for t in res.targets if t.n})
    per = (f" ({n_per[0]:,} per target)" if len(n_per) == 1 else
           (f" ({n_per[0]:,} to {n_per[-1]:,} per target)" if n_per else ""))
    how = {"column": "the target column", "cluster": "clusters in range and scan angle", "polygons": "the polygons",
           "table": "a table of per-target results"}[res.targets_from]
    rows = [("Targets / samples", f"{len(res.targets)} targets from {how}; {res.n_samples:,} samples{per}"
             + (f", {res.n_outliers:,} outliers left out" if res.targets_from != "table" else ""))]
    spec = res.json()["specification"]
    if res.mean_range_std_m is not None:
        within = ("" if spec["range_within"] is None else
                  f"; {'within' if spec['range_within'] else 'OUTSIDE'} the specification {_cm(o.range_spec_m, 1)} cm "
                  f"({spec['targets_outside_range_spec']} of {len(res.targets)} targets outside)")
        mad = "" if res.mean_range_sigma_mad_m is None else f" (σMAD {_cm(res.mean_range_sigma_mad_m)} cm)"
        rows.append(("Mean STD_R", f"{_cm(res.mean_range_std_m)} cm{mad}{within}"))
    if res.mean_angle_std_deg is not None:
        mad = "" if res.mean_angle_sigma_mad_deg is None else f" (σMAD {_deg(res.mean_angle_sigma_mad_deg)}°)"
        within = ("" if spec["angle_within"] is None else
                  f"; {'within' if spec['angle_within'] else 'OUTSIDE'} the specification {o.angle_spec_deg:g}°")
        rows.append(("Mean STD_A", f"{_deg(res.mean_angle_std_deg)}°{mad}{within}"))
    c = res.conclusion
    if c.model_range_bias is not None:
        rows.append(("Range bias", "model it (estimate.range_bias free)" if c.model_range_bias
                     else "no reason from this test to model it"))
    if c.neglect_scan_angle_noise is not None:
        rows.append(("Scan-angle noise", ("negligible" if c.neglect_scan_angle_noise else "NOT negligible")
                     + f": {_cm(c.angle_effect_m, 2)} cm across the beam at {c.operating_range_m:.0f} m"))
    sig = res.fragment.get("sigmas", {})
    rows.append(("Set-up fragment", (", ".join(f"sigmas.{k} = {v:g}" for k, v in sig.items())
                                     + f" (range: {c.fragment_basis})") if sig else "nothing to carry"))
    if res.warnings:
        rows.append(("Warnings", f"{len(res.warnings)} (see the last section)"))
    doc.table([_Col("Item", 0.26), _Col("Result", 0.74)], rows, size=SIZE_BODY)
    doc.gap()
    doc.subheading("What follows for the calibration")
    for text in (c.range_text, c.angle_text, *c.trend_texts):
        doc.paragraph(text, bullet=True)
    doc.gap()
    doc.subheading("Inputs")
    doc.table([_Col("File", 0.62), _Col("Read as", 0.22), _Col("Samples", 0.16, "right")],
              [(os.path.basename(p), kind, _count(n)) for p, kind, n in rep.inputs] or [("–", "–", "–")])
    if rep.software:
        doc.gap()
        doc.subheading("Software")
        doc.paragraph(", ".join(f"{k} {v}" for k, v in rep.software.items()), size=SIZE_SMALL)


def _tables(doc, rep):
    res = rep.result
    doc.start_section("Range and scan-angle results (seed Tables 1 and 2)")
    spec = res.options.range_spec_m
    doc.paragraph("Per target: the number of samples, those left out as outliers, and the maximum, minimum, mean and "
                  "standard deviation of the others; σMAD is the robust standard deviation (1.4826 × the median "
                  "absolute deviation) of all the target's samples."
                  + (f" Marked *: STD_R outside the specification ({_cm(spec, 1)} cm)." if spec else ""))
    _spread_table(doc, res, "Table 1. Range results", "range", "R", "m", (3, 4), "Outliers",
                  (res.mean_range_std_m, res.mean_range_sigma_mad_m), spec=spec)
    doc.gap()
    _spread_table(doc, res, "Table 2. Scan angle results", "angle", "A", "°", (4, 5), "Angle outliers",
                  (res.mean_angle_std_deg, res.mean_angle_sigma_mad_deg))
    if res.targets_from != "table":
        doc.paragraph("'Outliers' counts the samples left out for their range or their scan angle; 'Angle outliers' "
                      "those for the scan angle.", size=SIZE_SMALL)


def _spread_table(doc, res, title, quantity, letter, unit, digits, outliers_label, means, spec=None):
    """Table 1 or 2: per target the n, the outliers and the Spread of ``quantity`` ("range": the
    target's outliers in range or angle, "angle": those in angle), then the mean STD and σMAD.
    digits: (of max, min and mean; of STD and σMAD); spec marks an STD above it with *."""
    rows = []
    for t in res.targets:
        q = getattr(t, quantity)
        if q is None:
            continue
        flag = " *" if spec and q.std > spec else ""
        outliers = t.outliers if quantity == "range" else q.outliers
        rows.append((str(t.id), _count(t.n), _count(outliers), _m(q.max, digits[0]), _m(q.min, digits[0]),
                     _m(q.mean, digits[0]), _m(q.std, digits[1]) + flag, _m(q.sigma_mad, digits[1])))
    if rows:
        rows.append(("mean", "", "", "", "", "", _m(means[0], digits[1]), _m(means[1], digits[1])))
    doc.subheading(title)
    doc.table([_Col("Target", 0.11), _Col("n", 0.1, "right"), _Col(outliers_label, 0.1, "right"),
               _Col(f"{letter}max ({unit})", 0.13, "right"), _Col(f"{letter}min ({unit})", 0.13, "right"),
               _Col(f"{letter}mean ({unit})", 0.13, "right"), _Col(f"STD_{letter} ({unit})", 0.15, "right"),
               _Col(f"σMAD ({unit})", 0.15, "right")], rows)


def _thin(a, n_max, rng):
    """At most n_max of the values a (a random, sorted choice)."""
    return a if a.size <= n_max else a[np.sort(rng.choice(a.size, n_max, replace=False))]


def _samples_panel(ax, targets, get, field_name, scale, unit_label, spec):
    """Deviations of every sample from its target's mean, per target (outliers red, clipped to the frame)."""
    rng = np.random.default_rng(0)
    stds = [get(t).std * scale for t in targets]
    lim = max(4.8 * max(stds), 1.6 * spec * scale if spec else 0.0, 1e-12)
    for i, t in enumerate(targets):
        s = t.samples
        v = (getattr(s, field_name) - get(t).mean) * scale
        for mask, colour, size in ((~s.outlier, _BLUE, 2.0), (s.outlier, _RED, 9.0)):
            idx = np.flatnonzero(mask)
            idx = _thin(idx, _MAX_PLOT_SAMPLES, rng)
            if not idx.size:
                continue
            y = np.clip(v[idx], -lim * 0.98, lim * 0.98)
            x = i + rng.uniform(-0.32, 0.32, idx.size)
            if colour == _BLUE:
                ax.scatter(x, y, s=size, color=colour, linewidths=0, alpha=0.35, rasterized=True)
            else:
                ax.scatter(x, y, s=size * 2, color=colour, linewidths=1.0, marker="x", zorder=3)
        sd = get(t).std * scale
        ax.plot([i - 0.4, i + 0.4], [sd, sd], color="0.1", lw=1.0)
        ax.plot([i - 0.4, i + 0.4], [-sd, -sd], color="0.1", lw=1.0)
    if spec:
        ax.axhline(spec * scale, color=_RED, lw=0.9, ls="--")
        ax.axhline(-spec * scale, color=_RED, lw=0.9, ls="--")
    ax.set_ylim(-lim, lim)
    ax.set_xlim(-0.6, len(targets) - 0.4)
    ax.set_xticks(range(len(targets)))
    ax.set_xticklabels([_esc(str(t.id)) for t in targets], fontsize=SIZE_SMALL)
    ax.grid(True, axis="y", color="0.9", lw=0.5)
    ax.set_ylabel(_esc(unit_label), fontsize=SIZE_BODY)


def _bars_panel(ax, targets, get, scale, unit_label, spec, mean):
    x = np.arange(len(targets))
    std = np.array([get(t).std * scale for t in targets])
    se = np.array([(get(t).std_error or 0.0) * scale for t in targets])
    ax.bar(x, std, width=0.6, color=_BLUE, alpha=0.8, label="STD")
    ax.errorbar(x, std, yerr=2 * se, fmt="none", ecolor="0.15", elinewidth=0.8, capsize=2.5,
                label="±2 standard errors" if se.any() else None)
    mad = [get(t).sigma_mad for t in targets]
    if all(m is not None for m in mad):
        ax.scatter(x, np.array(mad) * scale, marker="D", s=14, color="#e69f00", zorder=3, label="σMAD")
    floor = [get(t).floor for t in targets]
    if all(f is not None for f in floor):
        ax.scatter(x, np.array(floor) * scale, marker="_", s=260, linewidths=2.0, color="0.25", zorder=3,
                   label="the file's rounding alone")
    if mean is not None:
        ax.axhline(mean * scale, color="0.2", lw=0.9, ls=":", label=f"mean {mean * scale:.3g}")
    if spec:
        ax.axhline(spec * scale, color=_RED, lw=0.9, ls="--", label=f"specification {spec * scale:.3g}")
    top = max(std.max() + 2 * se.max(), (spec or 0) * scale, (mean or 0) * scale) * 1.25
    ax.set_ylim(0, top if top > 0 else 1)
    ax.set_xlim(-0.6, len(targets) - 0.4)
    ax.set_xticks(x)
    ax.set_xticklabels([_esc(str(t.id)) for t in targets], fontsize=SIZE_SMALL)
    ax.grid(True, axis="y", color="0.9", lw=0.5)
    ax.legend(fontsize=SIZE_SMALL, loc="upper left", framealpha=0.9, ncol=3)
    ax.set_ylabel(_esc(unit_label), fontsize=SIZE_BODY)
    ax.set_xlabel("target", fontsize=SIZE_BODY)


def _figure(doc, rep, which):
    res = rep.result
    rng_fig = which == "range"
    title = ("Figure 8. Magnitude of range precision for the targets" if rng_fig else
             "Figure 9. Magnitude of scan angle precision for the targets")
    if not rng_fig and any(t.samples is None for t in res.targets):
        doc.section = title            # no samples: a bar chart each, both figures on one page
        doc.gap(0.3)
        doc.subheading(title)
    else:
        doc.start_section(title)
    targets = [t for t in res.targets if (t.range if rng_fig else t.angle) is not None]
    if not targets:
        doc.paragraph("No statistics to show.")
        return
    get = (lambda t: t.range) if rng_fig else (lambda t: t.angle)
    scale, unit = (100.0, "cm") if rng_fig else (1000.0, "0.001°")
    spec = res.options.range_spec_m if rng_fig else res.options.angle_spec_deg
    mean = res.mean_range_std_m if rng_fig else res.mean_angle_std_deg
    with_samples = all(t.samples is not None for t in targets)
    if with_samples:
        doc.paragraph(("Top: every sample's deviation from its target's mean range (blue; red crosses: outliers, "
                       "drawn at the frame's edge when beyond it); black bars at ± STD_R" if rng_fig else
                       "Top: every sample's deviation from its target's mean scan angle (blue; red crosses: "
                       "outliers, at the frame's edge when beyond it); black bars at ± STD_A")
                      + ("; dashed red: the specification." if spec else ".")
                      + " Bottom: the standard deviation per target with ± 2 standard errors "
                      "(σ / √(2(n − 1)) for normal noise), the robust σMAD and the mean over targets.")
        h = 3.9

        def draw_samples(fig, y):
            ax = _axes(fig, MARGIN_L + 0.75, y - h + 0.45, CONTENT_W - 0.85, h - 0.7)
            _samples_panel(ax, targets, get, "range_m" if rng_fig else "angle_deg", scale,
                           f"deviation from the mean ({unit})", spec)
            _label(ax, title="Samples per target")

        doc.place(h, draw_samples)
    else:
        doc.paragraph("Per-target results as given (no samples): the standard deviation per target and the mean "
                      "over targets.")
    h = 3.8

    def draw_bars(fig, y):
        ax = _axes(fig, MARGIN_L + 0.75, y - h + 0.65, CONTENT_W - 0.85, h - 0.95)
        _bars_panel(ax, targets, get, scale, f"{'STD_R' if rng_fig else 'STD_A'} ({unit})", spec, mean)
        _label(ax, title=f"{'STD_R' if rng_fig else 'STD_A'} per target")

    doc.place(h, draw_bars)


def _trends(doc, rep):
    res = rep.result
    doc.start_section("Range precision against range and signal strength")
    doc.paragraph("Each point is one target: its STD_R against its mean range (left) and its mean intensity (right), "
                  "with the least-squares line; the slope's t-test says whether the precision depends on distance or "
                  "on the echo's strength (significant at 5 % when |t| exceeds the t-distribution's critical value).")
    panels = [(res.range_trend, "mean range (m)", [t.range.mean for t in res.targets if t.range],
               [t.range.std for t in res.targets if t.range]),
              (res.intensity_trend, "mean intensity (log scale)",
               [np.log10(t.intensity_mean) for t in res.targets if t.range and t.intensity_mean],
               [t.range.std for t in res.targets if t.range and t.intensity_mean is not None])]
    h = 3.9
    w = (CONTENT_W - 1.4) / 2

    def draw(fig, y):
        for k, (tr, xlabel, xs, ys) in enumerate(panels):
            ax = _axes(fig, MARGIN_L + 0.65 + k * (w + 0.75), y - h + 1.15, w, h - 1.5)
            if xs:
                ax.scatter(xs, np.array(ys) * 100.0, s=18, color=_BLUE, zorder=3)
            if tr is not None:
                xx = np.linspace(min(tr.x), max(tr.x), 50)
                ax.plot(xx, (tr.intercept + tr.slope * xx) * 100.0, color=_RED if tr.significant else _GREY, lw=1.0,
                        ls="--" if tr.rests_on is not None or not tr.significant else "-")
                txt = f"t = {tr.t:.1f}, p = {tr.p:.2g}: {'significant' if tr.significant else 'not significant'}"
            elif xs:
                txt = "fewer than 3 targets or no spread"
            else:
                txt = "no intensity in the input"
            ax.grid(True, color="0.9", lw=0.5)
            if k == 1 and xs:
                from matplotlib.ticker import FuncFormatter

                ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{10 ** v:.0f}"))
            _label(ax, xlabel, "STD_R (cm)" if k == 0 else None, "against range" if k == 0 else "against intensity")
            if tr is not None and tr.rests_on is not None:
                txt += (f"\nwithout target {tr.rests_on}: " + ("too little spread" if tr.t_without is None
                                                                else f"t = {tr.t_without:.1f}, not significant"))
            _text(fig, MARGIN_L + 0.65 + k * (w + 0.75), y - h + 0.62, txt, SIZE_SMALL, va="top")

    doc.place(h, draw)
    for text in res.conclusion.trend_texts:
        doc.paragraph(text, bullet=True)
    if not res.conclusion.trend_texts:
        doc.paragraph("No trend: fewer than three targets with statistics, or no spread in range.")


def _method(doc, rep):
    res = rep.result
    doc.start_section("Method, set-up fragment and warnings")
    doc.subheading("Method")
    if res.targets_from != "table":
        from ..precision import outlier_rule_text

        doc.paragraph("Outliers: " + outlier_rule_text(res.options) + ".", bullet=True)
    doc.paragraph("STD is the sample standard deviation (n − 1) of a target's samples without its outliers; the "
                  "means are over the targets, as in the seed (mean STD_R 0.187 m, mean STD_A 0.00067° for its "
                  "nine targets).", bullet=True)
    if res.targets_from == "cluster":
        doc.paragraph("Targets were found as clusters in (range, scan angle): cells of one noise sigma, connected "
                      "dense cells form a target; samples outside join the target of their neighbours in time.",
                      bullet=True)
    doc.gap()
    doc.subheading("Set-up fragment")
    frag = rep.outputs.get("fragment") or "precision_setup.json"
    doc.paragraph(f"{frag} carries the means into the calibration's a priori sigmas. Use it as a set-up "
                  f"(python3 -m plugin.cli calibrate --config {frag} --strips ... --trajectory ...) or merge its "
                  "sigmas into an existing set-up (precision --setup FILE writes the merged set-up"
                  + (f", here {rep.outputs['setup']}" if rep.outputs.get("setup") else "")
                  + "; the dock's 'Use in calibration' button fills them in).")
    doc.paragraph(json.dumps(res.fragment), family=MONO, size=SIZE_SMALL)
    doc.gap()
    doc.subheading("Warnings")
    for w in res.warnings or ["None."]:
        doc.paragraph(str(w), bullet=bool(res.warnings))
    if res.notes:
        doc.gap()
        doc.subheading("Notes")
        for n in res.notes:
            doc.paragraph(str(n), bullet=True, size=SIZE_SMALL)


def write_precision_report(path, report, progress=None):
    """Write the precision PDF of ``report`` (a PrecisionReport) to ``path``; returns the page count."""
    if not report.created:
        report = replace(report, created=datetime.datetime.now().replace(microsecond=0).isoformat(sep=" "))
    doc = _Doc()
    for section in (_summary, _tables, lambda d, r: _figure(d, r, "range"), lambda d, r: _figure(d, r, "angle"),
                    _trends, _method):
        section(doc, report)
    return render_pages(os.fspath(path), doc, report, progress)
