"""Motion and observation models, vectorised over any leading axes.

Every function is pure: it returns new arrays and never mutates its inputs.
Shapes: poses ``(..., 3)`` as (x, y, theta); controls ``(..., k)``; they broadcast.

- ``bicycle``: the kinematic model of Tim Bailey's FastSLAM simulator
  (``vehicle_model.m``): u = (V, G) speed and steer angle, parameter ``wheelbase_m``.
- ``unicycle``: u = (v, omega), integrated with the midpoint rule.
- ``odometry``: u = (dx, dy, dtheta), body-frame increments (dt unused).

Control noise is non-additive: callers perturb ``u`` itself.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .angles import wrap

__all__ = [
    "MOTION_MODELS",
    "CONTROL_DIMS",
    "motion",
    "bicycle",
    "unicycle",
    "odometry",
    "observe",
    "observe_inverse",
]

Array = NDArray[np.float64]


def bicycle(poses: ArrayLike, u: ArrayLike, dt: float, params: Mapping[str, float]) -> Array:
    """Kinematic bicycle of Bailey's simulator.

    ``x += V dt cos(G + th)``, ``y += V dt sin(G + th)``, ``th = wrap(th + V dt sin(G) / WB)``.
    """
    p = np.asarray(poses, dtype=np.float64)
    c = np.asarray(u, dtype=np.float64)
    v, g = c[..., 0], c[..., 1]
    th = p[..., 2]
    wb = float(params["wheelbase_m"])
    out = np.empty(np.broadcast_shapes(p.shape, c.shape[:-1] + (3,)))
    out[..., 0] = p[..., 0] + v * dt * np.cos(g + th)
    out[..., 1] = p[..., 1] + v * dt * np.sin(g + th)
    out[..., 2] = wrap(th + v * dt * np.sin(g) / wb)
    return out


def unicycle(poses: ArrayLike, u: ArrayLike, dt: float, params: Mapping[str, float] | None = None) -> Array:
    """Unicycle (v, omega) with the midpoint rule: ``x += v dt cos(th + omega dt / 2)``."""
    p = np.asarray(poses, dtype=np.float64)
    c = np.asarray(u, dtype=np.float64)
    v, w = c[..., 0], c[..., 1]
    th = p[..., 2]
    mid = th + 0.5 * w * dt
    out = np.empty(np.broadcast_shapes(p.shape, c.shape[:-1] + (3,)))
    out[..., 0] = p[..., 0] + v * dt * np.cos(mid)
    out[..., 1] = p[..., 1] + v * dt * np.sin(mid)
    out[..., 2] = wrap(th + w * dt)
    return out


def odometry(poses: ArrayLike, u: ArrayLike, dt: float = 0.0, params: Mapping[str, float] | None = None) -> Array:
    """Compose body-frame increments (dx, dy, dtheta) onto the pose (``dt`` is unused)."""
    p = np.asarray(poses, dtype=np.float64)
    c = np.asarray(u, dtype=np.float64)
    th = p[..., 2]
    ct, st = np.cos(th), np.sin(th)
    out = np.empty(np.broadcast_shapes(p.shape, c.shape[:-1] + (3,)))
    out[..., 0] = p[..., 0] + c[..., 0] * ct - c[..., 1] * st
    out[..., 1] = p[..., 1] + c[..., 0] * st + c[..., 1] * ct
    out[..., 2] = wrap(th + c[..., 2])
    return out


MOTION_MODELS: dict[str, Callable[..., Array]] = {
    "bicycle": bicycle,
    "unicycle": unicycle,
    "odometry": odometry,
}
CONTROL_DIMS: dict[str, int] = {"bicycle": 2, "unicycle": 2, "odometry": 3}


def motion(name: str, poses: ArrayLike, u: ArrayLike, dt: float, params: Mapping[str, float] | None = None) -> Array:
    """Dispatch to the motion model called ``name``."""
    try:
        f = MOTION_MODELS[name]
    except KeyError:
        raise ValueError(f"unknown motion model {name!r}; expected one of {sorted(MOTION_MODELS)}") from None
    return f(poses, u, dt, params or {})


def observe(poses: ArrayLike, landmarks: ArrayLike) -> Array:
    """Range-bearing observation ``(..., 2)`` of landmarks ``(..., 2)`` from poses ``(..., 3)``.

    ``range = |m - p|``, ``bearing = wrap(atan2(dy, dx) - theta)``.
    """
    p = np.asarray(poses, dtype=np.float64)
    m = np.asarray(landmarks, dtype=np.float64)
    dx = m[..., 0] - p[..., 0]
    dy = m[..., 1] - p[..., 1]
    out = np.empty(np.broadcast_shapes(dx.shape) + (2,))
    out[..., 0] = np.hypot(dx, dy)
    out[..., 1] = wrap(np.arctan2(dy, dx) - p[..., 2])
    return out


def observe_inverse(poses: ArrayLike, z: ArrayLike) -> Array:
    """Landmark position from a pose and a (range, bearing): ``m = p + r (cos(th + b), sin(th + b))``."""
    p = np.asarray(poses, dtype=np.float64)
    zz = np.asarray(z, dtype=np.float64)
    a = p[..., 2] + zz[..., 1]
    out = np.empty(np.broadcast_shapes(p.shape[:-1], zz.shape[:-1]) + (2,))
    out[..., 0] = p[..., 0] + zz[..., 0] * np.cos(a)
    out[..., 1] = p[..., 1] + zz[..., 0] * np.sin(a)
    return out
