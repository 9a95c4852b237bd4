"""The equivariant time update (docs/equivariant.md, issue 17 tests (a)-(c)) and its fallback.

(a) SOFastSLAM's equivariant update equals, to rounding, a per-particle DD2 (numpy reference built
    on ``estimators.dd2``) that carries the square root triangularised in the frame of the
    particle's pose at the last epoch (``A_i tria(A_i^T B_i)``, the untriangularised mapped root),
    on every motion model, over runs with resampling, with and without live queries mid-interval;
(b) against today's per-particle update (triangularised after every control), the mean and
    ``S S^T`` after each interval agree closely on the paper's world;
(c) FastSLAM 2.0's equivariant and per-particle runs are equal to rounding.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest

from estimators import _sofastslam_kernels as kern
from estimators import dd2
from estimators import equivariant as eqv
from estimators import kernels as kn
from estimators.base import FilterConfig, make_estimator
from estimators.models import motion
from estimators.runner import _loop
from estimators.sequence import Sequence
from estimators.sofastslam import SOFastSLAM

log = logging.getLogger(__name__)


def _rot(theta: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    a = np.zeros(theta.shape + (3, 3))
    a[..., 0, 0], a[..., 0, 1], a[..., 1, 0], a[..., 1, 1], a[..., 2, 2] = c, -s, s, c, 1.0
    return a


class BodyFrameDD2(SOFastSLAM):
    """Reference: per-particle DD2 (numpy) carrying ``A_i tria(A_i^T B_i)`` between epochs,
    ``A_i = blkdiag(R(theta_i), 1)`` with ``theta_i`` the particle's heading after the last epoch
    with observations; the root is triangularised when handed to an epoch's update."""

    def __init__(self, config: FilterConfig, rng: np.random.Generator) -> None:
        opts = dict(config.options, backend="numpy", time_update="per-particle")
        super().__init__(dataclasses.replace(config, options=opts), rng)
        self._anchor = self.ps.poses[:, 2].copy()

    def _step(self, poses, sx, control, dt):
        c = self.config

        def f(x, w):
            return motion(c.motion_model, x, np.asarray(control, float) + w, dt, c.motion_params)

        mean, s1x, s1w, s2x, s2w, _ = dd2.dd2_moments(f, poses, sx, np.diag(self._sw), self.h, angle_out=(2,))
        a = _rot(self._anchor)
        b = np.swapaxes(a, -1, -2) @ np.concatenate([s1x, s1w, s2x, s2w], axis=-1)
        return mean, a @ dd2.triangularise(b)

    def update(self, z, ids) -> None:
        observed = np.asarray(z).reshape(-1, 2).shape[0] > 0
        if observed:
            self.ps.extra["pose_sqrt"] = dd2.triangularise(self.ps.extra["pose_sqrt"])
        super().update(z, ids)
        if observed:
            self._anchor = self.ps.poses[:, 2].copy()


def _model_sequence(seq: Sequence, model: str) -> Sequence:
    """The same observations with the controls re-expressed for ``model`` (as tests/test_sofastslam.py)."""
    if model == "bicycle":
        return seq
    v, g = seq.controls[:, 0], seq.controls[:, 1]
    dt = 0.025
    w = v * np.sin(g) / 4.0
    params: dict[str, float] = {}
    if model == "unicycle":
        controls, noise = np.column_stack([v, w]), np.array([0.3, 0.02])
    elif model == "acfr":
        controls, noise = seq.controls, seq.control_noise
        params = {"wheelbase_m": 2.83, "encoder_offset_m": 0.76, "laser_forward_m": 3.78, "laser_lateral_m": 0.5}
    else:
        controls = np.column_stack([v * dt * np.cos(g), v * dt * np.sin(g), w * dt])
        noise = np.array([0.01, 0.005, 0.002])
    return dataclasses.replace(seq, motion_model=model, motion_params=params, controls=controls, control_noise=noise)


def _run(est, seq: Sequence, n_controls: int, query_every: int = 0):
    """Feed the first ``n_controls`` controls and their epochs; with ``query_every`` read the particle
    arrays and the estimate every so many controls, as a live query does."""
    ne = int(np.searchsorted(seq.epoch_control_index(), n_controls, side="right"))
    if not query_every:
        mp, _ = _loop(est, seq, n_controls, ne, None)
        return mp
    predict = est.predict
    count = [0]

    def querying(u, dt):
        predict(u, dt)
        count[0] += 1
        if count[0] % query_every == 0:
            est.ps.poses.sum()
            est.estimate()

    est.predict = querying
    est.predict_many = None  # the runner's per-control loop, so that the queries happen mid-interval
    mp, _ = _loop(est, seq, n_controls, ne, None)
    return mp


def _state(est) -> dict[str, np.ndarray]:
    ps = est.ps
    n = ps.max_landmarks
    return {
        "poses": ps.poses.copy(), "log_weights": ps.log_weights.copy(), "pose_sqrt": ps.extra["pose_sqrt"].copy(),
        "lm_mean": ps.lm_mean[:, :n].copy(), "lm_ids": ps.lm_ids[:, :n].copy(), "parents": ps.hist_parent[: ps.n_hist].copy(),
    }  # fmt: skip


def _resamples(est) -> int:
    ps = est.ps
    return int(sum((ps.hist_parent[t] != np.arange(ps.m)).any() for t in range(ps.n_hist)))


@pytest.mark.parametrize("model", ["bicycle", "unicycle", "odometry", "acfr"])
def test_a_equivariant_equals_body_frame_per_particle_dd2(one_loop, model: str) -> None:
    seq = _model_sequence(one_loop[1], model)
    cfg = FilterConfig.from_sequence(seq, particles=12)
    n = 900
    eq = SOFastSLAM(cfg, np.random.default_rng(3))
    mp_eq = _run(eq, seq, n)
    queried = SOFastSLAM(cfg, np.random.default_rng(3))
    mp_q = _run(queried, seq, n, query_every=4)
    ref = BodyFrameDD2(cfg, np.random.default_rng(3))
    mp_ref = _run(ref, seq, n)
    assert eq.time_update_info()["equivariant_intervals"] > 30
    assert eq.time_update_info()["per_particle_intervals"] == 0
    assert _resamples(eq) >= 3, "the run must resample in between"
    # A live query mid-interval changes nothing: bit-identical.
    np.testing.assert_array_equal(mp_q, mp_eq)
    for k, v in _state(eq).items():
        np.testing.assert_array_equal(_state(queried)[k], v, err_msg=k)
    # Equal to rounding to the per-particle reference.
    np.testing.assert_allclose(mp_eq, mp_ref, rtol=0, atol=1e-9)
    se, sr = _state(eq), _state(ref)
    np.testing.assert_array_equal(se["parents"], sr["parents"])
    np.testing.assert_array_equal(se["lm_ids"], sr["lm_ids"])
    for k in ("poses", "log_weights", "lm_mean"):
        np.testing.assert_allclose(se[k], sr[k], rtol=0, atol=1e-8, err_msg=k)
    # mid-interval state (last controls after the last epoch): S S^T equal as well
    pe, pr = se["pose_sqrt"], ref.ps.extra["pose_sqrt"]
    np.testing.assert_allclose(pe @ np.swapaxes(pe, -1, -2), pr @ np.swapaxes(pr, -1, -2), rtol=0, atol=1e-12)


def test_a_numpy_backend_equals_compiled(one_loop) -> None:
    seq = one_loop[1]
    runs = []
    for backend in ("numba", "numpy"):
        est = SOFastSLAM(FilterConfig.from_sequence(seq, particles=10, options={"backend": backend}), np.random.default_rng(1))
        runs.append((_run(est, seq, 700), _state(est)))
    np.testing.assert_allclose(runs[0][0], runs[1][0], rtol=0, atol=1e-9)
    for k in ("poses", "pose_sqrt", "log_weights", "lm_mean"):
        np.testing.assert_allclose(runs[0][1][k], runs[1][1][k], rtol=0, atol=1e-9, err_msg=k)


def test_b_close_to_triangularised_per_particle_update(two_loop) -> None:
    """Per interval, from the same particles: mean and S S^T of the two updates (paper's world, M = 100)."""
    seq = two_loop[1]
    cfg = FilterConfig.from_sequence(seq, particles=100)
    est = SOFastSLAM(cfg, np.random.default_rng(0))
    code, prm = kn.motion_code(cfg.motion_model), kn.motion_params(cfg.motion_model, cfg.motion_params)
    sw = np.ascontiguousarray(cfg.control_noise)
    u3, work = np.zeros(3), np.zeros((3, 2 * (3 + sw.size)))
    ctrl_idx = seq.epoch_control_index()
    dts = seq.dts()
    i = 0
    worst_cov = worst_mean = 0.0
    intervals = 0
    poses = est.ps.poses.copy()  # the particles at the start of an interval (covariance zero)
    sx = np.zeros((est.ps.m, 3, 3))
    for e in range(seq.n_epochs):
        stop = int(ctrl_idx[e])
        while i < stop:
            est.predict(seq.controls[i], dts[i])
            u3[:2] = seq.controls[i]
            kern.predict_kernel(poses, sx, code, prm, u3, sw, float(dts[i]), est.h, work)
            i += 1
        z, ids = seq.epoch(e)
        if len(z) == 0:  # an epoch without observations: the interval goes on
            est.update(z, ids)
            continue
        got_p, got_s = est.ps.poses, est.ps.extra["pose_sqrt"]
        cov_ref = sx @ np.swapaxes(sx, -1, -2)
        cov_got = got_s @ np.swapaxes(got_s, -1, -2)
        if np.any(cov_ref):
            intervals += 1
            rel = np.linalg.norm(cov_got - cov_ref, axis=(1, 2)) / np.linalg.norm(cov_ref, axis=(1, 2))
            d = got_p - poses
            d[:, 2] = np.angle(np.exp(1j * d[:, 2]))
            std = np.sqrt(np.trace(cov_ref, axis1=1, axis2=2))
            worst_cov = max(worst_cov, float(rel.max()))
            worst_mean = max(worst_mean, float((np.linalg.norm(d, axis=1) / std).max()))
        est.update(z, ids)
        assert not np.any(est.ps.extra["pose_sqrt"])
        poses = est.ps.poses.copy()
        sx = np.zeros((est.ps.m, 3, 3))
    log.warning("(b) %d intervals: max relative |dP|_F/|P|_F = %.3g, max |d mean|/sqrt(tr P) = %.3g",
                intervals, worst_cov, worst_mean)  # fmt: skip
    assert intervals > 1000
    assert worst_cov < 5e-4, worst_cov  # measured 5.8e-5 (seed 0, M = 100)
    assert worst_mean < 1e-6, worst_mean  # measured 1.1e-7


@pytest.mark.parametrize("ids", [True, False])
def test_c_fastslam2_equivariant_equals_per_particle(one_loop, ids: bool) -> None:
    seq = one_loop[1]
    if not ids:
        seq = dataclasses.replace(seq, has_ids=False, obs_ids=np.full_like(seq.obs_ids, -1))
    out = {}
    for tu in ("equivariant", "per-particle"):
        cfg = FilterConfig.from_sequence(seq, particles=20, options={"time_update": tu})
        est = make_estimator("fastslam2", cfg, np.random.default_rng(5))
        mp = _run(est, seq, 2500)
        ps = est.ps
        out[tu] = (mp, ps.poses.copy(), ps.extra["cov"].copy(), ps.log_weights.copy(), ps.hist_parent[: ps.n_hist].copy())
        info = est.time_update_info()
        assert info["time_update"] == tu
        assert (info["equivariant_intervals"] > 50) == (tu == "equivariant")
    a, b = out["equivariant"], out["per-particle"]
    np.testing.assert_array_equal(a[4], b[4])  # same resampling decisions
    np.testing.assert_allclose(a[0], b[0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(a[1], b[1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(a[2], b[2], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(a[3], b[3], rtol=0, atol=1e-7)


def test_fallbacks_are_automatic_and_reported(one_loop, monkeypatch) -> None:
    seq = one_loop[1]
    base = FilterConfig.from_sequence(seq, particles=8)
    per = SOFastSLAM(base.with_(options={"time_update": "per-particle"}), np.random.default_rng(2))
    mp_per = _run(per, seq, 400)
    assert per.time_update_info()["fallbacks"] == {}
    # a model not known to be equivariant: every interval per particle, the same run bit for bit
    monkeypatch.setattr(eqv, "EQUIVARIANT_MODELS", frozenset())
    odd = SOFastSLAM(base, np.random.default_rng(2))
    np.testing.assert_array_equal(_run(odd, seq, 400), mp_per)
    info = odd.time_update_info()
    assert info["equivariant_intervals"] == 0 and info["per_particle_intervals"] > 10
    assert list(info["fallbacks"]) == ["motion model 'bicycle' is not known to be SE(2)-equivariant"]
    monkeypatch.undo()
    # a covariance that is not zero at the start of an interval: that interval per particle
    est = SOFastSLAM(base, np.random.default_rng(2))
    est.ps.extra["pose_sqrt"][:] = 0.01 * np.eye(3)
    _run(est, seq, 400)
    info = est.time_update_info()
    assert info["fallbacks"] == {"a particle's pose covariance was not zero at the start of the interval": 1}
    assert info["per_particle_intervals"] == 1 and info["equivariant_intervals"] > 10
    # FastSLAM 2.0 with per-particle control noise
    fs2 = make_estimator("fastslam2", base.with_(options={"predict_noise": True}), np.random.default_rng(2))
    _run(fs2, seq, 200)
    assert "predict_noise" in next(iter(fs2.time_update_info()["fallbacks"]))
    with pytest.raises(ValueError, match="time_update"):
        SOFastSLAM(base.with_(options={"time_update": "fast"}), np.random.default_rng(0))
    with pytest.raises(ValueError, match="time_update"):
        make_estimator("fastslam2", base.with_(options={"time_update": 3}), np.random.default_rng(0))


def test_mean_pose_in_o1_equals_mean_of_mapped_particles(one_loop) -> None:
    """Eq. 39 from the four epoch sums equals the weighted mean of the mapped particles."""
    seq = one_loop[1]
    est = SOFastSLAM(FilterConfig.from_sequence(seq, particles=30), np.random.default_rng(4))
    ctrl_idx = seq.epoch_control_index()
    checked = 0
    i = 0
    from estimators import particles as pc

    for e in range(60):
        while i < int(ctrl_idx[e]):
            est.predict(seq.controls[i], seq.dts()[i])
            fast = est.mean_pose()
            slow = pc.mean_pose(est.ps)
            np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-9)
            checked += 1
            i += 1
        est.update(*seq.epoch(e))
    assert checked > 300


def test_map_kernels_equal_their_numpy_references() -> None:
    """``map_sqrt`` (one Givens rotation, tria when degenerate) and ``map_cov`` against the numpy maps,
    for regular and rank-deficient canonical roots; the mapped root is lower with a non-negative diagonal."""
    rng = np.random.default_rng(0)
    for trial in range(80):
        n = 20
        anchors = rng.normal(size=(n, 3)) * [5.0, 5.0, 3.0]
        mc = rng.normal(size=3)
        sc = np.tril(rng.normal(size=(3, 3)))
        if trial % 4 == 1:
            sc[1, 1] = 0.0
        elif trial % 4 == 2:
            sc[:2, :2] = 0.0
        elif trial % 4 == 3:
            sc[2, :] = 0.0
        sc = dd2.triangularise(sc)
        poses, sx = np.empty((n, 3)), np.empty((n, 3, 3))
        eqv.map_sqrt(anchors, mc, sc, poses, sx)
        ref_p, ref_s = eqv.map_sqrt_numpy(anchors, mc, sc)
        np.testing.assert_allclose(poses, ref_p, rtol=0, atol=1e-12)
        np.testing.assert_allclose(sx @ np.swapaxes(sx, -1, -2), ref_s @ np.swapaxes(ref_s, -1, -2), rtol=0, atol=1e-12)
        assert np.all(np.triu(sx, 1) == 0.0) and np.all(np.diagonal(sx, axis1=1, axis2=2) >= 0.0)
        if trial % 4 == 0:  # regular: the unique lower factor
            np.testing.assert_allclose(sx, ref_s, rtol=0, atol=1e-12)
        pcov = sc @ sc.T
        cov = np.empty((n, 3, 3))
        eqv.map_cov(anchors, mc, pcov, poses, cov)
        np.testing.assert_allclose(cov, eqv.map_cov_numpy(anchors, mc, pcov)[1], rtol=0, atol=1e-12)


def test_epoch_sums_of_mean_pose_are_void_after_an_edit(one_loop) -> None:
    """mean_pose after an epoch keeps its pass as the next interval's sums; reading ``ps`` (to edit it)
    voids them, so an edit between the epoch and the next control is honoured."""
    from estimators import particles as pc

    seq = one_loop[1]
    est = SOFastSLAM(FilterConfig.from_sequence(seq, particles=20), np.random.default_rng(4))
    ctrl_idx = seq.epoch_control_index()
    i = 0
    for e in range(30):
        while i < int(ctrl_idx[e]):
            est.predict(seq.controls[i], seq.dts()[i])
            i += 1
        est.update(*seq.epoch(e))
        before = est.mean_pose()
        np.testing.assert_array_equal(before, pc.mean_pose(est.ps))
        if e % 3 == 0:
            est.ps.poses[:, 0] += 5.0  # an edit between the epoch and the next control
        est.predict(seq.controls[i], seq.dts()[i])
        i += 1
        np.testing.assert_allclose(est.mean_pose(), pc.mean_pose(est.ps), rtol=0, atol=1e-9)
