"""``runs.partial.jsonl``: every finished task of a sweep, written at once, so a stopped sweep resumes
(docs/experiments.md, "runs.partial.jsonl").

JSON lines: first ``{"kind": "plan", ...}`` (what determines the rows: :func:`plan.plan_of`, and the
command), then one line per finished task, flushed as it finishes: ``{"kind": "reference",
"scenario": {...}, "seed": S, "row": {...}}`` or ``{"kind": "run", "setting": NAME, "estimator": E,
"seed": S, "row": {...}}`` (``"lost": true`` when its worker died: run again on resume). Non-finite
numbers are written as Python's ``json`` writes them (``NaN``, ``Infinity``) so that a row read back
is the row written, NaN distinct from a missing value. A last line cut short (the driver was killed
while writing) is dropped on resume; any other bad line is an error naming it.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from clients.experiments.plan import Experiment, ReferenceTask, Row, Scenario, Task, build_tasks, plan_of

__all__ = ["PartialResults", "encode_row", "decode_row", "PARTIAL_NAME"]

log = logging.getLogger(__name__)

PARTIAL_NAME = "runs.partial.jsonl"
FORMAT = 1


def _plain(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    item = getattr(v, "item", None)  # numpy scalars
    if item is not None and not isinstance(v, (str, bytes)) and getattr(v, "shape", None) == ():
        return item()
    return v


def encode_row(row: Row) -> str:
    """One row as JSON text (numpy scalars as Python numbers, NaN kept)."""
    return json.dumps(_plain(row), allow_nan=True, separators=(",", ":"))


def decode_row(text: str) -> Row:
    out = json.loads(text)
    if not isinstance(out, dict):
        raise ValueError(f"expected a JSON object, got {type(out).__name__}")
    return out


def _record(task: Task, row: Row, lost: bool) -> dict[str, Any]:
    if isinstance(task, ReferenceTask):
        rec: dict[str, Any] = {"kind": "reference", "scenario": asdict(task.scenario), "seed": task.seed}
    else:
        rec = {"kind": "run", "setting": task.setting.name, "estimator": task.estimator, "seed": task.seed}
    rec["row"] = row
    if lost:
        rec["lost"] = True
    return rec


def _key(rec: dict[str, Any]) -> tuple[Any, ...]:
    if rec["kind"] == "reference":
        return ("reference", Scenario(**rec["scenario"]), int(rec["seed"]))
    if rec["kind"] == "run":
        return ("run", str(rec["setting"]), str(rec["estimator"]), int(rec["seed"]))
    raise ValueError(f"unknown record kind {rec.get('kind')!r}")


class PartialResults:
    """The partial-results file of one sweep, open for appending (use :meth:`start` or :meth:`resume`)."""

    def __init__(self, path: Path, header: dict[str, Any], done: dict[tuple[Any, ...], Row]) -> None:
        self.path = path
        self.header = header
        #: rows of the tasks finished before this invocation, by task key (lost tasks excluded)
        self.done = done
        self.written = 0
        self._f = open(path, "a", encoding="utf-8")

    @staticmethod
    def finished_tasks(path: Path) -> int:
        """How many finished tasks ``path`` holds (0 if it does not exist or holds only its header)."""
        if not path.exists():
            return 0
        with open(path, encoding="utf-8") as f:
            return max(sum(1 for line in f if line.strip()) - 1, 0)

    @classmethod
    def start(cls, path: Path, exp: Experiment, command: str) -> PartialResults:
        """A new file for ``exp`` (replacing ``path``): the plan line only."""
        header = {"kind": "plan", "format": FORMAT, "plan": plan_of(exp), "command": command,
                  "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}  # fmt: skip
        _write_atomic(path, [json.dumps(header)])
        return cls(path, header, {})

    @classmethod
    def resume(cls, path: Path, exp: Experiment) -> PartialResults:
        """Reopen ``path`` for ``exp``: its finished rows in :attr:`done`; the file rewritten without a cut-off
        last line or lost tasks. ``ValueError`` if it is missing, unreadable or from another sweep."""
        if not path.exists():
            raise ValueError(f"--resume: no {path} (a finished sweep removes it: its rows are in runs.csv)")
        lines = path.read_text(encoding="utf-8").splitlines()
        if not lines:
            raise ValueError(f"--resume: {path} is empty; expected its plan line first")
        header = _parse(lines[0], path, 1)
        if header.get("kind") != "plan" or header.get("format") != FORMAT:
            raise ValueError(f"--resume: {path} line 1: expected the plan line of format {FORMAT}, got {lines[0][:80]!r}")
        want, have = plan_of(exp), header.get("plan")
        if have != want:
            diff = sorted(k for k in set(want) | set(have or {}) if (have or {}).get(k) != want.get(k))
            raise ValueError(f"--resume: {path} is from another sweep ({', '.join(diff)} differ); "
                             f"resume with its flags: {header.get('command', '?')} --resume")  # fmt: skip
        known = {t.key for t in build_tasks(exp)}
        done: dict[tuple[Any, ...], Row] = {}
        keep = [lines[0]]
        for i, line in enumerate(lines[1:], start=2):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                key = _key(rec)
                row = rec["row"]
            except (ValueError, KeyError, TypeError) as exc:
                if i == len(lines):  # cut short while being written
                    log.warning("%s: dropping its last line, cut short (%s)", path, exc)
                    continue
                raise ValueError(f"--resume: {path} line {i}: expected a finished task, got {line[:80]!r} ({exc})") from None
            if key not in known:
                raise ValueError(f"--resume: {path} line {i}: task {key} is not in this sweep")
            if rec.get("lost"):
                continue  # its worker died: run it again
            done[key] = row
            keep.append(line)
        _write_atomic(path, keep)
        return cls(path, header, done)

    def record(self, task: Task, row: Row, lost: bool = False) -> None:
        """Append one finished task and flush it to the OS (a Ctrl-C or a killed driver keeps it)."""
        self._f.write(json.dumps(_plain(_record(task, row, lost)), allow_nan=True) + "\n")
        self._f.flush()
        self.written += 1

    def close(self) -> None:
        self._f.close()

    def remove(self) -> None:
        self.close()
        self.path.unlink(missing_ok=True)


def _parse(line: str, path: Path, n: int) -> dict[str, Any]:
    try:
        rec = json.loads(line)
    except ValueError as exc:
        raise ValueError(f"--resume: {path} line {n}: not JSON ({exc})") from None
    if not isinstance(rec, dict):
        raise ValueError(f"--resume: {path} line {n}: expected a JSON object")
    return rec


def _write_atomic(path: Path, lines: list[str]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write("".join(x + "\n" for x in lines))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
