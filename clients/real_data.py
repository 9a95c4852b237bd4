"""The real-data evaluation behind ``docs/results/real-data.md`` (``sofastslam real-data``).

For each estimator (SOFastSLAM and FastSLAM 2.0 by default, M = 100, one seed):

- UTIAS MRCLAM Dataset 1, robots 1-5 (known association): the filter's map against the Vicon
  landmarks (SE(2)-aligned on the matched landmarks, since Dataset 1 has no robot truth and each run
  starts at (0, 0, 0)); filter against the GTSAM batch smoother (Huber k = 1.345) over the same log:
  path RMSE of the best particle's path against the smoother's keyframes (as ``sofastslam score``'s
  ``filter_vs_reference.path_rmse_m``), map RMSE by id (as is and SE(2)-aligned), final pose
  difference; wall time and real-time factor.
- Victoria Park (unknown association): landmarks mapped, the weighted-mean trajectory against the
  valid GPS fixes (in the GPS frame the importer puts the run in, and SE(2)-aligned), the smoother
  over the filter's own association (rebuilt from its best particle, as ``sofastslam score`` does),
  wall time and real-time factor.
- GTSAM's ``victoria_park.txt`` graph (known ids): the smoother (ours, from the imported log, and
  GTSAM's own ``load2D`` graph optimised directly) against the filters.

Everything is computed from the datasets on each run; nothing is cached or typed in.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from reference import metrics as M
from service.scoring import run_filter

from .importers import import_mrclam
from .real_data_common import HUBER_K, _environment, _f, _map_vs, _smoother, _timing, _vs_smoother, default_datasets, json_ready, write_json
from .real_data_victoria import evaluate_gtsam_graph, evaluate_victoria

__all__ = ["HUBER_K", "default_datasets", "evaluate", "evaluate_mrclam", "json_ready", "write_json", "_environment"]

log = logging.getLogger(__name__)

MRCLAM_SWAP = ((11, 17),)


def evaluate_mrclam(root: Path, robots: list[int], estimators: list[str], particles: int, seed: int) -> dict[str, Any]:
    out: dict[str, Any] = {"robots": {}}
    for robot in robots:
        imp = import_mrclam(root, robot, swap_truth=MRCLAM_SWAP)
        seq = imp.sequence
        files_truth = import_mrclam(root, robot).sequence.true_landmarks  # the files' mapping, for the raw number
        runs = {est: run_filter(seq, est, particles, seed) for est in estimators}
        t0 = time.perf_counter()
        sm, starts = _smoother(seq, runs=runs)
        sm_wall = time.perf_counter() - t0
        rec: dict[str, Any] = {
            "controls": seq.n_controls,
            "epochs": seq.n_epochs,
            "observations": seq.n_observations,
            "landmarks_seen": int(np.unique(seq.obs_ids).size),
            "skipped": dict(imp.skipped),
            "duration_s": _f(seq.duration_s(), 1),
            "smoother": {
                "wall_time_s": _f(sm_wall, 2),
                "iterations": sm.iterations,
                **starts,
                "vs_vicon": _map_vs(sm.landmark_ids, sm.landmarks, seq.true_landmark_ids, seq.true_landmarks),
                "vs_vicon_files_mapping": _map_vs(sm.landmark_ids, sm.landmarks, seq.true_landmark_ids, files_truth),
            },
            "filters": {},
        }
        swap_errors = M.landmark_errors(sm.landmark_ids, sm.landmarks, seq.true_landmark_ids, files_truth, align=True)
        rec["smoother"]["files_mapping_errors_m"] = {
            int(i): _f(e, 3) for i, e in zip(swap_errors.ids, swap_errors.errors) if int(i) in (11, 17)
        }
        plot: dict[str, Any] = {"smoother": sm, "seq": seq, "runs": {}}
        for est, run in runs.items():
            fin = run.final
            rec["filters"][est] = {
                "vs_vicon": _map_vs(fin.landmark_ids, fin.landmarks, seq.true_landmark_ids, seq.true_landmarks),
                "vs_vicon_files_mapping": _map_vs(fin.landmark_ids, fin.landmarks, seq.true_landmark_ids, files_truth),
                "vs_smoother": _vs_smoother(run, sm, seq),
                "timing": _timing(run, seq),
                "n_eff_final": _f(fin.n_eff, 1),
            }
            plot["runs"][est] = run
            log.info("mrclam robot %d %s: %s", robot, est, rec["filters"][est])
        out["robots"][robot] = rec
        out.setdefault("_plots", {})[robot] = plot
    return out



def evaluate(
    datasets: Path,
    estimators: list[str],
    particles: int = 100,
    seed: int = 0,
    robots: list[int] | None = None,
    parts: tuple[str, ...] = ("mrclam", "victoria", "gtsam"),
) -> dict[str, Any]:
    """Run every part; the result holds JSON-ready numbers (and ``_plots`` entries, not JSON)."""
    res: dict[str, Any] = {
        "estimators": estimators,
        "particles": particles,
        "seed": seed,
        "huber_k": HUBER_K,
        "environment": _environment(),
    }
    t0 = time.perf_counter()
    if "mrclam" in parts:
        res["mrclam"] = evaluate_mrclam(datasets / "utias_mrclam_dataset1", robots or [1, 2, 3, 4, 5], estimators, particles, seed)
    if "victoria" in parts:
        res["victoria"] = evaluate_victoria(datasets / "victoria_park", estimators, particles, seed)
    if "gtsam" in parts:
        res["gtsam_graph"] = evaluate_gtsam_graph(
            datasets / "victoria_park" / "gtsam_isam_graph" / "victoria_park.txt", estimators, particles, seed
        )
    res["total_wall_time_s"] = _f(time.perf_counter() - t0, 1)
    return res
