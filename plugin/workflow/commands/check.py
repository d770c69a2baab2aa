"""check: preflight of strips + trajectory + sensor set-up before a calibration.

Per strip: time span and system (and how it was decided), overlap with the trajectory, CRS,
point counts inside/outside the trajectory, range and scan-angle statistics, the along-track
residual (m and deg) and the strips' footprint overlap. Exit 0 only when every strip is
consistent; otherwise one message per problem, with the time offset or the mounting that
explains the residual when one does, and exit 1.
"""

import numpy as np

from ...core.errors import TimeSystemError, TrajectoryError
from ..inputs import load_inputs, require


NAME = "check"
HELP = ("preflight: time systems, trajectory overlap, CRS, point counts, range/scan-angle statistics and "
        "the along-track residual per strip; exit 1 with a message per problem when inconsistent")

#: Footprint grid cell, strip CRS units (coarse: only whether and how much strips overlap).
OVERLAP_CELL_M = 10.0


# --- pieces of the report --------------------------------------------------------------------------
def _crs_json(crs):
    from ...core.io.las import crs_name

    facts = crs.describe()
    return {"name": crs_name(crs.wkt), "wkt": crs.wkt, "warning": crs.warning,
            "horizontal_unit": facts["horizontal_unit"], "vertical_unit": facts["vertical_unit"],
            "heights": facts["heights"], "geoid": facts["geoid"]}


def _trajectory_json(traj, path):
    dt = np.diff(traj.time)
    from ...core.io.trajectory import accuracy_summary

    return {"path": path, "source": traj.source, "n_records": traj.n, "time_range_s": list(traj.time_range()),
            "rate_hz": float(1.0 / np.median(dt)), "longest_gap_s": float(dt.max()),
            "accuracy": accuracy_summary(traj.accuracy), "warnings": list(traj.warnings)}


def _strip_header(strip):
    from ...core.io.las import crs_name

    info = strip.info
    t = strip.gps_time
    return {"name": strip.name, "path": strip.path, "point_source_id": strip.point_source_id,
            "las_version": info.version, "point_format": int(info.point_format), "n_points": strip.n,
            "crs": crs_name(strip.crs_wkt),
            "gps_time_range_file": [float(t.min()), float(t.max())] if strip.n else None,
            "adjusted_standard_bit": bool(info.adjusted_standard_time)}


def _time_overlap(t, traj_range):
    lo, hi = float(np.min(t)), float(np.max(t))
    ov = max(0.0, min(hi, traj_range[1]) - max(lo, traj_range[0]))
    return {"strip_range_s": [lo, hi], "trajectory_range_s": list(traj_range), "overlap_s": ov,
            "overlap_fraction": ov / (hi - lo) if hi > lo else float(lo >= traj_range[0] and hi <= traj_range[1])}


def footprint_overlap(strips, cell_m=OVERLAP_CELL_M, max_points=200_000, unit_m=1.0):
    """Strip-to-strip footprint overlap: bounding boxes, and the area of the coarse grid cells
    (:func:`..core.qc.overlap_pairs`, on at most ``max_points`` points per strip) that both
    strips' points occupy, also as a fraction of the smaller strip's bounding box. ``cell_m``
    and the areas in metres (``unit_m`` metres per CRS unit)."""
    from ...core.qc import overlap_pairs

    xy = [np.column_stack([s.x[::max(1, s.n // max_points)], s.y[::max(1, s.n // max_points)]]) for s in strips]
    boxes = [s.bounds() for s in strips]
    pairs = []
    cell = cell_m / unit_m
    u2 = unit_m * unit_m
    for p in overlap_pairs(xy, [s.name for s in strips], cell_size=cell, min_overlap_m2=cell * cell):
        bi, bj = boxes[p.i], boxes[p.j]
        w = max(0.0, min(bi[2], bj[2]) - max(bi[0], bj[0]))
        h = max(0.0, min(bi[3], bj[3]) - max(bi[1], bj[1]))
        smaller = min((b[2] - b[0]) * (b[3] - b[1]) for b in (bi, bj))
        pairs.append({"strips": [p.name_a, p.name_b], "bbox_overlap_m2": w * h * u2, "grid_overlap_m2": p.area_m2 * u2,
                      "grid_overlap_fraction": min(1.0, p.area_m2 / smaller) if smaller > 0 else 0.0})
    return {"cell_m": float(cell_m), "pairs": pairs}


def _explain(obs, traj, sensor, c, time_offset_s=0.0):
    """Time-offset and mounting diagnoses of an inconsistent strip, and the verdict text."""
    from ...core import reconstruction as rec

    out = {}
    if c["n_valid"] == 0:
        return out
    m = out["mounting"] = rec.suggest_mounting(obs, sensor, max_along_deg=c["max_along_deg"],
                                               max_scan_field_deg=c["max_scan_field_deg"])
    t = None
    if c["angle_rms_deg"] >= c["max_along_deg"]:
        t = out["time_offset"] = rec.time_offset_estimate(obs, traj, sensor, max_along_deg=c["max_along_deg"])
        t["total_time_offset_s"] = round(float(time_offset_s + t["time_offset_s"]), 6) + 0.0
    if t and t["explains"] and (not m["explains"] or t["angle_rms_after_deg"] <= m["angle_rms_after_deg"]):
        dt, total = t["time_offset_s"], t["total_time_offset_s"]
        hint = ""
        if abs(dt - round(dt)) < 0.01 and round(dt) != 0:
            hint = (" - a whole number of seconds: leap seconds (GPS-UTC is 18 s since 2017), or a trajectory "
                    "or strip time-stamped in another time scale")
        out["diagnosis"] = "time_offset"
        out["message"] = (f"the points and the trajectory are offset in time: the along-track residual is the "
                          f"aircraft speed ({t['forward_speed_mps']:.1f} m/s) times a time offset of {dt:+.4f} s "
                          f"(the LAS times run {abs(dt):.4f} s {'behind' if dt > 0 else 'ahead of'} the trajectory's){hint}; fix the time "
                          f"stamps or rerun with --time-offset {total:.4f} (residual after: "
                          f"{t['angle_rms_after_deg']:.2g} deg)")
    elif m["explains"]:
        r, p, h = m["mounting_deg"]
        kind = " (a right-angle mounting error)" if m["right_angle_candidate"] else ""
        what = []
        if m["angle_rms_before_deg"] >= c["max_along_deg"]:
            what.append(f"the along-track residual {m['angle_rms_before_deg']:.3g} -> "
                        f"{m['angle_rms_after_deg']:.2g} deg RMS")
        if m["scan_field_rms_before_deg"] is not None:
            what.append(f"the scan angle's difference from the LAS scan-angle field "
                        f"{m['scan_field_rms_before_deg']:.3g} -> {m['scan_field_rms_after_deg']:.2g} deg RMS")
        out["diagnosis"] = "mounting"
        out["message"] = (f"the scanner mounting looks wrong{kind}: suggested mounting roll pitch heading "
                          f"{r:.3f} {p:.3f} {h:.3f} deg brings {' and '.join(what)}; rerun with "
                          f"--mounting {r:.3f} {p:.3f} {h:.3f} ({m['roll_note']})")
        if m["angle_rms_before_deg"] < c["max_along_deg"]:
            out["message"] += (". The points' geometry does not show it (a mounting turned about the scanner's x "
                               "axis, or by 180 deg in heading, only relabels the scan angles), but every scan angle "
                               "and the scan-angle offset would be taken with the wrong value or sign; keep your "
                               "mounting only if the file's scan-angle field follows another convention")
    else:
        parts = [f"a mounting ({' '.join(f'{a:.3f}' for a in m['mounting_deg'])} deg leaves "
                 f"{m['angle_rms_after_deg']:.3g} deg)"]
        if t:
            parts.insert(0, f"a time offset ({t['time_offset_s']:+.4f} s leaves {t['angle_rms_after_deg']:.3g} deg)")
        out["diagnosis"] = "unexplained"
        out["message"] = ("neither " + " nor ".join(parts) + " explains it: check the lever arm, that the "
                          "trajectory is the one of this flight (post-processed, same IMU reference point) and "
                          "the time system")
    return out


# --- command ---------------------------------------------------------------------------------------
def run(cfg, progress):
    from ...core import reconstruction as rec

    require(cfg, "strips", "trajectory")
    progress.update(0.0, "reading strips and trajectory")
    inputs = load_inputs(cfg, progress.sub(0.0, 0.3))
    traj = inputs.trajectory
    tj = _trajectory_json(traj, cfg["trajectory"])
    problems, warnings = [], list(inputs.warnings) + tj["warnings"]
    strips_out = []
    n = len(inputs.strips)
    for k, strip in enumerate(inputs.strips):
        progress.check()
        sub = progress.sub(0.3 + 0.7 * k / n, 0.3 + 0.7 * (k + 1) / n)
        entry = _strip_header(strip)
        strips_out.append(entry)
        try:
            obs = rec.reconstruct(strip, traj, inputs.sensor, inputs.crs, time_system=cfg["time_system"],
                                  gps_week=cfg["gps_week"], time_offset_s=cfg["time_offset_s"],
                                  max_gap_s=cfg["max_gap_s"], progress=sub.sub(0.0, 0.6), strip_id=k)
        except (TimeSystemError, TrajectoryError) as exc:
            entry["error"] = str(exc)
            entry["consistent"] = False
            problems.append(f"{strip.name}: {exc}")
            continue
        entry["time_system"] = dict(obs.time_info)
        warnings += obs.time_info.get("notes", [])
        entry["time_overlap"] = _time_overlap(obs.time, tj["time_range_s"])
        entry["n_inside"] = obs.n_valid
        entry["n_outside"] = obs.n_outside
        c = rec.consistency(obs)
        entry["consistency"] = c
        entry["consistent"] = bool(c["consistent"])
        if obs.n_outside:
            warnings.append(f"{strip.name}: {obs.n_outside:,} of {obs.n:,} points lie outside the trajectory "
                            f"(beyond its ends or in gaps longer than {cfg['max_gap_s']:g} s); they cannot be "
                            "calibrated")
        if not c["consistent"]:
            sub.update(0.6, f"{strip.name}: explaining the residual")
            diag = _explain(obs, traj, inputs.sensor, c, cfg["time_offset_s"])
            entry["diagnosis"] = diag
            text = "; ".join(c["problems"])
            if diag.get("message"):
                text += ": " + diag["message"]
            problems.append(f"{strip.name}: {text}")
        sub.update(1.0, f"checked {strip.name}")
    overlap = footprint_overlap(inputs.strips, unit_m=inputs.crs.unit_m)
    if n < 2:
        warnings.append("a single strip: calibration needs at least two overlapping strips")
    else:
        for s in inputs.strips:
            if not any(s.name in p["strips"] for p in overlap["pairs"]):
                warnings.append(f"{s.name} overlaps no other strip: it cannot share tie planes")
    suggested = _common_suggestion(strips_out)
    progress.update(1.0, "check done")
    return {"command": NAME, "exit_code": 1 if problems else 0, "consistent": not problems,
            "crs": _crs_json(inputs.crs), "trajectory": tj,
            "sensor": {"lever_arm_m": list(cfg["lever_arm"]), "mounting_deg": list(cfg["mounting_deg"]),
                       "boresight_deg": list(cfg["boresight_deg"])},
            "time_offset_s": cfg["time_offset_s"], "strips": strips_out, "footprint_overlap": overlap,
            "suggested": suggested, "problems": problems, "warnings": warnings}


def _common_suggestion(strips_out):
    """The time offset or mounting most strips agree on (median over the diagnosed strips)."""
    out = {}
    for kind, key in (("time_offset", "total_time_offset_s"), ("mounting", "mounting_deg")):
        vals = [s["diagnosis"][kind][key] for s in strips_out
                if s.get("diagnosis", {}).get("diagnosis") == kind]
        if vals:
            med = np.median(np.asarray(vals, float), axis=0)
            out[key] = med.tolist() if np.ndim(med) else float(med)
    return out


# --- printed table -----------------------------------------------------------------------------------
def _accuracy_line(a):
    pm, am = a["position_m_median"], a["attitude_deg_median"]
    return (f"trajectory accuracy: {a['source']} ({a['records']:,} records): median sigma north/east/down "
            f"{pm[0]:.3f}/{pm[1]:.3f}/{pm[2]:.3f} m, roll/pitch/heading {am[0]:.4f}/{am[1]:.4f}/{am[2]:.4f} deg "
            f"(largest {max(a['position_m_max']):.3f} m, {max(a['attitude_deg_max']):.4f} deg)")


def _fmt_range(r, fmt):
    return "-" if r is None or r[0] is None else f"{r[0]:{fmt}}..{r[1]:{fmt}}"


def summary(result):
    t = result["trajectory"]
    crs = result["crs"]
    lines = [f"trajectory: {t['path']} ({t['n_records']:,} records, {_fmt_range(t['time_range_s'], '.3f')} s of week, "
             f"{t['rate_hz'] or 0:.0f} Hz, longest gap {t['longest_gap_s'] or 0:.3f} s)",
             *([_accuracy_line(t["accuracy"])] if t.get("accuracy") else []),
             f"CRS: {crs['name']} (x, y in {crs.get('horizontal_unit', 'metre')}, heights in "
             f"{crs.get('vertical_unit', 'metre')}, {crs.get('heights', 'ellipsoidal')})",
             f"sensor: lever arm {result['sensor']['lever_arm_m']} m, mounting {result['sensor']['mounting_deg']} deg, "
             f"bore-sight {result['sensor']['boresight_deg']} deg, time offset {result['time_offset_s']:g} s", ""]
    head = (f"{'strip':<16} {'points':>10} {'outside':>9} {'time (s of week)':>23} {'overlap':>8} "
            f"{'range m':>13} {'scan deg':>13} {'along RMS m':>11} {'deg':>9}  verdict")
    lines += [head, "-" * len(head)]
    for s in result["strips"]:
        if "error" in s:
            lines.append(f"{s['name']:<16} {s['n_points']:>10,} {'-':>9} "
                         f"{_fmt_range(s['gps_time_range_file'], '.2f') + ' (file)':>23} {'none':>8} "
                         f"{'-':>13} {'-':>13} {'-':>11} {'-':>9}  ERROR")
            continue
        c = s["consistency"]
        rng = c["range_m"]
        sc = c["scan_angle_deg"]
        lines.append(
            f"{s['name']:<16} {s['n_points']:>10,} {s['n_outside']:>9,} "
            f"{_fmt_range(s['time_overlap']['strip_range_s'], '.2f'):>23} "
            f"{100 * s['time_overlap']['overlap_fraction']:>7.1f}% "
            f"{_fmt_range((rng['min'], rng['max']), '.0f'):>13} {_fmt_range((sc['min'], sc['max']), '.1f'):>13} "
            f"{c['along_rms_m']:>11.4f} {c['angle_rms_deg']:>9.5f}  {'ok' if s['consistent'] else 'INCONSISTENT'}")
    lines.append("")
    for s in result["strips"]:
        ts = s.get("time_system")
        if ts:
            week = f", GPS week {ts['gps_week']}" if ts.get("gps_week") is not None else ""
            lines.append(f"time system of {s['name']}: {ts['system']}{week} ({ts['reason']})")
    ov = result["footprint_overlap"]
    if ov["pairs"]:
        lines.append(f"footprint overlap (grid {ov['cell_m']:g} m; share of the smaller strip): " + ", ".join(
            f"{a}/{b} {p['grid_overlap_m2']:,.0f} m2 ({100 * p['grid_overlap_fraction']:.0f}%)"
            for p in ov["pairs"] for a, b in [p["strips"]]))
    else:
        lines.append("footprint overlap: none")
    for w in result["warnings"]:
        lines.append(f"warning: {w}")
    for p in result["problems"]:
        lines.append(f"PROBLEM: {p}")
    sug = result.get("suggested", {})
    if "mounting_deg" in sug:
        r, p, h = sug["mounting_deg"]
        lines.append(f"suggested mounting: --mounting {r:.3f} {p:.3f} {h:.3f}")
    if "total_time_offset_s" in sug:
        lines.append(f"suggested time offset: --time-offset {sug['total_time_offset_s']:.4f}")
    n = len(result["problems"])
    lines.append("data consistent: ready to calibrate" if not n else
                 f"NOT consistent: {n} problem{'s' if n > 1 else ''} (exit 1)")
    return "\n".join(lines)
