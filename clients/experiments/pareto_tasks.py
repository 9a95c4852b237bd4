"""What one ``pareto`` task computes: an estimator's RMSE and CPU seconds, or a reference point's.

Runs in a backend's worker (docs/experiments.md) through :meth:`.pareto.ParetoRunTask.execute`; never
raises: a failing run is a ``failed`` row with its error. docs/pareto.md says what is timed.

- An estimator (or a variant ``name:key=value,...``): built as ``sofastslam run`` builds it
  (``FilterConfig.from_sequence``, :func:`service.scoring.estimator_rng`), its kernels compiled first on a
  fresh copy (:func:`estimators.runner.warm_up`), then ``time.process_time`` around
  :func:`estimators.runner.run_sequence` over the whole log: the CPU of the filter alone, all threads of
  the process. Position RMSE is eq. 39 on the weighted-mean pose after every control, paired with the
  truth as ``service.scoring.run_and_score`` pairs it (the same numbers: tests/test_pareto.py).
- ``causal-isam2``: :func:`reference.smoother.causal_reference` (the CPU of the incremental pass), RMSE at
  its keyframes, as ``service.scoring.reference_position_rmse`` computes it.
- ``gtsam-smoother``: the multi-start batch smoother from dead reckoning and from the iSAM2 pass, as
  ``score`` runs it; its CPU includes that iSAM2 pass (one of its starts).
"""

from __future__ import annotations

import logging
import math
import time
from typing import TYPE_CHECKING, Any

from clients.experiments.plan import Row, is_diverged

if TYPE_CHECKING:
    from clients.experiments.pareto import ParetoRunTask

__all__ = ["execute", "run_estimator", "run_reference"]

log = logging.getLogger(__name__)

_METRICS = ("position_rmse_m", "final_position_error_m", "heading_rmse_rad", "cpu_time_s", "wall_time_s")


def _truth_pairs(seq: Any, poses: Any, stamps: Any) -> tuple[Any, Any]:
    from service.score_types import truth_at
    from service.scoring_figures import paired

    truth = truth_at(seq, stamps)
    ok = paired(poses, truth)
    if not ok.any():
        raise ValueError("the sequence has no truth pose within 10 ms of any control stamp; expected ground truth")
    return poses[ok], truth[ok]


def _errors(p: Any, t: Any) -> dict[str, float]:
    import numpy as np

    from reference import metrics as M

    return {
        "position_rmse_m": float(M.position_rmse(p, t)),
        "final_position_error_m": float(np.hypot(*(p[-1, :2] - t[-1, :2]))),
        "heading_rmse_rad": float(M.heading_rmse(p, t)) if np.isfinite(t[:, 2]).any() else math.nan,
    }


def run_estimator(seq: Any, spec: str, particles: int, seed: int) -> dict[str, Any]:
    """RMSE, final error, heading RMSE, CPU and wall seconds of the estimator (or variant) ``spec`` over ``seq``.

    An estimator with ``smoothing_info()`` (``sofastslam-smooth``) also reports ``smoothings`` (how many ran)
    and ``smoothing_cpu_s`` (their CPU seconds, part of ``cpu_time_s``): extra columns of runs.csv."""
    from clients.experiments.pareto import parse_variant
    from estimators.base import FilterConfig, make_estimator
    from estimators.runner import run_sequence, warm_up
    from service.scoring import estimator_rng

    name, options = parse_variant(spec)
    cfg = FilterConfig.from_sequence(seq, particles=particles, **({"options": options} if options else {}))
    est = make_estimator(name, cfg, estimator_rng(seed))
    compile_s = warm_up(est, seq)
    c0, t0 = time.process_time(), time.perf_counter()
    run = run_sequence(est, seq, warmup=False)
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    out: dict[str, Any] = _errors(*_truth_pairs(seq, run.mean_poses, seq.control_stamps_ns))
    out.update(cpu_time_s=cpu, wall_time_s=wall, compile_time_s=compile_s,
               n_controls=seq.n_controls, n_epochs=seq.n_epochs)  # fmt: skip
    info = getattr(est, "smoothing_info", None)
    if callable(info):  # sofastslam-smooth (docs/pareto.md): its smoothings, and their share of cpu_time_s
        si = info()
        out.update(smoothings=int(si["smoothings"]), smoothing_cpu_s=float(si["cpu_s"]))
    return out


def _warm_references(seq: Any, which: str, epochs: int = 40) -> None:
    """The same computation over the first ``epochs`` epochs, untimed: a first call pays GTSAM's one-time
    set-up (about 0.6 CPU-s measured here), which the filters' warm-up excludes for them too."""
    from reference.smoother import causal_reference, smooth_multistart
    from service.crosscheck_inputs import prefix_sequence
    from service.scoring import reference_starts

    ne = min(epochs, seq.n_epochs)
    head = prefix_sequence(seq, 0, n_controls=int(seq.epoch_control_index()[ne - 1]) + 1, n_epochs=ne)
    ca = causal_reference(head, pose_covs=False)
    if which == "gtsam-smoother":
        smooth_multistart(head, reference_starts(head, ca))


def run_reference(seq: Any, which: str) -> dict[str, Any]:
    """RMSE and CPU seconds of ``causal-isam2`` or ``gtsam-smoother`` over ``seq`` (as ``score`` computes them)."""
    from service.scoring import reference_starts
    from reference.smoother import causal_reference, smooth_multistart

    if seq.truth_poses is None:
        raise ValueError("the sequence has no ground truth; expected truth_stamps_ns/truth_poses")
    _warm_references(seq, which)
    c0, t0 = time.process_time(), time.perf_counter()
    ca = causal_reference(seq, pose_covs=False)
    if which == "causal-isam2":
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
        out: dict[str, Any] = _errors(*_truth_pairs(seq, ca.poses, ca.keyframe_stamps_ns))
    elif which == "gtsam-smoother":
        sm = smooth_multistart(seq, reference_starts(seq, ca)).result
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
        out = _errors(*_truth_pairs(seq, sm.control_poses[1:], seq.control_stamps_ns))
    else:
        raise ValueError(f"unknown reference point {which!r}; expected 'causal-isam2' or 'gtsam-smoother'")
    out.update(cpu_time_s=cpu, wall_time_s=wall, n_controls=seq.n_controls, n_epochs=seq.n_epochs)
    return out


def _base_row(task: ParetoRunTask) -> Row:
    """The run row's identifying columns: those of every experiment (:func:`clients.experiments.tasks._base_row`) and the map."""
    from clients.experiments.tasks import _base_row as common_row

    return {**common_row(task), "map": task.setting.scenario.map_path or ""}


def execute(task: ParetoRunTask, sequence: Any = None) -> Row:
    """The row of ``task`` (``sequence``: its simulated log made earlier, or None to simulate it here)."""
    from clients.experiments.pareto import REFERENCE_POINTS
    from clients.experiments.tasks import simulate_log

    row = _base_row(task)
    try:
        seq = simulate_log(task.setting.scenario, task.seed) if sequence is None else sequence
        if isinstance(seq, BaseException):
            raise seq
        if task.estimator in REFERENCE_POINTS:
            values = run_reference(seq, task.estimator)
        else:
            values = run_estimator(seq, task.estimator, task.setting.particles, task.seed)
    except Exception as exc:  # recorded as failed, never dropped
        log.warning("%s %s seed %d failed: %s", task.estimator, task.setting.name, task.seed, exc)
        row.update(status="failed", diverged=True, error=f"{type(exc).__name__}: {exc}")
        for k in _METRICS:
            row[k] = math.nan
        return row
    row.update(values)
    div = is_diverged(row["position_rmse_m"])
    row.update(diverged=div, status="diverged" if div else "ok", error="")
    n = int(row.get("n_controls") or 0)
    row["time_per_step_ms"] = 1e3 * float(row["cpu_time_s"]) / n if n else math.nan
    return row
