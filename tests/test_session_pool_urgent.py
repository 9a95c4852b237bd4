"""The worker pool takes a session woken by an observation epoch ahead of those queued without one.

service/session_pool.py: ``PoolWake.set_urgent()`` (what a session's input queue calls when a sample
may hold an observation epoch) puts the session at the head of the ready sessions, also when it was
already queued or running; ``set()`` keeps the queue's order. Fake jobs record the order in which
one pool thread runs their passes while a first job holds the thread.
"""

from __future__ import annotations

import threading
from typing import Any

from service.session_pool import PoolWake, WorkerPool, _Slot

WAIT = 30.0


class _Inputs:
    def __init__(self) -> None:
        self.wake: Any = None
        self.sleeping = False
        self.wake_by = 0.0


class _Job:
    """One pass per wake; records its name in ``order`` when the pass runs."""

    def __init__(self, name: str, order: list[str], gate: threading.Event | None = None) -> None:
        self.name = name
        self._in = _Inputs()
        self._order = order
        self._gate = gate
        self.entered = threading.Event()

    def _step(self) -> bool:
        self.entered.set()
        if self._gate is not None:
            assert self._gate.wait(WAIT)
            self._gate = None
        self._order.append(self.name)
        return False

    def _has_work(self) -> bool:
        return False

    def _next_timeout(self) -> float | None:
        return None

    def _finish_worker(self) -> None:
        pass


def _run(wakes: list[tuple[str, bool]]) -> list[str]:
    """A pool of one thread held by job ``hold``; then ``wakes`` (name, urgent) in this order; the
    order in which the woken jobs' passes ran once the thread is released."""
    order: list[str] = []
    gate = threading.Event()
    pool = WorkerPool(1)
    try:
        hold = _Job("hold", order, gate)
        pool.add(hold)
        assert hold.entered.wait(WAIT)
        jobs: dict[str, _Job] = {}
        for name, urgent in wakes:
            job = jobs.get(name)
            if job is None:  # attached as pool.add does, without its first wake
                job = jobs[name] = _Job(name, order)
                job._pool_slot = _Slot()
                job._in.wake = PoolWake(pool, job)
            (job._in.wake.set_urgent if urgent else job._in.wake.set)()
        gate.set()
        deadline = threading.Event()
        for _ in range(int(WAIT / 0.01)):
            if len(order) >= 1 + len(jobs):
                break
            deadline.wait(0.01)
        return order[1:]
    finally:
        gate.set()
        pool.close()


def test_set_keeps_the_order_of_the_ready_queue() -> None:
    assert _run([("a", False), ("b", False), ("c", False)]) == ["a", "b", "c"]


def test_an_urgent_wake_goes_ahead_of_the_queued_sessions() -> None:
    assert _run([("a", False), ("b", False), ("c", True)]) == ["c", "a", "b"]


def test_an_urgent_wake_of_a_queued_session_moves_it_ahead() -> None:
    assert _run([("a", False), ("b", False), ("c", False), ("c", True)]) == ["c", "a", "b"]


def test_urgent_sessions_keep_their_own_order() -> None:
    assert _run([("a", False), ("b", True), ("c", True)]) == ["b", "c", "a"]


def test_a_second_urgent_wake_changes_nothing() -> None:
    assert _run([("a", False), ("b", True), ("c", True), ("b", True)]) == ["b", "c", "a"]


class _WorkJob(_Job):
    """A job with ``work`` passes of queued input left."""

    def __init__(self, name: str, order: list[str], gate: threading.Event | None, work: int) -> None:
        super().__init__(name, order, gate)
        self.work = work

    def _step(self) -> bool:
        out = super()._step()
        self.work = max(0, self.work - 1)
        return out

    def _has_work(self) -> bool:
        return self.work > 0


def _run_held(work: int) -> list[str]:
    """``hold`` runs a pass while ``a`` is queued and ``hold`` gets an urgent wake; the passes' order."""
    order: list[str] = []
    gate = threading.Event()
    pool = WorkerPool(1)
    try:
        hold = _WorkJob("hold", order, gate, work)
        pool.add(hold)
        assert hold.entered.wait(WAIT)
        a = _Job("a", order)
        a._pool_slot = _Slot()
        a._in.wake = PoolWake(pool, a)
        a._in.wake.set()
        hold._in.wake.set_urgent()
        gate.set()
        stop = threading.Event()
        for _ in range(int(WAIT / 0.01)):
            if "a" in order:
                break
            stop.wait(0.01)
        stop.wait(0.1)  # an extra pass of hold, if any, would come now
        return order
    finally:
        gate.set()
        pool.close()


def test_an_urgent_wake_of_a_running_session_adds_no_pass_without_work() -> None:
    assert _run_held(work=1) == ["hold", "a"]


def test_a_running_session_with_work_left_after_an_urgent_wake_goes_ahead() -> None:
    assert _run_held(work=2) == ["hold", "hold", "a"]
