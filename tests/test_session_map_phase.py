"""Sessions started together spread their map publications over the map period.

service/session_worker.py: a session's first map is due ``map_phase(robot_id) * map_period_s`` after it
starts, with the phase in [0, 1) fixed by the robot's id (CRC-32), so a fleet whose sessions start in
the same instant does not build all its maps (and the checkpoints taken with them) in the same instant
of every period (docs/live-performance.md, "Phases").
"""

from __future__ import annotations

import time

import numpy as np

from _live import scenario
from service.options import SessionOptions
from service.session import RobotSession
from service.session_worker import map_phase


def test_phases_are_fractions_fixed_by_the_id() -> None:
    ids = [f"rt100x{i:03d}" for i in range(100)] + ["r1", "robot-2", "ünïcode"]
    ph = np.array([map_phase(r) for r in ids])
    assert ((ph >= 0.0) & (ph < 1.0)).all()
    assert [map_phase(r) for r in ids] == list(ph)  # the same id, the same phase


def test_a_fleet_s_phases_cover_the_period() -> None:
    ph = np.array([map_phase(f"rt100x{i:03d}") for i in range(100)])
    counts = np.histogram(ph, bins=5, range=(0.0, 1.0))[0]
    assert counts.min() >= 8, counts  # no fifth of the period without maps (uniform: 20 each)
    assert len(set(np.round(ph, 6))) == 100


def test_the_first_map_is_due_within_the_period() -> None:
    cfg, _seq = scenario("phase-r", n_controls=20, particles=5)
    opts = SessionOptions(map_period_s=2.0)
    t0 = time.monotonic()
    s = RobotSession(cfg, options=opts)
    try:
        due = s._next_map - t0
        assert 0.0 <= due <= opts.map_period_s * map_phase(cfg.robot_id) + 1.0
        assert due <= opts.map_period_s + 1.0
    finally:
        s.close()
