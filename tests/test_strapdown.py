"""Both mechanisations with error-free sensors, and the Schuler oscillation of free-inertial errors."""
import math

import numpy as np
import pytest
from numba import njit

from hil import earth
from hil import strapdown as sd
from hil.flight import realisation_rngs
from hil.navigator import InitialState, Navigator, NavigatorConfig
from hil.study.report import schuler_period_s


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


@njit(cache=False)
def _fly_euler(nav, imu, dt, exact, every, out, drift):
    """The EULER step over ``imu`` (n, 6) at ``dt`` s; ``exact``: take the sines and cosines exactly at
    every step (the step as written before it carried them).  Every ``every`` steps a row of
    lat, lon, roll, pitch, yaw in ``out``; ``drift`` (8,): the largest difference of each carried sine
    and cosine from math.sin / math.cos of the angle it is carried to, over all steps."""
    for i in range(imu.shape[0]):
        if exact:
            nav[sd.TRIG_AGE] = sd.TRIG_EXACT_EVERY
        sd.step_euler(nav, imu[i, :3], imu[i, 3:], dt)
        for k in range(4):
            a = nav[sd.TRIG_AT + k]
            drift[2 * k] = max(drift[2 * k], abs(nav[sd.TRIG0 + 2 * k] - math.sin(a)))
            drift[2 * k + 1] = max(drift[2 * k + 1], abs(nav[sd.TRIG0 + 2 * k + 1] - math.cos(a)))
        if i % every == 0:
            r = i // every
            out[r, 0], out[r, 1] = nav[sd.LAT], nav[sd.LON]
            out[r, 2], out[r, 3], out[r, 4] = nav[sd.ROLL], nav[sd.PITCH], nav[sd.YAW]


def _euler_start(flight):
    i = flight.initial
    return sd.initial_state(i.lat, i.lon, i.h, np.asarray(i.vel_ned, float), *i.euler)


def test_the_euler_steps_carried_sines_and_cosines_stay_within_rounding_of_the_exact_ones(paper_flight):
    # The EULER step carries sin and cos of latitude, roll, pitch and yaw, turning them by each
    # step's change and taking them exactly every TRIG_EXACT_EVERY (1024) steps.  Bound, from the
    # arithmetic: one turn (two products and a sum per value, with |sin d|, |1 - cos d| tiny) rounds
    # by at most about 2 ulp of a number <= 1, 4.4e-16; in the worst case these add up in one
    # direction over 1024 steps: 4.5e-13.  (A truncated series, a turn by the wrong angle or a
    # missing exact take all give far more: a change of 1e-5 rad left out is 1e-5.)
    # Measured with an aviation-grade IMU over the whole flight (its turns, banks and noise).
    imu = paper_flight.measured_imu("aviation", "density", realisation_rngs(1, 0))
    nav = _euler_start(paper_flight)
    drift = np.zeros(8)
    _fly_euler(nav, imu, 1.0 / 200.0, False, 200, np.zeros((len(imu) // 200 + 1, 5)), drift)
    assert drift.max() < 4.5e-13, drift


def test_the_euler_step_with_carried_sines_flies_where_the_exact_one_does(paper_flight):
    # The same flight (aviation grade, every step's sin and cos carried) against the step that takes
    # them exactly at every step.  Bound, from the physics: the carried values are within 4.5e-13 of
    # the exact ones (test above), an attitude error of at most that (rad) in C_b^n; taken as a
    # constant tilt, g x 4.5e-13 rad acting over the whole flight T ~ 6052 s without the Schuler
    # loop's bounding, the horizontal position moves by at most 1/2 g 4.5e-13 T^2 = 8e-5 m, and the
    # attitude by at most 4.5e-13 rad per step's rate term, 1e-9 rad over the flight.  (The two runs
    # also differ at the first bit of every step's rounding; that stays far inside these.)
    imu = paper_flight.measured_imu("aviation", "density", realisation_rngs(1, 0))
    rows = []
    for exact in (False, True):
        out = np.zeros((len(imu) // 200 + 1, 5))
        _fly_euler(_euler_start(paper_flight), imu, 1.0 / 200.0, exact, 200, out, np.zeros(8))
        rows.append(out)
    a, b = rows
    horiz = earth.horizontal_error(a[:, 0], a[:, 1], np.full(len(a), 3000.0), b[:, 0], b[:, 1])
    assert horiz.max() < 8e-5
    assert np.abs(a[:, 2:] - b[:, 2:]).max() < 1e-9
    assert not np.array_equal(a, b)  # the carried values are in use: the runs are not the same bits


def test_an_angle_set_from_outside_makes_the_euler_step_take_its_sines_and_cosines_exactly(paper_flight):
    # Anything that sets latitude or an Euler angle between steps leaves the carried values stale;
    # the step must then take them exactly, giving the very bits of a step told to (age forced).
    imu = paper_flight.measured_imu("aviation", "density", realisation_rngs(1, 0))[:300]
    for slot, change in ((sd.LAT, 1e-4), (sd.ROLL, 0.3), (sd.PITCH, -0.05), (sd.YAW, 2.0)):
        nav = _euler_start(paper_flight)
        for row in imu[:200]:
            sd.step(sd.EULER, nav, row[:3].copy(), row[3:].copy(), 0.005)
        assert 0 < nav[sd.TRIG_AGE] < sd.TRIG_EXACT_EVERY
        nav[slot] += change
        told = nav.copy()
        told[sd.TRIG_AGE] = sd.TRIG_EXACT_EVERY
        for row in imu[200:]:
            sd.step(sd.EULER, nav, row[:3].copy(), row[3:].copy(), 0.005)
            sd.step(sd.EULER, told, row[:3].copy(), row[3:].copy(), 0.005)
        assert np.array_equal(nav[:sd.TRIG_AGE], told[:sd.TRIG_AGE]), slot


def test_a_large_change_of_an_angle_is_turned_exactly():
    # Past TRIG_TURN_MAX the series is not used: sin and cos of the new angle, exactly.
    from hil.strapdown import TRIG_TURN_MAX, _turn
    for a0, d in ((0.3, 2 * TRIG_TURN_MAX), (-1.0, -0.5), (2.0, 1.5)):
        assert _turn(math.sin(a0), math.cos(a0), d, a0 + d) == (math.sin(a0 + d), math.cos(a0 + d))
    s, c = _turn(math.sin(0.3), math.cos(0.3), TRIG_TURN_MAX, 0.3 + TRIG_TURN_MAX)
    assert abs(s - math.sin(0.3 + TRIG_TURN_MAX)) < 4.4e-16 and abs(c - math.cos(0.3 + TRIG_TURN_MAX)) < 4.4e-16
