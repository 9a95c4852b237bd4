"""The backend-independent half of the evaluation job queue: :class:`JobQueueRunner`.

The queue's public API (submit, get, cancel, delete) over the SQLite :class:`~service.storage.JobStore`,
and one runner thread that starts queued jobs, copies their progress from ``state.json`` into the store,
enforces the cancel grace and records each outcome (re-queueing a job whose worker died, at most
``max_attempts`` times). Where a job runs is a subclass's: the process pool of :mod:`service.jobs`
(:class:`~service.jobs.JobRunner`) or Ray (:mod:`service.jobs_ray`). The job folder's files are listed in
:mod:`service.jobs`'s module doc; docs/uploads.md and docs/ray.md describe both backends.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import logging
import os
import re
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .jobs_config import JobsConfig
from .storage import Job, JobStore, new_job_id

__all__ = ["JobQueueRunner"]

log = logging.getLogger(__name__)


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


class JobQueueRunner:
    """Runs queued jobs of a :class:`JobStore`; a subclass says where (:meth:`_submit`, :meth:`_kill_job`,
    :meth:`_shutdown`, and optionally :meth:`_maintain`, :meth:`_can_start`, :meth:`_on_worker_error`).

    Thread-safe API (:meth:`submit`, :meth:`cancel`, :meth:`get`); one internal thread
    starts jobs, polls their progress and records their outcome. Use :meth:`start` and
    :meth:`close` (the service does so in its lifespan).
    """

    def __init__(self, store: JobStore, config: JobsConfig) -> None:
        self.store = store
        self.config = config
        self.evaluations_dir = Path(config.data_dir) / "evaluations"
        self._running: dict[str, _Running] = {}
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()  # guards _running (and a backend's pool) between the loop and close()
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
            self._maintain()
            if self._can_start():
                self._start_queued()

    # -- backend hooks ----------------------------------------------------------------
    def _maintain(self) -> None:
        """Called each tick (under the lock) after the finished jobs were reaped: e.g. replace a broken pool."""

    def _can_start(self) -> bool:
        """Whether queued jobs may start now."""
        return True

    def _on_worker_error(self, exc: BaseException) -> None:
        """A job's future raised ``exc`` (its worker died, or the pool broke)."""

    def _submit(self, jid: str, d: Path, options: dict[str, Any]) -> cf.Future:
        """Start one job's worker; its outcome (``run_job``'s dict) comes as the future's result."""
        raise NotImplementedError(f"{type(self).__name__}: expected a backend implementing _submit")

    def _kill_job(self, jid: str, st: dict[str, Any] | None) -> bool:
        """End the worker of a job that ignores its cancellation; whether it was ended."""
        raise NotImplementedError(f"{type(self).__name__}: expected a backend implementing _kill_job")

    def _shutdown(self) -> None:
        """Re-queue the running jobs and stop their workers (in the runner thread, as it ends)."""
        raise NotImplementedError(f"{type(self).__name__}: expected a backend implementing _shutdown")

    # -- queue ------------------------------------------------------------------------
    def _start_queued(self) -> None:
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

    def _record_outcome(self, jid: str, rj: _Running) -> None:
        cancelled = (self.job_dir(jid) / "cancel").exists()
        try:
            result = rj.future.result()
        except (cf.CancelledError, Exception) as exc:  # noqa: BLE001
            self._on_worker_error(exc)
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
