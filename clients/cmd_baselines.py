"""``sofastslam baselines``: our FastSLAM 1.0 / 2.0 against the original MATLAB code's figures.

Runs the baselines over seeds of the default scenario (Bailey's simulator, two loops, M = 100,
sigma_r = 0.1 m, sigma_b = 1 deg) and compares the position-RMSE distributions with the
original code's runs under GNU Octave (``docs/simulator.md``, "The original code's figures"):

- FastSLAM 2.0: 4.61 +- 1.71 m, median 3.75 [3.31, 7.44];
- FastSLAM 1.0: 8.92 +- 5.91 m, median 7.00 [3.32, 18.82] (2 of its 5 runs lost every weight to
  underflow at the loop closure; without them 6.48 +- 2.94 m).

Five runs with known min, median, max, mean and sample std determine the other two values, so the
original runs are reconstructed exactly (:data:`ORIGINAL_RUNS`; FastSLAM 1.0's underflow runs are
6.35 and 18.82, the only pair that reproduces "6.48 +- 2.94" without them). The comparison is a
two-sided Mann-Whitney U test of our runs against those five (``consistent`` when p >= alpha)
plus whether our median lies within the original's range.

Seeds: simulator seed ``s``; the estimator's Generator is ``numpy.random.default_rng([s, 1])``,
a stream independent of the simulator's ``default_rng(s)``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import stats

from clients.simulator import SimConfig, simulate
from estimators.base import FilterConfig, make_estimator
from estimators.runner import position_rmse, run_sequence

__all__ = ["ORIGINAL", "ORIGINAL_RUNS", "reconstruct_runs", "BaselineResult", "run_baselines", "compare", "register"]

log = logging.getLogger(__name__)

#: The original code's summary figures (mean, sample std, median, min, max), default noise, M = 100, two loops.
ORIGINAL: dict[str, dict[str, float]] = {
    "fastslam2": {"mean": 4.61, "std": 1.71, "median": 3.75, "min": 3.31, "max": 7.44, "wall_s": 357.0},
    "fastslam1": {"mean": 8.92, "std": 5.91, "median": 7.00, "min": 3.32, "max": 18.82, "wall_s": 269.0},
}


def reconstruct_runs(mean: float, std: float, median: float, lo: float, hi: float, n: int = 5) -> np.ndarray:
    """The 5 sorted values with the given min, median, max, mean and sample std (the 2nd and 4th solve a quadratic)."""
    if n != 5:
        raise ValueError("only n = 5 is determined by these five statistics")
    s = n * mean - lo - median - hi  # a2 + a4
    q = (n - 1) * std**2 + n * mean**2 - lo**2 - median**2 - hi**2  # a2^2 + a4^2
    p = 0.5 * (s * s - q)  # a2 * a4
    disc = max(s * s - 4.0 * p, 0.0)
    a2, a4 = 0.5 * (s - math.sqrt(disc)), 0.5 * (s + math.sqrt(disc))
    return np.array([lo, a2, median, a4, hi])


#: The original runs, reconstructed from the figures (rounded to 0.01 m).
ORIGINAL_RUNS: dict[str, np.ndarray] = {
    k: np.round(reconstruct_runs(v["mean"], v["std"], v["median"], v["min"], v["max"]), 2) for k, v in ORIGINAL.items()
}


@dataclass
class BaselineResult:
    """Per-seed RMSE and wall time of each estimator."""

    seeds: list[int]
    particles: int
    loops: int
    rmse: dict[str, list[float]] = field(default_factory=dict)
    wall_s: dict[str, list[float]] = field(default_factory=dict)


def run_baselines(
    seeds: list[int],
    particles: int = 100,
    loops: int = 2,
    estimators: tuple[str, ...] = ("fastslam2", "fastslam1"),
    progress: bool = False,
) -> BaselineResult:
    """Run each estimator once per seed on the default scenario; position RMSE (paper eq. 39) and wall time."""
    res = BaselineResult(seeds=list(seeds), particles=particles, loops=loops)
    for name in estimators:
        res.rmse[name] = []
        res.wall_s[name] = []
    for i, s in enumerate(seeds):
        _, seq = simulate(SimConfig(seed=s, loops=loops))
        for name in estimators:
            cfg = FilterConfig.from_sequence(seq, particles=particles)
            est = make_estimator(name, cfg, np.random.default_rng([s, 1]))
            out = run_sequence(est, seq, warmup=(i == 0))
            rmse = position_rmse(out.mean_poses, seq)[0]
            res.rmse[name].append(rmse)
            res.wall_s[name].append(out.wall_time_s)
            if progress:
                print(f"seed {s:4d}  {name:10s}  RMSE {rmse:6.2f} m  wall {out.wall_time_s:5.2f} s", flush=True)
    return res


def compare(res: BaselineResult, alpha: float = 0.05) -> dict[str, dict[str, Any]]:
    """Summary statistics of ours next to the original's, with the Mann-Whitney U test."""
    out: dict[str, dict[str, Any]] = {}
    for name, values in res.rmse.items():
        v = np.asarray(values, dtype=float)
        ours = {
            "n": int(v.size),
            "mean": float(v.mean()),
            "std": float(v.std(ddof=1)) if v.size > 1 else float("nan"),
            "median": float(np.median(v)),
            "min": float(v.min()),
            "max": float(v.max()),
            "wall_s_median": float(np.median(res.wall_s[name])),
        }
        entry: dict[str, Any] = {"ours": ours}
        if name in ORIGINAL and res.particles == 100 and res.loops == 2:
            orig = ORIGINAL_RUNS[name]
            p = float(stats.mannwhitneyu(v, orig, alternative="two-sided").pvalue)
            entry["original"] = dict(ORIGINAL[name], runs=orig.tolist())
            entry["mannwhitney_p"] = p
            entry["median_in_original_range"] = bool(ORIGINAL[name]["min"] <= ours["median"] <= ORIGINAL[name]["max"])
            entry["consistent"] = bool(p >= alpha and entry["median_in_original_range"])
        out[name] = entry
    return out


def _print(summary: dict[str, dict[str, Any]]) -> None:
    for name, e in summary.items():
        o = e["ours"]
        print(
            f"{name:10s} ours (n={o['n']}): {o['mean']:.2f} +- {o['std']:.2f} m, median {o['median']:.2f} "
            f"[{o['min']:.2f}, {o['max']:.2f}], wall {o['wall_s_median']:.2f} s/run"
        )
        if "original" in e:
            g = e["original"]
            print(
                f"{'':10s} original (n=5): {g['mean']:.2f} +- {g['std']:.2f} m, median {g['median']:.2f} "
                f"[{g['min']:.2f}, {g['max']:.2f}], wall {g['wall_s']:.0f} s/run; runs {g['runs']}"
            )
            verdict = "consistent" if e["consistent"] else "NOT consistent"
            print(f"{'':10s} Mann-Whitney p = {e['mannwhitney_p']:.3f}; {verdict}")


def _cmd(args: argparse.Namespace) -> int:
    if args.seeds < 1 or args.particles < 1 or args.loops < 1:
        raise ValueError("--seeds, --particles and --loops must be >= 1")
    names = tuple(n.strip() for n in args.estimators.split(",") if n.strip())
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    t0 = time.perf_counter()
    res = run_baselines(seeds, args.particles, args.loops, names, progress=not args.json)
    summary = compare(res, alpha=args.alpha)
    if args.json:
        print(json.dumps({"seeds": seeds, "particles": args.particles, "loops": args.loops,
                          "rmse": res.rmse, "wall_s": res.wall_s, "summary": summary}))
    else:
        _print(summary)
        print(f"total {time.perf_counter() - t0:.1f} s")
    ok = all(e.get("consistent", True) for e in summary.values())
    return 0 if ok else 1


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "baselines",
        help="FastSLAM 1.0/2.0 over seeds of the default scenario vs the original code's RMSE figures",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    p.add_argument("--seeds", type=int, default=10, help="number of seeds (default %(default)s)")
    p.add_argument("--first-seed", type=int, default=0, help="first simulator seed (default %(default)s)")
    p.add_argument("--particles", type=int, default=100, help="particles M (default %(default)s, the original's)")
    p.add_argument("--loops", type=int, default=2, help="loops (default %(default)s, the original's)")
    p.add_argument("--estimators", default="fastslam2,fastslam1", help="comma-separated (default %(default)s)")
    p.add_argument("--alpha", type=float, default=0.05, help="Mann-Whitney level (default %(default)s)")
    p.add_argument("--json", action="store_true", help="one JSON object instead of the table")
    p.set_defaults(func=_cmd)
