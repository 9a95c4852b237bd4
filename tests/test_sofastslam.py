"""SOFastSLAM: compiled kernels vs the numpy/DD2 reference, square-root health, accuracy bounds,
weights, wrap-around, unknown association."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from clients.simulator import SimConfig, simulate
from estimators import particles as pc
from estimators.angles import wrap
from estimators.base import Estimate, FilterConfig, make_estimator
from estimators.models import bicycle, observe
from estimators.runner import _loop, position_rmse, run_sequence
from estimators.sequence import Sequence
from estimators.sofastslam import SOFastSLAM

DT_NS = 25_000_000


@pytest.fixture(scope="module")
def one_loop() -> Sequence:
    return simulate(SimConfig(loops=1, seed=1))[1]


def _prefix_run(
    seq: Sequence, backend: str, n_controls: int, m: int, seed: int = 0, time_update: str = "equivariant", **kw
) -> tuple[np.ndarray, SOFastSLAM]:
    cfg = FilterConfig.from_sequence(seq, particles=m, options={"backend": backend, "time_update": time_update}, **kw)
    est = SOFastSLAM(cfg, np.random.default_rng(seed))
    ne = int(np.searchsorted(seq.epoch_control_index(), n_controls, side="right"))
    mp, _ = _loop(est, seq, n_controls, ne, None)
    return mp, est


def _assert_same_state(a: tuple[np.ndarray, SOFastSLAM], b: tuple[np.ndarray, SOFastSLAM], tol: float = 1e-9) -> None:
    (ma, ea), (mb, eb) = a, b
    pa, pb = ea.ps, eb.ps
    np.testing.assert_allclose(ma, mb, rtol=0, atol=tol)
    np.testing.assert_allclose(pa.poses, pb.poses, rtol=0, atol=tol)
    np.testing.assert_allclose(pa.log_weights, pb.log_weights, rtol=0, atol=tol)
    np.testing.assert_allclose(pa.extra["pose_sqrt"], pb.extra["pose_sqrt"], rtol=0, atol=tol)
    n = pa.max_landmarks
    assert n > 0 and n == pb.max_landmarks
    np.testing.assert_array_equal(pa.lm_ids[:, :n], pb.lm_ids[:, :n])
    np.testing.assert_array_equal(pa.lm_count[:, :n], pb.lm_count[:, :n])
    np.testing.assert_allclose(pa.lm_mean[:, :n], pb.lm_mean[:, :n], rtol=0, atol=tol)
    np.testing.assert_allclose(pa.lm_sqrt[:, :n], pb.lm_sqrt[:, :n], rtol=0, atol=tol)


@pytest.mark.parametrize("time_update", ["equivariant", "per-particle"])
@pytest.mark.parametrize("ids", [True, False])
def test_compiled_equals_numpy_reference(one_loop: Sequence, ids: bool, time_update: str) -> None:
    seq = one_loop if ids else dataclasses.replace(one_loop, has_ids=False, obs_ids=np.full_like(one_loop.obs_ids, -1))
    a = _prefix_run(seq, "numba", 1200, 16, time_update=time_update)
    b = _prefix_run(seq, "numpy", 1200, 16, time_update=time_update)
    assert a[1].ps.n_hist == b[1].ps.n_hist > 100
    _assert_same_state(a, b)


@pytest.mark.parametrize("model", ["unicycle", "odometry", "acfr"])
def test_compiled_generic_motion_equals_reference(one_loop: Sequence, model: str) -> None:
    """The generic (non-hoisted) kernel path, on the same observations with re-expressed controls."""
    v, g = one_loop.controls[:, 0], one_loop.controls[:, 1]
    dt = 0.025
    w = v * np.sin(g) / 4.0
    params: dict[str, float] = {}
    if model == "unicycle":
        controls, noise = np.column_stack([v, w]), np.array([0.3, 0.02])
    elif model == "acfr":  # (encoder speed, steer) with Victoria-Park-like geometry
        controls, noise = one_loop.controls, one_loop.control_noise
        params = {"wheelbase_m": 2.83, "encoder_offset_m": 0.76, "laser_forward_m": 3.78, "laser_lateral_m": 0.5}
    else:
        controls = np.column_stack([v * dt * np.cos(g), v * dt * np.sin(g), w * dt])
        noise = np.array([0.01, 0.005, 0.002])
    seq = dataclasses.replace(one_loop, motion_model=model, motion_params=params, controls=controls, control_noise=noise)
    _assert_same_state(_prefix_run(seq, "numba", 500, 8), _prefix_run(seq, "numpy", 500, 8))


def test_square_roots_stay_positive_definite(one_loop: Sequence) -> None:
    """Pose square roots (before each update) and landmark square roots stay lower-triangular PD over a run.

    (Right after a reset to zero, one bicycle step gives a genuinely rank-2 covariance; QR handles it.)
    """
    cfg = FilterConfig.from_sequence(one_loop, particles=20)
    est = SOFastSLAM(cfg, np.random.default_rng(3))
    ci = one_loop.epoch_control_index()
    dts = one_loop.dts()
    i = 0
    worst_pose = np.inf
    worst_lm = np.inf
    for e in range(one_loop.n_epochs):
        while i < ci[e]:
            est.predict(one_loop.controls[i], dts[i])
            i += 1
        sx = est.ps.extra["pose_sqrt"]
        assert np.all(np.triu(sx, 1) == 0.0) and np.all(np.diagonal(sx, axis1=1, axis2=2) >= 0.0)
        worst_pose = min(worst_pose, float(np.diagonal(sx, axis1=1, axis2=2).min()))
        est.update(*one_loop.epoch(e))
        ps = est.ps
        act = pc.active_mask(ps)
        s = ps.lm_sqrt[:, : ps.max_landmarks][act]
        assert np.all(np.triu(s, 1) == 0.0)
        worst_lm = min(worst_lm, float(np.diagonal(s, axis1=1, axis2=2).min()))
        assert np.all(np.isfinite(ps.poses)) and np.all(np.isfinite(ps.log_weights))
    assert worst_pose > 0.0 and worst_lm > 0.0
    final = est.estimate()
    assert isinstance(final, Estimate)
    assert np.all(np.linalg.eigvalsh(final.landmark_covs) > 0.0)
    assert final.path.shape == (one_loop.n_epochs, 3) and final.landmarks.shape == (30, 2)


# Position RMSE bound on the seeded default scenario (Bailey's map, TWO loops, M = 50, sim seed s,
# filter Generator seed s). Derived from 20 repeated runs (seeds 0..19) of this implementation:
#   RMSE [m] = 1.86 2.40 3.19 3.19 3.23 3.92 4.33 4.40 4.50 4.54 4.76 4.83 4.98 5.43 6.28 6.46 6.52 6.62 7.30 7.70
#   (median 4.65, mean 4.82, sd ~1.6, so the mean of 3 seeds has sd ~0.9).
# Bound: mean over seeds 0, 1, 2 < 7.0 m (about 2.4 sd above the expected mean).
# A broken filter exceeds it: dead reckoning (no update) gave a mean 10.7 m over seeds 0..9 (10.2 m on
# seeds 0-2). One loop is NOT used: there dead reckoning (median 6.7 m) is too close to the filter (4.6 m).
# Ignoring the weights is barely visible in this RMSE for SOFastSLAM (median 4.65 -> 4.84 m; the DD2
# proposal already pulls every particle onto its map): `test_weights_select_consistent_particles` covers it.
RMSE_BOUND_TWO_LOOPS_M50 = 7.0


def test_rmse_bound_default_scenario() -> None:
    rmses = []
    for s in (0, 1, 2):
        seq = simulate(SimConfig(loops=2, seed=s))[1]
        est = make_estimator("sofastslam", FilterConfig.from_sequence(seq, particles=50), np.random.default_rng(s))
        rmses.append(position_rmse(run_sequence(est, seq, warmup=False).mean_poses, seq)[0])
    assert float(np.mean(rmses)) < RMSE_BOUND_TWO_LOOPS_M50, rmses


def test_weights_select_consistent_particles() -> None:
    """Half the particles are 1.5 m off their (correct) map: eq. 27 must give them ~zero weight."""
    cfg = FilterConfig(
        motion_model="bicycle", motion_params={"wheelbase_m": 4.0}, control_noise=np.array([0.3, math.radians(3)]),
        sigma_range_m=0.1, sigma_bearing_rad=math.radians(1.0), particles=40, association="known",
    )  # fmt: skip
    est = SOFastSLAM(cfg, np.random.default_rng(0))
    lms = np.array([[10.0, 5.0], [12.0, -6.0], [20.0, 1.0]])
    m = cfg.particles
    for j, lm in enumerate(lms):
        pc.add_landmarks(est.ps, np.arange(m), np.tile(lm, (m, 1)), np.tile(0.05 * np.eye(2), (m, 1, 1)), np.full(m, j))
    est.ps.poses[m // 2 :, 1] += 1.5
    truth = np.zeros(3)
    for _ in range(9):
        est.predict(np.array([3.0, 0.0]), 0.025)
        truth = bicycle(truth, np.array([3.0, 0.0]), 0.025, {"wheelbase_m": 4.0})
    z = observe(truth, lms) + np.random.default_rng(1).normal(0, [0.1, math.radians(1.0)], (3, 2))
    before = est.mean_pose()
    assert abs(before[1] - 0.75) < 0.01
    est.update(z, np.arange(3))
    after = est.mean_pose()
    assert np.hypot(*(after[:2] - truth[:2])) < 0.1
    assert np.all(np.abs(est.ps.poses[:, 1] - truth[1]) < 0.3)  # resampling kept the consistent half only


def _straight_sequence(seed: int, heading: float, fov: float, n: int = 1600) -> Sequence:
    """A bicycle weaving along a straight road at ``heading`` with landmarks on both sides."""
    rng = np.random.default_rng(seed)
    c, s = math.cos(heading), math.sin(heading)
    rot = np.array([[c, -s], [s, c]])
    along = np.arange(-20.0, 160.0, 10.0)
    local = np.concatenate([np.column_stack([along, np.full_like(along, 7.0)]), np.column_stack([along + 5, np.full_like(along, -6.0)])])
    lms = local @ rot.T
    pose = np.array([0.0, 0.0, heading])
    truth, controls, epochs, offsets, zs, ids = [], [], [], [0], [], []
    for i in range(n):
        g = 0.06 * math.sin(2 * math.pi * i * 0.025 / 8.0)
        pose = bicycle(pose, np.array([3.0, g]), 0.025, {"wheelbase_m": 4.0})
        truth.append(pose)
        controls.append([3.0 + 0.3 * rng.standard_normal(), g + math.radians(3) * rng.standard_normal()])
        if (i + 1) % 9 == 0:
            zt = observe(pose, lms)
            vis = np.flatnonzero((zt[:, 0] < 30.0) & (np.abs(zt[:, 1]) <= 0.5 * fov))
            z = zt[vis] + rng.normal(0, [0.1, math.radians(1.0)], (vis.size, 2))
            epochs.append((i + 1) * DT_NS)
            zs.append(z)
            ids.append(vis)
            offsets.append(offsets[-1] + vis.size)
    return Sequence(
        motion_model="bicycle", motion_params={"wheelbase_m": 4.0}, control_noise=np.array([0.3, math.radians(3)]),
        sigma_range_m=0.1, sigma_bearing_rad=math.radians(1.0), max_range_m=30.0, fov_rad=fov, has_ids=True,
        start_stamp_ns=0, initial_pose=np.array([0.0, 0.0, heading]),
        control_stamps_ns=np.arange(1, n + 1, dtype=np.int64) * DT_NS, controls=np.array(controls),
        epoch_stamps_ns=np.array(epochs, dtype=np.int64), obs_offsets=np.array(offsets, dtype=np.int64),
        obs_z=np.concatenate(zs), obs_ids=np.concatenate(ids).astype(np.int64),
        truth_stamps_ns=np.arange(1, n + 1, dtype=np.int64) * DT_NS, truth_poses=np.array(truth),
        true_landmark_ids=np.arange(len(lms), dtype=np.int64), true_landmarks=lms,
    )  # fmt: skip


def _rmse_and_nis(seq: Sequence, seed: int) -> tuple[float, np.ndarray, np.ndarray, float]:
    """Position RMSE, NIS of known-landmark updates, their bearings, and the heading RMSE."""
    est = SOFastSLAM(FilterConfig.from_sequence(seq, particles=20), np.random.default_rng(seed))
    nis, brg = [], []
    seen: set[int] = set()

    def hook(e: int, es: SOFastSLAM) -> None:
        z, ids = seq.epoch(e)
        known = np.array([int(i) in seen for i in ids], dtype=bool)  # mapped before this epoch
        seen.update(int(i) for i in ids)
        assert es.last_nis.size == known.sum()
        nis.extend(es.last_nis.tolist())
        brg.extend(z[known, 1].tolist())

    r = run_sequence(est, seq, on_epoch=hook, warmup=False)
    dth = wrap(r.mean_poses[:, 2] - seq.truth_poses[:, 2])
    return position_rmse(r.mean_poses, seq)[0], np.array(nis), np.array(brg), float(np.sqrt(np.mean(dth**2)))


def test_heading_across_pi_estimated_as_well_as_elsewhere() -> None:
    """Driving at heading ~pi (crossing +-pi all the time) vs heading 0, same noise draws."""
    a0 = np.array([_rmse_and_nis(_straight_sequence(s, 0.0, math.pi), s) for s in range(4)], dtype=object)
    api = np.array([_rmse_and_nis(_straight_sequence(s, math.pi, math.pi), s) for s in range(4)], dtype=object)
    r0, rpi = a0[:, 0].astype(float), api[:, 0].astype(float)
    h0, hpi = a0[:, 3].astype(float), api[:, 3].astype(float)
    assert np.median(r0) < 1.0 and np.median(h0) < 0.02  # the scenario itself is easy
    assert np.median(rpi) < 1.5 * np.median(r0) + 0.1, (r0, rpi)
    assert np.median(hpi) < 1.5 * np.median(h0) + 0.005, (h0, hpi)  # an arithmetic heading mean gives ~pi


def test_bearings_near_pi_360_sensor() -> None:
    """Landmarks behind the vehicle (bearings ~ +-pi) are fused as consistently as those ahead.

    Per-seed RMSE on this short run varies by 3x either way, so medians over 5 seeds are compared.
    """
    r360, r180, nis, brg = [], [], [], []
    for s in range(5):
        r, n, b, _ = _rmse_and_nis(_straight_sequence(s, 0.0, 2 * math.pi), s)
        r360.append(r)
        nis.append(n)
        brg.append(b)
        r180.append(_rmse_and_nis(_straight_sequence(s, 0.0, math.pi), s)[0])
    nis_a, brg_a = np.concatenate(nis), np.concatenate(brg)
    behind = np.abs(brg_a) > 2.6
    ahead = np.abs(brg_a) < 0.8
    assert behind.sum() > 200 and ahead.sum() > 200
    assert np.all(np.isfinite(nis_a))
    # chi2(2) has mean 2; a wrap bug at the cut gives NIS ~ (2 pi / sigma_b)^2 ~ 1e5
    assert 1.0 < np.mean(nis_a[behind]) < 3.0 and 1.0 < np.mean(nis_a[ahead]) < 3.0
    assert np.median(r360) < 1.5 * np.median(r180) + 0.1, (r360, r180)


def test_unknown_association_close_to_known_and_no_duplicates() -> None:
    known, unknown = [], []
    for s in range(6):
        seq = simulate(SimConfig(loops=1, seed=s))[1]
        hid = dataclasses.replace(seq, has_ids=False, obs_ids=np.full_like(seq.obs_ids, -1))
        for sq, out in ((seq, known), (hid, unknown)):
            est = make_estimator("sofastslam", FilterConfig.from_sequence(sq, particles=50), np.random.default_rng(s))
            r = run_sequence(est, sq, warmup=False)
            out.append(position_rmse(r.mean_poses, sq)[0])
        lm = r.final.landmarks
        n_seen = len(np.unique(seq.obs_ids))
        assert len(lm) == n_seen  # one landmark per true landmark seen: no duplicates, none missing
        d = np.linalg.norm(lm[:, None] - lm[None], axis=2) + np.eye(len(lm)) * 1e9
        assert d.min() > 10.0  # true landmarks are >= 19.5 m apart
    assert np.median(unknown) <= 1.5 * np.median(known), (known, unknown)


def test_interface_reset_and_errors(one_loop: Sequence) -> None:
    est = make_estimator("sofastslam", FilterConfig.from_sequence(one_loop, particles=5), np.random.default_rng(0))
    est.predict(one_loop.controls[0], 0.025)
    est.update(*one_loop.epoch(0))
    assert est.estimate().landmarks.shape[0] > 0
    est.reset(np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(est.mean_pose(), [1.0, 2.0, 3.0])
    assert est.estimate().landmarks.shape == (0, 2) and est.estimate().path.shape == (0, 3)
    with pytest.raises(ValueError):
        SOFastSLAM(FilterConfig.from_sequence(one_loop, options={"backend": "cuda"}), np.random.default_rng(0))
    est.update(np.zeros((0, 2)), np.zeros(0, dtype=np.int64))  # an empty epoch is fine
    assert wrap(est.mean_pose()[2]) == est.mean_pose()[2]
