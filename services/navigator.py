"""The navigator service: CAN + Zenoh in, the strapdown/calibration core, MAVLink + Zenoh out.

A thin loop around :class:`hil.navigator.Navigator`:

- A reader thread drains the CAN socket continuously (a slow reader is what
  loses frames on vcan), decodes each frame with :mod:`protocols.imu_can`
  (FD frame, or classic frames through the reassembler) and queues the sample.
  Zenoh callbacks decode cold-atom and altimeter messages and queue them too.
  Bad input is counted by stream and reason, logged once per reason, and skipped.
- The main loop feeds the core in data time and advances it to the *horizon*:
  the latest time up to which no input can still arrive that would change the
  result (the last IMU sample; just before the end of the next cold-atom window,
  from the sensor's observed cycle, in RUNNING calibration, whose estimate changes
  only at a window's end, or the window's start in the WINDOW modes, which
  re-integrate it; the next altimeter epoch).  So the output
  depends on the data alone, not on arrival order or latency, and is the same
  in one process, across processes on vcan0, and in replay.
- Each solution goes out as MAVLink (GLOBAL_POSITION_INT, ATTITUDE_QUATERNION,
  ATTITUDE, ESTIMATOR_STATUS; HEARTBEAT and SYS_STATUS once per second of data
  time) and on Zenoh (NavSolution, NavStatus).
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from array import array
from pathlib import Path

import numpy as np

from hil.error_budget import HorizontalErrorModel
from hil.imu_model import grade, increment_sigma
from hil.navigator import InitialState, Navigator, Solutions
from hil.scenario import Scenario
from hil.trajectory import Trajectory
from protocols import imu_can, mavlink_mapping as mm, zenoh_messages as zm
from protocols.errors import ProtocolError
from protocols.nav_flags import NavFlags
from services import checkpoint as ckpt
from services import imu_checks
from services.common import EMULATORS, KEY_START, PeerWatch, RunOptions, publish_json
from services.trace import LatencyTrace

log = logging.getLogger("qhil.navigator")
STALE_NS = 3_000_000_000
"""A stream whose horizon lags the IMU by more than this (ns of data time), from a peer that has
gone or finished, no longer holds the solution back: the navigator carries on without it, degraded."""
DROPOUT_NS = 20_000_000_000
"""A stream whose horizon lags the IMU by more than this (ns of data time) although its peer is alive is
in a dropout: the navigator carries on without it, as for a peer that has gone, and takes it back when it returns."""
PEER_QUIET_S = 2.0
"""A peer is quiet when nothing of it waits in the navigator's input queue and nothing has come from it
for this many wall seconds.  Only a quiet peer can be in a dropout, or have lost the last data it said it
sent: at high speed on a busy machine an emulator can run DROPOUT_NS of data time ahead in a few ms, and
a navigator lagging its emulators has their data in its own queue."""
CA_FRESH_NS = 3_000_000_000
"""COLD_ATOM_*_OK is set while the last cold-atom window accepted ended less than this (ns) before the solution."""
RESUME_GRACE_S = 5.0
"""Wall seconds a resumed navigator waits for its peers' tokens before counting an absent one as finished."""


class _Counters:
    def __init__(self):
        self.c: dict[str, int] = {zm.counter_key(s, w): 0 for s in zm.STREAMS for w in ("received", "rejected", "lost")}
        self._logged: set = set()
        self._lock = threading.Lock()

    def add(self, key: str, n: int = 1):
        with self._lock:
            self.c[key] = self.c.get(key, 0) + n

    def reject(self, stream: str, reason: str, detail: str):
        self.add(zm.counter_key(stream, "rejected"))
        self.add(f"{stream}.rejected.{reason}")
        if (stream, reason) not in self._logged:
            self._logged.add((stream, reason))
            log.warning("%s: rejected input (%s): %s; further ones are counted only", stream, reason, detail)

    def bus_error(self, detail: str):
        """The CAN bus itself failed (not a frame): ``can.errors``, logged once."""
        self.add("can.errors")
        if ("can", "error") not in self._logged:
            self._logged.add(("can", "error"))
            log.warning("CAN bus error: %s; further ones are counted only (can.errors)", detail)

    def set(self, key: str, n: int):
        with self._lock:
            self.c[key] = n

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.c)


_PEER_OF_STREAM = {"cold_atom_gyro": "cold-atom-emulator", "cold_atom_accel": "cold-atom-emulator",
                   "altimeter": "altimeter-emulator"}


class NavigatorService:
    """The navigator process's logic; ``run(stop)`` returns when the emulators are done or ``stop`` is set."""

    name = "navigator"

    def __init__(self, scenario: Scenario, options: RunOptions, bus, session, mavlink=None,
                 expect=EMULATORS, rate_hz: float = 10.0, base_id: int = imu_can.DEFAULT_BASE_ID,
                 signing_key: bytes | None = None, checkpoint: str | None = None,
                 checkpoint_period_s: float = ckpt.DEFAULT_PERIOD_S):
        self.scenario, self.options, self.bus, self.session, self.mav = scenario, options, bus, session, mavlink
        self.expect = tuple(expect)
        cfg = scenario.navigator_config(output_rate_hz=rate_hz)
        s0 = Trajectory(scenario.route, options.duration_s or scenario.duration_s or None).state(0.0)
        self.initial = InitialState(0, float(s0["lat"][0]), float(s0["lon"][0]), float(s0["h"][0]),
                                    s0["vel_ned"][0], s0["euler"][0])
        self.nav = Navigator(cfg, self.initial)
        self.use_cold_atom = cfg.calibration != "none" and "cold-atom-emulator" in self.expect
        self.use_altimeter = "altimeter-emulator" in self.expect
        g = grade(cfg.imu_grade)
        s_th, s_dv = increment_sigma(g, cfg.noise_convention, 1.0 / cfg.imu_rate_hz)
        rate = np.sqrt(cfg.imu_rate_hz)
        self._gyro_bias_sigma = g.gyro_bias
        self.errors = HorizontalErrorModel(self.initial.lat, self.initial.h, s_dv * rate, s_th * rate,
                                           g.accel_bias, g.gyro_bias)
        self.ids = imu_can.ImuCanIds.from_base(base_id)
        self.reassembler = imu_can.ClassicReassembler(base_id)
        self.counters = _Counters()
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.keys = zm.VehicleKeys(options.vehicle)
        if mavlink is not None and signing_key is not None:
            mm.configure_signing(mavlink, signing_key)
        self.solutions: list[Solutions] = []
        self.imu_log_t = array("q")
        self.imu_log = array("d")
        self.alt_log: list[tuple[int, float]] = []
        self._last_seq: int | None = None
        self._last_imu_t = 0
        self._windows: dict[tuple[int, int], set] = {}
        self._last_windows: list[tuple[int, int]] = []
        self._ca_seen_t = -1
        self._alt_last: list[int] = []
        self._last_can_rx = time.monotonic()
        self._status_prev: zm.NavStatus | None = None
        self._next_status_ns = 0
        self.flags = int(NavFlags.SOLUTION_VALID)
        self._imu_period_ns = int(round(1e9 / cfg.imu_rate_hz))
        self._last_row: tuple | None = None
        self._imu_trouble_until = -1
        self._bridged_gaps: list[tuple[int, int]] = []
        self._ca_t1s: list[int] = []  # ends (ns) of the accepted cold-atom windows, increasing
        self._ca_last_t1: dict[str, int] = {}
        self._ca_sigma = {"gyro": scenario.cold_atom.gyro_noise, "accel": scenario.cold_atom.accel_noise}
        self.trace = LatencyTrace.from_env()  # None unless QHIL_TRACE_DIR is set (services/trace.py)
        self._init_checkpoint(checkpoint, checkpoint_period_s)

    # -- checkpoint and restart (services/checkpoint.py) -------------------
    def _init_checkpoint(self, path: str | None, period_s: float) -> None:
        """Resume from ``path`` if it holds a checkpoint of this run; else start fresh and write it there."""
        self.checkpoint_path, self.checkpoint_period_s = path, period_s
        self.resumed_epoch: dict | None = None
        self.restarts = 0
        self.checkpoints_written = 0
        self._restored_row = np.zeros(6)
        self._resync_from_ns: int | None = None  # IMU time before the restart's gap; None once re-synchronised
        self._resync_until_ns = -1               # first live IMU time after a bridged gap: older windows are dropped
        self._reorder = imu_checks.ReorderBuffer()  # IMU samples back in time-tag order (imu_checks)
        self._started_wall = time.monotonic()
        self._peer_rx_wall: dict[str, float] = {}  # peer -> monotonic time (s) of its last Zenoh input
        self._stale: dict[str, int | None] = {}  # peer -> data time (ns) the horizon holds at while it rejoins
        self._status_text = ""
        if path is None or not Path(path).exists():
            return
        arrays, meta = ckpt.read(path)
        if meta.get("finished"):
            log.warning("checkpoint %s is of a finished run; starting a new run", path)
            return
        ckpt.restore(self, arrays, meta, path)
        self.restarts = int(meta["restarts"]) + 1
        self.resumed_epoch = meta["epoch"]
        self.flags |= NavFlags.RESTARTED_FROM_CHECKPOINT
        self.counters.c["navigator.restarts"] = self.restarts
        self._resync_from_ns = self._last_imu_t
        self._status_text = (f"restarted from checkpoint at t={meta['t_ns'] * 1e-9:.3f} s "
                             f"(restart {self.restarts}); re-synchronising")
        log.warning("resumed from checkpoint %s at data time %.3f s (restart %d), epoch %d", path,
                    meta["t_ns"] * 1e-9, self.restarts, self.resumed_epoch["epoch_wall_ns"])

    def last_imu_row(self) -> np.ndarray:
        """The last accepted IMU increment row (dtheta rad x3, dv m/s x3)."""
        if len(self.imu_log) >= 6:
            return np.asarray(self.imu_log[-6:], float)
        return self._restored_row

    def save_checkpoint(self, epoch: dict, finished: bool = False) -> None:
        """Write the checkpoint now (atomically); a failed write is logged and counted, never fatal."""
        if self.checkpoint_path is None:
            return
        try:
            ckpt.write_atomic(self.checkpoint_path, ckpt.encode(*ckpt.capture(self, epoch, self.restarts, finished)))
            self.checkpoints_written += 1
        except OSError as exc:
            self.counters.add("navigator.checkpoint_errors")
            log.warning("checkpoint %s: write failed: %s", self.checkpoint_path, exc)

    def _resync(self, t_ns: int) -> None:
        """First live IMU sample after a restart at ``t_ns``: bridge the gap since the checkpoint's last one."""
        t_prev, self._resync_from_ns = self._resync_from_ns, None
        bt, rows = imu_checks.bridge(t_prev, self.last_imu_row(), t_ns, self._imu_period_ns)  # as a live gap
        for t, row in zip(bt.tolist(), rows):
            self.nav.add_imu(t, row)
        self.counters.add("imu.bridged", len(bt))
        gap = (t_ns - t_prev) * 1e-9
        if len(bt):  # what was published while we were down never comes: re-learn the streams' cycles
            self._resync_until_ns = t_ns
            self._last_windows, self._alt_last = [], []
            self._note_gap(t_prev, t_ns)
        self._status_text = (f"restarted from checkpoint (restart {self.restarts}); re-synchronised at "
                             f"t={t_ns * 1e-9:.3f} s; IMU gap {gap:.3f} s bridged with {len(bt)} held increments")
        log.warning("re-synchronised at data time %.3f s: IMU gap of %.3f s bridged (%d increments)",
                    t_ns * 1e-9, gap, len(bt))

    # -- inputs -----------------------------------------------------------
    def _can_reader(self, stop: threading.Event):
        fd_id, classic = self.ids.fd, set(self.ids.classic)
        while not stop.is_set():
            try:
                msg = self.bus.recv(0.05)
            except Exception as exc:  # a bus going down must not kill the navigator
                # e.g. ENETDOWN when the interface is set down: the socket stays bound and receives
                # again once it is up; the samples missed meanwhile show as lost and are bridged
                self.counters.bus_error(str(exc))
                stop.wait(0.1)
                continue
            if msg is None:
                continue
            self._last_can_rx = time.monotonic()
            if msg.is_error_frame:
                self.counters.reject("imu", "error_frame", "CAN error frame")
                continue
            try:
                if msg.arbitration_id == fd_id:
                    sample = imu_can.decode_fd(bytes(msg.data))
                elif msg.arbitration_id in classic:
                    before = self.reassembler.counters()
                    sample = self.reassembler.feed(msg.arbitration_id, bytes(msg.data))
                    after = self.reassembler.counters()
                    for name, n in after.items():
                        if name.startswith("rejected.") and n > before.get(name, 0):
                            self.counters.reject("imu", name.split(".", 1)[1], "classic multi-frame sample rejected")
                    if sample is None:
                        continue
                else:
                    continue
            except ProtocolError as exc:
                self.counters.reject("imu", exc.reason.value if hasattr(exc.reason, "value") else str(exc.reason), str(exc))
                continue
            if self.trace is not None:
                self.trace.imu_received(sample.t_ns)
            self.queue.put(("imu", sample))

    def _on_zenoh(self, stream: str, kind):
        def cb(sample):
            try:
                msg = zm.decode(kind, bytes(sample.payload.to_bytes()))
            except ProtocolError as exc:
                self.counters.reject(stream, str(getattr(exc.reason, "value", exc.reason)), str(exc))
                return
            self._peer_rx_wall[_PEER_OF_STREAM[stream]] = time.monotonic()
            self.queue.put((stream, msg))
        return cb

    def _accept_imu(self, msg) -> None:
        """One decoded IMU sample, in time-tag order (after the reorder buffer): check, bridge, feed the core."""
        if not msg.status & imu_can.ImuStatus.GYRO_VALID or not msg.status & imu_can.ImuStatus.ACCEL_VALID:
            self.counters.reject("imu", "invalid", "sample flagged invalid by its status word")
            return
        why = imu_checks.check(msg.seq, msg.t_ns, msg.status, (*msg.dtheta, *msg.dv), self._last_seq,
                               self._last_imu_t, self._last_row)
        if why is not None:  # see services/imu_checks.py
            self.counters.reject("imu", why, f"sample seq={msg.seq} t={msg.t_ns} ns (last {self._last_imu_t})")
            if why in ("saturated", "stuck"):
                self._imu_trouble_until = max(self._imu_trouble_until, msg.t_ns + imu_checks.TROUBLE_HOLD_NS)
            return
        if self._resync_from_ns is not None:
            self._resync(msg.t_ns)
        elif self._last_seq is not None:
            gap = (msg.seq - self._last_seq - 1) & 0xFFFF
            if gap:
                self.counters.add(zm.counter_key("imu", "lost"), gap)
            if self._last_row is not None:
                self._bridge(msg.t_ns)
        self._last_seq = msg.seq
        self._last_imu_t = msg.t_ns
        row = (*msg.dtheta, *msg.dv)
        self._last_row = row
        self.nav.add_imu(msg.t_ns, row)
        self.imu_log_t.append(msg.t_ns)
        self.imu_log.extend(row)
        self.counters.add(zm.counter_key("imu", "received"))

    def _handle(self, kind: str, msg) -> None:
        if kind == "imu":
            for sample in self._reorder.push(msg.seq, msg.t_ns, msg):
                self._accept_imu(sample)
            if self._reorder.reordered:
                self.counters.set("imu.reordered", self._reorder.reordered)
        elif kind in ("cold_atom_gyro", "cold_atom_accel"):
            self.counters.add(zm.counter_key(kind, "received"))
            if self.use_cold_atom and (self._resync_from_ns is not None or msg.t0_ns < self._resync_until_ns):
                self.counters.reject(kind, "resync", f"window starting {msg.t0_ns} ns overlaps the restart's IMU gap")
                return
            if not self.use_cold_atom or not self.nav.accepts_window(msg.t0_ns, msg.t1_ns):
                if self.use_cold_atom:
                    self.counters.reject(kind, "stale", f"window [{msg.t0_ns}, {msg.t1_ns}] ns is behind the solution")
                    self._rejoining("cold-atom-emulator")
                return
            if msg.t1_ns <= self._ca_last_t1.get(msg.sensor, -1):  # a repeat of an old window: data-time rule
                self.counters.reject(kind, "stale", f"window ending {msg.t1_ns} ns is not after the last one")
                return
            ref = self._ca_sigma[msg.sensor]  # the sensor's datasheet sigma, which the filter is tuned to
            if msg.valid and not all(abs(x - ref) <= 0.5 * ref + 1e-15 for x in msg.sigma):
                self.counters.reject(kind, "sigma", f"reported sigma {msg.sigma} is not the sensor's {ref}")
                return
            self.nav.add_cold_atom(msg.sensor, msg.t0_ns, msg.t1_ns, msg.integral, msg.sigma, msg.valid)
            if not self._ca_t1s or msg.t1_ns > self._ca_t1s[-1]:
                self._ca_t1s.append(msg.t1_ns)
            self._ca_last_t1[msg.sensor] = msg.t1_ns
            w = (msg.t0_ns, msg.t1_ns)
            got = self._windows.setdefault(w, set())
            got.add(msg.sensor)
            if got == {"gyro", "accel"}:
                del self._windows[w]
                self._last_windows = (self._last_windows + [w])[-2:]
                self._ca_seen_t = max(self._ca_seen_t, msg.t1_ns)
                self._stale.pop("cold-atom-emulator", None)
        elif kind == "altimeter":
            self.counters.add(zm.counter_key("altimeter", "received"))
            if msg.valid and msg.t_ns > self.nav.t_ns:
                self.nav.add_altitude(msg.t_ns, msg.altitude_m)
                self.alt_log.append((msg.t_ns, msg.altitude_m))
                self._alt_last = (self._alt_last + [msg.t_ns])[-2:]
                self._stale.pop("altimeter-emulator", None)
            elif msg.valid:
                self._rejoining("altimeter-emulator")

    # -- the horizon ------------------------------------------------------
    def _rejoining(self, peer: str) -> None:
        """A stale peer sends again (its input is behind the solution): hold the horizon here for its next one."""
        if peer in self._stale and self._stale[peer] is None:
            self._stale[peer] = self.nav.t_ns

    def _peer_gone(self, known_t: int, peer: str, watch: PeerWatch) -> bool:
        """True when nothing more can come from ``peer``: it has gone (token removed without a done
        message), or it reported done and its data up to the done message's ``t_end_ns`` has arrived.
        A done peer whose last data is still on its way (queued, or in Zenoh) is not gone, unless
        it is quiet (:data:`PEER_QUIET_S`): its last data was lost in transit."""
        doc = watch.done.get(peer)
        if doc is None:
            return watch.finished([peer]) or peer not in watch.alive
        end = doc.get("t_end_ns")
        if not isinstance(end, int) or known_t >= end:
            return True
        return self._quiet(peer)

    def _quiet(self, peer: str) -> bool:
        """Nothing of ``peer`` is queued here and nothing has come from it for PEER_QUIET_S wall seconds."""
        silent_s = time.monotonic() - self._peer_rx_wall.get(peer, self._started_wall)
        return self.queue.empty() and silent_s > PEER_QUIET_S

    def _stream_horizon(self, known_t: int, predicted_next: int | None, peer: str, watch: PeerWatch) -> int:
        h = predicted_next if predicted_next is not None else known_t
        gone = self._peer_gone(known_t, peer, watch)
        if peer in self._stale:  # carrying on without it; a hold lasts until its next input, at most STALE_NS
            hold = self._stale[peer]
            if hold is not None and not gone and self._last_imu_t - hold <= STALE_NS:
                return hold
            self._stale[peer] = None
            return self._last_imu_t
        # a dropout: far behind in data time, quiet, and not a peer that reported done
        dropout = self._last_imu_t - h > DROPOUT_NS and peer not in watch.done and self._quiet(peer)
        if (self._last_imu_t - h > STALE_NS and gone) or dropout:
            self._stale[peer] = None  # DEGRADED while it lasts (_solution_flags)
            if peer == "cold-atom-emulator":  # its cycle is re-learnt when it returns
                self._last_windows = []
            else:
                self._alt_last = []
            return self._last_imu_t
        return h

    def horizon(self, watch: PeerWatch, final: bool = False) -> int:
        """The data time (ns) up to which every input that can change the solution is known."""
        h = self._last_imu_t
        if final:
            return h
        if self.use_cold_atom:
            nxt = None
            if len(self._last_windows) == 2:
                (a0, _), (b0, b1) = self._last_windows
                # RUNNING: up to just before the next window's end (its increments need nothing of its
                # measurement); WINDOW modes re-integrate a window, so up to its start
                nxt = b1 + (b0 - a0) - 1 if self.nav.late_windows else b0 + (b0 - a0)
            h = min(h, self._stream_horizon(max(self._ca_seen_t, 0), nxt, "cold-atom-emulator", watch))
        if self.use_altimeter:
            nxt = self._alt_last[-1] + (self._alt_last[-1] - self._alt_last[-2]) - 1 if len(self._alt_last) == 2 else None
            h = min(h, self._stream_horizon(self._alt_last[-1] if self._alt_last else 0, nxt, "altimeter-emulator", watch))
        return h

    # -- outputs ----------------------------------------------------------
    def _bridge(self, t_ns: int) -> None:
        """Fill the gap before the accepted sample at ``t_ns`` with held increments (services/imu_checks.py)."""
        bt, rows = imu_checks.bridge(self._last_imu_t, self._last_row, t_ns, self._imu_period_ns)
        if not len(bt):
            return
        for t, r in zip(bt.tolist(), rows):
            self.nav.add_imu(t, r)
        self.counters.add("imu.bridged", len(bt))
        self._note_gap(self._last_imu_t, t_ns)

    def _note_gap(self, t0_ns: int, t1_ns: int) -> None:
        """Bridged increments fill (t0_ns, t1_ns): IMU_GAP_BRIDGED on the solutions over it, and
        after a long one IMU_OK off and DEGRADED for TROUBLE_HOLD_NS (services/imu_checks.py)."""
        self._bridged_gaps.append((t0_ns, t1_ns))
        if t1_ns - t0_ns > imu_checks.LONG_GAP_NS:
            self._imu_trouble_until = max(self._imu_trouble_until, t1_ns + imu_checks.TROUBLE_HOLD_NS)

    def _solution_flags(self, t_ns: int | None = None) -> int:
        """The flags of a solution at ``t_ns`` (default: the core's time).

        IMU_OK clears (and DEGRADED sets) for a while after a long bridged gap or a stuck or
        saturated sample; IMU_GAP_BRIDGED marks a solution whose interval held bridged rows;
        COLD_ATOM_*_OK needs a window accepted within CA_FRESH_NS (else DEGRADED: a dropout);
        DEGRADED also while the navigator carries on without a peer (``_stale``).  Every one of
        them clears when its cause has passed: DEGRADED says "now", not "once"."""
        t = self.nav.t_ns if t_ns is None else t_ns
        f = int(self.flags) | NavFlags.IMU_OK
        if t < self._imu_trouble_until:
            f = (f & ~NavFlags.IMU_OK) | NavFlags.DEGRADED
        gaps = self._bridged_gaps
        while gaps and gaps[0][1] <= t - self.nav.out_period_ns:
            gaps.pop(0)
        if gaps and gaps[0][0] < t:
            f |= NavFlags.IMU_GAP_BRIDGED
        c = self.nav.counters
        if self.use_cold_atom:
            t1s = self._ca_t1s
            while len(t1s) > 1 and t1s[1] <= t:
                t1s.pop(0)
            fresh = bool(t1s) and t1s[0] <= t and t - t1s[0] < CA_FRESH_NS
            if c["windows_applied_gyro"]:
                f |= NavFlags.GYRO_CAL_ACTIVE | (NavFlags.COLD_ATOM_GYRO_OK if fresh else 0)
            if c["windows_applied_accel"]:
                f |= NavFlags.ACCEL_CAL_ACTIVE | (NavFlags.COLD_ATOM_ACCEL_OK if fresh else 0)
            if c["windows_applied_gyro"] and t1s and t1s[0] <= t and not fresh:
                f |= NavFlags.DEGRADED
            if np.sqrt(np.mean(self.nav.cal[6:9])) > 0.5 * self._gyro_bias_sigma:
                f |= NavFlags.CALIBRATING
        if self._stale:  # carrying on without a peer that went away or is in a dropout
            f |= NavFlags.DEGRADED
        if self.use_altimeter and c["altitude_fixes"] and "altimeter-emulator" not in self._stale:
            f |= NavFlags.ALTIMETER_OK
        return f

    def _emit(self, sol: Solutions) -> None:
        if not len(sol.t_ns):
            return
        self.solutions.append(sol)
        for i in range(len(sol.t_ns)):
            t = int(sol.t_ns[i])
            if self.use_cold_atom:
                self.errors.set_bias_variances(float(np.mean(self.nav.cal[9:12])), float(np.mean(self.nav.cal[6:9])))
            acc = self.errors.advance(t * 1e-9)
            flags = self._solution_flags(t)
            r = sol.rows[i]
            ns = zm.NavSolution(t, float(r[0]), float(r[1]), float(r[2]), tuple(map(float, r[3:6])),
                                tuple(map(float, r[6:10])), acc, 1.0, tuple(map(float, r[10:13])),
                                tuple(map(float, r[13:16])), flags)
            self.session.put(self.keys.nav_solution, zm.encode(ns))
            if self.mav is not None:
                for m in mm.solution_messages(ns, home_alt_m=self.initial.h):
                    self.mav.mav.send(m)
            if self.trace is not None:
                self.trace.solution_sent(t)
            if t >= self._next_status_ns:
                self._next_status_ns = (t // 1_000_000_000 + 1) * 1_000_000_000
                self._status(t, flags)

    def _status(self, t: int, flags: int) -> None:
        counters = self.counters.snapshot()
        st = zm.NavStatus(t, {k: v for k, v in counters.items() if v >= 0}, flags, self._status_text)
        self.session.put(self.keys.nav_status, zm.encode(st))
        if self.mav is not None:
            self.mav.mav.send(mm.heartbeat(flags))
            present = ["imu", "altimeter"] + (["cold_atom_gyro", "cold_atom_accel"] if self.use_cold_atom else [])
            self.mav.mav.send(mm.sys_status(st, self._status_prev, present))
        self._status_prev = st

    # -- the loop ---------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        subs = [self.session.declare_subscriber(self.keys.cold_atom_gyro, self._on_zenoh("cold_atom_gyro", zm.ColdAtomMeasurement)),
                self.session.declare_subscriber(self.keys.cold_atom_accel, self._on_zenoh("cold_atom_accel", zm.ColdAtomMeasurement)),
                self.session.declare_subscriber(self.keys.altimeter, self._on_zenoh("altimeter", zm.AltimeterSample))]
        watch = PeerWatch(self.session, self.options.vehicle)
        token = self.session.liveliness().declare_token(self.keys.health(self.name))
        reader_stop = threading.Event()
        reader = threading.Thread(target=self._can_reader, args=(reader_stop,), name="can-reader", daemon=True)
        reader.start()
        try:
            if self.resumed_epoch is not None:  # the emulators run on: keep their epoch, do not wait for them
                start_doc = dict(self.resumed_epoch)
            else:
                while not stop.is_set() and not watch.all_alive(self.expect):
                    stop.wait(0.02)
                epoch = time.time_ns() + 300_000_000
                start_doc = {"epoch_wall_ns": epoch, "speed": self.options.speed}
            publish_json(self.session, KEY_START.format(vehicle=self.options.vehicle), start_doc)
            last_start = time.monotonic()
            self.save_checkpoint(start_doc)
            last_ckpt = t_resume = time.monotonic()
            while not stop.is_set():
                if not reader.is_alive():
                    break
                try:
                    item = self.queue.get(timeout=0.02)
                    self._handle(*item)
                    for _ in range(4096):  # bounded: the horizon (and a dropout's detection) keeps up at any speed
                        self._handle(*self.queue.get_nowait())
                except queue.Empty:
                    pass
                self._emit(self.nav.advance(self.horizon(watch)))
                if time.monotonic() - last_start > 0.5:
                    publish_json(self.session, KEY_START.format(vehicle=self.options.vehicle), start_doc)
                    last_start = time.monotonic()
                if time.monotonic() - last_ckpt >= self.checkpoint_period_s:
                    self.save_checkpoint(start_doc)
                    last_ckpt = time.monotonic()
                if self.restarts and time.monotonic() - t_resume > RESUME_GRACE_S:
                    watch.assume_seen(self.expect)  # a peer that finished while we were down has no token now
                if watch.finished(self.expect) and self.queue.empty() and time.monotonic() - self._last_can_rx > 0.3:
                    break
            while not self.queue.empty():
                self._handle(*self.queue.get_nowait())
            for sample in self._reorder.flush():  # end of stream: nothing later can fill a gap
                self._accept_imu(sample)
            done = watch.finished(self.expect)
            if not done:  # stopped mid-run: resumable from before the final advance, as the stream left it
                self.save_checkpoint(start_doc)
            self._emit(self.nav.advance(self.horizon(watch, final=True)))
            if self.solutions:
                t_last = int(self.solutions[-1].t_ns[-1])
                self._status(t_last, self._solution_flags())
            if done:
                self.save_checkpoint(start_doc, finished=True)
        finally:
            reader_stop.set()
            reader.join(1.0)
            token.undeclare()
            watch.close()
            for s in subs:
                s.undeclare()
            if self.trace is not None:
                self.trace.save()

    def received_imu(self) -> tuple[np.ndarray, np.ndarray]:
        """Every accepted IMU sample: end times (int64 ns) and increments (n, 6)."""
        return np.frombuffer(self.imu_log_t, dtype=np.int64).copy(), np.frombuffer(self.imu_log).reshape(-1, 6).copy()

    def all_solutions(self) -> Solutions:
        return Solutions.concat(self.solutions)
