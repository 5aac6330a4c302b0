"""Recorded CAN frames read in compiled passes (numba): the fast path of replay's IMU decoding.

A one-hour recording holds 720,000 ``qhil.CanFrame`` documents (JSON, one a frame, see
:mod:`protocols.mcap_schemas`); replay needs two fields of each, the arbitration id and the base64
payload, and then the 64-byte FD payloads' CRC-32.  Done per document in Python (a regular
expression, ``binascii``, ``zlib``) that took about 5 s of a full-flight ``qhil replay --check``;
these passes take a fraction of a second over the recording's message columns
(:meth:`services.recording.store.Recording.data_of`).  Each one is held equal to its standard-library
counterpart by ``tests/test_input_gate.py``.  Used by :mod:`services.recording.recorded_inputs`.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

(_HEAD, _NSEC, _ARB, _IS_FD, _IS_EXT, _DLC, _DATA, _CHANNEL, _BRS, _TRUE, _FALSE, _END) = (
    np.frombuffer(text, np.uint8) for text in (
        b'{"timestamp":{"sec":', b',"nsec":', b'},"arbitration_id":', b',"is_fd":', b',"is_extended":', b',"dlc":',
        b',"data":"', b'","channel":"', b'","bitrate_switch":true}', b"true", b"false", b'"}'))
"""The literal parts of the recorder's CAN frame document, in the order :func:`fields` meets them."""

B64 = np.full(256, 255, np.uint8)
"""The base64 alphabet's values by character code (255: not in the alphabet; "=" is not)."""
B64[np.frombuffer(b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/", np.uint8)] = np.arange(64)
_IN_DATA = B64 != 255
_IN_DATA[ord("=")] = True
"""The characters the recorder's ``data`` field may hold: the alphabet and "="."""

_ARB_DIGITS = 18
"""An arbitration id of more digits (not a CAN id) leaves the document to the JSON parser."""


@njit(cache=True, inline="always")
def _lit(buf, pos, end, lit):
    """``pos`` past ``lit`` if ``buf[pos:]`` starts with it (within ``end``), else -1."""
    if pos < 0 or pos + len(lit) > end:
        return -1
    for k in range(len(lit)):
        if buf[pos + k] != lit[k]:
            return -1
    return pos + len(lit)


@njit(cache=True, inline="always")
def _digits(buf, pos, end):
    """``pos`` past one or more ASCII digits, else -1."""
    if pos < 0:
        return -1
    q = pos
    while q < end and 48 <= buf[q] <= 57:
        q += 1
    return q if q > pos else -1


@njit(cache=True, inline="always")
def _bool(buf, pos, end):
    q = _lit(buf, pos, end, _TRUE)
    return q if q >= 0 else _lit(buf, pos, end, _FALSE)


@njit(cache=True, parallel=True)
def fields(buf, starts, ends):
    """The arbitration id and the base64 text of each document ``buf[starts[i]:ends[i]]`` that is a
    data frame exactly as the recorder writes it::

        {"timestamp":{"sec":D,"nsec":D},"arbitration_id":D,"is_fd":B,"is_extended":B,"dlc":D,
         "data":"[A-Za-z0-9+/=]*","channel":"C"[,"bitrate_switch":true]}

    (D: ASCII digits, B: ``true`` or ``false``, C: any characters but a quote, a backslash and a newline;
    no spaces).  Returns (arbitration id int64, -1 for a
    document not in that form, which goes to the JSON parser; text start int64; text length int64).
    """
    n = len(starts)
    arb = np.full(n, -1, np.int64)
    at = np.zeros(n, np.int64)
    length = np.zeros(n, np.int64)
    for i in prange(n):
        e = ends[i]
        p = _digits(buf, _lit(buf, starts[i], e, _HEAD), e)
        p = _digits(buf, _lit(buf, p, e, _NSEC), e)
        a = _lit(buf, p, e, _ARB)
        p = _digits(buf, a, e)
        if p < 0 or p - a > _ARB_DIGITS:
            continue
        value = 0
        for k in range(a, p):
            value = value * 10 + (buf[k] - 48)
        p = _bool(buf, _lit(buf, p, e, _IS_FD), e)
        p = _bool(buf, _lit(buf, p, e, _IS_EXT), e)
        p = _digits(buf, _lit(buf, p, e, _DLC), e)
        d = _lit(buf, p, e, _DATA)
        if d < 0:
            continue
        q = d
        while q < e and _IN_DATA[buf[q]]:
            q += 1
        p = _lit(buf, q, e, _CHANNEL)
        if p < 0:
            continue
        while p < e and buf[p] != 34 and buf[p] != 92 and buf[p] != 10:  # " \ newline
            p += 1
        if _lit(buf, p, e, _END) != e and _lit(buf, p, e, _BRS) != e:
            continue
        arb[i] = value
        at[i] = d
        length[i] = q - d
    return arb, at, length


@njit(cache=True, parallel=True)
def fd_payloads(buf, at, size):
    """Base64 texts of ``size``-byte payloads (``size`` not a multiple of 3: the text ends in padding)
    decoded: ((n, size) uint8, ok (n,) bool).  Text i is the 4 * ceil(size / 3) characters at
    ``buf[at[i]:]``; it is ok when every character before the padding is in the alphabet and the padding
    is all "=" (the last character's unused low bits are ignored, as ``binascii.a2b_base64`` does).
    A row that is not ok is zeros."""
    n = len(at)
    full = size // 3
    pad = 3 - size % 3
    out = np.zeros((n, size), np.uint8)
    ok = np.ones(n, np.bool_)
    for i in prange(n):
        p = at[i]
        for g in range(full + 1):
            chars = 4 if g < full else 4 - pad
            v = np.uint32(0)
            for k in range(chars):
                c = B64[buf[p + 4 * g + k]]
                if c == 255:
                    ok[i] = False
                v = v << np.uint32(6) | np.uint32(c)
            if g < full:
                out[i, 3 * g] = (v >> np.uint32(16)) & np.uint32(255)
                out[i, 3 * g + 1] = (v >> np.uint32(8)) & np.uint32(255)
                out[i, 3 * g + 2] = v & np.uint32(255)
            else:
                v = v << np.uint32(6 * pad)
                for k in range(3 - pad):
                    out[i, 3 * g + k] = (v >> np.uint32(16 - 8 * k)) & np.uint32(255)
                for k in range(pad):
                    if buf[p + 4 * g + 4 - pad + k] != 61:  # "="
                        ok[i] = False
        if not ok[i]:
            out[i, :] = 0
    return out, ok


def _crc_table() -> np.ndarray:
    table = np.zeros(256, np.uint32)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0xEDB88320 if c & 1 else c >> 1
        table[i] = c
    return table


_CRC32 = _crc_table()
"""CRC-32 (IEEE 802.3, reflected polynomial 0xEDB88320: ``zlib.crc32``'s) by byte."""


@njit(cache=True, parallel=True)
def crc32_rows(rows):
    """``zlib.crc32`` of each row of ``rows`` ((n, k) uint8): (n,) uint32."""
    n, k = rows.shape
    out = np.empty(n, np.uint32)
    for i in prange(n):
        c = np.uint32(0xFFFFFFFF)
        for j in range(k):
            c = _CRC32[(c ^ rows[i, j]) & np.uint32(255)] ^ (c >> np.uint32(8))
        out[i] = c ^ np.uint32(0xFFFFFFFF)
    return out
