"""The GTSAM references of a score: the causal iSAM2 pass and the multi-start batch smoother.

:func:`solve_references` is the one code path of ``score`` and the cross-check (docs/crosscheck.md);
:func:`reference_starts` names the smoother's initial guesses; :func:`reference_position_rmse` gives the
references' position RMSE without a filter run; :func:`filter_association` rebuilds the association of a
log without ids from the filter's best particle (docs/design.md, "Reference and scoring").
Re-exported by :mod:`service.scoring`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from estimators.base import Estimate
from estimators.runner import RunResult
from estimators.sequence import Sequence
from reference import metrics as M
from reference.association import associate_to_map
from reference.smoother import (
    CausalResult,
    MultiStartResult,
    SmootherResult,
    Start,
    StartSpec,
    causal_reference,
    causal_start,
    path_start,
    smooth,
    smooth_multistart,
)

from .score_types import Progress, truth_at
from .scoring_figures import paired as _paired

__all__ = [
    "DATASET_HUBER_K",
    "References",
    "solve_references",
    "reference_starts",
    "filter_association",
    "reference_position_rmse",
    "scaled_progress",
]

log = logging.getLogger(__name__)


#: Huber threshold used by default on real logs (``RunConfig.source`` starting with ``dataset:``).
DATASET_HUBER_K = 1.345
#: Share of the references' progress given to the iSAM2 pass (score: 0.5-0.7 of 0.5-0.95)
_CAUSAL_SHARE = 4.0 / 9.0


def scaled_progress(progress: Progress | None, lo: float, hi: float) -> Progress | None:
    """``progress`` mapped onto ``[lo, hi]`` of a larger task (None stays None)."""
    if progress is None:
        return None

    def inner(fraction: float, message: str) -> None:
        progress(lo + (hi - lo) * min(max(float(fraction), 0.0), 1.0), message)

    return inner


@dataclass(frozen=True)
class References:
    """The GTSAM references of one sequence as ``score`` computes them (:func:`solve_references`)."""

    association: NDArray[np.int64] | None  # per observation, when the log has no ids
    causal: CausalResult
    smoother: SmootherResult
    starts: MultiStartResult | None  # None: single start (dead reckoning)
    huber_k: float | None


def solve_references(
    seq: Sequence,
    final: Estimate | None,
    smoother_options: dict[str, Any] | None = None,
    progress: Progress | None = None,
    causal: CausalResult | None = None,
) -> References:
    """The references of ``score`` (one code path for ``score`` and the cross-check, docs/crosscheck.md).

    ``final``: the filter's final estimate over ``seq`` (its best particle's path and map give the
    association when the log has no ids, and the smoother's ``filter`` start); None: no filter start
    (then the log must carry ids). ``causal``: the iSAM2 pass over ``seq`` when already computed
    (``reference.isam_stream.IsamStream.snapshot``, the same numbers), else it is run here.
    The smoother starts from dead reckoning, the iSAM2 estimate and the filter (:func:`reference_starts`),
    keeping the lowest final error, unless ``smoother_options`` has ``multi_start=False``.
    """
    association = filter_association(seq, final) if final is not None else None
    if final is None and seq.n_observations and not seq.has_ids:
        raise ValueError("the log carries no landmark ids: the references need the filter's final estimate")
    opts, multi_start = _smoother_opts(seq, smoother_options)
    if causal is None:
        causal_opts = {k: v for k, v in opts.items() if k in ("max_gap", "prior_sigmas", "huber_k")}
        causal = causal_reference(
            seq, association=association, progress=scaled_progress(progress, 0.0, _CAUSAL_SHARE), **causal_opts
        )
    ms = None
    if multi_start:
        ms = smooth_multistart(
            seq, reference_starts(seq, causal, final), association=association,
            progress=scaled_progress(progress, _CAUSAL_SHARE, 1.0), **opts,
        )
        sm = ms.result
    else:
        sm = smooth(seq, association=association, progress=scaled_progress(progress, _CAUSAL_SHARE, 1.0), **opts)
    return References(association, causal, sm, ms, opts["huber_k"])


def _smoother_opts(seq: Sequence, smoother_options: dict[str, Any] | None) -> tuple[dict[str, Any], bool]:
    """``smooth`` keyword arguments (Huber by default on real logs) and whether to use several starts."""
    opts = dict(smoother_options or {})
    multi_start = bool(opts.pop("multi_start", True))
    huber = opts.pop("huber_k", None)
    if huber is None and str(seq.extra.get("source", "")).startswith("dataset:"):
        huber = DATASET_HUBER_K  # real data: robust observations unless switched off with huber_k=0
    opts["huber_k"] = float(huber) if huber else None
    return opts, multi_start


def reference_starts(
    seq: Sequence, causal: CausalResult | None = None, run: RunResult | Estimate | None = None
) -> dict[str, StartSpec]:
    """The smoother's initial guesses, in the order tried (ties keep the earlier): ``dead_reckoning``,
    ``causal`` (the iSAM2 pass densified with the dead-reckoned motion, its map) and ``filter`` (the
    highest-weight particle's path at the epochs, its map; other landmarks from their first sighting)."""
    starts: dict[str, StartSpec] = {"dead_reckoning": Start()}
    if causal is not None:
        starts["causal"] = lambda: causal_start(seq, causal)
    if run is not None:
        fin = run.final if isinstance(run, RunResult) else run
        starts["filter"] = lambda: path_start(seq, fin.path, fin.path_stamps_index, fin.landmark_ids, fin.landmarks)
    return starts


def filter_association(seq: Sequence, run: RunResult | Estimate) -> NDArray[np.int64] | None:
    """None when the log has ids; else one landmark id per observation from the filter's best particle
    (``run.final``, or the final :class:`~estimators.base.Estimate` itself)."""
    if seq.has_ids:
        return None
    fin = run.final if isinstance(run, RunResult) else run
    association = associate_to_map(seq, fin.path, fin.path_stamps_index, fin.landmark_ids, fin.landmarks, fin.landmark_covs)
    log.info(
        "no ids in the log: %d of %d observations associated from the filter's best particle",
        int(np.sum(association >= 0)), seq.n_observations,
    )
    return association



def reference_position_rmse(
    seq: Sequence, association: NDArray[np.int64] | None = None, **smoother_options: Any
) -> tuple[float, float]:
    """Position RMSE against the truth of the batch smoother and the causal iSAM2 pass, as ``score`` computes them
    (without a filter run: the smoother starts from dead reckoning and from the iSAM2 pass, ``multi_start=False``
    for dead reckoning only). ``huber_k`` as given (no dataset default).
    """
    if seq.truth_poses is None:
        raise ValueError("the sequence has no ground truth; expected truth_stamps_ns/truth_poses")
    opts = dict(smoother_options)
    multi_start = bool(opts.pop("multi_start", True))
    causal_opts = {k: v for k, v in opts.items() if k in ("max_gap", "prior_sigmas", "huber_k")}
    ca = causal_reference(seq, association=association, pose_covs=False, **causal_opts)
    if multi_start:
        sm = smooth_multistart(seq, reference_starts(seq, ca), association=association, **opts).result
    else:
        sm = smooth(seq, association=association, **opts)
    t_ctrl = truth_at(seq, seq.control_stamps_ns)
    t_kf = truth_at(seq, ca.keyframe_stamps_ns)
    ok_s, ok_c = _paired(sm.control_poses[1:], t_ctrl), _paired(ca.poses, t_kf)
    return (
        M.position_rmse(sm.control_poses[1:][ok_s], t_ctrl[ok_s]),
        M.position_rmse(ca.poses[ok_c], t_kf[ok_c]),
    )
