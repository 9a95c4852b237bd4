"""Scoring a log: report keys (file names, never server paths), agreement with a plain run, references vs
filters, CLI score/export, and no import cycle between scoring and its plots."""

from __future__ import annotations

import dataclasses
import hashlib
import json

import numpy as np
import pytest

from clients.cli import main as cli_main
from clients.simulator import SimConfig, simulate
from estimators.base import FilterConfig, estimator_names, make_estimator
from estimators.runner import position_rmse, run_sequence
from reference import metrics as M
from reference.smoother import smooth
from reference.tum import read_tum
from service.mcaplog import write_sequence
from service.scoring import reference_position_rmse, run_and_score, score_log, score_sequence

TRUTH_KEYS = {"position_rmse_m", "heading_rmse_rad", "final_position_error_m", "landmark_rmse_m", "nees_pose_mean"}


@pytest.fixture(scope="module")
def one_loop_log(tmp_path_factory, one_loop):
    cfg, seq = one_loop
    path = tmp_path_factory.mktemp("score") / "run.mcap"
    write_sequence(path, cfg, seq)
    return path, seq


def test_score_log_report_agrees_with_a_plain_run(one_loop_log, tmp_path) -> None:
    path, seq = one_loop_log
    calls: list[tuple[float, str]] = []
    report = score_log(path, "fastslam2", 20, 3, progress=lambda f, m: calls.append((f, m)), plots_dir=tmp_path / "p")
    # the keys the issue asks for
    for key in (
        "estimator", "particles", "seed", "log", "filter_vs_truth", "reference_vs_truth",
        "causal_reference_vs_truth", "filter_vs_causal_reference", "filter_vs_reference", "timing",
        "dead_reckoning_vs_truth",
    ):
        assert key in report, key
    for key in ("filter_vs_truth", "reference_vs_truth", "causal_reference_vs_truth"):
        assert TRUTH_KEYS <= set(report[key]), key
    assert {"final_pose_difference", "path_rmse_m", "landmark_rmse_m", "nees_final_pose", "nees_map_mean"} <= set(
        report["filter_vs_reference"]
    )
    assert set(report["timing"]) >= {"filter_wall_time_s", "smoother_wall_time_s", "log_duration_s"}
    assert (report["estimator"], report["particles"], report["seed"]) == ("fastslam2", 20, 3)
    assert report["log"] == {"path": path.name, "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
    text = json.dumps(report, allow_nan=False)  # strict JSON
    # no server path anywhere in the report: file names only
    assert report["plots"] == ["trajectories.png", "errors.png"]
    assert str(path.parent) not in text and str(tmp_path) not in text
    # progress is monotone and ends at 1
    fr = [f for f, _ in calls]
    assert fr[-1] == 1.0 and all(b >= a for a, b in zip(fr, fr[1:]))
    assert sorted(p.name for p in (tmp_path / "p").iterdir()) == ["errors.png", "trajectories.png"]

    # the filter part equals a plain run with the same estimator, particles and seed
    est = make_estimator("fastslam2", FilterConfig.from_sequence(seq, particles=20), np.random.default_rng(3))
    run = run_sequence(est, seq)
    rmse, final = position_rmse(run.mean_poses, seq)
    assert report["filter_vs_truth"]["position_rmse_m"] == pytest.approx(rmse, rel=1e-12)
    assert report["filter_vs_truth"]["final_position_error_m"] == pytest.approx(final, rel=1e-12)
    assert report["timing"]["log_duration_s"] == pytest.approx(seq.duration_s())
    light = run_and_score(seq, "fastslam2", 20, 3)  # the filter part alone gives the same numbers
    for key in ("position_rmse_m", "final_position_error_m", "heading_rmse_rad", "nees_pose_mean"):
        assert light[key] == report["filter_vs_truth"][key], key
    fin = run.final
    ids = np.intersect1d(fin.landmark_ids, seq.true_landmark_ids)
    lm = M.landmark_errors(fin.landmark_ids, fin.landmarks, seq.true_landmark_ids, seq.true_landmarks)
    assert report["filter_vs_truth"]["landmark_rmse_m"] == pytest.approx(lm.rmse)
    assert report["filter_vs_truth"]["landmarks_matched"] == ids.size
    # references beat dead reckoning; the smoother is at least as good as the causal pass here
    dr = report["dead_reckoning_vs_truth"]["position_rmse_m"]
    assert report["reference_vs_truth"]["position_rmse_m"] < dr
    assert report["causal_reference_vs_truth"]["position_rmse_m"] < dr
    # the smoother is consistent (its own covariance), unlike a particle filter's pose spread
    assert 0.3 < report["reference_vs_truth"]["nees_pose_mean"] < 10.0


def test_smoother_beats_every_filter_on_the_default_scenario(two_loop) -> None:
    _, seq = two_loop
    truth = np.vstack([seq.initial_pose[None], seq.truth_poses])
    sm = smooth(seq)
    smoother_rmse = M.position_rmse(sm.control_poses, truth)
    dr_rmse = M.position_rmse(sm.dead_reckoning, truth)
    assert sm.timings["total_s"] < 5.0
    filters = {}
    for name in estimator_names():
        est = make_estimator(name, FilterConfig.from_sequence(seq, particles=100), np.random.default_rng(0))
        filters[name] = position_rmse(run_sequence(est, seq).mean_poses, seq)[0]
    assert all(smoother_rmse < v for v in filters.values()), (smoother_rmse, filters)
    assert smoother_rmse < 0.25 * dr_rmse


def test_score_without_ids_uses_the_filters_association(one_loop) -> None:
    _, seq = one_loop
    blind = dataclasses.replace(seq, has_ids=False, obs_ids=np.full_like(seq.obs_ids, -1))
    report = score_sequence(blind, "fastslam2", 20, 1)
    assert report["sequence"]["has_ids"] is False
    assert report["association_used"] > 0.9 * seq.n_observations
    assert report["filter_vs_reference"]["landmarks_matched"] >= 25
    assert report["reference_vs_truth"]["position_rmse_m"] < report["dead_reckoning_vs_truth"]["position_rmse_m"]
    assert report["reference_vs_truth"]["landmarks_matched"] >= 25  # matched to the truth by position


def test_score_without_truth_omits_the_truth_sections(one_loop, tmp_path) -> None:
    cfg, seq = one_loop
    path = tmp_path / "notruth.mcap"
    write_sequence(path, cfg, seq, include_truth=False)
    report = score_log(path, "fastslam1", 10, 0)
    assert not any(k.endswith("_vs_truth") for k in report)
    assert report["filter_vs_reference"]["path_rmse_m"] is not None
    assert report["filter_vs_causal_reference"]["position_rmse_m"] is not None


def test_cli_score_and_export(tmp_path, capsys) -> None:
    cfg, seq = simulate(SimConfig(seed=2, loops=1))
    short = tmp_path / "run.mcap"
    write_sequence(short, cfg, seq)
    rep = tmp_path / "report.json"
    rc = cli_main(["score", str(short), "--estimator", "fastslam1", "--particles", "10", "--report", str(rep), "--quiet"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "smoother" in out and "pos RMSE" in out
    report = json.loads(rep.read_text())
    assert report["estimator"] == "fastslam1" and report["particles"] == 10

    tum = tmp_path / "truth.txt"
    assert cli_main(["export", str(short), "--tum", str(tum), "--which", "truth"]) == 0
    stamps, poses = read_tum(tum)
    np.testing.assert_array_equal(stamps, seq.truth_stamps_ns)
    np.testing.assert_allclose(poses[:, :2], seq.truth_poses[:, :2], atol=1e-8)
    tum_s = tmp_path / "smoother.txt"
    assert cli_main(["export", str(short), "--tum", str(tum_s), "--which", "smoother"]) == 0
    s_stamps, s_poses = read_tum(tum_s)
    ia, ib = M.associate_nearest(s_stamps, stamps)
    assert M.position_rmse(s_poses[ia], poses[ib]) == pytest.approx(report["reference_vs_truth"]["position_rmse_m"], rel=1e-6)
    tum_f = tmp_path / "filter.txt"
    assert cli_main(
        ["export", str(short), "--tum", str(tum_f), "--which", "filter", "--estimator", "fastslam1", "--particles", "10"]
    ) == 0
    f_stamps, f_poses = read_tum(tum_f)
    assert M.position_rmse(f_poses, poses) == pytest.approx(report["filter_vs_truth"]["position_rmse_m"], rel=1e-6)


def test_real_log_conventions_gps_truth_map_only_and_huber(one_loop) -> None:
    _, seq = one_loop
    # position-only truth at 1 Hz with a 60 s outage: paired by nearest stamp, never interpolated across the gap
    keep = np.arange(0, seq.truth_stamps_ns.shape[0], 40)
    t_s = seq.truth_stamps_ns[keep]
    gap = (t_s > 60 * 10**9) & (t_s < 120 * 10**9)
    gps = seq.truth_poses[keep][~gap].copy()
    gps[:, 2] = np.nan
    real = dataclasses.replace(seq, truth_stamps_ns=t_s[~gap], truth_poses=gps, extra={"source": "dataset:test:gps"})
    report = score_sequence(real, "fastslam1", 10, 0)
    fvt = report["filter_vs_truth"]
    assert fvt["pairs"] == int((~gap).sum())
    assert fvt["heading_rmse_rad"] is None and fvt["nees_pose_mean"] is None
    assert report["smoother"]["huber_k"] == pytest.approx(1.345)
    assert report["reference_vs_truth"]["ate_aligned_rmse_m"] <= report["reference_vs_truth"]["position_rmse_m"] + 1e-9
    off = score_sequence(real, "fastslam1", 10, 0, smoother_options={"huber_k": 0})
    assert off["smoother"]["huber_k"] is None
    assert off["filter_vs_truth"]["position_rmse_m"] == fvt["position_rmse_m"]
    # the reference helper computes the same numbers as the report (Huber off, as on a simulated log)
    sm_rmse, ca_rmse = reference_position_rmse(real)
    assert sm_rmse == pytest.approx(off["reference_vs_truth"]["position_rmse_m"], rel=1e-12)
    assert ca_rmse == pytest.approx(off["causal_reference_vs_truth"]["position_rmse_m"], rel=1e-12)

    # a true map but no truth poses: only the map block
    map_only = dataclasses.replace(seq, truth_stamps_ns=None, truth_poses=None)
    rep = score_sequence(map_only, "fastslam1", 10, 0)
    assert not any(k.endswith("_vs_truth") for k in rep if k != "map_vs_truth")
    for who in ("filter", "reference", "causal_reference"):
        block = rep["map_vs_truth"][who]
        assert block["landmarks_matched"] == 30
        assert block["aligned_landmark_rmse_m"] <= block["landmark_rmse_m"] + 1e-12
        assert set(block["alignment"]) == {"theta_rad", "tx_m", "ty_m"}
    assert rep["map_vs_truth"]["matching"] == "id"


def test_scoring_and_plots_do_not_import_each_other() -> None:
    import ast
    from pathlib import Path

    import service

    root = Path(service.__file__).parent

    def imported(name: str) -> set[str]:
        tree = ast.parse((root / f"{name}.py").read_text())
        return {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level == 1}

    # scoring draws through plots (lazily, for matplotlib); plots never reaches back into scoring
    assert "scoring" not in imported("plots") and "scoring" not in imported("score_types")
    assert "score_types" in imported("scoring") and "score_types" in imported("plots")
