"""Run a sweep: its tasks through a backend, the finished ones reported at once, the rows joined.

docs/experiments.md. Rows pass through their JSON form (the form the partial-results
file keeps), so a sweep resumed from that file ends with the same rows as one never stopped.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Callable, Mapping
from typing import Any, TextIO

from clients.experiments.backends import LOST, Backend, make_backend
from clients.experiments.partial import decode_row, encode_row
from clients.experiments.plan import Experiment, ReferenceTask, Row, Scenario, Task, build_tasks
from clients.experiments.progress import Progress

__all__ = ["run_experiment", "join_rows"]

log = logging.getLogger(__name__)


def join_rows(exp: Experiment, runs: list[Row], refs: Mapping[tuple[Scenario, int], Row]) -> list[Row]:
    """Each run row with the references of its (scenario, seed), sorted by setting, estimator, seed."""
    by_name = {s.name: s for s in exp.settings}
    order_s = {s.name: i for i, s in enumerate(exp.settings)}
    order_e = {e: i for i, e in enumerate(exp.estimators)}
    out = []
    for r in runs:
        ref = refs.get((by_name[r["setting"]].scenario, int(r["seed"])), {})
        r = dict(r)
        r["smoother_position_rmse_m"] = ref.get("smoother_position_rmse_m", float("nan"))
        r["causal_position_rmse_m"] = ref.get("causal_position_rmse_m", float("nan"))
        if ref.get("error"):
            r["error"] = "; ".join(x for x in (r.get("error", ""), ref["error"]) if x)
        out.append(r)
    out.sort(key=lambda r: (order_s[r["setting"]], order_e.get(r["estimator"], 99), int(r["seed"])))
    return out


def run_experiment(
    exp: Experiment,
    jobs: int | None = None,
    progress_stream: TextIO | None = None,
    on_result: Callable[[Task, Row, bool], None] | None = None,
    done: Mapping[tuple[Any, ...], Row] | None = None,
    backend: Backend | None = None,
) -> list[Row]:
    """Every task of ``exp`` not in ``done`` on ``backend`` (default: :func:`backends.make_backend` of ``jobs``).

    Returns one row per (setting, estimator, seed), sorted, with the references joined.
    ``done`` maps task keys (``task.key``) to rows finished earlier (a resumed sweep); they are not run
    again. ``on_result(task, row, lost)`` sees each task's row as it finishes (``lost``: its worker
    died), e.g. to write it down. A ``KeyboardInterrupt`` stops the backend at once and propagates.
    """
    if backend is None:
        jobs = int(jobs or os.cpu_count() or 1)
        backend = make_backend(jobs)
    tasks = build_tasks(exp)
    done = dict(done or {})
    todo = [t for t in tasks if t.key not in done]
    bar = Progress(sum(t.weight for t in todo), len(todo), label=exp.name, stream=progress_stream)
    runs: list[Row] = []
    refs: dict[tuple[Scenario, int], Row] = {}
    log.info("%s: %d tasks (%d settings x %d estimators x %d seeds), %d finished before, on %s",
             exp.name, len(tasks), len(exp.settings), len(exp.estimators), len(exp.seeds), len(done),
             backend.name)  # fmt: skip

    def keep(task: Task, row: Row) -> None:
        if isinstance(task, ReferenceTask):
            refs[(task.scenario, task.seed)] = row
        else:
            runs.append(row)

    for t in tasks:
        if t.key in done:
            keep(t, decode_row(encode_row(done[t.key])))
    try:
        with contextlib.closing(backend.run(todo)) as results:
            for t, row in results:
                lost = bool(row.pop(LOST, False))
                row = decode_row(encode_row(row))
                if on_result is not None:
                    on_result(t, row, lost)
                keep(t, row)
                failed = bool(row.get("error")) if isinstance(t, ReferenceTask) else row["status"] != "ok"
                bar.update(t.weight, failed=failed)
    finally:
        bar.close()
    return join_rows(exp, runs, refs)
