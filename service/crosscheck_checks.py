"""The live cross-check's checks and child processes (split from ``service/crosscheck_host.py`` by job).

:class:`ChildProcess` is one supervised child (``python -m service.crosscheck_proc reference|check``,
restarted at most once a second after it dies); :class:`CheckDispatcher` is the part of
:class:`~service.crosscheck_host.CrosscheckHost` that schedules and runs the batch checks: one request
slot per session (a newer request replaces a stale one), periodic checks predicted to outrun their
period skipped, the recording snapshotted for each check, the report published, then an idle of
``cpu_s * (1 / cpu - 1)`` (the CPU bound). See docs/crosscheck-live.md.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable

from . import foxglove_live
from .crosscheck_tap import CrosscheckTap
from .messages_crosscheck import CrosscheckReport
from .recorder_proc import RecorderError, WriterProcess

__all__ = ["ChildProcess", "CheckDispatcher", "PROC_COMMAND"]

log = logging.getLogger("service.crosscheck_host")

PROC_COMMAND = (sys.executable, "-m", "service.crosscheck_proc")


class ChildProcess:
    """One supervised child process (``role`` reference or check), started on first use."""

    def __init__(self, role: str, on_note: Any, command: tuple[str, ...]) -> None:
        self.role = role
        self._on_note = on_note
        self._command = command
        self.proc: WriterProcess | None = None
        self.restarts = 0
        self._next_start = 0.0
        self._lock = threading.Lock()
        self.generation = 0

    def get(self) -> WriterProcess | None:
        """The live process, (re)started if it is gone (at most once a second); None while it cannot start."""
        with self._lock:
            p = self.proc
            if p is not None and not p.dead:
                return p
            now = time.monotonic()
            if now < self._next_start:
                return None
            self._next_start = now + 1.0
            if p is not None:
                self.restarts += 1
                log.warning("cross-check: %s; restarting it", p.why)
            try:
                self.proc = WriterProcess(self._on_note, lambda _p: None, command=(*self._command, self.role),
                                          start_timeout=60.0, name=f"cross-check {self.role}")
            except RecorderError as exc:
                log.error("cross-check: %s", exc)
                self.proc = None
                return None
            self.generation += 1
            return self.proc

    @property
    def pid(self) -> int | None:
        p = self.proc
        return None if p is None or p.dead else p.pid

    def close(self) -> None:
        with self._lock:
            p, self.proc = self.proc, None
        if p is not None and not p.dead:
            try:
                p.send(("exit", 0))
            except RecorderError:
                pass
            p.wait(5.0)


class CheckDispatcher:
    """The checks of :class:`~service.crosscheck_host.CrosscheckHost` (its base; see the module doc)."""

    every_s: float
    cpu: float
    check: ChildProcess
    _lock: threading.Lock
    _wake: threading.Condition
    _stop: threading.Event
    _requests: deque[tuple[CrosscheckTap, bool]]
    _tmp: Path
    _events: Any
    busy_s: float
    idle_s: float
    running: str | None
    _put: Callable[[str, bytes], None]  # the host's Zenoh put

    def _schedule(self, tap: CrosscheckTap) -> None:
        if self.every_s <= 0 or tap.last_stamp is None or tap.closed:
            return
        period = int(self.every_s * 1e9)
        if tap.next_due is None:
            tap.next_due = (tap.first_stamp or 0) + period
        if tap.last_stamp >= tap.next_due:
            tap.next_due += period * (1 + (tap.last_stamp - tap.next_due) // period)
            self._enqueue(tap, periodic=True)

    def _enqueue(self, tap: CrosscheckTap, *, periodic: bool) -> None:
        with self._lock:
            tap.c["checks_requested"] += 1
            for i, (t, p) in enumerate(self._requests):
                if t is tap:
                    tap.c["requests_dropped"] += 1
                    self._requests[i] = (tap, p and periodic)  # a request by hand is never skipped
                    return
            self._requests.append((tap, periodic))
            tap.pending = True
            self._wake.notify_all()

    def _check_loop(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                while not self._requests and not self._stop.is_set():
                    self._wake.wait(0.5)
                if self._stop.is_set():
                    return
                tap, periodic = self._requests.popleft()
            try:
                idle = self._run_check(tap, periodic)
            except Exception:  # noqa: BLE001 - the dispatcher never ends
                log.exception("robot %s: cross-check dispatch failed", tap.robot_id)
                idle = 1.0
            finally:
                with self._lock:
                    tap.pending = any(t is tap for t, _p in self._requests)
            self._stop.wait(idle)

    def _run_check(self, tap: CrosscheckTap, periodic: bool) -> float:
        """One check; returns the seconds to idle after it (the CPU bound)."""
        if tap.closed:
            return 0.0
        if periodic and tap.last_check_s is not None and self.every_s > 0:
            grown = tap.seen / max(1, tap.last_check_inputs)
            if tap.last_check_s * grown > self.every_s:
                tap.c["checks_skipped"] += 1
                return 0.0
        proc = self.check.get()
        if proc is None:
            self._requeue(tap, periodic, "the check process is not running")
            return 1.0
        inputs = tap.seen
        paths = self._snapshot(tap, f"check-{tap.key}-{tap.check_index}")
        request = {"robot_id": tap.robot_id, "check_index": tap.check_index, "paths": [str(p) for p in paths]}
        t0 = time.monotonic()
        self.running = tap.robot_id
        try:
            data = proc.call(("check", request), max(600.0, 10 * self.every_s))
        except RecorderError as exc:
            tap.c["checks_failed"] += 1
            tap.last_error = str(exc)
            if proc.dead:  # SIGKILL, crash: ask again once the worker is back
                log.warning("robot %s: cross-check lost (%s); asking again", tap.robot_id, exc)
                self._requeue(tap, periodic, str(exc))
            return 1.0
        finally:
            self.running = None
            paths[-1].unlink(missing_ok=True)
        report = CrosscheckReport.model_validate_json(data)
        wall = time.monotonic() - t0
        tap.last_check_s, tap.last_check_inputs = wall, max(1, inputs)
        self._on_report(tap, report, data)
        busy = report.cpu_s if report.cpu_s is not None else wall
        idle = busy * (1.0 / self.cpu - 1.0)
        self.busy_s += busy
        self.idle_s += idle
        return idle

    def _requeue(self, tap: CrosscheckTap, periodic: bool, why: str) -> None:
        with self._lock:
            if not any(t is tap for t, _p in self._requests):
                self._requests.appendleft((tap, periodic))
                tap.pending = True

    def _snapshot(self, tap: CrosscheckTap, name: str) -> list[Path]:
        """The session's recording so far: earlier files (after a writer restart) and a finished snapshot of the current one."""
        rec = None if tap.session is None else tap.session.recorder
        if rec is None:
            raise RecorderError(f"robot {tap.robot_id}: the session is not recording")
        self._tmp.mkdir(parents=True, exist_ok=True)
        dest = self._tmp / f"{name}.mcap"
        rec.snapshot(dest, 30.0)
        return [p for p in rec.paths[:-1] if p.exists()] + [dest]

    def _on_report(self, tap: CrosscheckTap, report: CrosscheckReport, data: bytes) -> None:
        prev = tap.verdict
        tap.reports.append(report)
        tap.check_index = report.check_index + 1
        tap.c["checks_run"] += 1
        tap.last_error = None
        rec = None if tap.session is None else tap.session.recorder
        if rec is not None:
            try:
                rec.write_crosscheck(report.stamp_ns, data)
            except RecorderError:
                pass
        foxglove_live.write_crosscheck(tap.robot_id, report.stamp_ns, data)  # never raises
        self._put(f"sofastslam/slam/{tap.robot_id}/crosscheck", data)
        if report.verdict != prev:
            f = report.filter_vs_smoother
            self._events.emit(
                tap.robot_id, "crosscheck_verdict",
                f"robot {tap.robot_id}: cross-check verdict {report.verdict}"
                + (f" (was {prev})" if prev is not None else "") + (f": {'; '.join(report.reasons)}" if report.reasons else ""),
                reason=report.verdict, previous=prev, check_index=report.check_index,
                position_rmse_m=f.position_rmse_m, stamp_ns=report.stamp_ns,
            )

