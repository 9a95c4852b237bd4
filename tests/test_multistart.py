"""The batch smoother from several initial guesses (``reference.smoother.smooth_multistart``) and its use in ``score``."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from _scenario import make_sequence
from clients.cli import main as cli_main
from reference import metrics as M
from reference.errors import ReferenceSolveError
from reference.smoother import (
    Start,
    causal_reference,
    causal_start,
    densify,
    path_start,
    smooth,
    smooth_multistart,
)
from service.mcaplog import write_sequence
from service.scoring import score_sequence


def _truth_with_start(seq) -> np.ndarray:
    return np.vstack([seq.initial_pose[None], seq.truth_poses])


@pytest.fixture(scope="module")
def biased():
    """One loop with a 0.1 rad steering bias in the logged controls: dead reckoning curls up and LM from it
    stops in a local minimum (final error ~8e4), while the iSAM2 pass, which follows the observations
    online, leads LM to ~3.6e3."""
    seq = make_sequence(0, n_controls=1800)
    c = seq.controls.copy()
    c[:, 1] += 0.1
    return dataclasses.replace(seq, controls=c)


def test_multistart_keeps_the_causal_start_out_of_the_dead_reckoning_local_minimum(biased) -> None:
    seq = biased
    truth = _truth_with_start(seq)
    ca = causal_reference(seq, pose_covs=False)
    ms = smooth_multistart(seq, {"dead_reckoning": Start(), "causal": lambda: causal_start(seq, ca)})
    errs = ms.final_errors()
    assert list(errs) == ["dead_reckoning", "causal"]
    assert errs["dead_reckoning"] > 10 * errs["causal"]  # a distinctly worse local minimum
    assert ms.start_used == "causal"
    assert ms.result.final_error == errs["causal"]
    assert all(o.error is None and o.iterations > 0 for o in ms.starts.values())
    # the kept solution is what smooth() gives from that start (same graph, same LM)
    single = smooth(seq, initial_poses=causal_start(seq, ca).poses, initial_landmarks=(ca.landmark_ids, ca.landmarks))
    assert single.final_error == pytest.approx(ms.result.final_error, rel=1e-12)
    np.testing.assert_allclose(ms.result.poses, single.poses, atol=1e-9)
    np.testing.assert_allclose(ms.result.landmark_covs, single.landmark_covs, rtol=1e-6, atol=1e-12)
    # and it is closer to the truth than the dead-reckoning start's solution
    dr = smooth(seq)
    assert dr.final_error == pytest.approx(errs["dead_reckoning"], rel=1e-12)
    assert M.position_rmse(ms.result.control_poses, truth) < 0.5 * M.position_rmse(dr.control_poses, truth)
    # the truth path at the epochs (a perfect filter) is also a good start; landmarks from first sightings
    e = np.arange(seq.n_epochs)
    tp = path_start(seq, truth[seq.epoch_control_index()], e)
    assert tp.landmarks is None
    with_path = smooth_multistart(seq, {"dead_reckoning": Start(), "truth path": tp})
    assert with_path.start_used == "truth path"
    assert with_path.result.final_error == pytest.approx(errs["causal"], rel=1e-4)


def test_failed_starts_are_skipped_ties_keep_the_first_and_all_failing_raises() -> None:
    seq = make_sequence(0, n_controls=300)

    def broken() -> Start:
        raise RuntimeError("no iSAM2 today")

    ms = smooth_multistart(seq, {"a": Start(), "bad": broken, "bad shape": Start(np.zeros((3, 3))), "b": Start()})
    assert ms.start_used == "a"  # "b" is the same start: a tie keeps the earlier one
    assert ms.starts["bad"].error == "no iSAM2 today" and ms.starts["bad"].final_error is None
    assert "initial_poses" in ms.starts["bad shape"].error
    assert ms.final_errors()["a"] == ms.final_errors()["b"]
    plain = smooth(seq)
    assert ms.result.final_error == plain.final_error
    np.testing.assert_allclose(ms.result.poses, plain.poses, atol=1e-12)
    with pytest.raises(ReferenceSolveError, match="every smoother start failed.*no iSAM2 today"):
        smooth_multistart(seq, {"bad": broken})


def test_densify_follows_the_anchors_and_the_dead_reckoned_motion() -> None:
    seq = make_sequence(0, n_controls=120)
    dr = smooth(seq, max_iterations=1).dead_reckoning
    # anchored on the dead reckoning itself: the dead reckoning back
    np.testing.assert_allclose(densify(seq, [10, 50], dr[[10, 50]]), dr, atol=1e-12)
    # a shifted anchor moves every pose after it rigidly, none before it
    moved = dr[50] + np.array([1.0, -2.0, 0.0])
    out = densify(seq, [50], moved[None])
    np.testing.assert_allclose(out[:50], dr[:50], atol=1e-12)
    np.testing.assert_allclose(out[50:, :2] - dr[50:, :2], np.broadcast_to([1.0, -2.0], (71, 2)), atol=1e-12)


def test_score_report_lists_the_starts_and_single_start_turns_them_off(one_loop, tmp_path) -> None:
    cfg, seq = one_loop
    report = score_sequence(seq, "fastslam2", 20, 3)
    sm = report["smoother"]
    assert sm["multi_start"] is True
    assert list(sm["starts"]) == ["dead_reckoning", "causal", "filter"]
    assert all(v is not None and np.isfinite(v) for v in sm["starts"].values()) and sm["starts_failed"] == {}
    assert sm["start_used"] in sm["starts"]
    assert sm["final_error"] == sm["starts"][sm["start_used"]]
    assert sm["final_error"] <= min(sm["starts"].values()) * (1 + 1e-9)
    json.dumps(report, allow_nan=False)

    path = tmp_path / "run.mcap"
    write_sequence(path, cfg, seq)
    rep = tmp_path / "single.json"
    args = ["score", str(path), "--estimator", "fastslam2", "--particles", "20", "--seed", "3", "--quiet"]
    assert cli_main([*args, "--single-start", "--report", str(rep)]) == 0
    single = json.loads(rep.read_text())["smoother"]
    assert single["multi_start"] is False and single["start_used"] == "dead_reckoning"
    assert single["starts"] == {"dead_reckoning": single["final_error"]}
    assert single["final_error"] == pytest.approx(sm["starts"]["dead_reckoning"], rel=1e-12)
