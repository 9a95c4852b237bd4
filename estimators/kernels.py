"""Scalar numba helpers shared by the estimators' compiled per-particle kernels.

Every function is ``@njit(cache=True)`` and works on scalars or small preallocated arrays,
so a kernel can loop over particles without allocating.

Motion model codes (``motion_code(name)``; parameters as a float array from ``motion_params``):

====  ============  ====================  =============================================
code  name          control u             params array
====  ============  ====================  =============================================
0     ``bicycle``   (V m/s, G rad)        [wheelbase_m]
1     ``unicycle``  (v m/s, omega rad/s)  [] (unused)
2     ``odometry``  (dx, dy, dtheta)      [] (unused; dt ignored)
3     ``acfr``      (v m/s, steer rad)    [wheelbase_m, encoder_offset_m, laser_forward_m, laser_lateral_m]
====  ============  ====================  =============================================

``acfr`` (ACFR Victoria Park vehicle, ``estimators.models.acfr``): v is the rear-left encoder speed;
the pose is the laser's (laser position, vehicle heading).

The formulas are those of ``estimators.models`` (docs/design.md). ``motion`` returns the
heading *unwrapped* (``th + dth``) so that DD2 / unscented perturbation points stay
continuous about their centre; wrap the final mean with ``wrap``.

Observation model: ``z = (range, bearing)``, ``bearing = wrap(atan2(dy, dx) - th)``.

Caching caveat: numba's on-disk cache (``cache=True``) keys a kernel on its *own* source file only.
A kernel in another module that calls these helpers keeps its cached machine code after this file
changes. After editing this module, delete ``estimators/__pycache__/*.nbi`` and ``*.nbc`` (a fresh
checkout, as in CI, has no cache).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from numba import njit

__all__ = [
    "MOTION_BICYCLE",
    "MOTION_UNICYCLE",
    "MOTION_ODOMETRY",
    "MOTION_ACFR",
    "motion_code",
    "motion_params",
    "wrap",
    "motion",
    "observe",
    "observe_inverse",
    "observe_jacobians",
    "chol2",
    "solve_lower2",
    "gauss_loglik2",
    "chol3",
    "tria_inplace",
    "weighted_pose_sums",
    "weighted_mean_pose",
]

MOTION_BICYCLE = 0
MOTION_UNICYCLE = 1
MOTION_ODOMETRY = 2
MOTION_ACFR = 3

_CODES = {"bicycle": MOTION_BICYCLE, "unicycle": MOTION_UNICYCLE, "odometry": MOTION_ODOMETRY, "acfr": MOTION_ACFR}

TWO_PI = 2.0 * math.pi
LOG_2PI = math.log(2.0 * math.pi)


def motion_code(name: str) -> int:
    """Integer code of a motion model for the compiled kernels (see the module docstring)."""
    try:
        return _CODES[name]
    except KeyError:
        raise ValueError(f"motion model {name!r} has no compiled kernel; known: {sorted(_CODES)}") from None


def motion_params(name: str, params: Mapping[str, float] | None) -> np.ndarray:
    """Parameters of a motion model as the float array the kernels take."""
    p = dict(params or {})
    if name == "bicycle":
        return np.array([float(p["wheelbase_m"])], dtype=np.float64)
    if name in ("unicycle", "odometry"):
        return np.zeros(1, dtype=np.float64)
    if name == "acfr":
        keys = ("wheelbase_m", "encoder_offset_m", "laser_forward_m", "laser_lateral_m")
        return np.array([float(p[k]) for k in keys], dtype=np.float64)
    raise ValueError(f"motion model {name!r} has no compiled kernel")


@njit(cache=True, nogil=True, inline="always")
def wrap(a: float) -> float:
    """Wrap to [-pi, pi): ``a - 2 pi floor((a + pi) / 2 pi)`` (bit-identical to ``estimators.angles.wrap``).

    ``np.floor`` stays in floating point (``math.floor`` returns an integer: two conversions more on
    every call, ~5 % of SOFastSLAM's observation step); equal for every finite angle below 2^53.
    """
    if -3.0 < a < 3.0:
        # the usual case, already wrapped: (a + pi) / 2 pi lies in (0.02, 0.98), its floor is 0 and the
        # formula returns a - 0.0 = a (also -0.0): the same value without the division
        return a
    return a - TWO_PI * np.floor((a + math.pi) / TWO_PI)


@njit(cache=True, nogil=True)
def motion(code: int, prm: np.ndarray, x: float, y: float, th: float, u0: float, u1: float, u2: float, dt: float):
    """One motion step ``(x, y, th_unwrapped)`` for model ``code`` (u2 only used by odometry)."""
    if code == 0:  # bicycle (Bailey's vehicle_model.m)
        vdt = u0 * dt
        a = u1 + th
        return x + vdt * math.cos(a), y + vdt * math.sin(a), th + vdt * math.sin(u1) / prm[0]
    elif code == 1:  # unicycle, midpoint rule
        vdt = u0 * dt
        mid = th + 0.5 * u1 * dt
        return x + vdt * math.cos(mid), y + vdt * math.sin(mid), th + u1 * dt
    elif code == 3:  # acfr (estimators.models.acfr): Euler step of the laser point, pose = laser's
        t = math.tan(u1)
        vc = u0 / (1.0 - t * prm[1] / prm[0])
        w = vc * t / prm[0]
        bx = (vc - w * prm[3]) * dt
        by = w * (prm[2] + prm[0]) * dt
        c = math.cos(th)
        s = math.sin(th)
        return x + bx * c - by * s, y + bx * s + by * c, th + w * dt
    else:  # odometry increments
        c = math.cos(th)
        s = math.sin(th)
        return x + u0 * c - u1 * s, y + u0 * s + u1 * c, th + u2


@njit(cache=True, nogil=True, inline="always")
def observe(x: float, y: float, th: float, mx: float, my: float):
    """Range and (wrapped) bearing of landmark (mx, my) from pose (x, y, th)."""
    dx = mx - x
    dy = my - y
    return math.sqrt(dx * dx + dy * dy), wrap(math.atan2(dy, dx) - th)


@njit(cache=True, nogil=True, inline="always")
def observe_inverse(x: float, y: float, th: float, r: float, b: float):
    """Landmark position from a pose and a range/bearing: ``p + r (cos(th + b), sin(th + b))``."""
    a = th + b
    return x + r * math.cos(a), y + r * math.sin(a)


@njit(cache=True, nogil=True)
def observe_jacobians(x: float, y: float, th: float, mx: float, my: float, hv: np.ndarray, hm: np.ndarray):
    """Predicted (range, bearing) and the Jacobians w.r.t. pose ``hv`` (2, 3) and landmark ``hm`` (2, 2)."""
    dx = mx - x
    dy = my - y
    d2 = dx * dx + dy * dy
    d = math.sqrt(d2)
    hm[0, 0] = dx / d
    hm[0, 1] = dy / d
    hm[1, 0] = -dy / d2
    hm[1, 1] = dx / d2
    hv[0, 0] = -hm[0, 0]
    hv[0, 1] = -hm[0, 1]
    hv[0, 2] = 0.0
    hv[1, 0] = -hm[1, 0]
    hv[1, 1] = -hm[1, 1]
    hv[1, 2] = -1.0
    return d, wrap(math.atan2(dy, dx) - th)


@njit(cache=True, nogil=True, inline="always")
def chol2(a: float, b: float, c: float):
    """Lower Cholesky factor (l00, l10, l11) of [[a, b], [b, c]] (l11 clipped at 0 if not PD)."""
    l00 = math.sqrt(a) if a > 0.0 else 0.0
    l10 = b / l00 if l00 > 0.0 else 0.0
    t = c - l10 * l10
    l11 = math.sqrt(t) if t > 0.0 else 0.0
    return l00, l10, l11


@njit(cache=True, nogil=True, inline="always")
def solve_lower2(l00: float, l10: float, l11: float, b0: float, b1: float):
    """Solve L y = b for lower-triangular L = [[l00, 0], [l10, l11]]."""
    y0 = b0 / l00
    return y0, (b1 - l10 * y0) / l11


@njit(cache=True, nogil=True, inline="always")
def gauss_loglik2(l00: float, l10: float, l11: float, e0: float, e1: float) -> float:
    """``log N(e; 0, L L^T)`` for a 2-vector, L lower triangular (paper eq. 27 per landmark)."""
    y0 = e0 / l00
    y1 = (e1 - l10 * y0) / l11
    return -0.5 * (y0 * y0 + y1 * y1) - math.log(abs(l00 * l11)) - LOG_2PI


@njit(cache=True, nogil=True)
def chol3(p: np.ndarray, out: np.ndarray) -> None:
    """Lower Cholesky factor of a 3x3 SPD matrix into ``out`` (non-positive pivots -> 0 column)."""
    for j in range(3):
        s = p[j, j]
        for k in range(j):
            s -= out[j, k] * out[j, k]
        d = math.sqrt(s) if s > 0.0 else 0.0
        out[j, j] = d
        for i in range(j + 1, 3):
            t = p[i, j]
            for k in range(j):
                t -= out[i, k] * out[j, k]
            out[i, j] = t / d if d > 0.0 else 0.0
        for i in range(j):
            out[i, j] = 0.0


@njit(cache=True, nogil=True)
def tria_inplace(a: np.ndarray, n: int) -> None:
    """Triangularise ``a`` (n, m), m >= n, in place by Householder reflections from the right.

    Afterwards ``a[:, :n]`` is lower triangular with a non-negative diagonal, ``a[:, n:] == 0``,
    and ``L L^T`` equals the original ``a a^T`` (this is ``R^T`` of ``qr(a^T)``, the paper's
    triangularisation of the compound square-root matrices).
    """
    m = a.shape[1]
    for i in range(n):
        s = 0.0
        for k in range(i, m):
            s += a[i, k] * a[i, k]
        if s == 0.0:
            continue
        nrm = math.sqrt(s)
        a_old = a[i, i]
        alpha = -nrm if a_old >= 0.0 else nrm
        a[i, i] = a_old - alpha  # the row now holds the Householder vector v
        vn2 = 2.0 * (s - a_old * alpha)  # |v|^2
        if vn2 > 0.0:
            for r in range(i + 1, n):
                d = 0.0
                for k in range(i, m):
                    d += a[r, k] * a[i, k]
                f = 2.0 * d / vn2
                for k in range(i, m):
                    a[r, k] -= f * a[i, k]
        a[i, i] = alpha
        for k in range(i + 1, m):
            a[i, k] = 0.0
    for j in range(n):
        if a[j, j] < 0.0:
            for i in range(j, n):
                a[i, j] = -a[i, j]


@njit(cache=True, nogil=True)
def weighted_pose_sums(poses: np.ndarray, log_weights: np.ndarray):
    """``(sum w x / W, sum w y / W, sum w sin th, sum w cos th, W)`` with ``w = exp(lw - max lw)``, ``W = sum w``.

    The one pass over the particles behind :func:`weighted_mean_pose` and the equivariant update's
    epoch sums (``estimators.equivariant``).
    """
    m = poses.shape[0]
    mx = -np.inf
    for i in range(m):
        if log_weights[i] > mx:
            mx = log_weights[i]
    sw = 0.0
    sx = 0.0
    sy = 0.0
    ss = 0.0
    sc = 0.0
    for i in range(m):
        w = math.exp(log_weights[i] - mx)
        sw += w
        sx += w * poses[i, 0]
        sy += w * poses[i, 1]
        ss += w * math.sin(poses[i, 2])
        sc += w * math.cos(poses[i, 2])
    return sx / sw, sy / sw, ss, sc, sw


@njit(cache=True, nogil=True)
def weighted_mean_pose(poses: np.ndarray, log_weights: np.ndarray, out: np.ndarray) -> None:
    """Weighted mean of (x, y) and circular mean of theta into ``out`` (3,), from log weights."""
    mx, my, ss, sc, _ = weighted_pose_sums(poses, log_weights)
    out[0] = mx
    out[1] = my
    out[2] = math.atan2(ss, sc)
