"""Simulated surveyed control planes: roof faces and terrain facets measured on the ground."""

import numpy as np

CONTROL_FILE = "control.csv"
POINTS_PER_PLANE = 6
MIN_POINTS_PER_STRIP = 15          # a strip "sees" a candidate with at least this many points
MIN_SPACING_M = 60.0               # chosen planes keep this far apart where the scene allows
INSET = 0.2                        # survey points this share of the way from a corner to the centre
KINDS = ("flat_roof", "terrain", "roof")     # walls are not surveyed
CONTROL_SURVEYS = ("planes", "points")        # a plane's points, or one point on a flat face (a GCP)


def choose_control_planes(planes, plane_ids_per_strip, n, flat_only=False):
    """Ids of ``n`` planes to survey (fewer when the scene has fewer): faces seen by the most
    strips, flat and sloped ones in turn (the flat hold the height datum, the sloped the
    horizontal; ``flat_only``: the flat ones alone, for ground control points), spread over the
    block. ``plane_ids_per_strip``: each strip's plane_id array."""
    if n <= 0:
        return []
    seen = {}
    for ids in plane_ids_per_strip:
        pid, count = np.unique(ids[ids >= 0], return_counts=True)
        for i, c in zip(pid, count):
            if c >= MIN_POINTS_PER_STRIP:
                seen[int(i)] = seen.get(int(i), 0) + 1
    by_id = {p["id"]: p for p in planes}
    cands = sorted((i for i in seen if by_id[i]["kind"] in KINDS and seen[i] >= 2),
                   key=lambda i: (-seen[i], -_area(by_id[i]["polygon_l"])))
    queues = [[i for i in cands if by_id[i]["slope_deg"] <= 5.0],
              [] if flat_only else [i for i in cands if by_id[i]["slope_deg"] > 5.0]]
    centre = {i: np.mean(np.asarray(by_id[i]["polygon_l"])[:, :2], axis=0) for i in cands}
    chosen = []
    for spacing in (MIN_SPACING_M, 0.0):
        turn = len(chosen) % 2
        while len(chosen) < n:
            ok = [[i for i in q if i not in chosen and all(np.hypot(*(centre[i] - centre[j])) >= spacing
                                                           for j in chosen)] for q in queues]
            if not ok[0] and not ok[1]:
                break
            pick = ok[turn][0] if ok[turn] else ok[1 - turn][0]
            chosen.append(pick)
            turn = 1 - turn
    return chosen


def _area(polygon):
    p = np.asarray(polygon, dtype=float)[:, :2]
    q = np.roll(p, -1, axis=0)
    return 0.5 * abs(np.sum(p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]))


def survey_points(rng, plane, sigma_m, n=POINTS_PER_PLANE):
    """``n`` points (frame L) on a plane's face: its corners moved INSET towards the centre, the
    rest at random inside, each with a 3D survey error of sigma_m; one point: the face's centre."""
    poly = np.asarray(plane["polygon_l"], dtype=float)
    centre = poly.mean(axis=0)
    if n == 1:
        return centre[None] + rng.normal(0.0, sigma_m, (1, 3))
    pts = list(poly + INSET * (centre - poly))[:n]
    while len(pts) < n:
        w = rng.dirichlet(np.ones(len(poly)))
        q = w @ poly
        pts.append(q + INSET * (centre - q))
    pts = np.asarray(pts)
    return pts + rng.normal(0.0, sigma_m, pts.shape)


def control_csv(rows):
    """The surveyor's file: id,x,y,z,sigma_m (strip CRS, ellipsoidal heights), one row a point."""
    return "id,x,y,z,sigma_m\n" + "".join(f"{pid},{x:.4f},{y:.4f},{z:.4f},{s:g}\n" for pid, x, y, z, s in rows)
