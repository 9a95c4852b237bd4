"""Test helper: two :class:`~estimators.base.Estimate` objects equal bit for bit (every array, shape and dtype)."""

from __future__ import annotations

import numpy as np

from estimators.base import Estimate

ESTIMATE_ARRAYS = ("pose", "pose_cov", "landmark_ids", "landmarks", "landmark_covs", "path", "path_stamps_index", "nis")


def assert_same_estimate(a: Estimate, b: Estimate) -> None:
    for f in ESTIMATE_ARRAYS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.shape == y.shape and x.dtype == y.dtype, f
        np.testing.assert_array_equal(x, y, err_msg=f)
    assert a.n_eff == b.n_eff and a.particles == b.particles
