"""Motion and observation models, vectorised over any leading axes.

Every function is pure: it returns new arrays and never mutates its inputs.
Shapes: poses ``(..., 3)`` as (x, y, theta); controls ``(..., k)``; they broadcast.

- ``bicycle``: the kinematic model of Tim Bailey's FastSLAM simulator
  (``vehicle_model.m``): u = (V, G) speed and steer angle, parameter ``wheelbase_m``.
- ``unicycle``: u = (v, omega), integrated with the midpoint rule.
- ``odometry``: u = (dx, dy, dtheta), body-frame increments (dt unused).
- ``acfr``: the ACFR Victoria Park utility vehicle: u = (v_encoder, steer), parameters
  ``wheelbase_m`` (L), ``encoder_offset_m`` (H), ``laser_forward_m`` (a), ``laser_lateral_m`` (b).
  **The estimated pose is the laser's** (position of the laser, heading of the vehicle), so the
  range-bearing observation model needs no sensor offset.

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
    "acfr",
    "acfr_velocity",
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


def acfr_velocity(u: ArrayLike, params: Mapping[str, float]) -> tuple[Array, Array]:
    """Rear-axle-centre speed ``v_c = v / (1 - tan(steer) H / L)`` and yaw rate ``v_c tan(steer) / L``.

    ``v`` is the rear-left wheel encoder speed (the inner wheel in a left turn, hence the correction).
    """
    c = np.asarray(u, dtype=np.float64)
    big_l = float(params["wheelbase_m"])
    big_h = float(params["encoder_offset_m"])
    t = np.tan(c[..., 1])
    vc = c[..., 0] / (1.0 - t * big_h / big_l)
    return vc, vc * t / big_l


def acfr(poses: ArrayLike, u: ArrayLike, dt: float, params: Mapping[str, float]) -> Array:
    """ACFR Victoria Park vehicle model (Guivant & Nebot), one Euler step of the laser's kinematics.

    u = (v [m/s] rear-left encoder speed, alpha [rad] front-wheel steer). With
    ``v_c = v / (1 - tan(alpha) H / L)``, ``w = v_c tan(alpha) / L`` and ``a' = a + L`` (laser
    ahead of the rear axle), the laser point at body offset (a', b) from the rear-axle centre moves as::

        x  += dt (v_c cos(th) - w (a' sin(th) + b cos(th)))
        y  += dt (v_c sin(th) + w (a' cos(th) - b sin(th)))
        th  = wrap(th + w dt)

    The pose is the laser's position with the vehicle heading (SE(2)-equivariant: the increment is
    the body-frame velocity (v_c - w b, w a') rotated by th).
    """
    p = np.asarray(poses, dtype=np.float64)
    c = np.asarray(u, dtype=np.float64)
    vc, w = acfr_velocity(c, params)
    a1 = float(params["laser_forward_m"]) + float(params["wheelbase_m"])
    b = float(params["laser_lateral_m"])
    th = p[..., 2]
    ct, st = np.cos(th), np.sin(th)
    bx = (vc - w * b) * dt  # body-frame displacement of the laser
    by = w * a1 * dt
    out = np.empty(np.broadcast_shapes(p.shape, c.shape[:-1] + (3,)))
    out[..., 0] = p[..., 0] + bx * ct - by * st
    out[..., 1] = p[..., 1] + bx * st + by * ct
    out[..., 2] = wrap(th + w * dt)
    return out


MOTION_MODELS: dict[str, Callable[..., Array]] = {
    "bicycle": bicycle,
    "unicycle": unicycle,
    "odometry": odometry,
    "acfr": acfr,
}
CONTROL_DIMS: dict[str, int] = {"bicycle": 2, "unicycle": 2, "odometry": 3, "acfr": 2}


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
