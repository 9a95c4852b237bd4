"""The lean epoch paths equal the separate passes they replace, bit for bit (issue 17 part 1).

SOFastSLAM's known-id epoch runs in one compiled call (``_sofastslam_kernels.epoch_known_kernel``:
slot lookup, association rules, allocation, observation step, weights); the separate passes
(``association.associate_known``, ``allocate_new``, ``update_kernel``) still run where it does not
apply. Speed itself is measured by ``sofastslam bench``, never in a test.
"""

from __future__ import annotations

import numpy as np
import pytest

from clients.simulator import SimConfig, simulate
from estimators.base import FilterConfig
from estimators.runner import _loop
from estimators.sequence import Sequence
from estimators.sofastslam import SOFastSLAM


@pytest.fixture(scope="module")
def one_loop() -> Sequence:
    return simulate(SimConfig(loops=1, seed=2))[1]


def _state(est: SOFastSLAM) -> dict[str, np.ndarray]:
    ps = est.ps
    names = ("poses", "log_weights", "lm_mean", "lm_sqrt", "lm_count", "lm_misses", "lm_ids", "n_lm")
    out = {k: getattr(ps, k) for k in names}
    out["pose_sqrt"] = ps.extra["pose_sqrt"]
    out["parents"] = ps.hist_parent[: ps.n_hist]
    out["nis"] = est.last_nis
    return {k: np.array(v, copy=True) for k, v in out.items()}


def _pair(seq: Sequence, m: int, **kw: object) -> tuple[SOFastSLAM, SOFastSLAM]:
    cfg = FilterConfig.from_sequence(seq, particles=m, **kw)
    fused = SOFastSLAM(cfg, np.random.default_rng(3))
    passes = SOFastSLAM(cfg, np.random.default_rng(3))
    passes._epoch_known = lambda z, ids, normals: False  # type: ignore[method-assign]  # the separate passes
    return fused, passes


@pytest.mark.parametrize("kw", [{}, {"max_landmarks": 4}, {"options": {"time_update": "per-particle"}}])
def test_fused_known_epoch_equals_the_separate_passes(one_loop: Sequence, kw: dict) -> None:
    fused, passes = _pair(one_loop, 40, **kw)
    n_controls = 2500
    ne = int(np.searchsorted(one_loop.epoch_control_index(), n_controls, side="right"))
    ran = []
    orig = fused._epoch_known
    fused._epoch_known = lambda z, ids, nr: ran.append(orig(z, ids, nr)) or ran[-1]  # type: ignore[method-assign]
    mp_a, _ = _loop(fused, one_loop, n_controls, ne, None)
    mp_b, _ = _loop(passes, one_loop, n_controls, ne, None)
    assert sum(ran) > 0.8 * len(ran) > 100  # the fused path ran (capacity growth epochs fall back)
    np.testing.assert_array_equal(mp_a, mp_b)
    sa, sb = _state(fused), _state(passes)
    assert sa["n_lm"].max() > 3
    for k in sa:
        np.testing.assert_array_equal(sa[k], sb[k], err_msg=k)


def test_fused_epoch_handles_repeated_ids_new_and_known_alike(one_loop: Sequence) -> None:
    """Hand-made epochs: repeated ids (a new one twice: the second is an outlier; a known one twice:
    both update it), a full map, an id beyond the slot table (falls back)."""
    fused, passes = _pair(one_loop, 12, max_landmarks=3)
    epochs = [
        (np.array([[5.0, 0.1], [5.1, 0.1], [7.0, -0.4]]), np.array([4, 4, 9])),
        (np.array([[5.0, 0.12], [5.05, 0.11]]), np.array([4, 4])),
        (np.array([[3.0, 1.0], [4.0, -1.0], [6.0, 0.5]]), np.array([1, 2, 9])),
        (np.array([[3.0, 1.0]]), np.array([1 << 20])),
        (np.array([[5.0, 0.1], [3.1, 1.0]]), np.array([4, 1])),
    ]
    for est in (fused, passes):
        for z, ids in epochs:
            est.predict(np.array([1.0, 0.05]), 0.1)
            est.update(z, ids)
    sa, sb = _state(fused), _state(passes)
    for k in sa:
        np.testing.assert_array_equal(sa[k], sb[k], err_msg=k)
    assert sa["n_lm"].max() >= 3
