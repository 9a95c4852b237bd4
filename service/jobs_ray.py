"""Evaluation jobs as Ray tasks (``serve --jobs ray``): :class:`RayJobRunner` (docs/ray.md).

The job queue, its states and its files stay the service's (the SQLite :class:`~service.storage.JobStore`
and ``<data_dir>/evaluations/<job>/``, service/jobs.py): only where a job's scoring runs changes. Each
running job is one Ray task (1 CPU) running :func:`service.jobs_worker.run_job`, at most ``max_jobs``
at once, on a local Ray instance on loopback or a cluster (:mod:`service.ray_connect`).

How the log and the results travel (``JobsBackend.ray_logs``):

- ``object``: the service reads ``input.mcap`` and passes its bytes as the task's argument (a Ray
  object); the worker scores a private copy, and the report and plots come back as the task's result,
  written into the job folder here. Progress and cancellation travel through a small Ray actor
  (:class:`_JobControl`, 0 CPUs): the worker pushes its ``state.json`` to it and reads the job's
  ``cancel`` / ``stop`` flag from it; the runner copies the states into the job folders and the flags
  out of them, so the rest of the runner (progress in the store, the cancel grace) is unchanged.
- ``shared``: the data dir is on storage every node mounts at the same path; the task gets the job
  folder's path and reads and writes it as a local worker does.

A job that ignores its cancellation for ``cancel_grace_s`` is force-cancelled (``ray.cancel(force=True)``
ends its worker process). Shutdown asks the running jobs to stop, re-queues them (a restarted service
runs them again, as with the process pool), force-cancels what is left after ``stop_grace_s`` and ends
a local instance this runner started. A worker or node that dies fails the task; the job is re-queued
(at most ``max_attempts`` attempts in all).
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import logging
import shutil
import tempfile
import threading
import uuid
from pathlib import Path
from typing import Any

from .jobs import JobRunner
from .jobs_queue import _Running
from .jobs_worker import PLOT_NAME, _write_json_atomic, run_job
from .ray_connect import RayConnection, connect
from .storage import JobStore

__all__ = ["RayJobRunner"]

log = logging.getLogger(__name__)

_RELAY_INTERVAL_S = 0.2


class _JobControl:
    """Ray actor: each running job's last state (from its worker) and its flag (``cancel`` / ``stop``, from the runner)."""

    def __init__(self) -> None:
        self._states: dict[str, dict[str, Any]] = {}
        self._flags: dict[str, str] = {}

    def put_state(self, jid: str, state: dict[str, Any]) -> str | None:
        """Store a worker's state; answer the job's flag (None: keep going)."""
        self._states[jid] = state
        return self._flags.get(jid)

    def flag(self, jid: str) -> str | None:
        return self._flags.get(jid)

    def states(self) -> dict[str, dict[str, Any]]:
        return dict(self._states)

    def set_flag(self, jid: str, flag: str) -> None:
        self._flags[jid] = flag

    def forget(self, jid: str) -> None:
        self._states.pop(jid, None)
        self._flags.pop(jid, None)


def _relay(jid: str, d: Path, control: Any, done: threading.Event) -> None:
    """Worker thread: push ``d/state.json`` to the control actor when it changes; touch ``d/<flag>`` when the
    runner set one (run_job's progress callback then stops the job)."""
    import ray

    last = None
    while not done.is_set():
        try:
            text: str | None = (d / "state.json").read_text()  # written by atomic replace: whole or absent
        except OSError:
            text = None
        try:
            if text is not None and text != last:
                last = text
                flag = ray.get(control.put_state.remote(jid, json.loads(text)), timeout=10)
            else:
                flag = ray.get(control.flag.remote(jid), timeout=10)
        except Exception as exc:  # noqa: BLE001 - retried next round; the runner's grace covers a lost flag
            log.debug("job %s: state relay failed: %s", jid, exc)
            flag = None
        if flag in ("cancel", "stop"):
            (d / flag).touch()
        done.wait(_RELAY_INTERVAL_S)


def _score_remote(jid: str, job_dir: str | None, data: bytes | None, options: dict[str, Any], score_fn: str,
                  control: Any) -> dict[str, Any]:  # fmt: skip
    """Ray task: :func:`run_job` on the shared job folder, or on a private copy of ``data`` (the log's bytes)
    whose report and plots come back in the result (``files``: name -> bytes)."""
    if job_dir is not None:
        return run_job(job_dir, options, score_fn)
    tmp = Path(tempfile.mkdtemp(prefix=f"sofastslam-job-{jid[:8]}-"))
    done = threading.Event()
    relay = threading.Thread(target=_relay, args=(jid, tmp, control, done), name="job-state-relay", daemon=True)
    try:
        (tmp / "input.mcap").write_bytes(data or b"")
        relay.start()
        out = run_job(str(tmp), options, score_fn)
        done.set()
        relay.join(timeout=15)
        if out.get("outcome") == "succeeded":
            files = {out["report"]: (tmp / out["report"]).read_bytes()}
            files.update({f"plots/{n}": (tmp / "plots" / n).read_bytes() for n in out["plots"]})
            out["files"] = files
        return out
    finally:
        done.set()
        shutil.rmtree(tmp, ignore_errors=True)


class RayJobRunner(JobRunner):
    """A :class:`JobRunner` whose jobs run as Ray tasks; same API, same store, same job folders."""

    def __init__(self, store: JobStore, config: Any) -> None:
        super().__init__(store, config)
        self.backend = config.backend
        self.connection: RayConnection | None = None
        self._control: Any = None
        self._remote: Any = None
        self._refs: dict[str, Any] = {}

    def start(self) -> None:
        """Start or reach Ray (in the calling thread: the service's main thread), then the runner."""
        self.connection = connect(self.backend.ray_address, what="--jobs ray")  # before Ray is imported
        import ray

        self._remote = ray.remote(num_cpus=1, max_retries=0)(_score_remote)
        if self.backend.ray_logs == "object":
            name = f"sofastslam-jobs-{uuid.uuid4().hex[:12]}"
            self._control = ray.remote(num_cpus=0)(_JobControl).options(name=name).remote()
        log.info("jobs run as Ray tasks at %s (logs as %s)", self.connection.address,
                 "Ray objects" if self._control is not None else "paths on shared storage")  # fmt: skip
        super().start()

    @property
    def shared(self) -> bool:
        return self._control is None

    def _submit(self, jid: str, d: Path, options: dict[str, Any]) -> cf.Future:
        if self.shared:
            ref = self._remote.remote(jid, str(d), None, options, self.config.score_fn, None)
        else:
            ref = self._remote.remote(jid, None, (d / "input.mcap").read_bytes(), options, self.config.score_fn,
                                      self._control)  # fmt: skip
        self._refs[jid] = ref
        return ref.future()

    def _poll_state(self, jid: str, rj: _Running) -> None:
        if not self.shared:
            self._relay_job(jid)
        super()._poll_state(jid, rj)

    def _relay_job(self, jid: str) -> None:
        """Object mode: the worker's last state into the job folder, the folder's cancel/stop flag to the worker."""
        import ray

        d = self.job_dir(jid)
        try:
            st = ray.get(self._control.states.remote(), timeout=5).get(jid)
        except Exception as exc:  # noqa: BLE001 - the actor busy or gone: the next tick tries again
            log.debug("job %s: reading its state failed: %s", jid, exc)
            st = None
        if st is not None:
            _write_json_atomic(d / "state.json", st)
        for flag in ("cancel", "stop"):
            if (d / flag).exists():
                self._control.set_flag.remote(jid, flag)

    def _kill_job(self, jid: str, st: dict[str, Any] | None) -> bool:
        import ray

        ref = self._refs.get(jid)
        if ref is None:
            return False
        ray.cancel(ref, force=True)
        return True

    def _record_outcome(self, jid: str, rj: _Running) -> None:
        self._refs.pop(jid, None)
        if self._control is not None:
            self._control.forget.remote(jid)
        try:
            result = rj.future.result(timeout=0)
        except BaseException:  # noqa: BLE001 - the base records the failure
            result = None
        if isinstance(result, dict):
            files = result.pop("files", None) or {}
            d = self.job_dir(jid)
            for name, data in files.items():
                rel = Path(name)
                if rel.parts[0] == "plots" and not (len(rel.parts) == 2 and PLOT_NAME.fullmatch(rel.name)):
                    continue  # only names the worker side accepts
                (d / rel).parent.mkdir(parents=True, exist_ok=True)
                (d / rel).write_bytes(data)
        super()._record_outcome(jid, rj)

    def _shutdown(self) -> None:
        """Re-queue the running jobs, let them stop cooperatively, force-cancel the rest, end Ray if started here."""
        import ray

        with self._lock:
            running = dict(self._running)
            self._running.clear()
        for jid in running:
            (self.job_dir(jid) / "stop").touch()
            if self._control is not None:
                self._control.set_flag.remote(jid, "stop")
            self.store.requeue(jid, "re-queued: the service stopped while it ran")
        cf.wait([rj.future for rj in running.values()], timeout=self.config.stop_grace_s)
        for jid, rj in running.items():
            if not rj.future.done() and jid in self._refs:
                log.warning("job %s did not stop within the grace period; cancelling its Ray task", jid)
                ray.cancel(self._refs[jid], force=True)
        cf.wait([rj.future for rj in running.values()], timeout=5.0)
        for jid in running:
            (self.job_dir(jid) / "stop").unlink(missing_ok=True)
        self._refs.clear()
        if self._control is not None:
            try:
                ray.kill(self._control)
            except Exception as exc:  # noqa: BLE001 - Ray is already gone
                log.debug("control actor: %s", exc)
            self._control = None
        if self.connection is not None:
            self.connection.close()
            self.connection = None

