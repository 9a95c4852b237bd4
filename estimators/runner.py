"""Run an estimator over a whole :class:`estimators.sequence.Sequence`.

Timing semantics (docs/design.md): an epoch at stamp t is processed after every control with
stamp <= t. ``mean_poses[i]`` is the weighted-mean pose after control i *and* after any epoch
processed before control i + 1 (as Bailey's simulator stores its estimate after the observe
step of each iteration), the estimate of the paper's RMSE (eq. 39).

Wall time excludes one-time compilation: by default :func:`run_sequence` first runs a fresh
copy of the estimator (same class and config, throw-away Generator) on a short prefix of the
sequence, which compiles (or loads from the on-disk numba cache) every kernel the run needs;
that time is reported separately as ``compile_time_s``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from . import particles as pc
from .base import Estimate, Estimator
from .sequence import Sequence

__all__ = ["RunResult", "run_sequence", "warm_up", "truth_positions_at", "position_rmse"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]


@dataclass(frozen=True)
class RunResult:
    """Outcome of one run (see docs/design.md)."""

    mean_poses: Array  # (N, 3) after each control
    epoch_estimates: Array  # (E, 3) weighted-mean pose after each epoch
    final: Estimate
    wall_time_s: float
    compile_time_s: float = 0.0
    n_controls: int = 0
    n_epochs: int = 0


def _loop(
    est: Estimator,
    seq: Sequence,
    n_controls: int,
    n_epochs: int,
    on_epoch: Callable[[int, Estimator], None] | None,
) -> tuple[Array, Array]:
    ctrl_idx = seq.epoch_control_index()
    dts_a = np.asarray(seq.dts(), dtype=np.float64)
    dts = dts_a.tolist()
    controls = seq.controls
    mean_poses = np.zeros((n_controls, 3))
    epoch_est = np.zeros((n_epochs, 3))
    predict, update, mean_pose = est.predict, est.update, est.mean_pose
    # the controls up to the next epoch in one call where the estimator has one (the same numbers as
    # predict and mean_pose per control; estimators.equivariant.EquivariantTimeUpdate.predict_many)
    many = getattr(est, "predict_many", None)
    i = 0
    for e in range(n_epochs):
        stop = min(int(ctrl_idx[e]), n_controls)
        if many is not None and i < stop:
            many(controls[i:stop], dts_a[i:stop], mean_poses[i:stop])
            i = stop
        while i < stop:
            predict(controls[i], dts[i])
            mean_poses[i] = mean_pose()
            i += 1
        z, ids = seq.epoch(e)
        update(z, ids)
        p = mean_pose()
        epoch_est[e] = p
        if i > 0:
            mean_poses[i - 1] = p
        if on_epoch is not None:
            on_epoch(e, est)
    if many is not None and i < n_controls:
        many(controls[i:n_controls], dts_a[i:n_controls], mean_poses[i:n_controls])
        i = n_controls
    while i < n_controls:
        predict(controls[i], dts[i])
        mean_poses[i] = mean_pose()
        i += 1
    return mean_poses, epoch_est


def warm_up(est: Estimator, seq: Sequence, epochs: int = 6) -> float:
    """Run a fresh copy of ``est`` over a short prefix of ``seq`` (compiles the kernels); return seconds."""
    t0 = time.perf_counter()
    fresh = type(est)(est.config, np.random.default_rng(12345))
    ne = min(seq.n_epochs, epochs)
    nc = int(seq.epoch_control_index()[ne - 1]) if ne > 0 else min(seq.n_controls, 10)
    nc = min(max(nc, 1), seq.n_controls)
    _loop(fresh, seq, nc, ne, None)
    fresh.estimate()
    ps = getattr(fresh, "ps", None)
    if isinstance(ps, pc.ParticleSet):  # the resampling kernels, which a short prefix may not reach
        rng = np.random.default_rng(0)
        w = pc.weights(ps)
        pc.systematic_indices(w, rng)
        pc.resample(ps, pc.stratified_indices(w, rng))
        ps.log_weights[:] = np.linspace(0.0, -1.0, ps.m)
        pc.normalise(ps)
        pc.maybe_resample(ps, rng, 1.0, "stratified")  # the fused indices-and-gather kernel
    return time.perf_counter() - t0


def run_sequence(
    estimator: Estimator,
    seq: Sequence,
    on_epoch: Callable[[int, Estimator], None] | None = None,
    warmup: bool = True,
) -> RunResult:
    """Feed every control and epoch of ``seq`` to ``estimator`` in stamp order; time it.

    ``on_epoch(e, estimator)`` is called after each epoch's update (its time is included).
    """
    compile_s = warm_up(estimator, seq) if warmup else 0.0
    t0 = time.perf_counter()
    mean_poses, epoch_est = _loop(estimator, seq, seq.n_controls, seq.n_epochs, on_epoch)
    wall = time.perf_counter() - t0
    final = estimator.estimate()
    log.info("run: %d controls, %d epochs in %.3f s (compile %.3f s)", seq.n_controls, seq.n_epochs, wall, compile_s)
    return RunResult(
        mean_poses=mean_poses,
        epoch_estimates=epoch_est,
        final=final,
        wall_time_s=wall,
        compile_time_s=compile_s,
        n_controls=seq.n_controls,
        n_epochs=seq.n_epochs,
    )


def truth_positions_at(seq: Sequence, stamps_ns: NDArray[np.int64]) -> Array:
    """Ground-truth (x, y) at ``stamps_ns``: exact where a truth stamp matches, else linear interpolation.

    Stamps outside the truth's span get NaN.
    """
    if seq.truth_stamps_ns is None or seq.truth_poses is None or len(seq.truth_stamps_ns) == 0:
        raise ValueError("the sequence has no ground truth")
    ts = np.asarray(seq.truth_stamps_ns, dtype=np.int64)
    tp = np.asarray(seq.truth_poses, dtype=np.float64)
    q = np.asarray(stamps_ns, dtype=np.int64)
    # interpolate on offsets from the first stamp (float64 of ns offsets is exact to ~2^53 ns)
    base = ts[0]
    tf = (ts - base).astype(np.float64)
    qf = (q - base).astype(np.float64)
    out = np.column_stack([np.interp(qf, tf, tp[:, 0]), np.interp(qf, tf, tp[:, 1])])
    outside = (q < ts[0]) | (q > ts[-1])
    out[outside] = np.nan
    return out


def position_rmse(mean_poses: Array, seq: Sequence) -> tuple[float, float]:
    """Paper eq. 39: ``sqrt(mean_k |p_hat_k - p_k|^2)`` over the controls; also the final position error."""
    truth = truth_positions_at(seq, seq.control_stamps_ns)
    err = np.linalg.norm(mean_poses[:, :2] - truth, axis=1)
    ok = np.isfinite(err)
    if not ok.any():
        raise ValueError("no control stamp lies within the ground truth's span")
    rmse = float(np.sqrt(np.mean(err[ok] ** 2)))
    final = float(err[ok][-1])
    return rmse, final
