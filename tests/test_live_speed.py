"""The lean live path (issue 17 part 2, docs/live-performance.md): the worker pool, the wake rules of
the input queue and the byte budget taken in chunks. Speed itself is measured by
``sofastslam bench-service`` (figures, not tests)."""

from __future__ import annotations

import math
import threading
import time

import pytest

from _live import KIND, assert_same_estimate, offline, scenario, stream
from service.manager import SessionManager
from service.messages import Control, Observations
from service.options import ByteBudget, RateLimitedLog, SessionOptions
from service.session_inputs import BUDGET_CHUNK, InputQueue
from service.session_pool import WorkerPool

WAIT = 300.0  # generous: a cold numba compile on a busy machine


def assert_identity(acc: dict[str, int]) -> None:
    assert acc["pending"] == 0
    assert acc["received"] == sum(v for k, v in acc.items() if k != "received"), acc


def test_sessions_on_one_pool_thread_equal_their_offline_runs(tmp_path):
    """Five robots interleaved on a single pool thread: every estimate is the offline one, exactly."""
    runs = [scenario(f"p{i}", seed=i, n_controls=120 + 20 * i) for i in range(5)]
    with SessionManager(None, tmp_path, SessionOptions(map_period_s=0.05, worker_threads=1)) as m:
        assert m.pool is not None and m.pool.size == 1
        sessions = [m.configure(cfg) for cfg, _ in runs]
        streams = [stream(cfg, seq)[1:] for cfg, seq in runs]
        for k in range(max(len(s) for s in streams)):  # round-robin, one message per robot at a time
            for s, msgs in zip(sessions, streams):
                if k < len(msgs):
                    assert s.submit(KIND[type(msgs[k])], msgs[k])
        for s in sessions:
            assert s.wait_idle(WAIT)
        names = {t.name for t in threading.enumerate()}
        assert not any(n.startswith("session:") for n in names)  # no thread per session
        for s, (cfg, seq) in zip(sessions, runs):
            assert_same_estimate(s.estimate(), offline(cfg, seq))
            assert_identity(s.accounting())
        # a command (reset) runs on the pool as well
        sessions[0].reset((1.0, 2.0, 0.5))
        assert sessions[0].pose().x == 1.0 and sessions[0].pose().trigger == "reset"
    assert all(s.closed for s in sessions)


def test_a_pooled_session_restarted_by_a_new_config_finishes_the_old_one(tmp_path):
    cfg, seq = scenario("q", seed=3)
    msgs = stream(cfg, seq)[1:]
    with SessionManager(None, tmp_path, SessionOptions(map_period_s=0.05, worker_threads=2)) as m:
        old = m.configure(cfg)
        for msg in msgs[: len(msgs) // 2]:
            assert old.submit(KIND[type(msg)], msg)
        new = m.configure(cfg.model_copy(update={"seed": 7}))
        assert new is not old
        for msg in msgs:
            assert new.submit(KIND[type(msg)], msg)
        assert new.wait_idle(WAIT)
        assert_same_estimate(new.estimate(), offline(cfg.model_copy(update={"seed": 7}), seq))
        assert m.wait_idle(WAIT)
        assert old.closed and old._worker_done.is_set()
        assert_identity(old.accounting())


@pytest.mark.parametrize("threads", [0, 2])
def test_a_backlog_does_not_shorten_the_reorder_window(tmp_path, threads):
    """Windows count from arrival; entries whose window passed while later messages still waited
    in the queue are not released before those are accepted: a reordered stream fed while the
    worker is held (a backlog far older than the window) still equals the offline run."""
    cfg, seq = scenario("bl", seed=4)
    body = stream(cfg, seq)[1:]
    for i in range(len(body) - 1):  # every observation after the control that follows it
        if isinstance(body[i], Observations) and isinstance(body[i + 1], Control):
            body[i], body[i + 1] = body[i + 1], body[i]
    with SessionManager(None, tmp_path, SessionOptions(worker_threads=threads)) as m:
        s = m.configure(cfg)
        assert s.wait_idle(WAIT)
        with s._lock:  # the worker cannot process while we hold its lock
            for msg in body:
                assert s.submit(KIND[type(msg)], msg)
            time.sleep(5 * m.options.reorder_window_s)
        assert s.wait_idle(WAIT)
        st = s.status()
        assert not st.late and not st.dropped
        assert_same_estimate(s.estimate(), offline(cfg, seq))


def _queue(options: SessionOptions, budget: ByteBudget | None = None) -> InputQueue:
    cfg, _ = scenario("w")
    return InputQueue(cfg, options, RateLimitedLog(__import__("logging").getLogger("test")), budget)


def test_controls_and_truth_do_not_wake_a_worker_that_wakes_soon_observations_do():
    q = _queue(SessionOptions())
    ctl = Control(stamp_ns=10, seq=0, u=[1.0, 0.0]).to_json()
    obs = Observations(stamp_ns=10, seq=0, observations=[]).to_json()
    q.sleeping = True
    q.wake_by = time.monotonic()  # the worker wakes by itself now: no need to wake it
    assert q.submit_raw("control", Control, ctl) and not q.wake.is_set()
    assert q.submit_raw("observations", Observations, obs) and q.wake.is_set()
    q.wake.clear()
    q.wake_by = math.inf  # the worker sleeps until woken: every message wakes it
    assert q.submit_raw("control", Control, ctl) and q.wake.is_set()
    q.wake.clear()
    q.sleeping = False  # an awake worker is never woken (it looks at the queue before sleeping)
    assert q.submit_raw("observations", Observations, obs) and not q.wake.is_set()
    assert q.defer_s == pytest.approx(min(SessionOptions().reorder_window_s, 0.025))
    # every item carries its arrival time, from which its reorder window counts
    assert all(isinstance(it[4], float) for it in q.queue)


def test_the_budget_is_taken_in_chunks_bounded_and_given_back():
    budget = ByteBudget(10 * BUDGET_CHUNK)
    q = _queue(SessionOptions(queue_bytes=100 * BUDGET_CHUNK), budget)
    payload = b" " * 4000  # queued as received (validated later by the worker)
    n = 0
    while q.submit_raw("control", Control, payload):
        n += 1
        assert q.bytes <= budget.used <= min(budget.limit, q.bytes + BUDGET_CHUNK)  # one chunk of slack at most
    assert q.dropped["total_queue_bytes"] == 1
    assert n == budget.limit // len(payload)  # the whole budget is usable: the last take is exact
    other = _queue(SessionOptions(), budget)
    assert not other.submit_raw("control", Control, payload)  # the bound holds across queues
    batch, nbytes = q.pop_batch()
    q.done(nbytes)
    assert q.bytes == (n - len(batch)) * len(payload) and budget.used <= q.bytes + 2 * BUDGET_CHUNK
    while q.queue:
        q.done(q.pop_batch()[1])
    assert q.bytes == 0 and budget.used == 0  # an empty queue holds nothing of the budget


class _Job:
    """A fake session for the pool: counts its passes; woken once while running."""

    def __init__(self, pool_wake_during_first: bool) -> None:
        self._in = type("Q", (), {"queue": [], "sleeping": False, "wake_by": 0.0})()
        self._commands: list = []
        self.passes = 0
        self.finished = threading.Event()
        self.rewake = pool_wake_during_first
        self.pool: WorkerPool | None = None
        self.timeout: float | None = None

    def _has_work(self) -> bool:
        return False

    def _next_timeout(self) -> float | None:
        return self.timeout

    def _step(self) -> bool:
        self.passes += 1
        if self.passes == 1 and self.rewake:
            self.pool.wake(self)  # woken while running: runs once more after this pass
        return self.passes >= 3

    def _finish_worker(self) -> None:
        self.finished.set()


def test_pool_runs_a_job_again_when_woken_meanwhile_and_on_its_timer():
    pool = WorkerPool(2)
    try:
        job = _Job(pool_wake_during_first=True)
        job.pool = pool
        job.timeout = 0.01  # after the second pass its own timer brings the third
        pool.add(job)
        assert job.finished.wait(WAIT)
        assert job.passes == 3
        idle = _Job(pool_wake_during_first=False)
        idle.pool = pool
        pool.add(idle)  # no timer, never woken: parked after its first pass
        time.sleep(0.1)
        assert idle.passes == 1 and idle._in.sleeping and idle._in.wake_by == math.inf
        idle._in.wake.set()  # what a producer calls
        time.sleep(0.1)
        assert idle.passes == 2
    finally:
        pool.close()
    with pytest.raises(ValueError, match="at least 1 thread"):
        WorkerPool(0)
