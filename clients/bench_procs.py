"""CPU seconds and children of a process from Linux ``/proc`` (``sofastslam bench-service``).

Hand-written rather than ``psutil`` (not a dependency of the project): three fields of
``/proc/<pid>/stat`` are all the benchmark needs; every function answers None or empty where
``/proc`` is unavailable.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["stat_fields", "proc_cpu_s", "child_pids", "cores"]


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


def cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1
