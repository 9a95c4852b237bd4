"""Data association (estimators.association): known ids, maximum likelihood with gates, pruning."""

from __future__ import annotations

import math

import numpy as np
import pytest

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


# ----------------------------------------------------------------------------------------------
# Compiled ML association (estimators._association_kernels) against the numpy reference


def _random_case(rng: np.random.Generator, with_pose: bool, ties: bool = False):
    """Particles scattered about a true pose, maps of jittered true landmarks (some deleted, some
    duplicated), observations of visible landmarks with noise, plus clutter and unmapped ones."""
    m = int(rng.integers(1, 25))
    n_true = int(rng.integers(1, 60))
    k = int(rng.integers(1, 15))
    spread = rng.choice([0.5, 3.0, 15.0])
    lms = rng.uniform(-spread * 4, spread * 4, (n_true, 2))
    pose = np.array([0.0, 0.0, rng.uniform(-math.pi, math.pi)])
    ps = pc.make_particles(m, pose)
    ps.poses[:] = pose + rng.normal(0, [0.3, 0.3, 0.03], (m, 3)) * rng.choice([0.1, 1.0, 5.0])
    ps.poses[:, 2] = (ps.poses[:, 2] + math.pi) % (2 * math.pi) - math.pi
    for j in range(n_true):
        sc = rng.choice([0.02, 0.3, 2.0])
        sq = np.zeros((m, 2, 2))
        sq[:, 0, 0] = rng.uniform(0.2, 1.0, m) * sc
        sq[:, 1, 1] = rng.uniform(0.2, 1.0, m) * sc
        sq[:, 1, 0] = rng.normal(0, 0.5, m) * sc
        pc.add_landmarks(ps, np.arange(m), lms[j] + rng.normal(0, 0.5 * sc, (m, 2)), sq)
        if ties and rng.random() < 0.3:  # an exact duplicate: d2 ties, argmin takes the first slot
            last = int(ps.n_lm[0]) - 1
            pc.add_landmarks(ps, np.arange(m), ps.lm_mean[:, last].copy(), sq)
    n = ps.max_landmarks
    ps.lm_ids[:, :n][rng.random((m, n)) < 0.1] = -1
    sr, sb = float(rng.choice([0.1, 1.0])), float(rng.choice([math.radians(1.0), 0.03]))
    pick = rng.integers(0, n_true, k)
    z = observe(pose, lms[pick]) + rng.normal(0, 1.0, (k, 2)) * [sr, sb] * rng.choice([1.0, 3.0, 6.0])
    clutter = rng.random(k) < 0.3
    z[clutter] = np.column_stack([rng.uniform(0.5, spread * 6, clutter.sum()), rng.uniform(-math.pi, math.pi, clutter.sum())])
    z[:, 1] = (z[:, 1] + math.pi) % (2 * math.pi) - math.pi
    psq = None
    if with_pose:
        a = rng.normal(0, 1.0, (m, 3, 3)) * rng.choice([0.01, 0.1, 0.5])
        psq = np.linalg.cholesky(a @ np.swapaxes(a, 1, 2) + 1e-6 * np.eye(3))
    return ps, z, sr, sb, psq


@pytest.mark.parametrize("with_pose", [False, True])
def test_ml_numba_equals_numpy_on_random_inputs(with_pose: bool) -> None:
    rng = np.random.default_rng(7 + with_pose)
    counts = np.zeros(3, dtype=np.int64)
    stats0 = da.STATS.copy()
    for t in range(300):
        ps, z, sr, sb, psq = _random_case(rng, with_pose, ties=t % 3 == 0)
        gate, new = [(9.21, 25.0), (9.21, 9.21), (2.0, 100.0), (13.8, 13.8 + 1e-9)][t % 4]
        k1, s1 = da.associate_ml(ps, z, sr, sb, gate, new, psq, backend="numpy")
        k2, s2 = da.associate_ml(ps, z, sr, sb, gate, new, psq, backend="numba")
        np.testing.assert_array_equal(k2, k1)
        np.testing.assert_array_equal(s2, s1)
        counts += np.bincount(k1.ravel(), minlength=3)
    assert counts.min() > 100, counts  # every kind of decision occurs
    exact, ring, handed = da.STATS - stats0
    assert handed > 0  # the duplicates' ties went to the reference (and still agree)
    assert exact > 0


def test_ml_reference_on_a_subset_of_particles_is_the_full_reference() -> None:
    """The numba backend redoes flagged particles alone: the reference per row must not depend on the batch."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        ps, z, sr, sb, psq = _random_case(rng, True)
        n = ps.max_landmarks
        full = da.mahalanobis2(ps.poses, ps.lm_mean[:, :n], ps.lm_sqrt[:, :n], z, sr, sb, psq)
        r = np.flatnonzero(rng.random(ps.m) < 0.5)
        sub = da.mahalanobis2(ps.poses[r], ps.lm_mean[r, :n], ps.lm_sqrt[r, :n], z, sr, sb, psq[r])
        np.testing.assert_array_equal(sub, full[r])


def test_ml_pregate_bound_is_below_the_distance() -> None:
    """The kernel's pre-gate lower bounds (module docstring of _association_kernels) hold for every pair."""
    rng = np.random.default_rng(11)
    m, n, k = 200, 40, 8
    poses = rng.normal(0, [5, 5, 2], (m, 3))
    lm = rng.normal(0, 20, (m, n, 2)) * rng.choice([0.05, 1.0], (m, n, 1))
    sq = np.tril(rng.normal(0, 1, (m, n, 2, 2)) * rng.choice([0.01, 0.3, 3.0], (m, n, 1, 1)))
    a = rng.normal(0, 1.0, (m, 3, 3)) * rng.choice([0.0, 0.05, 0.5, 2.0], (m, 1, 1))
    sv = np.linalg.cholesky(a @ np.swapaxes(a, 1, 2) + 1e-9 * np.eye(3))
    z = np.column_stack([rng.uniform(0, 60, k), rng.uniform(-math.pi, math.pi, k)])
    sr, sb = 0.5, 0.02
    d2 = da.mahalanobis2(poses, lm, sq, z, sr, sb, sv)  # (m, k, n)
    dx, dy = lm[..., 0] - poses[:, None, 0], lm[..., 1] - poses[:, None, 1]
    q = dx * dx + dy * dy
    rho = np.sqrt(q)
    tm = sq[..., 0, 0] ** 2 + sq[..., 1, 0] ** 2 + sq[..., 1, 1] ** 2
    txy = (sv[:, :2] ** 2).sum((1, 2))[:, None]
    tv = (sv**2).sum((1, 2))[:, None]
    a0 = tm + txy + sr * sr
    a1 = (tm + tv) / q + tv + sb * sb
    er = z[None, :, None, 0] - rho[:, None, :]
    assert np.all(er**2 / a0[:, None, :] <= d2 * (1 + 1e-9))
    th = poses[:, None, 2] + z[None, :, 1]
    px = poses[:, None, 0] + z[None, :, 0] * np.cos(th)
    py = poses[:, None, 1] + z[None, :, 0] * np.sin(th)
    dd = (lm[:, None, :, 0] - px[..., None]) ** 2 + (lm[:, None, :, 1] - py[..., None]) ** 2
    bound = dd / (a0[:, None, :] + rho[:, None, :] * z[None, :, None, 0] * a1[:, None, :])
    assert np.all(bound <= d2 * (1 + 1e-9))
    assert np.mean(bound > 0.05 * d2) > 0.3  # and it is not vacuous (trace bounds: loose, cheap)


def test_known_association_scan_equals_find_slots() -> None:
    rng = np.random.default_rng(5)
    ps = pc.make_particles(30, np.zeros(3))
    for _ in range(25):
        rows = np.flatnonzero(rng.random(30) < 0.7)
        pc.add_landmarks(ps, rows, np.zeros((rows.size, 2)), np.zeros((rows.size, 2, 2)), rng.integers(0, 40, rows.size))
    pc.delete_landmarks(ps, np.array([0, 3, 3]), np.array([1, 0, 2]))
    ids = np.array([3, 7, 7, 39, 100, 0])
    kind, slot = da.associate_known(ps, ids)
    np.testing.assert_array_equal(slot, pc.find_slots(ps, ids))
    np.testing.assert_array_equal(kind[:, 2][slot[:, 2] < 0], da.OUTLIER)


def _run_with_association_check(name: str, seq, particles: int, backend: str):
    """Run ``name`` with association ``backend``; every associate_ml call is checked against the other backend."""
    from estimators.base import FilterConfig, make_estimator
    from estimators.runner import run_sequence

    calls = [0, 0]
    real = da.associate_ml

    def checked(*a, **kw):
        kw.pop("backend", None)
        k1, s1 = real(*a, backend="numpy", **kw)
        k2, s2 = real(*a, backend="numba", **kw)
        np.testing.assert_array_equal(k1, k2)
        np.testing.assert_array_equal(s1, s2)
        calls[0] += 1
        calls[1] += int((k1 == da.KNOWN).sum())
        return (k1, s1) if backend == "numpy" else (k2, s2)

    est = make_estimator(name, FilterConfig.from_sequence(seq, particles=particles), np.random.default_rng(1))
    da.associate_ml = checked
    try:
        res = run_sequence(est, seq, warmup=False)
    finally:
        da.associate_ml = real
    return res, calls


@pytest.fixture(scope="module")
def sim_no_ids():
    from clients.simulator import SimConfig, simulate

    return simulate(SimConfig(loops=1, ids=False, seed=4))[1]


@pytest.fixture(scope="module")
def victoria_excerpt():
    from pathlib import Path

    from clients.importers import import_victoria

    return import_victoria(Path(__file__).parent / "data" / "victoria").sequence


@pytest.mark.parametrize("name", ["sofastslam", "fastslam2", "fastslam1", "ufastslam"])
@pytest.mark.parametrize("log", ["sim_no_ids", "victoria_excerpt"])
def test_ml_backends_give_identical_runs(name: str, log: str, request: pytest.FixtureRequest) -> None:
    """Same decisions at every epoch, and bit-identical estimates, with either association backend."""
    seq = request.getfixturevalue(log)
    assert not seq.has_ids
    a, calls = _run_with_association_check(name, seq, 20, "numba")
    b, _ = _run_with_association_check(name, seq, 20, "numpy")
    assert calls[0] > 30 and calls[1] > 100
    np.testing.assert_array_equal(a.mean_poses, b.mean_poses)
    fa, fb = a.final, b.final
    for f in ("pose", "pose_cov", "landmark_ids", "landmarks", "landmark_covs", "path", "nis"):
        np.testing.assert_array_equal(getattr(fa, f), getattr(fb, f))
    assert fa.landmarks.shape[0] > 3
