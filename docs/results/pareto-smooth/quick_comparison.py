"""Quick comparison (docs/pareto.md, "Lineage smoothing"). Usage: quick_comparison.py SEEDS SPEC@M ... e.g. 1,2,3 sofastslam-smooth:period_s=10@100.
Quick comparison: causal iSAM2 and SOFastSLAM variants on the same logs, CPU as the pareto tasks measure it."""
import sys, time
import numpy as np
from clients.experiments.plan import Scenario
from clients.experiments.tasks import simulate_log
from clients.experiments.pareto_tasks import run_reference, _errors, _truth_pairs
from clients.experiments.pareto import parse_variant
from estimators.base import FilterConfig, make_estimator
from estimators.runner import run_sequence, warm_up
from service.scoring import estimator_rng
seeds = [int(s) for s in sys.argv[1].split(",")]
specs = sys.argv[2:]
res = {}
for s in seeds:
    seq = simulate_log(Scenario(0.1, 1.0), s)
    r = run_reference(seq, "causal-isam2")
    res.setdefault("isam2", []).append((r["position_rmse_m"], r["cpu_time_s"]))
    print(s, "causal-isam2", round(r["position_rmse_m"], 3), "cpu", round(r["cpu_time_s"], 2), flush=True)
    for sp in specs:
        spec, m = sp.rsplit("@", 1)
        name, opts = parse_variant(spec)
        cfg = FilterConfig.from_sequence(seq, particles=int(m), **({"options": opts} if opts else {}))
        est = make_estimator(name, cfg, estimator_rng(s))
        warm_up(est, seq)
        c0 = time.process_time()
        run = run_sequence(est, seq, warmup=False)
        cpu = time.process_time() - c0
        e = _errors(*_truth_pairs(seq, run.mean_poses, seq.control_stamps_ns))
        info = est.smoothing_info() if hasattr(est, "smoothing_info") else {}
        res.setdefault(sp, []).append((e["position_rmse_m"], cpu))
        print(s, sp, round(e["position_rmse_m"], 3), "cpu", round(cpu, 2),
              {k: (round(v, 3) if isinstance(v, float) else v) for k, v in info.items() if k in ("smoothings", "cpu_s", "iterations", "not_converged")}, flush=True)
iso = np.array(res["isam2"])
print("mean over seeds", seeds)
for k, v in res.items():
    v = np.array(v)
    print(f"{k:50s} rmse {v[:,0].mean():.3f} x{v[:,0].mean()/iso[:,0].mean():.3f}  cpu {v[:,1].mean():.3f} x{v[:,1].mean()/iso[:,1].mean():.3f}")
