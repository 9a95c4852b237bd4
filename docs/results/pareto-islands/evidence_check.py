"""Equal-weight against evidence-weighted island averages, 8 logs of the paper's world (docs/pareto.md "Islands").

For each log and setting (K islands of m particles) one `sofastslam-islands` run (filter seed = log seed);
after every control the equal average (the estimator's mean_pose) is recorded by run_sequence, and the
average weighted by each island's running evidence (islands' ``log_evidence``, Verge et al.'s island
weights) is recorded beside it. Prints mean position RMSE (eq. 39) of both against causal iSAM2.
Run: .venv/bin/python docs/results/pareto-islands/evidence_check.py
"""

from __future__ import annotations

import numpy as np

from clients.experiments.pareto_tasks import _errors, _truth_pairs, run_reference
from clients.experiments.plan import Scenario
from clients.experiments.tasks import simulate_log
from estimators.base import FilterConfig
from estimators.islands import SOFastSLAMIslands
from estimators.runner import run_sequence

SETTINGS = ((16, 30), (32, 10), (8, 100))


def main() -> None:
    isam, eq, ev, top = [], {s: [] for s in SETTINGS}, {s: [] for s in SETTINGS}, {s: [] for s in SETTINGS}
    eqe: dict[tuple[int, int], list[float]] = {s: [] for s in SETTINGS}
    for seed in range(1, 9):
        seq = simulate_log(Scenario(0.1, 1.0), seed)
        isam.append(run_reference(seq, "causal-isam2")["position_rmse_m"])
        for k, m in SETTINGS:
            est = SOFastSLAMIslands(FilterConfig.from_sequence(seq, particles=k * m, options={"islands": k}),
                                    np.random.default_rng(seed))  # fmt: skip
            weighted: list[np.ndarray] = []

            def hook(e: int, est: SOFastSLAMIslands = est, out: list[np.ndarray] = weighted) -> None:
                w = est.island_weights()
                means = np.stack([isl.mean_pose() for isl in est.islands])
                out.append(w @ means[:, :2])

            run = run_sequence(est, seq, on_epoch=hook, warmup=False)
            eq[(k, m)].append(_errors(*_truth_pairs(seq, run.mean_poses, seq.control_stamps_ns))["position_rmse_m"])
            # the weighted average at the epochs (positions only: eq. 39 is a position RMSE)
            ep = np.zeros((seq.n_epochs, 3))
            ep[:, :2] = np.stack(weighted)
            stamps = seq.epoch_stamps_ns
            ev[(k, m)].append(_errors(*_truth_pairs(seq, ep, stamps))["position_rmse_m"])
            eqe[(k, m)].append(_errors(*_truth_pairs(seq, run.epoch_estimates, stamps))["position_rmse_m"])
            top[(k, m)].append(float(est.island_weights().max()))
        print(f"log {seed}: iSAM2 {isam[-1]:.2f}; " + "; ".join(
            f"K={k} m={m}: equal {eq[(k, m)][-1]:.2f} evidence {ev[(k, m)][-1]:.2f}" for k, m in SETTINGS), flush=True)
    i = np.mean(isam)
    print(f"\niSAM2 mean RMSE {i:.2f} m (8 logs)")
    print("| K | m per island | equal average, every control (m) | / iSAM2 | equal, at epochs | evidence-weighted, at epochs | / iSAM2 | mean final top island weight |")
    print("|---|---|---|---|---|---|---|---|")
    for s in SETTINGS:
        a, c, b = np.mean(eq[s]), np.mean(eqe[s]), np.mean(ev[s])
        print(f"| {s[0]} | {s[1]} | {a:.2f} | {a / i:.2f}x | {c:.2f} | {b:.2f} | {b / i:.2f}x | {np.mean(top[s]):.2f} |")


if __name__ == "__main__":
    main()
