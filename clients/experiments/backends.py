"""Execution backends: where a sweep's tasks run, behind one small interface.

A backend is anything with ``run(tasks) -> generator of (task, row)``: it yields each task's row as
soon as it is finished, in any order, pulls tasks from ``tasks`` only as it has room for them
(bounded in flight, never all submitted up front), and when the caller stops iterating (a
``KeyboardInterrupt`` raised in the caller or inside ``run``, or the iterator closed) it stops at
once, without waiting for the tasks in flight (docs/experiments.md, "The backend interface"):

- :class:`InProcessBackend`: one task after another in this process (``--jobs 1``, timing);
- :class:`ProcessPoolBackend`: a pool of ``spawn`` worker processes (``concurrent.futures``).
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
from collections.abc import Generator, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from typing import Protocol

from clients.experiments.plan import Row, Task
from clients.experiments.tasks import execute, lost_row

__all__ = ["Backend", "InProcessBackend", "ProcessPoolBackend", "make_backend", "LOST"]

log = logging.getLogger(__name__)

#: Key set (``True``) in the row of a task whose worker died: the task is run again on ``--resume``.
LOST = "_lost"


class Backend(Protocol):
    """Runs tasks; yields ``(task, row)`` as each finishes; stops at once when the caller stops."""

    name: str

    def run(self, tasks: Iterable[Task]) -> Generator[tuple[Task, Row], None, None]: ...


class InProcessBackend:
    """Each task in this process, in order (no pickling; the wall times see no other run)."""

    name = "in-process"

    def run(self, tasks: Iterable[Task]) -> Generator[tuple[Task, Row], None, None]:
        for t in tasks:
            yield t, execute(t)


def _ignore_sigint() -> None:
    """Worker initializer: Ctrl-C in a terminal reaches the whole process group; only the driver acts on it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    """SIGINT ignored here for a moment (main thread only), around the stopping of the workers: a second
    Ctrl-C cannot cut it short."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old if old is not None else signal.default_int_handler)


@contextlib.contextmanager
def _sigint_deferred() -> Iterator[None]:
    """SIGINT blocked in the main thread for a moment, around a submit that may start a worker: the worker
    inherits the blocked mask (it survives fork and exec) until its initializer ignores SIGINT, so a
    terminal's Ctrl-C cannot hit one that is still importing. A Ctrl-C that arrives meanwhile is not lost,
    as an ignored one would be: it stays pending and is handled when the mask is restored (the pool's own
    threads are started inside the first such window, so they block it too)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


class ProcessPoolBackend:
    """``jobs`` spawned worker processes; at most ``max_in_flight`` tasks submitted at a time.

    A worker that dies (killed, out of memory) breaks a ``concurrent.futures`` pool: the tasks in
    flight get a failed row marked :data:`LOST` (run again on ``--resume``) and a new pool takes the
    rest. Stopping terminates the workers instead of waiting for their tasks: Python 3.11's executor
    has no public call for that (``terminate_workers`` arrived in 3.14), so it is used when present
    and the executor's process table otherwise.
    """

    name = "process-pool"

    def __init__(self, jobs: int, max_in_flight: int | None = None) -> None:
        if jobs < 1:
            raise ValueError(f"jobs must be >= 1, got {jobs}")
        self.jobs = int(jobs)
        self.max_in_flight = int(max_in_flight or 2 * jobs)
        if self.max_in_flight < 1:
            raise ValueError(f"max_in_flight must be >= 1, got {max_in_flight}")

    def _pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(max_workers=self.jobs, mp_context=get_context("spawn"), initializer=_ignore_sigint)

    def run(self, tasks: Iterable[Task]) -> Generator[tuple[Task, Row], None, None]:
        it = iter(tasks)
        pool = self._pool()
        pending: dict[Future[Row], Task] = {}
        finished = False
        try:
            while True:
                while len(pending) < self.max_in_flight:
                    t = next(it, None)
                    if t is None:
                        break
                    # every submit may start a worker (3.11's pool spawns them on demand): SIGINT deferred, not lost
                    with _sigint_deferred():
                        try:
                            pending[pool.submit(execute, t)] = t
                        except BrokenProcessPool:
                            pool = self._replace(pool)
                            pending[pool.submit(execute, t)] = t
                if not pending:
                    break
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                broken = False
                for fut in done:
                    t = pending.pop(fut)
                    try:
                        row = fut.result()
                    except Exception as exc:  # the worker died (killed, out of memory): recorded, not fatal
                        log.error("task %s lost its worker: %s", t, exc)
                        broken = broken or isinstance(exc, BrokenProcessPool)
                        row = lost_row(t, exc)
                        row[LOST] = True
                    yield t, row
                if broken and not pending:
                    pool = self._replace(pool)
            finished = True
        finally:
            if finished:
                pool.shutdown(wait=True)
            else:
                _stop_now(pool)

    def _replace(self, pool: ProcessPoolExecutor) -> ProcessPoolExecutor:
        log.warning("worker pool broken; starting a new one for the remaining tasks")
        _stop_now(pool)
        return self._pool()


def _stop_now(pool: ProcessPoolExecutor, join_s: float = 1.0) -> None:
    """Cancel what is queued and end the workers now (SIGTERM, then SIGKILL for one that lingers)."""
    with _sigint_ignored():
        _terminate(pool, join_s)


def _terminate(pool: ProcessPoolExecutor, join_s: float) -> None:
    procs = list((getattr(pool, "_processes", None) or {}).values())
    terminate = getattr(pool, "terminate_workers", None)
    if terminate is not None:  # Python >= 3.14: cancels, shuts down and terminates
        terminate()
    else:
        pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            if p.is_alive():
                p.terminate()
    for p in procs:
        p.join(join_s)
        if p.is_alive():
            p.kill()
            p.join(join_s)


def make_backend(jobs: int) -> Backend:
    """``jobs == 1``: this process; more: a process pool of ``jobs`` workers."""
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    return InProcessBackend() if jobs == 1 else ProcessPoolBackend(jobs)
