"""The recorder: every CAN frame, every Zenoh sample under ``qhil/**`` and the navigator's MAVLink, into one MCAP file.

Inputs, each drained by its own thread or callback into one queue that a
single writer thread empties (layout of the file: :mod:`services.recording.store`):

- CAN: every frame of each bus given, classic or FD, with its flags, as received.
- Zenoh: a subscriber on ``qhil/**``.  A sample whose key names a qhil
  message (``cold_atom/gyro``, ``altimeter``, ``nav/solution``, ...) and whose
  payload decodes and re-encodes to the same bytes is written as that
  message's JSON mirror on a channel named by the key; anything else
  (clock messages, corrupt payloads) is kept raw (``qhil.ZenohSample``).
  Each NavSolution is also written as a ``foxglove.LocationFix`` on
  ``/nav/location`` (TruthSample on ``/truth/location``).
- MAVLink: a pymavlink connection to listen on (``udpin:127.0.0.1:PORT``,
  a serial port, ...), or, in the embedded pipeline, a tap on the navigator's
  own connection (:meth:`Recorder.tap_mavlink`: every packet exactly as it was
  written to the link, none lost to a UDP socket buffer).

Derived channels, written beside what they come from: each IMU sample decoded
from a bus's frames (:class:`services.navigator.gate_io.CanImuDecoder`, the navigator's
own decode path) as ``qhil.ImuSample`` on ``/imu/<bus>`` with its mean rate
(rad/s) and specific force (m/s^2) over the IMU's nominal interval, body FRD;
the navigator's status lines and warnings and the emulators' start and end as
``foxglove.Log`` on ``/log``; the solution's error against the truth (when truth
is published) as ``qhil.NavError`` on ``/nav/error``; the navigator's bias
estimates with their 1-sigma (from ``nav/bias``) as ``qhil.NavBias`` on
``/nav/bias`` (all :mod:`services.navigator.derived`, as in the live view).  In a fleet's recording
(:mod:`services.emulators.fleet`, the ``fleet`` argument) each vehicle has its own: ``/<vehicle>/imu/<bus>`` from its
IMU's identifiers, ``/<vehicle>/log``, ``/<vehicle>/nav/location``, ... (:func:`vehicle_topic`), and its
navigator's MAVLink on ``/mavlink/<vehicle>``; a vehicle outside the recording's own is named so too.

Times: each message has a receipt time (wall-clock ns at receipt) and a
source time, scenario ns; ``log_time`` (``"scenario"``, the default, or
``"receipt"``) says which is the MCAP log time, the other is its publish
time (:mod:`services.recording.store`; written to the ``qhil`` metadata as
``log_time`` and ``publish_time``).  Source time: a Zenoh message's own time tag (cold-atom: window end
``t1_ns``); for a CAN frame, the time tag of the latest IMU sample completed
on that bus up to and including this frame (an FD frame carries its own; the
six classic frames of a sample get it from the sixth, the first five carry
the previous sample's); a MAVLink packet's ``time_boot_ms``/``time_usec``, else
the latest such time seen; otherwise the latest source time of any stream.

Crash safety: the open chunk is closed and written every ``flush_period_s``
(default 0.5 s), so a SIGKILL loses at most that much plus whatever was still
queued; :func:`recover` salvages the rest.
"""
from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
from importlib import metadata as importlib_metadata
from pathlib import Path

from protocols import imu_can, mcap_schemas as ms, zenoh_messages as zm
from protocols.errors import ProtocolError
from services.bus.common import input_queue
from services.navigator.derived import (NAV_BIAS_SUFFIX, SCHEMA_NAV_BIAS, TOPIC_NAV_BIAS, NavErrorTracker, StatusLog,
                              nav_bias_message)
from services.recording.store import (DEFAULT_LOG_TIME, LOG_TIMES, RAW_ZENOH_PREFIX, TOPIC_LOG, TOPIC_MAVLINK,
                                TOPIC_NAV_ERROR, TOPIC_NAV_LOCATION, TOPIC_TRUTH_LOCATION, RecordingWriter,
                                can_topic, imu_topic)
from services.recording.mcap_records import copy_records

log = logging.getLogger("qhil.recorder")

KEY_SPACE = "qhil/**"
_SUFFIX_TYPES = {"cold_atom/gyro": zm.ColdAtomMeasurement, "cold_atom/accel": zm.ColdAtomMeasurement,
                 "altimeter": zm.AltimeterSample, "truth": zm.TruthSample, "nav/solution": zm.NavSolution,
                 "nav/status": zm.NavStatus}


def qhil_version() -> str:
    try:
        return importlib_metadata.version("qhil")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def message_type_of_key(key: str):
    """The qhil message class a key ``qhil/<vehicle>/<suffix>`` carries, or None."""
    parts = key.split("/", 2)
    if len(parts) < 3 or parts[0] != "qhil":
        return None
    return _SUFFIX_TYPES.get(parts[2])


def run_metadata(options=None, scenario=None, **extra) -> dict[str, dict[str, str]]:
    """The ``qhil`` and ``scenario`` metadata records of a recording (MCAP metadata is str -> str;
    structured values are JSON)."""
    from hil.scenario import dumps
    meta = {"version": qhil_version(), "started_wall_ns": str(time.time_ns())}
    if options is not None:
        meta.update(vehicle=options.vehicle, seed=str(options.seed), speed=repr(options.speed),
                    duration_s=json.dumps(options.duration_s))
    for k, v in extra.items():
        meta[k] = v if isinstance(v, str) else json.dumps(v)
    out = {"qhil": meta}
    if scenario is not None:
        out["scenario"] = {"name": scenario.name, "toml": dumps(scenario)}
    return out


class _CanClock:
    """Source time of CAN frames on one bus from the IMUs' own time tags (see the module docstring),
    and the samples they complete, decoded as the navigator decodes them: one decoder per IMU on the
    bus (``imus``: base identifier -> vehicle id), the time tag of the latest sample of any of them."""

    def __init__(self, imus: dict[int, str]):
        from services.navigator.gate_io import CanImuDecoder, RejectCounter
        self.rejects = RejectCounter()  # frames that do not decode are recorded raw all the same
        self.decoders = {base: CanImuDecoder(self.rejects, base) for base in imus}
        self.vehicles = dict(imus)
        self.t_ns = 0

    def feed(self, arbitration_id: int, data: bytes, is_error_frame: bool = False):
        """(source time ns, the :class:`protocols.imu_can.ImuSample` this frame completes or None, its
        vehicle id or None); a frame that fails its length or CRC check does not move the clock."""
        base = arbitration_id & 0x7F0 if 0 <= arbitration_id <= 0x7FF else None
        decoder = self.decoders.get(base)
        if decoder is None:
            return self.t_ns, None, None
        sample = decoder.frame(arbitration_id, data, is_error_frame)
        if sample is not None:
            self.t_ns = sample.t_ns
        return self.t_ns, sample, self.vehicles[base]


class _VehicleDerived:
    """The derived channels of one vehicle (see the module docstring): its status lines, its error against
    the truth, and the topic names, ``/nav/location`` ... for a one-vehicle recording's own vehicle, else
    under the vehicle's name (``/qhil2/nav/location``, :func:`vehicle_topic`)."""

    def __init__(self, vehicle: str, fleet):
        self.vehicle, self.fleet = vehicle, tuple(fleet)
        self.status_log = StatusLog(zm.VehicleKeys(vehicle))
        self.nav_error = NavErrorTracker()

    def topic(self, topic: str) -> str:
        return vehicle_topic(topic, self.vehicle, self.fleet)


def vehicle_topic(topic: str, vehicle: str, fleet) -> str:
    """A derived channel's topic for ``vehicle``: ``topic`` as it is when the recording has one vehicle
    and it is this one, else ``/<vehicle><topic>`` (a fleet's recording: ``/qhil2/nav/location``)."""
    return topic if list(fleet) == [vehicle] else f"/{vehicle}{topic}"


class Recorder:
    """Records the buses into ``path`` until :meth:`stop`.

    Args:
        path: the MCAP file to write.
        session: an open Zenoh session to subscribe on (or None).
        buses: CAN buses to drain: python-can buses or ``(name, bus)`` pairs;
            ``name`` becomes the topic ``/can/<name>``.  The recorder owns them
            and shuts them down in :meth:`stop`.
        options, scenario: the run's :class:`~services.bus.common.RunOptions` and
            :class:`~hil.scenario.Scenario`, written as metadata.
        mavlink: a pymavlink connection string to listen on, e.g.
            ``udpin:127.0.0.1:14551`` (or None).
        metadata: extra ``qhil`` metadata (str or JSON-able values).
        fleet: the vehicles of a fleet's run, vehicle id -> its IMU's CAN base identifier, in order
            (default: the one vehicle of ``options``, at ``base_id``); with more than one, every derived
            channel is per vehicle, under its name (:func:`vehicle_topic`).
        flush_period_s: the longest a received message waits before its chunk
            is on disk (s).
        chunk_size, compression: MCAP chunking (bytes) and compression.
        overwrite: ``path`` may exist; the recording is then written beside it
            (``path.partial``) and replaces it only once finished, so a run that
            dies keeps the old file (and a partial one that ``qhil recover`` reads).
        log_time: the MCAP log time, "scenario" (source time; publish time = receipt wall clock)
            or "receipt" (the other way round); see :mod:`services.recording.store`.
    """

    def __init__(self, path, session=None, buses=(), options=None, scenario=None, mavlink: str | None = None,
                 metadata: dict | None = None, flush_period_s: float = 0.5, chunk_size: int = 512 * 1024,
                 compression: str = "zstd", key_expr: str = KEY_SPACE, base_id: int = imu_can.DEFAULT_BASE_ID,
                 overwrite: bool = False, log_time: str = DEFAULT_LOG_TIME, fleet: dict[str, int] | None = None):
        if log_time not in LOG_TIMES:
            raise ValueError(f"--log-time must be one of {', '.join(LOG_TIMES)}, not {log_time!r}")
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise FileExistsError(f"{self.path}: exists; give another file name, or --overwrite to replace it")
        self._writing = self.path.with_name(self.path.name + ".partial") if self.path.exists() else self.path
        self.session = session
        self.buses = [b if isinstance(b, tuple) else (self._bus_name(b, i), b) for i, b in enumerate(buses)]
        self.mavlink_spec = mavlink
        self.flush_period_s = flush_period_s
        self.key_expr = key_expr
        self.base_id = base_id
        self.log_time = log_time
        self._meta = run_metadata(options, scenario, **(metadata or {}))
        self._meta["qhil"].update(log_time=log_time, publish_time="receipt" if log_time == "scenario" else "scenario")
        self._imu_dt_s = 1.0 / (scenario.imu.rate_hz if scenario is not None else imu_can.SAMPLE_RATE_HZ)
        self._meta["qhil"]["imu_dt_s"] = repr(self._imu_dt_s)
        vehicle = self._meta["qhil"].get("vehicle") or "qhil1"
        self.fleet = dict(fleet or {vehicle: base_id})
        self._derived: dict[str, _VehicleDerived] = {}
        self._chunk_size, self._compression = chunk_size, compression
        self._q: queue.Queue = input_queue()  # not a SimpleQueue: see input_queue
        self._stop_inputs = threading.Event()
        self._threads: list[threading.Thread] = []
        self._writer_thread: threading.Thread | None = None
        self._sub = None
        self._token = None
        self._mav = None
        self._source_ns = 0
        self._mav_ns = 0
        self.counts: dict[str, int] = {}
        self.errors: dict[str, int] = {}
        self.last_flush_wall_ns = 0
        self.max_queue = 0
        self._received = 0
        self._started = False

    @staticmethod
    def _bus_name(bus, i: int) -> str:
        ch = getattr(bus, "channel", None) or getattr(bus, "channel_id", None)
        name = str(ch) if ch else f"can{i}"
        return name.replace("/", "_").replace(" ", "_")

    # -- life -------------------------------------------------------------
    def start(self) -> "Recorder":
        """Open the file, write the metadata, start draining every input."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self._writing, "wb")
        self._w = RecordingWriter(self._file, self._chunk_size, self._compression, self.log_time)
        for name, data in self._meta.items():
            self._w.metadata(name, data)
        self._w.flush()
        self._writer_thread = threading.Thread(target=self._write_loop, name="recorder-writer", daemon=True)
        self._writer_thread.start()
        for name, bus in self.buses:
            t = threading.Thread(target=self._can_loop, args=(name, bus), name=f"recorder-can-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        if self.session is not None:
            self._sub = self.session.declare_subscriber(self.key_expr, self._on_sample)
            vehicle = self._meta["qhil"].get("vehicle")
            if vehicle:
                self._token = self.session.liveliness().declare_token(zm.key_health(vehicle, "recorder"))
        if self.mavlink_spec:
            from services.bus.connections import LISTENER_COMPONENT_ID, LISTENER_SYSTEM_ID, open_mavlink
            self._mav = open_mavlink(self.mavlink_spec, LISTENER_SYSTEM_ID, LISTENER_COMPONENT_ID)
            t = threading.Thread(target=self._mavlink_loop, name="recorder-mavlink", daemon=True)
            t.start()
            self._threads.append(t)
        self._started = True
        return self

    def tap_mavlink(self, connection, topic: str = TOPIC_MAVLINK) -> None:
        """Record every packet sent on a pymavlink connection of this process, as written to the link, on
        ``topic`` (a fleet: one per vehicle, :func:`services.recording.store.mavlink_topic`)."""
        def on_send(msg):
            self._q.put(("m", time.time_ns(), bytes(msg.get_msgbuf()), topic))
        connection.mav.set_send_callback(on_send)

    def stop(self, drain_s: float = 0.2) -> dict[str, int]:
        """Stop the inputs, write what is queued, finish the file; returns message counts per topic."""
        if not self._started:
            return self.counts
        time.sleep(drain_s)
        self._stop_inputs.set()
        for t in self._threads:
            t.join(2.0)
        if self._sub is not None:
            self._sub.undeclare()
        if self._token is not None:
            self._token.undeclare()
        if self._mav is not None:
            self._mav.close()
        for _, bus in self.buses:
            bus.shutdown()
        self._q.put(None)
        if self._writer_thread is not None:
            self._writer_thread.join()
        if self._writing != self.path:  # --overwrite: the finished recording replaces the old file now
            os.replace(self._writing, self.path)
        self._started = False
        return self.counts

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop(drain_s=0.0)

    @property
    def received(self) -> int:
        return self._received

    # -- inputs -----------------------------------------------------------
    def _can_loop(self, name: str, bus) -> None:
        q, stop = self._q, self._stop_inputs
        while True:
            try:
                msg = bus.recv(0.05)
            except Exception as exc:  # a bus that goes away must not kill the recorder
                self._error("can", exc)
                if stop.wait(0.1):
                    return
                continue
            if msg is None:
                if stop.is_set():
                    return
                continue
            q.put(("c", time.time_ns(), name, msg))

    def _on_sample(self, sample) -> None:
        self._q.put(("z", time.time_ns(), str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding),
                     "delete" if str(sample.kind).upper().endswith("DELETE") else "put"))

    def _mavlink_loop(self) -> None:
        while not self._stop_inputs.is_set():
            try:
                m = self._mav.recv_match(blocking=True, timeout=0.05)
            except Exception as exc:
                self._error("mavlink", exc)
                continue
            if m is not None:
                self._q.put(("m", time.time_ns(), bytes(m.get_msgbuf())))

    def _error(self, what: str, exc: Exception) -> None:
        n = self.errors.get(what, 0)
        self.errors[what] = n + 1
        if n == 0:
            log.warning("recorder: %s input error: %s; further ones are counted only", what, exc)

    # -- the writer -------------------------------------------------------
    def _write_loop(self) -> None:
        w, q = self._w, self._q
        clocks: dict[str, _CanClock] = {}
        chans: dict = {}
        next_flush = time.monotonic() + self.flush_period_s
        done = False
        while not done:
            try:
                item = q.get(timeout=min(0.05, self.flush_period_s))
            except queue.Empty:
                item = ()
            n = 0
            while item is not None:
                if item:
                    try:
                        self._write(item, clocks, chans)
                    except Exception as exc:  # one bad item must not end the recording
                        self._error("write", exc)
                    n += 1
                now = time.monotonic()
                if now >= next_flush:
                    w.flush()
                    self.last_flush_wall_ns = time.time_ns()
                    next_flush = now + self.flush_period_s
                    self.max_queue = max(self.max_queue, q.qsize())
                if n >= 4096:
                    break
                try:
                    item = q.get_nowait()
                except queue.Empty:
                    break
            if item is None:
                done = True
        w.finish()
        self._file.close()

    def _count(self, topic: str) -> None:
        self.counts[topic] = self.counts.get(topic, 0) + 1
        self._received += 1

    def _write(self, item, clocks, chans) -> None:
        kind, log_ns = item[0], item[1]
        w = self._w
        if kind == "c":
            name, msg = item[2], item[3]
            clock = clocks.get(name)
            if clock is None:
                clock = clocks[name] = _CanClock({b: v for v, b in self.fleet.items()})
            data = bytes(msg.data)
            t, sample, vehicle = clock.feed(msg.arbitration_id, data, bool(msg.is_error_frame))
            if t > self._source_ns:
                self._source_ns = t
            topic = can_topic(name)
            cid = chans.get(topic)
            if cid is None:
                cid = chans[topic] = w.channel(topic, "qhil.CanFrame", {"can_bus": name})
            frame = ms.CanFrame(t, msg.arbitration_id, data, bool(msg.is_fd), bool(msg.is_extended_id), name,
                                bool(msg.bitrate_switch), bool(msg.error_state_indicator), bool(msg.is_error_frame),
                                bool(msg.is_remote_frame))
            w.add_timed(cid, log_ns, t, ms.to_mcap_json(frame))
            self._count(topic)
            if sample is not None:
                topic = vehicle_topic(imu_topic(name), vehicle, self.fleet)
                cid = chans.get(topic)
                if cid is None:
                    cid = chans[topic] = w.channel(topic, "qhil.ImuSample", {
                        "can_bus": name, "source_topic": can_topic(name), "frame": "body FRD (x forward, y right, "
                        "z down)", "dt_s": repr(self._imu_dt_s)})
                w.add_timed(cid, log_ns, t, ms.to_imu_json(sample, self._imu_dt_s))
                self._count(topic)
        elif kind == "z":
            self._write_zenoh(log_ns, *item[2:], chans=chans)
        elif kind == "m":
            raw, topic = item[2], item[3] if len(item) > 3 else TOPIC_MAVLINK
            t = self._mavlink_time(raw)
            cid = chans.get(topic)
            if cid is None:
                cid = chans[topic] = w.channel(topic, "qhil.MavlinkPacket")
            w.add_timed(cid, log_ns, t, ms.to_mcap_json(ms.MavlinkPacket(t, raw)))
            self._count(topic)

    def _write_zenoh(self, log_ns, key, payload, encoding, sample_kind, chans) -> None:
        w = self._w
        cls = message_type_of_key(key) if sample_kind == "put" else None
        msg = None
        if cls is not None:
            try:
                msg = zm.decode(cls, payload)
                if zm.encode(msg) != payload:
                    msg = None
            except ProtocolError:
                msg = None
        meta = {"zenoh_key": key, "zenoh_encoding": encoding}
        if msg is None:
            topic = RAW_ZENOH_PREFIX + key
            cid = chans.get(topic)
            if cid is None:
                cid = chans[topic] = w.channel(topic, "qhil.ZenohSample", meta)
            t = self._source_ns
            w.add_timed(cid, log_ns, t, ms.zenoh_sample_json(t, key, encoding, payload, sample_kind))
            self._count(topic)
            if sample_kind == "put":
                v = self._vehicle(key)
                if v is not None:
                    self._log_lines(log_ns, v.status_log.other(key, payload), chans, v)
                    if key.endswith("/" + NAV_BIAS_SUFFIX):
                        self._nav_bias(log_ns, key, payload, chans, v)
            return
        t = msg.t1_ns if isinstance(msg, zm.ColdAtomMeasurement) else msg.t_ns
        if t > self._source_ns:
            self._source_ns = t
        cid = chans.get(key)
        if cid is None:
            cid = chans[key] = w.channel(key, ms.schema_name_of(msg), meta)
        w.add_timed(cid, log_ns, t, ms.to_mcap_json(msg))
        self._count(key)
        v = self._vehicle(key)
        if isinstance(msg, (zm.NavSolution, zm.TruthSample)):
            nav = isinstance(msg, zm.NavSolution)
            topic = v.topic(TOPIC_NAV_LOCATION if nav else TOPIC_TRUTH_LOCATION)
            cid = chans.get(topic)
            if cid is None:
                cid = chans[topic] = w.channel(topic, "foxglove.LocationFix", {"source_key": key})
            w.add_timed(cid, log_ns, t, ms.to_location_fix(msg, "nav" if nav else "truth"))
            self._count(topic)
            errors = v.nav_error.solution(msg) if nav else v.nav_error.truth(msg)
            topic = v.topic(TOPIC_NAV_ERROR)
            for t_err, doc in errors:
                cid = chans.get(topic)
                if cid is None:
                    cid = chans[topic] = w.channel(topic, "qhil.NavError")
                w.add_timed(cid, log_ns, t_err, doc)
                self._count(topic)
        elif isinstance(msg, zm.NavStatus):
            self._log_lines(log_ns, v.status_log.status(msg), chans, v)

    def _vehicle(self, key: str) -> _VehicleDerived | None:
        """The derived state of the vehicle a key ``qhil/<vehicle>/...`` belongs to (made when first seen)."""
        parts = key.split("/", 2)
        if len(parts) < 3 or parts[0] != "qhil" or not parts[1]:
            return None
        v = self._derived.get(parts[1])
        if v is None:
            v = self._derived[parts[1]] = _VehicleDerived(parts[1], self.fleet)
        return v

    def _nav_bias(self, log_ns: int, key: str, payload: bytes, chans, v: _VehicleDerived) -> None:
        """The navigator's calibration state (kept raw above) also as ``qhil.NavBias`` on ``/nav/bias``, with
        each variance's square root as its 1-sigma (:func:`services.navigator.derived.nav_bias_message`, as in the live view)."""
        try:
            t, doc = nav_bias_message(payload)
        except ValueError as exc:
            self._error("nav/bias", exc)
            return
        topic = v.topic(TOPIC_NAV_BIAS)
        cid = chans.get(topic)
        if cid is None:
            cid = chans[topic] = self._w.channel(topic, SCHEMA_NAV_BIAS, {"source_key": key})
        self._w.add_timed(cid, log_ns, t, doc)
        self._count(topic)

    def _log_lines(self, log_ns: int, lines, chans, v: _VehicleDerived) -> None:
        """``foxglove.Log`` messages on :data:`TOPIC_LOG` of vehicle ``v`` (a line without a time: the
        latest source time)."""
        topic = v.topic(TOPIC_LOG)
        for t, level, message, name in lines:
            t = self._source_ns if t is None else t
            cid = chans.get(topic)
            if cid is None:
                cid = chans[topic] = self._w.channel(topic, "foxglove.Log")
            self._w.add_timed(cid, log_ns, t, ms.to_log(t, level, message, name))
            self._count(topic)

    def _mavlink_time(self, raw: bytes) -> int:
        """Source time of a MAVLink packet from its own time field, else the last one seen (ns)."""
        from pymavlink.dialects.v20 import common as mavlink
        try:
            parser = mavlink.MAVLink(None)
            parser.robust_parsing = True
            msgs = [m for m in (parser.parse_buffer(raw) or []) if m.get_type() != "BAD_DATA"]
        except Exception:
            msgs = []
        if msgs:
            m = msgs[0]
            if hasattr(m, "time_boot_ms"):
                self._mav_ns = int(m.time_boot_ms) * 1_000_000
            elif hasattr(m, "time_usec"):
                self._mav_ns = int(m.time_usec) * 1_000
        return self._mav_ns or self._source_ns


def recover(broken: str | Path, fixed: str | Path) -> dict[str, int]:
    """Salvage a recording whose writer died before finishing: every record up to the last
    complete chunk, rewritten as a valid, indexed MCAP file, past any chunk whose data fail their CRC
    (skipped and counted).  ``fixed`` is written under a temporary name and renamed when complete;
    it may not be ``broken`` (the input is never overwritten).  Returns counts of what was kept
    (``skipped``: messages in damaged chunks) and ``damage``, the :class:`services.recording.mcap_records.Damage` list."""
    from services.recording.mcap_records import check_readable
    from services.recording.store import check_output_file
    broken, fixed = check_readable(broken), Path(fixed)
    if fixed.exists() and os.path.samefile(broken, fixed) or fixed.resolve() == broken.resolve():
        raise ValueError(f"recover {broken} {fixed}: the output is the input; give another file for the salvage "
                         "(the input is never overwritten)")
    check_output_file(fixed, "recover: output")
    damage: list = []
    counts = copy_records(broken, fixed, skip_damaged=True, damage=damage)
    counts["damage"] = damage
    return counts
