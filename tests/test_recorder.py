"""Recorder: Foxglove channels valid against the official schemas, live snapshots, kill -9 durability,
hostile and random writer items skipped and counted (the writer stays up)."""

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
    """A finished recording of a short session (maps published often, each with its path)."""
    d = tmp_path_factory.mktemp("rec")
    cfg, seq = scenario("fox", n_controls=160)
    with SessionManager(None, d, SessionOptions(map_period_s=0.01, path_poses_per_s=0)) as m:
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
    from mcap.records import Message, MessageIndex

    from service import recorder_writer as recorder
    from service.recorder_fast import _fast_index_write

    original, original_index = Message.write, MessageIndex.write
    try:
        assert recorder.install_fast_message_write()
    finally:
        installed, Message.write = Message.write, original
        installed_index, MessageIndex.write = MessageIndex.write, original_index
    assert installed is recorder._fast_message_write and installed_index is _fast_index_write
    for idx in [MessageIndex(channel_id=4, records=[]),
                MessageIndex(channel_id=9, records=[(218_925_000_000 + i, 1000 * i) for i in range(300)])]:
        ref, fast = RecordBuilder(), RecordBuilder()
        original_index(idx, ref)
        _fast_index_write(idx, fast)
        assert ref.end() == fast.end()
    for m in [
        Message(channel_id=1, log_time=0, data=b"", publish_time=0, sequence=0),
        Message(channel_id=7, log_time=218_925_000_000, data=b'{"stamp_ns":1,"seq":2,"u":[3.0,0.0]}',
                publish_time=218_925_000_000, sequence=123_456),
    ]:
        ref, fast = RecordBuilder(), RecordBuilder()
        original(m, ref)
        recorder._fast_message_write(m, fast)
        assert ref.end() == fast.end()


def test_fast_add_message_writes_the_librarys_file(tmp_path):
    """LogWriter.write_raw with the writer process's fast_add_message (service/recorder_fast.py) gives the file
    mcap's own add_message gives, byte for byte, on a real stream (inputs and estimates, chunks finalised), and
    the file reads back as the same log."""
    import io

    from _live import scenario, stream
    from service.mcaplog import TOPICS, LogWriter, read_log
    from service.messages import SCHEMA_NAMES, schema_bytes
    from service.recorder_fast import fast_add_message, install_fast_add_message

    cfg, seq = scenario("fa", n_controls=120)
    msgs = stream(cfg, seq)

    def write(fast: bool) -> bytes:
        f = io.BytesIO()
        w = LogWriter(f, chunk_size=4096)
        w.fast_add = fast_add_message if fast else None  # this writer only (an instance attribute)
        for topic, model in TOPICS.items():
            w.add_channel(topic, SCHEMA_NAMES[model], schema_bytes(model))
        w.write(msgs[0])
        for m in msgs[1:]:
            w.write_raw({"Control": "/control", "Observations": "/observations", "GroundTruth": "/truth",
                         "TrueMap": "/truth/map"}[type(m).__name__], m.stamp_ns, m.to_json())
        w.close()
        return f.getvalue()

    ref = write(False)
    assert write(True) == ref and len(ref) > 4 * 4096
    path = tmp_path / "fa.mcap"
    path.write_bytes(ref)
    lg = read_log(path)
    assert len(lg.controls) == seq.n_controls and len(lg.observations) == seq.n_epochs
    import mcap.writer as mw

    saved = LogWriter.__dict__["fast_add"], LogWriter.__dict__["fast_add_many"], mw.zstandard
    try:
        assert install_fast_add_message() and LogWriter.fast_add is fast_add_message
    finally:  # later in-process tests get the library's paths back (the class attributes as they were)
        LogWriter.fast_add, LogWriter.fast_add_many, mw.zstandard = saved


# ------------------------------------------------------------------ the writer survives what it is handed
def _map_json(stamp: int, *, x: float = 1.0) -> bytes:
    from service.messages import LandmarkEstimate

    m = MapEstimate(robot_id="bad", stamp_ns=stamp, update_index=1, x=0.0, y=0.0, theta=0.0,
                    covariance=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], n_eff=1.0, particles=1,
                    landmarks=[LandmarkEstimate(id=3, x=x, y=2.0, covariance=[1.0, 0.0, 0.0, 1.0])])
    return m.to_json()


def test_hostile_items_are_skipped_and_counted_and_the_writer_lives(tmp_path):
    """The issue's items (stamp 2**64, a config whose robot_id has a trailing newline, garbage
    map JSON, wrong types) and more: each is skipped and counted by reason, the writer stays
    up, and every recording keeps everything valid it was given."""
    from collections import Counter

    from service.messages import RunConfig
    from service.recorder import RecorderHost

    newline_cfg = RunConfig(robot_id="bad", seed=2).to_json().replace(b'"robot_id":"bad"', b'"robot_id":"bad\\n"')
    est = b'{"any":"estimate"}'
    hostile = [
        (("in", "/control", 2**64, b"{}"), "bad_stamp"),
        (("in", "/control", -1, b"{}"), "bad_stamp"),
        (("in", "/control", True, b"{}"), "bad_stamp"),
        (("in", "/control", "1000", b"{}"), "bad_stamp"),
        (("in", "/control", 1.5, b"{}"), "bad_stamp"),
        (("in", "/control", 10**30, b"{}"), "bad_stamp"),
        (("upd", "/control", 2**64, b"{}", est, 0.0, 0.0, 0.0, True), "bad_stamp"),
        (("map", 2**70, _map_json(5), None), "bad_stamp"),
        (("config", newline_cfg), "bad_config"),
        (("config", b"garbage"), "bad_config"),
        (("config", 17), "bad_item"),
        (("map", 5, b"{not json", None), "bad_map"),
        (("map", 5, _map_json(5).replace(b'"x":1.0', b'"x":"one"'), None), "bad_map"),
        (("map", 5, _map_json(5), b"\x00" * 7), "bad_payload"),
        (("map", 5, _map_json(5), np.array([[0.0, np.nan, 0.0]]).tobytes()), "bad_map"),
        (("path", 5, "bad", np.array([[0.0, np.inf, 0.0]]).tobytes()), "bad_path"),
        (("path", 5, 7, b""), "bad_payload"),
        (("path", 5, "bad", b"\x00" * 7), "bad_payload"),
        (("path", 2**70, "bad", b""), "bad_stamp"),
        (("path", 5, "bad"), "bad_item"),
        (("in", "/control", 5, "a str"), "bad_payload"),
        (("upd", "/control", 5, b"{}", None, 0.0, 0.0, 0.0, True), "bad_payload"),
        (("in", "/nope", 5, b"{}"), "unknown_topic"),
        (("in", "/config", 5, b"{}"), "unknown_topic"),
        (("zap", 1), "unknown_kind"),
        (("in", "/control"), "bad_item"),
        ([1, 2], "bad_item"),
        ((), "bad_item"),
        ("text", "bad_item"),
        (("pose", 5, est, float("nan"), 0.0, 0.0, True), "nonfinite_pose"),  # estimate kept, no Foxglove pose
        (("pose", 6, est, 10**400, 0, 0, True), "nonfinite_pose"),
    ]
    host = RecorderHost()
    try:
        good = host.open(tmp_path / "good.mcap")
        bad = host.open(tmp_path / "bad.mcap")
        good.write_input(RunConfig(robot_id="good", seed=1))
        bad.write_input(RunConfig(robot_id="bad", seed=2))
        for i, (item, _reason) in enumerate(hostile):
            bad._put(item)
            for rec in (good, bad):
                rec.write_input(Control(stamp_ns=1000 * (i + 1), seq=i, u=[1.0, 0.0]))
        bad.write_map(parse(MapEstimate, _map_json(10**6)))
        stats = host.stats()
        expected = Counter(reason for _item, reason in hostile)
        assert stats["files"][bad._rid]["skip_reasons"] == dict(expected)
        assert stats["files"][good._rid]["skipped"] == 0 and stats["skipped"] == len(hostile)
        h = host.health()
        assert h.alive and h.restarts == 0 and h.reason is None and h.skipped_items == len(hostile)
        with pytest.raises(Exception, match="exists"):  # a failed open answers an error ...
            host.open(tmp_path / "good.mcap")
        assert host.health().alive  # ... and the writer carries on
        good.close()
        bad.close()
    finally:
        host.close()
    for name, seed in (("good", 1), ("bad", 2)):
        lg = read_log(tmp_path / f"{name}.mcap", recover=False)
        assert lg.config.seed == seed and [c.seq for c in lg.controls] == list(range(len(hostile)))
    counts = read_log(tmp_path / "bad.mcap", recover=False).topic_counts
    assert counts["/slam/estimate"] == 2 and "/slam/pose" not in counts
    assert counts["/slam/map"] == counts["/slam/landmarks"] == 1


def test_random_items_never_stop_the_writer(tmp_path_factory):
    """Property: whatever tuples a recorder is handed (hypothesis: every item kind with
    arbitrary values, odd arities, non-tuples), the writer stays up, counts every item, and
    the file still finishes and reads back."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    from service.recorder import RecorderHost

    value = st.one_of(
        st.none(), st.booleans(), st.integers(min_value=-(2**70), max_value=2**70),
        st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20), st.binary(max_size=40),
        st.sampled_from([b'{"x":1}', b"{not json", _map_json(5), "/control", "/slam/map", "/config"]),
    )
    kind = st.sampled_from(["upd", "in", "config", "pose", "map", "zap", ""])
    item = st.one_of(st.tuples(kind).flatmap(lambda k: st.lists(value, max_size=9).map(lambda v: k + tuple(v))),
                     value, st.lists(value, max_size=3))
    d = tmp_path_factory.mktemp("fuzz")
    host = RecorderHost()
    n = [0]
    try:
        @settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
        @given(st.lists(item, max_size=30))
        def run(items):
            n[0] += 1
            rec = host.open(d / f"f{n[0]}.mcap", flush_period_s=0.05)
            for it in items:
                rec._put(it)
            st_ = host.stats()
            assert st_["files"][rec._rid]["items"] == len(items)
            rec.close()
            assert host.health().alive and host.health().restarts == 0
            read_log(d / f"f{n[0]}.mcap", recover=False, strict=False)

        run()
    finally:
        host.close()
