"""Per-call cost of an estimator's ``estimate()`` (the map the live service publishes every 0.5 s)
against the reference implementation it replaced (``estimators/estimate_reference.py``).

``python -m clients.bench_estimate [--estimator sofastslam] [-M 100,1000] [--loops 10] [--every 2]
[--path-history 10000] [--cold] [--json]``: runs the estimator over Bailey's simulated loops; every
``--every`` epochs (an epoch is 0.225 s of data: 2 epochs ~ the service's 0.5 s map period) it times
one ``estimate()`` and one ``estimate_reference()`` on the same state, in alternating order, checks
that both give the same arrays (bit for bit), and prints the mean and median time per call of each
and their ratio. ``--cold`` reads a 96 MiB buffer before each timed call, so that the particle
history is out of the CPU caches, as in a service with many robots (docs/live-performance.md).
Timings are noisy on a shared machine: compare the ratio of one run, not seconds across runs.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from typing import Any

__all__ = ["bench", "main"]

_FIELDS = ("pose", "pose_cov", "landmark_ids", "landmarks", "landmark_covs", "path", "path_stamps_index", "nis")


def _same(a: Any, b: Any) -> bool:
    import numpy as np

    return a.n_eff == b.n_eff and a.particles == b.particles and all(
        np.array_equal(getattr(a, f), getattr(b, f)) and getattr(a, f).shape == getattr(b, f).shape for f in _FIELDS
    )


def bench(estimator: str, particles: int, loops: int, every: int, path_history: int, cold: bool,
          seed: int = 0) -> dict[str, Any]:
    """Time ``estimate()`` and the reference every ``every`` epochs of one run; figures in microseconds."""
    import numpy as np

    from clients.simulator import SimConfig, simulate
    from estimators.base import FilterConfig, make_estimator
    from estimators.estimate_reference import estimate_reference
    from estimators.runner import run_sequence

    _, seq = simulate(SimConfig(seed=seed, loops=loops))
    cfg = FilterConfig.from_sequence(seq, particles=particles, path_history_max=path_history)
    est = make_estimator(estimator, cfg, np.random.default_rng(seed))
    junk = np.ones(96 * 2**20 // 8) if cold else None
    new_us: list[float] = []
    ref_us: list[float] = []
    mismatches = 0

    def timed(f: Any) -> tuple[Any, float]:
        if junk is not None:
            junk.sum()  # evict the caches
        t0 = time.perf_counter()
        out = f()
        return out, (time.perf_counter() - t0) * 1e6

    def on_epoch(e: int, est_: Any) -> None:
        nonlocal mismatches
        if e % every:
            return
        if (e // every) % 2:
            a, ta = timed(est_.estimate)
            b, tb = timed(lambda: estimate_reference(est_))
        else:
            b, tb = timed(lambda: estimate_reference(est_))
            a, ta = timed(est_.estimate)
        new_us.append(ta)
        ref_us.append(tb)
        mismatches += not _same(a, b)

    warm = make_estimator(estimator, cfg, np.random.default_rng(seed))  # compile (or load) every kernel first
    run_sequence(warm, seq, warmup=False, on_epoch=lambda e, x: x.estimate() if e < 3 else None)
    estimate_reference(warm)
    run_sequence(est, seq, warmup=False, on_epoch=on_epoch)
    n_hist = est.ps.n_hist
    return {
        "estimator": estimator, "particles": particles, "epochs": seq.n_epochs, "calls": len(new_us),
        "path_rows_at_end": n_hist, "cold": cold, "mismatches": mismatches,
        "estimate_mean_us": statistics.fmean(new_us), "estimate_median_us": statistics.median(new_us),
        "reference_mean_us": statistics.fmean(ref_us), "reference_median_us": statistics.median(ref_us),
        "ratio_mean": statistics.fmean(ref_us) / statistics.fmean(new_us),
        "ratio_median": statistics.median(ref_us) / statistics.median(new_us),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m clients.bench_estimate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--estimator", default="sofastslam", help="estimator name (default %(default)s)")
    ap.add_argument("-M", "--particles", default="100,1000", help="particle counts, comma-separated (default %(default)s)")
    ap.add_argument("--loops", type=int, default=10, help="loops of the simulated run (default %(default)s)")
    ap.add_argument("--every", type=int, default=2, help="epochs between two timed calls (default %(default)s)")
    ap.add_argument("--path-history", type=int, default=10_000,
                    help="path rows kept (the service's default %(default)s; 0 = all)")
    ap.add_argument("--cold", action="store_true", help="evict the CPU caches before each timed call")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args(argv)
    try:
        ms = [int(x) for x in args.particles.split(",") if x.strip()]
    except ValueError:
        ap.error(f"-M: expected comma-separated integers, got {args.particles!r}")
    if not ms or min(ms) < 1 or args.every < 1 or args.loops < 1:
        ap.error("-M, --every and --loops: expected positive integers")
    rows = [bench(args.estimator, m, args.loops, args.every, args.path_history, args.cold) for m in ms]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0 if all(r["mismatches"] == 0 for r in rows) else 1
    print(f"estimate() per call vs the reference ({'cold' if args.cold else 'warm'} caches; microseconds)")
    print(f"{'estimator':<12} {'M':>5} {'calls':>6} {'path rows':>9} {'new mean':>9} {'new med':>8} "
          f"{'ref mean':>9} {'ref med':>8} {'ratio mean':>10} {'ratio med':>9} {'equal':>6}")
    for r in rows:
        print(f"{r['estimator']:<12} {r['particles']:>5} {r['calls']:>6} {r['path_rows_at_end']:>9} "
              f"{r['estimate_mean_us']:>9.1f} {r['estimate_median_us']:>8.1f} {r['reference_mean_us']:>9.1f} "
              f"{r['reference_median_us']:>8.1f} {r['ratio_mean']:>9.2f}x {r['ratio_median']:>8.2f}x "
              f"{'yes' if r['mismatches'] == 0 else 'NO'}")
    return 0 if all(r["mismatches"] == 0 for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
