"""The bounded reader checks a file's index records against its data and reads the data in full regardless.

service/mcap_guard_index.py: a MessageIndex after each chunk must list exactly that chunk's messages on its
channel, the summary's ChunkIndex records must describe the file's chunks, the Statistics record must count
them. Files written by the mcap writer (LogWriter), the recorder's fast path (service/recorder_fast.py) and
rosbags' writer (export --rosbag2) show no problem; a corrupted index is reported (byte offset, one warning
naming the file) and loses no message.
"""

from __future__ import annotations

import logging
import struct
from pathlib import Path

import pytest

from service.mcap_guard import McapCorrupt, VerifiedMcap
from service.mcaplog import LogWriter, read_log
from service.messages import Control, Observation, Observations, RunConfig

MESSAGE_INDEX, CHUNK, CHUNK_INDEX, STATISTICS = 0x07, 0x06, 0x08, 0x0B


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, body length) of every top-level record, up to the Footer."""
    out, pos = [], 8
    while pos < len(data) - 8:
        op, length = struct.unpack_from("<BQ", data, pos)
        out.append((pos, op, length))
        if op == 0x02:
            break
        pos += 9 + length
    return out


def _first(data: bytes, opcode: int, n: int = 0) -> int:
    return [p for p, op, _ in _records(data) if op == opcode][n]


def _patch(data: bytes, at: int, fmt: str, value: int) -> bytes:
    buf = bytearray(data)
    struct.pack_into(fmt, buf, at, value)
    return bytes(buf)


def _no_summary_crc(data: bytes) -> bytes:
    """The Footer's summary CRC set to 0 (not checked): its last field, just before the closing magic."""
    return _patch(data, len(data) - 8 - 4, "<I", 0)


@pytest.fixture(scope="module")
def log_bytes(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """A log of several chunks (the writer's chunks are 1 MiB) on two channels."""
    path = tmp_path_factory.mktemp("index") / "several.mcap"
    with LogWriter(path) as w:
        w.write(RunConfig(robot_id="r", seed=1, start_stamp_ns=0))
        for i in range(1, 10_001):
            w.write(Control(stamp_ns=i * 25_000_000, seq=i - 1, u=[3.0, 0.01]))
            if i % 8 == 0:
                w.write(Observations(stamp_ns=i * 25_000_000, seq=i // 8 - 1,
                                     observations=[Observation(range_m=10.0, bearing_rad=0.2, landmark_id=1)]))
    data = path.read_bytes()
    assert sum(op == CHUNK for _, op, _ in _records(data)) >= 3
    return data


def _pass(path: Path) -> VerifiedMcap:
    vm = VerifiedMcap(path)
    for _ in vm.messages():
        pass
    return vm


def _same_log(path: Path, clean: Path) -> None:
    a, b = read_log(path), read_log(clean)
    assert a.controls == b.controls and a.observations == b.observations and a.topic_counts == b.topic_counts
    assert len(a.controls) == 10_000


def test_written_files_have_sound_indexes(log_bytes: bytes, tmp_path: Path) -> None:
    p = tmp_path / "clean.mcap"
    p.write_bytes(log_bytes)
    vm = _pass(p)
    assert not vm.facts.data_section_crc_checked  # the writer's DataEnd CRC is 0: nothing else covers the indexes
    assert vm.facts.index_problem_count == 0 and vm.facts.index_problems == []
    assert read_log(p).index_problems == []


def test_the_recorders_fast_writer_indexes_are_sound(tmp_path: Path) -> None:
    """The recorder's write_raw with fast_add_message, small chunks: every chunk's MessageIndex and ChunkIndex."""
    from _live import scenario, stream
    from service.mcaplog import TOPICS
    from service.messages import SCHEMA_NAMES, schema_bytes
    from service.recorder_fast import fast_add_message

    cfg, seq = scenario("fa", n_controls=120)
    msgs = stream(cfg, seq)
    path = tmp_path / "rec.mcap"
    with open(path, "wb") as f:
        w = LogWriter(f, chunk_size=4096)
        w.fast_add = fast_add_message
        for topic, model in TOPICS.items():
            w.add_channel(topic, SCHEMA_NAMES[model], schema_bytes(model))
        w.write(msgs[0])
        for m in msgs[1:]:
            w.write_raw({"Control": "/control", "Observations": "/observations", "GroundTruth": "/truth",
                         "TrueMap": "/truth/map"}[type(m).__name__], m.stamp_ns, m.to_json())
        w.close()
    vm = _pass(path)
    assert vm.facts.chunks >= 4 and vm.facts.index_problem_count == 0, vm.facts.index_problems


def test_rosbag2_export_and_simulated_log_indexes_are_sound(tmp_path: Path, one_loop) -> None:
    """rosbags' MCAP writer (export --rosbag2) and write_sequence's."""
    from clients.cli import main
    from service.mcaplog import write_sequence

    log = tmp_path / "sim.mcap"
    write_sequence(log, *one_loop)
    assert main(["export", str(log), "--rosbag2", str(tmp_path / "bag"), "--estimates", "none", "--storage", "mcap"]) == 0
    bags = list((tmp_path / "bag").glob("*.mcap"))
    assert len(bags) == 1
    assert _pass(bags[0]).facts.index_problem_count == 0
    assert _pass(log).facts.index_problem_count == 0


def test_a_corrupt_message_index_is_reported_and_loses_nothing(log_bytes: bytes, tmp_path: Path, caplog) -> None:
    clean = tmp_path / "clean.mcap"
    clean.write_bytes(log_bytes)
    mi = _first(log_bytes, MESSAGE_INDEX, 1)
    # body: channel id (2), records length (4), then (log time 8, offset 8) pairs: the first offset off by 9 bytes
    (offset,) = struct.unpack_from("<Q", log_bytes, mi + 9 + 6 + 8)
    bad = tmp_path / "bad-mi.mcap"
    bad.write_bytes(_patch(log_bytes, mi + 9 + 6 + 8, "<Q", offset + 9))
    with caplog.at_level(logging.WARNING, logger="service.mcap_guard"):
        vm = _pass(bad)
    assert vm.facts.index_problem_count == 1
    assert vm.facts.index_problems[0].startswith(f"byte offset {mi}: the MessageIndex of channel ")
    assert "expected exactly the chunk's messages" in vm.facts.index_problems[0]
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and warnings[0].startswith("bad-mi.mcap: 1 index record(s) disagree with the data")
    _same_log(bad, clean)
    assert read_log(bad).index_problems == vm.facts.index_problems


def test_a_message_index_with_a_bad_length_is_reported_not_refused(log_bytes: bytes, tmp_path: Path) -> None:
    clean = tmp_path / "clean.mcap"
    clean.write_bytes(log_bytes)
    mi = _first(log_bytes, MESSAGE_INDEX)
    (records_len,) = struct.unpack_from("<I", log_bytes, mi + 9 + 2)
    bad = tmp_path / "bad-len.mcap"
    bad.write_bytes(_patch(log_bytes, mi + 9 + 2, "<I", records_len + 16))  # one pair more than the record holds
    vm = _pass(bad)
    assert vm.facts.index_problem_count >= 1
    assert vm.facts.index_problems[0].startswith(f"byte offset {mi}: a MessageIndex record whose fields run past")
    _same_log(bad, clean)


@pytest.mark.parametrize("field, at, fmt, delta", [
    ("message_start_time", 0, "<Q", 1),
    ("chunk_start_offset", 16, "<Q", 1),
    ("chunk_length", 24, "<Q", -1),
])
def test_a_corrupt_chunk_index_is_reported(log_bytes: bytes, tmp_path: Path, field: str, at: int, fmt: str,
                                           delta: int) -> None:
    clean = tmp_path / "clean.mcap"
    clean.write_bytes(log_bytes)
    ci = _first(log_bytes, CHUNK_INDEX, 1)
    (value,) = struct.unpack_from(fmt, log_bytes, ci + 9 + at)
    corrupted = _patch(log_bytes, ci + 9 + at, fmt, value + delta)
    # with the Footer's summary CRC the file is refused whole, as before
    refused = tmp_path / "crc.mcap"
    refused.write_bytes(corrupted)
    with pytest.raises(McapCorrupt, match="summary CRC mismatch"):
        _pass(refused)
    # without it, only the index check sees the damage; the data is read in full
    bad = tmp_path / "bad-ci.mcap"
    bad.write_bytes(_no_summary_crc(corrupted))
    vm = _pass(bad)
    problems = vm.facts.index_problems
    assert vm.facts.index_problem_count == len(problems) == (2 if field == "chunk_start_offset" else 1), problems
    problem = problems[0]
    assert problem.startswith(f"byte offset {ci}: ")
    if field == "chunk_start_offset":  # and the chunk it should index has none
        assert "where the file has none" in problem
        assert problems[1].startswith(f"byte offset {value}: 1 chunk(s) without a ChunkIndex")
    else:
        assert f"{field} {value + delta}" in problem and f"(the chunk: {value})" in problem
    _same_log(bad, clean)


def test_wrong_statistics_are_reported(log_bytes: bytes, tmp_path: Path) -> None:
    st = _first(log_bytes, STATISTICS)
    (count,) = struct.unpack_from("<Q", log_bytes, st + 9)
    bad = tmp_path / "bad-st.mcap"
    bad.write_bytes(_no_summary_crc(_patch(log_bytes, st + 9, "<Q", count - 1)))
    vm = _pass(bad)
    assert vm.facts.index_problem_count == 1
    assert vm.facts.index_problems[0].startswith(f"byte offset {st}: the Statistics record counts (messages, chunks")
    assert f"({count - 1}, " in vm.facts.index_problems[0] and f"({count}, " in vm.facts.index_problems[0]


def test_an_unfinished_file_checks_the_indexes_of_its_complete_chunks(log_bytes: bytes, tmp_path: Path) -> None:
    mi = _first(log_bytes, MESSAGE_INDEX, 1)
    (offset,) = struct.unpack_from("<Q", log_bytes, mi + 9 + 6 + 8)
    cut = _first(log_bytes, CHUNK, 2) + 100  # inside the third chunk
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(_patch(log_bytes, mi + 9 + 6 + 8, "<Q", offset + 9)[:cut])
    vm = _pass(bad)
    assert vm.facts.recovered and vm.facts.chunks == 2
    assert vm.facts.index_problem_count == 1 and vm.facts.index_problems[0].startswith(f"byte offset {mi}: ")
