"""How evaluation jobs run: :class:`JobsConfig` (``serve --max-jobs``, ``--jobs``; docs/uploads.md, docs/ray.md).

Re-exported by :mod:`service.jobs`, whose module doc describes the job queue and its files.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from .jobs_backend import JobsBackend

__all__ = ["DEFAULT_SCORE_FN", "JobsConfig"]

#: The scoring function a worker calls (``module:function``, resolved inside the worker).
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
