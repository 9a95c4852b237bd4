"""``sofastslam experiment ... --ray``: the same rows as the local pool (issue 15, part 1; docs/ray.md).

One local Ray instance on loopback for the module (the command reuses it: ``service.ray_connect``).
Skipped where the ``ray`` extra is not installed.
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest

from _experiment_data import write_short_map

pytestmark = pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                                reason='needs the ray extra: pip install -e ".[ray]"')  # fmt: skip

#: what differs between two runs of the same row: the clocks
TIMES = {"wall_time_s", "time_per_step_ms", "reference_time_s"}
#: the small sweep: 2 settings x 3 seeds x 2 estimators (short map, one loop, M = 5)
SWEEP = ["experiment", "noise", "--runs", "3", "--loops", "1", "--noise", "0.1,1", "0.4,5", "--particles", "5",
         "--estimators", "fastslam1", "sofastslam", "--allow-dirty"]  # fmt: skip


@pytest.fixture(scope="module")
def ray_local():
    from service.ray_connect import connect

    conn = connect(num_cpus=2)
    assert conn.owned and conn.local
    yield conn
    conn.close()


@pytest.fixture(scope="module")
def short_map(tmp_path_factory):
    return write_short_map(tmp_path_factory.mktemp("map"))


def _rows(path: Path) -> list[dict]:
    from clients.experiments.rows_io import read_rows

    return [{k: v for k, v in r.items() if k not in TIMES} for r in read_rows(path)]


def _same(a: list[dict], b: list[dict]) -> bool:
    def eq(x: object, y: object) -> bool:
        return x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y))

    return len(a) == len(b) and all(r.keys() == s.keys() and all(eq(r[k], s[k]) for k in r) for r, s in zip(a, b))


@pytest.fixture(scope="module")
def pool_rows(tmp_path_factory, short_map):
    from clients.cli import main

    out = tmp_path_factory.mktemp("pool")
    assert main([*SWEEP, "--map", short_map, "--jobs", "2", "--out", str(out)]) == 0
    return _rows(out / "runs.csv")


def test_the_instance_listens_on_loopback_only(ray_local):
    import ray

    assert ray_local.address.startswith("127.0.0.1:")
    assert {n["NodeManagerAddress"] for n in ray.nodes() if n["Alive"]} == {"127.0.0.1"}
    assert ray_local.cpus() == 2


def test_a_sweep_on_ray_gives_the_local_pools_rows(ray_local, pool_rows, tmp_path, short_map):
    import json

    from clients.cli import main

    out = tmp_path / "ray"
    assert main([*SWEEP, "--map", short_map, "--ray", "--out", str(out)]) == 0
    rows = _rows(out / "runs.csv")
    assert len(rows) == 2 * 3 * 2 and {r["status"] for r in rows} <= {"ok", "diverged"}
    assert all(math.isfinite(r["smoother_position_rmse_m"]) for r in rows)  # references joined
    assert _same(rows, pool_rows)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["backend"]["backend"] == "ray" and meta["backend"]["logs"] == "ray objects"
    assert meta["backend"]["address"] == ray_local.address and meta["command"].split()[-2:] == ["--ray", "--allow-dirty"]
    assert not (out / "runs.partial.jsonl").exists()
    import ray

    assert ray.is_initialized()  # the command reused the module's instance and left it running


def test_logs_by_path_on_shared_storage_give_the_same_rows(ray_local, pool_rows, tmp_path, short_map):
    """``--ray-logs DIR``: the simulated logs are MCAP files there (kept), read back by the tasks."""
    from clients.cli import main
    from clients.experiments.ray_backend import log_file_name

    out, logs = tmp_path / "ray", tmp_path / "shared"
    argv = [*SWEEP, "--map", short_map, "--runs", "1", "--noise", "0.4,5", "--ray", "--ray-logs", str(logs), "--out", str(out)]
    assert main(argv) == 0
    rows = _rows(out / "runs.csv")
    want = [r for r in pool_rows if r["seed"] == 1 and r["setting"] == "0.4 m, 5 deg"]
    assert len(rows) == 2 and _same(rows, want)
    from clients.experiments import plan as ex

    sc = ex.Scenario(0.4, 5.0, loops=1, map_path=short_map)
    assert [p.name for p in logs.iterdir()] == [log_file_name(sc, 1)]


def test_a_stopped_ray_sweep_resumes_from_its_partial_file(ray_local, pool_rows, tmp_path, short_map):
    """The driver stops after two finished tasks (as a Ctrl-C does); ``--resume`` on Ray ends with the pool's rows."""
    import json

    from clients.cli import main
    from clients.experiments import partial

    out = tmp_path / "ray"
    real = partial.PartialResults.record
    calls = []

    def record_then_stop(self, task, row, lost=False):
        real(self, task, row, lost)
        calls.append(task)
        if len(calls) == 2:
            raise KeyboardInterrupt

    mp = pytest.MonkeyPatch()
    mp.setattr(partial.PartialResults, "record", record_then_stop)
    try:
        assert main([*SWEEP, "--map", short_map, "--runs", "1", "--ray", "--out", str(out)]) == 130
    finally:
        mp.undo()
    lines = (out / "runs.partial.jsonl").read_text().splitlines()
    assert len(lines) == 1 + 2
    assert main([*SWEEP, "--map", short_map, "--runs", "1", "--ray", "--out", str(out), "--resume"]) == 0
    assert _same(_rows(out / "runs.csv"), [r for r in pool_rows if r["seed"] == 1])
    assert json.loads((out / "meta.json").read_text())["resumed"]["tasks_finished_before"] == 2


@pytest.mark.slow
def test_ctrl_c_stops_a_ray_sweep_in_a_terminal_and_leaves_no_process(tmp_path, short_map):
    """SIGINT (Ctrl-C) to the command while its own local instance runs: exit 130 with the resume hint, every
    finished task kept, and none of its child processes (Ray's GCS, raylet and agents) left. Slow: a second
    Ray start (the command's own) and a subprocess's cold imports. Measured by hand: 2-3 s from the signal
    to the exit, a SIGINT to the whole process group behaves the same (Ray's processes block SIGINT)."""
    import signal

    from _experiment_data import all_exit, stop_sweep

    out = tmp_path / "out"
    argv = [*SWEEP, "--map", short_map, "--ray", "--jobs", "2", "--out", str(out)]
    rc, stopped_s, text, children = stop_sweep(argv, out / "runs.partial.jsonl", signal.SIGINT, tmp_path / "err.txt")
    assert rc == 130 and "Traceback" not in text and "--resume" in text and "--ray" in text, text
    assert children and all_exit(children, within_s=10.0)
    assert len((out / "runs.partial.jsonl").read_text().splitlines()) >= 2
