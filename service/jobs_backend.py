"""Where evaluation jobs run: :class:`JobsBackend` (``serve --jobs process|ray``) and :func:`make_runner`.

docs/ray.md. The process pool (service/jobs.py) is the default; Ray (service/jobs_ray.py) is an
optional extra, imported only when chosen.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .jobs import JobRunner, JobsConfig
    from .storage import JobStore

__all__ = ["JobsBackend", "make_runner"]


@dataclass(frozen=True)
class JobsBackend:
    """Where evaluation jobs run (``serve --jobs``; clients/serve_jobs.py, docs/ray.md).

    ``kind``: ``"process"`` (spawned worker processes of this service, the default) or ``"ray"``
    (Ray tasks, service/jobs_ray.py); ``ray_address``: None for a new local Ray instance on loopback,
    else a cluster (``auto``, ``HOST:PORT``); ``ray_logs``: ``"object"`` (the log goes to the worker as
    a Ray object, the report and plots come back as one) or ``"shared"`` (the data dir is on storage
    every node mounts at the same path: the worker reads and writes the job folder itself).
    """

    kind: str = "process"
    ray_address: str | None = None
    ray_logs: str = "object"

    def __post_init__(self) -> None:
        if self.kind not in ("process", "ray"):
            raise ValueError(f"jobs backend: expected 'process' or 'ray', got {self.kind!r}")
        if self.ray_logs not in ("object", "shared"):
            raise ValueError(f"ray logs: expected 'object' or 'shared', got {self.ray_logs!r}")
        if self.kind != "ray" and self.ray_address is not None:
            raise ValueError("a Ray address needs the ray jobs backend (--jobs ray)")


def make_runner(store: JobStore, config: JobsConfig) -> JobRunner:
    """The runner of ``config.backend``: a :class:`JobRunner` (worker processes) or, for ``ray``,
    :class:`service.jobs_ray.RayJobRunner` (imported only then: Ray is an optional extra)."""
    if config.backend.kind == "ray":
        from .jobs_ray import RayJobRunner

        return RayJobRunner(store, config)
    from .jobs import JobRunner

    return JobRunner(store, config)
