"""The fixed-lag resample-move remedy (estimators/resample_move.py, docs/pareto.md)."""

from __future__ import annotations

import numpy as np
import pytest

from estimators import particles as pc
from estimators.base import FilterConfig, make_estimator
from estimators.resample_move import SOFastSLAMResampleMove, distinct_at_lag
from estimators.runner import run_sequence
from tests._scenario import make_sequence


def _config(seq, m: int, **kw):
    return FilterConfig.from_sequence(seq, particles=m, **kw)


def test_registered_and_options_checked() -> None:
    seq = make_sequence(seed=1, n_controls=90)
    est = make_estimator("sofastslam-rm", _config(seq, 5, options={"lag": 3}), np.random.default_rng(0))
    assert isinstance(est, SOFastSLAMResampleMove) and est.lag == 3
    for bad in (0, -2, 2.5, "4", True):
        with pytest.raises(ValueError, match="lag"):
            SOFastSLAMResampleMove(_config(seq, 5, options={"lag": bad}), np.random.default_rng(0))
    with pytest.raises(ValueError, match="mode"):
        SOFastSLAMResampleMove(_config(seq, 5, options={"mode": "smooth"}), np.random.default_rng(0))


def test_replay_with_the_filters_numbers_gives_its_states_and_weights() -> None:
    """No resampling (threshold 0), so no move: replaying the window from its base with the normals the filter
    drew over it must give the filter's own poses, maps and log incremental weights (the bookkeeping is right)."""
    seq = make_sequence(seed=3, n_controls=450)
    m, lag, seed = 20, 5, 11
    est = SOFastSLAMResampleMove(_config(seq, m, resample_threshold=0.0, options={"lag": lag}), np.random.default_rng(seed))
    run_sequence(est, seq, warmup=False)
    assert est.move_info()["moves"] == 0
    # the generator as it was when the window began: one standard_normal((m, 3)) per epoch with observations
    rng = np.random.default_rng(seed)
    for e in range(seq.n_epochs - lag):
        if seq.epoch(e)[0].shape[0]:
            rng.standard_normal((m, 3))
    states, lls = est.replay(rng)
    stored_states, stored_lls = est.window_state()
    assert len(states) == lag
    for st, ref, ll, ref_ll in zip(states, stored_states, lls, stored_lls):
        np.testing.assert_allclose(st["poses"], ref["poses"], rtol=0, atol=1e-9)
        n = ref["lm_mean"].shape[1]
        np.testing.assert_allclose(st["lm_mean"][:, :n], ref["lm_mean"], rtol=0, atol=1e-9)
        np.testing.assert_array_equal(st["n_lm"], ref["n_lm"])
        np.testing.assert_allclose(ll, ref_ll, rtol=0, atol=1e-9)
    np.testing.assert_allclose(states[-1]["poses"], est.ps.poses, rtol=0, atol=1e-9)


def _check_invariants(est: SOFastSLAMResampleMove) -> None:
    ps = est.ps
    assert abs(pc.weights(ps).sum() - 1.0) < 1e-12
    for i in range(ps.m):
        n = int(ps.n_lm[i])
        s = ps.lm_sqrt[i, :n]
        cov = s @ np.swapaxes(s, -1, -2)
        assert np.all(np.linalg.eigvalsh(cov) > 0.0), "landmark covariance not positive definite"


@pytest.mark.parametrize("mode", ["move", "block"])
def test_weights_sum_to_one_and_covariances_stay_positive_definite(mode: str) -> None:
    seq = make_sequence(seed=5, n_controls=900)
    est = SOFastSLAMResampleMove(_config(seq, 30, options={"lag": 4, "mode": mode}), np.random.default_rng(2))
    run_sequence(est, seq, on_epoch=lambda e, x: _check_invariants(x) if e % 10 == 0 else None, warmup=False)
    _check_invariants(est)
    info = est.move_info()
    assert info["moves"] > 0 and 0 < info["accepted"] <= info["proposed"]
    assert (info["accepted"] < info["proposed"]) == (mode == "move")  # block sampling replaces every block
    assert np.all(np.isfinite(est.ps.poses))


def test_seeded_runs_are_equal() -> None:
    seq = make_sequence(seed=6, n_controls=450)
    runs = [run_sequence(SOFastSLAMResampleMove(_config(seq, 20, options={"lag": 3}), np.random.default_rng(4)), seq,
                         warmup=False).mean_poses for _ in range(2)]  # fmt: skip
    np.testing.assert_array_equal(runs[0], runs[1])


def test_keeps_more_distinct_paths_at_the_lag_than_the_plain_filter() -> None:
    """Degeneracy measured on the path history: distinct poses ``lag - 1`` rows back, averaged over every
    epoch, for the plain filter and the remedy on the same logs and seeds."""
    m, lag = 40, 6

    def distinct(name: str, seq, seed: int, options: dict) -> float:
        est = make_estimator(name, _config(seq, m, options=options), np.random.default_rng(seed))
        counts: list[int] = []

        def on_epoch(e: int, x) -> None:
            ps = x.ps
            if e > 2 * lag:
                counts.append(distinct_at_lag(ps, lag - 1)[1])

        run_sequence(est, seq, on_epoch=on_epoch, warmup=False)
        return float(np.mean(counts))

    plain, remedy, block = [], [], []
    for s in (1, 2, 3):
        seq = make_sequence(seed=s, n_controls=900)
        plain.append(distinct("sofastslam", seq, s, {}))
        remedy.append(distinct("sofastslam-rm", seq, s, {"lag": lag}))
        block.append(distinct("sofastslam-rm", seq, s, {"lag": lag, "mode": "block"}))
    print("distinct poses at lag", lag - 1, "plain", plain, "resample-move", remedy, "block", block)
    assert min(r - p for r, p in zip(remedy, plain)) > 0.1 * m, (plain, remedy)  # measured +14.2 .. +15.5 of 40
    assert min(r - p for r, p in zip(block, plain)) > 0.05 * m, (plain, block)  # measured +3.2 .. +4.1 of 40
