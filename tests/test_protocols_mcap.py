"""MCAP schemas: example messages validate against their JSON schemas and survive an MCAP round trip."""

from __future__ import annotations

import base64
import dataclasses
import io
import json
import math

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from protocols import imu_can as ic
from protocols import mavlink_mapping as mm
from protocols import mcap_schemas as ms
from protocols import zenoh_messages as z
from protocols.errors import ProtocolError
from protocols.nav_flags import NavFlags

_TYPES = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}


def _is(value, t: str) -> bool:
    if t == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    if t == "number":
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return isinstance(value, _TYPES[t])


def validate(value, schema: dict, path: str = "$") -> None:
    """The subset of JSON Schema the qhil and Foxglove schemas use; raises AssertionError with the path."""
    if "type" in schema:
        types = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        assert any(_is(value, t) for t in types), f"{path}: {value!r} is not {types}"
    if "const" in schema:
        assert value == schema["const"] and type(value) is type(schema["const"]), f"{path}: != const"
    if "enum" in schema:
        assert value in schema["enum"], f"{path}: {value!r} not in enum"
    if "oneOf" in schema:
        hits = 0
        for sub in schema["oneOf"]:
            try:
                validate(value, sub, path)
                hits += 1
            except AssertionError:
                pass
        assert hits == 1, f"{path}: matches {hits} of oneOf"
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if "minimum" in schema:
            assert value >= schema["minimum"], f"{path}: {value} < minimum"
        if "maximum" in schema:
            assert value <= schema["maximum"], f"{path}: {value} > maximum"
    if isinstance(value, list):
        if "minItems" in schema:
            assert len(value) >= schema["minItems"], f"{path}: too few items"
        if "maxItems" in schema:
            assert len(value) <= schema["maxItems"], f"{path}: too many items"
        for i, item in enumerate(value):
            validate(item, schema.get("items", {}), f"{path}[{i}]")
    if isinstance(value, dict):
        props = schema.get("properties", {})
        for name in schema.get("required", []):
            assert name in value, f"{path}: missing {name}"
        for name, item in value.items():
            if name in props:
                validate(item, props[name], f"{path}.{name}")
            elif isinstance(schema.get("additionalProperties"), dict):
                validate(item, schema["additionalProperties"], f"{path}.{name}")
            else:
                assert schema.get("additionalProperties", True) is not False, f"{path}: unexpected {name}"


def schema(name: str) -> dict:
    encoding, data = ms.SCHEMAS[name]
    assert encoding == "jsonschema"
    return json.loads(data)


def test_validator_rejects_bad_documents() -> None:
    s = schema("foxglove.LocationFix")
    good = json.loads(ms.to_location_fix(SOL))
    validate(good, s)
    for bad in ({**good, "latitude": "50"}, {**good, "position_covariance": [0.0] * 8},
                {**good, "position_covariance_type": 4}, {**good, "timestamp": {"sec": 1, "nsec": 10 ** 9}}):
        with pytest.raises(AssertionError):
            validate(bad, s)
    with pytest.raises(AssertionError):
        validate({"timestamp": {"sec": 0, "nsec": 0}}, schema("qhil.CanFrame"))


SOL = z.NavSolution(1_500_000_000, math.radians(55.9412846), math.radians(-3.2753782), 3000.0, (1.0, 2.0, 3.0),
                    (1.0, 0.0, 0.0, 0.0), 10.0, 3.0, (0.0,) * 3, (0.0,) * 3, int(NavFlags.SOLUTION_VALID))
TRUTH = z.TruthSample(1_500_000_000, 0.9, -0.05, 3001.0, (100.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
EXAMPLES = [
    ms.CanFrame(5_000_000, 0x108, ic.encode_fd_counts(ic.ImuCounts(1, 5_000_000, (1, 2, 3), (4, 5, 6), 3)),
                is_fd=True, channel="vcan0"),
    ms.CanFrame(5_000_000, 0x1ABCDEF0 & 0x1FFFFFFF, b"\1\2", is_extended=True, channel="virtual"),
    ic.ImuCounts(1, 5_000_000, (1, 2, 3), (4, 5, 6), 3).to_sample(),
    z.ColdAtomMeasurement("gyro", 1, 2, 0, 250_000_000, (1e-6, 0.0, -1e-6), (1e-7,) * 3, True),
    z.ColdAtomMeasurement("accel", 1, 3, 0, 250_000_000, (math.nan,) * 3, (math.nan,) * 3, False),
    z.AltimeterSample(1, 10, 3000.0, 0.5, True),
    z.AltimeterSample(2, 20, math.nan, math.nan, False),
    TRUTH, SOL,
    z.NavStatus(10, {"imu.received": 4, "imu.lost": 0}, 1, "ok"),
    ms.MavlinkPacket(7, mm.MavlinkPacker().pack(mm.global_position_int(SOL))),
    ms.MavlinkPacket(8, b"\xfd\x00garbage"),
]


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).__name__)
def test_examples_validate(msg) -> None:
    name = ms.schema_name_of(msg)
    doc = json.loads(ms.to_mcap_json(msg))
    validate(doc, schema(name))


def test_location_fix_fields_and_values() -> None:
    fix = json.loads(ms.to_location_fix(SOL, frame_id="uav1"))
    assert set(fix) == {"timestamp", "frame_id", "latitude", "longitude", "altitude", "position_covariance",
                        "position_covariance_type"}
    assert fix["timestamp"] == {"sec": 1, "nsec": 500_000_000}
    assert fix["latitude"] == pytest.approx(55.9412846, abs=1e-12)
    assert fix["longitude"] == pytest.approx(-3.2753782, abs=1e-12)
    assert fix["position_covariance"] == [50.0, 0, 0, 0, 50.0, 0, 0, 0, 9.0]
    assert fix["position_covariance_type"] == 1
    validate(json.loads(ms.to_location_fix(TRUTH)), schema("foxglove.LocationFix"))
    with pytest.raises(ProtocolError):
        ms.to_location_fix(EXAMPLES[0])


def test_can_frame_and_mavlink_contents() -> None:
    frame = json.loads(ms.to_mcap_json(EXAMPLES[0]))
    assert frame["dlc"] == 64 and frame["is_fd"] is True and frame["arbitration_id"] == 0x108
    assert base64.b64decode(frame["data"]) == EXAMPLES[0].data
    pkt = json.loads(ms.to_mcap_json(EXAMPLES[10]))
    assert pkt["name"] == "GLOBAL_POSITION_INT" and pkt["fields"]["lat"] == round(55.9412846e7)
    assert pkt["system_id"] == 1 and pkt["component_id"] == 191 and pkt["signed"] is False
    bad = json.loads(ms.to_mcap_json(EXAMPLES[11]))
    assert bad["name"] is None and bad["fields"] == {}


def test_nan_written_as_null() -> None:
    doc = json.loads(ms.to_mcap_json(EXAMPLES[4]))
    assert doc["integral"] == [None, None, None] and doc["valid"] is False


def test_mcap_round_trip() -> None:
    buf = io.BytesIO()
    w = Writer(buf)
    w.start()
    channels = {}
    for name, (encoding, data) in ms.SCHEMAS.items():
        sid = w.register_schema(name=name, encoding=encoding, data=data)
        channels[name] = w.register_channel(topic=f"/{name}", message_encoding=ms.MESSAGE_ENCODING, schema_id=sid)
    for i, msg in enumerate(EXAMPLES):
        w.add_message(channels[ms.schema_name_of(msg)], log_time=i, data=ms.to_mcap_json(msg), publish_time=i)
    w.add_message(channels["foxglove.LocationFix"], log_time=99, data=ms.to_location_fix(SOL), publish_time=99)
    w.finish()
    buf.seek(0)
    seen = 0
    for sch, ch, message in make_reader(buf).iter_messages():
        validate(json.loads(message.data), json.loads(sch.data))
        assert ch.message_encoding == "json" and sch.encoding == "jsonschema"
        seen += 1
    assert seen == len(EXAMPLES) + 1


def _columns_equal(a: ms.NavSolutionColumns, b: ms.NavSolutionColumns) -> bool:
    import numpy as np
    return all(np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True)
               for f in ("t_ns", "lat_rad", "lon_rad", "alt_m", "vel_ned", "quat_nb"))


def test_nav_solution_columns_are_what_the_message_decoder_gives_for_every_document() -> None:
    """The replay check's bulk decode of recorded solutions (one typed parse of all documents) against
    the reference, :func:`from_mcap_json` one document at a time: the same columns for well-formed
    documents (nulls as NaN, integers as floats), and for documents the bulk decoder does not take, the
    reference's own value or its own error (a missing field, a null position)."""
    import numpy as np
    sol = z.NavSolution(123_000_000, 0.9, -0.002, 3000.0, (94.6, float("nan"), 2e-5), (0.98, 2e-7, 3e-8, -0.16),
                        4.3e-6, 1.0, (1e-9, 0.0, 0.0), (0.0, 0.0, 1e-7), 0)
    good = [ms.to_mcap_json(sol), ms.to_mcap_json(dataclasses.replace(sol, t_ns=200_000_000, lat_rad=0.91))]
    ref = lambda docs: ms.NavSolutionColumns.of([ms.from_mcap_json("qhil.NavSolution", d) for d in docs])  # noqa: E731
    got = ms.nav_solution_columns(good)
    assert _columns_equal(got, ref(good)) and np.isnan(got.vel_ned[0, 1]) and got.t_ns.dtype == np.int64
    doc = json.loads(good[0])
    as_int = json.dumps({**doc, "alt_m": 3000, "horiz_accuracy_m": "4.3e-06"}).encode()  # the reference takes both
    assert _columns_equal(ms.nav_solution_columns(good + [as_int]), ref(good + [as_int]))
    assert ms.nav_solution_columns([as_int]).alt_m.tolist() == [3000.0]
    assert len(ms.nav_solution_columns([])) == 0
    for bad in ({k: v for k, v in doc.items() if k != "flags"}, {**doc, "lat_rad": None}):
        data = [good[0], json.dumps(bad).encode()]
        with pytest.raises(ProtocolError) as want:
            ref(data)
        with pytest.raises(ProtocolError) as exc:
            ms.nav_solution_columns(data)
        assert str(exc.value) == str(want.value)
