"""Statistics of a sweep (pure functions: rows in, numbers out).

Mean with a two-sided 95 % Student-t interval (:func:`mean_ci`), paired differences over seeds with
their t interval and a Wilcoxon signed-rank p-value (:func:`paired_difference`), the verdicts on the
paper's claims (:func:`claim_verdict`, :func:`trend_verdict`) and :func:`summarize`, which gives the
numbers behind the report's tables and plots (docs/design.md, section "Experiments").
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats

from clients.experiments.plan import ESTIMATORS, Row
from clients.experiments.tasks import finite_or_nan

__all__ = [
    "Interval",
    "PairedDifference",
    "HOLDS",
    "CONTRADICTED",
    "INCONCLUSIVE",
    "COMPARISONS",
    "mean_ci",
    "paired_difference",
    "claim_verdict",
    "combine_verdicts",
    "trend_verdict",
    "column_values",
    "summarize",
]


@dataclass(frozen=True)
class Interval:
    """Sample mean with a two-sided Student-t confidence interval (NaN bounds when n < 2)."""

    mean: float
    lo: float
    hi: float
    n: int
    std: float
    median: float

    def fmt(self, digits: int = 2) -> str:
        if self.n == 0:
            return "n/a"
        if not math.isfinite(self.lo):
            return f"{self.mean:.{digits}f}"
        return f"{self.mean:.{digits}f} [{self.lo:.{digits}f}, {self.hi:.{digits}f}]"


def mean_ci(values: ArrayLike, confidence: float = 0.95) -> Interval:
    """Mean and ``confidence`` t-interval of the finite values: ``mean -+ t_{n-1} s / sqrt(n)``."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    x = np.asarray(values, dtype=np.float64).ravel()
    x = x[np.isfinite(x)]
    n = int(x.size)
    if n == 0:
        nan = float("nan")
        return Interval(nan, nan, nan, 0, nan, nan)
    m = float(np.mean(x))
    med = float(np.median(x))
    if n < 2:
        return Interval(m, float("nan"), float("nan"), 1, float("nan"), med)
    s = float(np.std(x, ddof=1))
    h = float(stats.t.ppf(0.5 * (1.0 + confidence), n - 1)) * s / math.sqrt(n)
    return Interval(m, m - h, m + h, n, s, med)


@dataclass(frozen=True)
class PairedDifference:
    """``a - b`` over the pairs where both are finite: t-interval and Wilcoxon signed-rank p-value."""

    diff: Interval
    p_wilcoxon: float
    n_pairs: int
    wins: int  # pairs with a < b

    def fmt(self, digits: int = 2) -> str:
        p = "n/a" if not math.isfinite(self.p_wilcoxon) else f"{self.p_wilcoxon:.2g}"
        return f"{self.diff.fmt(digits)} (p={p})"


def paired_difference(a: ArrayLike, b: ArrayLike, confidence: float = 0.95) -> PairedDifference:
    """Paired ``a - b`` (same seeds, same order); pairs with a non-finite member are left out."""
    x = np.asarray(a, dtype=np.float64).ravel()
    y = np.asarray(b, dtype=np.float64).ravel()
    if x.shape != y.shape:
        raise ValueError(f"paired samples must have equal length, got {x.size} and {y.size}")
    ok = np.isfinite(x) & np.isfinite(y)
    d = x[ok] - y[ok]
    p = float("nan")
    if d.size >= 2 and np.any(d != 0):
        p = float(stats.wilcoxon(d).pvalue)
    return PairedDifference(mean_ci(d, confidence), p, int(d.size), int(np.sum(d < 0)))


HOLDS = "holds"
CONTRADICTED = "contradicted"
INCONCLUSIVE = "inconclusive"


def claim_verdict(diff: PairedDifference) -> str:
    """Verdict on "a < b" from a paired ``a - b``: holds if the CI lies below 0, contradicted if above."""
    d = diff.diff
    if d.n < 2 or not math.isfinite(d.hi):
        return INCONCLUSIVE
    if d.hi < 0.0:
        return HOLDS
    if d.lo > 0.0:
        return CONTRADICTED
    return INCONCLUSIVE


def combine_verdicts(verdicts: Iterable[str]) -> str:
    """All hold -> holds; any contradicted -> contradicted; else inconclusive."""
    v = list(verdicts)
    if v and all(x == HOLDS for x in v):
        return HOLDS
    if any(x == CONTRADICTED for x in v):
        return CONTRADICTED
    return INCONCLUSIVE


def trend_verdict(gap_low: ArrayLike, gap_high: ArrayLike, confidence: float = 0.95) -> tuple[str, PairedDifference]:
    """Does a (positive = better) gap grow? Paired ``gap_high - gap_low`` over seeds; holds if its CI is above 0."""
    d = paired_difference(gap_high, gap_low, confidence)
    if d.diff.n < 2 or not math.isfinite(d.diff.lo):
        return INCONCLUSIVE, d
    if d.diff.lo > 0.0:
        return HOLDS, d
    if d.diff.hi < 0.0:
        return CONTRADICTED, d
    return INCONCLUSIVE, d


def column_values(rows: Iterable[Row], key: str) -> NDArray[np.float64]:
    return np.array([finite_or_nan(r.get(key)) for r in rows], dtype=np.float64)


def _by_seed(rows: Iterable[Row], key: str) -> dict[int, float]:
    return {int(r["seed"]): finite_or_nan(r.get(key)) for r in rows}


def _paired(rows_a: list[Row], rows_b: list[Row], key: str) -> PairedDifference:
    a, b = _by_seed(rows_a, key), _by_seed(rows_b, key)
    seeds = sorted(set(a) & set(b))
    return paired_difference([a[s] for s in seeds], [b[s] for s in seeds])


COMPARISONS: tuple[tuple[str, str], ...] = (("sofastslam", "fastslam2"), ("sofastslam", "ufastslam"))


def summarize(rows: list[Row], estimators: Iterable[str] | None = None) -> dict[str, Any]:
    """Statistics of an experiment's rows (any experiment; settings in first-seen order).

    Returns ``{"settings": [...], "claims": {...}}`` where each setting has per-estimator RMSE and
    time intervals and run counts, the references' intervals, paired RMSE and time differences
    SOFastSLAM - FastSLAM 2.0 / - UFastSLAM and the per-setting verdicts.
    """
    names: list[str] = []
    for r in rows:
        if r["setting"] not in names:
            names.append(r["setting"])
    ests = list(estimators) if estimators is not None else [e for e in ESTIMATORS if any(r["estimator"] == e for r in rows)]
    ests += sorted({r["estimator"] for r in rows} - set(ests))
    out_settings = []
    for name in names:
        srows = [r for r in rows if r["setting"] == name]
        first = srows[0]
        per: dict[str, Any] = {}
        for e in ests:
            er = [r for r in srows if r["estimator"] == e]
            if not er:
                continue
            per[e] = {
                "runs": len(er),
                "ok": sum(r["status"] == "ok" for r in er),
                "diverged": sum(r["status"] == "diverged" for r in er),
                "failed": sum(r["status"] == "failed" for r in er),
                "position_rmse_m": mean_ci(column_values(er, "position_rmse_m")),
                "final_position_error_m": mean_ci(column_values(er, "final_position_error_m")),
                "heading_rmse_rad": mean_ci(column_values(er, "heading_rmse_rad")),
                "nees_pose_mean": mean_ci(column_values(er, "nees_pose_mean")),
                "wall_time_s": mean_ci(column_values(er, "wall_time_s")),
                "time_per_step_ms": mean_ci(column_values(er, "time_per_step_ms")),
            }
        seeds_rows = {int(r["seed"]): r for r in srows}.values()
        refs = {
            "smoother_position_rmse_m": mean_ci(column_values(seeds_rows, "smoother_position_rmse_m")),
            "causal_position_rmse_m": mean_ci(column_values(seeds_rows, "causal_position_rmse_m")),
        }
        diffs: dict[str, Any] = {}
        for a, b in COMPARISONS:
            ra = [r for r in srows if r["estimator"] == a]
            rb = [r for r in srows if r["estimator"] == b]
            if not ra or not rb:
                continue
            rmse = _paired(ra, rb, "position_rmse_m")
            wall = _paired(ra, rb, "wall_time_s")
            diffs[f"{a}-{b}"] = {
                "position_rmse_m": rmse,
                "rmse_verdict": claim_verdict(rmse),
                "wall_time_s": wall,
                "time_verdict": claim_verdict(wall),
            }
        out_settings.append(
            {
                "setting": name,
                "particles": int(first["particles"]),
                "sigma_r_m": float(first["sigma_r_m"]),
                "sigma_b_deg": float(first["sigma_b_deg"]),
                "estimators": per,
                "references": refs,
                "differences": diffs,
                "more_accurate": combine_verdicts(d["rmse_verdict"] for d in diffs.values()) if diffs else INCONCLUSIVE,
                "fastest": combine_verdicts(d["time_verdict"] for d in diffs.values()) if diffs else INCONCLUSIVE,
            }
        )
    claims: dict[str, Any] = {
        "more_accurate_every_setting": combine_verdicts(s["more_accurate"] for s in out_settings),
        "fastest_every_setting": combine_verdicts(s["fastest"] for s in out_settings),
    }
    # does the lead (b - SOFastSLAM, positive = SOFastSLAM better) grow from the first to the last setting?
    if len(out_settings) >= 2:
        lo, hi = names[0], names[-1]
        for a, b in COMPARISONS:
            gl = _gap_by_seed(rows, lo, a, b)
            gh = _gap_by_seed(rows, hi, a, b)
            seeds = sorted(set(gl) & set(gh))
            if not seeds:
                continue
            verdict, d = trend_verdict([gl[s] for s in seeds], [gh[s] for s in seeds])
            means = [
                -s["differences"][f"{a}-{b}"]["position_rmse_m"].diff.mean
                for s in out_settings
                if f"{a}-{b}" in s["differences"]
            ]
            rho = float(stats.spearmanr(np.arange(len(means)), means).statistic) if len(means) >= 3 else float("nan")
            claims[f"gap_grows_{b}"] = {"verdict": verdict, "gap_change": d, "from": lo, "to": hi,
                                        "mean_gaps": means, "spearman_rho": rho}  # fmt: skip
    return {"settings": out_settings, "estimators": ests, "claims": claims}


def _gap_by_seed(rows: list[Row], setting: str, a: str, b: str) -> dict[int, float]:
    ra = _by_seed((r for r in rows if r["setting"] == setting and r["estimator"] == a), "position_rmse_m")
    rb = _by_seed((r for r in rows if r["setting"] == setting and r["estimator"] == b), "position_rmse_m")
    return {s: rb[s] - ra[s] for s in set(ra) & set(rb) if math.isfinite(rb[s] - ra[s])}
