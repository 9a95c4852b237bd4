"""The fleet benchmark's p99 by span of the run (clients/bench_fleet.py, ``LatencyProbe.p99_by_window_ms``).

A constructed probe whose latency is known in each span: the p99 of each tenth is that span's, the
other robots' prefix is left out, and a span with no epoch (or one without a pose) is None.
"""

from __future__ import annotations

import numpy as np
import pytest

from clients.bench_fleet import LatencyProbe


def _probe(latency_of_span: list[float | None], per_span: int = 50) -> LatencyProbe:
    pr = LatencyProbe()
    seq = 0
    for w, lat in enumerate(latency_of_span):
        for j in range(per_span):
            t = w * 10.0 + j * (10.0 / per_span)
            pr.put[("rt2x000", seq)] = t
            if lat is not None:
                pr.got[("rt2x000", seq)] = t + lat * 1e-3
            pr.put[("other000", seq)] = t  # another prefix, 1 s late: must not count
            pr.got[("other000", seq)] = t + 1.0
            seq += 1
    return pr


def test_each_tenth_has_its_own_p99() -> None:
    spans = [5.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 20.0, 40.0, 80.0]
    got = _probe(spans).p99_by_window_ms("rt2x", 10)
    assert got == pytest.approx(spans, abs=1e-6)


def test_a_span_without_poses_is_none_and_no_epoch_is_empty() -> None:
    spans: list[float | None] = [3.0, 3.0, None, 3.0, 3.0, 3.0, 3.0, 3.0, 3.0, 4.0]
    got = _probe(spans).p99_by_window_ms("rt2x", 10)
    assert got[2] is None
    assert [g for i, g in enumerate(got) if i != 2] == pytest.approx([s for s in spans if s is not None], abs=1e-6)
    assert LatencyProbe().p99_by_window_ms("rt2x", 10) == []


def test_the_p99_is_numpys_percentile_of_the_span() -> None:
    rng = np.random.default_rng(3)
    pr = LatencyProbe()
    lat = rng.exponential(10.0, 400)
    for k, v in enumerate(lat):
        pr.put[("rt1x000", k)] = float(k)
        pr.got[("rt1x000", k)] = k + v * 1e-3
    got = pr.p99_by_window_ms("rt1x", 4)
    want = [float(np.percentile(lat[i * 100:(i + 1) * 100], 99)) for i in range(4)]
    # the last put is at the end of the run: it falls in the last span (index clipped)
    assert got[:3] == pytest.approx(want[:3], rel=1e-12)
    assert got[3] == pytest.approx(want[3], rel=1e-12)
