"""Helpers of ``tests/test_estimator_crosscheck.py``: one particle state pushed through each estimator,
and brute-force (Monte Carlo) references of the same step.

Black-box extraction: every estimator is built with ``resample_threshold = 0`` (no resampling) and a
random generator whose ``standard_normal((M, 3))`` (the pose-sampling normals) returns the design rows
``[0, e1, e2, e3, 0, ...]``. All particles start identical, so after ``update`` particle 0 sits at the
proposal mean and particle ``c + 1`` at the mean plus column ``c`` of the lower-triangular proposal
factor: the proposal mean and covariance are read off the sampled poses. The last particle has an
empty map, so every observation is new to it and its log-weight increment is 0: the other particles'
log weights minus its log weight are their raw log-weight increments (whatever the normalisation).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from estimators import particles as pc
from estimators.angles import wrap
from estimators.base import FilterConfig, make_estimator
from estimators.models import bicycle, observe, observe_inverse
from estimators.unscented import psd_cholesky

WB = 4.0
DT = 0.025
M = 5  # 0: mean, 1-3: mean + columns of the factor, 4: empty map (weight reference)


class DesignRng:
    """A ``numpy.random.Generator`` stand-in: pose-sampling normals are the design rows, the rest real."""

    def __init__(self, seed: int = 0) -> None:
        self._g = np.random.default_rng(seed)

    def standard_normal(self, size=None):  # noqa: ANN001
        if isinstance(size, tuple) and len(size) == 2 and size[1] == 3:
            out = np.zeros(size)
            for r in range(1, min(4, size[0])):
                out[r, r - 1] = 1.0
            return out
        return self._g.standard_normal(size)

    def __getattr__(self, name: str):  # noqa: ANN204
        return getattr(self._g, name)


@dataclass
class Case:
    """One particle state, a control held for ``steps`` steps, one epoch of observations of known landmarks."""

    pose: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.3]))
    pose_cov: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))  # before the controls
    control: np.ndarray = field(default_factory=lambda: np.array([3.0, np.deg2rad(10.0)]))
    steps: int = 9
    sigma_v: float = 0.3
    sigma_g: float = np.deg2rad(3.0)
    sigma_r: float = 0.1
    sigma_b: float = np.deg2rad(1.0)
    landmarks: np.ndarray = field(default_factory=lambda: np.array([[20.0, 8.0]]))  # means (L, 2)
    lm_cov: np.ndarray = field(default_factory=lambda: np.array([np.diag([0.05**2, 0.08**2])]))  # (L, 2, 2)
    z: np.ndarray | None = None  # (L, 2); default: from the predicted mean pose and true-ish landmarks

    def q(self) -> np.ndarray:
        return np.diag([self.sigma_v**2, self.sigma_g**2])

    def r(self) -> np.ndarray:
        return np.diag([self.sigma_r**2, self.sigma_b**2])

    def mean_path_end(self) -> np.ndarray:
        x = self.pose.copy()
        for _ in range(self.steps):
            x = bicycle(x, self.control, DT, {"wheelbase_m": WB})
        return x

    def measurements(self) -> np.ndarray:
        if self.z is not None:
            return np.asarray(self.z, dtype=float)
        return observe(self.mean_path_end(), self.landmarks)


def config(case: Case, backend: str = "numba", particles: int = M, **kw) -> FilterConfig:
    return FilterConfig(
        motion_model="bicycle",
        motion_params={"wheelbase_m": WB},
        control_noise=np.array([case.sigma_v, case.sigma_g]),
        sigma_range_m=case.sigma_r,
        sigma_bearing_rad=case.sigma_b,
        particles=particles,
        resample_threshold=0.0,
        initial_pose=case.pose,
        options={"backend": backend},
        **kw,
    )


_COV_KEY = {"sofastslam": "pose_sqrt", "fastslam2": "cov", "ufastslam": "pose_cov"}


def build(name: str, case: Case, backend: str = "numba", particles: int = M, seed: int = 0, with_map: bool = True):
    """Estimator with ``particles`` identical particles at ``case.pose`` (covariance ``case.pose_cov``),
    all but the last holding ``case.landmarks`` (ids 0..L-1)."""
    rng = DesignRng(seed) if particles == M else np.random.default_rng(seed)
    est = make_estimator(name, config(case, backend, particles), rng)
    ps = est.ps
    key = _COV_KEY.get(name)
    if key is not None:
        p0 = np.asarray(case.pose_cov, dtype=float)
        val = psd_cholesky(p0) if key == "pose_sqrt" else p0
        ps.extra[key][:] = val
    if with_map:
        holders = np.arange(particles - 1) if particles == M else np.arange(particles)
        sq = np.linalg.cholesky(case.lm_cov)
        for j in range(case.landmarks.shape[0]):
            pc.add_landmarks(
                ps, holders, np.tile(case.landmarks[j], (holders.size, 1)), np.tile(sq[j], (holders.size, 1, 1)),
                np.full(holders.size, j, dtype=np.int64),
            )  # fmt: skip
    return est


@dataclass
class StepResult:
    predicted_mean: np.ndarray  # before the update (particle 0)
    proposal_mean: np.ndarray
    proposal_cov: np.ndarray
    log_weight: float  # raw log-weight increment of particle 0 (sampled at the proposal mean)
    lm_mean: np.ndarray  # (L, 2) of particle 0 after the update (at the proposal-mean sample)
    lm_cov: np.ndarray  # (L, 2, 2)
    new_mean: np.ndarray  # (L, 2) landmarks initialised by the empty-map particle
    new_cov: np.ndarray
    nis: np.ndarray  # the estimator's reported NIS (highest-weight particle, one of 0-3)
    new_pose: np.ndarray  # pose of the empty-map particle (its new landmarks hang off it)


def run_step(name: str, case: Case, backend: str = "numba") -> StepResult:
    est = build(name, case, backend)
    for _ in range(case.steps):
        est.predict(case.control, DT)
    pred = est.ps.poses[0].copy()
    z = case.measurements()
    ids = np.arange(z.shape[0], dtype=np.int64)
    est.ps.log_weights[M - 1] -= 50.0  # the reference particle is never the highest-weight one
    before = est.ps.log_weights.copy()
    est.update(z, ids)
    ps = est.ps
    p = ps.poses
    mean = p[0].copy()
    cols = p[1:4] - mean
    cols[:, 2] = wrap(cols[:, 2])
    cov = cols.T @ cols
    lw = float((ps.log_weights[0] - ps.log_weights[M - 1]) - (before[0] - before[M - 1]))
    l = z.shape[0]
    lm = ps.lm_mean[0, :l].copy()
    lms = ps.lm_sqrt[0, :l]
    nm = ps.lm_mean[M - 1, :l].copy()
    ns = ps.lm_sqrt[M - 1, :l]
    return StepResult(
        pred, mean, cov, lw, lm, lms @ np.swapaxes(lms, -1, -2), nm, ns @ np.swapaxes(ns, -1, -2), est.estimate().nis.copy(),
        ps.poses[M - 1].copy(),
    )


# ------------------------------------------------------------------------------------------------
# brute force
# ------------------------------------------------------------------------------------------------


def mc_prior(case: Case, n: int, rng: np.random.Generator) -> np.ndarray:
    """Samples of the pose after the controls: ``x0 ~ N(pose, pose_cov)``, each step ``u + w``, ``w ~ N(0, Q)``."""
    x = np.tile(case.pose, (n, 1))
    if np.any(case.pose_cov):
        x = x + rng.standard_normal((n, 3)) @ psd_cholesky(case.pose_cov).T
    sq = np.sqrt(np.diag(case.q()))
    for _ in range(case.steps):
        u = case.control + rng.standard_normal((n, 2)) * sq
        x = bicycle(x, u, DT, {"wheelbase_m": WB})
    return x


def log_lik_z(x: np.ndarray, m: np.ndarray, z: np.ndarray, case: Case) -> np.ndarray:
    """``log N(z; h(x, m), R)`` per sample (x (n, 3), m (n, 2))."""
    e = z - observe(x, m)
    e[:, 1] = wrap(e[:, 1])
    return -0.5 * ((e[:, 0] / case.sigma_r) ** 2 + (e[:, 1] / case.sigma_b) ** 2) - np.log(
        2 * np.pi * case.sigma_r * case.sigma_b
    )


@dataclass
class MCPosterior:
    mean: np.ndarray
    cov: np.ndarray
    log_marginal: float
    log_marginal_se: float  # standard error of log p(z) (delta method)
    ess: float


def _weighted(x: np.ndarray, logw: np.ndarray, ref: np.ndarray, angle: int | None) -> tuple[np.ndarray, np.ndarray, float]:
    w = np.exp(logw - logw.max())
    w /= w.sum()
    d = x - ref
    if angle is not None:
        d[:, angle] = wrap(d[:, angle])
    mu = w @ d
    dc = d - mu
    cov = (dc * w[:, None]).T @ dc
    mean = ref + mu
    if angle is not None:
        mean[angle] = wrap(mean[angle])
    return mean, cov, float(1.0 / np.sum(w * w))


def mc_pose_posterior(case: Case, n: int = 400_000, seed: int = 1) -> MCPosterior:
    """Importance-sampled posterior of the pose given the prior (``mc_prior``) and the observations,
    each landmark drawn from its Gaussian (one draw per sample: unbiased for the marginal likelihood)."""
    rng = np.random.default_rng(seed)
    x = mc_prior(case, n, rng)
    z = case.measurements()
    logw = np.zeros(n)
    for j in range(case.landmarks.shape[0]):
        m = case.landmarks[j] + rng.standard_normal((n, 2)) @ np.linalg.cholesky(case.lm_cov[j]).T
        logw += log_lik_z(x, m, z[j], case)
    mean, cov, ess = _weighted(x, logw, case.mean_path_end(), 2)
    c = logw.max()
    w = np.exp(logw - c)
    lm = float(np.log(w.mean()) + c)
    se = float(w.std() / np.sqrt(n) / w.mean())
    return MCPosterior(mean, cov, lm, se, ess)


def mc_landmark_posterior(case: Case, pose: np.ndarray, j: int, n: int = 400_000, seed: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Posterior of landmark ``j`` given an exact pose and its observation (importance-sampled prior)."""
    rng = np.random.default_rng(seed)
    m = case.landmarks[j] + rng.standard_normal((n, 2)) @ np.linalg.cholesky(case.lm_cov[j]).T
    x = np.tile(pose, (n, 1))
    logw = log_lik_z(x, m, case.measurements()[j], case)
    mean, cov, _ = _weighted(m, logw, case.landmarks[j], None)
    return mean, cov


def mc_new_landmark(case: Case, pose: np.ndarray, z: np.ndarray, n: int = 400_000, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Distribution of ``g^-1(pose, z + v)``, ``v ~ N(0, R)`` (what eqs. 35-37 approximate)."""
    rng = np.random.default_rng(seed)
    zz = z + rng.standard_normal((n, 2)) * np.array([case.sigma_r, case.sigma_b])
    m = observe_inverse(np.tile(pose, (n, 1)), zz)
    return m.mean(axis=0), np.cov(m.T)


def mahalanobis(d: np.ndarray, cov: np.ndarray) -> float:
    d = np.asarray(d, dtype=float).copy()
    if d.shape[0] == 3:
        d[2] = wrap(d[2])
    return float(np.sqrt(d @ np.linalg.solve(cov, d)))


def new_landmark_exact(pose: np.ndarray, z: np.ndarray, sigma_r: float, sigma_b: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form mean and covariance of ``g^-1(pose, z + v)``, ``v ~ N(0, diag(sigma_r^2, sigma_b^2))``.

    With ``phi = th + b ~ N(mu, sigma_b^2)`` independent of ``r ~ N(z_r, sigma_r^2)``:
    ``E[cos phi] = e^{-s^2/2} cos mu``, ``E[cos^2 phi] = (1 + e^{-2 s^2} cos 2mu) / 2``,
    ``E[sin phi cos phi] = e^{-2 s^2} sin 2mu / 2``, ``E[r^2] = z_r^2 + sigma_r^2``.
    """
    mu = pose[2] + z[1]
    e1 = np.exp(-0.5 * sigma_b**2)
    e2 = np.exp(-2.0 * sigma_b**2)
    eu = e1 * np.array([np.cos(mu), np.sin(mu)])
    euu = 0.5 * np.array([[1 + e2 * np.cos(2 * mu), e2 * np.sin(2 * mu)], [e2 * np.sin(2 * mu), 1 - e2 * np.cos(2 * mu)]])
    mean = pose[:2] + z[0] * eu
    cov = (z[0] ** 2 + sigma_r**2) * euu - z[0] ** 2 * np.outer(eu, eu)
    return mean, cov


def draw_truth(case: Case, rng: np.random.Generator) -> np.ndarray:
    """Observations drawn from the model itself: pose from the prior, landmarks from their Gaussians, noise from R."""
    x = mc_prior(case, 1, rng)[0]
    m = case.landmarks + np.einsum("lij,lj->li", np.linalg.cholesky(case.lm_cov), rng.standard_normal(case.landmarks.shape))
    z = observe(x, m) + rng.standard_normal(m.shape) * np.array([case.sigma_r, case.sigma_b])
    z[:, 1] = wrap(z[:, 1])
    return z


def eig_ratio(ref: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Sorted eigenvalues of ``ref^-1 cov`` (all 1 when the covariances agree)."""
    return np.sort(np.linalg.eigvals(np.linalg.solve(ref, cov)).real)
