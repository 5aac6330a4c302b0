"""Both mechanisations with error-free sensors, and the Schuler oscillation of free-inertial errors."""
import math

import numpy as np
import pytest

from hil import earth
from hil.navigator import InitialState, Navigator, NavigatorConfig
from hil.report import schuler_period_s


def _fly(flight, mechanisation, initial=None):
    nav = Navigator(NavigatorConfig(mechanisation=mechanisation, calibration="none"), initial or flight.initial)
    sol = nav.run(flight.imu_t, flight.imu_truth, None, flight.alt_t, flight.alt_h)
    truth = flight.truth_at(sol.t_ns)
    return sol, earth.horizontal_error(sol.lat, sol.lon, sol.h, truth["lat"], truth["lon"]), truth


@pytest.mark.parametrize("mechanisation", ["euler", "quaternion"])
def test_error_free_drift_over_full_flight_is_numerical_only(paper_flight, mechanisation):
    # With perfect sensors and a perfect start the only error is the integration's: measured
    # 0.07 m and 3e-5 m/s for both mechanisations over 605 km (the numerical floor).
    # Bounds from what they guard: the smallest term of the mechanisation that matters on this
    # cruise flight is the navigation-frame rotation of dv over the step (1/2 zeta x dv^n, zeta =
    # (w_ie + w_en) dt ~ 4e-7 rad); leaving it out adds 0.4 m and 2.6e-4 m/s (put in by hand, see
    # issue 16).  0.2 m and 1e-4 m/s sit between the floor and that term.  (Coning and sculling
    # cannot show here: without vibration they change the error by under 1e-9 m.)
    sol, err, truth = _fly(paper_flight, mechanisation)
    assert sol.t_ns[-1] * 1e-9 > 6000
    assert err.max() < 0.2
    vel_err = np.linalg.norm(sol.vel_ned - truth["vel_ned"], axis=1)
    assert vel_err.max() < 1e-4


def test_free_inertial_error_oscillates_with_the_schuler_period(paper_flight):
    # A 0.1 m/s initial north-velocity error with perfect sensors: the horizontal error
    # follows dv0 / w_s |sin(w_s t)| (Schuler loop; the Foucault rotation over 100 min only
    # turns its direction), so it returns to ~0 at half the Schuler period (~42.2 min) and
    # peaks at dv0 / w_s (~80 m) at a quarter period.
    ini = paper_flight.initial
    bad = InitialState(ini.t_ns, ini.lat, ini.lon, ini.h, ini.vel_ned + np.array([0.1, 0.0, 0.0]), ini.euler)
    sol, err, _ = _fly(paper_flight, "quaternion", bad)
    period = schuler_period_s(math.radians(53.4), 3000.0)
    assert period / 60 == pytest.approx(84.4, abs=0.3)
    t = sol.t_ns * 1e-9
    mid = (t > 0.3 * period) & (t < 0.7 * period)
    t_min = t[mid][np.argmin(err[mid])]
    assert t_min == pytest.approx(period / 2, rel=0.02)
    assert err[mid].min() < 0.1 * err.max()
    quarter = (t > 0.1 * period) & (t < 0.4 * period)
    assert err[quarter].max() == pytest.approx(0.1 * period / (2 * math.pi), rel=0.05)


def test_angle_wrap_is_the_modulo_it_is_written_as_to_the_last_bit():
    # The Euler mechanisation wraps roll and yaw to [-pi, pi) with (a + pi) mod 2 pi - pi, taking
    # the remainder only outside [0, 2 pi) (inside it the remainder is a + pi itself).  The
    # reference is Python's own float modulo, on angles either side of every branch edge.
    from hil.strapdown import _wrap_pi
    pi = math.pi
    edges = [-3 * pi, -pi, 0.0, pi, 3 * pi]
    angles = [e + d for e in edges for d in (-1e-12, -4e-16, 0.0, 4e-16, 1e-12)]
    angles += list(np.linspace(-20.0, 20.0, 4001)) + [np.nextafter(-pi, 0.0), np.nextafter(pi, 0.0)]
    for a in angles:
        want = (a + pi) % (2 * pi) - pi
        got = _wrap_pi(a)
        assert got == want, (a, got, want)
