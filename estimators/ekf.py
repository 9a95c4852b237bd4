"""EKF linearisations used by FastSLAM 1.0 and 2.0, vectorised over particles.

Every function is pure and broadcasts over leading axes (typically the particle axis ``M``).
The Jacobians are those of Tim Bailey's FastSLAM simulator (``predict.m`` of
``fastslam2``: ``Gv``, ``Gu``; ``compute_jacobians.m``: ``Hv``, ``Hf``; ``add_feature.m``: ``Gz``),
extended to the project's ``unicycle`` and ``odometry`` models (``docs/design.md``).

Shapes: poses ``(..., 3)``, controls ``(..., k)``, landmarks ``(..., 2)``, z ``(..., 2)``.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solve_triangular

from .angles import wrap

__all__ = [
    "motion_jacobians",
    "observation_jacobians",
    "inverse_jacobians",
    "predict_pose_covariance",
    "innovation_covariance",
    "cholesky2",
    "landmark_update_sqrt",
    "new_landmark_sqrt",
    "log_gauss",
    "solve_lower2",
]

Array = NDArray[np.float64]


def motion_jacobians(
    model: str, poses: ArrayLike, u: ArrayLike, dt: float, params: Mapping[str, float] | None = None
) -> tuple[Array, Array]:
    """Jacobians ``(F_x (...,3,3), F_u (...,3,k))`` of the motion model w.r.t. pose and control.

    ``bicycle`` (Bailey ``predict.m``)::

        F_x = [[1, 0, -V dt sin(G+th)], [0, 1, V dt cos(G+th)], [0, 0, 1]]
        F_u = [[dt cos(G+th), -V dt sin(G+th)], [dt sin(G+th), V dt cos(G+th)], [dt sin G / WB, V dt cos G / WB]]

    ``unicycle`` (midpoint rule, ``mid = th + w dt / 2``), ``odometry`` (body-frame increments) and
    ``acfr`` (ACFR vehicle, laser pose) follow from the formulas in ``estimators.models``.
    """
    p = np.asarray(poses, dtype=np.float64)
    c = np.asarray(u, dtype=np.float64)
    shape = np.broadcast_shapes(p.shape[:-1], c.shape[:-1])
    th = np.broadcast_to(p[..., 2], shape)
    k = c.shape[-1]
    fx = np.zeros(shape + (3, 3))
    fx[..., 0, 0] = 1.0
    fx[..., 1, 1] = 1.0
    fx[..., 2, 2] = 1.0
    fu = np.zeros(shape + (3, k))
    if model == "bicycle":
        wb = float((params or {})["wheelbase_m"])
        v, g = c[..., 0], c[..., 1]
        a = g + th
        ca, sa = np.cos(a), np.sin(a)
        fx[..., 0, 2] = -v * dt * sa
        fx[..., 1, 2] = v * dt * ca
        fu[..., 0, 0] = dt * ca
        fu[..., 0, 1] = -v * dt * sa
        fu[..., 1, 0] = dt * sa
        fu[..., 1, 1] = v * dt * ca
        fu[..., 2, 0] = dt * np.sin(g) / wb
        fu[..., 2, 1] = v * dt * np.cos(g) / wb
    elif model == "unicycle":
        v, w = c[..., 0], c[..., 1]
        mid = th + 0.5 * w * dt
        cm, sm = np.cos(mid), np.sin(mid)
        fx[..., 0, 2] = -v * dt * sm
        fx[..., 1, 2] = v * dt * cm
        fu[..., 0, 0] = dt * cm
        fu[..., 0, 1] = -0.5 * v * dt * dt * sm
        fu[..., 1, 0] = dt * sm
        fu[..., 1, 1] = 0.5 * v * dt * dt * cm
        fu[..., 2, 1] = dt
    elif model == "odometry":
        dx, dy = c[..., 0], c[..., 1]
        ct, st = np.cos(th), np.sin(th)
        fx[..., 0, 2] = -dx * st - dy * ct
        fx[..., 1, 2] = dx * ct - dy * st
        fu[..., 0, 0] = ct
        fu[..., 0, 1] = -st
        fu[..., 1, 0] = st
        fu[..., 1, 1] = ct
        fu[..., 2, 2] = 1.0
    elif model == "acfr":
        # estimators.models.acfr: x += bx cos th - by sin th, y += bx sin th + by cos th, th += w dt with
        # bx = (v_c - w b) dt, by = w a' dt, v_c = v / D, D = 1 - tan(alpha) H / L, w = v_c tan(alpha) / L.
        prm = params or {}
        big_l = float(prm["wheelbase_m"])
        big_h = float(prm["encoder_offset_m"])
        a1 = float(prm["laser_forward_m"]) + big_l
        b = float(prm["laser_lateral_m"])
        v, al = c[..., 0], c[..., 1]
        t = np.tan(al)
        sec2 = 1.0 + t * t
        den = 1.0 - t * big_h / big_l
        vc = v / den
        w = vc * t / big_l
        dvc = (1.0 / den, v * sec2 * big_h / (big_l * den * den))  # d v_c / d(v, alpha)
        dw = (dvc[0] * t / big_l, (dvc[1] * t + vc * sec2) / big_l)
        bx = (vc - w * b) * dt
        by = w * a1 * dt
        ct, st = np.cos(th), np.sin(th)
        fx[..., 0, 2] = -bx * st - by * ct
        fx[..., 1, 2] = bx * ct - by * st
        for j in range(2):
            dbx = (dvc[j] - b * dw[j]) * dt
            dby = a1 * dw[j] * dt
            fu[..., 0, j] = dbx * ct - dby * st
            fu[..., 1, j] = dbx * st + dby * ct
            fu[..., 2, j] = dw[j] * dt
    else:
        raise ValueError(f"unknown motion model {model!r}")
    return fx, fu


def observation_jacobians(poses: ArrayLike, landmarks: ArrayLike) -> tuple[Array, Array, Array]:
    """Predicted range-bearing ``zhat (...,2)`` and Jacobians ``H_v (...,2,3)``, ``H_m (...,2,2)``.

    Bailey ``compute_jacobians.m``: with ``d = |m - p|``,
    ``H_v = [[-dx/d, -dy/d, 0], [dy/d^2, -dx/d^2, -1]]``, ``H_m = [[dx/d, dy/d], [-dy/d^2, dx/d^2]]``.
    """
    p = np.asarray(poses, dtype=np.float64)
    m = np.asarray(landmarks, dtype=np.float64)
    dx = m[..., 0] - p[..., 0]
    dy = m[..., 1] - p[..., 1]
    d2 = dx * dx + dy * dy
    d = np.sqrt(d2)
    shape = dx.shape
    zhat = np.empty(shape + (2,))
    zhat[..., 0] = d
    zhat[..., 1] = wrap(np.arctan2(dy, dx) - p[..., 2])
    hm = np.empty(shape + (2, 2))
    hm[..., 0, 0] = dx / d
    hm[..., 0, 1] = dy / d
    hm[..., 1, 0] = -dy / d2
    hm[..., 1, 1] = dx / d2
    hv = np.zeros(shape + (2, 3))
    hv[..., :, :2] = -hm
    hv[..., 1, 2] = -1.0
    return zhat, hv, hm


def inverse_jacobians(poses: ArrayLike, z: ArrayLike) -> tuple[Array, Array, Array]:
    """Landmark ``m (...,2)`` from pose and z, with Jacobians ``G_v (...,2,3)`` and ``G_z (...,2,2)``.

    Bailey ``add_feature.m``: ``m = (x + r cos(th+b), y + r sin(th+b))``,
    ``G_z = [[cos(th+b), -r sin(th+b)], [sin(th+b), r cos(th+b)]]``;
    ``G_v = [[1, 0, -r sin(th+b)], [0, 1, r cos(th+b)]]``.
    """
    p = np.asarray(poses, dtype=np.float64)
    zz = np.asarray(z, dtype=np.float64)
    a = p[..., 2] + zz[..., 1]
    r = zz[..., 0]
    shape = a.shape
    ca, sa = np.cos(a), np.sin(a)
    m = np.empty(shape + (2,))
    m[..., 0] = p[..., 0] + r * ca
    m[..., 1] = p[..., 1] + r * sa
    gz = np.empty(shape + (2, 2))
    gz[..., 0, 0] = ca
    gz[..., 0, 1] = -r * sa
    gz[..., 1, 0] = sa
    gz[..., 1, 1] = r * ca
    gv = np.zeros(shape + (2, 3))
    gv[..., 0, 0] = 1.0
    gv[..., 1, 1] = 1.0
    gv[..., 0, 2] = -r * sa
    gv[..., 1, 2] = r * ca
    return m, gv, gz


def predict_pose_covariance(cov: ArrayLike, fx: ArrayLike, fu: ArrayLike, q: ArrayLike) -> Array:
    """EKF pose-covariance prediction ``F_x P F_x^T + F_u Q F_u^T`` (Bailey fastslam2 ``predict.m``).

    ``q`` is the control covariance ``(k, k)``.
    """
    p = np.asarray(cov, dtype=np.float64)
    a = np.asarray(fx, dtype=np.float64)
    b = np.asarray(fu, dtype=np.float64)
    out = a @ p @ np.swapaxes(a, -1, -2) + b @ np.asarray(q, dtype=np.float64) @ np.swapaxes(b, -1, -2)
    return 0.5 * (out + np.swapaxes(out, -1, -2))


def innovation_covariance(hm: ArrayLike, sqrt_cov: ArrayLike, r: ArrayLike) -> Array:
    """``S = H_m P_m H_m^T + R`` with ``P_m = L L^T`` given as its square root ``L (...,2,2)``."""
    hl = np.asarray(hm, dtype=np.float64) @ np.asarray(sqrt_cov, dtype=np.float64)
    return hl @ np.swapaxes(hl, -1, -2) + np.asarray(r, dtype=np.float64)


def cholesky2(a: ArrayLike) -> Array:
    """Lower Cholesky factor of symmetric positive semi-definite 2x2 matrices (closed form, batched).

    A non-positive pivot gives a zero column (semi-definite input stays finite).
    """
    s = np.asarray(a, dtype=np.float64)
    l11 = np.sqrt(np.maximum(s[..., 0, 0], 0.0))
    safe = np.where(l11 > 0.0, l11, 1.0)
    l21 = np.where(l11 > 0.0, 0.5 * (s[..., 1, 0] + s[..., 0, 1]) / safe, 0.0)
    l22 = np.sqrt(np.maximum(s[..., 1, 1] - l21 * l21, 0.0))
    out = np.zeros(s.shape)
    out[..., 0, 0] = l11
    out[..., 1, 0] = l21
    out[..., 1, 1] = l22
    return out


def solve_lower2(l: ArrayLike, b: ArrayLike) -> Array:
    """Solve ``L y = b`` for batched lower-triangular 2x2 ``L (..., 2, 2)`` and ``b (..., 2)`` (closed form)."""
    lc = np.asarray(l, dtype=np.float64)
    bb = np.asarray(b, dtype=np.float64)
    y0 = bb[..., 0] / lc[..., 0, 0]
    y1 = (bb[..., 1] - lc[..., 1, 0] * y0) / lc[..., 1, 1]
    return np.stack([y0, y1], axis=-1)


def log_gauss(v: ArrayLike, cov: ArrayLike) -> Array:
    """``log N(v; 0, cov)`` over leading axes via the Cholesky factor (Bailey ``gauss_evaluate.m``).

    Batched forward substitution with ``scipy.linalg.solve_triangular`` per item for d > 2 and a
    closed form for d = 2; nothing is inverted.
    """
    vv = np.asarray(v, dtype=np.float64)
    c = np.asarray(cov, dtype=np.float64)
    d = c.shape[-1]
    vv = np.broadcast_to(vv, c.shape[:-1])
    if d == 2:
        lc = cholesky2(c)
        y = solve_lower2(lc, vv)
        logdet = np.log(lc[..., 0, 0]) + np.log(lc[..., 1, 1])
    else:
        lc = np.linalg.cholesky(c)
        flat_l = lc.reshape((-1, d, d))
        flat_v = vv.reshape((-1, d))
        y = np.empty_like(flat_v)
        for i in range(flat_v.shape[0]):
            y[i] = solve_triangular(flat_l[i], flat_v[i], lower=True)
        y = y.reshape(vv.shape)
        logdet = np.log(np.diagonal(lc, axis1=-2, axis2=-1)).sum(axis=-1)
    return -0.5 * np.sum(y * y, axis=-1) - logdet - 0.5 * d * np.log(2.0 * np.pi)


def landmark_update_sqrt(
    mean: ArrayLike, sqrt_cov: ArrayLike, innovation: ArrayLike, hm: ArrayLike, sqrt_r: ArrayLike
) -> tuple[Array, Array]:
    """EKF landmark update in square-root form, batched over leading axes.

    Same mean and covariance as Bailey's ``KF_cholesky_update.m`` (``W = P H^T S^-1``,
    ``P+ = P - W S W^T``), with the covariance carried as its lower factor: the Joseph form
    ``P+ = (I - W H) P (I - W H)^T + W R W^T`` is re-triangularised from its square-root
    pre-array ``[(I - W H) L, W S_R]`` (positive semi-definite by construction). Gains come from
    triangular solves with the Cholesky factor of ``S``; nothing is inverted.
    """
    x = np.asarray(mean, dtype=np.float64)
    lm = np.asarray(sqrt_cov, dtype=np.float64)
    v = np.asarray(innovation, dtype=np.float64)
    h = np.asarray(hm, dtype=np.float64)
    sr = np.asarray(sqrt_r, dtype=np.float64)
    p = lm @ np.swapaxes(lm, -1, -2)
    pht = p @ np.swapaxes(h, -1, -2)
    s = h @ pht + sr @ sr.T
    ls = cholesky2(s)
    # W^T = S^-1 (P H^T)^T: forward then back substitution with the factor of S, column by column.
    b = np.swapaxes(pht, -1, -2)  # (..., 2, 2); columns are right-hand sides
    lst = np.swapaxes(ls, -1, -2)
    wt = np.empty(np.broadcast_shapes(b.shape, ls.shape))
    for col in range(2):
        y = solve_lower2(ls, b[..., :, col])
        # back substitution with L^T (upper): x1 = y1 / l11, x0 = (y0 - l10 x1) / l00
        x1 = y[..., 1] / lst[..., 1, 1]
        x0 = (y[..., 0] - lst[..., 0, 1] * x1) / lst[..., 0, 0]
        wt[..., 0, col] = x0
        wt[..., 1, col] = x1
    w = np.swapaxes(wt, -1, -2)
    new_mean = x + (w @ v[..., None])[..., 0]
    a = (np.eye(2) - w @ h) @ lm
    bb = w @ sr
    return new_mean, cholesky2(a @ np.swapaxes(a, -1, -2) + bb @ np.swapaxes(bb, -1, -2))


def new_landmark_sqrt(poses: ArrayLike, z: ArrayLike, sqrt_r: ArrayLike) -> tuple[Array, Array]:
    """New landmark mean and lower sqrt covariance from the inverse model (Bailey ``add_feature.m``).

    ``m = g^-1(p, z)``, ``P = G_z R G_z^T`` (the pose is taken as exact, as in Bailey's code).
    """
    m, _, gz = inverse_jacobians(poses, z)
    a = gz @ np.asarray(sqrt_r, dtype=np.float64)
    return m, cholesky2(a @ np.swapaxes(a, -1, -2))
