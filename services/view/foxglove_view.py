"""The live view: the qhil Zenoh key space of one vehicle served to Foxglove over its WebSocket protocol.

A :class:`FoxgloveView` subscribes to ``qhil/<vehicle>/**`` on a Zenoh
session and serves what it decodes through foxglove-sdk's WebSocket server
(subprotocol ``foxglove.sdk.v1``, foxglove-sdk 0.30's name for the messages of
``foxglove.websocket.v1``: the server advertises its channels, a client
subscribes, each message arrives as binary message data: opcode 1, u32
subscription id, u64 log time in ns, payload).  It needs nothing but the bus,
so it runs the same inside ``qhil run --foxglove`` (on the embedded
in-process session), as ``qhil view`` beside services started one by one, and
beside real hardware publishing on the same keys.

Channels: the topics, schemas and message bytes of a recording
(:mod:`services.recording.recorder`, :mod:`protocols.mcap_schemas`: schema encoding
``jsonschema``, message encoding ``json``), so one Foxglove layout
(``services/view/foxglove-layout.json``) serves live runs and recordings:

==============================  =======================  ==============================================
topic                           schema                   from
==============================  =======================  ==============================================
``/nav/location``               ``foxglove.LocationFix`` ``nav/solution``: latitude, longitude in deg
                                                         (WGS-84), ellipsoidal height in m, ENU
                                                         covariance in m^2 from the 1-sigma accuracies
``/truth/location``             ``foxglove.LocationFix`` ``truth``: the shipped emulators publish it
                                                         (the altimeter emulator, 2 Hz)
``/nav/error``                  ``qhil.NavError``        the solution against the truth at each truth
                                                         epoch: horizontal, north, east, up error m,
                                                         beside the navigator's 1-sigma horizontal
                                                         accuracy m (:mod:`services.navigator.derived`)
``qhil/<v>/nav/solution``       ``qhil.NavSolution``     position in rad, velocity NED m/s, attitude
                                                         quaternion, horizontal and vertical 1-sigma
                                                         accuracy m, gyro bias estimate rad/s and
                                                         accelerometer bias estimate m/s^2 (body axes)
``qhil/<v>/nav/status``         ``qhil.NavStatus``       counters, flags, status text
``qhil/<v>/cold_atom/gyro``     ``qhil.ColdAtom...``     window start/end ns, integral rad (gyro) or m/s
``qhil/<v>/cold_atom/accel``                             (accel) over the window, body axes, 1-sigma of
                                                         the window-mean rate, validity
``qhil/<v>/altimeter``          ``qhil.AltimeterSample`` ellipsoidal height m and its 1-sigma m
``/imu/<bus>``                  ``qhil.ImuSample``       the IMU read from CAN (``--can``, below): mean
                                                         ``rate`` rad/s and ``specific_force`` m/s^2,
                                                         body x forward, y right, z down, over
                                                         ``dt_s``; decimated to 20 Hz (below)
``/nav/bias``                   ``qhil.NavBias``         ``nav/bias`` (:mod:`services.navigator.derived`): gyro
                                                         (rad/s) and accelerometer (m/s^2) bias
                                                         estimates, body axes, with their 1-sigma; the
                                                         cold-atom sensor's misalignment (rad) and its
                                                         1-sigma, null unless the navigator estimates it
``/log``                        ``foxglove.Log``         status and warnings: the navigator's flags and
                                                         text when they change, inputs rejected or lost,
                                                         emulators' start and end of stream, payloads the
                                                         view could not decode
==============================  =======================  ==============================================

Log time (what Foxglove plays and plots by) is the message's own scenario
time in ns (a cold-atom window: its end ``t1_ns``; a decimated IMU message: its
last sample's ``t_ns``), as in the message's ``timestamp``; the view adds no wall clock.

The IMU: its samples exist only on CAN (the IMU is a CAN device; nothing puts
them on Zenoh), so the view reads CAN itself, given the bus the other commands
are given (``qhil view --can socketcan:can0``, as ``qhil record --can``), and
decodes each frame with the navigator's own decoder
(:class:`services.navigator.gate_io.CanImuDecoder`).  That is what a user with real
hardware expects: the IMU is watched as it is on the wire, also when the
navigator is down, lagging or rejecting it, which is when one looks; a
navigator that re-published 200 Hz of samples on Zenoh would double the bus
traffic for a view and show only what it had accepted.  A CAN socket is
read-only here (nothing is sent) and a vcan or real CAN interface is local to
the machine.  The 200 Hz stream is decimated for the WebSocket (a browser
plotting 200 JSON messages per second, times the run's speed, falls behind):
each message is the mean over :data:`IMU_DECIMATE_NS` of scenario time (the
sum of the increments received in it over their nominal span, ``dt_s`` =
count x the IMU period, so a lost sample leaves the mean unbiased), on the
same ``/imu/<bus>`` topic and ``qhil.ImuSample`` schema as a recording's
per-sample channel.  A CAN reader more than :data:`IMU_MAX_LAG_S` behind the
bus drops frames (counted in ``imu_dropped``) rather than queue without bound.

The bias sigma: neither ``NavSolution`` (estimates only) nor ``NavStatus``
carries the filter's variances, so the navigator publishes its calibration
state on ``qhil/<v>/nav/bias`` (:func:`services.navigator.derived.nav_bias_doc`) and the
view shows it as ``qhil.NavBias`` (:func:`services.navigator.derived.nav_bias_message`,
the recorder's ``/nav/bias`` too).

Network: the WebSocket server binds 127.0.0.1 (any loopback address; another
host only with ``allow_remote``); the Zenoh session is the caller's (the
project's loopback-only configuration, :func:`services.bus.connections.open_zenoh`);
CAN is a local interface, no network socket.

Zenoh callbacks only queue the sample (``queue_size`` deep; a full queue drops
the sample and counts it in ``dropped``): one thread decodes and logs, so a
slow view never holds up a publisher on the same session.
"""
from __future__ import annotations

import logging
import queue
import threading
import time

from protocols import imu_can, mcap_schemas as ms, zenoh_messages as zm
from protocols.errors import ProtocolError
from services.recording import store as recording

log = logging.getLogger("qhil.foxglove_view")

TOPIC_LOG = recording.TOPIC_LOG
"""The ``foxglove.Log`` topic of status lines and warnings (the recordings' too: one layout for both)."""
TOPIC_NAV_ERROR = recording.TOPIC_NAV_ERROR
"""The ``qhil.NavError`` topic: the solution against the truth."""
QUEUE_SIZE = 20_000
"""Samples the Zenoh callback may queue ahead of the view's thread before it drops (and counts) them."""
POLL_S = 0.1
"""Seconds the view's thread waits on an empty queue before it checks whether it should stop."""
NAME = "foxglove-view"
"""The view's own name in the Log messages it writes about itself."""
IMU_DECIMATE_NS = 50_000_000
"""Scenario time (ns) each IMU message of the view averages: 20 Hz out of the IMU's 200 Hz."""
IMU_MAX_LAG_S = 1.0
"""Wall seconds a CAN frame may wait in the view's socket before the view drops frames to catch up."""


class FoxgloveView:
    """Serves one vehicle's Zenoh key space to Foxglove (see the module docstring for the channels).

    Args:
        session: an open Zenoh session (the caller closes it, after :meth:`close`).
        vehicle: the vehicle id of the key space ``qhil/<vehicle>/**``.
        host, port: where the WebSocket server listens (port 0: a free one, see :attr:`port`).
        allow_remote: allow a host other than a loopback address.
        queue_size: samples queued ahead of the decoding thread before they are dropped.
        buses: CAN buses carrying the IMU, python-can buses as ``(name, bus)`` pairs (``name``: the
            topic ``/imu/<name>``); the view owns them and shuts them down in :meth:`close`.
        imu_rate_hz: the IMU's sample rate (Hz), whose period is each decoded increment's span.
        base_id: the IMU's CAN base identifier (protocols/IMU_CAN_ICD.md).

    Use as a context manager, or call :meth:`close`: it undeclares the subscriber, ends the
    threads, shuts the buses down and stops the server.
    """

    def __init__(self, session, vehicle: str = "qhil1", host: str = "127.0.0.1", port: int = 8765,
                 allow_remote: bool = False, queue_size: int = QUEUE_SIZE, buses=(),
                 imu_rate_hz: float = imu_can.SAMPLE_RATE_HZ, base_id: int | None = None) -> None:
        import foxglove
        from services.recording.recorder import message_type_of_key
        from services.bus.connections import check_foxglove
        from services.recording.store import TOPIC_NAV_LOCATION, TOPIC_TRUTH_LOCATION
        check_foxglove(f"{host}:{port}", allow_remote)
        self._foxglove = foxglove
        self._type_of_key = message_type_of_key
        self._location_topics = {zm.NavSolution: (TOPIC_NAV_LOCATION, "nav"),
                                 zm.TruthSample: (TOPIC_TRUTH_LOCATION, "truth")}
        self.keys = zm.VehicleKeys(vehicle)
        self.counts: dict[str, int] = {}
        """Messages logged per topic."""
        self.dropped = 0
        """Samples dropped because the queue was full."""
        self.undecodable = 0
        """Samples on a qhil message key whose payload did not decode (each key said once in ``/log``)."""
        self._bad_keys: set[str] = set()
        self.imu_dropped = 0
        """CAN frames dropped unread because the view's CAN reader was more than IMU_MAX_LAG_S behind."""
        from services.navigator.derived import (SCHEMA_NAV_BIAS, TOPIC_NAV_BIAS, NavErrorTracker, StatusLog, key_nav_bias,
                                      nav_bias_message)
        self._status_log = StatusLog(self.keys)
        self._nav_error = NavErrorTracker()
        self._bias_key, self._bias_message = key_nav_bias(vehicle), nav_bias_message
        self._buses = list(buses)
        self._imu_dt_s = 1.0 / float(imu_rate_hz)
        self._base_id = imu_can.DEFAULT_BASE_ID if base_id is None else base_id
        self._lock = threading.Lock()
        self._t_ns = 0  # latest scenario time seen (ns): the log time of messages that carry none
        self._ctx = foxglove.Context()
        self._channels: dict[str, object] = {}
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        try:
            self.server = foxglove.start_server(name="qhil", host=host, port=port, context=self._ctx)
        except BaseException:
            self._shutdown_buses()  # they were given to the view: it closes them, also when it cannot start
            raise
        try:
            # advertised from the start, so a client (and the layout) sees every topic before data flows
            self._channel(TOPIC_NAV_LOCATION, "foxglove.LocationFix", vehicle)
            for key, cls in ((self.keys.nav_solution, zm.NavSolution), (self.keys.nav_status, zm.NavStatus),
                             (self.keys.cold_atom_gyro, zm.ColdAtomMeasurement),
                             (self.keys.cold_atom_accel, zm.ColdAtomMeasurement),
                             (self.keys.altimeter, zm.AltimeterSample)):
                self._channel(key, _SCHEMA_NAMES[cls], key)
            self._channel(TOPIC_LOG, "foxglove.Log", vehicle)
            self._channel(TOPIC_TRUTH_LOCATION, "foxglove.LocationFix", vehicle)
            self._channel(TOPIC_NAV_ERROR, "qhil.NavError", vehicle)
            self._channel(TOPIC_NAV_BIAS, SCHEMA_NAV_BIAS, self._bias_key)
            for name, _ in self._buses:
                self._imu_channel(name)
            self._thread = threading.Thread(target=self._run, name=NAME, daemon=True)
            self._thread.start()
            for name, bus in self._buses:
                t = threading.Thread(target=self._can_loop, args=(name, bus), name=f"{NAME}-can-{name}", daemon=True)
                t.start()
                self._threads.append(t)
            self._sub = session.declare_subscriber(f"qhil/{self.keys.vehicle}/**", self._on_sample)
        except BaseException:
            self._stop.set()
            for t in self._threads:
                t.join(2.0)
            self._shutdown_buses()
            self.server.stop()
            raise

    @property
    def port(self) -> int:
        """The TCP port the WebSocket server listens on."""
        return self.server.port

    def __enter__(self) -> "FoxgloveView":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare the subscriber, log what is queued, stop the thread and the server."""
        if self._stop.is_set():
            return
        try:
            self._sub.undeclare()
        finally:
            self._stop.set()
            self._thread.join(5.0)
            for t in self._threads:
                t.join(2.0)
            self._shutdown_buses()
            self.server.stop()
            if self.dropped:
                log.warning("foxglove view: %d samples dropped: the view fell behind the bus (a live view "
                            "drops rather than hold up the services)", self.dropped)
            if self.imu_dropped:
                log.warning("foxglove view: %d CAN frames dropped: the view's CAN reader fell more than %g s "
                            "behind the bus", self.imu_dropped, IMU_MAX_LAG_S)

    def _shutdown_buses(self) -> None:
        for _, bus in self._buses:
            try:
                bus.shutdown()
            except Exception as exc:  # a bus already gone
                log.debug("foxglove view: CAN shutdown: %s", exc)

    # -- CAN side ---------------------------------------------------------
    def _imu_channel(self, name: str):
        from services.recording.store import imu_topic
        return self._channel(imu_topic(name), "qhil.ImuSample", name, {
            "can_bus": name, "frame": "body FRD (x forward, y right, z down)",
            "decimated_ns": str(IMU_DECIMATE_NS), "imu_dt_s": repr(self._imu_dt_s)})

    def _can_loop(self, name: str, bus) -> None:
        """One bus: decode every frame as the navigator does, log the decimated means on ``/imu/<name>``."""
        from services.navigator.gate_io import CanImuDecoder, RejectCounter
        from services.recording.store import imu_topic
        # a frame that does not decode is not shown (the navigator's own counters, in NavStatus, report it)
        topic, rejects = imu_topic(name), RejectCounter()
        decoder, mean = CanImuDecoder(rejects, self._base_id), ImuDecimator(self._imu_dt_s)
        min_lag = None  # the smallest (wall clock - frame timestamp) seen: the clocks' offset, whatever the adapter's
        failed = False
        while not self._stop.is_set():
            try:
                msg = bus.recv(POLL_S)
            except Exception as exc:  # a bus that goes away must not end the view
                if not failed:
                    log.warning("foxglove view: CAN %s: %s; retrying", name, exc)
                failed = True
                self._stop.wait(POLL_S)
                continue
            if msg is None:
                continue
            lag = time.time() - msg.timestamp
            min_lag = lag if min_lag is None else min(min_lag, lag)
            if lag - min_lag > IMU_MAX_LAG_S:
                self.imu_dropped += 1
                continue
            sample = decoder.frame(msg.arbitration_id, bytes(msg.data), bool(msg.is_error_frame))
            if sample is None:
                continue
            for t, doc in mean.add(sample):
                self._log(topic, "qhil.ImuSample", name, t, doc)

    # -- Zenoh side -----------------------------------------------------
    def _on_sample(self, sample) -> None:
        """Zenoh's thread: queue the sample, never block."""
        try:
            kind = "delete" if str(sample.kind).upper().endswith("DELETE") else "put"
            self._q.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), kind))
        except queue.Full:
            self.dropped += 1

    def _run(self) -> None:
        while True:
            try:
                item = self._q.get(timeout=POLL_S)
            except queue.Empty:
                if self._stop.is_set():
                    return
                continue
            try:
                self.handle(*item)
            except Exception as exc:  # one bad sample must not end the view
                log.warning("foxglove view: %s on %s", exc, item[0])

    # -- decoding and logging ---------------------------------------------
    def _channel(self, topic: str, schema_name: str, source: str, metadata: dict | None = None):
        with self._lock:
            ch = self._channels.get(topic)
            if ch is None:
                fg = self._foxglove
                encoding, data = ms.SCHEMAS[schema_name]
                ch = self._channels[topic] = fg.Channel(
                    topic, schema=fg.Schema(name=schema_name, encoding=encoding, data=data),
                    message_encoding=ms.MESSAGE_ENCODING, context=self._ctx,
                    metadata={"source": source, **(metadata or {})})
        return ch

    def _log(self, topic: str, schema_name: str, source: str, t_ns: int, data: bytes) -> None:
        self._channel(topic, schema_name, source).log(data, log_time=int(t_ns))
        with self._lock:
            self.counts[topic] = self.counts.get(topic, 0) + 1

    def say(self, level: str, message: str, name: str = NAME, t_ns: int | None = None) -> None:
        """One ``foxglove.Log`` line on :data:`TOPIC_LOG` (``t_ns``: scenario time, default the latest seen)."""
        t = self._t_ns if t_ns is None else t_ns
        self._log(TOPIC_LOG, "foxglove.Log", self.keys.vehicle, t, ms.to_log(t, level, message, name))

    def handle(self, key: str, payload: bytes, kind: str = "put") -> None:
        """Decode one sample of the key space and log it on its channels (the view's thread)."""
        if kind != "put":
            return
        if key == self._bias_key:
            self._bias(key, payload)
            return
        cls = self._type_of_key(key)
        if cls is None:
            self._other(key, payload)
            return
        try:
            msg = zm.decode(cls, payload)
        except ProtocolError as exc:
            self._undecodable(key, exc)
            return
        t = msg.t1_ns if isinstance(msg, zm.ColdAtomMeasurement) else msg.t_ns
        self._t_ns = max(self._t_ns, t)
        self._log(key, ms.schema_name_of(msg), key, t, ms.to_mcap_json(msg))
        if cls in self._location_topics:
            topic, frame = self._location_topics[cls]
            self._log(topic, "foxglove.LocationFix", key, t, ms.to_location_fix(msg, frame))
            errors = self._nav_error.solution(msg) if cls is zm.NavSolution else self._nav_error.truth(msg)
            for t_err, doc in errors:
                self._log(TOPIC_NAV_ERROR, "qhil.NavError", key, t_err, doc)
        elif isinstance(msg, zm.NavStatus):
            self._status(msg)

    def _undecodable(self, key: str, exc: Exception) -> None:
        self.undecodable += 1
        if key not in self._bad_keys:
            self._bad_keys.add(key)
            self.say("warning", f"{key}: payload does not decode ({exc}); further ones are counted only")

    def _bias(self, key: str, payload: bytes) -> None:
        """The navigator's calibration state as ``qhil.NavBias`` (:func:`services.navigator.derived.nav_bias_message`)."""
        from services.navigator.derived import SCHEMA_NAV_BIAS, TOPIC_NAV_BIAS
        try:
            t, doc = self._bias_message(payload)
        except ValueError as exc:
            self._undecodable(key, exc)
            return
        self._t_ns = max(self._t_ns, t)
        self._log(TOPIC_NAV_BIAS, SCHEMA_NAV_BIAS, key, t, doc)

    def _status(self, st: zm.NavStatus) -> None:
        """Log lines from a NavStatus: its flags or text changed; inputs rejected or lost since the last one
        (:class:`services.navigator.derived.StatusLog`, the recorder's rule too)."""
        for t, level, message, name in self._status_log.status(st):
            self.say(level, message, name, t)

    def _other(self, key: str, payload: bytes) -> None:
        """Clock messages as Log lines: the run's epoch (when it changes) and each emulator's end of stream."""
        for t, level, message, name in self._status_log.other(key, payload):
            self.say(level, message, name, t)


_SCHEMA_NAMES = {zm.NavSolution: "qhil.NavSolution", zm.NavStatus: "qhil.NavStatus",
                 zm.ColdAtomMeasurement: "qhil.ColdAtomMeasurement", zm.AltimeterSample: "qhil.AltimeterSample"}
"""The MCAP schema of each channel the view advertises before its first message (keys of ``ms.SCHEMAS``)."""


_VALID_BITS = 0x3
"""ImuStatus.GYRO_VALID | ImuStatus.ACCEL_VALID (protocols/imu_can.py): positive logic, ANDed over a window."""


class ImuDecimator:
    """Decoded IMU samples averaged over fixed windows of scenario time, as ``qhil.ImuSample`` JSON.

    A sample's ``t_ns`` is the end of its interval; window k holds the samples with ``t_ns`` in
    (k P, (k+1) P], P = ``period_ns``.  Its message (:meth:`add` returns it, as (t_ns, JSON bytes), once
    the window's last sample is in, or once a sample of a later window shows it is over) carries the sum of
    the window's increments over ``dt_s`` = count x ``dt_s`` of one sample: the mean ``rate`` (rad/s)
    and ``specific_force`` (m/s^2), body FRD, over the samples received; ``seq`` and ``t_ns`` of the
    last of them; ``status``: the validity bits (positive logic, :class:`protocols.imu_can.ImuStatus`)
    set only where every sample of the window sets them, every other bit where any sample does.
    """

    def __init__(self, dt_s: float, period_ns: int = IMU_DECIMATE_NS) -> None:
        self.dt_s, self.period_ns = float(dt_s), int(period_ns)
        self._window: int | None = None
        self._n = 0
        self._sum = [0.0] * 6
        self._any, self._all = 0, 0xFFFF
        self._last = None

    def add(self, sample) -> list[tuple[int, bytes]]:
        """Take one sample; the messages of the windows it completes (none, one, or two after a gap)."""
        w = (sample.t_ns - 1) // self.period_ns
        out = []
        if self._window is not None and w != self._window and self._n:
            out.append(self._flush())
        self._window = w
        s = self._sum
        for j in range(3):
            s[j] += sample.dtheta[j]
            s[3 + j] += sample.dv[j]
        self._n += 1
        self._any |= sample.status
        self._all &= sample.status
        self._last = sample
        if sample.t_ns % self.period_ns == 0:  # the window's last sample: out now, not at the next one
            out.append(self._flush())
        return out

    def _flush(self) -> tuple[int, bytes]:
        from protocols.imu_can import ImuSample
        last, s = self._last, self._sum
        status = (self._all & _VALID_BITS) | (self._any & ~_VALID_BITS & 0xFFFF)
        mean = ImuSample(last.seq, last.t_ns, (s[0], s[1], s[2]), (s[3], s[4], s[5]), status)
        out = (last.t_ns, ms.to_imu_json(mean, self._n * self.dt_s))
        self._n, self._sum, self._any, self._all = 0, [0.0] * 6, 0, 0xFFFF
        return out



def start_beside(endpoint: str | None, config_file: str | None, zenoh_allow_remote: bool, vehicle: str, host: str,
                 port: int, allow_remote: bool = False, join_s: float = 40.0, can: str | None = None):
    """A view in a thread of its own, on its own Zenoh session connecting to ``endpoint`` (or as
    ``config_file`` says), for ``qhil run --can``, whose router starts after it: the connection is
    retried for up to :data:`services.bus.connections.CLIENT_CONNECT_TIMEOUT_MS`.  ``can``: the run's
    ``INTERFACE:CHANNEL``, read for the IMU channel (a socketcan interface is shared by every reader on
    the machine; python-can's ``virtual`` bus is per process, so there it stays empty).  A failure (the
    port taken, no router) is logged and leaves the run alone.

    Returns a function that stops the view and waits for it (at most ``join_s`` s) to close its session.
    """
    stop = threading.Event()

    def run() -> None:
        import sys
        from services.bus.connections import open_can, open_zenoh
        try:
            with open_zenoh(endpoint, False, config_file, zenoh_allow_remote) as session:
                buses = [] if can is None else [(can_bus_name(can), open_can(can, receiver=True))]
                with FoxgloveView(session, vehicle, host, port, allow_remote, buses=buses) as view:
                    print(f"qhil run: Foxglove live view on ws://{host}:{view.port}", file=sys.stderr, flush=True)
                    stop.wait()
        except Exception as exc:  # the run goes on without its view
            log.error("foxglove view: %s", exc)

    thread = threading.Thread(target=run, name=NAME, daemon=True)
    thread.start()

    def close() -> None:
        stop.set()
        thread.join(join_s)
    return close


def can_bus_name(spec: str) -> str:
    """The bus name of ``INTERFACE:CHANNEL`` in topics (``/imu/vcan0``), as ``qhil record`` names it."""
    return spec.split(":", 1)[1].replace("/", "_")
