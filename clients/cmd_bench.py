"""``sofastslam bench``: wall time, real-time factor and peak memory of each estimator.

Each (estimator, M) runs in a fresh subprocess over the default two-loop scenario (Bailey's
simulator, 17,382 controls = 434.55 s of simulated time): the worker simulates the scenario,
warms the kernels up on a short prefix (compile time, reported separately; numba caches it on
disk), then times ``run_sequence`` alone. Real-time factor = simulated duration / wall time.
CPU time (``time.process_time`` of the worker over the timed run) is printed next to wall time and
used for the ratios: it is robust to other load on the machine. Memory: the worker's peak resident
set size (``resource.getrusage``) and the growth of that peak during the timed run (the run's own working set beyond interpreter + libraries + kernels).

``--time-update equivariant|per-particle|both`` selects the time update of the estimators that
have one shared between particles (SOFastSLAM, FastSLAM 2.0; docs/equivariant.md); with ``both``
each such (estimator, M) runs with both and the ratios equivariant / per-particle and SOFastSLAM /
FastSLAM 2.0 are printed after the table. ``--paired-seeds N`` instead runs SOFastSLAM with both
updates on N paired seeds (scenario and estimator seed s = 0..N-1) and prints the mean RMSE
difference with its 95 % t confidence interval (issue 17 test (d)).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import resource
import subprocess
import sys
import time
from typing import Any

from clients.cli_inputs import named, require_controls, require_file

__all__ = ["register", "run", "bench_one", "check_log"]

log = logging.getLogger(__name__)

DEFAULT_PARTICLES = (10, 100, 1000)


def _maxrss_mib() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 1024.0 if sys.platform != "darwin" else r / (1024.0 * 1024.0)


TIME_UPDATE_CHOICES = ("equivariant", "per-particle", "both")


def has_time_update(estimator: str) -> bool:
    """Whether ``estimator`` takes ``options["time_update"]`` (its time update is shared between particles)."""
    from estimators.base import estimator_class

    return hasattr(estimator_class(estimator), "time_update_info")


def bench_one(
    estimator: str, particles: int, seed: int = 0, loops: int = 2, log_path: str | None = None,
    time_update: str | None = None,
) -> dict[str, Any]:
    """Time one run in this process (the subprocess worker calls this); ``time_update`` None: the default."""
    import numpy as np

    from estimators.base import FilterConfig, make_estimator
    from estimators.runner import position_rmse, run_sequence, warm_up

    if log_path:
        from service.mcaplog import read_sequence

        seq = read_sequence(log_path)
    else:
        from clients.simulator import SimConfig, simulate

        seq = simulate(SimConfig(loops=loops, seed=seed))[1]
    options = {} if time_update is None else {"time_update": time_update}
    cfg = FilterConfig.from_sequence(seq, particles=particles, options=options)
    est = make_estimator(estimator, cfg, np.random.default_rng(seed))
    compile_s = warm_up(est, seq)
    rss0 = _maxrss_mib()
    cpu0 = time.process_time()
    res = run_sequence(est, seq, warmup=False)
    cpu = time.process_time() - cpu0
    rss1 = _maxrss_mib()
    try:
        rmse, final = position_rmse(res.mean_poses, seq)
    except ValueError:
        rmse, final = float("nan"), float("nan")
    dur = seq.duration_s()
    return {
        "estimator": estimator,
        "particles": int(particles),
        "seed": int(seed),
        "n_controls": seq.n_controls,
        "n_epochs": seq.n_epochs,
        "simulated_s": dur,
        "wall_time_s": res.wall_time_s,
        "cpu_time_s": cpu,
        "compile_time_s": compile_s,
        "real_time_factor": dur / res.wall_time_s if res.wall_time_s > 0 else float("inf"),
        "us_per_control": 1e6 * res.wall_time_s / max(seq.n_controls, 1),
        "peak_rss_mib": rss1,
        "run_peak_growth_mib": max(rss1 - rss0, 0.0),
        "position_rmse_m": rmse,
        "final_position_error_m": final,
        "time_update": est.time_update_info() if hasattr(est, "time_update_info") else None,
    }


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="time every estimator over the default two-loop scenario at M = 10, 100, 1000")
    p.add_argument("--estimators", default=None, help="comma-separated names (default: all registered)")
    p.add_argument("--particles", "-M", default=",".join(map(str, DEFAULT_PARTICLES)),
                   help="comma-separated particle counts (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="scenario and estimator seed (default %(default)s)")
    p.add_argument("--loops", type=int, default=2, help="loops of the simulated scenario (default %(default)s)")
    p.add_argument("--log", default=None, help="bench over this MCAP log instead of the simulated scenario")
    p.add_argument("--repeat", type=int, default=1, help="runs per setting; the one with the least CPU time is reported (default 1)")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds per run before it is abandoned")
    p.add_argument("--time-update", choices=TIME_UPDATE_CHOICES, default="equivariant",
                   help="time update of SOFastSLAM and FastSLAM 2.0 (docs/equivariant.md); 'both' runs each and "
                        "prints the ratios (default %(default)s)")
    p.add_argument("--paired-seeds", type=int, default=0, metavar="N",
                   help="instead of timing: SOFastSLAM RMSE of both time updates on N paired seeds at the first M, "
                        "mean difference and its 95%% CI")
    p.add_argument("--json", action="store_true", help="print a JSON list instead of a table")
    p.set_defaults(func=run)


def check_log(path: str) -> None:
    """Refuse ``--log FILE`` before any worker starts, in one line naming it and what was expected
    (``clients/cli_inputs.py``): not a file, not a readable MCAP log, or a log without controls."""
    from service.mcaplog import LogError, read_sequence

    require_file(path)
    try:
        seq = read_sequence(path)
    except LogError as exc:
        raise named(path, exc) from None
    require_controls(path, seq, "to bench an estimator on")


def _worker(spec: dict[str, Any], timeout: float) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "clients.cmd_bench", json.dumps(spec)]
    env = dict(os.environ)
    t0 = time.perf_counter()
    try:
        cp = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {**spec, "error": f"timed out after {timeout:.0f} s"}
    if cp.returncode != 0:
        tail = (cp.stderr or "").strip().splitlines()[-1:] or ["?"]
        return {**spec, "error": f"worker failed ({cp.returncode}): {tail[0]}"}
    out = json.loads(cp.stdout.strip().splitlines()[-1])
    out["process_s"] = time.perf_counter() - t0
    return out


def run(args: argparse.Namespace) -> int:
    from estimators.base import estimator_names

    names = estimator_names() if not args.estimators else [s.strip() for s in args.estimators.split(",") if s.strip()]
    for n in names:
        if n not in estimator_names():
            raise ValueError(f"unknown estimator {n!r}; expected one of {estimator_names()}")
    try:
        ms = [int(s) for s in str(args.particles).split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"--particles must be comma-separated integers, got {args.particles!r}") from None
    if not ms or min(ms) < 1:
        raise ValueError("--particles needs positive integers")
    if args.repeat < 1:
        raise ValueError("--repeat must be >= 1")
    if args.log is not None:
        check_log(args.log)
    if args.paired_seeds:
        return paired_rmse(args.paired_seeds, ms[0], args.loops, args.json)
    rows: list[dict[str, Any]] = []
    if not args.json:
        print(f"{'estimator':<11} {'M':>5} {'update':<12} {'wall s':>8} {'cpu s':>8} {'us/ctl':>8} {'RTF':>7} {'compile s':>9} "
              f"{'peak MiB':>9} {'run MiB':>8} {'RMSE m':>7}", flush=True)
    updates = ["equivariant", "per-particle"] if args.time_update == "both" else [args.time_update]
    for n, m, tu in ((n, m, tu) for n in names for m in ms for tu in (updates if has_time_update(n) else [None])):
        spec = {"estimator": n, "particles": m, "seed": args.seed, "loops": args.loops, "log_path": args.log,
                "time_update": tu}
        label = tu or "-"
        best: dict[str, Any] | None = None
        for _ in range(args.repeat):
            r = _worker(spec, args.timeout)
            if "error" in r:
                best = r
                break
            if best is None or r["wall_time_s"] < best["wall_time_s"]:
                best = r
        assert best is not None
        rows.append(best)
        if args.json:
            continue
        if "error" in best:
            print(f"{n:<11} {m:>5} {label:<12} {best['error']}", flush=True)
        else:
            print(f"{n:<11} {m:>5} {label:<12} {best['wall_time_s']:>8.3f} {best['cpu_time_s']:>8.3f} {best['us_per_control']:>8.1f} "
                  f"{best['real_time_factor']:>7.0f} {best['compile_time_s']:>9.2f} {best['peak_rss_mib']:>9.0f} "
                  f"{best['run_peak_growth_mib']:>8.1f} {best['position_rmse_m']:>7.2f}", flush=True)
    if args.json:
        print(json.dumps(rows))
    else:
        for line in ratio_lines(rows):
            print(line)
    return 0 if all("error" not in r for r in rows) else 1


def ratio_lines(rows: list[dict[str, Any]]) -> list[str]:
    """CPU-time ratios of a bench (robust to other load on the machine, unlike wall time): equivariant /
    per-particle per (estimator, M), SOFastSLAM / FastSLAM 2.0 per M and time update."""
    t = {(r["estimator"], r["particles"], r.get("time_update_requested")): r["cpu_time_s"] for r in rows if "error" not in r}
    out = []
    for (n, m, tu), w in sorted(t.items(), key=lambda kv: (kv[0][0], kv[0][1], str(kv[0][2]))):
        if tu == "equivariant" and (n, m, "per-particle") in t:
            out.append(f"ratio {n} M={m}: equivariant / per-particle = {w / t[(n, m, 'per-particle')]:.2f}")
    for (n, m, tu), w in sorted(t.items(), key=lambda kv: (kv[0][1], str(kv[0][2]))):
        if n == "sofastslam" and ("fastslam2", m, tu) in t:
            out.append(f"ratio M={m} ({tu}): sofastslam / fastslam2 = {w / t[('fastslam2', m, tu)]:.2f}")
    return out


def paired_rmse(n_seeds: int, particles: int, loops: int, as_json: bool) -> int:
    """SOFastSLAM position RMSE (eq. 39) with both time updates on paired seeds; mean difference and 95 % CI."""
    import numpy as np
    from scipy import stats

    from clients.simulator import SimConfig, simulate
    from estimators.base import FilterConfig, make_estimator
    from estimators.runner import position_rmse, run_sequence

    if n_seeds < 2:
        raise ValueError(f"--paired-seeds needs at least 2 seeds, got {n_seeds}")
    rmse = np.zeros((n_seeds, 2))
    for s in range(n_seeds):
        seq = simulate(SimConfig(loops=loops, seed=s))[1]
        for j, tu in enumerate(("equivariant", "per-particle")):
            cfg = FilterConfig.from_sequence(seq, particles=particles, options={"time_update": tu})
            res = run_sequence(make_estimator("sofastslam", cfg, np.random.default_rng(s)), seq, warmup=s == 0)
            rmse[s, j] = position_rmse(res.mean_poses, seq)[0]
        if not as_json:
            print(f"seed {s:>3}: RMSE equivariant {rmse[s, 0]:.4f} m, per-particle {rmse[s, 1]:.4f} m", flush=True)
    d = rmse[:, 0] - rmse[:, 1]
    mean, sd = float(d.mean()), float(d.std(ddof=1))
    half = float(stats.t.ppf(0.975, n_seeds - 1)) * sd / np.sqrt(n_seeds)
    p = float(stats.ttest_rel(rmse[:, 0], rmse[:, 1]).pvalue) if sd > 0 else 1.0
    out = {
        "seeds": n_seeds, "particles": particles, "loops": loops,
        "rmse_equivariant_mean_m": float(rmse[:, 0].mean()), "rmse_per_particle_mean_m": float(rmse[:, 1].mean()),
        "difference_mean_m": mean, "difference_sd_m": sd, "ci95_m": [mean - half, mean + half], "paired_t_p": p,
    }  # fmt: skip
    if as_json:
        print(json.dumps(out))
    else:
        print(f"mean RMSE: equivariant {out['rmse_equivariant_mean_m']:.4f} m, per-particle "
              f"{out['rmse_per_particle_mean_m']:.4f} m; difference {mean:+.4f} m, 95% CI "
              f"[{mean - half:+.4f}, {mean + half:+.4f}] m, paired t p = {p:.3f}")
    return 0


if __name__ == "__main__":  # the subprocess worker: one JSON spec in, one JSON result line out
    logging.basicConfig(level=logging.WARNING)
    s = json.loads(sys.argv[1])
    r = bench_one(s["estimator"], int(s["particles"]), int(s["seed"]), int(s["loops"]), s.get("log_path"), s.get("time_update"))
    r["time_update_requested"] = s.get("time_update")
    print(json.dumps(r))
