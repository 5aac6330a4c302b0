"""Zenoh key expressions and payload codecs for qhil's non-CAN sensors and outputs.

Key expressions (``<vehicle>`` is a vehicle id, see :func:`validate_chunk`)::

    qhil/<vehicle>/cold_atom/gyro      ColdAtomMeasurement, sensor "gyro"
    qhil/<vehicle>/cold_atom/accel     ColdAtomMeasurement, sensor "accel"
    qhil/<vehicle>/altimeter           AltimeterSample
    qhil/<vehicle>/truth               TruthSample
    qhil/<vehicle>/nav/solution        NavSolution
    qhil/<vehicle>/nav/status          NavStatus
    qhil/<vehicle>/health/<service>    liveliness token of a running service
    qhil/<vehicle>/clock/start         JSON epoch of the run (services.bus.common)
    qhil/<vehicle>/clock/done/<svc>    JSON end-of-stream notice of one emulator

Every payload carries its own scenario time (Zenoh re-stamps its
timestamps).  Binary payloads are fixed-layout little-endian::

    offset 0  magic   2 bytes  b"QH"
    offset 2  version uint8    1
    offset 3  type    uint8    message type code (table below)
    offset 4  body    fixed length per type
    end - 4   crc     uint32   CRC-32/ISO-HDLC (zlib.crc32) of every byte before it

``NavStatus`` is UTF-8 JSON (it carries a free-form counter map and text).
Each type has a schema name, declared in the Zenoh encoding as
``zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(SCHEMA)`` (JSON:
``APPLICATION_JSON``); :func:`encoding_of` gives (mime, schema).

Angles are rad, positions geodetic WGS-84 (latitude, longitude in rad,
ellipsoidal height in m), velocities NED in m/s, quaternions (w, x, y, z)
rotating body-frame vectors into NED (v_n = q v_b q*), times in ns of
scenario time.
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from dataclasses import dataclass, field
from typing import Union

from protocols.errors import ProtocolError, Reason

__all__ = [
    "ColdAtomMeasurement", "AltimeterSample", "TruthSample", "NavSolution", "NavStatus", "Message",
    "SCHEMA_COLD_ATOM", "SCHEMA_ALTIMETER", "SCHEMA_TRUTH", "SCHEMA_NAV_SOLUTION", "SCHEMA_NAV_STATUS",
    "SCHEMAS", "MAGIC", "VERSION", "encode", "decode", "schema_of", "encoding_of",
    "validate_chunk", "key_cold_atom", "key_altimeter", "key_truth", "key_nav_solution",
    "key_nav_status", "key_health", "key_health_all", "key_clock_start", "key_clock_done", "key_clock_done_all",
    "VehicleKeys", "counter_key", "STREAMS",
]

MAGIC = b"QH"
VERSION = 1

SCHEMA_COLD_ATOM = "qhil.ColdAtomMeasurement/1"
SCHEMA_ALTIMETER = "qhil.AltimeterSample/1"
SCHEMA_TRUTH = "qhil.TruthSample/1"
SCHEMA_NAV_SOLUTION = "qhil.NavSolution/1"
SCHEMA_NAV_STATUS = "qhil.NavStatus/1"

MIME_BINARY = "application/octet-stream"
MIME_JSON = "application/json"

_U64_MAX = (1 << 64) - 1
_U32_MAX = (1 << 32) - 1
_QUAT_NORM_TOL = 1e-6

# ---------------------------------------------------------------------------
# Key expressions.

_FORBIDDEN = set("/*$#?")


def validate_chunk(name: str, what: str = "vehicle id") -> str:
    """Check that ``name`` can be one Zenoh key chunk: non-empty, no ``/ * $ # ?``, no whitespace/control chars.

    Raises:
        ProtocolError: ``KEY`` with what is wrong.
    """
    if not isinstance(name, str) or not name:
        raise ProtocolError(Reason.KEY, f"{what} must be a non-empty string, got {name!r}")
    bad = sorted({ch for ch in name if ch in _FORBIDDEN or ch.isspace() or not ch.isprintable()})
    if bad:
        raise ProtocolError(Reason.KEY, f"{what} {name!r} contains {''.join(bad)!r}; "
                                        "'/', '*', '$', '#', '?' and whitespace are not allowed")
    return name


def key_cold_atom(vehicle: str, sensor: str) -> str:
    """``qhil/<vehicle>/cold_atom/<sensor>``, sensor ``"gyro"`` or ``"accel"``."""
    if sensor not in ("gyro", "accel"):
        raise ProtocolError(Reason.KEY, f"cold-atom sensor must be 'gyro' or 'accel', not {sensor!r}")
    return f"qhil/{validate_chunk(vehicle)}/cold_atom/{sensor}"


def _vehicle_key(suffix: str, doc: str):
    """A key builder ``(vehicle) -> "qhil/<vehicle>/<suffix>"`` (the vehicle id checked), with ``doc``."""
    def key(vehicle: str) -> str:
        return f"qhil/{validate_chunk(vehicle)}/{suffix}"
    key.__doc__ = f"``qhil/<vehicle>/{suffix}``{doc}"
    return key


def _service_key(middle: str, doc: str):
    """A key builder ``(vehicle, service) -> "qhil/<vehicle>/<middle>/<service>"`` (both names checked)."""
    def key(vehicle: str, service: str) -> str:
        return f"qhil/{validate_chunk(vehicle)}/{middle}/{validate_chunk(service, 'service name')}"
    key.__doc__ = f"``qhil/<vehicle>/{middle}/<service>``{doc}"
    return key


key_altimeter = _vehicle_key("altimeter", ".")
key_truth = _vehicle_key("truth", ".")
key_nav_solution = _vehicle_key("nav/solution", ".")
key_nav_status = _vehicle_key("nav/status", ".")
key_health = _service_key("health", ": the liveliness token a running service declares.")
key_health_all = _vehicle_key("health/*", ": the pattern a health watcher subscribes to.")
key_clock_start = _vehicle_key("clock/start", ": the navigator's JSON epoch (wall-clock ns of scenario time 0, "
                                              "speed factor, wall-clock ns at which it was issued).")
key_clock_done = _service_key("clock/done", ": an emulator's JSON end-of-stream notice (last data time ns, count).")
key_clock_done_all = _vehicle_key("clock/done/*", ": the pattern the navigator subscribes to for end-of-stream "
                                                  "notices.")


@dataclass(frozen=True)
class VehicleKeys:
    """Every key expression of one vehicle."""

    vehicle: str
    cold_atom_gyro: str = field(init=False)
    cold_atom_accel: str = field(init=False)
    altimeter: str = field(init=False)
    truth: str = field(init=False)
    nav_solution: str = field(init=False)
    nav_status: str = field(init=False)
    health_all: str = field(init=False)
    clock_start: str = field(init=False)
    clock_done_all: str = field(init=False)

    def __post_init__(self) -> None:
        v = self.vehicle
        for name, value in (("cold_atom_gyro", key_cold_atom(v, "gyro")),
                            ("cold_atom_accel", key_cold_atom(v, "accel")),
                            ("altimeter", key_altimeter(v)), ("truth", key_truth(v)),
                            ("nav_solution", key_nav_solution(v)), ("nav_status", key_nav_status(v)),
                            ("health_all", key_health_all(v)), ("clock_start", key_clock_start(v)),
                            ("clock_done_all", key_clock_done_all(v))):
            object.__setattr__(self, name, value)

    def health(self, service: str) -> str:
        """``qhil/<vehicle>/health/<service>``."""
        return key_health(self.vehicle, service)

    def clock_done(self, service: str) -> str:
        """``qhil/<vehicle>/clock/done/<service>``."""
        return key_clock_done(self.vehicle, service)


# ---------------------------------------------------------------------------
# Messages.

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


@dataclass(frozen=True)
class ColdAtomMeasurement:
    """One cold-atom interferometer measurement window (2 Hz nominal).

    Attributes:
        sensor: ``"gyro"`` or ``"accel"``.
        sensor_id: which sensor of that kind, uint32.
        seq: measurement counter, uint32, wrapping; gaps mean lost windows.
        t0_ns: start of the sensitive window, scenario time in ns.
        t1_ns: end of the sensitive window, ns; t1_ns > t0_ns.
        integral: over [t0, t1], body x, y, z: for ``gyro`` the integral of
            angular rate (rad); for ``accel`` the integral of specific force (m/s).
        sigma: 1-sigma noise of the window-MEAN rate per axis: rad/s for
            ``gyro``, m/s^2 for ``accel``; finite and >= 0.
        valid: False is a null measurement (input outside the dynamic range):
            then ``integral`` and ``sigma`` are NaN on every axis.
    """

    sensor: str
    sensor_id: int
    seq: int
    t0_ns: int
    t1_ns: int
    integral: Vec3
    sigma: Vec3
    valid: bool = True


@dataclass(frozen=True)
class AltimeterSample:
    """One altimeter reading.

    Attributes:
        seq: sample counter, uint32, wrapping.
        t_ns: measurement time, scenario time in ns.
        altitude_m: WGS-84 ellipsoidal height in m.
        sigma_m: the 1-sigma accuracy the altimeter states for the reading, m, finite and >= 0 (0: none
            stated); the navigator's vertical accuracy never reports below it.
        valid: False: no reading; ``altitude_m`` and ``sigma_m`` are NaN.
    """

    seq: int
    t_ns: int
    altitude_m: float
    sigma_m: float
    valid: bool = True


@dataclass(frozen=True)
class TruthSample:
    """The true vehicle state from the trajectory generator.

    Attributes:
        t_ns: scenario time in ns.
        lat_rad, lon_rad: geodetic WGS-84 latitude and longitude in rad.
        alt_m: WGS-84 ellipsoidal height in m.
        vel_ned: velocity north, east, down in m/s.
        quat_nb: attitude (w, x, y, z), rotating body vectors to NED; unit norm.
    """

    t_ns: int
    lat_rad: float
    lon_rad: float
    alt_m: float
    vel_ned: Vec3
    quat_nb: Quat


@dataclass(frozen=True)
class NavSolution:
    """The navigator's output.

    Attributes:
        t_ns: scenario time of the solution in ns.
        lat_rad, lon_rad: geodetic WGS-84 latitude and longitude in rad.
        alt_m: WGS-84 ellipsoidal height in m.
        vel_ned: velocity north, east, down in m/s.
        quat_nb: attitude (w, x, y, z), rotating body vectors to NED; unit norm.
        horiz_accuracy_m: 1-sigma horizontal position error in m, as
            sqrt(sigma_N^2 + sigma_E^2); finite, >= 0.
        vert_accuracy_m: 1-sigma vertical position error in m; finite, >= 0.
        gyro_bias_est: estimated gyro bias, body x, y, z in rad/s.
        accel_bias_est: estimated accelerometer bias, body x, y, z in m/s^2.
        flags: :class:`protocols.nav_flags.NavFlags` bits, uint32.
    """

    t_ns: int
    lat_rad: float
    lon_rad: float
    alt_m: float
    vel_ned: Vec3
    quat_nb: Quat
    horiz_accuracy_m: float
    vert_accuracy_m: float
    gyro_bias_est: Vec3
    accel_bias_est: Vec3
    flags: int


STREAMS = ("imu", "cold_atom_gyro", "cold_atom_accel", "altimeter")
"""Input streams the navigator counts."""


def counter_key(stream: str, what: str) -> str:
    """Counter name ``<stream>.<what>``, e.g. ``imu.rejected``; ``what`` is received, rejected or lost.

    ``received`` counts messages decoded and used, ``rejected`` messages that
    failed to decode (any :class:`~protocols.errors.Reason`), ``lost`` those
    inferred missing from sequence-counter gaps.  Finer keys such as
    ``imu.rejected.crc`` may be added; :mod:`protocols.mavlink_mapping` sums
    only the three plain keys.
    """
    if what not in ("received", "rejected", "lost"):
        raise ProtocolError(Reason.VALUE, f"counter kind must be received, rejected or lost, not {what!r}")
    return f"{stream}.{what}"


@dataclass(frozen=True)
class NavStatus:
    """Navigator health, published at a low rate.

    Attributes:
        t_ns: scenario time in ns.
        counters: cumulative counters since start, names from :func:`counter_key`; values >= 0.
        flags: :class:`protocols.nav_flags.NavFlags` bits, uint32.
        text: one human-readable line (may be empty).
    """

    t_ns: int
    counters: dict[str, int]
    flags: int
    text: str = ""


Message = Union[ColdAtomMeasurement, AltimeterSample, TruthSample, NavSolution, NavStatus]

# ---------------------------------------------------------------------------
# Binary codec.

_HEADER = struct.Struct("<2sBB")
_CRC = struct.Struct("<I")
_COLD_BODY = struct.Struct("<BBHIIQQ3d3d")
_ALT_BODY = struct.Struct("<B3sIQdd")
_ALT_RESERVED = bytes(3)
"""The altimeter body's three reserved bytes: sent zero; anything else is refused, so that a decoded
message encodes back to the bytes it came from."""
_TRUTH_BODY = struct.Struct("<Q3d3d4d")
_NAV_BODY = struct.Struct("<Q3d3d4ddd3d3dI")

_SENSOR_CODES = {"gyro": 0, "accel": 1}
_SENSOR_NAMES = {0: "gyro", 1: "accel"}


class _Kind:
    __slots__ = ("cls", "schema", "code", "body")

    def __init__(self, cls: type, schema: str, code: int, body: struct.Struct | None) -> None:
        self.cls, self.schema, self.code, self.body = cls, schema, code, body


_KINDS = (
    _Kind(ColdAtomMeasurement, SCHEMA_COLD_ATOM, 1, _COLD_BODY),
    _Kind(AltimeterSample, SCHEMA_ALTIMETER, 2, _ALT_BODY),
    _Kind(TruthSample, SCHEMA_TRUTH, 3, _TRUTH_BODY),
    _Kind(NavSolution, SCHEMA_NAV_SOLUTION, 4, _NAV_BODY),
    _Kind(NavStatus, SCHEMA_NAV_STATUS, 5, None),
)
_BY_CLASS = {k.cls: k for k in _KINDS}
_BY_SCHEMA = {k.schema: k for k in _KINDS}

SCHEMAS: dict[str, type] = {k.schema: k.cls for k in _KINDS}
"""Schema name -> message class."""


def _kind(kind: str | type) -> _Kind:
    k = _BY_SCHEMA.get(kind) if isinstance(kind, str) else _BY_CLASS.get(kind)
    if k is None:
        raise ProtocolError(Reason.SCHEMA, f"unknown qhil message type {kind!r}")
    return k


def schema_of(msg_or_type: Message | type) -> str:
    """Schema name of a message or message class, e.g. ``qhil.ColdAtomMeasurement/1``."""
    cls = msg_or_type if isinstance(msg_or_type, type) else type(msg_or_type)
    return _kind(cls).schema


def encoding_of(msg_or_type: Message | type) -> tuple[str, str]:
    """(MIME type, schema name) to declare as the Zenoh encoding of the payload."""
    schema = schema_of(msg_or_type)
    return (MIME_JSON if schema == SCHEMA_NAV_STATUS else MIME_BINARY), schema


def _bad(detail: str) -> ProtocolError:
    return ProtocolError(Reason.VALUE, detail)


def _time(name: str, t: object) -> int:
    if isinstance(t, bool) or not isinstance(t, int) or not 0 <= t <= _U64_MAX:
        raise ProtocolError(Reason.RANGE, f"{name} must be an int in 0..2^64-1 ns, got {t!r}")
    return int(t)


def _uint(name: str, v: object, top: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= top:
        raise ProtocolError(Reason.RANGE, f"{name} must be an int in 0..{top}, got {v!r}")
    return int(v)


def _vec(name: str, v: object, n: int) -> tuple[float, ...]:
    try:
        out = tuple(float(x) for x in v)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise _bad(f"{name} must be {n} numbers, got {v!r}") from None
    if len(out) != n:
        raise _bad(f"{name} must have {n} components, got {len(out)}")
    return out


def _finite(name: str, values: tuple[float, ...]) -> None:
    if not all(math.isfinite(x) for x in values):
        raise _bad(f"{name} must be finite, got {values}")


def _nonneg(name: str, values: tuple[float, ...]) -> None:
    _finite(name, values)
    if any(x < 0 for x in values):
        raise _bad(f"{name} must be >= 0, got {values}")


def _all_nan(name: str, values: tuple[float, ...]) -> None:
    if not all(math.isnan(x) for x in values):
        raise _bad(f"{name} must be NaN when valid is False, got {values}")


def _geodetic(lat: float, lon: float, alt: float) -> None:
    _finite("position", (lat, lon, alt))
    if not -math.pi / 2 <= lat <= math.pi / 2:
        raise _bad(f"latitude {lat} rad outside [-pi/2, pi/2]")
    if not -math.pi <= lon <= math.pi:
        raise _bad(f"longitude {lon} rad outside [-pi, pi]")


def _quat(q: tuple[float, ...]) -> None:
    _finite("quat_nb", q)
    norm = math.sqrt(sum(x * x for x in q))
    if abs(norm - 1.0) > _QUAT_NORM_TOL:
        raise _bad(f"quat_nb must have unit norm (|q| - 1 <= {_QUAT_NORM_TOL}), |q| = {norm!r}")


def _check_cold(m: ColdAtomMeasurement) -> ColdAtomMeasurement:
    if m.sensor not in _SENSOR_CODES:
        raise _bad(f"cold-atom sensor must be 'gyro' or 'accel', not {m.sensor!r}")
    _uint("sensor_id", m.sensor_id, _U32_MAX)
    _uint("seq", m.seq, _U32_MAX)
    t0, t1 = _time("t0_ns", m.t0_ns), _time("t1_ns", m.t1_ns)
    if t1 <= t0:
        raise _bad(f"window end t1_ns={t1} must be after start t0_ns={t0}")
    integral, sigma = _vec("integral", m.integral, 3), _vec("sigma", m.sigma, 3)
    if type(m.valid) is not bool:
        raise _bad(f"valid must be a bool, got {m.valid!r}")
    if m.valid:
        _finite("integral", integral)
        _nonneg("sigma", sigma)
    else:
        _all_nan("integral", integral)
        _all_nan("sigma", sigma)
    return ColdAtomMeasurement(m.sensor, m.sensor_id, m.seq, t0, t1, integral, sigma, m.valid)


def _check_alt(m: AltimeterSample) -> AltimeterSample:
    _uint("seq", m.seq, _U32_MAX)
    _time("t_ns", m.t_ns)
    if type(m.valid) is not bool:
        raise _bad(f"valid must be a bool, got {m.valid!r}")
    alt, sig = _vec("altitude/sigma", (m.altitude_m, m.sigma_m), 2)
    if m.valid:
        _finite("altitude_m", (alt,))
        _nonneg("sigma_m", (sig,))
    else:
        _all_nan("altitude_m/sigma_m", (alt, sig))
    return AltimeterSample(m.seq, m.t_ns, alt, sig, m.valid)


def _check_truth(m: TruthSample) -> TruthSample:
    _time("t_ns", m.t_ns)
    lat, lon, alt = _vec("position", (m.lat_rad, m.lon_rad, m.alt_m), 3)
    _geodetic(lat, lon, alt)
    vel, q = _vec("vel_ned", m.vel_ned, 3), _vec("quat_nb", m.quat_nb, 4)
    _finite("vel_ned", vel)
    _quat(q)
    return TruthSample(m.t_ns, lat, lon, alt, vel, q)


def _check_nav(m: NavSolution) -> NavSolution:
    _time("t_ns", m.t_ns)
    lat, lon, alt = _vec("position", (m.lat_rad, m.lon_rad, m.alt_m), 3)
    _geodetic(lat, lon, alt)
    vel, q = _vec("vel_ned", m.vel_ned, 3), _vec("quat_nb", m.quat_nb, 4)
    _finite("vel_ned", vel)
    _quat(q)
    acc = _vec("accuracy", (m.horiz_accuracy_m, m.vert_accuracy_m), 2)
    _nonneg("horiz/vert accuracy", acc)
    gb, ab = _vec("gyro_bias_est", m.gyro_bias_est, 3), _vec("accel_bias_est", m.accel_bias_est, 3)
    _finite("gyro_bias_est", gb)
    _finite("accel_bias_est", ab)
    _uint("flags", m.flags, _U32_MAX)
    return NavSolution(m.t_ns, lat, lon, alt, vel, q, acc[0], acc[1], gb, ab, m.flags)


def _check_status(m: NavStatus) -> NavStatus:
    _time("t_ns", m.t_ns)
    if not isinstance(m.counters, dict):
        raise _bad(f"counters must be a dict, got {type(m.counters).__name__}")
    for k, v in m.counters.items():
        if not isinstance(k, str) or not k:
            raise _bad(f"counter name must be a non-empty string, got {k!r}")
        _uint(f"counter {k}", v, _U64_MAX)
    _uint("flags", m.flags, _U32_MAX)
    if not isinstance(m.text, str):
        raise _bad(f"text must be a string, got {type(m.text).__name__}")
    return m


def _body_values(m: Message) -> tuple:
    if isinstance(m, ColdAtomMeasurement):
        return (_SENSOR_CODES[m.sensor], int(m.valid), 0, m.sensor_id, m.seq, m.t0_ns, m.t1_ns,
                *m.integral, *m.sigma)
    if isinstance(m, AltimeterSample):
        return (int(m.valid), _ALT_RESERVED, m.seq, m.t_ns, m.altitude_m, m.sigma_m)
    if isinstance(m, TruthSample):
        return (m.t_ns, m.lat_rad, m.lon_rad, m.alt_m, *m.vel_ned, *m.quat_nb)
    return (m.t_ns, m.lat_rad, m.lon_rad, m.alt_m, *m.vel_ned, *m.quat_nb, m.horiz_accuracy_m,
            m.vert_accuracy_m, *m.gyro_bias_est, *m.accel_bias_est, m.flags)


def _from_body(kind: _Kind, v: tuple) -> Message:
    if kind.cls is ColdAtomMeasurement:
        code, valid, reserved, sid, seq, t0, t1 = v[:7]
        if code not in _SENSOR_NAMES:
            raise _bad(f"cold-atom sensor code {code} is not 0 (gyro) or 1 (accel)")
        if valid not in (0, 1) or reserved:
            raise _bad(f"cold-atom valid byte {valid} / reserved {reserved} malformed")
        return _check_cold(ColdAtomMeasurement(_SENSOR_NAMES[code], sid, seq, t0, t1, v[7:10], v[10:13],
                                               bool(valid)))
    if kind.cls is AltimeterSample:
        valid, reserved, seq, t, alt, sig = v
        if valid not in (0, 1) or reserved != _ALT_RESERVED:
            raise _bad(f"altimeter valid byte {valid} / reserved {reserved.hex()} malformed (0 or 1 / 000000)")
        return _check_alt(AltimeterSample(seq, t, alt, sig, bool(valid)))
    if kind.cls is TruthSample:
        return _check_truth(TruthSample(v[0], v[1], v[2], v[3], v[4:7], v[7:11]))
    return _check_nav(NavSolution(v[0], v[1], v[2], v[3], v[4:7], v[7:11], v[11], v[12], v[13:16],
                                  v[16:19], v[19]))


_CHECKS = {ColdAtomMeasurement: _check_cold, AltimeterSample: _check_alt, TruthSample: _check_truth,
           NavSolution: _check_nav, NavStatus: _check_status}


def encode(msg: Message) -> bytes:
    """Serialise one message (binary layout, or JSON for :class:`NavStatus`).

    Raises:
        ProtocolError: ``SCHEMA`` for an unknown type; ``RANGE``/``VALUE`` if the
            message breaks its own rules (the same checks :func:`decode` applies).
    """
    kind = _kind(type(msg))
    msg = _CHECKS[kind.cls](msg)
    if kind.body is None:
        doc = {"schema": kind.schema, "t_ns": msg.t_ns, "counters": dict(sorted(msg.counters.items())),
               "flags": msg.flags, "text": msg.text}
        return json.dumps(doc, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    head = _HEADER.pack(MAGIC, VERSION, kind.code) + kind.body.pack(*_body_values(msg))
    return head + _CRC.pack(zlib.crc32(head))


def decode(kind: str | type, data: bytes) -> Message:
    """Parse and check one payload of the given schema name or message class.

    Raises:
        ProtocolError: on anything malformed: ``SCHEMA`` (unknown or other
            type), ``LENGTH``, ``MAGIC``, ``VERSION``, ``CRC``, ``VALUE``/``RANGE``
            (NaN where not allowed, t1 <= t0, latitude out of range, ...).
    """
    k = _kind(kind)
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(Reason.VALUE, f"payload must be bytes, got {type(data).__name__}")
    data = bytes(data)
    if k.body is None:
        return _decode_status(data)
    expected = _HEADER.size + k.body.size + _CRC.size
    if len(data) != expected:
        raise ProtocolError(Reason.LENGTH, f"{k.schema} payload has {len(data)} bytes, expected {expected}")
    magic, version, code = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ProtocolError(Reason.MAGIC, f"{k.schema} payload starts {magic!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise ProtocolError(Reason.VERSION, f"{k.schema} payload version {version}, this decoder reads {VERSION}")
    if code != k.code:
        raise ProtocolError(Reason.SCHEMA, f"payload type code {code} is not {k.schema} ({k.code})")
    if zlib.crc32(data[:-4]) != _CRC.unpack_from(data, len(data) - 4)[0]:
        raise ProtocolError(Reason.CRC, f"{k.schema} payload CRC-32 mismatch")
    return _from_body(k, k.body.unpack_from(data, _HEADER.size))


def _decode_status(data: bytes) -> NavStatus:
    try:
        doc = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise ProtocolError(Reason.VALUE, f"{SCHEMA_NAV_STATUS} payload is not UTF-8 JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise ProtocolError(Reason.VALUE, f"{SCHEMA_NAV_STATUS} payload must be a JSON object")
    if doc.get("schema") != SCHEMA_NAV_STATUS:
        raise ProtocolError(Reason.SCHEMA, f"JSON schema field {doc.get('schema')!r} is not {SCHEMA_NAV_STATUS}")
    if set(doc) != {"schema", "t_ns", "counters", "flags", "text"}:
        raise ProtocolError(Reason.VALUE, f"{SCHEMA_NAV_STATUS} fields {sorted(doc)} are not "
                                          "schema, t_ns, counters, flags, text")
    return _check_status(NavStatus(doc["t_ns"], doc["counters"], doc["flags"], doc["text"]))
