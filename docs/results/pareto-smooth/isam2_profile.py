import sys, numpy as np
from clients.experiments.plan import Scenario
from clients.experiments.tasks import simulate_log
from reference.smoother import causal_reference
from estimators.runner import truth_positions_at
s = int(sys.argv[1])
seq = simulate_log(Scenario(0.1, 1.0), s)
ca = causal_reference(seq, pose_covs=False)
t = truth_positions_at(seq, ca.keyframe_stamps_ns)
err = np.linalg.norm(ca.poses[:, :2] - t, axis=1)
print("isam2 rmse %.3f" % np.sqrt(np.mean(err**2)), "keyframes", len(err))
print("  seg rmse", [round(float(np.sqrt(np.mean(x**2))), 2) for x in np.array_split(err, 10)])
