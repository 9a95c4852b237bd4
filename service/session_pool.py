"""A small pool of worker threads shared by the sessions of a :class:`~service.manager.SessionManager`.

With ``SessionOptions.worker_threads = N > 0`` the manager's sessions do not own a thread each:
their worker passes (:meth:`service.session_worker.SessionWorker._step`: one batch of at most 64
inputs, commands, outputs) run on ``N`` threads. A session is in one of four states: parked
(waiting for input or for its own timer: a reorder window, the map period), ready (queued for a
thread), running, or running and woken again meanwhile (it goes back to the end of the ready
queue after its pass, so sessions take turns batch by batch). Its input queue's ``wake.set()``
(:class:`PoolWake`) makes a parked session ready; nothing else changes for producers
(:mod:`service.session_inputs`). At real time this trades a thread wake-up and a GIL hand-over
per robot message for a queue operation: the cost that grows with the number of robots on a
small machine (docs/live-performance.md).

What a pool gives up: one session's pass delays the others queued behind it on the same
thread (one batch at a time, round-robin), so at most ``N`` slow passes (a large estimator's
batch, a checkpoint) run at once; ``worker_threads = 0`` keeps a thread per session.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
import threading
import time
from collections import deque
from typing import Any

__all__ = ["WorkerPool", "PoolWake"]

log = logging.getLogger(__name__)

_PARKED, _READY, _RUNNING, _AGAIN, _DONE = range(5)
#: ready sessions per running thread beyond which another thread is woken
_BACKLOG_PER_THREAD = 4


class PoolWake:
    """The ``wake`` of a pooled session's input queue: ``set()`` makes the session ready."""

    __slots__ = ("_pool", "_job")

    def __init__(self, pool: "WorkerPool", job: Any) -> None:
        self._pool = pool
        self._job = job

    def set(self) -> None:
        self._pool.wake(self._job)

    def set_urgent(self) -> None:
        """Make the session ready ahead of the others (it holds an observation epoch)."""
        self._pool.wake(self._job, urgent=True)


class _Slot:
    """A session's scheduling state in the pool (guarded by the pool's lock)."""

    __slots__ = ("state", "token", "urgent")

    def __init__(self) -> None:
        self.state = _PARKED
        self.token = 0  # bumped whenever the session is parked: older timers are void
        self.urgent = False  # an observation arrived since it was queued: it goes ahead


class WorkerPool:
    """``threads`` worker threads running the passes of the sessions added to it (see the module docstring)."""

    def __init__(self, threads: int, name: str = "sessions") -> None:
        if threads < 1:
            raise ValueError(f"WorkerPool: expected at least 1 thread, got {threads}")
        self._cond = threading.Condition(threading.Lock())
        self._ready: deque[Any] = deque()
        self._urgent: deque[Any] = deque()  # ready sessions woken by an observation, taken first
        self._timers: list[tuple[float, int, int, Any]] = []  # (due, order, token, job)
        self._order = itertools.count()
        self._closed = False
        self._running = 0  # threads running a pass
        self._timer_waiter = False  # an idle thread waits for the first timer; the others until notified
        self._threads = [threading.Thread(target=self._loop, name=f"{name}:{i}", daemon=True) for i in range(threads)]
        for t in self._threads:
            t.start()

    @property
    def size(self) -> int:
        return len(self._threads)

    def add(self, job: Any) -> PoolWake:
        """Take ``job`` (a session worker with ``_step() -> bool`` (True: finished),
        ``_next_timeout() -> float | None``, ``_has_work() -> bool``, ``_in`` (its input queue)
        and ``_finish_worker()``); it runs a first pass at once. Returns its wake."""
        job._pool_slot = _Slot()
        wake = PoolWake(self, job)
        job._in.wake = wake
        self.wake(job)
        return wake

    def wake(self, job: Any, urgent: bool = False) -> None:
        """Make ``job`` ready (a running one runs again after its pass); ``urgent`` (an observation
        epoch arrived) puts it ahead of the sessions queued without one."""
        slot = job._pool_slot
        with self._cond:
            state = slot.state
            if state == _PARKED:
                slot.state = _READY
                job._in.sleeping = False
                if urgent:
                    slot.urgent = True
                    self._urgent.append(job)
                else:
                    self._ready.append(job)
                # a busy thread takes it after its pass: another is woken only when none runs or
                # the ready queue grows (a slow pass), so a wake costs one thread switch at most
                if self._running == 0 or len(self._ready) + len(self._urgent) > _BACKLOG_PER_THREAD * self._running:
                    self._cond.notify()
            elif state == _RUNNING or state == _AGAIN:
                # an urgent wake of a running session needs no extra pass: its input is queued, so the pass's
                # end finds work and queues it again, ahead
                if urgent:
                    slot.urgent = True
                else:
                    slot.state = _AGAIN
            elif urgent and state == _READY and not slot.urgent:
                slot.urgent = True
                self._ready.remove(job)
                self._urgent.append(job)

    def close(self, timeout: float = 10.0) -> None:
        """Stop the threads once no session is ready (the sessions are closed first)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        deadline = time.monotonic() + timeout
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))

    # ------------------------------------------------------------------ threads
    def _next_job(self) -> Any | None:
        with self._cond:
            while True:
                now = time.monotonic()
                timers = self._timers
                while timers and timers[0][0] <= now:
                    _due, _o, token, job = heapq.heappop(timers)
                    slot = job._pool_slot
                    if slot.token == token and slot.state == _PARKED:
                        slot.state = _READY
                        job._in.sleeping = False
                        self._ready.append(job)
                if self._urgent or self._ready:
                    job = self._urgent.popleft() if self._urgent else self._ready.popleft()
                    job._pool_slot.state = _RUNNING
                    job._pool_slot.urgent = False
                    self._running += 1
                    return job
                if self._closed:
                    return None
                if timers and not self._timer_waiter:  # this thread keeps the timers
                    self._timer_waiter = True
                    try:
                        self._cond.wait(timers[0][0] - now)
                    finally:
                        self._timer_waiter = False
                else:
                    self._cond.wait()

    def _loop(self) -> None:
        while True:
            job = self._next_job()
            if job is None:
                return
            try:
                finished = job._step()
            except BaseException:  # noqa: BLE001 - _step catches its own errors; never lose the thread
                log.exception("session pool: a worker pass failed")
                finished = False
            if finished:
                with self._cond:
                    self._running -= 1
                    job._pool_slot.state = _DONE
                job._finish_worker()
                continue
            timeout = None if job._has_work() else job._next_timeout()
            self._park(job, timeout)

    def _park(self, job: Any, timeout: float | None) -> None:
        slot, inq = job._pool_slot, job._in
        with self._cond:
            self._running -= 1
            if slot.state != _AGAIN and not job._has_work():
                slot.state = _PARKED
                slot.urgent = False
                slot.token += 1
                due = math.inf if timeout is None else time.monotonic() + timeout
                inq.wake_by = due
                inq.sleeping = True
                # re-check after sleeping is set: a producer that saw it unset did not wake us
                if not job._has_work():
                    if timeout is not None:
                        first = not self._timers or due < self._timers[0][0]
                        heapq.heappush(self._timers, (due, next(self._order), slot.token, job))
                        if first and self._timer_waiter:  # it waits for a later timer: look again
                            self._cond.notify_all()
                    return
                inq.sleeping = False
            # more work: back to the end of the ready queue (ahead if an observation came meanwhile),
            # taken next by this thread (no other thread is woken for it: two threads trading one busy
            # session would trade the GIL)
            slot.state = _READY
            (self._urgent if slot.urgent else self._ready).append(job)
