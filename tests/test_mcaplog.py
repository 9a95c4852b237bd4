"""The MCAP log format: round trip, metadata, recovery of an unfinished file, bad, damaged and hostile files."""

from __future__ import annotations

import io
import struct
import tracemalloc

import numpy as np
import pytest
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Schema
from mcap.writer import CompressionType

from clients.simulator import SimConfig, simulate
from service.mcaplog import (
    LogError,
    LogWriter,
    messages_from_sequence,
    read_log,
    read_sequence,
    write_sequence,
)
from service.mcap_guard import MCAP_MAGIC
from service.messages import Control, RunConfig
from service.uploads import UploadRejected, check_log


@pytest.fixture(scope="module")
def short_run():
    return simulate(SimConfig(seed=5, loops=1, max_steps=2_000_000))


def test_round_trip_every_message(tmp_path, short_run):
    cfg, seq = short_run
    path = tmp_path / "run.mcap"
    write_sequence(path, cfg, seq)
    written = list(messages_from_sequence(cfg, seq))
    lg = read_log(path)
    assert lg.config == cfg
    assert lg.controls == [m for m in written if type(m).__name__ == "Control"]
    assert lg.observations == [m for m in written if type(m).__name__ == "Observations"]
    assert lg.truth == [m for m in written if type(m).__name__ == "GroundTruth"]
    assert lg.true_map == written[1]
    back = read_sequence(path)
    for name in ("control_stamps_ns", "controls", "epoch_stamps_ns", "obs_offsets", "obs_z", "obs_ids",
                 "truth_stamps_ns", "truth_poses", "true_landmarks", "obs_true_ids"):
        np.testing.assert_array_equal(getattr(back, name), getattr(seq, name), err_msg=name)
    assert back.motion_params == seq.motion_params and back.has_ids == seq.has_ids
    np.testing.assert_array_equal(back.dts(), seq.dts())


def test_schemas_and_metadata(tmp_path, short_run):
    cfg, seq = short_run
    path = tmp_path / "run.mcap"
    write_sequence(path, cfg, seq)
    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        summary = r.get_summary()
        names = {s.name for s in summary.schemas.values()}
        assert {"sofastslam.RunConfig", "sofastslam.Control", "sofastslam.Observations",
                "sofastslam.GroundTruth", "sofastslam.TrueMap"} <= names
        assert all(s.encoding == "jsonschema" for s in summary.schemas.values())
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        md = {m.name: m.metadata for m in r.iter_metadata()}
    assert md["sofastslam"]["seed"] == "5"
    assert md["sofastslam"]["software_version"] == cfg.software_version


def test_same_seed_byte_identical_content(tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    for p in (a, b):
        write_sequence(p, *simulate(SimConfig(seed=11, loops=1)))
    ra, rb = read_log(a), read_log(b)
    assert [m.to_json() for m in ra.controls] == [m.to_json() for m in rb.controls]
    assert [m.to_json() for m in ra.observations] == [m.to_json() for m in rb.observations]


def test_unfinished_file_recovers_flushed_chunks(tmp_path):
    path = tmp_path / "killed.mcap"
    f = open(path, "wb")
    w = LogWriter(f, chunk_size=1 << 20)
    cfg, _ = simulate(SimConfig(seed=0, loops=1, max_steps=10**6))
    w.write(cfg)
    for i in range(500):
        w.write(Control(stamp_ns=(i + 1) * 25_000_000, seq=i, u=[3.0, 0.0]))
    w.flush()
    for i in range(500, 600):  # in the open chunk: lost on a crash
        w.write(Control(stamp_ns=(i + 1) * 25_000_000, seq=i, u=[3.0, 0.0]))
    f.flush()
    f.close()  # never finished
    lg = read_log(path)
    assert lg.recovered and lg.config == cfg
    assert [c.seq for c in lg.controls] == list(range(500))
    with pytest.raises(LogError, match="not a finished MCAP"):
        read_log(path, recover=False)


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all", b"\x89MCAP0\r\n"])
def test_bad_files_raise_log_error(tmp_path, content):
    p = tmp_path / "bad.mcap"
    p.write_bytes(content)
    with pytest.raises(LogError):
        read_log(p)


def test_invalid_message_in_log(tmp_path):
    buf = io.BytesIO()
    w = LogWriter(buf)
    cid = w.add_channel("/control", "sofastslam.Control", Control.json_schema())
    w.write_raw("/control", 1, b'{"stamp_ns": 1, "seq": 0, "u": [1.0, NaN]}')
    w.close()
    p = tmp_path / "nan.mcap"
    p.write_bytes(buf.getvalue())
    with pytest.raises(LogError, match="finite"):
        read_log(p)
    lg = read_log(p, strict=False)
    assert lg.rejected == {"non_finite": 1} and cid >= 0


# -- damaged and hostile local files: the uploads' bounded reader (service/mcap_guard.py) ----------------


def _plain_log(path) -> bytes:
    """A small log with uncompressed chunks: a flipped digit stays valid JSON, only the CRC can tell."""
    with LogWriter(path, compression=CompressionType.NONE) as w:
        w.write(RunConfig(robot_id="robot", seed=3, start_stamp_ns=0))
        for i in range(1, 51):
            w.write(Control(stamp_ns=i * 25_000_000, seq=i - 1, u=[3.0, 0.01]))
    return path.read_bytes()


def _first_chunk(data: bytes) -> tuple[int, int]:
    """Offset and length of the first top-level Chunk record."""
    p = len(MCAP_MAGIC)
    while True:
        op, n = struct.unpack_from("<BQ", data, p)
        if op == Opcode.CHUNK:
            return p, n
        p += 9 + n


def _record(record) -> bytes:
    b = RecordBuilder()
    record.write(b)
    return b.end()


def _file_with_chunk(chunk: Chunk) -> bytes:
    """A finished MCAP file (header, schema, channel, ``chunk``, DataEnd, Footer) around one crafted chunk."""
    schema = Schema(id=1, name="sofastslam.Control", encoding="jsonschema", data=b"{}")
    channel = Channel(id=1, topic="/control", message_encoding="json", metadata={}, schema_id=1)
    records = [Header(profile="", library="test"), schema, channel, chunk, DataEnd(0), Footer(0, 0, 0)]
    return MCAP_MAGIC + b"".join(_record(r) for r in records) + MCAP_MAGIC


def _upload_text(path) -> str:
    """The uploads' refusal of ``path``, without its label."""
    with pytest.raises(UploadRejected) as exc:
        check_log(path, label="upload")
    return str(exc.value).removeprefix("upload: ")


def test_a_flipped_byte_is_refused_as_an_upload_would_be(tmp_path) -> None:
    good = _plain_log(tmp_path / "good.mcap")
    assert len(read_log(tmp_path / "good.mcap").controls) == 50
    at, n = _first_chunk(good)
    bad = bytearray(good)
    bad[good.index(b'"u":[3.0', at, at + 9 + n) + len(b'"u":[')] ^= 0x07  # 3.0 -> 4.0: valid JSON, wrong CRC
    p = tmp_path / "flip.mcap"
    p.write_bytes(bytes(bad))
    with pytest.raises(LogError) as exc:
        read_log(p)
    assert str(exc.value).startswith(f"{p}: byte offset {at}: CRC mismatch in the chunk at byte offset {at}")
    assert str(exc.value) == f"{p}: {_upload_text(p)}"
    for recover in (True, False):  # never taken as a truncated file and read up to the damage
        with pytest.raises(LogError, match=f"byte offset {at}: CRC mismatch"):
            read_log(p, recover=recover, strict=False)


def test_a_flipped_byte_in_a_compressed_chunk_names_its_offset(tmp_path, short_run) -> None:
    p = tmp_path / "run.mcap"
    write_sequence(p, *short_run)
    data = p.read_bytes()
    at, n = _first_chunk(data)
    bad = bytearray(data)
    bad[at + 9 + n // 2] ^= 0xFF
    p.write_bytes(bytes(bad))
    with pytest.raises(LogError, match=f"byte offset {at}: .*the chunk at byte offset {at}") as exc:
        read_log(p)
    assert str(exc.value) == f"{p}: {_upload_text(p)}"


@pytest.mark.parametrize("delta", [+4096, -1])
def test_a_lying_chunk_size_is_refused(tmp_path, delta: int) -> None:
    good = _plain_log(tmp_path / "good.mcap")
    at, _ = _first_chunk(good)
    bad = bytearray(good)
    (size,) = struct.unpack_from("<Q", good, at + 9 + 16)  # after opcode, length, message start and end times
    struct.pack_into("<Q", bad, at + 9 + 16, size + delta)
    p = tmp_path / "lying.mcap"
    p.write_bytes(bytes(bad))
    with pytest.raises(LogError, match=f"byte offset {at}: the chunk at byte offset {at} is uncompressed with "
                       f"{size} bytes but declares {size + delta}") as exc:
        read_log(p)
    assert str(exc.value) == f"{p}: {_upload_text(p)}"


def test_a_decompression_bomb_stops_at_the_declared_size(tmp_path) -> None:
    """256 MiB of zeros in an 8 kB zstd frame, declared as 1000 bytes: read_log stays within a few MB."""
    comp = zstandard.ZstdCompressor().compressobj()
    zeros = bytes(1 << 20)
    frame = b"".join(comp.compress(zeros) for _ in range(256)) + comp.flush()
    assert len(frame) < 64 * 1024
    p = tmp_path / "bomb.mcap"
    p.write_bytes(_file_with_chunk(Chunk("zstd", frame, 0, 0, 0, 1000)))
    tracemalloc.start()
    try:
        with pytest.raises(LogError, match="declares 1000 uncompressed bytes but holds more"):
            read_log(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 8 * 1024 * 1024
    # declared honestly, it is refused before any decompression: above the per-chunk cap
    p.write_bytes(_file_with_chunk(Chunk("zstd", frame, 0, 0, 0, 256 << 20)))
    with pytest.raises(LogError, match=f"declares {256 << 20} uncompressed bytes; expected at most {64 << 20}"):
        read_log(p)


def test_the_decompressed_total_and_record_sizes_are_capped(tmp_path, short_run) -> None:
    p = tmp_path / "run.mcap"
    with LogWriter(p, chunk_size=64 * 1024) as w:
        for m in messages_from_sequence(*short_run):
            w.write(m)
    assert len(read_log(p).controls) == short_run[1].n_controls
    with pytest.raises(LogError, match=r"the chunks declare \d+ uncompressed bytes in all; expected at most 200000"):
        read_log(p, max_decompressed_bytes=200_000)
    with pytest.raises(LogError, match="expected at most 1000 bytes per record"):
        read_log(p, max_record_bytes=1000)
    with pytest.raises(LogError, match="CRCs checked"):
        read_log(p, validate_crcs=False)
