"""MCAP files of qhil recordings: the writer the recorder uses, and the reader everything else uses.

A qhil recording is one MCAP file (zstd chunks) with these channels (all
``json`` messages with ``jsonschema`` schemas from :mod:`protocols.mcap_schemas`):

    /can/<bus>                 qhil.CanFrame            every frame on that CAN bus, as received
    qhil/<vehicle>/...         qhil.<Message>           every Zenoh sample under ``qhil/**`` that
                                                        decodes with its key's schema (key = topic)
    /zenoh/raw/qhil/...        qhil.ZenohSample         any other Zenoh sample (clock messages,
                                                        payloads that fail to decode), raw bytes
    /mavlink                   qhil.MavlinkPacket       the navigator's MAVLink packets
    /nav/location              foxglove.LocationFix     each NavSolution, for Foxglove's map
    /truth/location            foxglove.LocationFix     each TruthSample, if truth is published
    /imu/<bus>                 qhil.ImuSample           each IMU sample decoded from that bus's frames
                                                        (rates rad/s, specific force m/s^2, body FRD)
    /log                       foxglove.Log             the navigator's status lines and warnings
    /nav/error                 qhil.NavError            horizontal error of the solution against the
                                                        truth, beside its 1-sigma, if truth is published

Times: every message has two, its source time (scenario ns: the message's
own time tag, see :mod:`services.recorder` for how each bus's is found) and
its receipt time (wall clock at the recorder, ns since the Unix epoch).  The
``qhil`` metadata's ``log_time`` says which is the MCAP log time:
``scenario`` (the default since issue 13: Foxglove and PlotJuggler play by log
time, so a 120 s flight spans 120 s however fast it ran; publish time is then
the receipt wall clock) or ``receipt`` (``--log-time receipt``, and every
recording made before, which has no ``log_time`` entry: log time the receipt
wall clock, publish time the source time).  :attr:`Recording.source_at` and
:attr:`Recording.receipt_at` index the message tuples accordingly.
Channel metadata holds ``zenoh_key``/``zenoh_encoding`` for Zenoh channels
and ``can_bus`` for CAN channels, so a replayer can put each message back.

File metadata (MCAP Metadata records, written first so a crash keeps them):
``qhil`` (version, vehicle, seed, speed, duration_s, rate_hz, framing,
expect, faults, started_wall_ns, ...) and ``scenario`` (``toml``: the whole
scenario as TOML, see :func:`hil.scenario.dumps`; ``name``).

Reading goes through :class:`mcap.stream_reader.StreamReader` only (no
seeking, no summary), so a finished file and a file salvaged by
:func:`copy_records` after a crash read the same way.
"""
from __future__ import annotations

import json
import logging
import os
import struct
import zlib
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.exceptions import EndOfFile
from mcap.records import Attachment, Channel, Chunk, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from protocols import mcap_schemas as ms

_log = logging.getLogger("qhil.recording")

TOPIC_NAV_LOCATION = "/nav/location"
TOPIC_TRUTH_LOCATION = "/truth/location"
TOPIC_MAVLINK = "/mavlink"
TOPIC_LOG = "/log"
"""``foxglove.Log``: status lines and warnings (the live view's topic, :data:`services.foxglove_view.TOPIC_LOG`)."""
TOPIC_NAV_ERROR = "/nav/error"
"""``qhil.NavError``: the solution's horizontal error against the truth (live view and recordings)."""
RAW_ZENOH_PREFIX = "/zenoh/raw/"
LOG_TIMES = ("scenario", "receipt")
"""What a recording's MCAP log time is (metadata ``qhil``/``log_time``); the publish time is the other."""
DEFAULT_LOG_TIME = "scenario"
LEGACY_LOG_TIME = "receipt"
"""The convention of a recording whose metadata does not say (every recording made before issue 13)."""


def imu_topic(bus: str) -> str:
    """``/imu/<bus>``: the decoded IMU samples of a CAN bus."""
    return f"/imu/{bus}"


def log_time_of(meta: dict[str, str] | None) -> str:
    """The log-time convention named by a recording's ``qhil`` metadata (absent: :data:`LEGACY_LOG_TIME`)."""
    value = (meta or {}).get("log_time", LEGACY_LOG_TIME)
    if value not in LOG_TIMES:
        raise ValueError(f"recording metadata log_time={value!r}: expected one of {', '.join(LOG_TIMES)}")
    return value


def can_topic(bus: str) -> str:
    """``/can/<bus>``."""
    return f"/can/{bus}"


class RecordingWriter:
    """An MCAP writer that registers qhil schemas and channels on first use.

    Args:
        stream: a binary file opened for writing.
        chunk_size: bytes of messages per chunk before it is closed (also
            closed by :meth:`flush`).
        compression: "zstd", "lz4" or "none".
        log_time: what :meth:`add_timed` makes the MCAP log time, "scenario" or "receipt".
    """

    def __init__(self, stream, chunk_size: int = 512 * 1024, compression: str = "zstd",
                 log_time: str = DEFAULT_LOG_TIME):
        if log_time not in LOG_TIMES:
            raise ValueError(f"--log-time must be one of {', '.join(LOG_TIMES)}, not {log_time!r}")
        self.log_time = log_time
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self.stream = stream
        self.writer = Writer(stream, chunk_size=chunk_size, compression=comp)
        self.writer.start(profile="", library="qhil")
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._seq: dict[int, int] = {}
        self.count = 0

    def channel(self, topic: str, schema: str, metadata: dict[str, str] | None = None) -> int:
        """The channel id of (topic, schema), registered now if new."""
        cid = self._channels.get((topic, schema))
        if cid is None:
            sid = self._schemas.get(schema)
            if sid is None:
                encoding, data = ms.SCHEMAS[schema]
                sid = self._schemas[schema] = self.writer.register_schema(schema, encoding, data)
            cid = self.writer.register_channel(topic, ms.MESSAGE_ENCODING, sid, metadata or {})
            self._channels[(topic, schema)] = cid
            self._seq[cid] = 0
        return cid

    def add(self, channel_id: int, log_ns: int, publish_ns: int, data: bytes) -> None:
        """One message: MCAP log time and publish time in ns (see :meth:`add_timed`)."""
        seq = self._seq[channel_id]
        self._seq[channel_id] = seq + 1
        self.writer.add_message(channel_id, log_time=log_ns, data=data, publish_time=publish_ns, sequence=seq)
        self.count += 1

    def add_timed(self, channel_id: int, receipt_ns: int, source_ns: int, data: bytes) -> None:
        """One message by its receipt time (wall clock, ns) and source time (scenario ns), stored as
        :attr:`log_time` says ("scenario": log time = source time, publish time = receipt time;
        "receipt": the other way round)."""
        if self.log_time == "scenario":
            self.add(channel_id, source_ns, receipt_ns, data)
        else:
            self.add(channel_id, receipt_ns, source_ns, data)

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self.writer.add_metadata(name, data)

    def flush(self) -> None:
        """Close the open chunk and push it to the file (what a SIGKILL afterwards cannot lose)."""
        self.writer.flush()

    def finish(self) -> None:
        self.writer.finish()
        self.stream.flush()


MCAP_MAGIC = b"\x89MCAP0\r\n"


def check_readable(path: str | Path, what: str = "recording") -> Path:
    """``path`` is an existing, non-empty file that starts with the MCAP magic; else one-line ValueError."""
    p = Path(path)
    if not p.exists():
        raise ValueError(f"{what} {p}: no such file")
    if p.is_dir():
        raise ValueError(f"{what} {p}: is a directory, not an MCAP file")
    try:
        with open(p, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise ValueError(f"{what} {p}: cannot read: {exc.strerror}") from None
    if not head:
        raise ValueError(f"{what} {p}: empty file, not an MCAP recording")
    if head != MCAP_MAGIC:
        raise ValueError(f"{what} {p}: not an MCAP file (it does not start with the MCAP magic bytes)")
    return p


def check_output_file(path: str | Path, option: str, make_parents: bool = False) -> Path:
    """``path`` can be written as a file: not a directory or a special file, in an existing directory where a
    file can be created (probed, so /proc and read-only places are refused); else one-line ValueError.
    ``make_parents``: the writer creates missing directories (the recorder does), so a missing parent is
    fine when it can be made (:func:`check_output_dir`'s rule; nothing is created here)."""
    p = Path(path)
    if not str(path):
        raise ValueError(f"{option} '': give a file name")
    if p.is_dir():
        raise ValueError(f"{option} {p}: is a directory; give a file name")
    if p.exists() and not p.is_file():
        raise ValueError(f"{option} {p}: exists and is not a regular file")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        if make_parents and not parent.exists():
            check_output_dir(parent, option)
            return p
        raise ValueError(f"{option} {p}: directory {parent} does not exist")
    _probe_writable(parent, f".{p.name}.{os.getpid()}.probe", option, p)
    return p


def _probe_writable(directory: Path, probe_name: str, option: str, p: Path) -> None:
    """Create and remove a probe file in ``directory``; one-line ValueError naming ``option`` if it cannot."""
    probe = directory / probe_name
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        os.unlink(probe)
    except OSError as exc:
        raise ValueError(f"{option} {p}: cannot write in {directory}: {exc.strerror}") from None


def check_output_dir(path: str | Path, option: str) -> Path:
    """``path`` is a directory that files can be written in, or can be made one (its nearest existing
    ancestor is a writable directory; probed, nothing is created); else one-line ValueError."""
    p = Path(path)
    if not str(path):
        raise ValueError(f"{option} '': give a directory")
    if p.exists() and not p.is_dir():
        raise ValueError(f"{option} {p}: exists and is not a directory")
    base = p.absolute()
    while not base.exists():
        base = base.parent
    if not base.is_dir():
        raise ValueError(f"{option} {p}: {base} is not a directory")
    _probe_writable(base, f".qhil.{os.getpid()}.probe", option, p)
    return p


@dataclass
class Damage:
    """A part of a recording that could not be read.  ``kind``: "chunk" (a chunk whose data fail their CRC or
    do not decompress: ``messages`` it held, from its message index, None if unknown; its log-time span) or
    "tail" (the file cannot be read on from byte ``offset``: a recorder killed mid-write, or damaged framing)."""
    kind: str
    index: int
    offset: int
    start_ns: int = 0
    end_ns: int = 0
    messages: int | None = None
    reason: str = ""

    def text(self, first_ns: int | None = None) -> str:
        if self.kind == "tail":
            return f"unreadable from byte {self.offset} on ({self.reason})"
        span = (f"log time +{(self.start_ns - first_ns) * 1e-9:.3f} s to +{(self.end_ns - first_ns) * 1e-9:.3f} s"
                if first_ns is not None else f"log time {self.start_ns} to {self.end_ns} ns")
        n = "an unknown number of" if self.messages is None else str(self.messages)
        return f"chunk {self.index} at byte {self.offset} ({span}) is damaged ({self.reason}): {n} messages skipped"


class _DamageLog:
    """Bookkeeping while a file is walked: damaged chunks, the message index records that follow them."""

    def __init__(self):
        self.found: list[Damage] = []
        self.chunks = 0
        self._open: Damage | None = None
        self.first_ns: int | None = None

    def chunk(self, chunk: Chunk) -> None:
        self.chunks += 1
        self._open = None
        if chunk.message_start_time and (self.first_ns is None or chunk.message_start_time < self.first_ns):
            self.first_ns = chunk.message_start_time

    def failed(self, chunk: Chunk, offset: int, exc: Exception) -> None:
        reason = "CRC mismatch" if "crc" in str(exc).lower() else f"{type(exc).__name__}: {exc}"
        self._open = Damage("chunk", self.chunks, offset, chunk.message_start_time, chunk.message_end_time,
                            None, reason)
        self.found.append(self._open)

    def other(self, r) -> None:
        """A record after a chunk: its message index records count what a damaged chunk held."""
        if isinstance(r, (MessageIndex, _IndexCount)):
            if self._open is not None:
                self._open.messages = (self._open.messages or 0) + (
                    r.entries if isinstance(r, _IndexCount) else len(r.records))
        else:
            self._open = None

    def stopped(self, offset: int, exc: Exception, size: int) -> None:
        if isinstance(exc, CRCValidationError) and self.found:
            return  # the data section's CRC fails because of a chunk already reported
        if offset >= size:
            return
        why = "data section CRC mismatch" if isinstance(exc, CRCValidationError) else \
            (f"the file ends mid-record, {size - offset} bytes left" if isinstance(exc, EndOfFile)
             else f"{type(exc).__name__}: {exc}")
        self.found.append(Damage("tail", self.chunks, offset, reason=why))

    @property
    def skipped(self) -> int:
        return sum(d.messages or 0 for d in self.found)


@dataclass(frozen=True)
class _IndexCount:
    """A message index record, counted and not parsed: its channel and number of entries."""
    channel_id: int
    entries: int


class _CountingStreamReader(StreamReader):
    """mcap's StreamReader, except that message index records are counted, not parsed into (time, offset)
    pairs: a one-hour recording holds a million entries, which took seconds in Python, and only their
    number is used (what a damaged chunk held).  The bytes are read all the same (CRC and offsets kept)."""

    def _read_record(self, opcode: int, length: int):
        if opcode == Opcode.MESSAGE_INDEX and length >= 6:
            body = self._stream.read(length)
            return _IndexCount(int.from_bytes(body[:2], "little"), (int.from_bytes(body[2:6], "little")) // 16)
        return super()._read_record(opcode, length)


def _walk(path: str | Path, log: _DamageLog, count_indexes: bool = False) -> Iterator:
    """Every record of an MCAP file (chunks as Chunk records), via the non-seeking StreamReader, with the
    byte offset each starts at; a read error ends the walk and is logged (a truncated tail or damage).
    ``count_indexes``: message index records come as :class:`_IndexCount` (for readers that need no more)."""
    size = Path(path).stat().st_size
    with open(path, "rb") as f:
        reader = (_CountingStreamReader if count_indexes else StreamReader)(f, skip_magic=False, emit_chunks=True,
                                                                            validate_crcs=True)
        stream = reader._stream  # its byte count: where each record starts (for the damage report)
        it = iter(reader.records)
        while True:
            at = stream.count
            try:
                r = next(it)
            except StopIteration:
                return
            except Exception as exc:
                resumed = _resync(f, at, log) if at < size else []
                if not resumed:
                    log.stopped(at, exc, size)
                    return
                yield from resumed
                return
            yield at, r


def _resync(f, at: int, log: _DamageLog) -> list:
    """After the record framing broke at byte ``at`` of a finished file: the chunks from there on, found
    through the summary's chunk index (the format's way to seek); one that cannot be read is logged as
    damage with its time span and the message count of its message index.  [] if the file has no
    readable summary (an unfinished recording: what follows ``at`` is lost)."""
    from mcap.reader import SeekingReader
    try:
        f.seek(0)
        summary = SeekingReader(f).get_summary()
    except Exception:
        return []
    if summary is None or not summary.chunk_indexes:
        return []
    out = []
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        if ci.chunk_start_offset + ci.chunk_length <= at:
            continue  # read before the break
        try:
            f.seek(ci.chunk_start_offset)
            head = f.read(9)
            if head[0] != Opcode.CHUNK:
                raise ValueError("no chunk record where the chunk index points")
            chunk = Chunk.read(ReadDataStream(BytesIO(f.read(struct.unpack_from("<Q", head, 1)[0]))))
            if chunk.compression and chunk.compression not in ("zstd", "lz4"):
                raise ValueError(f"compression {chunk.compression!r}")
            out.append((ci.chunk_start_offset, chunk))
        except Exception as exc:
            n = 0
            try:
                for off in ci.message_index_offsets.values():
                    f.seek(off)
                    head = f.read(9)
                    n += len(MessageIndex.read(ReadDataStream(BytesIO(f.read(struct.unpack_from("<Q", head, 1)[0]))))
                             .records)
            except Exception:
                n = None
            log.chunks += 1
            log.found.append(Damage("chunk", log.chunks, ci.chunk_start_offset, ci.message_start_time,
                                    ci.message_end_time, n, f"record framing damaged ({type(exc).__name__})"))
    for mi in summary.metadata_indexes or []:  # metadata written after the break (e.g. a blessing's record)
        if mi.offset > at:
            try:
                f.seek(mi.offset)
                head = f.read(9)
                out.append((mi.offset, Metadata.read(ReadDataStream(BytesIO(f.read(struct.unpack_from("<Q", head,
                                                                                                     1)[0]))))))
            except Exception:
                pass
    return sorted(out, key=lambda x: x[0])


def _report(path, log: _DamageLog) -> None:
    for d in log.found:
        if d.kind == "chunk":
            _log.warning("%s: %s", path, d.text(log.first_ns))


def iter_records(path: str | Path, tolerate_truncation: bool = True, damage: list | None = None) -> Iterator:
    """Every record of an MCAP file in order, chunks opened, via the non-seeking StreamReader.

    With ``tolerate_truncation`` a file that ends mid-record (a recorder killed
    before ``finish``) yields everything up to its last complete record;
    records inside a chunk come only once the whole chunk is on disk.  A chunk
    whose data fail their CRC (or do not decompress) is skipped and the walk
    goes on past it (the record framing is intact): each is appended to
    ``damage`` as a :class:`Damage` and logged as a warning.
    """
    log = _DamageLog()
    for at, r in _walk(path, log):
        if isinstance(r, Chunk):
            log.chunk(r)
            try:
                inner = breakup_chunk(r, validate_crc=True)
            except Exception as exc:
                log.failed(r, at, exc)
                continue
            yield from inner
        else:
            log.other(r)
            yield r
    if damage is not None:
        damage.extend(log.found)
    _report(path, log)
    if not tolerate_truncation and any(d.kind == "tail" for d in log.found):
        raise ValueError(f"{path}: {[d for d in log.found if d.kind == 'tail'][0].text()}")


@dataclass
class ChannelInfo:
    """A channel as read back: topic, schema name, metadata."""
    id: int
    topic: str
    schema: str
    metadata: dict[str, str]


@dataclass
class Recording:
    """A recording read into memory: metadata and messages in file (receipt) order.

    ``messages`` holds (channel id, log_time ns, publish_time ns, data bytes), as in the file; which of
    the two times is the source time: :attr:`source_at`.
    """
    path: str
    first_log_ns: int | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    channels: dict[int, ChannelInfo] = field(default_factory=dict)
    messages: list[tuple[int, int, int, bytes]] = field(default_factory=list)
    damaged: list[Damage] = field(default_factory=list)
    """Chunks skipped because their data fail the CRC, and where reading stopped if the file ends early."""

    @property
    def log_time(self) -> str:
        """What the MCAP log time is: "scenario" or "receipt" (metadata ``qhil``/``log_time``; see the module
        docstring)."""
        return log_time_of(self.metadata.get("qhil"))

    @property
    def source_at(self) -> int:
        """Index of the source time (scenario ns) in a message tuple: 1 (log time) or 2 (publish time)."""
        return 1 if self.log_time == "scenario" else 2

    @property
    def receipt_at(self) -> int:
        """Index of the receipt time (wall-clock ns at the recorder) in a message tuple: 2 or 1."""
        return 3 - self.source_at

    @property
    def skipped(self) -> int:
        """Messages in damaged chunks (per their message indexes)."""
        return sum(d.messages or 0 for d in self.damaged if d.kind == "chunk")

    def topics(self) -> dict[str, int]:
        """Message count per topic."""
        out: dict[str, int] = {}
        for cid, *_ in self.messages:
            t = self.channels[cid].topic
            out[t] = out.get(t, 0) + 1
        return out

    def in_file_order(self, ids) -> list[tuple[int, int, int, bytes]]:
        """The messages of the channels ``ids``, in file order (a one-hour recording holds a million
        messages: the messages' positions by channel are found once and kept, not searched per call)."""
        if getattr(self, "_index_len", -1) != len(self.messages):
            cids = np.fromiter((m[0] for m in self.messages), np.int64, len(self.messages))
            order = np.argsort(cids, kind="stable")
            bounds = np.flatnonzero(np.diff(cids[order])) + 1
            self._index = {int(cids[g[0]]): g for g in np.split(order, bounds) if len(g)}
            self._index_len = len(self.messages)
        groups = [self._index[c] for c in ids if c in self._index]
        if not groups:
            return []
        at = np.sort(np.concatenate(groups)) if len(groups) > 1 else groups[0]
        return list(map(self.messages.__getitem__, at.tolist()))

    def of_schema(self, schema: str) -> list[tuple[ChannelInfo, int, int, bytes]]:
        """(channel, log_time, publish_time, data) of every message whose channel has ``schema``."""
        ids = {c.id for c in self.channels.values() if c.schema == schema}
        return [(self.channels[c], lt, pt, d) for c, lt, pt, d in self.in_file_order(ids)]

    def timed(self, topic: str) -> list[tuple[int, int, bytes]]:
        """(source time ns, receipt time ns, data) of every message on ``topic``, whichever is the log time."""
        if self.log_time == "scenario":
            return self.of_topic(topic)
        return [(pt, lt, d) for lt, pt, d in self.of_topic(topic)]

    def of_topic(self, topic: str) -> list[tuple[int, int, bytes]]:
        """(log_time, publish_time, data) of every message on ``topic``."""
        ids = {c.id for c in self.channels.values() if c.topic == topic}
        return [(lt, pt, d) for c, lt, pt, d in self.in_file_order(ids)]


def _chunk_bytes(chunk: Chunk) -> bytes:
    if chunk.compression == "zstd":
        import zstandard
        data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame
        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise ValueError(f"unsupported MCAP chunk compression {chunk.compression!r}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("MCAP chunk CRC mismatch")
    return data


def read(path: str | Path) -> Recording:
    """Read a recording (finished or salvaged) with the non-seeking StreamReader.

    The StreamReader walks the file and hands over whole chunks; the records
    inside a chunk are indexed in one compiled pass (:func:`services.mcap_scan.scan`)
    and each message becomes one tuple, with no record object per message.
    """
    check_readable(path)
    rec = Recording(str(path))
    schemas: dict[int, str] = {}
    from services.mcap_scan import MESSAGE_HEAD, scan
    msgs = rec.messages
    append = msgs.append

    def other(r) -> None:
        if isinstance(r, Channel):
            rec.channels[r.id] = ChannelInfo(r.id, r.topic, schemas.get(r.schema_id, ""), dict(r.metadata))
        elif isinstance(r, Schema):
            schemas[r.id] = r.name
        elif isinstance(r, Metadata):
            rec.metadata[r.name] = dict(r.metadata)
        elif isinstance(r, Message):
            append((r.channel_id, r.log_time, r.publish_time, r.data))

    log = _DamageLog()
    for at, r in _walk(path, log, count_indexes=True):
        if not isinstance(r, Chunk):
            log.other(r)
            other(r)
            continue
        log.chunk(r)
        keep = len(msgs)
        try:
            buf = _chunk_bytes(r)
            ops, starts, lengths, cid, log_t, pub_t, stop = scan(np.frombuffer(buf, np.uint8))
            if stop + 9 <= len(buf):
                raise ValueError(f"MCAP record at chunk offset {stop} overruns the chunk")
            is_msg = ops == Opcode.MESSAGE
            if is_msg.all():
                data_at = (starts + MESSAGE_HEAD).tolist()
                msgs.extend(zip(cid.tolist(), log_t.tolist(), pub_t.tolist(),
                                map(buf.__getitem__, map(slice, data_at, (starts + lengths).tolist()))))
            else:  # channels and schemas inside the chunk: in order, one by one
                for i in range(len(ops)):
                    body, length = int(starts[i]), int(lengths[i])
                    if is_msg[i]:
                        append((int(cid[i]), int(log_t[i]), int(pub_t[i]), buf[body + MESSAGE_HEAD:body + length]))
                    elif ops[i] == Opcode.CHANNEL:
                        other(Channel.read(ReadDataStream(BytesIO(buf[body:body + length]))))
                    elif ops[i] == Opcode.SCHEMA:
                        other(Schema.read(ReadDataStream(BytesIO(buf[body:body + length]))))
        except Exception as exc:  # this chunk only: what it held is dropped, the walk goes on past it
            del msgs[keep:]
            log.failed(r, at, exc)
    rec.damaged = log.found
    rec.first_log_ns = log.first_ns
    _report(path, log)
    return rec


def copy_records(src: str | Path, dst: str | Path, transform: Callable | None = None,
                 extra_metadata: dict[str, dict[str, str]] | None = None,
                 replace_metadata: dict[str, dict[str, str]] | None = None,
                 skip_damaged: bool = False, damage: list | None = None) -> dict[str, int]:
    """Write every readable record of ``src`` into a new, finished MCAP file ``dst``.

    ``transform(topic, schema, log_ns, publish_ns, data)`` may return new
    ``data`` for a message (or None to drop it).  Schema and channel ids are
    renumbered as they are registered again.  Metadata records named in
    ``replace_metadata`` are written with its values instead; ``extra_metadata``
    records are added at the end.  The output is written to ``DST.tmp`` and
    renamed onto ``dst`` only when complete (removed on any error), so ``dst``
    may be ``src``.  A damaged chunk in ``src`` (see :func:`iter_records`) is
    an error unless ``skip_damaged`` (``qhil recover``), and never allowed when
    ``dst`` is ``src``: nothing readable is ever lost by a copy.  Returns counts
    of what was copied (``skipped``: messages in damaged chunks); ``damage``
    receives the :class:`Damage` list.
    """
    src = check_readable(src)
    counts = {"messages": 0, "channels": 0, "schemas": 0, "metadata": 0, "attachments": 0, "skipped": 0}
    dst = Path(dst)
    in_place = dst.exists() and os.path.samefile(src, dst)
    tmp = dst.with_name(dst.name + ".tmp")
    found: list[Damage] = []
    try:
        _copy(src, tmp, transform, extra_metadata, replace_metadata, counts, found)
        chunks = [d for d in found if d.kind == "chunk"]
        if chunks and (in_place or not skip_damaged):
            raise ValueError(f"{src}: {len(chunks)} damaged chunk(s), {sum(d.messages or 0 for d in chunks)} "
                             "messages unreadable; not copied" + (" over itself" if in_place else "")
                             + " (qhil recover salvages the rest into another file)")
        tmp.replace(dst)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    counts["skipped"] = sum(d.messages or 0 for d in found if d.kind == "chunk")
    if damage is not None:
        damage.extend(found)
    return counts


def _copy(src, tmp, transform, extra_metadata, replace_metadata, counts, found) -> None:
    with open(tmp, "wb") as f:
        w = Writer(f, chunk_size=512 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="", library="qhil")
        schema_ids: dict[int, int] = {}
        schema_names: dict[int, str] = {}
        channel_ids: dict[int, int] = {}
        channel_info: dict[int, tuple[str, str]] = {}
        for r in iter_records(src, damage=found):
            if isinstance(r, Schema) and r.id not in schema_ids:
                schema_ids[r.id] = w.register_schema(r.name, r.encoding, r.data)
                schema_names[r.id] = r.name
                counts["schemas"] += 1
            elif isinstance(r, Channel) and r.id not in channel_ids:
                channel_ids[r.id] = w.register_channel(r.topic, r.message_encoding, schema_ids.get(r.schema_id, 0),
                                                       dict(r.metadata))
                channel_info[r.id] = (r.topic, schema_names.get(r.schema_id, ""))
                counts["channels"] += 1
            elif isinstance(r, Message) and r.channel_id in channel_ids:
                data = r.data
                if transform is not None:
                    data = transform(*channel_info[r.channel_id], r.log_time, r.publish_time, data)
                    if data is None:
                        continue
                w.add_message(channel_ids[r.channel_id], log_time=r.log_time, data=data,
                              publish_time=r.publish_time, sequence=r.sequence)
                counts["messages"] += 1
            elif isinstance(r, Metadata):
                w.add_metadata(r.name, dict((replace_metadata or {}).get(r.name, r.metadata)))
                counts["metadata"] += 1
            elif isinstance(r, Attachment):
                w.add_attachment(r.log_time, r.create_time, r.name, r.media_type, r.data)
                counts["attachments"] += 1
        for name, data in (extra_metadata or {}).items():
            w.add_metadata(name, data)
        w.finish()


def qhil_metadata(rec: Recording) -> dict[str, str]:
    """The ``qhil`` metadata record of a recording (raises a clear error when absent)."""
    if "qhil" not in rec.metadata:
        raise ValueError(f"{rec.path}: no 'qhil' metadata record; not a qhil recording (or its start was lost)")
    return rec.metadata["qhil"]


def json_field(meta: dict[str, str], key: str, default=None):
    """A JSON-encoded metadata value."""
    return json.loads(meta[key]) if key in meta else default
