"""The records inside one decompressed MCAP chunk, indexed in one compiled pass (numba).

A chunk's records are ``opcode (u8), length (u64 LE), body`` one after the other
(MCAP spec, "Chunk"); a Message body starts ``channel_id (u16), sequence (u32),
log_time (u64), publish_time (u64)`` and its data follow.  Walking them in Python
costs about 5 us a record, which for a one-hour recording (a million messages)
was a third of ``qhil replay --check``; this pass does it in compiled code and
leaves Python one slice per message.  Used by :func:`services.recording.store.read`.
"""
from __future__ import annotations

import numpy as np
from numba import njit

MESSAGE_OPCODE = 0x05
MESSAGE_HEAD = 22
"""Bytes of a Message body before its data: channel id, sequence, log time, publish time."""


@njit(cache=True, nogil=True, inline="always")
def _u64(buf, at):
    v = np.uint64(0)
    for k in range(8):
        v |= np.uint64(buf[at + k]) << np.uint64(8 * k)
    return v


@njit(cache=True, nogil=True)
def scan(buf):
    """Index the records of a decompressed chunk ``buf`` (uint8 array).

    Returns (ops uint8, body starts int64, body lengths int64, channel ids int64,
    log times uint64, publish times uint64, stop int64): one entry per whole record,
    the last four filled for Message records only (zero for others); ``stop`` is
    the offset where the walk ended: ``len(buf)`` unless the last record overruns
    the buffer (a damaged chunk) or a Message is shorter than its header.
    """
    n = len(buf)
    count = 0
    pos = 0
    while pos + 9 <= n:
        length = _u64(buf, pos + 1)
        if length > np.uint64(n - pos - 9):
            break
        if buf[pos] == MESSAGE_OPCODE and length < MESSAGE_HEAD:
            break
        count += 1
        pos += 9 + np.int64(length)
    ops = np.empty(count, np.uint8)
    starts = np.empty(count, np.int64)
    lengths = np.empty(count, np.int64)
    cid = np.zeros(count, np.int64)
    log_t = np.zeros(count, np.uint64)
    pub_t = np.zeros(count, np.uint64)
    pos = 0
    for i in range(count):
        op = buf[pos]
        length = np.int64(_u64(buf, pos + 1))
        body = pos + 9
        ops[i] = op
        starts[i] = body
        lengths[i] = length
        if op == MESSAGE_OPCODE:
            cid[i] = np.int64(buf[body]) | np.int64(buf[body + 1]) << 8
            log_t[i] = _u64(buf, body + 6)
            pub_t[i] = _u64(buf, body + 14)
        pos = body + length
    return ops, starts, lengths, cid, log_t, pub_t, pos


@njit(cache=True, nogil=True)
def gather(buf, starts, ends):
    """The byte ranges ``buf[starts[i]:ends[i]]`` one after the other: (bytes uint8, offsets int64 (n + 1,):
    range i is at ``offsets[i]:offsets[i + 1]``).  What a reader keeps of a chunk when it keeps some channels."""
    n = len(starts)
    offsets = np.empty(n + 1, np.int64)
    pos = 0
    for i in range(n):
        offsets[i] = pos
        pos += ends[i] - starts[i]
    offsets[n] = pos
    out = np.empty(pos, np.uint8)
    for i in range(n):
        out[offsets[i]:offsets[i + 1]] = buf[starts[i]:ends[i]]
    return out, offsets
