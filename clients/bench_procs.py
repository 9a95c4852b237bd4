"""CPU seconds and children of a process from Linux ``/proc`` (``sofastslam bench-service``).

Hand-written rather than ``psutil`` (not a dependency of the project): three fields of
``/proc/<pid>/stat`` are all the benchmark needs; every function answers None or empty where
``/proc`` is unavailable.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["stat_fields", "proc_cpu_s", "child_pids", "descendant_pids", "process_kind", "tree_cpu_by_kind", "cpu_delta", "cores"]


def stat_fields(pid: int | str) -> list[str] | None:
    """The fields of ``/proc/<pid>/stat`` after the command name (state first), None when unavailable."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def proc_cpu_s(pid: int | None) -> float | None:
    """User + system CPU seconds of process ``pid`` (Linux /proc), None when unavailable."""
    fields = None if pid is None else stat_fields(pid)
    try:
        return None if fields is None else (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (IndexError, ValueError):
        return None


def child_pids(pid: int | None) -> list[int]:
    """Direct children of ``pid`` (Linux /proc; empty when unavailable): the service's MCAP writer."""
    if pid is None:
        return []
    out = []
    for p in Path("/proc").iterdir():
        fields = stat_fields(p.name) if p.name.isdigit() else None
        if fields is not None and len(fields) > 1 and fields[1] == str(pid):
            out.append(int(p.name))
    return out


def descendant_pids(pid: int | None) -> list[int]:
    """Every descendant of ``pid`` (children, their children, ...; Linux /proc): a sharded service's
    shards and each shard's MCAP writer. One pass over /proc."""
    if pid is None:
        return []
    kids: dict[str, list[int]] = {}
    for p in Path("/proc").iterdir():
        fields = stat_fields(p.name) if p.name.isdigit() else None
        if fields is not None and len(fields) > 1:
            kids.setdefault(fields[1], []).append(int(p.name))
    out: list[int] = []
    todo = [pid]
    while todo:
        for k in kids.get(str(todo.pop()), []):
            out.append(k)
            todo.append(k)
    return out


def process_kind(pid: int) -> str:
    """What a service process is, from its command line: ``shard`` (service.shard_proc), ``writer`` (the
    MCAP writer, service.recorder_writer), ``crosscheck`` (service.crosscheck_proc), ``service``
    (service.ingest, serve, clients.bench_fleet) or ``other``."""
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
    except OSError:
        return "other"
    if b"service.shard_proc" in cmd:
        return "shard"
    if b"service.recorder_writer" in cmd:
        return "writer"
    if b"service.crosscheck_proc" in cmd:
        return "crosscheck"
    if b"service.ingest" in cmd or b"sofastslam" in cmd or b"clients.bench_fleet" in cmd:
        return "service"
    return "other"


def tree_cpu_by_kind(pid: int | None) -> dict[str, float] | None:
    """CPU seconds of ``pid`` and every descendant, summed per :func:`process_kind` (the root counts as
    ``service``); None when ``pid`` is None or gone."""
    if pid is None:
        return None
    root = proc_cpu_s(pid)
    if root is None:
        return None
    out = {"service": root}
    for k in descendant_pids(pid):
        c = proc_cpu_s(k)
        if c is not None:
            kind = process_kind(k)
            out[kind] = out.get(kind, 0.0) + c
    return out


def cpu_delta(a: dict[str, float] | None, b: dict[str, float] | None) -> dict[str, float] | None:
    """CPU seconds per process kind between two :func:`clients.bench_procs.tree_cpu_by_kind` readings (a
    process that ended in between drops out of both: its share is lost, not negative)."""
    if a is None or b is None:
        return None
    return {k: max(0.0, b[k] - a.get(k, 0.0)) for k in b}


def cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1
