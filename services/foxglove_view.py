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
(:mod:`services.recorder`, :mod:`protocols.mcap_schemas`: schema encoding
``jsonschema``, message encoding ``json``), so one Foxglove layout
(``services/foxglove-layout.json``) serves live runs and recordings:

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
                                                         accuracy m (:mod:`services.derived`)
``qhil/<v>/nav/solution``       ``qhil.NavSolution``     position in rad, velocity NED m/s, attitude
                                                         quaternion, horizontal and vertical 1-sigma
                                                         accuracy m, gyro bias estimate rad/s and
                                                         accelerometer bias estimate m/s^2 (body axes)
``qhil/<v>/nav/status``         ``qhil.NavStatus``       counters, flags, status text
``qhil/<v>/cold_atom/gyro``     ``qhil.ColdAtom...``     window start/end ns, integral rad (gyro) or m/s
``qhil/<v>/cold_atom/accel``                             (accel) over the window, body axes, 1-sigma of
                                                         the window-mean rate, validity
``qhil/<v>/altimeter``          ``qhil.AltimeterSample`` ellipsoidal height m and its 1-sigma m
``/log``                        ``foxglove.Log``         status and warnings: the navigator's flags and
                                                         text when they change, inputs rejected or lost,
                                                         emulators' start and end of stream, payloads the
                                                         view could not decode
==============================  =======================  ==============================================

Log time (what Foxglove plays and plots by) is the message's own scenario
time in ns (a cold-atom window: its end ``t1_ns``), as in the message's
``timestamp``; the view adds no wall clock.  The bias estimates' sigma is not
on the bus (``NavSolution`` carries the estimates only), so the view shows none.

Network: the WebSocket server binds 127.0.0.1 (any loopback address; another
host only with ``allow_remote``); the Zenoh session is the caller's (the
project's loopback-only configuration, :func:`services.connections.open_zenoh`).

Zenoh callbacks only queue the sample (``queue_size`` deep; a full queue drops
the sample and counts it in ``dropped``): one thread decodes and logs, so a
slow view never holds up a publisher on the same session.
"""
from __future__ import annotations

import logging
import queue
import threading

from protocols import mcap_schemas as ms, zenoh_messages as zm
from protocols.errors import ProtocolError
from services import recording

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


class FoxgloveView:
    """Serves one vehicle's Zenoh key space to Foxglove (see the module docstring for the channels).

    Args:
        session: an open Zenoh session (the caller closes it, after :meth:`close`).
        vehicle: the vehicle id of the key space ``qhil/<vehicle>/**``.
        host, port: where the WebSocket server listens (port 0: a free one, see :attr:`port`).
        allow_remote: allow a host other than a loopback address.
        queue_size: samples queued ahead of the decoding thread before they are dropped.

    Use as a context manager, or call :meth:`close`: it undeclares the subscriber, ends the
    thread and stops the server.
    """

    def __init__(self, session, vehicle: str = "qhil1", host: str = "127.0.0.1", port: int = 8765,
                 allow_remote: bool = False, queue_size: int = QUEUE_SIZE) -> None:
        import foxglove
        from services.recorder import message_type_of_key
        from services.connections import check_foxglove
        from services.recording import TOPIC_NAV_LOCATION, TOPIC_TRUTH_LOCATION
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
        from services.derived import NavErrorTracker, StatusLog
        self._status_log = StatusLog(self.keys)
        self._nav_error = NavErrorTracker()
        self._t_ns = 0  # latest scenario time seen (ns): the log time of messages that carry none
        self._ctx = foxglove.Context()
        self._channels: dict[str, object] = {}
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self._stop = threading.Event()
        self.server = foxglove.start_server(name="qhil", host=host, port=port, context=self._ctx)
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
            self._thread = threading.Thread(target=self._run, name=NAME, daemon=True)
            self._thread.start()
            self._sub = session.declare_subscriber(f"qhil/{self.keys.vehicle}/**", self._on_sample)
        except BaseException:
            self._stop.set()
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
            self.server.stop()
            if self.dropped:
                log.warning("foxglove view: %d samples dropped: the view fell behind the bus (a live view "
                            "drops rather than hold up the services)", self.dropped)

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
    def _channel(self, topic: str, schema_name: str, source: str):
        ch = self._channels.get(topic)
        if ch is None:
            fg = self._foxglove
            encoding, data = ms.SCHEMAS[schema_name]
            ch = self._channels[topic] = fg.Channel(
                topic, schema=fg.Schema(name=schema_name, encoding=encoding, data=data),
                message_encoding=ms.MESSAGE_ENCODING, context=self._ctx, metadata={"source": source})
        return ch

    def _log(self, topic: str, schema_name: str, source: str, t_ns: int, data: bytes) -> None:
        self._channel(topic, schema_name, source).log(data, log_time=int(t_ns))
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def say(self, level: str, message: str, name: str = NAME, t_ns: int | None = None) -> None:
        """One ``foxglove.Log`` line on :data:`TOPIC_LOG` (``t_ns``: scenario time, default the latest seen)."""
        t = self._t_ns if t_ns is None else t_ns
        self._log(TOPIC_LOG, "foxglove.Log", self.keys.vehicle, t, ms.to_log(t, level, message, name))

    def handle(self, key: str, payload: bytes, kind: str = "put") -> None:
        """Decode one sample of the key space and log it on its channels (the view's thread)."""
        if kind != "put":
            return
        cls = self._type_of_key(key)
        if cls is None:
            self._other(key, payload)
            return
        try:
            msg = zm.decode(cls, payload)
        except ProtocolError as exc:
            self.undecodable += 1
            if key not in self._bad_keys:
                self._bad_keys.add(key)
                self.say("warning", f"{key}: payload does not decode ({exc}); further ones are counted only")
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

    def _status(self, st: zm.NavStatus) -> None:
        """Log lines from a NavStatus: its flags or text changed; inputs rejected or lost since the last one
        (:class:`services.derived.StatusLog`, the recorder's rule too)."""
        for t, level, message, name in self._status_log.status(st):
            self.say(level, message, name, t)

    def _other(self, key: str, payload: bytes) -> None:
        """Clock messages as Log lines: the run's epoch (when it changes) and each emulator's end of stream."""
        for t, level, message, name in self._status_log.other(key, payload):
            self.say(level, message, name, t)


_SCHEMA_NAMES = {zm.NavSolution: "qhil.NavSolution", zm.NavStatus: "qhil.NavStatus",
                 zm.ColdAtomMeasurement: "qhil.ColdAtomMeasurement", zm.AltimeterSample: "qhil.AltimeterSample"}
"""The MCAP schema of each channel the view advertises before its first message (keys of ``ms.SCHEMAS``)."""



def start_beside(endpoint: str | None, config_file: str | None, zenoh_allow_remote: bool, vehicle: str, host: str,
                 port: int, allow_remote: bool = False, join_s: float = 40.0):
    """A view in a thread of its own, on its own Zenoh session connecting to ``endpoint`` (or as
    ``config_file`` says), for ``qhil run --can``, whose router starts after it: the connection is
    retried for up to :data:`services.connections.CLIENT_CONNECT_TIMEOUT_MS`.  A failure (the port
    taken, no router) is logged and leaves the run alone.

    Returns a function that stops the view and waits for it (at most ``join_s`` s) to close its session.
    """
    stop = threading.Event()

    def run() -> None:
        import sys
        from services.connections import open_zenoh
        try:
            with open_zenoh(endpoint, False, config_file, zenoh_allow_remote) as session, \
                    FoxgloveView(session, vehicle, host, port, allow_remote) as view:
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
