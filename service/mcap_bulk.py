"""Many MCAP message records at once into a chunked ``mcap.writer.Writer``: the bytes, statistics,
chunk times and message indices that ``Writer.add_message`` of each record in order gives
(mcap 1.6), without a Python step per record beyond building its 31-byte header.

Used by the recorder's writer process through :func:`service.recorder_fast.fast_add_many` and
:class:`service.mcaplog_writer.LogWriter` (which hands over what its ``write_raw``/``write_raw_many``
calls collected, a few thousand records at a time); installed only when sample files come out
byte for byte as the library writes them (``service/recorder_fast.py``). docs/recording.md,
"How the writer encodes".

Per chunk (a chunk ends after the record that takes it past the chunk size, as in the library):
the records' offsets are one cumulative sum of their lengths; their headers one ``map`` of a
packed struct; header and payload bytes go to the chunk in one ``b"".join``; start and end times
are array minima and maxima; the message index of each channel takes its (time, offset) pairs as
one array (:class:`ArrayIndex`, in the order the channels first appear in the chunk) and packs
them in one ``tobytes``. Hand-written because the mcap library has no bulk or raw add; it reads
and updates the writer's private state exactly as ``add_message`` does.
"""

from __future__ import annotations

import struct
from itertools import repeat
from typing import Any, Iterator

import numpy as np
from numpy.typing import NDArray

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import Writer

__all__ = ["add_records", "ArrayIndex", "Pairs"]

_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel_id, sequence, log_time, publish_time
_LENGTH_BASE = 22  # a message record's length field: channel_id, sequence, two times, then the data
_RECORD_OVERHEAD = 9 + _LENGTH_BASE  # opcode and length field too: a record is this plus its data
_OP_MESSAGE = int(Opcode.MESSAGE)
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel_id, records' byte length


class Pairs:
    """A message index's (log_time, offset) pairs, kept as arrays of times and offsets (and single pairs
    appended one by one, for the library's own ``add_message`` on the same chunk), in order."""

    __slots__ = ("_times", "_offsets", "_n")

    def __init__(self) -> None:
        self._times: list[Any] = []  # uint64 arrays, or lists of one-by-one times
        self._offsets: list[Any] = []
        self._n = 0

    def add(self, times: NDArray[np.uint64], offsets: NDArray[np.uint64]) -> None:
        """Append pairs ``(times[k], offsets[k])``."""
        self._times.append(times)
        self._offsets.append(offsets)
        self._n += len(times)

    def append(self, pair: tuple[int, int]) -> None:
        """Append one ``(time, offset)`` (the library's ``ChunkBuilder.add_message`` does this)."""
        if not self._times or not isinstance(self._times[-1], list):
            self._times.append([])
            self._offsets.append([])
        self._times[-1].append(pair[0])
        self._offsets[-1].append(pair[1])
        self._n += 1

    def tobytes(self) -> bytes:
        """The pairs as the index record stores them: little-endian uint64 time, offset, ..."""
        out = np.empty((self._n, 2), dtype="<u8")
        if self._n:
            out[:, 0] = np.concatenate([np.asarray(t, dtype=np.uint64) for t in self._times])
            out[:, 1] = np.concatenate([np.asarray(o, dtype=np.uint64) for o in self._offsets])
        return out.tobytes()

    def __len__(self) -> int:
        return self._n

    def __iter__(self) -> Iterator[tuple[int, int]]:
        flat = np.frombuffer(self.tobytes(), dtype="<u8").tolist()
        return iter(zip(flat[::2], flat[1::2]))


class ArrayIndex(MessageIndex):
    """A chunk's message index of one channel whose pairs are :class:`Pairs`; writes the record
    ``MessageIndex.write`` writes, in one buffer write."""

    def __init__(self, channel_id: int) -> None:
        super().__init__(channel_id=channel_id, records=Pairs())  # type: ignore[arg-type]

    def write(self, stream: RecordBuilder) -> None:
        body = self.records.tobytes()  # type: ignore[attr-defined]
        stream._buffer.write(_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + len(body), self.channel_id, len(body)))
        stream._buffer.write(body)


def add_records(w: Writer, cids: NDArray[np.int64], times: NDArray[np.uint64], payloads: list[bytes],
                seqs: NDArray[np.int64]) -> None:
    """``w.add_message(cids[k], times[k], payloads[k], publish_time=times[k], sequence=seqs[k])`` for every k
    in order (see the module docstring). ``times`` in 0..2**64-1, ``seqs`` in 0..2**32-1, channel ids
    registered: the caller checks."""
    n = len(payloads)
    if n == 0:
        return
    cb = w._Writer__chunk_builder  # type: ignore[attr-defined]
    limit = w._Writer__chunk_size  # type: ignore[attr-defined]
    lens = np.fromiter(map(len, payloads), dtype=np.int64, count=n)
    ends = np.cumsum(lens + _RECORD_OVERHEAD)  # each record's end, from the first one's start
    i = 0
    while i < n:
        pos = cb.record_writer._buffer.tell()
        base = int(ends[i - 1]) if i else 0
        # the chunk ends after the first record that ends past the limit (the library checks after each)
        k = i + int(np.searchsorted(ends[i:], limit - pos + base, side="right"))
        j = k + 1 if k < n else n
        _segment(w, cb, cids[i:j], times[i:j], payloads[i:j], lens[i:j], seqs[i:j], ends[i:j] - (base - pos))
        if k < n:
            w._Writer__finalize_chunk()  # type: ignore[attr-defined]
        i = j


def _segment(w: Writer, cb: Any, cids: NDArray[np.int64], times: NDArray[np.uint64], payloads: list[bytes],
             lens: NDArray[np.int64], seqs: NDArray[np.int64], ends: NDArray[np.int64]) -> None:
    """Records that all go into the open chunk; ``ends[k]`` is where record k ends in it."""
    st = w._Writer__statistics  # type: ignore[attr-defined]
    n = len(payloads)
    t_min, t_max = int(times.min()), int(times.max())
    st.message_start_time = t_min if st.message_count == 0 else min(st.message_start_time, t_min)
    st.message_end_time = max(st.message_end_time, t_max)
    st.message_count += n
    cb.message_start_time = t_min if cb.num_messages == 0 else min(cb.message_start_time, t_min)
    cb.message_end_time = max(cb.message_end_time, t_max)
    cb.num_messages += n
    starts = (ends - lens - _RECORD_OVERHEAD).astype(np.uint64)
    indices, counts = cb.message_indices, st.channel_message_counts
    first = int(cids[0])
    if (cids == first).all():
        groups = [(first, times, starts)]
    else:
        chans, at = np.unique(cids, return_index=True)
        groups = []
        for c in chans[np.argsort(at)].tolist():  # in the order the channels first appear
            sel = cids == c
            groups.append((c, times[sel], starts[sel]))
    for c, ts, offs in groups:
        index = indices.get(c)
        if not index:
            index = indices[c] = ArrayIndex(c)
        if isinstance(index.records, Pairs):
            index.records.add(ts, offs)
        else:  # a list the library started for this chunk
            index.records.extend(zip(ts.tolist(), offs.tolist()))
        counts[c] += len(ts)
    tl = times.tolist()
    parts: list[bytes] = [b""] * (2 * n)
    parts[::2] = list(map(_MESSAGE_HEAD.pack, repeat(_OP_MESSAGE), (lens + _LENGTH_BASE).tolist(), cids.tolist(),
                          seqs.tolist(), tl, tl))
    parts[1::2] = payloads
    cb.record_writer._buffer.write(b"".join(parts))
