"""The navigator's own horizontal-accuracy model against closed-form solutions of the Schuler loop.

With the vertical held, one horizontal axis obeys dv' = -g phi + b_a, phi' = dv / R + eps
(Titterton & Weston 2004, Section 12.3).  Solving by hand with dr(0) = dv(0) = phi(0) = 0 and
omega_s^2 = g / R:
  gyro bias eps:   dr(t) = -R eps (t - sin(omega_s t) / omega_s)
  accel bias b_a:  dr(t) = (b_a / omega_s^2) (1 - cos(omega_s t))
A constant bias with 1-sigma s gives a position 1-sigma |dr(t)| for s, per axis; the model
reports the horizontal sigma sqrt(2) times the axis one.
"""
import numpy as np
import pytest

from hil import earth
from hil.error_budget import HorizontalErrorModel

LAT = np.radians(52.0)
H = 3000.0


def _radius_gravity():
    rn, re = earth.radii(LAT)
    return float(np.sqrt(rn * re) + H), float(earth.gravity(LAT, H))


@pytest.mark.parametrize("t_s", [600.0, 2532.0, 6000.0])
def test_gyro_bias_matches_closed_form(t_s):
    eps = np.radians(0.01) / 3600.0
    m = HorizontalErrorModel(LAT, H, 0.0, 0.0, 0.0, eps)
    r, g = _radius_gravity()
    w = np.sqrt(g / r)
    expected = np.sqrt(2.0) * r * eps * abs(t_s - np.sin(w * t_s) / w)
    assert m.advance(t_s) == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize("t_s", [600.0, 2532.0, 3800.0])
def test_accel_bias_matches_closed_form(t_s):
    b = 30e-6 * 9.80665
    m = HorizontalErrorModel(LAT, H, 0.0, 0.0, b, 0.0)
    r, g = _radius_gravity()
    w = np.sqrt(g / r)
    expected = np.sqrt(2.0) * b / w ** 2 * (1.0 - np.cos(w * t_s))
    assert m.advance(t_s) == pytest.approx(expected, rel=1e-6, abs=1e-9)


def test_velocity_random_walk_short_time():
    """For t << Schuler period, white accelerometer noise of density q gives sigma_r = q sqrt(t^3 / 3)."""
    q = 1e-4
    m = HorizontalErrorModel(LAT, H, q, 0.0, 0.0, 0.0, step_s=0.5)
    t = 20.0
    assert m.advance(t) == pytest.approx(np.sqrt(2.0) * q * np.sqrt(t ** 3 / 3.0), rel=1e-3)


def test_calibrated_bias_variance_tightens_the_estimate():
    eps = np.radians(0.01) / 3600.0
    loose = HorizontalErrorModel(LAT, H, 0.0, 0.0, 0.0, eps)
    tight = HorizontalErrorModel(LAT, H, 0.0, 0.0, 0.0, eps)
    tight.set_bias_variances(0.0, (eps / 10.0) ** 2)
    assert tight.advance(3000.0) == pytest.approx(loose.advance(3000.0) / 10.0, rel=1e-9)
