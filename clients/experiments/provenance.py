"""Provenance of a sweep: software, sources, machine, the commit, and the command lines that reproduce it.

:func:`git_state` is the commit of the source tree and whether it is dirty (tracked files changed, or
files git does not ignore left untracked, outside ``docs/`` and the sweep's own output folder); ``sofastslam
experiment`` refuses a dirty tree unless ``--allow-dirty``, which is then written into ``meta.json``
and ``results.md`` (docs/experiments.md, "Provenance")."""

from __future__ import annotations

import os
import platform
import subprocess
import time
from pathlib import Path
from typing import Any

from clients.experiments.plan import DIVERGENCE_RMSE_M, Experiment, plan_of

__all__ = ["software_version", "git_revision", "git_state", "dirty_error", "SOURCE_DIRS", "source_fingerprint", "machine_info", "experiment_meta"]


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


def _git(args: list[str], cwd: Path) -> str | None:
    try:
        res = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=10, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return res.stdout if res.returncode == 0 else None


#: Folders of the checkout that no sweep imports or reads (documentation and the published results, which
#: regenerating them rewrites): their changes do not make a tree dirty.
NOT_CODE: tuple[str, ...] = ("docs/",)


def git_state(root: Path | None = None, exclude: Path | None = None, allow_dirty: bool = False) -> dict[str, Any]:
    """The commit of the git checkout holding ``root`` (default: this package's source tree) and its changes.

    ``{"commit": full hash or "", "describe": git describe, "dirty": bool, "changed": [paths],
    "allow_dirty": allow_dirty}``; ``changed`` lists ``git status --porcelain`` paths (tracked changes and
    untracked files git does not ignore), those under ``exclude`` (the sweep's output folder) and under
    :data:`NOT_CODE` (``docs/``) left out.
    ``commit`` is "" (and ``dirty`` False) outside a git checkout, e.g. an installed package.
    """
    base = (root or Path(__file__).resolve().parents[2]).resolve()
    top = _git(["rev-parse", "--show-toplevel"], base)
    commit = _git(["rev-parse", "HEAD"], base)
    if top is None or commit is None:
        return {"commit": "", "describe": "", "dirty": False, "changed": [], "allow_dirty": allow_dirty}
    top_path = Path(top.strip())
    skip = None
    if exclude is not None:
        try:
            skip = Path(exclude).resolve().relative_to(top_path)
        except ValueError:  # the output folder is outside the checkout
            skip = None
    changed: list[str] = []
    for line in (_git(["status", "--porcelain", "--untracked-files=all"], top_path) or "").splitlines():
        path = line[3:].split(" -> ")[-1].strip().strip('"')
        if not path or path.startswith(NOT_CODE):
            continue
        if skip is not None and (Path(path) == skip or skip in Path(path).parents):
            continue
        changed.append(path)
    # the describe's "-dirty" follows the same rule as "dirty" (changes under NOT_CODE do not count)
    describe = git_revision(base).removesuffix("-dirty")
    describe += "-dirty" if changed and describe else ""
    return {"commit": commit.strip(), "describe": describe, "dirty": bool(changed), "changed": changed,
            "allow_dirty": allow_dirty}  # fmt: skip


def dirty_error(state: dict[str, Any]) -> str:
    """The refusal of a dirty tree: what changed (the first few paths) and the two ways on."""
    changed = state["changed"]
    shown = ", ".join(changed[:5]) + (f" and {len(changed) - 5} more" if len(changed) > 5 else "")
    return (f"the source tree at {state['commit'][:12]} has uncommitted changes ({shown}): results must come from "
            "a commit; commit (or stash) them, or pass --allow-dirty (written into meta.json and results.md)")


#: Source files whose content determines the numbers (hashed into the metadata).
SOURCE_DIRS: tuple[str, ...] = (
    "estimators", "reference", "service/scoring.py", "service/scoring_filter.py", "service/scoring_refs.py",
    "service/scoring_report.py", "service/scoring_figures.py", "service/score_types.py", "clients/simulator.py",
    "clients/cmd_run.py",
)
"""The code that computes a sweep's numbers (its SHA-256 goes into meta.json); a test checks every
``service/scor*.py`` module is listed."""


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


def experiment_meta(exp: Experiment, command: str, jobs: int, git: dict[str, Any] | None = None,
                    backend: dict[str, Any] | None = None) -> dict[str, Any]:
    """Provenance of a run of ``exp`` (completed with ``finished`` and ``wall_time_s`` afterwards).

    ``git``: :func:`git_state` (default: computed here); ``backend``: where the tasks ran (default the
    local pool of ``jobs`` processes)."""
    state = git if git is not None else git_state()
    return {
        "experiment": exp.name,
        "command": command,
        "software_version": software_version(),
        "git": state.get("describe", ""),
        "commit": state,
        "backend": backend or {"backend": "in-process" if jobs == 1 else "process-pool", "jobs": jobs},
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
