"""The process-wide checkpoint budget (service/session_estimates.py, ``CheckpointBudget``): on a
simulated clock, a fleet of sessions each waiting the period it is given together spend at most
``share`` of the wall time (plus one round), every session gets the same period (none starves), a
session that ends no longer counts, and a bad share is refused."""

from __future__ import annotations

import numpy as np
import pytest

from service.session_estimates import CheckpointBudget


@pytest.mark.parametrize("sessions, cost", [(1, 1e-4), (100, 1e-3), (300, 3e-3)])
def test_a_fleet_spends_at_most_the_share_and_none_starves(sessions, cost):
    b = CheckpointBudget(share=0.02)
    keys = [b.key() for _ in range(sessions)]
    rng = np.random.default_rng(sessions)
    phase = rng.uniform(0, 0.5, sessions)
    next_ck = np.zeros(sessions)
    taken = np.zeros(sessions, dtype=int)
    horizon = 120.0
    # every session asks at each of its map publications (every 0.5 s, its own phase)
    events = sorted((p + 0.5 * k, i) for i, p in enumerate(phase) for k in range(int(horizon / 0.5)))
    for t, i in events:
        if t >= next_ck[i]:
            taken[i] += 1
            next_ck[i] = t + max(1.0, 50 * cost, b.period(keys[i], cost))
    period = max(1.0, 50 * cost, sessions * cost / 0.02)
    spent = taken.sum() * cost
    assert spent <= 0.02 * horizon + sessions * cost + 1e-12 or period == 1.0
    # the same period for every session, to the map publication's granularity
    want = horizon / (np.ceil(period / 0.5) * 0.5)
    assert taken.min() >= np.floor(want) - 1 and taken.max() <= np.ceil(want) + 1, (taken.min(), taken.max(), want)


def test_an_ended_session_no_longer_counts():
    b = CheckpointBudget(share=0.02)
    a, c = b.key(), b.key()
    assert b.period(a, 1e-3) == pytest.approx(0.05)
    assert b.period(c, 3e-3) == pytest.approx(0.2)
    assert b.period(a, 2e-3) == pytest.approx(0.25)  # a's last cost replaces its earlier one
    b.forget(c)
    assert b.sessions == 1 and b.period(a, 2e-3) == pytest.approx(0.1)
    b.forget(a)
    b.forget(a)  # twice: no effect
    assert b.sessions == 0 and b.period(b.key(), 0.0) == 0.0


def test_a_bad_share_is_refused():
    for share in (0.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="expected 0 < share"):
            CheckpointBudget(share=share)
