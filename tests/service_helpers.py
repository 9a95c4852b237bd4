"""Helpers for the service tests: small valid logs and scoring functions for job tests.

The scoring functions are importable by ``module:function`` in a spawned worker (pytest
puts ``tests/`` on ``sys.path`` and spawn passes ``sys.path`` to the child).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any, Callable

from service.mcaplog import LogWriter, read_log
from service.messages import Control, Observation, Observations, RunConfig

#: seconds any wait on a live session or a job allows: a cold numba compile (empty cache, as on a fresh
#: clone or in CI) and a spawned worker's imports on a busy 2-core machine. Waits end when their condition holds.
COLD_START_S = 300.0


def write_small_log(path: Path, *, controls: int = 50, robot_id: str = "robot", seed: int = 3) -> Path:
    """A valid log: config, ``controls`` bicycle controls at 40 Hz, an observation epoch every 8 controls."""
    cfg = RunConfig(robot_id=robot_id, seed=seed, start_stamp_ns=0)
    with LogWriter(path) as w:
        w.write(cfg)
        epoch = 0
        for i in range(1, controls + 1):
            t = i * 25_000_000
            w.write(Control(stamp_ns=t, seq=i - 1, u=[3.0, 0.01]))
            if i % 8 == 0:
                w.write(
                    Observations(
                        stamp_ns=t,
                        seq=epoch,
                        observations=[Observation(range_m=10.0 + 0.1 * i, bearing_rad=0.2, landmark_id=1)],
                    )
                )
                epoch += 1
    return path


def count_messages(
    path: str, *, progress: Callable[[float, str], None], plots_dir: str, **options: Any
) -> dict[str, Any]:
    """A real (small) scoring: reads the log, reports progress, writes one plot."""
    lg = read_log(path)
    steps = 5
    for i in range(steps):
        progress(i / steps, f"step {i}")
        time.sleep(0.02)
    Path(plots_dir, "counts.svg").write_text(
        f'<svg xmlns="http://www.w3.org/2000/svg"><text>{len(lg.controls)}</text></svg>'
    )
    return {
        "controls": len(lg.controls),
        "observations": len(lg.observations),
        "options": options,
        "not_finite": math.nan,
    }


def slow(
    path: str, *, progress: Callable[[float, str], None], plots_dir: str, seconds: float = 60.0, **options: Any
) -> dict[str, Any]:
    """Runs for ``seconds``, reporting progress (so it can be cancelled) every 20 ms."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        progress((time.monotonic() - t0) / seconds, "working")
        time.sleep(0.02)
    return {"slow": seconds}


def stubborn(path: str, *, progress: Callable[[float, str], None], plots_dir: str, **options: Any) -> dict[str, Any]:
    """Ignores cancellation: never calls ``progress`` while it works (the runner must kill it)."""
    progress(0.5, "not listening")
    time.sleep(60.0)
    return {"stubborn": True}


def failing(path: str, *, progress: Callable[[float, str], None], plots_dir: str, **options: Any) -> dict[str, Any]:
    """Fails with a message naming what was expected."""
    raise ValueError("expected a log with truth for scoring")


def wait_for(predicate: Callable[[], Any], timeout_s: float, what: str, interval_s: float = 0.05) -> Any:
    """Poll ``predicate`` until it is truthy; fail the test after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(interval_s)


def api_config(data_dir: Path, **kw: Any) -> Any:
    """A ServiceConfig for in-process API tests: gated jobs, Zenoh listening nowhere, no publication."""
    from service.api import ServiceConfig
    from service.options import SessionOptions

    kw.setdefault("score_fn", "service_helpers:gated")
    kw.setdefault("zenoh_listen", ())  # in-process only: no port, no other peer
    kw.setdefault("session_options", SessionOptions(publish=False))
    return ServiceConfig(data_dir=data_dir, **kw)


def release_job(data_dir: Path, job_id: str) -> None:
    """Open the gate of a :func:`gated` job."""
    (Path(data_dir) / "evaluations" / job_id / "go").touch()


def wait_job(client: Any, job_id: str, *statuses: str, timeout_s: float = COLD_START_S) -> dict[str, Any]:
    """Poll ``GET /v1/evaluations/{job_id}`` until its status is one of ``statuses``; the answer."""

    def check() -> dict[str, Any] | None:
        body = client.get(f"/v1/evaluations/{job_id}").json()
        return body if body["status"] in statuses else None

    return wait_for(check, timeout_s, f"evaluation {job_id} to be {statuses}")


def load_json(path: Path) -> Any:
    return json.loads(Path(path).read_text())


_BEHAVIOURS = {"count": count_messages, "slow": slow, "stubborn": stubborn, "failing": failing}


def dispatch(path: str, *, behaviour: str = "count", **kwargs: Any) -> dict[str, Any]:
    """One score function for a runner: the job option ``behaviour`` picks what it does."""
    return _BEHAVIOURS[behaviour](path, **kwargs)


def gated(path: str, *, progress: Callable[[float, str], None], plots_dir: str, **options: Any) -> dict[str, Any]:
    """Waits (reporting progress, so it can be cancelled) until ``<job dir>/go`` exists, then counts.

    Lets a test hold a job in ``running`` for as long as it needs, bounded at :data:`COLD_START_S`
    (the test may itself be waiting for a cold compile before it opens the gate).
    """
    gate = Path(path).parent / "go"
    t0 = time.monotonic()
    while not gate.exists():
        if time.monotonic() - t0 > COLD_START_S:
            raise TimeoutError("gate file never appeared; expected the test to create it")
        progress(0.25, "waiting at the gate")
        time.sleep(0.02)
    return count_messages(path, progress=progress, plots_dir=plots_dir, **options)
