"""The frame and sign conventions of docs/CONVENTIONS.md, as executable checks."""

import numpy as np
import pytest

from plugin.core.geo.crs import CrsTransformer
from plugin.core.geo.ellipsoid import ecef_to_geodetic, geodetic_to_ecef
from plugin.core.geo.frames import LocalFrame
from plugin.core.geo.rotations import r_b2n, r_n2e, rot_x, rot_y, rot_z, rpy_from_matrix, rpy_matrix
from plugin.core.geo.sensor import SensorModel, body_vector, forward_ecef, inverse_ecef, scanner_vector


def test_elementary_rotations_are_right_handed():
    a = np.radians(30)
    # rotating the x axis about z by +a moves it towards +y
    assert np.allclose(rot_z(a) @ [1, 0, 0], [np.cos(a), np.sin(a), 0])
    assert np.allclose(rot_x(a) @ [0, 1, 0], [0, np.cos(a), np.sin(a)])
    assert np.allclose(rot_y(a) @ [0, 0, 1], [np.sin(a), 0, np.cos(a)])
    for r in (rot_x(a), rot_y(a), rot_z(a)):
        assert np.allclose(r @ r.T, np.eye(3))
        assert np.isclose(np.linalg.det(r), 1.0)


def test_rpy_composition_and_inverse():
    r, p, h = 0.1, -0.2, 2.5
    m = rpy_matrix(r, p, h)
    assert np.allclose(m, rot_z(h) @ rot_y(p) @ rot_x(r))
    assert np.allclose(rpy_from_matrix(m), (r, p, h))


def test_rpy_matrix_is_the_product_of_its_rotations_to_the_bit():
    """The written-out R_z R_y R_x holds the values, and the signs of zero, of the product of
    the three elementary rotations (einsum's sums): on random angles, on zeros of both signs,
    multiples of pi/2, the smallest numbers and non-finite angles (NaN where the product has
    one), on scalars and broadcast shapes."""
    from plugin.core.geo.rotations import matmul

    def product(r, p, h):
        shape = np.broadcast(r, p, h).shape
        r, p, h = (np.broadcast_to(np.asarray(a, dtype=float), shape) for a in (r, p, h))
        return matmul(matmul(rot_z(h), rot_y(p)), rot_x(r))

    rng = np.random.default_rng(7)
    special = np.array([0.0, -0.0, np.pi, -np.pi, np.pi / 2, -np.pi / 2, 3 * np.pi / 2, 2 * np.pi, 1e-300,
                        -1e-300, 5e-324, np.nan, np.inf, -np.inf])
    grid = list(np.array(np.meshgrid(special, special, special)).reshape(3, -1))
    cases = [[rng.uniform(-0.2, 0.2, 20000), rng.uniform(-0.2, 0.2, 20000), rng.uniform(-7, 7, 20000)],
             [rng.uniform(-7, 7, 20000) for _ in range(3)], grid, [0.01, -0.02, 0.03], [0.0, -0.0, 0.0],
             [0.1, rng.uniform(-1, 1, (4, 5)), rng.uniform(-1, 1, 5)]]
    with np.errstate(invalid="ignore"):
        for args in cases:
            ours, ref = rpy_matrix(*args), product(*args)
            assert ours.shape == ref.shape
            finite = ~np.isnan(ref)
            assert np.array_equal(np.isnan(ours), ~finite)
            assert np.array_equal(ours[finite].view(np.int64), ref[finite].view(np.int64))


def test_heading_is_clockwise_from_north():
    # body x (forward) with heading 90 deg points east in NED
    assert np.allclose(r_b2n(0, 0, np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    # positive roll lowers the right wing: body y gets a +down component
    assert r_b2n(0.1, 0, 0)[2, 1] > 0


def test_r_n2e_matches_definition_and_geodesy():
    lat, lon = np.radians(47.0), np.radians(8.0)
    rn = r_n2e(lat, lon)
    assert np.allclose(rn @ rn.T, np.eye(3))
    p0 = geodetic_to_ecef(lat, lon, 500.0)
    # the down axis points towards lower ellipsoidal height along the normal
    p1 = p0 + rn @ [0, 0, 10.0]
    lat1, lon1, h1 = ecef_to_geodetic(p1[None])
    assert np.isclose(h1[0], 490.0, atol=1e-6) and np.isclose(lat1[0], lat, atol=1e-12)
    # north increases latitude, east increases longitude
    assert ecef_to_geodetic((p0 + rn @ [10.0, 0, 0])[None])[0][0] > lat
    assert ecef_to_geodetic((p0 + rn @ [0, 10.0, 0])[None])[1][0] > lon


def test_scanner_positive_theta_is_starboard():
    # level aircraft heading north: starboard is east
    pos = geodetic_to_ecef(np.radians(47.0), np.radians(8.0), 1000.0)[None]
    p = forward_ecef(pos, [np.radians(47.0)], [np.radians(8.0)], [0], [0], [0], [1000.0],
                       [np.radians(10.0)], SensorModel())
    local = LocalFrame(np.radians(47.0), np.radians(8.0), 1000.0).from_ecef(p)[0]
    assert local[0] > 170 and abs(local[1]) < 1e-6 and local[2] < -980


def test_roll_and_scan_angle_offset_are_one_degree_of_freedom():
    theta = np.radians(np.linspace(-20, 20, 11))
    om = np.radians(0.3)
    lhs = scanner_vector(np.full(11, 900.0), theta) @ rot_x(om).T
    rhs = scanner_vector(np.full(11, 900.0), theta - om)
    assert np.allclose(lhs, rhs, atol=1e-9)


def test_forward_inverse_round_trip_below_a_millimetre():
    rng = np.random.default_rng(7)
    n = 2000
    lat = np.radians(47 + rng.random(n) * 0.01)
    lon = np.radians(8 + rng.random(n) * 0.01)
    pos = geodetic_to_ecef(lat, lon, 1200 + rng.random(n))
    att = [rng.normal(0, 0.03, n), rng.normal(0, 0.03, n), rng.uniform(-np.pi, np.pi, n)]
    s = SensorModel.from_degrees([0.2, 0.1, -0.4], [0.3, -0.2, 0.5], [0.05, -0.08, 0.12], 0.06, 2e-5, 0.01)
    rho = rng.uniform(800, 1300, n)
    th = np.radians(rng.uniform(-20, 20, n))
    p = forward_ecef(pos, lat, lon, *att, rho, th, s)
    rho2, th2, along = inverse_ecef(p, pos, lat, lon, *att, s)
    assert np.max(np.abs(rho2 - rho)) < 1e-6
    assert np.max(np.abs(th2 - th)) < 1e-10
    assert np.max(np.abs(along)) < 1e-6
    p2 = forward_ecef(pos, lat, lon, *att, rho2, th2, s)
    assert np.max(np.linalg.norm(p2 - p, axis=1)) < 1e-3


def test_positive_range_bias_lengthens_the_range():
    s = SensorModel(range_bias=0.1)
    rb = body_vector([100.0], [0.0], s)
    assert np.isclose(rb[0, 2], 100.1)


def test_ecef_geodetic_round_trip():
    rng = np.random.default_rng(3)
    lat = rng.uniform(-1.5, 1.5, 500)
    lon = rng.uniform(-3, 3, 500)
    h = rng.uniform(-100, 9000, 500)
    la, lo, hh = ecef_to_geodetic(geodetic_to_ecef(lat, lon, h))
    assert np.max(np.abs(la - lat)) < 1e-12 and np.max(np.abs(hh - h)) < 1e-6


def test_projected_crs_goes_through_ecef_not_cartesian():
    t = CrsTransformer("EPSG:32632")
    lat, lon = np.radians([47.4]), np.radians([8.5])
    p0 = geodetic_to_ecef(lat, lon, [400.0])
    e, n, h = t.from_ecef(p0)
    assert np.allclose(t.to_ecef(e, n, h), p0, atol=1e-6)
    # 1 km east in a true Cartesian frame is not 1 km of easting: the scale factor shows
    frame = LocalFrame(lat[0], lon[0], 400.0)
    p1 = frame.to_ecef(np.array([[1000.0, 0, 0]]))
    e1, _, _ = t.from_ecef(p1)
    assert abs((e1[0] - e[0]) - 1000.0) > 0.05


def test_crs_errors_name_the_value():
    from plugin.core.errors import CrsError

    with pytest.raises(CrsError, match="no CRS"):
        CrsTransformer(None)
    with pytest.raises(CrsError, match="EPSG:999999"):
        CrsTransformer("EPSG:999999")
