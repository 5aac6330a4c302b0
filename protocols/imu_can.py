"""IMU increments on CAN: qhil's STANAG-4572-inspired frame layout and codec (the ICD in code).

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
  (ISO-HDLC, the zlib/Ethernet CRC); :func:`decode_fd` decodes one frame,
  :func:`decode_fd_batch` many at once.
* Classic CAN: six frames at ``base + 0 .. base + 5``, each starting with the
  sample sequence (its low byte), checked together by CRC-16/CCITT-FALSE
  over all six payloads (:mod:`protocols.imu_can_classic`).

Either framing may carry the optional authenticated profile (ICD section 6, AUTOSAR-SecOC style):
a 64-bit truncated AES-128-CMAC in the FD frame's bytes 36-47, or in one extra classic frame at
``base + 6`` (:data:`AUTH_FRAME`); :mod:`protocols.imu_can_auth` signs and verifies.  Without
it the frames are as they always were.

This module is the ICD in code: the :data:`FRAMES` table of both framings,
the sample types, the CRCs and the FD codec.  Built on it:
:mod:`protocols.imu_can_classic` (the classic framing: encode, decode and
:class:`ClassicReassembler`, the receiver of a live frame stream),
:mod:`protocols.imu_can_encoder` (:class:`ImuEncoder`, the remainder-carrying
quantiser), :mod:`protocols.can_bus_load` (frame bits, bus load) and
:mod:`protocols.imu_can_dbc` (:func:`dbc_text`); their public names stay
reachable here too.  No I/O: Python values to bytes and back.
"""

from __future__ import annotations

import binascii
import importlib
import struct
import zlib
from dataclasses import dataclass
from enum import IntFlag
from typing import Generic, NamedTuple, TypeVar

import numpy as np

from protocols.errors import ProtocolError, Reason

__all__ = [
    "LSB_DTHETA_RAD", "LSB_DV_MPS", "LSB_AXES", "GYRO_RANGE_RAD_S", "ACCEL_RANGE_MPS2", "DEFAULT_BASE_ID", "TIME_TAG_MAX_NS", "INT32_MIN", "INT32_MAX",
    "ImuStatus", "NOMINAL_STATUS", "ImuCounts", "ImuSample", "ImuCanIds", "SignalLayout",
    "FrameLayout", "FRAMES", "CLASSIC_FRAMES", "AUTH_FRAME", "CLASSIC_LENGTHS", "FD_FRAME", "FD_LENGTH", "FD_DTYPE",
    "encode_fd", "decode_fd", "encode_fd_counts", "decode_fd_counts", "decode_fd_batch", "fd_fields", "sample_of",
    "range_error", "crc16_ccitt_false", "crc32",
]

LSB_DTHETA_RAD = 2.0 ** -33
"""Delta-angle LSB in rad (1.164e-10 rad)."""
LSB_DV_MPS = 2.0 ** -29
"""Delta-velocity LSB in m/s (1.863e-9 m/s)."""
LSB_AXES = (LSB_DTHETA_RAD,) * 3 + (LSB_DV_MPS,) * 3
"""LSB of each count in wire order: delta-angle x, y, z (rad), delta-velocity x, y, z (m/s)."""
GYRO_RANGE_RAD_S = 500.0 * 3.141592653589793 / 180.0
"""The sensor's measurement range per axis, rad/s (+-500 deg/s): an increment beyond it over its interval
is not a measurement, whatever its CRC says (IMU_CAN_ICD.md section 1)."""
ACCEL_RANGE_MPS2 = 50.0 * 9.80665
"""The sensor's measurement range per axis, m/s^2 (+-50 g)."""
DEFAULT_BASE_ID = 0x100
"""Default 11-bit base CAN identifier."""
SAMPLE_RATE_HZ = 200.0
"""The ICD's sample rate (Hz): one sample every 5 ms, the nominal span of its increments."""
TIME_TAG_MAX_NS = (1 << 48) - 1
"""Largest time tag in ns (281 474.976710655 s, 78.19 h of scenario time)."""
INT32_MIN = -(1 << 31)
"""Smallest increment count (int32)."""
INT32_MAX = (1 << 31) - 1
"""Largest increment count (int32)."""

_INV_DTHETA = 1.0 / LSB_DTHETA_RAD   # exact: 2^33 counts per rad
_INV_DV = 1.0 / LSB_DV_MPS           # exact: 2^29 counts per m/s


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


_N = TypeVar("_N", int, float)


@dataclass(slots=True)
class _SampleFields(Generic[_N]):
    """The fields of one IMU sample, in counts (:class:`ImuCounts`) or physical units (:class:`ImuSample`)."""

    seq: int
    t_ns: int
    dtheta: tuple[_N, _N, _N]
    dv: tuple[_N, _N, _N]
    status: int


class ImuCounts(_SampleFields[int]):
    """One IMU sample at integer level, exactly as on the wire.

    Attributes:
        seq: 200 Hz sample counter, 0..65535, wrapping.
        t_ns: end of the integration interval, scenario time in ns, 0..2^48-1.
        dtheta: delta-angle counts (x, y, z body), int32, LSB 2^-33 rad.
        dv: delta-velocity counts (x, y, z body), int32, LSB 2^-29 m/s.
        status: status/BIT word, see :class:`ImuStatus`.
    """

    __slots__ = ()

    def to_sample(self) -> "ImuSample":
        """Scale counts to rad and m/s (exact: the LSBs are powers of two)."""
        return sample_of(self.seq, self.t_ns, *self.dtheta, *self.dv, self.status)


class ImuSample(_SampleFields[float]):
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

    __slots__ = ()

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

    @property
    def auth(self) -> int:
        """The classic framing's authenticator frame (``base + 6``, authenticated profile only)."""
        return self.filter_id + 6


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
        SignalLayout("AuthProfile", 288, 8, False, 1, "",
                     "authenticated profile (IMU_CAN_ICD.md section 6): 0 = none (bytes 36-47 all 0), "
                     "1 = AES-128-CMAC truncated to 64 bits, freshness = time tag and sequence"),
        SignalLayout("Mac", 320, 64, False, 1, "",
                     "profile 1: the first 8 bytes of the AES-128-CMAC, in byte order (read little-endian); "
                     "0 without a profile"),
        SignalLayout("Crc32", 480, 32, False, 1, "", "CRC-32 (ISO-HDLC) over bytes 0-59, the MAC included"),
    ),
    "CAN FD sample: one frame per 200 Hz sample; bytes 36-47 the optional authenticator, "
    "bytes 10-11, 37-39 and 48-59 reserved (sent 0)",
)

AUTH_FRAME = FrameLayout(
    "IMU_CA", 6, 8, False,
    (SignalLayout("Mac", 0, 64, False, 1, "",
                  "AES-128-CMAC of frames 0-5 truncated to 64 bits, in byte order (read little-endian)"),),
    "classic authenticator (optional profile 1, IMU_CAN_ICD.md section 6): sent right after frame 5",
)
"""The classic framing's authenticator frame at ``base + 6`` (only with the authenticated profile)."""

FRAMES: tuple[FrameLayout, ...] = CLASSIC_FRAMES + (FD_FRAME, AUTH_FRAME)
"""Every frame of the interface: classic frames 0..5, the FD frame, the classic authenticator frame."""
CLASSIC_LENGTHS = tuple(f.length for f in CLASSIC_FRAMES)
"""Payload bytes of classic frames 0..5: 8, 8, 8, 5, 5, 7."""
FD_LENGTH = FD_FRAME.length
"""Payload bytes of the FD frame: 64."""


def _byte(frame: FrameLayout, signal: str) -> int:
    """Byte offset of ``signal`` in ``frame`` (every field starts on a byte boundary)."""
    return next(s.start_bit for s in frame.signals if s.name == signal) // 8


# Byte packing matching FRAMES (a test checks the two agree bit for bit).
_FD_CRC_AT = _byte(FD_FRAME, "Crc32")        # 60: the CRC-32 covers bytes 0..59
_FD_BODY = struct.Struct("<HHIHH6i24x")      # bytes 0..59
_FD_CRC = struct.Struct("<I")                # bytes 60..63

_FD_AT = {name: _byte(FD_FRAME, name) for name in ("Seq", "GyroValid", "TimeTag", "DeltaThetaX")}
FD_DTYPE = np.dtype({"names": ["seq", "status", "t_lo", "t_hi", "counts", "crc"],
                     "formats": ["<u2", "<u2", "<u4", "<u2", ("<i4", (6,)), "<u4"],
                     "offsets": [_FD_AT["Seq"], _FD_AT["GyroValid"], _FD_AT["TimeTag"], _FD_AT["TimeTag"] + 4,
                                 _FD_AT["DeltaThetaX"], _FD_CRC_AT], "itemsize": FD_LENGTH})
"""numpy view of one FD payload: seq, status, time tag (ns) low 32 / high 16 bits, the six counts, CRC-32."""


def crc32(data: bytes) -> int:
    """CRC-32/ISO-HDLC (poly 0x04C11DB7 reflected, init and xorout 0xFFFFFFFF); check("123456789") = 0xCBF43926."""
    return zlib.crc32(data)


def crc16_ccitt_false(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xorout 0); check("123456789") = 0x29B1."""
    return binascii.crc_hqx(data, 0xFFFF)


def sample_of(seq: int, t_ns: int, a: int, b: int, c: int, d: int, e: int, f: int, status: int) -> ImuSample:
    """Counts to physical units: ``a, b, c`` delta-angle counts -> rad, ``d, e, f`` delta-velocity counts -> m/s.

    Exact (the LSBs are powers of two).  The one scaling every decoder uses.
    """
    return ImuSample(seq, t_ns, (a * LSB_DTHETA_RAD, b * LSB_DTHETA_RAD, c * LSB_DTHETA_RAD),
                     (d * LSB_DV_MPS, e * LSB_DV_MPS, f * LSB_DV_MPS), status)


def range_error(counts: ImuCounts, exc: Exception) -> ProtocolError:
    """The ``RANGE`` error an encoder raises for a sample whose fields do not fit the frame."""
    return ProtocolError(Reason.RANGE, f"IMU sample seq={counts.seq!r} t_ns={counts.t_ns!r} "
                                       f"does not fit the frame ({exc})")


# ---------------------------------------------------------------------------
# CAN FD: one 64-byte frame.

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
        raise range_error(counts, exc) from None
    return body + _FD_CRC.pack(zlib.crc32(body))


def fd_fields(data: bytes) -> tuple[int, ...]:
    """Check one 64-byte CAN FD payload; return (seq, t_ns, 3 delta-angle counts, 3 delta-velocity counts, status).

    Raises:
        ProtocolError: ``LENGTH`` unless exactly 64 bytes, ``CRC`` on a failed check.
    """
    if len(data) != FD_LENGTH:
        raise ProtocolError(Reason.LENGTH, f"IMU FD frame has {len(data)} bytes, expected 64")
    if zlib.crc32(data[:_FD_CRC_AT]) != _FD_CRC.unpack_from(data, _FD_CRC_AT)[0]:
        raise ProtocolError(Reason.CRC, "IMU FD frame CRC-32 mismatch")
    seq, status, tlo, thi, _, a, b, c, d, e, f = _FD_BODY.unpack_from(data)
    return seq, tlo | thi << 32, a, b, c, d, e, f, status


def decode_fd_counts(data: bytes) -> ImuCounts:
    """Unpack and check one 64-byte CAN FD payload (see :func:`fd_fields` for the errors)."""
    seq, t, a, b, c, d, e, f, status = fd_fields(data)
    return ImuCounts(seq, t, (a, b, c), (d, e, f), status)


def encode_fd(sample: ImuSample | ImuCounts) -> bytes:
    """Pack an :class:`ImuSample` (rounded to the nearest LSB) or :class:`ImuCounts` into the FD payload."""
    return encode_fd_counts(sample if isinstance(sample, ImuCounts) else sample.to_counts())


def decode_fd(data: bytes) -> ImuSample:
    """Decode one 64-byte CAN FD payload to physical units (rad, m/s); see :func:`fd_fields`."""
    return sample_of(*fd_fields(data))


def decode_fd_batch(blob: bytes, crc32_rows=None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Decode n concatenated 64-byte CAN FD payloads at once, the layout and CRC-32 of :func:`decode_fd`.

    Returns:
        (seq (n,) int64, status (n,) int64, t_ns (n,) int64 scenario time in ns,
        counts (n, 6) int64 in wire order: delta-angle x, y, z (LSB 2^-33 rad)
        then delta-velocity x, y, z (LSB 2^-29 m/s), crc_ok (n,) bool).  A row
        whose ``crc_ok`` is False failed its CRC-32: its fields are whatever
        its bytes say, and a receiver drops it.

    ``crc32_rows``: a function giving ``zlib.crc32`` of each row of an (n, k) uint8 array (replay passes
    the compiled :func:`services.recording.can_scan.crc32_rows`); by default ``zlib.crc32`` frame by frame.

    Raises:
        ProtocolError: ``LENGTH`` unless ``len(blob)`` is a multiple of 64.
    """
    if len(blob) % FD_LENGTH:
        raise ProtocolError(Reason.LENGTH, f"IMU FD batch has {len(blob)} bytes, not a multiple of 64")
    arr = np.frombuffer(blob, FD_DTYPE)
    if crc32_rows is not None:
        crc_ok = crc32_rows(np.frombuffer(blob, np.uint8).reshape(-1, FD_LENGTH)[:, :_FD_CRC_AT]) == arr["crc"]
    else:
        crc = zlib.crc32
        crc_ok = np.fromiter((crc(blob[i:i + _FD_CRC_AT]) for i in range(0, len(blob), FD_LENGTH)),
                             np.uint32, len(arr)) == arr["crc"]
    t_ns = arr["t_lo"].astype(np.int64) | arr["t_hi"].astype(np.int64) << 32
    return (arr["seq"].astype(np.int64), arr["status"].astype(np.int64), t_ns,
            arr["counts"].astype(np.int64), crc_ok)


# ---------------------------------------------------------------------------
# Names that moved out of this module, still reachable here (imported on first use).

_MOVED = {"encode_classic": "protocols.imu_can_classic", "encode_classic_counts": "protocols.imu_can_classic",
          "decode_classic_counts": "protocols.imu_can_classic", "ClassicReassembler": "protocols.imu_can_classic",
          "ImuEncoder": "protocols.imu_can_encoder",
          "classic_frame_bits": "protocols.can_bus_load", "fd_frame_bits": "protocols.can_bus_load",
          "bus_load": "protocols.can_bus_load", "dbc_text": "protocols.imu_can_dbc"}


def __getattr__(name: str):
    if name not in _MOVED:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = globals()[name] = getattr(importlib.import_module(_MOVED[name]), name)   # looked up once
    return value
