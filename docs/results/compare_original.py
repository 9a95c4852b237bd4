"""Our FastSLAM 2.0 (and 1.0) against the original MATLAB code's figures (docs/simulator.md).

The original figures: GNU Octave 7.3, the same map, two loops, control noise (0.3 m/s, 3 deg),
N_eff threshold 0.75 M, weighted-mean estimate, 5 seeds per setting. Ours: docs/results/noise and
docs/results/particles (30 seeds); our times from docs/results/timing (one job). Prints a markdown table with both, and Welch's t-test p-value
of the difference of the means (the original's mean and std over its 5 seeds), and the smallest
difference of the means that this comparison detects with 80 % power (:func:`detectable_difference`):
with 5 original runs, "no significant difference" means "consistent with", not "the same".
Run: ``.venv/bin/python docs/results/compare_original.py``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy import stats

from clients.experiments import read_rows

HERE = Path(__file__).resolve().parent

#: (algorithm, M, sigma_r, sigma_b_deg) -> (mean, std, median, wall time per run in Octave [s]); n = 5 seeds.
ORIGINAL = {
    ("fastslam2", 100, 0.1, 1.0): (4.61, 1.71, 3.75, 357.0),
    ("fastslam1", 100, 0.1, 1.0): (8.92, 5.91, 7.00, 269.0),
    ("fastslam2", 100, 0.2, 1.0): (6.38, 2.14, 6.45, 310.0),
    ("fastslam2", 100, 0.2, 2.0): (6.11, 2.02, 5.38, 307.0),
    ("fastslam2", 100, 0.3, 3.0): (7.85, 3.95, 7.78, 296.0),
    ("fastslam2", 100, 0.4, 5.0): (7.50, 1.70, 7.86, 298.0),
    ("fastslam2", 50, 0.2, 2.0): (5.63, 1.58, 5.93, 143.0),
    ("fastslam2", 20, 0.2, 2.0): (9.06, 4.15, 9.56, 60.0),
    ("fastslam2", 10, 0.2, 2.0): (7.79, 4.04, 6.05, 31.0),
    ("fastslam2", 5, 0.2, 2.0): (7.67, 1.97, 6.98, 18.0),
}
N_ORIGINAL = 5


def welch_p(m1: float, s1: float, n1: int, m2: float, s2: float, n2: int) -> float:
    return float(stats.ttest_ind_from_stats(m1, s1, n1, m2, s2, n2, equal_var=False).pvalue)


def detectable_difference(s1: float, n1: int, s2: float, n2: int, alpha: float = 0.05, power: float = 0.8) -> tuple[float, float]:
    """The smallest true difference of two means that Welch's two-sided test at ``alpha`` detects with ``power``,
    given the two samples' standard deviations and sizes: ``(exact, normal)``. ``exact`` solves the power of the
    test statistic's noncentral t distribution (Welch-Satterthwaite degrees of freedom) for the noncentrality;
    ``normal`` is the usual approximation ``(z_{1-alpha/2} + z_{power}) * SE``."""
    from scipy.optimize import brentq

    v1, v2 = s1 * s1 / n1, s2 * s2 / n2
    se = math.sqrt(v1 + v2)
    df = (v1 + v2) ** 2 / (v1 * v1 / (n1 - 1) + v2 * v2 / (n2 - 1))
    t_crit = float(stats.t.ppf(1 - alpha / 2, df))

    def shortfall(delta: float) -> float:
        nc = delta / se
        lower = float(np.nan_to_num(stats.nct.cdf(-t_crit, df, nc)))  # far out scipy's tail underflows to NaN
        return float(stats.nct.sf(t_crit, df, nc)) + lower - power

    exact = brentq(shortfall, 1e-9, 12 * se)  # power(12 SE) > 0.99 at df >= 4
    normal = (float(stats.norm.ppf(1 - alpha / 2)) + float(stats.norm.ppf(power))) * se
    return exact, normal


def main() -> None:
    rows = []
    for sub in ("noise", "particles"):
        p = HERE / sub / "runs.csv"
        if p.exists():
            rows += read_rows(p)
    timing = read_rows(HERE / "timing" / "runs.csv") if (HERE / "timing" / "runs.csv").exists() else []
    print("| algorithm | M | σ_r, σ_b | original: mean ± std (median), 5 seeds | ours: mean ± std (median), n | Welch p "
          "| detectable at 80 % power: Welch t (normal approx.) | time/run: original (Octave) / ours (timing/, 0.2 m, 2°, one job) |")
    print("|---|---|---|---|---|---|---|---|")
    for (alg, m, sr, sb), (om, osd, omed, ot) in ORIGINAL.items():
        sel = [r for r in rows if r["estimator"] == alg and r["particles"] == m
               and math.isclose(r["sigma_r_m"], sr) and math.isclose(r["sigma_b_deg"], sb)]  # fmt: skip
        # the M = 100, (0.2, 2) cell is in both experiments with the same seeds: count it once
        by_seed = {r["seed"]: r for r in sel}
        v = np.array([r["position_rmse_m"] for r in by_seed.values()], dtype=float)
        v = v[np.isfinite(v)]
        t = np.array([r["wall_time_s"] for r in timing if r["estimator"] == alg and r["particles"] == m], dtype=float)
        if v.size < 2:
            continue
        mean, sd, med = float(v.mean()), float(v.std(ddof=1)), float(np.median(v))
        p = welch_p(om, osd, N_ORIGINAL, mean, sd, v.size)
        exact, normal = detectable_difference(osd, N_ORIGINAL, sd, v.size)
        name = {"fastslam1": "FastSLAM 1.0", "fastslam2": "FastSLAM 2.0"}[alg]
        print(f"| {name} | {m} | {sr:g} m, {sb:g}° | {om:.2f} ± {osd:.2f} ({omed:.2f}) | {mean:.2f} ± {sd:.2f} ({med:.2f}), "
              f"{v.size} | {p:.2f} | {exact:.1f} m ({normal:.1f} m) | {ot:.0f} s / " + (f"{np.mean(t):.2f} s |" if t.size else "- |"))  # fmt: skip


if __name__ == "__main__":
    main()
