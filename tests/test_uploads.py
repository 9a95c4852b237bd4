"""Hostile and damaged uploads (issue 11, points 4 and 5).

Decompression bombs (a chunk whose content really expands past 1 GB, with an honest or a
lying declared size, zstd and lz4), lying chunk sizes and one-byte flips are refused with
422 naming the chunk's byte offset, with the peak RSS growth of the service process
measured in a fresh process (< 100 MB) and nothing left under ``uploads/`` and
``evaluations/``. A cleanly truncated log is accepted with ``recovered``; a valid log is
read exactly as ``read_log`` reads it. Every hostile file is built by hand from a real log.
"""

from __future__ import annotations

import io
import json
import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import lz4.frame
import pytest
import zstandard
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.records import Chunk, DataEnd, Footer
from mcap.writer import CompressionType, Writer

from clients.simulator import SimConfig, simulate
from service.mcap_guard import GuardLimits, McapCorrupt, VerifiedMcap
from service.mcap_guard_log import read_verified_log
from service.mcaplog import LogError, LogWriter, messages_from_sequence, read_log
from service.messages import SCHEMA_NAMES, Control, RunConfig, schema_bytes
from service.uploads import UploadRejected, check_log
from service_helpers import write_small_log

MAGIC = b"\x89MCAP0\r\n"
PIECE = 16 << 20
BOMB_BYTES = 69 * PIECE  # 1.16 GB of real content inside one chunk
RSS_LIMIT_KB = 100 * 1024
CHUNK, DATA_END, FOOTER, METADATA = 0x06, 0x0F, 0x02, 0x0C


# ---------------------------------------------------------------------------------------
# building files by hand
# ---------------------------------------------------------------------------------------
def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of every top-level record of a well-formed file."""
    out, p = [], len(MAGIC)
    while p + 9 <= len(data):
        op, n = struct.unpack_from("<BQ", data, p)
        out.append((p, op, n))
        p += 9 + n
        if op == FOOTER:
            break
    return out


def _first(data: bytes, opcode: int) -> tuple[int, int]:
    """Offset and length of the first record with ``opcode``."""
    return next((p, n) for p, op, n in _records(data) if op == opcode)


def _chunk_at(data: bytes) -> tuple[int, Chunk]:
    p, n = _first(data, CHUNK)
    return p, Chunk.read(ReadDataStream(io.BytesIO(data[p + 9 : p + 9 + n])))


def _record_bytes(record) -> bytes:
    b = RecordBuilder()
    record.write(b)
    return b.end()


def _replace_chunk(data: bytes, chunk: Chunk) -> bytes:
    """The file's records before its first chunk, then ``chunk``, DataEnd, an empty summary, Footer, magic."""
    p, _ = _first(data, CHUNK)
    tail = _record_bytes(DataEnd(0)) + _record_bytes(Footer(summary_start=0, summary_offset_start=0, summary_crc=0))
    return data[:p] + _record_bytes(chunk) + tail + MAGIC


def _bomb(data: bytes, compression: str, honest: bool) -> bytes:
    """The real chunk's records, then a private record (opcode 0x80) of BOMB_BYTES zeros: valid content, only huge."""
    _, real = _chunk_at(data)
    content = zstandard.ZstdDecompressor().decompress(real.data, max_output_size=real.uncompressed_size)
    head = content + struct.pack("<BQ", 0x80, BOMB_BYTES)
    zeros = bytes(PIECE)
    if compression == "zstd":
        z = zstandard.ZstdCompressor().compressobj()
        parts = [z.compress(head)] + [z.compress(zeros) for _ in range(BOMB_BYTES // PIECE)] + [z.flush()]
    else:
        c = lz4.frame.LZ4FrameCompressor()
        parts = [c.begin(), c.compress(head)] + [c.compress(zeros) for _ in range(BOMB_BYTES // PIECE)] + [c.flush()]
    declared = len(head) + BOMB_BYTES if honest else real.uncompressed_size
    crc = 0 if honest else real.uncompressed_crc  # a liar copies the real chunk's size and CRC
    return _replace_chunk(
        data,
        Chunk(
            compression=compression, data=b"".join(parts), message_start_time=real.message_start_time,
            message_end_time=real.message_end_time, uncompressed_crc=crc, uncompressed_size=declared,
        ),
    )


def _lying_size(data: bytes, delta: int) -> bytes:
    """The real file with its chunk's uncompressed-size field changed by ``delta`` (nothing else)."""
    p, chunk = _chunk_at(data)
    field = p + 9 + 16  # after opcode, length, message start and end times
    out = bytearray(data)
    struct.pack_into("<Q", out, field, chunk.uncompressed_size + delta)
    return bytes(out)


def _flip(data: bytes, offset: int, mask: int = 0xFF) -> bytes:
    out = bytearray(data)
    out[offset] ^= mask
    return bytes(out)


def _flip_in_chunk(data: bytes) -> bytes:
    p, n = _first(data, CHUNK)
    return _flip(data, p + 9 + n // 2)


def _plain_log(path: Path) -> bytes:
    """The small log with uncompressed chunks: a flipped digit stays valid JSON, only the CRC can tell."""
    cfg = RunConfig(robot_id="robot", seed=3, start_stamp_ns=0)
    with LogWriter(path, compression=CompressionType.NONE) as w:
        w.write(cfg)
        for i in range(1, 51):
            w.write(Control(stamp_ns=i * 25_000_000, seq=i - 1, u=[3.0, 0.01]))
    return path.read_bytes()


def _flip_digit(data: bytes) -> bytes:
    """'3.0' -> '4.0' in one control of the (uncompressed) chunk."""
    p, n = _first(data, CHUNK)
    at = data.index(b'"u":[3.0', p, p + 9 + n) + len(b'"u":[')
    return _flip(data, at, 0x07)


def _with_data_crc(data: bytes) -> bytes:
    """The file with the data section CRC the writer left at 0 filled in (over every byte before DataEnd)."""
    p, _ = _first(data, DATA_END)
    out = bytearray(data)
    struct.pack_into("<I", out, p + 9, zlib.crc32(data[:p]))
    return bytes(out)


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> bytes:
    return write_small_log(tmp_path_factory.mktemp("uploads") / "small.mcap").read_bytes()


@pytest.fixture(scope="module")
def chunked_log(tmp_path_factory) -> Path:
    """A real simulated log in many small chunks (for truncation and equality with read_log)."""
    cfg, seq = simulate(SimConfig(seed=4, loops=1))
    path = tmp_path_factory.mktemp("uploads") / "sim.mcap"
    with LogWriter(path, chunk_size=32 * 1024) as w:
        for msg in messages_from_sequence(cfg, seq):
            w.write(msg)
    return path


def _write(tmp_path: Path, name: str, data: bytes) -> Path:
    p = tmp_path / name
    p.write_bytes(data)
    return p


# ---------------------------------------------------------------------------------------
# the three hostile uploads through the API, memory measured in a fresh process
# ---------------------------------------------------------------------------------------
_MEASURE = r"""
import json, re, sys
from pathlib import Path
from fastapi.testclient import TestClient
from service.api import ServiceConfig, create_app
from service.options import SessionOptions

def kb(field):
    return int(re.search(field + r":\s+(\d+) kB", Path("/proc/self/status").read_text()).group(1))

data_dir, files = Path(sys.argv[1]), sys.argv[2:]
bodies = [(Path(f).stem, Path(f).read_bytes()) for f in files]
cfg = ServiceConfig(data_dir=data_dir, zenoh_listen=(), session_options=SessionOptions(publish=False),
                    max_upload_bytes=64 << 20, score_fn="service_helpers:gated")
octet = {"Content-Type": "application/octet-stream"}
out = {}
with TestClient(create_app(cfg)) as c:
    c.post("/v1/evaluations", content=bodies[0][1], headers=octet)  # warm-up: imports, decompressor contexts
    for name, body in bodies:
        Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the current RSS
        before = kb("VmRSS")
        r = c.post("/v1/evaluations", content=body, headers=octet)
        out[name] = {"status": r.status_code, "detail": r.json().get("detail"), "growth_kb": kb("VmHWM") - before}
print("RESULT " + json.dumps(out))
"""


def _hostile(small: bytes, plain: bytes) -> dict[str, tuple[bytes, int]]:
    """name -> (file, byte offset of its chunk)."""
    chunk_at = _first(small, CHUNK)[0]
    plain_chunk_at = _first(plain, CHUNK)[0]
    return {
        "zstd_bomb_honest_size": (_bomb(small, "zstd", honest=True), chunk_at),
        "zstd_bomb_lying_size": (_bomb(small, "zstd", honest=False), chunk_at),
        "lz4_bomb_lying_size": (_bomb(small, "lz4", honest=False), chunk_at),
        "lying_size_smaller": (_lying_size(small, -100), chunk_at),
        "lying_size_larger": (_lying_size(small, +4096), chunk_at),
        "flip_in_zstd_chunk": (_flip_in_chunk(small), chunk_at),
        "flip_in_plain_chunk": (_flip_digit(plain), plain_chunk_at),
    }


@pytest.mark.skipif(not os.access("/proc/self/clear_refs", os.W_OK), reason="needs Linux /proc/self/clear_refs")
def test_hostile_uploads_422_bounded_memory_nothing_left(tmp_path: Path, small: bytes) -> None:
    plain = _plain_log(tmp_path / "plain.mcap")
    cases = _hostile(small, plain)
    files = [str(_write(tmp_path, f"{name}.mcap", data)) for name, (data, _) in cases.items()]
    data_dir = tmp_path / "data"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).parent), *sys.path]))
    proc = subprocess.run(
        [sys.executable, "-c", _MEASURE, str(data_dir), *files], capture_output=True, text=True, timeout=600, env=env
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))
    results = json.loads(line[len("RESULT ") :])
    assert set(results) == set(cases)
    for name, (_, chunk_at) in cases.items():
        res = results[name]
        assert res["status"] == 422, (name, res)
        assert f"the chunk at byte offset {chunk_at}" in res["detail"], (name, res["detail"])
        assert res["growth_kb"] < RSS_LIMIT_KB, (name, res)
    assert "expected at most 67108864" in results["zstd_bomb_honest_size"]["detail"]
    for name in ("zstd_bomb_lying_size", "lz4_bomb_lying_size", "lying_size_smaller"):
        assert "but holds more (decompression stopped there)" in results[name]["detail"], name
    _, real = _chunk_at(small)
    assert f"declares {real.uncompressed_size + 4096} uncompressed bytes but holds {real.uncompressed_size};" in (
        results["lying_size_larger"]["detail"]
    )
    assert "CRC mismatch in the chunk" in results["flip_in_plain_chunk"]["detail"]
    # nothing left behind: the spool is empty and no job folder was created
    assert [p for p in (data_dir / "uploads").rglob("*") if p.is_file()] == []
    assert not (data_dir / "evaluations").exists() or list((data_dir / "evaluations").iterdir()) == []


def test_bombs_really_expand_past_a_gigabyte(small: bytes) -> None:
    """The bomb is what it claims: its chunk's compressed content decompresses to more than 1 GB (counted, not kept)."""
    _, chunk = _chunk_at(_bomb(small, "zstd", honest=False))
    reader = zstandard.ZstdDecompressor().stream_reader(chunk.data)
    total = 0
    while piece := reader.read(PIECE):
        total += len(piece)
    assert total > 10**9 and len(chunk.data) < 100_000


# ---------------------------------------------------------------------------------------
# the verifying reader: what is refused, and why
# ---------------------------------------------------------------------------------------
def _rejected(path: Path, **limits: int) -> str:
    with pytest.raises(UploadRejected) as info:
        check_log(path, **limits)
    return str(info.value)


def test_lying_size_and_crc_flip_name_the_chunk(tmp_path: Path, small: bytes) -> None:
    chunk_at, chunk = _chunk_at(small)
    text = _rejected(_write(tmp_path, "larger.mcap", _lying_size(small, +4096)))
    assert text == (
        f"upload: byte offset {chunk_at}: the chunk at byte offset {chunk_at} declares {chunk.uncompressed_size + 4096} "
        f"uncompressed bytes but holds {chunk.uncompressed_size}; expected the declared size"
    )
    plain = _plain_log(tmp_path / "plain.mcap")
    text = _rejected(_write(tmp_path, "flip.mcap", _flip_digit(plain)))
    assert f"CRC mismatch in the chunk at byte offset {_first(plain, CHUNK)[0]}" in text
    assert str(tmp_path) not in text


def test_data_section_crc_is_checked(tmp_path: Path, small: bytes) -> None:
    with_crc = _with_data_crc(small)
    facts = _pass(_write(tmp_path, "crc.mcap", with_crc))
    assert facts.data_section_crc_checked and facts.summary_crc_checked and not facts.recovered
    # one flipped byte in the top-level metadata record (outside every chunk): only the data section CRC sees it
    md_at, md_len = _first(small, METADATA)
    at = with_crc.index(b"software_version", md_at) + 2
    bad = _write(tmp_path, "md.mcap", _flip(with_crc, at, 0x01))
    text = _rejected(bad)
    assert f"byte offset {_first(small, DATA_END)[0]}: data section CRC mismatch" in text
    with pytest.raises(LogError, match=f"byte offset {_first(small, DATA_END)[0]}: data section CRC mismatch"):
        read_log(bad)  # local reads use the same bounded reader


def test_summary_crc_and_closing_magic(tmp_path: Path, small: bytes) -> None:
    footer_at, _ = _first(small, FOOTER)
    summary_at = _first(small, DATA_END)[0] + 9 + 4
    first_op, first_len = struct.unpack_from("<BQ", small, summary_at)
    assert first_op == 0x03  # a Schema: its middle byte is JSON text, so the flip keeps the record well-formed
    flipped = _flip(small, summary_at + 9 + first_len // 2, 0x01)
    assert f"byte offset {footer_at}: summary CRC mismatch" in _rejected(_write(tmp_path, "s.mcap", flipped))
    assert "bytes after the closing MCAP magic" in _rejected(_write(tmp_path, "t.mcap", small + b"x"))
    assert "expected the closing MCAP magic" in _rejected(_write(tmp_path, "m.mcap", small[:-3]))
    # a corrupt length in a finished file is not taken for a truncation
    text = _rejected(_write(tmp_path, "len.mcap", _flip(small, _first(small, CHUNK)[0] + 3, 0x01)))
    assert "not a truncated one" in text


def test_record_and_decompression_limits(tmp_path: Path, small: bytes) -> None:
    p = _write(tmp_path, "small.mcap", small)
    chunk_at, chunk = _chunk_at(small)
    assert "expected at most 1000 bytes per record" in _rejected(p, max_record_bytes=1000)
    text = _rejected(p, max_decompressed_bytes=chunk.uncompressed_size - 1)
    assert f"with the chunk at byte offset {chunk_at} the chunks declare {chunk.uncompressed_size}" in text
    assert check_log(p, max_decompressed_bytes=chunk.uncompressed_size).controls == 50
    with pytest.raises(ValueError, match="max_record_bytes: expected a positive number"):
        GuardLimits(max_record_bytes=0)


def _pass(path: Path, limits: GuardLimits | None = None):
    vm = VerifiedMcap(path, limits)
    for _ in vm.messages():
        pass
    return vm.facts


def test_valid_log_reads_exactly_as_read_log(tmp_path: Path, small: bytes, chunked_log: Path) -> None:
    p = _write(tmp_path, "small.mcap", small)
    check = check_log(p)
    ref = read_log(p)
    assert (check.controls, check.observation_epochs, check.truth, check.has_true_map, check.recovered) == (
        len(ref.controls), len(ref.observations), len(ref.truth), ref.true_map is not None, False,
    )
    assert (check.robot_id, check.seed, check.bytes) == (ref.config.robot_id, ref.config.seed, len(small))
    assert read_verified_log(p) == ref
    # many chunks, truth and a true map: the same Log, message for message
    guarded = read_verified_log(chunked_log)
    assert guarded == read_log(chunked_log)
    facts = _pass(chunked_log)
    assert facts.chunks > 10 and facts.chunk_crcs_checked == facts.chunks and facts.summary_crc_checked
    c = check_log(chunked_log)
    assert (c.controls, c.truth, c.has_true_map) == (len(guarded.controls), len(guarded.truth), True)


def _chunk_offsets(data: bytes) -> list[tuple[int, int]]:
    return [(p, n) for p, op, n in _records(data) if op == CHUNK]


@pytest.mark.parametrize("where", ["inside_chunk", "at_boundary", "inside_record_head"])
def test_clean_truncation_is_recovered(tmp_path: Path, chunked_log: Path, where: str) -> None:
    data = chunked_log.read_bytes()
    chunks = _chunk_offsets(data)
    p, n = chunks[len(chunks) // 2]
    cut = {"inside_chunk": p + n // 2, "at_boundary": p, "inside_record_head": p + 4}[where]
    cut_file = _write(tmp_path, "cut.mcap", data[:cut])
    check = check_log(cut_file)
    assert check.recovered
    facts = _pass(cut_file)
    assert facts.recovered and facts.chunks == len(chunks) // 2
    assert facts.cut_at == (None if where == "at_boundary" else p)
    lg = read_verified_log(cut_file)
    ref = read_log(cut_file)  # the library's linear recovery keeps the same complete chunks
    assert lg.recovered and lg.controls == ref.controls and lg.observations == ref.observations
    assert 0 < check.controls == len(lg.controls) < len(read_log(chunked_log).controls)


def test_truncation_with_a_corrupt_chunk_is_refused(tmp_path: Path, chunked_log: Path) -> None:
    data = chunked_log.read_bytes()
    chunks = _chunk_offsets(data)
    p, n = chunks[1]
    cut = chunks[3][0] + 100
    text = _rejected(_write(tmp_path, "cutbad.mcap", _flip(data, p + 9 + n // 2)[:cut]))
    assert f"the chunk at byte offset {p}" in text


def test_score_log_reads_through_the_guard(tmp_path: Path, small: bytes) -> None:
    from service.scoring import score_log

    bomb = _write(tmp_path, "bomb.mcap", _bomb(small, "lz4", honest=False))
    with pytest.raises(McapCorrupt, match=rf"the chunk at byte offset {_first(small, CHUNK)[0]} declares"):
        score_log(bomb, "fastslam1", 5, 0)
    with pytest.raises(LogError):
        read_verified_log(_write(tmp_path, "flip.mcap", _flip_in_chunk(small)))


@pytest.mark.parametrize("compression", [CompressionType.LZ4, CompressionType.NONE, CompressionType.ZSTD])
def test_every_compression_reads_as_read_log(tmp_path: Path, compression: CompressionType) -> None:
    p = tmp_path / "c.mcap"
    with LogWriter(p, compression=compression, chunk_size=500) as w:
        w.write(RunConfig(robot_id="r", seed=1))
        for i in range(1, 200):
            w.write(Control(stamp_ns=i * 1000, seq=i, u=[1.0, 0.0]))
    facts = _pass(p)
    assert facts.chunks > 10 and facts.chunk_crcs_checked == facts.chunks
    assert read_verified_log(p) == read_log(p)
    assert check_log(p).controls == 199


def test_unchunked_file_with_data_section_crc(tmp_path: Path) -> None:
    p = tmp_path / "flat.mcap"
    with open(p, "wb") as f:
        w = Writer(f, use_chunking=False, enable_data_crcs=True)
        w.start()
        ids = {
            t: w.register_channel(topic, "json", w.register_schema(SCHEMA_NAMES[t], "jsonschema", schema_bytes(t)))
            for topic, t in (("/config", RunConfig), ("/control", Control))
        }
        cfg_ch, ctl_ch = ids[RunConfig], ids[Control]
        w.add_message(cfg_ch, 0, RunConfig(robot_id="r").to_json(), 0)
        for i in range(1, 20):
            w.add_message(ctl_ch, i * 1000, Control(stamp_ns=i * 1000, seq=i, u=[1.0, 0.0]).to_json(), i * 1000)
        w.finish()
    facts = _pass(p)
    assert facts.chunks == 0 and facts.data_section_crc_checked and facts.summary_crc_checked
    assert read_verified_log(p) == read_log(p)
    data = p.read_bytes()
    at = data.index(b'"u":[1.0') + len(b'"u":[')
    text = _rejected(_write(tmp_path, "flat_bad.mcap", _flip(data, at, 0x01)))  # 1.0 -> 0.0: still valid JSON
    assert "data section CRC mismatch" in text
