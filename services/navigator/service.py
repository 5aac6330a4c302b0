"""The navigator service: CAN + Zenoh in, the strapdown/calibration core, MAVLink + Zenoh out.

A thin loop around :class:`hil.navigator.Navigator`:

- A reader thread drains the CAN socket continuously (a slow reader is what
  loses frames on vcan), decodes each frame with :mod:`protocols.imu_can`
  (FD frame, or classic frames through the reassembler) and queues the sample.
  Zenoh callbacks decode cold-atom and altimeter messages and queue them too.
  What is believed is decided by :class:`services.navigator.input_gate.InputGate` alone
  (reordering, the IMU checks, gap bridging, re-synchronisation after a
  restart, window pairing, the stale and sigma rules, counters by reason);
  this module keeps the threads, the horizon and the outputs.
- The main loop feeds the core in data time and advances it to the *horizon*:
  the latest time up to which no input can still arrive that would change the
  result (the last IMU sample; just before the end of the next cold-atom window,
  from the sensor's observed cycle, in RUNNING calibration, whose estimate changes
  only at a window's end, or the window's start in the WINDOW modes, which
  re-integrate it; the next altimeter epoch).  So the output
  depends on the data alone, not on arrival order or latency, and is the same
  in one process, across processes on vcan0, and in replay.
- Each solution goes out as MAVLink (GLOBAL_POSITION_INT, ATTITUDE_QUATERNION,
  ATTITUDE, ESTIMATOR_STATUS, and GPS_INPUT with ``gps_input``; HEARTBEAT and SYS_STATUS
  once per second of data time; a STATUSTEXT when the IMU_AUTH_ALARM flag rises) and on Zenoh
  (NavSolution, NavStatus; with each NavStatus the bias estimates and their variances on nav/bias).
  ``mavlink_vehicle``: the HEARTBEAT presents a vehicle (the caller opens the link as
  component 1, :data:`protocols.mavlink_mapping.VEHICLE_COMPONENT_ID`).  GPS_INPUT's GPS time
  is ``gps_time_origin_ns`` (UTC ns of scenario time 0) + the solution's scenario time; by
  default the origin is the run's start epoch (the wall clock at scenario time 0), so at
  ``--speed 1`` it is the wall clock, and at other speeds GPS time runs with the data.
"""
from __future__ import annotations

import json
import logging
import math
import queue
import threading
import time
from pathlib import Path

import numpy as np

from hil.error_budget import HorizontalErrorModel, VerticalErrorModel
from hil.imu_model import grade, increment_sigma
from hil.flight import initial_state
from hil.navigator import Navigator, Solutions
from hil.scenario import Scenario
from protocols import imu_can, imu_can_auth, mavlink_mapping as mm, zenoh_messages as zm
from protocols.errors import ProtocolError
from protocols.nav_flags import NavFlags
from hil import kernel as kn
from services.navigator import checkpoint as ckpt
from services.navigator.gate_io import OTHER_CAN_PREFIX, OTHER_ZENOH_PREFIX, CanImuDecoder
from services.navigator.input_gate import InputGate
from services.bus.common import EMULATORS, NAVIGATOR, PeerWatch, RunOptions, input_queue, publish_json, zenoh_encoding
from services.bus.trace import LatencyTrace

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
a navigator lagging its emulators has their data in its own queue.  For a peer that reported done or went,
the seconds count from when that was heard, too: its last data can come after (:class:`PeerWatch`), and
in a lockstep run a peer held back by the navigator's backlog may have sent nothing for longer."""
EPOCH_LEAD_NS = 300_000_000
"""The start epoch (wall-clock ns of scenario time 0) is set this far after every peer is seen, so each has it in time."""
START_REPUBLISH_S = 0.5
"""Wall seconds between re-publications of the start document (for a peer that joins or restarts)."""
CAN_QUIET_S = 0.3
"""Once every emulator is done, the run ends when nothing has come over CAN for this many wall seconds."""
CALIBRATING_FRACTION = 0.5
"""CALIBRATING is set while the gyro bias estimate's sigma is above this fraction of the datasheet bias."""
PACE_CHECK_NS = 2_000_000_000
"""Wall time (ns) after the epoch at which a paced run checks that it holds its speed."""
PACE_SHORTFALL = 0.8
"""A paced run that has taken in less than this fraction of the data due by then says it cannot hold its speed."""
QUEUE_BATCH = 4096
"""Inputs handled between two horizon checks: bounded, so the horizon (and a dropout's detection) keeps up at any speed."""
ALL_VEHICLES_INPUT_KEYS = ("qhil/*/cold_atom/*", "qhil/*/altimeter")
"""What the navigator subscribes to: every vehicle's cold-atom and altimeter samples
(:meth:`NavigatorService._zenoh_router`)."""
ALL_VEHICLES_HEALTH_KEY = "qhil/*/health/*"
"""Every vehicle's services' liveliness tokens (what a navigator waiting in vain asks about)."""
IDENTITY_HINT_S = 5.0
"""Wall seconds after which a navigator that has had nothing of its own vehicle, but another vehicle's
frames or samples, says so (:meth:`NavigatorService._identity_hint`)."""
MAX_OTHER_VEHICLES = 64
"""Other vehicles' names counted one by one on Zenoh (``other.zenoh.<vehicle>``); any further: ``other.zenoh.more``."""
RESUME_GRACE_S = 5.0
"""Wall seconds a resumed navigator waits for its peers' tokens before counting an absent one as finished."""


_PEER_OF_STREAM = {"cold_atom_gyro": "cold-atom-emulator", "cold_atom_accel": "cold-atom-emulator",
                   "altimeter": "altimeter-emulator"}


class NavigatorService:
    """The navigator process's logic; ``run(stop)`` returns when the emulators are done or ``stop`` is set."""

    name = NAVIGATOR

    def __init__(self, scenario: Scenario, options: RunOptions, bus, session, mavlink=None,
                 expect=EMULATORS, rate_hz: float = 10.0, base_id: int = imu_can.DEFAULT_BASE_ID,
                 signing_key: bytes | None = None, checkpoint: str | None = None,
                 checkpoint_period_s: float = ckpt.DEFAULT_PERIOD_S, mavlink_vehicle: bool = False,
                 gps_input: bool = False, gps_time_origin_ns: int | None = None,
                 can_auth_key: bytes | None = None):
        self.scenario, self.options, self.bus, self.session, self.mav = scenario, options, bus, session, mavlink
        self.mavlink_vehicle, self.gps_input = bool(mavlink_vehicle), bool(gps_input)
        self.gps_time_origin_ns = gps_time_origin_ns
        self.expect = tuple(expect)
        cfg = scenario.navigator_config(output_rate_hz=rate_hz)
        self.initial = initial_state(scenario.route, options.duration_s or scenario.duration_s)
        self.nav = Navigator(cfg, self.initial)
        self.use_cold_atom = cfg.calibration != "none" and "cold-atom-emulator" in self.expect
        self.use_altimeter = "altimeter-emulator" in self.expect
        g = grade(cfg.imu_grade)
        s_th, s_dv = increment_sigma(g, cfg.noise_convention, 1.0 / cfg.imu_rate_hz)
        rate = np.sqrt(cfg.imu_rate_hz)
        self._gyro_bias_sigma = g.gyro_bias
        # the reported covariance starts from the initial state's stated uncertainty (hil/error_budget.py)
        self.errors = HorizontalErrorModel(self.initial.lat, self.initial.h, s_dv * rate, s_th * rate,
                                           g.accel_bias, g.gyro_bias, position_sigma=cfg.initial_position_sigma_m,
                                           velocity_sigma=cfg.initial_velocity_sigma_mps,
                                           tilt_sigma=cfg.initial_tilt_sigma_rad)
        # the vertical accuracy: the altimeter-held channel's, told each accepted fix with its stated accuracy
        self.vertical = VerticalErrorModel(self.initial.lat, self.initial.h, scenario.altimeter.noise_m,
                                           s_dv * rate, g.accel_bias, self.initial.t_ns * 1e-9,
                                           height_sigma=cfg.initial_position_sigma_m,
                                           velocity_sigma=cfg.initial_velocity_sigma_mps)
        self.gate = InputGate(self.nav, int(round(1e9 / cfg.imu_rate_hz)), self.use_cold_atom,
                              {"gyro": scenario.cold_atom.gyro_noise, "accel": scenario.cold_atom.accel_noise},
                              keep_log=True, authenticated=can_auth_key is not None)
        self.gate.on_resync = self._resynced
        # can_auth_key: the 16-byte key of the authenticated IMU profile (protocols/IMU_CAN_ICD.md section 6)
        self.decoder = CanImuDecoder(self.gate, base_id,
                                     None if can_auth_key is None else imu_can_auth.CanAuthKey(can_auth_key))
        self.counters = self.gate.counters
        self.queue: queue.Queue = input_queue()  # not a SimpleQueue: see input_queue
        self.keys = zm.VehicleKeys(options.vehicle)
        # every put declares its payload's encoding and schema name, as the emulators' publishers do
        self._encodings = {t: zenoh_encoding(t) for t in (zm.NavSolution, zm.NavStatus)}
        if mavlink is not None and signing_key is not None:
            mm.configure_signing(mavlink, signing_key)
        self.solutions: list[Solutions] = []
        self._last_can_rx = time.monotonic()
        self._status_prev: zm.NavStatus | None = None
        self._next_status_ns = 0
        self._bias_t_ns = -1  # data time (ns) of the filter state last published on nav/bias
        self.flags = int(NavFlags.SOLUTION_VALID)
        self._identity_said = False  # _identity_hint said its warning
        self.epoch_wall_ns: int | None = None  # the run's start epoch (wall-clock ns of scenario time 0), once set
        self._auth_alarm_on = False  # IMU_AUTH_ALARM in the last solution emitted (a STATUSTEXT when it rises)
        self.trace = LatencyTrace.from_env()  # None unless QHIL_TRACE_DIR is set (services/bus/trace.py)
        self.ended = False  # run() has returned: it takes no more input, so it holds no lockstep emulator back
        self._init_checkpoint(checkpoint, checkpoint_period_s)

    # -- checkpoint and restart (services/navigator/checkpoint.py) -------------------
    def _init_checkpoint(self, path: str | None, period_s: float) -> None:
        """Resume from ``path`` if it holds a checkpoint of this run; else start fresh and write it there."""
        self.checkpoint_path, self.checkpoint_period_s = path, period_s
        self.resumed_epoch: dict | None = None
        self.restarts = 0
        self.checkpoints_written = 0
        self._started_wall = time.monotonic()
        self._peer_rx_wall: dict[str, float] = {}  # peer -> monotonic time (s) of its last Zenoh input
        self._stale: dict[str, int | None] = {}  # peer -> data time (ns) the horizon holds at while it rejoins
        self._stale_since: dict[str, int] = {}  # peer -> data time (ns) up to which its stream was known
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
        self.counters.set("navigator.restarts", self.restarts)
        self.gate.restart()
        self._status_text = (f"restarted from checkpoint at t={meta['t_ns'] * 1e-9:.3f} s "
                             f"(restart {self.restarts}); re-synchronising")
        log.warning("resumed from checkpoint %s at data time %.3f s (restart %d), epoch %d", path,
                    meta["t_ns"] * 1e-9, self.restarts, self.resumed_epoch["epoch_wall_ns"])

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

    def _resynced(self, t_prev: int, t_ns: int, n_bridged: int) -> None:
        """The gate's first live IMU sample after a restart, at ``t_ns``: say how the gap was bridged."""
        gap = (t_ns - t_prev) * 1e-9
        self._status_text = (f"restarted from checkpoint (restart {self.restarts}); re-synchronised at "
                             f"t={t_ns * 1e-9:.3f} s; IMU gap {gap:.3f} s bridged with {n_bridged} held increments")
        log.warning("re-synchronised at data time %.3f s: IMU gap of %.3f s bridged (%d increments)",
                    t_ns * 1e-9, gap, n_bridged)

    # -- inputs -----------------------------------------------------------
    def _can_reader(self, stop: threading.Event):
        decode, own = self.decoder.frame, self.decoder.own_ids
        while not stop.is_set():
            try:
                msg = self.bus.recv(0.05)
            except Exception as exc:  # a bus going down must not kill the navigator
                # e.g. ENETDOWN when the interface is set down: the socket stays bound and receives
                # again once it is up; the samples missed meanwhile show as lost and are bridged
                self._bus_error(str(exc))
                stop.wait(0.1)
                continue
            if msg is None:
                continue
            if msg.arbitration_id in own or msg.is_error_frame:  # another vehicle's frames do not keep a run alive
                self._last_can_rx = time.monotonic()
            sample = decode(msg.arbitration_id, bytes(msg.data), msg.is_error_frame)
            if sample is None:
                continue
            if self.trace is not None:
                self.trace.imu_received(sample.t_ns)
            self.queue.put(("imu", sample))

    def _on_zenoh(self, stream: str, kind):
        def cb(sample):
            try:
                msg = zm.decode(kind, bytes(sample.payload.to_bytes()))
            except ProtocolError as exc:
                self.gate.reject(stream, str(getattr(exc.reason, "value", exc.reason)), str(exc))
                return
            self._peer_rx_wall[_PEER_OF_STREAM[stream]] = time.monotonic()
            self.queue.put((stream, msg))
        return cb

    def _zenoh_router(self):
        """One callback for every vehicle's cold-atom and altimeter keys: this vehicle's samples go to
        their stream's decoder (:meth:`_on_zenoh`); another vehicle's are ignored and counted apart from
        rejections, ``other.zenoh.<vehicle>`` (at most :data:`MAX_OTHER_VEHICLES` names, then
        ``other.zenoh.more``), so a navigator given the wrong ``--vehicle`` can say what it does see."""
        k = self.keys
        routes = {k.cold_atom_gyro: self._on_zenoh("cold_atom_gyro", zm.ColdAtomMeasurement),
                  k.cold_atom_accel: self._on_zenoh("cold_atom_accel", zm.ColdAtomMeasurement),
                  k.altimeter: self._on_zenoh("altimeter", zm.AltimeterSample)}
        own, seen = f"qhil/{k.vehicle}/", set()

        def cb(sample):
            key = str(sample.key_expr)
            route = routes.get(key)
            if route is not None:
                route(sample)
            elif not key.startswith(own):
                name = key.split("/", 2)[1]
                if name not in seen and len(seen) >= MAX_OTHER_VEHICLES:
                    name = "more"
                seen.add(name)
                self.counters.add(OTHER_ZENOH_PREFIX + name)
        return cb

    def _bus_error(self, detail: str) -> None:
        """The CAN bus itself failed (not a frame): ``can.errors``, logged once."""
        if not self.counters.snapshot().get("can.errors"):
            log.warning("CAN bus error: %s; further ones are counted only (can.errors)", detail)
        self.counters.add("can.errors")

    def _handle(self, kind: str, msg) -> None:
        """One queued input through the gate; the horizon learns from what it accepted."""
        if kind == "imu":
            self.gate.sample(msg)
            return
        outcome = self.gate.cold_atom(msg) if kind != "altimeter" else self.gate.altimeter(msg)
        if kind == "altimeter" and outcome == "accepted":
            self.vertical.fix(msg.t_ns * 1e-9, msg.sigma_m)
        peer = _PEER_OF_STREAM[kind]
        if outcome == "behind":
            self._rejoining(peer)
        elif outcome == "complete" or (kind == "altimeter" and outcome == "accepted"):  # a full input: rejoined
            if peer in self._stale or peer in self._stale_since:
                t = msg.t_ns if kind == "altimeter" else msg.t1_ns
                log.warning("%s back at data time %.3f s: %s again", peer, t * 1e-9,
                            "holding the height" if kind == "altimeter" else "calibrating")
            self._stale.pop(peer, None)
            self._stale_since.pop(peer, None)

    # -- the horizon ------------------------------------------------------
    def _rejoining(self, peer: str) -> None:
        """A stale peer sends again (its input is behind the solution): hold the horizon here for its next one."""
        if peer in self._stale and self._stale[peer] is None:
            self._stale[peer] = self.nav.t_ns

    def _peer_gone(self, known_t: int, peer: str, watch: PeerWatch) -> bool:
        """True when nothing more can come from ``peer``: it reported done and its data up to the done
        message's ``t_end_ns`` has arrived; or it reported done, or went (token removed without a done
        message), and has been quiet (:data:`PEER_QUIET_S`) since: what it sent before was lost in transit.
        Its data may still be on its way after its done message or its token's removal (Zenoh delivers
        each subscriber's samples on a thread of its own, :class:`PeerWatch`), or wait in the queue."""
        doc = watch.done.get(peer)
        if doc is None:
            if not (watch.finished([peer]) or peer not in watch.alive):
                return False
        else:
            end = doc.get("t_end_ns")
            if not isinstance(end, int) or known_t >= end:
                return True
        return self._quiet(peer, watch.ended_at(peer))

    def _quiet(self, peer: str, since: float | None = None) -> bool:
        """Nothing of ``peer`` is queued here and nothing has come from it for PEER_QUIET_S wall seconds,
        counted from its last input (or the start) and, if given, from ``since`` (monotonic s)."""
        last = max(self._peer_rx_wall.get(peer, self._started_wall), since or 0.0)
        return self.queue.empty() and time.monotonic() - last > PEER_QUIET_S

    def _stream_horizon(self, known_t: int, predicted_next: int | None, peer: str, watch: PeerWatch) -> int:
        h = predicted_next if predicted_next is not None else known_t
        last_imu = self.gate.last_imu_t
        gone = self._peer_gone(known_t, peer, watch)
        if peer in self._stale:  # carrying on without it; a hold lasts until its next input, at most STALE_NS
            hold = self._stale[peer]
            if hold is not None and not gone and last_imu - hold <= STALE_NS:
                return hold
            self._stale[peer] = None
            return last_imu
        # a dropout: far behind in data time, quiet, and not a peer that reported done
        dropout = last_imu - h > DROPOUT_NS and peer not in watch.done and self._quiet(peer)
        if (last_imu - h > STALE_NS and gone) or dropout:
            log.warning("carrying on without the %s from data time %.3f s (%s), DEGRADED until it is back",
                        peer, h * 1e-9, "in a dropout" if dropout else "gone")
            self._stale[peer] = None  # DEGRADED while it lasts (_solution_flags), for solutions after h
            self._stale_since[peer] = h
            self.gate.forget_cycle("cold_atom" if peer == "cold-atom-emulator" else "altimeter")
            return last_imu
        return h

    def horizon(self, watch: PeerWatch, final: bool = False) -> int:
        """The data time (ns) up to which every input that can change the solution is known."""
        g = self.gate
        h = g.last_imu_t
        if final:
            return h
        if self.use_cold_atom:
            nxt = None
            if len(g.last_windows) == 2:
                (a0, _), (b0, b1) = g.last_windows
                # RUNNING: up to just before the next window's end (its increments need nothing of its
                # measurement); WINDOW modes re-integrate a window, so up to its start (or through the
                # increment that closes this one, when the next starts inside it: Navigator.window_horizon)
                nxt = b1 + (b0 - a0) - 1 if self.nav.late_windows else self.nav.window_horizon(b0 + (b0 - a0))
            h = min(h, self._stream_horizon(self._known_t("cold-atom-emulator"), nxt, "cold-atom-emulator", watch))
        if self.use_altimeter:
            last = g.alt_last
            nxt = last[-1] + (last[-1] - last[-2]) - 1 if len(last) == 2 else None
            h = min(h, self._stream_horizon(self._known_t("altimeter-emulator"), nxt, "altimeter-emulator", watch))
        return h

    def _known_t(self, peer: str) -> int:
        """The data time (ns) up to which ``peer``'s stream is known: the last complete cold-atom window's
        end, or the last altimeter fix (0 before the first, and after its cycle was forgotten)."""
        if peer == "cold-atom-emulator":
            return max(self.gate.ca_seen_t, 0)
        return self.gate.alt_last[-1] if self.gate.alt_last else 0

    def _streams_ended(self, watch: PeerWatch) -> bool:
        """Nothing more can come from any Zenoh peer in use (:meth:`_peer_gone`): the run may end.  A peer's
        done message, or its token's removal, alone does not say so: its last data can come after them."""
        peers = [p for p, used in (("cold-atom-emulator", self.use_cold_atom), ("altimeter-emulator", self.use_altimeter))
                 if used]
        return all(self._peer_gone(self._known_t(p), p, watch) for p in peers)

    # -- outputs ----------------------------------------------------------
    def _solution_flags(self, t_ns: int | None = None) -> int:
        """The flags of a solution at ``t_ns`` (default: the core's time).

        IMU_OK clears (and DEGRADED sets) for a while after a long bridged gap or a stuck or
        saturated sample; IMU_GAP_BRIDGED marks a solution whose interval held bridged rows;
        COLD_ATOM_*_OK needs a window accepted within CA_FRESH_NS (else DEGRADED: a dropout);
        DEGRADED also while the navigator carries on without a peer (``_stale``).  Every one of
        them clears when its cause has passed: DEGRADED says "now", not "once"."""
        t = self.nav.t_ns if t_ns is None else t_ns
        g = self.gate
        f = int(self.flags) | NavFlags.IMU_OK
        if g.imu_trouble(t):
            f = (f & ~NavFlags.IMU_OK) | NavFlags.DEGRADED
        if g.gap_bridged(t, self.nav.out_period_ns):
            f |= NavFlags.IMU_GAP_BRIDGED
        if g.auth_alarm(t):
            f |= NavFlags.IMU_AUTH_ALARM
        c = self.nav.counters
        if self.use_cold_atom:
            fresh, seen = g.cold_atom_fresh(t)
            if c["windows_applied_gyro"]:
                f |= NavFlags.GYRO_CAL_ACTIVE | (NavFlags.COLD_ATOM_GYRO_OK if fresh else 0)
            if c["windows_applied_accel"]:
                f |= NavFlags.ACCEL_CAL_ACTIVE | (NavFlags.COLD_ATOM_ACCEL_OK if fresh else 0)
            if c["windows_applied_gyro"] and seen and not fresh:
                f |= NavFlags.DEGRADED
            if np.sqrt(np.mean(self.nav.bias_variance[:3])) > CALIBRATING_FRACTION * self._gyro_bias_sigma:
                f |= NavFlags.CALIBRATING
        # carrying on without a peer that went away or is in a dropout: the solutions after the data time up
        # to which its stream was known (not those before it that a lagging navigator emits only now)
        without = {p for p, since in self._stale_since.items() if t > since}
        if without:
            f |= NavFlags.DEGRADED
        if self.use_altimeter and c["altitude_fixes"] and "altimeter-emulator" not in without:
            f |= NavFlags.ALTIMETER_OK
        return f

    def _advance(self, h: int) -> None:
        """The core up to the horizon ``h`` (ns), and out with the solutions, in pieces that end just before
        each queued window's end: the reported accuracy of a solution comes from the calibration filter's
        covariance as it stands once the piece is integrated, and within a piece it is the one in force at
        every solution's time (it changes only at a window's end).  So the accuracy, like the solution, depends
        on the data alone, not on how far the navigator lagged its inputs; the solutions are the same whatever
        the pieces (a batch run gives them to the last bit)."""
        for t1 in self.nav.pending_window_ends():
            if t1 - 1 >= h:
                break
            if t1 - 1 > self.nav.t_ns:
                self._emit(self.nav.advance(t1 - 1))
        self._emit(self.nav.advance(h))

    def _emit(self, sol: Solutions) -> None:
        if not len(sol.t_ns):
            return
        self.solutions.append(sol)
        for i in range(len(sol.t_ns)):
            t = int(sol.t_ns[i])
            if self.use_cold_atom:  # the calibration filter's covariance feeds the reported accuracy
                accel_var, gyro_var = self.nav.residual_error_variances(self.scenario.cold_atom.duty_cycle)
                self.errors.set_bias_variances(accel_var, gyro_var)
                self.vertical.set_bias_variance(accel_var)
            acc = self.errors.advance(t * 1e-9)
            vert_acc, vd_sigma = self.vertical.at(t * 1e-9)
            flags = self._solution_flags(t)
            alarm = bool(flags & NavFlags.IMU_AUTH_ALARM)
            if alarm and not self._auth_alarm_on and self.mav is not None:  # raised: say it once, at CRITICAL
                self.mav.mav.send(mm.auth_alarm_statustext())
            self._auth_alarm_on = alarm
            r = sol.rows[i]
            ns = zm.NavSolution(t, float(r[kn.O_LAT]), float(r[kn.O_LON]), float(r[kn.O_H]),
                                tuple(map(float, r[kn.O_VEL:kn.O_VEL + 3])),
                                tuple(map(float, r[kn.O_QUAT:kn.O_QUAT + 4])), acc, vert_acc,
                                tuple(map(float, r[kn.O_BIAS:kn.O_BIAS + 3])), tuple(map(float, r[kn.O_BIAS + 3:kn.O_BIAS + 6])),
                                flags)
            self.session.put(self.keys.nav_solution, zm.encode(ns), encoding=self._encodings[zm.NavSolution])
            if self.mav is not None:
                for m in mm.solution_messages(ns, home_alt_m=self.initial.h):
                    self.mav.mav.send(m)
                if self.gps_input:
                    self.mav.mav.send(mm.gps_input(ns, (self.gps_time_origin_ns or 0) + t, self._speed_sigma(flags, vd_sigma)))
            if self.trace is not None:
                self.trace.solution_sent(t)
            if t >= self._next_status_ns:
                self._next_status_ns = (t // 1_000_000_000 + 1) * 1_000_000_000
                self._status(t, flags)

    def _speed_sigma(self, flags: int, vd_sigma: float) -> float:
        """GPS_INPUT's speed accuracy (m/s): the horizontal velocity 1-sigma of the error model, with the
        vertical model's ``vd_sigma`` (m/s) when the vertical velocity is sent (ALTIMETER_OK)."""
        h = self.errors.horizontal_speed_sigma()
        return math.hypot(h, vd_sigma) if flags & NavFlags.ALTIMETER_OK else h

    def _publish_bias(self) -> None:
        """The calibration filter's state on ``qhil/<v>/nav/bias`` (JSON, :func:`services.navigator.derived.nav_bias_doc`):
        bias estimates and their variances at the core's data time (NavSolution carries the estimates
        alone), with the cold-atom misalignment and its variances when the calibration estimates it.
        Once per state: a batch that emits several seconds of solutions holds one filter state, its end's."""
        import zenoh
        from services.navigator.derived import NAV_BIAS_ENCODING, key_nav_bias, nav_bias_doc
        nav = self.nav
        if nav.t_ns <= self._bias_t_ns:
            return
        self._bias_t_ns = nav.t_ns
        mis = var = None
        if getattr(nav.config, "uses_estimator", False):
            mis, var = getattr(nav, "misalignment_estimate", None), getattr(nav, "misalignment_variance", None)
        doc = nav_bias_doc(nav.t_ns, nav.bias_estimate, nav.bias_variance, mis, var)
        self.session.put(key_nav_bias(self.options.vehicle), json.dumps(doc).encode(),
                         encoding=zenoh.Encoding(NAV_BIAS_ENCODING[0]).with_schema(NAV_BIAS_ENCODING[1]))

    def _status(self, t: int, flags: int) -> None:
        counters = self.counters.snapshot()
        st = zm.NavStatus(t, {k: v for k, v in counters.items() if v >= 0}, flags, self._status_text)
        self.session.put(self.keys.nav_status, zm.encode(st), encoding=self._encodings[zm.NavStatus])
        self._publish_bias()
        if self.mav is not None:
            self.mav.mav.send(mm.heartbeat(flags, self.mavlink_vehicle))
            present = ["imu", "altimeter"] + (["cold_atom_gyro", "cold_atom_accel"] if self.use_cold_atom else [])
            self.mav.mav.send(mm.sys_status(st, self._status_prev, present))
        self._status_prev = st

    # -- the loop ---------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        route = self._zenoh_router()
        subs = [self.session.declare_subscriber(key, route) for key in ALL_VEHICLES_INPUT_KEYS]
        watch = PeerWatch(self.session, self.options.vehicle)
        token = self.session.liveliness().declare_token(self.keys.health(self.name))
        reader_stop = threading.Event()
        reader = threading.Thread(target=self._can_reader, args=(reader_stop,), name="can-reader", daemon=True)
        reader.start()
        try:
            if self.resumed_epoch is not None:  # the emulators run on: keep their epoch, do not wait for them
                start_doc = dict(self.resumed_epoch)
            else:
                t_hint = time.monotonic()
                while not stop.is_set() and not watch.all_alive(self.expect):
                    stop.wait(0.02)
                    if not watch.alive & set(self.expect) and time.monotonic() - t_hint > IDENTITY_HINT_S:
                        self._identity_hint(waiting=True)  # none of ours: another vehicle's, perhaps
                        t_hint = time.monotonic()
                issued = time.time_ns()
                start_doc = {"epoch_wall_ns": issued + EPOCH_LEAD_NS, "speed": self.options.speed,
                             "issued_wall_ns": issued}
            publish_json(self.session, zm.key_clock_start(self.options.vehicle), start_doc)
            self.epoch_wall_ns = int(start_doc["epoch_wall_ns"])
            if self.gps_time_origin_ns is None:  # GPS_INPUT's time: the run's epoch (UTC of scenario time 0)
                self.gps_time_origin_ns = int(start_doc["epoch_wall_ns"])
            last_start = time.monotonic()
            self.save_checkpoint(start_doc)
            last_ckpt = t_resume = time.monotonic()
            pace_checked = self.restarts > 0 or not math.isfinite(self.options.speed)
            while not stop.is_set():
                if not reader.is_alive():
                    break
                try:
                    item = self.queue.get(timeout=0.02)
                    self._handle(*item)
                    for _ in range(QUEUE_BATCH):
                        self._handle(*self.queue.get_nowait())
                except queue.Empty:
                    pass
                self._advance(self.horizon(watch))
                if not pace_checked and time.time_ns() - start_doc["epoch_wall_ns"] > PACE_CHECK_NS:
                    pace_checked = True
                    self._check_pace(start_doc)
                if time.monotonic() - last_start > START_REPUBLISH_S:
                    if time.monotonic() - t_resume > IDENTITY_HINT_S:
                        self._identity_hint()
                    publish_json(self.session, zm.key_clock_start(self.options.vehicle), start_doc)
                    last_start = time.monotonic()
                if time.monotonic() - last_ckpt >= self.checkpoint_period_s:
                    self.save_checkpoint(start_doc)
                    last_ckpt = time.monotonic()
                if self.restarts and time.monotonic() - t_resume > RESUME_GRACE_S:
                    watch.assume_seen(self.expect)  # a peer that finished while we were down has no token now
                if watch.finished(self.expect) and self.queue.empty() and \
                        time.monotonic() - self._last_can_rx > CAN_QUIET_S and self._streams_ended(watch):
                    break
            while not self.queue.empty():
                self._handle(*self.queue.get_nowait())
            self.gate.flush()  # end of stream: nothing later can fill a gap
            done = watch.finished(self.expect)
            if not done:  # stopped mid-run: resumable from before the final advance, as the stream left it
                self.save_checkpoint(start_doc)
            self._advance(self.horizon(watch, final=True))
            if self.solutions:
                t_last = int(self.solutions[-1].t_ns[-1])
                self._status(t_last, self._solution_flags())
            if done:
                self.save_checkpoint(start_doc, finished=True)
        finally:
            self.ended = True
            reader_stop.set()
            reader.join(1.0)
            token.undeclare()
            watch.close()
            for s in subs:
                s.undeclare()
            if self.trace is not None:
                self.trace.save()

    def _identity_hint(self, waiting: bool = False) -> None:
        """Say once, as a warning and in the status text, when nothing of this vehicle has come but another
        vehicle's has: a navigator given the wrong ``--base-id`` or ``--vehicle``.  While ``waiting`` for its
        emulators (none alive): the other vehicles whose services are alive on Zenoh (their liveliness tokens);
        running: other IMUs' frames and other vehicles' samples (``other.can.*``, ``other.zenoh.*``)."""
        if self._identity_said:
            return
        c = self.counters.snapshot()
        own = [c.get(zm.counter_key(s, "received")) for s in ("imu", *_PEER_OF_STREAM)]
        if all(own):
            self._identity_said = True  # every stream of its own has come: nothing to say
            return
        hints = []
        if waiting:
            replies = self.session.liveliness().get(ALL_VEHICLES_HEALTH_KEY, timeout=0.5)
            others = {str(r.ok.key_expr).split("/")[1] for r in replies if r.ok is not None} - {self.options.vehicle}
            if others:
                hints.append(f"waiting for the emulators of {self.options.vehicle}, none alive; services of other "
                             f"vehicles are alive ({', '.join(sorted(others))}): is --vehicle right?")
        other = {k[len(OTHER_CAN_PREFIX):]: n for k, n in c.items() if k.startswith(OTHER_CAN_PREFIX) and n}
        if not waiting and other and not (c.get("imu.received") or c.get("imu.rejected")):
            hints.append(f"no IMU frames at base 0x{self.decoder.base_id:03X}, but frames of other IMUs ("
                         + ", ".join(f"{b}: {n}" for b, n in sorted(other.items())) + "): is --base-id right?")
        other = {k[len(OTHER_ZENOH_PREFIX):]: n for k, n in c.items() if k.startswith(OTHER_ZENOH_PREFIX) and n}
        if not waiting and other and not any(own[1:]):
            hints.append(f"no cold-atom or altimeter samples of {self.options.vehicle}, but samples of other vehicles ("
                         + ", ".join(f"{v}: {n}" for v, n in sorted(other.items())) + "): is --vehicle right?")
        if hints:
            self._identity_said = True
            text = "; ".join(hints)
            log.warning("%s", text)
            self._status_text = self._status_text or text

    def _check_pace(self, start_doc: dict) -> None:
        """Early in a paced run: say at once if this machine cannot hold the speed asked for."""
        wall_s = (time.time_ns() - start_doc["epoch_wall_ns"]) * 1e-9
        reached = self.gate.last_imu_t * 1e-9 / wall_s
        if reached < PACE_SHORTFALL * start_doc["speed"]:
            log.warning("cannot hold --speed %g here: %.0fx in the first %.0f s of the run, so the emulators send "
                        "in bursts behind schedule; embedded, --speed max runs as fast as this machine allows",
                        start_doc["speed"], reached, wall_s)

    def backlog(self) -> int:
        """Inputs received and not yet handled (what a lockstep emulator waits on): the queue, plus
        the CAN frames the reader has not taken from the bus when it reports them (python-can virtual).

        0 once :meth:`run` has returned.  In a fleet every navigator's bus gets every IMU's frames and the
        emulators wait on the sum of the backlogs; a navigator that has finished reads its bus no more, so
        the frames of an IMU still sending would pile up there, hold that IMU back for good, and with it the
        navigator waiting for its data (a fleet run hung so when one vehicle finished first)."""
        if self.ended:
            return 0
        pending = getattr(self.bus, "queue", None)
        return self.queue.qsize() + (pending.qsize() if hasattr(pending, "qsize") else 0)

    def received_imu(self) -> tuple[np.ndarray, np.ndarray]:
        """Every accepted IMU sample: end times (int64 ns) and increments (n, 6: rad, m/s)."""
        return self.gate.accepted_imu()

    @property
    def alt_log(self) -> list[tuple[int, float]]:
        """Every accepted altimeter fix: (ns, m)."""
        return self.gate.alt_log

    def all_solutions(self) -> Solutions:
        return Solutions.concat(self.solutions)
