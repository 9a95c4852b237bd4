"""``sofastslam serve --foxglove`` (clients/cmd_serve.py, service/foxglove_live.py): the loopback rule,
the process's installed server, the flag and its variable, the server of a running service
subprocess, a live session's channels against its REST pose, and a clean stop
(docs/foxglove-live.md)."""

from __future__ import annotations

import asyncio
import json
import math
import os
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("foxglove", reason="foxglove-sdk not installed: pip install -e '.[dev]'")
pytest.importorskip("websockets", reason="websockets not installed: pip install -e '.[dev]'")
import jsonschema  # noqa: E402
from _foxglove_client import WAIT_S, FoxgloveClient, connect, theta  # noqa: E402

from service import foxglove as fx  # noqa: E402
from service import foxglove_live as fl  # noqa: E402
from service.foxglove_live import CHANNEL_SUFFIXES, FoxgloveExposureError, FoxgloveLive, robot_topic  # noqa: E402
from service.messages import PoseEstimate, RunConfig  # noqa: E402
from service_helpers import wait_for  # noqa: E402


def test_loopback_only_and_clear_errors() -> None:
    """Beyond loopback is refused with or without a token; bad addresses and taken ports name the flag."""
    for host in ("0.0.0.0", "::", "192.168.1.5", "example.com"):
        with pytest.raises(FoxgloveExposureError, match="beyond loopback"):
            FoxgloveLive(host, 0)
        with pytest.raises(FoxgloveExposureError, match="token protects REST and Zenoh only"):
            fl.check_address(host, token="t")
    with FoxgloveLive("127.0.0.1", 0) as lv:
        for bad in ("", "a/b", "r 1", "x" * 65):
            with pytest.raises(ValueError, match="robot id .*expected"):
                lv.robot(bad)
    for host in ("127.0.0.1", "127.1.2.3", "::1", "localhost"):
        fl.check_address(host, token="t")
    assert fl.parse_address("[::1]:8765") == ("::1", 8765)
    assert fl.parse_address("127.0.0.1:0") == ("127.0.0.1", 0)
    for bad in ("8765", "127.0.0.1:", ":8765", "127.0.0.1:99999", "host:port"):
        with pytest.raises(ValueError, match="--foxglove .*expected HOST:PORT"):
            fl.parse_address(bad)
    with FoxgloveLive("127.0.0.1", 0) as first:
        with pytest.raises(ValueError, match=f"--foxglove 127.0.0.1:{first.port}: cannot listen"):
            FoxgloveLive("127.0.0.1", first.port)


def test_installed_server_hands_out_sinks() -> None:
    """``install=True`` makes it the process's server for :func:`robot_sink` until closed; one at a time."""
    assert fl.active() is None and fl.robot_sink("r1") is None
    with FoxgloveLive("127.0.0.1", 0, install=True) as lv:
        assert fl.active() is lv
        with pytest.raises(RuntimeError, match="already installed"):
            FoxgloveLive("127.0.0.1", 0, install=True)
        s = fl.robot_sink("r1")
        assert s is not None and s.robot_id == "r1" and robot_topic("r1", "/slam/pose") in lv.topics()
        s.close()
    assert fl.active() is None and fl.robot_sink("r1") is None
    s.write_estimate(1, b"{}", 0.0, 0.0, 0.0)  # a sink outliving its server is a no-op


def _serve_args(*argv: str) -> Any:
    from clients.cli import build_parser

    return build_parser("serve").parse_args(["serve", *argv])


def test_serve_flag_and_variable(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """``--foxglove`` / ``SOFASTSLAM_FOXGLOVE``: off by default; beyond loopback or malformed is refused
    before anything starts (token or not); ``start_foxglove`` installs the process's server."""
    from clients.cmd_serve import config_from_args, start_foxglove

    for k in [k for k in os.environ if k.startswith("SOFASTSLAM_")]:
        monkeypatch.delenv(k)
    assert _serve_args().foxglove is None
    monkeypatch.setenv("SOFASTSLAM_FOXGLOVE", "127.0.0.1:8765")
    assert _serve_args().foxglove == "127.0.0.1:8765"
    assert _serve_args("--foxglove", "[::1]:9000").foxglove == "[::1]:9000"
    monkeypatch.delenv("SOFASTSLAM_FOXGLOVE")
    data = ["--data-dir", str(tmp_path)]
    with pytest.raises(FoxgloveExposureError, match="--foxglove 0.0.0.0: refusing"):
        config_from_args(_serve_args("--foxglove", "0.0.0.0:8765", *data))
    with pytest.raises(FoxgloveExposureError, match="token protects REST and Zenoh only"):
        config_from_args(_serve_args("--foxglove", "0.0.0.0:8765", "--token", "secret", *data))
    with pytest.raises(ValueError, match="expected HOST:PORT"):
        config_from_args(_serve_args("--foxglove", "8765", *data))
    config_from_args(_serve_args("--foxglove", "127.0.0.1:8765", *data))  # accepted
    assert start_foxglove(None, None) is None
    lv = start_foxglove("127.0.0.1:0", "secret")
    try:
        assert fl.active() is lv and lv.port > 0
    finally:
        lv.close()
    assert fl.active() is None


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory):
    """``sofastslam serve --foxglove`` as a subprocess on free loopback ports:
    (process, REST URL, zenoh endpoint, Foxglove ws URL, log path)."""
    import subprocess
    import sys

    import httpx

    from service.zenoh_config import free_endpoint, free_port

    tmp = tmp_path_factory.mktemp("served")
    endpoint, port, fport = free_endpoint(), free_port(), free_port()
    log_path = tmp / "serve.log"
    env = {k: v for k, v in os.environ.items() if not k.startswith("SOFASTSLAM_")}
    env["PYTHONUNBUFFERED"] = "1"
    cmd = [sys.executable, "-m", "clients.cli", "serve", "--http", f"127.0.0.1:{port}", "--zenoh-listen", endpoint,
           "--data-dir", str(tmp / "data"), "--foxglove", f"127.0.0.1:{fport}"]
    with open(log_path, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=tmp)
    url = f"http://127.0.0.1:{port}"
    try:
        def up() -> bool:
            if proc.poll() is not None:
                raise AssertionError(f"serve exited with {proc.returncode}:\n{log_path.read_text()[-4000:]}")
            try:
                return httpx.get(f"{url}/healthz", timeout=2.0).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(up, 300.0, "the service to answer /healthz", interval_s=0.2)
        yield proc, url, endpoint, f"ws://127.0.0.1:{fport}", log_path
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)


def test_serve_runs_the_foxglove_server(served: Any) -> None:
    """The running service answers the Foxglove handshake on --foxglove with its server info."""
    _proc, _url, _endpoint, ws_url, log_path = served

    async def run() -> dict[str, Any]:
        async with connect(ws_url) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            return json.loads(await asyncio.wait_for(ws.recv(), WAIT_S))

    info = asyncio.run(run())
    assert info["op"] == "serverInfo" and info["name"] == "sofastslam" and info["capabilities"] == []
    assert f"foxglove live on {ws_url}" in log_path.read_text()


def test_live_session_pose_matches_rest(served: Any) -> None:
    """A robot streamed over Zenoh to the running service: its Foxglove channels are advertised;
    subscribed once it is idle, /<robot>/slam/estimate is the REST pose and /<robot>/slam/pose is a
    valid foxglove.PoseInFrame of the same stamp, position and heading; the config is the robot's."""
    from _live import scenario, stream
    from clients.http_client import ServiceClient
    from clients.publish import open_client_session, publish_messages

    _proc, url, endpoint, ws_url, _log = served
    cfg, seq = scenario("fox1", n_controls=240)
    with open_client_session([endpoint]) as zs:
        publish_messages(zs, stream(cfg, seq), rate=0, wait=True, wait_timeout=300.0)
    with ServiceClient(url, timeout_s=60.0) as c:
        st = wait_for(lambda: (s := c.status("fox1")).controls_processed == seq.n_controls and s, 300.0,
                      "the last control to be processed", interval_s=0.2)
        assert st.observations_processed == seq.n_epochs
        rest = c.pose("fox1")
    topics = [robot_topic("fox1", s) for s in ("/slam/pose", "/slam/estimate", "/config")]

    async def run() -> FoxgloveClient:
        async with connect(ws_url) as ws:
            cl = FoxgloveClient(ws)
            await cl.subscribe(*topics)
            await cl.until(lambda: all(cl.of(t) for t in topics), "the latched pose, estimate and config")
            return cl

    cl = asyncio.run(run())
    assert {robot_topic("fox1", s) for s in CHANNEL_SUFFIXES} <= set(cl.channels)
    ((t_est, est),) = cl.of(topics[1])
    ((t_pose, pose),) = cl.of(topics[0])
    assert PoseEstimate.model_validate_json(est) == rest and t_est == rest.stamp_ns
    msg = json.loads(pose)
    jsonschema.Draft202012Validator(fx.schema("foxglove.PoseInFrame")).validate(msg)
    assert t_pose == rest.stamp_ns and msg["timestamp"] == fx.timestamp(rest.stamp_ns)
    assert (msg["pose"]["position"]["x"], msg["pose"]["position"]["y"]) == (rest.x, rest.y)
    assert math.isclose(math.remainder(theta(msg["pose"]["orientation"]) - rest.theta, 2 * math.pi), 0.0,
                        abs_tol=1e-12)
    assert RunConfig.from_json(cl.of(topics[2])[0][1]).robot_id == "fox1"


def test_serve_stops_the_foxglove_server_cleanly(served: Any) -> None:
    """SIGTERM: the Foxglove server stops with the service, no traceback (runs last on the module's service)."""
    import signal

    proc, _url, _endpoint, _ws_url, log_path = served
    proc.send_signal(signal.SIGTERM)
    rc = proc.wait(timeout=60)
    text = log_path.read_text()
    assert rc in (0, -signal.SIGTERM), text[-4000:]
    assert "foxglove live stopped" in text and "sofastslam service stopped" in text, text[-4000:]
    assert "Traceback" not in text, text[-4000:]
