"""MAVLink that ground stations and autopilots take: the vehicle HEARTBEAT and GPS_INPUT.

Unit checks of :mod:`protocols.mavlink_mapping` against values written from the MAVLink
specification (common.xml enums as literals) and from published GPS-time facts, then one
embedded ``qhil run --gps-input --mavlink-vehicle`` whose GPS_INPUT stream, read by pymavlink on
``udpin:127.0.0.1``, must carry the navigator's positions (``run_solutions.npz``) and accuracies
that the test propagates itself from the error model's equations (a different numerical method:
RK4 on the covariance ODE instead of the service's matrix exponential).
"""
from __future__ import annotations

import datetime as dt
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from protocols import mavlink_mapping as mm
from protocols.nav_flags import NavFlags
from protocols.zenoh_messages import NavSolution

from ground_station import GroundStation

ROOT = Path(__file__).resolve().parents[1]

# common.xml: MAV_TYPE_FIXED_WING 1, MAV_TYPE_ONBOARD_CONTROLLER 18, MAV_AUTOPILOT_GENERIC 0,
# MAV_AUTOPILOT_INVALID 8, MAV_COMP_ID_AUTOPILOT1 1; GPS_FIX_TYPE 1 no fix, 2 2D, 3 3D;
# GPS_INPUT_IGNORE_FLAG ALT 1, HDOP 2, VDOP 4, VEL_HORIZ 8, VEL_VERT 16, SPEED_ACCURACY 32,
# HORIZONTAL_ACCURACY 64, VERTICAL_ACCURACY 128
FIXED_WING, ONBOARD, GENERIC, INVALID = 1, 18, 0, 8
IGN_ALT, IGN_HDOP, IGN_VDOP, IGN_VH, IGN_VV, IGN_SA, IGN_HA, IGN_VA = 1, 2, 4, 8, 16, 32, 64, 128
VEHICLE_VERTICAL_OK = int(NavFlags.SOLUTION_VALID | NavFlags.IMU_OK | NavFlags.ALTIMETER_OK)
YAW = math.radians(30.0)


def solution(flags: int, yaw: float = YAW) -> NavSolution:
    return NavSolution(t_ns=3_723_456_789_012, lat_rad=math.radians(50.8374669), lon_rad=math.radians(-0.1412091),
                       alt_m=3000.25, vel_ned=(86.60254, 50.0, -0.123),
                       quat_nb=(math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)), horiz_accuracy_m=12.5,
                       vert_accuracy_m=2.25, gyro_bias_est=(0.0,) * 3, accel_bias_est=(0.0,) * 3, flags=flags)


def parse(data: bytes) -> list:
    p = mavlink.MAVLink(None)
    return [m for m in p.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]


def unix_ns(text: str) -> int:
    d = dt.datetime.fromisoformat(text) - dt.datetime(1970, 1, 1, tzinfo=dt.timezone.utc)
    return (d.days * 86400 + d.seconds) * 10 ** 9 + d.microseconds * 1000


def gps_week_ms_expected(utc: dt.datetime) -> tuple[int, int]:
    """GPS week and ms of week after 2017-01-01: GPS = UTC + 18 s (IERS), from 1980-01-06."""
    d = utc + dt.timedelta(seconds=18) - dt.datetime(1980, 1, 6, tzinfo=dt.timezone.utc)
    ms = (d.days * 86400 + d.seconds) * 1000 + d.microseconds // 1000
    return ms // (7 * 86400 * 1000), ms % (7 * 86400 * 1000)


def test_vehicle_heartbeat_is_an_autopilot_of_component_1() -> None:
    (hb,) = parse(mm.MavlinkPacker(component_id=mm.VEHICLE_COMPONENT_ID).pack(mm.heartbeat(VEHICLE_VERTICAL_OK, True)))
    assert hb.get_srcComponent() == 1 and hb.get_srcSystem() == 1
    assert hb.type == FIXED_WING and hb.autopilot == GENERIC
    assert hb.custom_mode == VEHICLE_VERTICAL_OK and hb.system_status == 4  # MAV_STATE_ACTIVE
    (default,) = parse(mm.MavlinkPacker().pack(mm.heartbeat(VEHICLE_VERTICAL_OK)))  # unchanged default
    assert (default.type, default.autopilot, default.get_srcComponent()) == (ONBOARD, INVALID, 191)


@pytest.mark.parametrize("utc, week, ms", [
    ("1980-01-06T00:00:00+00:00", 0, 0),                 # the GPS epoch (no leap seconds yet)
    ("2019-04-06T23:59:42+00:00", 2048, 0),              # the 2019 week rollover: GPS 2019-04-07 00:00:00
    ("1999-08-21T23:59:47+00:00", 1024, 0),              # the 1999 rollover: GPS - UTC was 13 s
    ("2017-01-01T00:00:00+00:00", 1930, 18000),          # week 1930 began at GPS 2017-01-01 00:00 (a Sunday)
    ("2016-12-31T23:59:59+00:00", 1930, 16000),          # a second earlier, before the leap: GPS - UTC 17 s
])
def test_gps_week_and_ms_from_utc(utc, week, ms) -> None:
    assert mm.gps_week_ms(unix_ns(utc)) == (week, ms)


def test_gps_time_inverts_with_pymavlinks_reader() -> None:
    """pymavlink's DataFlash reader turns (week, ms) back into Unix time with GPS - UTC = 18 s."""
    from pymavlink.DFReader import DFReaderClock
    for text in ("2026-06-01T12:00:00.250+00:00", "2024-02-29T23:59:59.999+00:00"):
        week, ms = mm.gps_week_ms(unix_ns(text))
        back = DFReaderClock._gpsTimeToTime(None, week, ms)
        assert back == pytest.approx(unix_ns(text) * 1e-9, abs=1e-6)
        assert (week, ms) == gps_week_ms_expected(dt.datetime.fromisoformat(text))


def test_gps_input_fields_in_wire_units() -> None:
    utc = unix_ns("2026-06-01T12:00:00+00:00")
    (g,) = parse(mm.MavlinkPacker().pack(mm.gps_input(solution(VEHICLE_VERTICAL_OK), utc, 0.125)))
    assert g.get_type() == "GPS_INPUT"
    assert g.time_usec == 3_723_456_789 and g.gps_id == 0
    assert (g.time_week, g.time_week_ms) == gps_week_ms_expected(dt.datetime(2026, 6, 1, 12, tzinfo=dt.timezone.utc))
    assert g.fix_type == 3
    assert g.ignore_flags == IGN_HDOP | IGN_VDOP  # no satellites, so no DOP; everything else is filled
    assert g.lat == 508374669 and g.lon == -1412091
    assert g.alt == pytest.approx(3000.25, abs=1e-3)
    assert (g.vn, g.ve, g.vd) == pytest.approx((86.60254, 50.0, -0.123), abs=1e-5)
    assert g.horiz_accuracy == 12.5 and g.vert_accuracy == 2.25 and g.speed_accuracy == 0.125
    assert g.yaw == 3000 and g.satellites_visible == 0
    north = mm.gps_input(solution(VEHICLE_VERTICAL_OK, yaw=0.0), utc, 0.1)
    assert north.yaw == 36000  # 0 means "no yaw" in GPS_INPUT


def test_gps_input_fix_type_and_ignore_flags_follow_the_navigator_state() -> None:
    utc = unix_ns("2026-06-01T12:00:00+00:00")
    no_alt = int(NavFlags.SOLUTION_VALID | NavFlags.IMU_OK)
    g = mm.gps_input(solution(no_alt), utc, 0.125)
    assert g.fix_type == 2 and g.ignore_flags == IGN_HDOP | IGN_VDOP | IGN_ALT | IGN_VV | IGN_VA
    assert g.lat == 508374669 and g.horiz_accuracy == 12.5
    for flags in (int(NavFlags.IMU_OK | NavFlags.ALTIMETER_OK),                              # not valid
                  int(NavFlags.SOLUTION_VALID | NavFlags.ALTIMETER_OK | NavFlags.DEGRADED)):  # IMU lost
        g = mm.gps_input(solution(flags), utc, 0.125)
        assert g.fix_type == 1 and g.yaw == 0
        assert g.ignore_flags == 0xFF  # nothing to use but the "no fix" itself
    degraded = mm.gps_input(solution(VEHICLE_VERTICAL_OK | int(NavFlags.DEGRADED)), utc, None)
    assert degraded.fix_type == 3 and degraded.ignore_flags == IGN_HDOP | IGN_VDOP | IGN_SA


def test_an_accuracy_that_is_unknown_is_flagged_ignored_never_sent_as_zero() -> None:
    """0 would claim perfection and NaN or infinity is no number: each is flagged ignored (common.xml
    GPS_INPUT_IGNORE_FLAGS) and its field left 0, the rest of the message unchanged."""
    import dataclasses
    utc = unix_ns("2026-06-01T12:00:00+00:00")
    sol = solution(VEHICLE_VERTICAL_OK)
    for bad in (0.0, float("nan"), float("inf"), -1.0):
        g = mm.gps_input(dataclasses.replace(sol, horiz_accuracy_m=bad), utc, 0.125)
        assert g.ignore_flags == IGN_HDOP | IGN_VDOP | IGN_HA and g.horiz_accuracy == 0.0 and g.vert_accuracy == 2.25
        g = mm.gps_input(dataclasses.replace(sol, vert_accuracy_m=bad), utc, 0.125)
        assert g.ignore_flags == IGN_HDOP | IGN_VDOP | IGN_VA and g.vert_accuracy == 0.0 and g.horiz_accuracy == 12.5
        g = mm.gps_input(sol, utc, bad)
        assert g.ignore_flags == IGN_HDOP | IGN_VDOP | IGN_SA and g.speed_accuracy == 0.0


# ---------------------------------------------------------------------------
# End to end: qhil run --gps-input --mavlink-vehicle, received by pymavlink.

DURATION_S = 20.0
ORIGIN = "2026-06-01T12:00:00+00:00"
ALT_NOISE_M = 0.001
ALT_RATE_HZ = 15.0  # not a divisor of the 10 Hz solutions: each solution is a different time after its fix
ALT_ACCURACY_M = 2.0 * ALT_NOISE_M  # stated: between the channel's s sqrt(2.5) and s sqrt(5), so the floor binds at times
POS0_M, VEL0_MPS, TILT0_RAD = 2.0, 0.1, 1e-4  # the initial state's 1-sigma per axis, given to the navigator
SCENARIO = (ROOT / "hil" / "scenarios" / "brighton-edinburgh.toml").read_text() \
    .replace('calibration = "running"', f'calibration = "none"\ninitial_position_sigma_m = {POS0_M}\n'
             f'initial_velocity_sigma_mps = {VEL0_MPS}\ninitial_tilt_sigma_rad = {TILT0_RAD}') \
    .replace("noise_m = 0.0", f"noise_m = {ALT_NOISE_M}\naccuracy_m = {ALT_ACCURACY_M}") \
    .replace("rate_hz = 10.0\nnoise_m", f"rate_hz = {ALT_RATE_HZ}\nnoise_m")
WANTED = ("GPS_INPUT", "HEARTBEAT", "GLOBAL_POSITION_INT", "ESTIMATOR_STATUS")


def expected_sigmas(times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(horizontal position 1-sigma m, horizontal velocity 1-sigma m/s) at each time, of the error model in
    hil/error_budget.py's docstring (per axis: dr' = dv, dv' = -g phi + b_a + w_a, phi' = dv/R + eps + w_g,
    biases constant at the aviation grade's 1-sigma, no calibration), from the initial state's given 1-sigma
    (position, velocity, tilt), propagated here by RK4 on P' = F P + P F^T + Q at 1 ms and sampled at each
    time itself (the times fall on the ms grid): an honest accuracy, never 0."""
    from hil.imu_model import grade
    g_ = grade("aviation")
    vrw, arw = g_.accel_noise, g_.gyro_noise  # density convention: the figures are the densities
    lat, h = math.radians(50.8374669), 3000.0
    a, e2 = 6378137.0, 6.69437999014e-3
    s2 = math.sin(lat) ** 2
    r = math.sqrt(a * (1 - e2) / (1 - e2 * s2) ** 1.5 * a / math.sqrt(1 - e2 * s2)) + h
    grav = 9.7803253359 * (1 + 0.00193185265241 * s2) / math.sqrt(1 - e2 * s2) * (1 - 2 * h / a)
    f = np.zeros((5, 5))
    f[0, 1], f[1, 2], f[1, 3], f[2, 1], f[2, 4] = 1.0, -grav, 1.0, 1.0 / r, 1.0
    q = np.diag([0.0, vrw ** 2, arw ** 2, 0.0, 0.0])
    p = np.diag([POS0_M ** 2, VEL0_MPS ** 2, TILT0_RAD ** 2, g_.accel_bias ** 2, g_.gyro_bias ** 2])
    dot = lambda m: f @ m + m @ f.T + q  # noqa: E731
    dt_s = 1e-3
    want_ms = np.round(np.asarray(times_s) * 1000).astype(int)
    out, wanted = {}, set(want_ms.tolist())
    for k in range(int(want_ms.max()) + 1):
        if k in wanted:
            out[k] = (math.sqrt(2 * p[0, 0]), math.sqrt(2 * p[1, 1]))
        k1 = dot(p)
        k2 = dot(p + 0.5 * dt_s * k1)
        k3 = dot(p + 0.5 * dt_s * k2)
        k4 = dot(p + dt_s * k3)
        p = p + dt_s / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return np.array([out[k][0] for k in want_ms]), np.array([out[k][1] for k in want_ms])


def expected_vertical_sigmas(t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(height 1-sigma m, vertical velocity 1-sigma m/s) at each solution time, solved by hand for the
    vertical channel of hil/kernel.py's ``_advance`` (each altimeter fix sets the height; from the second
    on, the vertical velocity is the difference of the last two over their interval T).  The altimeter
    emits at k * round(1e9 / rate) ns, k >= 1 (hil/flight.py), with white noise n_k of 1-sigma s; the
    accelerometer adds its bias b (the aviation grade's 1-sigma, uncalibrated) and white noise of density
    q.  A time tau after fix k (the 2 g / R feedback, below 1e-8 over these tau, left out):
      two or more fixes:  e = n_k + (n_k - n_{k-1}) tau / T + b tau^2 / 2 + noise,
                          var e = s^2 ((1 + tau/T)^2 + (tau/T)^2) + b^2 tau^4 / 4 + q^2 tau^3 / 3,
                          var v = 2 s^2 / T^2 + b^2 tau^2 + q^2 tau
      one fix, at t1:     v(t1) = v0 + b t1 + noise (v0 the initial vertical velocity error, 1-sigma VEL0_MPS), so
                          var e = s^2 + v0^2 tau^2 + b^2 (t1 tau + tau^2 / 2)^2 + q^2 (t1 tau^2 + tau^3 / 3),
                          var v = v0^2 + b^2 (t1 + tau)^2 + q^2 (t1 + tau).
    The height 1-sigma reported is never below the accuracy the altimeter states, ALT_ACCURACY_M."""
    from hil.imu_model import grade
    g_ = grade("aviation")
    b, q, s = g_.accel_bias, g_.accel_noise, ALT_NOISE_M
    period_ns = int(round(1e9 / ALT_RATE_HZ))
    eh, ev = [], []
    for t in np.asarray(t_ns).tolist():
        k = t // period_ns
        assert k >= 1, "every solution here follows a fix"
        tau, tk = (t - k * period_ns) * 1e-9, k * period_ns * 1e-9
        if k >= 2:
            r = tau / (period_ns * 1e-9)
            eh.append(s * s * ((1 + r) ** 2 + r * r) + b * b * tau ** 4 / 4 + q * q * tau ** 3 / 3)
            ev.append(2 * s * s / (period_ns * 1e-9) ** 2 + b * b * tau ** 2 + q * q * tau)
        else:
            v0 = VEL0_MPS
            eh.append(s * s + v0 * v0 * tau * tau + b * b * (tk * tau + tau ** 2 / 2) ** 2
                      + q * q * (tk * tau ** 2 + tau ** 3 / 3))
            ev.append(v0 * v0 + b * b * (tk + tau) ** 2 + q * q * (tk + tau))
    return np.maximum(np.sqrt(eh), ALT_ACCURACY_M), np.sqrt(ev)


@pytest.fixture(scope="module")
def vehicle_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("gps_input")
    (d / "scn.toml").write_text(SCENARIO)
    with GroundStation(WANTED) as gcs:
        r = subprocess.run([sys.executable, "-m", "services.cli.app", "run", "--scenario", str(d / "scn.toml"),
                            "--duration", str(DURATION_S), "--speed", "5", "--mavlink", f"udpout:127.0.0.1:{gcs.port}",
                            "--gps-input", "--mavlink-vehicle", "--gps-time-origin", ORIGIN, "--out", str(d / "run")],
                           cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        gcs.wait_for("GPS_INPUT", int(DURATION_S * 10))
        gcs.wait_for("ESTIMATOR_STATUS", int(DURATION_S * 10))
    got = gcs.got
    return d, got


def test_gps_input_carries_the_navigators_position_and_accuracies(vehicle_run) -> None:
    d, got = vehicle_run
    sol = np.load(d / "run" / "run_solutions.npz")
    t_ns, rows = sol["t_ns"], sol["rows"]
    gps = [m for m in got if m.get_type() == "GPS_INPUT"]
    assert len(t_ns) == int(DURATION_S * 10)
    assert [m.time_usec for m in gps] == (t_ns // 1000).tolist()  # every solution, none lost, in order
    lat = np.round(np.degrees(rows[:, 0]) * 1e7).astype(int)
    lon = np.round(np.degrees(rows[:, 1]) * 1e7).astype(int)
    assert [m.lat for m in gps] == lat.tolist() and [m.lon for m in gps] == lon.tolist()
    assert np.array([m.alt for m in gps]) == pytest.approx(rows[:, 2].astype(np.float32), abs=0)
    vel = np.array([(m.vn, m.ve, m.vd) for m in gps])
    assert vel == pytest.approx(rows[:, 3:6].astype(np.float32), abs=0)
    # accuracies: the error model's, propagated independently here
    h_exp, v_exp = expected_sigmas(t_ns * 1e-9)
    vert_exp, vd_exp = expected_vertical_sigmas(t_ns)
    assert np.array([m.horiz_accuracy for m in gps]) == pytest.approx(h_exp, rel=1e-4, abs=1e-9)
    assert np.array([m.speed_accuracy for m in gps]) == pytest.approx(np.hypot(v_exp, vd_exp), rel=1e-4)
    assert np.array([m.vert_accuracy for m in gps]) == pytest.approx(vert_exp, rel=1e-4)
    # the 10 Hz solutions fall half a period and (within ns) a whole period after a 15 Hz fix: s sqrt(2.5)
    # and s sqrt(5), not the s of a solution at its fix
    assert vert_exp[1:].min() > 1.5 * ALT_NOISE_M and vert_exp.max() > 2.2 * ALT_NOISE_M
    # the stated accuracy is the floor: it binds at some solutions and not at others
    assert (vert_exp == ALT_ACCURACY_M).any() and (vert_exp > ALT_ACCURACY_M).any()
    # the first solution's horizontal accuracy is the given initial uncertainty, sqrt(2) x per axis (0.1 s on)
    assert gps[0].horiz_accuracy == pytest.approx(math.sqrt(2) * POS0_M, rel=1e-3)
    assert h_exp[-1] > 1.3 * h_exp[0]  # the accuracy grows with time: not a constant that happens to fit
    assert min(min(m.horiz_accuracy, m.speed_accuracy, m.vert_accuracy) for m in gps) > 0  # never "perfect"
    # ESTIMATOR_STATUS of each solution carries the same numbers (both float32 on the wire)
    est = {m.time_usec: m for m in got if m.get_type() == "ESTIMATOR_STATUS"}
    assert sorted(est) == [m.time_usec for m in gps]
    assert all((est[m.time_usec].pos_horiz_accuracy, est[m.time_usec].pos_vert_accuracy)
               == (m.horiz_accuracy, m.vert_accuracy) for m in gps)
    # an aided, valid solution with the altimeter: a 3D fix, only the DOPs ignored
    assert {m.fix_type for m in gps} == {3} and {m.ignore_flags for m in gps} == {IGN_HDOP | IGN_VDOP}
    origin = dt.datetime.fromisoformat(ORIGIN)
    for m, t in zip(gps, t_ns.tolist()):
        assert (m.time_week, m.time_week_ms) == gps_week_ms_expected(origin + dt.timedelta(microseconds=t // 1000))
    yaw = (np.degrees([mm.euler_from_quat(q)[2] for q in rows[:, 6:10]]) % 360 * 100).round() % 36000
    assert [m.yaw for m in gps] == [int(y) or 36000 for y in yaw]


def test_vehicle_option_gives_an_autopilot_heartbeat_from_component_1(vehicle_run) -> None:
    _, got = vehicle_run
    hbs = [m for m in got if m.get_type() == "HEARTBEAT"]
    assert len(hbs) >= DURATION_S - 1
    assert all(m.get_srcComponent() == 1 and m.get_srcSystem() == 1 for m in got)
    assert {(m.type, m.autopilot) for m in hbs} == {(FIXED_WING, GENERIC)}


def test_gps_options_need_a_mavlink_output_and_a_zoned_time() -> None:
    def qhil(*a):
        return subprocess.run([sys.executable, "-m", "services.cli.app", *a], cwd=ROOT, capture_output=True, text=True,
                              timeout=120)
    p = qhil("run", "--mavlink", "", "--gps-input")
    assert p.returncode == 2 and "--gps-input needs a --mavlink output" in p.stderr
    p = qhil("run", "--gps-input", "--gps-time-origin", "2026-06-01T12:00:00")
    assert p.returncode == 2 and "zone" in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_navigator_command_speaks_as_component_1_only_as_a_vehicle() -> None:
    """``qhil navigator``'s link identity, and the options ``qhil run --can`` hands its navigator process."""
    from services.cli.app import build_parser
    from services.cli.commands import _component_id, _mavlink_out, _mavlink_out_args
    nav = build_parser("navigator").parse_args
    base = ["navigator", "--can", "virtual:x", "--mavlink", "udpout:127.0.0.1:14550"]
    assert _component_id(nav(base)) == 191
    assert _component_id(nav(base + ["--mavlink-vehicle"])) == 1
    assert _component_id(nav(base + ["--mavlink-vehicle", "--component-id", "7"])) == 7
    run = build_parser("run").parse_args(["run", "--mavlink-vehicle", "--gps-input", "--gps-time-origin", ORIGIN])
    assert _mavlink_out_args(run) == ["--mavlink-vehicle", "--gps-input", "--gps-time-origin", ORIGIN]
    assert _mavlink_out(nav(base + _mavlink_out_args(run))) == {
        "mavlink_vehicle": True, "gps_input": True, "gps_time_origin_ns": unix_ns(ORIGIN)}
    assert _mavlink_out_args(build_parser("run").parse_args(["run"])) == []
