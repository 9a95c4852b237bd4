"""The flags of ``sofastslam serve`` for where evaluation jobs run (docs/ray.md), each with a
``SOFASTSLAM_*`` environment variable:

- ``--jobs process|ray`` (``$SOFASTSLAM_JOBS``, default ``process``): spawned worker processes of the
  service, or Ray tasks (needs the ``ray`` extra);
- ``--ray-address ADDRESS`` (``$SOFASTSLAM_RAY_ADDRESS``): the Ray cluster (``auto``, ``HOST:PORT``);
  default a new local Ray instance on loopback, started and ended with the service;
- ``--ray-logs object|shared`` (``$SOFASTSLAM_RAY_LOGS``, default ``object``): the log goes to the worker
  as a Ray object (the report and plots come back as one), or the data dir is on storage every node
  mounts at the same path.

:func:`jobs_backend_from_args` turns them into the :class:`service.jobs_backend.JobsBackend` the service
takes (``ServiceConfig.jobs_backend``); every bad value is an error naming the flag, its variable and
what was expected. A flag given on the command line wins over its variable.
"""

from __future__ import annotations

import argparse
import importlib.util
import os

from service.jobs_backend import JobsBackend
from service.ray_connect import RAY_EXTRA

__all__ = ["add_jobs_arguments", "jobs_backend_from_args", "JOB_BACKENDS", "RAY_LOGS"]

JOB_BACKENDS = ("process", "ray")
RAY_LOGS = ("object", "shared")


def add_jobs_arguments(p: argparse.ArgumentParser) -> None:
    """``--jobs``, ``--ray-address``, ``--ray-logs``; parsed by :func:`jobs_backend_from_args`."""
    g = p.add_argument_group("evaluation jobs backend (docs/ray.md)")
    g.add_argument("--jobs", dest="jobs_backend", default=None, metavar="BACKEND",
                   help="where evaluation jobs run: 'process' (worker processes of this service) or 'ray' "
                        f"(Ray tasks; needs {RAY_EXTRA}) ($SOFASTSLAM_JOBS, default process); the job "
                        "queue stays in the service's SQLite either way")  # fmt: skip
    g.add_argument("--ray-address", default=None, metavar="ADDRESS",
                   help="with --jobs ray: the cluster ('auto', HOST:PORT) ($SOFASTSLAM_RAY_ADDRESS); "
                        "default: a local Ray instance on loopback, started and ended with the service")  # fmt: skip
    g.add_argument("--ray-logs", default=None, metavar="HOW",
                   help="with --jobs ray: 'object' (the log travels to the worker as a Ray object) or 'shared' "
                        "(the data dir is on storage every node mounts at the same path) "
                        "($SOFASTSLAM_RAY_LOGS, default object)")  # fmt: skip


def _value(args: argparse.Namespace, dest: str, env: str) -> str | None:
    raw = getattr(args, dest, None)
    if raw is None:
        raw = os.environ.get(env) or None
    return None if raw is None else str(raw).strip()


def jobs_backend_from_args(args: argparse.Namespace) -> JobsBackend:
    """The :class:`JobsBackend` of the flags (flag, else variable, else default); ``ValueError`` naming
    the flag when a value is not one of the expected ones or Ray is chosen but not installed."""
    kind = _value(args, "jobs_backend", "SOFASTSLAM_JOBS") or "process"
    if kind not in JOB_BACKENDS:
        raise ValueError(f"--jobs ($SOFASTSLAM_JOBS): expected one of {', '.join(JOB_BACKENDS)}, got {kind!r}")
    address = _value(args, "ray_address", "SOFASTSLAM_RAY_ADDRESS") or None
    logs = _value(args, "ray_logs", "SOFASTSLAM_RAY_LOGS") or "object"
    if logs not in RAY_LOGS:
        raise ValueError(f"--ray-logs ($SOFASTSLAM_RAY_LOGS): expected one of {', '.join(RAY_LOGS)}, got {logs!r}")
    if kind != "ray":
        if getattr(args, "ray_address", None) is not None or getattr(args, "ray_logs", None) is not None:
            raise ValueError("--ray-address and --ray-logs: expected --jobs ray as well")
        return JobsBackend()
    if importlib.util.find_spec("ray") is None:
        raise ValueError(f"--jobs ray needs the ray package, an optional extra: {RAY_EXTRA}")
    return JobsBackend(kind="ray", ray_address=address, ray_logs=logs)
