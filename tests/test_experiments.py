"""Experiments: statistics (pure functions), progress bar, each experiment end to end on a short scenario,
and Ctrl-C then --resume of a sweep (the partial file and the backends: tests/test_experiments_partial.py)."""

from __future__ import annotations

import io
import math
import os

import numpy as np
import pytest

from _experiment_data import _signal_lines, all_exit, stop_sweep, write_short_map
from clients import experiments as ex

# ---------------------------------------------------------------------------------------------
# statistics


def test_mean_ci_known_sample():
    iv = ex.mean_ci([1.0, 2.0, 3.0, 4.0, 5.0])
    # t_{0.975, 4} = 2.7764451, s = sqrt(2.5)
    h = 2.7764451051977987 * math.sqrt(2.5) / math.sqrt(5.0)
    assert iv.n == 5 and iv.mean == pytest.approx(3.0)
    assert iv.lo == pytest.approx(3.0 - h, rel=1e-9) and iv.hi == pytest.approx(3.0 + h, rel=1e-9)
    assert iv.std == pytest.approx(math.sqrt(2.5)) and iv.median == 3.0
    # a 99 % interval is wider, non-finite values are left out
    wide = ex.mean_ci([1.0, 2.0, 3.0, 4.0, 5.0, float("nan"), float("inf")], confidence=0.99)
    assert wide.n == 5 and wide.hi - wide.lo > iv.hi - iv.lo


def test_mean_ci_degenerate():
    one = ex.mean_ci([2.5])
    assert one.n == 1 and one.mean == 2.5 and math.isnan(one.lo) and one.fmt() == "2.50"
    none = ex.mean_ci([float("nan")])
    assert none.n == 0 and math.isnan(none.mean) and none.fmt() == "n/a"
    with pytest.raises(ValueError):
        ex.mean_ci([1.0, 2.0], confidence=1.0)


def test_mean_ci_coverage():
    # the t interval covers the true mean about 95 % of the time for small normal samples
    rng = np.random.default_rng(0)
    hits = sum(iv.lo < 1.0 < iv.hi for iv in (ex.mean_ci(rng.normal(1.0, 2.0, 6)) for _ in range(4000)))
    assert 0.935 < hits / 4000 < 0.965


def test_paired_difference_known_values_and_nan_pairs():
    a = [1.0, 2.0, 3.0, float("nan")]
    b = [0.5, 1.5, 2.0, 1.0]
    d = ex.paired_difference(a, b)
    assert d.n_pairs == 3 and d.wins == 0
    h = 4.302652729911275 * math.sqrt(1.0 / 12.0) / math.sqrt(3.0)  # s of (0.5, 0.5, 1) = sqrt(1/12)
    assert d.diff.mean == pytest.approx(2.0 / 3.0)
    assert d.diff.lo == pytest.approx(2.0 / 3.0 - h) and d.diff.hi == pytest.approx(2.0 / 3.0 + h)
    assert 0.0 < d.p_wilcoxon <= 1.0
    with pytest.raises(ValueError):
        ex.paired_difference([1.0], [1.0, 2.0])


def test_paired_difference_is_paired():
    # large between-seed spread, tiny consistent improvement: only a paired test sees it
    rng = np.random.default_rng(1)
    base = rng.lognormal(1.5, 0.6, 40)
    better = base - 0.05 - 0.01 * rng.random(40)
    d = ex.paired_difference(better, base)
    assert d.diff.hi < 0 and d.wins == 40 and d.p_wilcoxon < 1e-6
    assert ex.claim_verdict(d) == ex.HOLDS
    assert ex.claim_verdict(ex.paired_difference(base, better)) == ex.CONTRADICTED
    unpaired = ex.mean_ci(better).hi > ex.mean_ci(base).lo  # the marginal intervals overlap
    assert unpaired


def test_verdicts():
    noise = np.random.default_rng(2).normal(0.0, 1.0, 30)
    assert ex.claim_verdict(ex.paired_difference(noise, np.zeros(30))) == ex.INCONCLUSIVE
    assert ex.claim_verdict(ex.paired_difference([1.0], [2.0])) == ex.INCONCLUSIVE
    assert ex.combine_verdicts([ex.HOLDS, ex.HOLDS]) == ex.HOLDS
    assert ex.combine_verdicts([ex.HOLDS, ex.INCONCLUSIVE]) == ex.INCONCLUSIVE
    assert ex.combine_verdicts([ex.HOLDS, ex.CONTRADICTED, ex.INCONCLUSIVE]) == ex.CONTRADICTED
    assert ex.combine_verdicts([]) == ex.INCONCLUSIVE
    low = np.linspace(0.1, 0.5, 20)
    v, d = ex.trend_verdict(low, low + 1.0 + 0.1 * np.sin(np.arange(20)))
    assert v == ex.HOLDS and d.diff.mean == pytest.approx(1.0, abs=0.1)
    assert ex.trend_verdict(low + 1.0, low)[0] == ex.CONTRADICTED


def test_is_diverged():
    assert not ex.is_diverged(3.0)
    assert ex.is_diverged(ex.DIVERGENCE_RMSE_M + 0.1)
    assert ex.is_diverged(float("nan")) and ex.is_diverged(float("inf"))


def _row(setting, est, seed, rmse, wall, m=100, status="ok"):
    return {
        "experiment": "noise", "setting": setting, "estimator": est, "particles": m, "sigma_r_m": 0.1,
        "sigma_b_deg": 1.0, "seed": seed, "position_rmse_m": rmse, "final_position_error_m": rmse,
        "heading_rmse_rad": 0.01, "nees_pose_mean": 3.0, "wall_time_s": wall, "time_per_step_ms": wall,
        "diverged": status != "ok", "status": status, "smoother_position_rmse_m": 0.5,
        "causal_position_rmse_m": 1.0, "loops": 1, "n_controls": 1000, "n_epochs": 100, "error": "",
    }  # fmt: skip


def test_summarize_claims_on_synthetic_rows():
    rng = np.random.default_rng(3)
    rows = []
    for k, name in enumerate(["low", "mid", "high"]):
        for s in range(25):
            base = rng.lognormal(1.0, 0.3)
            rows.append(_row(name, "fastslam2", s, base + 0.5 * k + 1.0, 2.0))
            rows.append(_row(name, "ufastslam", s, base + 0.2 * k + 1.0, 2.5))
            rows.append(_row(name, "sofastslam", s, base, 1.0 + 0.01 * s))
    rows.append(_row("high", "fastslam1", 0, float("nan"), float("nan"), status="failed"))
    summ = ex.summarize(rows)
    assert summ["estimators"] == ["fastslam1", "fastslam2", "ufastslam", "sofastslam"]
    assert [s["setting"] for s in summ["settings"]] == ["low", "mid", "high"]
    assert all(s["more_accurate"] == ex.HOLDS and s["fastest"] == ex.HOLDS for s in summ["settings"])
    hi = summ["settings"][2]
    assert hi["estimators"]["fastslam1"]["failed"] == 1 and hi["estimators"]["fastslam1"]["position_rmse_m"].n == 0
    assert hi["differences"]["sofastslam-fastslam2"]["position_rmse_m"].diff.mean == pytest.approx(-2.0)
    assert summ["claims"]["gap_grows_fastslam2"]["verdict"] == ex.HOLDS
    assert summ["claims"]["gap_grows_fastslam2"]["gap_change"].diff.mean == pytest.approx(1.0)
    assert summ["claims"]["more_accurate_every_setting"] == ex.HOLDS
    md = ex.markdown_tables(summ)
    assert "| high | 100 |" in md and "(0 div., 1 failed)" in md and "holds" in md
    # SOFastSLAM worse at one setting -> contradicted there and overall
    worse = [dict(r, position_rmse_m=r["position_rmse_m"] + 5.0) if r["estimator"] == "sofastslam" and r["setting"] == "mid" else r for r in rows]
    summ2 = ex.summarize(worse)
    assert summ2["settings"][1]["more_accurate"] == ex.CONTRADICTED
    assert summ2["claims"]["more_accurate_every_setting"] == ex.CONTRADICTED


def test_progress_eta_and_lines():
    t = [0.0]
    buf = io.StringIO()
    bar = ex.Progress(total_weight=10.0, total_items=4, label="x", stream=buf, log_interval_s=0.0, clock=lambda: t[0])
    assert math.isinf(bar.eta_s())
    t[0] = 5.0
    bar.update(2.5)
    assert bar.eta_s() == pytest.approx(15.0)  # a quarter of the work in 5 s
    t[0] = 10.0
    bar.update(2.5, failed=True)
    assert bar.eta_s() == pytest.approx(10.0)
    lines = buf.getvalue().splitlines()
    assert len(lines) == 2 and "2/4" in lines[-1] and "ETA 00:10" in lines[-1] and "failed/diverged 1" in lines[-1]
    assert " 50.0%" in lines[-1]


# ---------------------------------------------------------------------------------------------
# end to end on a short scenario: structure of the outputs, and every number equals a direct run

#: the tests run in a working tree that may hold uncommitted changes (tests/test_experiments_provenance.py
#: checks the refusal itself)
DIRTY = ["--allow-dirty"]


@pytest.fixture(scope="module")
def short_map(tmp_path_factory):
    return write_short_map(tmp_path_factory.mktemp("map"))


def _experiment(tmp_path_factory, short_map, name, extra):
    from clients.cli import main

    out = tmp_path_factory.mktemp(name)
    argv = ["experiment", name, "--runs", "2", "--loops", "1", "--map", short_map, "--out", str(out), *extra, *DIRTY]
    assert main(argv) == 0
    return out


@pytest.fixture(scope="module")
def noise_out(tmp_path_factory, short_map):
    # --jobs 2: the spawned worker-process path
    return _experiment(tmp_path_factory, short_map, "noise", ["--jobs", "2", "--noise", "0.1,1", "0.4,5"])


@pytest.fixture(scope="module")
def particles_out(tmp_path_factory, short_map):
    return _experiment(tmp_path_factory, short_map, "particles", ["--jobs", "1", "--particles", "5", "20"])


@pytest.fixture(scope="module")
def timing_out(tmp_path_factory, short_map):
    return _experiment(tmp_path_factory, short_map, "timing", ["--particles", "5", "10"])


def _check_structure(out, experiment, settings, pngs):
    import csv

    with open(out / "runs.csv", newline="") as f:
        reader = csv.DictReader(f)
        assert set(ex.CSV_COLUMNS) <= set(reader.fieldnames)
        rows = list(reader)
    # one row per (setting, estimator, seed), none dropped
    keys = {(r["setting"], r["estimator"], r["seed"]) for r in rows}
    assert len(rows) == len(keys) == len(settings) * 4 * 2
    assert {r["setting"] for r in rows} == set(settings) and {r["seed"] for r in rows} == {"1", "2"}
    assert all(r["experiment"] == experiment and r["status"] in ("ok", "diverged", "failed") for r in rows)
    md = (out / "results.md").read_text()
    assert f"# Experiment `{experiment}`" in md and "sofastslam experiment " + experiment in md
    assert "cpu" in md.lower() and "sofastslam " + ex.software_version() in md
    for s in settings:
        assert f"| {s} |" in md
    for p in pngs:
        data = (out / p).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert not (out / "runs.partial.jsonl").exists()
    return ex.read_rows(out / "runs.csv"), md


def _direct(tmp_path, short_map, row, capsys, with_references=False):
    """``sofastslam simulate`` + ``sofastslam run`` (and ``score``) of one row's log and seed."""
    import json

    from clients.cli import main

    log_path = tmp_path / f"s{row['seed']}_{row['sigma_r_m']}_{row['sigma_b_deg']}.mcap"
    if not log_path.exists():
        sc = ex.Scenario(row["sigma_r_m"], row["sigma_b_deg"], loops=1, map_path=short_map)
        sim = ["simulate", *sc.simulate_args(row["seed"]), "-o", str(log_path)]
        # the flags are explicit: the default --sigma-g is degrees(radians(3)) = 3.0000000000000004
        assert sim[sim.index("--sigma-g") + 1] == "3.0" and sim[sim.index("--sigma-b") + 1] == repr(row["sigma_b_deg"])
        assert main(sim) == 0
    capsys.readouterr()
    assert main(["run", str(log_path), "--estimator", row["estimator"], "--particles", str(row["particles"]),
                 "--seed", str(row["seed"]), "--json"]) == 0  # fmt: skip
    res = json.loads(capsys.readouterr().out)
    ref = None
    if with_references:
        rep = tmp_path / "report.json"
        assert main(["score", str(log_path), "--estimator", row["estimator"], "--particles", str(row["particles"]),
                     "--seed", str(row["seed"]), "--quiet", "--report", str(rep)]) == 0  # fmt: skip
        ref = json.loads(rep.read_text())
    return res, ref


def _same(a, b):
    if a is None or (isinstance(a, float) and math.isnan(a)):
        return b is None or (isinstance(b, float) and math.isnan(b))
    return a == b  # exactly: the same computation on the same data


METRICS = ("position_rmse_m", "final_position_error_m", "heading_rmse_rad", "nees_pose_mean")


def test_noise_experiment_outputs_and_direct_run(noise_out, tmp_path, short_map, capsys):
    rows, md = _check_structure(noise_out, "noise", ["0.1 m, 1 deg", "0.4 m, 5 deg"], ["rmse_bars.png", "rmse_box.png", "rmse_differences.png"])
    assert "SOFastSLAM − FastSLAM 2.0" in md and "SOFastSLAM − UFastSLAM" in md
    assert all(r["particles"] == 100 for r in rows)
    # references are per (scenario, seed): identical across estimators, different across noise levels
    for s in ("0.1 m, 1 deg", "0.4 m, 5 deg"):
        for seed in (1, 2):
            vals = {(r["smoother_position_rmse_m"], r["causal_position_rmse_m"]) for r in rows if r["setting"] == s and r["seed"] == seed}
            assert len(vals) == 1 and all(math.isfinite(v) and v > 0 for v in next(iter(vals)))
    by = {(r["setting"], r["estimator"], r["seed"]): r for r in rows}
    # a direct run of two rows (the second also scored, which gives the references)
    for key, with_ref in ((("0.1 m, 1 deg", "fastslam2", 1), False), (("0.4 m, 5 deg", "sofastslam", 2), True)):
        row = by[key]
        res, rep = _direct(tmp_path, short_map, row, capsys, with_references=with_ref)
        for k in METRICS:
            assert _same(row[k], res[k]), (key, k, row[k], res[k])
        assert row["n_controls"] == res["n_controls"] and row["n_epochs"] == res["n_epochs"]
        assert row["status"] == ("ok" if res["position_rmse_m"] < ex.DIVERGENCE_RMSE_M else "diverged")
        if rep is not None:
            for k in METRICS[:3]:
                assert _same(row[k], rep["filter_vs_truth"][k]), k
            assert row["smoother_position_rmse_m"] == pytest.approx(rep["reference_vs_truth"]["position_rmse_m"], rel=1e-9)
            assert row["causal_position_rmse_m"] == pytest.approx(rep["causal_reference_vs_truth"]["position_rmse_m"], rel=1e-9)


def test_particles_experiment_outputs_and_direct_run(particles_out, tmp_path, short_map, capsys):
    rows, md = _check_structure(particles_out, "particles", ["M=5", "M=20"],
                                ["rmse_vs_m.png", "rmse_differences.png", "time_vs_m.png", "time_per_step_vs_m.png"])  # fmt: skip
    assert {r["particles"] for r in rows} == {5, 20}
    # one data set for every M: the references of a seed are shared by all settings
    for seed in (1, 2):
        assert len({r["smoother_position_rmse_m"] for r in rows if r["seed"] == seed}) == 1
    row = next(r for r in rows if r["setting"] == "M=5" and r["estimator"] == "ufastslam" and r["seed"] == 2)
    res, _ = _direct(tmp_path, short_map, row, capsys)
    for k in METRICS:
        assert _same(row[k], res[k]), k


def test_timing_experiment_outputs(timing_out, tmp_path, short_map, capsys):
    rows, md = _check_structure(timing_out, "timing", ["M=5", "M=10"], ["time_vs_m.png", "time_differences.png", "time_per_step_vs_m.png"])
    assert "Wall time per run" in md and "SOFastSLAM fastest?" in md
    meta = __import__("json").loads((timing_out / "meta.json").read_text())
    assert meta["jobs"] == 1 and meta["machine"]["cpu_count"] >= 1  # timing runs one at a time by default
    for r in rows:
        assert r["wall_time_s"] > 0 and r["time_per_step_ms"] == pytest.approx(1e3 * r["wall_time_s"] / r["n_controls"])
        assert math.isnan(r["smoother_position_rmse_m"])  # no references in the timing experiment
    row = next(r for r in rows if r["setting"] == "M=10" and r["estimator"] == "sofastslam" and r["seed"] == 1)
    res, _ = _direct(tmp_path, short_map, row, capsys)
    for k in METRICS:
        assert _same(row[k], res[k]), k


def test_from_csv_rebuilds_the_report(particles_out, tmp_path):
    from clients.cli import main

    assert main(["experiment", "particles", "--from-csv", str(particles_out / "runs.csv"), "--out", str(tmp_path)]) == 0
    assert (tmp_path / "results.md").read_text() == (particles_out / "results.md").read_text()
    assert (tmp_path / "rmse_vs_m.png").exists()


def test_failed_run_is_recorded_not_dropped():
    st = ex.Setting("bad", 0, ex.Scenario(0.1, 1.0, loops=1))  # M = 0 is rejected by the estimator's config
    row = ex.execute(ex.RunTask("noise", st, "sofastslam", 1))
    assert row["status"] == "failed" and row["diverged"] and "particles" in row["error"]
    assert math.isnan(row["position_rmse_m"]) and row["seed"] == 1 and row["estimator"] == "sofastslam"


# ---------------------------------------------------------------------------------------------
# the partial-results file, the backends, Ctrl-C and --resume (issue 12 item 4)

SWEEP_ARGS = ["--runs", "2", "--loops", "1", "--jobs", "2", "--noise", "0.1,1", "0.4,5"]  # the noise_out sweep


def _csv_rows(path):
    import csv

    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in ("wall_time_s", "time_per_step_ms")} for r in csv.DictReader(f)]


def test_ctrl_c_stops_the_sweep_keeping_finished_runs_and_resume_gives_the_same_rows(tmp_path, short_map, noise_out):
    import json
    import signal

    from clients.cli import main

    out = tmp_path / "stopped"
    argv = ["experiment", "noise", *SWEEP_ARGS, "--map", short_map, "--out", str(out), *DIRTY]
    partial = out / "runs.partial.jsonl"
    rc, stopped_s, text, workers = stop_sweep(argv, partial, signal.SIGINT, tmp_path / "stderr.txt")
    assert stopped_s < 2.0, (stopped_s, text, "pytest's own:" + _signal_lines(os.getpid()))
    assert rc == 130 and "Traceback" not in text and "KeyboardInterrupt" not in text, text
    assert "--resume" in text
    assert workers and all_exit(workers)  # no worker left running (within 2 s of the exit)
    finished = [json.loads(x) for x in partial.read_text().splitlines()[1:]]
    assert 1 <= len(finished) < 20 and all(r["kind"] in ("reference", "run") for r in finished)
    assert not (out / "runs.csv").exists()
    assert main([*argv, "--resume"]) == 0
    assert _csv_rows(out / "runs.csv") == _csv_rows(noise_out / "runs.csv")
    assert len(_csv_rows(out / "runs.csv")) == 16 and not partial.exists()
    meta = json.loads((out / "meta.json").read_text())
    assert meta["resumed"]["tasks_finished_before"] >= len([r for r in finished if not r.get("lost")])
