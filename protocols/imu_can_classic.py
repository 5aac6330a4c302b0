"""Classic CAN framing of an IMU sample: six frames bound by the sample counter and one CRC-16.

A sample travels as frames 0..5 at ``base + 0 .. base + 5`` (8, 8, 8, 5, 5
and 7 bytes; layout in :data:`protocols.imu_can.CLASSIC_FRAMES` and
``protocols/IMU_CAN_ICD.md``).  Frame 0 carries the 16-bit counter, the
others its low byte; CRC-16/CCITT-FALSE over the 39 bytes before it, in
frame order, ends frame 5.  Delta-angle counts have an LSB of 2^-33 rad,
delta-velocity counts 2^-29 m/s, the time tag 1 ns of scenario time.

:func:`encode_classic_counts` / :func:`decode_classic_counts` handle one
sample already grouped; :class:`ClassicReassembler` is the receiver of a
live frame stream (counts, logs once and skips every malformed sample).
No I/O.
"""

from __future__ import annotations

import struct
from typing import Sequence

from protocols.errors import ProtocolError, Reason
from protocols.imu_can import (CLASSIC_LENGTHS, DEFAULT_BASE_ID, TIME_TAG_MAX_NS, ImuCanIds, ImuCounts, ImuSample,
                               crc16_ccitt_false, range_error, sample_of)

__all__ = ["encode_classic", "encode_classic_counts", "decode_classic_counts", "classic_fields",
           "ClassicReassembler"]

# Byte packing matching protocols.imu_can.CLASSIC_FRAMES (a test checks the two agree bit for bit).
_CL_BODY = struct.Struct("<HHi" "BiHB" "BiHB" "Bi" "Bi" "Bi")  # frames 0..5 up to the CRC: 39 bytes
_CL_ALL = struct.Struct("<HHi" "BiHB" "BiHB" "Bi" "Bi" "BiH")  # 41 bytes
_CL_CRC_AT = _CL_BODY.size                   # 39: the CRC-16 covers the 39 bytes before it


def _classic_bytes(counts: ImuCounts) -> bytes:
    """The 41 bytes of frames 0..5 concatenated, CRC included."""
    t = counts.t_ns
    if not 0 <= t <= TIME_TAG_MAX_NS:
        raise range_error(counts, ValueError("time tag outside 0..2^48-1 ns"))
    s = counts.seq
    lo = s & 0xFF
    a, b, c = counts.dtheta
    d, e, f = counts.dv
    try:
        body = _CL_BODY.pack(s, counts.status, a, lo, b, t & 0xFFFF, (t >> 16) & 0xFF,
                             lo, c, (t >> 24) & 0xFFFF, t >> 40, lo, d, lo, e, lo, f)
    except (struct.error, TypeError) as exc:
        raise range_error(counts, exc) from None
    return body + crc16_ccitt_false(body).to_bytes(2, "little")


def encode_classic_counts(counts: ImuCounts, base_id: int = DEFAULT_BASE_ID) -> list[tuple[int, bytes]]:
    """Split one sample into the six classic frames ``[(can_id, payload), ...]``, in transmit order.

    Raises:
        ProtocolError: ``RANGE`` if a field does not fit.
    """
    raw = _classic_bytes(counts)
    return [(base_id, raw[0:8]), (base_id + 1, raw[8:16]), (base_id + 2, raw[16:24]),
            (base_id + 3, raw[24:29]), (base_id + 4, raw[29:34]), (base_id + 5, raw[34:41])]


def encode_classic(sample: ImuSample | ImuCounts, base_id: int = DEFAULT_BASE_ID) -> list[tuple[int, bytes]]:
    """Classic framing of an :class:`ImuSample` (rounded to the nearest LSB) or :class:`ImuCounts`."""
    return encode_classic_counts(sample if isinstance(sample, ImuCounts) else sample.to_counts(), base_id)


def classic_fields(raw: bytes) -> tuple[int, ...] | None:
    """The 41 bytes of frames 0..5 joined -> (seq, t_ns, 3 delta-angle counts, 3 delta-velocity counts, status).

    None if the CRC-16 fails.  The frames' lengths and counter bytes are the
    caller's to check (:func:`decode_classic_counts`, :class:`ClassicReassembler`).
    """
    if crc16_ccitt_false(raw[:_CL_CRC_AT]) != raw[_CL_CRC_AT] | raw[_CL_CRC_AT + 1] << 8:
        return None
    (s, status, a, _, b, t0, t1, _, c, t2, t3, _, d, _, e, _, f, _) = _CL_ALL.unpack(raw)
    return s, t0 | t1 << 16 | t2 << 24 | t3 << 40, a, b, c, d, e, f, status


def decode_classic_counts(payloads: Sequence[bytes]) -> ImuCounts:
    """Decode the six payloads of one sample given in frame order 0..5 (no sequence checks beyond the CRC).

    :class:`ClassicReassembler` is the receiver for a live frame stream; this
    function is for a sample already grouped.

    Raises:
        ProtocolError: ``LENGTH``, ``MIXED`` (low sequence bytes disagree) or ``CRC``.
    """
    if len(payloads) != 6 or tuple(len(p) for p in payloads) != CLASSIC_LENGTHS:
        raise ProtocolError(Reason.LENGTH, "classic IMU sample needs six frames of 8, 8, 8, 5, 5, 7 bytes")
    lo = payloads[0][0]
    if any(p[0] != lo for p in payloads[1:]):
        raise ProtocolError(Reason.MIXED, "classic IMU frames carry different sample counters")
    v = classic_fields(b"".join(payloads))
    if v is None:
        raise ProtocolError(Reason.CRC, "classic IMU sample CRC-16 mismatch")
    s, t, a, b, c, d, e, f, status = v
    return ImuCounts(s, t, (a, b, c), (d, e, f), status)


_IDLE, _ASSEMBLING, _DISCARDING = 0, 1, 2
_SAMPLE_REASONS = (Reason.LENGTH, Reason.CRC, Reason.INCOMPLETE, Reason.DUPLICATE,
                   Reason.OUT_OF_ORDER, Reason.MIXED)


class ClassicReassembler:
    """Rebuild IMU samples from a stream of classic CAN frames; never raises on bad input.

    Feed every received frame with :meth:`feed` (or :meth:`feed_counts`);
    frames with identifiers outside this IMU's six are counted in
    ``ignored_frames`` and otherwise ignored.  A sample is accepted when its
    frames 0..5 arrive in order with the same sample counter and pass the
    CRC-16.  Otherwise the sample is rejected once, with one reason, counted
    in ``rejected[reason]``, and ``last_error`` holds a
    :class:`ProtocolError` describing it (for a service to log once):

    * ``LENGTH``: a frame with the wrong payload length.
    * ``INCOMPLETE``: the sample stopped before its last frame (a new frame 0
      arrived, or a frame arrived whose frame 0 was never seen).
    * ``DUPLICATE``: a frame of the sample arrived twice (including a repeat
      of the last accepted sample).
    * ``OUT_OF_ORDER``: a frame arrived after a later frame of its sample.
    * ``MIXED``: a frame's sample counter differs from its frame 0's.
    * ``CRC``: all six frames arrived but the CRC-16 failed.

    After a rejection the remaining frames 1..5 of the broken sample are
    dropped without a further count (``dropped_frames``) until the next
    frame 0 starts a new sample.  Lost whole samples are not the
    reassembler's business: they show as gaps in ``seq``.
    """

    def __init__(self, base_id: int = DEFAULT_BASE_ID) -> None:
        ids = ImuCanIds.from_base(base_id)
        self._index = {can_id: k for k, can_id in enumerate(ids.classic)}
        self._parts: list[bytes] = [b""] * 6
        self._state = _IDLE
        self._seq = -1
        self._have = 0
        self._max = -1
        self.accepted = 0
        self.rejected: dict[Reason, int] = {r: 0 for r in _SAMPLE_REASONS}
        self.ignored_frames = 0
        self.dropped_frames = 0
        self.last_error: ProtocolError | None = None

    def counters(self) -> dict[str, int]:
        """Counters as a flat dict: ``accepted``, ``rejected.<reason>``, ``ignored_frames``, ``dropped_frames``."""
        out = {"accepted": self.accepted}
        out.update({f"rejected.{r.value}": n for r, n in self.rejected.items()})
        out["ignored_frames"] = self.ignored_frames
        out["dropped_frames"] = self.dropped_frames
        return out

    def sample_bytes(self) -> bytes:
        """The 41 bytes of frames 0..5 of the sample just completed (for its authenticator, IMU_CAN_ICD.md §6)."""
        return b"".join(self._parts)

    @property
    def rejected_total(self) -> int:
        """Samples rejected for any reason."""
        return sum(self.rejected.values())

    def _reject(self, reason: Reason, detail: str) -> None:
        self.rejected[reason] += 1
        self.last_error = ProtocolError(reason, detail)

    def flush(self) -> None:
        """End of stream: a sample still being assembled is rejected as ``INCOMPLETE``."""
        if self._state == _ASSEMBLING:
            self._reject(Reason.INCOMPLETE, f"sample {self._seq} ended after frame {self._max}")
        self._state = _IDLE

    def feed(self, can_id: int, data: bytes) -> ImuSample | None:
        """Take one frame; return the sample it completes (rad, m/s), else None."""
        v = self._take(can_id, data)
        return None if v is None else sample_of(*v)

    def feed_counts(self, can_id: int, data: bytes) -> ImuCounts | None:
        """Take one frame; return the sample it completes as raw counts, else None."""
        v = self._take(can_id, data)
        if v is None:
            return None
        s, t, a, b, c, d, e, f, status = v
        return ImuCounts(s, t, (a, b, c), (d, e, f), status)

    def _take(self, can_id: int, data: bytes) -> tuple | None:
        """One frame in; the :func:`classic_fields` of a completed, checked sample out, else None."""
        k = self._index.get(can_id)
        if k is None:
            self.ignored_frames += 1
            return None
        if len(data) != CLASSIC_LENGTHS[k]:
            self._bad_length(k, len(data))
            return None
        if k == 0:
            self._frame0(data)
            return None
        state = self._state
        if state == _ASSEMBLING:
            seq = self._seq
            if data[0] != seq & 0xFF:
                self._fail(Reason.MIXED, f"frame {k} has counter low byte {data[0]}, sample {seq} has "
                                         f"{seq & 0xFF}")
                return None
            bit = 1 << k
            have = self._have
            if have & bit:
                self._fail(Reason.DUPLICATE, f"frame {k} of sample {seq} arrived twice")
                return None
            if k < self._max:
                self._fail(Reason.OUT_OF_ORDER, f"frame {k} of sample {seq} arrived after frame {self._max}")
                return None
            self._parts[k] = data
            self._have = have = have | bit
            self._max = k
            if have != 0x3F:
                return None
            self._state = _IDLE
            v = classic_fields(b"".join(self._parts))
            if v is None:
                self._reject(Reason.CRC, f"sample {seq}: classic IMU sample CRC-16 mismatch")
                self._seq = -1
                return None
            self.accepted += 1
            return v
        if state == _DISCARDING:
            self.dropped_frames += 1
            return None
        if self._seq >= 0 and data[0] == self._seq & 0xFF:
            self._fail(Reason.DUPLICATE, f"frame {k} repeats a frame of finished sample {self._seq}")
        else:
            self._fail(Reason.INCOMPLETE, f"frame {k} (counter low byte {data[0]}) arrived without its frame 0")
        return None

    def _fail(self, reason: Reason, detail: str) -> None:
        """Reject the sample and discard its remaining frames.  While discarding, ``_seq`` is never read (a
        frame 0 ends the state and sets it), so a failure leaves it as it was."""
        self._reject(reason, detail)
        self._state = _DISCARDING

    def _frame0(self, data: bytes) -> None:
        seq = data[0] | data[1] << 8
        state = self._state
        if state == _ASSEMBLING:
            if seq == self._seq:
                self._fail(Reason.DUPLICATE, f"frame 0 of sample {seq} arrived twice")
                return
            self._reject(Reason.INCOMPLETE, f"sample {self._seq} ended after frame {self._max}")
        elif state == _IDLE and seq == self._seq:
            self._fail(Reason.DUPLICATE, f"sample {seq} arrived twice")
            return
        self._parts[0] = data
        self._seq = seq
        self._have = 1
        self._max = 0
        self._state = _ASSEMBLING

    def _bad_length(self, k: int, n: int) -> None:
        detail = f"frame {k} has {n} bytes, expected {CLASSIC_LENGTHS[k]}"
        if self._state == _ASSEMBLING:
            if k != 0:
                self._fail(Reason.LENGTH, f"sample {self._seq}: {detail}")
                return
            self._reject(Reason.INCOMPLETE, f"sample {self._seq} ended after frame {self._max}")
        self._fail(Reason.LENGTH, detail)
