"""The index records of an MCAP file checked against its data (``service/mcap_guard.py``, docs/uploads.md).

The bounded reader reads a file linearly and never uses its indexes, so a damaged index cannot make it
lose or misplace a message. Other readers do use them: mcap's seeking reader picks chunks by the summary's
``ChunkIndex`` records (times and channels), Foxglove and the C++ reader seek by ``MessageIndex`` records,
and neither record is covered by a CRC in files whose ``DataEnd`` CRC is 0 (the Python writer's default)
or whose ``Footer`` CRC is 0. :class:`IndexCheck` compares every index record with what the pass saw:

- each ``MessageIndex`` after a chunk (MCAP spec: they follow the chunk they index) lists exactly that
  chunk's messages on its channel, as (log time, offset of the Message record in the chunk's content);
- each chunk's ``message_start_time`` / ``message_end_time`` are its messages' first and last log times;
- each summary ``ChunkIndex`` describes a chunk of the file: its offset and length, compression, sizes,
  times, the offsets of its ``MessageIndex`` records per channel and their total length;
- the ``Statistics`` record's message, chunk and per-channel message counts.

A mismatch is not an error of the data (the chunks' CRCs and sizes are checked by the reader): it is
recorded as a problem naming the index record's byte offset (``StreamFacts.index_problems``), the data is
read in full, and the file should not be handed to an index-using reader as it is. Written by hand: the
mcap library validates neither index (its readers trust them).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np
from mcap.records import Chunk, ChunkIndex, Statistics

from .mcap_guard_records import McapCorrupt, parse

__all__ = ["IndexCheck", "ChunkSeen", "MAX_PROBLEMS"]

_MI_HEAD = struct.Struct("<HI")
_MI_PAIR = struct.Struct("<QQ")

#: problems kept per file (the count is exact; past this only the first ones are named)
MAX_PROBLEMS = 20


@dataclass
class ChunkSeen:
    """One chunk of the data section as the pass read it, and the MessageIndex records that followed it."""

    offset: int
    record_bytes: int  # the whole record: opcode, length, body
    compression: str
    compressed_size: int
    uncompressed_size: int
    message_start_time: int
    message_end_time: int
    messages: dict[int, bytearray]  # channel id -> packed (log time, offset in the content) u64 pairs, in order
    index_offsets: dict[int, int] = field(default_factory=dict)  # channel id -> MessageIndex record offset
    index_bytes: int = 0


class IndexCheck:
    """Feed it the records of one pass in file order; :attr:`problems` lists what the indexes got wrong."""

    def __init__(self) -> None:
        self.problems: list[str] = []
        self.count = 0  # problems found (``problems`` keeps the first MAX_PROBLEMS)
        self.chunks: dict[int, ChunkSeen] = {}
        self._open: ChunkSeen | None = None  # the chunk whose MessageIndex records may follow now
        self._chunk_indexes: set[int] = set()
        self.messages = 0
        self.channel_messages: dict[int, int] = {}

    def _problem(self, offset: int, text: str) -> None:
        self.count += 1
        if len(self.problems) < MAX_PROBLEMS:
            self.problems.append(f"byte offset {offset}: {text}")

    # -- the data section ----------------------------------------------------------------
    def message(self, channel_id: int) -> None:
        """A message outside any chunk (counted for the Statistics record)."""
        self._open = None
        self._count(channel_id)

    def _count(self, channel_id: int) -> None:
        self.messages += 1
        self.channel_messages[channel_id] = self.channel_messages.get(channel_id, 0) + 1

    def chunk(self, offset: int, record_bytes: int, chunk: Chunk, messages: dict[int, bytearray]) -> None:
        """A verified chunk and its messages per channel."""
        seen = ChunkSeen(offset, record_bytes, chunk.compression, len(chunk.data), chunk.uncompressed_size,
                         chunk.message_start_time, chunk.message_end_time, messages)
        self.chunks[offset] = seen
        self._open = seen
        for channel_id, pairs in messages.items():
            n = len(pairs) // _MI_PAIR.size
            self.messages += n
            self.channel_messages[channel_id] = self.channel_messages.get(channel_id, 0) + n
        if messages:
            times = [np.frombuffer(pairs, dtype="<u8")[0::2] for pairs in messages.values()]
            lo, hi = min(int(t.min()) for t in times), max(int(t.max()) for t in times)
            if (lo, hi) != (chunk.message_start_time, chunk.message_end_time):
                self._problem(offset, f"the chunk declares message times [{chunk.message_start_time}, "
                              f"{chunk.message_end_time}], its messages span [{lo}, {hi}]; expected them equal")

    def message_index(self, offset: int, record_bytes: int, body: bytes | memoryview) -> None:
        """A MessageIndex record of the data section."""
        seen = self._open
        # the fixed layout (MCAP spec): channel id u16, records length u32, then (log time u64, offset u64)
        # pairs; unpacked with struct rather than mcap's MessageIndex.read, which reads field by field in Python
        n = len(body)
        if n < 6:
            self._problem(offset, f"a MessageIndex record of {n} bytes; expected at least 6")
            return
        channel_id, records_len = _MI_HEAD.unpack_from(body, 0)
        if records_len % 16 or 6 + records_len > n:
            self._problem(offset, f"a MessageIndex record whose fields run past its length ({n} bytes: records of "
                          f"{records_len} bytes); expected whole 16-byte (log time, offset) pairs inside it")
            return
        packed = bytes(body[6 : 6 + records_len])
        if seen is None:
            self._problem(offset, f"a MessageIndex (channel {channel_id}) that follows no chunk; expected it "
                          "right after the chunk it indexes")
            return
        where = f"the MessageIndex of channel {channel_id} for the chunk at byte offset {seen.offset}"
        if channel_id in seen.index_offsets:
            self._problem(offset, f"{where} is the second one; expected one per channel and chunk")
        seen.index_offsets[channel_id] = offset
        seen.index_bytes += record_bytes
        actual = seen.messages.get(channel_id)
        if actual is None:
            self._problem(offset, f"{where} lists {records_len // 16} message(s), the chunk has none on that "
                          "channel; expected an index of the chunk's own messages")
            return
        if packed == actual:  # the writers' order: one comparison of bytes
            return
        records, mine = sorted(_MI_PAIR.iter_unpack(packed)), sorted(_MI_PAIR.iter_unpack(actual))
        if records != mine:  # the spec allows any order
            wrong = sorted(set(records) ^ set(mine))[:1]
            self._problem(offset, f"{where} lists {len(records)} (log time, offset) pair(s), the chunk holds "
                          f"{len(mine)} message(s) on it (first difference {wrong[0] if wrong else 'in counts'}); "
                          "expected exactly the chunk's messages")

    def other(self) -> None:
        """Any other data-section record: MessageIndex records after it follow no chunk."""
        if self._open is not None:
            missing = sorted(set(self._open.messages) - set(self._open.index_offsets))
            if self._open.index_offsets and missing:
                self._problem(self._open.offset, f"the chunk has no MessageIndex for channel(s) {missing}, although "
                              "its other channels have one; expected an index per channel or none")
            self._open.messages = {}  # checked: memory stays one chunk's messages
        self._open = None

    # -- the summary section ---------------------------------------------------------------
    def chunk_index(self, offset: int, body: bytes | memoryview) -> None:
        try:
            ci = parse(ChunkIndex.read, body, "ChunkIndex", offset)
        except McapCorrupt as exc:
            self._problem(offset, exc.detail)
            return
        seen = self.chunks.get(ci.chunk_start_offset)
        if seen is None:
            self._problem(offset, f"a ChunkIndex of a chunk at byte offset {ci.chunk_start_offset}, where the file "
                          "has none; expected the offset of one of its chunks")
            return
        self._chunk_indexes.add(ci.chunk_start_offset)
        declared = (ci.chunk_length, ci.compression, ci.compressed_size, ci.uncompressed_size, ci.message_start_time,
                    ci.message_end_time, dict(ci.message_index_offsets), ci.message_index_length)
        actual = (seen.record_bytes, seen.compression, seen.compressed_size, seen.uncompressed_size,
                  seen.message_start_time, seen.message_end_time, dict(seen.index_offsets), seen.index_bytes)
        names = ("chunk_length", "compression", "compressed_size", "uncompressed_size", "message_start_time",
                 "message_end_time", "message_index_offsets", "message_index_length")
        wrong = [f"{n} {d!r} (the chunk: {a!r})" for n, d, a in zip(names, declared, actual) if d != a]
        if wrong:
            self._problem(offset, f"the ChunkIndex of the chunk at byte offset {seen.offset} declares "
                          f"{'; '.join(wrong)}; expected the chunk's own values")

    def statistics(self, offset: int, body: bytes | memoryview) -> None:
        try:
            st = parse(Statistics.read, body, "Statistics", offset)
        except McapCorrupt as exc:
            self._problem(offset, exc.detail)
            return
        declared = (st.message_count, st.chunk_count, dict(st.channel_message_counts))
        actual = (self.messages, len(self.chunks), self.channel_messages)
        if st.channel_message_counts == {} and self.channel_messages:
            declared, actual = declared[:2], actual[:2]  # per-channel counts are optional
        if declared != actual:
            self._problem(offset, f"the Statistics record counts (messages, chunks, per channel) {declared}, the "
                          f"file holds {actual}; expected them equal")

    def finish(self) -> None:
        """At the Footer: every chunk indexed once the summary indexes any."""
        self.other()
        if self._chunk_indexes and len(self._chunk_indexes) != len(self.chunks):
            unindexed = sorted(set(self.chunks) - self._chunk_indexes)
            self._problem(unindexed[0], f"{len(unindexed)} chunk(s) without a ChunkIndex (the first at this offset) "
                          f"while {len(self._chunk_indexes)} have one; expected every chunk indexed")
