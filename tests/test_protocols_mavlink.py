"""MAVLink mapping: every packet qhil emits parses in a fresh pymavlink parser with MAVLink's units."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from protocols import mavlink_mapping as mm
from protocols.errors import ProtocolError
from protocols.nav_flags import NavFlags
from protocols.zenoh_messages import NavSolution, NavStatus

OK = int(NavFlags.IMU_OK | NavFlags.ALTIMETER_OK | NavFlags.SOLUTION_VALID | NavFlags.COLD_ATOM_GYRO_OK)
YAW = math.radians(30.0)
SOL = NavSolution(
    t_ns=3_723_456_789_012, lat_rad=math.radians(50.8374669), lon_rad=math.radians(-0.1412091), alt_m=3000.25,
    vel_ned=(86.60254, 50.0, -0.123), quat_nb=(math.cos(YAW / 2), 0.0, 0.0, math.sin(YAW / 2)),
    horiz_accuracy_m=12.5, vert_accuracy_m=2.25, gyro_bias_est=(1e-7, 2e-7, 3e-7),
    accel_bias_est=(1e-4, 0.0, -1e-4), flags=OK)
STATUS = NavStatus(t_ns=SOL.t_ns, counters={"imu.received": 19000, "imu.rejected": 600, "imu.lost": 400,
                                            "altimeter.received": 1000, "altimeter.lost": 0},
                   flags=OK, text="")


def parse(data: bytes, key: bytes | None = None) -> list:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    if key is not None:
        parser.signing.secret_key = key
    msgs = parser.parse_buffer(data) or []
    return [m for m in msgs if m.get_type() != "BAD_DATA"]


def emitted(packer: mm.MavlinkPacker) -> bytes:
    msgs = [mm.heartbeat(SOL.flags)] + mm.solution_messages(SOL, body_rates=(0.01, -0.02, 0.03),
                                                            home_alt_m=50.0) + [mm.sys_status(STATUS)]
    return packer.pack_all(msgs)


def test_every_message_parses_with_expected_units() -> None:
    msgs = {m.get_type(): m for m in parse(emitted(mm.MavlinkPacker()))}
    assert set(msgs) == {"HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE_QUATERNION", "ATTITUDE",
                         "ESTIMATOR_STATUS", "SYS_STATUS"}
    for m in msgs.values():
        assert m.get_srcSystem() == 1 and m.get_srcComponent() == 191

    hb = msgs["HEARTBEAT"]
    assert hb.type == 18 and hb.autopilot == 8 and hb.custom_mode == OK and hb.system_status == 4
    assert hb.base_mode == 1 and hb.mavlink_version == 3

    g = msgs["GLOBAL_POSITION_INT"]
    assert g.time_boot_ms == 3_723_456
    assert g.lat == 508374669 and g.lon == -1412091
    assert g.alt == 3000250 and g.relative_alt == 2950250
    assert (g.vx, g.vy, g.vz) == (8660, 5000, -12)
    assert g.hdg == 3000

    q = msgs["ATTITUDE_QUATERNION"]
    assert q.time_boot_ms == 3_723_456
    assert (q.q1, q.q2, q.q3, q.q4) == pytest.approx((math.cos(YAW / 2), 0.0, 0.0, math.sin(YAW / 2)), abs=1e-7)
    assert (q.rollspeed, q.pitchspeed, q.yawspeed) == pytest.approx((0.01, -0.02, 0.03), abs=1e-7)

    a = msgs["ATTITUDE"]
    assert (a.roll, a.pitch) == pytest.approx((0.0, 0.0), abs=1e-7) and a.yaw == pytest.approx(YAW, abs=1e-6)

    e = msgs["ESTIMATOR_STATUS"]
    assert e.time_usec == 3_723_456_789
    assert e.pos_horiz_accuracy == 12.5 and e.pos_vert_accuracy == 2.25
    claimed = 1 | 2 | 4 | 8 | 16 | 32 | 256 | 512
    assert e.flags == claimed

    s = msgs["SYS_STATUS"]
    gyro, accel, baro, gyro2, accel2, ahrs = 1, 2, 8, 0x20000, 0x40000, 0x200000
    assert s.onboard_control_sensors_present == gyro | accel | baro | gyro2 | accel2 | ahrs
    assert s.onboard_control_sensors_health == gyro | accel | baro | gyro2 | ahrs
    assert s.drop_rate_comm == round(10000 * 1000 / 21000)
    assert s.errors_comm == 600 and s.errors_count1 == 1000 and s.errors_count4 == 0


def test_sequence_numbers_increase() -> None:
    seqs = [m.get_seq() for m in parse(emitted(mm.MavlinkPacker(system_id=7, component_id=200)))]
    assert seqs == list(range(len(seqs)))


@settings(max_examples=100, deadline=None)
@given(st.floats(-math.pi / 2, math.pi / 2), st.floats(-math.pi, math.pi), st.floats(-400.0, 20000.0),
       st.tuples(*[st.floats(-300.0, 300.0)] * 3), st.floats(-math.pi, math.pi), st.integers(0, 2 ** 40))
def test_global_position_scaling(lat, lon, alt, vel, yaw, t_ns) -> None:
    sol = NavSolution(t_ns, lat, lon, alt, vel, (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)), 1.0, 1.0,
                      (0.0,) * 3, (0.0,) * 3, int(NavFlags.SOLUTION_VALID))
    (g,) = parse(mm.MavlinkPacker().pack(mm.global_position_int(sol)))
    assert abs(g.lat - lat * 180 / math.pi * 1e7) <= 0.5 + 1e-6
    assert abs(g.lon - lon * 180 / math.pi * 1e7) <= 0.5 + 1e-6
    assert abs(g.alt - alt * 1000) <= 0.5 + 1e-6
    for got, v in zip((g.vx, g.vy, g.vz), vel):
        assert abs(got - v * 100) <= 0.5 + 1e-6
    expected_cdeg = (yaw * 180 / math.pi * 100) % 36000
    diff = abs(g.hdg - expected_cdeg)
    assert min(diff, 36000 - diff) <= 0.5 + 1e-6 and 0 <= g.hdg < 36000
    assert g.time_boot_ms == (t_ns // 10 ** 6) % 2 ** 32


def test_unknown_heading_and_states() -> None:
    sol = NavSolution(0, 0.0, 0.0, 0.0, (0.0,) * 3, (1.0, 0.0, 0.0, 0.0), 1.0, 1.0, (0.0,) * 3, (0.0,) * 3, 0)
    assert mm.global_position_int(sol).hdg == 65535
    assert mm.heartbeat(0).system_status == mavlink.MAV_STATE_BOOT
    assert mm.heartbeat(OK | NavFlags.DEGRADED).system_status == mavlink.MAV_STATE_CRITICAL
    assert mm.estimator_status(sol).flags == mavlink.ESTIMATOR_ACCEL_ERROR
    no_alt = OK & ~NavFlags.ALTIMETER_OK
    assert not mm.estimator_flags(no_alt) & mavlink.ESTIMATOR_POS_VERT_ABS


def test_velocity_clamped_to_int16() -> None:
    sol = NavSolution(0, 0.0, 0.0, 0.0, (400.0, -400.0, 0.0), (1.0, 0.0, 0.0, 0.0), 1.0, 1.0, (0.0,) * 3,
                      (0.0,) * 3, OK)
    (g,) = parse(mm.MavlinkPacker().pack(mm.global_position_int(sol)))
    assert (g.vx, g.vy) == (32767, -32768)


def test_drop_rate_over_window() -> None:
    later = NavStatus(STATUS.t_ns + 10 ** 9, {**STATUS.counters, "imu.received": 19200, "imu.lost": 450},
                      OK, "")
    s = mm.sys_status(later, previous=STATUS)
    assert s.drop_rate_comm == round(10000 * 50 / 250)
    only_imu = mm.sys_status(STATUS, present=["imu"])
    assert only_imu.onboard_control_sensors_present == 1 | 2 | 0x200000
    with pytest.raises(ProtocolError):
        mm.sys_status(STATUS, present=["gps"])


KEY = bytes(range(32))


def test_signed_packets_verify_and_forgeries_fail() -> None:
    data = emitted(mm.MavlinkPacker(signing_key=KEY, link_id=3))
    good = parse(data, key=KEY)
    assert len(good) == 6 and all(m.get_signed() for m in good)
    assert all(m.get_link_id() == 3 for m in good)
    assert parse(data, key=bytes(32)) == []
    unsigned = emitted(mm.MavlinkPacker())
    assert parse(unsigned, key=KEY) == []


def test_configure_signing_on_connection_like_object() -> None:
    class Conn:
        def __init__(self) -> None:
            self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    conn = Conn()
    mm.configure_signing(conn, KEY, link_id=1, initial_timestamp=1000)
    assert conn.mav.signing.secret_key == KEY and conn.mav.signing.sign_outgoing
    assert conn.mav.signing.timestamp == 1000
    with pytest.raises(ProtocolError):
        mm.configure_signing(conn, b"short")


def test_parse_signing_key() -> None:
    raw = bytes(range(200, 232))
    assert mm.parse_signing_key(raw) == raw
    assert mm.parse_signing_key(raw.hex().encode() + b"\n") == raw
    assert mm.parse_signing_key("  " + raw.hex().upper() + "\r\n") == raw
    for bad in (b"", b"\0" * 31, b"\0" * 33, raw.hex()[:62].encode(), (raw.hex()[:63] + "g").encode(),
                b"0123456789abcdef0123456789abcdef"):
        with pytest.raises(ProtocolError) as e:
            mm.parse_signing_key(bad)
        assert "32" in str(e.value) or "64" in str(e.value)


def test_euler_from_quat_against_rotation() -> None:
    roll, pitch, yaw = 0.1, -0.2, 2.5
    cr, sr, cp, sp, cy, sy = (math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2),
                              math.cos(yaw / 2), math.sin(yaw / 2))
    q = (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
         cr * cp * sy - sr * sp * cy)
    assert mm.euler_from_quat(q) == pytest.approx((roll, pitch, yaw), abs=1e-12)
