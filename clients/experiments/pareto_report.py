"""The ``pareto`` experiment's report: RMSE and CPU per estimator and M against causal iSAM2, and the plot.

docs/pareto.md. ``write_outputs(out, rows, meta)`` writes ``runs.csv``, ``summary.json``, ``meta.json``,
``results.md`` and ``pareto.png`` (RMSE against CPU seconds, log x, one line per estimator or variant,
the reference points as markers). Every comparison is paired by seed against the causal iSAM2 point of
the same log: the difference of position RMSE (eq. 39) and of CPU seconds, with 95 % Student-t
intervals and Wilcoxon p (:mod:`.stats`).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from clients.experiments.pareto import REFERENCE_POINTS, REFERENCE_SETTING, variant_label
from clients.experiments.plan import LABELS, Row
from clients.experiments.report import _meta_text
from clients.experiments.rows_io import jsonable, write_csv
from clients.experiments.stats import Interval, PairedDifference, mean_ci, paired_difference

__all__ = ["summarize_pareto", "markdown_report", "write_plot", "write_outputs", "POLICY"]

log = logging.getLogger(__name__)

_REF_LABELS = {"causal-isam2": "causal iSAM2", "gtsam-smoother": "GTSAM batch smoother"}
_BASE = "causal-isam2"

POLICY = (
    "Paired design: seed s gives the same simulated log to every estimator, variant and reference point. "
    "RMSE is the paper's eq. 39 over every control step of the weighted-mean pose (iSAM2: at its keyframes; "
    "the smoother: every control), as in the other experiments. CPU is `time.process_time` of the task's "
    "process around the computation alone (the filter's run after its kernels were compiled on a fresh copy; "
    "the iSAM2 pass; the smoother's multi-start solve, its iSAM2 start included), so jobs running in parallel "
    "distort it little. Intervals are two-sided 95 % Student-t over seeds; differences are paired by seed "
    "(filter − iSAM2 on the same log) with a Wilcoxon signed-rank p-value. A setting *reaches* iSAM2 when its "
    "mean RMSE is ≤ 1.0× iSAM2's, *beats* it when the paired difference's CI lies below 0; it is *cheaper* when "
    "the paired CPU difference's CI lies below 0. Failed runs are left out; diverged ones (RMSE > 50 m) stay in."
)


def _label(name: str) -> str:
    return _REF_LABELS.get(name) or variant_label(name, LABELS)


def _by_seed(rows: list[Row], key: str) -> dict[int, float]:
    return {int(r["seed"]): float(r[key]) for r in rows if r.get("status") != "failed"}


def _paired(a: list[Row], b: list[Row], key: str) -> PairedDifference:
    da, db = _by_seed(a, key), _by_seed(b, key)
    seeds = sorted(set(da) & set(db))
    return paired_difference([da[s] for s in seeds], [db[s] for s in seeds])


def summarize_pareto(rows: list[Row]) -> dict[str, Any]:
    """Per (estimator, M) and per reference point: RMSE and CPU intervals, paired differences against iSAM2."""
    groups: dict[tuple[str, str], list[Row]] = {}
    order: list[tuple[str, str]] = []
    for r in rows:
        k = (str(r["estimator"]), str(r["setting"]))
        if k not in groups:
            groups[k] = []
            order.append(k)
        groups[k].append(r)
    base = groups.get((_BASE, REFERENCE_SETTING), [])
    base_rmse = mean_ci([r["position_rmse_m"] for r in base]).mean if base else math.nan
    base_cpu = mean_ci([r["cpu_time_s"] for r in base]).mean if base else math.nan
    points: list[dict[str, Any]] = []
    for est, setting in order:
        g = groups[(est, setting)]
        ok = [r for r in g if r.get("status") != "failed"]
        rmse, cpu = mean_ci([r["position_rmse_m"] for r in ok]), mean_ci([r["cpu_time_s"] for r in ok])
        p: dict[str, Any] = {
            "estimator": est, "label": _label(est), "setting": setting, "particles": int(g[0]["particles"]),
            "reference": est in REFERENCE_POINTS, "runs": len(g), "failed": len(g) - len(ok),
            "diverged": sum(bool(r.get("diverged")) and r.get("status") != "failed" for r in g),
            "position_rmse_m": rmse, "cpu_time_s": cpu,
            "rmse_ratio_to_isam2": rmse.mean / base_rmse if base_rmse > 0 else math.nan,
            "cpu_ratio_to_isam2": cpu.mean / base_cpu if base_cpu > 0 else math.nan,
        }  # fmt: skip
        if base and est != _BASE:
            p["rmse_minus_isam2"] = _paired(g, base, "position_rmse_m")
            p["cpu_minus_isam2"] = _paired(g, base, "cpu_time_s")
            d, c = p["rmse_minus_isam2"].diff, p["cpu_minus_isam2"].diff
            p["reaches_isam2"] = bool(p["rmse_ratio_to_isam2"] <= 1.0)
            p["beats_isam2"] = bool(math.isfinite(d.hi) and d.hi < 0)
            p["cheaper_than_isam2"] = bool(math.isfinite(c.hi) and c.hi < 0)
        points.append(p)
    target = [p for p in points if not p["reference"] and p.get("reaches_isam2") and p.get("cheaper_than_isam2")]
    return {"points": points, "isam2_rmse_m": base_rmse, "isam2_cpu_s": base_cpu,
            "target_met_by": [f"{p['label']} {p['setting']}" for p in target]}  # fmt: skip


def _pfmt(p: float) -> str:
    return "n/a" if not math.isfinite(p) else (f"{p:.1e}" if p < 1e-3 else f"{p:.3f}")


def _dfmt(d: PairedDifference | None, digits: int = 2) -> str:
    return "" if d is None else f"{d.diff.fmt(digits)}, p={_pfmt(d.p_wilcoxon)}"


def markdown_tables(summary: Mapping[str, Any]) -> str:
    head = ("estimator", "M", "position RMSE (m)", "CPU (s)", "RMSE / iSAM2", "RMSE − iSAM2 (m)",
            "CPU − iSAM2 (s)", "reaches / beats / cheaper")  # fmt: skip
    lines = ["### Position RMSE and CPU per run: mean [95 % CI], paired against causal iSAM2", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]  # fmt: skip
    for p in summary["points"]:
        bad = p["diverged"] + p["failed"]
        note = f" ({p['diverged']} div., {p['failed']} failed)" if bad else ""
        flags = ("" if "reaches_isam2" not in p else
                 " / ".join("yes" if p[k] else "no" for k in ("reaches_isam2", "beats_isam2", "cheaper_than_isam2")))
        m = "" if p["reference"] else str(p["particles"])
        lines.append("| " + " | ".join([
            p["label"], m, p["position_rmse_m"].fmt() + note, p["cpu_time_s"].fmt(3), f"{p['rmse_ratio_to_isam2']:.2f}×",
            _dfmt(p.get("rmse_minus_isam2")), _dfmt(p.get("cpu_minus_isam2"), 3), flags,
        ]) + " |")  # fmt: skip
    met = summary["target_met_by"]
    lines += ["", "Target (≤ 1.0× the causal iSAM2 RMSE in less CPU than iSAM2, paired): "
              + ("met by " + ", ".join(met) if met else "**not met** by any filter setting") + "."]  # fmt: skip
    paper = [p for p in summary["points"] if p["estimator"] == "sofastslam" and p["particles"] == 100]
    for p in paper:
        lines.append(f"The paper's setting (SOFastSLAM, M = 100): {p['position_rmse_m'].fmt()} m, "
                     f"{p['rmse_ratio_to_isam2']:.2f}× iSAM2, {p['cpu_time_s'].fmt(3)} CPU-s "
                     f"({p['cpu_ratio_to_isam2']:.2f}× iSAM2's).")  # fmt: skip
    return "\n".join(lines) + "\n"


def markdown_report(summary: Mapping[str, Any], meta: Mapping[str, Any]) -> str:
    pa = meta.get("partial")
    note = ([f"- **partial**: {pa['complete_seeds']} complete seeds of {pa['planned_seeds']} planned, written from "
             f"runs.partial.jsonl of the sweep started {pa.get('started')} (`--report-partial`); the commit above is "
             "the report's, `--resume` with the command's flags completes the sweep", ""] if pa else [])  # fmt: skip
    parts = [f"# Experiment `{meta['experiment']}`", "", _meta_text(meta), "", *note, POLICY, "", markdown_tables(summary),
             "Files: `runs.csv` (one row per estimator, setting and seed; the reference points in setting "
             "`references`), `summary.json`, `meta.json`, `pareto.png` (RMSE against CPU, log x).", ""]  # fmt: skip
    return "\n".join(parts)


def _err(iv: Interval) -> tuple[float, float]:
    """Whiskers of a CI, the lower one kept above 0 (the axes are CPU on a log scale and RMSE >= 0)."""
    if not math.isfinite(iv.lo):
        return 0.0, 0.0
    return min(iv.mean - iv.lo, 0.999 * iv.mean), iv.hi - iv.mean


def write_plot(summary: Mapping[str, Any], path: Path, title: str) -> None:
    """RMSE against CPU seconds, log x: a line per estimator or variant (points at each M), references as markers."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 5.6), layout="constrained")
    ax = fig.add_subplot()
    lines: dict[str, list[dict[str, Any]]] = {}
    for p in summary["points"]:
        if not p["reference"]:
            lines.setdefault(p["estimator"], []).append(p)
    for est, pts in lines.items():
        pts = sorted(pts, key=lambda q: q["particles"])
        x = [q["cpu_time_s"].mean for q in pts]
        y = [q["position_rmse_m"].mean for q in pts]
        xe = np.array([_err(q["cpu_time_s"]) for q in pts]).T
        ye = np.array([_err(q["position_rmse_m"]) for q in pts]).T
        h = ax.errorbar(x, y, xerr=xe, yerr=ye, marker="o", ms=4, capsize=2, lw=1.3, label=_label(est))
        for q, xi, yi in zip(pts, x, y):
            ax.annotate(str(q["particles"]), (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=7,
                        color=h[0].get_color())  # fmt: skip
    for p, marker in zip([q for q in summary["points"] if q["reference"]], ("*", "D")):
        ax.errorbar([p["cpu_time_s"].mean], [p["position_rmse_m"].mean], xerr=np.array([_err(p["cpu_time_s"])]).T,
                    yerr=np.array([_err(p["position_rmse_m"])]).T, marker=marker, ms=11 if marker == "*" else 7,
                    color="black", ls="none", capsize=2, label=p["label"])  # fmt: skip
    if math.isfinite(summary["isam2_rmse_m"]):
        ax.axhline(summary["isam2_rmse_m"], color="black", lw=0.6, ls=":")
        ax.axvline(summary["isam2_cpu_s"], color="black", lw=0.6, ls=":")
    ax.set_xscale("log")
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel("CPU time per run (s, log scale)")
    ax.set_ylabel("position RMSE, eq. 39 (m)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=120)


def write_outputs(out_dir: str | Path, rows: list[Row], meta: Mapping[str, Any]) -> list[Path]:
    """``runs.csv``, ``summary.json``, ``meta.json``, ``results.md`` and ``pareto.png`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize_pareto(rows)
    paths = [out / "runs.csv", out / "summary.json", out / "meta.json", out / "results.md", out / "pareto.png"]
    write_csv(paths[0], rows)
    paths[1].write_text(json.dumps(jsonable(summary), indent=1) + "\n")
    paths[2].write_text(json.dumps(jsonable(dict(meta)), indent=1) + "\n")
    paths[3].write_text(markdown_report(summary, meta))
    sc = (meta.get("settings") or [{}])[0]
    world = Path(sc["map_path"]).stem if sc.get("map_path") else "the paper's world"
    write_plot(summary, paths[4], f"RMSE against CPU, {world} ({len(meta.get('seeds', []))} paired seeds)")
    log.info("wrote %s", ", ".join(str(p) for p in paths))
    return paths
