"""``sofastslam experiment pareto``: plan, per-task numbers against ``score``'s, the report, the command."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from clients.experiments import plan as ex
from clients.experiments.pareto import (
    REFERENCE_POINTS,
    REFERENCE_SETTING,
    ParetoRunTask,
    parse_variant,
    pareto_experiment,
)
from clients.experiments.pareto_report import summarize_pareto
from clients.experiments.pareto_tasks import run_estimator, run_reference
from tests._scenario import make_sequence

ROOT = Path(__file__).resolve().parents[1]


def test_plan_tasks_and_variants() -> None:
    exp = ex.make_experiment("pareto", runs=2, counts=(10, 100), variants=("sofastslam-rm:lag=3",))
    assert [s.name for s in exp.settings] == ["M=10", "M=100", REFERENCE_SETTING]
    assert exp.estimators[-2:] == REFERENCE_POINTS and "sofastslam-rm:lag=3" in exp.estimators
    tasks = ex.build_tasks(exp)
    assert all(isinstance(t, ParetoRunTask) for t in tasks)
    # per seed: 2 reference points + 2 M x (4 estimators + 1 variant)
    assert len(tasks) == 2 * (2 + 2 * 5)
    assert {t.estimator for t in tasks if t.setting.name == REFERENCE_SETTING} == set(REFERENCE_POINTS)
    assert not any(t.estimator in REFERENCE_POINTS for t in tasks if t.setting.name != REFERENCE_SETTING)
    assert len({t.key for t in tasks}) == len(tasks)
    assert parse_variant("sofastslam-rm:lag=3,mode=x") == ("sofastslam-rm", {"lag": 3, "mode": "x"})
    assert parse_variant("sofastslam") == ("sofastslam", {})
    for bad in ("nope:lag=3", "sofastslam:lag", "sofastslam:=3"):
        with pytest.raises(ValueError, match="variant"):
            parse_variant(bad)


def test_estimator_rmse_is_run_and_scores() -> None:
    """The task's RMSE is ``service.scoring.run_and_score``'s (eq. 39, the same pairing and seeding), exactly."""
    from service.scoring import run_and_score

    seq = make_sequence(seed=2, n_controls=450)
    for name in ("sofastslam", "fastslam2"):
        ours = run_estimator(seq, name, 20, 7)
        ref = run_and_score(seq, name, 20, 7)
        assert ours["position_rmse_m"] == ref["position_rmse_m"]
        assert ours["final_position_error_m"] == ref["final_position_error_m"]
        assert ours["cpu_time_s"] > 0 and math.isfinite(ours["wall_time_s"])


def test_reference_points_are_scores() -> None:
    from service.scoring import reference_position_rmse

    seq = make_sequence(seed=4, n_controls=450)
    smoother, causal = reference_position_rmse(seq)
    assert run_reference(seq, "causal-isam2")["position_rmse_m"] == causal
    row = run_reference(seq, "gtsam-smoother")
    assert row["position_rmse_m"] == smoother and row["cpu_time_s"] > 0
    with pytest.raises(ValueError, match="reference point"):
        run_reference(seq, "nope")


def _row(est: str, setting: str, m: int, seed: int, rmse: float, cpu: float) -> dict:
    return {"estimator": est, "setting": setting, "particles": m, "seed": seed, "position_rmse_m": rmse,
            "cpu_time_s": cpu, "status": "ok", "diverged": False}  # fmt: skip


def test_summary_pairs_against_isam2() -> None:
    rows = [_row("causal-isam2", REFERENCE_SETTING, 0, s, r, c) for s, r, c in ((1, 2.0, 2.0), (2, 4.0, 2.0), (3, 3.0, 2.0))]
    rows += [_row("sofastslam", "M=100", 100, s, r, c) for s, r, c in ((1, 1.0, 1.0), (2, 3.0, 1.0), (3, 2.0, 1.0))]
    rows += [_row("fastslam2", "M=100", 100, s, r, 3.0) for s, r in ((1, 3.0), (2, 5.0), (3, 4.0))]
    sm = summarize_pareto(rows)
    by = {(p["estimator"], p["setting"]): p for p in sm["points"]}
    so = by[("sofastslam", "M=100")]
    assert so["rmse_ratio_to_isam2"] == pytest.approx(2.0 / 3.0)
    assert so["rmse_minus_isam2"].diff.mean == pytest.approx(-1.0) and so["rmse_minus_isam2"].n_pairs == 3
    assert so["cpu_minus_isam2"].diff.mean == pytest.approx(-1.0)
    assert so["reaches_isam2"] and so["cheaper_than_isam2"]
    assert not by[("fastslam2", "M=100")]["reaches_isam2"]
    assert sm["target_met_by"] == ["SOFastSLAM M=100"]


def test_command_writes_the_report_and_rebuilds_it(tmp_path: Path) -> None:
    out = tmp_path / "pareto"
    cmd = [sys.executable, "-m", "clients.cli", "experiment", "pareto", "--runs", "1", "--loops", "1", "--particles",
           "10", "--estimators", "sofastslam", "--variants", "sofastslam-rm:lag=2", "--jobs", "1", "--allow-dirty",
           "--out", str(out)]  # fmt: skip
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, text=True, timeout=900)
    for name in ("runs.csv", "results.md", "summary.json", "meta.json", "pareto.png"):
        assert (out / name).stat().st_size > 0, name
    from clients.experiments.rows_io import read_rows

    rows = read_rows(out / "runs.csv")
    assert sorted(r["estimator"] for r in rows) == sorted(["sofastslam", "sofastslam-rm:lag=2", *REFERENCE_POINTS])
    assert all(r["status"] == "ok" and r["cpu_time_s"] > 0 for r in rows)
    meta = json.loads((out / "meta.json").read_text())
    assert "--variants sofastslam-rm:lag=2" in meta["command"] and "--estimator sofastslam " in meta["reproduce_one_row"]
    text = (out / "results.md").read_text()
    assert "causal iSAM2" in text and "Target" in text
    rebuilt = tmp_path / "rebuilt"
    subprocess.run([sys.executable, "-m", "clients.cli", "experiment", "pareto", "--from-csv", str(out / "runs.csv"),
                    "--out", str(rebuilt)], cwd=ROOT, check=True, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert (rebuilt / "results.md").read_text() == text
    assert np.isfinite([r["position_rmse_m"] for r in rows]).all()
