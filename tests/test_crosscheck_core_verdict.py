"""The verdict on the paper's world, offline (docs/crosscheck.md, "Verdict"): a healthy seeded run stays
``consistent``; a filter whose control noise is ten times too small, or whose heading is turned mid-stream,
turns ``drifting`` or ``diverged`` within two checks of the fault."""

from __future__ import annotations

import dataclasses

import pytest

from _crosscheck_core import checks_over_run, heading_offset
from clients.simulator import SimConfig, simulate

PARTICLES = 100
EVERY_S = 60.0


@pytest.fixture(scope="module")
def paper_world():
    return simulate(SimConfig(seed=0))[1]


def test_control_noise_ten_times_too_small_is_drifting_within_two_checks(paper_world) -> None:
    healthy = list(checks_over_run(paper_world, EVERY_S, "sofastslam", PARTICLES, 0, max_checks=2))
    assert [r.verdict for r in healthy] == ["consistent"] * 2, [r.reasons for r in healthy]
    bad = dataclasses.replace(paper_world, control_noise=paper_world.control_noise / 10.0)
    reports = list(checks_over_run(bad, EVERY_S, "sofastslam", PARTICLES, 0, max_checks=2))
    flagged = [r for r in reports if r.verdict in ("drifting", "diverged")]
    assert flagged, [r.reasons for r in reports]
    assert any("chi2" in r for r in flagged[0].reasons)
    assert all(b.smoother_chi2_ratio > h.smoother_chi2_ratio for b, h in zip(reports, healthy))


def test_a_heading_offset_mid_stream_is_caught_at_the_next_check(paper_world) -> None:
    reports = list(checks_over_run(paper_world, EVERY_S, "sofastslam", PARTICLES, 0,
                                   heading_offset(paper_world, 200.0, 0.6), max_checks=4))
    before, after = reports[:3], reports[3]  # checks at 60, 120, 180 s; the fault at 200 s; a check at 240 s
    assert [r.verdict for r in before] == ["consistent"] * 3, [r.reasons for r in before]
    assert after.verdict in ("drifting", "diverged"), after.reasons
    assert any("heading" in r for r in after.reasons)


@pytest.mark.slow
def test_a_healthy_seeded_session_stays_consistent_over_the_whole_papers_world(paper_world) -> None:
    reports = list(checks_over_run(paper_world, EVERY_S, "sofastslam", PARTICLES, 0))
    assert len(reports) == 7
    assert all(r.verdict == "consistent" for r in reports), [r.reasons for r in reports]
