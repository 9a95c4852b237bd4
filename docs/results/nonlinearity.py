"""How nonlinear is the paper's test bed where the estimators differ? (evidence for docs/results/README.md)

FastSLAM 2.0 linearises (EKF), UFastSLAM uses the unscented transform and SOFastSLAM the
second-order central difference (DD2); they can only differ where the linearisation error matters.
This script measures it by Monte Carlo (200,000 samples) for the paper's noise levels, with the
scenario's numbers (V = 3 m/s, dt = 0.025 s, 9 controls between epochs, wheelbase 4 m, ranges up
to 30 m), in two places:

1. the proposal: the observation of a known landmark from the pose predicted over one epoch
   interval (pose covariance from the control noise, starting from a sampled pose with zero
   covariance, as FastSLAM 2.0 / UFastSLAM / SOFastSLAM reset it after sampling);
2. a landmark's initialisation from one observation (inverse model, ``P = G R G^T``).

For each it reports the linearisation's mean error in units of the true (Monte Carlo) standard
deviation along that error, and the ratio of the linearised to the true covariance (its extreme
eigenvalues of ``P_true^-1 P_lin``: 1 = exact). Run: ``.venv/bin/python docs/results/nonlinearity.py``.
"""

from __future__ import annotations

import math

import numpy as np

from estimators.angles import wrap
from estimators.models import bicycle, observe, observe_inverse

RNG = np.random.default_rng(0)
N = 200_000
V, DT, STEPS, WB = 3.0, 0.025, 9, 4.0
SIG_V, SIG_G = 0.3, math.radians(3.0)
LEVELS = ((0.1, 1.0), (0.2, 1.0), (0.2, 2.0), (0.3, 3.0), (0.4, 5.0))


def predicted_pose_samples(steer: float) -> np.ndarray:
    """Poses after one epoch interval (9 noisy controls) from (0, 0, 0) with zero covariance."""
    poses = np.zeros((N, 3))
    for _ in range(STEPS):
        u = np.column_stack([V + SIG_V * RNG.standard_normal(N), steer + SIG_G * RNG.standard_normal(N)])
        poses = bicycle(poses, u, DT, {"wheelbase_m": WB})
    return poses


def compare(samples: np.ndarray, lin_mean: np.ndarray, lin_cov: np.ndarray, angle: int | None) -> tuple[float, float, float]:
    """(normalised mean error, min and max eigenvalue of P_true^-1 P_lin)."""
    d = samples - lin_mean
    if angle is not None:
        d[:, angle] = wrap(d[:, angle])
    mu = d.mean(axis=0)
    cov = np.cov(d.T) if d.ndim == 2 else np.var(d)
    ell = np.linalg.cholesky(cov)
    z = np.linalg.solve(ell, mu)
    ev = np.linalg.eigvals(np.linalg.solve(cov, lin_cov)).real
    return float(np.linalg.norm(z)), float(ev.min()), float(ev.max())


def jac_obs_pose(pose: np.ndarray, lm: np.ndarray) -> np.ndarray:
    dx, dy = lm - pose[:2]
    q = dx * dx + dy * dy
    r = math.sqrt(q)
    return np.array([[-dx / r, -dy / r, 0.0], [dy / q, -dx / q, -1.0]])


def main() -> None:
    print("## 1. Proposal: a known landmark observed from the predicted pose\n")
    for steer in (0.0, math.radians(30.0)):
        p = predicted_pose_samples(steer)
        mean = p.mean(axis=0)
        cov = np.cov(p.T)
        sd = np.sqrt(np.diag(cov))
        print(f"steer {math.degrees(steer):.0f} deg: predicted pose sd x {sd[0]:.4f} m, y {sd[1]:.4f} m, "
              f"theta {math.degrees(sd[2]):.3f} deg\n")  # fmt: skip
        print("| sigma_r, sigma_b | range (m) | pose-induced sd of (r, b) vs measurement sd | mean error / sd | P_lin / P_true eigenvalues |")
        print("|---|---|---|---|---|")
        for sr, sb_deg in LEVELS:
            sb = math.radians(sb_deg)
            for rng_m in (3.0, 15.0, 29.0):
                lm = mean[:2] + rng_m * np.array([math.cos(mean[2] + 0.7), math.sin(mean[2] + 0.7)])
                zs = observe(p, lm[None, :].repeat(N, 0))
                zs = zs + np.column_stack([sr * RNG.standard_normal(N), sb * RNG.standard_normal(N)])
                h = jac_obs_pose(mean, lm)
                s_lin = h @ cov @ h.T + np.diag([sr**2, sb**2])
                z0 = observe(mean[None, :], lm[None, :])[0]
                e, lo, hi = compare(zs, z0, s_lin, angle=1)
                ps = np.sqrt(np.diag(h @ cov @ h.T))
                print(f"| {sr:g} m, {sb_deg:g} deg | {rng_m:g} | r {ps[0]:.3f}/{sr:g} m, b {math.degrees(ps[1]):.3f}/{sb_deg:g} deg "
                      f"| {e:.4f} | {lo:.4f} .. {hi:.4f} |")  # fmt: skip
        print()
    print("## 2. Landmark initialisation from one observation (inverse model)\n")
    print("| sigma_r, sigma_b | range (m) | mean error / sd | P_lin / P_true eigenvalues |")
    print("|---|---|---|---|")
    pose = np.zeros(3)
    for sr, sb_deg in LEVELS:
        sb = math.radians(sb_deg)
        for rng_m in (3.0, 15.0, 29.0):
            b0 = 0.7
            z = np.column_stack([rng_m + sr * RNG.standard_normal(N), b0 + sb * RNG.standard_normal(N)])
            m = observe_inverse(np.zeros((N, 3)), z)
            gz = np.array([[math.cos(b0), -rng_m * math.sin(b0)], [math.sin(b0), rng_m * math.cos(b0)]])
            m0 = observe_inverse(pose[None, :], np.array([[rng_m, b0]]))[0]
            e, lo, hi = compare(m, m0, gz @ np.diag([sr**2, sb**2]) @ gz.T, angle=None)
            print(f"| {sr:g} m, {sb_deg:g} deg | {rng_m:g} | {e:.4f} | {lo:.4f} .. {hi:.4f} |")
    print()


if __name__ == "__main__":
    main()
