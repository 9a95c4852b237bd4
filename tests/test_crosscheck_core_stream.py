"""reference.isam_stream.IsamStream: the causal iSAM2 reference fed one input at a time equals the offline
pass (reference.smoother.causal_reference) over every epoch-ended prefix (docs/crosscheck.md)."""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest

from _crosscheck_core import feed
from _scenario import make_sequence
from clients.simulator import SimConfig, simulate
from reference.errors import ReferenceInputError
from reference.isam_stream import IsamStream, StreamModel
from reference.smoother import CausalResult, causal_reference
from service.crosscheck import prefix_sequence, stream_model

def _assert_same(a: CausalResult, b: CausalResult) -> None:
    """Bit for bit: both passes feed one reference.causal.KeyframeIsam the same factors."""
    for name in ("keyframe_stamps_ns", "keyframe_control_index", "epoch_keyframe", "landmark_ids",
                 "poses", "pose_covs", "landmarks", "landmark_covs", "final_pose_cov"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        np.testing.assert_array_equal(x, y, err_msg=name, strict=True)


@pytest.fixture(scope="module")
def paper_prefix():
    _cfg, seq = simulate(SimConfig(seed=1, loops=1))
    return prefix_sequence(seq, int(seq.epoch_stamps_ns[150]))  # 30 s of the paper's world


def test_stream_equals_the_offline_pass_on_the_papers_world_prefix(paper_prefix) -> None:
    seq = paper_prefix
    stream = IsamStream(StreamModel.from_sequence(seq))
    snaps = feed(stream, seq, {40, seq.n_epochs - 1})
    _assert_same(snaps[seq.n_epochs - 1], causal_reference(seq))  # the prefix ends with an epoch
    mid = prefix_sequence(seq, int(seq.epoch_stamps_ns[40]))
    _assert_same(snaps[40], causal_reference(mid))  # and at an earlier epoch, from the same stream


@pytest.mark.parametrize("observe_every", [9, 120])  # 120 > max_gap: the gaps are split as offline
def test_finished_stream_equals_the_offline_pass_on_a_scenario(observe_every: int) -> None:
    seq = make_sequence(0, n_controls=700, observe_every=observe_every)
    stream = IsamStream(StreamModel.from_sequence(seq))
    feed(stream, seq)
    assert stream.n_controls == seq.n_controls and stream.n_epochs == seq.n_epochs
    off = causal_reference(seq)
    got = stream.finish()
    if observe_every > 50:
        assert np.diff(got.keyframe_control_index).max() <= 50 and got.poses.shape[0] > seq.n_epochs + 2
    _assert_same(got, off)
    with pytest.raises(ReferenceInputError, match="finished"):
        stream.add_control(int(seq.control_stamps_ns[-1]) + 1, seq.controls[0])


def test_pose_is_the_latest_keyframe_with_its_marginal() -> None:
    seq = make_sequence(2, n_controls=200)
    stream = IsamStream(StreamModel.from_sequence(seq))
    assert stream.pose() is None
    feed(stream, prefix_sequence(seq, int(seq.epoch_stamps_ns[5])))
    st = stream.pose()
    assert st is not None and st.stamp_ns == int(seq.epoch_stamps_ns[5]) and st.epochs == 6
    snap = stream.snapshot()
    np.testing.assert_array_equal(st.pose, snap.poses[-1])
    assert st.covariance is not None and np.all(np.linalg.eigvalsh(st.covariance) > 0)
    assert st.keyframes == snap.poses.shape[0] and st.landmarks == snap.landmark_ids.shape[0] > 0
    assert st.control_index == int(seq.epoch_control_index()[5]) == st.controls


def test_epochs_before_any_control_attach_to_keyframe_zero() -> None:
    seq = make_sequence(0, n_controls=100)
    s = IsamStream(StreamModel.from_sequence(seq))
    z, ids = seq.epoch(0)
    s.add_epoch(seq.start_stamp_ns, z, ids)
    st = s.pose()
    assert st is not None and st.keyframes == 1 and st.stamp_ns == seq.start_stamp_ns and st.landmarks == len(ids)


def test_bad_inputs_are_refused_with_what_was_expected() -> None:
    seq = make_sequence(0, n_controls=50)
    s = IsamStream(StreamModel.from_sequence(seq))
    s.add_control(10, [3.0, 0.0])
    with pytest.raises(ReferenceInputError, match="stream order"):
        s.add_control(5, [3.0, 0.0])
    with pytest.raises(ReferenceInputError, match="2 finite numbers"):
        s.add_control(20, [3.0])
    with pytest.raises(ReferenceInputError, match="finite"):
        s.add_epoch(20, [[np.nan, 0.1]], [1])
    with pytest.raises(ReferenceInputError, match="one id per observation"):
        s.add_epoch(20, [[5.0, 0.1]], [1, 2])
    s.add_epoch(20, [[5.0, 0.1]], [-1])  # an observation without an id is not used
    with pytest.raises(ReferenceInputError, match="comes before it"):
        s.add_control(20, [3.0, 0.0])  # a control at an epoch's stamp precedes it in stream order
    assert s.pose() is not None and s.pose().landmarks == 0
    with pytest.raises(ReferenceInputError, match="positive"):
        IsamStream(StreamModel.from_sequence(seq, max_gap=0))


def test_the_model_is_plain_data_and_matches_the_session_config() -> None:
    cfg, seq = simulate(SimConfig(seed=0, loops=1))
    m = stream_model(cfg)
    assert m == StreamModel.from_sequence(seq)
    assert pickle.loads(pickle.dumps(m)) == m
    dataset = stream_model(cfg.model_copy(update={"source": "dataset:mrclam"}))
    assert dataset.huber_k == pytest.approx(1.345)  # score's default on real logs


def test_two_epochs_without_a_control_between_share_a_keyframe() -> None:
    """Offline they enter one update; the stream updates the keyframe again: the same graph, iterates within 1e-6."""
    seq = make_sequence(2, n_controls=300)
    off = seq.obs_offsets
    stamps, offsets, z, ids = [], [0], [], []
    for e in range(seq.n_epochs):  # every 5th epoch split into two epochs at the same stamp
        a, b = int(off[e]), int(off[e + 1])
        parts = [(a, (a + b) // 2), ((a + b) // 2, b)] if e % 5 == 0 and b - a > 1 else [(a, b)]
        for a2, b2 in parts:
            stamps.append(seq.epoch_stamps_ns[e])
            z.append(seq.obs_z[a2:b2])
            ids.append(seq.obs_ids[a2:b2])
            offsets.append(offsets[-1] + b2 - a2)
    split = dataclasses.replace(seq, epoch_stamps_ns=np.array(stamps, dtype=np.int64),
                                obs_offsets=np.array(offsets, dtype=np.int64), obs_z=np.vstack(z),
                                obs_ids=np.concatenate(ids))
    assert split.n_epochs > seq.n_epochs
    off_split = causal_reference(split)
    whole = causal_reference(seq)
    for name in ("keyframe_control_index", "poses", "pose_covs", "landmarks"):  # offline: one update, any split
        np.testing.assert_array_equal(getattr(off_split, name), getattr(whole, name), err_msg=name, strict=True)
    stream = IsamStream(StreamModel.from_sequence(split))
    feed(stream, split)
    got = stream.finish()
    for name in ("keyframe_stamps_ns", "keyframe_control_index", "epoch_keyframe", "landmark_ids"):
        np.testing.assert_array_equal(getattr(got, name), getattr(off_split, name), err_msg=name)
    assert 0 < np.abs(got.poses - off_split.poses).max() < 1e-6
    assert np.abs(got.landmarks - off_split.landmarks).max() < 1e-6
