import sys, numpy as np
from clients.experiments.plan import Scenario
from clients.experiments.tasks import simulate_log
from clients.experiments.pareto_tasks import run_reference
from estimators.base import FilterConfig, make_estimator
from estimators.runner import run_sequence, truth_positions_at
s = int(sys.argv[1])
seq = simulate_log(Scenario(0.1, 1.0), s)
est = make_estimator("sofastslam-smooth", FilterConfig.from_sequence(seq, particles=100, options={"gap_s": 1, "min_interval_s": 20}), np.random.default_rng(s))
run_sequence(est, seq)
# one more smoothing at the end over the whole log
est._smooth()
sol = est.__dict__["_sol"]
# epoch stamps of the epochs with observations
stamps = [seq.epoch_stamps_ns[e] for e in range(seq.n_epochs) if len(seq.epoch(e)[0])]
t = truth_positions_at(seq, np.array(stamps))
err = np.linalg.norm(sol[1:, :2] - t, axis=1)
print("my batch solution rmse over epochs %.3f" % np.sqrt(np.nanmean(err**2)), len(err))
print("gtsam smoother", run_reference(seq, "gtsam-smoother")["position_rmse_m"])
