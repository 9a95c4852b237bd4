"""Faster MCAP message records for the recorder's writer process (``service/recorder_writer.py``;
split from it by job), each installed only when it writes sample files byte for byte as the
installed ``mcap`` library does:

- :func:`install_fast_message_write`: ``Message.write`` in two buffer writes (:func:`_fast_message_write`),
  and ``MessageIndex.write`` in one (:func:`_fast_index_write`), each only if it encodes samples as the library;
- :func:`install_reused_compressor`: ``mcap.writer`` compresses chunks with one kept zstd compressor
  instead of a new one per chunk (the same bytes);
- :func:`install_fast_add_message`: :meth:`service.mcaplog_writer.LogWriter.write_raw` adds a record
  with :func:`fast_add_message`, ``mcap.writer.Writer.add_message`` without the ``Message`` object and
  the three calls per record (about 1.4 instead of 3.0 us a record, compression included). It reads
  and updates the writer's private state (statistics, chunk builder, its message indices) exactly as
  ``add_message`` of mcap 1.6 does; hand-written because the library has no bulk or raw add, and
  checked against the library at install, so another mcap version that differs keeps its own path.
  It also installs :func:`fast_add_many` (many records at once, :func:`service.mcap_bulk.add_records`),
  with which ``LogWriter`` collects its records and hands them over in thousands (docs/recording.md,
  "How the writer encodes"), and :func:`install_reused_compressor`.
"""

from __future__ import annotations

import logging
import struct
from itertools import chain
from typing import Any, Sequence

import io

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Message, MessageIndex
from mcap.writer import CompressionType, Writer

from .mcap_bulk import add_records

__all__ = ["install_fast_message_write", "install_fast_add_message", "install_reused_compressor", "fast_add_message",
           "fast_add_many"]

log = logging.getLogger("service.recorder_writer")

_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel_id, sequence, log_time, publish_time


def _fast_message_write(self: Message, stream: RecordBuilder) -> None:
    """``mcap.records.Message.write`` in two buffer writes (the library packs each field
    separately and seeks back to patch the record length): the same bytes."""
    data = self.data
    buf = stream._buffer
    buf.write(_MESSAGE_HEAD.pack(
        Opcode.MESSAGE, 22 + len(data), self.channel_id, self.sequence, self.log_time, self.publish_time
    ))
    buf.write(data)


def _fast_index_write(self: MessageIndex, stream: RecordBuilder) -> None:
    """``mcap.records.MessageIndex.write`` in one pack (the library writes each (time, offset) pair
    with two calls): the same bytes. One per channel and chunk."""
    records = self.records
    n = len(records)
    stream._buffer.write(struct.pack(
        f"<BQHI{2 * n}Q", Opcode.MESSAGE_INDEX, 6 + 16 * n, self.channel_id, 16 * n, *chain.from_iterable(records)
    ))


def _same_index_records() -> bool:
    for idx in (MessageIndex(channel_id=2, records=[]),
                MessageIndex(channel_id=65535, records=[(2**64 - 1, 0), (5, 77), (1_234_567_890_123, 2**40)])):
        ref, fast = RecordBuilder(), RecordBuilder()
        ref.write(b"prefix")
        fast.write(b"prefix")
        MessageIndex.write(idx, ref)
        _fast_index_write(idx, fast)
        if ref.count != fast.count or ref.end() != fast.end():
            return False
    return True


def install_fast_message_write() -> bool:
    """Use :func:`_fast_message_write` for MCAP message records in this (writer) process, if it
    encodes sample records byte for byte as the installed library does; returns whether it does.
    The records are most of the writer's work (a message per input, per estimate, per pose)."""
    if Message.write is _fast_message_write:
        return True
    samples = [
        Message(channel_id=3, log_time=1_234_567_890_123, data=b'{"a":1}', publish_time=1_234_567_890_124, sequence=42),
        Message(channel_id=65535, log_time=2**64 - 1, data=b"", publish_time=0, sequence=2**32 - 1),
    ]
    for m in samples:
        ref, fast = RecordBuilder(), RecordBuilder()
        ref.write(b"prefix")
        fast.write(b"prefix")
        Message.write(m, ref)
        _fast_message_write(m, fast)
        if ref.count != fast.count or ref.end() != fast.end():
            log.warning("recorder: mcap %s encodes messages differently; using its own writer", Message.__module__)
            return False
    Message.write = _fast_message_write  # type: ignore[method-assign]
    if MessageIndex.write is not _fast_index_write and _same_index_records():
        MessageIndex.write = _fast_index_write  # type: ignore[method-assign]
    return True


def fast_add_message(w: Writer, channel_id: int, log_time: int, data: bytes, sequence: int) -> None:
    """``w.add_message(channel_id, log_time, data, publish_time=log_time, sequence)`` of a chunked
    writer (see the module docstring): the same statistics, chunk times, message index and record."""
    st = w._Writer__statistics  # type: ignore[attr-defined]
    if st.message_count == 0:
        st.message_start_time = log_time
    elif log_time < st.message_start_time:
        st.message_start_time = log_time
    if log_time > st.message_end_time:
        st.message_end_time = log_time
    st.channel_message_counts[channel_id] += 1
    st.message_count += 1
    cb = w._Writer__chunk_builder  # type: ignore[attr-defined]
    if cb.num_messages == 0:
        cb.message_start_time = log_time
    elif log_time < cb.message_start_time:
        cb.message_start_time = log_time
    if log_time > cb.message_end_time:
        cb.message_end_time = log_time
    buf = cb.record_writer._buffer
    index = cb.message_indices.get(channel_id)
    if not index:
        index = cb.message_indices[channel_id] = MessageIndex(channel_id=channel_id, records=[])
    index.records.append((log_time, buf.tell()))
    cb.num_messages += 1
    buf.write(_MESSAGE_HEAD.pack(Opcode.MESSAGE, 22 + len(data), channel_id, sequence, log_time, log_time))
    buf.write(data)
    if buf.tell() > w._Writer__chunk_size:  # type: ignore[attr-defined]
        w._Writer__finalize_chunk()  # type: ignore[attr-defined]


def fast_add_many(w: Writer, channel_ids: Any, log_times: Any, payloads: Sequence[bytes], sequences: Any) -> None:
    """:func:`fast_add_message` of each record in order, in bulk (:func:`service.mcap_bulk.add_records`):
    the same file. ``log_times`` ints in 0..2**64-1, ``sequences`` in 0..2**32-1 (lists or arrays)."""
    add_records(w, np.asarray(channel_ids, dtype=np.int64), np.asarray(log_times, dtype=np.uint64), list(payloads),
                np.asarray(sequences, dtype=np.int64))


def _sample_file(mode: str) -> bytes:
    """A small file with several chunks, its records added by ``mode``: ``library`` (``add_message``),
    ``one`` (:func:`fast_add_message`) or ``many`` (:func:`fast_add_many` in batches of 1 to 60)."""
    f = io.BytesIO()
    w = Writer(f, chunk_size=300, compression=CompressionType.ZSTD)  # small chunks: several are finalised
    w.start(profile="", library="check")
    sid = w.register_schema(name="s", encoding="jsonschema", data=b"{}")
    cids = [w.register_channel(topic=t, message_encoding="json", schema_id=sid) for t in ("/a", "/b", "/c")]
    recs = [(cids[i % 3], 10_000 + 7 * i - 13 * (i % 5), b'{"i":%d}' % i * (1 + i % 4), i // 3) for i in range(200)]
    if mode == "many":
        i, k = 0, 1
        while i < len(recs):
            part = recs[i:i + k]
            fast_add_many(w, *(list(c) for c in zip(*part)))  # type: ignore[arg-type]
            i, k = i + k, k % 60 + 7
    for cid, t, data, seq in recs if mode != "many" else ():
        if mode == "one":
            fast_add_message(w, cid, t, data, seq)
        else:
            w.add_message(channel_id=cid, log_time=t, data=data, publish_time=t, sequence=seq)
    w.finish()
    return f.getvalue()


def install_fast_add_message() -> bool:
    """Let :class:`~service.mcaplog_writer.LogWriter` add records with :func:`fast_add_message` and
    :func:`fast_add_many` in this (writer) process, if sample files come out byte for byte as the
    library writes them, and compress with :func:`install_reused_compressor`; returns whether."""
    from .mcaplog_writer import LogWriter

    if LogWriter.fast_add is fast_add_message and LogWriter.fast_add_many is fast_add_many:
        return True
    try:
        ref = _sample_file("library")
        same = _sample_file("one") == ref and _sample_file("many") == ref
    except Exception:  # noqa: BLE001 - private state of another mcap version: keep the library's path
        same = False
    if not same:
        log.warning("recorder: mcap %s adds messages differently; using its add_message", Writer.__module__)
        return False
    LogWriter.fast_add = staticmethod(fast_add_message)  # type: ignore[assignment]
    LogWriter.fast_add_many = staticmethod(fast_add_many)  # type: ignore[assignment]
    install_reused_compressor()
    return True


class _ReusedZstd:
    """Stands in for the ``zstandard`` module in ``mcap.writer``: ``compress`` with one compressor kept
    (``zstandard.compress(data)`` is documented as ``ZstdCompressor(level=3).compress(data)``: it builds a
    compressor, about 0.05 ms, per chunk). One writer thread per process (the recorder's writer)."""

    def __init__(self, module: Any) -> None:
        self._module = module
        self.compress = module.ZstdCompressor(level=3).compress

    def __getattr__(self, name: str) -> Any:
        return getattr(self._module, name)


def install_reused_compressor() -> bool:
    """Let ``mcap.writer`` compress chunks with one kept zstd compressor in this (writer) process, if a
    sample file comes out byte for byte as with ``zstandard.compress``; returns whether."""
    import mcap.writer as mw

    original = mw.zstandard
    if isinstance(original, _ReusedZstd):
        return True
    if original is None:
        return False
    ref = _sample_file("library")
    mw.zstandard = _ReusedZstd(original)  # type: ignore[assignment]
    try:
        same = _sample_file("library") == ref and _sample_file("library") == ref
    except Exception:  # noqa: BLE001 - keep the library's own call
        same = False
    if not same:
        mw.zstandard = original
        log.warning("recorder: a kept zstd compressor writes other bytes; using zstandard.compress")
    return same

