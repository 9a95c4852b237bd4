"""The sweep's plots (matplotlib's object API: no pyplot state; matplotlib is imported per plot)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from clients.experiments.plan import LABELS, Row
from clients.experiments.stats import COMPARISONS, Interval, column_values

__all__ = ["write_plots"]

_COLORS = {"fastslam1": "#999999", "fastslam2": "#1f77b4", "ufastslam": "#ff7f0e", "sofastslam": "#2ca02c"}


def _err(iv: Interval) -> tuple[float, float]:
    if not math.isfinite(iv.lo):
        return 0.0, 0.0
    return iv.mean - iv.lo, iv.hi - iv.mean


def plot_rmse_bars(summary: Mapping[str, Any], path: Path, title: str) -> None:
    """Grouped bars per setting like the paper's Fig. 3, 95 % CI whiskers, references as markers."""
    from matplotlib.figure import Figure

    ests: list[str] = summary["estimators"]
    settings = summary["settings"]
    fig = Figure(figsize=(9, 4.8), layout="constrained")
    ax = fig.add_subplot()
    n = len(ests)
    width = 0.8 / max(n, 1)
    x = np.arange(len(settings))
    for i, e in enumerate(ests):
        ivs = [s["estimators"].get(e, {}).get("position_rmse_m") for s in settings]
        means = [iv.mean if iv else np.nan for iv in ivs]
        yerr = np.array([_err(iv) if iv else (0.0, 0.0) for iv in ivs]).T
        ax.bar(x + (i - (n - 1) / 2) * width, means, width, yerr=yerr, capsize=3,
               label=LABELS.get(e, e), color=_COLORS.get(e))  # fmt: skip
    for key, marker, label in (("smoother_position_rmse_m", "_", "GTSAM smoother"), ("causal_position_rmse_m", "x", "causal iSAM2")):
        ys = [s["references"][key].mean for s in settings]
        if np.any(np.isfinite(ys)):
            ax.plot(x, ys, linestyle="none", marker=marker, markersize=14, color="k", label=label)
    ax.set_xticks(x, [s["setting"] for s in settings])
    ax.set_xlabel("measurement noise (σ_r, σ_b)" if len({s["particles"] for s in settings}) == 1 else "setting")
    ax.set_ylabel("position RMSE (m), mean and 95 % CI")
    ax.set_ylim(bottom=0.0)
    ax.set_title(title)
    ax.legend(fontsize="small", ncol=2)
    ax.grid(axis="y", alpha=0.3)
    fig.savefig(path, dpi=120)


def plot_rmse_box(rows: list[Row], summary: Mapping[str, Any], path: Path, title: str) -> None:
    """Distribution of the per-seed RMSE (box and points): the spread is heavy-tailed."""
    from matplotlib.figure import Figure

    ests: list[str] = summary["estimators"]
    settings = [s["setting"] for s in summary["settings"]]
    fig = Figure(figsize=(9, 4.8), layout="constrained")
    ax = fig.add_subplot()
    n = len(ests)
    width = 0.8 / max(n, 1)
    for i, e in enumerate(ests):
        pos = np.arange(len(settings)) + (i - (n - 1) / 2) * width
        data = []
        for s in settings:
            v = column_values([r for r in rows if r["setting"] == s and r["estimator"] == e], "position_rmse_m")
            data.append(v[np.isfinite(v)])
        bp = ax.boxplot(data, positions=pos, widths=width * 0.8, patch_artist=True, showfliers=True,
                        flierprops={"markersize": 3}, medianprops={"color": "k"})  # fmt: skip
        for b in bp["boxes"]:
            b.set_facecolor(_COLORS.get(e, "#cccccc"))
            b.set_alpha(0.7)
        ax.plot([], [], color=_COLORS.get(e), linewidth=6, label=LABELS.get(e, e))
    ax.set_xticks(np.arange(len(settings)), settings)
    ax.set_yscale("log")
    ax.set_ylabel("position RMSE per seed (m, log)")
    ax.set_title(title)
    ax.legend(fontsize="small", ncol=2)
    ax.grid(axis="y", alpha=0.3, which="both")
    fig.savefig(path, dpi=120)


def plot_vs_m(summary: Mapping[str, Any], path: Path, key: str, ylabel: str, title: str, logy: bool = False,
              references: bool = False, rows: list[Row] | None = None) -> None:  # fmt: skip
    """``key`` against M (log axis): mean and 95 % CI band, or with ``rows`` the median and the
    min-max band over seeds (robust for wall times on a shared machine)."""
    from matplotlib.figure import Figure

    ests: list[str] = summary["estimators"]
    settings = summary["settings"]
    m = np.array([s["particles"] for s in settings], dtype=float)
    fig = Figure(figsize=(7, 4.5), layout="constrained")
    ax = fig.add_subplot()
    for e in ests:
        if rows is None:
            ivs = [s["estimators"].get(e, {}).get(key) for s in settings]
            mean = np.array([iv.mean if iv else np.nan for iv in ivs])
            lo = np.array([iv.lo if iv else np.nan for iv in ivs])
            hi = np.array([iv.hi if iv else np.nan for iv in ivs])
        else:
            vals = [column_values([r for r in rows if r["setting"] == s["setting"] and r["estimator"] == e], key) for s in settings]
            vals = [v[np.isfinite(v)] for v in vals]
            mean = np.array([np.median(v) if v.size else np.nan for v in vals])
            lo = np.array([v.min() if v.size else np.nan for v in vals])
            hi = np.array([v.max() if v.size else np.nan for v in vals])
        ax.plot(m, mean, marker="o", label=LABELS.get(e, e), color=_COLORS.get(e))
        ax.fill_between(m, lo, hi, alpha=0.2, color=_COLORS.get(e))
    if references:
        for k, style, label in (("smoother_position_rmse_m", "--", "GTSAM smoother"), ("causal_position_rmse_m", ":", "causal iSAM2")):
            ys = np.array([s["references"][k].mean for s in settings])
            if np.any(np.isfinite(ys)):
                ax.plot(m, ys, linestyle=style, color="k", label=label)
    ax.set_xscale("log")
    ax.set_xticks(m, [f"{int(v)}" for v in m])
    ax.set_xticks([], minor=True)
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel("particles M (log)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize="small")
    ax.grid(alpha=0.3, which="both")
    fig.savefig(path, dpi=120)


def plot_differences(summary: Mapping[str, Any], path: Path, key: str, unit: str, title: str) -> None:
    """Paired differences SOFastSLAM - FastSLAM 2.0 / - UFastSLAM per setting with 95 % CIs (below 0 = SOFastSLAM better)."""
    from matplotlib.figure import Figure

    settings = summary["settings"]
    fig = Figure(figsize=(8, 4.2), layout="constrained")
    ax = fig.add_subplot()
    x = np.arange(len(settings))
    for j, (a, b) in enumerate(COMPARISONS):
        k = f"{a}-{b}"
        ivs = [s["differences"][k][key].diff if k in s["differences"] else None for s in settings]
        means = [iv.mean if iv else np.nan for iv in ivs]
        yerr = np.array([_err(iv) if iv else (0.0, 0.0) for iv in ivs]).T
        ax.errorbar(x + (j - 0.5) * 0.2, means, yerr=yerr, fmt="o", capsize=4, color=_COLORS.get(b),
                    label=f"{LABELS[a]} − {LABELS[b]}")  # fmt: skip
    ax.axhline(0.0, color="k", linewidth=0.8)
    ax.set_xticks(x, [s["setting"] for s in settings])
    ax.set_ylabel(f"paired difference ({unit}), mean and 95 % CI")
    ax.set_title(title)
    ax.legend(fontsize="small")
    ax.grid(axis="y", alpha=0.3)
    fig.savefig(path, dpi=120)


def write_plots(out_dir: Path, rows: list[Row], summary: Mapping[str, Any], experiment: str) -> list[Path]:
    paths: list[Path] = []
    if experiment == "noise":
        p = out_dir / "rmse_bars.png"
        plot_rmse_bars(summary, p, "Position RMSE against measurement noise (cf. the paper's Fig. 3)")
        paths.append(p)
        p = out_dir / "rmse_box.png"
        plot_rmse_box(rows, summary, p, "Per-seed position RMSE against measurement noise")
        paths.append(p)
    if experiment in ("noise", "particles"):
        p = out_dir / "rmse_differences.png"
        plot_differences(summary, p, "position_rmse_m", "m", "Paired position-RMSE differences (below 0: SOFastSLAM more accurate)")
        paths.append(p)
    if experiment in ("particles", "timing"):
        if experiment == "particles":
            p = out_dir / "rmse_vs_m.png"
            plot_vs_m(summary, p, "position_rmse_m", "position RMSE (m), mean and 95 % CI",
                      "Position RMSE against the number of particles", references=True)  # fmt: skip
            paths.append(p)
        p = out_dir / "time_vs_m.png"
        plot_vs_m(summary, p, "wall_time_s", "wall time per run (s): median, band min-max",
                  "Run time against the number of particles", logy=True, rows=rows)  # fmt: skip
        paths.append(p)
        if experiment == "timing":
            p = out_dir / "time_differences.png"
            plot_differences(summary, p, "wall_time_s", "s", "Paired wall-time differences (below 0: SOFastSLAM faster)")
            paths.append(p)
        p = out_dir / "time_per_step_vs_m.png"
        plot_vs_m(summary, p, "time_per_step_ms", "wall time per control step (ms): median, band min-max",
                  "Time per control step against the number of particles", logy=True, rows=rows)  # fmt: skip
        paths.append(p)
    return paths
