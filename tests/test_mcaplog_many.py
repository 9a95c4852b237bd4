"""LogWriter.write_raw_many (service/mcaplog_writer.py) writes the file that write_raw of each record in order
writes, byte for byte: with mcap's own add_message and with the recorder's fast paths (service/recorder_fast.py),
across chunk boundaries, mixed with single writes; a call that fails writes nothing."""

from __future__ import annotations

import io

import numpy as np
import pytest

from service.mcaplog import TOPICS, LogWriter, read_log
from service.messages import SCHEMA_NAMES, schema_bytes

_TOPICS = list(TOPICS)[1:]  # /control, /observations, /truth, /truth/map


def _writer(chunk_size: int, fast: bool) -> tuple[io.BytesIO, LogWriter]:
    from service.recorder_fast import fast_add_message, fast_add_many

    f = io.BytesIO()
    w = LogWriter(f, chunk_size=chunk_size)
    if fast:  # this writer only (instance attributes)
        w.fast_add = fast_add_message
        w.fast_add_many = fast_add_many
    else:
        w.fast_add = None
        w.fast_add_many = None
    for topic, model in TOPICS.items():
        w.add_channel(topic, SCHEMA_NAMES[model], schema_bytes(model))
    return f, w


def _records(seed: int, n: int) -> list[tuple[str, int, bytes]]:
    rng = np.random.default_rng(seed)
    out = []
    t = 1_000_000_000
    for i in range(n):
        t += int(rng.integers(-3_000_000, 40_000_000))  # stamps not monotone: start/end times are min/max
        size = int(rng.choice([0, 5, 60, 300, 2500]))
        out.append((_TOPICS[int(rng.integers(len(_TOPICS)))], max(t, 0), bytes(rng.integers(32, 127, size, dtype=np.uint8))))
    return out


def _single(records, chunk_size: int) -> bytes:
    f, w = _writer(chunk_size, fast=False)
    for topic, stamp, data in records:
        w.write_raw(topic, stamp, data)
    w.close()
    return f.getvalue()


def _many(records, chunk_size: int, fast: bool, batches: list[int]) -> bytes:
    f, w = _writer(chunk_size, fast)
    i = 0
    for k, size in enumerate(batches):
        part = records[i:i + size]
        i += size
        if k % 3 == 2 and part:  # some records one by one in between
            for topic, stamp, data in part:
                w.write_raw(topic, stamp, data)
            continue
        w.write_raw_many([r[0] for r in part], np.asarray([r[1] for r in part], dtype=np.uint64) if k % 2 else
                         [r[1] for r in part], [r[2] for r in part])
    w.write_raw_many(*zip(*records[i:])) if records[i:] else None
    w.close()
    return f.getvalue()


@pytest.mark.parametrize("fast", [False, True])
@pytest.mark.parametrize("chunk_size", [1, 700, 4096, 256 * 1024])
def test_write_raw_many_is_write_raw_in_order(fast: bool, chunk_size: int) -> None:
    records = _records(chunk_size, 600)
    ref = _single(records, chunk_size)
    for batches in ([600], [1, 0, 7, 64, 200, 3, 97], [13] * 40):
        assert _many(records, chunk_size, fast, batches) == ref


def test_write_raw_many_reads_back(tmp_path) -> None:
    """The file of a bulk write holds every record with its topic, stamp and sequence."""
    from _live import scenario, stream

    cfg, seq = scenario("wm", n_controls=80)
    msgs = stream(cfg, seq)
    names = {"Control": "/control", "Observations": "/observations", "GroundTruth": "/truth", "TrueMap": "/truth/map"}
    path = tmp_path / "many.mcap"
    with open(path, "wb") as fh:
        w = LogWriter(fh, chunk_size=4096)
        w.write(msgs[0])
        for topic, model in TOPICS.items():
            w.add_channel(topic, SCHEMA_NAMES[model], schema_bytes(model))
        rest = msgs[1:]
        w.write_raw_many([names[type(m).__name__] for m in rest], [m.stamp_ns for m in rest], [m.to_json() for m in rest])
        w.close()
    lg = read_log(path)
    assert len(lg.controls) == seq.n_controls and len(lg.observations) == seq.n_epochs


@pytest.mark.parametrize("fast", [False, True])
def test_write_raw_many_that_fails_writes_nothing(fast: bool) -> None:
    records = _records(3, 50)
    ref = _single(records, 700)
    f, w = _writer(700, fast)
    for topic, stamp, data in records[:20]:
        w.write_raw(topic, stamp, data)
    with pytest.raises(KeyError, match="/nope"):
        w.write_raw_many(["/control", "/nope"], [1, 2], [b"{}", b"{}"])
    with pytest.raises(ValueError, match="0..2"):
        w.write_raw_many(["/control", "/control"], [1, -1], [b"{}", b"{}"])
    with pytest.raises(ValueError, match="0..2"):
        w.write_raw_many(["/control"], [2**64], [b"{}"])
    with pytest.raises(ValueError, match="bytes"):
        w.write_raw_many(["/control", "/control"], [1, 2], [b"{}", "{}"])  # type: ignore[list-item]
    with pytest.raises(ValueError, match="as many"):
        w.write_raw_many(["/control", "/control"], [1], [b"{}", b"{}"])
    if fast:  # collected single records are checked at the call too (the library's path fails inside mcap)
        with pytest.raises(ValueError, match="0..2"):
            w.write_raw("/control", -1, b"{}")
        with pytest.raises(ValueError, match="bytes"):
            w.write_raw("/control", 1, "{}")  # type: ignore[arg-type]
    with pytest.raises(KeyError):
        w.write_raw("/nope", 1, b"{}")
    w.write_raw_many([], [], [])
    w.write_raw_many(*zip(*records[20:]))
    w.close()
    assert f.getvalue() == ref


def test_install_sets_both_fast_paths_when_sample_files_match() -> None:
    from service import recorder_fast

    for mode in ("one", "many"):
        assert recorder_fast._sample_file(mode) == recorder_fast._sample_file("library")
    import mcap.writer as mw

    saved, zstd = (LogWriter.fast_add, LogWriter.fast_add_many), mw.zstandard
    try:
        assert recorder_fast.install_fast_add_message()
        assert LogWriter.fast_add is recorder_fast.fast_add_message
        assert LogWriter.fast_add_many is recorder_fast.fast_add_many
        assert isinstance(mw.zstandard, recorder_fast._ReusedZstd)
    finally:
        (LogWriter.fast_add, LogWriter.fast_add_many), mw.zstandard = saved, zstd


@pytest.mark.parametrize("chunk_size", [900, 64 * 1024])
def test_collected_records_keep_their_place_among_every_other_call(chunk_size: int) -> None:
    """With fast_add_many, write_raw and write_raw_many collect records (service/mcaplog_writer.py, DRAIN_AT);
    write() through the library (on a channel whose index the bulk path started in the same chunk),
    add_channel and flush in between still give the library's file, byte for byte, and more than DRAIN_AT
    records in one go too."""
    from service.mcaplog_writer import DRAIN_AT
    from service.messages import Control, RunConfig

    records = _records(11, 2 * DRAIN_AT + 300)

    def write(fast: bool) -> bytes:
        f, w = _writer(chunk_size, fast)
        w.write(RunConfig(robot_id="m", seed=3))
        w.write_raw_many(*zip(*records[:50]))
        w.write(Control(stamp_ns=5_000_000_000, seq=1, u=[1.0, 0.0]))  # library add_message on /control
        for topic, stamp, data in records[50:80]:
            w.write_raw(topic, stamp, data)
        w.write(Control(stamp_ns=5_000_000_001, seq=2, u=[1.0, 0.5]))
        w.add_channel("/extra", "x", b"{}")
        w.write_raw_many(["/extra", "/control"], [7, 8], [b'{"e":1}', b'{"c":1}'])
        w.flush()
        w.write_raw_many(*zip(*records[80:]))  # more than DRAIN_AT at once
        w.write_raw("/extra", 9, b"{}")
        w.close()
        return f.getvalue()

    ref = write(False)
    assert write(True) == ref


def test_the_kept_compressor_writes_the_librarys_bytes() -> None:
    """install_reused_compressor (service/recorder_fast.py): files with one kept zstd compressor are the
    files zstandard.compress gives; installed once, undone here."""
    import mcap.writer as mw

    from service import recorder_fast

    original = mw.zstandard
    ref = recorder_fast._sample_file("library")
    try:
        assert recorder_fast.install_reused_compressor()
        assert isinstance(mw.zstandard, recorder_fast._ReusedZstd) and recorder_fast.install_reused_compressor()
        assert recorder_fast._sample_file("library") == ref == recorder_fast._sample_file("many")
        records = _records(5, 400)
        assert _many(records, 700, True, [400]) == _single(records, 700)
    finally:
        mw.zstandard = original
