"""End to end: ``sofastslam serve`` as a subprocess, a seeded one-loop scenario over Zenoh,
REST until the last message is processed, the recording, an evaluation job, SIGTERM.

Every wait is bounded; the service is killed in ``finally`` if anything goes wrong.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from clients.http_client import ServiceClient
from clients.publish import open_client_session, publish_messages
from clients.simulator import SimConfig, simulate
from estimators.base import FilterConfig, make_estimator
from estimators.runner import run_sequence
from service.messages import PoseEstimate
from service.mcaplog import messages_from_sequence, read_log, read_sequence, write_sequence
from service.zenoh_config import free_endpoint, free_port
from service_helpers import wait_for

ROBOT = "e2e"
SEED = 11
START_TIMEOUT_S = 60.0
PROCESS_TIMEOUT_S = 180.0
EVALUATION_TIMEOUT_S = 420.0
STOP_TIMEOUT_S = 60.0
CLI_RUN = {"capture_output": True, "text": True, "timeout": 60.0}


def _tail(path: Path, n: int = 4000) -> str:
    try:
        return path.read_text(errors="replace")[-n:]
    except OSError:
        return ""


@pytest.fixture
def service(tmp_path: Path):
    """A running ``sofastslam serve`` on free loopback ports: (process, base URL, zenoh endpoint, data dir, log)."""
    endpoint = free_endpoint()
    port = free_port()
    data = tmp_path / "data"
    log_path = tmp_path / "serve.log"
    env = {k: v for k, v in os.environ.items() if not k.startswith("SOFASTSLAM_")}
    env["PYTHONUNBUFFERED"] = "1"
    cmd = [
        sys.executable, "-m", "clients.cli", "serve",
        "--http", f"127.0.0.1:{port}",
        "--zenoh-listen", endpoint,
        "--data-dir", str(data),
        "--max-jobs", "1",
    ]  # fmt: skip
    with open(log_path, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=tmp_path)
    url = f"http://127.0.0.1:{port}"
    try:
        def up() -> bool:
            if proc.poll() is not None:
                raise AssertionError(f"serve exited with {proc.returncode}:\n{_tail(log_path)}")
            try:
                return httpx.get(f"{url}/healthz", timeout=2.0).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(up, START_TIMEOUT_S, "the service to answer /healthz", interval_s=0.2)
        yield proc, url, endpoint, data, log_path
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)


def test_serve_end_to_end(service, tmp_path: Path) -> None:
    proc, url, endpoint, data, log_path = service
    run_config, seq = simulate(SimConfig(loops=1, seed=SEED, robot_id=ROBOT))
    messages = list(messages_from_sequence(run_config, seq))
    n_controls, n_epochs = seq.n_controls, seq.n_epochs
    assert run_config.seed == SEED and n_controls > 5000

    # publish the scenario as fast as possible (flow-controlled on the session's counters)
    with open_client_session([endpoint]) as zs:
        publish_messages(zs, messages, rate=0, wait=True, wait_timeout=PROCESS_TIMEOUT_S)

    with ServiceClient(url, timeout_s=60.0) as c:
        def processed():
            st = c.status(ROBOT)
            return st if st.controls_processed == n_controls and st.observations_processed == n_epochs else None

        st = wait_for(processed, PROCESS_TIMEOUT_S, "the last message to be processed", interval_s=0.2)
        assert st.rejected == {} and st.dropped == {} and st.late == {} and st.seq_gaps == {}
        assert st.seed == SEED and st.truth_received == len(seq.truth_stamps_ns)
        pose = c.pose(ROBOT)
        assert pose.controls_processed == n_controls and pose.observations_processed == n_epochs

        # the offline run of the same log and seed
        offline_log = tmp_path / "offline.mcap"
        write_sequence(offline_log, run_config, seq)
        oseq = read_sequence(offline_log)
        est = make_estimator(
            run_config.estimator,
            FilterConfig.from_sequence(oseq, particles=run_config.particles),
            np.random.default_rng(SEED),
        )
        offline = run_sequence(est, oseq)
        truth_final = seq.truth_poses[-1]
        err_online = math.hypot(pose.x - truth_final[0], pose.y - truth_final[1])
        err_offline = math.hypot(*(offline.final.pose[:2] - truth_final[:2]))
        assert err_online == pytest.approx(err_offline, abs=1e-6), (pose, offline.final.pose)
        assert (pose.x, pose.y) == pytest.approx(tuple(offline.final.pose[:2]), abs=1e-6)
        assert err_online < 25.0  # a guard against gross failure only (the match above is the check)

        # the recording (a live, finished snapshot) reads back with every input message
        rec = c.download_recording(ROBOT, tmp_path / "recording.mcap")
        lg = read_log(rec, recover=False)
        published = read_log(offline_log)
        assert lg.config == run_config
        assert lg.controls == published.controls and len(lg.controls) == n_controls
        assert lg.observations == published.observations and len(lg.observations) == n_epochs
        assert lg.truth == published.truth and lg.true_map == published.true_map
        assert lg.topic_counts.get("/slam/estimate", 0) >= n_controls

        # the CLI against the live service
        cli = [sys.executable, "-m", "clients.cli"]
        out = subprocess.run([*cli, "pose", "--robot", ROBOT, "--url", url, "--json"], **CLI_RUN)
        assert out.returncode == 0, out.stderr
        assert PoseEstimate.model_validate_json(out.stdout) == c.pose(ROBOT)
        out = subprocess.run([*cli, "pose", "--robot", ROBOT, "--url", url], **CLI_RUN)
        assert out.returncode == 0 and out.stdout.startswith(f"{ROBOT}: ") and "heading [deg]" in out.stdout, out.stderr
        assert "1-sigma" in out.stdout
        out = subprocess.run([*cli, "map", "--robot", ROBOT, "--url", url], **CLI_RUN)
        assert out.returncode == 0 and f"{ROBOT}: {len(c.map(ROBOT).landmarks)} landmarks" in out.stdout, out.stderr
        out = subprocess.run([*cli, "status", "--url", url], **CLI_RUN)
        assert out.returncode == 0 and out.stdout.splitlines()[1].startswith(ROBOT), out.stderr
        out = subprocess.run([*cli, "status", "--robot", "nobody", "--url", url], **CLI_RUN)
        assert out.returncode == 1 and "unknown" in out.stderr and "HTTP 404" in out.stderr

        # evaluate the recording with `sofastslam evaluate`: a succeeded job whose report carries the GTSAM comparison
        out = subprocess.run(
            [*cli, "evaluate", str(rec), "--url", url, "--out", str(tmp_path / "eval"), "--json"],
            capture_output=True, text=True, timeout=EVALUATION_TIMEOUT_S,
        )  # fmt: skip
        assert out.returncode == 0, f"{out.stderr[-3000:]}\n{_tail(log_path)}"
        assert "running" in out.stderr and "succeeded" in out.stderr  # the followed progress
        report = json.loads(out.stdout)
        urls = report.pop("urls")  # the evaluation, its report and plots by URL
        assert json.loads((tmp_path / "eval" / "report.json").read_text()) == report
        (job,) = c._get("/v1/evaluations").json()["evaluations"]
        assert job["status"] == "succeeded" and job["options"] == {
            "estimator": run_config.estimator,
            "particles": run_config.particles,
            "seed": SEED,
        }
        for key in ("filter_vs_reference", "reference_vs_truth", "causal_reference_vs_truth", "smoother"):
            assert key in report, key
        assert report["smoother"]["keyframes"] > 0 and report["filter_vs_reference"]["path_rmse_m"] is not None
        offline_err_after_last_control = float(np.hypot(*(offline.mean_poses[-1, :2] - truth_final[:2])))
        assert report["filter_vs_truth"]["final_position_error_m"] == pytest.approx(offline_err_after_last_control, abs=1e-6)
        assert report["seed"] == SEED and report["particles"] == run_config.particles
        for name in job["links"]["plots"]:
            assert (tmp_path / "eval" / name).stat().st_size > 0, name
        assert urls["report"] == f"{url}/v1/evaluations/{job['id']}/report.json"
        assert urls["plots"] == {n: f"{url}{p}" for n, p in job["links"]["plots"].items()} and urls["plots"]

    # SIGTERM: a clean shutdown (uvicorn re-raises the signal after the lifespan cleanup)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    rc = proc.wait(timeout=STOP_TIMEOUT_S)
    text = _tail(log_path, 200_000)
    assert rc in (0, -signal.SIGTERM), text[-4000:]
    assert time.monotonic() - t0 < STOP_TIMEOUT_S
    assert "Application shutdown complete" in text and "sofastslam service stopped" in text
    assert "Traceback" not in text, text[-4000:]
    # every recording is finished (summary and footer written): it reads without recovery
    recordings = sorted((data / "recordings").glob("*.mcap"))
    assert recordings, "no recording written"
    final_log = read_log(recordings[-1], recover=False)
    assert len(final_log.controls) == n_controls and not final_log.recovered
