"""The ``Estimate`` as ``ParticleEstimator.estimate`` built it before its map extraction got cheaper:
the reference that tests and ``clients/bench_estimate.py`` compare the current one with.

Before: the weights computed twice (``pose_mean_cov`` and ``n_eff``), the pose deviations by numpy
expressions (``particles.pose_mean_cov_numpy``), the best particle's map by
numpy indexing (``particles.particle_map_numpy``) and its path by the full back-track over every
history row (``particle_paths.best_path_full``). The current ``estimate`` gives the same values,
bit for bit (docs/design.md, "Estimators"; the module docstring of ``estimators/particle_paths.py``).
"""

from __future__ import annotations

from . import particles as pc
from .base import Estimate, ParticleEstimator
from .particle_paths import best_path_full

__all__ = ["estimate_reference"]


def estimate_reference(est: ParticleEstimator) -> Estimate:
    """``est.estimate()`` the way it was computed before (same values; slower)."""
    ps = est.ps
    mean, cov = pc.pose_mean_cov_numpy(ps)
    best = pc.best_index(ps)
    ids, lms, covs = pc.particle_map_numpy(ps, best)
    path, idx = best_path_full(ps, best)
    return Estimate(
        pose=mean,
        pose_cov=cov,
        landmark_ids=ids,
        landmarks=lms,
        landmark_covs=covs,
        n_eff=pc.n_eff(ps),
        particles=ps.m,
        path=path,
        path_stamps_index=idx,
        nis=est.last_nis.copy(),
    )
