"""Job store and job runner: lifecycle, progress, cancellation, persistence across restarts; workers (and
multiprocessing's resource tracker) exit within 5 s of a kill -9 of the service; no server paths in job errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from service.jobs import JobRunner, JobsConfig, json_safe, without_paths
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


# ---------------------------------------------------------------------------------------
# workers die with the service, however it died
# ---------------------------------------------------------------------------------------
EXIT_WITHIN_S = 5.0  # the property: every worker and the resource tracker gone this soon after a kill -9
POLL_TIMEOUT_S = 60.0  # generous overall bound on the polling itself
START_TIMEOUT_S = 300.0  # spawn + imports + a cold start on a loaded machine

_SERVICE = r"""
import json, sys, time
from multiprocessing import resource_tracker
from pathlib import Path
from service.jobs import JobRunner, JobsConfig
from service.storage import JobStore
from service_helpers import write_small_log

d = Path(sys.argv[1])
r = JobRunner(JobStore(d / "jobs.sqlite3"),
              JobsConfig(data_dir=d, max_jobs=2, score_fn="service_helpers:dispatch", poll_interval_s=0.05))
r.start()
log = write_small_log(d / "in.mcap")
# "stubborn" jobs report progress once, then compute without calling back (like a GTSAM solve): only the
# workers' own death mechanisms can end them, not the orphan check of the progress callback
jobs = [r.submit(log, {"behaviour": "stubborn"}, "upload", move=False) for _ in range(2)]
deadline = time.monotonic() + float(sys.argv[2])
while time.monotonic() < deadline and not all(
    (j := r.get(x.id)).status == "running" and j.progress >= 0.5 for x in jobs
):
    time.sleep(0.05)
workers = sorted(int(p.name) for p in (d / "run" / "workers").iterdir())
print("PIDS " + json.dumps({"workers": workers, "tracker": resource_tracker._resource_tracker._pid}), flush=True)
time.sleep(600)
"""

_MIDDLE = r"""
import os, subprocess, sys, time
# a parent that starts one child dying with it by one mechanism, reports the child's pid, then waits to be killed
mechanism = sys.argv[1]
code = (
    "import os, sys, time\n"
    "from service.jobs import set_parent_death_signal, start_parent_watchdog\n"
    "ok = set_parent_death_signal() if sys.argv[1] == 'pdeathsig' else start_parent_watchdog(int(sys.argv[2]), 0.1)\n"
    "print('ready' if ok else 'unavailable', flush=True)\n"
    "time.sleep(600)\n"
)
child = subprocess.Popen([sys.executable, "-c", code, mechanism, str(os.getpid())], stdout=subprocess.PIPE, text=True)
print(child.stdout.readline().strip(), child.pid, flush=True)
time.sleep(600)
"""


def _alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie waiting for its new parent to reap it counts as exited)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _exit_times(pids: list[int], t0: float) -> dict[int, float]:
    """Seconds after ``t0`` at which each pid was first seen gone (polled; bounded by POLL_TIMEOUT_S)."""
    gone: dict[int, float] = {}
    while len(gone) < len(pids) and time.monotonic() - t0 < POLL_TIMEOUT_S:
        for pid in pids:
            if pid not in gone and not _alive(pid):
                gone[pid] = time.monotonic() - t0
        time.sleep(0.02)
    return gone


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).parent), *sys.path]))


def _reap(pids: list[int]) -> None:
    for pid in pids:  # only processes this test started (through its subprocess), if they outlived it
        if _alive(pid):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_and_resource_tracker_die_with_a_killed_service(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-c", _SERVICE, str(tmp_path), str(START_TIMEOUT_S)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(),
    )
    pids: list[int] = []
    try:
        line = proc.stdout.readline()  # the script bounds its own wait, so this returns
        assert line.startswith("PIDS "), (line, proc.stderr.read() if proc.poll() is not None else "")
        found = json.loads(line[5:])
        pids = [*found["workers"], found["tracker"]]
        assert len(found["workers"]) == 2 and found["tracker"] is not None, found
        assert all(_alive(p) for p in pids)
        proc.kill()  # kill -9 of the service: no cleanup of any kind runs in it
        t0 = time.monotonic()
        proc.wait(timeout=30)
        gone = _exit_times(pids, t0)
        assert set(gone) == set(pids), f"still running {POLL_TIMEOUT_S} s after the kill: {set(pids) - set(gone)}"
        assert max(gone.values()) < EXIT_WITHIN_S, gone
    finally:
        if proc.poll() is None:
            proc.kill()
        _reap(pids)
        proc.stdout.close()
        proc.stderr.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl and /proc are Linux")
@pytest.mark.parametrize("mechanism", ["pdeathsig", "watchdog"])
def test_each_mechanism_alone_ends_an_orphan(mechanism: str) -> None:
    middle = subprocess.Popen(
        [sys.executable, "-c", _MIDDLE, mechanism], stdout=subprocess.PIPE, text=True, env=_env()
    )
    child = None
    try:
        status, pid = middle.stdout.readline().split()
        child = int(pid)
        assert status == "ready" and _alive(child)
        middle.kill()
        t0 = time.monotonic()
        middle.wait(timeout=30)
        gone = _exit_times([child], t0)
        assert child in gone and gone[child] < EXIT_WITHIN_S, (mechanism, gone)
    finally:
        if middle.poll() is None:
            middle.kill()
        if child is not None:
            _reap([child])
        middle.stdout.close()


def test_job_errors_name_no_server_path(tmp_path: Path) -> None:
    d = tmp_path / "evaluations" / ("a" * 32)
    d.mkdir(parents=True)
    text = f"LogError: {d.resolve()}/input.mcap: bad; also {d}"
    assert without_paths(text, d) == "LogError: input.mcap: bad; also <job>"
    assert str(tmp_path) not in without_paths(f"{d.absolute()}/input.mcap", d)
