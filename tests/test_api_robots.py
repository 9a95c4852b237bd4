"""REST API on live sessions: robot routes (pose, map, trajectory, status, reset, the streamed recording),
reads that never wait for the filter, evaluations of recordings, /healthz and the recorder, /v1/ingest."""

from __future__ import annotations

import io
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from mcap.reader import make_reader

from service.api import create_app
from service.mcaplog import read_log
from service.messages import Control, Observation, Observations, RunConfig
from service_helpers import COLD_START_S, api_config as _config, release_job as _release, wait_for
from service_helpers import wait_job as _wait_status


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(create_app(_config(tmp_path / "data"))) as c:
        yield c


def test_robot_routes_on_a_live_session(client: TestClient, tmp_path: Path) -> None:
    services = client.app.state.services
    assert client.get("/v1/robots/r1/pose").status_code == 404
    assert client.get("/v1/robots/bad%20id/pose").status_code == 422
    assert client.get("/v1/robots/r1%0A/pose").status_code == 422  # the pattern matches the whole id
    assert client.get("/v1/robots/" + "a" * 65 + "/status").status_code == 422
    session = services.live.manager.configure(RunConfig(robot_id="r1", seed=5))
    n = 80
    for i in range(1, n + 1):
        t = i * 25_000_000
        assert session.submit("control", Control(stamp_ns=t, seq=i - 1, u=[3.0, 0.0]))
        if i % 8 == 0:
            obs = [Observation(range_m=10.0, bearing_rad=0.3, landmark_id=1)]
            assert session.submit("observations", Observations(stamp_ns=t, seq=i // 8 - 1, observations=obs))
    assert session.wait_idle(COLD_START_S)
    wait_for(lambda: client.get("/v1/robots/r1/status").json()["controls_processed"] == n, COLD_START_S, "controls processed")
    robots = client.get("/v1/robots").json()["robots"]
    assert [r["id"] for r in robots] == ["r1"] and robots[0]["links"]["pose"] == "/v1/robots/r1/pose"
    pose = client.get("/v1/robots/r1/pose").json()
    assert pose["robot_id"] == "r1" and pose["controls_processed"] == n
    assert pose["x"] == pytest.approx(3.0 * 0.025 * n, abs=1.0)  # straight at 3 m/s, noise from control_noise
    st = client.get("/v1/robots/r1/status").json()
    assert st["observations_processed"] == n // 8 and st["seed"] == 5
    m = client.get("/v1/robots/r1/map").json()
    assert [lm["id"] for lm in m["landmarks"]] == [1]
    tr = client.get("/v1/robots/r1/trajectory").json()
    assert len(tr["mean"]) >= n
    # the live recording: a finished snapshot holding every input, streamed (nothing written before the
    # first byte: the data dir holds the same files while the download is open)
    data_files = lambda: sorted(p for p in (tmp_path / "data").rglob("*") if p.is_file())  # noqa: E731

    def download_twice() -> tuple[bytes, Any]:
        before = data_files()
        with client.stream("GET", "/v1/robots/r1/recording") as s:
            assert s.status_code == 200 and s.headers["content-type"] == "application/octet-stream"
            blocks = s.iter_bytes()
            first = next(blocks)
            assert first.startswith(b"\x89MCAP0\r\n") and data_files() == before
            streamed = first + b"".join(blocks)
        assert int(s.headers["content-length"]) == len(streamed)
        r = client.get("/v1/robots/r1/recording")
        assert r.status_code == 200
        return streamed, r

    # the last map goes out at the next map period after the final update and reaches the writer within a
    # shipping period: two downloads agree byte for byte once nothing more arrives (a limit, not a timing)
    streamed, r = download_twice()
    deadline = time.monotonic() + COLD_START_S
    while r.content != streamed and time.monotonic() < deadline:
        time.sleep(0.2)
        streamed, r = download_twice()
    assert r.content == streamed
    snap = tmp_path / "snap.mcap"
    snap.write_bytes(r.content)
    make_reader(io.BytesIO(r.content)).get_summary()  # finished: has a summary
    lg = read_log(snap)
    assert len(lg.controls) == n and len(lg.observations) == n // 8 and not lg.recovered
    assert list((tmp_path / "data" / "run" / "tmp").iterdir()) == []
    # evaluate the live recording
    r = client.post("/v1/evaluations/from-recording/r1?estimator=fastslam2")
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["source"] == "recording:r1" and job["input"]["controls"] == n
    assert job["options"] == {"estimator": "fastslam2", "particles": 100, "seed": 5}
    _release(tmp_path / "data", job["id"])
    done = _wait_status(client, job["id"], "succeeded", "failed")
    assert done["status"] == "succeeded", done["error"]
    assert client.get(done["links"]["report"]).json()["controls"] == n
    assert client.post("/v1/evaluations/from-recording/nobody").status_code == 404
    # no answer names where the server keeps its files
    answers = [client.get(p).text for p in ("/v1/robots", "/v1/robots/r1/status", "/healthz", "/v1/ingest",
                                             f"/v1/evaluations/{job['id']}", "/v1/evaluations")]
    assert all(str(tmp_path) not in a and "/recordings/" not in a for a in answers), answers
    assert client.get("/v1/robots/r1/status").json()["recording"].startswith("r1-")  # a file name only
    # reset to a pose
    r = client.post("/v1/robots/r1/reset", json={"x": 1.0, "y": 2.0, "theta": 0.5})
    assert r.status_code == 200, r.text
    pose = client.get("/v1/robots/r1/pose").json()
    assert (pose["x"], pose["y"], pose["theta"]) == pytest.approx((1.0, 2.0, 0.5))
    assert client.post("/v1/robots/r1/reset", json={"x": "nan", "y": 0, "theta": 0}).status_code == 422
    # issue 11 point 2: {"x": 1e308} was taken (200) and left the session closed; now refused, nothing changes
    for bad in ({"x": 1e308, "y": 0.0, "theta": 0.0}, {"x": 0.0, "y": -1e9, "theta": 0.0},
                {"x": 0.0, "y": 0.0, "theta": 7.0}, {"x": "1", "y": 0.0, "theta": 0.0},
                {"x": True, "y": 0.0, "theta": 0.0}, {"x": 0.0, "y": 0.0}, {"x": 0, "y": 0, "theta": 0, "z": 1}):
        r = client.post("/v1/robots/r1/reset", json=bad)
        assert r.status_code == 422 and isinstance(r.json()["detail"], list), (bad, r.text)
    assert client.get("/v1/robots/r1/pose").json()["x"] == pytest.approx(1.0)
    st = client.get("/v1/robots/r1/status").json()
    assert st["closed"] is False and st["diverged"] == 0
    assert client.post("/v1/robots/r1/reset").status_code == 200
    assert client.post("/v1/robots/ghost/reset").status_code == 404
    assert client.get("/healthz").json()["robots"] == 1


def test_finished_recording_after_restart(tmp_path: Path) -> None:
    data = tmp_path / "data"
    with TestClient(create_app(_config(data))) as c:
        session = c.app.state.services.live.manager.configure(RunConfig(robot_id="r1", seed=9))
        for i in range(1, 31):
            assert session.submit("control", Control(stamp_ns=i * 25_000_000, seq=i - 1, u=[2.0, 0.0]))
        assert session.wait_idle(COLD_START_S)
    # a decoy recording of another robot whose id starts with "r1-"
    (data / "recordings" / "r1-x-20990101T000000.000000Z.mcap").write_bytes(b"not this one")
    with TestClient(create_app(_config(data))) as c:
        assert c.get("/v1/robots/r1/status").status_code == 404  # no live session any more
        r = c.get("/v1/robots/r1/recording")
        assert r.status_code == 200, r.text
        snap = tmp_path / "finished.mcap"
        snap.write_bytes(r.content)
        lg = read_log(snap, recover=False)  # the clean shutdown finished the file
        assert len(lg.controls) == 30 and lg.config.seed == 9
        r = c.post("/v1/evaluations/from-recording/r1")
        assert r.status_code == 202, r.text
        job = r.json()
        assert job["input"]["controls"] == 30 and job["options"]["seed"] == 9
        assert c.get("/v1/robots/ghost/recording").status_code == 404
        assert c.post("/v1/evaluations/from-recording/ghost").status_code == 404
        _release(data, job["id"])
        assert _wait_status(c, job["id"], "succeeded", "failed")["status"] == "succeeded"


def test_healthz_503_while_the_recorder_is_down(client: TestClient, monkeypatch: pytest.MonkeyPatch) -> None:
    """/healthz answers 503 with the reason while the writer is down, 200 with its counters otherwise."""
    import os
    import signal

    from service.recorder import RecorderHealth

    manager = client.app.state.services.live.manager
    h = client.get("/healthz")
    assert h.status_code == 200, h.text
    rec = h.json()["recorder"]
    assert rec["alive"] is True and rec["reason"] is None and rec["restarts"] == 0
    assert h.json()["ingest"]["received"] == 0
    down = RecorderHealth(alive=False, restarts=2, skipped_items=1, reason="the writer process 4242 was killed")
    with monkeypatch.context() as m:
        m.setattr(manager, "recorder_health", lambda: down)
        h = client.get("/healthz")
        assert h.status_code == 503 and h.json()["status"] == "unavailable", h.text
        assert h.json()["detail"] == "recorder: the writer process 4242 was killed (restarts so far: 2)"
        assert h.json()["recorder"] == {"alive": False, "restarts": 2, "skipped_items": 1,
                                        "reason": "the writer process 4242 was killed"}
        m.setattr(manager, "recorder_health", lambda: None)  # not recording: nothing to report
        h = client.get("/healthz")
        assert h.status_code == 200 and h.json()["recorder"] is None, h.text
    # the real writer killed: it comes back (restarts counted) and health is ok again
    os.kill(manager._host.pid, signal.SIGKILL)
    back = wait_for(lambda: (b := client.get("/healthz").json())["recorder"]["restarts"] == 1 and b["status"] == "ok"
                    and b, COLD_START_S, "the recorder's writer to be restarted")
    assert back["recorder"]["alive"] is True


def test_ingest_counters(client: TestClient) -> None:
    """GET /v1/ingest: Ingest.stats() grouped by kind; every message counted once."""
    ingest = client.app.state.services.live.ingest
    assert ingest.handle("elsewhere/key", b"{}") is False  # not under sofastslam/robots/
    assert ingest.handle("sofastslam/robots/bad id/control", b"{}") is False
    ingest.handle("sofastslam/robots/newbot/control", b"{not json")  # a new robot's first message: admin thread
    assert ingest.wait_idle(COLD_START_S)
    body = client.get("/v1/ingest").json()
    assert body["received"] == 3 and body["routed"] == 0 and body["admin_pending"] == 0, body
    assert body["rejected"] == {"unknown_key": 1, "invalid_robot_id": 1, "malformed_json": 1}, body
    acc = body["accounting"]  # where each message went, over the ingest and every session: sums to handled
    assert acc["handled"] == 3 == sum(v for k, v in acc.items() if k != "handled"), acc
    assert client.get("/healthz").json()["ingest"] == body
    assert client.get("/v1/robots/newbot/status").status_code == 404  # an invalid first message starts nothing


def test_reads_answer_while_the_worker_is_inside_the_filter(client: TestClient) -> None:
    """GET /v1/robots and a robot's pose/map/trajectory/status/recording answer from the published snapshot
    while the session's worker is held inside the estimator's predict (as in a big-M update or a cold
    compile): every read completes before the worker is let go (a read that waited would only return once
    the hold times out, and the hold would then be seen to have ended)."""
    import threading

    session = client.app.state.services.live.manager.configure(RunConfig(robot_id="busy", seed=2))
    for i in range(1, 9):
        assert session.submit("control", Control(stamp_ns=i * 25_000_000, seq=i - 1, u=[1.0, 0.0]))
    assert session.wait_idle(COLD_START_S)  # compiled and published
    est = session._est
    entered, release, timed_out = threading.Event(), threading.Event(), threading.Event()
    original = est.predict

    def held_predict(control, dt):
        entered.set()
        if not release.wait(60.0):
            timed_out.set()
        return original(control, dt)

    est.predict = held_predict
    try:
        assert session.submit("control", Control(stamp_ns=9 * 25_000_000, seq=8, u=[1.0, 0.0]))
        assert entered.wait(COLD_START_S), "the worker never reached predict"
        for path in ("/v1/robots", "/v1/robots/busy/pose", "/v1/robots/busy/map", "/v1/robots/busy/trajectory",
                     "/v1/robots/busy/status", "/v1/robots/busy/recording", "/healthz"):
            r = client.get(path)
            assert r.status_code == 200, (path, r.text)
            assert not timed_out.is_set() and not release.is_set(), f"{path} waited for the worker"
        st = client.get("/v1/robots/busy/status").json()
        assert st["controls_processed"] == 8, st  # the held update is not visible yet
    finally:
        release.set()
        est.predict = original
    assert session.wait_idle(COLD_START_S)
    assert client.get("/v1/robots/busy/status").json()["controls_processed"] == 9
    assert not timed_out.is_set()


def test_reset_refused_by_the_session_is_422(client: TestClient, monkeypatch: pytest.MonkeyPatch) -> None:
    """A ValueError of RobotSession.reset (its own bounds) is a 422 naming the reason, not a 500."""
    session = client.app.state.services.live.manager.configure(RunConfig(robot_id="r2", seed=1))

    def refuse(pose=None, timeout=5.0):
        raise ValueError("reset pose: expected 3 finite numbers within +-1e8")

    monkeypatch.setattr(session, "reset", refuse)
    r = client.post("/v1/robots/r2/reset", json={"x": 1.0, "y": 2.0, "theta": 0.0})
    assert r.status_code == 422 and r.json()["detail"] == (
        "robot 'r2': reset refused: reset pose: expected 3 finite numbers within +-1e8"
    ), r.text
