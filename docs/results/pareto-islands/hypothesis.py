"""Issue 13 part 3, the hypothesis first: does averaging K independent SOFastSLAM filters approach iSAM2?

On the paper's world (Scenario(0.1, 1.0), 2 loops; log seeds 1..N_LOGS) every log is filtered by 16 SOFastSLAM
runs (N_FILTERS) with filter seeds 1000*s + j at M in {30, 100}; the mean poses (after every control) of the
first K runs are averaged (positions: arithmetic mean, headings: circular mean, estimators.angles) and
scored with the paper's eq. 39 as `experiment pareto` scores a run (clients/experiments/pareto_tasks.py).
Causal iSAM2 on the same logs as the pareto tasks run it. Prints one table row per (M, K).
Run: .venv/bin/python docs/results/pareto-islands/hypothesis.py [N_LOGS [M,M,... [N_FILTERS]]]
(defaults 8, 30,100, 16: hypothesis_m30_m100.txt; 8 10,30 32: hypothesis_m10_m30_k32.txt)
"""

from __future__ import annotations

import sys
import time

import numpy as np

from clients.experiments.pareto_tasks import _errors, _truth_pairs, run_reference
from clients.experiments.plan import Scenario
from clients.experiments.tasks import simulate_log
from estimators.angles import circular_mean
from estimators.base import FilterConfig, make_estimator
from estimators.runner import run_sequence

N_LOGS = int(sys.argv[1]) if len(sys.argv) > 1 else 8
MS = tuple(int(a) for a in sys.argv[2].split(",")) if len(sys.argv) > 2 else (30, 100)
N_FILTERS = int(sys.argv[3]) if len(sys.argv) > 3 else 16
KS = tuple(k for k in (1, 2, 4, 8, 16, 32, 64) if k <= N_FILTERS)


def average(poses: list[np.ndarray]) -> np.ndarray:
    a = np.stack(poses)  # (K, N, 3)
    out = a.mean(axis=0)
    out[:, 2] = circular_mean(a[:, :, 2], axis=0)
    return out


def main() -> None:
    rmse = {(m, k): [] for m in MS for k in KS}
    single_sd = {m: [] for m in MS}
    isam, isam_cpu, cpu = [], [], {m: [] for m in MS}
    for s in range(1, N_LOGS + 1):
        seq = simulate_log(Scenario(0.1, 1.0), s)
        r = run_reference(seq, "causal-isam2")
        isam.append(r["position_rmse_m"])
        isam_cpu.append(r["cpu_time_s"])
        for m in MS:
            cfg = FilterConfig.from_sequence(seq, particles=m)
            runs = []
            c0 = time.process_time()
            for j in range(N_FILTERS):
                est = make_estimator("sofastslam", cfg, np.random.default_rng(1000 * s + j))
                runs.append(run_sequence(est, seq).mean_poses)
            cpu[m].append((time.process_time() - c0) / N_FILTERS)
            singles = [_errors(*_truth_pairs(seq, p, seq.control_stamps_ns))["position_rmse_m"] for p in runs]
            single_sd[m].append(float(np.std(singles, ddof=1)))
            for k in KS:
                # K = 1: the mean over the 16 single runs (a less noisy figure than run 0 alone);
                # K > 1: the disjoint groups of K runs, averaged over the 16 / K groups
                vals = [_errors(*_truth_pairs(seq, average(runs[g:g + k]), seq.control_stamps_ns))["position_rmse_m"]
                        for g in range(0, N_FILTERS, k)]
                rmse[(m, k)].append(float(np.mean(vals)))
        print(f"log {s}: iSAM2 {isam[-1]:.2f} m; " + "; ".join(
            f"M={m}: K=1 {rmse[(m, 1)][-1]:.2f} K=16 {rmse[(m, 16)][-1]:.2f}" for m in MS), flush=True)
    i = np.asarray(isam)
    print(f"\ncausal iSAM2: mean RMSE {i.mean():.2f} m, CPU {np.mean(isam_cpu):.2f} s ({N_LOGS} logs)")
    print("| M | K | mean RMSE (m) | RMSE / iSAM2 (ratio of means) | mean of per-log ratios | single-run CPU (s) |")
    print("|---|---|---|---|---|---|")
    for m in MS:
        for k in KS:
            v = np.asarray(rmse[(m, k)])
            print(f"| {m} | {k} | {v.mean():.2f} | {v.mean() / i.mean():.2f}x | {np.mean(v / i):.2f}x | "
                  f"{np.mean(cpu[m]):.3f} |")
        print(f"| {m} | sd of single runs within a log (mean over logs) | {np.mean(single_sd[m]):.2f} | | | |")


if __name__ == "__main__":
    main()
