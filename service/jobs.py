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

:meth:`JobRunner.delete` removes a finished job's row and folder.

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
import json
import logging
import multiprocessing
import os
import re
import shutil
import signal
import threading
import time
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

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
from .jobs_backend import JobsBackend, make_runner
from .storage import Job, JobStore, new_job_id

__all__ = [
    "JobsBackend",
    "JobsConfig",
    "JobRunner",
    "make_runner",
    "JobCancelled",
    "run_job",
    "json_safe",
    "without_paths",
    "set_parent_death_signal",
    "start_parent_watchdog",
    "PLOT_NAME",
]

log = logging.getLogger(__name__)

DEFAULT_SCORE_FN = "service.scoring:score_log"


@dataclass(frozen=True)
class JobsConfig:
    """How evaluation jobs run."""

    data_dir: Path
    max_jobs: int = 1
    score_fn: str = DEFAULT_SCORE_FN  # "module:function", resolved inside the worker
    poll_interval_s: float = 0.2
    cancel_grace_s: float = 5.0
    stop_grace_s: float = 5.0
    max_attempts: int = 3
    backend: JobsBackend = field(default_factory=JobsBackend)

    def __post_init__(self) -> None:
        if self.max_jobs < 1:
            raise ValueError(f"max_jobs: expected at least 1, got {self.max_jobs}")
        if ":" not in self.score_fn:
            raise ValueError(f"score_fn: expected 'module:function', got {self.score_fn!r}")


# ---------------------------------------------------------------------------------------
# parent side
# ---------------------------------------------------------------------------------------
@dataclass
class _Running:
    future: cf.Future
    submitted: float
    last_state: tuple[float, str] | None = None
    cancel_seen: float | None = None
    killed: bool = False


@dataclass
class _Stats:
    started: int = 0
    finished: dict[str, int] = field(default_factory=dict)


class JobRunner:
    """Runs queued jobs of a :class:`JobStore` in spawn worker processes.

    Thread-safe API (:meth:`submit`, :meth:`cancel`, :meth:`get`); one internal thread
    starts jobs, polls their progress and records their outcome. Use :meth:`start` and
    :meth:`close` (the service does so in its lifespan).
    """

    def __init__(self, store: JobStore, config: JobsConfig) -> None:
        self.store = store
        self.config = config
        self.evaluations_dir = Path(config.data_dir) / "evaluations"
        self._pid_dir = Path(config.data_dir) / "run" / "workers"
        self._pool: cf.ProcessPoolExecutor | None = None
        self._pool_broken = False
        self._resume_at = 0.0
        self._running: dict[str, _Running] = {}
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()  # guards _running / _pool between the loop and close()
        self.stats = _Stats()

    # -- public API -------------------------------------------------------------------
    def job_dir(self, job_id: str) -> Path:
        """The folder of a job's files."""
        if not re.fullmatch(r"[0-9a-f]{32}", job_id):
            raise ValueError(f"job id: expected 32 hex digits, got {job_id!r}")
        return self.evaluations_dir / job_id

    def start(self) -> None:
        """Re-queue jobs interrupted by the previous process and start the runner thread."""
        self.evaluations_dir.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(self._pid_dir, ignore_errors=True)
        self._pid_dir.mkdir(parents=True, exist_ok=True)
        for jid in self.store.requeue_interrupted():
            (self.evaluations_dir / jid / "stop").unlink(missing_ok=True)
        self._thread = threading.Thread(target=self._loop, name="job-runner", daemon=True)
        self._thread.start()

    def submit(self, input_file: str | Path, options: dict[str, Any], source: str, *, move: bool = True) -> Job:
        """Create a queued job for ``input_file`` (moved, or copied, to the job's folder)."""
        jid = new_job_id()
        d = self.job_dir(jid)
        d.mkdir(parents=True)
        try:
            target = d / "input.mcap"
            if move:
                os.replace(input_file, target)
            else:
                shutil.copyfile(input_file, target)
            job = self.store.create(options=options, source=source, input_path=target, job_id=jid)
        except BaseException:
            shutil.rmtree(d, ignore_errors=True)
            raise
        log.info("job %s queued (%s, %s)", jid, source, options)
        self._wake.set()
        return job

    def get(self, job_id: str) -> Job | None:
        """The stored job, or None."""
        return self.store.get(job_id)

    def cancel(self, job_id: str) -> Job | None:
        """Cancel a queued job at once, or ask a running one to stop. None if unknown."""
        job = self.store.cancel_if_queued(job_id)
        if job is not None:
            log.info("job %s cancelled before it started", job_id)
            return job
        job = self.store.request_cancel(job_id)
        if job is not None:
            (self.job_dir(job_id) / "cancel").touch()
            log.info("job %s: cancellation requested", job_id)
            self._wake.set()
            return job
        return self.store.get(job_id)

    def delete(self, job_id: str) -> Job | None:
        """Remove a finished job: its row, then its folder (input, report, plots). The job as it was;
        None if it is unknown or still queued or running (cancel it first)."""
        job = self.store.delete_if_terminal(job_id)
        if job is None:
            return None
        d = self.job_dir(job_id)
        try:
            shutil.rmtree(d)
        except FileNotFoundError:
            pass
        except OSError as exc:  # the row is gone: a leftover folder is only disk space, logged
            log.warning("job %s deleted, but its folder could not be removed: %s", job_id, exc)
        log.info("job %s (%s) deleted with its files", job_id, job.status)
        return job

    @property
    def running_ids(self) -> list[str]:
        """Ids of the jobs now in a worker."""
        with self._lock:
            return list(self._running)

    # -- runner thread ----------------------------------------------------------------
    def _loop(self) -> None:
        try:
            while not self._stop.is_set():
                try:
                    self._tick()
                except Exception:  # noqa: BLE001 - the runner must survive any single failure
                    log.exception("job runner step failed")
                self._wake.wait(self.config.poll_interval_s)
                self._wake.clear()
        finally:
            # this thread started every worker, and a worker's parent-death signal fires when its
            # starting thread ends: so the workers are stopped here, before the thread ends
            self._shutdown()

    def _tick(self) -> None:
        with self._lock:
            if self._stop.is_set():
                return
            for jid, rj in list(self._running.items()):
                if rj.future.done():
                    del self._running[jid]
                    self._record_outcome(jid, rj)
            for jid, rj in self._running.items():
                self._poll_state(jid, rj)
            if self._pool_broken and not self._running:
                self._discard_pool()
                # a pool usually breaks because a signal hit the workers; if it also hit the
                # service, its shutdown starts now: do not start the jobs again meanwhile
                self._resume_at = time.monotonic() + 1.0
            if time.monotonic() >= self._resume_at:
                self._start_queued()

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

    def _start_queued(self) -> None:
        if self._pool_broken:
            return  # wait until every future of the broken pool is reaped
        free = self.config.max_jobs - len(self._running)
        if free <= 0:
            return
        for job in self.store.queued()[:free]:
            job = self.store.mark_running(job.id)
            if job is None:  # cancelled meanwhile
                continue
            d = self.job_dir(job.id)
            for stale in ("stop", "state.json", "report.json"):
                (d / stale).unlink(missing_ok=True)
            if not (d / "input.mcap").is_file():
                self.store.mark_failed(job.id, f"input log {d / 'input.mcap'} is missing; expected the uploaded MCAP file")
                continue
            fut = self._submit(job.id, d, job.options)
            fut.add_done_callback(lambda _f: self._wake.set())
            self._running[job.id] = _Running(future=fut, submitted=time.monotonic())
            self.stats.started += 1
            log.info("job %s running (attempt %d)", job.id, job.attempts)

    def _submit(self, jid: str, d: Path, options: dict[str, Any]) -> cf.Future:
        """Start one job's worker (this backend: the process pool); its outcome comes as the future's result."""
        if self._pool is None:
            self._pool = self._new_pool()
        return self._pool.submit(run_job, str(d), options, self.config.score_fn)

    def _read_state(self, jid: str) -> dict[str, Any] | None:
        try:
            return json.loads((self.job_dir(jid) / "state.json").read_text())
        except (OSError, ValueError):
            return None

    def _poll_state(self, jid: str, rj: _Running) -> None:
        st = self._read_state(jid)
        if st is not None:
            cur = (float(st.get("progress", 0.0)), str(st.get("message", "")))
            if cur != rj.last_state:
                rj.last_state = cur
                self.store.set_progress(jid, *cur)
        if (self.job_dir(jid) / "cancel").exists():
            now = time.monotonic()
            if rj.cancel_seen is None:
                rj.cancel_seen = now
            elif not rj.killed and now - rj.cancel_seen > self.config.cancel_grace_s:
                log.warning("job %s ignored cancellation for %.1f s; killing its worker", jid, now - rj.cancel_seen)
                rj.killed = self._kill_job(jid, st)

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

    def _record_outcome(self, jid: str, rj: _Running) -> None:
        cancelled = (self.job_dir(jid) / "cancel").exists()
        try:
            result = rj.future.result()
        except (BrokenProcessPool, cf.CancelledError, Exception) as exc:  # noqa: BLE001
            if isinstance(exc, BrokenProcessPool):
                self._pool_broken = True
            if cancelled:
                self.store.mark_cancelled(jid)
                self._count("cancelled")
                return
            job = self.store.get(jid)
            reason = f"worker process died ({type(exc).__name__}: {exc})"
            if job is not None and job.attempts >= self.config.max_attempts:
                self.store.mark_failed(jid, f"{reason}; gave up after {job.attempts} attempts")
                self._count("failed")
            else:
                self.store.requeue(jid, f"{reason}; re-queued")
                log.warning("job %s: %s; re-queued", jid, reason)
            return
        outcome = result.get("outcome")
        if cancelled or outcome == "cancelled":
            self.store.mark_cancelled(jid)
            self._count("cancelled")
        elif outcome == "succeeded":
            self.store.mark_succeeded(jid, report_path=self.job_dir(jid) / result["report"], plots=result["plots"])
            self._count("succeeded")
        else:
            self.store.mark_failed(jid, str(result.get("error", "unknown error")))
            self._count("failed")
        log.info("job %s %s", jid, outcome)

    def _count(self, outcome: str) -> None:
        self.stats.finished[outcome] = self.stats.finished.get(outcome, 0) + 1

    # -- shutdown ---------------------------------------------------------------------
    def close(self) -> None:
        """Stop: running jobs are told to stop and go back to the queue; workers end (bounded)."""
        self._stop.set()
        self._wake.set()
        if self._thread is None:
            self._shutdown()
            return
        self._thread.join(timeout=self.config.stop_grace_s + 30.0)
        if self._thread.is_alive():
            log.warning("the job runner thread did not stop within %.0f s", self.config.stop_grace_s + 30.0)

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

