"""The live cross-check (issue 16, docs/crosscheck-live.md): the causal reference beside a live session.

A session streaming a prefix of the paper's world (Bailey's simulator, seeded) gets a causal iSAM2
reference in the cross-check's reference process; every pose it records (``/reference/estimate``) is
the pose of the offline iSAM2 pass (``reference.smoother.causal_reference``) over the recording at
the same keyframe. That holds when the feed's queue overflows (the reference is rebuilt from the
recording) and when the reference process is SIGKILLed (restarted, rebuilt), while the session goes
on estimating and recording every input.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from clients.simulator import SimConfig, simulate
from reference.smoother import causal_reference
from service.manager import SessionManager
from service.mcaplog import messages_from_sequence, read_sequence
from service.messages import Control, GroundTruth, Observations, RunConfig, TrueMap
from service.messages_crosscheck import ReferencePose
from service.options import SessionOptions
from service_helpers import COLD_START_S, wait_for

KIND = {Control: "control", Observations: "observations", GroundTruth: "truth", TrueMap: "truth_map"}
PREFIX = 1600  # messages of the paper's world: about 40 s of stream, 80 observation epochs


@pytest.fixture(scope="module")
def world() -> tuple[RunConfig, list[Any]]:
    cfg, seq = simulate(SimConfig(seed=7))
    msgs = list(messages_from_sequence(cfg, seq))
    return cfg.model_copy(update={"particles": 10, "seed": 3}), msgs[1:PREFIX]


def stream(m: SessionManager, cfg: RunConfig, msgs: list[Any]) -> Any:
    s = m.configure(cfg)
    for msg in msgs:
        assert s.submit(KIND[type(msg)], msg)
    assert s.wait_idle(COLD_START_S)
    return s


def caught_up(m: SessionManager, s: Any) -> bool:
    tap = s.crosscheck
    st = m.crosscheck.state(s.robot_id)
    return (not tap.queue and tap.inflight == 0 and not st.behind and st.reference is not None
            and st.reference.epochs == s.status().observations_processed)


def recorded(path: Path, topic: str) -> list[tuple[int, bytes]]:
    with open(path, "rb") as f:
        return [(m.log_time, m.data) for _s, _c, m in make_reader(f).iter_messages(topics=[topic])]


def assert_reference_is_offline(rec: Path, min_poses: int) -> None:
    """Every recorded reference pose equals the offline causal pass over the recording at its keyframe."""
    seq = read_sequence(rec)
    off = causal_reference(seq)
    kf = {int(t): i for i, t in enumerate(off.keyframe_stamps_ns)}
    poses = [ReferencePose.model_validate_json(d) for _t, d in recorded(rec, "/reference/estimate")]
    assert len(poses) >= min_poses
    assert [p.stamp_ns for p in poses] == sorted({p.stamp_ns for p in poses})  # each keyframe once, in order
    for p in poses:
        k = kf[p.stamp_ns]
        np.testing.assert_allclose([p.x, p.y, p.theta], off.poses[k], rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.reshape(p.covariance, (3, 3)), off.pose_covs[k], rtol=1e-6, atol=1e-12)
    # keyframe 0 and one pose per observation epoch (its keyframe), none for a keyframe the stream had not closed
    assert {p.stamp_ns for p in poses} == {int(t) for t in seq.epoch_stamps_ns} | {int(off.keyframe_stamps_ns[0])}
    foxglove = recorded(rec, "/reference/pose")
    assert [t for t, _d in foxglove] == [p.stamp_ns for p in poses]


def test_reference_poses_equal_the_offline_isam2_pass(tmp_path: Path, world: tuple[RunConfig, list[Any]]) -> None:
    cfg, msgs = world
    opts = SessionOptions(crosscheck_every_s=3600.0)  # no periodic check within the prefix
    with SessionManager(None, tmp_path, opts) as m:
        s = stream(m, cfg, msgs)
        wait_for(lambda: caught_up(m, s), COLD_START_S, "the reference to catch up")
        st = m.crosscheck.state(cfg.robot_id)
        assert st.counters.behind == 0 and st.counters.reference_restarts == 0
        assert st.counters.inputs == st.counters.inputs_sent == len(msgs)
        rec = s.recording_path
    assert_reference_is_offline(rec, min_poses=40)


def test_overflow_marks_behind_and_rebuilds_from_the_recording(tmp_path: Path, world: tuple[RunConfig, list[Any]]) -> None:
    cfg, msgs = world
    with SessionManager(None, tmp_path, SessionOptions(crosscheck_every_s=3600.0)) as m:
        m.crosscheck.max_queue = 20  # the first batch of the stream overflows it
        s = stream(m, cfg, msgs)
        wait_for(lambda: caught_up(m, s), COLD_START_S, "the reference to be rebuilt and catch up")
        st = m.crosscheck.state(cfg.robot_id)
        assert st.counters.behind >= 1 and st.counters.reference_restarts >= 1
        assert s.status().controls_processed + s.status().observations_processed > 0
        kinds = [e.kind for e in m.events.recent(cfg.robot_id)]
        assert "crosscheck_behind" in kinds
        rec = s.recording_path
    assert_reference_is_offline(rec, min_poses=40)


def test_sigkill_of_the_reference_process(tmp_path: Path, world: tuple[RunConfig, list[Any]]) -> None:
    cfg, msgs = world[0], world[1][:1000]
    half = len(msgs) // 2
    with SessionManager(None, tmp_path, SessionOptions(crosscheck_every_s=3600.0)) as m:
        s = stream(m, cfg, msgs[:half])
        wait_for(lambda: caught_up(m, s), COLD_START_S, "the reference to catch up")
        pid = m.crosscheck.pids()["reference"]
        os.kill(pid, signal.SIGKILL)
        for msg in msgs[half:]:  # the session goes on meanwhile
            assert s.submit(KIND[type(msg)], msg)
        assert s.wait_idle(COLD_START_S)
        assert s.status().received == len(msgs)
        wait_for(lambda: m.crosscheck.pids()["reference"] not in (None, pid) and caught_up(m, s),
                 COLD_START_S, "a new reference process, rebuilt")
        assert m.crosscheck.state(cfg.robot_id).counters.reference_restarts >= 1
        rec = s.recording_path
    seq = read_sequence(rec)
    assert seq.n_controls + seq.n_epochs == sum(isinstance(x, (Control, Observations)) for x in msgs)
    assert_reference_is_offline(rec, min_poses=40)
