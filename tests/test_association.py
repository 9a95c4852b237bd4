"""Data association (estimators.association): known ids, maximum likelihood with gates, pruning."""

from __future__ import annotations

import math

import numpy as np

from estimators import association as da
from estimators import particles as pc
from estimators.models import observe

SR, SB = 0.1, math.radians(1.0)


def _world(m: int = 5, seed: int = 0) -> tuple[pc.ParticleSet, np.ndarray]:
    rng = np.random.default_rng(seed)
    lms = np.array([[10.0, 0.0], [10.0, 4.0], [-12.0, 0.3], [0.0, 15.0]])
    ps = pc.make_particles(m, np.zeros(3))
    ps.poses[:] = rng.normal(0, [0.05, 0.05, 0.005], (m, 3))
    for j, lm in enumerate(lms):
        pc.add_landmarks(ps, np.arange(m), np.tile(lm, (m, 1)) + rng.normal(0, 0.05, (m, 2)), np.tile(0.1 * np.eye(2), (m, 1, 1)))
    return ps, lms


def test_known_ids() -> None:
    ps = pc.make_particles(3, np.zeros(3))
    pc.add_landmarks(ps, np.arange(3), np.zeros((3, 2)), np.zeros((3, 2, 2)), np.full(3, 7))
    kind, slot = da.associate_known(ps, np.array([7, 9, 9]))
    np.testing.assert_array_equal(kind, [[da.KNOWN, da.NEW, da.OUTLIER]] * 3)
    slot = da.allocate_new(ps, kind, slot, np.array([7, 9, 9]))
    np.testing.assert_array_equal(slot[:, :2], [[0, 1]] * 3)
    np.testing.assert_array_equal(pc.find_slots(ps, np.array([9])), [[1]] * 3)


def test_mahalanobis_matches_brute_force() -> None:
    ps, lms = _world()
    rng = np.random.default_rng(1)
    sv = np.linalg.cholesky(np.diag([0.04, 0.04, 0.001]) + 0.001)
    psq = np.tile(sv, (ps.m, 1, 1))
    z = observe(np.zeros(3), lms[[0, 2]]) + rng.normal(0, [SR, SB], (2, 2))
    d2 = da.mahalanobis2(ps.poses, ps.lm_mean[:, :4], ps.lm_sqrt[:, :4], z, SR, SB, psq)
    for i in range(ps.m):
        x = ps.poses[i]
        for n in range(4):
            mx, my = ps.lm_mean[i, n]
            dx, dy = mx - x[0], my - x[1]
            q = dx * dx + dy * dy
            hm = np.array([[dx, dy], [-dy / math.sqrt(q), dx / math.sqrt(q)]]) / math.sqrt(q)
            hv = np.array([[-dx / math.sqrt(q), -dy / math.sqrt(q), 0], [dy / q, -dx / q, -1]])
            pm = ps.lm_sqrt[i, n] @ ps.lm_sqrt[i, n].T
            s = hm @ pm @ hm.T + hv @ (sv @ sv.T) @ hv.T + np.diag([SR**2, SB**2])
            for j in range(2):
                e = z[j] - observe(x, ps.lm_mean[i, n])
                e[1] = (e[1] + math.pi) % (2 * math.pi) - math.pi
                assert abs(d2[i, j, n] - e @ np.linalg.solve(s, e)) < 1e-8 * max(1.0, d2[i, j, n])


def test_ml_gates_new_outlier_and_exclusive() -> None:
    ps, lms = _world()
    z = observe(np.zeros(3), lms)  # exact observations of all four landmarks
    far = observe(np.zeros(3), np.array([[25.0, -20.0]]))
    z_amb = observe(np.zeros(3), np.array([[10.0, 0.0]])) + np.array([0.0, math.radians(3.0)])  # ~3 sigma off
    zs = np.vstack([z[[1, 0]], far, z[[0]], z_amb])
    kind, slot = da.associate_ml(ps, zs, SR, SB, gate_chi2=9.21, new_landmark_chi2=25.0)
    assert np.all(kind[:, 0] == da.KNOWN) and np.all(slot[:, 0] == 1)
    assert np.all(kind[:, 1] == da.KNOWN) and np.all(slot[:, 1] == 0)
    assert np.all(kind[:, 2] == da.NEW)
    assert np.all(kind[:, 3] != da.KNOWN) or np.all(slot[:, 3] != 0)  # landmark 0 is taken this epoch
    # the ambiguous one (between the gates) alone: rejected as an outlier for every particle
    kind2, _ = da.associate_ml(ps, z_amb, SR, SB, gate_chi2=1.0, new_landmark_chi2=1e6)
    assert np.all(kind2 == da.OUTLIER)


def test_ml_bearings_near_pi_associate() -> None:
    """A landmark straight behind (bearing ~ +pi) observed as ~ -pi (a 360 deg sensor)."""
    ps, lms = _world()
    z = observe(np.zeros(3), lms[[2]])
    z[0, 1] = z[0, 1] - 2 * math.pi if z[0, 1] > 0 else z[0, 1] + 2 * math.pi  # the other side of the cut
    kind, slot = da.associate_ml(ps, z, SR, SB)
    assert np.all(kind[:, 0] == da.KNOWN) and np.all(slot[:, 0] == 2)


def test_ml_per_particle_differs() -> None:
    """Vectorised over particles: each particle associates with its own pose and map."""
    ps, lms = _world(m=2)
    ps.poses[1] = [0.0, 4.0, 0.0]  # particle 1 sits 4 m to the left
    z = observe(np.zeros(3), lms[[0]])
    kind, slot = da.associate_ml(ps, z, SR, SB)
    assert kind[0, 0] == da.KNOWN and slot[0, 0] == 0
    assert kind[1, 0] == da.KNOWN and slot[1, 0] == 1  # from (0, 4) the observation fits landmark 1


def test_pruning_seen_once_then_missed_in_view() -> None:
    ps, lms = _world(m=2)
    ps.lm_count[:, 0] = 1  # landmark 0 (ahead, 10 m) seen once
    ps.lm_count[:, 1] = 5  # landmark 1 well established
    ps.lm_count[:, 2] = 1  # landmark 2 behind: outside a 180 deg FOV, never counted as missed
    ps.lm_count[:, 3] = 1  # landmark 3 at 15 m, left: inside, but observed each epoch below
    kind = np.full((2, 1), da.KNOWN, dtype=np.int8)
    slot = np.full((2, 1), 3, dtype=np.int64)
    deleted = [da.update_misses(ps, kind, slot, 30.0, math.pi, misses=3) for _ in range(3)]
    assert deleted == [0, 0, 2]
    ids = ps.lm_ids[:, :4]
    assert np.all(ids[:, 0] == -1) and np.all(ids[:, 1:] >= 0)
    assert np.all(ps.lm_misses[:, 2] == 0) and np.all(ps.lm_misses[:, 3] == 0)
