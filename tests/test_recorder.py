"""Recorder: Foxglove channels valid against the official schemas, live snapshots, kill -9 durability."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from _live import KIND, scenario, stream
from service import foxglove
from service.mcaplog import read_log
from service.messages import Control, MapEstimate, PoseEstimate, parse
from service.recorder import OUTPUT_TOPICS, Recorder
from service.manager import SessionManager
from service.options import SessionOptions

REPO = Path(__file__).resolve().parents[1]


def _all_messages(path: Path) -> list[tuple[str, str, bytes]]:
    with open(path, "rb") as f:
        r = make_reader(f)
        return [(ch.topic, sch.name if sch else "", m.data) for sch, ch, m in r.iter_messages()]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A finished recording of a short session (maps published often)."""
    d = tmp_path_factory.mktemp("rec")
    cfg, seq = scenario("fox", n_controls=160)
    with SessionManager(None, d, SessionOptions(map_period_s=0.01)) as m:
        s = m.configure(cfg)
        for msg in stream(cfg, seq)[1:]:
            assert s.submit(KIND[type(msg)], msg)
            if isinstance(msg, Control) and msg.seq % 40 == 0:
                time.sleep(0.03)  # let a few throttled maps through
        assert s.wait_idle(60)
        path = s.recording_path
    return path, cfg, seq


def test_foxglove_channels_validate_against_official_schemas(recording):
    path, _cfg, _seq = recording
    validators = {
        name: jsonschema.validators.validator_for(foxglove.schema(name))(foxglove.schema(name))
        for name in foxglove.FOXGLOVE_SCHEMAS
    }
    counts = {t: 0 for t in OUTPUT_TOPICS}
    with open(path, "rb") as f:
        r = make_reader(f)
        for sch, ch, m in r.iter_messages():
            if ch.topic not in OUTPUT_TOPICS:
                continue
            assert sch is not None and sch.name == OUTPUT_TOPICS[ch.topic] and sch.encoding == "jsonschema"
            assert ch.message_encoding == "json"
            counts[ch.topic] += 1
            if sch.name in validators:
                assert json.loads(sch.data) == foxglove.schema(sch.name)  # the vendored schema, unchanged
                validators[sch.name].validate(json.loads(m.data))
            elif ch.topic == "/slam/estimate":
                parse(PoseEstimate, m.data)
            else:
                parse(MapEstimate, m.data)
    assert all(counts[t] > 0 for t in OUTPUT_TOPICS), counts
    assert counts["/slam/landmarks"] >= 2 and counts["/slam/path"] == counts["/slam/map"]


def test_invalid_foxglove_message_fails_validation():
    """The validation above can fail: a wrong field type is caught."""
    sch = foxglove.schema("foxglove.PoseInFrame")
    good = json.loads(foxglove.pose_in_frame_json(1_500_000_000, 1.0, 2.0, 0.3))
    jsonschema.validate(good, sch)
    assert good == foxglove.pose_in_frame(1_500_000_000, 1.0, 2.0, 0.3)
    bad = dict(good, timestamp={"sec": -1, "nsec": 0})
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, sch)


def test_recording_reads_back_every_input_in_the_log_format(recording):
    path, cfg, seq = recording
    lg = read_log(path, recover=False)
    assert not lg.recovered
    assert lg.config is not None and lg.config.robot_id == cfg.robot_id and lg.config.seed == cfg.seed
    assert lg.metadata["sofastslam"]["seed"] == str(cfg.seed)
    assert [c.u for c in lg.controls] == seq.controls.tolist()
    assert [o.stamp_ns for o in lg.observations] == seq.epoch_stamps_ns.tolist()
    assert len(lg.truth) == len(seq.truth_stamps_ns)
    assert lg.true_map is not None and len(lg.true_map.landmarks) == len(seq.true_landmarks)


def test_ellipse_points_are_n_sigma_ellipses():
    pts = foxglove.ellipse_points(np.array([[10.0, -5.0]]), np.array([[[4.0, 0.0], [0.0, 1.0]]]), n_sigma=2.0)
    assert pts.shape == (1, 24, 2)
    np.testing.assert_allclose(np.abs(pts[0, :, 0] - 10.0).max(), 4.0, rtol=1e-12)
    np.testing.assert_allclose(np.abs(pts[0, :, 1] + 5.0).max(), 2.0, rtol=1e-12)
    rot = foxglove.ellipse_points(np.zeros((1, 2)), np.array([[[2.0, 1.0], [1.0, 2.0]]]), n_sigma=1.0)
    r = np.hypot(rot[0, :, 0], rot[0, :, 1])
    np.testing.assert_allclose([r.max(), r.min()], [np.sqrt(3.0), 1.0], rtol=1e-3)


def test_live_snapshot_is_a_finished_copy(tmp_path):
    rec = Recorder(tmp_path / "live.mcap", flush_period_s=60.0)
    try:
        from service.messages import RunConfig

        rec.write_input(RunConfig(robot_id="snap", seed=4))
        for i in range(500):
            rec.write_input(Control(stamp_ns=(i + 1) * 1000, seq=i, u=[1.0, 0.0]))
        snap = rec.snapshot(tmp_path / "snap.mcap")
        lg = read_log(snap, recover=False)  # finished file: summary and footer present
        assert len(lg.controls) == 500 and lg.config.seed == 4
        assert lg.metadata["sofastslam"]["seed"] == "4"
        rec.write_input(Control(stamp_ns=10**9, seq=500, u=[1.0, 0.0]))
        assert len(read_log(rec.snapshot(tmp_path / "snap2.mcap"), recover=False).controls) == 501
    finally:
        rec.close()
    assert len(read_log(tmp_path / "live.mcap", recover=False).controls) == 501
    assert len(read_log(rec.snapshot(tmp_path / "snap3.mcap"), recover=False).controls) == 501


_WRITER = textwrap.dedent(
    """
    import sys, time
    from service.recorder import Recorder
    from service.messages import RunConfig, Control
    rec = Recorder(sys.argv[1], flush_period_s=1.0)
    rec.write_input(RunConfig(robot_id="k9", seed=1))
    i = 0
    t0 = time.monotonic()
    while True:
        rec.write_input(Control(stamp_ns=(i + 1) * 1000, seq=i, u=[1.0, 0.0]))
        i += 1
        if i % 50 == 0:
            print(i, flush=True)
        time.sleep(0.002)
    """
)


def _run_writer_then_kill(path: Path, *, whole_group: bool) -> tuple[list[tuple[float, int]], float]:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE, text=True, env=env,
                            cwd=REPO, start_new_session=True)
    progress: list[tuple[float, int]] = []
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            progress.append((time.monotonic(), int(line)))
            if progress[-1][0] - progress[0][0] > 3.0:
                break
        assert progress and progress[-1][0] - progress[0][0] > 3.0, "writer did not run for 3 s"
    finally:
        t_kill = time.monotonic()
        if whole_group:
            os.killpg(proc.pid, signal.SIGKILL)  # the service and its writer process, as an OOM kill or `kill -9 -PGID`
        else:
            proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    return progress, t_kill


def test_kill_9_of_service_and_writer_loses_at_most_about_a_second(tmp_path):
    path = tmp_path / "killed.mcap"
    progress, t_kill = _run_writer_then_kill(path, whole_group=True)
    lg = read_log(path)  # recovery pass: the file was never finished
    assert lg.recovered
    assert lg.config is not None and lg.config.robot_id == "k9"
    got = len(lg.controls)
    # everything written more than ~1 s (flush period + send period) + scheduling slack before the kill is on disk
    must = max(n for t, n in progress if t <= t_kill - 2.0)
    assert got >= must, (got, must, progress[-1])
    assert [c.seq for c in lg.controls] == list(range(got))


def test_kill_9_of_service_alone_lets_the_writer_finish_the_file(tmp_path):
    path = tmp_path / "orphan.mcap"
    progress, t_kill = _run_writer_then_kill(path, whole_group=False)
    deadline = time.monotonic() + 30.0
    while True:  # the writer process sees the pipe close and finishes the file
        try:
            lg = read_log(path, recover=False)
            break
        except Exception:  # noqa: BLE001 - LogError until finished
            assert time.monotonic() < deadline, "orphaned writer did not finish the file"
            time.sleep(0.05)
    assert not lg.recovered
    must = max(n for t, n in progress if t <= t_kill - 0.3)
    assert len(lg.controls) >= must


def test_fast_message_records_are_the_librarys_bytes():
    """The writer process's message-record encoder (recorder_writer._fast_message_write) matches mcap's own."""
    from mcap.data_stream import RecordBuilder
    from mcap.records import Message

    from service import recorder_writer as recorder

    original = Message.write
    try:
        assert recorder.install_fast_message_write()
    finally:
        installed, Message.write = Message.write, original
    assert installed is recorder._fast_message_write
    for m in [
        Message(channel_id=1, log_time=0, data=b"", publish_time=0, sequence=0),
        Message(channel_id=7, log_time=218_925_000_000, data=b'{"stamp_ns":1,"seq":2,"u":[3.0,0.0]}',
                publish_time=218_925_000_000, sequence=123_456),
    ]:
        ref, fast = RecordBuilder(), RecordBuilder()
        original(m, ref)
        recorder._fast_message_write(m, fast)
        assert ref.end() == fast.end()
