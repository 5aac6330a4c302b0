"""The navigator's own accuracy models against closed-form solutions: the Schuler loop (horizontal)
and the altimeter-held vertical channel.

With the vertical held, one horizontal axis obeys dv' = -g phi + b_a, phi' = dv / R + eps
(Titterton & Weston 2004, Section 12.3).  Solving by hand with dr(0) = dv(0) = phi(0) = 0 and
omega_s^2 = g / R:
  gyro bias eps:   dr(t) = -R eps (t - sin(omega_s t) / omega_s)
  accel bias b_a:  dr(t) = (b_a / omega_s^2) (1 - cos(omega_s t))
A constant bias with 1-sigma s gives a position 1-sigma |dr(t)| for s, per axis; the model
reports the horizontal sigma sqrt(2) times the axis one.

The vertical channel, de/dt = v, dv/dt = omega_v^2 e + b_a + w_a with omega_v^2 = 2 g / R (the
free-inertial instability), solved by hand:
  from e(0) = v(0) = 0, bias b_a:  e(t) = (b_a / omega_v^2) (cosh(omega_v t) - 1),  v(t) = (b_a / omega_v) sinh(omega_v t)
  white noise of density q, t << 1/omega_v:  var e(t) = q^2 t^3 / 3
and the altimeter's resets (hil/kernel.py `_advance`: height to the fix, vertical velocity to the
difference of the last two fixes over their interval T), with fix noises n_k of 1-sigma s: a time tau
after fix k, e = n_k + (n_k - n_{k-1}) tau / T, so var e = s^2 ((1 + tau/T)^2 + (tau/T)^2), and the
height-rate error (n_k - n_{k-1}) / T has variance 2 s^2 / T^2 (the b_a, w_a and omega_v terms vanish
with them set to 0).
"""
import numpy as np
import pytest

from hil import earth
from hil.error_budget import HorizontalErrorModel, VerticalErrorModel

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


# -- the vertical channel ----------------------------------------------------

@pytest.mark.parametrize("tau_s", [0.0, 0.03, 0.1, 0.25])
def test_vertical_after_two_fixes_is_the_differenced_altimeters(tau_s):
    s, period = 0.5, 0.25  # altimeter 1-sigma (m), fix interval (s)
    m = VerticalErrorModel(LAT, H, s, 0.0, 0.0, 0.0)
    for k in range(1, 5):
        m.fix(k * period)
    r = tau_s / period
    sigma_h, sigma_v = m.at(4 * period + tau_s)
    # omega_v^2 tau^2 / 2 < 1e-7 over a period: the closed form without it holds to far below 1e-6
    assert sigma_h == pytest.approx(s * np.sqrt((1 + r) ** 2 + r ** 2), rel=1e-6)
    assert sigma_v == pytest.approx(np.sqrt(2.0) * s / period, rel=1e-6)


def test_vertical_fixes_told_ahead_of_the_solutions_count_only_from_their_time():
    """The navigator hears of fixes before it emits the solutions they precede: a solution is held by
    the last two fixes at or before its own time, never by a later one."""
    s, period = 0.5, 0.25
    m = VerticalErrorModel(LAT, H, s, 0.0, 0.0, 0.0)
    for k in range(1, 9):
        m.fix(k * period)
    for t, tau in ((0.6, 0.1), (0.75, 0.0), (1.9, 0.15), (2.0, 0.0)):
        r = tau / period
        assert m.at(t)[0] == pytest.approx(s * np.sqrt((1 + r) ** 2 + r ** 2), rel=1e-6)


@pytest.mark.parametrize("t_s", [60.0, 600.0, 1800.0])
def test_vertical_without_altimeter_is_the_free_inertial_channel(t_s):
    b = 30e-6 * 9.80665
    m = VerticalErrorModel(LAT, H, 1.0, 0.0, b, 0.0)
    r, g = _radius_gravity()
    w = np.sqrt(2.0 * g / r)
    sigma_h, sigma_v = m.at(t_s)
    assert sigma_h == pytest.approx(b / w ** 2 * (np.cosh(w * t_s) - 1.0), rel=1e-6)
    assert sigma_v == pytest.approx(b / w * np.sinh(w * t_s), rel=1e-6)
    assert sigma_h > b * t_s ** 2 / 2  # unstable: faster than the stable channel's b t^2 / 2


def test_vertical_velocity_random_walk_short_time():
    q = 1e-4
    m = VerticalErrorModel(LAT, H, 0.0, q, 0.0, 0.0)
    assert m.at(5.0)[0] == pytest.approx(q * np.sqrt(5.0 ** 3 / 3.0), rel=1e-4)  # omega_v^2 t^2 = 8e-5


def test_vertical_one_fix_resets_the_height_but_not_the_velocity():
    """A single fix sets the height (the kernel differences only from the second fix on): the height
    1-sigma becomes the altimeter's, the velocity's stays the free-inertial b sinh(omega_v t) / omega_v."""
    b, s, t1 = 30e-6 * 9.80665, 0.5, 300.0
    m = VerticalErrorModel(LAT, H, s, 0.0, b, 0.0)
    m.fix(t1)
    r, g = _radius_gravity()
    w = np.sqrt(2.0 * g / r)
    sigma_h, sigma_v = m.at(t1)
    assert sigma_h == pytest.approx(s, rel=1e-9)
    assert sigma_v == pytest.approx(b / w * np.sinh(w * t1), rel=1e-6)


def test_vertical_calibrated_bias_variance_tightens_the_free_channel():
    b = 30e-6 * 9.80665
    loose = VerticalErrorModel(LAT, H, 1.0, 0.0, b, 0.0)
    tight = VerticalErrorModel(LAT, H, 1.0, 0.0, b, 0.0)
    tight.set_bias_variance((b / 10.0) ** 2)
    assert tight.at(600.0)[0] == pytest.approx(loose.at(600.0)[0] / 10.0, rel=1e-9)


# -- the initial state's uncertainty and the altimeter's stated accuracy ------------------------------
# Closed forms of the same channels from an uncertain initial state (no biases, no noise), solved by hand:
#   horizontal, dr(0) = r0:      dr(t) = r0 (constant: nothing drives it back or away)
#   horizontal, dv(0) = v0:      dr(t) = v0 sin(omega_s t) / omega_s
#   horizontal, phi(0) = p0:     dr(t) = -(g p0 / omega_s^2) (1 - cos(omega_s t)) = -R p0 (1 - cos(omega_s t))
#   vertical, e(0) = e0, v(0) = v0: e(t) = e0 cosh(omega_v t) + v0 sinh(omega_v t) / omega_v


@pytest.mark.parametrize("t_s", [0.0, 600.0, 2532.0])
def test_the_horizontal_accuracy_starts_from_the_given_initial_uncertainty(t_s):
    r, g = _radius_gravity()
    w = np.sqrt(g / r)
    r0, v0, p0 = 3.0, 0.05, 5e-5
    for kw, axis in (({"position_sigma": r0}, r0), ({"velocity_sigma": v0}, v0 * abs(np.sin(w * t_s)) / w),
                     ({"tilt_sigma": p0}, r * p0 * (1.0 - np.cos(w * t_s)))):
        m = HorizontalErrorModel(LAT, H, 0.0, 0.0, 0.0, 0.0, **kw)
        assert m.advance(t_s) == pytest.approx(np.sqrt(2.0) * axis, rel=1e-6, abs=1e-12), kw
    # all three: dr(t) is linear in independent initial errors, so the three variances add
    m = HorizontalErrorModel(LAT, H, 0.0, 0.0, 0.0, 0.0, position_sigma=r0, velocity_sigma=v0, tilt_sigma=p0)
    both = np.hypot(np.hypot(r0, v0 * np.sin(w * t_s) / w), r * p0 * (1.0 - np.cos(w * t_s)))
    assert m.advance(t_s) == pytest.approx(np.sqrt(2.0) * both, rel=1e-6)


@pytest.mark.parametrize("t_s", [0.0, 60.0, 600.0])
def test_the_vertical_accuracy_before_any_fix_starts_from_the_given_initial_uncertainty(t_s):
    r, g = _radius_gravity()
    w = np.sqrt(2.0 * g / r)
    e0, v0 = 3.0, 0.05
    m = VerticalErrorModel(LAT, H, 1.0, 0.0, 0.0, 0.0, height_sigma=e0, velocity_sigma=v0)
    sigma_h, sigma_v = m.at(t_s)
    assert sigma_h == pytest.approx(np.hypot(e0 * np.cosh(w * t_s), v0 * np.sinh(w * t_s) / w), rel=1e-6)
    assert sigma_v == pytest.approx(np.hypot(e0 * w * np.sinh(w * t_s), v0 * np.cosh(w * t_s)), rel=1e-6)


def test_the_stated_altimeter_accuracy_is_the_floor_of_the_vertical_one():
    """White noise s = 0.1 m, stated accuracy 0.2 m, fixes every T = 1 s: at a fix the channel's 1-sigma is s
    and the stated 0.2 m is reported; 0.9 s on it is s sqrt(1.9^2 + 0.9^2) = 0.210 m, above the floor."""
    s, stated = 0.1, 0.2
    m = VerticalErrorModel(LAT, H, s, 0.0, 0.0, 0.0)
    for k in (1, 2, 3):
        m.fix(float(k), stated)
    assert m.at(3.0)[0] == stated
    assert m.at(3.9)[0] == pytest.approx(s * np.hypot(1.9, 0.9), rel=1e-6)
    # a fix that states nothing (0, NaN) sets no floor; a checkpoint's state keeps what was stated
    n = VerticalErrorModel(LAT, H, s, 0.0, 0.0, 0.0)
    n.fix(1.0, float("nan"))
    n.fix(2.0, 0.0)
    assert n.at(2.0)[0] == pytest.approx(s, rel=1e-9)
    again = VerticalErrorModel(LAT, H, s, 0.0, 0.0, 0.0)
    again.restore(m.state())
    assert again.at(3.0)[0] == stated and again.at(3.9) == m.at(3.9)
