"""Tie planes from user polygons (GeoPackage / GeoJSON / shapefile, any CRS) with robust fits,
and the messages for polygons that cannot give a plane."""

import numpy as np
import pytest

from plugin.core.errors import GeometryError, InputError
from plugin.core.geo.crs import CrsTransformer
from plugin.core.geo.frames import LocalFrame
from plugin.core.planes.regions import planes_from_regions, points_in_polygon, robust_plane_fit

FRAME = LocalFrame(np.radians(47.4), np.radians(8.5), 400.0)
UTM = "EPSG:32632"
ROOF_N = np.array([0.0, np.sin(np.radians(25.0)), np.cos(np.radians(25.0))])   # faces north, 25 deg
ROOF_D = -float(ROOF_N @ [40.0, 30.0, 8.0])
CHIMNEY = (41.0, 31.0, 42.0, 32.0)                                            # 1 m x 1 m, 1.5 m high


def surface(x, y):
    """Ground at 0 with a north-facing roof over (30..50, 25..35) and a chimney on it."""
    roof = (x >= 30) & (x < 50) & (y >= 25) & (y < 35)
    z = np.where(roof, -(ROOF_D + ROOF_N[0] * x + ROOF_N[1] * y) / ROOF_N[2], 0.0)
    chim = (x >= CHIMNEY[0]) & (x < CHIMNEY[2]) & (y >= CHIMNEY[1]) & (y < CHIMNEY[3])
    return np.where(chim, z + 1.5, z), roof & ~chim, chim


def to_crs(pts, crs):
    e, n, h = crs.from_ecef(FRAME.to_ecef(pts))
    return np.column_stack([e, n, h])


@pytest.fixture(scope="module")
def strips():
    rng = np.random.default_rng(7)
    crs = CrsTransformer(UTM)
    out = {"xyz": [], "crs_xyz": [], "roof": [], "chimney": [], "crs": crs}
    for k, shift in enumerate(([0.0, 0.0, 0.0], [0.5, -0.4, 0.3])):
        n = 12000
        x, y = rng.uniform(0, 80, n), rng.uniform(0, 60, n)
        z, roof, chim = surface(x, y)
        p = np.column_stack([x, y, z]) + rng.normal(size=(n, 3)) * [0.02, 0.02, 0.025] + shift
        out["xyz"].append(p)
        out["crs_xyz"].append(to_crs(p, crs))
        out["roof"].append(roof)
        out["chimney"].append(chim)
    return out


def _polygon_layer(path, driver, srs_code, polygons, names=None, geom_type=None):
    """Write polygons (list of ring lists in the layer CRS) with OGR."""
    from osgeo import ogr, osr

    drv = ogr.GetDriverByName(driver)
    ds = drv.CreateDataSource(str(path))
    srs = osr.SpatialReference()
    srs.ImportFromEPSG(srs_code)
    lyr = ds.CreateLayer("regions", srs, geom_type or ogr.wkbPolygon)
    lyr.CreateField(ogr.FieldDefn("name", ogr.OFTString))
    for i, rings in enumerate(polygons):
        f = ogr.Feature(lyr.GetLayerDefn())
        if names:
            f.SetField("name", names[i])
        if isinstance(rings, str):
            f.SetGeometry(ogr.CreateGeometryFromWkt(rings))
        else:
            poly = ogr.Geometry(ogr.wkbPolygon)
            for ring in rings:
                r = ogr.Geometry(ogr.wkbLinearRing)
                for x, y in list(ring) + [ring[0]]:
                    r.AddPoint_2D(float(x), float(y))
                poly.AddGeometry(r)
            f.SetGeometry(poly)
        lyr.CreateFeature(f)
    ds = None


def _ring_crs(corners_l, crs, geographic=False):
    pts = np.column_stack([corners_l, np.zeros(len(corners_l))])
    if geographic:
        lat, lon, _ = __import__("plugin.core.geo.ellipsoid", fromlist=["x"]).ecef_to_geodetic(FRAME.to_ecef(pts))
        return np.column_stack([np.degrees(lon), np.degrees(lat)])
    return to_crs(pts, crs)[:, :2]


ROOF_RING = np.array([[31.0, 26.0], [49.0, 26.0], [49.0, 34.0], [31.0, 34.0]])


def _xy(strips):
    return [c[:, :2] for c in strips["crs_xyz"]]


def test_point_in_polygon_with_holes_and_parts_matches_ogr():
    from osgeo import ogr

    rng = np.random.default_rng(1)
    outer = np.array([[0, 0], [10, 0], [10, 10], [5, 14], [0, 10.0]])
    hole = np.array([[3, 3], [7, 3], [7, 7], [3, 7.0]])
    part2 = np.array([[20, 0], [25, 0], [22, 4.0]])
    xy = rng.uniform(-2, 27, (4000, 2))
    got = points_in_polygon(xy, [outer, hole, part2])
    wkt = ("MULTIPOLYGON (((0 0,10 0,10 10,5 14,0 10,0 0),(3 3,7 3,7 7,3 7,3 3)),((20 0,25 0,22 4,20 0)))")
    g = ogr.CreateGeometryFromWkt(wkt)
    want = np.array([g.Contains(ogr.CreateGeometryFromWkt(f"POINT ({x} {y})")) for x, y in xy])
    assert np.array_equal(got, want) and 500 < got.sum() < 3500


def test_robust_fit_rejects_a_third_of_outliers():
    rng = np.random.default_rng(2)
    n = 600
    xy = rng.uniform(0, 10, (n, 2))
    z = 0.3 * xy[:, 0] - 0.1 * xy[:, 1] + 2 + rng.normal(0, 0.02, n)
    bad = rng.random(n) < 0.33
    z[bad] += rng.uniform(0.5, 3.0, bad.sum())
    inl, normal, d, s0 = robust_plane_fit(np.column_stack([xy, z]))
    true_n = np.array([-0.3, 0.1, 1.0]) / np.linalg.norm([-0.3, 0.1, 1.0])
    assert np.degrees(np.arccos(abs(normal @ true_n))) < 0.3
    assert not inl[bad].any() and inl[~bad].mean() > 0.98 and s0 < 0.03


def test_region_in_the_strip_crs_gives_the_roof_plane_without_the_chimney(strips, tmp_path):
    path = tmp_path / "regions.gpkg"
    _polygon_layer(path, "GPKG", 32632, [[_ring_crs(ROOF_RING, strips["crs"])]], names=["roof A"])
    planes = planes_from_regions(str(path), strips["xyz"], _xy(strips), UTM)
    assert len(planes) == 1
    p = planes[0]
    assert p.source == "region" and "roof A" in p.name and p.strips == [0, 1]
    for k in (0, 1):
        idx = p.members[k]
        assert not strips["chimney"][k][idx].any()                       # chimney points rejected
        inside = strips["roof"][k] & points_in_polygon(strips["crs_xyz"][k][:, :2],
                                                          [_ring_crs(ROOF_RING, strips["crs"])])
        assert np.isin(np.flatnonzero(inside), idx).mean() > 0.98       # and almost every roof point kept
        st = p.stats[k]
        assert np.degrees(np.arccos(abs(float(st["normal"] @ ROOF_N)))) < 0.5
        assert st["sigma0"] < 0.035
    c0 = strips["xyz"][0][p.members[0]].mean(axis=0)
    assert abs(float(p.stats[0]["normal"] @ c0 + p.stats[0]["d"])) < 1e-9
    assert abs(float(ROOF_N @ c0 + ROOF_D)) < 0.05                        # strip 0's plane is the roof
    off = p.stats[1]["offset_m"] - p.stats[0]["offset_m"]
    assert off == pytest.approx(float(ROOF_N @ [0.5, -0.4, 0.3]), abs=0.02)


def test_region_from_geojson_in_wgs84_and_a_height_range(strips, tmp_path):
    path = tmp_path / "regions.geojson"
    ring = _ring_crs(ROOF_RING, strips["crs"], geographic=True)
    _polygon_layer(path, "GeoJSON", 4326, [[ring]], names=["roof B"])
    z = [c[:, 2] for c in strips["crs_xyz"]]
    h_roof = to_crs(np.array([[40.0, 30.0, 8.0]]), strips["crs"])[0, 2]
    planes = planes_from_regions(str(path), strips["xyz"], _xy(strips), UTM,
                                    height_range=(h_roof - 3.0, h_roof + 0.5), z_crs=z)
    p = planes[0]
    assert np.degrees(np.arccos(abs(float(p.stats[0]["normal"] @ ROOF_N)))) < 0.5
    for k in (0, 1):
        assert (z[k][p.members[k]] <= h_roof + 0.5).all() and (z[k][p.members[k]] >= h_roof - 3.0).all()
        assert not strips["chimney"][k][p.members[k]].any()
    # a height range that takes only the ground keeps it out: that polygon then holds too few
    with pytest.raises(GeometryError, match="between heights"):
        planes_from_regions(str(path), strips["xyz"], _xy(strips), UTM, height_range=(h_roof + 5, h_roof + 9),
                               z_crs=z)


def test_polygons_that_give_no_plane_are_named(strips, tmp_path):
    crs = strips["crs"]
    gap = np.array([[10, 10], [10.05, 10], [10.05, 10.05], [10, 10.05]])          # 5 cm square: no points
    tiny = np.array([[60, 50], [62, 50], [62, 52], [60, 52]])                     # ~20 points in two strips
    far = np.array([[900, 900], [910, 900], [910, 910], [900, 910]])
    path = tmp_path / "bad.gpkg"
    _polygon_layer(path, "GPKG", 32632, [[_ring_crs(r, crs)] for r in (ROOF_RING, gap, tiny, far)],
                   names=["good", "gap", "tiny", "far away"])
    with pytest.raises(GeometryError) as err:
        planes_from_regions(str(path), strips["xyz"], _xy(strips), UTM, strip_names=["north", "south"])
    msg = str(err.value)
    assert msg.startswith("bad.gpkg: ")
    assert "polygon fid 2 (name 'gap') holds no points of any strip" in msg
    assert "polygon fid 3 (name 'tiny') holds too few points" in msg and "north " in msg and "south " in msg
    assert "planes.min_points = 30" in msg
    assert "polygon fid 4 (name 'far away') lies outside every strip (the strips cover x" in msg
    assert "'good'" not in msg


def test_regions_file_errors(strips, tmp_path):
    from osgeo import ogr

    with pytest.raises(InputError, match="no such regions file"):
        planes_from_regions(str(tmp_path / "none.gpkg"), strips["xyz"], _xy(strips), UTM)
    (tmp_path / "junk.gpkg").write_bytes(b"not a geopackage")
    with pytest.raises(InputError, match="not a vector file"):
        planes_from_regions(str(tmp_path / "junk.gpkg"), strips["xyz"], _xy(strips), UTM)
    path = tmp_path / "points.gpkg"
    _polygon_layer(path, "GPKG", 32632, ["POINT (1 2)"], geom_type=ogr.wkbPoint)
    with pytest.raises(InputError, match="is a POINT, not a polygon"):
        planes_from_regions(str(path), strips["xyz"], _xy(strips), UTM)


def test_shapefile_without_crs_is_taken_in_the_strip_crs(strips, tmp_path):
    from osgeo import ogr

    path = tmp_path / "roof.shp"
    drv = ogr.GetDriverByName("ESRI Shapefile")
    ds = drv.CreateDataSource(str(path))
    lyr = ds.CreateLayer("roof", None, ogr.wkbPolygon)
    ring = _ring_crs(ROOF_RING, strips["crs"])
    wkt = "POLYGON ((" + ",".join(f"{x} {y}" for x, y in list(ring) + [ring[0]]) + "))"
    f = ogr.Feature(lyr.GetLayerDefn())
    f.SetGeometry(ogr.CreateGeometryFromWkt(wkt))
    lyr.CreateFeature(f)
    ds = None
    planes = planes_from_regions(str(path), strips["xyz"], _xy(strips), UTM)
    assert len(planes) == 1 and planes[0].name == "fid 0"
    assert np.degrees(np.arccos(abs(float(planes[0].stats[1]["normal"] @ ROOF_N)))) < 0.5
