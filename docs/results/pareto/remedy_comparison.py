"""The quick comparison of the remedies (docs/pareto.md, "Choosing the remedy"): position RMSE (eq. 39) and
process CPU of estimators and variants on the paper's world (0.1 m, 1 deg), the same logs and seeds.

    .venv/bin/python docs/results/pareto/remedy_comparison.py "sofastslam;sofastslam-rm:lag=4" 100 1,2,3,4,5,6

prints ``seed M spec rmse cpu seconds`` per run (remedy_comparison.txt holds the published lines).
"""

import sys

from clients.experiments.pareto_tasks import run_estimator
from clients.experiments.plan import Scenario
from clients.experiments.tasks import simulate_log

sc = Scenario(0.1, 1.0)
specs = sys.argv[1].split(";")
ms = [int(x) for x in sys.argv[2].split(",")]
seeds = [int(x) for x in sys.argv[3].split(",")]
for s in seeds:
    seq = simulate_log(sc, s)
    for m in ms:
        for spec in specs:
            r = run_estimator(seq, spec, m, s)
            print(s, m, spec, round(r["position_rmse_m"], 3), "cpu", round(r["cpu_time_s"], 2), flush=True)
