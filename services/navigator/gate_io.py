"""What goes into and out of the input gate (:mod:`services.navigator.input_gate`), bus-free: the CAN frames
decoded with every failure counted by reason (:class:`CanImuDecoder`, which also checks the
authenticated profile's MAC when given the key: :class:`AuthenticatedSample`), the counters by
stream and reason (:class:`Counters`), and the sink that keeps what the gate accepts for a batch
run of the core (:class:`Collector`, replay)."""
from __future__ import annotations

import hashlib
import logging
import threading
from array import array
from dataclasses import dataclass

import numpy as np

from protocols import imu_can, imu_can_auth as auth, zenoh_messages as zm
from protocols.errors import ProtocolError
from protocols.imu_can_classic import ClassicReassembler

log = logging.getLogger("qhil.input_gate")


class Counters:
    """Counters by stream and reason (``imu.received``, ``imu.rejected.crc``, ...), thread-safe.

    Every stream of :data:`protocols.zenoh_messages.STREAMS` starts with ``received``, ``rejected``
    and ``lost`` at 0.  The first rejection of each (stream, reason) is logged; later ones are counted only.
    """

    def __init__(self) -> None:
        self.c: dict[str, int] = {zm.counter_key(s, w): 0 for s in zm.STREAMS for w in ("received", "rejected", "lost")}
        self._logged: set = set()
        self._lock = threading.Lock()

    def add(self, key: str, n: int = 1) -> None:
        with self._lock:
            self.c[key] = self.c.get(key, 0) + n

    def set(self, key: str, n: int) -> None:
        with self._lock:
            self.c[key] = n

    def add_first(self, key: str, n: int = 1) -> bool:
        """Add like :meth:`add`; True when the counter was 0 before (the first event: log it)."""
        with self._lock:
            before = self.c.get(key, 0)
            self.c[key] = before + n
        return before == 0

    def reject(self, stream: str, reason: str, detail: str) -> None:
        with self._lock:
            self.c[zm.counter_key(stream, "rejected")] += 1
            key = f"{stream}.rejected.{reason}"
            self.c[key] = self.c.get(key, 0) + 1
            first = (stream, reason) not in self._logged
            self._logged.add((stream, reason))
        if first:
            log.warning("%s: rejected input (%s): %s; further ones are counted only", stream, reason, detail)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.c)

    def stream_counters(self) -> dict[str, int]:
        """The counters of the input streams alone (what replay can rebuild), without zeros."""
        streams = tuple(f"{s}." for s in zm.STREAMS)
        return {k: v for k, v in self.snapshot().items() if v and k.startswith(streams)}


class Collector:
    """A sink that keeps what the gate accepts, for a batch run of the core (replay).

    It stands for a navigator that has integrated nothing yet: its time is ``t0_ns`` and it
    can apply every window.  ``imu_t`` (int64 ns) / ``imu`` (n, 6: rad, m/s) hold the accepted and
    bridged rows in the order the core gets them; ``windows`` the window rows keyed (t0, t1) as
    :func:`hil.navigator.set_window_row` builds them; ``alt`` the fixes (ns, m).
    """

    def __init__(self, t0_ns: int = 0) -> None:
        self.t_ns = int(t0_ns)
        self._t, self._rows = array("q"), array("d")
        self.windows: dict = {}
        self.alt: list[tuple[int, float]] = []

    def add_imu(self, t_ns: int, increments) -> None:
        self._t.append(int(t_ns))
        self._rows.extend(increments)

    def add_imu_batch(self, t_ns: np.ndarray, rows: np.ndarray) -> None:
        """Many rows at once: times (int64 ns, n) and increments (n, 6)."""
        self._t.frombytes(np.ascontiguousarray(t_ns, np.int64).tobytes())
        self._rows.frombytes(np.ascontiguousarray(rows, np.float64).tobytes())

    def add_cold_atom(self, sensor: str, t0_ns: int, t1_ns: int, integral, sigma, valid: bool) -> None:
        from hil.navigator import set_window_row
        set_window_row(self.windows, sensor, t0_ns, t1_ns, integral, sigma, valid)

    def add_altitude(self, t_ns: int, h: float) -> None:
        self.alt.append((int(t_ns), float(h)))

    def accepts_window(self, t0_ns: int, t1_ns: int) -> bool:
        return True

    @property
    def imu_t(self) -> np.ndarray:
        return np.frombuffer(self._t, np.int64).copy()

    @property
    def imu(self) -> np.ndarray:
        return np.frombuffer(self._rows).reshape(-1, 6).copy()


@dataclass(slots=True)
class AuthenticatedSample(imu_can.ImuSample):
    """A decoded sample with the verdict on its authenticator, from a :class:`CanImuDecoder` given
    the key: ``auth`` is :data:`protocols.imu_can_auth.AUTH_OK`, ``AUTH_NONE`` or ``AUTH_BAD``;
    ``digest`` 8 bytes (BLAKE2b) of the frame as received, so the gate can tell two different frames
    that claim one sequence number from a repeat of one frame.  The gate decides what to believe."""

    auth: str = auth.AUTH_NONE
    digest: bytes = b""


def _digest(data: bytes) -> bytes:
    return hashlib.blake2b(data, digest_size=8).digest()


class RejectCounter:
    """The gate side of a :class:`CanImuDecoder` for a reader that only watches the bus (the recorder,
    the live view): a frame that does not decode is counted by reason in ``counts``, never acted on;
    it holds no key, so authenticated samples are decoded and their MACs not checked."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}

    def reject(self, stream: str, reason: str, detail: str) -> None:
        self.counts[reason] = self.counts.get(reason, 0) + 1

    def auth_unverified(self, detail: str) -> None:
        pass


def other_can_key(arbitration_id: int) -> str:
    """The counter of a frame that is not this IMU's: ``other.can.0x110`` for an 11-bit identifier
    (its 16-identifier block, the base identifier of the IMU that would own it,
    protocols/IMU_CAN_ICD.md), ``other.can.extended`` for a 29-bit one."""
    if 0 <= arbitration_id <= 0x7FF:
        return f"{OTHER_CAN_PREFIX}0x{arbitration_id & 0x7F0:03X}"
    return f"{OTHER_CAN_PREFIX}extended"


def count_other_frames(counters: Counters, arbitration_ids: np.ndarray) -> None:
    """Count many frames that are not this IMU's at once, as :func:`other_can_key` names them (replay)."""
    arb = np.asarray(arbitration_ids, np.int64)
    blocks, n = np.unique(arb[(arb >= 0) & (arb <= 0x7FF)] & 0x7F0, return_counts=True)
    for b, k in zip(blocks.tolist(), n.tolist()):
        counters.add(other_can_key(b), k)
    extended = int((arb > 0x7FF).sum())
    if extended:
        counters.add(other_can_key(0x800), extended)


OTHER_CAN_PREFIX = "other.can."
"""Counters of CAN frames that are not this IMU's (:func:`other_can_key`): ignored, not rejected."""
OTHER_ZENOH_PREFIX = "other.zenoh."
"""Counters of another vehicle's cold-atom and altimeter samples seen on Zenoh (``other.zenoh.qhil2``):
ignored, not rejected."""


class CanImuDecoder:
    """IMU samples from received CAN frames (FD frame or the six classic frames), every failure
    counted through ``gate.reject`` by its :class:`protocols.errors.Reason` (``imu.rejected.crc``,
    ``.length``, ``.incomplete``, ...).  Frames of other identifiers (another vehicle's IMU on a shared
    bus, other traffic) are ignored and, when ``gate`` has ``counters``, counted apart from rejections
    by the 16-identifier block they fall in (:func:`other_can_key`: ``other.can.0x110``).  Used by the
    live service's CAN reader and by replay, so both count a bad frame the same way.

    ``auth_key`` (:class:`protocols.imu_can_auth.CanAuthKey`): the authenticated profile
    (IMU_CAN_ICD.md section 6).  Every sample that passed its CRC is then returned as an
    :class:`AuthenticatedSample` carrying the MAC verdict (for the gate to reject or accept; a classic
    sample waits for its authenticator frame at ``base + 6``, or the next frame 0 that says it has
    none).  Without a key, frames that carry an authenticator are decoded as always and reported to
    ``gate.auth_unverified`` (a navigator without the key on an authenticated bus says so)."""

    def __init__(self, gate, base_id: int = imu_can.DEFAULT_BASE_ID, auth_key: auth.CanAuthKey | None = None) -> None:
        ids = imu_can.ImuCanIds.from_base(base_id)
        self.gate, self.fd_id, self.classic_ids = gate, ids.fd, frozenset(ids.classic)
        self.base_id, self.auth_id, self.key = base_id, ids.auth, auth_key
        self.reassembler = ClassicReassembler(base_id)
        self._pending: tuple | None = None  # keyed classic: (sample, its 41 bytes) awaiting its authenticator
        self.own_ids = frozenset((self.fd_id, self.auth_id, *self.classic_ids))
        self._counters = getattr(gate, "counters", None)

    def frame(self, arbitration_id: int, data: bytes, is_error_frame: bool = False):
        """One received frame: the :class:`protocols.imu_can.ImuSample` it completes, else None
        (with a key: an :class:`AuthenticatedSample`, also for a sample whose MAC fails)."""
        if is_error_frame:
            self.gate.reject("imu", "error_frame", "CAN error frame")
            return None
        if arbitration_id == self.fd_id:
            try:
                sample = imu_can.decode_fd(data)
            except ProtocolError as exc:
                self.gate.reject("imu", str(getattr(exc.reason, "value", exc.reason)), str(exc))
                return None
            if self.key is not None:
                return AuthenticatedSample(sample.seq, sample.t_ns, sample.dtheta, sample.dv, sample.status,
                                           auth.verify_fd(self.key, arbitration_id, data), _digest(data))
            if data[auth.FD_PROFILE_AT]:
                self.gate.auth_unverified(f"FD frame seq={sample.seq} has AuthProfile {data[auth.FD_PROFILE_AT]}")
            return sample
        if arbitration_id == self.auth_id:
            return self._auth_frame(bytes(data))
        if arbitration_id not in self.classic_ids:
            if self._counters is not None:
                self._counters.add(other_can_key(arbitration_id))
            return None
        if self.key is not None:
            return self._classic_keyed(arbitration_id, data)
        before = dict(self.reassembler.rejected)
        sample = self.reassembler.feed(arbitration_id, data)
        self._count_reassembly(before)
        return sample

    def _count_reassembly(self, before: dict) -> None:
        r = self.reassembler
        for reason, n in r.rejected.items():
            for _ in range(n - before[reason]):
                self.gate.reject("imu", reason.value, str(r.last_error))

    def _classic_keyed(self, arbitration_id: int, data: bytes):
        """A classic frame 0..5 with the key: a completed sample waits for its authenticator frame;
        a new frame 0 first releases a waiting sample as unauthenticated."""
        out = None
        if arbitration_id == self.base_id and self._pending is not None:
            out = self._release(None)
        r = self.reassembler
        before = dict(r.rejected)
        counts = r.feed_counts(arbitration_id, data)
        self._count_reassembly(before)
        if counts is not None:
            self._pending = (counts, r.sample_bytes())
        return out

    def _release(self, mac: bytes | None) -> AuthenticatedSample:
        counts, raw = self._pending
        self._pending = None
        verdict = auth.verify_classic(self.key, self.base_id, raw, mac)
        s = counts.to_sample()
        return AuthenticatedSample(s.seq, s.t_ns, s.dtheta, s.dv, s.status, verdict,
                                   _digest(raw + (mac if mac is not None else b"")))

    def _auth_frame(self, data: bytes):
        """The classic authenticator frame (``base + 6``)."""
        if self.key is None:
            self.gate.auth_unverified(f"classic authenticator frame at 0x{self.auth_id:03X}")
            return None
        if self._pending is None:  # its sample failed (already counted) or never came: nothing to authenticate
            self.reassembler.dropped_frames += 1
            return None
        return self._release(data)

    def flush(self):
        """End of stream: a classic sample still waiting for its authenticator (keyed), else None."""
        return self._release(None) if self._pending is not None else None
