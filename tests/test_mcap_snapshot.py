"""Finished MCAP snapshots and recovery (service/mcap_summary.py, service/mcap_snapshot.py): the
flushed prefix verbatim plus a summary equals mcap's own finish byte for byte, reads back seeking
and non-seeking with CRCs checked; a cut or corrupt file keeps exactly its complete chunks."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from service.mcaplog import read_log
from service.messages import Control
from service.recorder import Recorder


class _NonSeekable(io.RawIOBase):
    def __init__(self, data: bytes) -> None:
        self._b = io.BytesIO(data)

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return False

    def readinto(self, b) -> int:
        chunk = self._b.read(len(b))
        b[: len(chunk)] = chunk
        return len(chunk)


def _read_back(data: bytes) -> list[tuple[str, int, bytes]]:
    """Every message via the seeking and the non-seeking reader (CRCs validated); both must agree."""
    from mcap.reader import NonSeekingReader, SeekingReader

    out = []
    for reader in (SeekingReader(io.BytesIO(data), validate_crcs=True),
                   NonSeekingReader(io.BufferedReader(_NonSeekable(data)), validate_crcs=True)):
        assert type(make_reader(io.BufferedReader(_NonSeekable(data)))).__name__ == "NonSeekingReader"
        summary = reader.get_summary() if isinstance(reader, SeekingReader) else None
        msgs = [(ch.topic, m.log_time, m.data) for _s, ch, m in reader.iter_messages(log_time_order=False)]
        if summary is not None:
            assert summary.statistics.message_count == len(msgs)
        out.append(msgs)
    assert out[0] == out[1]
    return out[0]


def _random_log(path: Path, rng: np.random.Generator, n: int, chunk_size: int) -> list[int]:
    """A log with random messages on a few channels; returns the file offsets of its flushes."""
    from service.mcaplog import LogWriter
    from service.messages import RunConfig

    f = open(path, "wb")
    w = LogWriter(f, chunk_size=chunk_size)
    w.add_channel("/a", "sa", b'{"type":"object"}')
    w.write(RunConfig(robot_id="rnd", seed=int(rng.integers(0, 1000))))
    flushes = []
    for i in range(n):
        topic = ["/a", "/b", "/control"][int(rng.integers(0, 3))]
        if topic == "/b":
            w.add_channel("/b", "sb", b'{"type":"object"}')  # registered late, idempotent
        if topic == "/control":
            w.write(Control(stamp_ns=int(rng.integers(0, 2**40)), seq=i, u=[1.0, 0.0]))
        else:
            w.write_raw(topic, int(rng.integers(0, 2**63)), json.dumps({"i": i, "pad": "x" * int(rng.integers(0, 300))}).encode())
        if rng.random() < 0.02:
            w.flush()
            flushes.append(f.tell())
    w.flush()
    flushes.append(f.tell())
    w.close()
    f.close()
    return flushes


@pytest.mark.parametrize("seed", range(6))
def test_snapshot_of_a_flushed_prefix_is_the_librarys_finished_file(tmp_path, seed):
    """prefix_stream at the last flush gives, byte for byte, what mcap's Writer.finish() wrote
    after it; at earlier flushes a file both readers read (CRCs checked) with exactly the
    messages written up to then."""
    from service.mcap_snapshot import prefix_stream

    rng = np.random.default_rng(seed)
    path = tmp_path / "r.mcap"
    flushes = _random_log(path, rng, int(rng.integers(50, 1500)), int(rng.integers(512, 64 * 1024)))
    full = path.read_bytes()
    everything = _read_back(full)
    last = prefix_stream(path, flushes[-1])
    data = b"".join(last)
    assert data == full and last.size == len(full)
    for off in flushes[:-1]:
        snap = prefix_stream(path, off)
        data = b"".join(snap)
        assert len(data) == snap.size and data[:off] == full[:off]
        got = _read_back(data)
        assert got == everything[: len(got)] and len(got) == snap.messages
        dest = tmp_path / f"s{off}.mcap"
        dest.write_bytes(data)
        assert read_log(dest, recover=False).config is not None


def _chunk_groups(data: bytes) -> list[tuple[int, int, int]]:
    """(start, end of the chunk record, messages in it) of every chunk of a finished file."""
    from mcap.data_stream import ReadDataStream
    from mcap.reader import SeekingReader
    from mcap.records import Chunk
    from mcap.records import Message as Msg
    from mcap.stream_reader import breakup_chunk

    out = []
    for ci in SeekingReader(io.BytesIO(data)).get_summary().chunk_indexes:
        body = io.BytesIO(data[ci.chunk_start_offset + 9: ci.chunk_start_offset + ci.chunk_length])
        n = sum(isinstance(r, Msg) for r in breakup_chunk(Chunk.read(ReadDataStream(body))))
        out.append((ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length, n))
    return out


@pytest.mark.parametrize("seed", range(4))
def test_recovery_keeps_exactly_the_complete_chunks(tmp_path, seed):
    """A file cut anywhere (a writer killed mid-write) is finished in place with exactly the
    messages of the chunks whose records are complete (their message indexes kept if complete)."""
    from service.mcap_snapshot import finished_file_stream, recover_in_place

    rng = np.random.default_rng(100 + seed)
    src = tmp_path / "full.mcap"
    _random_log(src, rng, 800, int(rng.integers(1024, 16 * 1024)))
    full = src.read_bytes()
    groups = _chunk_groups(full)
    data_end = max(end for _s, end, _n in groups)
    cuts = sorted({int(c) for c in rng.integers(8, data_end + 1, size=25)} | {end for _s, end, _n in groups[:3]})
    for cut in cuts:
        p = tmp_path / f"cut{cut}.mcap"
        p.write_bytes(full[:cut])
        expected = sum(n for _s, end, n in groups if end <= cut)
        streamed = b"".join(finished_file_stream(p))  # the file itself unchanged
        assert p.stat().st_size == cut
        s = recover_in_place(p)
        assert s.message_count == expected
        assert p.read_bytes() == streamed
        assert len(_read_back(streamed)) == expected
        assert not list(tmp_path.glob(".*recovering"))


def test_recovery_stops_before_a_corrupt_chunk(tmp_path):
    from service.mcap_snapshot import recover_in_place

    src = tmp_path / "full.mcap"
    _random_log(src, np.random.default_rng(7), 600, 2048)
    full = bytearray(src.read_bytes())
    groups = _chunk_groups(bytes(full))
    k = len(groups) // 2
    start = groups[k][0]
    full[start + 9 + 60] ^= 0xFF  # a byte inside chunk k's compressed records
    p = tmp_path / "flipped.mcap"
    p.write_bytes(bytes(full[: groups[-1][1]]))  # unfinished: cut after the last chunk
    s = recover_in_place(p)
    assert s.message_count == sum(n for _s, _e, n in groups[:k]) and s.end == start


def test_live_snapshot_stream_is_sized_and_streams_while_recording_goes_on(tmp_path):
    from service.mcap_snapshot import finished_file_stream
    from service.messages import RunConfig

    rec = Recorder(tmp_path / "live.mcap", flush_period_s=60.0)
    try:
        rec.write_input(RunConfig(robot_id="snap", seed=4))
        for i in range(2000):
            rec.write_input(Control(stamp_ns=(i + 1) * 1000, seq=i, u=[1.0, 0.0]))
        stream = rec.snapshot_stream()
        for i in range(2000, 4000):  # written after the flush: not in this snapshot
            rec.write_input(Control(stamp_ns=(i + 1) * 1000, seq=i, u=[1.0, 0.0]))
        rec.flush()
        data = b"".join(stream)
        assert len(data) == stream.size
        (tmp_path / "s.mcap").write_bytes(data)
        assert [c.seq for c in read_log(tmp_path / "s.mcap", recover=False).controls] == list(range(2000))
    finally:
        rec.close()
    assert b"".join(rec.snapshot_stream()) == (tmp_path / "live.mcap").read_bytes()
    assert b"".join(finished_file_stream(rec.path)) == rec.path.read_bytes()


def test_finish_unfinished_finishes_only_what_is_unfinished(tmp_path):
    from service.mcap_snapshot import finish_unfinished

    _random_log(tmp_path / "a.mcap", np.random.default_rng(1), 300, 2048)
    full = (tmp_path / "a.mcap").read_bytes()
    groups = _chunk_groups(full)
    (tmp_path / "b.mcap").write_bytes(full[: groups[2][1] + 5])  # killed mid-write
    (tmp_path / "c.mcap").write_bytes(b"not an mcap file")
    assert finish_unfinished(tmp_path) == [tmp_path / "b.mcap"]
    assert (tmp_path / "a.mcap").read_bytes() == full and (tmp_path / "c.mcap").read_bytes() == b"not an mcap file"
    assert sum(read_log(tmp_path / "b.mcap", recover=False).topic_counts.values()) == sum(n for *_x, n in groups[:3])
