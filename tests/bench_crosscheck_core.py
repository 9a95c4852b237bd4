"""Figures behind the cross-check's verdict thresholds and its cost (docs/crosscheck.md).

    nice -n 10 .venv/bin/python tests/bench_crosscheck_core.py [--seeds 0 1 2] [--every 60] [--timing]

Simulates the paper's world (two loops, 434.55 s), runs the filter once per case like a session
(``service.crosscheck_inputs.run_filter_track``), feeds the causal reference
(``reference.isam_stream.IsamStream``) and checks every ``--every`` seconds of stream time
(``service.crosscheck.check_prefix`` on the prefix ending at the last epoch before it, with the stream's
snapshot as the iSAM2 pass). Cases: ``healthy`` (seeded), ``noise/10`` (the filter's and the log's
control noise ten times too small, the data noisy as declared before), ``heading+0.3`` (every particle's
heading turned 0.3 or 0.6 rad at 200 s). Prints one line per check; ``--timing`` times one check on the 60 s,
300 s and full prefixes with the iSAM2 pass run by the check itself (as ``check_recording`` does).
Not a test: a command that prints figures (the machine may be shared; quote ratios of one run).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _crosscheck_core import checks_over_run, heading_offset  # noqa: E402

from clients.simulator import SimConfig, simulate  # noqa: E402
from service.crosscheck import check_prefix, prefix_sequence  # noqa: E402
from service.crosscheck_inputs import run_filter_track  # noqa: E402


def _line(case: str, seed: int, rep) -> str:  # noqa: ANN001
    r = rep.filter_vs_smoother_recent
    w = rep.filter_vs_smoother
    c = rep.filter_vs_reference_recent
    return (
        f"{case:12s} seed {seed} t={rep.stamp_ns * 1e-9:6.1f}s {rep.verdict:10s} "
        f"recent: nees {r.nees_mean if r.nees_mean is not None else float('nan'):8.3g} "
        f"pos {r.position_rmse_m:7.3f} m head {r.heading_rmse_rad:6.3f} rad | "
        f"window: nees {w.nees_mean:8.3g} pos {w.position_rmse_m:7.3f} lm {w.landmark_rmse_m or float('nan'):6.3f} | "
        f"vs iSAM2 recent: nees {c.nees_mean if c.nees_mean is not None else float('nan'):8.3g} "
        f"pos {c.position_rmse_m:6.3f} head {c.heading_rmse_rad:6.3f} final {c.final_position_error_m:6.3f} m "
        f"{c.final_heading_error_rad:6.3f} rad | "
        f"chi2 {rep.smoother_chi2_ratio:6.3f} dof {rep.smoother_dof} extent {rep.map_extent_m:5.1f} m | "
        f"smoother vs truth {rep.smoother_vs_truth.position_rmse_m:6.3f} m | {rep.duration_s:5.2f} s"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--every", type=float, default=60.0)
    ap.add_argument("--particles", type=int, default=100)
    ap.add_argument("--timing", action="store_true")
    ap.add_argument("--cases", nargs="+", default=["healthy", "noise/10", "heading+0.3", "heading+0.6"])
    a = ap.parse_args()
    for seed in a.seeds:
        _cfg, seq = simulate(SimConfig(seed=seed))
        for case in a.cases:
            s, perturb = seq, None
            if case == "noise/10":
                s = dataclasses.replace(seq, control_noise=seq.control_noise / 10.0)
            elif case.startswith("heading+"):
                perturb = heading_offset(s, 200.0, float(case.split("+")[1]))
            for rep in checks_over_run(s, a.every, "sofastslam", a.particles, seed, perturb):
                print(_line(case, seed, rep), flush=True)
    if a.timing:
        _cfg, seq = simulate(SimConfig(seed=0))
        for t_s in (60.0, 300.0, seq.duration_s()):
            p = prefix_sequence(seq, int(t_s * 1e9))
            track, final = run_filter_track(p, "sofastslam", a.particles, 0)
            t0 = time.perf_counter()
            rep = check_prefix(p, track, robot_id="sim", final=final)
            wall = time.perf_counter() - t0
            print(f"timing: prefix {t_s:6.1f} s ({p.n_controls} controls, {p.n_epochs} epochs, "
                  f"{rep.smoother_keyframes} keyframes): check {wall:.2f} s wall, {rep.cpu_s:.2f} s CPU", flush=True)
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(main())
