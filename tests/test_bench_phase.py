"""The fleet benchmarks' phases (clients/bench_fleet.py): the interval over which robots' starts are spread.

``--phase epoch`` spreads robot ``i`` of ``N`` over ``i/N`` of the observation period, ``--phase control``
over ``i/N`` of the control period (docs/live-performance.md, "Phases"); on a constructed sequence the
intervals are its median observation and control periods.
"""

from __future__ import annotations

import numpy as np
import pytest

from _scenario import make_sequence
from clients.bench_fleet import phase_spread


def test_the_spread_is_the_observation_or_the_control_period() -> None:
    seq = make_sequence(seed=0, n_controls=200, observe_every=8)
    dc = float(np.median(np.diff(seq.control_stamps_ns))) * 1e-9
    de = float(np.median(np.diff(seq.epoch_stamps_ns))) * 1e-9
    assert phase_spread(seq, "control") == pytest.approx(dc, rel=1e-12)
    assert phase_spread(seq, "epoch") == pytest.approx(de, rel=1e-12)
    assert phase_spread(seq, "epoch") == pytest.approx(8 * dc, rel=1e-9)


def test_an_unknown_phase_is_refused() -> None:
    seq = make_sequence(seed=0, n_controls=50, observe_every=8)
    with pytest.raises(ValueError, match="expected one of"):
        phase_spread(seq, "random")
