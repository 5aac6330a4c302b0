"""The true trajectory against an independent geodesic solver and the route's definition."""
import math

import numpy as np
import pytest
from geographiclib.geodesic import Geodesic

from hil import earth, scenario
from hil.trajectory import Route, Trajectory

BRIGHTON = (50.8374669, -0.1412091)
EDINBURGH = (55.9412846, -3.2753782)


def test_geodesic_matches_geographiclib(paper_flight):
    # Karney's geodesic on the WGS-84 surface: distance and initial azimuth.  The path
    # flown 3000 m up is longer by (R + h)/R; its azimuth differs by O(e^2 h / R) ~ 1e-6 rad.
    g = Geodesic.WGS84.Inverse(*BRIGHTON, *EDINBURGH)
    tr = paper_flight.trajectory
    r_mean = math.sqrt(np.prod(earth.radii(math.radians(53.4))))
    assert g["s12"] == pytest.approx(605e3, rel=0.002)  # the paper's 605 km
    assert tr.time_to_destination_s * 100.0 == pytest.approx(g["s12"] * (1 + 3000.0 / r_mean), abs=30.0)
    assert math.degrees(tr.heading0) == pytest.approx(g["azi1"], abs=2e-4)
    # About 100 minutes at 100 m/s (Section 4.2).
    assert 95 * 60 < tr.time_to_destination_s < 105 * 60


def test_flight_ends_over_edinburgh_at_constant_height_and_speed(paper_flight):
    tr = paper_flight.trajectory
    s = tr.state([tr.time_to_destination_s])
    err = earth.horizontal_error(s["lat"], s["lon"], 0.0, math.radians(EDINBURGH[0]), math.radians(EDINBURGH[1]))
    assert err[0] < 1.0
    t = np.linspace(0, tr.duration_s, 50)
    st = tr.state(t)
    np.testing.assert_allclose(st["h"], 3000.0)
    np.testing.assert_allclose(np.linalg.norm(st["vel_ned"], axis=1), 100.0, rtol=1e-12)
    np.testing.assert_allclose(st["euler"][:, :2], 0.0, atol=1e-15)  # straight and level


def test_geodesic_obeys_clairaut(paper_flight):
    # On a surface of revolution a geodesic keeps (R_E + h) cos(lat) sin(psi) constant.
    tr = paper_flight.trajectory
    st = tr.state(np.linspace(0, tr.duration_s, 40))
    _, re = earth.radii(st["lat"])
    c = (re + st["h"]) * np.cos(st["lat"]) * np.sin(st["euler"][:, 2])
    np.testing.assert_allclose(c, c[0], rtol=1e-9)


def test_rhumb_line_keeps_heading_and_reaches_destination():
    tr = Trajectory(Route(path="rhumb"))
    st = tr.state(np.linspace(0, tr.time_to_destination_s, 30))
    np.testing.assert_allclose(st["euler"][:, 2], st["euler"][0, 2], atol=1e-12)
    end = tr.state([tr.time_to_destination_s])
    assert earth.horizontal_error(end["lat"], end["lon"], 0.0, math.radians(EDINBURGH[0]),
                                  math.radians(EDINBURGH[1]))[0] < 1.0
    # The rhumb line is longer than the geodesic, but only slightly over 605 km.
    g = Geodesic.WGS84.Inverse(*BRIGHTON, *EDINBURGH)["s12"]
    assert g < tr.time_to_destination_s * 100.0 < g * 1.002


def test_manoeuvres_turn_and_climb_as_commanded():
    scn = scenario.load("manoeuvres")
    tr = Trajectory(scn.route, scn.duration_s)
    before, after = tr.state([119.0, 181.0]), None
    after = tr.state([181.0])
    # 90 deg turn to the right (plus the tiny geodesic heading drift, < 0.1 deg in a minute).
    dpsi = math.degrees((after["euler"][0, 2] - before["euler"][0, 2] + math.pi) % (2 * math.pi) - math.pi)
    assert dpsi == pytest.approx(90.0, abs=0.1)
    # Coordinated bank at the turn's middle: tan(phi) = V r / g0, r = (pi/2) * 1.875 / 60 s.
    mid = tr.state([150.0])
    assert math.tan(mid["euler"][0, 0]) == pytest.approx(100.0 * (math.pi / 2) * 1.875 / 60.0 / 9.80665, rel=1e-9)
    assert tr.state([420.0])["h"][0] == pytest.approx(4500.0)


def test_increments_are_interval_integrals_not_end_samples():
    # In a turn the yaw rate changes within 5 ms; the increment must equal the integral
    # (here by a fine trapezoid rule), which differs from rate(end) * dt.
    scn = scenario.load("manoeuvres")
    tr = Trajectory(scn.route, scn.duration_s)
    t0, t1 = 125.0, 125.005
    dth, dv = tr.integrate([t0], [t1])
    ts = np.linspace(t0, t1, 2001)
    w, f = tr.body_rates(ts)
    np.testing.assert_allclose(dth[0], np.trapezoid(w, ts, axis=0), rtol=1e-7, atol=1e-16)
    np.testing.assert_allclose(dv[0], np.trapezoid(f, ts, axis=0), rtol=1e-7, atol=1e-14)
    w_end, _ = tr.body_rates([t1])
    assert abs(w_end[0, 2] * 0.005 - dth[0, 2]) > 100 * abs(dth[0, 2] - np.trapezoid(w[:, 2], ts))


def test_initial_state_is_solved_once_per_route_and_each_caller_gets_its_own_arrays():
    """hil.flight.initial_state caches the solved trajectory (replay asks twice per check); the cache must give
    what a fresh solve gives, and a caller that changes its arrays must not change the next caller's."""
    from hil.flight import initial_state, initial_state_of
    route = Route()
    first = initial_state(route, 60.0)
    first.vel_ned[:] = 0.0
    first.euler[:] = 0.0
    again = initial_state(route, 60.0)
    fresh = initial_state_of(Trajectory(route, 60.0))
    assert (again.lat, again.lon, again.h) == (fresh.lat, fresh.lon, fresh.h)
    np.testing.assert_array_equal(again.vel_ned, fresh.vel_ned)
    np.testing.assert_array_equal(again.euler, fresh.euler)
    assert np.linalg.norm(again.vel_ned) > 99.0  # the route's 100 m/s, not the zeros written above
