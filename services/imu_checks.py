"""The navigator's IMU plausibility checks and gap bridging (pure functions, no bus).

Checks on a decoded sample that passed its CRC and has GYRO_VALID and ACCEL_VALID set,
in this order (the first that fails names the rejection reason):

- ``saturated``: GYRO_SATURATED or ACCEL_SATURATED set: a clipped increment is wrong by
  an unknown amount, so the sample is rejected and bridged like a lost one.
- ``duplicate``: same sequence number and time tag as the last accepted sample.
- ``order``: time tag not after the last accepted sample's.
- ``stuck``: its six increments are bit-identical to the last accepted sample's.  A
  real sensor's increments carry noise of many LSB (2^-33 rad, 2^-29 m/s) on every
  axis, so a healthy stream never repeats all six; a frozen one that still reports
  valid status does.  The physical sensor has no way to know, so the navigator
  checks (no status bit is defined for it).

Bridging: a gap in the accepted time tags longer than 1.5 nominal periods is filled
with one synthetic row per missing period, each the last accepted increment scaled
to its interval (rates held: dead reckoning on the last turn rate and specific force).
Bridged rows go to the core only, never into the accepted-sample log; they are counted
(``imu.bridged``) and flagged (:attr:`protocols.nav_flags.NavFlags.IMU_GAP_BRIDGED`).
A gap over :data:`LONG_GAP_NS` also marks the IMU unhealthy for :data:`TROUBLE_HOLD_NS`.
"""
from __future__ import annotations

import numpy as np

from protocols import imu_can

SATURATED = int(imu_can.ImuStatus.GYRO_SATURATED | imu_can.ImuStatus.ACCEL_SATURATED)
LONG_GAP_NS = 50_000_000
"""A bridged gap longer than this (10 samples at 200 Hz) is a degradation, not just a flag."""
TROUBLE_HOLD_NS = 1_000_000_000
"""After a long gap, a saturated or a stuck sample the IMU stays reported unhealthy this long (data time)."""


def check(seq: int, t_ns: int, status: int, row: tuple, last_seq: int | None, last_t_ns: int,
          last_row: tuple | None) -> str | None:
    """The rejection reason of a valid-status sample (see the module docstring), or None to accept."""
    if status & SATURATED:
        return "saturated"
    if last_seq is not None and seq == last_seq and t_ns == last_t_ns:
        return "duplicate"
    if t_ns <= last_t_ns:
        return "order"
    if last_row is not None and row == last_row:
        return "stuck"
    return None


def bridge(t_last_ns: int, row_last, t_next_ns: int, period_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Synthetic rows strictly between ``t_last_ns`` and ``t_next_ns``: (times int64 ns, rows (n, 6)).

    ``round(gap / period) - 1`` rows, evenly spaced, each ``row_last`` (dtheta rad, dv m/s)
    times its interval / ``period_ns``.  Empty for a gap under 1.5 periods.
    """
    gap = int(t_next_ns) - int(t_last_ns)
    if gap < 1.5 * period_ns:
        return np.zeros(0, np.int64), np.zeros((0, 6))
    n = int(round(gap / period_ns)) - 1
    t = int(t_last_ns) + (np.arange(1, n + 1, dtype=np.int64) * gap) // (n + 1)
    dt = np.diff(np.concatenate([[int(t_last_ns)], t]))
    rows = np.asarray(row_last, float)[None, :] * (dt / period_ns)[:, None]
    return t, rows


def bridge_all(t_ns: np.ndarray, rows: np.ndarray, period_ns: int) -> tuple[np.ndarray, np.ndarray, int]:
    """An accepted stream (times int64 ns, rows (n, 6)) with every gap bridged as :func:`bridge` does
    one at a time in the navigator service; returns (times, rows, number of bridged rows)."""
    t = np.asarray(t_ns, np.int64)
    if len(t) < 2:
        return t, rows, 0
    gaps = np.flatnonzero(np.diff(t) >= 1.5 * period_ns)
    if not len(gaps):
        return t, rows, 0
    parts_t, parts_r, start, n = [], [], 0, 0
    for g in gaps:
        bt, br = bridge(int(t[g]), rows[g], int(t[g + 1]), period_ns)
        parts_t += [t[start:g + 1], bt]
        parts_r += [rows[start:g + 1], br]
        start, n = g + 1, n + len(bt)
    parts_t.append(t[start:])
    parts_r.append(rows[start:])
    return np.concatenate(parts_t), np.vstack(parts_r), n


REORDER_NS = 20_000_000
"""How far (ns of data time, 4 samples at 200 Hz) a sample may be overtaken and still be put back in order."""


class ReorderBuffer:
    """Puts decoded IMU samples back in time-tag order before the checks above see them.

    A bus may deliver a frame late: on Linux a vcan (or any netif_rx) frame is queued on the
    backlog of the CPU that sent it, so a sender moving between CPUs can be overtaken by its own
    next frame.  Each pushed sample joins a min-heap on (time tag, arrival); the earliest is
    released when it is the next in sequence after the last released sample, or repeats it exactly
    (a duplicate, for :func:`check` to reject), or when the newest sample seen is at least
    :data:`REORDER_NS` later (the missing one is then lost, and bridged downstream).  The release
    depends on time tags and sequence numbers alone, never on arrival times, so the navigator
    service and the replayer (:func:`release_order`) release the same samples in the same order.
    A stream in order passes straight through, with no added latency.
    """

    def __init__(self) -> None:
        self._heap: list = []
        self._n = 0
        self._newest = None
        self._last: tuple[int, int] | None = None  # (seq, t_ns) of the last released sample
        self.reordered = 0
        """Samples that arrived after a sample with a later time tag."""

    def push(self, seq: int, t_ns: int, item) -> list:
        """Add one decoded sample (``item`` is returned on release); returns the items now released."""
        import heapq
        if self._newest is not None and t_ns < self._newest:
            self.reordered += 1
        self._newest = t_ns if self._newest is None else max(self._newest, t_ns)
        heapq.heappush(self._heap, (t_ns, self._n, seq, item))
        self._n += 1
        return self._release(False)

    def flush(self) -> list:
        """Every held sample, in order (end of stream)."""
        return self._release(True)

    def __len__(self) -> int:
        return len(self._heap)

    def _release(self, flush: bool) -> list:
        import heapq
        out = []
        while self._heap:
            t_ns, _, seq, item = self._heap[0]
            last = self._last
            ready = (flush or last is None or seq == (last[0] + 1) & 0xFFFF or (seq, t_ns) == last
                     or self._newest - t_ns >= REORDER_NS)
            if not ready:
                break
            heapq.heappop(self._heap)
            self._last = (seq, t_ns)
            out.append(item)
        return out


def release_order(t_ns: np.ndarray, seq: np.ndarray) -> tuple[np.ndarray, int]:
    """The order in which :class:`ReorderBuffer` releases samples that arrived as (t_ns, seq), and
    how many were reordered: indices into the arrival order.  Identity, fast, for a time-ordered stream."""
    t = np.asarray(t_ns, np.int64)
    if len(t) < 2 or (np.diff(t) > 0).all():
        return np.arange(len(t)), 0
    buf = ReorderBuffer()
    order = []
    for i in range(len(t)):
        order += buf.push(int(seq[i]), int(t[i]), i)
    order += buf.flush()
    return np.asarray(order, np.int64), buf.reordered
