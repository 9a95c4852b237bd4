import sys, time
import numpy as np
from clients.experiments.plan import Scenario
from clients.experiments.tasks import simulate_log
from clients.experiments.pareto import parse_variant
from estimators.base import FilterConfig, make_estimator
from estimators.runner import run_sequence, truth_positions_at
from service.scoring import estimator_rng
s = int(sys.argv[1])
seq = simulate_log(Scenario(0.1, 1.0), s)
truth = truth_positions_at(seq, seq.control_stamps_ns)
for sp in sys.argv[2:]:
    spec, m = sp.rsplit("@", 1)
    name, opts = parse_variant(spec)
    est = make_estimator(name, FilterConfig.from_sequence(seq, particles=int(m), options=opts), estimator_rng(s))
    times = []
    if hasattr(est, "_smooth"):
        orig = est._smooth
        def wrapped():
            times.append(est.__dict__["_t"]); orig()
        est._smooth = wrapped
    c0 = time.process_time()
    run = run_sequence(est, seq)
    cpu = time.process_time() - c0
    err = np.linalg.norm(run.mean_poses[:, :2] - truth, axis=1)
    n = len(err); seg = np.array_split(err, 10)
    print(sp, "rmse %.3f cpu %.2f" % (np.sqrt(np.mean(err**2)), cpu), "T=%.0fs" % (n*0.025))
    print("  seg rmse", [round(float(np.sqrt(np.mean(x**2))), 2) for x in seg])
    print("  smooth at", [round(t) for t in times])
