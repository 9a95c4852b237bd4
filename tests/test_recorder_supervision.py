"""The recorder's writer process is supervised: killed, hung or failing to start, it is restarted
and every open recording continues in a new file, the old one finished (docs/recording.md)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path


from _live import KIND, scenario, stream
from service.manager import SessionManager, recording_files
from service.mcaplog import read_log
from service.messages import Control, RunConfig
from service.options import SessionOptions
from service.recorder import RecorderHost, next_recording_path

REPO = Path(__file__).resolve().parents[1]
WAIT = 300.0  # generous: a cold writer start on a busy machine


def _until(cond, timeout: float = WAIT, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def _controls(path: Path) -> list[Control]:
    lg = read_log(path, recover=False)  # finished files only
    assert not lg.recovered
    return lg.controls


def test_kill_9_of_the_writer_mid_stream_resumes_in_a_new_file(tmp_path):
    """A SessionManager recording a session streamed at a known rate; SIGKILL of the writer
    mid-stream: a new file appears and grows, both files are finished and read back (read_log
    and ``sofastslam info``), and the stream stamps lost between them are <= 2 s (none are)."""
    cfg, seq = scenario("k9", n_controls=600)
    msgs = stream(cfg, seq, include_truth=False)[1:]
    moved: list = []
    with SessionManager(None, tmp_path, SessionOptions(flush_period_s=0.2)) as m:
        host = m._host
        assert host is not None
        host.on_restart = lambda pairs: (moved.extend(pairs), m._on_recorder_restart(pairs))
        s = m.configure(cfg)
        first = s.recording_path
        pid = host.pid
        killed_at = None
        for i, msg in enumerate(msgs):
            assert s.submit(KIND[type(msg)], msg)
            time.sleep(0.004)  # ~250 messages/s of wall time, 40 controls/s of stream time
            if killed_at is None and i == len(msgs) // 3:
                assert s.wait_idle(WAIT)
                os.kill(pid, signal.SIGKILL)
                killed_at = msg.stamp_ns
        assert s.wait_idle(WAIT)
        _until(lambda: host.health().restarts == 1 and host.health().alive, what="the writer restart")
        second = s.recording_path
        assert second != first and second.parent == first.parent
        assert recording_files(m.recordings_dir, "k9") == [first, second]
        size = second.stat().st_size
        s.submit("control", Control(stamp_ns=int(seq.control_stamps_ns[-1]) + 1000, seq=10_000, u=[0.0, 0.0]))
        assert s.wait_idle(WAIT)
        s.recording_snapshot(tmp_path / "snap.mcap")  # a flush: the new file grows
        assert second.stat().st_size > size
        assert host.pid not in (None, pid)
        h = host.health()
        assert h.alive and h.restarts == 1 and h.reason is None
    assert moved == [(first, second)]
    a, b = _controls(first), _controls(second)
    assert a and b and read_log(second, recover=False).config.seed == cfg.seed  # config first in the new file
    sent = [int(t) for t in seq.control_stamps_ns] + [int(seq.control_stamps_ns[-1]) + 1000]
    assert [c.stamp_ns for c in a + b] == sent  # nothing lost, nothing twice
    assert a[-1].stamp_ns <= killed_at < b[-1].stamp_ns
    assert (b[0].stamp_ns - a[-1].stamp_ns) * 1e-9 <= 2.0  # the brief's bound (the gap is one control period)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    for p in (first, second):
        out = subprocess.run([sys.executable, "-m", "clients.cli", "info", str(p), "--json"], cwd=REPO, env=env,
                             capture_output=True, text=True, timeout=WAIT)
        assert out.returncode == 0, out.stderr
        info = json.loads(out.stdout)
        assert info["robot_id"] == "k9" and not info["recovered_unfinished_file"]
        assert info["controls"] == len(_controls(p))


_FLAKY_WRITER = textwrap.dedent(
    """
    import os, sys, time, runpy
    flag, log = sys.argv[1], sys.argv[2]
    with open(log, "a") as f:
        f.write(f"{time.monotonic()}\\n")
    if os.path.exists(flag):
        sys.exit(3)
    sys.argv = ["service.recorder_writer", sys.argv[3]]
    runpy.run_module("service.recorder_writer", run_name="__main__", alter_sys=True)
    """
)


def test_repeated_start_failures_stay_down_with_a_reason_then_recover(tmp_path):
    flag, starts = tmp_path / "fail", tmp_path / "starts.log"
    cmd = [sys.executable, "-c", _FLAKY_WRITER, str(flag), str(starts)]
    pairs: list = []
    host = RecorderHost(pairs.extend, writer_command=cmd, restart_backoff_s=0.3, max_quick_failures=3,
                        retry_after_s=3.0, hang_timeout_s=60.0)
    try:
        rec = host.open(tmp_path / "r-20260101T000000.000000Z.mcap", flush_period_s=0.1)
        rec.write_input(RunConfig(robot_id="r", seed=9))
        for i in range(100):
            rec.write_input(Control(stamp_ns=1000 * (i + 1), seq=i, u=[1.0, 0.0]))
        rec.flush()
        flag.touch()
        os.kill(host.pid, signal.SIGKILL)
        _until(lambda: "3 restarts failed in a row" in (host.health().reason or ""), what="the writer to stay down")
        h = host.health()
        assert not h.alive and h.restarts == 0 and "exited with status 3" in h.reason and "next attempt" in h.reason
        for i in range(100, 150):  # buffered while down
            rec.write_input(Control(stamp_ns=1000 * (i + 1), seq=i, u=[1.0, 0.0]))
        late = host.open(tmp_path / "late.mcap")  # opened while down: no error, opened once a writer is up
        late.write_input(RunConfig(robot_id="late", seed=3))
        late.write_input(Control(stamp_ns=1000, seq=0, u=[1.0, 0.0]))
        assert not (tmp_path / "late.mcap").exists()
        flag.unlink()
        _until(lambda: host.health().alive, what="the retry after the pause")
        assert host.health().restarts == 1
        rec.close()
        late.close()
        assert late.paths == [tmp_path / "late.mcap"] and [c.seq for c in _controls(late.path)] == [0]
    finally:
        host.close()
    times = [float(t) for t in starts.read_text().split()]  # as each child logged its start
    # the first writer, three failed restarts in quick succession, then every further attempt
    # only after the 3 s pause (less the children's start-up jitter); the last one held
    assert len(times) >= 5, times
    assert all(b - a >= 2.0 for a, b in zip(times[3:], times[4:])), times
    assert len(pairs) == 1 and pairs[0][0] == rec.paths[0] and pairs[0][1] == rec.path
    got = [c.seq for p in rec.paths for c in _controls(p)]
    assert got == list(range(150))


def test_a_hung_writer_is_killed_and_replaced(tmp_path):
    host = RecorderHost(hang_timeout_s=2.0, restart_backoff_s=0.2)
    try:
        rec = host.open(tmp_path / "h.mcap", flush_period_s=0.1)
        rec.write_input(RunConfig(robot_id="h", seed=1))
        rec.write_input(Control(stamp_ns=1000, seq=0, u=[1.0, 0.0]))
        rec.flush()
        pid = host.pid
        os.kill(pid, signal.SIGSTOP)
        for i in range(1, 60_001):  # more than the socket holds: the supervisor blocks sending to it
            rec.write_input(Control(stamp_ns=1000 * (i + 1), seq=i, u=[1.0, 0.0]))
        _until(lambda: host.health().restarts == 1 and host.health().alive, what="the hung writer's replacement")
        assert host.pid != pid
        rec.close()
    finally:
        host.close()
    assert rec.paths[0].name == "h.mcap" and rec.path.name.startswith("h-") and rec.path.name.endswith("Z.mcap")
    assert [c.seq for p in rec.paths for c in _controls(p)] == list(range(60_001))


def test_close_while_the_writer_stays_down_finishes_the_file_here(tmp_path):
    flag = tmp_path / "fail"
    cmd = [sys.executable, "-c", _FLAKY_WRITER, str(flag), str(tmp_path / "starts.log")]
    host = RecorderHost(writer_command=cmd, restart_backoff_s=0.2, max_quick_failures=1, retry_after_s=600.0)
    try:
        rec = host.open(tmp_path / "d.mcap", flush_period_s=0.1)
        rec.write_input(RunConfig(robot_id="d", seed=2))
        for i in range(20):
            rec.write_input(Control(stamp_ns=1000 * (i + 1), seq=i, u=[1.0, 0.0]))
        rec.flush()
        flag.touch()
        os.kill(host.pid, signal.SIGKILL)
        _until(lambda: "failed in a row" in (host.health().reason or ""), what="the writer to stay down")
        for i in range(20, 25):
            rec.write_input(Control(stamp_ns=1000 * (i + 1), seq=i, u=[1.0, 0.0]))
        t0 = time.monotonic()
        rec.close(timeout=1.0)
        assert time.monotonic() - t0 < WAIT
    finally:
        host.close(timeout=5.0)
    assert rec.paths == [tmp_path / "d.mcap"]
    assert [c.seq for c in _controls(rec.path)] == list(range(20))  # finished here, up to its last flush
    assert rec.dropped == 5
    assert b"".join(rec.snapshot_stream()) == rec.path.read_bytes()  # a download still works


def test_next_recording_path_keeps_the_stem_and_the_pattern(tmp_path):
    old = tmp_path / "robot-7_a-20260101T000000.000000Z.mcap"
    new = next_recording_path(old)
    assert new.parent == tmp_path and new != old
    assert recording_files(tmp_path, "robot-7_a") == []  # nothing on disk yet
    old.touch()
    new.touch()
    assert recording_files(tmp_path, "robot-7_a") == [old, new]
    assert next_recording_path(tmp_path / "plain.mcap").name.startswith("plain-")


def test_concurrent_producers_lose_nothing_across_two_kills(tmp_path):
    """Several recordings written from threads while the writer is killed twice: every item
    of every recording is in its files exactly once, in order."""
    host = RecorderHost(restart_backoff_s=0.2)
    recs = [host.open(tmp_path / f"c{i}-20260101T000000.000000Z.mcap", flush_period_s=0.05) for i in range(3)]
    n = 3000
    stop = threading.Event()

    def produce(rec, k: int) -> None:
        rec.write_input(RunConfig(robot_id=f"c{k}", seed=k))
        for i in range(n):
            rec.write_input(Control(stamp_ns=1000 * (i + 1), seq=i, u=[float(k), 0.0]))
            if i % 50 == 0:
                time.sleep(0.005)

    threads = [threading.Thread(target=produce, args=(r, k)) for k, r in enumerate(recs)]
    try:
        for t in threads:
            t.start()
        for restarts in (1, 2):
            _until(lambda: host.health().alive, what="a live writer")
            time.sleep(0.3)
            os.kill(host.pid, signal.SIGKILL)
            _until(lambda: host.health().restarts == restarts and host.health().alive, what="the restart")
        for t in threads:
            t.join(WAIT)
        stop.set()
        for r in recs:
            r.close()
    finally:
        host.close()
    for k, r in enumerate(recs):
        got = [(c.seq, c.u[0]) for p in r.paths for c in _controls(p)]
        assert got == [(i, float(k)) for i in range(n)], r.paths
        assert all(read_log(p, recover=False).config.seed == k for p in r.paths)


def test_a_writer_killed_before_anything_was_shipped_loses_nothing_and_writes_the_config_once(tmp_path):
    """Nothing shipped yet (a slow send period): the new file gets the config once and every
    item; whatever the timing, each item is in exactly one file and each file starts with the config."""
    host = RecorderHost(send_period_s=5.0, restart_backoff_s=0.2)
    try:
        rec = host.open(tmp_path / "e-20260101T000000.000000Z.mcap", flush_period_s=0.1)
        rec.write_input(RunConfig(robot_id="e", seed=5))
        for i in range(10):
            rec.write_input(Control(stamp_ns=1000 * (i + 1), seq=i, u=[1.0, 0.0]))
        os.kill(host.pid, signal.SIGKILL)
        _until(lambda: host.health().restarts == 1 and host.health().alive, what="the restart")
        rec.close()
    finally:
        host.close()
    assert rec.path != tmp_path / "e-20260101T000000.000000Z.mcap"
    assert [c.seq for p in rec.paths for c in _controls(p)] == list(range(10))
    for p in rec.paths:
        lg = read_log(p, recover=False)
        assert lg.topic_counts["/config"] == 1 and lg.config.seed == 5
    assert sorted(tmp_path.glob("*.mcap")) == sorted(rec.paths)


def test_the_true_map_is_written_again_in_the_new_file(tmp_path):
    """A recording that moves to a new file after a writer death carries its config and the
    robot's true map again, so the new file scores against the truth like the old one."""
    from service.messages import TrueLandmark, TrueMap

    cfg, seq = scenario("tm", n_controls=60)
    msgs = stream(cfg, seq, include_truth=False)[1:]
    true_map = TrueMap(stamp_ns=0, landmarks=[TrueLandmark(id=i, x=float(i), y=-float(i)) for i in range(5)])
    with SessionManager(None, tmp_path, SessionOptions(flush_period_s=0.2)) as m:
        host = m._host
        assert host is not None
        s = m.configure(cfg)
        first = s.recording_path
        assert s.submit("truth_map", true_map)
        half = len(msgs) // 2
        for msg in msgs[:half]:
            assert s.submit(KIND[type(msg)], msg)
        assert s.wait_idle(WAIT)
        s.recording_snapshot(tmp_path / "snap.mcap")  # flushed: the true map is on disk in the first file only
        os.kill(host.pid, signal.SIGKILL)
        _until(lambda: host.health().restarts == 1 and host.health().alive, what="the writer restart")
        for msg in msgs[half:]:
            assert s.submit(KIND[type(msg)], msg)
        assert s.wait_idle(WAIT)
        second = s.recording_path
        assert second != first
    for p in (first, second):
        lg = read_log(p, recover=False)
        assert lg.true_map == true_map, p.name
