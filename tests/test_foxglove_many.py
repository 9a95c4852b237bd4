"""foxglove.pose_in_frame_json_many (service/foxglove.py) gives, pose for pose, the bytes of pose_in_frame_json,
for lists and numpy arrays, extreme stamps and values; and its messages are the PoseInFrame dicts as JSON."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from service import foxglove as fx


def _values(seed: int, n: int) -> tuple[list[int], np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    stamps = [0, 1, 999_999_999, 1_000_000_000, 2**63 - 1, 2**64 - 1] + rng.integers(0, 2**62, n).tolist()
    m = len(stamps)
    x = np.concatenate([[0.0, -0.0, 1e-300, -1e300, 5e-324, 123456789.125], rng.normal(0, 1e3, n)])
    y = np.concatenate([[1.0, 2.5, -7.0, 1e16, 0.1, -0.3], rng.standard_cauchy(n)])
    th = np.concatenate([[0.0, np.pi, -np.pi, 1e6, -1e-9, 3.0], rng.uniform(-4, 4, n)])
    assert len(x) == len(y) == len(th) == m
    return stamps, x, y, th


def test_many_is_the_single_call_pose_for_pose() -> None:
    stamps, x, y, th = _values(0, 500)
    ref = [fx.pose_in_frame_json(s, a, b, c) for s, a, b, c in zip(stamps, x.tolist(), y.tolist(), th.tolist())]
    assert fx.pose_in_frame_json_many(stamps, x.tolist(), y.tolist(), th.tolist()) == ref
    assert fx.pose_in_frame_json_many(np.asarray(stamps, dtype=np.uint64), x, y, th) == ref  # arrays
    assert fx.pose_in_frame_json_many(stamps[:7], x[:7], y[:7], th[:7]) == ref[:7]
    assert fx.pose_in_frame_json_many([], [], [], []) == []


def test_many_accepts_ints_and_numpy_scalars_as_the_single_call() -> None:
    stamps, xs, ys, ths = [5, np.int64(7), np.uint64(2**64 - 1)], [1, np.float32(0.1), 2], [0, -3, np.float64(0.5)], [0, 1, 2]
    assert fx.pose_in_frame_json_many(stamps, xs, ys, ths) == [
        fx.pose_in_frame_json(s, a, b, c) for s, a, b, c in zip(stamps, xs, ys, ths)]


def test_many_parses_as_the_pose_in_frame_dict() -> None:
    stamps, x, y, th = _values(1, 50)
    for raw, s, a, b, c in zip(fx.pose_in_frame_json_many(stamps, x, y, th), stamps, x, y, th):
        assert json.loads(raw) == fx.pose_in_frame(s, a, b, c)


def test_many_names_mismatched_lengths() -> None:
    with pytest.raises(ValueError, match="as many"):
        fx.pose_in_frame_json_many([1, 2], [0.0, 1.0], [0.0], [0.0, 1.0])


def _dumps(obj: object) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


@pytest.mark.parametrize("n_landmarks", [0, 1, 7, 60])
def test_scene_update_json_is_the_dicts_json(n_landmarks: int) -> None:
    """The recorder's /slam/landmarks bytes (service/foxglove.py, formatted directly) equal json.dumps of the
    scene_update dict, for covariances that are PD, degenerate or slightly non-PD, and other frames and sizes."""
    rng = np.random.default_rng(n_landmarks)
    ids = rng.choice(10_000, n_landmarks, replace=False)
    means = rng.normal(0, 80, (n_landmarks, 2))
    a = rng.normal(0, 1, (n_landmarks, 2, 2))
    covs = a @ np.swapaxes(a, 1, 2)
    if n_landmarks > 2:
        covs[0] = [[1.0, 1.0], [1.0, 1.0]]  # degenerate
        covs[1] = [[1.0, 1.1], [1.1, 1.0]]  # slightly non-PD: clipped
    for stamp in (0, 218_925_000_123, 2**64 - 1):
        assert fx.scene_update_json(stamp, ids, means, covs) == _dumps(fx.scene_update(stamp, ids, means, covs))
    kw = {"frame_id": 'odom "2"', "n_sigma": 3.0, "sphere_m": 0.25}
    assert fx.scene_update_json(5, ids, means, covs, **kw) == _dumps(fx.scene_update(5, ids, means, covs, **kw))


@pytest.mark.parametrize("n_poses", [0, 1, 975])
def test_poses_in_frame_json_is_the_dicts_json(n_poses: int) -> None:
    rng = np.random.default_rng(n_poses)
    poses = np.column_stack([rng.normal(0, 1e3, n_poses), rng.standard_cauchy(n_poses), rng.uniform(-10, 10, n_poses)])
    for stamp in (0, 1_999_999_999, 2**64 - 1):
        assert fx.poses_in_frame_json(stamp, poses) == _dumps(fx.poses_in_frame(stamp, poses))
    assert fx.poses_in_frame_json(3, poses, frame_id="world") == _dumps(fx.poses_in_frame(3, poses, frame_id="world"))


def test_the_formatted_views_refuse_non_finite_numbers_as_json_does() -> None:
    means, covs = np.array([[1.0, 2.0]]), np.eye(2)[None]
    with pytest.raises(ValueError, match="finite"):
        fx.scene_update_json(1, [1], np.array([[np.nan, 2.0]]), covs)
    with pytest.raises(ValueError, match="finite"):
        fx.scene_update_json(1, [1], means, np.array([[[np.inf, 0.0], [0.0, 1.0]]]))
    with pytest.raises(ValueError, match="finite"):
        fx.poses_in_frame_json(1, np.array([[0.0, 1.0, np.inf]]))
    for bad in (np.nan, np.inf):
        with pytest.raises(ValueError):
            _dumps(fx.poses_in_frame(1, np.array([[bad, 1.0, 0.0]])))


@pytest.mark.parametrize("v", [-0.0, 1e-4, 9.99e-5, 2e-4, 1e-5, 1e16, 9.9e15, 10.00001, math.nan, math.inf, True, 3],
                         ids=repr)
def test_many_is_the_single_call_at_the_edges_of_the_fast_number_texts(v: object) -> None:
    """The numbers' texts come from msgspec where they are repr's (service/json_floats.py), else from repr:
    an edge value in any column (a theta whose half-angle sine is below 1e-4 included) gives the single call's bytes."""
    stamps, xs, ys, ths = [1, 2, 3], [1.5, 2.5, 3.5], [-1.0, 0.5, 2.0], [0.1, -0.2, 0.3]
    cases = [(xs[:1] + [v] + xs[2:], ys, ths), (xs, ys[:1] + [v] + ys[2:], ths)]
    if isinstance(v, (int, float)) and math.isfinite(v):
        cases.append((xs, ys, ths[:1] + [v] + ths[2:]))  # math.sin refuses infinities in both calls
    for cx, cy, ct in cases:
        assert fx.pose_in_frame_json_many(stamps, cx, cy, ct) == [
            fx.pose_in_frame_json(s, a, b, c) for s, a, b, c in zip(stamps, cx, cy, ct)]
