from clients.experiments.plan import Scenario
from clients.experiments.tasks import simulate_log
from clients.experiments.pareto_tasks import run_estimator, run_reference
for s in range(1, 7):
    seq = simulate_log(Scenario(0.1, 1.0), s)
    r = run_reference(seq, "causal-isam2")
    print(s, 0, "causal-isam2", round(r["position_rmse_m"], 3), "cpu", round(r["cpu_time_s"], 2), flush=True)
    for m in (1000, 3000):
        r = run_estimator(seq, "sofastslam", m, s)
        print(s, m, "sofastslam", round(r["position_rmse_m"], 3), "cpu", round(r["cpu_time_s"], 2), flush=True)
