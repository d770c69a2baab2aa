"""The fast CRS paths: pyproj against osr, the tiles' polynomial models against PROJ, the
one-iteration ecef_to_geodetic against an exact inversion."""

import numpy as np
import pytest

from plugin.core.geo import crs as crs_module
from plugin.core.geo.crs import _TILE_SCAN_MAX, TILE_TOLERANCE_M, CrsTransformer, _wrap
from plugin.core.geo.ellipsoid import WGS84_A, ecef_to_geodetic, geodetic_to_ecef

# (CRS, lon, lat in degrees of the area tested): UTM, a Lambert conformal conic on another
# datum, a geographic CRS (degrees as coordinates) and a compound CRS (EGM96 heights: the geoid
# grid egm96_15.gtx of Debian's proj-data)
CASES = [("EPSG:32632", 9.5, 47.2), ("EPSG:2154", 2.5, 46.5), ("EPSG:4258", 10.0, 51.0),
         ("EPSG:32632+5773", 9.5, 47.2)]


def _area(crs_def, lon0, lat0, n, rng, half_m=3000.0):
    """Points (x, y) of the CRS within half_m metres of (lon0, lat0), and their lat/lon."""
    lat = np.radians(lat0) + rng.uniform(-1, 1, n) * half_m / WGS84_A
    lon = np.radians(lon0) + rng.uniform(-1, 1, n) * half_m / (WGS84_A * np.cos(np.radians(lat0)))
    x, y = CrsTransformer(crs_def, backend="osr").from_geodetic(lat, lon)
    return x, y, lat, lon


def _metres(crs, dlat, dlon, lat):
    """Horizontal distance (m) of latitude/longitude differences (radians)."""
    return np.hypot(dlat, dlon * np.cos(lat)) * WGS84_A


@pytest.fixture
def pyproj_always(monkeypatch):
    """Every call of an "auto" transformer through pyproj, however few its points."""
    pytest.importorskip("pyproj")
    monkeypatch.setattr(crs_module, "PYPROJ_MIN_POINTS", 1)


@pytest.mark.parametrize("crs_def,lon0,lat0", CASES)
def test_pyproj_and_osr_agree_far_below_a_tenth_of_a_millimetre(crs_def, lon0, lat0, pyproj_always):
    rng = np.random.default_rng(1)
    fast, slow = CrsTransformer(crs_def), CrsTransformer(crs_def, backend="osr")
    assert fast.backend == "pyproj" and slow.backend == "osr"
    assert fast.wkt == slow.wkt and fast.warning == slow.warning
    x, y, lat, lon = _area(crs_def, lon0, lat0, 5000, rng, half_m=50_000.0)
    la_f, lo_f = fast.to_geodetic(x, y)
    la_s, lo_s = slow.to_geodetic(x, y)
    assert _metres(fast, la_f - la_s, lo_f - lo_s, la_s).max() < 1e-6
    assert _metres(fast, la_f - lat, lo_f - lon, lat).max() < 1e-6   # the way back is the way there
    xf, yf = fast.from_geodetic(lat, lon)
    assert np.hypot(xf - x, yf - y).max() * fast.unit_m < 1e-6
    h = rng.uniform(-50.0, 3000.0, x.size)
    if fast.vertical_name != "ellipsoidal":   # orthometric: the heights of the round trip are the CRS's
        h = fast.crs_height(lat, lon, h)
    p_f, p_s = fast.to_ecef(x, y, h), slow.to_ecef(x, y, h)
    assert np.linalg.norm(p_f - p_s, axis=1).max() < 1e-6
    e_f, n_f, h_f = fast.from_ecef(p_s)
    e_s, n_s, h_s = slow.from_ecef(p_s)
    assert np.hypot(e_f - e_s, n_f - n_s).max() * fast.unit_m < 1e-6 and np.abs(h_f - h_s).max() < 1e-6
    assert np.abs(h_f - h).max() < 1e-6


def test_a_point_goes_through_the_same_proj_in_a_small_call_and_a_large_one():
    """Calls of fewer than PYPROJ_MIN_POINTS points go through osr, larger ones through pyproj
    (when it runs GDAL's PROJ): the same bits either way, so a point's result does not depend
    on how many are transformed with it."""
    pytest.importorskip("pyproj")
    rng = np.random.default_rng(5)
    n = crs_module.PYPROJ_MIN_POINTS
    for crs_def, lon0, lat0 in CASES[:3]:
        crs = CrsTransformer(crs_def)
        x, y, lat, lon = _area(crs_def, lon0, lat0, n, rng, half_m=20_000.0)
        big = crs.to_geodetic(x, y)
        small = [np.concatenate(v) for v in zip(*(crs.to_geodetic(x[k::4], y[k::4]) for k in range(4)))]
        order = np.argsort(np.concatenate([np.arange(k, n, 4) for k in range(4)]))
        assert all(np.array_equal(b, s[order]) for b, s in zip(big, small))
        big, small = crs.from_geodetic(lat, lon), crs.from_geodetic(lat[:10], lon[:10])
        assert all(np.array_equal(b[:10], s) for b, s in zip(big, small))
    assert crs.backend == "pyproj"


def test_backend_choice_and_units():
    assert CrsTransformer("EPSG:32632", backend="osr").backend == "osr"
    with pytest.raises(ValueError, match="backend"):
        CrsTransformer("EPSG:32632", backend="proj4")
    assert CrsTransformer("EPSG:32632").warning is None
    assert CrsTransformer("EPSG:4258").is_geographic
    # a geographic CRS's unit is the degree: 1/360 of the equator
    assert abs(CrsTransformer("EPSG:4326").unit_m * 360 - 2 * np.pi * WGS84_A) < 1e-6
    assert abs(CrsTransformer("EPSG:2263").unit_m - 1200 / 3937) < 1e-12   # US survey foot


@pytest.mark.parametrize("backend", ["pyproj", "osr"])
@pytest.mark.parametrize("crs_def,lon0,lat0", CASES)
def test_tile_models_reproduce_proj(crs_def, lon0, lat0, backend, monkeypatch):
    if backend == "pyproj":
        pytest.importorskip("pyproj")
        monkeypatch.setattr(crs_module, "PYPROJ_MIN_POINTS", 1)
    rng = np.random.default_rng(2)
    crs = CrsTransformer(crs_def, backend=backend)
    # 3 km around the centre: several tiles of TILE_M (4 km)
    x, y, lat, lon = _area(crs_def, lon0, lat0, 20000, rng)
    loc = crs.local(x, y)
    assert len(loc._groups) > 1 and all(m is not None for m, _ in loc._groups)
    assert all(m.error_m <= TILE_TOLERANCE_M for m, _ in loc._groups)
    assert _metres(crs, loc.lat - lat, loc.lon - lon, lat).max() < 1e-7
    # positions up to 30 m from the points (a correction's shifts), and 2 km away (through PROJ)
    for spread in (30.0, 2000.0):
        la = lat + rng.normal(0, spread / WGS84_A, lat.size)
        lo = lon + rng.normal(0, spread / WGS84_A, lon.size)
        xe, ye = crs.from_geodetic(la, lo)
        xm, ym = loc.from_geodetic(la, lo)
        assert np.hypot(xm - xe, ym - ye).max() * crs.unit_m < 1e-7


@pytest.mark.parametrize("half_m", [3000.0, 25_000.0])
def test_a_points_result_does_not_depend_on_its_company(half_m):
    # 6 km across: a few tiles scanned one by one; 50 km: more than _TILE_SCAN_MAX, grouped by np.unique
    rng = np.random.default_rng(3)
    crs = CrsTransformer("EPSG:32632")
    x, y, lat, lon = _area("EPSG:32632", 9.5, 47.2, 6000, rng, half_m=half_m)
    whole = crs.local(x, y)
    assert (len(whole._groups) > _TILE_SCAN_MAX) == (half_m > 10_000)
    la, lo = lat + 1e-6, lon - 2e-6
    xw, yw = whole.from_geodetic(la, lo)
    assert np.hypot(xw - crs.from_geodetic(la, lo)[0], yw - crs.from_geodetic(la, lo)[1]).max() < 1e-7
    for part in (slice(0, 1), slice(17, 777), np.flatnonzero(x < np.median(x))):
        sub = crs.local(x[part], y[part])
        assert np.array_equal(sub.lat, whole.lat[part]) and np.array_equal(sub.lon, whole.lon[part])
        xs, ys = sub.from_geodetic(la[part], lo[part])
        assert np.array_equal(xs, xw[part]) and np.array_equal(ys, yw[part])


def test_tiles_without_a_model_go_through_proj():
    # at the South Pole a latitude/longitude box cannot hold a polar stereographic tile
    rng = np.random.default_rng(4)
    crs = CrsTransformer("EPSG:3031")
    x, y = rng.uniform(-3000, 3000, (2, 2000))
    loc = crs.local(x, y)
    assert all(m is None for m, _ in loc._groups)
    lat, lon = crs.to_geodetic(x, y)
    assert np.array_equal(loc.lat, lat) and np.array_equal(loc.lon, lon)
    xb, yb = loc.from_geodetic(lat, lon)
    assert np.hypot(xb - x, yb - y).max() < 1e-6
    # nor has a tile outside the projection's domain (20 000 km of northing)
    utm = CrsTransformer("EPSG:32632")
    assert utm.tile(0, 0) is not None and utm.tile(0, 5000) is None


def test_ecef_to_geodetic_against_an_exact_inversion():
    # heights from 10 km below to 40 000 km above the ellipsoid, the poles and the equator
    rng = np.random.default_rng(5)
    n = 50000
    lat = rng.uniform(-np.pi / 2, np.pi / 2, n)
    lat[:4] = [np.pi / 2, -np.pi / 2, 0.0, 1e-9]
    lon = rng.uniform(-np.pi, np.pi, n)
    h = np.concatenate([rng.uniform(-1e4, 1e4, n // 2), rng.uniform(1e4, 4e7, n - n // 2)])
    la, lo, hh = ecef_to_geodetic(geodetic_to_ecef(lat, lon, h))
    assert np.abs(la - lat).max() < 2e-15
    assert np.abs(_wrap(lo - lon)[np.abs(lat) < 1.5]).max() < 2e-15
    # heights: the float64 rounding of ECEF coordinates of up to 4.6e7 m (ulp 7.5e-9 m)
    assert np.abs(hh - h)[: n // 2].max() < 1e-8 and np.abs(hh - h).max() < 1e-7
