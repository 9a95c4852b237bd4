"""Job store and job runner: lifecycle, progress, cancellation, persistence across restarts."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from service.jobs import JobRunner, JobsConfig, json_safe
from service.storage import JobStore, StorageError
from service_helpers import load_json, wait_for, write_small_log

SCORE_FN = "service_helpers:dispatch"
JOB_TIMEOUT_S = 60.0  # spawn + imports on a loaded 2-core machine


def _runner(tmp_path: Path, **kw) -> JobRunner:
    cfg = JobsConfig(data_dir=tmp_path, score_fn=SCORE_FN, poll_interval_s=0.05, **kw)
    r = JobRunner(JobStore(tmp_path / "jobs.sqlite3"), cfg)
    r.start()
    return r


def _close(r: JobRunner) -> None:
    r.close()
    r.store.close()


def _status(r: JobRunner, jid: str, *statuses: str):
    def check():
        job = r.get(jid)
        return job if job is not None and job.status in statuses else None

    return check


def test_store_transitions_persist_and_requeue(tmp_path: Path) -> None:
    db = tmp_path / "jobs.sqlite3"
    s = JobStore(db)
    a = s.create(options={"seed": 1}, source="upload", input_path="a.mcap")
    b = s.create(options={}, source="upload", input_path="b.mcap")
    assert [j.id for j in s.queued()] == [a.id, b.id]
    assert s.mark_running(a.id).attempts == 1
    assert s.mark_running(a.id) is None  # not queued any more
    assert s.cancel_if_queued(a.id) is None  # running: needs request_cancel
    assert s.set_progress(a.id, 1.7, "x").progress == 1.0
    assert s.mark_running(b.id) is not None
    assert s.request_cancel(b.id).cancel_requested
    s.close()
    # a restart: the running job is re-queued, the one being cancelled is finished as cancelled
    s = JobStore(db)
    assert s.requeue_interrupted() == [a.id]
    ja, jb = s.get(a.id), s.get(b.id)
    assert (ja.status, ja.progress, ja.options, ja.attempts) == ("queued", 0.0, {"seed": 1}, 1)
    assert jb.status == "cancelled" and jb.finished_at is not None
    assert s.mark_succeeded(b.id, report_path="r", plots=[]) is None  # terminal stays terminal
    s.close()


def test_store_rejects_foreign_database(tmp_path: Path) -> None:
    p = tmp_path / "jobs.sqlite3"
    p.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(StorageError, match="expected a sofastslam job database"):
        JobStore(p)


def test_json_safe() -> None:
    np = pytest.importorskip("numpy")
    assert json_safe({"a": np.float64(1.5), "b": np.arange(2), "c": float("nan"), 1: (np.int64(3),)}) == {
        "a": 1.5,
        "b": [0, 1],
        "c": None,
        "1": [3],
    }
    with pytest.raises(TypeError, match="not JSON-serialisable"):
        json_safe({"x": object()})


def test_jobs_succeed_fail_and_cancel(tmp_path: Path) -> None:
    log_path = write_small_log(tmp_path / "in.mcap")
    r = _runner(tmp_path, max_jobs=1)
    try:
        ok = r.submit(log_path, {"behaviour": "count", "particles": 7}, "upload", move=False)
        bad = r.submit(log_path, {"behaviour": "failing"}, "upload", move=False)
        slow = r.submit(log_path, {"behaviour": "slow"}, "upload", move=False)
        queued = r.submit(log_path, {"behaviour": "count"}, "upload", move=False)
        assert r.get(queued.id).status == "queued"
        # max_jobs=1: never more than one running
        done = wait_for(_status(r, ok.id, "succeeded", "failed"), JOB_TIMEOUT_S, "first job")
        assert done.status == "succeeded", done.error
        assert len(r.running_ids) <= 1
        report = load_json(done.report_path)
        assert report["controls"] == 50 and report["observations"] == 6
        assert report["options"] == {"particles": 7} and report["not_finite"] is None
        assert done.plots == ["counts.svg"] and done.progress == 1.0
        failed = wait_for(_status(r, bad.id, "failed"), JOB_TIMEOUT_S, "failing job")
        assert "ValueError: expected a log with truth" in failed.error
        # the slow job reports progress while running, then is cancelled
        wait_for(lambda: (j := r.get(slow.id)).status == "running" and j.progress > 0, JOB_TIMEOUT_S, "progress")
        assert r.get(queued.id).status == "queued"
        assert r.cancel(queued.id).status == "cancelled"  # queued: at once
        t0 = time.monotonic()
        assert r.cancel(slow.id).cancel_requested
        wait_for(_status(r, slow.id, "cancelled"), 10.0, "cancelled slow job")
        assert time.monotonic() - t0 < 10.0
        assert r.get(queued.id).status == "cancelled" and r.get(queued.id).started_at is None
        assert r.cancel("0" * 32) is None
    finally:
        _close(r)
    assert not (tmp_path / "run" / "workers").exists() or not any((tmp_path / "run" / "workers").iterdir())


def test_stubborn_job_is_killed_and_pool_recovers(tmp_path: Path) -> None:
    log_path = write_small_log(tmp_path / "in.mcap")
    r = _runner(tmp_path, max_jobs=1, cancel_grace_s=0.5)
    try:
        stuck = r.submit(log_path, {"behaviour": "stubborn"}, "upload", move=False)
        wait_for(lambda: r.get(stuck.id).progress >= 0.5, JOB_TIMEOUT_S, "stubborn job to start")
        r.cancel(stuck.id)
        wait_for(_status(r, stuck.id, "cancelled"), 15.0, "killed job to be cancelled")
        after = r.submit(log_path, {"behaviour": "count"}, "upload", move=False)
        job = wait_for(_status(r, after.id, "succeeded", "failed"), JOB_TIMEOUT_S, "job after a killed worker")
        assert job.status == "succeeded", job.error
    finally:
        _close(r)


def test_running_job_survives_restart(tmp_path: Path) -> None:
    log_path = write_small_log(tmp_path / "in.mcap")
    r = _runner(tmp_path)
    try:
        job = r.submit(log_path, {"behaviour": "slow", "seconds": 1.5}, "upload")
        assert not log_path.exists()  # moved into the job folder
        wait_for(lambda: r.get(job.id).progress > 0, JOB_TIMEOUT_S, "slow job to run")
    finally:
        t0 = time.monotonic()
        _close(r)
        assert time.monotonic() - t0 < 15.0
    s = JobStore(tmp_path / "jobs.sqlite3")
    assert s.get(job.id).status == "queued"
    s.close()
    # the next service process runs it again, from the start
    r2 = _runner(tmp_path)
    try:
        done = wait_for(_status(r2, job.id, "succeeded", "failed"), JOB_TIMEOUT_S, "re-queued job")
        assert done.status == "succeeded", done.error
        assert done.attempts == 2
        assert load_json(done.report_path) == {"slow": 1.5}
    finally:
        _close(r2)
