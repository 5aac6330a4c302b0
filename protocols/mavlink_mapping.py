"""Mapping of the navigator's outputs to MAVLink 2 messages (pymavlink ``common`` dialect).

Pure functions: a :class:`~protocols.zenoh_messages.NavSolution` or
:class:`~protocols.zenoh_messages.NavStatus` in, pymavlink message objects
out; :class:`MavlinkPacker` turns them into wire bytes.  Sending them over a
link (``udpout:127.0.0.1:14550``, serial, ...) is the navigator service's
business.

Identity.  qhil's navigator is a navigation component, not a flight
controller: HEARTBEAT ``type = MAV_TYPE_ONBOARD_CONTROLLER`` (it runs on an
onboard computer beside any autopilot; ``MAV_TYPE_GENERIC`` would present it
as a vehicle), ``autopilot = MAV_AUTOPILOT_INVALID`` as the MAVLink
specification asks of non-autopilot components, system id 1 and component
id ``MAV_COMP_ID_ONBOARD_COMPUTER`` (191) by default.  ``base_mode`` has
``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED`` and ``custom_mode`` carries the
:class:`~protocols.nav_flags.NavFlags` word unchanged.

As a vehicle (``heartbeat(flags, vehicle=True)``, ``qhil navigator --mavlink-vehicle``): a ground
station such as QGroundControl makes a vehicle only from an autopilot's heartbeat of component 1, so
the navigator can present itself as one: ``type = MAV_TYPE_FIXED_WING`` (the scenarios fly an
aircraft), ``autopilot = MAV_AUTOPILOT_GENERIC``, component ``MAV_COMP_ID_AUTOPILOT1``
(:data:`VEHICLE_COMPONENT_ID`).  Only for a ground station watching qhil alone: beside a real
autopilot it would be a second vehicle of the same system id.

External navigation source (:func:`gps_input`): GPS_INPUT, which ArduPilot takes with
``GPS_TYPE = 14`` (MAV).  See its docstring for the fields, the fix type and the time fields
(:func:`gps_week_ms`).

Units (MAVLink common.xml): GLOBAL_POSITION_INT lat/lon in degE7, alt and
relative_alt in mm, vx/vy/vz in cm/s (NED), hdg in cdeg (UINT16_MAX when
unknown), time_boot_ms = scenario time in ms (wraps at 2^32);
ATTITUDE_QUATERNION q1..q4 = w, x, y, z rotating body to NED, body rates in
rad/s; ESTIMATOR_STATUS accuracies in m; SYS_STATUS drop rate in c%.

Sensor bits in SYS_STATUS: IMU -> ``3D_GYRO`` and ``3D_ACCEL``; the
cold-atom gyro and accelerometer, a second inertial sensor set, ->
``3D_GYRO2`` and ``3D_ACCEL2``; the altimeter -> ``ABSOLUTE_PRESSURE``; the
navigator's own solution -> ``AHRS``.  While the authenticated IMU profile's collision alarm holds
(NavFlags ``IMU_AUTH_ALARM``: genuine and forged frames for one sequence, a forger on the IMU's CAN
bus), the IMU's bits (``3D_GYRO``, ``3D_ACCEL``) stay present and enabled but are cleared from
``onboard_control_sensors_health``, and the navigator sends one STATUSTEXT at severity CRITICAL when
the alarm is raised (:func:`auth_alarm_statustext`), so a ground station shows both.
"""

from __future__ import annotations

import math
import string
import time
from typing import Iterable, Sequence

from pymavlink.dialects.v20 import common as mavlink

from protocols.errors import ProtocolError, Reason
from protocols.nav_flags import NavFlags
from protocols.zenoh_messages import STREAMS, NavSolution, NavStatus

__all__ = [
    "DEFAULT_SYSTEM_ID", "DEFAULT_COMPONENT_ID", "UINT16_MAX", "time_boot_ms", "euler_from_quat",
    "heartbeat", "global_position_int", "attitude_quaternion", "attitude", "estimator_status",
    "sys_status", "solution_messages", "estimator_flags", "system_state", "sensor_bits",
    "parse_signing_key", "configure_signing", "MavlinkPacker",
    "VEHICLE_COMPONENT_ID", "GPS_EPOCH_UNIX_S", "LEAP_SECONDS", "gps_utc_offset_s", "gps_week_ms",
    "gps_fix_type", "gps_input_ignore_flags", "gps_input", "AUTH_ALARM_TEXT", "auth_alarm_statustext",
]

DEFAULT_SYSTEM_ID = 1
DEFAULT_COMPONENT_ID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
VEHICLE_COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1
"""Component id of the navigator presented as a vehicle (``heartbeat(..., vehicle=True)``): 1."""
UINT16_MAX = 0xFFFF
_NAN3 = (math.nan, math.nan, math.nan)

_SENSOR_OF_STREAM = {
    "imu": mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
    "cold_atom_gyro": mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO2,
    "cold_atom_accel": mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL2,
    "altimeter": mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE,
}
_HEALTH_FLAG_OF_STREAM = {
    "imu": NavFlags.IMU_OK,
    "cold_atom_gyro": NavFlags.COLD_ATOM_GYRO_OK,
    "cold_atom_accel": NavFlags.COLD_ATOM_ACCEL_OK,
    "altimeter": NavFlags.ALTIMETER_OK,
}


def time_boot_ms(t_ns: int) -> int:
    """Scenario time in ns -> MAVLink ``time_boot_ms`` (uint32 ms, wrapping)."""
    return (t_ns // 1_000_000) & 0xFFFFFFFF


def euler_from_quat(q: Sequence[float]) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad, ZYX (aerospace) order, of the body->NED quaternion (w, x, y, z)."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def _clamp(v: int, lo: int, hi: int) -> int:
    return lo if v < lo else hi if v > hi else v


def system_state(flags: int) -> int:
    """HEARTBEAT ``system_status``: BOOT until SOLUTION_VALID, CRITICAL if DEGRADED or the IMU is lost, else ACTIVE."""
    f = NavFlags(flags & 0x7FF)
    if not f & NavFlags.SOLUTION_VALID:
        return mavlink.MAV_STATE_BOOT
    if f & NavFlags.DEGRADED or not f & NavFlags.IMU_OK:
        return mavlink.MAV_STATE_CRITICAL
    return mavlink.MAV_STATE_ACTIVE


def heartbeat(flags: int, vehicle: bool = False) -> mavlink.MAVLink_heartbeat_message:
    """HEARTBEAT of the navigator; ``custom_mode`` = the NavFlags word.

    ``vehicle``: present the navigator as a vehicle to a ground station (``MAV_TYPE_FIXED_WING``,
    ``MAV_AUTOPILOT_GENERIC``; send it from :data:`VEHICLE_COMPONENT_ID`); else a navigation component
    (``MAV_TYPE_ONBOARD_CONTROLLER``, ``MAV_AUTOPILOT_INVALID``)."""
    kind, autopilot = ((mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_GENERIC) if vehicle
                       else (mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID))
    return mavlink.MAVLink_heartbeat_message(
        type=kind, autopilot=autopilot,
        base_mode=mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode=int(flags) & 0xFFFFFFFF,
        system_status=system_state(flags), mavlink_version=3)


def global_position_int(sol: NavSolution, home_alt_m: float = 0.0,
                        geoid_separation_m: float = 0.0) -> mavlink.MAVLink_global_position_int_message:
    """GLOBAL_POSITION_INT from a solution.

    Args:
        sol: the solution (WGS-84 lat/lon rad, ellipsoidal height m, NED velocity m/s).
        home_alt_m: ellipsoidal height of home in m; ``relative_alt`` = alt - home.
        geoid_separation_m: geoid height N above the ellipsoid at the position, in m;
            MAVLink ``alt`` is above mean sea level, H = h - N.  qhil's default 0
            sends the ellipsoidal height.
    """
    vn, ve, vd = sol.vel_ned
    if sol.flags & NavFlags.SOLUTION_VALID:
        yaw = math.degrees(euler_from_quat(sol.quat_nb)[2]) % 360.0
        hdg = round(yaw * 100.0) % 36000
    else:
        hdg = UINT16_MAX
    return mavlink.MAVLink_global_position_int_message(
        time_boot_ms=time_boot_ms(sol.t_ns),
        lat=round(math.degrees(sol.lat_rad) * 1e7),
        lon=round(math.degrees(sol.lon_rad) * 1e7),
        alt=_clamp(round((sol.alt_m - geoid_separation_m) * 1000.0), -(1 << 31), (1 << 31) - 1),
        relative_alt=_clamp(round((sol.alt_m - home_alt_m) * 1000.0), -(1 << 31), (1 << 31) - 1),
        vx=_clamp(round(vn * 100.0), -32768, 32767),
        vy=_clamp(round(ve * 100.0), -32768, 32767),
        vz=_clamp(round(vd * 100.0), -32768, 32767),
        hdg=hdg)


def attitude_quaternion(sol: NavSolution, body_rates: Sequence[float] = _NAN3
                        ) -> mavlink.MAVLink_attitude_quaternion_message:
    """ATTITUDE_QUATERNION: q1..q4 = w, x, y, z (body -> NED); body rates (x, y, z) in rad/s, NaN if unknown."""
    w, x, y, z = sol.quat_nb
    p, q, r = body_rates
    return mavlink.MAVLink_attitude_quaternion_message(
        time_boot_ms=time_boot_ms(sol.t_ns), q1=w, q2=x, q3=y, q4=z,
        rollspeed=p, pitchspeed=q, yawspeed=r, repr_offset_q=(0.0, 0.0, 0.0, 0.0))


def attitude(sol: NavSolution, body_rates: Sequence[float] = _NAN3) -> mavlink.MAVLink_attitude_message:
    """ATTITUDE: roll, pitch, yaw in rad (ZYX Euler angles of body w.r.t. NED), body rates in rad/s."""
    roll, pitch, yaw = euler_from_quat(sol.quat_nb)
    p, q, r = body_rates
    return mavlink.MAVLink_attitude_message(time_boot_ms=time_boot_ms(sol.t_ns), roll=roll, pitch=pitch,
                                            yaw=yaw, rollspeed=p, pitchspeed=q, yawspeed=r)


def estimator_flags(flags: int) -> int:
    """ESTIMATOR_STATUS ``flags`` from NavFlags.

    With SOLUTION_VALID: attitude, horizontal and vertical velocity, relative
    and absolute horizontal position and their predictions are claimed; absolute
    vertical position only with ALTIMETER_OK (the free-inertial vertical
    channel is unstable).  Without the IMU (IMU_OK clear) ``ACCEL_ERROR`` is set.
    """
    out = 0
    if flags & NavFlags.SOLUTION_VALID:
        out |= (mavlink.ESTIMATOR_ATTITUDE | mavlink.ESTIMATOR_VELOCITY_HORIZ | mavlink.ESTIMATOR_VELOCITY_VERT
                | mavlink.ESTIMATOR_POS_HORIZ_REL | mavlink.ESTIMATOR_POS_HORIZ_ABS
                | mavlink.ESTIMATOR_PRED_POS_HORIZ_REL | mavlink.ESTIMATOR_PRED_POS_HORIZ_ABS)
        if flags & NavFlags.ALTIMETER_OK:
            out |= mavlink.ESTIMATOR_POS_VERT_ABS
    if not flags & NavFlags.IMU_OK:
        out |= mavlink.ESTIMATOR_ACCEL_ERROR
    return out


def estimator_status(sol: NavSolution) -> mavlink.MAVLink_estimator_status_message:
    """ESTIMATOR_STATUS: accuracies in m from the solution; no aiding innovations, so test ratios are 0."""
    return mavlink.MAVLink_estimator_status_message(
        time_usec=sol.t_ns // 1000, flags=estimator_flags(sol.flags), vel_ratio=0.0, pos_horiz_ratio=0.0,
        pos_vert_ratio=0.0, mag_ratio=0.0, hagl_ratio=0.0, tas_ratio=0.0,
        pos_horiz_accuracy=sol.horiz_accuracy_m, pos_vert_accuracy=sol.vert_accuracy_m)


def sensor_bits(flags: int, present: Iterable[str] = STREAMS) -> tuple[int, int, int]:
    """(present, enabled, health) SYS_STATUS sensor bitmasks for the configured input ``present`` streams.

    A stream's bits are healthy while its NavFlags bit is set (IMU_OK, COLD_ATOM_*_OK, ALTIMETER_OK); the
    IMU's not while IMU_AUTH_ALARM is set (forged frames on its bus); AHRS while SOLUTION_VALID and not DEGRADED."""
    streams = tuple(present)
    unknown = set(streams) - set(_SENSOR_OF_STREAM)
    if unknown:
        raise ProtocolError(Reason.VALUE, f"unknown stream(s) {sorted(unknown)}; known: {STREAMS}")
    have = mavlink.MAV_SYS_STATUS_AHRS
    healthy = 0
    for s in streams:
        have |= _SENSOR_OF_STREAM[s]
        if flags & _HEALTH_FLAG_OF_STREAM[s] and not (s == "imu" and flags & NavFlags.IMU_AUTH_ALARM):
            healthy |= _SENSOR_OF_STREAM[s]
    if flags & NavFlags.SOLUTION_VALID and not flags & NavFlags.DEGRADED:
        healthy |= mavlink.MAV_SYS_STATUS_AHRS
    return have, have, healthy


def _count(status: NavStatus | None, stream: str, what: str) -> int:
    return 0 if status is None else status.counters.get(f"{stream}.{what}", 0)


def sys_status(status: NavStatus, previous: NavStatus | None = None,
               present: Iterable[str] = STREAMS) -> mavlink.MAVLink_sys_status_message:
    """SYS_STATUS from a NavStatus.

    ``drop_rate_comm`` (c%) = 10000 (rejected + lost) / (received + rejected +
    lost) over all streams, counted since ``previous`` (or since start);
    ``errors_comm`` = all rejected messages since start; ``errors_count1..4`` =
    rejected + lost of the imu, cold_atom_gyro, cold_atom_accel and altimeter
    streams since start (each clipped to 65535).  No battery: voltage
    UINT16_MAX, current and remaining -1.
    """
    streams = tuple(present)
    have, enabled, healthy = sensor_bits(status.flags, streams)
    good = bad = 0
    for s in STREAMS:
        good += _count(status, s, "received") - _count(previous, s, "received")
        bad += (_count(status, s, "rejected") - _count(previous, s, "rejected")
                + _count(status, s, "lost") - _count(previous, s, "lost"))
    total = good + bad
    drop = 0 if total <= 0 else _clamp(round(10000 * bad / total), 0, 10000)
    errors = [_clamp(_count(status, s, "rejected") + _count(status, s, "lost"), 0, UINT16_MAX) for s in STREAMS]
    rejected = _clamp(sum(_count(status, s, "rejected") for s in STREAMS), 0, UINT16_MAX)
    return mavlink.MAVLink_sys_status_message(
        onboard_control_sensors_present=have, onboard_control_sensors_enabled=enabled,
        onboard_control_sensors_health=healthy, load=0, voltage_battery=UINT16_MAX, current_battery=-1,
        battery_remaining=-1, drop_rate_comm=drop, errors_comm=rejected, errors_count1=errors[0],
        errors_count2=errors[1], errors_count3=errors[2], errors_count4=errors[3])


AUTH_ALARM_TEXT = "IMU CAN forgery alarm: forged frames on the bus"
"""STATUSTEXT text when the authenticated IMU profile's collision alarm is raised (at most 50 characters)."""


def auth_alarm_statustext() -> mavlink.MAVLink_statustext_message:
    """STATUSTEXT for the raising of NavFlags IMU_AUTH_ALARM: severity ``MAV_SEVERITY_CRITICAL`` (the primary
    inertial sensor's bus has a forger on it; the navigator believes only frames whose MAC verifies),
    :data:`AUTH_ALARM_TEXT`, one chunk (``id`` 0)."""
    return mavlink.MAVLink_statustext_message(severity=mavlink.MAV_SEVERITY_CRITICAL,
                                              text=AUTH_ALARM_TEXT.encode("ascii"), id=0, chunk_seq=0)


def solution_messages(sol: NavSolution, body_rates: Sequence[float] = _NAN3, home_alt_m: float = 0.0,
                      geoid_separation_m: float = 0.0) -> list:
    """Every per-solution message: GLOBAL_POSITION_INT, ATTITUDE_QUATERNION, ATTITUDE, ESTIMATOR_STATUS."""
    return [global_position_int(sol, home_alt_m, geoid_separation_m), attitude_quaternion(sol, body_rates),
            attitude(sol, body_rates), estimator_status(sol)]


# ---------------------------------------------------------------------------
# GPS_INPUT: the navigator as an autopilot's external position source.

GPS_EPOCH_UNIX_S = 315964800
"""1980-01-06T00:00:00 UTC, the GPS time origin, in Unix seconds."""
LEAP_SECONDS = (  # (Unix second from which it holds, GPS - UTC in s): IERS Bulletin C, 1981-2017
    (362793600, 1), (394329600, 2), (425865600, 3), (489024000, 4), (567993600, 5), (631152000, 6),
    (662688000, 7), (709948800, 8), (741484800, 9), (773020800, 10), (820454400, 11), (867715200, 12),
    (915148800, 13), (1136073600, 14), (1230768000, 15), (1341100800, 16), (1435708800, 17),
    (1483228800, 18))
"""GPS - UTC after each leap second since the GPS epoch.  The last is 2017-01-01; a leap second
announced later (IERS Bulletin C) must be added here."""
_WEEK_S = 7 * 86400
_GPS_IGNORE_ALWAYS = (mavlink.GPS_INPUT_IGNORE_FLAG_HDOP | mavlink.GPS_INPUT_IGNORE_FLAG_VDOP)
_GPS_IGNORE_VERTICAL = (mavlink.GPS_INPUT_IGNORE_FLAG_ALT | mavlink.GPS_INPUT_IGNORE_FLAG_VEL_VERT
                        | mavlink.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY)


def gps_utc_offset_s(unix_s: float) -> int:
    """GPS - UTC (s) at the UTC instant ``unix_s`` (Unix seconds): the leap seconds since 1980."""
    off = 0
    for since, n in LEAP_SECONDS:
        if unix_s >= since:
            off = n
    return off


def gps_week_ms(utc_ns: int) -> tuple[int, int]:
    """(GPS week, ms of the week) of the UTC instant ``utc_ns`` (ns since the Unix epoch, UTC).

    GPS time = UTC + :func:`gps_utc_offset_s`, counted from :data:`GPS_EPOCH_UNIX_S`; the week is the
    full week number (not modulo 1024), as GPS_INPUT's uint16 ``time_week`` carries it."""
    utc_ms = utc_ns // 1_000_000
    gps_ms = utc_ms + 1000 * (gps_utc_offset_s(utc_ms / 1000.0) - GPS_EPOCH_UNIX_S)
    if gps_ms < 0:
        raise ProtocolError(Reason.RANGE, f"UTC {utc_ns} ns is before the GPS epoch (1980-01-06)")
    week, ms = divmod(gps_ms, _WEEK_S * 1000)
    return int(week), int(ms)


def gps_fix_type(flags: int) -> int:
    """GPS_INPUT ``fix_type`` from the navigator's state.

    No fix (``GPS_FIX_TYPE_NO_FIX``) without SOLUTION_VALID, or while IMU_OK is clear (the solution is
    being bridged over a gap or a bad sample, not navigated); a 3D fix with ALTIMETER_OK (the vertical
    channel is held by the altimeter); else a 2D fix (the free-inertial vertical channel is unstable).
    DEGRADED alone keeps the fix: the accuracies say how good it is."""
    f = int(flags)
    if not f & NavFlags.SOLUTION_VALID or not f & NavFlags.IMU_OK:
        return mavlink.GPS_FIX_TYPE_NO_FIX
    return mavlink.GPS_FIX_TYPE_3D_FIX if f & NavFlags.ALTIMETER_OK else mavlink.GPS_FIX_TYPE_2D_FIX


def known_accuracy(sigma: float | None) -> bool:
    """Whether a 1-sigma accuracy is one to send: finite and above 0 (0 would claim perfection: an accuracy
    that is unknown is flagged ignored instead)."""
    return sigma is not None and math.isfinite(sigma) and sigma > 0


def gps_input_ignore_flags(fix_type: int, have_speed_accuracy: bool = True, have_horizontal_accuracy: bool = True,
                           have_vertical_accuracy: bool = True) -> int:
    """GPS_INPUT ``ignore_flags`` for what :func:`gps_input` fills.

    Always ignored: HDOP and VDOP (no satellites: a dilution of precision does not exist for an
    inertial solution; the accuracies are given instead).  Without a 3D fix: altitude, vertical
    velocity and vertical accuracy.  Without a fix: everything but the position fields' zeros
    (horizontal velocity and every accuracy too).  Each accuracy when none is known (the ``have_*``
    arguments false: :func:`known_accuracy`)."""
    out = _GPS_IGNORE_ALWAYS
    if fix_type < mavlink.GPS_FIX_TYPE_3D_FIX:
        out |= _GPS_IGNORE_VERTICAL
    if fix_type < mavlink.GPS_FIX_TYPE_2D_FIX:
        out |= (mavlink.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ | mavlink.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY
                | mavlink.GPS_INPUT_IGNORE_FLAG_HORIZONTAL_ACCURACY)
    if not have_speed_accuracy:
        out |= mavlink.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY
    if not have_horizontal_accuracy:
        out |= mavlink.GPS_INPUT_IGNORE_FLAG_HORIZONTAL_ACCURACY
    if not have_vertical_accuracy:
        out |= mavlink.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY
    return out


def gps_input(sol: NavSolution, utc_ns: int, speed_accuracy_mps: float | None = None,
              geoid_separation_m: float = 0.0, gps_id: int = 0) -> mavlink.MAVLink_gps_input_message:
    """GPS_INPUT from a solution: the navigator as an autopilot's position source (ArduPilot GPS_TYPE 14).

    Args:
        sol: the solution.
        utc_ns: UTC of the solution's instant, ns since the Unix epoch (the navigator service: the
            time origin of the run + ``sol.t_ns``); gives ``time_week`` / ``time_week_ms``
            (:func:`gps_week_ms`).
        speed_accuracy_mps: 1-sigma velocity accuracy (m/s) from the navigator's covariance, or None
            (then flagged ignored, as is any accuracy that is not finite and above 0: never sent as 0).
        geoid_separation_m: as for :func:`global_position_int`: ``alt`` = h - N (default 0: ellipsoidal).
        gps_id: the GPS instance (0: the first).

    Fields: ``time_usec`` = scenario time in us (time since boot, as every other message's time);
    lat/lon degE7; ``alt`` m; vn/ve/vd m/s; ``horiz_accuracy`` = the solution's
    ``horiz_accuracy_m`` (1-sigma, root-sum-square of north and east), ``vert_accuracy`` = its
    ``vert_accuracy_m``; ``fix_type`` by :func:`gps_fix_type`; ``ignore_flags`` by
    :func:`gps_input_ignore_flags`; ``satellites_visible`` 0 (there are none: an autopilot's checks that
    count satellites or DOP must be off for this source, e.g. ArduPilot EK3_GPS_CHECK 0); ``yaw`` the
    heading in cdeg, 36000 for north, 0 when unknown (no valid solution).
    """
    fix = gps_fix_type(sol.flags)
    week, week_ms = gps_week_ms(utc_ns)
    valid = fix >= mavlink.GPS_FIX_TYPE_2D_FIX
    vertical = fix >= mavlink.GPS_FIX_TYPE_3D_FIX
    have_sa = valid and known_accuracy(speed_accuracy_mps)
    have_h = valid and known_accuracy(sol.horiz_accuracy_m)
    have_v = vertical and known_accuracy(sol.vert_accuracy_m)
    vn, ve, vd = sol.vel_ned
    if valid:
        yaw = round((math.degrees(euler_from_quat(sol.quat_nb)[2]) % 360.0) * 100.0) % 36000
        yaw = yaw or 36000
    else:
        yaw = 0
    return mavlink.MAVLink_gps_input_message(
        time_usec=sol.t_ns // 1000, gps_id=gps_id, ignore_flags=gps_input_ignore_flags(fix, have_sa, have_h, have_v),
        time_week_ms=week_ms, time_week=week, fix_type=fix,
        lat=round(math.degrees(sol.lat_rad) * 1e7) if valid else 0,
        lon=round(math.degrees(sol.lon_rad) * 1e7) if valid else 0,
        alt=float(sol.alt_m - geoid_separation_m) if vertical else 0.0,
        hdop=0.0, vdop=0.0,
        vn=float(vn) if valid else 0.0, ve=float(ve) if valid else 0.0, vd=float(vd) if vertical else 0.0,
        speed_accuracy=float(speed_accuracy_mps) if have_sa else 0.0,
        horiz_accuracy=float(sol.horiz_accuracy_m) if have_h else 0.0,
        vert_accuracy=float(sol.vert_accuracy_m) if have_v else 0.0,
        satellites_visible=0, yaw=yaw)


# ---------------------------------------------------------------------------
# Signing and packing.

_HEX = set(string.hexdigits.encode())
_WHITESPACE = set(b" \t\r\n")
_SIGNING_EPOCH_S = 1420070400  # 2015-01-01T00:00:00Z, MAVLink 2 signing timestamp origin


def parse_signing_key(data: bytes | str) -> bytes:
    """The 32-byte MAVLink 2 signing key from a key file's contents.

    Accepted: exactly 32 raw bytes, or 64 hexadecimal digits (surrounding
    whitespace, such as a final newline, is ignored).

    Raises:
        ProtocolError: ``VALUE`` with what was found instead.
    """
    if isinstance(data, str):
        data = data.encode("utf-8")
    if not isinstance(data, (bytes, bytearray)):
        raise ProtocolError(Reason.VALUE, f"signing key must be bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) == 32:
        if all(b in _HEX or b in _WHITESPACE for b in data):
            raise ProtocolError(Reason.VALUE, "signing key file holds 32 hex characters (a 16-byte key); "
                                              "MAVLink 2 needs 32 bytes: 64 hex digits or 32 raw bytes")
        return data
    text = data.strip()
    if len(text) == 64 and all(b in _HEX for b in text):
        return bytes.fromhex(text.decode("ascii"))
    raise ProtocolError(Reason.VALUE, f"signing key file holds {len(data)} bytes; expected exactly 32 raw "
                                      "bytes or 64 hexadecimal digits")


def configure_signing(target, key: bytes, link_id: int = 0, initial_timestamp: int | None = None,
                      sign_outgoing: bool = True) -> None:
    """Enable MAVLink 2 signing on a pymavlink ``MAVLink`` instance or a ``mavutil`` connection.

    Args:
        target: ``MAVLink`` object, or anything with a ``.mav`` attribute holding one.
        key: the 32-byte secret (see :func:`parse_signing_key`).
        link_id: signing link id, 0..255.
        initial_timestamp: signing timestamp in 10 us units since 2015-01-01 UTC;
            default: now, as mavutil does.  It must increase per link.
        sign_outgoing: sign what this side sends.

    A receiver configured with the key drops unsigned or forged packets.
    """
    if not isinstance(key, (bytes, bytearray)) or len(key) != 32:
        raise ProtocolError(Reason.VALUE, "MAVLink 2 signing key must be exactly 32 bytes")
    if not 0 <= link_id <= 255:
        raise ProtocolError(Reason.RANGE, f"signing link id {link_id} outside 0..255")
    mav = getattr(target, "mav", target)
    if initial_timestamp is None:
        initial_timestamp = int((max(time.time(), _SIGNING_EPOCH_S) - _SIGNING_EPOCH_S) * 100_000)
    mav.signing.secret_key = bytes(key)
    mav.signing.sign_outgoing = sign_outgoing
    mav.signing.allow_unsigned_callback = None
    mav.signing.link_id = link_id
    mav.signing.timestamp = initial_timestamp


class MavlinkPacker:
    """Turns message objects into MAVLink 2 wire bytes with one sequence counter (and optional signing).

    Args:
        system_id: MAVLink system id (default 1).
        component_id: MAVLink component id (default MAV_COMP_ID_ONBOARD_COMPUTER, 191).
        signing_key: 32-byte key to sign every packet, or None.
        link_id: signing link id.
    """

    def __init__(self, system_id: int = DEFAULT_SYSTEM_ID, component_id: int = DEFAULT_COMPONENT_ID,
                 signing_key: bytes | None = None, link_id: int = 0) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        if signing_key is not None:
            configure_signing(self.mav, signing_key, link_id)

    def pack(self, msg) -> bytes:
        """One packet's bytes; advances the packet sequence number as ``MAVLink.send`` does."""
        buf = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        self.mav.total_packets_sent += 1
        self.mav.total_bytes_sent += len(buf)
        return buf

    def pack_all(self, msgs: Iterable) -> bytes:
        """Several packets back to back."""
        return b"".join(self.pack(m) for m in msgs)
