"""The simulated scene: terrain patches and buildings as planar faces in frame L."""

import numpy as np

_ROOF_CYCLE = ("gable", "hip", "gable", "flat", "hip")      # 40 % gable, 40 % hip, 20 % flat
_KIND_TERRAIN, _KIND_ROOF, _KIND_WALL = 0, 1, 2
_ABSORBED = -2            # plane id of a face without returns (walls of the flat preset)


def _canonical(normal, d):
    """Plane normal up (s3 >= 0; vertical: s2 > 0, then s1 > 0) per CONVENTIONS.md."""
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    if abs(n[2]) < 1e-12:
        n[2] = 0.0
        flip = n[1] < 0 or (abs(n[1]) < 1e-12 and n[0] < 0)
    else:
        flip = n[2] < 0
    return (-n, -d) if flip else (n, d)


def _plane_record(pid, kind, building, normal, d, polygon):
    n, d = _canonical(normal, d)
    slope = float(np.degrees(np.arccos(np.clip(n[2], -1.0, 1.0))))
    aspect = None if slope < 1e-9 else float(np.degrees(np.arctan2(n[0], n[1])) % 360.0)
    return {"id": int(pid), "kind": kind, "building": building, "normal": [float(v) for v in n],
            "d": float(d), "slope_deg": slope, "aspect_deg": aspect,
            "polygon_l": [[float(v) for v in p] for p in polygon]}


def _axes(azimuth_deg):
    """Unit vectors along (u) and left of (v) an azimuth, in the east-north plane."""
    a = np.radians(azimuth_deg)
    return np.array([np.sin(a), np.cos(a)]), np.array([-np.cos(a), np.sin(a)])


# --- terrain -------------------------------------------------------------------------------------
class _Terrain:
    """Height field z(x, y) in L: waves + Gaussian bumps, blended into planar patches."""

    def __init__(self, spec):
        self.z0 = spec["z0_m"]
        self.waves = np.array(spec["waves"], dtype=float).reshape(-1, 4)
        self.bumps = np.array(spec["bumps"], dtype=float).reshape(-1, 4)
        self.patches = spec["patches"]
        self.plane_id = spec["plane_id"]
        bound = np.abs(self.waves[:, 0]).sum() + np.abs(self.bumps[:, 0]).sum()
        lo, hi = self.z0 - bound, self.z0 + bound
        for p in self.patches:
            u, v = _axes(p["axis_azimuth_deg"])
            a, b = np.array(p["half_size_m"]) + p["margin_m"]
            for su in (-1, 1):
                for sv in (-1, 1):
                    xy = np.asarray(p["centre"]) + su * a * u + sv * b * v
                    z = self._plane_z(p, xy[0], xy[1])
                    lo, hi = min(lo, z), max(hi, z)
        self.zmin, self.zmax = lo - 5.0, hi + 5.0

    @staticmethod
    def _plane_z(p, x, y):
        n1, n2, n3, d = p["plane"]
        return -(n1 * x + n2 * y + d) / n3

    def smooth(self, x, y):
        z = np.full_like(x, self.z0)
        gx = np.zeros_like(x)
        gy = np.zeros_like(x)
        for a, kx, ky, ph in self.waves:
            arg = kx * x + ky * y + ph
            z += a * np.sin(arg)
            c = a * np.cos(arg)
            gx += c * kx
            gy += c * ky
        for a, cx, cy, s in self.bumps:
            dx, dy = x - cx, y - cy
            e = a * np.exp(-(dx * dx + dy * dy) / (2 * s * s))
            z += e
            gx -= e * dx / (s * s)
            gy -= e * dy / (s * s)
        return z, gx, gy

    def height(self, x, y):
        """z, dz/dx, dz/dy and the plane id at (x, y) (-1 off the planar facets)."""
        z, gx, gy = self.smooth(x, y)
        pid = np.full(x.shape, -1 if self.plane_id is None else self.plane_id, dtype=np.int64)
        for p in self.patches:
            (ux, uy), (vx, vy) = _axes(p["axis_azimuth_deg"])
            dx, dy = x - p["centre"][0], y - p["centre"][1]
            u, v = dx * ux + dy * uy, dx * vx + dy * vy
            a, b = p["half_size_m"]
            eu, ev = np.maximum(np.abs(u) - a, 0.0), np.maximum(np.abs(v) - b, 0.0)
            dist = np.hypot(eu, ev)
            m = p["margin_m"]
            q = np.clip(1.0 - dist / m, 0.0, 1.0)
            near = q > 0
            if not near.any():
                continue
            w = q * q * (3.0 - 2.0 * q)
            dw = np.where((q > 0) & (q < 1), -6.0 * q * (1.0 - q) / m, 0.0)   # dw / d dist
            safe = np.where(dist > 0, dist, 1.0)
            gu, gv = eu * np.sign(u) / safe, ev * np.sign(v) / safe
            gdx, gdy = gu * ux + gv * vx, gu * uy + gv * vy                   # grad dist
            n1, n2, n3, _ = p["plane"]
            zp = self._plane_z(p, x, y)
            diff = zp - z
            z = z + w * diff
            gx = gx + w * (-n1 / n3 - gx) + diff * dw * gdx
            gy = gy + w * (-n2 / n3 - gy) + diff * dw * gdy
            pid[dist == 0] = p["plane_id"]
        return z, gx, gy, pid

    def intersect(self, o, d):
        """Ray parameter of the terrain hit: bracketed Newton on f(s) = z_ray - z_terrain, which
        falls monotonically since the rays are steeper than the terrain (one root); each ray
        stops once its step is below 1e-9 m."""
        lo = (o[:, 2] - self.zmax) / -d[:, 2]
        hi = (o[:, 2] - self.zmin) / -d[:, 2]
        s = 0.5 * (lo + hi)
        act = np.arange(s.size)
        for _ in range(60):
            oa, da, sa = o[act], d[act], s[act]
            x, y = oa[:, 0] + sa * da[:, 0], oa[:, 1] + sa * da[:, 1]
            z, gx, gy, _ = self.height(x, y)
            fs = oa[:, 2] + sa * da[:, 2] - z
            la = np.where(fs > 0, sa, lo[act])
            ha = np.where(fs <= 0, sa, hi[act])
            step = fs / (da[:, 2] - gx * da[:, 0] - gy * da[:, 1])
            new = sa - step
            out = (new < la) | (new > ha)
            new[out] = 0.5 * (la[out] + ha[out])
            s[act], lo[act], hi[act] = new, la, ha
            act = act[(np.abs(step) >= 1e-9) | out]
            if act.size == 0:
                break
        resid = np.abs(o[:, 2] + s * d[:, 2] - self.height(o[:, 0] + s * d[:, 0], o[:, 1] + s * d[:, 1])[0])
        if resid.max() > 1e-6:
            raise RuntimeError(f"terrain ray casting did not converge (residual {resid.max():.3g} m)")
        return s


def _make_terrain(rng, p, extent):
    """Terrain spec (JSON-able), the planar patches and their plane records."""
    if p["flat"]:
        poly = [[-extent, -extent, 0.0], [extent, -extent, 0.0], [extent, extent, 0.0], [-extent, extent, 0.0]]
        spec = {"z0_m": 0.0, "waves": [], "bumps": [], "patches": [], "plane_id": 0}
        return spec, [_plane_record(0, "terrain", None, [0, 0, 1], 0.0, poly)]
    waves = []
    for _ in range(3):
        lam, az = rng.uniform(250.0, 600.0), rng.uniform(0, 2 * np.pi)
        k = 2 * np.pi / lam
        waves.append([rng.uniform(0.5, 1.0), k * np.sin(az), k * np.cos(az), rng.uniform(0, 2 * np.pi)])
    bumps = [[rng.uniform(-1.0, 1.0), rng.uniform(-1.5, 1.5) * extent / 3, rng.uniform(-1.5, 1.5) * extent / 3,
              rng.uniform(60.0, 150.0)] for _ in range(3)]
    spec = {"z0_m": 0.0, "waves": waves, "bumps": bumps, "patches": [], "plane_id": None}
    g = np.linspace(-extent, extent, 241)
    gx, gy = np.meshgrid(g, g)
    _, sx, sy = _Terrain(spec).smooth(gx, gy)
    scale = np.tan(np.radians(p["terrain_max_slope_deg"])) / np.hypot(sx, sy).max()
    for row in waves + bumps:
        row[0] *= scale
    return spec, []


def _rectangle(c, azimuth_deg, a, b):
    """Corners (4, 2) of a rectangle of half sizes a (along the azimuth) and b."""
    u, v = _axes(azimuth_deg)
    return np.array([c + su * a * u + sv * b * v for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1))])


def _apart(rect, taken, gap):
    """Is rectangle ``rect`` (4, 2) at least ``gap`` from every rectangle in ``taken`` (M, 4, 2)?

    Separating-axis test on the edge normals of both rectangles."""
    if len(taken) == 0:
        return True
    others = np.asarray(taken)
    ax_r = _edge_normals(rect[None])                                   # (1, 2, 2)
    ax_o = _edge_normals(others)                                       # (M, 2, 2)
    sep = np.zeros(others.shape[0], dtype=bool)
    for axes in (np.broadcast_to(ax_r, ax_o.shape), ax_o):
        pr = np.einsum("mad,kd->mak", axes, rect)                      # (M, 2, 4)
        po = np.einsum("mad,mkd->mak", axes, others)
        gap_ab = np.maximum(pr.min(axis=2) - po.max(axis=2), po.min(axis=2) - pr.max(axis=2))
        sep |= (gap_ab >= gap).any(axis=1)
    return bool(sep.all())


def _edge_normals(rects):
    """Unit normals of the first two edges of rectangles (M, 4, 2) -> (M, 2, 2)."""
    e = rects[:, 1:3] - rects[:, 0:2]
    return np.stack([-e[..., 1], e[..., 0]], axis=-1) / np.linalg.norm(e, axis=-1)[..., None]


def _place(rng, p, taken, a, b, gap, attempts=200):
    """A free position and azimuth for an a x b half-size rectangle in the block, or None."""
    bx, by = p["block_half_m"]
    for _ in range(attempts):
        az = float(rng.uniform(0.0, 180.0))
        c = rng.uniform([-bx, -by], [bx, by])
        rect = _rectangle(c, az, a, b)
        if (np.abs(rect) <= [bx, by]).all() and _apart(rect, taken, gap):
            taken.append(rect)
            return c, az
    return None


def _add_patches(rng, p, spec, taken):
    """Planar terrain facets: the tangent plane of the smooth terrain over a rectangle."""
    terrain = _Terrain(spec)
    planes, with_margins = [], []
    m = 10.0
    for _ in range(p["n_patches"]):
        a, b = rng.uniform(12.0, 20.0), rng.uniform(8.0, 14.0)
        placed = _place(rng, p, with_margins, a + m, b + m, 2.0)
        if placed is None:
            break
        c, az = placed
        taken.append(_rectangle(c, az, a + 1.0, b + 1.0))     # buildings stay off the planar core
        z, gx, gy = terrain.smooth(np.array([c[0]]), np.array([c[1]]))
        n = np.array([-gx[0], -gy[0], 1.0])
        n /= np.linalg.norm(n)
        d = -float(n @ [c[0], c[1], z[0]])
        pid = len(planes)
        patch = {"plane_id": pid, "centre": [float(c[0]), float(c[1])], "axis_azimuth_deg": az,
                 "half_size_m": [float(a), float(b)], "margin_m": m, "plane": [float(v) for v in n] + [d]}
        u, v = _axes(az)
        poly = []
        for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            xy = c + su * a * u + sv * b * v
            poly.append([xy[0], xy[1], _Terrain._plane_z(patch, xy[0], xy[1])])
        spec["patches"].append(patch)
        planes.append(_plane_record(pid, "terrain", None, n, d, poly))
    return planes


# --- buildings -----------------------------------------------------------------------------------
def _roof_faces(roof, a, b, ze, zr, zb, u_r):
    """(kind, polygon in building coordinates u, v, z) of each face of the convex solid."""
    faces = []
    if roof == "flat":
        faces.append(("flat_roof", [(-a, -b, ze), (a, -b, ze), (a, b, ze), (-a, b, ze)]))
    elif roof == "gable":
        faces.append(("roof", [(-a, 0, zr), (a, 0, zr), (a, b, ze), (-a, b, ze)]))
        faces.append(("roof", [(-a, 0, zr), (-a, -b, ze), (a, -b, ze), (a, 0, zr)]))
    else:  # hip
        faces.append(("roof", [(-a, b, ze), (a, b, ze), (u_r, 0, zr), (-u_r, 0, zr)]))
        faces.append(("roof", [(a, -b, ze), (-a, -b, ze), (-u_r, 0, zr), (u_r, 0, zr)]))
        faces.append(("roof", [(a, -b, ze), (a, b, ze), (u_r, 0, zr)]))
        faces.append(("roof", [(-a, b, ze), (-a, -b, ze), (-u_r, 0, zr)]))
    for s in (-1, 1):
        faces.append(("wall", [(-a, s * b, zb), (a, s * b, zb), (a, s * b, ze), (-a, s * b, ze)]))
        if roof == "gable":
            faces.append(("wall", [(s * a, -b, zb), (s * a, b, zb), (s * a, b, ze), (s * a, 0, zr), (s * a, -b, ze)]))
        else:
            faces.append(("wall", [(s * a, -b, zb), (s * a, b, zb), (s * a, b, ze), (s * a, -b, ze)]))
    return faces


def _newell(poly):
    p = np.asarray(poly, dtype=float)
    q = np.roll(p, -1, axis=0)
    n = np.array([np.sum((p[:, 1] - q[:, 1]) * (p[:, 2] + q[:, 2])),
                  np.sum((p[:, 2] - q[:, 2]) * (p[:, 0] + q[:, 0])),
                  np.sum((p[:, 0] - q[:, 0]) * (p[:, 1] + q[:, 1]))])
    return n / np.linalg.norm(n)


def _make_buildings(rng, p, terrain, taken, first_id):
    """Buildings (JSON-able), their plane records and their half-space solids for casting."""
    buildings, planes, solids = [], [], []
    lo, hi = p["roof_slope_deg"]
    for _attempt in range(200 * p["n_buildings"]):
        if len(buildings) == p["n_buildings"]:
            break
        length, width = rng.uniform(20.0, 40.0), rng.uniform(12.0, 22.0)
        placed = _place(rng, p, taken, length / 2, width / 2, 3.0, attempts=1)
        if placed is None:
            continue
        k = len(buildings)
        c, az = placed
        roof = "flat" if p["flat"] else _ROOF_CYCLE[k % len(_ROOF_CYCLE)]
        a, b = length / 2, width / 2
        slope = end_slope = 0.0
        u_r = 0.0
        if roof != "flat":
            slope = float(rng.uniform(lo, hi))
        if roof == "hip":   # the ridge keeps at least 2 m on each side of the centre
            slope = min(slope, float(np.degrees(np.arctan((a - 2.0) * np.tan(np.radians(hi)) / b))))
            min_end = np.degrees(np.arctan(b * np.tan(np.radians(slope)) / (a - 2.0)))
            end_slope = float(np.clip(slope + rng.uniform(-10.0, 10.0), max(lo, min_end), hi))
            u_r = a - b * np.tan(np.radians(slope)) / np.tan(np.radians(end_slope))
        u, v = _axes(az)
        gu, gv = np.meshgrid(np.linspace(-a, a, 9), np.linspace(-b, b, 9))
        gx, gy = c[0] + gu * u[0] + gv * v[0], c[1] + gu * u[1] + gv * v[1]
        tz = terrain.height(gx.ravel(), gy.ravel())[0]
        zb, base = float(tz.min()), float(tz.max())
        ze = base + float(rng.uniform(4.0, 9.0))
        zr = ze + b * np.tan(np.radians(slope))
        inside = np.array([c[0], c[1], 0.5 * (base + ze)])
        normals, ds, ids, kinds = [], [], [], []
        ids_b = []
        for kind, poly in _roof_faces(roof, a, b, ze, zr, zb, u_r):
            pts = np.array([[c[0] + pu * u[0] + pv * v[0], c[1] + pu * u[1] + pv * v[1], pz]
                            for pu, pv, pz in poly])
            n = _newell(pts)
            if kind == "wall":
                n[2] = 0.0
                n /= np.linalg.norm(n)
            d = -float(n @ pts.mean(axis=0))
            if n @ inside + d > 0:
                n, d = -n, -d
            normals.append(n)
            ds.append(d)
            kinds.append(_KIND_WALL if kind == "wall" else _KIND_ROOF)
            if kind == "wall" and p["flat"]:
                ids.append(_ABSORBED)
                continue
            pid = first_id + len(planes)
            ids.append(pid)
            ids_b.append(pid)
            planes.append(_plane_record(pid, kind, k, n, d, pts))
        corners = np.array([c + su * a * u + sv * b * v for su in (-1, 1) for sv in (-1, 1)])
        solids.append({"bbox": (*corners.min(axis=0), *corners.max(axis=0)), "zlo": zb - 5.0,
                       "ztop": zr, "n": np.array(normals), "d": np.array(ds), "ids": np.array(ids),
                       "kinds": np.array(kinds)})
        buildings.append({"id": k, "roof": roof, "centre": [float(c[0]), float(c[1])], "azimuth_deg": az,
                          "length_m": float(length), "width_m": float(width), "base_z_m": base,
                          "eave_z_m": ze, "ridge_z_m": float(zr), "slope_deg": slope,
                          "end_slope_deg": end_slope, "plane_ids": ids_b})
    return buildings, planes, solids
