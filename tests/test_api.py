"""REST API: uploads (limits, validation, no leftovers), job lifecycle over HTTP, SSE, cancel,
persistence across an app restart, auth, bind and port checks, serve flags, the OpenAPI.
The robot routes on live sessions are in tests/test_api_robots.py."""

from __future__ import annotations

import io
import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from mcap.reader import make_reader

from service.api import create_app
from service.app import check_bind, parse_host_port
from service.mcaplog import LogWriter
from service.messages import Observation, Observations, RunConfig
from service_helpers import COLD_START_S, api_config as _config, release_job as _release, wait_job as _wait_status
from service_helpers import write_small_log

OCTET = {"Content-Type": "application/octet-stream"}


@pytest.fixture
def small_log(tmp_path: Path) -> bytes:
    return write_small_log(tmp_path / "small.mcap").read_bytes()


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(create_app(_config(tmp_path / "data", max_upload_bytes=200_000))) as c:
        yield c


def _leftovers(data_dir: Path) -> list[Path]:
    """Files an upload may have left behind (the uploads spool and the job folders)."""
    out = [p for p in (data_dir / "uploads").rglob("*") if p.is_file()]
    ev = data_dir / "evaluations"
    if ev.exists():
        out += list(ev.iterdir())
    return out


# ---------------------------------------------------------------------------------------
def test_upload_limit_413_and_no_leftovers(client: TestClient, tmp_path: Path) -> None:
    data = tmp_path / "data"
    big = b"\x89MCAP0\r\n" + b"\0" * 300_000
    r = client.post("/v1/evaluations", content=big, headers=OCTET)
    assert r.status_code == 413, r.text
    assert "expected at most 200000 bytes" in r.json()["detail"]
    # chunked (no Content-Length): refused mid-stream
    def chunks() -> Iterator[bytes]:
        for _ in range(30):
            yield b"\0" * 10_000

    r = client.post("/v1/evaluations", content=chunks(), headers=OCTET)
    assert r.status_code == 413, r.text
    assert "while streaming" in r.json()["detail"]
    assert _leftovers(data) == []


@pytest.mark.parametrize(
    "body, reason",
    [
        (b"", "expected an MCAP file"),
        (b"PK\x03\x04 this is a zip, not a log" * 10, "expected an MCAP file"),
        (b"\x89MCAP0\r\n" + b"\xff" * 64, "byte offset 8"),
    ],
)
def test_non_mcap_422_and_no_leftovers(client: TestClient, tmp_path: Path, body: bytes, reason: str) -> None:
    r = client.post("/v1/evaluations", content=body, headers=OCTET)
    assert r.status_code == 422, r.text
    assert reason in r.json()["detail"]
    assert _leftovers(tmp_path / "data") == []


def test_invalid_logs_422(client: TestClient, tmp_path: Path, small_log: bytes) -> None:
    # a valid MCAP without a config (and without controls)
    buf = io.BytesIO()
    with LogWriter(buf) as w:
        w.write(Observations(stamp_ns=1, seq=0, observations=[Observation(range_m=1.0, bearing_rad=0.0)]))
    r = client.post("/v1/evaluations", content=buf.getvalue(), headers=OCTET)
    assert r.status_code == 422 and "RunConfig" in r.json()["detail"], r.text
    # a config but no controls
    buf = io.BytesIO()
    with LogWriter(buf) as w:
        w.write(RunConfig(robot_id="x"))
    r = client.post("/v1/evaluations", content=buf.getvalue(), headers=OCTET)
    assert r.status_code == 422 and "no /control messages" in r.json()["detail"], r.text
    # a flipped byte inside the compressed chunk of a real log
    chunk = make_reader(io.BytesIO(small_log)).get_summary().chunk_indexes[0]
    bad = bytearray(small_log)
    bad[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0xFF
    r = client.post("/v1/evaluations", content=bytes(bad), headers=OCTET)
    assert r.status_code == 422, r.text
    # the message names the upload, not the spool path
    assert "uploads" not in r.json()["detail"]
    assert _leftovers(tmp_path / "data") == []


def test_wrong_content_type_and_options(client: TestClient, small_log: bytes, tmp_path: Path) -> None:
    r = client.post("/v1/evaluations", files={"file": ("x.mcap", small_log, "application/octet-stream")})
    assert r.status_code == 415 and "application/octet-stream" in r.json()["detail"]
    assert client.post("/v1/evaluations?particles=0", content=small_log, headers=OCTET).status_code == 422
    assert client.post("/v1/evaluations?estimator=ekf", content=small_log, headers=OCTET).status_code == 422
    assert client.post("/v1/evaluations?bogus=1", content=small_log, headers=OCTET).status_code == 422
    assert _leftovers(tmp_path / "data") == []


def test_job_lifecycle_report_plots_and_events(client: TestClient, small_log: bytes, tmp_path: Path) -> None:
    data = tmp_path / "data"
    r = client.post("/v1/evaluations?particles=7", content=small_log, headers=OCTET)
    assert r.status_code == 202, r.text
    job = r.json()
    assert r.headers["location"] == f"/v1/evaluations/{job['id']}" == job["links"]["self"]
    assert job["status"] == "queued" and job["source"] == "upload"
    # given options win, the others come from the log's RunConfig (seed 3)
    assert job["options"] == {"estimator": "sofastslam", "particles": 7, "seed": 3}
    assert job["input"]["controls"] == 50 and job["input"]["recovered"] is False
    assert (data / "evaluations" / job["id"] / "input.mcap").read_bytes() == small_log
    assert list((data / "uploads").iterdir()) == []
    running = _wait_status(client, job["id"], "running")
    assert running["started_at"] is not None
    assert client.get(f"/v1/evaluations/{job['id']}/report.json").status_code == 404
    _release(data, job["id"])
    with client.stream("GET", f"/v1/evaluations/{job['id']}/events") as s:
        assert s.headers["content-type"].startswith("text/event-stream")
        events = [line[7:] for line in s.iter_lines() if line.startswith("event: ")]
    assert events[-1] == "succeeded" and set(events[:-1]) <= {"progress"}
    done = client.get(f"/v1/evaluations/{job['id']}").json()
    assert done["status"] == "succeeded" and done["progress"] == 1.0 and done["error"] is None
    report = client.get(done["links"]["report"]).json()
    assert report["controls"] == 50 and report["options"] == job["options"]
    assert list(done["links"]["plots"]) == ["counts.svg"]
    svg = client.get(done["links"]["plots"]["counts.svg"])
    assert svg.status_code == 200 and b"<svg" in svg.content
    assert client.get(f"/v1/evaluations/{job['id']}/plots/nope.svg").status_code == 404
    assert client.get(f"/v1/evaluations/{job['id']}/plots/..%2Finput.mcap").status_code == 404
    listed = client.get("/v1/evaluations?status=succeeded").json()["evaluations"]
    assert [e["id"] for e in listed] == [job["id"]]
    # a finished job is deleted with its files: 200 with its last state, then it is gone
    r = client.delete(f"/v1/evaluations/{job['id']}")
    assert r.status_code == 200 and r.json()["status"] == "succeeded" and r.json()["id"] == job["id"]
    assert not (data / "evaluations" / job["id"]).exists()
    assert client.get(f"/v1/evaluations/{job['id']}").status_code == 404
    assert client.get(f"/v1/evaluations/{job['id']}/report.json").status_code == 404
    assert client.delete(f"/v1/evaluations/{job['id']}").status_code == 404
    assert client.get("/v1/evaluations").json()["evaluations"] == []
    assert client.get("/v1/evaluations/" + "0" * 32).status_code == 404
    assert client.get("/v1/evaluations/not-an-id").status_code == 422


def test_cancel_running_and_queued(client: TestClient, small_log: bytes, tmp_path: Path) -> None:
    first = client.post("/v1/evaluations", content=small_log, headers=OCTET).json()
    second = client.post("/v1/evaluations", content=small_log, headers=OCTET).json()
    _wait_status(client, first["id"], "running")
    r = client.delete(f"/v1/evaluations/{second['id']}")  # max_jobs=1: still queued
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    r = client.delete(f"/v1/evaluations/{first['id']}")
    assert r.status_code == 202 and r.json()["cancel_requested"] is True
    body = _wait_status(client, first["id"], "cancelled", timeout_s=COLD_START_S)
    assert body["links"]["report"] is None
    assert client.get(f"/v1/evaluations/{first['id']}/report.json").status_code == 404
    # cancelled jobs are finished: DELETE now removes them and their folders
    for jid in (first["id"], second["id"]):
        r = client.delete(f"/v1/evaluations/{jid}")
        assert r.status_code == 200 and r.json()["status"] == "cancelled"
        assert client.get(f"/v1/evaluations/{jid}").status_code == 404
        assert not (tmp_path / "data" / "evaluations" / jid).exists()


def test_jobs_survive_an_app_restart(tmp_path: Path, small_log: bytes) -> None:
    data = tmp_path / "data"
    with TestClient(create_app(_config(data))) as c:
        job = c.post("/v1/evaluations", content=small_log, headers=OCTET).json()
        queued = c.post("/v1/evaluations", content=small_log, headers=OCTET).json()
        _wait_status(c, job["id"], "running")
    # the lifespan shut the workers down: the running job is back in the queue
    with TestClient(create_app(_config(data))) as c:
        body = c.get(f"/v1/evaluations/{job['id']}").json()
        assert body["status"] in ("queued", "running") and body["attempts"] >= 1
        _release(data, job["id"])
        _release(data, queued["id"])
        done = _wait_status(c, job["id"], "succeeded", "failed")
        assert done["status"] == "succeeded", done["error"]
        assert done["attempts"] == 2
        assert _wait_status(c, queued["id"], "succeeded", "failed")["status"] == "succeeded"
        assert c.get(done["links"]["report"]).json()["controls"] == 50


def test_token_guards_mutating_routes(tmp_path: Path, small_log: bytes) -> None:
    with TestClient(create_app(_config(tmp_path / "data", token="s3cret"))) as c:
        r = c.post("/v1/evaluations", content=small_log, headers=OCTET)
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        r = c.post("/v1/evaluations", content=small_log, headers={**OCTET, "Authorization": "Bearer wrong"})
        assert r.status_code == 401
        r = c.post("/v1/evaluations", content=small_log, headers={**OCTET, "Authorization": "Bearer s3cret"})
        assert r.status_code == 202
        jid = r.json()["id"]
        assert c.get(f"/v1/evaluations/{jid}").status_code == 200  # reads stay open
        assert c.delete(f"/v1/evaluations/{jid}").status_code == 401
        assert c.delete(f"/v1/evaluations/{jid}", headers={"Authorization": "Bearer s3cret"}).status_code in (200, 202)
        assert c.post("/v1/robots/x/reset").status_code == 401
        assert c.get("/healthz").status_code == 200


def test_bind_policy() -> None:
    check_bind("127.0.0.1", None)
    check_bind("::1", None)
    check_bind("localhost", None)
    with pytest.raises(ValueError, match="beyond loopback, without a token"):
        check_bind("0.0.0.0", None)
    with pytest.raises(ValueError, match="beyond loopback"):
        check_bind("example.org", "")
    check_bind("0.0.0.0", "tok")
    assert parse_host_port("127.0.0.1:8000") == ("127.0.0.1", 8000)
    assert parse_host_port("[::1]:0") == ("::1", 0)
    with pytest.raises(ValueError, match="expected HOST:PORT"):
        parse_host_port("8000")


def test_openapi_and_health(client: TestClient) -> None:
    # Swagger UI and ReDoc load every asset from the service itself (no CDN: they work offline)
    for page in ("/docs", "/redoc"):
        r = client.get(page)
        assert r.status_code == 200 and "openapi.json" in r.text, page
        assert "cdn." not in r.text and "unpkg" not in r.text, page
        # ReDoc's script asks cdn.redoc.ly for its logo: the page allows local images only
        assert r.headers["content-security-policy"] == "img-src 'self' data: blob:", page
        assets = re.findall(r'(?:src|href)="(/[^"]+)"', r.text)
        assert assets, page
        for a in assets:
            got = client.get(a)
            assert got.status_code == 200 and len(got.content) > 1000, (page, a)
    spec = client.get("/openapi.json").json()
    paths = spec["paths"]
    for p in (
        "/v1/robots",
        "/v1/robots/{robot_id}/pose",
        "/v1/robots/{robot_id}/recording",
        "/v1/evaluations",
        "/v1/evaluations/{job_id}/events",
        "/v1/evaluations/from-recording/{robot_id}",
    ):
        assert p in paths, p
    assert "application/octet-stream" in paths["/v1/evaluations"]["post"]["requestBody"]["content"]
    h = client.get("/healthz").json()
    assert h["status"] == "ok" and h["robots"] == 0


def test_serve_flags_and_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from clients import cmd_serve
    from clients.cli import build_parser
    from service.zenoh_config import DEFAULT_ENDPOINT

    assert cmd_serve.DEFAULT_ENDPOINT == DEFAULT_ENDPOINT
    for k in list(__import__("os").environ):
        if k.startswith("SOFASTSLAM_"):
            monkeypatch.delenv(k)
    cfg = cmd_serve.config_from_args(build_parser().parse_args(["serve"]))
    assert (cfg.http_host, cfg.http_port, cfg.zenoh_listen, cfg.token) == ("127.0.0.1", 8000, (DEFAULT_ENDPOINT,), None)
    assert cfg.data_dir == Path("sofastslam-data") and cfg.max_jobs == 1
    assert cfg.session_options.keep_recordings == 0  # keep every recording unless told otherwise
    monkeypatch.setenv("SOFASTSLAM_KEEP_RECORDINGS", "4")
    assert cmd_serve.config_from_args(build_parser().parse_args(["serve"])).session_options.keep_recordings == 4
    assert build_parser().parse_args(["serve"]).demo_keep == 3
    with pytest.raises(ValueError, match="--keep-recordings"):
        cmd_serve.config_from_args(build_parser().parse_args(["serve", "--keep-recordings", "-1"]))
    monkeypatch.setenv("SOFASTSLAM_HTTP", "127.0.0.1:9001")
    monkeypatch.setenv("SOFASTSLAM_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("SOFASTSLAM_TOKEN", "tok")
    monkeypatch.setenv("SOFASTSLAM_MAX_JOBS", "3")
    monkeypatch.setenv("SOFASTSLAM_MAX_UPLOAD_MB", "2")
    monkeypatch.setenv("SOFASTSLAM_ZENOH_LISTEN", "tcp/127.0.0.1:7500,tcp/127.0.0.1:7501")
    monkeypatch.setenv("SOFASTSLAM_ZENOH_CFG", 'mode:"peer";transport/shared_memory/enabled:false')
    cfg = cmd_serve.config_from_args(build_parser().parse_args(["serve"]))
    assert (cfg.http_port, cfg.data_dir, cfg.token, cfg.max_jobs) == (9001, tmp_path, "tok", 3)
    assert cfg.max_upload_bytes == 2 * 1024 * 1024
    assert cfg.zenoh_listen == ("tcp/127.0.0.1:7500", "tcp/127.0.0.1:7501")
    assert cfg.zenoh_overrides == ('mode:"peer"', "transport/shared_memory/enabled:false")
    # flags win over the environment; "none" listens nowhere
    cfg = cmd_serve.config_from_args(
        build_parser().parse_args(["serve", "--http", "[::1]:9002", "--zenoh-listen", "none", "--max-jobs", "2"])
    )
    assert (cfg.http_host, cfg.http_port, cfg.zenoh_listen, cfg.max_jobs) == ("::1", 9002, (), 2)
    with pytest.raises(ValueError, match="--max-jobs"):
        cmd_serve.config_from_args(build_parser().parse_args(["serve", "--max-jobs", "0"]))
    assert cmd_serve.demo_connect_endpoint(("tcp/0.0.0.0:7447",)) == "tcp/127.0.0.1:7447"
    with pytest.raises(ValueError, match="--demo needs a zenoh listen endpoint"):
        cmd_serve.demo_connect_endpoint(("tcp/127.0.0.1:0",))


def test_serve_refuses_taken_ports_with_a_clear_error():
    """A taken HTTP or Zenoh port is reported naming the flag, before anything starts."""
    import socket

    from service.api import ServiceConfig
    from service.app import check_ports_free

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(ValueError, match=r"--http 127\.0\.0\.1:\d+: cannot listen"):
            check_ports_free(ServiceConfig(http_host="127.0.0.1", http_port=port, zenoh_listen=()))
        with pytest.raises(ValueError, match=r"--zenoh-listen tcp/127\.0\.0\.1:\d+: cannot listen"):
            check_ports_free(ServiceConfig(http_port=0, zenoh_listen=(f"tcp/127.0.0.1:{port}",)))
        with pytest.raises(ValueError, match=r"--zenoh-listen tls/127\.0\.0\.1:\d+: cannot listen"):
            check_ports_free(ServiceConfig(http_port=0, zenoh_listen=(f"tls/127.0.0.1:{port}",)))
    check_ports_free(ServiceConfig(http_port=0, zenoh_listen=(f"tcp/127.0.0.1:{port}",)))


def test_zenoh_security_reaches_make_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """ServiceConfig.zenoh_security / insecure_zenoh are what the lifespan's zenoh config is built with;
    listening beyond loopback without authentication stops the start-up (nothing is opened)."""
    import service.api as api
    from service.zenoh_config import ZenohExposureError, free_endpoint
    from service.zenoh_security import ZenohSecurity

    seen: list[dict] = []
    real = api.make_config

    def recording_make_config(**kw):
        seen.append(kw)
        return real(**kw)

    monkeypatch.setattr(api, "make_config", recording_make_config)
    security = ZenohSecurity(users=(("robot", "pw-robot-1"),), publishers=("robot",))
    with TestClient(create_app(_config(tmp_path / "a", zenoh_listen=(free_endpoint(),), zenoh_security=security))) as c:
        assert c.get("/healthz").status_code == 200
    assert seen[-1]["security"] is security and seen[-1]["insecure"] is False
    with pytest.raises(ZenohExposureError):
        with TestClient(create_app(_config(tmp_path / "b", zenoh_listen=("tcp/0.0.0.0:0",)))):
            pass
    assert seen[-1]["security"] is None and seen[-1]["insecure"] is False


def test_without_paths() -> None:
    from service.api_deps import without_paths

    assert without_paths("recorder /srv/d/recordings/r1-20261216T000000.000000Z.mcap is closed") == (
        "recorder r1-20261216T000000.000000Z.mcap is closed"
    )
    assert without_paths("file sofastslam-data/recordings/r1.mcap: bad (/srv/x)") == "file r1.mcap: bad (x)"
    assert without_paths("key sofastslam/robots/x at 1/2 m/s") == "key sofastslam/robots/x at 1/2 m/s"




def test_uniform_tuples_in_the_openapi() -> None:
    """Tuples of one item schema are documented as items + min/maxItems (same constraint); others stay."""
    from service.api import uniform_tuples

    pose = {"type": "array", "prefixItems": [{"type": "number"}] * 3, "minItems": 3, "maxItems": 3}
    mixed = {"type": "array", "prefixItems": [{"type": "number"}, {"type": "string"}], "minItems": 2, "maxItems": 2}
    out = uniform_tuples({"a": {"items": dict(pose)}, "b": [dict(mixed)]})
    assert out["a"]["items"] == {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
    assert out["b"][0] == mixed
    spec = create_app(_config(Path("unused"))).openapi()
    assert "prefixItems" not in str(spec["components"]["schemas"]["Trajectory"])


def _finished_recordings(d: Path, robot: str, n: int) -> list[Path]:
    """``n`` finished (empty) MCAP files named as sessions name them, oldest first."""
    from mcap.writer import Writer

    d.mkdir(parents=True, exist_ok=True)
    out = []
    for k in range(n):
        p = d / f"{robot}-20260101T0000{k:02d}.000000Z.mcap"
        with open(p, "wb") as f:
            w = Writer(f)
            w.start()
            w.finish()
        out.append(p)
    return out


def test_keep_recordings_holds_across_restarts_demo_included(tmp_path: Path) -> None:
    from contextlib import contextmanager

    from service.manager import recorded_robots, recording_files
    from service.options import SessionOptions

    data = tmp_path / "data"
    rec = data / "recordings"
    a = _finished_recordings(rec, "a", 4)
    ab = _finished_recordings(rec, "a-b", 2)  # an id that starts with "a-": never a's files
    sim = _finished_recordings(rec, "sim", 5)
    (rec / "notes.mcap.txt").write_text("not a recording")
    assert recorded_robots(rec) == ["a", "a-b", "sim"]

    @contextmanager
    def demo_keep(services):  # what `serve --demo --demo-keep 1` does before its robot streams
        services.live.manager.set_keep_recordings("sim", 1)
        yield

    cfg = _config(data, session_options=SessionOptions(publish=False, keep_recordings=3))
    with TestClient(create_app(cfg, extras=[demo_keep])) as c:
        assert c.get("/healthz").status_code == 200
        assert recording_files(rec, "a") == a[-3:]  # pruned at start, before any session of this run
        assert recording_files(rec, "a-b") == ab
        assert recording_files(rec, "sim") == sim[-1:]
    assert (rec / "notes.mcap.txt").exists()
    # keep-all (0, the default) deletes nothing
    with TestClient(create_app(_config(data))) as c:
        assert c.get("/healthz").status_code == 200
    assert recording_files(rec, "a") == a[-3:] and recording_files(rec, "sim") == sim[-1:]
