"""``sofastslam evaluate run.mcap``: submit a log to the service, follow its progress, print the report.

The same scoring as ``sofastslam score``, run by ``sofastslam serve`` in a worker process.
``--from-recording ROBOT`` evaluates a session's recording instead of a local file. Ctrl-C
cancels the job on the service.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from clients.http_client import ServiceClient, add_http_arguments, run_http_command
from service.api_models import Evaluation


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="score a log on the service (submit, follow progress, print the report)")
    p.add_argument("log", nargs="?", help="MCAP log to upload (or use --from-recording)")
    p.add_argument("--from-recording", metavar="ROBOT", help="evaluate this robot session's recording instead")
    p.add_argument("--estimator", choices=["sofastslam", "fastslam1", "fastslam2", "ufastslam"], default=None,
                   help="estimator (default: the service's, sofastslam)")
    p.add_argument("--particles", type=int, default=None, help="particles (default: the service's, 100)")
    p.add_argument("--seed", type=int, default=None, help="estimator seed (default: the log's)")
    p.add_argument("--out", type=Path, default=None, help="also save report.json and the plots into this folder")
    p.add_argument("--wait", type=float, default=3600.0, help="give up following after this many seconds (default %(default)s)")
    add_http_arguments(p, robot=False)
    p.set_defaults(func=run)


def _progress(ev: Evaluation) -> None:
    print(f"\r{ev.status:<9} {100 * ev.progress:5.1f} %  {ev.message[:60]:<60}", end="", file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    if (args.log is None) == (args.from_recording is None):
        raise ValueError("expected either a log path or --from-recording ROBOT")
    if args.log is not None and not Path(args.log).is_file():
        raise ValueError(f"{args.log}: no such file; expected an MCAP log")

    def body(c: ServiceClient) -> int:
        opts = {"estimator": args.estimator, "particles": args.particles, "seed": args.seed}
        if args.log is not None:
            job = c.submit_evaluation(args.log, **opts)
        else:
            job = c.evaluate_recording(args.from_recording, **opts)
        print(f"evaluation {job.id} queued ({c.url}{job.links.self})", file=sys.stderr)
        try:
            final = c.wait_evaluation(job.id, timeout_s=args.wait, on_progress=_progress)
        except KeyboardInterrupt:
            c.cancel_evaluation(job.id)
            print(f"\nevaluation {job.id}: cancelled", file=sys.stderr)
            return 130
        print(file=sys.stderr)
        if final.status != "succeeded":
            print(f"evaluation {job.id} {final.status}: {final.error or final.message}", file=sys.stderr)
            return 1
        report = c.report(job.id)
        if args.out is not None:
            args.out.mkdir(parents=True, exist_ok=True)
            (args.out / "report.json").write_text(json.dumps(report, indent=2))
            for name in final.links.plots:
                c.download_plot(job.id, name, args.out / name)
            print(f"saved report.json and {len(final.links.plots)} plot(s) in {args.out}", file=sys.stderr)
        print(json.dumps(report, indent=2))
        return 0

    return run_http_command(args, body)
