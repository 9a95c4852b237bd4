"""foxglove.pose_in_frame_json_many (service/foxglove.py) gives, pose for pose, the bytes of pose_in_frame_json,
for lists and numpy arrays, extreme stamps and values; and its messages are the PoseInFrame dicts as JSON."""

from __future__ import annotations

import json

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
