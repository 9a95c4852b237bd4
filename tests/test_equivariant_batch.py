"""``predict_many`` (docs/equivariant.md, "Controls in one call"): the controls of an interval in one
compiled call give exactly the numbers of ``predict`` and ``mean_pose`` per control, as the live
service calls them; on every motion model, both estimators, both time updates and backends, with
controls of zero and negative duration, and the fallback cases."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest

from estimators.base import FilterConfig, make_estimator
from estimators.runner import _loop, run_sequence
from estimators.sequence import Sequence


def _model_sequence(seq: Sequence, model: str) -> Sequence:
    """The same observations with the controls re-expressed for ``model`` (as tests/test_equivariant.py)."""
    if model == "bicycle":
        return seq
    v, g = seq.controls[:, 0], seq.controls[:, 1]
    dt = 0.025
    w = v * np.sin(g) / 4.0
    if model == "unicycle":
        controls, noise = np.column_stack([v, w]), np.array([0.3, 0.02])
    else:
        controls = np.column_stack([v * dt * np.cos(g), v * dt * np.sin(g), w * dt])
        noise = np.array([0.01, 0.005, 0.002])
    return dataclasses.replace(seq, motion_model=model, motion_params={}, controls=controls, control_noise=noise)


def _loop_many(est, controls, dts, out) -> None:
    for k in range(len(dts)):
        est.predict(controls[k], float(dts[k]))
        out[k] = est.mean_pose()


CASES = [
    ("sofastslam", "equivariant", "numba", "bicycle"),
    ("sofastslam", "equivariant", "numba", "unicycle"),
    ("sofastslam", "equivariant", "numba", "odometry"),
    ("sofastslam", "per-particle", "numba", "bicycle"),
    ("sofastslam", "equivariant", "numpy", "bicycle"),
    ("fastslam2", "equivariant", "numba", "bicycle"),
    ("fastslam2", "equivariant", "numba", "odometry"),
    ("fastslam2", "per-particle", "numba", "bicycle"),
    ("fastslam2", "predict_noise", "numba", "bicycle"),
]


@pytest.mark.parametrize("name,tu,backend,model", CASES)
def test_predict_many_equals_predict_and_mean_pose_per_control(one_loop, name, tu, backend, model) -> None:
    seq = _model_sequence(one_loop[1], model)
    opts = {"backend": backend, "time_update": "equivariant" if tu == "predict_noise" else tu}
    if tu == "predict_noise":
        opts["predict_noise"] = True
    cfg = FilterConfig.from_sequence(seq, particles=23, options=opts)
    est = make_estimator(name, cfg, np.random.default_rng(4))
    n0 = int(seq.epoch_control_index()[40])
    _loop(est, seq, n0, 41, None)  # a history with resampling, then open intervals from an epoch
    rng = np.random.default_rng(7)
    ctl = seq.controls[n0 : n0 + 30].copy()
    dts = np.full(30, 0.025)
    dts[[0, 1, 5, 17]] = [0.0, -0.01, 0.0, 0.0]  # an interval whose first controls move nothing
    for trial in range(3):
        a, b = est, copy.deepcopy(est)
        out_a, out_b = np.full((30, 3), np.nan), np.full((30, 3), np.nan)
        a.predict_many(ctl, dts, out_a)
        _loop_many(b, ctl, dts, out_b)
        np.testing.assert_array_equal(out_a, out_b)
        for k in ("poses", "log_weights", "lm_mean"):
            np.testing.assert_array_equal(getattr(a.ps, k), getattr(b.ps, k), err_msg=k)
        for k, v in a.ps.extra.items():
            np.testing.assert_array_equal(v, b.ps.extra[k], err_msg=k)
        z, ids = seq.epoch(41 + trial)
        a.update(z, ids)
        b.update(z, ids)
        ctl = ctl + 0.01 * rng.standard_normal(ctl.shape)


@pytest.mark.parametrize("name", ["sofastslam", "fastslam2"])
def test_runner_with_predict_many_equals_the_per_control_loop(one_loop, name) -> None:
    seq = one_loop[1]
    for tu in ("equivariant", "per-particle"):
        cfg = FilterConfig.from_sequence(seq, particles=31, options={"time_update": tu})
        a = run_sequence(make_estimator(name, cfg, np.random.default_rng(0)), seq)
        est = make_estimator(name, cfg, np.random.default_rng(0))
        est.predict_many = None  # the runner falls back to predict and mean_pose per control
        b = run_sequence(est, seq)
        np.testing.assert_array_equal(a.mean_poses, b.mean_poses)
        np.testing.assert_array_equal(a.epoch_estimates, b.epoch_estimates)
        np.testing.assert_array_equal(a.final.pose, b.final.pose)
