"""The ACFR Victoria Park vehicle model: numpy, numba kernel, EKF Jacobians and message schema agree."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimators import ekf
from estimators import kernels as kn
from estimators.angles import wrap
from estimators.models import CONTROL_DIMS, MOTION_MODELS, acfr, acfr_velocity, motion
from service.messages import Acfr, RunConfig, control_dim

PARAMS = {"wheelbase_m": 2.83, "encoder_offset_m": 0.76, "laser_forward_m": 0.95, "laser_lateral_m": 0.50}


def test_registered_everywhere() -> None:
    assert MOTION_MODELS["acfr"] is acfr
    assert CONTROL_DIMS["acfr"] == 2 == control_dim("acfr")
    assert kn.motion_code("acfr") == kn.MOTION_ACFR == 3
    np.testing.assert_array_equal(kn.motion_params("acfr", PARAMS), [2.83, 0.76, 0.95, 0.50])
    m = Acfr()
    assert m.model_dump() == {"name": "acfr", **PARAMS}
    cfg = RunConfig(motion_model=m, control_noise=[0.5, 0.05])
    assert RunConfig.from_json(cfg.to_json()).motion_model == m
    with pytest.raises(ValueError):
        RunConfig(motion_model=m, control_noise=[0.5, 0.05, 0.1])


def test_matches_readme_kinematics() -> None:
    """x_dot = v_c cos(phi) - (v_c/L) tan(alpha) (a' sin(phi) + b cos(phi)), ... (Victoria Park README)."""
    rng = np.random.default_rng(3)
    big_l, big_h, a, b = 2.83, 0.76, 0.95, 0.50
    for _ in range(20):
        x, y, phi = rng.normal(size=3) * [10, 10, 2]
        v, alpha = rng.uniform(0, 5), rng.uniform(-0.5, 0.5)
        dt = 0.025
        vc = v / (1 - math.tan(alpha) * big_h / big_l)
        ap = a + big_l
        xd = vc * math.cos(phi) - vc / big_l * math.tan(alpha) * (ap * math.sin(phi) + b * math.cos(phi))
        yd = vc * math.sin(phi) + vc / big_l * math.tan(alpha) * (ap * math.cos(phi) - b * math.sin(phi))
        pd = vc / big_l * math.tan(alpha)
        out = acfr([x, y, phi], [v, alpha], dt, PARAMS)
        np.testing.assert_allclose(out[:2], [x + dt * xd, y + dt * yd], atol=1e-12)
        assert out[2] == pytest.approx(wrap(phi + dt * pd), abs=1e-12)


def test_encoder_correction_and_straight_line() -> None:
    # Straight ahead: no correction, the laser moves v dt along the heading.
    out = acfr([1.0, 2.0, math.pi / 2], [4.0, 0.0], 0.5, PARAMS)
    np.testing.assert_allclose(out, [1.0, 4.0, math.pi / 2], atol=1e-12)
    # Left turn: the rear-left encoder is the inner wheel, so the centre moves faster than it reads.
    vc, w = acfr_velocity([2.0, 0.3], PARAMS)
    assert vc > 2.0 and w > 0
    vc_r, w_r = acfr_velocity([2.0, -0.3], PARAMS)
    assert vc_r < 2.0 and w_r < 0
    # A steady turn keeps the rear axle on a circle of radius L / tan(alpha): the laser, rigidly
    # attached at (a + L, b), stays on a circle about the same centre (first order in dt).
    alpha = 0.2
    p = np.zeros(3)
    r_axle = PARAMS["wheelbase_m"] / math.tan(alpha)
    centre_body = np.array([0.0, r_axle])  # turning centre in the rear-axle frame
    laser_body = np.array([PARAMS["laser_forward_m"] + PARAMS["wheelbase_m"], PARAMS["laser_lateral_m"]])
    centre = centre_body - laser_body  # world frame, laser at the origin heading 0
    radius0 = np.hypot(*(p[:2] - centre))
    for _ in range(4000):
        p = acfr(p, [3.0, alpha], 0.001, PARAMS)
    assert np.hypot(*(p[:2] - centre)) == pytest.approx(radius0, rel=1e-3)


def test_kernel_matches_numpy() -> None:
    rng = np.random.default_rng(5)
    code = kn.motion_code("acfr")
    prm = kn.motion_params("acfr", PARAMS)
    poses = rng.normal(size=(50, 3)) * [20, 20, 3]
    u = np.column_stack([rng.uniform(-1, 6, 50), rng.uniform(-0.6, 0.6, 50)])
    dts = rng.uniform(0.0, 0.2, 50)
    ref = acfr(poses, u, dts, PARAMS)
    for i in range(50):
        x, y, th = kn.motion(code, prm, *poses[i], u[i, 0], u[i, 1], 0.0, dts[i])
        np.testing.assert_allclose([x, y], ref[i, :2], atol=1e-12)
        assert wrap(th) == pytest.approx(ref[i, 2], abs=1e-12)


def test_se2_equivariant() -> None:
    """f(T p, u) = T f(p, u): needed by the reference's control pre-integration."""
    rng = np.random.default_rng(7)
    u = np.array([3.0, 0.25])
    zero = acfr(np.zeros(3), u, 0.1, PARAMS)
    for _ in range(10):
        p = rng.normal(size=3) * [5, 5, 2]
        c, s = math.cos(p[2]), math.sin(p[2])
        expect = [p[0] + c * zero[0] - s * zero[1], p[1] + s * zero[0] + c * zero[1], wrap(p[2] + zero[2])]
        np.testing.assert_allclose(acfr(p, u, 0.1, PARAMS), expect, atol=1e-12)


def _num_jac(f, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    cols = []
    for j in range(x.shape[-1]):
        e = np.zeros(x.shape[-1])
        e[j] = eps
        d = f(x + e) - f(x - e)
        d[..., 2] = wrap(d[..., 2])
        cols.append(d / (2 * eps))
    return np.stack(cols, axis=-1)


def test_ekf_jacobians_match_finite_differences() -> None:
    rng = np.random.default_rng(11)
    poses = rng.normal(size=(9, 3)) * [5.0, 5.0, 2.0]
    poses[0, 2] = math.pi - 1e-3
    u = np.column_stack([rng.uniform(0.5, 5, 9), rng.uniform(-0.5, 0.5, 9)])
    dt = 0.025
    fx, fu = ekf.motion_jacobians("acfr", poses, u, dt, PARAMS)
    nx = _num_jac(lambda p: motion("acfr", p, u, dt, PARAMS), poses)
    nu = _num_jac(lambda c: motion("acfr", poses, c, dt, PARAMS), u)
    np.testing.assert_allclose(fx, nx, atol=1e-7)
    np.testing.assert_allclose(fu, nu, atol=1e-7)
