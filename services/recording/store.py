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

A fleet's recording (:mod:`services.emulators.fleet`) has the navigators' MAVLink on ``/mavlink/<vehicle>``
(:func:`mavlink_topic`) and each derived channel under the vehicle's name (``/<vehicle>/nav/location``,
``/<vehicle>/imu/<bus>``, ...; :func:`services.recording.recorder.vehicle_topic`); its ``qhil`` metadata lists the
vehicles (``fleet``: JSON, each vehicle's id, seed, IMU base identifier and MAVLink system id).

Times: every message has two, its source time (scenario ns: the message's
own time tag, see :mod:`services.recording.recorder` for how each bus's is found) and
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

Reading walks the file with :func:`services.recording.mcap_records.walk` (the non-seeking
StreamReader: a finished file and a file salvaged by
:func:`services.recording.mcap_records.copy_records` after a crash read the same way; damaged
chunks are skipped and reported).  A read recording holds its messages in columns
(:class:`Recording`): a one-hour recording has 1.7 million, and a Python tuple each
was the larger part of reading it.
"""
from __future__ import annotations

import json
import logging
import os
import zlib
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Callable

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from protocols import mcap_schemas as ms
from services.recording.mcap_records import Damage, DamageLog, check_readable, report, walk

_log = logging.getLogger("qhil.recording")

TOPIC_NAV_LOCATION = "/nav/location"
TOPIC_TRUTH_LOCATION = "/truth/location"
TOPIC_MAVLINK = "/mavlink"
TOPIC_LOG = "/log"
"""``foxglove.Log``: status lines and warnings (the live view's topic, :data:`services.view.foxglove_view.TOPIC_LOG`)."""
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


def mavlink_topic(vehicle: str, fleet) -> str:
    """The MAVLink channel of ``vehicle``: ``/mavlink`` in a one-vehicle recording, ``/mavlink/<vehicle>`` in a
    fleet's (``fleet``: the run's vehicle ids)."""
    return TOPIC_MAVLINK if list(fleet) == [vehicle] else f"{TOPIC_MAVLINK}/{vehicle}"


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
class ChannelInfo:
    """A channel as read back: topic, schema name, metadata."""
    id: int
    topic: str
    schema: str
    metadata: dict[str, str]


@dataclass
class Recording:
    """A recording read into memory: metadata, channels, and the messages in file (receipt) order.

    The messages are held in columns, one entry a message: :attr:`cid` (channel id), :attr:`log_t` and
    :attr:`pub_t` (MCAP log and publish time, ns, uint64), and the message data as the slice
    ``blob[start[i]:end[i]]`` of :attr:`blob` (every message's data, one after the other).  Which of the
    two times is the source time: :attr:`source_at`.  :attr:`messages` gives them as tuples (channel id,
    log_time ns, publish_time ns, data bytes), made on first use; :meth:`in_file_order` makes tuples of
    the channels asked for only, and :meth:`data_of` hands vectorised readers the columns themselves.
    """
    path: str
    first_log_ns: int | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    channels: dict[int, ChannelInfo] = field(default_factory=dict)
    damaged: list[Damage] = field(default_factory=list)
    """Chunks skipped because their data fail the CRC, and where reading stopped if the file ends early."""
    kept: str = "all"
    """Which messages were read: "all", or "some channels" (:func:`read`'s ``keep``)."""
    blob: bytes = b""
    cid: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    log_t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint64))
    pub_t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint64))
    start: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    end: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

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

    @property
    def messages(self) -> list[tuple[int, int, int, bytes]]:
        """Every message as (channel id, log_time ns, publish_time ns, data bytes), in file order."""
        if getattr(self, "_messages", None) is None:
            self._messages = self._tuples(np.arange(len(self.cid)))
        return self._messages

    def _tuples(self, at: np.ndarray) -> list[tuple[int, int, int, bytes]]:
        data = map(self.blob.__getitem__, map(slice, self.start[at].tolist(), self.end[at].tolist()))
        return list(zip(self.cid[at].tolist(), self.log_t[at].tolist(), self.pub_t[at].tolist(), data))

    def topics(self) -> dict[str, int]:
        """Message count per topic."""
        ids, counts = np.unique(self.cid, return_counts=True)
        out: dict[str, int] = {}
        for c, n in zip(ids.tolist(), counts.tolist()):
            t = self.channels[c].topic
            out[t] = out.get(t, 0) + n
        return out

    def where(self, ids) -> np.ndarray:
        """Positions (int64, file order) of the messages on the channels ``ids``."""
        return np.flatnonzero(np.isin(self.cid, np.fromiter(ids, np.int64)))

    def data_of(self, ids) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The messages on the channels ``ids`` as columns: (positions in file order, data starts, data
        ends), each data being ``blob[start:end]``."""
        at = self.where(ids)
        return at, self.start[at], self.end[at]

    def in_file_order(self, ids) -> list[tuple[int, int, int, bytes]]:
        """The messages of the channels ``ids`` as tuples (see :attr:`messages`), in file order."""
        return self._tuples(self.where(ids))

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


class _Columns:
    """The message columns of a recording being read: per chunk (or per loose message), its buffer and
    the index arrays of its messages; joined into one blob and whole-file arrays at the end."""

    def __init__(self):
        self.bufs: list = []  # bytes, or uint8 arrays
        self.parts: list[tuple[np.ndarray, ...]] = []
        self.size = 0

    def add(self, buf: bytes, cid, log_t, pub_t, start, end) -> None:
        if len(cid):
            self.parts.append((cid.astype(np.int64), log_t.astype(np.uint64), pub_t.astype(np.uint64),
                               start + self.size, end + self.size))
        self.bufs.append(buf)
        self.size += len(buf)

    def message(self, r: Message) -> None:
        one = lambda v, t: np.array([v], t)  # noqa: E731
        self.add(r.data, one(r.channel_id, np.int64), one(r.log_time, np.uint64), one(r.publish_time, np.uint64),
                 one(0, np.int64), one(len(r.data), np.int64))

    def into(self, rec: Recording) -> None:
        rec.blob = b"".join(self.bufs)
        if self.parts:
            rec.cid, rec.log_t, rec.pub_t, rec.start, rec.end = (np.concatenate(c) for c in zip(*self.parts))


_READ_THREADS = 2
"""Worker threads that decompress and index chunks while the reader walks the file."""
_READ_AHEAD_CHUNKS = 6
"""Chunks decompressed and indexed ahead of the one being taken in (memory: that many chunks' bytes)."""


def _open_chunk(chunk: Chunk):
    """A chunk's decompressed bytes and record index (:func:`services.recording.mcap_scan.scan`), or the exception
    that stops it; run on the reader's worker threads (zstandard, zlib and the scan release the GIL)."""
    from services.recording.mcap_scan import scan
    try:
        buf = _chunk_bytes(chunk)
        index = scan(np.frombuffer(buf, np.uint8))
        if index[-1] + 9 <= len(buf):
            raise ValueError(f"MCAP record at chunk offset {index[-1]} overruns the chunk")
        return buf, index, None
    except Exception as exc:  # noqa: BLE001 - handed to the reader, which skips the chunk and reports it
        return None, None, exc


def read(path: str | Path, keep: Callable[[ChannelInfo], bool] | None = None) -> Recording:
    """Read a recording (finished or salvaged) with the non-seeking StreamReader.

    The StreamReader walks the file and hands over whole chunks; each is decompressed and its records
    indexed in one compiled pass (:func:`services.recording.mcap_scan.scan`) on worker threads while the walk
    goes on, and taken into the message columns of :class:`Recording` in file order, with no Python
    object per message.  A chunk that fails (CRC, decompression, framing) is skipped and reported.

    ``keep``: only the messages of the channels it says yes to are kept (:attr:`Recording.kept` says
    so): a reader that needs a few channels of a long recording holds a fraction of its bytes.
    Metadata, every channel and the damage report are read all the same.
    """
    check_readable(path)
    rec = Recording(str(path), kept="some channels" if keep is not None else "all")
    schemas: dict[int, str] = {}
    from services.recording.mcap_scan import MESSAGE_HEAD, gather
    cols = _Columns()
    kept_channel = np.zeros(1 << 16, bool)  # by channel id (uint16): whether ``keep`` keeps its messages

    def other(r) -> None:
        if isinstance(r, Channel):
            rec.channels[r.id] = ChannelInfo(r.id, r.topic, schemas.get(r.schema_id, ""), dict(r.metadata))
            if keep is not None:
                kept_channel[r.id] = bool(keep(rec.channels[r.id]))
        elif isinstance(r, Schema):
            schemas[r.id] = r.name
        elif isinstance(r, Metadata):
            rec.metadata[r.name] = dict(r.metadata)
        elif isinstance(r, Message):
            if keep is None or kept_channel[r.channel_id]:
                cols.message(r)

    log = DamageLog()

    def take(at: int, r, opened) -> None:
        """One record of the walk, in file order (a chunk with what its worker made of it)."""
        if opened is None:
            log.other(r)
            other(r)
            return
        log.chunk(r)
        buf, index, exc = opened.result()
        if exc is None:
            ops, starts, lengths, cid, log_t, pub_t, _ = index
            is_msg = ops == Opcode.MESSAGE
            try:
                for i in np.flatnonzero(~is_msg).tolist():  # channels and schemas inside the chunk, in order
                    body, length = int(starts[i]), int(lengths[i])
                    if ops[i] == Opcode.CHANNEL:
                        other(Channel.read(ReadDataStream(BytesIO(buf[body:body + length]))))
                    elif ops[i] == Opcode.SCHEMA:
                        other(Schema.read(ReadDataStream(BytesIO(buf[body:body + length]))))
            except Exception as e:  # noqa: BLE001
                exc = e
        if exc is not None:  # this chunk only: what it held is dropped, the walk goes on past it
            log.failed(r, at, exc)
            return
        if keep is not None:
            is_msg &= kept_channel[cid]  # a message on a channel not (yet) defined is not kept
            data, offsets = gather(np.frombuffer(buf, np.uint8), starts[is_msg] + MESSAGE_HEAD,
                                   starts[is_msg] + lengths[is_msg])
            cols.add(data, cid[is_msg], log_t[is_msg], pub_t[is_msg], offsets[:-1], offsets[1:])
            return
        cols.add(buf, cid[is_msg], log_t[is_msg], pub_t[is_msg], starts[is_msg] + MESSAGE_HEAD,
                 starts[is_msg] + lengths[is_msg])

    pending: deque = deque()  # (offset, record, future of its chunk or None), in file order
    chunks_ahead = 0
    with ThreadPoolExecutor(_READ_THREADS, thread_name_prefix="qhil-read") as pool:
        for at, r in walk(path, log, count_indexes=True):
            is_chunk = isinstance(r, Chunk)
            pending.append((at, r, pool.submit(_open_chunk, r) if is_chunk else None))
            chunks_ahead += is_chunk
            while pending and (pending[0][2] is None or pending[0][2].done() or chunks_ahead > _READ_AHEAD_CHUNKS):
                at0, r0, opened = pending.popleft()
                chunks_ahead -= opened is not None
                take(at0, r0, opened)
        while pending:
            take(*pending.popleft())
    cols.into(rec)
    rec.damaged = log.found
    rec.first_log_ns = log.first_ns
    report(path, log)
    return rec


def qhil_metadata(rec: Recording) -> dict[str, str]:
    """The ``qhil`` metadata record of a recording (raises a clear error when absent)."""
    if "qhil" not in rec.metadata:
        raise ValueError(f"{rec.path}: no 'qhil' metadata record; not a qhil recording (or its start was lost)")
    return rec.metadata["qhil"]


def json_field(meta: dict[str, str], key: str, default=None):
    """A JSON-encoded metadata value."""
    return json.loads(meta[key]) if key in meta else default
