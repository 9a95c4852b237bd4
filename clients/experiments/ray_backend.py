"""The Ray backend: a sweep's tasks as Ray tasks, on a local Ray instance or a cluster (docs/ray.md).

The same interface as :mod:`.backends` (``run(tasks)`` yields ``(task, row)`` as each finishes,
bounded in flight, stops at once when the caller stops). What differs is where the log comes from:

- each ``(scenario, seed)`` is simulated once, by a Ray task, and its sequence is a **Ray object**
  that the reference task and every estimator's task of that seed take as their argument (Ray moves
  it to the node that runs them); the map file is read here, on the driver, and sent as an object
  too, so the workers need no copy of it;
- or, with ``logs_dir`` (a directory on storage every node mounts at the same path), the simulating
  task writes the log there as MCAP (``<scenario hash>-seed<S>.mcap``, what ``sofastslam simulate``
  writes) and the tasks read it **by path**. The logs stay there (``sofastslam run`` replays them).

Either way a task computes what :func:`.tasks.execute` computes in a local worker, so the rows are the
local pool's (wall times aside; tests/test_ray_experiments.py checks it). A task whose worker dies is
retried by Ray (``max_retries``); one that still fails gets a failed row marked lost, which
``--resume`` runs again. Stopping (Ctrl-C, SIGTERM, the iterator closed) cancels the tasks in flight
(``ray.cancel(force=True)``) and ends a local instance this backend started.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Generator, Iterable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from clients.experiments.backends import LOST, _sigint_ignored
from clients.experiments.plan import ReferenceTask, Row, Scenario, Task
from clients.experiments.tasks import execute, lost_row, simulate_log
from service.ray_connect import RayConnection, connect, require_ray

__all__ = ["RayBackend", "log_file_name"]

log = logging.getLogger(__name__)

#: seconds between checks for a finished task (Ctrl-C is seen within one)
_WAIT_S = 0.25


def log_file_name(scenario: Scenario, seed: int) -> str:
    """The shared-storage file of ``(scenario, seed)``: a hash of the scenario (map path included) and the seed."""
    h = hashlib.sha256(json.dumps(asdict(scenario), sort_keys=True).encode()).hexdigest()[:16]
    return f"{h}-seed{int(seed)}.mcap"


def _simulate(scenario: Scenario, seed: int, world: Any, logs_dir: str | None) -> Any:
    """Ray task: the sequence of ``(scenario, seed)`` (or the exception that stopped it); with ``logs_dir``
    the path of its MCAP log written there instead."""
    if isinstance(world, BaseException):
        return world
    if logs_dir is None:
        return simulate_log(scenario, seed, world)
    import os

    from clients.simulator import simulate
    from service.mcaplog import write_sequence

    try:
        run_config, seq = simulate(scenario.sim_config(seed, world))
    except Exception as exc:  # carried to the tasks of this log, as simulate_log does
        return exc
    path = Path(logs_dir) / log_file_name(scenario, seed)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    write_sequence(tmp, run_config, seq)
    os.replace(tmp, path)
    return str(path)


def _execute(task: Task, sequence: Any) -> Row:
    """Ray task: :func:`.tasks.execute` on the log made by :func:`_simulate` (an object, or a path)."""
    if isinstance(sequence, str):
        from service.mcaplog import read_sequence

        sequence = read_sequence(sequence)
    return execute(task, sequence)


def _load_world(map_path: str | None) -> Any:
    """The map of ``map_path`` read here (None: the simulator's default), or the exception reading it raised."""
    if not map_path:
        return None
    from clients.simulator import load_map

    try:
        return load_map(map_path)
    except Exception as exc:  # every task of that map fails with this text, as in a local worker
        return exc


class RayBackend:
    """Tasks as Ray tasks (1 CPU each), at most ``max_in_flight`` submitted at a time (default 2 x the CPUs).

    ``address``: None / ``"local"`` for a new local instance on loopback (``num_cpus`` CPUs, default
    all cores), else a cluster's address (``auto``, ``HOST:PORT``). ``logs_dir``: logs by path on
    shared storage instead of as Ray objects. ``max_retries``: Ray's retries of a task whose worker died.
    ``share_logs=False``: every task simulates its own log, as a local pool's worker does (the same work
    as the pool: docs/results/ray_overhead.py measures Ray's own overhead with it).
    """

    name = "ray"

    def __init__(self, address: str | None = None, *, num_cpus: int | None = None, logs_dir: str | Path | None = None,
                 max_in_flight: int | None = None, max_retries: int = 3, share_logs: bool = True) -> None:  # fmt: skip
        if max_in_flight is not None and max_in_flight < 1:
            raise ValueError(f"max_in_flight must be >= 1, got {max_in_flight}")
        if max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {max_retries}")
        self.address = address
        self.num_cpus = num_cpus
        self.logs_dir = str(Path(logs_dir).resolve()) if logs_dir is not None else None
        self.max_in_flight = max_in_flight
        self.max_retries = int(max_retries)
        self.share_logs = bool(share_logs)
        if not share_logs and logs_dir is not None:
            raise ValueError("share_logs=False simulates each log in its task: expected no logs_dir")
        self.connection: RayConnection | None = None

    def connect(self) -> RayConnection:
        """Start or reach Ray now (``RayUnavailable`` naming the extra or the address); idempotent."""
        if self.connection is None:
            require_ray()
            if self.logs_dir is not None:
                Path(self.logs_dir).mkdir(parents=True, exist_ok=True)
            with _sigint_ignored():  # Ray's processes start with SIGINT blocked; no Ctrl-C mid-start either
                self.connection = connect(self.address, num_cpus=self.num_cpus)
        return self.connection

    def describe(self) -> dict[str, Any]:
        """For the sweep's metadata: the cluster, how logs travel, the bound in flight."""
        conn = self.connect()
        logs = self.logs_dir or ("ray objects" if self.share_logs else "simulated in each task")
        return {"backend": self.name, **conn.describe(), "logs": logs,
                "max_in_flight": self._bound(conn), "max_retries": self.max_retries}  # fmt: skip

    def _bound(self, conn: RayConnection) -> int:
        return int(self.max_in_flight or 2 * conn.cpus())

    def close(self) -> None:
        """End the local instance this backend started (a cluster, or a reused connection, stays)."""
        if self.connection is not None:
            with _sigint_ignored():
                self.connection.close()
            self.connection = None

    def run(self, tasks: Iterable[Task]) -> Generator[tuple[Task, Row], None, None]:
        conn = self.connect()  # before Ray is imported here: a local instance needs its switch first
        import ray

        bound = self._bound(conn)
        sim = ray.remote(num_cpus=1, max_retries=self.max_retries)(_simulate)
        run = ray.remote(num_cpus=1, max_retries=self.max_retries)(_execute)
        worlds: dict[str | None, Any] = {}
        logs: dict[tuple[Scenario, int], Any] = {}  # the log object of each (scenario, seed) in use
        it = iter(tasks)
        pending: dict[Any, Task] = {}
        try:
            while True:
                while len(pending) < bound:
                    t = next(it, None)
                    if t is None:
                        break
                    if not self.share_logs:
                        pending[run.remote(t, None)] = t
                        continue
                    sc = t.scenario if isinstance(t, ReferenceTask) else t.setting.scenario
                    if sc.map_path not in worlds:
                        worlds[sc.map_path] = ray.put(_load_world(sc.map_path))
                    key = (sc, t.seed)
                    if key not in logs:
                        if len(logs) > 4 * bound:  # tasks come seed by seed: an old seed's log is no longer needed
                            logs.pop(next(iter(logs)))
                        logs[key] = sim.remote(sc, t.seed, worlds[sc.map_path], self.logs_dir)
                    pending[run.remote(t, logs[key])] = t
                if not pending:
                    break
                done, _ = ray.wait(list(pending), num_returns=1, timeout=_WAIT_S)
                for ref in done:
                    t = pending.pop(ref)
                    try:
                        row = ray.get(ref)
                    except Exception as exc:  # worker or node died past its retries, a log unreadable: rerun on resume
                        log.error("task %s lost: %s", t, exc)
                        row = lost_row(t, exc)
                        row[LOST] = True
                    yield t, row
        finally:
            with _sigint_ignored():
                for ref in pending:  # stopped early: nothing waits for these
                    try:
                        ray.cancel(ref, force=True)
                    except Exception as exc:  # noqa: BLE001 - already finished or gone: nothing to stop
                        log.debug("cancel %s: %s", ref, exc)
            self.close()
