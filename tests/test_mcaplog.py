"""The MCAP log format: round trip, metadata, recovery of an unfinished file, bad files."""

from __future__ import annotations

import io

import numpy as np
import pytest
from mcap.reader import make_reader

from clients.simulator import SimConfig, simulate
from service.mcaplog import (
    LogError,
    LogWriter,
    messages_from_sequence,
    read_log,
    read_sequence,
    write_sequence,
)
from service.messages import Control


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
