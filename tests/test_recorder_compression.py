"""A recording's chunk compression (service/recorder.py ``compression``; docs/recording.md, "Compression"):
zstd (the default), lz4 and none hold the same records, are declared so in every chunk, and read back with
the mcap library and the project's reader; an unknown compression is refused naming the choices."""

from __future__ import annotations

import pytest
from mcap.reader import make_reader

from service.mcaplog import read_log
from service.messages import Control, GroundTruth, RunConfig
from service.recorder import COMPRESSIONS, RecorderHost
from service.session_pose import pose_head, pose_json_run

_CODE = {"zstd": "zstd", "lz4": "lz4", "none": ""}


def _fill(rec) -> None:
    rec.write_input(RunConfig(robot_id="rc", seed=3))
    head = pose_head("rc")
    n = 400
    stamps = [25_000_000 * (k + 1) for k in range(n)]
    raws = [Control(stamp_ns=s, seq=k, u=[1.0, 0.001 * k]).to_json() for k, s in enumerate(stamps)]
    xs, ys, ths = [0.01 * k for k in range(n)], [0.5 - 0.02 * k for k in range(n)], [0.001 * k for k in range(n)]
    rec.write_inputs_raw("/truth", stamps, [GroundTruth(stamp_ns=s, seq=k, x=1.0, y=2.0).to_json()
                                            for k, s in enumerate(stamps)])
    rec.write_run("/control", stamps, raws, head, "control", list(range(n)), xs, ys, ths, 1, 1, 1, 0, "null", "null",
                  ["tracking"] * n, [k % 3 == 0 for k in range(n)],
                  pose_json_run(head, "control", stamps, list(range(n)), xs, ys, ths, 1, 1, 1, 0, "null", "null",
                                ["tracking"] * n))


def test_every_compression_holds_the_same_records_and_reads_back(tmp_path) -> None:
    assert COMPRESSIONS == ("zstd", "lz4", "none")
    host = RecorderHost()
    try:
        for c in COMPRESSIONS:
            rec = host.open(tmp_path / f"{c}.mcap", chunk_size=16 * 1024, compression=c)  # several chunks
            assert rec.compression == c
            _fill(rec)
            rec.close()
    finally:
        host.close()
    records, sizes = {}, {}
    for c in COMPRESSIONS:
        path = tmp_path / f"{c}.mcap"
        sizes[c] = path.stat().st_size
        with open(path, "rb") as f:
            reader = make_reader(f)
            chunks = reader.get_summary().chunk_indexes
            assert len(chunks) > 3 and {ci.compression for ci in chunks} == {_CODE[c]}
            records[c] = [(ch.topic, m.log_time, m.sequence, m.data) for _s, ch, m in reader.iter_messages()]
        log = read_log(path)
        assert log.config.robot_id == "rc" and len(log.controls) == len(log.truth) == 400
        assert not log.recovered and not log.index_problems
    assert records["zstd"] == records["lz4"] == records["none"]
    assert len(records["zstd"]) == 1 + 400 + 2 * 400 + 134
    assert sizes["zstd"] < sizes["lz4"] < sizes["none"]


def test_an_unknown_compression_is_refused_naming_the_choices(tmp_path) -> None:
    host = RecorderHost()
    try:
        with pytest.raises(ValueError, match="zstd, lz4, none.*'gzip'"):
            host.open(tmp_path / "x.mcap", compression="gzip")
        assert not (tmp_path / "x.mcap").exists()
    finally:
        host.close()


def test_a_session_records_with_the_compression_its_options_name(tmp_path) -> None:
    """``SessionOptions.record_compression`` reaches the session's recorder: lz4 chunks, and the same inputs as the
    default zstd recording of the same stream; an unknown name is refused by the options, naming the choices."""
    from _live import CHANNEL, KIND, scenario, stream
    from service.options import SessionOptions
    from service.session import RobotSession

    cfg, seq = scenario("rc", n_controls=80)
    msgs = [m for m in stream(cfg, seq) if type(m) in KIND]  # the config starts the session
    logs = {}
    for c in ("lz4", "zstd"):
        d = tmp_path / c
        d.mkdir()
        s = RobotSession(cfg, options=SessionOptions(record_compression=c), recordings_dir=d)
        try:
            for m in msgs:
                assert s.submit_raw(KIND[type(m)], type(m), m.to_json(), CHANNEL[type(m)])
            assert s.wait_idle(120.0)
        finally:
            s.close()
        (path,) = d.glob("*.mcap")
        with open(path, "rb") as f:
            assert {ci.compression for ci in make_reader(f).get_summary().chunk_indexes} == {_CODE[c]}
        logs[c] = read_log(path)
    assert [c.to_json() for c in logs["lz4"].controls] == [c.to_json() for c in logs["zstd"].controls] != []
    assert len(logs["lz4"].observations) == len(logs["zstd"].observations) > 0
    with pytest.raises(ValueError, match="record_compression: expected one of zstd, lz4, none, got 'gzip'"):
        SessionOptions(record_compression="gzip")
