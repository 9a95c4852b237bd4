"""A streaming, bounded MCAP reader for untrusted files (uploads, logs scored by a job worker).

The Python mcap reader trusts a file: CRCs are off by default, records up to 4 GiB are
loaded, and a chunk is decompressed in one call to whatever size its compressor yields
(a 4 MB lz4 upload peaked at 2.8 GB). :class:`VerifiedMcap` reads a file once, in file
order, and never holds more than one top-level record and one chunk's declared content:

- every top-level record's length is capped (``GuardLimits.max_record_bytes``) before its
  body is read; the fields are parsed by the mcap library's record classes over an exact
  stream that refuses a field running past the record's end;
- a chunk is decompressed by a streaming decompressor (``zstandard`` ``stream_reader``,
  ``lz4.frame.LZ4FrameDecompressor(max_length=...)``) that stops at its declared
  uncompressed size, itself capped per chunk and, summed over the file, by
  ``max_decompressed_bytes``; a chunk whose real content is shorter or longer than declared
  is refused; its uncompressed CRC is checked when nonzero; the records inside must fit it;
- the data section CRC (``DataEnd``, when nonzero) is checked over every byte from the
  start of the file to the ``DataEnd`` record, the summary CRC (``Footer``, when nonzero)
  over the summary section and the footer's fields, then the closing magic and nothing
  after it;
- the index records (``MessageIndex``, ``ChunkIndex``, ``Statistics``) are checked against the data
  (``service/mcap_guard_index.py``) but never used: a mismatch is listed in ``StreamFacts.index_problems``
  with its byte offset and one warning, and the data is read in full by the linear pass;
- a clean truncation (the file ends at or inside a record, every complete record valid, no
  ``Footer``, and the file does not end with the closing magic) is the one damaged case
  that is accepted, as ``recovered``; the records before the cut are kept, a cut chunk is
  lost whole.

Anything else raises :class:`McapCorrupt` naming the byte offset of the record (and, inside
a chunk, the offset of the inner record) and what was expected. ``docs/uploads.md``
lists the limits and the reasons.
"""

from __future__ import annotations

import io
import logging
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema

from .mcap_guard_index import IndexCheck
from .mcap_guard_records import MCAP_MAGIC, RECORD_HEAD, Exact, McapCorrupt, decompress_chunk, parse, read_message

__all__ = ["MCAP_MAGIC", "GuardLimits", "McapCorrupt", "VerifiedMcap", "StreamFacts"]

log = logging.getLogger(__name__)

_KNOWN = frozenset(int(op) for op in Opcode)
_PAIR = struct.Struct("<QQ")  # a MessageIndex entry: log time, offset of the Message record in the chunk
# records that belong to the summary section (also tolerated, skipped, in the data section)
_SUMMARY_ONLY = frozenset(
    {Opcode.CHUNK_INDEX, Opcode.ATTACHMENT_INDEX, Opcode.METADATA_INDEX, Opcode.STATISTICS, Opcode.SUMMARY_OFFSET}
)
_DATA_ONLY = frozenset(
    {Opcode.HEADER, Opcode.CHUNK, Opcode.MESSAGE, Opcode.MESSAGE_INDEX, Opcode.METADATA, Opcode.ATTACHMENT, Opcode.DATA_END}
)


@dataclass(frozen=True)
class GuardLimits:
    """Bounds on what an untrusted file may make the reader allocate."""

    max_record_bytes: int = 64 * 1024 * 1024  # any top-level record, and any chunk's uncompressed content
    max_decompressed_bytes: int = 2 * 1024**3  # all chunks' uncompressed content together

    def __post_init__(self) -> None:
        for name in ("max_record_bytes", "max_decompressed_bytes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected a positive number of bytes, got {getattr(self, name)}")


@dataclass
class StreamFacts:
    """What a complete pass learnt (valid once :meth:`VerifiedMcap.messages` is exhausted)."""

    recovered: bool = False  # a clean truncation: no footer
    cut_at: int | None = None  # offset of the record the file ends inside (None: ends at a boundary)
    file_bytes: int = 0
    chunks: int = 0
    chunk_crcs_checked: int = 0
    decompressed_bytes: int = 0
    data_section_crc_checked: bool = False
    summary_crc_checked: bool = False
    unknown_records: int = 0
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    profile: str = ""  # the Header's profile ("ros2" for a ROS 2 bag, "" for sofastslam logs)
    index_problems: list[str] = field(default_factory=list)  # index records that disagree with the data (the first few)
    index_problem_count: int = 0  # service/mcap_guard_index.py; the data is read in full all the same


class VerifiedMcap:
    """One verified pass over an MCAP file: :meth:`messages` yields ``(channel, message)`` in file order.

    A consumer must not act on what it received before the iterator is exhausted: the data
    section CRC, when present, is only known at the ``DataEnd`` record. ``facts`` then holds
    what the pass learnt (``recovered``, the metadata records, counts).
    """

    def __init__(self, path: str | Path, limits: GuardLimits | None = None) -> None:
        self.path = Path(path)
        self.limits = limits or GuardLimits()
        self.facts = StreamFacts()
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._index = IndexCheck()

    def schema_of(self, channel: Channel) -> Schema | None:
        """The Schema record of ``channel`` (None for schema id 0); known once the channel was yielded."""
        return self._schemas.get(channel.schema_id) if channel.schema_id else None

    # -- the pass ---------------------------------------------------------------------
    def messages(self) -> Iterator[tuple[Channel, Message]]:
        """Every message of the file with its channel; raises :class:`McapCorrupt`."""
        with open(self.path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            self.facts.file_bytes = size
            ends_with_magic = False
            if size >= 2 * len(MCAP_MAGIC):
                f.seek(size - len(MCAP_MAGIC))
                ends_with_magic = f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
                f.seek(0)
            head = f.read(len(MCAP_MAGIC))
            if head != MCAP_MAGIC:
                raise McapCorrupt(0, f"expected the MCAP magic 894d434150300d0a, got {head.hex() or 'an empty file'}")
            yield from self._records(f, size, ends_with_magic)

    def _records(self, f: io.BufferedReader, size: int, ends_with_magic: bool) -> Iterator[tuple[Channel, Message]]:
        pos = len(MCAP_MAGIC)
        data_crc = zlib.crc32(MCAP_MAGIC)
        summary_crc = 0
        data_end_at: int | None = None  # offset just after DataEnd: the summary section starts there
        seen_header = False
        while True:
            start = pos
            head = f.read(RECORD_HEAD.size)
            if len(head) < RECORD_HEAD.size:
                self._truncated(start, inside=bool(head), ends_with_magic=ends_with_magic, seen_header=seen_header)
                return
            opcode, length = RECORD_HEAD.unpack(head)
            if opcode == 0:
                raise McapCorrupt(start, "a record with opcode 0x00 (reserved); expected an MCAP record")
            if length > self.limits.max_record_bytes:
                raise McapCorrupt(
                    start, f"an MCAP record (opcode 0x{opcode:02x}) of {length} bytes; expected at most "
                    f"{self.limits.max_record_bytes} bytes per record"
                )
            if start + RECORD_HEAD.size + length > size:  # known from the file size: nothing is read or allocated
                self._truncated(start, inside=True, ends_with_magic=ends_with_magic, seen_header=seen_header)
                return
            body = f.read(length)
            if len(body) < length:  # the file shrank while being read
                raise McapCorrupt(start, f"the file ended while its record was read; expected {length} bytes")
            pos += RECORD_HEAD.size + length
            if not seen_header:
                if opcode != Opcode.HEADER:
                    raise McapCorrupt(start, f"a record with opcode 0x{opcode:02x}; expected the Header record first")
                self.facts.profile = parse(Header.read, body, "Header", start).profile
                seen_header = True
                data_crc = zlib.crc32(body, zlib.crc32(head, data_crc))
                continue
            if data_end_at is None:  # the data section
                if opcode == Opcode.DATA_END:
                    self._index.other()
                    de = parse(DataEnd.read, body, "DataEnd", start)
                    if de.data_section_crc != 0:
                        if de.data_section_crc != data_crc:
                            raise McapCorrupt(
                                start, f"data section CRC mismatch: DataEnd declares {de.data_section_crc:#010x}, "
                                f"the bytes before it give {data_crc:#010x}; expected them equal (the file is corrupt)"
                            )
                        self.facts.data_section_crc_checked = True
                    data_end_at = pos
                    continue
                if opcode == Opcode.FOOTER:
                    raise McapCorrupt(start, "a Footer before any DataEnd record; expected DataEnd to end the data section")
                data_crc = zlib.crc32(body, zlib.crc32(head, data_crc))
                if opcode == Opcode.MESSAGE_INDEX:
                    self._index.message_index(start, RECORD_HEAD.size + length, body)
                    continue
                if opcode != Opcode.CHUNK:
                    self._index.other()
                yield from self._data_record(opcode, body, start)
                continue
            # the summary section
            if opcode == Opcode.FOOTER:
                footer = parse(Footer.read, body, "Footer", start)
                self._check_footer(footer, head, body, summary_crc, data_end_at, start)
                self._check_end(f, pos)
                self._index.finish()
                self._report_index()
                return
            if opcode in _DATA_ONLY:
                raise McapCorrupt(
                    start, f"a {Opcode(opcode).name} record after DataEnd; expected only summary records there"
                )
            summary_crc = zlib.crc32(body, zlib.crc32(head, summary_crc))
            if opcode == Opcode.SCHEMA:
                parse(Schema.read, body, "Schema", start)
            elif opcode == Opcode.CHUNK_INDEX:
                self._index.chunk_index(start, body)
            elif opcode == Opcode.STATISTICS:
                self._index.statistics(start, body)
            elif opcode == Opcode.CHANNEL:
                parse(Channel.read, body, "Channel", start)
            elif opcode not in _KNOWN:
                self.facts.unknown_records += 1

    def _truncated(self, start: int, *, inside: bool, ends_with_magic: bool, seen_header: bool) -> None:
        """The file ended before a Footer: accept it as a clean truncation, or refuse it."""
        if not seen_header:
            raise McapCorrupt(start, "the file ends before its Header record; expected an MCAP Header after the magic")
        if inside and ends_with_magic:
            raise McapCorrupt(
                start, f"a record runs past the end of the file ({self.facts.file_bytes} bytes) although the file "
                "ends with the closing MCAP magic: a finished file with a corrupt record length, not a truncated one"
            )
        self.facts.recovered = True
        self.facts.cut_at = start if inside else None
        self._index.other()
        self._report_index()
        log.warning(  # the one damaged file that is read: say so (a CLI shows it as one line naming the file)
            "%s: unfinished MCAP file (no footer; it ends %s byte offset %d of %d bytes): reading the %d complete "
            "chunk(s) before the cut", self.path.name, "inside the record at" if inside else "at", start,
            self.facts.file_bytes, self.facts.chunks,
        )

    def _report_index(self) -> None:
        """The index problems into ``facts``, and one warning naming the file (the data was read in full)."""
        self.facts.index_problems = list(self._index.problems)
        self.facts.index_problem_count = self._index.count
        if self._index.count:
            log.warning(
                "%s: %d index record(s) disagree with the data, first at %s; the data was read in full without "
                "them (an index-using reader, e.g. mcap's seeking reader or Foxglove, would be misled)",
                self.path.name, self._index.count, self._index.problems[0],
            )

    def _check_footer(
        self, footer: Footer, head: bytes, body: bytes, summary_crc: int, data_end_at: int, start: int
    ) -> None:
        if footer.summary_start not in (0, data_end_at):
            raise McapCorrupt(
                start, f"the Footer puts the summary at offset {footer.summary_start}; expected 0 or {data_end_at} "
                "(right after DataEnd)"
            )
        if footer.summary_offset_start and not data_end_at <= footer.summary_offset_start <= start:
            raise McapCorrupt(
                start, f"the Footer puts the summary offsets at {footer.summary_offset_start}; expected an offset "
                f"between {data_end_at} and {start}"
            )
        if footer.summary_crc != 0:
            crc = summary_crc if footer.summary_start else 0
            crc = zlib.crc32(body[:16], zlib.crc32(head, crc))  # the record head, summary_start, summary_offset_start
            if crc != footer.summary_crc:
                raise McapCorrupt(
                    start, f"summary CRC mismatch: the Footer declares {footer.summary_crc:#010x}, the summary gives "
                    f"{crc:#010x}; expected them equal (the file is corrupt)"
                )
            self.facts.summary_crc_checked = True

    def _check_end(self, f: io.BufferedReader, pos: int) -> None:
        tail = f.read(len(MCAP_MAGIC) + 1)
        if tail[: len(MCAP_MAGIC)] != MCAP_MAGIC:
            got = tail[:8].hex() or "the end of the file"
            raise McapCorrupt(pos, f"expected the closing MCAP magic after the Footer, got {got}")
        if len(tail) > len(MCAP_MAGIC):
            raise McapCorrupt(pos + len(MCAP_MAGIC), "bytes after the closing MCAP magic; expected the end of the file")

    # -- data section records ----------------------------------------------------------
    def _data_record(self, opcode: int, body: bytes, start: int) -> Iterator[tuple[Channel, Message]]:
        if opcode == Opcode.CHUNK:
            yield from self._chunk(body, start)
        elif opcode == Opcode.MESSAGE:
            channel, message = self._message(read_message(body, start), start)
            self._index.message(message.channel_id)
            yield channel, message
        elif opcode == Opcode.SCHEMA:
            self._schema(parse(Schema.read, body, "Schema", start), start)
        elif opcode == Opcode.CHANNEL:
            self._channel(parse(Channel.read, body, "Channel", start), start)
        elif opcode == Opcode.METADATA:
            md = parse(Metadata.read, body, "Metadata", start)
            self.facts.metadata[md.name] = dict(md.metadata)
        elif opcode == Opcode.ATTACHMENT:
            stream = Exact(io.BytesIO(body))
            parse(lambda _s: Attachment.read(stream), body, "Attachment", start)
            end = stream.count  # the CRC is the last field read
            (declared,) = struct.unpack("<I", body[end - 4 : end])
            if declared and zlib.crc32(body[: end - 4]) != declared:
                raise McapCorrupt(start, "attachment CRC mismatch; expected the CRC the Attachment record declares")
        elif opcode == Opcode.HEADER:
            raise McapCorrupt(start, "a second Header record; expected exactly one, at the start")
        elif opcode in _SUMMARY_ONLY:
            return  # summary records in the data section: tolerated, unused (the file is read linearly)
        elif opcode not in _KNOWN:
            self.facts.unknown_records += 1  # the MCAP spec: readers skip unknown opcodes

    def _schema(self, schema: Schema, offset: int) -> None:
        known = self._schemas.get(schema.id)
        if schema.id == 0:
            raise McapCorrupt(offset, "a Schema record with id 0; expected an id of 1 or more (0 means no schema)")
        if known is not None and known != schema:
            raise McapCorrupt(offset, f"schema {schema.id} redefined differently; expected one definition per id")
        self._schemas[schema.id] = schema

    def _channel(self, channel: Channel, offset: int) -> None:
        if channel.schema_id != 0 and channel.schema_id not in self._schemas:
            raise McapCorrupt(
                offset, f"channel {channel.id} ({channel.topic!r}) uses schema {channel.schema_id}, which no earlier "
                "Schema record defines; expected the Schema first"
            )
        known = self._channels.get(channel.id)
        if known is not None and known != channel:
            raise McapCorrupt(offset, f"channel {channel.id} redefined differently; expected one definition per id")
        self._channels[channel.id] = channel

    def _message(self, message: Message, offset: int) -> tuple[Channel, Message]:
        channel = self._channels.get(message.channel_id)
        if channel is None:
            raise McapCorrupt(
                offset, f"a message on channel {message.channel_id}, which no earlier Channel record defines; "
                "expected the Channel first"
            )
        return channel, message

    def _chunk(self, body: bytes, start: int) -> Iterator[tuple[Channel, Message]]:
        chunk = parse(Chunk.read, body, "Chunk", start)
        record_length = len(body)
        del body
        declared = chunk.uncompressed_size
        where = f"the chunk at byte offset {start}"
        if declared > self.limits.max_record_bytes:
            raise McapCorrupt(
                start, f"{where} declares {declared} uncompressed bytes; expected at most {self.limits.max_record_bytes}"
            )
        self.facts.decompressed_bytes += declared
        if self.facts.decompressed_bytes > self.limits.max_decompressed_bytes:
            raise McapCorrupt(
                start, f"with {where} the chunks declare {self.facts.decompressed_bytes} uncompressed bytes in all; "
                f"expected at most {self.limits.max_decompressed_bytes}"
            )
        content = decompress_chunk(chunk, start)
        if chunk.uncompressed_crc != 0:
            crc = zlib.crc32(content)
            if crc != chunk.uncompressed_crc:
                raise McapCorrupt(
                    start, f"CRC mismatch in {where}: it declares {chunk.uncompressed_crc:#010x}, its content gives "
                    f"{crc:#010x}; expected them equal (the chunk is corrupt)"
                )
            self.facts.chunk_crcs_checked += 1
        self.facts.chunks += 1
        messages: dict[int, bytearray] = {}
        yield from self._chunk_records(memoryview(content), start, messages)
        self._index.chunk(start, RECORD_HEAD.size + record_length, chunk, messages)

    def _chunk_records(
        self, content: memoryview, chunk_at: int, messages: dict[int, bytearray]
    ) -> Iterator[tuple[Channel, Message]]:
        """The chunk's records; ``messages`` gets each message's (log time, record offset), packed as a
        MessageIndex packs them, per channel (service/mcap_guard_index.py)."""
        p = 0
        n = len(content)
        while p < n:
            where = f"the record at offset {p} inside the chunk at byte offset {chunk_at}"
            if n - p < RECORD_HEAD.size:
                raise McapCorrupt(chunk_at, f"{where} is cut by the chunk's end; expected whole records in a chunk")
            opcode, length = RECORD_HEAD.unpack_from(content, p)
            if length > n - p - RECORD_HEAD.size:
                raise McapCorrupt(
                    chunk_at, f"{where} declares {length} bytes, past the chunk's end; expected whole records in a chunk"
                )
            body = content[p + RECORD_HEAD.size : p + RECORD_HEAD.size + length]
            at = p
            p += RECORD_HEAD.size + length
            try:
                if opcode == Opcode.MESSAGE:
                    channel, message = self._message(read_message(body, chunk_at), chunk_at)
                    pairs = messages.get(message.channel_id)
                    if pairs is None:
                        pairs = messages[message.channel_id] = bytearray()
                    pairs += _PAIR.pack(message.log_time, at)
                    yield channel, message
                elif opcode == Opcode.CHANNEL:
                    self._channel(parse(Channel.read, body, "Channel", chunk_at), chunk_at)
                elif opcode == Opcode.SCHEMA:
                    self._schema(parse(Schema.read, body, "Schema", chunk_at), chunk_at)
                elif opcode in _KNOWN or opcode == 0:
                    raise McapCorrupt(
                        chunk_at, f"opcode 0x{opcode:02x}; expected only Schema, Channel and Message records in a chunk"
                    )
                else:
                    self.facts.unknown_records += 1
            except McapCorrupt as exc:
                raise McapCorrupt(chunk_at, f"{where}: {exc.detail}") from None
