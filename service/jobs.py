"""The evaluation job queue: scoring runs in ``spawn`` worker processes.

GTSAM holds the GIL for a whole solve (docs/design.md), so scoring never runs
in the service process: a :class:`JobRunner` feeds queued jobs from the
:class:`~service.storage.JobStore` to a ``ProcessPoolExecutor`` built on the ``spawn``
context (never ``fork`` once Zenoh is open), at most ``max_jobs`` at once.

Files of a job live in ``<data_dir>/evaluations/<job>/``::

    input.mcap     the log being scored
    state.json     written by the worker: pid, progress 0-1, message (atomic replace)
    cancel         present once a user cancelled the job
    stop           present while the service shuts down (the job is re-queued)
    report.json    the scoring report (succeeded jobs)
    plots/         the scoring plots

Progress travels from the worker to the parent through ``state.json``, which one runner
thread polls. Cancellation is cooperative: the worker's progress callback raises when
``cancel`` or ``stop`` exists. A worker that does not stop within ``cancel_grace_s`` is
killed; that breaks the pool, so the other jobs running in it are re-queued (each job at
most ``max_attempts`` times) and a fresh pool is built.

:meth:`JobRunner.delete` removes a finished job's row and folder. The backend-independent queue (public
API, runner thread, progress, cancel grace, outcomes) is :class:`service.jobs_queue.JobQueueRunner`; this
module is its process-pool backend, :class:`JobsConfig` is in service/jobs_config.py.

Workers die with the service, however it died (``kill -9`` included): each worker sets
``PR_SET_PDEATHSIG`` (SIGKILL) and runs a watchdog thread that exits once its parent pid
changes (``service/jobs_worker.py`` holds the worker side). The parent-death signal follows
the thread that started the worker, so the runner thread starts every worker and stops
them all before it ends. Once the
workers are gone, multiprocessing's resource tracker sees the end of its pipe (the service
and its workers held the only write ends) and exits too. A job left ``running`` by a dead
service is re-queued by the next one. Error texts of a job name files inside the job
folder, never its server path (docs/uploads.md).
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing
import os
import shutil
import signal
import time
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from .jobs_backend import JobsBackend, make_runner
from .jobs_config import DEFAULT_SCORE_FN, JobsConfig
from .jobs_queue import JobQueueRunner
from .jobs_worker import (
    PLOT_NAME,
    JobCancelled,
    _worker_init,
    json_safe,
    run_job,
    set_parent_death_signal,
    start_parent_watchdog,
    without_paths,
)
from .storage import JobStore

__all__ = [
    "JobsBackend",
    "JobsConfig",
    "JobRunner",
    "JobQueueRunner",
    "make_runner",
    "JobCancelled",
    "run_job",
    "json_safe",
    "without_paths",
    "set_parent_death_signal",
    "start_parent_watchdog",
    "PLOT_NAME",
    "DEFAULT_SCORE_FN",
]

log = logging.getLogger(__name__)


class JobRunner(JobQueueRunner):
    """Runs queued jobs of a :class:`JobStore` in spawn worker processes (a ``ProcessPoolExecutor``).

    Thread-safe API (:meth:`submit`, :meth:`cancel`, :meth:`get`, :meth:`delete`; :class:`JobQueueRunner`);
    one internal thread starts jobs, polls their progress and records their outcome. Use :meth:`start` and
    :meth:`close` (the service does so in its lifespan).
    """

    def __init__(self, store: JobStore, config: JobsConfig) -> None:
        super().__init__(store, config)
        self._pid_dir = Path(config.data_dir) / "run" / "workers"
        self._pool: cf.ProcessPoolExecutor | None = None
        self._pool_broken = False
        self._resume_at = 0.0

    def start(self) -> None:
        """Clear the worker pid folder, re-queue jobs interrupted by the previous process, start the runner thread."""
        shutil.rmtree(self._pid_dir, ignore_errors=True)
        self._pid_dir.mkdir(parents=True, exist_ok=True)
        super().start()

    # -- backend hooks ----------------------------------------------------------------
    def _maintain(self) -> None:
        if self._pool_broken and not self._running:
            self._discard_pool()
            # a pool usually breaks because a signal hit the workers; if it also hit the
            # service, its shutdown starts now: do not start the jobs again meanwhile
            self._resume_at = time.monotonic() + 1.0

    def _can_start(self) -> bool:
        # a broken pool: wait until every future of it is reaped
        return not self._pool_broken and time.monotonic() >= self._resume_at

    def _on_worker_error(self, exc: BaseException) -> None:
        if isinstance(exc, BrokenProcessPool):
            self._pool_broken = True

    def _new_pool(self) -> cf.ProcessPoolExecutor:
        return cf.ProcessPoolExecutor(
            max_workers=self.config.max_jobs,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_worker_init,
            initargs=(str(self._pid_dir), os.getpid()),
        )

    def _discard_pool(self) -> None:
        """Shut a (broken) pool down and forget its workers' pids."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        self._pool = None
        self._pool_broken = False
        for f in self._pid_dir.iterdir():
            f.unlink(missing_ok=True)

    def _submit(self, jid: str, d: Path, options: dict[str, Any]) -> cf.Future:
        """Start one job's worker (this backend: the process pool); its outcome comes as the future's result."""
        if self._pool is None:
            self._pool = self._new_pool()
        return self._pool.submit(run_job, str(d), options, self.config.score_fn)

    def _kill_job(self, jid: str, st: dict[str, Any] | None) -> bool:
        """End the worker of a job that ignores its cancellation (this backend: SIGKILL to its pid)."""
        return self._kill_worker(None if st is None else st.get("pid"))

    def _worker_pids(self) -> set[int]:
        alive = {p.pid for p in multiprocessing.active_children()}
        registered = set()
        for f in self._pid_dir.iterdir() if self._pid_dir.is_dir() else ():
            if f.name.isdigit():
                registered.add(int(f.name))
        return alive & registered

    def _kill_worker(self, pid: Any) -> bool:
        if not isinstance(pid, int) or pid not in self._worker_pids():
            return False
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            return False
        return True

    # -- shutdown ---------------------------------------------------------------------
    def _shutdown(self) -> None:
        """Re-queue the running jobs, let their workers stop cooperatively, kill stragglers (in the runner thread)."""
        with self._lock:
            running = dict(self._running)
            self._running.clear()
            pool, self._pool = self._pool, None
        for jid in running:
            (self.job_dir(jid) / "stop").touch()
            self.store.requeue(jid, "re-queued: the service stopped while it ran")
        if pool is None:
            return
        pool.shutdown(wait=False, cancel_futures=True)
        cf.wait([rj.future for rj in running.values()], timeout=self.config.stop_grace_s)
        deadline = time.monotonic() + 2.0  # idle workers exit on the pool's sentinel
        while self._worker_pids() and time.monotonic() < deadline:
            time.sleep(0.05)
        for pid in self._worker_pids():
            log.warning("worker %d did not stop within the grace period; killing it", pid)
            self._kill_worker(pid)
        pool.shutdown(wait=True)
        for jid in running:
            (self.job_dir(jid) / "stop").unlink(missing_ok=True)
        for f in self._pid_dir.iterdir():
            f.unlink(missing_ok=True)
