"""Paired regime sweep (audit of issue 3): python docs/results/regime_sweep.py OUT.jsonl --seeds 0-19 --M 10 [--sv 1 --sg 10 --sr 0.05 --sb 0.5 --dto 0.2 --loops 2 --map MAP --tag T]

One row per (sim seed, estimator): simulate(SimConfig(...)) then clients.cmd_run.run_and_score, i.e. what
`sofastslam simulate ... --seed S` followed by `sofastslam run --json --seed S` reports. Angles in degrees.
"""
import argparse, json, math, sys, time
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[2]))
import numpy as np
from clients.simulator import SimConfig, simulate, load_map
from clients.cmd_run import run_and_score
p = argparse.ArgumentParser()
p.add_argument("out"); p.add_argument("--seeds", default="0-19"); p.add_argument("--M", type=int, default=10)
p.add_argument("--est", default="fastslam1,fastslam2,sofastslam,ufastslam")
p.add_argument("--sv", type=float, default=0.3); p.add_argument("--sg", type=float, default=3.0)
p.add_argument("--sr", type=float, default=0.1); p.add_argument("--sb", type=float, default=1.0)
p.add_argument("--dto", type=float, default=0.2); p.add_argument("--loops", type=int, default=2)
p.add_argument("--tag", default="")
p.add_argument("--map", default=None); p.add_argument("--fov", type=float, default=180.0); p.add_argument("--range", type=float, default=30.0)
a = p.parse_args()
lo, hi = map(int, a.seeds.split("-"))
with open(a.out, "a") as f:
    for s in range(lo, hi + 1):
        cfg = SimConfig(seed=s, loops=a.loops, sigma_v_mps=a.sv, sigma_g_rad=math.radians(a.sg), sigma_r_m=a.sr,
                        sigma_b_rad=math.radians(a.sb), dt_observe_s=(8 * 0.025 if a.dto == 0.2 else a.dto), fov_rad=math.radians(a.fov), max_range_m=a.range, world=(load_map(a.map) if a.map else None))
        seq = simulate(cfg)[1]
        for e in a.est.split(","):
            t = time.time()
            r = run_and_score(seq, e, a.M, s)
            row = dict(tag=a.tag, seed=s, est=e, M=a.M, sv=a.sv, sg=a.sg, sr=a.sr, sb=a.sb, dto=a.dto, loops=a.loops, fov=a.fov, range=a.range, map=a.map,
                       rmse=r["position_rmse_m"], final=r["final_position_error_m"], nees=r["nees_pose_mean"], wall=r["wall_time_s"], total=time.time()-t)
            f.write(json.dumps(row) + "\n"); f.flush()
