"""The rows of the complete seeds of a sweep still running (or stopped), read from ``runs.partial.jsonl``.

``sofastslam experiment ... --report-partial`` (docs/experiments.md): reads the file without writing it (a
running sweep keeps appending to it, and ``--resume`` continues it later), checks that it is the plan of
the given flags, and keeps only the seeds whose every task has finished, so paired comparisons stay paired.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from clients.experiments.partial import FORMAT
from clients.experiments.plan import Experiment, ReferenceTask, Row, build_tasks, plan_of

__all__ = ["complete_seed_rows"]

log = logging.getLogger(__name__)


def complete_seed_rows(path: Path, exp: Experiment) -> tuple[list[Row], dict[tuple[Any, int], Row], list[int], dict[str, Any]]:
    """``(run rows, reference rows by (scenario, seed), complete seeds, the plan line)`` of ``path`` for ``exp``.

    ``ValueError`` when the file is missing, from another plan, or holds no complete seed."""
    if not path.exists():
        raise ValueError(f"--report-partial: no {path}; expected the partial results of a running or stopped sweep")
    lines = path.read_text(encoding="utf-8").splitlines()
    header = json.loads(lines[0]) if lines else {}
    if header.get("kind") != "plan" or header.get("format") != FORMAT:
        raise ValueError(f"--report-partial: {path} line 1: expected the plan line of format {FORMAT}")
    if header.get("plan") != plan_of(exp):
        raise ValueError(f"--report-partial: {path} is from another sweep; give its flags: {header.get('command', '?')}")
    done: dict[tuple[Any, ...], Row] = {}
    for i, line in enumerate(lines[1:], start=2):
        try:
            rec = json.loads(line)
        except ValueError:
            if i == len(lines):  # being written
                continue
            raise ValueError(f"--report-partial: {path} line {i}: not JSON") from None
        if rec.get("lost"):
            continue
        if rec["kind"] == "run":
            done[("run", str(rec["setting"]), str(rec["estimator"]), int(rec["seed"]))] = rec["row"]
        else:
            done[("reference", json.dumps(rec["scenario"], sort_keys=True), int(rec["seed"]))] = rec["row"]
    tasks = build_tasks(exp)

    def key(t: Any) -> tuple[Any, ...]:
        if isinstance(t, ReferenceTask):
            from dataclasses import asdict

            return ("reference", json.dumps(asdict(t.scenario), sort_keys=True), t.seed)
        return t.key

    seeds = [s for s in exp.seeds if all(key(t) in done for t in tasks if t.seed == s)]
    if not seeds:
        raise ValueError(f"--report-partial: {path} holds no seed whose every task has finished")
    runs = [done[t.key] for t in tasks if t.seed in seeds and not isinstance(t, ReferenceTask)]
    refs = {(t.scenario, t.seed): done[key(t)] for t in tasks if t.seed in seeds and isinstance(t, ReferenceTask)}
    log.info("%s: %d complete seeds of %d", path, len(seeds), len(exp.seeds))
    return runs, refs, seeds, header
