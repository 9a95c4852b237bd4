"""Helpers for the live-side tests (sessions, ingest, recorder): a short seeded scenario as a
message stream, and the offline run of the same stream for comparison."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from _scenario import make_sequence
from estimators.base import Estimate, make_estimator
from estimators.runner import run_sequence
from estimators.sequence import Sequence
from service.mcaplog import messages_from_sequence
from service.messages import Bicycle, Control, GroundTruth, Observations, RunConfig, SensorModel, TrueMap
from service.session import filter_config_for

KIND = {Control: "control", Observations: "observations", GroundTruth: "truth", TrueMap: "truth_map"}
CHANNEL = {Control: "control", Observations: "observations", GroundTruth: "truth", TrueMap: "truth/map"}


def scenario(robot_id: str = "r1", *, seed: int = 0, n_controls: int = 240, particles: int = 10,
             estimator: str = "sofastslam", noise_scale: float = 1.0) -> tuple[RunConfig, Sequence]:
    """A short bicycle loop (``tests/_scenario.make_sequence``) and its RunConfig."""
    seq = make_sequence(seed=seed, n_controls=n_controls, observe_every=8, noise_scale=noise_scale)
    cfg = RunConfig(
        robot_id=robot_id,
        motion_model=Bicycle(wheelbase_m=4.0),
        control_noise=[float(v) for v in seq.control_noise],
        sensor=SensorModel(
            sigma_range_m=seq.sigma_range_m, sigma_bearing_rad=seq.sigma_bearing_rad,
            max_range_m=seq.max_range_m, fov_rad=seq.fov_rad,
        ),
        observations_have_ids=True,
        start_stamp_ns=seq.start_stamp_ns,
        initial_pose=(0.0, 0.0, 0.0),
        estimator=estimator,  # type: ignore[arg-type]
        particles=particles,
        seed=seed + 100,
    )
    return cfg, seq


def stream(cfg: RunConfig, seq: Sequence, *, include_truth: bool = True) -> list[Any]:
    return list(messages_from_sequence(cfg, seq, include_truth=include_truth))


def offline(cfg: RunConfig, seq: Sequence) -> Estimate:
    """The offline run of a stream with the session's estimator configuration and seed."""
    est = make_estimator(cfg.estimator, filter_config_for(cfg), np.random.default_rng(cfg.seed))
    return run_sequence(est, seq, warmup=False).final


def assert_same_estimate(a: Estimate, b: Estimate) -> None:
    np.testing.assert_array_equal(a.pose, b.pose)
    np.testing.assert_array_equal(a.landmark_ids, b.landmark_ids)
    np.testing.assert_array_equal(a.landmarks, b.landmarks)
    np.testing.assert_array_equal(a.path, b.path)


def position_error(est: Estimate, seq: Sequence) -> float:
    assert seq.truth_poses is not None
    d = est.pose[:2] - seq.truth_poses[-1, :2]
    return math.hypot(float(d[0]), float(d[1]))
