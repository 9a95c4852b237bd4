"""Experiments: the partial-results file, the process-pool backend, and the command's guards and help."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from _experiment_data import all_exit, stop_sweep, write_short_map
from clients import experiments as ex


@pytest.fixture(scope="module")
def short_map(tmp_path_factory):
    return write_short_map(tmp_path_factory.mktemp("map"))


def test_row_codec_keeps_nan_none_and_types(tmp_path):
    from clients.experiments.partial import decode_row, encode_row
    from clients.experiments.rows_io import write_csv

    row = {"a": float("nan"), "b": None, "c": float("inf"), "d": np.float64(0.1), "e": np.int64(7), "f": True,
           "g": "x, \"y\"", "h": 1e-300}  # fmt: skip
    back = decode_row(encode_row(row))
    assert math.isnan(back["a"]) and back["b"] is None and back["c"] == math.inf and back["d"] == 0.1
    assert type(back["e"]) is int and back["e"] == 7 and back["f"] is True and back["g"] == row["g"] and back["h"] == 1e-300
    write_csv(tmp_path / "a.csv", [row])
    write_csv(tmp_path / "b.csv", [back])
    assert (tmp_path / "a.csv").read_text() == (tmp_path / "b.csv").read_text()


def _fake_row(task):
    if isinstance(task, ex.ReferenceTask):
        return {"smoother_position_rmse_m": 0.5 + task.seed, "causal_position_rmse_m": float("nan"), "error": ""}
    return {"setting": task.setting.name, "estimator": task.estimator, "seed": task.seed, "position_rmse_m": 1.0}


def test_partial_file_resume_rules(tmp_path):
    from clients.experiments.partial import PartialResults

    exp = ex.noise_experiment(runs=2, loops=1, levels=[(0.1, 1.0), (0.4, 5.0)], estimators=["fastslam2", "sofastslam"])
    tasks = ex.build_tasks(exp)
    path = tmp_path / "runs.partial.jsonl"
    p = PartialResults.start(path, exp, "sofastslam experiment noise ...")
    assert PartialResults.finished_tasks(path) == 0
    for t in tasks[:3]:
        p.record(t, _fake_row(t))
    p.record(tasks[3], _fake_row(tasks[3]), lost=True)  # its worker died: to be run again
    p.close()
    with open(path, "a") as f:
        f.write('{"kind": "run", "setting": "0.1 m')  # cut short by a kill mid-write
    assert PartialResults.finished_tasks(path) == 5
    r = PartialResults.resume(path, exp)
    assert set(r.done) == {t.key for t in tasks[:3]}
    ref = r.done[tasks[0].key]  # the first task is seed 1's reference: its row as written, NaN kept
    assert ref["smoother_position_rmse_m"] == 1.5 and math.isnan(ref["causal_position_rmse_m"]) and ref["error"] == ""
    r.record(tasks[4], _fake_row(tasks[4]))
    r.close()
    # the file was rewritten without the cut line and the lost task; the new record follows
    assert PartialResults.finished_tasks(path) == 4
    assert set(PartialResults.resume(path, exp).done) == {t.key for t in tasks[:3]} | {tasks[4].key}
    other = ex.noise_experiment(runs=3, loops=1, levels=[(0.1, 1.0), (0.4, 5.0)], estimators=["fastslam2", "sofastslam"])
    with pytest.raises(ValueError, match="another sweep .*seeds"):
        PartialResults.resume(path, other)
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0], "not json", *lines[1:]]) + "\n")
    with pytest.raises(ValueError, match="line 2"):
        PartialResults.resume(path, exp)
    with pytest.raises(ValueError, match="no .*runs.partial.jsonl"):
        PartialResults.resume(tmp_path / "runs.partial.jsonl.missing", exp)


def test_experiment_refuses_to_overwrite_finished_runs(tmp_path, short_map, capsys):
    from clients.cli import main
    from clients.experiments.partial import PartialResults

    exp = ex.noise_experiment(runs=1, loops=1, map_path=short_map, levels=[(0.1, 1.0)], estimators=["fastslam1"])
    p = PartialResults.start(tmp_path / "runs.partial.jsonl", exp, "x")
    t = ex.build_tasks(exp)[0]
    p.record(t, _fake_row(t))
    p.close()
    before = (tmp_path / "runs.partial.jsonl").read_text()
    argv = ["experiment", "noise", "--runs", "1", "--loops", "1", "--map", short_map, "--noise", "0.1,1",
            "--allow-dirty", "--estimators", "fastslam1", "--jobs", "1", "--out", str(tmp_path)]  # fmt: skip
    assert main(argv) == 2
    assert "--resume" in capsys.readouterr().err
    assert (tmp_path / "runs.partial.jsonl").read_text() == before  # nothing lost
    assert main([*argv[:-4], "--estimators", "fastslam2", "--jobs", "1", "--out", str(tmp_path), "--resume"]) == 2
    assert "another sweep" in capsys.readouterr().err


def test_pool_backend_pulls_tasks_as_it_has_room_and_stops_its_workers(short_map):
    import multiprocessing

    from clients.experiments.backends import ProcessPoolBackend

    bad = ex.Setting("bad", 0, ex.Scenario(0.1, 1.0, loops=1, map_path=short_map))  # M = 0: fails fast, after simulating
    pulled = []

    def tasks():
        for seed in range(1, 50):
            pulled.append(seed)
            yield ex.RunTask("noise", bad, "fastslam1", seed)

    before = {p.pid for p in multiprocessing.active_children()}  # other tests' pools may still be ending
    gen = ProcessPoolBackend(jobs=2, max_in_flight=3).run(tasks())
    task, row = next(gen)
    assert len(pulled) == 3  # never all up front: three in flight when the first finished
    assert row["status"] == "failed" and "particles" in row["error"] and row["seed"] == task.seed
    workers = [p for p in multiprocessing.active_children() if p.is_alive() and p.pid not in before]
    assert workers
    gen.close()  # what a Ctrl-C in the caller does (contextlib.closing in run_experiment)
    # the stop terminates the workers (SIGTERM, SIGKILL after 1 s) and joins them for a bounded time; a
    # worker still starting up on a busy machine may take longer to be reaped: allow for it, never wait forever
    deadline = time.monotonic() + 30.0
    while any(p.is_alive() for p in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(p.is_alive() for p in workers)
    assert len(pulled) == 3


def test_experiment_command_is_light_and_its_help_reads_well():
    import subprocess
    import sys

    code = ("import sys, clients.cmd_experiment; "
            "print(sorted(m for m in ('numpy', 'scipy', 'numba', 'matplotlib', 'gtsam', 'zenoh') if m in sys.modules))")  # fmt: skip
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert res.stdout.strip() == "[]"
    help_text = subprocess.run([sys.executable, "-m", "clients.cli", "experiment", "--help"], capture_output=True,
                               text=True, timeout=120, check=True).stdout  # fmt: skip
    assert "95 % confidence" in " ".join(help_text.split()) and "%%" not in help_text and "--resume" in help_text


def test_sigterm_stops_the_sweep_like_ctrl_c(tmp_path, short_map):
    import signal

    out = tmp_path / "out"
    argv = ["experiment", "particles", "--runs", "2", "--loops", "1", "--jobs", "2", "--particles", "5", "20",
            "--map", short_map, "--out", str(out), "--allow-dirty"]  # fmt: skip
    rc, _, text, workers = stop_sweep(argv, out / "runs.partial.jsonl", signal.SIGTERM, tmp_path / "stderr.txt")
    assert rc == 128 + signal.SIGTERM and "Traceback" not in text and "--resume" in text, text
    assert workers and all_exit(workers)  # no worker left running (within 2 s of the exit)
    assert len((out / "runs.partial.jsonl").read_text().splitlines()) >= 2
