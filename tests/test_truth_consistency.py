"""The truth held to itself: every shipped scenario and random manoeuvre schedules (hypothesis).

Three independent checks, none of which reads the truth's own integration back:

- each turn changes the heading by the commanded angle, to within the largest geodesic drift the turn
  can carry (|dpsi_geo/dt| = V_h |sin psi tan lat| / (R_E + h) <= V tan(lat_max) / R_E, a bound from the
  route's speed and latitude alone), and each climb changes the height by the commanded height;
- the position obtained by integrating the truth's own NED velocity (classical RK4 on
  dlat/dt = v_N / (R_N + h), dlon/dt = v_E / ((R_E + h) cos lat), a scheme and step of its own) equals
  the truth's position;
- the true increments, navigated by a perfect strapdown (no sensor errors, perfect start), stay on the
  truth to the bound of the integration scheme.  Both mechanisations are first order in the step
  through a manoeuvre (their attitude and velocity updates take each increment's rotation at the start
  of the step, an O(dt^2) local error in a turn whose rate changes), so their error is c dt + O(dt^2):
  halving the step halves it, and the Richardson extrapolation 2 e(dt/2) - e(dt), the error left at
  dt -> 0, is only the O(dt^2) remainder.  A truth whose increments disagree with its positions (a turn
  the positions did not fly: 48 km after 10 minutes) leaves an error that does not shrink with the
  step, and fails both.
"""
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil import earth, scenario
from hil.flight import Flight
from hil.navigator import Navigator, NavigatorConfig
from hil.trajectory import TURN_CHECK_RAD, Manoeuvre, Route, Trajectory

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted(p for d in (ROOT / "hil" / "scenarios", ROOT / "recordings" / "scenarios")
                 for p in d.glob("*.toml") if not p.name.endswith(".sweep.toml"))


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def _assert_manoeuvres_flown(tr: Trajectory):
    v = tr.route.speed_mps
    lat_max = math.radians(max(tr.route.start_lat_deg, tr.route.end_lat_deg)) + 0.05  # the route stays within 3 deg
    _, re = earth.radii(lat_max)
    for m in tr.route.manoeuvres:
        t0, t1 = m.start_s, m.start_s + m.duration_s
        if t1 > tr.duration_s:
            continue
        s = tr.state([t0, t1])
        if m.kind == "climb":
            # The other climbs' shares over the same interval are part of the change too.
            expected = sum(k.change for k in tr.route.manoeuvres
                           if k.kind == "climb" and k.start_s >= t0 and k.start_s + k.duration_s <= t1)
            others = [k for k in tr.route.manoeuvres if k.kind == "climb" and k is not m
                      and k.start_s < t1 and k.start_s + k.duration_s > t0]
            if not others:
                assert s["h"][1] - s["h"][0] == pytest.approx(expected, abs=1e-6)
            continue
        overlapping = [k for k in tr.route.manoeuvres if k.kind == "turn" and k is not m
                       and k.start_s < t1 and k.start_s + k.duration_s > t0]
        if overlapping:
            continue  # an overlapping turn's share over a part of its profile is not a round number
        flown = _wrap(s["euler"][1, 2] - s["euler"][0, 2])
        drift_bound = (v * m.duration_s * math.tan(lat_max) / re) if tr.route.path == "geodesic" else 0.0
        assert abs(_wrap(flown - math.radians(m.change))) <= drift_bound + 1e-9, (m, math.degrees(flown))


def _rk4_position_from_velocity(tr: Trajectory, t_end: float, step: float):
    """lat, lon (rad) at t_end from the truth's velocity and height alone, by RK4 with the given step (s).

    The velocity and height are known functions of time; only the radii depend on the integrated
    latitude, so the truth is sampled once at every half step and the RK4 stages read it from there.
    """
    n = int(math.ceil(t_end / step))
    step = t_end / n
    s = tr.state(np.arange(2 * n + 1) * (step / 2))
    vn, ve, h = s["vel_ned"][:, 0], s["vel_ned"][:, 1], s["h"]

    def rate(i, lat):
        rn, re = earth.radii(lat)
        return np.array([vn[i] / (rn + h[i]), ve[i] / ((re + h[i]) * math.cos(lat))])

    y = np.array([tr.lat0, tr.lon0])
    for k in range(n):
        i = 2 * k
        k1 = rate(i, y[0])
        k2 = rate(i + 1, y[0] + step / 2 * k1[0])
        k3 = rate(i + 1, y[0] + step / 2 * k2[0])
        k4 = rate(i + 2, y[0] + step * k3[0])
        y = y + step / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y


def _assert_position_is_integrated_velocity(tr: Trajectory, t_end: float, step: float = 0.25):
    lat, lon = _rk4_position_from_velocity(tr, t_end, step)
    s = tr.state([t_end])
    err = earth.horizontal_error(lat, lon, s["h"][0], s["lat"][0], s["lon"][0])
    # RK4 at 0.25 s over profiles whose time scale is >= 10 s: a local error ~ V step (step / T)^4, some
    # 1e-6 m a step and under 1 mm over the flight.
    assert float(np.max(err)) < 1e-3


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_every_shipped_scenario_flies_its_manoeuvres_and_its_velocity(path):
    scn = scenario.load(str(path))
    last = max([m.start_s + m.duration_s for m in scn.route.manoeuvres], default=60.0)
    dur = min(scn.duration_s or 1e9, last + 60.0)
    tr = Trajectory(scn.route, dur)
    for m, flown, expected in tr.turn_changes():
        assert abs(_wrap(flown - expected)) <= TURN_CHECK_RAD
    _assert_manoeuvres_flown(tr)
    _assert_position_is_integrated_velocity(tr, dur)


def test_a_turn_the_solver_did_not_fly_is_refused_at_construction(monkeypatch):
    # The check at construction must catch a truth that skipped a turn: here the turns are taken out
    # of the ODE's right-hand side (what an adaptive solver stepping over the whole turn amounts to).
    original = Trajectory._rhs
    monkeypatch.setattr(Trajectory, "_rhs", lambda self, t, y, turns: original(self, t, y, False))
    with pytest.raises(RuntimeError, match="turn at 120.0 s"):
        Trajectory(Route(manoeuvres=(Manoeuvre("turn", 120.0, 60.0, 90.0),)), 300.0)


_turns = st.builds(lambda start, dur, change: Manoeuvre("turn", start, dur, change),
                   st.floats(0.0, 400.0), st.floats(10.0, 120.0),
                   st.floats(-170.0, 170.0).filter(lambda c: abs(c) > 1.0))
_climbs = st.builds(lambda start, dur, change: Manoeuvre("climb", start, dur, change),
                    st.floats(0.0, 400.0), st.floats(30.0, 150.0), st.floats(-1500.0, 1500.0))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(turns=st.lists(_turns, min_size=1, max_size=3), climbs=st.lists(_climbs, max_size=2),
       path=st.sampled_from(["geodesic", "rhumb"]))
def test_random_manoeuvre_schedules_are_flown_as_commanded(turns, climbs, path):
    # A destination 60 km from the start (the route's shooting flies to it; the manoeuvres fly the first 550 s).
    route = Route(end_lat_deg=51.37, end_lon_deg=-0.15, path=path, manoeuvres=tuple(turns + climbs))
    dur = max(m.start_s + m.duration_s for m in route.manoeuvres) + 20.0
    tr = Trajectory(route, dur)  # raises if any turn was not flown
    _assert_manoeuvres_flown(tr)
    _assert_position_is_integrated_velocity(tr, dur)


def _perfect_error(scn, rate_hz: float, duration_s: float, mechanisation: str):
    """Largest horizontal position error (m) and horizontal velocity error (m/s) of a perfect strapdown."""
    s = dataclasses.replace(scn, imu=dataclasses.replace(scn.imu, rate_hz=rate_hz))
    fl = Flight(s, duration_s)
    nav = Navigator(NavigatorConfig(mechanisation=mechanisation, calibration="none"), fl.initial)
    sol = nav.run(fl.imu_t, fl.imu_truth, None, fl.alt_t[:0], fl.alt_h[:0])
    tr = fl.truth_at(sol.t_ns)
    err = earth.horizontal_error(sol.lat, sol.lon, sol.h, tr["lat"], tr["lon"])
    vel = np.linalg.norm((sol.vel_ned - tr["vel_ned"])[:, :2], axis=1)
    return float(err[-1]), float(vel.max())


TURNING = [p for p in SHIPPED if any(m.kind == "turn" for m in scenario.load(str(p)).route.manoeuvres)]


@pytest.mark.parametrize("path", TURNING, ids=[p.stem for p in TURNING])
@pytest.mark.parametrize("mechanisation", ["quaternion", "euler"])
def test_true_increments_navigated_perfectly_stay_on_the_truth_through_every_manoeuvre(path, mechanisation):
    # Each shipped scenario with turns, through its manoeuvres (at most 600 s: the manoeuvres scenario's
    # 90 deg turn, 1500 m climb and 135 deg turn), navigated free-inertial (no altimeter: its vertical loop
    # lags a climb by ~0.03 m/s whatever the step, and Coriolis carries that into the horizontal channel,
    # an error that is the loop's, not the scheme's).
    scn = scenario.load(str(path))
    dur = min(scn.duration_s or 1e9, max(m.start_s + m.duration_s for m in scn.route.manoeuvres) + 120.0, 600.0)
    e1, v1 = _perfect_error(scn, 200.0, dur, mechanisation)
    e2, v2 = _perfect_error(scn, 400.0, dur, mechanisation)
    # First order: halving the step halves the error, to within the O(dt^2) remainder (and 0.1 mm and
    # 1 um/s of rounding, which is what is left where the scheme's error is itself under a millimetre) ...
    assert e2 == pytest.approx(e1 / 2, rel=0.02, abs=1e-4)
    assert v2 == pytest.approx(v1 / 2, rel=0.02, abs=1e-6)
    # ... so what is left at dt -> 0 (Richardson) is under 1 % of the error at 200 Hz: nothing of a truth
    # whose increments and positions disagree (a turn the positions did not fly is 48 km after 10 minutes,
    # whatever the step).
    assert abs(2 * e2 - e1) < 0.01 * e1 + 1e-3
    # The scheme's own size at 200 Hz (measured on the manoeuvres scenario: 0.050 m for the quaternion and
    # 25.6 m for the Euler-angle mechanisation of the paper's eqs. 5-11, whose attitude update takes each
    # step's body rate at the step's start attitude): an order of magnitude of room, and none for a lost turn.
    assert e1 < (0.5 if mechanisation == "quaternion" else 250.0)
