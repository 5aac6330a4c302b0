"""WGS-84 earth model against published constants and independent closed forms."""
import math

import numpy as np
import pytest

from hil import earth

A, B = 6378137.0, 6356752.314245


def test_eccentricity_is_wgs84_published_value():
    # NIMA TR8350.2 Table 3.3: e^2 = 6.69437999014e-3.
    assert earth.E2 == pytest.approx(6.69437999014e-3, rel=1e-10)


def test_normal_gravity_equals_somigliana_constants_at_equator_and_poles():
    # NIMA TR8350.2: gamma_e = 9.7803253359, gamma_p = 9.8321849378 m/s^2.
    assert earth.gravity(0.0, 0.0) == pytest.approx(9.7803253359, abs=1e-10)
    assert earth.gravity(math.pi / 2, 0.0) == pytest.approx(9.8321849378, abs=1e-9)
    assert earth.gravity(-math.pi / 2, 0.0) == pytest.approx(9.8321849378, abs=1e-9)


def test_free_air_gradient():
    # Standard free-air gradient 0.3086 mGal/m = 3.086e-6 s^-2 at mid latitudes (2 g / R).
    lat = math.radians(45.0)
    grad = (earth.gravity(lat, 0.0) - earth.gravity(lat, 1000.0)) / 1000.0
    assert grad == pytest.approx(3.086e-6, rel=0.01)


@pytest.mark.parametrize("lat_deg", [0.0, 30.0, 45.0, 53.4, 60.0, 89.9])
def test_radii_of_curvature_match_ellipse_geometry(lat_deg):
    # Independent forms from the ellipse with semi-axes a, b (no eccentricity):
    # M = (a b)^2 / (a^2 cos^2 + b^2 sin^2)^(3/2), N = a^2 / sqrt(a^2 cos^2 + b^2 sin^2).
    lat = math.radians(lat_deg)
    q = (A * math.cos(lat)) ** 2 + (B * math.sin(lat)) ** 2
    rn, re = earth.radii(lat)
    assert rn == pytest.approx((A * B) ** 2 / q ** 1.5, rel=1e-12)
    assert re == pytest.approx(A ** 2 / math.sqrt(q), rel=1e-12)


def test_radii_at_equator_and_pole():
    rn, re = earth.radii(0.0)
    assert re == pytest.approx(A, rel=1e-14)
    assert rn == pytest.approx(B ** 2 / A, rel=1e-12)
    rn, re = earth.radii(math.pi / 2)
    assert rn == pytest.approx(A ** 2 / B, rel=1e-12) and re == pytest.approx(A ** 2 / B, rel=1e-12)


def test_ecef_round_trip_and_known_point():
    # The point on the equator at the prime meridian is (a, 0, 0); the pole is (0, 0, b).
    np.testing.assert_allclose(earth.geodetic_to_ecef(0.0, 0.0, 0.0), [A, 0, 0], atol=1e-9)
    np.testing.assert_allclose(earth.geodetic_to_ecef(math.pi / 2, 0.0, 0.0), [0, 0, B], atol=1e-6)
    rng = np.random.default_rng(3)
    lat = rng.uniform(-1.5, 1.5, 200)
    lon = rng.uniform(-3.1, 3.1, 200)
    h = rng.uniform(-100, 20000, 200)
    lat2, lon2, h2 = earth.ecef_to_geodetic(earth.geodetic_to_ecef(lat, lon, h))
    np.testing.assert_allclose(lat2, lat, atol=1e-12)
    np.testing.assert_allclose(lon2, lon, atol=1e-12)
    np.testing.assert_allclose(h2, h, atol=1e-6)


def test_ned_offsets_and_back():
    lat0, lon0 = math.radians(51.0), math.radians(-1.0)
    lat, lon, h = earth.ned_to_geodetic([1000.0, -2000.0, -50.0], lat0, lon0, 100.0)
    # 1 km north moves the latitude by 1000 / (R_N + h) to first order.
    rn, re = earth.radii(lat0)
    assert float(lat) - lat0 == pytest.approx(1000.0 / (rn + 100.0), rel=1e-3)
    np.testing.assert_allclose(earth.geodetic_to_ned(lat, lon, h, lat0, lon0, 100.0), [1000.0, -2000.0, -50.0], atol=1e-6)


def test_transport_rate_eq7():
    out = np.zeros(3)
    lat, h, vn, ve = math.radians(52.0), 3000.0, 80.0, -60.0
    earth.transport_rate_ned(lat, h, vn, ve, out)
    rn, re = earth.radii(lat)
    np.testing.assert_allclose(out, [ve / (re + h), -vn / (rn + h), -ve * math.tan(lat) / (re + h)], rtol=1e-14)
