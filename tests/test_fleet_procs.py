"""The fleet as processes (issue 15): ``sofastslam router`` and three ``serve --robots`` instances
(``sofastslam serve --robots``) on loopback, every Zenoh session a client of the router.

``a`` owns ``fa-*``, ``b`` owns ``fb-*``, ``c`` is a standby for ``fa-*``. Two robots stream; both
robots' poses are read from each instance's REST and equal the owner's; ``a`` is killed with SIGKILL:
``fa-1`` is reported orphaned (by ``b`` and ``c``) within 5 s, and ``c`` takes it over at its next config.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
import zenoh

from _fleet import COLD, counts, robot_messages
from clients.publish import publish_messages
from service.zenoh_config import free_endpoint, free_port, make_config
from service_helpers import wait_for

ROOT = Path(__file__).resolve().parent.parent


def _spawn(args: list[str], log: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    with open(log, "wb") as f:
        return subprocess.Popen([sys.executable, *args], stdout=f, stderr=subprocess.STDOUT, env=env, cwd=ROOT)


def _instance(tmp: Path, name: str, robots: str, router: str) -> tuple[subprocess.Popen, str]:
    port = free_port()
    proc = _spawn(["-m", "clients.cli", "serve", "--http", f"127.0.0.1:{port}", "--data-dir", str(tmp / name),
                   "--zenoh-connect", router, "--robots", robots, "--instance", name, "--log-level", "warning"],
                  tmp / f"{name}.log")
    return proc, f"http://127.0.0.1:{port}"


def _up(proc: subprocess.Popen, url: str, log: Path) -> None:
    def ready() -> bool:
        assert proc.poll() is None, f"instance exited with {proc.returncode}: {log.read_text()[-2000:]}"
        try:
            return httpx.get(f"{url}/healthz", timeout=2.0).status_code == 200
        except httpx.HTTPError:
            return False

    wait_for(ready, COLD, f"{url} up", interval_s=0.2)


@pytest.fixture
def procs(tmp_path):
    started: list[subprocess.Popen] = []
    try:
        yield tmp_path, started
    finally:
        for p in started:
            if p.poll() is None:
                p.terminate()
        for p in started:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)


def _get(url: str, path: str) -> httpx.Response:
    return httpx.get(f"{url}{path}", timeout=10.0)


def test_router_and_instances_share_the_fleet_and_a_standby_takes_over_after_sigkill(procs):
    tmp, started = procs
    ep = free_endpoint()
    ready = tmp / "router.ready"
    router = _spawn(["-m", "clients.cli", "router", "--listen", ep, "--ready-file", str(ready)], tmp / "router.log")
    started.append(router)
    wait_for(lambda: ready.exists() or router.poll() is not None, 60.0, "router up")
    assert router.poll() is None, (tmp / "router.log").read_text()
    inst = {name: _instance(tmp, name, robots, ep) for name, robots in (("a", "fa-*"), ("b", "fb-*"))}
    started.extend(p for p, _ in inst.values())
    for name, (p, url) in inst.items():
        _up(p, url, tmp / f"{name}.log")
    a, b = inst["a"][1], inst["b"][1]

    fa, fb = robot_messages("fa-1", 1), robot_messages("fb-1", 2)
    with zenoh.open(make_config(connect=[ep], overrides=['mode:"client"'])) as zs:
        errors: list[BaseException] = []

        def pub(msgs):
            try:
                publish_messages(zs, msgs, robot_id=msgs[0].robot_id, rate=0, wait_timeout=COLD, config_timeout=COLD)
            except BaseException as exc:  # noqa: BLE001 - reported below
                errors.append(exc)

        threads = [threading.Thread(target=pub, args=(m,)) for m in (fa, fb)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert errors == []
        for url, rid, msgs in ((a, "fa-1", fa), (b, "fb-1", fb)):
            st = _get(url, f"/v1/robots/{rid}/status").json()
            assert (st["controls_processed"], st["observations_processed"]) == counts(msgs) and st["pending"] == 0

        # both robots from each instance's REST, equal to the owner's
        for rid, own, far, owner in (("fa-1", a, b, "a"), ("fb-1", b, a, "b")):
            mine, theirs = _get(own, f"/v1/robots/{rid}/pose"), _get(far, f"/v1/robots/{rid}/pose")
            assert mine.status_code == theirs.status_code == 200
            assert theirs.json() == mine.json() and theirs.headers["x-sofastslam-owner"] == owner
        for url in (a, b):
            listing = _get(url, "/v1/robots").json()
            assert {r["id"]: r["owner"] for r in listing["robots"]} == {"fa-1": "a", "fb-1": "b"}

        # a standby for fa-*: passive while a lives
        pc, c = _instance(tmp, "c", "fa-*", ep)
        started.append(pc)
        _up(pc, c, tmp / "c.log")
        assert {r["id"]: r["owner"] for r in _get(c, "/v1/robots").json()["robots"]} == {"fa-1": "a", "fb-1": "b"}

        inst["a"][0].send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        for url in (b, c):
            wait_for(lambda: [o["id"] for o in _get(url, "/v1/robots").json()["orphaned"]] == ["fa-1"], 5.0,
                     f"fa-1 orphaned at {url} within 5 s of the SIGKILL")
        assert time.monotonic() - t_kill < 5.0
        inst["a"][0].wait(10)

        pub(fa)  # the robot's next config: the standby takes it over
        assert errors == []
        st = _get(c, "/v1/robots/fa-1/status").json()
        assert (st["controls_processed"], st["observations_processed"]) == counts(fa)
        listing = _get(b, "/v1/robots").json()
        assert listing["orphaned"] == [] and {r["id"]: r["owner"] for r in listing["robots"]} == {"fa-1": "c", "fb-1": "b"}
        assert _get(b, "/v1/robots/fa-1/pose").json() == _get(c, "/v1/robots/fa-1/pose").json()
    # what the killed owner recorded stays on disk (the writer process outlives a kill -9 of the service)
    assert list((tmp / "a" / "recordings").glob("fa-1-*.mcap"))
