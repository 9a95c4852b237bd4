"""How much of the run-to-run spread is the filter's own randomness? (evidence for docs/results/README.md)

One simulated log (default scenario, measurement noise 0.1 m / 1 deg, data seed 1), each estimator
run with estimator seeds 1..N (``sofastslam run --seed s`` on the same log), against the spread over
data seeds in docs/results/noise (same estimator seed = data seed). If the spread on one log is as
large as across logs, the ranking of estimators in any single run (or a handful) is mostly chance.
Run: ``.venv/bin/python docs/results/filter_randomness.py [N]``.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from clients.cmd_run import run_and_score
from clients.experiments import mean_ci, read_rows
from clients.simulator import SimConfig, simulate

ESTIMATORS = ("fastslam2", "ufastslam", "sofastslam")


def main(n: int) -> None:
    _, seq = simulate(SimConfig(seed=1, sigma_r_m=0.1, sigma_b_rad=math.radians(1.0), sigma_g_rad=math.radians(3.0)))
    rows = read_rows(Path(__file__).resolve().parent / "noise" / "runs.csv")
    print(f"| estimator | one log, {n} estimator seeds: mean [95 % CI], sd, min-max | {n} logs (noise/, 0.1 m, 1 deg): mean, sd |")
    print("|---|---|---|")
    for est in ESTIMATORS:
        v = np.array([run_and_score(seq, est, 100, s)["position_rmse_m"] for s in range(1, n + 1)])
        across = np.array([r["position_rmse_m"] for r in rows if r["estimator"] == est and r["setting"] == "0.1 m, 1 deg"])
        iv, ia = mean_ci(v), mean_ci(across)
        print(f"| {est} | {iv.fmt()}, sd {iv.std:.2f}, {v.min():.2f}-{v.max():.2f} | {ia.mean:.2f}, sd {ia.std:.2f} |", flush=True)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 30)
