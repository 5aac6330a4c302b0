"""What goes into and out of the input gate (:mod:`services.input_gate`), bus-free: the CAN frames
decoded with every failure counted by reason (:class:`CanImuDecoder`), the counters by stream and
reason (:class:`Counters`), and the sink that keeps what the gate accepts for a batch run of the core
(:class:`Collector`, replay)."""
from __future__ import annotations

import logging
import threading
from array import array

import numpy as np

from protocols import imu_can, zenoh_messages as zm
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


class CanImuDecoder:
    """IMU samples from received CAN frames (FD frame or the six classic frames), every failure
    counted through ``gate.reject`` by its :class:`protocols.errors.Reason` (``imu.rejected.crc``,
    ``.length``, ``.incomplete``, ...); frames of other identifiers are ignored.  Used by the live
    service's CAN reader and by replay, so both count a bad frame the same way."""

    def __init__(self, gate, base_id: int = imu_can.DEFAULT_BASE_ID) -> None:
        ids = imu_can.ImuCanIds.from_base(base_id)
        self.gate, self.fd_id, self.classic_ids = gate, ids.fd, frozenset(ids.classic)
        self.reassembler = ClassicReassembler(base_id)

    def frame(self, arbitration_id: int, data: bytes, is_error_frame: bool = False):
        """One received frame: the :class:`protocols.imu_can.ImuSample` it completes, else None."""
        if is_error_frame:
            self.gate.reject("imu", "error_frame", "CAN error frame")
            return None
        if arbitration_id == self.fd_id:
            try:
                return imu_can.decode_fd(data)
            except ProtocolError as exc:
                self.gate.reject("imu", str(getattr(exc.reason, "value", exc.reason)), str(exc))
                return None
        if arbitration_id not in self.classic_ids:
            return None
        r = self.reassembler
        before = dict(r.rejected)
        sample = r.feed(arbitration_id, data)
        for reason, n in r.rejected.items():
            for _ in range(n - before[reason]):
                self.gate.reject("imu", reason.value, str(r.last_error))
        return sample
