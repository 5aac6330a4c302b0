"""The IMU reorder buffer of the input gate (:mod:`services.navigator.input_gate`): decoded samples back in
time-tag order, by time tags and sequence numbers alone (ns; 16-bit counter), never by arrival time."""
from __future__ import annotations

import heapq

SEQ_MASK = 0xFFFF
"""The IMU sequence counter is 16 bits and wraps (protocols/IMU_CAN_ICD.md)."""
REORDER_NS = 20_000_000
"""How far (ns of data time, 4 samples at 200 Hz) a sample may be overtaken and still be put back in order."""

def consistent(seq: int, t_ns: int, last_seq: int, last_t_ns: int, period_ns: int) -> bool:
    """Whether a time tag (ns) agrees with its sequence number, given an earlier sample: the sensor
    counts every sample it produces, so ``t - last_t`` is ``(seq - last_seq) mod 2^16`` periods, to
    within half a period, modulo the counter's wrap (65536 periods).  A late (older) sample agrees too;
    a time tag from a corrupted or forged frame that passed its CRC almost never does."""
    wrap = (SEQ_MASK + 1) * period_ns
    r = (t_ns - last_t_ns - ((seq - last_seq) & SEQ_MASK) * period_ns) % wrap
    return min(r, wrap - r) <= period_ns // 2


class ReorderBuffer:
    """Puts decoded IMU samples back in time-tag order before the checks see them.

    A bus may deliver a frame late: on Linux a vcan (or any netif_rx) frame is queued on the
    backlog of the CPU that sent it, so a sender moving between CPUs can be overtaken by its own
    next frame.  Each pushed sample joins a min-heap on (time tag, arrival); the earliest is
    released when it is the next in sequence after the last released sample, or repeats it exactly
    (a duplicate, for :func:`imu_rejection` to reject), or when the newest sample seen is at least
    :data:`REORDER_NS` later (the missing one is then lost, and bridged).  The release depends on
    time tags and sequence numbers alone, never on arrival times.  A stream in order passes
    straight through, with no added latency.
    """

    def __init__(self, period_ns: int = 5_000_000) -> None:
        self.period_ns = int(period_ns)
        self._heap: list = []
        self._n = 0
        self._newest: int | None = None
        self._last: tuple[int, int] | None = None  # (seq, t_ns) of the last released sample
        self.reordered = 0
        """Samples that arrived after a sample with a later time tag."""

    def push(self, seq: int, t_ns: int, item) -> list:
        """Add one decoded sample (``item`` is returned on release); returns the items now released.

        A sample whose time tag disagrees with its sequence number (:func:`consistent`, against the
        last released sample) is released at once and moves nothing: one bad time tag must neither
        hold the stream nor let it pass out of order."""
        last = self._last
        if last is not None and not consistent(seq, t_ns, last[0], last[1], self.period_ns):
            return [item]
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
        out = []
        heap = self._heap
        while heap:
            t_ns, _, seq, item = heap[0]
            last = self._last
            ready = (flush or last is None or seq == (last[0] + 1) & SEQ_MASK or (seq, t_ns) == last
                     or self._newest - t_ns >= REORDER_NS)
            if not ready:
                break
            heapq.heappop(heap)
            self._last = (seq, t_ns)
            out.append(item)
        return out

    def resync(self, seq: int, t_ns: int) -> None:
        """The stream has been re-synchronised to a new sequence at (seq, t_ns): release from there."""
        self._last, self._newest = (seq, t_ns), t_ns

    def state(self) -> dict:
        """JSON-able state: the held samples (arrival order kept), the newest time tag, the last released."""
        held = sorted(heap_item[1:] for heap_item in self._heap)
        return {"held": [[n, seq, list(item)] for n, seq, item in held], "n": self._n, "newest": self._newest,
                "last": list(self._last) if self._last else None, "reordered": self.reordered}

    def restore(self, doc: dict) -> None:
        """Put back what :meth:`state` returned (items are (seq, t_ns, status, row) lists)."""
        self._heap = []
        for n, seq, item in doc["held"]:
            sample = (int(item[0]), int(item[1]), int(item[2]), tuple(float(x) for x in item[3]))
            heapq.heappush(self._heap, (sample[1], int(n), int(seq), sample))
        self._n, self._newest = int(doc["n"]), doc["newest"]
        self._last = tuple(doc["last"]) if doc["last"] else None
        self.reordered = int(doc["reordered"])
