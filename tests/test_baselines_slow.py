"""Faithful baselines: our FastSLAM 2.0 / 1.0 RMSE distributions against the original code's (slow; ``-m slow``)."""

from __future__ import annotations

import numpy as np
import pytest

from clients.cmd_baselines import ORIGINAL, ORIGINAL_RUNS, compare, reconstruct_runs, run_baselines


def test_reconstructed_original_runs_reproduce_the_figures() -> None:
    for name, runs in ORIGINAL_RUNS.items():
        o = ORIGINAL[name]
        assert abs(runs.mean() - o["mean"]) < 0.01 and abs(runs.std(ddof=1) - o["std"]) < 0.01
        assert runs[0] == o["min"] and runs[2] == o["median"] and runs[-1] == o["max"]
        assert np.all(np.diff(runs) >= 0)
    # FastSLAM 1.0 without its two underflow runs: 6.48 +- 2.94 (docs/simulator.md).
    rest = ORIGINAL_RUNS["fastslam1"][[0, 2, 3]]
    assert abs(rest.mean() - 6.48) < 0.01 and abs(rest.std(ddof=1) - 2.94) < 0.02
    with pytest.raises(ValueError):
        reconstruct_runs(1.0, 1.0, 1.0, 0.0, 2.0, n=4)


@pytest.mark.slow
def test_fastslam_baselines_match_the_original_code() -> None:
    """10 seeds of the default two-loop scenario at M = 100: each distribution consistent with the original's
    five runs (two-sided Mann-Whitney p >= 0.05, our median inside the original's [min, max])."""
    res = run_baselines(list(range(10)), particles=100, loops=2)
    summary = compare(res)
    for name in ("fastslam2", "fastslam1"):
        assert summary[name]["consistent"], (name, summary[name])
