"""Sparse Gauss-Newton smoothing of one lineage: epoch poses and landmarks given every factor of the run.

The batch problem of ``sofastslam-smooth`` (docs/pareto.md, "Lineage smoothing"; estimators/smoothed.py): poses
``x_0 .. x_E`` (``x_0`` the start, ``x_e`` the pose at the e-th epoch with observations) and landmarks
``l_1 .. l_L``, with

- a prior ``x_0 ~ N(mu_0, P_0)``;
- between-factors ``x_{e-1}^{-1} (+) x_e ~ N(m_e, P_e)``: the relative motion over the interval, the canonical
  particle's mean ``m_c`` and ``S_c S_c^T`` of the equivariant DD2 time update (docs/equivariant.md, the paper's
  eqs. 9, 10, 13, 14, 17-19), ``x^{-1} (+) y = (R(theta_x)^T (p_y - p_x), wrap(theta_y - theta_x))``;
- range-bearing factors ``z = h(x_e, l_j) + v``, ``v ~ N(0, diag(sigma_r^2, sigma_b^2))`` (the paper's
  observation model, ``estimators.models.observe``).

:func:`solve` minimises the sum of squared whitened residuals by Gauss-Newton with a Levenberg-Marquardt
fallback (a step that does not lower the cost is retried with damping ``lambda I`` added to ``J^T J``), each
step a sparse LU solve of the normal equations (``scipy.sparse.linalg.splu``, COLAMD ordering; a Schur
complement on the landmarks with a banded Cholesky of the poses' chain was no faster, measured, and its dense
products ran on every BLAS thread). The covariances come from the factorisation of the last undamped step, at
the point the step started from (within ``tol`` of the solution when converged; one step from it when
``max_iterations`` stopped the solve). At the
solution it returns the factorisation's answers a FastSLAM re-seed needs: each landmark's 2x2 *conditional*
covariance given the path (the inverse of its 2x2 block of ``J^T J``, what a particle's landmark EKF holds)
and the last pose's 3x3 *marginal* (three columns of ``(J^T J)^{-1}``, one sparse solve).

Written by hand (about 200 lines): the residuals and Jacobians are a few vectorised numpy lines per factor
kind, and the one library in reach that solves such problems (GTSAM, reference/) must not be imported by
estimators/ (the layering rule, docs/design.md); scipy.sparse does the linear algebra.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from .angles import wrap

__all__ = ["LineageProblem", "Solution", "solve", "residuals", "relative_pose", "whitening"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class LineageProblem:
    """The factors of one lineage (module docstring). ``E`` epochs, ``K`` observations, ``L`` landmarks.

    ``prior_mean`` (3,), ``prior_cov`` (3, 3); ``between_mean`` (E, 3), ``between_cov`` (E, 3, 3): factor e links
    pose e and e + 1; ``obs_pose`` (K,) in [0, E], ``obs_landmark`` (K,) in [0, L), ``z`` (K, 2) range, bearing;
    ``n_landmarks`` L; the measurement sigmas."""

    prior_mean: Array
    prior_cov: Array
    between_mean: Array
    between_cov: Array
    obs_pose: IntArray
    obs_landmark: IntArray
    z: Array
    n_landmarks: int
    sigma_range_m: float
    sigma_bearing_rad: float

    @property
    def n_poses(self) -> int:
        return int(self.between_mean.shape[0]) + 1


@dataclass(frozen=True)
class Solution:
    """The minimiser: ``poses`` (E + 1, 3), ``landmarks`` (L, 2), each landmark's covariance given the path
    (L, 2, 2), the last pose's marginal covariance (3, 3) and each landmark's marginal cross-covariance with it
    (L, 2, 3), the final cost (half the squared whitened residuals' sum), the iterations taken and whether the
    step criterion was met."""

    poses: Array
    landmarks: Array
    landmark_covs: Array
    last_pose_cov: Array
    landmark_pose_cov: Array
    cost: float
    iterations: int
    converged: bool


def whitening(cov: Array, floor: float = 1e-12) -> Array:
    """``W`` with ``W^T W = (cov + floor I)^-1`` for a batch of covariances (..., n, n): the inverse Cholesky factor."""
    c = np.asarray(cov, dtype=np.float64)
    n = c.shape[-1]
    c = 0.5 * (c + np.swapaxes(c, -1, -2)) + floor * np.eye(n)
    chol = np.linalg.cholesky(c)
    return np.linalg.inv(chol)


def relative_pose(a: Array, b: Array) -> Array:
    """``a^{-1} (+) b`` for pose arrays (..., 3): ``(R(theta_a)^T (p_b - p_a), wrap(theta_b - theta_a))``."""
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap(b[..., 2] - a[..., 2])], axis=-1)


@dataclass(frozen=True)
class _Whitened:
    prior: Array  # (3, 3)
    between: Array  # (E, 3, 3)
    obs: Array  # (2,) 1 / sigma


#: Variance added to every between-factor covariance (1 mm, 1 mrad): the interval covariance of a few bicycle
#: steps has an eigenvalue near 1.6e-8 (the causal iSAM2 reference floors it the same way, reference/causal.py).
BETWEEN_FLOOR = 1e-6


def _whitened(p: LineageProblem) -> _Whitened:
    return _Whitened(whitening(p.prior_cov, 1e-10), whitening(p.between_cov, BETWEEN_FLOOR),
                     np.array([1.0 / p.sigma_range_m, 1.0 / p.sigma_bearing_rad]))  # fmt: skip


def _linearise(p: LineageProblem, w: _Whitened, x: Array, lm: Array, jac: bool = True) -> tuple[Array, sp.csr_matrix | None]:
    """The whitened residual vector and (``jac``) its sparse Jacobian in the ordering [poses (3 each); landmarks (2 each)]."""
    e = p.between_mean.shape[0]
    n_p = 3 * (e + 1)
    # prior
    r0 = x[0] - p.prior_mean
    r0[2] = wrap(r0[2])
    res = [w.prior @ r0]
    # between: e factors
    xa, xb = x[:-1], x[1:]
    rb = relative_pose(xa, xb) - p.between_mean
    rb[:, 2] = wrap(rb[:, 2])
    res.append(np.einsum("eij,ej->ei", w.between, rb).reshape(-1))
    # range-bearing
    xp = x[p.obs_pose]
    lj = lm[p.obs_landmark]
    dx, dy = lj[:, 0] - xp[:, 0], lj[:, 1] - xp[:, 1]
    q = dx * dx + dy * dy
    rng = np.sqrt(q)
    rz = np.stack([rng - p.z[:, 0], wrap(np.arctan2(dy, dx) - xp[:, 2] - p.z[:, 1])], axis=1)
    res.append((rz * w.obs).reshape(-1))
    r = np.concatenate(res)
    if not jac:
        return r, None
    rows, cols, vals = [], [], []
    # prior block: W0 on pose 0
    ri, ci = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
    rows.append(ri.ravel()), cols.append(ci.ravel()), vals.append(w.prior.ravel())
    # between blocks: W (dh/dxa), W (dh/dxb)
    c, s = np.cos(xa[:, 2]), np.sin(xa[:, 2])
    ddx, ddy = xb[:, 0] - xa[:, 0], xb[:, 1] - xa[:, 1]
    ja = np.zeros((e, 3, 3))
    ja[:, 0, 0], ja[:, 0, 1], ja[:, 0, 2] = -c, -s, -s * ddx + c * ddy
    ja[:, 1, 0], ja[:, 1, 1], ja[:, 1, 2] = s, -c, -c * ddx - s * ddy
    ja[:, 2, 2] = -1.0
    jb = np.zeros((e, 3, 3))
    jb[:, 0, 0], jb[:, 0, 1] = c, s
    jb[:, 1, 0], jb[:, 1, 1] = -s, c
    jb[:, 2, 2] = 1.0
    r_base = 3 + 3 * np.arange(e)
    for blk, first in ((w.between @ ja, 0), (w.between @ jb, 1)):
        rr = r_base[:, None, None] + np.arange(3)[None, :, None] + np.zeros((1, 1, 3), dtype=np.int64)
        cc = 3 * (np.arange(e) + first)[:, None, None] + np.arange(3)[None, None, :] + np.zeros((1, 3, 1), dtype=np.int64)
        rows.append(rr.ravel()), cols.append(cc.ravel()), vals.append(blk.ravel())
    # observation blocks: range row, bearing row; pose (3) and landmark (2) columns
    k = p.z.shape[0]
    z_row = 3 + 3 * e + 2 * np.arange(k)
    pc0 = 3 * p.obs_pose
    lc0 = n_p + 2 * p.obs_landmark
    sr, sb = w.obs
    jr_p = np.stack([-dx / rng, -dy / rng, np.zeros(k)], axis=1) * sr
    jr_l = np.stack([dx / rng, dy / rng], axis=1) * sr
    jb_p = np.stack([dy / q, -dx / q, -np.ones(k)], axis=1) * sb
    jb_l = np.stack([-dy / q, dx / q], axis=1) * sb
    for row, jp, jl in ((z_row, jr_p, jr_l), (z_row + 1, jb_p, jb_l)):
        rows.append(np.repeat(row, 3)), cols.append((pc0[:, None] + np.arange(3)).ravel()), vals.append(jp.ravel())
        rows.append(np.repeat(row, 2)), cols.append((lc0[:, None] + np.arange(2)).ravel()), vals.append(jl.ravel())
    n = n_p + 2 * p.n_landmarks
    jm = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(r.size, n))
    return r, jm


def residuals(p: LineageProblem, poses: Array, landmarks: Array) -> Array:
    """The whitened residuals at ``poses``, ``landmarks`` (prior, between-factors, observations; for tests)."""
    return _linearise(p, _whitened(p), np.asarray(poses, float), np.asarray(landmarks, float), jac=False)[0]


def _retract(x: Array, lm: Array, dx: Array) -> tuple[Array, Array]:
    n_p = x.size
    xn = x + dx[:n_p].reshape(x.shape)
    xn[:, 2] = wrap(xn[:, 2])
    return xn, lm + dx[n_p:].reshape(lm.shape)


def solve(p: LineageProblem, poses0: Array, landmarks0: Array, max_iterations: int = 10, tol: float = 1e-3) -> Solution:
    """Gauss-Newton (LM fallback) from ``poses0`` (E + 1, 3), ``landmarks0`` (L, 2); module docstring.

    Stops when the step's largest component is below ``tol`` (m, rad) or after ``max_iterations`` steps.
    Raises ``ValueError`` on shapes that do not match the problem."""
    x = np.array(poses0, dtype=np.float64, copy=True)
    lm = np.array(landmarks0, dtype=np.float64, copy=True).reshape(-1, 2)
    if x.shape != (p.n_poses, 3) or lm.shape[0] != p.n_landmarks:
        raise ValueError(f"expected poses ({p.n_poses}, 3) and landmarks ({p.n_landmarks}, 2), "
                         f"got {x.shape} and {lm.shape}")  # fmt: skip
    w = _whitened(p)
    n_p = 3 * p.n_poses
    r, jm = _linearise(p, w, x, lm)
    cost = 0.5 * float(r @ r)
    lam = 0.0
    converged = False
    it = 0
    lu = None
    for it in range(1, max_iterations + 1):
        assert jm is not None
        h = (jm.T @ jm).tocsc()
        g = jm.T @ r
        while True:
            ha = h + sp.identity(h.shape[0], format="csc") * lam if lam > 0 else h
            lu = spla.splu(ha, permc_spec="COLAMD")
            dx = -lu.solve(g)
            xn, lmn = _retract(x, lm, dx)
            cn = 0.5 * float(np.sum(_linearise(p, w, xn, lmn, jac=False)[0] ** 2))
            if cn <= cost or np.max(np.abs(dx)) < tol:
                break
            lam = max(10.0 * lam, 1e-4 * float(h.diagonal().mean()))  # Levenberg-Marquardt fallback
            if lam > 1e12:
                break
        step = float(np.max(np.abs(dx)))
        if cn <= cost:
            x, lm, cost = xn, lmn, cn
        if step < tol:
            converged = True
            break
        lam = lam / 10.0 if lam > 1e-9 else 0.0
        r, jm = _linearise(p, w, x, lm)
    if lu is None or lam > 0.0:  # the covariances from an undamped factorisation (the last step's is, within a step)
        r, jm = _linearise(p, w, x, lm)
        assert jm is not None
        h = (jm.T @ jm).tocsc()
        lu = spla.splu(h, permc_spec="COLAMD")
    else:
        h = ha
    # each landmark's 2x2 information block, inverted (the landmark given the path)
    d = h.diagonal()
    li = n_p + 2 * np.arange(p.n_landmarks)
    info = np.zeros((p.n_landmarks, 2, 2))
    info[:, 0, 0], info[:, 1, 1] = d[li], d[li + 1]
    off = np.asarray(h.tocsr()[li, li + 1]).reshape(-1)
    info[:, 0, 1] = info[:, 1, 0] = off
    lcov = np.linalg.inv(info) if p.n_landmarks else np.zeros((0, 2, 2))
    # the last pose's marginal: three columns of H^-1
    e3 = np.zeros((h.shape[0], 3))
    e3[n_p - 3 : n_p] = np.eye(3)
    cols = lu.solve(e3)
    pcov = cols[n_p - 3 : n_p]
    pcov = 0.5 * (pcov + pcov.T)
    cross = cols[n_p:].reshape(p.n_landmarks, 2, 3)
    log.debug("lineage smoothing: %d poses, %d landmarks, %d observations, %d iterations, cost %.3f",
              p.n_poses, p.n_landmarks, p.z.shape[0], it, cost)  # fmt: skip
    return Solution(x, lm, lcov, pcov, cross, cost, it, converged)
