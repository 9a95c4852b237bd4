import sys, numpy as np
from clients.experiments.plan import Scenario
from clients.experiments.tasks import simulate_log
from clients.experiments.pareto import parse_variant
from reference.smoother import causal_reference
from estimators.base import FilterConfig, make_estimator
from estimators.runner import run_sequence, truth_positions_at
s = int(sys.argv[1]); spec = sys.argv[2]
seq = simulate_log(Scenario(0.1, 1.0), s)
ca = causal_reference(seq, pose_covs=False)
name, opts = parse_variant(spec)
est = make_estimator(name, FilterConfig.from_sequence(seq, particles=100, options=opts), np.random.default_rng(s))
sm_epochs = []; sols = []
cnt = [0]
def on_epoch(e, est_):
    n = est_.smoothing_info()["smoothings"]
    if n != cnt[0]:
        sm_epochs.append(e); cnt[0] = n
        sols.append(est_.__dict__["_sol"][-1].copy())
run = run_sequence(est, seq, on_epoch=on_epoch)
ts = seq.epoch_stamps_ns
fe = np.linalg.norm(run.epoch_estimates[:, :2] - truth_positions_at(seq, ts), axis=1)
d = dict(zip(ca.keyframe_stamps_ns.tolist(), np.linalg.norm(ca.poses[:, :2] - truth_positions_at(seq, ca.keyframe_stamps_ns), axis=1)))
ie = np.array([d.get(int(t), np.nan) for t in ts])
ok = np.isfinite(ie) & np.isfinite(fe)
print("epochs", len(ts), "matched", ok.sum(), "filter %.3f isam %.3f" % (np.sqrt(np.mean(fe[ok]**2)), np.sqrt(np.mean(ie[ok]**2))))
# error vs epochs since the last smoothing: reconstruct smoothing epochs from est info is hard; use period of 25 epochs

since = np.full(len(ts), 10**6)
last = -10**6
j = 0
for e in range(len(ts)):
    if j < len(sm_epochs) and sm_epochs[j] == e:
        last = e; j += 1
    since[e] = e - last
for lo, hi in ((0, 0), (1, 3), (4, 10), (11, 25), (26, 100), (101, 10**7)):
    k = ok & (since >= lo) & (since <= hi)
    if k.any():
        print(f"since {lo}-{hi}: n={k.sum()} filter {np.sqrt(np.mean(fe[k]**2)):.3f} isam {np.sqrt(np.mean(ie[k]**2)):.3f}")

tr = truth_positions_at(seq, ts)
for e, x in list(zip(sm_epochs, sols))[::6]:
    print(e, "sol err %.3f filter %.3f isam %.3f" % (np.hypot(*(x[:2]-tr[e])), fe[e], ie[e]), "sol-isam %.3f" % np.hypot(*(x[:2] - ca.poses[list(ca.keyframe_stamps_ns).index(ts[e]), :2])))
