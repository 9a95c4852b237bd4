"""The sweep's report: markdown tables, the verdicts on the paper's claims, and every output file."""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from clients.experiments.plan import DIVERGENCE_RMSE_M, LABELS, Row
from clients.experiments.rows_io import jsonable, write_csv
from clients.experiments.plots import write_plots
from clients.experiments.stats import PairedDifference, summarize

__all__ = ["markdown_tables", "claims_text", "markdown_report", "write_outputs", "POLICY"]

log = logging.getLogger(__name__)


def _pfmt(p: float) -> str:
    if not math.isfinite(p):
        return "n/a"
    return f"{p:.1e}" if p < 1e-3 else f"{p:.3f}"


def _dfmt(d: PairedDifference, digits: int = 2) -> str:
    return f"{d.diff.fmt(digits)}, p={_pfmt(d.p_wilcoxon)}, {d.wins}/{d.n_pairs}"


def _estimator_table(
    summary: Mapping[str, Any],
    cell: Callable[[Mapping[str, Any]], str],
    extra_head: tuple[str, ...] = (),
    extra_cells: Callable[[Mapping[str, Any]], list[str]] = lambda s: [],
) -> list[str]:
    """A markdown table with one row per setting and one column per estimator (``cell(stats)``)."""
    ests: list[str] = summary["estimators"]
    head = ["setting", "M"] + [LABELS.get(e, e) for e in ests] + list(extra_head)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in summary["settings"]:
        cells = [s["setting"], str(s["particles"])]
        for e in ests:
            st = s["estimators"].get(e)
            cells.append("" if st is None else cell(st))
        cells += extra_cells(s)
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _difference_table(summary: Mapping[str, Any], metric: str, verdict: str, question: str) -> list[str]:
    """Paired differences SOFastSLAM − FastSLAM 2.0 / − UFastSLAM of ``metric`` and the verdict per setting."""
    lines = [
        f"| setting | SOFastSLAM − FastSLAM 2.0 | SOFastSLAM − UFastSLAM | {question} |",
        "|---|---|---|---|",
    ]
    for s in summary["settings"]:
        d = s["differences"]
        c1 = _dfmt(d["sofastslam-fastslam2"][metric]) if "sofastslam-fastslam2" in d else ""
        c2 = _dfmt(d["sofastslam-ufastslam"][metric]) if "sofastslam-ufastslam" in d else ""
        lines.append(f"| {s['setting']} | {c1} | {c2} | {s[verdict]} |")
    return lines


def _rmse_cell(st: Mapping[str, Any]) -> str:
    bad = st["diverged"] + st["failed"]
    note = f" ({st['diverged']} div., {st['failed']} failed)" if bad else ""
    return st["position_rmse_m"].fmt() + note


def markdown_tables(summary: Mapping[str, Any], timing: bool = False) -> str:
    """The result tables (RMSE per estimator, paired differences with verdicts, wall time)."""
    lines: list[str] = []
    if not timing:
        lines += ["### Position RMSE (m): mean [95 % CI]", ""]
        lines += _estimator_table(
            summary,
            _rmse_cell,
            extra_head=("GTSAM smoother", "causal iSAM2"),
            extra_cells=lambda s: [
                s["references"]["smoother_position_rmse_m"].fmt(),
                s["references"]["causal_position_rmse_m"].fmt(),
            ],
        )
        lines += [
            "",
            "### Paired differences of position RMSE (m): mean [95 % CI], Wilcoxon p, SOFastSLAM wins / pairs",
            "",
        ]
        lines += _difference_table(summary, "position_rmse_m", "more_accurate", "SOFastSLAM most accurate?")
        lines.append("")
        lines += ["### Other metrics: final position error (m, mean) / heading RMSE (deg, mean) / mean pose NEES "
                  "(median over seeds; 3 if consistent)", ""]
        lines += _estimator_table(
            summary,
            lambda st: f"{st['final_position_error_m'].mean:.2f} / {math.degrees(st['heading_rmse_rad'].mean):.2f} / "
            f"{st['nees_pose_mean'].median:.3g}",
        )
        lines.append("")
    lines += ["### Wall time per run (s) and per control step (ms): mean [95 % CI]", ""]
    lines += _estimator_table(summary, lambda st: f"{st['wall_time_s'].fmt(2)} s; {st['time_per_step_ms'].fmt(3)} ms")
    lines += [
        "",
        "### Paired differences of wall time per run (s): mean [95 % CI], Wilcoxon p, SOFastSLAM faster / pairs",
        "",
    ]
    lines += _difference_table(summary, "wall_time_s", "fastest", "SOFastSLAM fastest?")
    lines.append("")
    return "\n".join(lines)


def claims_text(summary: Mapping[str, Any], experiment: str) -> str:
    c = summary["claims"]
    out = ["### The paper's claims", ""]
    if experiment != "timing":
        out.append(
            f"- SOFastSLAM has a lower position RMSE than FastSLAM 2.0 and UFastSLAM at every setting: "
            f"**{c['more_accurate_every_setting']}** (per setting: "
            + ", ".join(f"{s['setting']}: {s['more_accurate']}" for s in summary["settings"])
            + ")."
        )
        for b in ("fastslam2", "ufastslam"):
            g = c.get(f"gap_grows_{b}")
            if g is None or experiment != "noise":  # the paper's claim is about noise, not M
                continue
            gaps = ", ".join(f"{x:+.2f}" for x in g["mean_gaps"])
            out.append(
                f"- SOFastSLAM's lead over {LABELS[b]} ({LABELS[b]} − SOFastSLAM, m) grows from "
                f"{g['from']} to {g['to']}: **{g['verdict']}** (change of the paired lead "
                f"{g['gap_change'].diff.fmt()} m, p={_pfmt(g['gap_change'].p_wilcoxon)}; mean lead per setting "
                f"{gaps}; Spearman rho over settings {g['spearman_rho']:.2f})."
            )
    out.append(
        f"- SOFastSLAM has the shortest run time at equal M: **{c['fastest_every_setting']}** (per setting: "
        + ", ".join(f"{s['setting']}: {s['fastest']}" for s in summary["settings"])
        + ")."
    )
    out.append("")
    return "\n".join(out)


def _commit_lines(state: Mapping[str, Any] | None) -> list[str]:
    """The commit line of ``results.md``: the commit, and a dirty tree's changes when ``--allow-dirty`` ran it."""
    if not state:
        return []
    if not state.get("commit"):
        return ["- commit: none (not run from a git checkout)"]
    if not state.get("dirty"):
        return [f"- commit: {state['commit']} (clean tree)"]
    changed = list(state.get("changed", []))
    shown = ", ".join(changed[:8]) + (f" and {len(changed) - 8} more" if len(changed) > 8 else "")
    return [f"- commit: {state['commit']} with uncommitted changes, run with --allow-dirty: {shown}"]


def _backend_text(b: Mapping[str, Any]) -> str:
    if b.get("backend") == "ray":
        where = "a local Ray instance" if b.get("local") else f"the Ray cluster at {b.get('address')}"
        return (f"ray {b.get('ray', '')} on {where} ({b.get('nodes', '?')} node(s), {b.get('cpus', '?')} CPUs), "
                f"logs as {b.get('logs')}")
    return str(b.get("backend", ""))


def _meta_text(meta: Mapping[str, Any]) -> str:
    m = meta["machine"]
    cpu = m.get("cpu_model") or m.get("processor") or m.get("machine")
    lines = [
        f"- command: `{meta['command']}`",
        f"- software: sofastslam {meta['software_version']}"
        + (f" (git {meta['git']})" if meta.get("git") else "")
        + f", Python {m['python']}, numpy {m['numpy']}, scipy {m['scipy']}, numba {m['numba']}"
        + (f"; sources sha256 {meta['sources']['sha256'][:16]}" if meta.get("sources") else "")
        + (f" (uncommitted: {', '.join(meta['sources']['uncommitted'])})" if meta.get("sources", {}).get("uncommitted") else ""),
        *_commit_lines(meta.get("commit")),
        *([f"- backend: {_backend_text(meta['backend'])}"] if meta.get("backend") else []),
        f"- machine: {m['platform']}, {cpu}, {m['cpu_count']} CPUs"
        + (f", load average at start {m['load_average']}" if "load_average" in m else ""),
        *([f"- one row directly (setting {meta['settings'][0]['name']}, seed {meta['seeds'][0]}): "
           f"`{meta['reproduce_one_row']}`"] if meta.get("reproduce_one_row") else []),
        f"- jobs: {meta['jobs']}; seeds {meta['seeds'][0]}..{meta['seeds'][-1]} ({len(meta['seeds'])} per setting); "
        f"wall time {meta.get('wall_time_s', float('nan')):.0f} s; finished {meta.get('finished', '')}",
        *([f"- resumed: {meta['resumed']['tasks_finished_before']} tasks had finished in an earlier, stopped "
           f"invocation (started {meta['resumed'].get('first_started')}); the wall time is this invocation's"]
          if meta.get("resumed") else []),
    ]
    return "\n".join(lines)


POLICY = (
    "Paired design: seed s gives the same truth, noisy controls and observations to every estimator "
    "(and, in the noise sweep, the same random draws at every noise level). Intervals are two-sided 95 % "
    "Student-t intervals over seeds; differences are paired by seed, with a Wilcoxon signed-rank p-value. "
    f"A run is *diverged* when its position RMSE is above {DIVERGENCE_RMSE_M:g} m or not finite; diverged "
    "runs keep their error in the means, *failed* runs (an exception, no number) are counted and left out "
    "of the means and pairs. A claim *holds* at a setting when the CI of the paired difference lies below 0, "
    "is *contradicted* when it lies above 0, and is *inconclusive* otherwise. RMSE is eq. 39 over every "
    "control step of the weighted-mean pose; the GTSAM smoother (all data, hindsight) and the causal iSAM2 "
    "estimate (data up to each keyframe) are references per seed, computed once and shared by all estimators."
)


def markdown_report(summary: Mapping[str, Any], meta: Mapping[str, Any]) -> str:
    timing = meta["experiment"] == "timing"
    parts = [
        f"# Experiment `{meta['experiment']}`",
        "",
        _meta_text(meta),
        "",
        POLICY,
        "",
        markdown_tables(summary, timing=timing),
        claims_text(summary, meta["experiment"]),
        "Files: `runs.csv` (one row per estimator, setting and seed), `summary.json`, `meta.json`, plots `*.png`.",
        "",
    ]
    return "\n".join(parts)


def write_outputs(out_dir: str | Path, rows: list[Row], meta: Mapping[str, Any]) -> list[Path]:
    """``runs.csv``, ``summary.json``, ``meta.json``, ``results.md`` and the plots into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(rows)
    paths = [out / "runs.csv", out / "summary.json", out / "meta.json", out / "results.md"]
    write_csv(paths[0], rows)
    paths[1].write_text(json.dumps(jsonable(summary), indent=1) + "\n")
    paths[2].write_text(json.dumps(jsonable(dict(meta)), indent=1) + "\n")
    paths[3].write_text(markdown_report(summary, meta))
    paths += write_plots(out, rows, summary, meta["experiment"])
    log.info("wrote %s", ", ".join(str(p) for p in paths))
    return paths
