"""MCAP channel schemas and JSON message encoders for qhil recordings.

Every channel of a qhil recording uses schema encoding ``jsonschema`` and
message encoding ``json``, which Foxglove and any MCAP reader decode
without qhil.  :data:`SCHEMAS` maps each schema name to ``(encoding,
schema bytes)`` ready for ``mcap.writer.Writer.register_schema``;
:func:`to_mcap_json` turns a message into the JSON bytes of its channel and
:func:`schema_name_of` names its schema.

Schemas:

* ``qhil.CanFrame``: one raw CAN or CAN FD frame as seen on the bus.
* ``qhil.ImuSample``: a decoded IMU sample (rad, m/s, body axes), with its mean rate (rad/s) and
  specific force (m/s^2) over the interval (:func:`to_imu_json`).
* ``qhil.NavError``: the solution against the truth at one epoch (m) beside its 1-sigma
  (:func:`to_nav_error`).
* ``qhil.ColdAtomMeasurement``, ``qhil.AltimeterSample``, ``qhil.TruthSample``,
  ``qhil.NavSolution``, ``qhil.NavStatus``: JSON mirrors of the Zenoh
  messages, same field names and units; NaN is written as ``null``.
* ``qhil.MavlinkPacket``: one MAVLink packet, raw bytes plus its decoded name and fields.
* ``qhil.ZenohSample``: any other Zenoh sample (clock messages, or a payload
  that fails to decode), key expression, encoding and raw bytes.
* ``foxglove.LocationFix``: a solution or truth position, drawn by
  Foxglove's map panel (degrees, metres, ENU covariance in m^2).
* ``foxglove.Log``: a status line or warning, shown by Foxglove's log panel
  (:func:`to_log`).  Both Foxglove schemas are Foxglove's own definitions in
  JSON form, checked field by field against foxglove-sdk in a test.

Every message has a ``timestamp`` ``{sec, nsec}`` of scenario time (for a
cold-atom window, its end ``t1_ns``).  The
recorder uses it as MCAP log time and its own clock as publish time (or the
other way round, ``--log-time receipt``: :mod:`services.recording.store`).
:func:`from_mcap_json` turns a channel's JSON back into the message it
mirrors (the replayer's side).
"""

from __future__ import annotations

import base64
import json
import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import orjson

from pymavlink.dialects.v20 import common as mavlink

from protocols.errors import ProtocolError, Reason
from protocols.imu_can import ImuCounts, ImuSample
from protocols.zenoh_messages import (AltimeterSample, ColdAtomMeasurement, NavSolution, NavStatus,
                                      TruthSample)

__all__ = ["SCHEMA_ENCODING", "MESSAGE_ENCODING", "SCHEMAS", "CanFrame", "MavlinkPacket",
           "to_mcap_json", "to_location_fix", "to_log", "to_imu_json", "to_nav_error", "LOG_LEVELS", "schema_name_of", "timestamp_json",
           "zenoh_sample_json", "from_mcap_json", "NavSolutionColumns", "nav_solution_columns"]

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"

_TIME = {
    "type": "object", "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0},
                   "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
    "required": ["sec", "nsec"],
    "description": "scenario time",
}
_NS = {"type": "integer", "minimum": 0, "description": "scenario time in ns"}
_U32 = {"type": "integer", "minimum": 0, "maximum": 4294967295}
_U16 = {"type": "integer", "minimum": 0, "maximum": 65535}


def _num(desc: str, nullable: bool = False) -> dict:
    return {"type": ["number", "null"] if nullable else "number", "description": desc}


def _vec(n: int, desc: str, nullable: bool = False) -> dict:
    return {"type": "array", "items": {"type": ["number", "null"] if nullable else "number"},
            "minItems": n, "maxItems": n, "description": desc}


def _obj(title: str, desc: str, props: dict) -> dict:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "description": desc,
            "type": "object", "properties": {"timestamp": _TIME, **props},
            "required": ["timestamp", *props], "additionalProperties": False}


def _with_optional(doc: dict, props: dict) -> dict:
    """``doc`` with extra properties that a message may leave out."""
    doc["properties"].update(props)
    return doc


_SCHEMA_DOCS: dict[str, dict] = {
    "qhil.CanFrame": _with_optional(_obj("qhil.CanFrame", "one CAN or CAN FD frame", {
        "arbitration_id": {"type": "integer", "minimum": 0, "maximum": 0x1FFFFFFF},
        "is_fd": {"type": "boolean"},
        "is_extended": {"type": "boolean", "description": "29-bit identifier"},
        "dlc": {"type": "integer", "minimum": 0, "maximum": 64,
                "description": "payload length in bytes (python-can Message.dlc)"},
        "data": {"type": "string", "contentEncoding": "base64", "description": "payload, base64"},
        "channel": {"type": "string", "description": "bus, e.g. vcan0 or virtual"},
    }), {
        "bitrate_switch": {"type": "boolean", "description": "CAN FD bit rate switch (BRS)"},
        "error_state_indicator": {"type": "boolean", "description": "CAN FD error state indicator (ESI)"},
        "is_error_frame": {"type": "boolean", "description": "a CAN error frame"},
        "is_remote_frame": {"type": "boolean", "description": "a remote transmission request"},
    }),
    "qhil.ZenohSample": _obj("qhil.ZenohSample", "a Zenoh sample kept as raw bytes (no qhil schema "
                                                 "fits it, or its payload does not decode)", {
        "key_expr": {"type": "string", "description": "the sample's key expression"},
        "encoding": {"type": "string", "description": "the sample's Zenoh encoding, e.g. application/json"},
        "kind": {"type": "string", "enum": ["put", "delete"]},
        "payload": {"type": "string", "contentEncoding": "base64", "description": "payload bytes, base64"},
    }),
    "qhil.ImuSample": _with_optional(_obj("qhil.ImuSample", "a decoded IMU sample: its increments, or its mean "
                                                            "rate and specific force over the interval (body x "
                                                            "fwd, y right, z down)", {
        "seq": _U16, "t_ns": _NS, "status": _U16,
    }), {
        "dtheta": _vec(3, "delta-angle, rad"), "dv": _vec(3, "delta-velocity, m/s"),
        "dt_s": {"type": "number", "exclusiveMinimum": 0,
                 "description": "the integration interval the increments span (the IMU's nominal period), s"},
        "rate": _vec(3, "mean angular rate over the interval, dtheta / dt_s, rad/s, body FRD"),
        "specific_force": _vec(3, "mean specific force over the interval, dv / dt_s, m/s^2, body FRD"),
    }),
    "qhil.NavError": _obj("qhil.NavError", "the navigation solution against the truth at one epoch", {
        "t_ns": _NS,
        "horizontal_error_m": _num("horizontal distance solution - truth, m"),
        "north_error_m": _num("north component of solution - truth, m"),
        "east_error_m": _num("east component of solution - truth, m"),
        "vertical_error_m": _num("up component of solution - truth (ellipsoidal height), m"),
        "horiz_accuracy_m": _num("the navigator's own 1-sigma horizontal accuracy at that epoch, m"),
        "normalised": _num("horizontal_error_m / horiz_accuracy_m (null when the accuracy is 0)", True),
    }),
    "qhil.ColdAtomMeasurement": _obj("qhil.ColdAtomMeasurement", "cold-atom measurement window", {
        "sensor": {"type": "string", "enum": ["gyro", "accel"]},
        "sensor_id": _U32, "seq": _U32, "t0_ns": _NS, "t1_ns": _NS,
        "integral": _vec(3, "rad (gyro) or m/s (accel), body axes; null when not valid", True),
        "sigma": _vec(3, "1-sigma of the window-mean rate, rad/s or m/s^2; null when not valid", True),
        "valid": {"type": "boolean"},
    }),
    "qhil.AltimeterSample": _obj("qhil.AltimeterSample", "altimeter reading", {
        "seq": _U32, "t_ns": _NS,
        "altitude_m": _num("WGS-84 ellipsoidal height, m; null when not valid", True),
        "sigma_m": _num("the 1-sigma accuracy the altimeter states, m; null when not valid", True),
        "valid": {"type": "boolean"},
    }),
    "qhil.TruthSample": _obj("qhil.TruthSample", "true vehicle state", {
        "t_ns": _NS, "lat_rad": _num("WGS-84 latitude, rad"), "lon_rad": _num("longitude, rad"),
        "alt_m": _num("ellipsoidal height, m"), "vel_ned": _vec(3, "velocity NED, m/s"),
        "quat_nb": _vec(4, "attitude w, x, y, z, body to NED"),
    }),
    "qhil.NavSolution": _obj("qhil.NavSolution", "navigator solution", {
        "t_ns": _NS, "lat_rad": _num("WGS-84 latitude, rad"), "lon_rad": _num("longitude, rad"),
        "alt_m": _num("ellipsoidal height, m"), "vel_ned": _vec(3, "velocity NED, m/s"),
        "quat_nb": _vec(4, "attitude w, x, y, z, body to NED"),
        "horiz_accuracy_m": _num("1-sigma horizontal, m"), "vert_accuracy_m": _num("1-sigma vertical, m"),
        "gyro_bias_est": _vec(3, "rad/s, body"), "accel_bias_est": _vec(3, "m/s^2, body"),
        "flags": _U32,
    }),
    "qhil.NavStatus": _obj("qhil.NavStatus", "navigator status", {
        "t_ns": _NS,
        "counters": {"type": "object", "additionalProperties": {"type": "integer", "minimum": 0}},
        "flags": _U32, "text": {"type": "string"},
    }),
    "qhil.MavlinkPacket": _obj("qhil.MavlinkPacket", "one MAVLink packet", {
        "raw": {"type": "string", "contentEncoding": "base64", "description": "packet bytes, base64"},
        "msgid": {"type": ["integer", "null"]},
        "name": {"type": ["string", "null"], "description": "message name, null if undecodable"},
        "system_id": {"type": ["integer", "null"]},
        "component_id": {"type": ["integer", "null"]},
        "seq": {"type": ["integer", "null"]},
        "signed": {"type": "boolean"},
        "fields": {"type": "object", "description": "decoded fields in MAVLink units"},
    }),
    # Foxglove's well-known schemas, field for field as foxglove-sdk publishes them (its protobuf
    # definitions, google.protobuf.Timestamp as Foxglove's JSON {sec, nsec}); tests/test_foxglove_view.py
    # checks every field name, type, enum value and nested message against the installed SDK.
    "foxglove.LocationFix": {
        "title": "foxglove.LocationFix",
        "description": "A navigation satellite fix for any Global Navigation Satellite System",
        "type": "object",
        "properties": {
            "timestamp": {**_TIME, "description": "Timestamp of the message"},
            "frame_id": {"type": "string", "description": "Frame for the sensor. Latitude and longitude "
                                                          "readings are at the origin of the frame."},
            "latitude": {"type": "number", "description": "Latitude in degrees"},
            "longitude": {"type": "number", "description": "Longitude in degrees"},
            "altitude": {"type": "number", "description": "Altitude in meters"},
            "position_covariance": {
                "type": "array", "items": {"type": "number"}, "minItems": 9, "maxItems": 9,
                "description": "Position covariance (m^2) defined relative to a tangential plane through the "
                               "reported position. The components are East, North, and Up (ENU), in "
                               "row-major order."},
            "position_covariance_type": {
                "title": "foxglove.PositionCovarianceType", "description": "Type of covariance",
                "oneOf": [{"title": "UNKNOWN", "const": 0}, {"title": "APPROXIMATED", "const": 1},
                          {"title": "DIAGONAL_KNOWN", "const": 2}, {"title": "KNOWN", "const": 3}]},
            "heading": {"type": "number", "description": "Heading (yaw angle), in radians, measured clockwise "
                                                         "from north"},
            "velocity": {"title": "foxglove.Vector3", "type": "object",
                         "description": "Velocity in local East-North-Up (ENU) frame in m/s",
                         "properties": {a: {"type": "number", "description": f"{a}-axis component"}
                                        for a in "xyz"}},
            "color": {"title": "foxglove.Color", "type": "object",
                      "description": "Color used to visualize the location",
                      "properties": {c: {"type": "number", "minimum": 0, "maximum": 1, "description": d}
                                     for c, d in (("r", "Red value between 0 and 1"),
                                                  ("g", "Green value between 0 and 1"),
                                                  ("b", "Blue value between 0 and 1"),
                                                  ("a", "Alpha value between 0 and 1"))}},
            "metadata": {"type": "array", "description": "Additional user-provided metadata associated with the "
                                                         "location fix. Keys must be unique.",
                         "items": {"title": "foxglove.KeyValuePair", "type": "object",
                                   "properties": {"key": {"type": "string", "description": "Key"},
                                                  "value": {"type": "string", "description": "Value"}}}},
        },
    },
    "foxglove.Log": {
        "title": "foxglove.Log",
        "description": "A log message",
        "type": "object",
        "properties": {
            "timestamp": {**_TIME, "description": "Timestamp of log message"},
            "level": {"title": "foxglove.LogLevel", "description": "Log level",
                      "oneOf": [{"title": name, "const": i} for i, name in
                                enumerate(("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))]},
            "message": {"type": "string", "description": "Log message"},
            "name": {"type": "string", "description": "Process or node name"},
            "file": {"type": "string", "description": "Filename"},
            "line": {"type": "integer", "minimum": 0, "maximum": 4294967295, "description": "Line number in the file"},
        },
    },
}

SCHEMAS: dict[str, tuple[str, bytes]] = {
    name: (SCHEMA_ENCODING, json.dumps(doc, indent=1).encode("utf-8")) for name, doc in _SCHEMA_DOCS.items()
}
"""Schema name -> (schema encoding, schema bytes)."""


@dataclass(frozen=True)
class CanFrame:
    """One frame as seen on a CAN bus.

    Attributes:
        timestamp_ns: reception time, scenario time in ns.
        arbitration_id: 11- or 29-bit identifier.
        data: payload bytes.
        is_fd: CAN FD frame.
        is_extended: 29-bit identifier.
        channel: bus name, e.g. ``vcan0``.
        bitrate_switch, error_state_indicator: the CAN FD BRS and ESI flags.
        is_error_frame, is_remote_frame: an error frame or an RTR frame.
    """

    timestamp_ns: int
    arbitration_id: int
    data: bytes
    is_fd: bool = False
    is_extended: bool = False
    channel: str = ""
    bitrate_switch: bool = False
    error_state_indicator: bool = False
    is_error_frame: bool = False
    is_remote_frame: bool = False


@dataclass(frozen=True)
class MavlinkPacket:
    """One MAVLink packet (its bytes) and when it was sent, scenario time in ns."""

    timestamp_ns: int
    raw: bytes


def timestamp_json(t_ns: int) -> dict[str, int]:
    """ns -> ``{"sec": ..., "nsec": ...}``."""
    if isinstance(t_ns, bool) or not isinstance(t_ns, int) or t_ns < 0:
        raise ProtocolError(Reason.RANGE, f"timestamp must be a non-negative int of ns, got {t_ns!r}")
    sec, nsec = divmod(t_ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _clean(v: Any) -> Any:
    """JSON-safe copy: NaN/inf -> null, tuples -> lists, bytes -> base64."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (bytes, bytearray)):
        return base64.b64encode(bytes(v)).decode("ascii")
    return v


def _dump(doc: dict) -> bytes:
    return json.dumps(_clean(doc), separators=(",", ":"), allow_nan=False).encode("utf-8")


def _mavlink_doc(p: MavlinkPacket) -> dict:
    doc: dict[str, Any] = {"timestamp": timestamp_json(p.timestamp_ns),
                           "raw": base64.b64encode(bytes(p.raw)).decode("ascii"),
                           "msgid": None, "name": None, "system_id": None, "component_id": None,
                           "seq": None, "signed": False, "fields": {}}
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    try:
        msgs = parser.parse_buffer(bytes(p.raw)) or []
    except mavlink.MAVError:
        msgs = []
    good = [m for m in msgs if m.get_type() != "BAD_DATA"]
    if good:
        m = good[0]
        fields = m.to_dict()
        fields.pop("mavpackettype", None)
        doc.update(msgid=m.get_msgId(), name=m.get_type(), system_id=m.get_srcSystem(),
                   component_id=m.get_srcComponent(), seq=m.get_seq(), signed=bool(m.get_signed()),
                   fields=fields)
    return doc


def to_location_fix(msg: NavSolution | TruthSample, frame_id: str = "nav") -> bytes:
    """``foxglove.LocationFix`` JSON of a solution or truth sample.

    A solution's covariance is diagonal in ENU: east and north variance
    ``horiz_accuracy_m^2 / 2`` each (the horizontal accuracy is
    sqrt(sigma_N^2 + sigma_E^2)), up ``vert_accuracy_m^2``, type APPROXIMATED
    (1).  Truth has no covariance: zeros, type UNKNOWN (0).  Altitude is the
    WGS-84 ellipsoidal height.
    """
    if isinstance(msg, NavSolution):
        h2 = msg.horiz_accuracy_m ** 2 / 2.0
        cov = [h2, 0.0, 0.0, 0.0, h2, 0.0, 0.0, 0.0, msg.vert_accuracy_m ** 2]
        kind = 1
    elif isinstance(msg, TruthSample):
        cov, kind = [0.0] * 9, 0
    else:
        raise ProtocolError(Reason.SCHEMA, f"LocationFix needs a NavSolution or TruthSample, not "
                                           f"{type(msg).__name__}")
    return _dump({"timestamp": timestamp_json(msg.t_ns), "frame_id": frame_id,
                  "latitude": math.degrees(msg.lat_rad), "longitude": math.degrees(msg.lon_rad),
                  "altitude": msg.alt_m, "position_covariance": cov, "position_covariance_type": kind})



LOG_LEVELS = {"unknown": 0, "debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}
"""``foxglove.Log`` level name -> its enum value (Foxglove's ``LogLevel``)."""


def to_log(t_ns: int, level: str, message: str, name: str, file: str = "", line: int = 0) -> bytes:
    """``foxglove.Log`` JSON: ``t_ns`` scenario time in ns, ``level`` a key of :data:`LOG_LEVELS`,
    ``name`` the process (e.g. ``navigator``), ``file``/``line`` where it was said (0: not known)."""
    if level not in LOG_LEVELS:
        raise ProtocolError(Reason.VALUE, f"log level must be one of {', '.join(LOG_LEVELS)}, not {level!r}")
    return _dump({"timestamp": timestamp_json(t_ns), "level": LOG_LEVELS[level], "message": str(message),
                  "name": str(name), "file": str(file), "line": int(line)})

def to_imu_json(sample: ImuSample | ImuCounts, dt_s: float, increments: bool = False) -> bytes:
    """``qhil.ImuSample`` JSON of one decoded sample as a plot wants it: ``rate`` (rad/s) and
    ``specific_force`` (m/s^2), the increments over ``dt_s``, the interval they span (s), body FRD;
    ``increments``: ``dtheta``/``dv`` too (a recording leaves them out: its raw CAN frames hold them
    exactly, and they would double the channel's size).  Non-finite increments are refused
    (``ProtocolError``); decoded ones are always finite (int32 counts)."""
    s = sample.to_sample() if isinstance(sample, ImuCounts) else sample
    if not dt_s > 0:
        raise ProtocolError(Reason.RANGE, f"IMU interval must be > 0 s, got {dt_s!r}")
    a, b, c = s.dtheta
    d, e, f = s.dv
    if not all(map(math.isfinite, (a, b, c, d, e, f))):
        raise ProtocolError(Reason.VALUE, f"IMU sample seq={s.seq}: increments must be finite")
    ts = timestamp_json(s.t_ns)
    doc = {"timestamp": ts, "seq": s.seq, "t_ns": s.t_ns, "status": s.status,
           "dt_s": float(dt_s), "rate": [a / dt_s, b / dt_s, c / dt_s], "specific_force": [d / dt_s, e / dt_s, f / dt_s]}
    if increments:
        doc["dtheta"], doc["dv"] = [a, b, c], [d, e, f]
    return orjson.dumps(doc)


def to_nav_error(t_ns: int, north_m: float, east_m: float, up_m: float, horiz_accuracy_m: float) -> bytes:
    """``qhil.NavError`` JSON: solution minus truth at scenario time ``t_ns`` (m, local north/east/up)
    beside the solution's 1-sigma horizontal accuracy (m)."""
    h = math.hypot(north_m, east_m)
    return _dump({"timestamp": timestamp_json(t_ns), "t_ns": t_ns, "horizontal_error_m": h,
                  "north_error_m": north_m, "east_error_m": east_m, "vertical_error_m": up_m,
                  "horiz_accuracy_m": horiz_accuracy_m,
                  "normalised": h / horiz_accuracy_m if horiz_accuracy_m > 0 else None})


_NAMES = {CanFrame: "qhil.CanFrame", ImuSample: "qhil.ImuSample", ImuCounts: "qhil.ImuSample",
          ColdAtomMeasurement: "qhil.ColdAtomMeasurement", AltimeterSample: "qhil.AltimeterSample",
          TruthSample: "qhil.TruthSample", NavSolution: "qhil.NavSolution", NavStatus: "qhil.NavStatus",
          MavlinkPacket: "qhil.MavlinkPacket"}


def schema_name_of(msg: Any) -> str:
    """The qhil MCAP schema name of a message (LocationFix channels use :func:`to_location_fix`)."""
    name = _NAMES.get(type(msg))
    if name is None:
        raise ProtocolError(Reason.SCHEMA, f"no MCAP schema for {type(msg).__name__}")
    return name


def to_mcap_json(msg: Any) -> bytes:
    """JSON message bytes for the channel of ``msg``'s schema (see :func:`schema_name_of`)."""
    schema_name_of(msg)
    if isinstance(msg, CanFrame):
        doc = {"timestamp": timestamp_json(msg.timestamp_ns), "arbitration_id": msg.arbitration_id,
               "is_fd": bool(msg.is_fd), "is_extended": bool(msg.is_extended), "dlc": len(msg.data),
               "data": base64.b64encode(bytes(msg.data)).decode("ascii"), "channel": msg.channel}
        for flag in ("bitrate_switch", "error_state_indicator", "is_error_frame", "is_remote_frame"):
            if getattr(msg, flag):
                doc[flag] = True
        return json.dumps(doc, separators=(",", ":")).encode("utf-8")
    elif isinstance(msg, MavlinkPacket):
        doc = _mavlink_doc(msg)
    elif isinstance(msg, (ImuSample, ImuCounts)):
        s = msg.to_sample() if isinstance(msg, ImuCounts) else msg
        doc = {"timestamp": timestamp_json(s.t_ns), "seq": s.seq, "t_ns": s.t_ns, "dtheta": list(s.dtheta),
               "dv": list(s.dv), "status": s.status}
    else:
        fields = {k: getattr(msg, k) for k in msg.__dataclass_fields__}
        t = fields.get("t_ns", fields.get("t1_ns"))
        doc = {"timestamp": timestamp_json(t), **fields}
    return _dump(doc)


def zenoh_sample_json(t_ns: int, key_expr: str, encoding: str, payload: bytes, kind: str = "put") -> bytes:
    """``qhil.ZenohSample`` JSON of one raw Zenoh sample (``t_ns``: scenario time, ns)."""
    return _dump({"timestamp": timestamp_json(t_ns), "key_expr": key_expr, "encoding": encoding, "kind": kind,
                  "payload": base64.b64encode(bytes(payload)).decode("ascii")})


def _loads(data: bytes) -> Any:
    """JSON text to Python: orjson (about five times the standard library's speed on these documents;
    a replay of a one-hour flight parses ~90000 of them), the same values, the same ``ValueError``s."""
    return orjson.loads(data)


def _floats(v: Any) -> tuple:
    try:
        return tuple(map(float, v))
    except TypeError:  # a null (NaN) among them
        return tuple(math.nan if x is None else float(x) for x in v)


def _num_or_nan(v: Any) -> float:
    return math.nan if v is None else float(v)


def from_mcap_json(schema_name: str, data: bytes) -> Any:
    """The message a channel's JSON mirrors: a Zenoh message class, :class:`CanFrame` or
    :class:`MavlinkPacket`; ``qhil.ZenohSample`` gives a dict with ``payload`` as bytes.

    ``null`` comes back as NaN, arrays as tuples, so a Zenoh message re-encodes
    to the bytes that were on the wire.

    Raises:
        ProtocolError: ``SCHEMA`` for a schema without a decoder, ``VALUE`` for
            JSON that does not fit the schema.
    """
    try:
        d = _loads(data)
        if schema_name == "qhil.CanFrame":
            return CanFrame(d["timestamp"]["sec"] * 1_000_000_000 + d["timestamp"]["nsec"], int(d["arbitration_id"]),
                            base64.b64decode(d["data"]), bool(d["is_fd"]), bool(d["is_extended"]), d["channel"],
                            bool(d.get("bitrate_switch", False)), bool(d.get("error_state_indicator", False)),
                            bool(d.get("is_error_frame", False)), bool(d.get("is_remote_frame", False)))
        if schema_name == "qhil.ColdAtomMeasurement":
            return ColdAtomMeasurement(d["sensor"], d["sensor_id"], d["seq"], d["t0_ns"], d["t1_ns"],
                                       _floats(d["integral"]), _floats(d["sigma"]), bool(d["valid"]))
        if schema_name == "qhil.AltimeterSample":
            return AltimeterSample(d["seq"], d["t_ns"], _num_or_nan(d["altitude_m"]), _num_or_nan(d["sigma_m"]),
                                   bool(d["valid"]))
        if schema_name == "qhil.TruthSample":
            return TruthSample(d["t_ns"], float(d["lat_rad"]), float(d["lon_rad"]), float(d["alt_m"]),
                               _floats(d["vel_ned"]), _floats(d["quat_nb"]))
        if schema_name == "qhil.NavSolution":
            return NavSolution(d["t_ns"], float(d["lat_rad"]), float(d["lon_rad"]), float(d["alt_m"]),
                               _floats(d["vel_ned"]), _floats(d["quat_nb"]), float(d["horiz_accuracy_m"]),
                               float(d["vert_accuracy_m"]), _floats(d["gyro_bias_est"]),
                               _floats(d["accel_bias_est"]), int(d["flags"]))
        if schema_name == "qhil.NavStatus":
            return NavStatus(d["t_ns"], {str(k): int(v) for k, v in d["counters"].items()}, int(d["flags"]), d["text"])
        if schema_name == "qhil.MavlinkPacket":
            return MavlinkPacket(d["timestamp"]["sec"] * 1_000_000_000 + d["timestamp"]["nsec"],
                                 base64.b64decode(d["raw"]))
        if schema_name == "qhil.ZenohSample":
            return {**d, "payload": base64.b64decode(d["payload"])}
    except (ValueError, KeyError, TypeError) as exc:
        raise ProtocolError(Reason.VALUE, f"{schema_name} JSON does not fit its schema: {exc!r}") from None
    raise ProtocolError(Reason.SCHEMA, f"no decoder for MCAP schema {schema_name!r}")


@dataclass(frozen=True)
class NavSolutionColumns:
    """Recorded ``qhil.NavSolution`` messages as columns, one row a message: ``t_ns`` (int64, ns),
    ``lat_rad``, ``lon_rad`` (rad), ``alt_m`` (m), ``vel_ned`` (n, 3; m/s, NED), ``quat_nb`` (n, 4; w, x, y, z,
    body to NED).  The fields a replay check compares; ``null`` is NaN, as :func:`from_mcap_json` gives it."""
    t_ns: np.ndarray
    lat_rad: np.ndarray
    lon_rad: np.ndarray
    alt_m: np.ndarray
    vel_ned: np.ndarray
    quat_nb: np.ndarray

    @classmethod
    def of(cls, sols) -> "NavSolutionColumns":
        """The columns of decoded solutions (:class:`NavSolution`, or rows with its field names), in the order given."""
        return cls(np.array([s.t_ns for s in sols], np.int64), np.array([s.lat_rad for s in sols], float),
                   np.array([s.lon_rad for s in sols], float), np.array([s.alt_m for s in sols], float),
                   np.array([s.vel_ned for s in sols], float).reshape(-1, 3),
                   np.array([s.quat_nb for s in sols], float).reshape(-1, 4))

    def __len__(self) -> int:
        return len(self.t_ns)

    def take(self, idx) -> "NavSolutionColumns":
        """The rows ``idx`` (indices or a mask), in that order."""
        return NavSolutionColumns(*(a[idx] for a in (self.t_ns, self.lat_rad, self.lon_rad, self.alt_m,
                                                      self.vel_ned, self.quat_nb)))


_NAV_SOLUTION_DECODER = None


def _nav_solution_decoder():
    """A msgspec decoder of a JSON array of ``qhil.NavSolution`` documents into typed rows (built on first use).

    It takes a document only where :func:`from_mcap_json` does, with the same values: every field of the
    message present (others, such as ``timestamp``, ignored), ``t_ns`` and ``flags`` integers, the scalars
    numbers (not null), the vectors numbers or null (NaN) of the message's lengths for ``vel_ned`` and
    ``quat_nb``.  msgspec (typed decoding, no dict per document) parses the 60,000 solutions of a one-hour
    flight in 0.3 s against orjson's 0.75 s."""
    global _NAV_SOLUTION_DECODER
    if _NAV_SOLUTION_DECODER is None:
        import msgspec

        class _Row(msgspec.Struct):
            t_ns: int
            lat_rad: float
            lon_rad: float
            alt_m: float
            vel_ned: tuple[float | None, float | None, float | None]
            quat_nb: tuple[float | None, float | None, float | None, float | None]
            horiz_accuracy_m: float
            vert_accuracy_m: float
            gyro_bias_est: list[float | None]
            accel_bias_est: list[float | None]
            flags: int
        _NAV_SOLUTION_DECODER = msgspec.json.Decoder(list[_Row]), msgspec.DecodeError
    return _NAV_SOLUTION_DECODER


def nav_solution_columns(docs: list[bytes]) -> NavSolutionColumns:
    """:class:`NavSolutionColumns` of ``qhil.NavSolution`` JSON documents, in the order given: the values
    :func:`from_mcap_json` decodes, parsed as one JSON array by a typed decoder
    (:func:`_nav_solution_decoder`).  If a document does not fit, all are decoded one by one instead, so
    the error (or the value, where :func:`from_mcap_json` is more lenient) is :func:`from_mcap_json`'s.

    Raises:
        ProtocolError: ``VALUE`` for a document that does not fit the schema.
    """
    decoder, decode_error = _nav_solution_decoder()
    try:
        rows = decoder.decode(b"[" + b",".join(docs) + b"]")
    except decode_error:
        rows = [from_mcap_json("qhil.NavSolution", d) for d in docs]
    return NavSolutionColumns.of(rows)
