"""Scan an MCAP file's data section and build the records that finish it (no re-encoding).

A recording's writer (``service/recorder_writer.py``) ends a chunk and flushes it about every
second, so the file on disk is always a valid MCAP *prefix*: magic, header, then chunks (each
followed by its message indexes) and metadata records, but no DataEnd, summary or footer.
:func:`scan` reads that prefix's top-level records -- their headers only: chunk data is skipped
with a seek, except for the chunks whose schema and channel records the summary must repeat
(or, when recovering a file whose writer died, every chunk, to check its CRC) -- and
:func:`finish_records` builds what ``mcap.writer.Writer.finish`` would append after it (DataEnd,
schemas, channels, statistics, chunk, attachment and metadata indexes, summary offsets, footer,
magic), with the library's own record classes: a prefix plus these records is byte for byte
the file the library would have finished. Record headers are unpacked here with ``struct``
(the library's record readers would copy every chunk's data and build a tuple per message
index entry). Used by ``service/mcap_snapshot.py``; see docs/recording.md.
"""

from __future__ import annotations

import io
import logging
import struct
import zlib
from dataclasses import dataclass, field
from typing import IO

from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import breakup_chunk
from mcap.writer import MCAP0_MAGIC

__all__ = ["Scan", "SnapshotError", "scan", "finish_records", "is_finished", "MAGIC", "MAX_CHUNK_BYTES"]

log = logging.getLogger(__name__)

MAGIC = MCAP0_MAGIC
_HEAD = struct.Struct("<BQ")  # opcode, record length
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, uncompressed crc, compression length
_INDEX_HEAD = struct.Struct("<HI")  # message index: channel id, records length (16 bytes per message)
_MESSAGE_HEAD = struct.Struct("<HIQ")  # message: channel id, sequence, log time
_FOOTER_BYTES = 9 + 20  # footer record: header + summary start, summary offset start, crc
_DATA_END_BYTES = 9 + 4
MAX_CHUNK_BYTES = 64 * 1024 * 1024  # a chunk's uncompressed size beyond this is not decompressed
_DATA_OPCODES = frozenset({Opcode.HEADER, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.CHUNK,
                           Opcode.MESSAGE_INDEX, Opcode.ATTACHMENT, Opcode.METADATA})


class SnapshotError(ValueError):
    """The file is not an MCAP file (or prefix) this module can finish; the text says why."""


@dataclass
class _ChunkInfo:
    index: ChunkIndex
    data_offset: int  # where the compressed records start
    uncompressed_crc: int
    counts: dict[int, int] = field(default_factory=dict)  # channel id -> messages (from the message indexes)
    decompressed: bool = False


@dataclass
class Scan:
    """What :func:`scan` found in a file's valid prefix of ``end`` bytes."""

    end: int = 0
    finished: bool = False  # the data section ended (DataEnd): the file was finished
    stopped: str = ""  # why the scan ended before its limit ("" when it reached it)
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    chunks: list[_ChunkInfo] = field(default_factory=list)
    metadata_indexes: list[MetadataIndex] = field(default_factory=list)
    attachment_indexes: list[AttachmentIndex] = field(default_factory=list)
    loose_counts: dict[int, int] = field(default_factory=dict)  # messages outside chunks, per channel
    loose_times: list[int] = field(default_factory=list)  # [min, max] log time of those
    chunks_decompressed: int = 0

    @property
    def message_count(self) -> int:
        return sum(sum(c.counts.values()) for c in self.chunks) + sum(self.loose_counts.values())


def _read_exact(f: IO[bytes], n: int) -> bytes | None:
    data = f.read(n)
    return data if len(data) == n else None


def _learn(s: Scan, info: _ChunkInfo, f: IO[bytes], *, count: bool, validate_crc: bool, last: bool = False) -> None:
    """Decompress one chunk: its schema and channel records (and, with ``count``, its message
    counts; with ``validate_crc``, check its CRC and its message indexes, dropping the
    indexes of the ``last`` chunk of a cut file when they are incomplete)."""
    ci = info.index
    if ci.uncompressed_size > MAX_CHUNK_BYTES:
        raise SnapshotError(f"chunk at byte {ci.chunk_start_offset} declares {ci.uncompressed_size} bytes; "
                            f"expected at most {MAX_CHUNK_BYTES}")
    pos = f.tell()
    f.seek(info.data_offset)
    data = _read_exact(f, ci.compressed_size)
    f.seek(pos)
    if data is None:
        raise SnapshotError(f"chunk at byte {ci.chunk_start_offset} is cut short")
    chunk = Chunk(compression=ci.compression, data=data, message_start_time=ci.message_start_time,
                  message_end_time=ci.message_end_time, uncompressed_crc=info.uncompressed_crc,
                  uncompressed_size=ci.uncompressed_size)
    counts: dict[int, int] = {}
    for rec in breakup_chunk(chunk, validate_crc=validate_crc):
        if isinstance(rec, Schema):
            s.schemas.setdefault(rec.id, rec)
        elif isinstance(rec, Channel):
            s.channels.setdefault(rec.id, rec)
        elif isinstance(rec, Message):
            counts[rec.channel_id] = counts.get(rec.channel_id, 0) + 1
    info.decompressed = True
    s.chunks_decompressed += 1
    if count:
        info.counts = counts
    elif validate_crc and counts != info.counts:
        if not last:
            raise SnapshotError(f"chunk at byte {ci.chunk_start_offset}: its message indexes do not match its messages")
        # the last chunk of a cut file: complete, but its message indexes are not; drop them
        ci.message_index_offsets, ci.message_index_length, info.counts = {}, 0, counts


def _close_chunk(s: Scan, info: _ChunkInfo, f: IO[bytes], validate_crcs: bool, last: bool = False) -> None:
    unknown = any(cid not in s.channels for cid in info.counts)
    if validate_crcs or unknown or not info.index.message_index_offsets:
        _learn(s, info, f, count=not info.index.message_index_offsets, validate_crc=validate_crcs, last=last)


def scan(f: IO[bytes], limit: int | None = None, *, recover: bool = False) -> Scan:
    """Scan the top-level records of the MCAP in ``f`` (seekable, at any position) up to byte ``limit``.

    The scan stops at the end of the data section (DataEnd), at ``limit``, or at the first
    record that is cut short or not a data-section record. The valid prefix (``Scan.end``)
    never ends inside a chunk's message indexes: when they are cut (or incomplete, which a
    check of the chunk's messages shows), the chunk is kept without them.
    ``recover`` (a file whose writer died) also decompresses every chunk, checks its CRC and
    that its message indexes match its messages, and ends the prefix before the first chunk
    that fails. Raises :class:`SnapshotError` when ``f`` does not start with the MCAP magic.
    """
    f.seek(0, io.SEEK_END)
    size = f.tell()
    limit = size if limit is None else min(int(limit), size)
    f.seek(0)
    if limit < len(MAGIC) or f.read(len(MAGIC)) != MAGIC:
        raise SnapshotError("expected an MCAP file (magic bytes 89 4D 43 41 50 30 0D 0A)")
    s = Scan(end=len(MAGIC))
    pos = len(MAGIC)
    cur: _ChunkInfo | None = None  # the last chunk, while its message indexes follow
    group_end = pos  # end of the last complete record group
    while True:
        if pos + 9 > limit:
            s.stopped = "" if pos == limit else "cut short"
            break
        head = _read_exact(f, 9)
        if head is None:
            s.stopped = "cut short"
            break
        opcode, length = _HEAD.unpack(head)
        end = pos + 9 + length
        if opcode == Opcode.DATA_END or opcode == Opcode.FOOTER:
            s.finished = True
            break
        if opcode < 0x80 and opcode not in _DATA_OPCODES:
            s.stopped = f"opcode 0x{opcode:02x} in the data section"
            break
        if end > limit:
            s.stopped = "cut short"
            break
        try:
            if opcode == Opcode.MESSAGE_INDEX:
                if cur is None or length < 6:
                    s.stopped = "message index without its chunk"
                    break
                cid, rec_len = _INDEX_HEAD.unpack(f.read(6))
                if 6 + rec_len != length or rec_len % 16:
                    s.stopped = "malformed message index"
                    break
                cur.index.message_index_offsets[cid] = pos
                cur.index.message_index_length += 9 + length
                cur.counts[cid] = rec_len // 16
            else:
                if cur is not None:  # the chunk's index group is complete
                    try:
                        _close_chunk(s, cur, f, recover)
                    except Exception as exc:  # noqa: BLE001 - zstd/lz4/CRC errors: the prefix ends before it
                        s.stopped = f"chunk at byte {cur.index.chunk_start_offset}: {type(exc).__name__}: {exc}"
                        cur = None
                        break
                    s.chunks.append(cur)
                    cur = None
                    group_end = pos
                if opcode == Opcode.CHUNK:
                    cur = _read_chunk_head(f, pos, length)
                elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA, Opcode.ATTACHMENT, Opcode.MESSAGE):
                    _read_small(s, f, opcode, pos, length)
        except (struct.error, UnicodeDecodeError, SnapshotError, ValueError) as exc:
            s.stopped = f"malformed record at byte {pos}: {exc}"
            break
        f.seek(end)
        pos = end
        if cur is None:
            group_end = pos
    if cur is not None:
        # the chunk's message indexes may be complete (a clean limit) or cut (a crash): a clean
        # stop at a flush boundary keeps it; otherwise it is checked against its messages
        try:
            _close_chunk(s, cur, f, bool(s.stopped) or recover, last=True)
            s.chunks.append(cur)
            ci = cur.index
            group_end = ci.chunk_start_offset + ci.chunk_length + ci.message_index_length
        except Exception as exc:  # noqa: BLE001 - zstd/lz4/CRC errors: the chunk is incomplete
            log.debug("dropping the last chunk at byte %d: %s", cur.index.chunk_start_offset, exc)
            s.stopped = s.stopped or f"last chunk incomplete: {exc}"
    s.end = group_end
    _resolve_channels(s, f)
    return s


def _read_chunk_head(f: IO[bytes], pos: int, length: int) -> _ChunkInfo:
    head = f.read(_CHUNK_HEAD.size)
    start, end, usize, crc, clen = _CHUNK_HEAD.unpack(head)
    if _CHUNK_HEAD.size + clen + 8 > length:
        raise SnapshotError("chunk header longer than its record")
    compression = f.read(clen).decode()
    (dlen,) = struct.unpack("<Q", f.read(8))
    if _CHUNK_HEAD.size + clen + 8 + dlen != length:
        raise SnapshotError("chunk data length does not match its record length")
    index = ChunkIndex(message_start_time=start, message_end_time=end, chunk_start_offset=pos,
                       chunk_length=9 + length, message_index_offsets={}, message_index_length=0,
                       compression=compression, compressed_size=dlen, uncompressed_size=usize)
    return _ChunkInfo(index=index, data_offset=f.tell(), uncompressed_crc=crc)


def _read_small(s: Scan, f: IO[bytes], opcode: int, pos: int, length: int) -> None:
    if opcode == Opcode.MESSAGE:  # a message outside any chunk: only its channel and time matter
        cid, _seq, t = _MESSAGE_HEAD.unpack(f.read(_MESSAGE_HEAD.size))
        s.loose_counts[cid] = s.loose_counts.get(cid, 0) + 1
        s.loose_times = [t, t] if not s.loose_times else [min(t, s.loose_times[0]), max(t, s.loose_times[1])]
        return
    if length > MAX_CHUNK_BYTES:
        raise SnapshotError(f"record of {length} bytes; expected at most {MAX_CHUNK_BYTES}")
    body = ReadDataStream(io.BytesIO(f.read(length)))
    if opcode == Opcode.SCHEMA:
        sch = Schema.read(body)
        s.schemas.setdefault(sch.id, sch)
    elif opcode == Opcode.CHANNEL:
        ch = Channel.read(body)
        s.channels.setdefault(ch.id, ch)
    elif opcode == Opcode.METADATA:
        md = Metadata.read(body)
        s.metadata_indexes.append(MetadataIndex(offset=pos, length=9 + length, name=md.name))
    else:
        a = Attachment.read(body)
        s.attachment_indexes.append(AttachmentIndex(
            offset=pos, length=9 + length, create_time=a.create_time, log_time=a.log_time,
            data_size=len(a.data), name=a.name, media_type=a.media_type))


def _resolve_channels(s: Scan, f: IO[bytes]) -> None:
    """Decompress earlier chunks until every channel with messages (and its schema) is known."""
    def missing() -> bool:
        used = {cid for c in s.chunks for cid in c.counts} | set(s.loose_counts)
        return any(cid not in s.channels for cid in used) or any(
            ch.schema_id != 0 and ch.schema_id not in s.schemas for ch in s.channels.values())

    for info in s.chunks:
        if not missing():
            return
        if not info.decompressed:
            _learn(s, info, f, count=False, validate_crc=False)
    if missing():
        raise SnapshotError("a channel or schema with messages is defined nowhere in the file")


def finish_records(s: Scan) -> bytes:
    """The records that finish the prefix ``s`` describes: what ``Writer.finish()`` appends."""
    out = RecordBuilder()
    DataEnd(0).write(out)
    summary_start = s.end + _DATA_END_BYTES
    b = RecordBuilder()
    offsets: list[SummaryOffset] = []

    def group(opcode: Opcode, records: list) -> None:  # type: ignore[type-arg]
        start = b.count
        for r in records:
            r.write(b)
        offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                     group_length=b.count - start))

    counts: dict[int, int] = {}
    for c in s.chunks:
        for cid, n in c.counts.items():
            counts[cid] = counts.get(cid, 0) + n
    for cid, n in s.loose_counts.items():
        counts[cid] = counts.get(cid, 0) + n
    timed = [(c.index.message_start_time, c.index.message_end_time) for c in s.chunks if c.counts]
    if s.loose_times:
        timed.append((s.loose_times[0], s.loose_times[1]))
    stats = Statistics(
        message_count=sum(counts.values()), schema_count=len(s.schemas), channel_count=len(s.channels),
        attachment_count=len(s.attachment_indexes), metadata_count=len(s.metadata_indexes),
        chunk_count=len(s.chunks), message_start_time=min((t[0] for t in timed), default=0),
        message_end_time=max((t[1] for t in timed), default=0), channel_message_counts=counts,
    )
    group(Opcode.SCHEMA, [s.schemas[k] for k in sorted(s.schemas)])
    group(Opcode.CHANNEL, [s.channels[k] for k in sorted(s.channels)])
    group(Opcode.STATISTICS, [stats])
    group(Opcode.CHUNK_INDEX, [c.index for c in s.chunks])
    group(Opcode.ATTACHMENT_INDEX, s.attachment_indexes)
    group(Opcode.METADATA_INDEX, s.metadata_indexes)
    offset_start = summary_start + b.count
    for o in offsets:
        o.write(b)
    summary = b.end()
    crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start if summary else 0, offset_start),
                     zlib.crc32(summary))
    data = out.end() + summary
    fb = RecordBuilder()
    Footer(summary_start=summary_start if summary else 0, summary_offset_start=offset_start,
           summary_crc=crc).write(fb)
    return data + fb.end() + MAGIC


def is_finished(f: IO[bytes]) -> bool:
    """Whether ``f`` ends with an MCAP footer and magic (a finished file)."""
    f.seek(0, io.SEEK_END)
    size = f.tell()
    if size < 2 * len(MAGIC) + _FOOTER_BYTES:
        return False
    f.seek(size - len(MAGIC) - _FOOTER_BYTES)
    tail = f.read(len(MAGIC) + _FOOTER_BYTES)
    return tail[-len(MAGIC):] == MAGIC and tail[0] == Opcode.FOOTER and _HEAD.unpack_from(tail)[1] == 20
