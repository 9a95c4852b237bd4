"""Evaluation jobs as Ray tasks (``serve --jobs ray``; issue 15, part 1; docs/ray.md).

One local Ray instance on loopback for the module; its workers find ``tests/service_helpers.py`` (the
scoring functions) through ``PYTHONPATH``, set before Ray starts. Skipped where the ``ray`` extra is
not installed.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import os
from pathlib import Path

import pytest

from service.jobs import JobsBackend, JobsConfig, make_runner
from service.storage import JobStore
from service_helpers import COLD_START_S, api_config, load_json, release_job, wait_for, wait_job, write_small_log

pytestmark = pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                                reason='needs the ray extra: pip install -e ".[ray]"')  # fmt: skip

SCORE_FN = "service_helpers:dispatch"


@pytest.fixture(scope="module")
def ray_local():
    from service.ray_connect import connect

    here = str(Path(__file__).parent)
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = here + (os.pathsep + old if old else "")  # Ray's workers inherit it
    try:
        conn = connect(num_cpus=2)
    finally:
        if old is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = old
    yield conn
    conn.close()


def _runner(tmp_path: Path, logs: str = "object", **kw):
    cfg = JobsConfig(data_dir=tmp_path, score_fn=SCORE_FN, poll_interval_s=0.05,
                     backend=JobsBackend(kind="ray", ray_logs=logs), **kw)  # fmt: skip
    r = make_runner(JobStore(tmp_path / "jobs.sqlite3"), cfg)
    r.start()
    return r


def _close(r) -> None:
    r.close()
    r.store.close()


def _status(r, jid: str, *statuses: str):
    def check():
        job = r.get(jid)
        return job if job is not None and job.status in statuses else None

    return check


@pytest.mark.parametrize("logs", ["object", "shared"])
def test_jobs_succeed_fail_and_cancel_on_ray(ray_local, tmp_path: Path, logs: str) -> None:
    from service.jobs_ray import RayJobRunner

    r = _runner(tmp_path, logs, max_jobs=2)
    assert isinstance(r, RayJobRunner) and r.shared == (logs == "shared")
    try:
        ok = r.submit(write_small_log(tmp_path / "a.mcap", controls=40), {"behaviour": "count", "note": "x"}, "upload")
        bad = r.submit(write_small_log(tmp_path / "b.mcap"), {"behaviour": "failing"}, "upload")
        done = wait_for(_status(r, ok.id, "succeeded", "failed"), COLD_START_S, "the count job")
        assert done.status == "succeeded", done.error
        assert load_json(done.report_path) == {"controls": 40, "observations": 5, "options": {"note": "x"},
                                               "not_finite": None}  # fmt: skip
        assert done.plots == ["counts.svg"] and (r.job_dir(ok.id) / "plots" / "counts.svg").read_text().startswith("<svg")
        failed = wait_for(_status(r, bad.id, "failed"), COLD_START_S, "the failing job")
        assert "expected a log with truth" in failed.error and "sofastslam-job-" not in failed.error
        slow = r.submit(write_small_log(tmp_path / "c.mcap"), {"behaviour": "slow", "seconds": 120}, "upload")
        wait_for(lambda: r.get(slow.id).progress > 0, COLD_START_S, "progress of the slow job")  # through the relay
        r.cancel(slow.id)
        assert wait_for(_status(r, slow.id, "cancelled"), 60, "the cancelled job").status == "cancelled"
    finally:
        _close(r)


def test_a_job_that_ignores_cancellation_is_force_cancelled(ray_local, tmp_path: Path) -> None:
    r = _runner(tmp_path, cancel_grace_s=1.0)
    try:
        job = r.submit(write_small_log(tmp_path / "a.mcap"), {"behaviour": "stubborn"}, "upload")
        wait_for(_status(r, job.id, "running"), COLD_START_S, "the stubborn job to start")
        # (its one progress call comes within the worker's 0.1 s write interval of "started": not seen)
        r.cancel(job.id)
        assert wait_for(_status(r, job.id, "cancelled"), 60, "the killed job").status == "cancelled"
        after = r.submit(write_small_log(tmp_path / "b.mcap"), {"behaviour": "count"}, "upload")
        assert wait_for(_status(r, after.id, "succeeded", "failed"), COLD_START_S, "a job after it").status == "succeeded"
    finally:
        _close(r)


def _ray_service(data_dir: Path, monkeypatch: pytest.MonkeyPatch):
    """A ServiceConfig whose jobs run on Ray. Until service/api.py passes the backend on (the change
    proposed with this test: ``ServiceConfig.jobs_backend`` into ``JobsConfig(backend=...)`` and
    ``make_runner``), the same wiring is patched into service.api here."""
    import service.api as api
    from service.api import ServiceConfig

    backend = JobsBackend(kind="ray", ray_logs="shared")  # the gate file of `gated` is in the service's job folder
    if "jobs_backend" in {f.name for f in dataclasses.fields(ServiceConfig)}:
        return api_config(data_dir, jobs_backend=backend, score_fn="service_helpers:gated")
    monkeypatch.setattr(api, "JobsConfig", functools.partial(JobsConfig, backend=backend))
    monkeypatch.setattr(api, "JobRunner", make_runner)
    return api_config(data_dir, score_fn="service_helpers:gated")


def test_an_evaluation_over_rest_on_ray_survives_a_service_restart(ray_local, tmp_path: Path, monkeypatch) -> None:
    from fastapi.testclient import TestClient

    from service.api import create_app
    from service.jobs_ray import RayJobRunner

    config = _ray_service(tmp_path / "data", monkeypatch)
    body = write_small_log(tmp_path / "in.mcap", controls=48).read_bytes()
    with TestClient(create_app(config)) as client:
        assert isinstance(client.app.state.services.runner, RayJobRunner)
        res = client.post("/v1/evaluations", content=body, headers={"content-type": "application/octet-stream"})
        assert res.status_code in (200, 201, 202), res.text
        jid = res.json()["id"]
        wait_job(client, jid, "running")
        wait_for(lambda: client.get(f"/v1/evaluations/{jid}").json()["progress"] > 0, COLD_START_S, "its progress")
    # the service stopped while the job ran: re-queued in its SQLite
    store = JobStore(tmp_path / "data" / "jobs.sqlite3")
    assert store.get(jid).status == "queued"
    store.close()
    with TestClient(create_app(config)) as client:
        wait_job(client, jid, "running")
        release_job(tmp_path / "data", jid)
        done = wait_job(client, jid, "succeeded", "failed")
        assert done["status"] == "succeeded", done
        assert done["attempts"] == 2
        report = client.get(f"/v1/evaluations/{jid}/report.json")
        assert report.status_code == 200 and report.json()["controls"] == 48
