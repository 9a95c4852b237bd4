"""Persistent store of evaluation jobs (SQLite, stdlib ``sqlite3``).

One database file under the data dir (``<data_dir>/jobs.sqlite3``) holds every job:
its status (``queued`` -> ``running`` -> ``succeeded`` | ``failed`` | ``cancelled``),
progress 0-1 with a message, the error of a failed job, its options, the input log, the
timestamps, and the report and plot paths of a finished one.

Status changes are single conditional ``UPDATE`` statements, so a cancel racing a
finishing worker resolves to exactly one outcome. :meth:`JobStore.requeue_interrupted`
puts jobs that were running when the previous process stopped back in the queue;
:meth:`JobStore.delete_if_terminal` removes a finished job.

The store is safe to share between threads (one connection behind a lock).
"""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

__all__ = ["JobStatus", "Job", "JobStore", "StorageError", "TERMINAL", "STATUSES"]

log = logging.getLogger(__name__)

JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]
STATUSES: tuple[str, ...] = ("queued", "running", "succeeded", "failed", "cancelled")
TERMINAL: frozenset[str] = frozenset({"succeeded", "failed", "cancelled"})

_SCHEMA_VERSION = 1
_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id               TEXT PRIMARY KEY,
    status           TEXT NOT NULL CHECK (status IN ('queued','running','succeeded','failed','cancelled')),
    progress         REAL NOT NULL DEFAULT 0.0,
    message          TEXT NOT NULL DEFAULT '',
    error            TEXT,
    options          TEXT NOT NULL,
    source           TEXT NOT NULL,
    input_path       TEXT NOT NULL,
    created_at       REAL NOT NULL,
    started_at       REAL,
    finished_at      REAL,
    report_path      TEXT,
    plots            TEXT NOT NULL DEFAULT '[]',
    attempts         INTEGER NOT NULL DEFAULT 0,
    cancel_requested INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS jobs_status_created ON jobs (status, created_at);
"""


class StorageError(RuntimeError):
    """The job database cannot be opened or has an unexpected layout."""


@dataclass(frozen=True)
class Job:
    """One evaluation job as stored."""

    id: str
    status: str
    progress: float
    message: str
    error: str | None
    options: dict[str, Any]
    source: str
    input_path: str
    created_at: float
    started_at: float | None
    finished_at: float | None
    report_path: str | None
    plots: list[str] = field(default_factory=list)
    attempts: int = 0
    cancel_requested: bool = False

    @property
    def terminal(self) -> bool:
        """True once the job has succeeded, failed or been cancelled."""
        return self.status in TERMINAL


def _row_to_job(row: sqlite3.Row) -> Job:
    return Job(
        id=row["id"],
        status=row["status"],
        progress=float(row["progress"]),
        message=row["message"],
        error=row["error"],
        options=json.loads(row["options"]),
        source=row["source"],
        input_path=row["input_path"],
        created_at=float(row["created_at"]),
        started_at=row["started_at"],
        finished_at=row["finished_at"],
        report_path=row["report_path"],
        plots=list(json.loads(row["plots"])),
        attempts=int(row["attempts"]),
        cancel_requested=bool(row["cancel_requested"]),
    )


def new_job_id() -> str:
    """A fresh job id (32 lowercase hex digits)."""
    return uuid.uuid4().hex


class JobStore:
    """Evaluation jobs in one SQLite file. Thread-safe; call :meth:`close` when done."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        try:
            self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None, timeout=10.0)
            self._db.row_factory = sqlite3.Row
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            version = self._db.execute("PRAGMA user_version").fetchone()[0]
            if version not in (0, _SCHEMA_VERSION):
                raise StorageError(
                    f"{self.path}: job database has schema version {version}; expected {_SCHEMA_VERSION}"
                )
            self._db.executescript(_SCHEMA)
            self._db.execute(f"PRAGMA user_version={_SCHEMA_VERSION}")
        except sqlite3.DatabaseError as exc:
            raise StorageError(f"{self.path}: expected a sofastslam job database (SQLite): {exc}") from exc

    # -- helpers ------------------------------------------------------------------------
    def _one(self, job_id: str) -> Job | None:
        row = self._db.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return None if row is None else _row_to_job(row)

    def _update(self, job_id: str, sets: str, params: tuple[Any, ...], where: str = "") -> Job | None:
        """Run ``UPDATE jobs SET <sets> WHERE id=? <where>``; the job after it, or None if no row changed."""
        with self._lock:
            cur = self._db.execute(f"UPDATE jobs SET {sets} WHERE id = ? {where}", (*params, job_id))
            if cur.rowcount == 0:
                return None
            return self._one(job_id)

    # -- queries ------------------------------------------------------------------------
    def get(self, job_id: str) -> Job | None:
        """The job with this id, or None."""
        with self._lock:
            return self._one(job_id)

    def list(self, *, status: str | None = None, limit: int = 100) -> list[Job]:
        """Jobs, newest first, optionally of one status."""
        with self._lock:
            if status is None:
                rows = self._db.execute("SELECT * FROM jobs ORDER BY created_at DESC LIMIT ?", (limit,)).fetchall()
            else:
                rows = self._db.execute(
                    "SELECT * FROM jobs WHERE status = ? ORDER BY created_at DESC LIMIT ?", (status, limit)
                ).fetchall()
        return [_row_to_job(r) for r in rows]

    def queued(self) -> list[Job]:
        """Queued jobs, oldest first (the order they run in)."""
        with self._lock:
            rows = self._db.execute("SELECT * FROM jobs WHERE status = 'queued' ORDER BY created_at, rowid").fetchall()
        return [_row_to_job(r) for r in rows]

    # -- transitions ------------------------------------------------------------------
    def create(self, *, options: dict[str, Any], source: str, input_path: str | Path, job_id: str | None = None) -> Job:
        """Insert a new queued job."""
        jid = job_id or new_job_id()
        with self._lock:
            self._db.execute(
                "INSERT INTO jobs (id, status, options, source, input_path, created_at) VALUES (?, 'queued', ?, ?, ?, ?)",
                (jid, json.dumps(options, sort_keys=True), source, str(input_path), time.time()),
            )
            job = self._one(jid)
        assert job is not None
        return job

    def mark_running(self, job_id: str) -> Job | None:
        """queued -> running (counts an attempt); None if the job was not queued."""
        return self._update(
            job_id,
            "status = 'running', started_at = ?, progress = 0.0, message = 'starting', attempts = attempts + 1",
            (time.time(),),
            "AND status = 'queued'",
        )

    def set_progress(self, job_id: str, progress: float, message: str) -> Job | None:
        """Record progress of a running job (clamped to [0, 1])."""
        p = min(1.0, max(0.0, float(progress)))
        return self._update(job_id, "progress = ?, message = ?", (p, message[:500]), "AND status = 'running'")

    def mark_succeeded(self, job_id: str, *, report_path: str | Path, plots: list[str]) -> Job | None:
        """running -> succeeded with its results."""
        return self._update(
            job_id,
            "status = 'succeeded', progress = 1.0, message = 'done', finished_at = ?, report_path = ?, plots = ?, error = NULL",
            (time.time(), str(report_path), json.dumps(list(plots))),
            "AND status = 'running'",
        )

    def mark_failed(self, job_id: str, error: str) -> Job | None:
        """queued|running -> failed with the reason."""
        return self._update(
            job_id,
            "status = 'failed', finished_at = ?, error = ?, message = 'failed'",
            (time.time(), error[:4000]),
            "AND status IN ('queued', 'running')",
        )

    def cancel_if_queued(self, job_id: str) -> Job | None:
        """queued -> cancelled (a job that has not started); None if it was not queued."""
        return self._update(
            job_id,
            "status = 'cancelled', finished_at = ?, message = 'cancelled', cancel_requested = 1",
            (time.time(),),
            "AND status = 'queued'",
        )

    def mark_cancelled(self, job_id: str) -> Job | None:
        """queued|running -> cancelled."""
        return self._update(
            job_id,
            "status = 'cancelled', finished_at = ?, message = 'cancelled', cancel_requested = 1",
            (time.time(),),
            "AND status IN ('queued', 'running')",
        )

    def request_cancel(self, job_id: str) -> Job | None:
        """Flag a running job for cancellation (the runner finishes it as cancelled)."""
        return self._update(job_id, "cancel_requested = 1", (), "AND status = 'running'")

    def requeue(self, job_id: str, message: str) -> Job | None:
        """running -> queued (the worker was lost or the service is stopping)."""
        return self._update(
            job_id,
            "status = 'queued', progress = 0.0, message = ?, started_at = NULL",
            (message[:500],),
            "AND status = 'running' AND cancel_requested = 0",
        )

    def requeue_interrupted(self) -> list[str]:
        """At start-up: jobs left ``running`` by a previous process go back to the queue.

        A job whose cancellation was requested before the stop is finished as cancelled.
        Returns the ids that were re-queued.
        """
        with self._lock:
            rows = self._db.execute("SELECT id, cancel_requested FROM jobs WHERE status = 'running'").fetchall()
            requeued = []
            now = time.time()
            for row in rows:
                if row["cancel_requested"]:
                    self._db.execute(
                        "UPDATE jobs SET status = 'cancelled', finished_at = ?, message = 'cancelled' WHERE id = ?",
                        (now, row["id"]),
                    )
                else:
                    self._db.execute(
                        "UPDATE jobs SET status = 'queued', progress = 0.0, started_at = NULL, "
                        "message = 're-queued after a restart' WHERE id = ?",
                        (row["id"],),
                    )
                    requeued.append(row["id"])
        if requeued:
            log.info("re-queued %d job(s) interrupted by the previous shutdown: %s", len(requeued), ", ".join(requeued))
        return requeued

    def delete_if_terminal(self, job_id: str) -> Job | None:
        """Remove a finished (succeeded, failed or cancelled) job's row; the job as it was, or None if it
        is unknown or not finished (a conditional ``DELETE``: a job that is queued or running stays)."""
        with self._lock:
            job = self._one(job_id)
            if job is None or not job.terminal:
                return None
            cur = self._db.execute(
                "DELETE FROM jobs WHERE id = ? AND status IN ('succeeded', 'failed', 'cancelled')", (job_id,)
            )
            return job if cur.rowcount else None

    def close(self) -> None:
        """Close the database connection."""
        with self._lock:
            self._db.close()
