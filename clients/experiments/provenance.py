"""Provenance of a sweep: software, sources, machine, and the command lines that reproduce it."""

from __future__ import annotations

import os
import platform
import subprocess
import time
from pathlib import Path
from typing import Any

from clients.experiments.plan import DIVERGENCE_RMSE_M, Experiment, plan_of

__all__ = ["software_version", "git_revision", "SOURCE_DIRS", "source_fingerprint", "machine_info", "experiment_meta"]


def software_version() -> str:
    try:
        from importlib.metadata import version

        return version("sofastslam")
    except Exception:  # not installed (running from a source tree)
        return "unknown"


def git_revision(cwd: Path | None = None) -> str:
    """``git describe --always --dirty`` of the source tree, or '' when not a git checkout."""
    here = cwd or Path(__file__).resolve().parent
    try:
        res = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--abbrev=12"],
            cwd=here, capture_output=True, text=True, timeout=10, check=False,
        )  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return ""
    return res.stdout.strip() if res.returncode == 0 else ""


#: Source files whose content determines the numbers (hashed into the metadata).
SOURCE_DIRS: tuple[str, ...] = ("estimators", "reference", "service/scoring.py", "clients/simulator.py", "clients/cmd_run.py")


def source_fingerprint(root: Path | None = None) -> dict[str, Any]:
    """SHA-256 over the code that computes the numbers, and which of those files git reports as changed."""
    import hashlib

    base = root or Path(__file__).resolve().parents[2]
    h = hashlib.sha256()
    files: list[Path] = []
    for entry in SOURCE_DIRS:
        p = base / entry
        files += sorted(p.rglob("*.py")) if p.is_dir() else ([p] if p.exists() else [])
    for f in files:
        h.update(str(f.relative_to(base)).encode() + b"\0" + f.read_bytes() + b"\0")
    changed: list[str] = []
    try:
        res = subprocess.run(["git", "status", "--porcelain", "--", *SOURCE_DIRS], cwd=base,
                             capture_output=True, text=True, timeout=10, check=False)  # fmt: skip
        changed = [line[3:] for line in res.stdout.splitlines() if line.strip()]
    except (OSError, subprocess.SubprocessError):
        pass
    return {"sha256": h.hexdigest(), "files": len(files), "uncommitted": changed}


def machine_info() -> dict[str, Any]:
    """Platform, CPU, core count, load and library versions (for the record of a timing)."""
    import numba
    import numpy as np
    import scipy

    info: dict[str, Any] = {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor() or "",
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "numba": numba.__version__,
    }
    try:
        info["cpu_model"] = next(
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        )
    except (OSError, StopIteration):
        pass
    try:
        info["load_average"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        pass
    return info


def _reproduce_command(exp: Experiment) -> str:
    """Shell commands that give one row directly (the first setting, seed and last estimator)."""
    import shlex

    st, seed, est = exp.settings[0], exp.seeds[0], exp.estimators[-1]
    sim = shlex.join(["sofastslam", "simulate", *st.scenario.simulate_args(seed), "-o", "log.mcap"])
    run = shlex.join(["sofastslam", "run", "log.mcap", "--estimator", est, "--particles", str(st.particles),
                      "--seed", str(seed), "--json"])  # fmt: skip
    return f"{sim} && {run}"


def experiment_meta(exp: Experiment, command: str, jobs: int) -> dict[str, Any]:
    """Provenance of a run of ``exp`` (completed with ``finished`` and ``wall_time_s`` afterwards)."""
    return {
        "experiment": exp.name,
        "command": command,
        "software_version": software_version(),
        "git": git_revision(),
        "sources": source_fingerprint(),
        "machine": machine_info(),
        "jobs": jobs,
        "seeds": list(exp.seeds),
        "estimators": list(exp.estimators),
        "settings": plan_of(exp)["settings"],
        "divergence_rmse_m": DIVERGENCE_RMSE_M,
        "reproduce_one_row": _reproduce_command(exp),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
