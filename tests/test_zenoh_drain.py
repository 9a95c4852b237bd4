"""service/zenoh_drain.py: a subscriber drained by one thread in bursts.

On one local Zenoh session (no network): every sample put reaches ``on_sample`` once, in the order
put, from the drain thread; a callback that raises does not stop the drain; undeclaring ends the
thread after what was queued, and nothing put afterwards arrives.
"""

from __future__ import annotations

import threading
import time

import pytest

zenoh = pytest.importorskip("zenoh")

from service.zenoh_drain import DrainedSubscriber  # noqa: E402

WAIT = 60.0


@pytest.fixture()
def zs():
    cfg = zenoh.Config()
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", "[]")
    with zenoh.open(cfg) as s:
        yield s


def _wait(pred, timeout: float = WAIT) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def test_every_sample_once_in_order_on_the_drain_thread(zs) -> None:
    got: list[tuple[str, bytes, str]] = []
    sub = DrainedSubscriber(zs, "d/**", lambda s: got.append(
        (str(s.key_expr), s.payload.to_bytes(), threading.current_thread().name)), capacity=8, name="drain-t")
    try:
        n = 500  # more than the capacity: Zenoh waits for room, nothing is lost
        for i in range(n):
            zs.put(f"d/{i % 3}", str(i).encode())
        assert _wait(lambda: len(got) >= n)
        assert [int(p) for _k, p, _t in got] == list(range(n))
        assert [k for k, _p, _t in got] == [f"d/{i % 3}" for i in range(n)]
        assert {t for _k, _p, t in got} == {"drain-t"}
    finally:
        sub.undeclare()


def test_a_raising_callback_does_not_stop_the_drain(zs) -> None:
    got: list[int] = []

    def on_sample(s) -> None:
        v = int(s.payload.to_bytes())
        if v % 2:
            raise RuntimeError("odd")
        got.append(v)

    sub = DrainedSubscriber(zs, "e/**", on_sample)
    try:
        for i in range(20):
            zs.put("e/x", str(i).encode())
        assert _wait(lambda: len(got) >= 10)
        assert got == list(range(0, 20, 2))
    finally:
        sub.undeclare()


def test_undeclare_ends_the_thread_and_later_samples_are_not_taken(zs) -> None:
    got: list[bytes] = []
    sub = DrainedSubscriber(zs, "f/**", lambda s: got.append(s.payload.to_bytes()), name="drain-f")
    zs.put("f/a", b"1")
    assert _wait(lambda: got == [b"1"])
    sub.undeclare()
    assert not sub._thread.is_alive()
    zs.put("f/a", b"2")
    time.sleep(0.2)
    assert got == [b"1"]


def test_capacity_must_be_positive(zs) -> None:
    with pytest.raises(ValueError, match="capacity >= 1"):
        DrainedSubscriber(zs, "g/**", lambda s: None, capacity=0)
