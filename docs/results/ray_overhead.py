"""The paper's noise experiment on the local process pool and on a local Ray instance: Ray's overhead.

Usage (from the repository root; the machine's other work distorts wall times, so run it alone,
or under ``nice`` on a shared machine and say so):

    nice -n 10 .venv/bin/python docs/results/ray_overhead.py --runs 5 [--jobs 2] [--json out.json]

Runs the same sweep (the paper's five noise levels, all four estimators, M = 100, two loops, seeds
1..RUNS, the references included) back to back, by default in this order (``--order``):

1. ``pool``: ``ProcessPoolBackend(jobs)``, what ``sofastslam experiment noise`` runs by default;
2. ``ray-same-work``: a local Ray instance of ``jobs`` CPUs, each task simulating its own log as a pool
   worker does (``RayBackend(share_logs=False)``): Ray's own overhead, the same work;
3. ``ray``: what ``sofastslam experiment noise --ray`` runs: each log simulated once, sent to its
   tasks as a Ray object (less work than the pool: one simulation per seed and level, not five).

and prints, for each, the seconds to start (Ray's instance; the pool starts its workers inside the
sweep) and of the sweep, and the ratio to the pool; then checks that the three gave the same rows
(wall times aside). Run it from a checkout nobody edits while it runs, after a warm-up (numba compiles the
kernels on first use and again after any change to them; whichever backend comes first would pay for it).
docs/results/ray_overhead.md quotes its output.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from typing import Any

TIMES = {"wall_time_s", "time_per_step_ms", "reference_time_s"}


def _strip(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k not in TIMES} for r in rows]


def _same(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> bool:
    def eq(x: Any, y: Any) -> bool:
        return x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y))

    return len(a) == len(b) and all(r.keys() == s.keys() and all(eq(r[k], s[k]) for k in r) for r, s in zip(a, b))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=5, help="seeds per noise level (the paper's experiment: 30)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="pool workers = Ray CPUs (default: the cores)")
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")
    p.add_argument("--order", default="pool,ray-same-work,ray",
                   help="the backends, in order, comma-separated; one may repeat, e.g. pool,ray-same-work,ray,pool "
                        "to see the machine's drift (default %(default)s)")  # fmt: skip
    args = p.parse_args(argv)

    from clients.experiments.backends import ProcessPoolBackend
    from clients.experiments.plan import noise_experiment
    from clients.experiments.ray_backend import RayBackend
    from clients.experiments.runner import run_experiment

    exp = noise_experiment(runs=args.runs)
    runs = len(exp.settings) * len(exp.estimators) * len(exp.seeds)
    print(f"noise experiment: {runs} runs + {len(exp.settings) * len(exp.seeds)} references, jobs {args.jobs}, "
          f"load average {os.getloadavg()}", flush=True)  # fmt: skip
    out: dict[str, Any] = {"runs": runs, "jobs": args.jobs, "cpu_count": os.cpu_count(), "results": {}}
    rows: dict[str, list[dict[str, Any]]] = {}
    order = [x.strip() for x in args.order.split(",") if x.strip()]
    bad = sorted(set(order) - {"pool", "ray-same-work", "ray"})
    if bad or "pool" not in order:
        p.error(f"--order: expected pool, ray-same-work and ray (pool at least once), got {args.order!r}")
    for i, name in enumerate(order):
        label = name if order.index(name) == i else f"{name}#{order[:i + 1].count(name)}"
        t0 = time.perf_counter()
        if name == "pool":
            backend: Any = ProcessPoolBackend(args.jobs)
        else:
            backend = RayBackend(num_cpus=args.jobs, share_logs=(name == "ray"))
            backend.connect()
        t1 = time.perf_counter()
        load0 = os.getloadavg()[0]
        try:
            rows[label] = _strip(run_experiment(exp, backend=backend, progress_stream=open(os.devnull, "w")))
        finally:
            close = getattr(backend, "close", None)
            if close is not None:
                close()
        t2 = time.perf_counter()
        res = {"start_s": t1 - t0, "sweep_s": t2 - t1, "total_s": t2 - t0, "load_before": load0,
               "load_after": os.getloadavg()[0]}  # fmt: skip
        out["results"][label] = res
        base = out["results"]["pool"]["total_s"]
        print(f"{label:>15}: start {res['start_s']:6.1f} s, sweep {res['sweep_s']:7.1f} s, total {res['total_s']:7.1f} s "
              f"({res['total_s'] / base:.3f} x the pool; load {load0:.1f} -> {res['load_after']:.1f})", flush=True)  # fmt: skip
    same = all(_same(rows[n], rows["pool"]) for n in rows)
    out["same_rows"] = same
    print(f"same rows on every backend (wall times aside): {same}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
