"""WGS-84 earth model against SPEC §1.2-1.6, §2 and §7.2 test vectors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from insgps_cli import earth

DEG = math.pi / 180.0
LAT0, LON0, H0 = 36.5 * DEG, 2.9 * DEG, 3000.0


# --- constants, radii, gravity -------------------------------------------------------------------
def test_wgs84_derived_constants():
    assert earth.E2 == pytest.approx(6.69437999014e-3, abs=1e-14)
    assert earth.B == pytest.approx(6356752.3142, abs=1e-4)
    assert earth.EP2 == pytest.approx(6.73949674228e-3, abs=1e-14)


def test_radii_test_vector():
    rm, rn = earth.radii(LAT0)
    assert rm == pytest.approx(6358015.0167, abs=1e-4)
    assert rn == pytest.approx(6385703.9651, abs=1e-4)


def test_radii_limits():
    rm, rn = earth.radii(np.array([0.0, math.pi / 2]))
    # equator: R_N = a, R_M = a(1-e^2); pole: R_M = R_N = a^2/b
    assert rn[0] == pytest.approx(earth.A, abs=1e-6)
    assert rm[0] == pytest.approx(earth.A * (1 - earth.E2), abs=1e-6)
    assert rm[1] == pytest.approx(earth.A ** 2 / earth.B, abs=1e-6)
    assert rn[1] == pytest.approx(earth.A ** 2 / earth.B, abs=1e-6)


@pytest.mark.parametrize("lat,h,expected", [
    (0.0, 0.0, 9.7803267715),
    (90 * DEG, 0.0, 9.8321851272),
    (36.5 * DEG, 3000.0, 9.78937104),
])
def test_gravity_test_vectors(lat, h, expected):
    assert float(earth.gravity(lat, h)) == pytest.approx(expected, abs=1e-8)
    assert earth.gravity_s(lat, h) == pytest.approx(expected, abs=1e-8)
    g = earth.gravity_ned(lat, h)
    assert g.shape == (3,)
    assert g[0] == 0.0 and g[1] == 0.0
    assert g[2] == pytest.approx(expected, abs=1e-8)


def test_gravity_height_derivative_matches_finite_difference():
    lat = np.array([0.0, 36.5 * DEG, -70 * DEG])
    h = np.array([100.0, 3000.0, 20000.0])
    eps = 1.0
    fd = (earth.gravity(lat, h + eps) - earth.gravity(lat, h - eps)) / (2 * eps)
    np.testing.assert_allclose(earth.dgravity_dh(lat, h), fd, rtol=0, atol=1e-15)
    assert np.all(np.abs(earth.dgravity_dh(lat, h) + 3.08e-6) < 5e-8)


def test_gravity_negative_height_savage_and_continuity():
    lat = 36.5 * DEG
    rm, rn = earth.radii(lat)
    g0 = float(earth.gravity(lat, 0.0))
    assert float(earth.gravity(lat, -400.0)) == pytest.approx(g0 * (1 - 400.0 / math.sqrt(rm * rn)), abs=1e-12)
    assert earth.gravity_s(lat, -400.0) == pytest.approx(float(earth.gravity(lat, -400.0)), abs=1e-14)
    # mixed-sign array; continuous at h = 0; maximum at the surface (below it the Savage form
    # decreases linearly toward the centre, above it the free-air gradient applies)
    g = earth.gravity(np.full(3, lat), np.array([-1e-3, 0.0, 1e-3]))
    assert abs(g[0] - g[1]) < 1e-8 and abs(g[2] - g[1]) < 1e-8
    assert g[0] < g[1] and g[2] < g[1]


# --- rates --------------------------------------------------------------------------------------
def test_earth_and_transport_rate_circle_t0():
    wie = earth.earth_rate_ned(LAT0)
    np.testing.assert_allclose(wie, [5.8618166712e-5, 0.0, -4.3375161656e-5], rtol=0, atol=1e-15)
    wen = earth.transport_rate_ned(LAT0, H0, np.array([300.0, 0.0, 0.0]))
    np.testing.assert_allclose(wen, [0.0, -4.7162284511e-5, 0.0], rtol=0, atol=1e-15)


def test_transport_rate_east_velocity():
    v = np.array([10.0, 200.0, -5.0])
    rm, rn = earth.radii(LAT0)
    wen = earth.transport_rate_ned(LAT0, H0, v)
    np.testing.assert_allclose(wen, [200.0 / (rn + H0), -10.0 / (rm + H0), -200.0 * math.tan(LAT0) / (rn + H0)],
                               rtol=1e-14)


def test_rates_s_equals_array_versions():
    rng = np.random.default_rng(7)
    for _ in range(50):
        lat = rng.uniform(-85, 85) * DEG
        h = rng.uniform(-400, 20000)
        vn, ve = rng.uniform(-300, 300, 2)
        wie = earth.earth_rate_ned(lat)
        wen = earth.transport_rate_ned(lat, h, np.array([vn, ve, 3.0]))
        wie_n, wie_d, wen_n, wen_e, wen_d = earth.rates_s(lat, h, vn, ve)
        np.testing.assert_allclose([wie_n, 0.0, wie_d], wie, rtol=1e-14, atol=1e-20)
        np.testing.assert_allclose([wen_n, wen_e, wen_d], wen, rtol=1e-13, atol=1e-20)
        rm, rn = earth.radii(lat)
        rms, rns = earth.radii_s(lat)
        assert rms == pytest.approx(float(rm), rel=1e-15) and rns == pytest.approx(float(rn), rel=1e-15)
        assert earth.gravity_s(lat, h) == pytest.approx(float(earth.gravity(lat, h)), rel=1e-15)


def test_array_broadcasting_shapes():
    lat = np.linspace(-1, 1, 5)
    assert earth.earth_rate_ned(lat).shape == (5, 3)
    assert earth.transport_rate_ned(lat, 100.0, np.ones((5, 3))).shape == (5, 3)
    assert earth.gravity_ned(lat, np.zeros(5)).shape == (5, 3)
    assert earth.geodetic_to_ecef(lat, lat, 0.0).shape == (5, 3)
    assert earth.dcm_ned_to_ecef(lat, lat).shape == (5, 3, 3)


# --- ECEF conversions ---------------------------------------------------------------------------
def test_geodetic_to_ecef_test_vector():
    xyz = earth.geodetic_to_ecef(LAT0, LON0, H0)
    np.testing.assert_allclose(xyz, [5129026.6391, 259825.2808, 3774719.0162], rtol=0, atol=1e-4)


def _random_points(n=2000, seed=20240613):
    rng = np.random.default_rng(seed)
    lat = rng.uniform(-89.9, 89.9, n) * DEG
    lon = rng.uniform(-180.0, 180.0, n) * DEG
    h = rng.uniform(-500.0, 50000.0, n)
    return lat, lon, h


def _errors_m(lat, lon, h, lat2, lon2, h2):
    rm, rn = earth.radii(lat)
    dlon = (lon2 - lon + math.pi) % (2 * math.pi) - math.pi
    return (np.abs(lat2 - lat) * (rm + h), np.abs(dlon) * (rn + h) * np.cos(lat), np.abs(h2 - h))


def test_ecef_to_geodetic_closed_form_round_trip():
    lat, lon, h = _random_points()
    la, lo, hh = earth.ecef_to_geodetic(earth.geodetic_to_ecef(lat, lon, h))
    en, ee, eh = _errors_m(lat, lon, h, la, lo, hh)
    assert en.max() < 1e-8 and ee.max() < 1e-8 and eh.max() < 1e-8


def test_ecef_to_geodetic_iterative_round_trip():
    lat, lon, h = _random_points()
    xyz = earth.geodetic_to_ecef(lat, lon, h)
    la, lo, hh = earth.ecef_to_geodetic_iterative(xyz, tol=1e-9)
    en, ee, eh = _errors_m(lat, lon, h, la, lo, hh)
    assert en.max() < 1e-8 and ee.max() < 1e-8 and eh.max() < 1e-8
    # with the SPEC stopping rule |dh| < 1e-6 m the remaining error is ~e^2 * 1e-6
    la, lo, hh = earth.ecef_to_geodetic_iterative(xyz)
    en, ee, eh = _errors_m(lat, lon, h, la, lo, hh)
    assert en.max() < 5e-8 and ee.max() < 1e-8 and eh.max() < 5e-8


def test_ecef_to_geodetic_methods_agree_near_poles():
    # |lat| > 89 deg takes the z/sin(lat) branch of the iteration
    lat = np.array([89.2, 89.5, 89.99, -89.3, -89.999]) * DEG
    lon = np.array([10.0, -120.0, 45.0, 170.0, -5.0]) * DEG
    h = np.array([0.0, 1000.0, -300.0, 25000.0, 5.0])
    xyz = earth.geodetic_to_ecef(lat, lon, h)
    for f in (earth.ecef_to_geodetic, lambda x: earth.ecef_to_geodetic_iterative(x, tol=1e-9)):
        la, lo, hh = f(xyz)
        en, _, eh = _errors_m(lat, lon, h, la, lo, hh)
        assert en.max() < 1e-7 and eh.max() < 1e-7


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("h", [0.0, 1234.5, -200.0])
def test_poles_on_axis(sign, h):
    z = sign * (earth.B + h)
    for f in (earth.ecef_to_geodetic, earth.ecef_to_geodetic_iterative):
        la, lo, hh = f(np.array([0.0, 0.0, z]))
        assert float(la) == pytest.approx(sign * math.pi / 2, abs=1e-15)
        assert float(hh) == pytest.approx(h, abs=1e-6)
        assert np.isfinite(lo)
    # and geodetic -> ecef at the pole lands on the axis
    xyz = earth.geodetic_to_ecef(sign * math.pi / 2, 0.3, h)
    assert abs(xyz[0]) < 1e-9 and abs(xyz[1]) < 1e-9
    assert xyz[2] == pytest.approx(z, abs=1e-6)


def test_poles_in_a_batch():
    xyz = np.array([[0.0, 0.0, earth.B + 10.0], [0.0, 0.0, -earth.B - 20.0],
                    list(earth.geodetic_to_ecef(LAT0, LON0, H0))])
    la, lo, hh = earth.ecef_to_geodetic(xyz)
    np.testing.assert_allclose(la[:2], [math.pi / 2, -math.pi / 2], atol=1e-15)
    np.testing.assert_allclose(hh, [10.0, 20.0, H0], atol=1e-6)
    assert la[2] == pytest.approx(LAT0, abs=1e-14) and lo[2] == pytest.approx(LON0, abs=1e-14)


def test_dcm_ned_to_ecef_is_rotation_and_matches_finite_differences():
    rng = np.random.default_rng(3)
    for _ in range(20):
        lat = rng.uniform(-85, 85) * DEG
        lon = rng.uniform(-180, 180) * DEG
        h = rng.uniform(0, 10000)
        c = earth.dcm_ned_to_ecef(lat, lon)
        np.testing.assert_allclose(c.T @ c, np.eye(3), atol=1e-15)
        assert np.linalg.det(c) == pytest.approx(1.0, abs=1e-14)
        rm, rn = earth.radii(lat)
        d = 1e-7
        dlat = (earth.geodetic_to_ecef(lat + d, lon, h) - earth.geodetic_to_ecef(lat - d, lon, h)) / (2 * d)
        dlon = (earth.geodetic_to_ecef(lat, lon + d, h) - earth.geodetic_to_ecef(lat, lon - d, h)) / (2 * d)
        dh = (earth.geodetic_to_ecef(lat, lon, h + 1.0) - earth.geodetic_to_ecef(lat, lon, h - 1.0)) / 2.0
        north = dlat / (rm + h)
        east = dlon / ((rn + h) * math.cos(lat))
        down = -dh
        np.testing.assert_allclose(c[:, 0], north, atol=1e-6)
        np.testing.assert_allclose(c[:, 1], east, atol=1e-6)
        np.testing.assert_allclose(c[:, 2], down, atol=1e-9)


# --- local NED and increments -------------------------------------------------------------------
def test_local_ned_of_small_offsets():
    rm, rn = earth.radii(LAT0)
    ned = earth.geodetic_to_local_ned(LAT0 + 1.0 / (rm + H0), LON0, H0, LAT0, LON0, H0)
    np.testing.assert_allclose(ned, [1.0, 0.0, 0.0], atol=1e-6)
    ned = earth.geodetic_to_local_ned(LAT0, LON0 + 1.0 / ((rn + H0) * math.cos(LAT0)), H0, LAT0, LON0, H0)
    np.testing.assert_allclose(ned, [0.0, 1.0, 0.0], atol=1e-6)
    ned = earth.geodetic_to_local_ned(LAT0, LON0, H0 + 5.0, LAT0, LON0, H0)
    np.testing.assert_allclose(ned, [0.0, 0.0, -5.0], atol=1e-9)


def test_local_ned_round_trip():
    rng = np.random.default_rng(11)
    ned = rng.uniform(-50000, 50000, (500, 3))
    ned[:, 2] = rng.uniform(-5000, 2000, 500)
    lat, lon, h = earth.local_ned_to_geodetic(ned, LAT0, LON0, H0)
    back = earth.geodetic_to_local_ned(lat, lon, h, LAT0, LON0, H0)
    np.testing.assert_allclose(back, ned, rtol=0, atol=1e-7)
    # distance is preserved (exact, via ECEF)
    r = earth.geodetic_to_ecef(lat, lon, h) - earth.geodetic_to_ecef(LAT0, LON0, H0)
    np.testing.assert_allclose(np.linalg.norm(r, axis=-1), np.linalg.norm(ned, axis=-1), rtol=0, atol=1e-8)


def test_local_ned_with_per_point_reference():
    """Each point relative to its own reference (broadcast over the reference as well)."""
    rng = np.random.default_rng(5)
    n = 7
    lat0 = rng.uniform(-60, 60, n) * DEG
    lon0 = rng.uniform(-180, 180, n) * DEG
    h0 = rng.uniform(0, 5000, n)
    ned = rng.uniform(-1000, 1000, (n, 3))
    lat, lon, h = earth.local_ned_to_geodetic(ned, lat0, lon0, h0)
    assert np.shape(lat) == (n,)
    for i in range(n):
        la, lo, hh = earth.local_ned_to_geodetic(ned[i], lat0[i], lon0[i], h0[i])
        assert lat[i] == pytest.approx(float(la), abs=1e-14)
        assert lon[i] == pytest.approx(float(lo), abs=1e-14)
        assert h[i] == pytest.approx(float(hh), abs=1e-7)
    back = earth.geodetic_to_local_ned(lat, lon, h, lat0, lon0, h0)
    assert back.shape == (n, 3)
    np.testing.assert_allclose(back, ned, atol=1e-7)


def test_ned_increment_inverse_pair():
    rng = np.random.default_rng(9)
    lat = rng.uniform(-80, 80, 100) * DEG
    h = rng.uniform(-500, 30000, 100)
    d = rng.normal(0, 100, (100, 3))
    dlat, dlon, dh = earth.ned_increment_to_geodetic(lat, h, d)
    back = earth.geodetic_increment_to_ned(lat, h, dlat, dlon, dh)
    np.testing.assert_allclose(back, d, rtol=1e-14, atol=1e-12)
    rm, rn = earth.radii(lat)
    np.testing.assert_allclose(dlat, d[:, 0] / (rm + h), rtol=1e-15)
    np.testing.assert_allclose(dh, -d[:, 2], rtol=0, atol=0)


def test_ned_increment_agrees_with_exact_local_ned_to_first_order():
    d = np.array([3.0, -4.0, 2.0])
    dlat, dlon, dh = earth.ned_increment_to_geodetic(LAT0, H0, d)
    exact = earth.geodetic_to_local_ned(LAT0 + dlat, LON0 + dlon, H0 + dh, LAT0, LON0, H0)
    # second-order terms are |d|^2 / R ~ 4e-6 m
    np.testing.assert_allclose(exact, d, atol=1e-5)
