"""Fill the report's context from a calibration run and write the PDF (core/report.py)."""

import os
from dataclasses import dataclass
from datetime import datetime, timezone

import numpy as np

from ..core.adjustment.problem import CARRIES_OFFSET
from ..core.options import OPTIONS, get
from ..core.report.context import (
    Blunder,
    ControlCheck,
    CrossSection,
    FlightLine,
    GlobalTest,
    InputFile,
    ParameterRow,
    PlaneFootprint,
    QcPair,
    ReportContext,
    SectionProfile,
    TrajectorySeries,
    VarianceRow,
    library_versions,
)
from ..core.report.pages import write_report

UNITS = {"_deg": "deg", "_m": "m"}


def _unit(key):
    for suffix, unit in UNITS.items():
        if key.endswith(suffix):
            return key[: -len(suffix)], unit
    return key, "" if key != "range_scale" else "ppm"


def _fixed_reason(name, reason, estimate):
    """A parameter held fixed because the set-up left it at its default is not "fixed by the user"."""
    from ..core.config import DEFAULT_ESTIMATE

    if reason.startswith("fixed by the user") and estimate is not None and \
            estimate.get(name) == DEFAULT_ESTIMATE.get(name) == "fixed":
        return "fixed by default" + reason[len("fixed by the user"):]
    return reason


def parameter_rows(params, estimate=None):
    """The report's parameter rows; ``estimate``: the set-up's parameter modes (to tell a
    default from the user's choice)."""
    rows = []
    for key, p in params.items():
        name, unit = _unit(key)
        if name == "boresight_roll_effective":          # only roll - scan-angle offset is determined
            name = "effective bore-sight roll (roll - scan-angle offset)"
        elif (p.get("meaning") or "").startswith(CARRIES_OFFSET):     # a tilted scanner's heading
            name += " (with part of the scan-angle offset)"
        f = 1e6 if key == "range_scale" else 1.0
        rows.append(ParameterRow(
            name=name.replace("_", " "), unit=unit, apriori=p["apriori"] * f, estimate=p["value"] * f,
            sigma=None if p["sigma"] is None else p["sigma"] * f, t_statistic=p.get("t"),
            significant=p.get("significant"), fixed=bool(p.get("fixed")),
            reason=_fixed_reason(name, p.get("reason") or "", estimate)))
    return rows


def _headings(points):
    out = []
    for p in points:
        o = p.sample
        h = o.heading[o.valid]
        out.append(float(np.degrees(np.arctan2(np.nanmean(np.sin(h)), np.nanmean(np.cos(h)))) % 360) if h.size else None)
    return out


@dataclass
class SectionChoice:
    """The report's cross-section before the corrected points are read: plane ``plane`` seen by
    strips ``pair``, the section's centre and downhill direction (frame L) and the rows of each
    strip's reconstructed points inside it (``rows[k]``, ascending)."""

    plane: object
    pair: tuple
    centre: np.ndarray
    along: np.ndarray
    rows: dict
    headings: list
    half_length: float
    half_width: float


def section_choice(cal, half_length=20.0, half_width=1.5):
    """A profile across a sloped roof seen by two strips of the most different directions
    (a :class:`SectionChoice`), or None."""
    points, planes = cal["points"], cal["planes"]
    heads = _headings(points)
    best = None
    for p in planes:
        n = np.asarray(p.normal, float)
        slope = np.degrees(np.arccos(np.clip(n[2], -1, 1)))
        strips = sorted(p.members)
        if slope < 12 or len(strips) < 2:
            continue
        for a in range(len(strips)):
            for b in range(a + 1, len(strips)):
                i, j = strips[a], strips[b]
                if heads[i] is None or heads[j] is None:
                    continue
                dh = abs((heads[i] - heads[j] + 180) % 360 - 180)
                score = (dh > 45, dh, min(p.members[i].size, p.members[j].size))
                if best is None or score > best[0]:
                    best = (score, p, i, j)
    if best is None:
        return None
    _, p, i, j = best
    n = np.asarray(p.normal, float)
    centre = np.nanmean(points[i].xyz[p.members[i]].astype(float), axis=0)
    a = n[:2] / max(np.hypot(*n[:2]), 1e-12)          # downhill azimuth: across the ridge
    perp = np.array([-a[1], a[0]])
    rows = {}
    for k in (i, j):
        xyz = points[k].xyz
        sel = np.flatnonzero(np.isfinite(xyz[:, 0]))
        rel = xyz[sel, :2].astype(float) - centre[:2]
        rows[k] = sel[(np.abs(rel @ a) < half_length) & (np.abs(rel @ perp) < half_width)]
    return SectionChoice(plane=p, pair=(i, j), centre=centre, along=a, rows=rows, headings=heads,
                         half_length=half_length, half_width=half_width)


def cross_section(cal, inputs, choice, corrected):
    """The report's CrossSection of ``choice`` (:func:`section_choice`, None: no section) from
    the reconstructed points and the corrected ones (a stages.CorrectedPoints holding its rows)."""
    if choice is None:
        return None
    frame, points = cal["frame"], cal["points"]
    p, centre, a = choice.plane, choice.centre, choice.along
    n = np.asarray(p.normal, float)
    profiles = []
    for k in choice.pair:
        m = choice.rows[k]
        before = points[k].xyz[m].astype(float)
        s_after = corrected.at(k, m)[1]
        after = frame.from_ecef(inputs.crs.to_ecef(s_after.x, s_after.y, s_after.z))
        along_b = (before[:, :2] - centre[:2]) @ a
        along_a = (after[:, :2] - centre[:2]) @ a
        profiles.append(SectionProfile(
            strip=inputs.strips[k].name,
            before=np.column_stack([along_b, before[:, 2] + frame.h0]),
            after=np.column_stack([along_a, after[:, 2] + frame.h0]),
            heading_deg=choice.headings[k]))
    e, nn, _ = inputs.crs.from_ecef(frame.to_ecef(centre[None]))
    desc = (f"plane {p.plane_id} (slope {np.degrees(np.arccos(n[2])):.0f} deg) at E {e[0]:.0f} N {nn[0]:.0f}: "
            f"{2 * choice.half_length:.0f} m section along the slope, {2 * choice.half_width:.0f} m wide; "
            "heights in frame L + h0")
    return CrossSection(description=desc, profiles=profiles)


def plane_footprints(cal, inputs):
    frame = cal["frame"]
    flagged = {t["plane_id"] for t in cal["result"].plane_tests if t.get("flagged")}
    out = []
    for p in cal["planes"]:
        fp = np.asarray(p.footprint, float)
        if fp.ndim != 2 or fp.shape[0] < 3:
            continue
        loc = np.column_stack([fp[:, 0], fp[:, 1], np.zeros(fp.shape[0])])
        loc[:, 2] = -(p.normal[0] * loc[:, 0] + p.normal[1] * loc[:, 1] + p.d) / max(p.normal[2], 1e-6)
        e, n, _ = inputs.crs.from_ecef(frame.to_ecef(loc))
        out.append(PlaneFootprint(plane_id=p.plane_id, polygon=np.column_stack([e, n]), slope_deg=p.slope_deg,
                                     sigma0_m=p.sigma0, n_points=p.n_points, source=p.source,
                                     flagged=p.plane_id in flagged))
    return out


def control_checks(cal):
    """The weighted control planes' check after the adjustment (ControlCheck rows), by the
    control's own name."""
    known = {p.plane_id: p for p in cal["planes"] if p.control}
    out = []
    for t in cal["result"].plane_tests:
        c = t.get("control")
        if c:
            p = known.get(t["plane_id"])
            radius = p.control.get("radius_m") if p is not None and p.control.get("point") else None
            out.append(ControlCheck(name=str(p.name if p is not None else t["plane_id"]), slope_deg=t["slope_deg"],
                                    n_points=t["n_used"], n_strips=t["n_strips"], offset_m=c["offset_m"],
                                    offset_sigmas=c["offset_sigmas"], tilt_deg=c["tilt_deg"],
                                    tilt_sigmas=c["tilt_sigmas"], radius_m=radius))
    return out


def flight_lines(cal, inputs):
    out = []
    for s, p in zip(inputs.strips, cal["points"]):
        o = p.sample
        m = np.flatnonzero(o.valid)
        if m.size < 2:
            continue
        m = m[np.argsort(o.time[m])][:: max(1, m.size // 300)]
        e, n = inputs.crs.from_geodetic(o.lat[m], o.lon[m])
        out.append(FlightLine(name=s.name, xy=np.column_stack([e, n])))
    return out


def blunders(cal, inputs, limit=200):
    """The report's list of rejected observations: the ``limit`` largest |w| (all are in
    calibration.json; the report states the total, ``n_rejected``)."""
    res = cal["result"]
    rows = []
    points = sorted(res.rejected_points(), key=lambda r: -abs(r["w"]) if r["w"] is not None else 0.0)
    for r in points[:limit]:
        k = int(r["strip"])
        rows.append(Blunder(strip=inputs.strips[k].name, point=int(r["point_id"] % 10 ** 10),
                               plane_id=int(r["plane_id"]), w_statistic=r["w"] if r["w"] is not None else float("nan"),
                               residual_m=r["residual_m"]))
    return rows


def rejected_by_strip(res, inputs):
    """(strip name, rejected, observations) of every strip with observations in the adjustment."""
    n = len(inputs.strips)
    strip = np.asarray(res.point_strip, dtype=np.int64)
    seen = np.bincount(strip, minlength=n)
    out = np.bincount(strip[np.asarray(res.rejected, dtype=bool)], minlength=n)
    return [(inputs.strips[k].name, int(out[k]), int(seen[k])) for k in range(n) if seen[k]]


def settings_rows(cfg, correction=None):
    """The report's set-up table: (label, value in words) of every option the schema marks for it,
    and how the points were corrected (``correction``: calibration.json's "correction")."""
    rows = [(o.label, o.text(get(cfg, o.key))) for o in OPTIONS if o.report]
    if correction:
        ran = correction.get("kernel") or "exact chain"
        rows.append(("Point correction ran", f"{ran}{' kernel' if correction.get('kernel') else ''}"
                                             f", on {correction.get('ran_on')}"))
    return rows



def trajectory_series(res):
    """The report's TrajectorySeries of an AdjustmentResult (times from each strip's first knot)."""
    from ..core.adjustment.problem import COMPONENT_NAMES

    names = [COMPONENT_NAMES[c] for c in res.trajectory_components]
    out = []
    for name, tc in zip(res.strip_names, res.trajectory_corrections):
        zero = np.zeros_like(tc.position)
        out.append(TrajectorySeries(
            strip=name, time_s=tc.knots - tc.knots[0], position_m=tc.position,
            position_sigma_m=tc.position_sigma if tc.position_sigma is not None else zero,
            attitude_deg=np.degrees(tc.attitude),
            attitude_sigma_deg=np.degrees(tc.attitude_sigma) if tc.attitude_sigma is not None else zero,
            components=names))
    return out if names else []


def stochastic_notes(res, plane_strip_m=None):
    """Sentences on the a priori sigmas' chi-square test, the strips' offsets on the planes (a
    priori ``plane_strip_m``), the datum and the range bias."""
    chi = res.chi2
    lo, hi = chi.get("interval", [float("nan"), float("nan")])
    s0 = res.sigma0_apriori_model
    notes = []
    if s0 is not None:
        notes.append(f"The a priori sigmas: sigma0 = {s0:.3f} with every variance factor 1; chi-square test "
                     f"{chi['statistic']:.0f} in [{lo:.0f}, {hi:.0f}] at alpha {chi.get('alpha', 0.05):g}: "
                     f"{'passed' if chi['passed'] else 'failed'} (p = {chi['p_value']:.2g}). After the variance "
                     f"components sigma0 = {res.sigma0:.3f}; a warning is given only when a factor leaves "
                     "0.8-1.25 or one group disagrees with the rest.")
    from ..core.adjustment.problem import OFFSET_CLASSES
    from ..core.adjustment.vce import OFFSET_NAMES

    on = dict(zip(OFFSET_NAMES, OFFSET_CLASSES))
    offsets = [v for v in res.variance_components if v.kind == "plane offsets"]
    if offsets and plane_strip_m:
        said = "; ".join(f"{on[v.name]} +-{1000 * plane_strip_m * v.sigma_factor * res.sigma0:.1f} mm"
                         + ("" if v.estimated else " (not estimated)") for v in offsets)
        notes.append(f"A strip's points on a plane sit off it, beyond their noise, by: {said} (a priori "
                     f"+-{1000 * plane_strip_m:.1f} mm, sigmas.plane_strip_m).")
    if res.datum is not None:
        notes.append(res.datum.summary)
    for note in (res.range_bias_note, res.boresight_note):
        if note:
            notes.append(note[0].upper() + note[1:] + ".")
    return notes


def build_context(cfg, inputs, cal, outputs, section=None):
    from ..core.io.las import crs_name

    doc = cal["json"]
    res = cal["result"]
    before, after = cal["residuals"]
    chi = res.chi2
    lo, hi = chi.get("interval", [float("nan"), float("nan")])
    files = []
    strip_counts = {s.path: 0 for s in inputs.strips}
    for s in inputs.strips:
        strip_counts[s.path] += int(s.extra.get("points_read", s.n))
    for f in inputs.files:
        role = "strip" if f["path"] in {os.path.abspath(p) for p in strip_counts} else "trajectory"
        if f["path"] == os.path.abspath(cfg["planes"].get("regions") or "-"):
            role = "regions"
        elif f["path"] == os.path.abspath(cfg["planes"].get("control") or "-"):
            role = "control planes"
        files.append(InputFile(path=f["path"], role=role, sha256=f["sha256"],
                                  n_points=strip_counts.get(f["path"]) if role == "strip" else None,
                                  crs=crs_name(inputs.crs.wkt) if role == "strip" else ""))
    qc = [QcPair(name_a=q["pair"][0], name_b=q["pair"][1], before_tif=q["before"], after_tif=q["after"],
                    stats_before=q["stats_before"], stats_after=q["stats_after"]) for q in outputs["qc"]]
    plane_flags = [(t["plane_id"], t["flag_reason"]) for t in res.plane_tests if t.get("flagged")]
    return ReportContext(
        project=os.path.basename(os.path.normpath(cfg["out"])),
        description=f"{len(inputs.strips)} strips, trajectory {os.path.basename(cfg['trajectory'])}",
        created=datetime.now(timezone.utc).isoformat(timespec="seconds"),
        software=library_versions(),
        inputs=files,
        settings=settings_rows(cfg, doc.get("correction")),
        parameters=parameter_rows(doc["parameters"], cfg.get("estimate")),
        significance_note="two-sided t-test of (estimate - a priori) / sigma at alpha = 0.05",
        correlation=np.asarray(res.correlation), correlation_names=list(res.names),
        sigma0_apriori=1.0, sigma0_aposteriori=float(res.sigma0), dof=int(res.dof),
        global_test=GlobalTest(statistic=float(chi["statistic"]), lower=float(lo), upper=float(hi),
                                  alpha=float(chi.get("alpha", 0.05)), passed=bool(chi["passed"])),
        iterations=int(res.iterations), converged=bool(res.converged),
        n_planes=int(res.n_planes), n_points=int(res.n_points), n_strips=len(inputs.strips),
        residuals_before=before, residuals_after=after[~res.rejected],
        qc=qc, qc_cell_size_m=cfg["qc"]["cell_size_m"],
        cross_section=section,
        planes=plane_footprints(cal, inputs), flight_lines=flight_lines(cal, inputs),
        crs_name=crs_name(inputs.crs.wkt),
        blunders=blunders(cal, inputs), n_rejected=int(np.count_nonzero(res.rejected)),
        rejected_by_strip=rejected_by_strip(res, inputs), plane_flags=plane_flags,
        warnings=list(doc["warnings"]),
        trajectory_corrections=trajectory_series(res), control_checks=control_checks(cal),
        variance_components=[VarianceRow(name=v.name, n=v.n, redundancy=v.redundancy, sigma_factor=v.sigma_factor,
                                         estimated=v.estimated, p_value=v.p_value) for v in res.variance_components],
        stochastic_notes=stochastic_notes(res, cfg["sigmas"]["plane_strip_m"]) + ([f"The corrected strips take out: {doc['trajectory_applied']}."]
                                                  if doc.get("trajectory_applied") else []),
        summary_extra=[("residual RMS before / after", f"{doc['residuals_m']['before_rms']:.3f} m / "
                                                       f"{doc['residuals_m']['after_rms']:.3f} m")]
        + ([("Tie-plane geometry", doc["geometry_check"]["sufficiency"]["summary"])]
           if doc.get("geometry_check", {}).get("sufficiency") else [])
        + range_bias_rows(res),
    )


def range_bias_rows(res):
    """The title page's line when the range bias rests on the trajectory priors (see the warning)."""
    from ..core.adjustment.solve import range_bias_rests_on_priors

    s_data, s_now = res.range_bias_sigma_tie_planes, res.sigmas.get("range_bias")
    if not range_bias_rests_on_priors(s_data, s_now):
        return []
    return [("Range bias", f"rests on the trajectory priors: ±{100 * s_now:.2f} cm with them, "
                           f"±{100 * s_data:.2f} cm from the tie planes alone (see the warnings)")]


def write(path, cfg, inputs, cal, outputs, section=None, progress=None):
    """Build the report's context and write the PDF, with progress per page; ``section`` is the
    CrossSection of :func:`cross_section` (None: the page says there is none)."""
    from ..core.progress import ensure

    progress = ensure(progress)
    progress.update(0.0, "report: collecting the results")
    ctx = build_context(cfg, inputs, cal, outputs, section)
    progress.check()
    write_report(path, ctx, progress.sub(0.1, 1.0))

