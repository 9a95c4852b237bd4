"""``clients.experiments.pareto_tasks.run_estimator``: the lineage-smoothing columns of a pareto row."""

from __future__ import annotations

import math

from clients.experiments.pareto_tasks import run_estimator
from estimators.base import FilterConfig, make_estimator
from estimators.runner import run_sequence
from service.scoring import estimator_rng
from tests._scenario import make_sequence


def test_smooth_rows_carry_the_smoothings_and_their_cpu() -> None:
    """A sofastslam-smooth row reports the smoothings its run made (the count an identical run gives) and
    their CPU seconds, a part of the run's; a plain SOFastSLAM row has neither column."""
    seq = make_sequence(seed=2, n_controls=450)
    spec_opts = {"period_s": 2.0, "min_interval_s": 2.0}
    row = run_estimator(seq, "sofastslam-smooth:period_s=2,min_interval_s=2", 20, 7)
    est = make_estimator("sofastslam-smooth", FilterConfig.from_sequence(seq, particles=20, options=spec_opts),
                         estimator_rng(7))  # fmt: skip
    run_sequence(est, seq, warmup=False)
    expected = est.smoothing_info()["smoothings"]
    assert expected > 0
    assert row["smoothings"] == expected
    assert 0.0 < row["smoothing_cpu_s"] <= row["cpu_time_s"]
    plain = run_estimator(seq, "sofastslam", 20, 7)
    assert "smoothings" not in plain and "smoothing_cpu_s" not in plain
    assert math.isfinite(plain["cpu_time_s"])
