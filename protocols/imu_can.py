"""IMU increments on CAN: qhil's STANAG-4572-inspired frame codec.

One IMU sample is what a strapdown IMU delivers every 5 ms (200 Hz): the
delta-angle and delta-velocity increments integrated over the interval that
ends at the time tag, in body axes (x forward, y right, z down), plus the
200 Hz sample counter, a status/BIT word and an integrity check.  The
interface control document is ``protocols/IMU_CAN_ICD.md``; the DBC file
``protocols/qhil_imu.dbc`` is the same layout for CAN tools, and a test
checks one against the other through :data:`FRAMES`.

Quantities on the wire (all little-endian, two's complement where signed):

===============  ======  ====================================  ===============
field            bits    LSB                                   range
===============  ======  ====================================  ===============
delta-angle      int32   2^-33 rad                             +-0.25 rad
delta-velocity   int32   2^-29 m/s                             +-4 m/s
time tag         uint48  1 ns of scenario time                 0 .. 78.19 h
sequence         uint16  one 200 Hz sample (wraps 65535 -> 0)
status           uint16  bit flags :class:`ImuStatus`
===============  ======  ====================================  ===============

Two framings carry the same sample:

* CAN FD: one 64-byte frame at ``base + 8``, checked by CRC-32
  (ISO-HDLC, the zlib/Ethernet CRC).
* Classic CAN: six frames at ``base + 0 .. base + 5``, each starting with the
  sample sequence (its low byte), checked together by CRC-16/CCITT-FALSE
  over all six payloads; :class:`ClassicReassembler` rebuilds samples.

This module does no I/O: it maps Python values to bytes and back.
"""

from __future__ import annotations

import binascii
import math
import struct
import zlib
from dataclasses import dataclass
from decimal import Decimal
from enum import IntFlag
from typing import NamedTuple, Sequence

import numpy as np

from protocols.errors import ProtocolError, Reason

__all__ = [
    "LSB_DTHETA_RAD", "LSB_DV_MPS", "DEFAULT_BASE_ID", "TIME_TAG_MAX_NS",
    "ImuStatus", "NOMINAL_STATUS", "ImuCounts", "ImuSample", "ImuCanIds", "SignalLayout",
    "FrameLayout", "FRAMES", "CLASSIC_FRAMES", "FD_FRAME",
    "encode_fd", "decode_fd", "encode_fd_counts", "decode_fd_counts",
    "encode_classic", "encode_classic_counts", "decode_classic_counts",
    "ClassicReassembler", "ImuEncoder", "crc16_ccitt_false", "crc32",
    "classic_frame_bits", "fd_frame_bits", "bus_load", "dbc_text",
]

LSB_DTHETA_RAD = 2.0 ** -33
"""Delta-angle LSB in rad (1.164e-10 rad)."""
LSB_DV_MPS = 2.0 ** -29
"""Delta-velocity LSB in m/s (1.863e-9 m/s)."""
DEFAULT_BASE_ID = 0x100
"""Default 11-bit base CAN identifier."""
TIME_TAG_MAX_NS = (1 << 48) - 1
"""Largest time tag in ns (281 474.976710655 s, 78.19 h of scenario time)."""

_INV_DTHETA = 2.0 ** 33
_INV_DV = 2.0 ** 29
_INT32_MIN = -(1 << 31)
_INT32_MAX = (1 << 31) - 1


class ImuStatus(IntFlag):
    """Status/BIT word (uint16).  Bit 0 is the least significant bit.

    An all-zero word means "no valid data": validity is positive logic, so a
    zeroed or stuck frame can never look healthy.  Bits 8-15 are spare: a
    transmitter sends 0, a receiver passes them through and ignores them.
    """

    GYRO_VALID = 1 << 0              #: delta-angle increments are valid
    ACCEL_VALID = 1 << 1             #: delta-velocity increments are valid
    GYRO_SATURATED = 1 << 2          #: a gyro axis clipped during the interval
    ACCEL_SATURATED = 1 << 3         #: an accelerometer axis clipped during the interval
    BIT_FAIL = 1 << 4                #: built-in test failed
    WARM_UP = 1 << 5                 #: sensor still warming up, errors above specification
    TIME_NOT_SYNCED = 1 << 6         #: time tag not synchronised to scenario time
    FAULT_INJECTION_ACTIVE = 1 << 7  #: the emulator is injecting a fault


NOMINAL_STATUS = ImuStatus.GYRO_VALID | ImuStatus.ACCEL_VALID


@dataclass(slots=True)
class ImuCounts:
    """One IMU sample at integer level, exactly as on the wire.

    Attributes:
        seq: 200 Hz sample counter, 0..65535, wrapping.
        t_ns: end of the integration interval, scenario time in ns, 0..2^48-1.
        dtheta: delta-angle counts (x, y, z body), int32, LSB 2^-33 rad.
        dv: delta-velocity counts (x, y, z body), int32, LSB 2^-29 m/s.
        status: status/BIT word, see :class:`ImuStatus`.
    """

    seq: int
    t_ns: int
    dtheta: tuple[int, int, int]
    dv: tuple[int, int, int]
    status: int

    def to_sample(self) -> "ImuSample":
        """Scale counts to rad and m/s (exact: the LSBs are powers of two)."""
        a, b, c = self.dtheta
        d, e, f = self.dv
        return ImuSample(self.seq, self.t_ns,
                         (a * LSB_DTHETA_RAD, b * LSB_DTHETA_RAD, c * LSB_DTHETA_RAD),
                         (d * LSB_DV_MPS, e * LSB_DV_MPS, f * LSB_DV_MPS),
                         self.status)


@dataclass(slots=True)
class ImuSample:
    """One IMU sample in physical units.

    Attributes:
        seq: 200 Hz sample counter, 0..65535, wrapping.
        t_ns: end of the integration interval, scenario time in ns.
        dtheta: delta-angle (x, y, z body axes: forward, right, down) in rad,
            the integral of the body angular rate over the interval.
        dv: delta-velocity (x, y, z body axes) in m/s, the integral of the
            specific force over the interval.
        status: status/BIT word, see :class:`ImuStatus`.
    """

    seq: int
    t_ns: int
    dtheta: tuple[float, float, float]
    dv: tuple[float, float, float]
    status: int

    def to_counts(self) -> ImuCounts:
        """Round each increment to the nearest LSB (no remainder carry; see :class:`ImuEncoder`).

        Raises:
            ProtocolError: ``VALUE`` for NaN/inf, ``RANGE`` outside int32.
        """
        try:
            a, b, c = self.dtheta
            d, e, f = self.dv
            return ImuCounts(self.seq, self.t_ns, (round(a * _INV_DTHETA), round(b * _INV_DTHETA),
                                                   round(c * _INV_DTHETA)),
                             (round(d * _INV_DV), round(e * _INV_DV), round(f * _INV_DV)), self.status)
        except (ValueError, OverflowError, TypeError) as exc:
            raise ProtocolError(Reason.VALUE, f"IMU increments must be 3 finite numbers per sensor: {exc}") from None


class ImuCanIds(NamedTuple):
    """The CAN identifiers for one IMU, from its base identifier.

    ``classic`` are frames 0..5 of the classic framing, ``fd`` the CAN FD
    frame; ``filter_id``/``filter_mask`` is one acceptance filter that passes
    all of them (and only the 16 identifiers from the base).
    """

    classic: tuple[int, int, int, int, int, int]
    fd: int
    filter_id: int
    filter_mask: int

    @classmethod
    def from_base(cls, base_id: int = DEFAULT_BASE_ID) -> "ImuCanIds":
        """Identifiers for ``base_id``: an 11-bit identifier, multiple of 16, at most 0x7F0."""
        if not isinstance(base_id, int) or base_id % 16 or not 0 <= base_id <= 0x7F0:
            raise ProtocolError(Reason.RANGE,
                                f"IMU base CAN ID {base_id!r} must be a multiple of 0x10 in 0x000..0x7F0")
        return cls(tuple(base_id + k for k in range(6)), base_id + 8, base_id, 0x7F0)


# ---------------------------------------------------------------------------
# Layout table: the one description of every frame.  The DBC is rendered
# from it (dbc_text) and a test checks the shipped DBC and the struct
# packing below against it.

class SignalLayout(NamedTuple):
    """One DBC signal: Intel (little-endian) byte order, start bit = LSB position.

    Bit positions count from bit 0 of byte 0, ``8 * byte + bit``.
    ``scale`` turns the raw integer into ``unit``.
    """

    name: str
    start_bit: int
    length: int
    signed: bool
    scale: float
    unit: str
    comment: str


class FrameLayout(NamedTuple):
    """One CAN frame of the IMU interface: identifier offset from the base, length, signals."""

    name: str
    id_offset: int
    length: int
    is_fd: bool
    signals: tuple[SignalLayout, ...]
    comment: str


def _status_signals(first_bit: int) -> tuple[SignalLayout, ...]:
    names = (
        ("GyroValid", "1 = delta-angle increments valid"),
        ("AccelValid", "1 = delta-velocity increments valid"),
        ("GyroSaturated", "1 = a gyro axis clipped in this interval"),
        ("AccelSaturated", "1 = an accelerometer axis clipped in this interval"),
        ("BitFail", "1 = built-in test failed"),
        ("WarmUp", "1 = warming up, errors above specification"),
        ("TimeNotSynced", "1 = time tag not synchronised to scenario time"),
        ("FaultInjection", "1 = emulator fault injection active"),
    )
    flags = tuple(SignalLayout(n, first_bit + i, 1, False, 1, "", c) for i, (n, c) in enumerate(names))
    return flags + (SignalLayout("StatusSpare", first_bit + 8, 8, False, 1, "",
                                 "status bits 8-15, spare: sent as 0, ignored on receipt"),)


def _incr(name: str, start: int) -> SignalLayout:
    if name.startswith("DeltaTheta"):
        return SignalLayout(name, start, 32, True, LSB_DTHETA_RAD, "rad",
                            f"delta-angle about body {name[-1].lower()} over the interval ending at the time tag")
    return SignalLayout(name, start, 32, True, LSB_DV_MPS, "m/s",
                        f"delta-velocity along body {name[-1].lower()} over the interval ending at the time tag")


_SEQ = SignalLayout("Seq", 0, 16, False, 1, "", "200 Hz sample counter, wraps 65535 -> 0")
_SEQLO = SignalLayout("SeqLo", 0, 8, False, 1, "", "low byte of the sample counter; binds this frame to frame 0")

CLASSIC_FRAMES: tuple[FrameLayout, ...] = (
    FrameLayout("IMU_C0", 0, 8, False, (_SEQ,) + _status_signals(16) + (_incr("DeltaThetaX", 32),),
                "classic frame 0 of 6: sequence, status, delta-angle x"),
    FrameLayout("IMU_C1", 1, 8, False, (_SEQLO, _incr("DeltaThetaY", 8),
                                        SignalLayout("TimeTagLo", 40, 24, False, 1, "ns",
                                                     "time tag bits 0-23 (end of interval, scenario time)")),
                "classic frame 1 of 6: delta-angle y, time tag low 24 bits"),
    FrameLayout("IMU_C2", 2, 8, False, (_SEQLO, _incr("DeltaThetaZ", 8),
                                        SignalLayout("TimeTagHi", 40, 24, False, 2 ** 24, "ns",
                                                     "time tag bits 24-47; time tag = TimeTagHi + TimeTagLo")),
                "classic frame 2 of 6: delta-angle z, time tag high 24 bits"),
    FrameLayout("IMU_C3", 3, 5, False, (_SEQLO, _incr("DeltaVelX", 8)),
                "classic frame 3 of 6: delta-velocity x"),
    FrameLayout("IMU_C4", 4, 5, False, (_SEQLO, _incr("DeltaVelY", 8)),
                "classic frame 4 of 6: delta-velocity y"),
    FrameLayout("IMU_C5", 5, 7, False, (_SEQLO, _incr("DeltaVelZ", 8),
                                        SignalLayout("Crc16", 40, 16, False, 1, "",
                                                     "CRC-16/CCITT-FALSE over frames 0-5 in order, excluding this field")),
                "classic frame 5 of 6: delta-velocity z, CRC-16"),
)

FD_FRAME = FrameLayout(
    "IMU_FD", 8, 64, True,
    (_SEQ,) + _status_signals(16) + (
        SignalLayout("TimeTag", 32, 48, False, 1, "ns", "end of the integration interval, scenario time"),
        _incr("DeltaThetaX", 96), _incr("DeltaThetaY", 128), _incr("DeltaThetaZ", 160),
        _incr("DeltaVelX", 192), _incr("DeltaVelY", 224), _incr("DeltaVelZ", 256),
        SignalLayout("Crc32", 480, 32, False, 1, "", "CRC-32 (ISO-HDLC) over bytes 0-59"),
    ),
    "CAN FD sample: one frame per 200 Hz sample; bytes 10-11 and 36-59 reserved (sent 0, ignored)",
)

FRAMES: tuple[FrameLayout, ...] = CLASSIC_FRAMES + (FD_FRAME,)
"""Every frame of the interface, classic frames 0..5 then the FD frame."""

# Struct packing matching FRAMES (a test checks the two agree bit for bit).
_FD_BODY = struct.Struct("<HHIHH6i24x")      # bytes 0..59
_FD_CRC = struct.Struct("<I")                # bytes 60..63
_CL_BODY = struct.Struct("<HHi" "BiHB" "BiHB" "Bi" "Bi" "Bi")  # frames 0..5 up to the CRC: 39 bytes
_CL_ALL = struct.Struct("<HHi" "BiHB" "BiHB" "Bi" "Bi" "BiH")  # 41 bytes
_CL_LENGTHS = tuple(f.length for f in CLASSIC_FRAMES)
_CL_SLICES = ((0, 8), (8, 16), (16, 24), (24, 29), (29, 34), (34, 41))
FD_LENGTH = 64
_CRC32_LEN = 60


def crc32(data: bytes) -> int:
    """CRC-32/ISO-HDLC (poly 0x04C11DB7 reflected, init and xorout 0xFFFFFFFF); check("123456789") = 0xCBF43926."""
    return zlib.crc32(data)


def crc16_ccitt_false(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xorout 0); check("123456789") = 0x29B1."""
    return binascii.crc_hqx(data, 0xFFFF)


def _range_error(counts: ImuCounts, exc: Exception) -> ProtocolError:
    return ProtocolError(Reason.RANGE, f"IMU sample seq={counts.seq!r} t_ns={counts.t_ns!r} "
                                       f"does not fit the frame ({exc})")


def encode_fd_counts(counts: ImuCounts) -> bytes:
    """Pack one sample into the 64-byte CAN FD payload.

    Raises:
        ProtocolError: ``RANGE`` if a field does not fit (seq/status uint16,
            t_ns uint48, counts int32).
    """
    t = counts.t_ns
    a, b, c = counts.dtheta
    d, e, f = counts.dv
    try:
        body = _FD_BODY.pack(counts.seq, counts.status, t & 0xFFFFFFFF, t >> 32, 0, a, b, c, d, e, f)
    except (struct.error, TypeError) as exc:
        raise _range_error(counts, exc) from None
    return body + _FD_CRC.pack(zlib.crc32(body))


def decode_fd_counts(data: bytes) -> ImuCounts:
    """Unpack and check one 64-byte CAN FD payload.

    Raises:
        ProtocolError: ``LENGTH`` unless exactly 64 bytes, ``CRC`` on a failed check.
    """
    if len(data) != FD_LENGTH:
        raise ProtocolError(Reason.LENGTH, f"IMU FD frame has {len(data)} bytes, expected 64")
    body = data[:_CRC32_LEN]
    if zlib.crc32(body) != _FD_CRC.unpack_from(data, _CRC32_LEN)[0]:
        raise ProtocolError(Reason.CRC, "IMU FD frame CRC-32 mismatch")
    seq, status, tlo, thi, _, a, b, c, d, e, f = _FD_BODY.unpack(body)
    return ImuCounts(seq, tlo | thi << 32, (a, b, c), (d, e, f), status)


def encode_fd(sample: ImuSample | ImuCounts) -> bytes:
    """Pack an :class:`ImuSample` (rounded to the nearest LSB) or :class:`ImuCounts` into the FD payload."""
    return encode_fd_counts(sample if isinstance(sample, ImuCounts) else sample.to_counts())


def decode_fd(data: bytes) -> ImuSample:
    """Decode one 64-byte CAN FD payload to physical units (rad, m/s); see :func:`decode_fd_counts`."""
    if len(data) != FD_LENGTH:
        raise ProtocolError(Reason.LENGTH, f"IMU FD frame has {len(data)} bytes, expected 64")
    body = data[:_CRC32_LEN]
    if zlib.crc32(body) != _FD_CRC.unpack_from(data, _CRC32_LEN)[0]:
        raise ProtocolError(Reason.CRC, "IMU FD frame CRC-32 mismatch")
    seq, status, tlo, thi, _, a, b, c, d, e, f = _FD_BODY.unpack(body)
    return ImuSample(seq, tlo | thi << 32,
                     (a * LSB_DTHETA_RAD, b * LSB_DTHETA_RAD, c * LSB_DTHETA_RAD),
                     (d * LSB_DV_MPS, e * LSB_DV_MPS, f * LSB_DV_MPS), status)


def _classic_bytes(counts: ImuCounts) -> bytes:
    """The 41 bytes of frames 0..5 concatenated, CRC included."""
    t = counts.t_ns
    if not 0 <= t <= TIME_TAG_MAX_NS:
        raise _range_error(counts, ValueError("time tag outside 0..2^48-1 ns"))
    s = counts.seq
    lo = s & 0xFF
    a, b, c = counts.dtheta
    d, e, f = counts.dv
    try:
        body = _CL_BODY.pack(s, counts.status, a, lo, b, t & 0xFFFF, (t >> 16) & 0xFF,
                             lo, c, (t >> 24) & 0xFFFF, t >> 40, lo, d, lo, e, lo, f)
    except (struct.error, TypeError) as exc:
        raise _range_error(counts, exc) from None
    return body + binascii.crc_hqx(body, 0xFFFF).to_bytes(2, "little")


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


def decode_classic_counts(payloads: Sequence[bytes]) -> ImuCounts:
    """Decode the six payloads of one sample given in frame order 0..5 (no sequence checks beyond the CRC).

    :class:`ClassicReassembler` is the receiver for a live frame stream; this
    function is for a sample already grouped.

    Raises:
        ProtocolError: ``LENGTH``, ``MIXED`` (low sequence bytes disagree) or ``CRC``.
    """
    if len(payloads) != 6 or tuple(len(p) for p in payloads) != _CL_LENGTHS:
        raise ProtocolError(Reason.LENGTH, "classic IMU sample needs six frames of 8, 8, 8, 5, 5, 7 bytes")
    lo = payloads[0][0]
    if any(p[0] != lo for p in payloads[1:]):
        raise ProtocolError(Reason.MIXED, "classic IMU frames carry different sample counters")
    return _unpack_classic(b"".join(payloads))


def _unpack_classic(raw: bytes) -> ImuCounts:
    if binascii.crc_hqx(raw[:39], 0xFFFF) != raw[39] | raw[40] << 8:
        raise ProtocolError(Reason.CRC, "classic IMU sample CRC-16 mismatch")
    (s, status, a, _, b, t0, t1, _, c, t2, t3, _, d, _, e, _, f, _) = _CL_ALL.unpack(raw)
    return ImuCounts(s, t0 | t1 << 16 | t2 << 24 | t3 << 40, (a, b, c), (d, e, f), status)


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
        if v is None:
            return None
        s, status, a, _, b, t0, t1, _, c, t2, t3, _, d, _, e, _, f, _ = v
        return ImuSample(s, t0 | t1 << 16 | t2 << 24 | t3 << 40,
                         (a * LSB_DTHETA_RAD, b * LSB_DTHETA_RAD, c * LSB_DTHETA_RAD),
                         (d * LSB_DV_MPS, e * LSB_DV_MPS, f * LSB_DV_MPS), status)

    def feed_counts(self, can_id: int, data: bytes) -> ImuCounts | None:
        """Take one frame; return the sample it completes as raw counts, else None."""
        v = self._take(can_id, data)
        if v is None:
            return None
        s, status, a, _, b, t0, t1, _, c, t2, t3, _, d, _, e, _, f, _ = v
        return ImuCounts(s, t0 | t1 << 16 | t2 << 24 | t3 << 40, (a, b, c), (d, e, f), status)

    def _take(self, can_id: int, data: bytes) -> tuple | None:
        """One frame in; the unpacked fields of a completed, checked sample out, else None."""
        k = self._index.get(can_id)
        if k is None:
            self.ignored_frames += 1
            return None
        if len(data) != _CL_LENGTHS[k]:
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
            raw = b"".join(self._parts)
            if binascii.crc_hqx(raw[:39], 0xFFFF) != raw[39] | raw[40] << 8:
                self._reject(Reason.CRC, f"sample {seq}: classic IMU sample CRC-16 mismatch")
                self._seq = -1
                return None
            self.accepted += 1
            return _CL_ALL.unpack(raw)
        if state == _DISCARDING:
            self.dropped_frames += 1
            return None
        if self._seq >= 0 and data[0] == self._seq & 0xFF:
            self._fail(Reason.DUPLICATE, f"frame {k} repeats a frame of finished sample {self._seq}")
        else:
            self._fail(Reason.INCOMPLETE, f"frame {k} (counter low byte {data[0]}) arrived without its frame 0")
            self._seq = -1
        return None

    def _fail(self, reason: Reason, detail: str) -> None:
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
        detail = f"frame {k} has {n} bytes, expected {_CL_LENGTHS[k]}"
        if self._state == _ASSEMBLING:
            if k != 0:
                self._fail(Reason.LENGTH, f"sample {self._seq}: {detail}")
                return
            self._reject(Reason.INCOMPLETE, f"sample {self._seq} ended after frame {self._max}")
        self._fail(Reason.LENGTH, detail)
        self._seq = -1


# ---------------------------------------------------------------------------
# Encoder with exact remainder carry.

_RES_BITS = 1092          # residual scale: units of 2^-1092 LSB (>= 1074, a multiple of 26)
_HALF = 1 << (_RES_BITS - 1)
_LIMB = 26
_LIMB_MASK = (1 << _LIMB) - 1
_N_LIMBS = _RES_BITS // _LIMB
_SCALES = (2.0 ** 33,) * 3 + (2.0 ** 29,) * 3
_BATCH_ROWS = 1 << 18
_FAST_LIMBS = 6           # fractional limbs the vectorised path handles (156 bits below the LSB)
_FAST_ABS = 2.0 ** 31


def _exact(v: float) -> int:
    """A finite float in LSB units as an exact integer in units of 2^-1092 LSB."""
    n, d = v.as_integer_ratio()
    return n << (_RES_BITS + 1 - d.bit_length())


class ImuEncoder:
    """Quantise float increments to int32 counts, carrying the rounding remainder.

    Per axis the encoder keeps the exact residual r = (sum of true
    increments) - (sum of sent counts), in LSB units, as an integer scaled by
    2^1092 (every finite double is a multiple of 2^-1074, so the arithmetic
    is exact).  Each sample sends ``c = floor(x + r + 1/2)`` and keeps
    ``r' = x + r - c``; hence for every run length the running sum of sent
    counts is the running sum of the true increments rounded to the nearest
    LSB: the difference stays in [-1/2, +1/2) LSB and never grows.

    A count outside int32 is clipped, the matching ``*_SATURATED`` status bit
    is set, and that axis's residual restarts at zero (a clipped sensor has
    lost the excess, as a real one does).
    """

    def __init__(self) -> None:
        self._res = [0, 0, 0, 0, 0, 0]

    def reset(self) -> None:
        """Forget the carried remainders."""
        self._res = [0, 0, 0, 0, 0, 0]

    @property
    def residual_lsb(self) -> tuple[float, ...]:
        """Carried remainder per axis (dtheta x, y, z, dv x, y, z) in LSB, rounded to float."""
        return tuple(r / (1 << _RES_BITS) for r in self._res)

    def quantise(self, dtheta_rad: Sequence[float], dv_mps: Sequence[float]) -> tuple[tuple[int, ...], tuple[int, ...], int]:
        """One sample: increments (rad, m/s, body x, y, z) -> (dtheta counts, dv counts, saturation status bits).

        Raises:
            ProtocolError: ``VALUE`` for NaN/inf or not three axes per sensor.
        """
        values = tuple(dtheta_rad) + tuple(dv_mps)
        if len(values) != 6:
            raise ProtocolError(Reason.VALUE, "IMU increments need 3 gyro and 3 accelerometer axes")
        out = []
        sat = 0
        res = self._res
        for i in range(6):
            x = float(values[i])
            if not math.isfinite(x):
                raise ProtocolError(Reason.VALUE, f"IMU increment axis {i} is {x}")
            v = x * _SCALES[i]
            if math.isfinite(v):
                total = res[i] + _exact(v)
                c = (total + _HALF) >> _RES_BITS
            else:
                c = 1 << 63 if v > 0 else -(1 << 63)
            if _INT32_MIN <= c <= _INT32_MAX:
                res[i] = total - (c << _RES_BITS)
            else:
                c = _INT32_MAX if c > 0 else _INT32_MIN
                res[i] = 0
                sat |= ImuStatus.GYRO_SATURATED if i < 3 else ImuStatus.ACCEL_SATURATED
            out.append(c)
        return tuple(out[:3]), tuple(out[3:]), int(sat)

    def encode(self, seq: int, t_ns: int, dtheta_rad: Sequence[float], dv_mps: Sequence[float],
               status: int = NOMINAL_STATUS) -> ImuCounts:
        """Quantise one sample and wrap it with its counter, time tag (ns) and status."""
        dt, dv, sat = self.quantise(dtheta_rad, dv_mps)
        return ImuCounts(seq, t_ns, dt, dv, int(status) | sat)

    def quantise_batch(self, dtheta_rad: np.ndarray, dv_mps: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Many consecutive samples at once, same result as calling :meth:`quantise` per row.

        Args:
            dtheta_rad: (n, 3) delta-angles in rad, body x, y, z.
            dv_mps: (n, 3) delta-velocities in m/s, body x, y, z.

        Returns:
            (dtheta counts (n, 3) int64, dv counts (n, 3) int64, saturation status bits (n,) int64).

        Raises:
            ProtocolError: ``VALUE`` for NaN/inf or wrong shapes.
        """
        dt = np.asarray(dtheta_rad, dtype=np.float64)
        dv = np.asarray(dv_mps, dtype=np.float64)
        if dt.ndim != 2 or dt.shape[1] != 3 or dv.shape != dt.shape:
            raise ProtocolError(Reason.VALUE, "quantise_batch needs two (n, 3) arrays")
        if not (np.isfinite(dt).all() and np.isfinite(dv).all()):
            raise ProtocolError(Reason.VALUE, "IMU increments contain NaN or inf")
        v = np.concatenate((dt * 2.0 ** 33, dv * 2.0 ** 29), axis=1)
        counts = np.empty(v.shape, dtype=np.int64)
        sat = np.zeros(v.shape[0], dtype=np.int64)
        for start in range(0, v.shape[0], _BATCH_ROWS):
            block = v[start:start + _BATCH_ROWS]
            if np.abs(block).max(initial=0.0) < _FAST_ABS:
                done = self._fast_block(block)
                if done is not None:
                    counts[start:start + len(block)] = done
                    continue
            for j, row in enumerate(block):
                a, b, s = self.quantise(row[:3] / 2.0 ** 33, row[3:] / 2.0 ** 29)
                counts[start + j] = a + b
                sat[start + j] = s
        return counts[:, :3], counts[:, 3:], sat

    def _fast_block(self, v: np.ndarray) -> np.ndarray | None:
        """Exact vectorised carry: cumulative sums in 26-bit limbs, rounded, differenced.

        Returns None (the caller falls back to the scalar path) if a count would
        leave int32 or an input needs more than 156 fractional bits.
        """
        n = v.shape[0]
        whole = np.floor(v)
        frac = v - whole                       # exact, in [0, 1)
        limbs = []
        while frac.any():
            if len(limbs) == _FAST_LIMBS:
                return None
            frac = frac * float(1 << _LIMB)
            limb = np.floor(frac)
            frac = frac - limb
            limbs.append(limb.astype(np.int64))
        res_whole = []
        res_frac = []
        for r in self._res:
            res_whole.append(r >> _RES_BITS)
            res_frac.append(r & ((1 << _RES_BITS) - 1))
        need = max((_N_LIMBS - ((f & -f).bit_length() - 1) // _LIMB if f else 0) for f in res_frac)
        if need > _FAST_LIMBS:
            return None
        while len(limbs) < need:
            limbs.append(np.zeros(v.shape, dtype=np.int64))
        nl = len(limbs)
        ints = np.empty((n + 1, 6), dtype=np.int64)
        ints[0] = res_whole
        ints[1:] = whole.astype(np.int64)
        acc_int = np.cumsum(ints, axis=0)
        acc = []
        for j, limb in enumerate(limbs):
            col = np.empty((n + 1, 6), dtype=np.int64)
            shift = _RES_BITS - _LIMB * (j + 1)
            col[0] = [(f >> shift) & _LIMB_MASK for f in res_frac]
            col[1:] = limb
            acc.append(np.cumsum(col, axis=0))
        for j in range(nl - 1, 0, -1):
            acc[j - 1] += acc[j] >> _LIMB
            acc[j] &= _LIMB_MASK
        if nl:
            acc_int += acc[0] >> _LIMB
            acc[0] &= _LIMB_MASK
            rounded = acc_int + (acc[0] >= (1 << (_LIMB - 1)))
        else:
            rounded = acc_int
        counts = np.diff(rounded, axis=0)
        if counts.min(initial=0) < _INT32_MIN or counts.max(initial=0) > _INT32_MAX:
            return None
        for i in range(6):
            r = (int(acc_int[-1, i]) - int(rounded[-1, i])) << _RES_BITS
            for j in range(nl):
                r += int(acc[j][-1, i]) << (_RES_BITS - _LIMB * (j + 1))
            self._res[i] = r
        return counts


# ---------------------------------------------------------------------------
# Bus load, worst-case bit stuffing (ISO 11898-1).

_FD_DLC_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
_IFS_BITS = 3


def classic_frame_bits(data_bytes: int, extended: bool = False) -> int:
    """Worst-case length of one classic CAN data frame in bits, intermission included.

    SOF..CRC is ``g + 8 s`` bits (g = 34 for an 11-bit identifier, 54 for
    29-bit), of which at most ``floor((g + 8 s - 1) / 4)`` stuff bits; then
    CRC delimiter 1, ACK 2, EOF 7 and the 3-bit intermission.
    """
    if not 0 <= data_bytes <= 8:
        raise ProtocolError(Reason.RANGE, f"classic CAN carries 0..8 bytes, not {data_bytes}")
    g = 54 if extended else 34
    stuffed = g + 8 * data_bytes
    return stuffed + (stuffed - 1) // 4 + 1 + 2 + 7 + _IFS_BITS


def fd_frame_bits(data_bytes: int, extended: bool = False) -> tuple[int, int]:
    """Worst-case CAN FD frame length as (bits at the nominal rate, bits at the data rate).

    Arbitration phase (nominal rate): SOF, identifier, RRS, IDE, FDF, res,
    BRS (17 bits for 11-bit identifiers, 36 for 29-bit) with their stuff
    bits, then CRC delimiter, ACK 2, EOF 7, intermission 3.  Data phase (data
    rate): ESI, DLC 4, data, the remaining dynamic stuff bits, stuff count 4,
    CRC-17 (up to 16 bytes) or CRC-21, and one fixed stuff bit per 4 bits of
    stuff count plus CRC.  Dynamic stuff bits: at most ``floor((n - 1) / 4)``
    over the n bits from SOF to the end of the data field; those falling in
    the arbitration phase are counted at the nominal rate (conservative).
    """
    if data_bytes not in _FD_DLC_LENGTHS:
        raise ProtocolError(Reason.RANGE, f"CAN FD carries {_FD_DLC_LENGTHS} bytes, not {data_bytes}")
    arb = 36 if extended else 17
    data_region = 1 + 4 + 8 * data_bytes
    stuff_total = (arb + data_region - 1) // 4
    stuff_arb = (arb - 1) // 4
    crc = 17 if data_bytes <= 16 else 21
    fixed_stuff = -(-(4 + crc) // 4)
    nominal = arb + stuff_arb + 1 + 2 + 7 + _IFS_BITS
    data = data_region + (stuff_total - stuff_arb) + 4 + crc + fixed_stuff
    return nominal, data


def bus_load(framing: str, rate_hz: float = 200.0, nominal_bitrate: float = 1e6,
             data_bitrate: float | None = None, base_id: int = DEFAULT_BASE_ID) -> float:
    """Fraction of bus time the IMU's frames take at ``rate_hz`` samples/s, worst-case stuffing.

    Args:
        framing: ``"classic"`` (six frames of 8, 8, 8, 5, 5, 7 bytes) or ``"fd"`` (one 64-byte frame).
        rate_hz: samples per second.
        nominal_bitrate: arbitration bit rate in bit/s.
        data_bitrate: CAN FD data-phase bit rate in bit/s (default: the nominal rate, no bit-rate switch).
        base_id: the IMU's base identifier; only 11-bit identifiers are used.
    """
    ImuCanIds.from_base(base_id)
    if framing == "classic":
        bits = sum(classic_frame_bits(n) for n in _CL_LENGTHS)
        return rate_hz * bits / nominal_bitrate
    if framing == "fd":
        nominal, data = fd_frame_bits(FD_LENGTH)
        return rate_hz * (nominal / nominal_bitrate + data / (data_bitrate or nominal_bitrate))
    raise ProtocolError(Reason.VALUE, f"framing must be 'classic' or 'fd', not {framing!r}")


# ---------------------------------------------------------------------------
# DBC rendering from the layout table.

_VFRAME_CHOICES = ('"StandardCAN","ExtendedCAN","reserved","J1939PG","reserved","reserved","reserved",'
                   '"reserved","reserved","reserved","reserved","reserved","reserved","reserved",'
                   '"StandardCAN_FD","ExtendedCAN_FD"')


def _num(x: float) -> str:
    """Exact decimal text of a float (powers of two have finite decimal expansions)."""
    if float(x).is_integer():
        return str(int(x))
    return str(Decimal(float(x)))


def _limits(sig: SignalLayout) -> tuple[str, str]:
    if sig.signed:
        lo, hi = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    else:
        lo, hi = 0, (1 << sig.length) - 1
    return _num(lo * sig.scale), _num(hi * sig.scale)


def dbc_text(base_id: int = DEFAULT_BASE_ID) -> str:
    """The DBC description of every frame for ``base_id`` (``protocols/qhil_imu.dbc`` is ``dbc_text(0x100)``)."""
    ImuCanIds.from_base(base_id)
    out = ['VERSION "qhil IMU CAN interface 1"', "", "NS_ :", "", "BS_:", "", "BU_: IMU NAV", ""]
    comments = []
    for fr in FRAMES:
        fid = base_id + fr.id_offset
        out.append(f"BO_ {fid} {fr.name}: {fr.length} IMU")
        comments.append(f'CM_ BO_ {fid} "{fr.comment}";')
        for sig in fr.signals:
            lo, hi = _limits(sig)
            sign = "-" if sig.signed else "+"
            out.append(f' SG_ {sig.name} : {sig.start_bit}|{sig.length}@1{sign} ({_num(sig.scale)},0) '
                       f'[{lo}|{hi}] "{sig.unit}" NAV')
            comments.append(f'CM_ SG_ {fid} {sig.name} "{sig.comment}";')
        out.append("")
    out.append('CM_ "qhil IMU increments, STANAG-4572-inspired (not conformant); see IMU_CAN_ICD.md";')
    out.extend(comments)
    out.append(f'BA_DEF_ BO_ "VFrameFormat" ENUM {_VFRAME_CHOICES};')
    out.append('BA_DEF_ "BusType" STRING ;')
    out.append('BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;')
    out.append('BA_DEF_DEF_ "VFrameFormat" "StandardCAN";')
    out.append('BA_DEF_DEF_ "BusType" "CAN";')
    out.append('BA_DEF_DEF_ "GenMsgCycleTime" 0;')
    out.append('BA_ "BusType" "CAN FD";')
    for fr in FRAMES:
        out.append(f'BA_ "GenMsgCycleTime" BO_ {base_id + fr.id_offset} 5;')
    out.append(f'BA_ "VFrameFormat" BO_ {base_id + FD_FRAME.id_offset} 14;')
    return "\n".join(out) + "\n"

