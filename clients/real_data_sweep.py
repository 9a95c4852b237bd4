"""Issue 13's target over a few seeds for one import setting: the sweep behind docs/real-data.md's
"Control noise, sensor noise and M" table.

``python -m clients.real_data_sweep --import '{"control_noise": [0.03, 0.05]}' --particles 100
--seeds 3 --robots 1,2,3,4,5`` runs, per robot of MRCLAM Dataset 6, the references once
(:func:`clients.real_data_dataset6.references`: causal iSAM2 and the GTSAM smoother over the same
import) and the estimator over seeds 0..N-1 (:func:`clients.real_data_dataset6.score_seed`, the
page's numbers), and prints the SE(2)-aligned position and heading RMSE (median, worst), the worst
position as a multiple of the smoother's, and whether the target (worst <= 2x the smoother's
position, worst heading < 0.1 rad; :mod:`clients.real_data_page6`) is met. Quicker than
``sofastslam real-data`` (no noise, heading or odometry checks, no page), for choosing a setting
to publish with it.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from service.score_types import truth_at

from .importers import import_mrclam
from .real_data_common import default_datasets
from .real_data_dataset6 import references, score_seed
from .real_data_heading import aligned_vs_truth
from .real_data_page6 import TARGET_HEADING_RAD, TARGET_POSITION_RATIO

__all__ = ["sweep_robot", "main"]

log = logging.getLogger(__name__)


def sweep_robot(root: str | Path, robot: int, import_kwargs: dict[str, Any], particles: int, seeds: list[int],
                estimator: str = "sofastslam") -> dict[str, Any]:
    """One robot: the references' aligned errors, the estimator's per seed, and the target's verdict."""
    t0 = time.perf_counter()
    seq = import_mrclam(root, robot, **import_kwargs).sequence
    ca, ms, _ = references(seq)
    sm = aligned_vs_truth(ms.result.control_poses[1:], truth_at(seq, seq.control_stamps_ns))
    isam = aligned_vs_truth(ca.poses, truth_at(seq, ca.keyframe_stamps_ns))
    if sm is None:
        raise ValueError(f"robot {robot}: expected truth poses to align the smoother's track onto")
    runs = []
    for s in seeds:
        r = score_seed(seq, estimator, particles, s, ca, ms)
        r.pop("_report")
        runs.append({"seed": s, "position_m": r["position_aligned_rmse_m"], "heading_rad": r["heading_aligned_rmse_rad"]})
    pos = np.array([r["position_m"] for r in runs], dtype=np.float64)
    head = np.array([r["heading_rad"] for r in runs], dtype=np.float64)
    ratio = float(pos.max() / sm["position_rmse_m"])
    return {
        "robot": robot,
        "smoother": {"position_m": sm["position_rmse_m"], "heading_rad": sm["heading_rmse_rad"]},
        "isam2": None if isam is None else {"position_m": isam["position_rmse_m"], "heading_rad": isam["heading_rmse_rad"]},
        "seeds": runs,
        "position_median_m": float(np.median(pos)),
        "position_worst_m": float(pos.max()),
        "position_worst_ratio": ratio,
        "heading_median_rad": float(np.median(head)),
        "heading_worst_rad": float(head.max()),
        "met": bool(ratio <= TARGET_POSITION_RATIO and head.max() < TARGET_HEADING_RAD),
        "wall_time_s": time.perf_counter() - t0,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m clients.real_data_sweep", description=__doc__.split("\n\n")[0])
    p.add_argument("--import", dest="kwargs", default="{}", help="import_mrclam keyword arguments as JSON (default {})")
    p.add_argument("--particles", type=int, default=100)
    p.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 (default 3)")
    p.add_argument("--robots", default="1,2,3,4,5")
    p.add_argument("--estimator", default="sofastslam")
    p.add_argument("--datasets", default=None, help="folder holding utias_mrclam_dataset6/ (default ../shared/datasets)")
    a = p.parse_args(argv)
    kwargs = json.loads(a.kwargs)
    if not isinstance(kwargs, dict):
        raise ValueError(f"--import: expected a JSON object of import_mrclam keyword arguments, got {a.kwargs!r}")
    root = Path(a.datasets) if a.datasets else default_datasets()
    met = 0
    robots = [int(r) for r in a.robots.split(",")]
    for robot in robots:
        r = sweep_robot(root / "utias_mrclam_dataset6", robot, kwargs, a.particles, list(range(a.seeds)), a.estimator)
        met += r["met"]
        print(f"robot {robot}: smoother {r['smoother']['position_m']:.3f} m / {r['smoother']['heading_rad']:.3f} rad; "
              f"position median {r['position_median_m']:.3f} worst {r['position_worst_m']:.3f} m "
              f"({r['position_worst_ratio']:.2f}x); heading median {r['heading_median_rad']:.3f} worst "
              f"{r['heading_worst_rad']:.3f} rad: {'met' if r['met'] else 'missed'}", flush=True)
    print(f"met on {met} of {len(robots)} robots: {kwargs}, M = {a.particles}, {a.seeds} seeds")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
