"""``POST /v1/evaluations`` with a ROS 2 MCAP bag: raw (default topics) or a form with the mapping; converted
by the bounded, CRC-checking pass, refused with the reason, nothing left behind (docs/rosbag2.md)."""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from _rosbag2_data import T0_NS, mcap_of, odom_msg, odometry_run, rb_msg, ts, write_bag
from clients.rosbag2_export import write_bag as export_bag
from service.api import create_app
from service_helpers import api_config, wait_job, write_small_log

OCTET = {"Content-Type": "application/octet-stream"}
ODOM, RBA = "nav_msgs/msg/Odometry", "sofastslam_msgs/msg/RangeBearingArray"
H = 500_000_000
VAR = (0.04, 0.01, 0.0004)
COV = [0.01, 0.0, 0.0, 0.0001]


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    return tmp_path / "data"


@pytest.fixture
def client(data_dir: Path) -> Iterator[TestClient]:
    with TestClient(create_app(api_config(data_dir, max_upload_bytes=2_000_000))) as c:
        yield c


def _uploads_left(data_dir: Path) -> list[Path]:
    return [p for p in (data_dir / "uploads").rglob("*") if p.is_file()]


def _exported(tmp_path: Path) -> tuple[bytes, int, int, int]:
    cfg, seq = odometry_run()
    export_bag(tmp_path / "exp", cfg, seq, None)
    return mcap_of(tmp_path / "exp").read_bytes(), seq.n_controls, seq.n_epochs, seq.truth_stamps_ns.shape[0]


def _renamed(tmp_path: Path) -> bytes:
    msgs = [("/wheel/odom", ODOM, T0_NS + i * H, odom_msg(T0_NS + i * H, 0.2 * i, 0.0, 0.05 * i, VAR)) for i in range(4)]
    msgs += [("/det", RBA, T0_NS + H, rb_msg(T0_NS + H, [3.0, 4.0], [0.5, -0.5], [1, 2], COV * 2))]
    return mcap_of(write_bag(tmp_path / "ren", msgs)).read_bytes()


def test_a_raw_bag_with_the_default_topics_is_converted(client: TestClient, tmp_path: Path, data_dir: Path) -> None:
    body, n, e, t = _exported(tmp_path)
    r = client.post("/v1/evaluations", content=body, headers=OCTET)
    assert r.status_code == 202, r.text
    ev = r.json()
    assert ev["source"] == "upload:rosbag2"
    assert (ev["input"]["controls"], ev["input"]["observation_epochs"], ev["input"]["truth"]) == (n, e, t)
    assert (ev["input"]["robot_id"], ev["input"]["has_true_map"]) == ("bagbot", True)
    assert ev["options"]["seed"] == 7  # the bag's run config
    assert _uploads_left(data_dir) == []
    job_input = data_dir / "evaluations" / ev["id"] / "input.mcap"
    assert job_input.read_bytes()[:8] == b"\x89MCAP0\r\n" and b"ros2" not in job_input.read_bytes()[:40]


def test_a_form_maps_the_topics(client: TestClient, tmp_path: Path, data_dir: Path) -> None:
    body = _renamed(tmp_path)
    files = {"file": ("bag.mcap", body, "application/octet-stream")}
    r = client.post("/v1/evaluations?particles=10", files=files, data={"odom": "/wheel/odom", "landmarks": "/det"})
    assert r.status_code == 202, r.text
    assert (r.json()["input"]["controls"], r.json()["input"]["observation_epochs"]) == (3, 1)
    assert r.json()["options"]["particles"] == 10
    # without the mapping the defaults do not match this bag
    r = client.post("/v1/evaluations", content=body, headers=OCTET)
    assert r.status_code == 422 and "no topic /odom" in r.json()["detail"] and "/wheel/odom" in r.json()["detail"]
    r = client.post("/v1/evaluations", files=files, data={"odom": "/wheel/odom", "landmarks": "/det", "sigma_range": "-1"})
    assert r.status_code == 422 and "sigma_range" in r.json()["detail"]
    r = client.post("/v1/evaluations", files=files, data={"odom": "/wheel/odom", "bogus": "1"})
    assert r.status_code == 422 and "bogus" in r.json()["detail"]
    r = client.post("/v1/evaluations", files=files, data={"odom": "/wheel/odom", "landmarks": "/det", "control_noise": "1,2"})
    assert r.status_code == 422 and "control_noise" in r.json()["detail"]
    r = client.post("/v1/evaluations", files={"other": ("bag.mcap", body, "application/octet-stream")})
    assert r.status_code == 422 and "named 'file'" in r.json()["detail"]
    assert _uploads_left(data_dir) == []


def test_a_form_with_a_sofastslam_log_is_415(client: TestClient, tmp_path: Path, data_dir: Path) -> None:
    log = write_small_log(tmp_path / "small.mcap").read_bytes()
    r = client.post("/v1/evaluations", files={"file": ("x.mcap", log, "application/octet-stream")}, data={"odom": "/o"})
    assert r.status_code == 415 and "application/octet-stream" in r.json()["detail"]
    assert client.post("/v1/evaluations", content=log, headers=OCTET).status_code == 202  # raw: as before
    assert _uploads_left(data_dir) == []


def _crc_bag(corrupt: bool) -> bytes:
    """A ROS 2 bag written by the mcap library (chunk and data CRCs), as rosbag2's MCAP plugin writes one."""
    from mcap.writer import CompressionType, Writer

    store = ts()
    buf = io.BytesIO()
    w = Writer(buf, compression=CompressionType.NONE)
    w.start(profile="ros2", library="test")
    chans = {}
    for topic, typ in (("/odom", ODOM), ("/landmarks", RBA)):
        sid = w.register_schema(name=typ, encoding="ros2msg", data=store.generate_msgdef(typ, ros_version=2)[0].encode())
        chans[topic] = w.register_channel(topic=topic, message_encoding="cdr", schema_id=sid)
    for i in range(5):
        t = T0_NS + i * H
        w.add_message(chans["/odom"], t, bytes(store.serialize_cdr(odom_msg(t, 0.1 * i, 0.0, 0.0, VAR), ODOM)), t)
    w.add_message(chans["/landmarks"], T0_NS + H, bytes(store.serialize_cdr(rb_msg(T0_NS + H, [3.0], [0.5], [1], COV), RBA)), T0_NS + H)
    w.finish()
    data = bytearray(buf.getvalue())
    if corrupt:
        at = data.index(b"base_link") + 2  # inside a message of the chunk
        data[at] ^= 0x20
    return bytes(data)


def test_the_verified_pass_checks_a_bag_s_crcs(client: TestClient, data_dir: Path) -> None:
    r = client.post("/v1/evaluations", content=_crc_bag(False), headers=OCTET)
    assert r.status_code == 202, r.text
    assert r.json()["input"]["controls"] == 4
    r = client.post("/v1/evaluations", content=_crc_bag(True), headers=OCTET)
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert "CRC" in detail and "byte offset" in detail and "uploads" not in detail
    assert _uploads_left(data_dir) == []


def test_a_bag_past_the_size_limit_is_413(client: TestClient, tmp_path: Path, data_dir: Path) -> None:
    body = _renamed(tmp_path) + b"\x00" * 2_000_000
    r = client.post("/v1/evaluations", files={"file": ("bag.mcap", body, "application/octet-stream")})
    assert r.status_code == 413
    assert _uploads_left(data_dir) == []


def test_the_openapi_describes_the_form(client: TestClient) -> None:
    content = client.get("/openapi.json").json()["paths"]["/v1/evaluations"]["post"]["requestBody"]["content"]
    props = content["multipart/form-data"]["schema"]["properties"]
    assert {"file", "odom", "landmarks", "truth", "control_noise", "sigma_range", "sigma_bearing"} <= set(props)
    assert "application/octet-stream" in content


def test_the_converted_log_is_scored(tmp_path: Path) -> None:
    """A real worker scores the converted log (a small counting score function)."""
    body, n, e, _ = _exported(tmp_path)
    cfg = api_config(tmp_path / "d", max_upload_bytes=2_000_000, score_fn="service_helpers:count_messages")
    with TestClient(create_app(cfg)) as c:
        r = c.post("/v1/evaluations", content=body, headers=OCTET)
        assert r.status_code == 202, r.text
        done = wait_job(c, r.json()["id"], "succeeded", "failed")
        assert done["status"] == "succeeded", done
        report = json.loads(c.get(f"/v1/evaluations/{r.json()['id']}/report.json").content)
        assert (report["controls"], report["observations"]) == (n, e)


def test_an_upload_s_missing_topic_names_the_form_fields(client: TestClient, tmp_path: Path) -> None:
    r = client.post("/v1/evaluations", content=_renamed(tmp_path), headers=OCTET)
    detail = r.json()["detail"]
    assert r.status_code == 422 and "no topic /odom" in detail
    assert "map them with the form fields odom, landmarks, truth" in detail and "--odom" not in detail


def test_a_truncated_bag_missing_its_topics_says_it_was_cut(client: TestClient, tmp_path: Path, data_dir: Path) -> None:
    body, *_ = _exported(tmp_path)
    cut = body[: len(body) // 3]
    r = client.post("/v1/evaluations", content=cut, headers=OCTET)
    detail = r.json()["detail"]
    assert r.status_code == 422 and "no topic /odom" in detail, detail
    assert "the file is truncated: no footer, cut inside the record at byte offset" in detail
    assert f"of {len(cut)} bytes; only the 0 complete chunk(s) before the cut were read" in detail
    assert _uploads_left(data_dir) == []
