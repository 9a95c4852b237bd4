"""What one task computes: a reference row (smoother, causal iSAM2) or one estimator's row.

Runs inside a backend's worker (docs/experiments.md); never raises for a failing
estimator or solver: the row records the failure (``status = failed`` and its error).
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

from clients.experiments.plan import ReferenceTask, Row, RunTask, Scenario, Task, is_diverged

__all__ = ["execute", "simulate_log", "lost_row", "finite_or_nan", "NAN_METRICS"]

log = logging.getLogger(__name__)

#: Metrics set to NaN in the row of a failed run.
NAN_METRICS: tuple[str, ...] = ("position_rmse_m", "final_position_error_m", "heading_rmse_rad", "nees_pose_mean", "wall_time_s")


def finite_or_nan(x: Any) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return float("nan")
    return v if math.isfinite(v) else float("nan")


def simulate_log(scenario: Scenario, seed: int, world: Any = None) -> Any:
    """The simulated sequence of ``(scenario, seed)`` (what ``sofastslam simulate`` writes), or the exception
    that stopped the simulator (returned, not raised: every task of that log then fails with its text, as
    it does when the task simulates the log itself). ``world``: the loaded map, as in :meth:`Scenario.sim_config`."""
    from clients.simulator import simulate

    try:
        return simulate(scenario.sim_config(seed, world))[1]
    except Exception as exc:  # carried to the tasks of this log, which record it
        return exc


def _sequence(scenario: Scenario, seed: int, given: Any) -> Any:
    """``given`` if given (a sequence made earlier, or the exception that stopped its simulation), else a new one."""
    seq = simulate_log(scenario, seed) if given is None else given
    if isinstance(seq, BaseException):
        raise seq
    return seq


def _reference_values(task: ReferenceTask, sequence: Any = None) -> Row:
    """Smoother and causal RMSE over the log of ``task`` (NaN with an error text if a solve fails)."""
    from service.scoring import reference_position_rmse

    seq = _sequence(task.scenario, task.seed, sequence)
    out: Row = {"smoother_position_rmse_m": float("nan"), "causal_position_rmse_m": float("nan"), "error": ""}
    t0 = time.perf_counter()
    smoother, causal = reference_position_rmse(seq)
    out["smoother_position_rmse_m"] = finite_or_nan(smoother)
    out["causal_position_rmse_m"] = finite_or_nan(causal)
    out["reference_time_s"] = time.perf_counter() - t0
    return out


def _run_values(task: RunTask, sequence: Any = None) -> Row:
    """What ``sofastslam run LOG --estimator E --particles M --seed S`` reports for the log of ``task``.

    The simulated sequence equals the one ``sofastslam simulate`` writes and ``run`` reads back
    (the MCAP round trip is exact), and :func:`clients.cmd_run.run_and_score` is the function
    ``run`` calls, so the numbers are the same (wall time aside).
    """
    from clients.cmd_run import run_and_score

    seq = _sequence(task.setting.scenario, task.seed, sequence)
    return dict(run_and_score(seq, task.estimator, task.setting.particles, task.seed))


def _base_row(task: RunTask) -> Row:
    sc = task.setting.scenario
    return {
        "experiment": task.experiment,
        "setting": task.setting.name,
        "estimator": task.estimator,
        "particles": task.setting.particles,
        "sigma_r_m": sc.sigma_r_m,
        "sigma_b_deg": sc.sigma_b_deg,
        "seed": task.seed,
        "loops": sc.loops,
    }


def _failed_row(task: Task, error: str) -> Row:
    if isinstance(task, ReferenceTask):
        return {"smoother_position_rmse_m": float("nan"), "causal_position_rmse_m": float("nan"), "error": error}
    row = _base_row(task)
    row.update(status="failed", diverged=True, error=error)
    for k in NAN_METRICS:
        row[k] = float("nan")
    return row


def execute(task: Task, sequence: Any = None) -> Row:
    """Run one task; never raises for a failing estimator or solver (the row records the failure).

    ``sequence``: the task's simulated sequence made earlier (:func:`simulate_log`; the Ray backend sends it
    as an object), or None to simulate it here. The row is the same either way (wall time aside).
    A task with its own ``execute(sequence)`` (the ``pareto`` experiment's, clients/experiments/pareto.py) runs that."""
    own = getattr(task, "execute", None)
    if callable(own):
        return own(sequence)
    if isinstance(task, ReferenceTask):
        try:
            return _reference_values(task, sequence)
        except Exception as exc:  # a failed reference solve is recorded, not fatal
            log.warning("reference for seed %d failed: %s", task.seed, exc)
            return _failed_row(task, f"reference: {type(exc).__name__}: {exc}")
    row = _base_row(task)
    try:
        values = _run_values(task, sequence)
    except Exception as exc:  # recorded as failed, never dropped
        log.warning("%s M=%d seed %d failed: %s", task.estimator, task.setting.particles, task.seed, exc)
        return _failed_row(task, f"{type(exc).__name__}: {exc}")
    row.update(values)
    rmse = finite_or_nan(row.get("position_rmse_m"))
    div = is_diverged(rmse)
    row["diverged"] = div
    row["status"] = "diverged" if div else "ok"
    n = int(row.get("n_controls") or 0)
    row["time_per_step_ms"] = 1e3 * float(row["wall_time_s"]) / n if n else float("nan")
    row.setdefault("error", "")
    return row


def lost_row(task: Task, exc: BaseException) -> Row:
    """The row of a task whose worker died (killed, out of memory): failed, with the reason."""
    return _failed_row(task, f"worker: {type(exc).__name__}: {exc}")
