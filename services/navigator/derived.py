"""What the live view and the recorder derive from the bus, the same way in both: status lines for
``foxglove.Log``, the solution's error against the truth for ``qhil.NavError`` and the bias
estimates with their 1-sigma for ``qhil.NavBias``.

- :class:`StatusLog`: from each ``NavStatus``, a line when its flags or text change (level
  ``warning`` when the solution is degraded or not valid, else ``info``) and a warning naming every
  counter of rejected or lost inputs that grew (``imu.rejected.crc +1 (3)``); from the clock
  messages, the run's start (when its epoch changes) and each emulator's end of stream.
- :class:`NavErrorTracker`: each truth sample against the solution at the same epoch (or, between
  two solution epochs, the two interpolated linearly: at 10 Hz and 100 m/s a straight 10 m chord), as
  north/east/up error in m of solution minus truth (radii of curvature at the true latitude, the
  same formula as :func:`hil.earth.horizontal_error`), beside the solution's own 1-sigma
  horizontal accuracy.  Truth arrives before the solution of its epoch (the navigator needs the
  IMU data up to it first): it waits, at most :data:`PENDING` samples.
- :func:`nav_bias_message`: the navigator's calibration state as it publishes it on
  ``qhil/<vehicle>/nav/bias`` (:func:`nav_bias_doc`, JSON, 1 Hz of data time with NavStatus:
  ``NavSolution`` carries the bias estimates but not their variances, and ``NavStatus`` neither)
  turned into the ``qhil.NavBias`` message of :data:`TOPIC_NAV_BIAS`: the estimates beside their
  1-sigma, the square roots of the filter's variances; the cold-atom sensor's misalignment and its
  1-sigma where the navigator estimates it (the ``ekf`` calibration), else null.

Neither decides anything for the navigator: truth never reaches its input gate (it subscribes to
the sensor keys alone), these only describe the run for a person.
"""
from __future__ import annotations

import bisect
import json
import math

from protocols import mcap_schemas as ms, zenoh_messages as zm
from protocols.nav_flags import NavFlags

TOPIC_NAV_BIAS = "/nav/bias"
"""The ``qhil.NavBias`` topic of the live view and the recordings: bias (and misalignment) estimates with 1-sigma."""
SCHEMA_NAV_BIAS = "qhil.NavBias"
NAV_BIAS_SUFFIX = "nav/bias"
"""``qhil/<vehicle>/nav/bias``: the key the navigator publishes :func:`nav_bias_doc` on."""
NAV_BIAS_ENCODING = ("application/json", "qhil.NavBias/1")
"""(MIME type, schema) the navigator declares on :data:`NAV_BIAS_SUFFIX`."""

PENDING = 64
"""Truth samples kept waiting for a solution at or after their epoch."""
KEEP_SOLUTIONS = 64
"""Recent solutions kept to match truth against (6.4 s at 10 Hz)."""


def flag_names(flags: int) -> str:
    """``SOLUTION_VALID|CALIBRATING``: the single-bit :class:`NavFlags` set in ``flags`` ("none" if none)."""
    names = [f.name for f in NavFlags if f.name and f.value & (f.value - 1) == 0 and flags & f.value]
    return "|".join(names) or "none"


class StatusLog:
    """Log lines of one vehicle's status and clock messages; each is (t_ns or None, level, message, name),
    ``t_ns`` None meaning "the latest scenario time seen" (a clock message carries none)."""

    def __init__(self, keys: zm.VehicleKeys) -> None:
        self.keys = keys
        self._last_status: zm.NavStatus | None = None
        self._last_start: bytes | None = None

    def status(self, st: zm.NavStatus) -> list[tuple]:
        prev, self._last_status = self._last_status, st
        out = []
        if prev is None or st.flags != prev.flags or st.text != prev.text:
            level = "warning" if st.flags & NavFlags.DEGRADED or not st.flags & NavFlags.SOLUTION_VALID else "info"
            out.append((st.t_ns, level, f"flags {flag_names(st.flags)}" + (f"; {st.text}" if st.text else ""),
                        "navigator"))
        grown = []
        for name, n in sorted(st.counters.items()):
            before = prev.counters.get(name, 0) if prev is not None else 0
            if n > before and (name.endswith(".rejected") or name.endswith(".lost") or ".rejected." in name
                               or name == "can.errors"):
                grown.append(f"{name} +{n - before} ({n})")
        if grown:
            out.append((st.t_ns, "warning", "; ".join(grown), "navigator"))
        return out

    def other(self, key: str, payload: bytes) -> list[tuple]:
        """A sample on a key without a qhil message: the run's epoch, an emulator's end of stream."""
        if key == self.keys.clock_start:
            if payload != self._last_start:
                self._last_start = payload
                return [(None, "info", f"run started: {payload.decode('utf-8', 'replace')}", "navigator")]
        elif key.startswith(self.keys.clock_done_all[:-1]):
            service = key.rsplit("/", 1)[1]
            try:
                doc = json.loads(payload)
            except ValueError:
                doc = payload.decode("utf-8", "replace")
            return [(None, "info", f"end of stream: {doc}", service)]
        return []


class NavErrorTracker:
    """Solution against truth (see the module docstring); :meth:`solution` and :meth:`truth` return the
    ``qhil.NavError`` messages they complete, as (t_ns, JSON bytes)."""

    def __init__(self) -> None:
        self._t: list[int] = []
        self._sols: list[zm.NavSolution] = []
        self._pending: list[zm.TruthSample] = []

    def solution(self, sol: zm.NavSolution) -> list[tuple[int, bytes]]:
        if self._t and sol.t_ns <= self._t[-1]:
            return []  # a repeat (a restarted navigator): the first one stands
        self._t.append(sol.t_ns)
        self._sols.append(sol)
        if len(self._t) > KEEP_SOLUTIONS:
            del self._t[0], self._sols[0]
        return self._resolve()

    def truth(self, tr: zm.TruthSample) -> list[tuple[int, bytes]]:
        self._pending.append(tr)
        if len(self._pending) > PENDING:
            del self._pending[0]
        return self._resolve()

    def _at(self, t: int):
        """(lat, lon, alt, horizontal accuracy) of the solution at ``t`` ns, None if not (yet) bracketed."""
        i = bisect.bisect_left(self._t, t)
        if i < len(self._t) and self._t[i] == t:
            s = self._sols[i]
            return s.lat_rad, s.lon_rad, s.alt_m, s.horiz_accuracy_m
        if 0 < i < len(self._t):
            a, b = self._sols[i - 1], self._sols[i]
            w = (t - a.t_ns) / (b.t_ns - a.t_ns)
            dlon = (b.lon_rad - a.lon_rad + math.pi) % (2 * math.pi) - math.pi
            return (a.lat_rad + w * (b.lat_rad - a.lat_rad), a.lon_rad + w * dlon, a.alt_m + w * (b.alt_m - a.alt_m),
                    a.horiz_accuracy_m + w * (b.horiz_accuracy_m - a.horiz_accuracy_m))
        return None

    def _resolve(self) -> list[tuple[int, bytes]]:
        out, keep = [], []
        for tr in self._pending:
            at = self._at(tr.t_ns)
            if at is not None:
                out.append((tr.t_ns, error_json(tr, *at)))
            elif not self._t or tr.t_ns > self._t[-1]:
                keep.append(tr)  # its solution has not come yet (older ones are gone: dropped)
        self._pending = keep
        return out


def error_json(tr: zm.TruthSample, lat: float, lon: float, alt: float, horiz_accuracy_m: float) -> bytes:
    """``qhil.NavError`` of a solution position (rad, rad, m) against a truth sample."""
    from hil.earth import radii
    rn, re = radii(tr.lat_rad)
    dlon = (lon - tr.lon_rad + math.pi) % (2 * math.pi) - math.pi
    north = (lat - tr.lat_rad) * (rn + tr.alt_m)
    east = dlon * (re + tr.alt_m) * math.cos(tr.lat_rad)
    return ms.to_nav_error(tr.t_ns, float(north), float(east), float(alt - tr.alt_m), float(horiz_accuracy_m))


# -- the bias estimates with their sigma ----------------------------------------------------------

def key_nav_bias(vehicle: str) -> str:
    """``qhil/<vehicle>/nav/bias``: where the navigator publishes its calibration state (:func:`nav_bias_doc`)."""
    return f"qhil/{vehicle}/{NAV_BIAS_SUFFIX}"


def nav_bias_doc(t_ns: int, estimate, variance, misalignment=None, misalignment_variance=None) -> dict:
    """The navigator's calibration state at data time ``t_ns`` (ns), as published on :func:`key_nav_bias`
    (JSON): ``estimate`` gyro x, y, z (rad/s) then accelerometer x, y, z (m/s^2), body axes (x forward,
    y right, z down); ``variance`` their variances ((rad/s)^2, (m/s^2)^2); ``misalignment`` (roll,
    pitch, yaw of the cold-atom sensor against the IMU, rad, eq. 14 of Wright et al. 2022) and its
    variances (rad^2), or None where the navigator does not estimate it."""
    est, var = [float(x) for x in estimate], [float(x) for x in variance]
    doc = {"t_ns": int(t_ns), "gyro_bias_est": est[:3], "accel_bias_est": est[3:6],
           "gyro_bias_var": var[:3], "accel_bias_var": var[3:6]}
    if misalignment is not None and misalignment_variance is not None:
        doc["misalignment_est"] = [float(x) for x in misalignment]
        doc["misalignment_var"] = [float(x) for x in misalignment_variance]
    return doc


def _vec3(doc: dict, name: str, variance: bool = False) -> list[float]:
    v = doc[name]
    if not isinstance(v, list) or len(v) != 3 or not all(isinstance(x, (int, float)) and math.isfinite(x) for x in v):
        raise ValueError(f"{name}: expected 3 finite numbers, got {v!r}")
    if variance and min(v) < 0:
        raise ValueError(f"{name}: a variance is negative: {v!r}")
    return [float(x) for x in v]


def nav_bias_message(payload: bytes) -> tuple[int, bytes]:
    """(t_ns, ``qhil.NavBias`` JSON) of one :func:`key_nav_bias` payload: each sigma is the square root
    of the navigator's variance (rad/s, m/s^2, rad).  ValueError when the payload is not such a document."""
    try:
        doc = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"not JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise ValueError("not a JSON object")
    try:
        t = doc["t_ns"]
        if not isinstance(t, int) or t < 0:
            raise ValueError(f"t_ns: expected an integer >= 0, got {t!r}")
        out = {"timestamp": ms.timestamp_json(t), "t_ns": t,
               "gyro_bias_est": _vec3(doc, "gyro_bias_est"),
               "gyro_bias_sigma": [math.sqrt(v) for v in _vec3(doc, "gyro_bias_var", True)],
               "accel_bias_est": _vec3(doc, "accel_bias_est"),
               "accel_bias_sigma": [math.sqrt(v) for v in _vec3(doc, "accel_bias_var", True)],
               "misalignment_est": None, "misalignment_sigma": None}
        if "misalignment_est" in doc:
            out["misalignment_est"] = _vec3(doc, "misalignment_est")
            out["misalignment_sigma"] = [math.sqrt(v) for v in _vec3(doc, "misalignment_var", True)]
    except KeyError as exc:
        raise ValueError(f"no {exc.args[0]}") from None
    return t, json.dumps(out).encode()


def _nav_bias_schema() -> dict:
    def vec(desc: str, nullable: bool = False) -> dict:
        return {"type": ["array", "null"] if nullable else "array", "items": {"type": "number"},
                "minItems": 3, "maxItems": 3, "description": desc}
    props = {
        "t_ns": {"type": "integer", "minimum": 0, "description": "data time of the filter state, scenario ns"},
        "gyro_bias_est": vec("gyro bias estimate, rad/s, body x fwd, y right, z down"),
        "gyro_bias_sigma": vec("1-sigma of the gyro bias estimate (sqrt of the filter's variance), rad/s"),
        "accel_bias_est": vec("accelerometer bias estimate, m/s^2, body axes"),
        "accel_bias_sigma": vec("1-sigma of the accelerometer bias estimate, m/s^2"),
        "misalignment_est": vec("cold-atom sensor misalignment estimate (roll, pitch, yaw of eq. 14), rad; "
                                "null where the navigator does not estimate it", True),
        "misalignment_sigma": vec("1-sigma of the misalignment estimate, rad; null where not estimated", True),
    }
    time_doc = json.loads(ms.SCHEMAS["qhil.NavError"][1])["properties"]["timestamp"]
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": SCHEMA_NAV_BIAS,
            "description": "the navigator's bias (and misalignment) estimates with their 1-sigma",
            "type": "object", "properties": {"timestamp": time_doc, **props},
            "required": ["timestamp", *props], "additionalProperties": False}


# The schema sits here, beside the only code that writes it, and is registered with the recordings'
# schemas so the recorder's writer and the live view advertise it like any other.
ms.SCHEMAS.setdefault(SCHEMA_NAV_BIAS, (ms.SCHEMA_ENCODING, json.dumps(_nav_bias_schema(), indent=1).encode("utf-8")))
