"""Automatic tie-plane extraction, matching across strips, control planes, geometry check,
GeoPackage output and the planes command, on synthetic scenes with known faces."""

import csv
import json
import re

import numpy as np
import pytest

from plugin.core.errors import ConfigError, GeometryError, InputError
from plugin.core.geo.crs import CrsTransformer
from plugin.core.geo.frames import LocalFrame
from plugin.core.io.vectors import GPKG_FIELDS, write_planes_gpkg
from plugin.core.planes.check import FLAT_ONLY_WARNING, format_geometry_check, geometry_check
from plugin.core.planes.control import attach_control, read_control_planes
from plugin.core.planes.match import combine_planes, extract_planes
from plugin.core.planes.model import Plane, PlaneParams, fit_plane, orient, smallest_eigvec, sym_eigvals
from plugin.core.progress import Progress

EPSG_UTM32 = "EPSG:32632"
FRAME = LocalFrame(np.radians(47.4), np.radians(8.5), 400.0)
SHIFT = np.array([0.6, 0.5, 0.2])          # |SHIFT| = 0.81 m
TILT_DEG = 0.3


# --- a 2.5-D scene of planar faces ------------------------------------------------------------
# buildings: kind, (x0, y0, x1, y1), eave height above the ground, roof slope (deg)
BUILDINGS = (("gable_x", (10, 10, 22, 18), 6.0, 30.0), ("hip", (40, 8, 54, 18), 5.0, 25.0),
             ("flat", (70, 10, 80, 20), 8.0, 0.0), ("gable_y", (90, 6, 98, 22), 4.0, 12.0),
             ("shed", (15, 40, 27, 50), 4.0, 20.0), ("hip", (45, 45, 57, 53), 7.0, 40.0))
SIZE = (120.0, 80.0)


def ground(x, y, flat=False):
    """Two terrain facets meeting at x = 60 (normals 5.7 deg apart); face ids 0 and 1."""
    if flat:
        return np.zeros_like(x), np.zeros(np.shape(x), int)
    z = np.where(x < 60, 0.04 * x + 0.02 * y, 2.4 + 0.02 * y - 0.06 * (x - 60))
    return z, np.where(x < 60, 0, 1)


def height(x, y, buildings=BUILDINGS, flat=False):
    """Surface height and face id at (x, y)."""
    z, face = ground(x, y, flat)
    fid = 2
    for kind, (x0, y0, x1, y1), eave, slope in buildings:
        inside = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
        base = ground(np.array([x0]), np.array([y0]), flat)[0][0] + eave
        t = np.tan(np.radians(slope))
        if kind == "gable_x":
            yc = (y0 + y1) / 2
            zz, ff, nf = base + ((y1 - y0) / 2 - np.abs(y - yc)) * t, np.where(y >= yc, fid, fid + 1), 2
        elif kind == "gable_y":
            xc = (x0 + x1) / 2
            zz, ff, nf = base + ((x1 - x0) / 2 - np.abs(x - xc)) * t, np.where(x >= xc, fid, fid + 1), 2
        elif kind == "hip":
            dd = np.stack([x - x0, x1 - x, y - y0, y1 - y])
            zz, ff, nf = base + dd.min(0) * t, fid + dd.argmin(0), 4
        elif kind == "flat":
            zz, ff, nf = np.full_like(x, base), np.full(x.shape, fid), 1
        else:  # shed
            zz, ff, nf = base + (x - x0) * t, np.full(x.shape, fid), 1
        z = np.where(inside, zz, z)
        face = np.where(inside, ff, face)
        fid += nf
    return z, face


def true_faces(buildings=BUILDINGS, flat=False):
    """Exact plane (normal, d) of every face, from a dense noise-free grid."""
    gx, gy = np.mgrid[0:SIZE[0]:0.1, 0:SIZE[1]:0.1].reshape(2, -1)
    z, f = height(gx, gy, buildings, flat)
    out = {}
    for k in np.unique(f):
        n, d, _, _ = fit_plane(np.column_stack([gx, gy, z])[f == k])
        out[int(k)] = (n, d)
    return out


def moved(p):
    """Strip 1's systematic error: tilted by TILT_DEG about the x axis through the block centre, shifted."""
    a = np.radians(TILT_DEG)
    r = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    c = np.array([SIZE[0] / 2, SIZE[1] / 2, 0.0])
    return (p - c) @ r.T + c + SHIFT


def make_strips(seed=0, n_strips=2, density=4.0, buildings=BUILDINGS, flat=False, sxy=0.02, sz=0.025):
    """Noisy points of each strip (odd strips moved), their face ids and true positions."""
    rng = np.random.default_rng(seed)
    xyz, faces, truth = [], [], []
    for k in range(n_strips):
        n = rng.poisson(density * SIZE[0] * SIZE[1])
        x, y = rng.uniform(0, SIZE[0], n), rng.uniform(0, SIZE[1], n)
        z, f = height(x, y, buildings, flat)
        t = np.column_stack([x, y, z])
        p = t + rng.normal(size=(n, 3)) * [sxy, sxy, sz]
        xyz.append(moved(p) if k % 2 else p)
        faces.append(f)
        truth.append(t)
    return xyz, faces, truth


@pytest.fixture(scope="module")
def scene():
    xyz, faces, truth = make_strips(seed=0)
    return xyz, faces, truth, extract_planes(xyz), true_faces()


# --- numerics -----------------------------------------------------------------------------------
def test_closed_form_eigen_matches_lapack():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(500, 16, 3)) * [1.0, 0.7, 0.03]
    rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    q = q @ rot.T
    m = np.einsum("nki,nkj->nij", q, q)
    c = m.reshape(-1, 9)[:, [0, 1, 2, 4, 5, 8]]
    w, v = np.linalg.eigh(m)
    lam = sym_eigvals(c)
    np.testing.assert_allclose(lam, w, rtol=1e-9, atol=1e-12)
    n = smallest_eigvec(c, lam[:, 0])
    assert np.all(np.abs(np.einsum("ij,ij->i", n, v[:, :, 0])) > 1 - 1e-10)


def test_orient_follows_the_sign_convention():
    n, d = orient(np.array([[0.1, 0.2, -0.97], [0.6, -0.8, 0.0], [-1.0, 0.0, 0.0]]), np.array([1.0, 2.0, 3.0]))
    assert n[0, 2] > 0 and d[0] == -1.0
    assert n[1, 1] > 0 and d[1] == -2.0           # vertical: s2 > 0
    assert n[2, 0] > 0 and d[2] == -3.0           # vertical along x: s1 > 0


def test_params_validate_and_come_from_the_config():
    from plugin.core.config import load_config

    p = PlaneParams.from_config(load_config({"planes": {"max_sigma_m": 0.1, "min_points": 40}})["planes"])
    assert p.max_sigma_m == 0.1 and p.min_points == 40 and p.min_extent_m == 2.0
    with pytest.raises(ConfigError, match="planes.knn"):
        PlaneParams(knn=4)
    with pytest.raises(ConfigError, match="planes.max_sigma_m"):
        PlaneParams(max_sigma_m=0.0)


# --- extraction on the synthetic scene ------------------------------------------------------
def _main_face(plane, faces, k=0):
    f = faces[k][plane.members[k]]
    vals, cnt = np.unique(f, return_counts=True)
    return int(vals[np.argmax(cnt)]), cnt.max() / cnt.sum()


def test_every_face_is_found_once_with_the_true_plane(scene):
    xyz, faces, truth, planes, true = scene
    mains = [_main_face(p, faces)[0] for p in planes]
    assert sorted(mains) == sorted(true)            # 16 faces: 2 terrain facets and 14 roof faces
    for p, face in zip(planes, mains):
        n_true, d_true = true[face]
        st = p.stats[0]                              # the unmoved strip's own fit
        angle = np.degrees(np.arccos(min(1.0, abs(float(st["normal"] @ n_true)))))
        offset = float(n_true @ xyz[0][p.members[0]].mean(axis=0) + d_true)
        assert angle < 0.5, (face, angle)
        assert abs(offset) < 0.05, (face, offset)


def test_no_plane_spans_two_faces(scene):
    """Every member point lies on the plane's face: the few members labelled with a
    neighbouring face sit on the intersection line (within 6 sigma of the face's plane)."""
    xyz, faces, truth, planes, true = scene
    for p in planes:
        face, purity = _main_face(p, faces)
        n_true, d_true = true[face]
        for k, idx in p.members.items():
            dist = truth[k][idx] @ n_true + d_true
            assert np.abs(dist).max() < 0.15, (face, k, np.abs(dist).max())
            assert (faces[k][idx] == face).mean() > 0.9
        assert purity > 0.9


def test_shallow_ridge_is_not_glued():
    """A 12-degree gable (24 deg between its faces) with noise 4 cm gives two planes."""
    xyz, faces, _ = make_strips(seed=5, buildings=(("gable_y", (20, 20, 40, 50), 4.0, 12.0),), flat=True, sz=0.04)
    planes = extract_planes(xyz)
    roofs = [p for p in planes if _main_face(p, faces)[0] >= 2]
    assert sorted(_main_face(p, faces)[0] for p in roofs) == [2, 3]
    assert all(_main_face(p, faces)[1] > 0.97 for p in roofs)
    assert all(abs(p.slope_deg - 12.0) < 0.5 for p in roofs)


def test_tie_planes_hold_both_strips_with_their_offsets(scene):
    xyz, faces, truth, planes, true = scene
    for p in planes:
        assert p.strips == [0, 1] and p.n_strips == 2 and p.source == "auto"
        assert set(p.stats) == {0, 1}
        for k in (0, 1):
            st = p.stats[k]
            assert st["n_points"] == len(p.members[k]) >= 30
            assert 0.01 < st["sigma0"] < 0.04                    # the simulated noise, 2-2.5 cm
            assert abs(np.linalg.norm(st["normal"]) - 1) < 1e-12 and st["normal"][2] > 0
        # offsets: each strip's mean signed distance to the common plane; strip 1's own plane is
        # the moved true face, and it lies from strip 0 by what it was moved there
        for k in (0, 1):
            r = xyz[k][p.members[k]] @ p.normal + p.d
            assert p.stats[k]["offset_m"] == pytest.approx(r.mean(), abs=1e-9)
        face = _main_face(p, faces)[0]
        n_true, d_true = true[face]
        c1 = truth[1][p.members[1]].mean(axis=0)
        n_moved = moved(n_true[None])[0] - moved(np.zeros((1, 3)))[0]
        st = p.stats[1]
        assert np.degrees(np.arccos(min(1.0, abs(float(st["normal"] @ n_moved))))) < 0.5
        assert abs(float(st["normal"] @ moved(c1[None])[0] + st["d"])) < 0.05
        expected = float(n_true @ (moved(c1[None])[0] - c1))
        assert p.stats[1]["offset_m"] - p.stats[0]["offset_m"] == pytest.approx(expected, abs=0.02)
        # common fit over all points, normal up, unit length; footprint around the points
        assert p.normal[2] > 0 and abs(np.linalg.norm(p.normal) - 1) < 1e-12
        allp = np.concatenate([xyz[k][p.members[k]] for k in p.strips])
        r = allp @ p.normal + p.d
        assert p.sigma0 == pytest.approx(np.sqrt((r ** 2).sum() / (r.size - 3)), rel=1e-6)
        assert p.footprint.shape[1] == 2 and p.footprint.shape[0] >= 3
        lo, hi = allp[:, :2].min(0), allp[:, :2].max(0)
        assert np.allclose(p.footprint.min(0), lo, atol=0.6) and np.allclose(p.footprint.max(0), hi, atol=0.6)


def test_single_strip_planes_are_dropped():
    xyz, faces, _ = make_strips(seed=1)
    far = xyz[1] + [500.0, 0.0, 0.0]                      # strip 1 no longer overlaps strip 0
    assert extract_planes([xyz[0], far]) == []


def test_nan_rows_and_three_strips():
    xyz, faces, _ = make_strips(seed=2, n_strips=3, density=3.0)
    xyz[2][::7] = np.nan
    planes = extract_planes(xyz)
    assert len(planes) >= 14
    assert all(p.strips == [0, 1, 2] for p in planes[:10])
    assert all(np.isfinite(xyz[2][p.members[2]]).all() for p in planes if 2 in p.members)


def test_sample_is_spread_and_a_subset(scene):
    xyz, faces, truth, planes, true = scene
    big = planes[0]
    rng = np.random.default_rng(0)
    idx = big.sample(0, 400, rng)
    assert idx.size == 400 and np.isin(idx, big.members[0]).all() and np.unique(idx).size == 400
    # spread: the sample covers the plane's extent and its cells far more evenly than 400 random points
    pts = xyz[0][idx, :2]
    allp = xyz[0][big.members[0], :2]
    assert np.all(pts.min(0) - allp.min(0) < 3.0) and np.all(allp.max(0) - pts.max(0) < 3.0)
    def cells(q):
        return [tuple(c) for c in np.floor((q - allp.min(0)) / 5.0).astype(int)]

    counts = {}
    for c in cells(allp):
        counts[c] = counts.get(c, 0) + 1
    full = {c for c, v in counts.items() if v >= 40}           # 5 m cells at least 40 % full
    assert len(full) > 100

    def covered(q):
        return len(full & set(cells(q))) / len(full)

    random_cover = np.mean([covered(allp[rng.choice(len(allp), 400, replace=False)]) for _ in range(5)])
    assert covered(pts) >= 0.93 and covered(pts) > random_cover + 0.05
    small = planes[-1]
    assert np.array_equal(small.sample(1, 10 ** 6, rng), np.sort(small.members[1]))


def test_progress_and_cancel(scene):
    from plugin.core.errors import Cancelled

    xyz = scene[0]

    from tests.conftest import recording_progress as Rec

    rec = Rec()
    extract_planes(xyz, progress=rec)
    assert rec.fractions[-1] == 1.0 and np.all(np.diff(rec.fractions) >= -1e-12)
    # cancel at the first report: the threaded path reports every 0.25 s, so a later one may
    # never come on a fast machine; the first always does, and is always checked
    with pytest.raises(Cancelled):
        extract_planes(xyz, progress=Rec(stop_after=1))


def test_bad_input_is_named():
    with pytest.raises(InputError, match="strip 1: expected"):
        extract_planes([np.zeros((100, 3)), np.zeros((100, 2))])
    with pytest.raises(GeometryError, match="no strips"):
        extract_planes([])


# --- simulator data -------------------------------------------------------------------------------
def test_simulator_planes_match_the_true_faces(sim_small):
    """On the simulator's small flight (4 strips, all uncorrected; point accuracy given as the
    simulated noise, as the pipeline propagates it), the planes found are the true roof faces and
    terrain facets in the overlaps: the members' true coordinates give the truth's plane (normal
    within 0.5 deg, offset within 5 cm), each strip's own fit of its (distorted) points is within
    0.5 deg, no plane spans two faces, planes on the smooth terrain are planar about as well as
    the noise (at 30-100 points a curvature of ~1 sigma cannot be told from noise), and the faces
    seen by 2+ strips are found."""
    from plugin.core.io import las as lasio

    truth = sim_small.truth_data
    frame = sim_small.frame
    strips = lasio.read_strips(sim_small.strips)
    crs = CrsTransformer(strips[0].crs_wkt)
    xyz = [frame.from_ecef(crs.to_ecef(s.x, s.y, s.z)) for s in strips]
    tp = np.load(sim_small.truth_points)
    true_xyz = [frame.from_ecef(crs.to_ecef(tp[f"{s.name}_x"], tp[f"{s.name}_y"], tp[f"{s.name}_z"])) for s in strips]
    pid = [tp[f"{s.name}_plane_id"] for s in strips]
    faces = {p["id"]: p for p in truth["planes"]}
    noise = truth["noise"]["range_m"]
    planes = extract_planes(xyz, [np.tile([0.01, 0.01, noise], (len(x), 1)) for x in xyz])
    matched, smooth_rms = set(), []
    for p in planes:
        ids = np.concatenate([pid[k][m] for k, m in p.members.items()])
        pts = np.concatenate([true_xyz[k][m] for k, m in p.members.items()])
        on_face = ids[ids >= 0]
        if on_face.size < 0.5 * ids.size:
            # smooth (not exactly planar) terrain: allowed only when planar about as the noise
            n, d, _, _ = fit_plane(pts)
            smooth_rms.append(np.sqrt(np.mean((pts @ n + d) ** 2)))
            continue
        vals, cnt = np.unique(on_face, return_counts=True)
        face = faces[int(vals[np.argmax(cnt)])]
        assert face["kind"] != "wall"
        matched.add(face["id"])
        n_true, d_true = np.array(face["normal"]), face["d"]
        n, d, _, mu = fit_plane(pts[ids == face["id"]])
        assert np.degrees(np.arccos(min(1.0, abs(float(n @ n_true))))) < 0.5
        assert abs(float(n_true @ mu + d_true)) < 0.05
        for k in p.strips:
            ang = np.degrees(np.arccos(min(1.0, abs(float(p.stats[k]["normal"] @ n_true)))))
            assert ang < 0.5, (face["id"], k, ang)
        other = (ids >= 0) & (ids != face["id"])
        assert other.mean() < 0.03
        assert np.abs(pts[ids >= 0] @ n_true + d_true).max() < 0.15     # none spans two faces
    assert max(smooth_rms) < 1.6 * noise and np.median(smooth_rms) < noise
    seen = {}
    for k, f in enumerate(pid):
        vals, cnt = np.unique(f[f >= 0], return_counts=True)
        for v, c in zip(vals, cnt):
            if faces[int(v)]["kind"] != "wall" and c >= 50:
                seen[int(v)] = seen.get(int(v), 0) + 1
    candidates = {v for v, n in seen.items() if n >= 2}
    assert len(candidates) >= 20
    assert len(candidates & matched) >= 0.95 * len(candidates)


# --- geometry check -------------------------------------------------------------------------------
def test_geometry_check_flags_flat_only_sets():
    xyz, faces, _ = make_strips(seed=4, flat=True, buildings=(("flat", (10, 10, 30, 30), 6.0, 0.0),
                                                               ("flat", (60, 20, 80, 40), 9.0, 0.0)))
    planes = extract_planes(xyz)
    assert len(planes) == 3
    chk = geometry_check(planes, 2, ["a", "b"])
    assert chk["flat_only"] is True
    assert FLAT_ONLY_WARNING in chk["warnings"][0] and chk["verdict"] == chk["warnings"][0]
    assert chk["slope_classes"]["flat"] == 3 and sum(chk["aspect_sectors"].values()) == 0
    json.dumps(chk)
    text = format_geometry_check(chk)
    assert "pitch and heading bore-sight angles cannot be determined" in text


def test_geometry_check_on_roofs(scene):
    xyz, faces, truth, planes, true = scene
    chk = geometry_check(planes, 3, ["s1", "s2", "s3"])
    assert not chk["flat_only"] and chk["n_planes"] == len(planes)
    assert chk["n_points"] == sum(p.n_points for p in planes)
    assert chk["strip_pairs"] == [{"strips": ["s1", "s2"], "n_planes": len(planes),
                                   "n_points": sum(p.n_points for p in planes),
                                   "n_sloped": sum(p.slope_deg >= 5 for p in planes)}]
    # roofs face N, E, S, W (gables, hips, shed): four sectors, horizontal shifts seen in every direction
    assert {k for k, v in chk["aspect_sectors"].items() if v} == {"N", "E", "S", "W"}
    assert chk["horizontal_observability"]["eigen_ratio"] > 0.3
    assert chk["per_strip"][2]["n_planes"] == 0
    assert any("s3 shares no tie plane" in w for w in chk["warnings"])
    assert sum(chk["slope_histogram_deg"]["counts"]) == len(planes)


def test_geometry_check_one_direction_and_none():
    one = [Plane(plane_id=i, normal=np.array([0.0, np.sin(0.4), np.cos(0.4)]), d=0.0,
                    members={0: np.arange(50), 1: np.arange(50)}) for i in range(4)]
    chk = geometry_check(one, 2)
    assert not chk["flat_only"] and "weakly determined" in chk["verdict"]
    assert chk["horizontal_observability"]["weak_azimuth_deg"] == pytest.approx(90.0, abs=1e-6)
    none = geometry_check([], 2)
    assert "no tie planes" in none["verdict"]


# --- GeoPackage -------------------------------------------------------------------------------------
def _to_crs(frame, crs, pts):
    e, n, h = crs.from_ecef(frame.to_ecef(pts))
    return np.column_stack([e, n, h])


def test_geopackage_written_and_read_back(scene, tmp_path):
    from osgeo import ogr

    xyz, faces, truth, planes, true = scene
    crs = CrsTransformer(EPSG_UTM32)
    path = tmp_path / "planes.gpkg"
    write_planes_gpkg(str(path), planes, FRAME, EPSG_UTM32, ["north", "south"])
    assert [p.name for p in tmp_path.iterdir()] == ["planes.gpkg"]          # no temporary left
    ds = ogr.Open(str(path))
    lyr = ds.GetLayerByName("tie_planes")
    assert ds.GetLayerCount() == 1 and lyr.GetFeatureCount() == len(planes)
    defn = lyr.GetLayerDefn()
    assert [defn.GetFieldDefn(i).GetName() for i in range(defn.GetFieldCount())] == [f for f, _ in GPKG_FIELDS]
    assert lyr.GetSpatialRef().GetAuthorityCode(None) == "32632"
    for feat, p in zip(lyr, planes):
        assert feat["plane_id"] == p.plane_id and feat["n_points"] == p.n_points and feat["n_strips"] == 2
        assert feat["strips"] == "north,south" and feat["source"] == "auto"
        assert [feat["s1"], feat["s2"], feat["s3"], feat["s4"]] == pytest.approx(list(p.normal) + [p.d])
        assert feat["slope_deg"] == pytest.approx(p.slope_deg) and feat["sigma0_m"] == pytest.approx(p.sigma0)
        c = _to_crs(FRAME, crs, xyz[0][p.members[0]].mean(axis=0)[None])[0]
        assert feat.GetGeometryRef().Contains(ogr.CreateGeometryFromWkt(f"POINT ({c[0]} {c[1]})"))
    ds = None
    write_planes_gpkg(str(path), planes[:3], FRAME, EPSG_UTM32)           # replaced, not appended
    ds = ogr.Open(str(path))
    assert ds.GetLayerByName("tie_planes").GetFeatureCount() == 3


# --- control planes -------------------------------------------------------------------------------
def test_control_planes_from_json_and_csv(scene, tmp_path):
    xyz, faces, truth, planes, true = scene
    crs = CrsTransformer(EPSG_UTM32)
    n_flat, d_flat = true[8]                       # the flat roof at (70..80, 10..20)
    ecef_n = FRAME.r_l2e @ n_flat
    p0 = FRAME.to_ecef((-d_flat * n_flat)[None])[0]
    corners = np.array([[71, 11], [79, 11], [79, 19], [71, 19]], float)
    z = -(d_flat + corners @ n_flat[:2]) / n_flat[2]
    fp_crs = _to_crs(FRAME, crs, np.column_stack([corners, z]))[:, :2]
    shed = np.array([[16, 41], [26, 41], [26, 49], [16, 49.0]])
    sz = height(shed[:, 0], shed[:, 1])[0]
    shed_crs = _to_crs(FRAME, crs, np.column_stack([shed, sz]))
    doc = {"frame": "ecef", "planes": [
        {"id": "flat roof", "normal": list(-ecef_n), "d": float(ecef_n @ p0), "sigma_angle_deg": 0.01,
         "sigma_d_m": 0.01, "footprint": fp_crs.tolist()},
        {"id": "shed", "points": shed_crs.tolist(), "sigma_m": 0.02, "fixed": True},
        {"id": "local", "frame": "local", "normal": [0, 0, 1], "d": -5.0, "fixed": True}]}
    path = tmp_path / "control.json"
    path.write_text(json.dumps(doc))
    ctl = read_control_planes(str(path), FRAME, EPSG_UTM32)
    assert [c.source for c in ctl] == ["control"] * 3 and [c.name for c in ctl] == ["flat roof", "shed", "local"]
    assert ctl[0].normal == pytest.approx(n_flat, abs=1e-9) and ctl[0].d == pytest.approx(d_flat, abs=1e-6)
    assert ctl[0].control["fixed"] is False and ctl[0].control["sigma_angle"] == pytest.approx(np.radians(0.01))
    assert ctl[0].footprint == pytest.approx(corners, abs=1e-3)
    n_shed, d_shed = true[11]
    assert ctl[1].normal == pytest.approx(n_shed, abs=1e-6) and ctl[1].d == pytest.approx(d_shed, abs=1e-4)
    assert ctl[1].control["fixed"] is True and ctl[1].control["sigma_d"] == pytest.approx(0.01)
    assert ctl[2].normal == pytest.approx([0, 0, 1]) and ctl[2].d == pytest.approx(-5.0)
    with open(tmp_path / "control.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "x", "y", "z", "sigma_m"])
        for row in shed_crs:
            w.writerow(["shed"] + list(row) + [0.02])
    csv_ctl = read_control_planes(str(tmp_path / "control.csv"), FRAME, EPSG_UTM32, fixed=False)
    assert csv_ctl[0].normal == pytest.approx(ctl[1].normal) and csv_ctl[0].control["fixed"] is False
    # points on them, from both strips; strip 1's offset is seen against the known plane
    xy_crs = [_to_crs(FRAME, crs, x)[:, :2] for x in xyz]
    att = attach_control(ctl[:2], xyz, xy_crs=xy_crs)
    assert [c.strips for c in att] == [[0, 1], [0, 1]]
    for c, face in zip(att, (8, 11)):
        assert (faces[0][c.members[0]] == face).all()
        assert abs(c.stats[0]["offset_m"]) < 0.01
        c0 = xyz[0][c.members[0]].mean(axis=0)
        assert c.stats[1]["offset_m"] == pytest.approx(float(c.normal @ (moved(c0) - c0)), abs=0.03)
    assert att[0].normal == pytest.approx(ctl[0].normal)
    # combined with the automatic planes: the control planes replace the auto planes of those roofs
    both = combine_planes(xyz, att, planes)
    assert len(both) == len(planes) and [p.plane_id for p in both] == list(range(1, len(both) + 1))
    assert [p.source for p in both[:2]] == ["control", "control"]


class _Said(Progress):
    """A progress sink keeping its info lines."""

    def __init__(self, lines):
        super().__init__()
        self.lines = lines

    def log(self, message):
        self.lines.append(message)


def test_control_points_hold_the_strips_surface_at_their_height(scene, tmp_path):
    """A control point (a GCP: one surveyed point on flat ground, a CSV id of one row or a
    JSON "point") takes the strips' points within its radius on one plane: the plane's tilt
    from them, its height through the point; it is weighted, never fixed."""
    xyz, faces, truth, planes, true = scene
    crs = CrsTransformer(EPSG_UTM32)
    n_flat, d_flat = true[8]                       # the flat roof at (70..80, 10..20)
    at = np.array([75.0, 15.0])
    gcp = _to_crs(FRAME, crs, np.array([[*at, -(d_flat + at @ n_flat[:2]) / n_flat[2]]]))[0]
    with open(tmp_path / "gcp.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "x", "y", "z", "sigma_m", "radius_m"])
        w.writerow(["G1", *gcp, 0.02, 4.0])
    ctl = read_control_planes(str(tmp_path / "gcp.csv"), FRAME, EPSG_UTM32)
    assert len(ctl) == 1 and ctl[0].name == "G1" and ctl[0].source == "control"
    c = ctl[0].control
    assert c["point"] is True and c["fixed"] is False and c["sigma_angle"] is None
    assert c["sigma_d"] == pytest.approx(0.02) and c["radius_m"] == pytest.approx(4.0)
    assert c["centroid"][:2] == pytest.approx(at, abs=1e-6)
    assert np.linalg.norm(ctl[0].footprint - at, axis=1) == pytest.approx(np.full(24, 4.0))
    att = attach_control(ctl, xyz)
    assert len(att) == 1 and att[0].strips == [0, 1]
    for k in (0, 1):
        idx = att[0].members[k]
        assert (faces[k][idx] == 8).all() and idx.size >= 30
        assert np.linalg.norm(xyz[k][idx, :2] - at, axis=1).max() <= 4.0
    # the tilt is the strips' (roof 8's), the height the surveyed point's
    assert att[0].normal == pytest.approx(n_flat, abs=2e-3)
    assert float(att[0].normal @ c["centroid"] + att[0].d) == pytest.approx(0.0, abs=1e-9)
    assert abs(att[0].stats[0]["offset_m"]) < 0.01
    # JSON, and a "points" entry of one row, read the same
    (tmp_path / "gcp.json").write_text(json.dumps([{"id": "G1", "point": list(gcp), "sigma_m": 0.02, "radius_m": 4.0},
                                                   {"id": "G2", "points": [list(gcp)]}]))
    js = read_control_planes(str(tmp_path / "gcp.json"), FRAME, EPSG_UTM32)
    assert js[0].control["centroid"] == pytest.approx(c["centroid"]) and js[1].control["point"] is True
    assert js[1].control["radius_m"] == pytest.approx(3.0) and js[1].control["sigma_d"] == pytest.approx(0.01)
    # a point where no flat ground lies within its radius is left out, said by name
    said = []
    away = _to_crs(FRAME, crs, np.array([[75.0, 15.0, 60.0]]))[0]
    (tmp_path / "far.json").write_text(json.dumps([{"id": "G1", "point": list(gcp)}, {"id": "high", "point": list(away)}]))
    kept = attach_control(read_control_planes(str(tmp_path / "far.json"), FRAME, EPSG_UTM32), xyz,
                          progress=_Said(said))
    assert [k.name for k in kept] == ["G1"] and any("'high'" in m for m in said)


def test_control_files_are_read_as_survey_software_writes_them(tmp_path):
    """GCP lists as surveyors hand them over: other column names (units in brackets), another
    column order (northing first), semicolons with decimal commas, tabs, spaces and comments in
    a .txt; one reading each. A file without a header line is refused, not guessed."""
    e, n, h = 500123.25, 5250456.5, 412.75
    canon = tmp_path / "canon.csv"
    canon.write_text(f"id,x,y,z,sigma_m\nG1,{e},{n},{h},0.02\n")
    want = read_control_planes(str(canon), FRAME, EPSG_UTM32)[0].control
    files = {
        "names.csv": f"Name,Easting (m),Northing (m),Elevation (m),Accuracy\nG1,{e},{n},{h},0.02\n",
        "order.csv": f"point,northing,easting,h,sigma\nG1,{n},{e},{h},0.02\n",
        "semicolon.csv": f"Point ID;East;North;Height;Sigma\nG1;{str(e).replace('.', ',')};"
                         f"{str(n).replace('.', ',')};{str(h).replace('.', ',')};0,02\n",
        "tabs.txt": f"id\tx\ty\tz\tsigma_m\nG1\t{e}\t{n}\t{h}\t0.02\n",
        "spaces.txt": f"# GCPs, ETRS89 / UTM 32N, ellipsoidal heights\nID   X   Y   Z  SIGMA_M\n\nG1  {e}  {n}  {h}  0.02\n",
    }
    for name, text in files.items():
        (tmp_path / name).write_text(text)
        got = read_control_planes(str(tmp_path / name), FRAME, EPSG_UTM32)
        assert len(got) == 1 and got[0].name == "G1", name
        assert got[0].control["centroid"] == pytest.approx(want["centroid"], abs=1e-6), name
        assert got[0].control["sigma_d"] == pytest.approx(0.02), name
    (tmp_path / "bare.csv").write_text(f"G1,{e},{n},{h}\nG2,{e + 5},{n},{h}\n")
    with pytest.raises(InputError, match="first line holds numbers, not column names.*id,x,y,z"):
        read_control_planes(str(tmp_path / "bare.csv"), FRAME, EPSG_UTM32)
    (tmp_path / "nox.csv").write_text(f"id,lat,lon,z\nG1,47.4,8.5,{h}\n")
    with pytest.raises(InputError, match=r"no column for x, y in the header \['id', 'lat', 'lon', 'z'\]"):
        read_control_planes(str(tmp_path / "nox.csv"), FRAME, EPSG_UTM32)
    (tmp_path / "word.csv").write_text(f"Name,Easting,Northing,Elevation (m)\nG1,{e},{n},{h}\nG2,{e},{n},abc\n")
    with pytest.raises(InputError, match=r"line 3: Elevation \(m\) is 'abc', not a number"):
        read_control_planes(str(tmp_path / "word.csv"), FRAME, EPSG_UTM32)
    (tmp_path / "short.csv").write_text(f"id,x,y,z\nG1,{e},{n}\n")
    with pytest.raises(InputError, match="line 2: 3 fields, the header names 4"):
        read_control_planes(str(tmp_path / "short.csv"), FRAME, EPSG_UTM32)


def test_many_polygons_find_the_same_points_through_the_sorted_search(monkeypatch):
    """From SORTED_SEARCH_MIN_POLYGONS on, a strip's points are searched in their order in x:
    the same points for every control as the box-by-box search, in either coordinate set, and
    for polygons with holes; NaN rows (points outside the trajectory) never among them."""
    from plugin.core.planes import control as ctl_mod
    from plugin.core.planes import regions

    rng = np.random.default_rng(5)
    xyz = [np.column_stack([rng.uniform(0, 500, n), rng.uniform(0, 200, n), rng.normal(0, 0.1, n)])
           for n in (20_000, 15_000)]
    xyz[1][::97] = np.nan
    crs_xy = [x[:, :2] + [400_000.0, 5_000_000.0] for x in xyz]
    rings = [ctl_mod._disc(rng.uniform([0, 0, 0], [500, 200, 0]), rng.uniform(2, 12)) for _ in range(10)]
    rings += [np.array([[10, 10], [60, 12], [40, 70.0]]) + [400_000.0, 5_000_000.0]]
    use_crs = [False] * 10 + [True]
    holed = [np.array([[100, 50], [200, 50], [200, 150], [100, 150.0]]),
             np.array([[130, 80], [170, 80], [170, 120], [130, 120.0]])]
    ok = np.isfinite(xyz[1]).all(axis=1)
    monkeypatch.setattr(regions, "SORTED_SEARCH_MIN_POLYGONS", 10 ** 6)
    boxes = ctl_mod._inside(rings, use_crs, xyz, crs_xy)
    plain = regions.points_in_polygons(xyz[1][:, :2], [holed, [rings[0]]], ok)
    monkeypatch.setattr(regions, "SORTED_SEARCH_MIN_POLYGONS", 1)
    sorted_ = ctl_mod._inside(rings, use_crs, xyz, crs_xy)
    assert sum(v.size for b in boxes for v in b.values()) > 500
    for a, b in zip(boxes, sorted_):
        assert set(a) == set(b) == {0, 1}
        for k in a:
            assert np.array_equal(a[k], b[k]) and np.isfinite(xyz[k][b[k]]).all()
    both = regions.points_in_polygons(xyz[1][:, :2], [holed, [rings[0]]], ok)
    assert all(np.array_equal(u, v) for u, v in zip(plain, both)) and plain[0].size > 1000
    inner = (np.abs(xyz[1][plain[0], 0] - 150) < 20) & (np.abs(xyz[1][plain[0], 1] - 100) < 20)
    assert not inner.any()                                           # the hole holds none


def test_control_point_errors_are_named(tmp_path):
    bad = {"two rows": ({"id": "p", "points": [[0, 0, 0], [1, 1, 1]]}, "control plane 'p'.*or one: a control point"),
           "not xyz": ({"id": "q", "point": [1.0, 2.0]}, "control point 'q'.*three finite numbers"),
           "radius": ({"id": "r", "point": [1.0, 2.0, 3.0], "radius_m": 0}, "control point 'r'.*radius_m must be > 0"),
           "sigma": ({"id": "s", "point": [1.0, 2.0, 3.0], "sigma_m": -1}, "control point 's'.*sigma_m must be > 0"),
           "fixed": ({"id": "f", "point": [1.0, 2.0, 3.0], "fixed": True}, "control point 'f'.*cannot be held fixed")}
    for key, (entry, text) in bad.items():
        path = tmp_path / f"{key.replace(' ', '_')}.json"
        path.write_text(json.dumps([entry]))
        with pytest.raises(InputError, match=text):
            read_control_planes(str(path), FRAME, EPSG_UTM32)
    ok = tmp_path / "ok.json"
    ok.write_text(json.dumps([{"id": "g", "point": [500000.0, 5500000.0, 100.0]}]))
    with pytest.raises(InputError, match="cannot be held fixed"):        # control_mode "fixed"
        read_control_planes(str(ok), FRAME, EPSG_UTM32, fixed=True)


def test_control_in_degrees_is_named(scene, tmp_path):
    """GCPs given as longitude and latitude while the strips are in UTM: none meets the strips,
    and the refusal says that they look like degrees and what to give instead."""
    xyz = scene[0]
    (tmp_path / "gcp.csv").write_text("name,x,y,z\nG1,8.5003,47.4002,412.0\nG2,8.5008,47.4001,413.5\n")
    with pytest.raises(GeometryError, match=r"look like longitude and latitude in degrees.*strips' CRS is projected"):
        attach_control(read_control_planes(str(tmp_path / "gcp.csv"), FRAME, EPSG_UTM32), xyz)


def test_control_in_another_height_system_is_named(scene, tmp_path):
    """Surveyed heights 47.5 m off the strips' (orthometric against ellipsoidal, the geoid's
    undulation here): no control plane has points near it, and the refusal says that the strips
    lie that far below every one of them alike and what to check."""
    xyz, _faces, _truth, _planes, true = scene
    crs = CrsTransformer(EPSG_UTM32)
    surveys = []
    for face, (x0, y0) in ((8, (71.0, 11.0)), (11, (17.0, 42.0))):
        n, d = true[face]
        xy = np.array([[x0, y0], [x0 + 8, y0], [x0 + 8, y0 + 6], [x0, y0 + 6]])
        z = -(d + xy @ n[:2]) / n[2]
        pts = _to_crs(FRAME, crs, np.column_stack([xy, z]))
        surveys.append({"id": f"roof {face}", "points": (pts + [0.0, 0.0, 47.5]).tolist(), "sigma_m": 0.01})
    path = tmp_path / "control.json"
    path.write_text(json.dumps(surveys))
    ctl = read_control_planes(str(path), FRAME, EPSG_UTM32)
    with pytest.raises(GeometryError) as err:
        attach_control(ctl, xyz)
    text = str(err.value)
    assert "'roof 8'" in text and "'roof 11'" in text
    said = [float(v) for v in re.findall(r"lie ([0-9.]+) m below it \(median, vertically\)", text)]
    assert len(said) == 2 and said == pytest.approx([47.5, 47.5], abs=0.1)
    assert text.index("height system") < text.index("'roof 8'")          # what to check first
    assert "about 47.5 m below every one of these control planes" in text and "height system" in text


def test_control_plane_errors_are_named(tmp_path):
    bad = {"collinear": {"id": "c", "points": [[0, 0, 0], [1, 1, 1], [2, 2, 2]]},
           "sigma": {"id": "s", "normal": [0, 0, 1], "d": 1.0},
           "neither": {"id": "x"}}
    for key, entry in bad.items():
        path = tmp_path / f"{key}.json"
        path.write_text(json.dumps([entry]))
        with pytest.raises(InputError, match=f"control plane '{entry['id']}'"):
            read_control_planes(str(path), FRAME, EPSG_UTM32)
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(InputError, match="not valid JSON"):
        read_control_planes(str(tmp_path / "broken.json"), FRAME, EPSG_UTM32)
    with pytest.raises(InputError, match="no such"):
        read_control_planes(str(tmp_path / "missing.json"), FRAME, EPSG_UTM32)


# --- the planes command ---------------------------------------------------------------------------
def test_planes_command_writes_the_layer_and_prints_the_check(tmp_path, capsys):
    from osgeo import ogr

    from plugin import cli
    from plugin.core.io import las as lasio

    crs = CrsTransformer(EPSG_UTM32)
    xyz, faces, _ = make_strips(seed=6, density=2.5)
    src = tmp_path / "in"
    src.mkdir()
    paths = []
    for k, x in enumerate(xyz):
        c = _to_crs(FRAME, crs, x)
        p = src / f"s{k}.las"
        lasio.write_las(str(p), c[:, 0], c[:, 1], c[:, 2], np.linspace(1000.0, 1100.0, len(c)),
                        crs_wkt=crs.wkt)
        paths.append(str(p))
    out = tmp_path / "out"
    argv = ["planes", "--strips", *paths, "--out", str(out), "--quiet"]
    assert cli.main(argv) == 0
    printed = capsys.readouterr()
    ds = ogr.Open(str(out / "planes.gpkg"))
    n = ds.GetLayerByName("tie_planes").GetFeatureCount()
    assert n >= 14 and f"{n} tie planes -> {out / 'planes.gpkg'}" in printed.out
    assert "verdict: good" in printed.out and "s0 / s1" in printed.out and "default for every point" in printed.out
    assert cli.main(argv) == 2 and "--overwrite" in capsys.readouterr().err
    # the same through the pipeline's entry point, with a planes setting from the config
    from plugin.workflow import pipeline

    res = pipeline.run({"command": "planes", "strips": paths, "out": str(tmp_path / "out2"),
                        "planes": {"min_points": 40}})
    assert res["n_planes"] <= n and res["geometry_check"]["n_planes"] == res["n_planes"]
    json.dumps(res)


def test_a_ground_control_point_on_a_real_strip_in_feet(tmp_path):
    """PDAL's autzen_trim (a real airborne strip, read in place; Oregon Lambert in international
    feet, heights in feet): a GCP surveyed in the file's own units at the flattest open spot
    holds the strip's points within 3 m (metres: frame L) on one level plane through it; the
    same point 1 m higher lies 1 m off, in metres."""
    from plugin.core.geo.crs import CrsTransformer
    from plugin.core.io.las import read_strips
    from plugin.workflow.stages import strips_frame
    from tests.io.test_corpus import corpus_file

    strip = read_strips([corpus_file("las/autzen_trim.las")])[0]
    crs = CrsTransformer(strip.crs_wkt)
    frame = strips_frame([strip], crs)
    xyz = frame.from_ecef(crs.to_ecef(strip.x, strip.y, strip.z))
    # the flattest well-filled 20 ft cell of the file: its centre, at the median height there
    cell = np.floor(np.column_stack([strip.x, strip.y]) / 20.0).astype(np.int64)
    keys, inv, count = np.unique(cell, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    spread = np.full(keys.shape[0], np.inf)
    for c in np.flatnonzero(count >= 40):
        spread[c] = np.std(strip.z[inv == c])
    best = int(np.argmin(spread))
    assert spread[best] < 0.3                                         # feet: a flat spot exists
    at = (keys[best] + 0.5) * 20.0
    z = float(np.median(strip.z[inv == best]))
    rows = [("G1", at[0], at[1], z), ("G1up", at[0], at[1], z + 1.0 / 0.3048)]
    for name, x, y, h in rows:
        (tmp_path / f"{name}.csv").write_text(f"Name,Easting (ft),Northing (ft),Elevation (ft)\n{name},{x},{y},{h}\n")
    got = {}
    for name, *_ in rows:
        ctl = read_control_planes(str(tmp_path / f"{name}.csv"), frame, strip.crs_wkt)
        got[name] = attach_control(ctl, [xyz])[0]
    g = got["G1"]
    assert g.strips == [0] and g.members[0].size >= 30 and g.control["radius_m"] == pytest.approx(3.0)
    assert np.hypot(*(xyz[g.members[0], :2] - g.control["centroid"][:2]).T).max() <= 3.0
    assert g.normal[2] > np.cos(np.radians(3.0))                    # level ground
    assert abs(g.stats[0]["offset_m"]) < 0.1 and g.sigma0 < 0.1       # metres
    assert got["G1up"].stats[0]["offset_m"] == pytest.approx(g.stats[0]["offset_m"] - 1.0, abs=0.01)
