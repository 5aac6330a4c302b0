"""Zenoh key expressions and payload codecs: layout, round trips, validation and fuzzing."""

from __future__ import annotations

import json
import math
import struct
import zlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocols import zenoh_messages as z
from protocols.errors import ProtocolError, Reason

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
nonneg = st.floats(min_value=0.0, max_value=1e6, allow_nan=False)
u32 = st.integers(0, 2 ** 32 - 1)
u64 = st.integers(0, 2 ** 64 - 1)
vec3 = st.tuples(finite, finite, finite)
lat = st.floats(-math.pi / 2, math.pi / 2)
lon = st.floats(-math.pi, math.pi)


@st.composite
def unit_quat(draw):
    q = draw(st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: sum(x * x for x in q) > 1e-3))
    n = math.sqrt(sum(x * x for x in q))
    return tuple(x / n for x in q)


@st.composite
def cold_atom(draw):
    t0 = draw(st.integers(0, 2 ** 64 - 2))
    t1 = draw(st.integers(t0 + 1, 2 ** 64 - 1))
    valid = draw(st.booleans())
    integral = draw(vec3) if valid else (math.nan,) * 3
    sigma = draw(st.tuples(nonneg, nonneg, nonneg)) if valid else (math.nan,) * 3
    return z.ColdAtomMeasurement(draw(st.sampled_from(["gyro", "accel"])), draw(u32), draw(u32), t0, t1,
                                 integral, sigma, valid)


@st.composite
def altimeter(draw):
    valid = draw(st.booleans())
    alt, sig = (draw(finite), draw(nonneg)) if valid else (math.nan, math.nan)
    return z.AltimeterSample(draw(u32), draw(u64), alt, sig, valid)


truth = st.builds(z.TruthSample, u64, lat, lon, finite, vec3, unit_quat())
nav = st.builds(z.NavSolution, u64, lat, lon, finite, vec3, unit_quat(), nonneg, nonneg, vec3, vec3, u32)
status = st.builds(z.NavStatus, u64, st.dictionaries(st.text(min_size=1, max_size=20), u64, max_size=8), u32,
                   st.text(max_size=60))
messages = st.one_of(cold_atom(), altimeter(), truth, nav, status)


def same(a, b) -> bool:
    """Field-wise equality with NaN == NaN."""
    if type(a) is not type(b):
        return False
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        xs = x if isinstance(x, tuple) else (x,)
        ys = y if isinstance(y, tuple) else (y,)
        if len(xs) != len(ys):
            return False
        for p, q in zip(xs, ys):
            if isinstance(p, float) and math.isnan(p):
                if not (isinstance(q, float) and math.isnan(q)):
                    return False
            elif p != q:
                return False
    return True


GOOD_COLD = z.ColdAtomMeasurement("accel", 3, 41, 1_000_000_000, 1_250_000_000, (0.0025, -1e-5, -2.4516625),
                                  (1.5e-7, 1.5e-7, 2e-7), True)
GOOD_NAV = z.NavSolution(10_000_000, 0.887, -0.0025, 3000.0, (100.0, -2.0, 0.1), (1.0, 0.0, 0.0, 0.0), 5.0, 1.5,
                         (1e-7, 0.0, -1e-7), (1e-4, 0.0, 0.0), 0x401)


# ---------------------------------------------------------------- keys

def test_keys() -> None:
    k = z.VehicleKeys("uav-7")
    assert k.cold_atom_gyro == "qhil/uav-7/cold_atom/gyro"
    assert k.cold_atom_accel == "qhil/uav-7/cold_atom/accel"
    assert k.altimeter == "qhil/uav-7/altimeter"
    assert k.truth == "qhil/uav-7/truth"
    assert k.nav_solution == "qhil/uav-7/nav/solution"
    assert k.nav_status == "qhil/uav-7/nav/status"
    assert k.health("navigator") == "qhil/uav-7/health/navigator"
    assert k.health_all == "qhil/uav-7/health/*"
    assert k.clock_start == z.key_clock_start("uav-7") == "qhil/uav-7/clock/start"
    assert k.clock_done("imu-emulator") == "qhil/uav-7/clock/done/imu-emulator"
    assert k.clock_done_all == "qhil/uav-7/clock/done/*"


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "$x", "x#", "what?", "two words", "tab\t", None, 3])
def test_bad_vehicle_ids(bad) -> None:
    with pytest.raises(ProtocolError) as e:
        z.key_altimeter(bad)
    assert e.value.reason is Reason.KEY
    with pytest.raises(ProtocolError):
        z.key_health("v1", bad)
    with pytest.raises(ProtocolError):
        z.key_clock_done("v1", bad)
    with pytest.raises(ProtocolError):
        z.key_clock_start(bad)


def test_bad_cold_atom_sensor_key() -> None:
    with pytest.raises(ProtocolError):
        z.key_cold_atom("v1", "mag")


def test_schema_names_and_encodings() -> None:
    assert z.schema_of(GOOD_COLD) == "qhil.ColdAtomMeasurement/1"
    assert z.encoding_of(z.AltimeterSample) == ("application/octet-stream", "qhil.AltimeterSample/1")
    assert z.encoding_of(z.NavStatus) == ("application/json", "qhil.NavStatus/1")
    assert set(z.SCHEMAS) == {"qhil.ColdAtomMeasurement/1", "qhil.AltimeterSample/1", "qhil.TruthSample/1",
                              "qhil.NavSolution/1", "qhil.NavStatus/1"}


# ---------------------------------------------------------------- layout

def test_cold_atom_layout_by_hand() -> None:
    c = GOOD_COLD
    body = (bytes([1, 1, 0, 0]) + struct.pack("<IIQQ", c.sensor_id, c.seq, c.t0_ns, c.t1_ns)
            + struct.pack("<6d", *c.integral, *c.sigma))
    head = b"QH" + bytes([1, 1]) + body
    expected = head + zlib.crc32(head).to_bytes(4, "little")
    assert z.encode(c) == expected
    assert len(expected) == 84
    assert z.decode("qhil.ColdAtomMeasurement/1", expected) == c


def test_nav_solution_layout_by_hand() -> None:
    n = GOOD_NAV
    body = struct.pack("<Q", n.t_ns) + struct.pack("<18d", n.lat_rad, n.lon_rad, n.alt_m, *n.vel_ned, *n.quat_nb,
                                                   n.horiz_accuracy_m, n.vert_accuracy_m, *n.gyro_bias_est,
                                                   *n.accel_bias_est) + struct.pack("<I", n.flags)
    head = b"QH\x01\x04" + body
    assert z.encode(n) == head + zlib.crc32(head).to_bytes(4, "little")


def test_nav_status_is_json() -> None:
    s = z.NavStatus(5, {"imu.received": 10, "imu.lost": 1}, 3, "gap bridged")
    doc = json.loads(z.encode(s))
    assert doc == {"schema": "qhil.NavStatus/1", "t_ns": 5, "counters": {"imu.lost": 1, "imu.received": 10},
                   "flags": 3, "text": "gap bridged"}


# ---------------------------------------------------------------- round trips

@settings(max_examples=200, deadline=None)
@given(messages)
def test_round_trip_exact(msg) -> None:
    data = z.encode(msg)
    assert same(z.decode(z.schema_of(msg), data), msg)
    assert same(z.decode(type(msg), data), msg)


# ---------------------------------------------------------------- validation

@pytest.mark.parametrize("msg", [
    z.ColdAtomMeasurement("gyro", 1, 1, 100, 100, (0.0,) * 3, (0.0,) * 3, True),
    z.ColdAtomMeasurement("gyro", 1, 1, 100, 99, (0.0,) * 3, (0.0,) * 3, True),
    z.ColdAtomMeasurement("gyro", 1, 1, 0, 1, (math.nan, 0.0, 0.0), (0.0,) * 3, True),
    z.ColdAtomMeasurement("gyro", 1, 1, 0, 1, (0.0,) * 3, (-1.0, 0.0, 0.0), True),
    z.ColdAtomMeasurement("gyro", 1, 1, 0, 1, (0.0,) * 3, (math.inf, 0.0, 0.0), True),
    z.ColdAtomMeasurement("gyro", 1, 1, 0, 1, (0.0,) * 3, (math.nan,) * 3, False),
    z.ColdAtomMeasurement("mag", 1, 1, 0, 1, (0.0,) * 3, (0.0,) * 3, True),
    z.ColdAtomMeasurement("gyro", -1, 1, 0, 1, (0.0,) * 3, (0.0,) * 3, True),
    z.ColdAtomMeasurement("gyro", 1, 2 ** 32, 0, 1, (0.0,) * 3, (0.0,) * 3, True),
    z.ColdAtomMeasurement("gyro", 1, 1, -5, 1, (0.0,) * 3, (0.0,) * 3, True),
    z.ColdAtomMeasurement("gyro", 1, 1, 0, 1, (0.0,) * 2, (0.0,) * 3, True),
    z.AltimeterSample(1, 0, math.nan, 1.0, True),
    z.AltimeterSample(1, 0, 100.0, 1.0, False),
    z.TruthSample(0, 2.0, 0.0, 0.0, (0.0,) * 3, (1.0, 0.0, 0.0, 0.0)),
    z.TruthSample(0, 0.0, 4.0, 0.0, (0.0,) * 3, (1.0, 0.0, 0.0, 0.0)),
    z.TruthSample(0, 0.0, 0.0, 0.0, (0.0,) * 3, (1.0, 0.1, 0.0, 0.0)),
    z.TruthSample(0, 0.0, 0.0, math.inf, (0.0,) * 3, (1.0, 0.0, 0.0, 0.0)),
    z.NavSolution(0, 0.0, 0.0, 0.0, (0.0,) * 3, (1.0, 0.0, 0.0, 0.0), -1.0, 0.0, (0.0,) * 3, (0.0,) * 3, 0),
    z.NavSolution(0, 0.0, 0.0, 0.0, (0.0,) * 3, (1.0, 0.0, 0.0, 0.0), 1.0, 0.0, (0.0,) * 3, (0.0,) * 3, 2 ** 32),
    z.NavStatus(0, {"imu.lost": -1}, 0, ""),
    z.NavStatus(0, {"": 1}, 0, ""),
    z.NavStatus(0, {}, 0, None),
])
def test_encode_refuses_invalid(msg) -> None:
    with pytest.raises(ProtocolError) as e:
        z.encode(msg)
    assert e.value.reason in (Reason.VALUE, Reason.RANGE)


def _recrc(data: bytes) -> bytes:
    return data[:-4] + zlib.crc32(data[:-4]).to_bytes(4, "little")


def test_decode_reasons() -> None:
    good = z.encode(GOOD_COLD)
    cases = {
        Reason.LENGTH: [good[:-1], good + b"\0", b""],
        Reason.MAGIC: [_recrc(b"QX" + good[2:])],
        Reason.VERSION: [_recrc(good[:2] + b"\x02" + good[3:])],
        Reason.SCHEMA: [_recrc(good[:3] + b"\x02" + good[4:])],
        Reason.CRC: [good[:-1] + bytes([good[-1] ^ 1])],
    }
    for reason, payloads in cases.items():
        for p in payloads:
            with pytest.raises(ProtocolError) as e:
                z.decode(z.SCHEMA_COLD_ATOM, p)
            assert e.value.reason is reason
    t1_before_t0 = bytearray(good)
    struct.pack_into("<Q", t1_before_t0, 24, GOOD_COLD.t0_ns)
    with pytest.raises(ProtocolError) as e:
        z.decode(z.SCHEMA_COLD_ATOM, _recrc(bytes(t1_before_t0)))
    assert e.value.reason is Reason.VALUE
    nan_integral = bytearray(good)
    struct.pack_into("<d", nan_integral, 32, math.nan)
    with pytest.raises(ProtocolError) as e:
        z.decode(z.SCHEMA_COLD_ATOM, _recrc(bytes(nan_integral)))
    assert e.value.reason is Reason.VALUE
    with pytest.raises(ProtocolError) as e:
        z.decode("qhil.Unknown/1", good)
    assert e.value.reason is Reason.SCHEMA
    with pytest.raises(ProtocolError):
        z.decode(z.SCHEMA_NAV_SOLUTION, good)


@pytest.mark.parametrize("payload", [
    b"", b"\xff\xfe", b"[]", b"null", b'{"schema":"qhil.NavStatus/1"}',
    b'{"schema":"qhil.NavStatus/1","t_ns":-1,"counters":{},"flags":0,"text":""}',
    b'{"schema":"qhil.NavStatus/1","t_ns":1,"counters":{"a":1.5},"flags":0,"text":""}',
    b'{"schema":"qhil.NavStatus/1","t_ns":1,"counters":[],"flags":0,"text":""}',
    b'{"schema":"qhil.NavStatus/1","t_ns":1,"counters":{},"flags":true,"text":""}',
    b'{"schema":"qhil.NavStatus/1","t_ns":1,"counters":{},"flags":0,"text":7}',
    b'{"schema":"qhil.NavStatus/2","t_ns":1,"counters":{},"flags":0,"text":""}',
    b'{"schema":"qhil.NavStatus/1","t_ns":1,"counters":{},"flags":0,"text":"","x":1}',
    b"[" * 100000,
])
def test_nav_status_malformed(payload: bytes) -> None:
    with pytest.raises(ProtocolError):
        z.decode(z.SCHEMA_NAV_STATUS, payload)


# ---------------------------------------------------------------- fuzzing

BINARY_EXAMPLES = [
    GOOD_COLD,
    z.ColdAtomMeasurement("gyro", 0, 0, 0, 1, (math.nan,) * 3, (math.nan,) * 3, False),
    z.AltimeterSample(9, 123, 2999.5, 0.5, True),
    z.TruthSample(7, 0.9, -0.05, 3000.0, (100.0, 0.0, 0.0), (0.5, 0.5, 0.5, 0.5)),
    GOOD_NAV,
]


@pytest.mark.parametrize("msg", BINARY_EXAMPLES, ids=lambda m: type(m).__name__)
def test_every_single_bit_flip_detected(msg) -> None:
    good = z.encode(msg)
    for bit in range(len(good) * 8):
        bad = bytearray(good)
        bad[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(ProtocolError):
            z.decode(type(msg), bytes(bad))


@pytest.mark.parametrize("msg", BINARY_EXAMPLES, ids=lambda m: type(m).__name__)
def test_truncation_and_extension(msg) -> None:
    good = z.encode(msg)
    for n in range(len(good)):
        with pytest.raises(ProtocolError):
            z.decode(type(msg), good[:n])
    with pytest.raises(ProtocolError):
        z.decode(type(msg), good + b"\0")


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(sorted(z.SCHEMAS)), st.binary(max_size=200))
def test_random_bytes_only_protocol_error(schema: str, data: bytes) -> None:
    # Any other exception fails the test; and what does decode must be a valid message of the schema
    # (the encoder accepts it again) and, for the binary layouts, exactly the bytes it came from.
    try:
        msg = z.decode(schema, data)
    except ProtocolError:
        return
    _assert_decoded_is_canonical(schema, msg, data)


def _assert_decoded_is_canonical(schema, msg, data: bytes) -> None:
    cls = z.SCHEMAS[schema] if isinstance(schema, str) else schema
    assert isinstance(msg, cls)
    again = z.encode(msg)  # raises ProtocolError if decode let through a value encode refuses
    if cls is not z.NavStatus:  # JSON: whitespace and key order may differ
        assert again == data, f"{cls.__name__}: decoded a payload that does not encode back to itself"


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(BINARY_EXAMPLES), st.data())
def test_random_body_with_valid_crc_only_protocol_error(msg, data) -> None:
    good = z.encode(msg)
    body = data.draw(st.binary(min_size=len(good) - 8, max_size=len(good) - 8))
    payload = _recrc(good[:4] + body + b"\0\0\0\0")
    try:
        got = z.decode(type(msg), payload)
    except ProtocolError:
        return
    _assert_decoded_is_canonical(type(msg), got, payload)


@pytest.mark.parametrize("at", [5, 6, 7])
def test_altimeter_reserved_bytes_are_zero_or_refused(at) -> None:
    """Bytes 5-7 of an altimeter payload (after the 4-byte header and the valid byte; protocols/README.md)
    are reserved, sent zero: a payload with one set, its CRC right, is refused and not decoded into a
    message that encodes to other bytes (a case the random-body property above found)."""
    good = bytearray(z.encode(z.AltimeterSample(9, 123, 2999.5, 0.5, True)))
    assert good[at] == 0
    good[at] = 1
    with pytest.raises(ProtocolError, match="reserved"):
        z.decode(z.AltimeterSample, _recrc(bytes(good)))
