"""The input gate: the one place that decides what the navigator believes (no bus, no threads).

Decoded messages go in, in receive order: IMU samples (after their CAN frames
decoded, :mod:`protocols.imu_can`), cold-atom windows and altimeter fixes
(:mod:`protocols.zenoh_messages`), and the decoding failures themselves
(:meth:`InputGate.reject`).  Out go, into a *sink* (the navigator core,
:class:`hil.navigator.Navigator`, or :class:`Collector` for replay):

- accepted IMU increments (dtheta rad x3, dv m/s x3, body axes, ending at
  their time tag in ns) and the synthetic rows that bridge gaps between them;
- accepted cold-atom windows (integral rad or m/s over [t0, t1] ns, sigma
  rad/s or m/s^2 of the window mean) and altimeter fixes (ellipsoidal m);
- counters by stream and reason (``imu.rejected.crc``, ``imu.lost``, ...).

Beside it, :mod:`services.navigator.imu_reorder` holds the reorder buffer and :mod:`services.navigator.gate_io` the
CAN decoding with counted failures, the counters and the batch sink.

The live navigator service (:mod:`services.navigator.service`), replay
(:mod:`services.recording.replayer`) and the checkpoint (:mod:`services.navigator.checkpoint`,
through :meth:`InputGate.state` / :meth:`InputGate.restore`) use this class
and nothing else, so a recording replayed gives the accepted data and
counters the live navigator had.

IMU rules, in this order (the first that fails names the reason):

1. Reordering: a sample is held in :class:`ReorderBuffer` until it is the next
   in sequence (or :data:`REORDER_NS` of newer data has arrived), so a frame
   overtaken on the bus is put back, not rejected.
2. ``invalid``: GYRO_VALID or ACCEL_VALID clear in the status word.
3. :func:`imu_rejection`: ``saturated``, ``range``, ``duplicate``, ``order``, ``stuck``; then ``time_tag`` (below).
4. Gaps: sequence numbers skipped among accepted samples count as ``imu.lost``;
   the missing periods are bridged (:func:`bridge`), counted ``imu.bridged`` and
   remembered for the IMU_GAP_BRIDGED flag; a gap over :data:`LONG_GAP_NS`, a
   saturated, out-of-range or stuck sample marks the IMU unhealthy for :data:`TROUBLE_HOLD_NS`.
   ``time_tag``: a time tag that disagrees with the sample's sequence number
   (:func:`consistent`) or lies more than :data:`MAX_GAP_NS` ahead: a frame that
   passed its CRC but cannot be believed.  It neither locks the stream out nor
   is bridged to; after :data:`RESYNC_SAMPLES` such samples that agree with one
   another the gate re-synchronises to them (``imu.resynchronised``).
5. Re-synchronisation after a restart (:meth:`InputGate.restart`): the first
   accepted sample bridges the gap since the checkpoint's last one; windows that
   overlap that gap are rejected ``resync`` (their increments were never seen).

Cold-atom rules (stream ``cold_atom_gyro`` / ``cold_atom_accel``), in order:
``resync`` (above); ``stale`` when the sink cannot apply the window any more
(it lies behind the solution: ``sink.accepts_window``) or when it does not end
after the last window of that sensor (a repeat); ``sigma`` when a valid window
reports a sigma more than :data:`SIGMA_TOLERANCE` away from the sensor's
datasheet sigma, which the filter is tuned to.  A gyro and an accel window with
the same (t0, t1) make a complete window: the last two give the stream's cycle
(:attr:`InputGate.last_windows`) for the service's horizon.

Altimeter rules: ``invalid`` for a sample flagged invalid or not finite;
``stale`` for one at or before the sink's time (it can no longer be applied).

Authenticated IMU frames (``authenticated=True``: the navigator has the CAN authentication key,
``protocols/IMU_CAN_ICD.md`` section 6; :class:`services.navigator.gate_io.CanImuDecoder` checks each MAC and
hands the verdict with the sample), before rule 1:

- every frame that passed its CRC is a *claim* on its sequence number; two different frames (by
  their digest) claiming one sequence number within :data:`CLAIM_WINDOW` of the last accepted one
  (behind or ahead of it) are a collision of a genuine and a forged frame: counted
  ``imu.auth.collisions``, logged, and :meth:`InputGate.auth_alarm` is True for
  :data:`AUTH_ALARM_HOLD_NS` of data time (the IMU_AUTH_ALARM flag);
- ``unauthenticated``: no authenticator (FD profile 0, or no classic frame at ``base + 6``);
- ``mac``: an authenticator that does not verify (forged, or another key);
- ``stale``: a verified sample whose freshness (its time tag) is not after the last accepted
  sample's: a replay.  After reordering, the rules' ``duplicate`` and ``order`` are ``stale`` too.

Without the key, frames that carry an authenticator are accepted as ever, unverified, and said so
once (``imu.auth.unverified``, :meth:`InputGate.auth_unverified`).
"""
from __future__ import annotations

import math
from array import array

import numpy as np

from protocols import imu_can, imu_can_auth as auth, zenoh_messages as zm
from services.navigator.gate_io import Counters, log
from services.navigator.imu_reorder import SEQ_MASK, ReorderBuffer, consistent

VALID = int(imu_can.ImuStatus.GYRO_VALID | imu_can.ImuStatus.ACCEL_VALID)
SATURATED = int(imu_can.ImuStatus.GYRO_SATURATED | imu_can.ImuStatus.ACCEL_SATURATED)
LONG_GAP_NS = 50_000_000
"""A bridged gap longer than this (10 samples at 200 Hz) is a degradation, not just a flag."""
TROUBLE_HOLD_NS = 1_000_000_000
"""After a long gap, a saturated, out-of-range or stuck sample the IMU stays reported unhealthy this long (data time)."""
SIGMA_TOLERANCE = 0.5
"""A valid cold-atom window whose reported sigma differs from the datasheet's by more than this fraction is rejected."""
CA_FRESH_NS = 3_000_000_000
"""The cold-atom sensor counts as fresh while its last accepted window ended less than this (ns) before."""
MAX_GAP_NS = 3_600_000_000_000
"""The longest gap (ns, one hour) bridged; a time tag further ahead of the last accepted one is an outlier."""
RESYNC_SAMPLES = 10
"""Consecutive samples consistent with one another (but not with the accepted stream) after which the
gate takes them as the sensor's new sequence: a sensor whose counter or clock restarted."""
CLAIM_WINDOW = 64
"""Authenticated profile: the sequence numbers within this distance of the last accepted one (either side,
modulo the 16-bit counter) are remembered with the digest of the first frame that claimed each, to notice a
second, different frame claiming one (a collision).  The table is bounded by that distance, not by the
order of insertion: claims further from the stream are neither stored nor able to push one out, so a flood
of CRC-valid replays or stale sequence numbers cannot make room for a forged frame's claim to be forgotten
before its genuine frame arrives.  Before the first accepted sample there is no stream to measure from:
the first :data:`CLAIM_WINDOW` claims are kept, in insertion order."""
_CLAIM_PRUNE = 4 * CLAIM_WINDOW
"""The claims table is pruned to the window when it grows past this (amortised: once every ~2 windows)."""
AUTH_ALARM_HOLD_NS = 10_000_000_000
"""After a collision of two different frames for one sequence, the alarm (IMU_AUTH_ALARM) holds this long (ns)."""


def increment_limits(period_ns: int) -> tuple:
    """The largest increments (dtheta rad x3, dv m/s x3) the sensor can measure over one nominal
    period: its range (:data:`protocols.imu_can.GYRO_RANGE_RAD_S`, ``ACCEL_RANGE_MPS2``) times the period."""
    dt = period_ns * 1e-9
    return (imu_can.GYRO_RANGE_RAD_S * dt,) * 3 + (imu_can.ACCEL_RANGE_MPS2 * dt,) * 3


def imu_rejection(seq: int, t_ns: int, status: int, row: tuple, last_seq: int | None, last_t_ns: int,
                  last_row: tuple | None, limits: tuple) -> str | None:
    """The rejection reason of a valid-status sample, or None to accept it.

    - ``saturated``: GYRO_SATURATED or ACCEL_SATURATED set: a clipped increment is wrong by an
      unknown amount, so the sample is rejected and bridged like a lost one.
    - ``range``: an increment beyond ``limits`` (:func:`increment_limits`): more than the sensor
      can measure, so not a measurement (a forged or corrupted frame whose CRC still holds).
    - ``duplicate``: same sequence number and time tag (ns) as the last accepted sample.
    - ``order``: time tag not after the last accepted sample's.
    - ``stuck``: its six increments are bit-identical to the last accepted sample's.  A real
      sensor's increments carry noise of many LSB (2^-33 rad, 2^-29 m/s) on every axis, so a
      healthy stream never repeats all six; a frozen one that still reports valid status does.
    """
    if status & SATURATED:
        return "saturated"
    a, b, c, d, e, f = row
    ga, gb, gc, ad, ae, af = limits
    if not (abs(a) <= ga and abs(b) <= gb and abs(c) <= gc and abs(d) <= ad and abs(e) <= ae and abs(f) <= af):
        return "range"  # (written so that a NaN is out of range too)
    if last_seq is not None and seq == last_seq and t_ns == last_t_ns:
        return "duplicate"
    if t_ns <= last_t_ns:
        return "order"
    if last_row is not None and row == last_row:
        return "stuck"
    return None


def bridge(t_last_ns: int, row_last, t_next_ns: int, period_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Synthetic rows strictly between ``t_last_ns`` and ``t_next_ns``: (times int64 ns, rows (n, 6)).

    ``round(gap / period) - 1`` rows, evenly spaced, each ``row_last`` (dtheta rad, dv m/s) times its
    interval / ``period_ns``: dead reckoning on the last turn rate and specific force.  Empty for a
    gap under 1.5 periods.
    """
    gap = int(t_next_ns) - int(t_last_ns)
    if gap < 1.5 * period_ns:
        return np.zeros(0, np.int64), np.zeros((0, 6))
    n = int(round(gap / period_ns)) - 1
    t = int(t_last_ns) + (np.arange(1, n + 1, dtype=np.int64) * gap) // (n + 1)
    dt = np.diff(np.concatenate([[int(t_last_ns)], t]))
    rows = np.asarray(row_last, float)[None, :] * (dt / period_ns)[:, None]
    return t, rows


class InputGate:
    """The navigator's input rules (see the module docstring); feeds ``sink``, counts in ``counters``.

    Args:
        sink: receives ``add_imu(t_ns, row)``, ``add_cold_atom(sensor, t0_ns, t1_ns, integral, sigma,
            valid)``, ``add_altitude(t_ns, h_m)``; is asked ``accepts_window(t0_ns, t1_ns)`` and ``t_ns``.
        imu_period_ns: the IMU's nominal sample period (ns), for bridging.
        use_cold_atom: whether cold-atom windows are used (calibration on and the sensor expected);
            when not, they are counted received and otherwise ignored.
        ca_sigma: the cold-atom sensors' datasheet sigma: {"gyro": rad/s, "accel": m/s^2}.
        keep_log: keep every accepted IMU sample (time ns, row) and fix, for the service's output.
        authenticated: the navigator has the CAN authentication key: only IMU samples whose MAC
            verifies are believed (the rules in the module docstring).
    """

    def __init__(self, sink, imu_period_ns: int, use_cold_atom: bool, ca_sigma: dict[str, float],
                 keep_log: bool = False, authenticated: bool = False) -> None:
        self.sink = sink
        self.imu_period_ns = int(imu_period_ns)
        self.limits = increment_limits(self.imu_period_ns)
        self.use_cold_atom = bool(use_cold_atom)
        self.ca_sigma = dict(ca_sigma)
        self.counters = Counters()
        self.keep_log = keep_log
        self.imu_log_t, self.imu_log = array("q"), array("d")
        self.alt_log: list[tuple[int, float]] = []
        self.gap_log: list[tuple[int, int, int]] = []
        """Every bridged gap (``keep_log``): last sample before (ns), first after (ns), rows bridged."""
        self.on_resync = None
        """Optional callback ``(t_prev_ns, t_ns, n_bridged)`` on the first sample after a restart."""
        self._reorder = ReorderBuffer(self.imu_period_ns)
        self._candidate: tuple[int, int, int] | None = None  # (seq, t_ns, run length) of a would-be new sequence
        self.last_seq: int | None = None
        self.last_imu_t = 0
        self.last_row: tuple | None = None
        self.trouble_until_ns = -1
        self.bridged_gaps: list[tuple[int, int]] = []
        self.resync_from_ns: int | None = None  # IMU time before a restart's gap; None once re-synchronised
        self.resync_until_ns = -1  # first live IMU time after a restart's bridged gap: older windows are dropped
        self.half_windows: dict[tuple[int, int], set] = {}
        self.last_windows: list[tuple[int, int]] = []
        """The last two complete (gyro and accel) windows (t0, t1) ns: the stream's cycle."""
        self.ca_seen_t = -1
        self.ca_t1s: list[int] = []  # ends (ns) of the accepted cold-atom windows, increasing
        self.ca_last_t1: dict[str, int] = {}
        self.alt_last: list[int] = []
        """The last two accepted altimeter times (ns): the stream's cycle."""
        self.authenticated = bool(authenticated)
        self._claims: dict[int, bytes] = {}  # seq -> digest of the first frame claiming it (the last CLAIM_WINDOW)
        self.auth_alarm_ns: tuple[int, int] = (-1, -1)
        """[from, until) ns of data time in which the collision alarm is raised."""

    # -- IMU ----------------------------------------------------------------
    def reject(self, stream: str, reason: str, detail: str) -> None:
        """Count a message that failed before the gate's rules (decoding: CRC, length, ...)."""
        self.counters.reject(stream, reason, detail)

    def sample(self, s) -> None:
        """One sample from :class:`services.navigator.gate_io.CanImuDecoder` (an ``ImuSample``, or an
        ``AuthenticatedSample`` with its MAC verdict and digest): :meth:`imu`."""
        self.imu(s.seq, s.t_ns, s.status, (*s.dtheta, *s.dv), getattr(s, "auth", None), getattr(s, "digest", None))

    def imu(self, seq: int, t_ns: int, status: int, row: tuple, auth_verdict: str | None = None,
            digest: bytes | None = None) -> None:
        """One decoded IMU sample: sequence number, time tag (ns), status word, increments
        (dtheta rad x3, dv m/s x3, a tuple of floats), in receive order.  With ``authenticated``:
        ``auth_verdict`` (:data:`protocols.imu_can_auth.AUTH_OK`, ``AUTH_NONE``, ``AUTH_BAD``; None
        is no authenticator) and the frame's ``digest`` (bytes) decide first (module docstring)."""
        if self.authenticated and not self._authentic(seq, t_ns, auth_verdict, digest):
            return
        buf = self._reorder
        before = buf.reordered
        for sample in buf.push(seq, t_ns, (seq, t_ns, status, row)):
            self._accept_imu(*sample)
        if buf.reordered != before:
            self.counters.set("imu.reordered", buf.reordered)

    def imu_batch(self, seq: np.ndarray, t_ns: np.ndarray, status: np.ndarray, rows: np.ndarray) -> None:
        """Many decoded IMU samples in receive order, with the result of calling :meth:`imu` on each
        in turn (replay's fast path; ``tests/test_input_gate.py`` holds the two equal on faulty streams).

        Runs of *clean* samples, which the rules would accept one by one with no other effect, are
        taken whole: each the next in sequence after the last accepted sample, nothing held for
        reordering, status valid and not saturated, 0.5 to under 1.5 periods after its predecessor
        (consistent, no gap to bridge), increments within the sensor's range and not all equal to its
        predecessor's, no restart pending.  Every other sample goes through :meth:`imu`.
        """
        seq = np.asarray(seq, np.int64)
        t_ns = np.asarray(t_ns, np.int64)
        status = np.asarray(status, np.int64)
        rows = np.asarray(rows, float)
        n = len(t_ns)
        if not n:
            return
        if self.authenticated:  # rows carry no authenticator: each is rejected as :meth:`imu` rejects it
            for k, t, st, r in zip(seq.tolist(), t_ns.tolist(), status.tolist(), rows.tolist()):
                self.imu(k, t, st, tuple(r))
            return
        p = self.imu_period_ns
        prev_seq = np.concatenate([[-1], seq[:-1]])
        prev_t = np.concatenate([[0], t_ns[:-1]])
        dt = t_ns - prev_t
        clean = (((status & VALID) == VALID) & ((status & SATURATED) == 0) & (seq == ((prev_seq + 1) & SEQ_MASK))
                 & (dt >= p - p // 2) & (dt < 1.5 * p))
        clean &= (np.abs(rows) <= np.asarray(self.limits)).all(axis=1)
        clean[1:] &= ~(rows[1:] == rows[:-1]).all(axis=1)
        bad = np.flatnonzero(~clean)  # clean[0] is recomputed against the gate's state below
        i, b = 0, 0
        while i < n:
            while b < len(bad) and bad[b] <= i:
                b += 1
            j = int(bad[b]) if b < len(bad) else n  # samples i+1 .. j-1 are clean with respect to their predecessors
            if self._clean_next(int(seq[i]), int(t_ns[i]), int(status[i]), rows[i]):
                self._take(seq[i:j], t_ns[i:j], rows[i:j])
            else:
                self.imu(int(seq[i]), int(t_ns[i]), int(status[i]), tuple(rows[i].tolist()))
                j = i + 1
            i = j

    def _clean_next(self, seq: int, t_ns: int, status: int, row) -> bool:
        """Whether one sample is clean (see :meth:`imu_batch`) against the gate's present state."""
        buf, p = self._reorder, self.imu_period_ns
        dt = t_ns - self.last_imu_t
        return (self.last_seq is not None and self.resync_from_ns is None and not len(buf)
                and buf._last == (self.last_seq, self.last_imu_t) and buf._newest == self.last_imu_t
                and status & VALID == VALID and not status & SATURATED and seq == (self.last_seq + 1) & SEQ_MASK
                and p - p // 2 <= dt < 1.5 * p and tuple(row.tolist()) != self.last_row
                and bool((np.abs(row) <= np.asarray(self.limits)).all()))

    def _take(self, seq: np.ndarray, t_ns: np.ndarray, rows: np.ndarray) -> None:
        """Accept a run of clean samples at once: the state after them is that after the last one."""
        k = len(t_ns)
        last_seq, last_t = int(seq[-1]), int(t_ns[-1])
        if hasattr(self.sink, "add_imu_batch"):
            self.sink.add_imu_batch(t_ns, rows)
        else:
            for t, r in zip(t_ns.tolist(), rows.tolist()):
                self.sink.add_imu(t, tuple(r))
        if self.keep_log:
            self.imu_log_t.frombytes(np.ascontiguousarray(t_ns, np.int64).tobytes())
            self.imu_log.frombytes(np.ascontiguousarray(rows, np.float64).tobytes())
        self.last_seq, self.last_imu_t, self.last_row = last_seq, last_t, tuple(rows[-1].tolist())
        self._candidate = None
        buf = self._reorder
        buf._last, buf._newest, buf._n = (last_seq, last_t), last_t, buf._n + k
        self.counters.add(zm.counter_key("imu", "received"), k)

    def flush(self) -> None:
        """End of stream: release every sample the reorder buffer holds (nothing later can fill a gap)."""
        for sample in self._reorder.flush():
            self._accept_imu(*sample)

    def _accept_imu(self, seq: int, t_ns: int, status: int, row: tuple) -> None:
        if status & VALID != VALID:
            self.counters.reject("imu", "invalid", f"sample seq={seq} t={t_ns} ns flagged invalid by its status word "
                                                   f"0x{status:04X}")
            return
        why = imu_rejection(seq, t_ns, status, row, self.last_seq, self.last_imu_t, self.last_row, self.limits)
        resync = False
        if why in ("duplicate", "order") and self.authenticated:
            why = "stale"  # a verified frame that is not fresh: a replay
        if why is None and self.last_seq is not None and (
                t_ns - self.last_imu_t > MAX_GAP_NS
                or not consistent(seq, t_ns, self.last_seq, self.last_imu_t, self.imu_period_ns)):
            why, resync = "time_tag", self._new_sequence(seq, t_ns)
        if resync:  # no loss to count across it: the counter is the new sequence's
            why = None
            self.counters.add("imu.resynchronised")
            self._reorder.resync(seq, t_ns)
        if why is not None:
            self.counters.reject("imu", why, f"sample seq={seq} t={t_ns} ns (last {self.last_imu_t})")
            if why in ("saturated", "range", "stuck"):
                self.trouble_until_ns = max(self.trouble_until_ns, t_ns + TROUBLE_HOLD_NS)
            return
        self._candidate = None
        if self.resync_from_ns is not None:
            self._resync(t_ns)
        elif self.last_seq is not None:
            lost = 0 if resync else (seq - self.last_seq - 1) & SEQ_MASK
            if lost:
                self.counters.add(zm.counter_key("imu", "lost"), lost)
            if self.last_row is not None:
                self._bridge(t_ns)
        self.last_seq, self.last_imu_t, self.last_row = seq, t_ns, row
        self.sink.add_imu(t_ns, row)
        if self.keep_log:
            self.imu_log_t.append(t_ns)
            self.imu_log.extend(row)
        self.counters.add(zm.counter_key("imu", "received"))

    # -- the authenticated profile --------------------------------------------
    def _authentic(self, seq: int, t_ns: int, verdict: str | None, digest: bytes | None) -> bool:
        """The authenticated profile's rules (module docstring); True to go on to the IMU rules."""
        if digest is not None:
            self._claim(seq, t_ns, digest)
        if verdict != auth.AUTH_OK:
            if verdict == auth.AUTH_BAD:
                self.counters.reject("imu", "mac", f"sample seq={seq} t={t_ns} ns: its MAC does not verify "
                                                   "(forged, or sent with another key)")
            else:
                self.counters.reject("imu", "unauthenticated", f"sample seq={seq} t={t_ns} ns carries no "
                                                               "authenticator, and --can-auth-key is given")
            return False
        if self.last_seq is not None and t_ns <= self.last_imu_t:
            self.counters.reject("imu", "stale", f"authenticated sample seq={seq} t={t_ns} ns is not after the "
                                                 f"last accepted one (t={self.last_imu_t} ns): a replay")
            return False
        return True

    def _seq_distance(self, seq: int) -> int | None:
        """Signed distance of ``seq`` from the last accepted sequence number, modulo the counter; None before one."""
        if self.last_seq is None:
            return None
        half = (SEQ_MASK + 1) // 2
        return ((seq - self.last_seq + half) & SEQ_MASK) - half

    def _prune_claims(self) -> None:
        """Keep the claims within :data:`CLAIM_WINDOW` of the stream (the first ones before it has started)."""
        if self.last_seq is None:
            self._claims = dict(list(self._claims.items())[:CLAIM_WINDOW])
        else:
            self._claims = {k: d for k, d in self._claims.items() if abs(self._seq_distance(k)) <= CLAIM_WINDOW}

    def _claim(self, seq: int, t_ns: int, digest: bytes) -> None:
        """A frame that passed its CRC claims ``seq``: a second, different one is a collision (the alarm)."""
        distance = self._seq_distance(seq)
        if distance is not None and abs(distance) > CLAIM_WINDOW:
            return  # too far from the stream to be the twin of a frame just taken or still to come
        claims = self._claims
        first = claims.get(seq)
        if first is None:
            if distance is None and len(claims) >= CLAIM_WINDOW:
                return
            claims[seq] = digest
            if len(claims) > _CLAIM_PRUNE:
                self._prune_claims()
            return
        if first == digest:  # the same frame again: a repeat, for the stale rule
            return
        self.counters.add("imu.auth.collisions")
        now = max(self.last_imu_t, 0)
        a0, a1 = self.auth_alarm_ns
        active = a0 <= now < a1
        self.auth_alarm_ns = (a0 if active else now, now + AUTH_ALARM_HOLD_NS)
        if not active:
            log.warning("imu: CAN forgery alarm: two different frames claim IMU sequence %d (one at t=%d ns): "
                        "genuine and forged frames collide (%d collisions so far); only the one whose MAC "
                        "verifies is believed", seq, t_ns, self.counters.snapshot()["imu.auth.collisions"])

    def auth_alarm(self, t_ns: int) -> bool:
        """Whether the collision alarm is raised at data time ``t_ns`` (the IMU_AUTH_ALARM flag)."""
        a0, a1 = self.auth_alarm_ns
        return a0 <= t_ns < a1

    def auth_unverified(self, detail: str, n: int = 1) -> None:
        """Without the key: ``n`` frames carrying an authenticator were accepted unverified (counted; said once)."""
        if self.counters.add_first("imu.auth.unverified", n):
            log.warning("imu: authenticated IMU frames seen (%s) but no --can-auth-key was given: they are accepted "
                        "UNVERIFIED, so a forged frame cannot be told from a genuine one (imu.auth.unverified)",
                        detail)

    def _new_sequence(self, seq: int, t_ns: int) -> bool:
        """A sample that disagrees with the accepted stream: True once RESYNC_SAMPLES in a row agree
        with one another, ahead of the stream by at most MAX_GAP_NS (the sensor restarted its counter
        or its clock); until then each is rejected ``time_tag``."""
        c = self._candidate
        n = c[2] + 1 if c is not None and (seq - c[0]) & SEQ_MASK == 1 and consistent(
            seq, t_ns, c[0], c[1], self.imu_period_ns) else 1
        self._candidate = (seq, t_ns, n)
        return n >= RESYNC_SAMPLES and 0 < t_ns - self.last_imu_t <= MAX_GAP_NS

    def _bridge(self, t_ns: int) -> int:
        """Fill the gap before the accepted sample at ``t_ns`` with held increments; returns their number."""
        if t_ns - self.last_imu_t < 1.5 * self.imu_period_ns:  # no gap (bridge() would return nothing)
            return 0
        bt, rows = bridge(self.last_imu_t, self.last_row, t_ns, self.imu_period_ns)
        if not len(bt):
            return 0
        for t, r in zip(bt.tolist(), rows):
            self.sink.add_imu(t, r)
        self.counters.add("imu.bridged", len(bt))
        self.bridged_gaps.append((self.last_imu_t, t_ns))
        if self.keep_log:
            self.gap_log.append((self.last_imu_t, t_ns, len(bt)))
        if t_ns - self.last_imu_t > LONG_GAP_NS:
            self.trouble_until_ns = max(self.trouble_until_ns, t_ns + TROUBLE_HOLD_NS)
        return len(bt)

    # -- restart ------------------------------------------------------------
    def restart(self) -> None:
        """The navigator resumed from a checkpoint: the next accepted IMU sample re-synchronises."""
        self.resync_from_ns = self.last_imu_t

    def _resync(self, t_ns: int) -> None:
        t_prev, self.resync_from_ns = self.resync_from_ns, None
        n = self._bridge(t_ns) if self.last_row is not None else 0
        if n:  # what was published while we were down never comes: re-learn the streams' cycles
            self.resync_until_ns = t_ns
            self.last_windows, self.alt_last = [], []
        if self.on_resync is not None:
            self.on_resync(t_prev, t_ns, n)

    # -- cold-atom and altimeter --------------------------------------------
    def cold_atom(self, msg: zm.ColdAtomMeasurement) -> str:
        """One decoded cold-atom window; returns "ignored", "accepted", "complete" (its pair is in),
        "behind" (rejected stale: behind the solution) or the rejection reason."""
        stream = f"cold_atom_{msg.sensor}"
        self.counters.add(zm.counter_key(stream, "received"))
        if not self.use_cold_atom:
            return "ignored"
        if self.resync_from_ns is not None or msg.t0_ns < self.resync_until_ns:
            self.counters.reject(stream, "resync", f"window starting {msg.t0_ns} ns overlaps the restart's IMU gap")
            return "resync"
        if not self.sink.accepts_window(msg.t0_ns, msg.t1_ns):
            self.counters.reject(stream, "stale", f"window [{msg.t0_ns}, {msg.t1_ns}] ns is behind the solution")
            return "behind"
        if msg.t1_ns <= self.ca_last_t1.get(msg.sensor, -1):  # a repeat of an old window: data-time rule
            self.counters.reject(stream, "stale", f"window ending {msg.t1_ns} ns is not after the last one")
            return "stale"
        ref = self.ca_sigma[msg.sensor]
        if msg.valid and not all(abs(x - ref) <= SIGMA_TOLERANCE * ref + 1e-15 for x in msg.sigma):
            self.counters.reject(stream, "sigma", f"reported sigma {msg.sigma} is not the sensor's {ref}")
            return "sigma"
        self.sink.add_cold_atom(msg.sensor, msg.t0_ns, msg.t1_ns, msg.integral, msg.sigma, msg.valid)
        if not self.ca_t1s or msg.t1_ns > self.ca_t1s[-1]:
            self.ca_t1s.append(msg.t1_ns)
        self.ca_last_t1[msg.sensor] = msg.t1_ns
        w = (msg.t0_ns, msg.t1_ns)
        got = self.half_windows.setdefault(w, set())
        got.add(msg.sensor)
        if got != {"gyro", "accel"}:
            return "accepted"
        del self.half_windows[w]
        self.last_windows = (self.last_windows + [w])[-2:]
        self.ca_seen_t = max(self.ca_seen_t, msg.t1_ns)
        return "complete"

    def altimeter(self, msg: zm.AltimeterSample) -> str:
        """One decoded altimeter sample; returns "accepted", "behind" (rejected stale) or "invalid"."""
        self.counters.add(zm.counter_key("altimeter", "received"))
        if not msg.valid or not math.isfinite(msg.altitude_m):
            self.counters.reject("altimeter", "invalid", f"sample at {msg.t_ns} ns flagged invalid or not finite")
            return "invalid"
        if msg.t_ns <= self.sink.t_ns:
            self.counters.reject("altimeter", "stale", f"fix at {msg.t_ns} ns is not after the solution")
            return "behind"
        self.sink.add_altitude(msg.t_ns, msg.altitude_m)
        if self.keep_log:
            self.alt_log.append((msg.t_ns, msg.altitude_m))
        self.alt_last = (self.alt_last + [msg.t_ns])[-2:]
        return "accepted"

    # -- health, for the solution's flags -----------------------------------
    def imu_trouble(self, t_ns: int) -> bool:
        """Whether the IMU counts as unhealthy at ``t_ns`` (after a long gap, a stuck or saturated sample)."""
        return t_ns < self.trouble_until_ns

    def gap_bridged(self, t_ns: int, out_period_ns: int) -> bool:
        """Whether the solution interval (t_ns - out_period_ns, t_ns] overlaps a bridged gap's span (its
        last sample before, its first after]: the interval held bridged rows or the sample that closed
        the gap.  Forgets gaps that end before the interval."""
        gaps = self.bridged_gaps
        while gaps and gaps[0][1] <= t_ns - out_period_ns:
            gaps.pop(0)
        return bool(gaps) and gaps[0][0] < t_ns

    def cold_atom_fresh(self, t_ns: int) -> tuple[bool, bool]:
        """(fresh, seen): a window accepted ended within CA_FRESH_NS before ``t_ns``; one ended by ``t_ns``."""
        t1s = self.ca_t1s
        while len(t1s) > 1 and t1s[1] <= t_ns:
            t1s.pop(0)
        seen = bool(t1s) and t1s[0] <= t_ns
        return seen and t_ns - t1s[0] < CA_FRESH_NS, seen

    def forget_cycle(self, stream: str) -> None:
        """A peer went away or into a dropout: its cycle is re-learnt when it returns."""
        if stream == "cold_atom":
            self.last_windows = []
        else:
            self.alt_last = []

    # -- the accepted log ----------------------------------------------------
    def accepted_imu(self) -> tuple[np.ndarray, np.ndarray]:
        """Every accepted IMU sample (``keep_log``): end times (int64 ns) and increments (n, 6: rad, m/s)."""
        return np.frombuffer(self.imu_log_t, np.int64).copy(), np.frombuffer(self.imu_log).reshape(-1, 6).copy()

    # -- state ----------------------------------------------------------------
    def state(self) -> dict:
        """Everything the gate's future decisions depend on, as JSON-able data (for a checkpoint)."""
        return {"reorder": self._reorder.state(), "last_seq": self.last_seq, "last_imu_t": self.last_imu_t,
                "last_row": list(self.last_row) if self.last_row is not None else None,
                "trouble_until_ns": self.trouble_until_ns, "bridged_gaps": [list(g) for g in self.bridged_gaps],
                "resync_from_ns": self.resync_from_ns, "resync_until_ns": self.resync_until_ns,
                "half_windows": [[w[0], w[1], sorted(s)] for w, s in self.half_windows.items()],
                "last_windows": [list(w) for w in self.last_windows], "ca_seen_t": self.ca_seen_t,
                "ca_t1s": list(self.ca_t1s), "ca_last_t1": dict(self.ca_last_t1), "alt_last": list(self.alt_last),
                "candidate": list(self._candidate) if self._candidate else None,
                "auth_claims": [[k, d.hex()] for k, d in self._claims.items()],
                "auth_alarm_ns": list(self.auth_alarm_ns),
                "counters": self.counters.snapshot()}

    def restore(self, doc: dict) -> None:
        """Put back what :meth:`state` returned; raises KeyError/ValueError/TypeError on a bad document."""
        self._reorder.restore(doc["reorder"])
        self.last_seq = None if doc["last_seq"] is None else int(doc["last_seq"])
        self.last_imu_t = int(doc["last_imu_t"])
        self.last_row = None if doc["last_row"] is None else tuple(float(x) for x in doc["last_row"])
        self.trouble_until_ns = int(doc["trouble_until_ns"])
        self.bridged_gaps = [(int(a), int(b)) for a, b in doc["bridged_gaps"]]
        self.resync_from_ns = None if doc["resync_from_ns"] is None else int(doc["resync_from_ns"])
        self.resync_until_ns = int(doc["resync_until_ns"])
        self.half_windows = {(int(a), int(b)): set(s) for a, b, s in doc["half_windows"]}
        self.last_windows = [(int(a), int(b)) for a, b in doc["last_windows"]]
        self.ca_seen_t = int(doc["ca_seen_t"])
        self.ca_t1s = [int(t) for t in doc["ca_t1s"]]
        self.ca_last_t1 = {str(k): int(v) for k, v in doc["ca_last_t1"].items()}
        self.alt_last = [int(t) for t in doc["alt_last"]]
        self._candidate = tuple(int(x) for x in doc["candidate"]) if doc["candidate"] else None
        # the authenticated profile's state (absent from checkpoints written before it: nothing claimed yet)
        self._claims = {int(k): bytes.fromhex(d) for k, d in doc.get("auth_claims", [])}
        a0, a1 = doc.get("auth_alarm_ns", (-1, -1))
        self.auth_alarm_ns = (int(a0), int(a1))
        for k, v in doc["counters"].items():
            self.counters.set(k, int(v))
