"""What every qhil service shares: options, pacing, start-up synchronisation, health, shutdown.

Start-up (all over Zenoh, loopback only):
1. Every service declares a liveliness token ``qhil/<vehicle>/health/<service>``.
2. The navigator, once it sees the tokens of every emulator it expects, publishes
   the run's epoch on ``qhil/<vehicle>/clock/start`` (JSON: wall-clock ns at which
   scenario time 0 falls, the speed factor, and the wall-clock ns at which it
   was issued), and repeats it while it runs, so
   an emulator that joins late still gets it.
3. Each emulator paces its data to that epoch: scenario time t goes out at wall
   time epoch + t / speed.  Data carry their own time tags; the epoch only sets
   the pace, never the numerics.
   The start document also says when the navigator issued the epoch
   (``issued_wall_ns``).  An emulator that (re)joins a running epoch (it began
   listening after the epoch was issued) skips the items already overdue by more
   than ``JOIN_LATE_S`` (wall) and streams on from the current time; one that was
   listening before, i.e. one of the peers the navigator waited for, sends every
   item, catching up in batches if it heard the epoch late or was slow to start
   (a loaded machine: the epoch can be heard after its own time); a
   navigator resumed from a checkpoint re-publishes the epoch it saved, so the
   pacing of the emulators that kept running is untouched.  Emulators never
   wait on the navigator once they have the epoch: a vanished navigator costs
   them nothing (Zenoh reconnects when it returns).
4. At the end each emulator publishes ``qhil/<vehicle>/clock/done/<service>``
   (JSON: its last data time and message count), and the navigator finishes once
   all the emulators it expects are done or have gone (token removed).

The emulator side of steps 1, 3 and 4 is :class:`EmulatorStartup` (used by the
emulators, through :class:`EmulatorRun`, and by ``qhil replay --as-emulators``);
a CAN send that finds the transmit queue full is retried by :func:`send_with_retry`.

Shutdown on SIGINT/SIGTERM: a shared :class:`threading.Event` stops every loop;
sessions and files are closed by their context managers; exit code 0.
"""
from __future__ import annotations

import contextlib
import json
import math
import queue
import signal
import threading
import time
from dataclasses import dataclass

from protocols.zenoh_messages import key_clock_done, key_clock_done_all, key_clock_start, key_health_all

EMULATORS = ("imu-emulator", "cold-atom-emulator", "altimeter-emulator")
NAVIGATOR = "navigator"
"""The navigator's liveliness name (``qhil/<vehicle>/health/navigator``)."""
JOIN_LATE_S = 0.1
"""Wall seconds: an emulator joining a run under way skips every item already overdue by more than this."""
DEFAULT_RATE_HZ = 10.0
"""The navigator's solution rate (Hz) unless ``--rate`` says otherwise."""


class ConfigError(ValueError):
    """A connection string, option or config file that cannot be used; the message says what to fix.

    (Also importable as ``services.bus.connections.ConfigError``.)"""


@dataclass(frozen=True)
class RunOptions:
    """Options every service takes: vehicle id, speed factor (1.0 = wall clock), duration (s), seed."""
    vehicle: str = "qhil1"
    speed: float = 1.0
    duration_s: float | None = None
    seed: int = 1

    def __post_init__(self):
        from protocols.zenoh_messages import validate_chunk
        validate_chunk(self.vehicle)
        if not self.speed > 0:
            raise ValueError(f"--speed must be > 0, got {self.speed}")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ValueError(f"--duration must be > 0 s, got {self.duration_s}")


class Pacer:
    """Maps scenario time to wall time: t (ns) is due at epoch_wall_ns + t / speed."""

    def __init__(self, epoch_wall_ns: int, speed: float):
        self.epoch_wall_ns = epoch_wall_ns
        self.speed = speed

    def now_data_ns(self) -> int:
        """The scenario time (ns) due now."""
        return int((time.time_ns() - self.epoch_wall_ns) * self.speed)

    def wait_until(self, t_ns: int, stop: threading.Event) -> bool:
        """Sleep until scenario time ``t_ns`` is due; False if ``stop`` was set meanwhile."""
        while not stop.is_set():
            ahead = (t_ns / self.speed + self.epoch_wall_ns - time.time_ns()) * 1e-9
            if ahead <= 0:
                return True
            stop.wait(min(ahead, 0.05))
        return False


LOCKSTEP = math.inf
"""The speed factor of a lockstep run (``--speed max``): no wall clock; see :class:`LockstepPacer`."""
LOCKSTEP_BACKLOG = 2000
"""A lockstep emulator sends while fewer than this many inputs wait in the navigator's queue
(about 10 s of IMU data at 200 Hz): as fast as the navigator takes them, and nothing is dropped."""
LOCKSTEP_POLL_S = 0.0005
"""Wall seconds a lockstep emulator sleeps while the navigator's backlog is full."""


class LockstepPacer(Pacer):
    """Pacing by the reader instead of the wall clock (as PX4's SITL lockstep): every item is due
    at once, but an emulator sends only while the navigator's input backlog (``backlog()``, items
    queued) is under :data:`LOCKSTEP_BACKLOG`.  The run goes as fast as the slowest service allows
    and loses nothing; the navigator's output is the same as in a paced run (it depends on the data alone)."""

    def __init__(self, backlog) -> None:
        super().__init__(0, LOCKSTEP)
        self.backlog = backlog

    def now_data_ns(self) -> int:
        """Everything is due: the largest time tag (ns) there is."""
        return 1 << 62

    def wait_until(self, t_ns: int, stop: threading.Event) -> bool:
        while not stop.is_set():
            if self.backlog() < LOCKSTEP_BACKLOG:
                return True
            stop.wait(LOCKSTEP_POLL_S)
        return False


def input_queue() -> queue.Queue:
    """The queue between a service's input threads and its loop: unbounded, FIFO, thread-safe.

    ``queue.Queue``, not ``queue.SimpleQueue``: on CPython 3.10 to 3.12 (3.11.7 here; 3.13.0 is right), a
    ``SimpleQueue.get(timeout=T)`` interrupted by a signal whose handler runs past T recomputes its timeout
    as negative, which means "wait forever": it returns only at the next ``put``.  The navigator's loop polls
    its queue with a 20 ms timeout, and its SIGINT handler starts a thread (:func:`install_signal_handlers`),
    which on a loaded machine takes longer than that; with no input arriving any more (the emulators
    stopped, or nothing on the bus), the loop never came back to see its stop event, whatever the number of
    SIGINTs (each one re-entered the same wait): the process-mode navigator that did not stop in clean-clone
    CI runs and after 3 of 34 SIGINTs to process-mode runs on this machine with both cores loaded (found with
    gdb: the main thread in ``sem_wait`` without a deadline under ``_queue_SimpleQueue_get_impl``,
    ``microseconds=-2225``).
    ``Queue.get`` waits on a ``threading.Condition`` whose lock re-checks the deadline after a signal
    (``tests/test_shutdown.py`` holds both behaviours)."""
    return queue.Queue()


def install_signal_handlers(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set ``stop`` (main thread only).

    The handler sets it from a thread of its own: Python runs a handler in the main thread between
    two of its bytecodes, and when those lie inside ``stop.wait()`` (the pacer's sleep) the main
    thread holds the event's lock, so ``stop.set()`` there waits for itself forever (seen: an emulator
    that never stopped, its ``qhil run`` killed and the router left behind).  The thread takes the
    lock once the main thread lets it go."""
    def handler(signum, frame):
        threading.Thread(target=stop.set, name="qhil-stop", daemon=True).start()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, handler)


@contextlib.contextmanager
def signals_held(signals=(signal.SIGINT, signal.SIGTERM)):
    """Hold ``signals`` while the block runs: one that arrives meanwhile is recorded, and raised again when the
    block ends, to the handler in force before it (each kind once).  For work that must not be cut half-way
    by a handler that raises or exits, a first numba compilation above all (:mod:`hil.warm`).  Outside the
    main thread (where handlers cannot be set) it holds nothing."""
    pending: list[int] = []
    try:
        old = [(s, signal.signal(s, lambda signum, frame: pending.append(signum))) for s in signals]
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        for s, handler in old:
            signal.signal(s, handler)
        for s in dict.fromkeys(pending):
            signal.raise_signal(s)


def publish_json(session, key: str, doc: dict) -> None:
    import zenoh
    session.put(key, json.dumps(doc).encode(), encoding=zenoh.Encoding.APPLICATION_JSON)


def zenoh_encoding(msg_type):
    """The Zenoh encoding every publisher of a qhil message type declares: its MIME type with the
    schema name (``application/octet-stream;qhil.NavSolution/1``, ``application/json;qhil.NavStatus/1``;
    :func:`protocols.zenoh_messages.encoding_of`).  The payload bytes are the same either way."""
    import zenoh
    from protocols import zenoh_messages as zm
    mime, schema = zm.encoding_of(msg_type)
    return zenoh.Encoding(mime).with_schema(schema)


class StartSignal:
    """Waits for the navigator's epoch on ``clock/start`` (an emulator's side of start-up)."""

    def __init__(self, session, vehicle: str):
        self._event = threading.Event()
        self.epoch_wall_ns = 0
        self.speed = 1.0
        self.heard_wall_ns = 0
        """Wall-clock ns at which the epoch was first heard."""
        self.issued_wall_ns: int | None = None
        """Wall-clock ns at which the navigator issued the epoch (None: a start document without it)."""
        self.listening_wall_ns = time.time_ns()
        """Wall-clock ns from which this side listened for the epoch (before its liveliness tokens)."""

        def on_start(sample):
            try:
                doc = json.loads(bytes(sample.payload.to_bytes()))
                epoch, speed = int(doc["epoch_wall_ns"]), float(doc["speed"])
                issued = doc.get("issued_wall_ns")
                issued = None if issued is None else int(issued)
            except (ValueError, KeyError, TypeError, AttributeError):
                return
            self.epoch_wall_ns, self.speed, self.issued_wall_ns = epoch, speed, issued
            self.heard_wall_ns = self.heard_wall_ns or time.time_ns()
            self._event.set()
        self._sub = session.declare_subscriber(key_clock_start(vehicle), on_start)

    def joins_late(self) -> bool:
        """Whether this side joins a run already under way (a restart), once the epoch was heard.

        It does when it began listening after the navigator issued the epoch: the navigator issues it
        only once every expected peer's token is up, so a peer listening before that is one it waited
        for, and sends everything however late it hears the epoch.  A start document that does not say
        when it was issued falls back to the epoch itself: heard after the epoch's time is late."""
        if self.issued_wall_ns is not None:
            return self.listening_wall_ns > self.issued_wall_ns
        return self.heard_wall_ns > self.epoch_wall_ns

    def wait(self, stop: threading.Event, timeout_s: float = 120.0) -> Pacer | None:
        """The pacer once the epoch arrived; None if stopped or timed out."""
        deadline = time.monotonic() + timeout_s
        while not stop.is_set() and time.monotonic() < deadline:
            if self._event.wait(0.05):
                self._sub.undeclare()
                return Pacer(self.epoch_wall_ns, self.speed)
        self._sub.undeclare()
        return None


class PeerWatch:
    """Tracks which services hold a liveliness token and which emulators reported done.

    Zenoh hands each subscriber's samples to that subscriber's own callback thread, so the order in
    which a peer published its data, its done message and its token's removal is not the order in
    which they arrive here (``benchmarks/zenoh_delivery_order.py``, in-process, 1000 pairs of puts on two
    keys: 23 to 994 pairs came the other way round in three runs; each key kept its own order).
    :meth:`ended_at` says when a peer was last seen to end, so a reader can give the data it sent before
    that time to come in."""

    def __init__(self, session, vehicle: str):
        import zenoh
        self.alive: set[str] = set()
        self.done: dict[str, dict] = {}
        self.ever: set[str] = set()
        self._ended: dict[str, float] = {}
        self._lock = threading.Lock()
        prefix = key_health_all(vehicle).removesuffix("*")

        def on_token(sample):
            name = str(sample.key_expr)[len(prefix):]
            with self._lock:
                if sample.kind == zenoh.SampleKind.PUT:
                    self.alive.add(name)
                    self.ever.add(name)
                    self.done.pop(name, None)  # a restarted peer is no longer done
                else:
                    self.alive.discard(name)
                    self._ended[name] = time.monotonic()

        def on_done(sample):
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            try:
                doc = json.loads(bytes(sample.payload.to_bytes()))
            except ValueError:
                doc = {}
            with self._lock:
                self.done[name] = doc
                self._ended[name] = time.monotonic()
        self._tokens = session.liveliness().declare_subscriber(prefix + "*", on_token, history=True)
        self._done = session.declare_subscriber(key_clock_done_all(vehicle), on_done)

    def assume_seen(self, names) -> None:
        """Count ``names`` as seen before (a resumed navigator: they ran before it restarted)."""
        with self._lock:
            self.ever.update(names)

    def all_alive(self, names) -> bool:
        with self._lock:
            return set(names) <= self.alive

    def finished(self, names) -> bool:
        """Every one of ``names`` reported done, or was seen and has gone."""
        with self._lock:
            return all(n in self.done or (n in self.ever and n not in self.alive) for n in names)

    def ended_at(self, name: str) -> float | None:
        """Wall time (``time.monotonic()`` s) at which ``name``'s latest done message or token removal
        arrived; None if neither has."""
        with self._lock:
            return self._ended.get(name)

    def none_alive(self, names) -> bool:
        """None of ``names`` holds a liveliness token now (never seen, or gone)."""
        with self._lock:
            return not set(names) & self.alive

    def close(self):
        self._tokens.undeclare()
        self._done.undeclare()


def first_due(pacer: Pacer, times_ns, late_s: float = JOIN_LATE_S) -> int:
    """Index of the first item not overdue by more than ``late_s`` wall seconds (0 on a normal start)."""
    import numpy as np
    cutoff = pacer.now_data_ns() - int(late_s * pacer.speed * 1e9)
    return int(np.searchsorted(np.asarray(times_ns), cutoff, side="left"))


def paced_stream(pacer: Pacer, times_ns, send_range, stop: threading.Event, max_batch: int = 256,
                 start: int = 0) -> int:
    """Send items ``start``.. in time order as their scenario times fall due; returns the index reached.

    ``send_range(i, j)`` sends items i..j-1.  Items already due go out in
    batches of at most ``max_batch``, so a slow start catches up without ever
    skipping an item; the reader sees a burst, and loss (if any) in sequence counters.
    """
    n = len(times_ns)
    i = start
    while i < n and not stop.is_set():
        if not pacer.wait_until(int(times_ns[i]), stop):
            break
        due = pacer.now_data_ns()
        j = i + 1
        while j < n and j - i < max_batch and times_ns[j] <= due:
            j += 1
        send_range(i, j)
        i = j
    return i


class EmulatorStartup:
    """The emulator side of start-up, for one emulator or several that one process stands in for
    (``qhil replay --as-emulators``): their liveliness tokens, the navigator's epoch, their done messages.

        with EmulatorStartup(session, vehicle, ["imu-emulator"]) as startup:
            pacer = startup.wait(stop)       # None: stopped, or no epoch in time
            ...                              # stream, paced by ``pacer``
            startup.done({"t_end_ns": ..., "count": ...})

    The epoch subscriber is declared before the tokens, so the navigator's first epoch
    (sent once it sees every token) is not missed; the tokens are undeclared on leaving.
    ``late`` (after :meth:`wait`): this emulator joins a run already under way
    (it began listening after the epoch was issued: :meth:`StartSignal.joins_late`).
    """

    def __init__(self, session, vehicle: str, names):
        self.session, self.vehicle, self.names = session, vehicle, tuple(names)
        self.late = False
        self._tokens: list = []

    def __enter__(self) -> "EmulatorStartup":
        from protocols.zenoh_messages import key_health
        self._start = StartSignal(self.session, self.vehicle)
        self._tokens = [self.session.liveliness().declare_token(key_health(self.vehicle, name))
                        for name in self.names]
        return self

    def wait(self, stop: threading.Event, timeout_s: float = 120.0) -> Pacer | None:
        """The pacer once the navigator's epoch arrived; None if stopped or timed out."""
        pacer = self._start.wait(stop, timeout_s)
        self.late = pacer is not None and self._start.joins_late()
        return pacer

    def done(self, doc: dict) -> None:
        """Publish each emulator's done message (``doc``: its last data time and count)."""
        for name in self.names:
            publish_json(self.session, key_clock_done(self.vehicle, name), doc)

    def __exit__(self, *exc) -> None:
        for token in self._tokens:
            token.undeclare()
        self._tokens = []


SEND_ATTEMPTS = 100
SEND_RETRY_S = 0.0005
"""A CAN send that fails with ``CanOperationError`` (a full transmit queue) is tried again after this
many seconds, up to :data:`SEND_ATTEMPTS` times in all (about 50 ms) before it counts as a send error."""


def send_with_retry(bus, msg, attempts: int = SEND_ATTEMPTS, wait_s: float = SEND_RETRY_S) -> bool:
    """Send ``msg`` on a python-can ``bus``, retrying on ``CanOperationError``; False if it never went."""
    import can
    for _ in range(attempts):
        try:
            bus.send(msg)
            return True
        except can.CanOperationError:
            time.sleep(wait_s)
    return False


class EmulatorRun:
    """The life of one emulator: token, wait for the epoch, paced stream, done message.

    The emulator's slow preparation (truth, error draws, fault plans) is done in its
    constructor, before :meth:`run` declares the token, so the navigator does not
    start the clock before every emulator is ready.
    """

    def __init__(self, name: str, session, options: RunOptions, backlog=None):
        self.name = name
        self.session = session
        self.options = options
        self.backlog = backlog
        if options.speed == LOCKSTEP and backlog is None:
            raise ValueError("--speed max (lockstep) runs only embedded, where the emulators see the navigator's backlog")

    def run(self, times_ns, send_range, stop: threading.Event) -> int:
        with EmulatorStartup(self.session, self.options.vehicle, [self.name]) as startup:
            pacer = startup.wait(stop)
            if pacer is not None and self.options.speed == LOCKSTEP:
                pacer = LockstepPacer(self.backlog)
            # only a late joiner skips what is overdue; at the start, a thread or process that is slow
            # to get going (a loaded machine at high speed) catches up in batches and skips nothing
            skipped = first_due(pacer, times_ns) if startup.late else 0
            end = skipped if pacer is None else paced_stream(pacer, times_ns, send_range, stop, start=skipped)
            self.skipped = skipped
            last = int(times_ns[end - 1]) if end else 0
            startup.done({"t_end_ns": last, "count": end - skipped, "skipped": skipped})
            return end - skipped
