"""``sofastslam score``: run an estimator and the GTSAM references over a log and compare them."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from estimators.base import estimator_names


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "score",
        help="score an estimator on a log against the truth and a GTSAM batch/causal reference",
        description="Runs the estimator over the log, the GTSAM batch smoother and the causal iSAM2 pass over "
        "the same data, and reports errors against the truth (if the log has it) and against the references.",
    )
    p.add_argument("log", help="MCAP log")
    p.add_argument("--estimator", default="sofastslam", choices=estimator_names(), help="estimator (default sofastslam)")
    p.add_argument("--particles", type=int, default=100, help="number of particles M (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the estimator's random generator (default 0)")
    p.add_argument("--report", metavar="FILE", help="write the JSON report here")
    p.add_argument("--plots", metavar="DIR", help="write trajectories.png and errors.png into DIR")
    p.add_argument("--huber", type=float, metavar="K", help="Huber loss with threshold K on the references' observations (default: 1.345 on real "
        "'dataset:' logs, off on others; 0 switches it off)")
    p.add_argument("--single-start", action="store_true", help="start the batch smoother from dead reckoning only (default: "
        "also from the iSAM2 pass and the filter's best particle, keeping the lowest final error)")
    p.add_argument("--quiet", action="store_true", help="no progress on the terminal")
    p.set_defaults(func=run)


class _TerminalProgress:
    """Progress on stderr: one rewritten line on a terminal, a line per 10 % otherwise."""

    def __init__(self) -> None:
        self.tty = sys.stderr.isatty()
        self.last_decile = -1
        self.t0 = time.perf_counter()

    def __call__(self, fraction: float, message: str) -> None:
        pct = int(100 * fraction)
        if self.tty:
            sys.stderr.write(f"\r[{pct:3d}%] {message[:70]:<70}")
            if fraction >= 1.0:
                sys.stderr.write("\n")
            sys.stderr.flush()
        elif pct // 10 > self.last_decile:
            self.last_decile = pct // 10
            sys.stderr.write(f"[{pct:3d}%] {time.perf_counter() - self.t0:6.1f} s  {message}\n")


def _fmt(v: object, unit: str = "") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3f}{unit}"
    return str(v)


def summary_lines(report: dict) -> list[str]:
    """A short human summary of a score report."""
    lines = [
        f"log        {report['log']['path']}  (sha256 {str(report['log']['sha256'])[:12]})",
        f"estimator  {report['estimator']}  M={report['particles']}  seed={report['seed']}  association: {report['association']}",
    ]
    rows = [
        ("filter", report.get("filter_vs_truth")),
        ("smoother", report.get("reference_vs_truth")),
        ("iSAM2", report.get("causal_reference_vs_truth")),
        ("dead reck.", report.get("dead_reckoning_vs_truth")),
    ]
    if any(r for _, r in rows):
        lines.append(f"{'vs truth':<11}{'pos RMSE':>10}{'head RMSE':>11}{'final err':>11}{'map RMSE':>10}{'NEES mean':>11}")
        for name, r in rows:
            if not r:
                continue
            head = r.get("heading_rmse_rad")
            lines.append(
                f"{name:<11}{_fmt(r.get('position_rmse_m'), ' m'):>10}"
                f"{_fmt(None if head is None else head * 57.29577951308232, ' d'):>11}"
                f"{_fmt(r.get('final_position_error_m'), ' m'):>11}{_fmt(r.get('landmark_rmse_m'), ' m'):>10}"
                f"{_fmt(r.get('nees_pose_mean')):>11}"
            )
    fr = report["filter_vs_reference"]
    lines.append(
        f"filter vs smoother: final pose {_fmt(fr['final_pose_difference']['position_m'], ' m')}, "
        f"path RMSE {_fmt(fr['path_rmse_m'], ' m')}, map RMSE {_fmt(fr['landmark_rmse_m'], ' m')}, "
        f"NEES final pose {_fmt(fr['nees_final_pose'])}"
    )
    sm = report.get("smoother") or {}
    if sm.get("starts"):
        tried = ", ".join(f"{k} {'failed' if v is None else f'{v:.6g}'}" for k, v in sm["starts"].items())
        lines.append(f"smoother start: {sm.get('start_used')} (final error: {tried})")
    lines.append(f"filter vs iSAM2 (online, per epoch): position RMSE {_fmt(report['filter_vs_causal_reference']['position_rmse_m'], ' m')}")
    t = report["timing"]
    lines.append(
        f"time: filter {_fmt(t['filter_wall_time_s'], ' s')}, smoother {_fmt(t['smoother_wall_time_s'], ' s')}, "
        f"iSAM2 {_fmt(t['causal_reference_wall_time_s'], ' s')}, log {_fmt(t['log_duration_s'], ' s')}"
    )
    return lines


def run(args: argparse.Namespace) -> int:
    from service.scoring import score_log

    if args.particles < 1:
        raise ValueError(f"--particles must be >= 1, got {args.particles}")
    opts: dict = {}
    if args.huber is not None:
        opts["huber_k"] = args.huber
    if args.single_start:
        opts["multi_start"] = False
    progress = None if args.quiet else _TerminalProgress()
    report = score_log(args.log, args.estimator, args.particles, args.seed, progress, args.plots, opts or None)
    if args.report:
        with open(args.report, "w", encoding="utf-8") as f:
            json.dump(report, f, indent=2, allow_nan=False)
            f.write("\n")
    print("\n".join(summary_lines(report)))
    if args.report:
        print(f"report     {args.report}")
    for p in report.get("plots", []):  # the report names files; they are in --plots
        print(f"plot       {Path(args.plots) / p if args.plots else p}")
    return 0
