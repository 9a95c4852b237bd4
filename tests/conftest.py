"""Shared fixtures: seeded simulated scenarios (cached per session)."""

from __future__ import annotations

import pytest

from clients.simulator import SimConfig, simulate


@pytest.fixture(scope="session")
def two_loop():
    """The paper's default scenario (two loops, seed 0): (RunConfig, Sequence)."""
    return simulate(SimConfig(seed=0))


@pytest.fixture(scope="session")
def one_loop():
    """One loop of the default scenario (seed 0): (RunConfig, Sequence)."""
    return simulate(SimConfig(seed=0, loops=1))
