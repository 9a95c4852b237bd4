"""``sofastslam score``: run an estimator and the GTSAM references over a log and compare them.

Prints a summary with units (``clients.score_report``, docs/cli.md); ``--json`` prints the full
report instead, ``--report FILE`` writes it. Progress goes to stderr: a rewritten line on a
terminal, whole lines otherwise. A file that is missing, not MCAP, corrupt or without controls is one
error line naming it (``clients/cli_inputs.py``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from clients.cli_inputs import named, require_file
from clients.format import ProgressLines
from clients.score_report import report_lines
from estimators.base import estimator_names

__all__ = ["register", "run"]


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
    p.add_argument("--option", action="append", metavar="KEY=VALUE", dest="options",
                   help="an estimator option, repeatable (as 'run --option'; docs/cli.md, 'Estimator options')")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--json", action="store_true", help="print the full JSON report instead of the summary")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from clients.estimator_options import check_options, options_from_args
    from service.mcaplog import LogError
    from service.scoring import score_log

    if args.particles < 1:
        raise ValueError(f"--particles must be >= 1, got {args.particles}")
    est_opts = options_from_args(args.options)
    check_options(args.estimator, est_opts, args.particles)
    extra: dict = {}
    if est_opts:
        extra["estimator_options"] = est_opts
    require_file(args.log)
    opts: dict = {}
    if args.huber is not None:
        opts["huber_k"] = args.huber
    if args.single_start:
        opts["multi_start"] = False
    progress = None if args.quiet else ProgressLines()
    try:
        report = score_log(args.log, args.estimator, args.particles, args.seed, progress, args.plots, opts or None,
                           **extra)
    except LogError as exc:  # the reader's texts name a byte offset, not always the file
        raise named(args.log, exc) from None
    finally:
        if progress is not None:
            progress.end()
    if args.report:
        with open(args.report, "w", encoding="utf-8") as f:
            json.dump(report, f, indent=2, allow_nan=False)
            f.write("\n")
    if args.json:
        print(json.dumps(report, indent=2, allow_nan=False))
        return 0
    print("\n".join(report_lines(report)))
    if args.report:
        print(f"\nreport     {args.report}")
    for p in report.get("plots", []):  # the report names files; they are in --plots
        print(f"plot       {Path(args.plots) / p if args.plots else p}")
    return 0
