"""Control planes (surveyed roofs): their file, and the strips' points on them."""

import json
import os

import numpy as np

from ..errors import GeometryError, InputError
from ..io import texttable
from ..progress import ensure
from .model import _PAIRS, Plane, convex_hull, fit_plane, orient, sym_eigvals
from .regions import _fit_strips, _params, points_in_polygons

# --- control planes ---------------------------------------------------------------------------
CONTROL_FORMAT = """\
Control planes: JSON or CSV.

JSON: {"frame": F, "planes": [...]} or a bare list of planes (F = "ecef"). A plane is either
  {"id": "hall", "normal": [s1, s2, s3], "d": s4, "sigma_angle_deg": 0.01, "sigma_d_m": 0.01,
   "fixed": false, "footprint": [[x, y], ...]}        (known plane, in frame F)
or {"id": "P2", "points": [[x, y, z], ...], "sigma_m": 0.01, "fixed": false}
                                                     (3+ surveyed points in the strip CRS, ellipsoidal heights)
or {"id": "G7", "point": [x, y, z], "sigma_m": 0.01, "radius_m": 3.0}
                                                     (a control point, GCP: one surveyed point on flat ground
                                                      in the strip CRS; the strips' points within radius_m
                                                      of it, on one plane, must pass through it; weighted).
  F (for the whole file or per plane, key "frame"): "ecef" (WGS84 Earth-centred), "local"
  (the block's frame L that StripCal reports) or {"lat_deg", "lon_deg", "h_m"} (the origin of
  an east-north-up frame). "footprint" (strip CRS, optional) limits the points that belong to it.
CSV or TXT (surveyed points; any file not starting with { or [): a header line naming the
  columns id,x,y,z[,sigma_m][,radius_m] in any order (also read: name/point, easting/northing,
  elevation/height, accuracy/sigma; case and a unit in brackets aside), separated by commas,
  semicolons (decimal commas then allowed), tabs or spaces; # starts a comment line. One row per
  point, grouped by id: an id of 3+ rows is a plane, an id of one row a control point.
"""

#: the strips' points within this distance (horizontally) of a control point are its surface's
#: unless the file gives its own radius_m (at 4 points a square metre about 110 points a strip);
#: where fewer than two strips (of those that reach it) have planes.min_points on it there, the
#: radius grows by half again up to CONTROL_POINT_MAX_RADIUS_M (sparse strips)
CONTROL_POINT_RADIUS_M = 3.0
CONTROL_POINT_MAX_RADIUS_M = 12.0
#: the vertices of a control point's disc (its footprint)
_DISC_VERTICES = 24
POINT = "control point"


def _ctl_err(path, pid, msg, kind="control plane"):
    return InputError(f"{os.path.basename(path)}: {kind} {pid!r}: {msg}")


def _frame_rotation(path, pid, spec, frame):
    """(R_F->e, origin_F in ECEF) for a frame spec of a control-plane file."""
    from ..geo.frames import LocalFrame

    if spec == "ecef":
        return np.eye(3), np.zeros(3)
    if spec == "local":
        return frame.r_l2e, frame.origin
    if isinstance(spec, dict) and {"lat_deg", "lon_deg"} <= set(spec):
        f = LocalFrame(np.radians(float(spec["lat_deg"])), np.radians(float(spec["lon_deg"])),
                       float(spec.get("h_m", 0.0)))
        return f.r_l2e, f.origin
    raise _ctl_err(path, pid, f"frame {spec!r} is not 'ecef', 'local' or {{'lat_deg', 'lon_deg', 'h_m'}}")


def _footprint_to_local(fp, n, d, tr, frame):
    """Strip-CRS polygon vertices -> frame L east/north on the plane (along the local vertical)."""
    fp = np.asarray(fp, dtype=float)
    p0 = frame.from_ecef(tr.to_ecef(fp[:, 0], fp[:, 1], np.zeros(len(fp))))
    p1 = frame.from_ecef(tr.to_ecef(fp[:, 0], fp[:, 1], np.full(len(fp), 100.0)))
    v = p1 - p0
    den = v @ n
    s = np.where(np.abs(den) > 1e-9, -(p0 @ n + d) / np.where(np.abs(den) > 1e-9, den, 1.0), 0.0)
    return (p0 + s[:, None] * v)[:, :2]


def read_control_planes(path, frame, crs_wkt, fixed=None):
    """Known planes from a JSON/CSV file (format: CONTROL_FORMAT) in frame L, source "control",
    without points (attach them with :func:`plugin.core.regions.attach_control`).
    ``fixed`` overrides every plane's "fixed" flag when not None."""
    from ..geo.crs import CrsTransformer

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such control-plane file")
    entries, frame_spec = _read_control_entries(path)
    tr = CrsTransformer(crs_wkt)
    r_e2l = frame.rot_from_ecef()
    out = []
    for i, e in enumerate(entries):
        if not isinstance(e, dict):
            raise InputError(f"{os.path.basename(path)}: entry {i + 1} is not an object")
        pid = e.get("id", i + 1)
        is_fixed = bool(e.get("fixed", False)) if fixed is None else bool(fixed)
        single = e.get("point") if "point" in e else (e["points"][0] if isinstance(e.get("points"), list)
                                                      and len(e["points"]) == 1 else None)
        if single is not None or "point" in e:
            n, d, ctl, fp = _control_point(path, pid, e, single, is_fixed, tr, frame)
        elif "points" in e:
            pts = np.asarray(e["points"], dtype=float)
            if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 3 or not np.isfinite(pts).all():
                raise _ctl_err(path, pid, f"'points' must be 3 or more [x, y, z] rows (or one: a control "
                                          f"point), got shape {pts.shape}")
            sig = float(e.get("sigma_m", 0.01))
            if not sig > 0:
                raise _ctl_err(path, pid, f"sigma_m must be > 0, got {sig}")
            loc = frame.from_ecef(tr.to_ecef(pts[:, 0], pts[:, 1], pts[:, 2]))
            n, d, s0, mu = fit_plane(loc)
            q = loc - mu
            lam = sym_eigvals(np.array([np.dot(q[:, a], q[:, b]) for a, b in _PAIRS]))
            if lam[1] < 1e-6 * max(lam[2], 1e-12) or lam[1] < 1e-8:
                raise _ctl_err(path, pid, "the surveyed points are (nearly) collinear: they do not define a plane")
            ctl = {"fixed": is_fixed, "sigma_angle": float(sig / np.sqrt(lam[1])),
                   "sigma_d": float(sig / np.sqrt(pts.shape[0])), "centroid": mu, "id": pid,
                   "residual_rms_m": float(np.sqrt(np.mean((loc @ n + d) ** 2)))}
            fp = convex_hull(loc[:, :2])
        elif "normal" in e and "d" in e:
            nf = np.asarray(e["normal"], dtype=float)
            if nf.shape != (3,) or not np.isfinite(nf).all() or np.linalg.norm(nf) < 1e-9:
                raise _ctl_err(path, pid, f"'normal' must be three finite numbers, not all zero, got {e['normal']!r}")
            df = float(e["d"]) / np.linalg.norm(nf)
            nf = nf / np.linalg.norm(nf)
            rot, org = _frame_rotation(path, pid, e.get("frame", frame_spec), frame)
            ne = rot @ nf
            pe = org + rot @ (-df * nf)
            n = r_e2l @ ne
            pl = frame.from_ecef(pe[None])[0]
            n, d = orient(n, -float(n @ pl))
            d = float(d)
            sa = float(e.get("sigma_angle_deg", 0.0))
            sd = float(e.get("sigma_d_m", 0.0))
            if sa < 0 or sd < 0 or (not is_fixed and (sa == 0 or sd == 0)):
                raise _ctl_err(path, pid, "a weighted control plane needs sigma_angle_deg > 0 and sigma_d_m > 0 "
                                          f"(got {sa}, {sd}); or set \"fixed\": true")
            ctl = {"fixed": is_fixed, "sigma_angle": float(np.radians(sa)), "sigma_d": sd, "id": pid}
            fp = np.empty((0, 2))
            if e.get("footprint") is not None:
                f = np.asarray(e["footprint"], dtype=float)
                if f.ndim != 2 or f.shape[0] < 3 or f.shape[1] < 2:
                    raise _ctl_err(path, pid, f"'footprint' must be 3 or more [x, y] vertices, got shape {f.shape}")
                ctl["footprint_crs"] = f[:, :2]
                fp = _footprint_to_local(f[:, :2], n, d, tr, frame)
        else:
            raise _ctl_err(path, pid, "needs either 'points' or 'normal' and 'd'")
        out.append(Plane(plane_id=i + 1, normal=np.asarray(n, float), d=float(d), source="control", sigma0=0.0,
                         footprint=fp, control=ctl, name=str(pid)))
    if not out:
        raise InputError(f"{path}: holds no control planes")
    surveyed = [np.atleast_2d(e["point"] if "point" in e else e["points"])[:, :2] for e in entries
                if isinstance(e, dict) and ("point" in e or "points" in e)]
    if surveyed and not tr.is_geographic and all(np.all(np.abs(xy) <= (180.0, 90.0)) for xy in surveyed):
        for c in out:                  # said if none of them meets the strips (attach_control)
            c.control["looks_like_degrees"] = True
    return out


def _control_point(path, pid, e, xyz, is_fixed, tr, frame):
    """A control point's provisional plane (normal, d: through it, level; the strips' points
    give its tilt), control dict and disc footprint in frame L."""
    pt = np.asarray(xyz, dtype=float)
    if pt.shape != (3,) or not np.isfinite(pt).all():
        raise _ctl_err(path, pid, f"'point' must be [x, y, z] (three finite numbers), got {xyz!r}", POINT)
    if is_fixed:
        raise _ctl_err(path, pid, "a control point cannot be held fixed (the tilt of its surface was not surveyed): "
                                  "give its sigma_m and leave it weighted (control_mode weighted)", POINT)
    sig = float(e.get("sigma_m", 0.01))
    radius = float(e.get("radius_m", CONTROL_POINT_RADIUS_M))
    if not (np.isfinite(sig) and sig > 0):
        raise _ctl_err(path, pid, f"sigma_m must be > 0, got {e.get('sigma_m')!r}", POINT)
    if not (np.isfinite(radius) and radius > 0):
        raise _ctl_err(path, pid, f"radius_m must be > 0 (metres around the point), got {e.get('radius_m')!r}",
                       POINT)
    q = frame.from_ecef(tr.to_ecef(pt[:1], pt[1:2], pt[2:]))[0]
    above = frame.from_ecef(tr.to_ecef(pt[:1], pt[1:2], pt[2:] + 100.0))[0]
    n = (above - q) / np.linalg.norm(above - q)          # the vertical there
    ctl = {"fixed": False, "point": True, "sigma_angle": None, "sigma_d": sig, "centroid": q, "id": pid,
           "radius_m": radius, "radius_given": "radius_m" in e}
    return n, float(-n @ q), ctl, _disc(q, radius)


def _disc(q, radius):
    """A control point's footprint: the polygon of a circle of ``radius`` about it (frame L)."""
    ang = np.linspace(0.0, 2.0 * np.pi, _DISC_VERTICES, endpoint=False)
    return q[:2] + radius * np.column_stack([np.cos(ang), np.sin(ang)])


#: a control CSV's columns under the names survey software writes (compared as
#: io.texttable.normalise leaves them: lower case, no units in brackets, no punctuation): the
#: first of each found is read
CSV_COLUMNS = {"id": ("id", "name", "point", "pointid", "pt", "label", "gcp"),
               "x": ("x", "easting", "east", "e"), "y": ("y", "northing", "north", "n"),
               "z": ("z", "elevation", "elev", "height", "h", "ellipsoidalheight", "alt", "altitude"),
               "sigma_m": ("sigmam", "sigma", "accuracy", "std", "stddev"), "radius_m": ("radiusm", "radius")}


def _text_rows(path):
    """(header fields, [(line number, fields)]) of a delimited text file (io.texttable: its
    separator as the header line has it, blank and comment lines skipped); beside semicolons,
    decimal commas read as points."""
    with texttable.open_text(path) as fh:
        lines = [(k, ln.strip()) for k, ln in enumerate(fh, start=1)]
    lines = [(k, ln) for k, ln in lines if ln and not ln.startswith(texttable.COMMENTS)]
    if not lines:
        return [], []
    delim = texttable.delimiter(lines[0][1])
    rows = [(k, texttable.cells(ln, delim)) for k, ln in lines[1:]]
    if delim == ";":                                           # decimal commas beside semicolons
        rows = [(k, [f.replace(",", ".") if "," in f and "." not in f else f for f in r]) for k, r in rows]
    return texttable.cells(lines[0][1], delim), rows


def _read_control_csv(path):
    header, rows = _text_rows(path)
    keys = [texttable.normalise(h) for h in header]
    col = {}
    for want, names in CSV_COLUMNS.items():
        found = next((keys.index(n) for n in names if n in keys), None)
        if found is not None:
            col[want] = found
    missing = [c for c in ("id", "x", "y", "z") if c not in col]
    if missing:
        numeric = all(_is_number(h) for h in header[1:4]) if len(header) >= 4 else False
        raise InputError(f"{path}: " + ("the first line holds numbers, not column names: " if numeric else
                                        f"no column for {', '.join(missing)} in the header {header}: ")
                         + "a control CSV needs a header naming its columns, id,x,y,z[,sigma_m][,radius_m] (also "
                         "read: name/point, easting/northing, elevation/height, in any order), x and y in the "
                         "strips' CRS, z an ellipsoidal height")
    groups = {}
    for line, fields in rows:
        if len(fields) <= max(col.values()):
            raise InputError(f"{path}: line {line}: {len(fields)} fields, the header names {len(header)}")
        vals = {}
        for key in ("x", "y", "z", "sigma_m", "radius_m"):
            if key not in col or (key not in ("x", "y", "z") and fields[col[key]] == ""):
                continue
            text = fields[col[key]]
            if not _is_number(text):
                raise InputError(f"{path}: line {line}: {header[col[key]]} is {text!r}, not a number")
            vals[key] = float(text)
        pid = fields[col["id"]]
        g = groups.setdefault(pid, {"id": pid, "points": []})
        g["points"].append([vals["x"], vals["y"], vals["z"]])
        for key in ("sigma_m", "radius_m"):
            if key in vals:
                g[key] = vals[key]
    return list(groups.values())


def _is_number(text):
    try:
        return np.isfinite(float(text))
    except ValueError:
        return False


def _read_control_entries(path):
    with open(path, "rb") as fh:
        start = fh.read(4096).lstrip(b"\xef\xbb\xbf \t\r\n")
    if not start.startswith((b"{", b"[")):          # not JSON: a delimited text file (CSV, TXT)
        return _read_control_csv(path), "ecef"
    try:
        with open(path, encoding="utf-8") as fh:
            doc = json.load(fh)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno}); "
                         "control planes are JSON or CSV (see the format in the docs)") from None
    if isinstance(doc, dict):
        return doc.get("planes", []), doc.get("frame", "ecef")
    if isinstance(doc, list):
        return doc, "ecef"
    raise InputError(f"{path}: expected a list of planes or {{\"planes\": [...]}}")


# --- control planes' points --------------------------------------------------------------------
def attach_control(control, xyz, params=None, xy_crs=None, strip_names=None, progress=None):
    """Give control planes (from read_control_planes) the points of each strip that lie on
    them: inside the footprint (strip CRS when the file gave one and ``xy_crs`` is passed,
    else the footprint in L), within match_distance_m of the known plane, then a robust fit
    per strip. The plane keeps its known normal and d; stats' offset_m is each strip's mean
    distance to it. A control plane with no strip points is left out (said via progress);
    GeometryError when none is left."""
    from .model import make_plane

    p = _params(params)
    progress = ensure(progress)
    names = list(strip_names) if strip_names else [f"strip {k}" for k in range(len(xyz))]
    xyz = [np.asarray(x, dtype=float) for x in xyz]
    rng = np.random.default_rng(0)
    rings, use_crs = [], []
    for c in control:
        fp_crs = (c.control or {}).get("footprint_crs")
        crs_ring = fp_crs is not None and xy_crs is not None
        ring = np.asarray(fp_crs if crs_ring else c.footprint, dtype=float)
        if ring.shape[0] < 3:
            raise InputError(f"control plane {c.name!r} has no footprint: give 'footprint' (polygon in the strip "
                             "CRS) or surveyed 'points', so that StripCal knows which points lie on it")
        ctl = c.control or {}
        if ctl.get("point") and not ctl.get("radius_given"):     # the widest disc it may grow to
            ring = _disc(ctl["centroid"], CONTROL_POINT_MAX_RADIUS_M)
        rings.append(ring)
        use_crs.append(crs_ring)
    inside = _inside(rings, use_crs, xyz, xy_crs)
    out, missing, offsets = [], [], []
    for c, near_c in zip(control, inside):
        ctl, footprint = c.control or {}, c.footprint
        if ctl.get("point"):
            radius, want = ctl["radius_m"], 0
            if not ctl.get("radius_given"):     # two strips, or the one that reaches the widest disc
                want = min(2, sum(v.size >= p.min_points for v in _candidates(c, near_c, xyz, p)[0].values()))
            while True:
                cand, away = _candidates(c, _within(near_c, xyz, ctl["centroid"], radius), xyz, p)
                fits = _fit_strips(cand, xyz, p, rng)
                if len(fits) >= want or radius >= CONTROL_POINT_MAX_RADIUS_M:
                    break
                radius = min(1.5 * radius, CONTROL_POINT_MAX_RADIUS_M)      # sparse strips: a wider disc
            ctl, footprint = dict(ctl, radius_m=radius), _disc(ctl["centroid"], radius)
        else:
            cand, away = _candidates(c, near_c, xyz, p)
            fits = _fit_strips(cand, xyz, p, rng)
        if not fits:
            away = np.concatenate(away)
            # vertically (a height system's offset is vertical), where the plane is not steep
            off = float(np.median(away)) / c.normal[2] if away.size and c.normal[2] >= 0.5 else None
            offsets.append(off)
            near = (f"no strip's points within {p.match_distance_m} m" if not any(v.size for v in cand.values())
                    else f"{', '.join(f'{names[k]} {v.size}' for k, v in cand.items())} points within "
                         f"{p.match_distance_m} m")
            side = "" if off is None else (f"; the points in its footprint lie {abs(off):.2f} m "
                                           f"{'above' if off > 0 else 'below'} it (median, vertically)")
            missing.append(f"{c.name!r} ({near}{side})")
            continue
        q = make_plane(c.plane_id, "control", xyz, {k: f["idx"] for k, f in fits.items()}, name=c.name,
                       control=ctl or c.control)
        if ctl.get("point"):      # the strips' surface there, through the surveyed point
            q.d = float(-q.normal @ np.asarray(ctl["centroid"], dtype=float))
        else:
            q.normal, q.d = np.asarray(c.normal, float), float(c.d)
        q.footprint = footprint if len(footprint) >= 3 else q.footprint
        allr = []
        for k, idx in q.members.items():
            r = xyz[k][idx] @ q.normal + q.d
            q.stats[k]["offset_m"] = float(r.mean())
            allr.append(r)
        q.sigma0 = float(np.sqrt(np.mean(np.concatenate(allr) ** 2)))
        out.append(q)
    hint = _height_system_hint(offsets, p.match_distance_m)
    if control and not out and all((c.control or {}).get("looks_like_degrees") for c in control):
        hint = ("the surveyed x, y all lie within +-180, +-90: they look like longitude and latitude in degrees, but "
                "the strips' CRS is projected; give the control in the strips' CRS (x, y in its units, z "
                "ellipsoidal heights)")
    if control and not out:
        raise GeometryError("no control plane has points of any strip on it" + (f": {hint}" if hint else "")
                            + ". Each: " + "; ".join(missing)
                            + f" (at least planes.min_points = {p.min_points} are needed on one)")
    if missing:
        progress.info("control planes without points on them, left out: " + "; ".join(missing)
                      + (f". {hint[0].upper()}{hint[1:]}" if hint else ""))
    return out


def _inside(rings, use_crs, xyz, xy_crs):
    """Per control its ring's points of every strip ([{strip: indices}]), in the strip CRS's x, y
    where ``use_crs`` says so, else frame L's (regions.points_in_polygons: a strip at a time)."""
    out = [{} for _ in rings]
    for k, x in enumerate(xyz):
        finite = np.isfinite(x).all(axis=1)
        for crs in sorted(set(use_crs)):
            mine = [ci for ci in range(len(rings)) if use_crs[ci] == crs]
            xy = np.asarray(xy_crs[k], dtype=float)[:, :2] if crs else x[:, :2]
            ok = finite & np.isfinite(xy).all(axis=1) if crs else finite    # frame L's: finite with x
            for ci, idx in zip(mine, points_in_polygons(xy, [[rings[ci]] for ci in mine], ok)):
                out[ci][k] = idx
    return out


def _within(near, xyz, centre, radius):
    """Of ``near`` ({strip: indices}), the points within ``radius`` of ``centre`` in x, y (frame L)."""
    return {k: idx[np.hypot(xyz[k][idx, 0] - centre[0], xyz[k][idx, 1] - centre[1]) <= radius]
            for k, idx in near.items()}


def _candidates(c, near, xyz, p):
    """Of ``near`` ({strip: indices} inside the control's footprint), the points within
    match_distance_m of control plane ``c``: ({strip: indices}, [distances of all of near])."""
    cand, away = {}, []
    for k, idx in near.items():
        dist = xyz[k][idx] @ c.normal + c.d
        cand[k] = idx[np.abs(dist) <= p.match_distance_m]
        away.append(dist)
    return cand, away


def _height_system_hint(offsets, match_m):
    """What to check when the control planes left out all lie about one height from the strips'
    points (``offsets``: each one's median signed distance of the points inside its footprint,
    positive: the points above it; two or more, beyond match_m, within 10 % of each other): the
    surveyed heights in another height system than the strips' (orthometric against
    ellipsoidal: the geoid's undulation, tens of metres) or another CRS. "" otherwise."""
    off = np.array([o for o in offsets if o is not None])
    if off.size < 2 or np.min(np.abs(off)) <= match_m or np.ptp(off) > 0.1 * np.min(np.abs(off)):
        return ""
    side = "above" if np.median(off) > 0 else "below"
    return (f"the strips' points lie about {abs(float(np.median(off))):.1f} m {side} every one of these control "
            "planes alike: are the surveyed heights in another height system than the strips' (orthometric heights "
            "against ellipsoidal ones differ by the geoid's undulation, tens of metres) or in another CRS? Give the "
            "control in the strips' CRS and height system")
