"""The authenticated profile of the IMU CAN interface, in the manner of AUTOSAR SecOC (no I/O).

``protocols/IMU_CAN_ICD.md`` section 6 is the definition; this module is it in code.  Profile 1:

* **MAC**: AES-128-CMAC (NIST SP 800-38B, RFC 4493) truncated to its first 64 bits
  (:data:`MAC_BYTES` = 8, the most significant bytes, as SecOC truncates) over

      DataId (uint16, big-endian) || AuthenticPDU || FreshnessValue (uint64, big-endian)

  where DataId is the CAN identifier of the frame that carries the MAC (FD: ``base + 8``;
  classic: ``base + 6``), AuthenticPDU is FD bytes 0..39 (the sample, the reserved bytes 10-11,
  the profile byte 36 = 1 and the reserved bytes 37-39) or, classic, the 41 bytes of frames 0..5
  (CRC-16 included), and the FreshnessValue is ``time_tag_ns * 2^16 + seq``: the sample's 48-bit
  time tag and 16-bit counter, both already in the frame, so no freshness bits are added to it.
* **FD**: byte 36 = :data:`PROFILE` (1), bytes 40..47 the MAC; the CRC-32 still covers bytes
  0..59, so it covers the MAC too: a frame corrupted on the bus fails its CRC (counted ``crc``), and
  only a frame with a valid CRC reaches the MAC check (so ``mac`` counts forgeries, not noise).
* **Classic**: one extra 8-byte frame at ``base + 6`` (``IMU_CA``), the MAC alone, sent right
  after frame 5; the CRC-16 of frames 0..5 is unchanged.

The key is 16 bytes (:func:`parse_can_auth_key`: a file of 32 hex digits or 16 raw bytes, as
MAVLink signing's key file).  Without a key nothing here is used and the frames are byte for
byte those of the unauthenticated interface.
"""

from __future__ import annotations

import string
import struct
import zlib

from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

from protocols.errors import ProtocolError, Reason

__all__ = ["PROFILE", "KEY_BYTES", "MAC_BYTES", "FD_PROFILE_AT", "FD_MAC_AT", "AUTH_OK", "AUTH_NONE", "AUTH_BAD",
           "parse_can_auth_key", "CanAuthKey", "freshness", "sign_fd", "verify_fd", "fd_profile",
           "classic_auth_frame", "verify_classic"]

PROFILE = 1
"""The FD frame's byte 36 under profile 1 (0: unauthenticated)."""
KEY_BYTES = 16
"""AES-128 key length in bytes."""
MAC_BYTES = 8
"""Truncated MAC length in bytes (64 bits, both framings)."""
FD_PROFILE_AT = 36
"""Byte offset of the FD frame's AuthProfile."""
FD_MAC_AT = 40
"""Byte offset of the FD frame's MAC (bytes 40..47)."""
_FD_PDU_END = 40          # the AuthenticPDU is FD bytes 0..39
_FD_CRC_AT = 60
_FD_LENGTH = 64
_CLASSIC_BYTES = 41

AUTH_OK = "ok"
"""A frame whose MAC verifies."""
AUTH_NONE = "unauthenticated"
"""A frame without an authenticator (FD profile 0, or classic frames 0..5 with no frame at base + 6)."""
AUTH_BAD = "mac"
"""A frame whose authenticator does not verify (forged, or another key)."""

_HEX = set(string.hexdigits.encode())
_WHITESPACE = set(b" \t\r\n")


def parse_can_auth_key(data: bytes | str) -> bytes:
    """The 16-byte AES-128 key from a key file's contents: 32 hexadecimal digits (surrounding
    whitespace ignored) or exactly 16 raw bytes.

    Raises:
        ProtocolError: ``VALUE`` with what was found instead (also for a key of all zeros, a placeholder).
    """
    if isinstance(data, str):
        data = data.encode("utf-8")
    if not isinstance(data, (bytes, bytearray)):
        raise ProtocolError(Reason.VALUE, f"CAN authentication key must be bytes, got {type(data).__name__}")
    data = bytes(data)
    text = data.strip()
    if len(text) == 2 * KEY_BYTES and all(b in _HEX for b in text):
        key = bytes.fromhex(text.decode("ascii"))
    elif len(data) == KEY_BYTES:
        if all(b in _HEX or b in _WHITESPACE for b in data):
            raise ProtocolError(Reason.VALUE, "key file holds 16 hex characters (an 8-byte key); AES-128 needs "
                                              "16 bytes: 32 hex digits or 16 raw bytes")
        key = data
    elif text and all(b in _HEX for b in text):
        mavlink = " (MAVLink signing's key length)" if len(text) == 64 else ""
        raise ProtocolError(Reason.VALUE, f"key file holds {len(text)} hexadecimal digits{mavlink}; an AES-128 "
                                          "key is 32 hexadecimal digits (16 bytes)")
    else:
        raise ProtocolError(Reason.VALUE, f"key file holds {len(data)} bytes; expected 32 hexadecimal digits "
                                          "or exactly 16 raw bytes (an AES-128 key)")
    if not any(key):
        raise ProtocolError(Reason.VALUE, "key file holds a key of all zeros: generate a secret one, e.g. "
                                          "python -c \"import os; print(os.urandom(16).hex())\"")
    return key


class CanAuthKey:
    """One AES-128 key and its CMAC: :meth:`mac` is the truncated tag of ``DataId || pdu || FV``."""

    __slots__ = ("_base",)

    def __init__(self, key: bytes) -> None:
        if not isinstance(key, (bytes, bytearray)) or len(key) != KEY_BYTES:
            raise ProtocolError(Reason.VALUE, f"AES-128 key must be {KEY_BYTES} bytes")
        self._base = cmac.CMAC(algorithms.AES(bytes(key)))

    def cmac(self, message: bytes) -> bytes:
        """The full 16-byte AES-128-CMAC of ``message``."""
        c = self._base.copy()
        c.update(message)
        return c.finalize()

    def mac(self, data_id: int, pdu: bytes, fv: int) -> bytes:
        """The :data:`MAC_BYTES`-byte truncated CMAC of ``DataId (u16 BE) || pdu || FV (u64 BE)``."""
        c = self._base.copy()
        c.update(b"".join((data_id.to_bytes(2, "big"), pdu, fv.to_bytes(8, "big"))))
        return c.finalize()[:MAC_BYTES]


def freshness(seq: int, t_ns: int) -> int:
    """The freshness value of a sample: ``t_ns * 2^16 + seq`` (48-bit time tag ns, 16-bit counter)."""
    return (t_ns << 16) | seq


_FD_HEAD = struct.Struct("<HHIH")   # seq, status, time tag low 32, high 16


def _fd_fv(data: bytes) -> int:
    seq, _, tlo, thi = _FD_HEAD.unpack_from(data)
    return freshness(seq, tlo | thi << 32)


def fd_profile(data: bytes) -> int:
    """The AuthProfile byte of a 64-byte FD payload (0: unauthenticated)."""
    return data[FD_PROFILE_AT]


def sign_fd(key: CanAuthKey, can_id: int, data: bytes) -> bytes:
    """An unauthenticated 64-byte FD payload (:func:`protocols.imu_can.encode_fd_counts`) made
    profile 1: byte 36 = 1, the MAC in bytes 40..47, the CRC-32 over bytes 0..59 recomputed."""
    if len(data) != _FD_LENGTH:
        raise ProtocolError(Reason.LENGTH, f"IMU FD frame has {len(data)} bytes, expected 64")
    pdu = data[:FD_PROFILE_AT] + bytes((PROFILE, 0, 0, 0))
    body = pdu + key.mac(can_id, pdu, _fd_fv(data)) + data[FD_MAC_AT + MAC_BYTES:_FD_CRC_AT]
    return body + zlib.crc32(body).to_bytes(4, "little")


def verify_fd(key: CanAuthKey, can_id: int, data: bytes) -> str:
    """:data:`AUTH_OK`, :data:`AUTH_NONE` (profile 0) or :data:`AUTH_BAD` for a 64-byte FD payload
    whose CRC-32 has already been checked.  A profile other than 1 is :data:`AUTH_BAD`."""
    profile = data[FD_PROFILE_AT]
    if profile == 0:
        return AUTH_NONE
    if profile != PROFILE:
        return AUTH_BAD
    tag = key.mac(can_id, data[:_FD_PDU_END], _fd_fv(data))
    return AUTH_OK if tag == data[FD_MAC_AT:FD_MAC_AT + MAC_BYTES] else AUTH_BAD


def _classic_fv(raw: bytes) -> int:
    # frame 0: seq u16 at 0; frame 1 bytes 13..15 time tag bits 0..23; frame 2 bytes 21..23 bits 24..47
    t = raw[13] | raw[14] << 8 | raw[15] << 16 | raw[21] << 24 | raw[22] << 32 | raw[23] << 40
    return freshness(raw[0] | raw[1] << 8, t)


def classic_auth_frame(key: CanAuthKey, base_id: int, frames: list[tuple[int, bytes]]) -> tuple[int, bytes]:
    """The authenticator frame ``(base + 6, 8-byte MAC)`` for the six classic frames of one sample
    (:func:`protocols.imu_can_classic.encode_classic_counts`), sent after them."""
    raw = b"".join(d for _, d in frames)
    if len(raw) != _CLASSIC_BYTES:
        raise ProtocolError(Reason.LENGTH, f"classic IMU sample has {len(raw)} bytes, expected 41")
    return base_id + 6, key.mac(base_id + 6, raw, _classic_fv(raw))


def verify_classic(key: CanAuthKey, base_id: int, raw: bytes, mac: bytes | None) -> str:
    """:data:`AUTH_OK`, :data:`AUTH_NONE` (``mac`` None: no authenticator frame) or :data:`AUTH_BAD`
    for the 41 bytes of frames 0..5 of a sample that passed its CRC-16 and the 8-byte authenticator."""
    if mac is None:
        return AUTH_NONE
    if len(mac) != MAC_BYTES:
        return AUTH_BAD
    return AUTH_OK if key.mac(base_id + 6, raw, _classic_fv(raw)) == bytes(mac) else AUTH_BAD
