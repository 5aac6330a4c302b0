"""An MCAP file's records, walked whole or around damage, and copied: the layer under
:mod:`services.recording.store` that every reader and ``qhil bless``/``qhil recover`` share.

The walk goes through :class:`mcap.stream_reader.StreamReader` only (no seeking, no summary), so a
finished file and a file cut short by a recorder killed mid-write read the same way: everything up to
the last complete record.  A chunk whose data fail their CRC (or do not decompress) is skipped and the
walk goes on past it; where the record framing itself breaks in a finished file, the summary's chunk
index (the format's way to seek) finds the chunks after the break.  Each loss is a :class:`Damage`
(its chunk, byte offset, log-time span and, from the message index, how many messages it held),
logged as a warning and handed to the caller.
"""
from __future__ import annotations

import logging
import os
import struct
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from typing import Callable, Iterator

from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

_log = logging.getLogger("qhil.recording")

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


class DamageLog:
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
        if isinstance(r, (MessageIndex, IndexCount)):
            if self._open is not None:
                self._open.messages = (self._open.messages or 0) + (
                    r.entries if isinstance(r, IndexCount) else len(r.records))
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
class IndexCount:
    """A message index record, counted and not parsed: its channel and number of entries."""
    channel_id: int
    entries: int


class CountingStreamReader(StreamReader):
    """mcap's StreamReader, except that message index records are counted, not parsed into (time, offset)
    pairs: a one-hour recording holds a million entries, which took seconds in Python, and only their
    number is used (what a damaged chunk held).  The bytes are read all the same (CRC and offsets kept)."""

    def _read_record(self, opcode: int, length: int):
        if opcode == Opcode.MESSAGE_INDEX and length >= 6:
            body = self._stream.read(length)
            return IndexCount(int.from_bytes(body[:2], "little"), (int.from_bytes(body[2:6], "little")) // 16)
        return super()._read_record(opcode, length)


def walk(path: str | Path, log: DamageLog, count_indexes: bool = False) -> Iterator:
    """Every record of an MCAP file (chunks as Chunk records), via the non-seeking StreamReader, with the
    byte offset each starts at; a read error ends the walk and is logged (a truncated tail or damage).
    ``count_indexes``: message index records come as :class:`IndexCount` (for readers that need no more)."""
    size = Path(path).stat().st_size
    with open(path, "rb") as f:
        reader = (CountingStreamReader if count_indexes else StreamReader)(f, skip_magic=False, emit_chunks=True,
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


def _resync(f, at: int, log: DamageLog) -> list:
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


def report(path, log: DamageLog) -> None:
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
    log = DamageLog()
    for at, r in walk(path, log):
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
    report(path, log)
    if not tolerate_truncation and any(d.kind == "tail" for d in log.found):
        raise ValueError(f"{path}: {[d for d in log.found if d.kind == 'tail'][0].text()}")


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
