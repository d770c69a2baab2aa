"""The report's section on the estimated trajectory corrections (per strip over time, with
their sigmas) and the stochastic model (variance components, datum, range bias)."""

import numpy as np

from .layout import CONTENT_W, MARGIN_L, SIZE_SMALL, _axes, _Col, _esc, _label, _plain_ticks

#: east/roll, north/pitch, up/heading
COLOURS = ("#1f77b4", "#d62728", "#2ca02c")
PANEL_H = 2.05


def _panel(ax, t, values, sigmas, names, unit, scale):
    for k, (name, colour) in enumerate(zip(names, COLOURS)):
        v, s = values[:, k] * scale, sigmas[:, k] * scale
        if not np.any(v) and not np.any(s):
            continue                      # a component not estimated
        if t.size == 1:                   # one constant correction: side by side
            ax.errorbar([k - 1.0], v, yerr=s, fmt="o", color=colour, ms=3, lw=1.0, capsize=2, label=name)
            ax.set_xlim(-2.5, 2.5)
            ax.set_xticks([])
            continue
        ax.fill_between(t, v - s, v + s, color=colour, alpha=0.18, lw=0)
        ax.plot(t, v, color=colour, lw=1.0, label=name)
    ax.axhline(0.0, color="0.4", lw=0.5)
    ax.legend(fontsize=SIZE_SMALL, loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=3, frameon=False,
              handlelength=1.2, borderaxespad=0.1)
    if t.size > 1:
        _plain_ticks(ax)
    _label(ax, "time after the strip's first knot (s)" if t.size > 1 else "constant over the strip", unit)


def _strip_block(series):
    def draw(fig, y):
        w = (CONTENT_W - 1.25) / 2
        bottom = y - PANEL_H + 0.5
        a1 = _axes(fig, MARGIN_L + 0.55, bottom, w, PANEL_H - 0.8)
        _panel(a1, series.time_s, series.position_m, series.position_sigma_m, ("east", "north", "up"), "cm", 100.0)
        a1.set_title(_esc(f"{series.strip}: position"), fontsize=SIZE_SMALL + 1, loc="left", pad=14)
        a2 = _axes(fig, MARGIN_L + 0.55 + w + 0.7, bottom, w, PANEL_H - 0.8)
        _panel(a2, series.time_s, series.attitude_deg, series.attitude_sigma_deg, ("roll", "pitch", "heading"),
               "0.001 deg", 1000.0)
        a2.set_title(_esc(f"{series.strip}: attitude"), fontsize=SIZE_SMALL + 1, loc="left", pad=14)
    return draw


def trajectory_section(doc, ctx):
    """The section: the trajectory corrections, the stochastic model and the control planes'
    check (nothing when there is none of them)."""
    if not ctx.trajectory_corrections and not ctx.variance_components and not ctx.control_checks:
        return
    doc.start_section("Trajectory corrections and the stochastic model")
    doc.paragraph("The recorded trajectory (GNSS/INS) is not wrong by a constant per strip: its errors wander. "
                  "The adjustment estimated, per strip, corrections of the position (east, north, up in the "
                  "block's local frame) and of the attitude (roll, pitch, heading) as functions of time, "
                  "linear between the knots, held to the trajectory's own accuracy by a prior. Shaded: +-1 sigma.")
    for note in ctx.stochastic_notes:
        doc.paragraph(note, bullet=True)
    if ctx.control_checks:
        points = any(c.tilt_deg is None for c in ctx.control_checks)
        doc.subheading("Control planes and points" if points else "Control planes")
        doc.paragraph("How far the strips' plane lies from each weighted control plane after the adjustment, at the "
                      "centroid of its surveyed points (of the strips' points on it where it was given as a plane; "
                      "positive: the strips lie above it), and how far it is tilted from it, each also in the "
                      "control's own sigmas. A control plane several sigmas off disagrees with the strips and the "
                      "other control: check its survey (point ids, ellipsoidal heights, the strips' CRS)."
                      + (" A control point (one surveyed point on flat ground) holds the strips' surface around it "
                         "at its height (in brackets: the radius of the strips' points it held); the tilt of that "
                         "surface was not surveyed (-)." if points else ""))
        doc.table([_Col("control" if points else "control plane", 0.2), _Col("slope (deg)", 0.12, "right"),
                   _Col("points", 0.11, "right"),
                   _Col("strips", 0.09, "right"), _Col("offset (cm)", 0.13, "right"), _Col("offset / σ", 0.11, "right"),
                   _Col("tilt (deg)", 0.13, "right"), _Col("tilt / σ", 0.11, "right")],
                  [[c.name if c.radius_m is None else f"{c.name} ({c.radius_m:.1f} m)", f"{c.slope_deg:.1f}",
                    f"{c.n_points:,}", str(c.n_strips), f"{100 * c.offset_m:+.1f}",
                    f"{c.offset_sigmas:+.1f}", "-" if c.tilt_deg is None else f"{c.tilt_deg:.4f}",
                    "-" if c.tilt_sigmas is None else f"{c.tilt_sigmas:.1f}"]
                   for c in ctx.control_checks])
    if ctx.variance_components:
        doc.subheading("Variance components")
        doc.paragraph("Each observation group's a priori sigmas are scaled by the factor the data give (variance "
                      "component estimation), so that sigma0 and every sigma in this report are the data's. The "
                      "test compares a group's factor with the others' (F-test). The offsets of the strips on the "
                      "planes are how far one strip's points on a plane sit off it beyond their noise (surfaces "
                      "not quite planar, trajectory jitter between the knots): one random offset per plane and "
                      "strip, its sigma (sigmas.plane_strip_m times the factor) estimated too; without them the "
                      "many points of each plane would make every sigma optimistic.")
        cols = [_Col("group", 0.42), _Col("n", 0.12, "right"), _Col("redundancy", 0.16, "right"),
                _Col("sigma factor", 0.15, "right"), _Col("p (vs the others)", 0.15, "right")]
        rows = [[r.name, f"{r.n:,}", f"{r.redundancy:,.0f}",
                 f"{r.sigma_factor:.3f}" if r.estimated else "1 (kept)",
                 "" if r.p_value is None else f"{r.p_value:.2g}"] for r in ctx.variance_components]
        doc.table(cols, rows)
    if ctx.trajectory_corrections:
        doc.subheading("Estimated corrections per strip")
        for series in ctx.trajectory_corrections:
            doc.place(PANEL_H, _strip_block(series))
