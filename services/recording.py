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

Times: ``log_time`` is when the recorder received the message (wall clock,
ns since the Unix epoch); ``publish_time`` is its source time, scenario ns
(see :mod:`services.recorder` for how each bus's source time is found).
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
import struct
import zlib
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Callable, Iterator

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from protocols import mcap_schemas as ms

TOPIC_NAV_LOCATION = "/nav/location"
TOPIC_TRUTH_LOCATION = "/truth/location"
TOPIC_MAVLINK = "/mavlink"
RAW_ZENOH_PREFIX = "/zenoh/raw/"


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
    """

    def __init__(self, stream, chunk_size: int = 512 * 1024, compression: str = "zstd"):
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
        """One message: receipt time and source time in ns."""
        seq = self._seq[channel_id]
        self._seq[channel_id] = seq + 1
        self.writer.add_message(channel_id, log_time=log_ns, data=data, publish_time=publish_ns, sequence=seq)
        self.count += 1

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self.writer.add_metadata(name, data)

    def flush(self) -> None:
        """Close the open chunk and push it to the file (what a SIGKILL afterwards cannot lose)."""
        self.writer.flush()

    def finish(self) -> None:
        self.writer.finish()
        self.stream.flush()


def iter_records(path: str | Path, tolerate_truncation: bool = True) -> Iterator:
    """Every record of an MCAP file in order, chunks opened, via the non-seeking StreamReader.

    With ``tolerate_truncation`` a file that ends mid-record (a recorder killed
    before ``finish``) yields everything up to its last complete record;
    records inside a chunk come only once the whole chunk is on disk.
    """
    with open(path, "rb") as f:
        reader = StreamReader(f, skip_magic=False, validate_crcs=True)
        it = iter(reader.records)
        while True:
            try:
                rec = next(it)
            except StopIteration:
                return
            except Exception:
                if tolerate_truncation:
                    return
                raise
            yield rec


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

    ``messages`` holds (channel id, log_time ns, publish_time ns, data bytes).
    """
    path: str
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    channels: dict[int, ChannelInfo] = field(default_factory=dict)
    messages: list[tuple[int, int, int, bytes]] = field(default_factory=list)

    def topics(self) -> dict[str, int]:
        """Message count per topic."""
        out: dict[str, int] = {}
        for cid, *_ in self.messages:
            t = self.channels[cid].topic
            out[t] = out.get(t, 0) + 1
        return out

    def of_schema(self, schema: str) -> list[tuple[ChannelInfo, int, int, bytes]]:
        """(channel, log_time, publish_time, data) of every message whose channel has ``schema``."""
        ids = {c.id for c in self.channels.values() if c.schema == schema}
        return [(self.channels[c], lt, pt, d) for c, lt, pt, d in self.messages if c in ids]

    def of_topic(self, topic: str) -> list[tuple[int, int, bytes]]:
        """(log_time, publish_time, data) of every message on ``topic``."""
        ids = {c.id for c in self.channels.values() if c.topic == topic}
        return [(lt, pt, d) for c, lt, pt, d in self.messages if c in ids]


_MSG_HEAD = struct.Struct("<HIQQ")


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
    inside a chunk are unpacked here (messages with one ``struct`` call each,
    about five times faster than a record object per message).
    """
    rec = Recording(str(path))
    schemas: dict[int, str] = {}
    msgs = rec.messages
    append = msgs.append
    unpack = _MSG_HEAD.unpack_from
    u64 = struct.Struct("<Q").unpack_from

    def other(r) -> None:
        if isinstance(r, Channel):
            rec.channels[r.id] = ChannelInfo(r.id, r.topic, schemas.get(r.schema_id, ""), dict(r.metadata))
        elif isinstance(r, Schema):
            schemas[r.id] = r.name
        elif isinstance(r, Metadata):
            rec.metadata[r.name] = dict(r.metadata)
        elif isinstance(r, Message):
            append((r.channel_id, r.log_time, r.publish_time, r.data))

    with open(path, "rb") as f:
        it = iter(StreamReader(f, skip_magic=False, emit_chunks=True, validate_crcs=True).records)
        while True:
            try:
                r = next(it)
            except StopIteration:
                break
            except Exception:
                break            # a truncated tail: keep what came before
            if not isinstance(r, Chunk):
                other(r)
                continue
            try:
                buf = _chunk_bytes(r)
            except Exception:
                break
            pos, end = 0, len(buf)
            while pos + 9 <= end:
                op = buf[pos]
                length = u64(buf, pos + 1)[0]
                body = pos + 9
                if op == Opcode.MESSAGE:
                    cid, _, lt, pt = unpack(buf, body)
                    append((cid, lt, pt, buf[body + 22:body + length]))
                elif op == Opcode.CHANNEL:
                    other(Channel.read(ReadDataStream(BytesIO(buf[body:body + length]))))
                elif op == Opcode.SCHEMA:
                    other(Schema.read(ReadDataStream(BytesIO(buf[body:body + length]))))
                pos = body + length
    return rec


def copy_records(src: str | Path, dst: str | Path, transform: Callable | None = None,
                 extra_metadata: dict[str, dict[str, str]] | None = None,
                 replace_metadata: dict[str, dict[str, str]] | None = None) -> dict[str, int]:
    """Write every readable record of ``src`` into a new, finished MCAP file ``dst``.

    ``transform(topic, schema, log_ns, publish_ns, data)`` may return new
    ``data`` for a message (or None to drop it).  Schema and channel ids are
    renumbered as they are registered again.  Metadata records named in
    ``replace_metadata`` are written with its values instead; ``extra_metadata``
    records are added at the end.  ``dst`` may be ``src`` (written to a
    temporary file, then renamed).  Returns counts of what was copied.
    """
    counts = {"messages": 0, "channels": 0, "schemas": 0, "metadata": 0, "attachments": 0}
    dst = Path(dst)
    tmp = dst.with_name(dst.name + ".tmp")
    with open(tmp, "wb") as f:
        w = Writer(f, chunk_size=512 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="", library="qhil")
        schema_ids: dict[int, int] = {}
        schema_names: dict[int, str] = {}
        channel_ids: dict[int, int] = {}
        channel_info: dict[int, tuple[str, str]] = {}
        for r in iter_records(src):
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
    tmp.replace(dst)
    return counts


def qhil_metadata(rec: Recording) -> dict[str, str]:
    """The ``qhil`` metadata record of a recording (raises a clear error when absent)."""
    if "qhil" not in rec.metadata:
        raise ValueError(f"{rec.path}: no 'qhil' metadata record; not a qhil recording (or its start was lost)")
    return rec.metadata["qhil"]


def json_field(meta: dict[str, str], key: str, default=None):
    """A JSON-encoded metadata value."""
    return json.loads(meta[key]) if key in meta else default
