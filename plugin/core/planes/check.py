"""The geometry check: can these planes determine the calibration parameters?"""

import numpy as np

SLOPE_CLASSES_DEG = (("flat", 0.0, 5.0), ("gentle", 5.0, 15.0), ("moderate", 15.0, 30.0),
                     ("steep", 30.0, 60.0), ("near-vertical", 60.0, 90.01))
FLAT_SLOPE_DEG = 5.0
FLAT_ONLY_WARNING = "flat ground only: pitch and heading bore-sight angles cannot be determined"
#: tie planes per free calibration parameter below which a result is not to be trusted: with
#: fewer, one wrong plane (a mismatch, a curved face) pulls the solution and the tests cannot
#: single it out
PLANES_PER_PARAMETER = 5
#: the fewest tie planes that calibrate works with at all
MIN_TIE_PLANES = 4
#: tie planes each strip must share with the others so that its trajectory offsets are determined
MIN_PLANES_PER_STRIP = 3
#: sloped planes per free bore-sight pitch or heading, and the aspect sectors they must face
MIN_SLOPED_PER_ANGLE = 3
MIN_SLOPED_SECTORS = 3
SLOPED_PARAMETERS = ("boresight_pitch", "boresight_heading", "lever_x", "lever_y")


# --- geometry check ---------------------------------------------------------------------------
def geometry_check(planes, n_strips, strip_names=None):
    """Data-level check of a plane set: slope/aspect distributions (all and per strip), strip
    pairs sharing planes, slope classes, the observability of horizontal shifts, warnings
    and a verdict. JSON-able (degrees at this boundary)."""
    names = list(strip_names) if strip_names else [f"strip {k}" for k in range(n_strips)]
    slopes = np.array([p.slope_deg for p in planes]) if planes else np.empty(0)
    aspects = np.array([p.aspect_deg for p in planes]) if planes else np.empty(0)
    npts = np.array([p.n_points for p in planes]) if planes else np.empty(0)
    sectors = ("N", "NE", "E", "SE", "S", "SW", "W", "NW")

    def sector_counts(sel):
        sel = sel & (slopes >= FLAT_SLOPE_DEG)
        idx = (np.floor(((aspects[sel] + 22.5) % 360.0) / 45.0)).astype(int)
        c = np.bincount(idx, minlength=8)
        return {s: int(v) for s, v in zip(sectors, c)}

    def slope_counts(sel):
        return {name: int(((slopes >= lo) & (slopes < hi) & sel).sum()) for name, lo, hi in SLOPE_CLASSES_DEG}

    everything = np.ones(len(planes), bool)
    per_strip = []
    for k in range(n_strips):
        sel = np.array([k in p.members for p in planes], bool) if planes else np.zeros(0, bool)
        per_strip.append({"strip": names[k], "n_planes": int(sel.sum()),
                          "n_points": int(sum(len(p.members[k]) for p in planes if k in p.members)),
                          "slope_classes": slope_counts(sel), "aspect_sectors": sector_counts(sel)})
    pairs = []
    for a in range(n_strips):
        for b in range(a + 1, n_strips):
            shared = [p for p in planes if a in p.members and b in p.members]
            if shared:
                pairs.append({"strips": [names[a], names[b]], "n_planes": len(shared),
                              "n_points": int(sum(len(p.members[a]) + len(p.members[b]) for p in shared)),
                              "n_sloped": int(sum(p.slope_deg >= FLAT_SLOPE_DEG for p in shared))})
    # horizontal shifts are seen through the horizontal parts of the normals: M = sum w n_h n_h^T
    m = np.zeros((2, 2))
    for p, w in zip(planes, npts):
        nh = np.asarray(p.normal[:2], float)
        m += np.sqrt(w) * np.outer(nh, nh)
    ev, evec = np.linalg.eigh(m)
    weak_az = float(np.degrees(np.arctan2(evec[0, 0], evec[1, 0])) % 180.0)
    ratio = float(ev[0] / ev[1]) if ev[1] > 0 else 0.0
    sloped = slopes >= FLAT_SLOPE_DEG
    n_sectors = int(sum(v > 0 for v in sector_counts(everything).values()))
    warnings = []
    if not planes:
        warnings.append("no tie planes: nothing can be determined; the strips may not overlap or the scene has "
                        "no planar surfaces (draw regions or relax planes.max_sigma_m)")
    elif not sloped.any():
        warnings.append(f"{FLAT_ONLY_WARNING} (all {len(planes)} planes slope less than {FLAT_SLOPE_DEG:g} deg); "
                        "only the roll and the range bias are seen: add sloped roofs or terrain facing several "
                        "directions")
    else:
        if sloped.sum() < 3 or n_sectors < 2 or ratio < 0.05:
            warnings.append(
                f"sloped planes ({int(sloped.sum())}) face {n_sectors} of 8 directions: horizontal shifts towards "
                f"azimuth {weak_az:.0f}/{weak_az + 180:.0f} deg are barely seen, so pitch and heading bore-sight "
                "angles are weakly determined; add planes sloping in other directions")
    for s in per_strip:
        if s["n_planes"] == 0 and n_strips > 1:
            warnings.append(f"{s['strip']} shares no tie plane with another strip: it adds nothing to the calibration")
    verdict = "good: sloped planes facing several directions in the overlaps" if not warnings else warnings[0]
    return {
        "n_planes": len(planes),
        "n_points": int(npts.sum()) if npts.size else 0,
        "by_source": {s: int(sum(p.source == s for p in planes)) for s in ("auto", "region", "control")},
        "slope_classes": slope_counts(everything),
        "slope_histogram_deg": {"edges": [0, 5, 10, 15, 20, 30, 45, 60, 90],
                                "counts": np.histogram(slopes, bins=[0, 5, 10, 15, 20, 30, 45, 60, 90.01])[0].tolist()},
        "aspect_sectors": sector_counts(everything),
        "n_aspect_sectors": n_sectors,
        "horizontal_observability": {"eigen_ratio": ratio, "weak_azimuth_deg": weak_az},
        "per_strip": per_strip,
        "strip_pairs": pairs,
        "flat_only": bool(planes) and not sloped.any(),
        "warnings": warnings,
        "verdict": verdict,
    }


def format_geometry_check(check):
    """The geometry check as text lines for the console."""
    lines = [f"{check['n_planes']} tie planes, {check['n_points']:,} points "
             f"({', '.join(f'{k} {v}' for k, v in check['by_source'].items() if v)})"]
    lines.append("slopes: " + ", ".join(f"{k} {v}" for k, v in check["slope_classes"].items()))
    lines.append("aspects (sloped planes): " + ", ".join(f"{k} {v}" for k, v in check["aspect_sectors"].items()))
    for s in check["per_strip"]:
        lines.append(f"  {s['strip']}: {s['n_planes']} planes, {s['n_points']:,} points")
    for pr in check["strip_pairs"]:
        lines.append(f"  {pr['strips'][0]} / {pr['strips'][1]}: {pr['n_planes']} shared planes "
                     f"({pr['n_sloped']} sloped), {pr['n_points']:,} points")
    lines.append("verdict: " + check["verdict"])
    lines += [f"warning: {w}" for w in check["warnings"][1:]]
    return "\n".join(lines)


def sufficiency(check, free, strip_offsets="full"):
    """Are the tie planes enough for the parameters asked? ``check`` is geometry_check()'s
    result, ``free`` the names of the calibration parameters to estimate (free or with a
    prior). Returns {"refuse": reason or None, "warnings": [...], "summary": one line}: refuse
    when the planes cannot determine the parameters at all, warnings (naming what is missing and
    what to do) when the result would rest on too few or too alike planes."""
    free = list(free)
    n = int(check["n_planes"])
    ties = [s for s in check["per_strip"]]
    warnings, refuse = [], None
    need = PLANES_PER_PARAMETER * max(len(free), 1)
    names = ", ".join(free) or "none"
    if n < max(MIN_TIE_PLANES, len(free) + 1):
        refuse = (f"only {n} tie plane{'s' if n != 1 else ''} for {len(free)} free parameters ({names}): "
                  f"at least {max(MIN_TIE_PLANES, len(free) + 1)} are needed to determine them and {need} "
                  f"({PLANES_PER_PARAMETER} per parameter) for a result one can trust; give the strips' whole "
                  "overlaps, draw regions around more roofs, or fix parameters (--estimate NAME=fixed)")
    elif n < need:
        warnings.append(f"weak geometry: only {n} tie planes for {len(free)} free parameters ({names}); with fewer "
                        f"than {need} ({PLANES_PER_PARAMETER} per parameter) one wrong plane can pull the result "
                        "unnoticed and the sigmas are optimistic: add planes (regions) or fix parameters")
    sloped = int(sum(v for k, v in check["slope_classes"].items() if k != "flat"))
    angles = [p for p in free if p in SLOPED_PARAMETERS]
    if angles and sloped and n >= MIN_TIE_PLANES:
        if sloped < MIN_SLOPED_PER_ANGLE * len(angles):
            warnings.append(f"weak geometry: {sloped} sloped tie planes for {', '.join(angles)} "
                            f"(at least {MIN_SLOPED_PER_ANGLE * len(angles)} wanted): these are weakly determined; "
                            "add sloped roofs or terrain facing several directions")
        elif check["n_aspect_sectors"] < MIN_SLOPED_SECTORS:
            warnings.append(f"weak geometry: the sloped tie planes face only {check['n_aspect_sectors']} of 8 "
                            f"directions (at least {MIN_SLOPED_SECTORS} wanted): {', '.join(angles)} and the "
                            "strips' horizontal offsets are hard to tell apart; add planes sloping in other directions")
    if strip_offsets != "none" and len(ties) > 1:
        few = [f"{s['strip']} ({s['n_planes']})" for s in ties if 0 < s["n_planes"] < MIN_PLANES_PER_STRIP]
        if few:
            warnings.append(f"weak geometry: {', '.join(few)} share{'s' if len(few) == 1 else ''} fewer than "
                            f"{MIN_PLANES_PER_STRIP} tie planes with the other strips: "
                            f"{'its' if len(few) == 1 else 'their'} trajectory offsets rest on too little")
    summary = ("refused: " + refuse if refuse else
               ("weak: " + warnings[0][len("weak geometry: "):]) if warnings else
               f"sufficient: {n} tie planes for {len(free)} free parameters")
    return {"refuse": refuse, "warnings": warnings, "summary": summary}
