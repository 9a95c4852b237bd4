"""``sofastslam evaluate run.mcap``: submit a log to the service, follow its progress, summarise the report.

The same scoring as ``sofastslam score``, run by ``sofastslam serve`` in a worker process.
``--from-recording ROBOT`` evaluates a session's recording instead of a local file. Ctrl-C
cancels the job on the service.

Output (docs/cli.md): progress on stderr (a rewritten line on a terminal, whole lines in a pipe or a
log file); on stdout the summary of ``clients.score_report`` (filter, batch smoother and causal iSAM2
against truth and against each other, with units) and the URLs of the report and the plots, or with
``--json`` the full report as the service serves it plus a ``urls`` object (the evaluation, its
report and each plot by URL). ``--out DIR`` also downloads ``report.json`` (byte for byte) and the plots.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, get_args

from clients.cli_inputs import require_file
from clients.format import ProgressLines
from clients.http_client import ApiError, ServiceClient, add_http_arguments, run_http_command
from clients.score_report import report_lines
from service.api_models import EvaluationOptions

if TYPE_CHECKING:
    from service.api_models import Evaluation

__all__ = ["register", "run", "report_urls", "local_detail"]

#: the estimators an evaluation accepts (``EvaluationOptions.estimator``: ``Literal[...] | None``)
ESTIMATORS: tuple[str, ...] = get_args(get_args(EvaluationOptions.model_fields["estimator"].annotation)[0])


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="score a log on the service (submit, follow progress, summarise the report)")
    p.add_argument("log", nargs="?", help="MCAP log to upload (or use --from-recording)")
    p.add_argument("--from-recording", metavar="ROBOT", help="evaluate this robot session's recording instead")
    p.add_argument("--estimator", choices=ESTIMATORS, default=None, help="estimator (default: the log's, else sofastslam)")
    p.add_argument("--particles", type=int, default=None, help="particles (default: the log's)")
    p.add_argument("--seed", type=int, default=None, help="estimator seed (default: the log's)")
    p.add_argument("--out", type=Path, default=None, help="also download report.json and the plots into this folder")
    p.add_argument("--wait", type=float, default=3600.0, help="give up following after this many seconds (default %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    add_http_arguments(p, robot=False, json_help="print the full report (and a 'urls' object) instead of the summary")
    p.set_defaults(func=run)


def local_detail(detail: str, path: str | Path) -> str:
    """The service's refusal of an upload with the local file in place of its label ``upload``."""
    for label in ("upload:rosbag2: ", "upload: "):
        if detail.startswith(label):
            return f"{path}: {detail[len(label):]}"
    return f"{path}: {detail}"


def report_urls(base_url: str, ev: Evaluation) -> dict[str, Any]:
    """The evaluation, its report and its plots by absolute URL."""
    base = base_url.rstrip("/")
    return {
        "evaluation": base + ev.links.self,
        "report": None if ev.links.report is None else base + ev.links.report,
        "plots": {name: base + path for name, path in ev.links.plots.items()},
    }


class _Follow:
    """Evaluation events as progress lines (a new line at each status change off a terminal)."""

    def __init__(self, quiet: bool) -> None:
        self.lines = None if quiet else ProgressLines()

    def __call__(self, ev: Evaluation) -> None:
        if self.lines is not None:
            self.lines(ev.progress, f"{ev.status}: {ev.message}", stage=ev.status)

    def end(self) -> None:
        if self.lines is not None:
            self.lines.end()


def _download(c: ServiceClient, final: Evaluation, raw_report: bytes, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_bytes(raw_report)
    for name in final.links.plots:
        c.download_plot(final.id, name, out / name)
    print(f"saved report.json and {len(final.links.plots)} plot(s) in {out}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    if (args.log is None) == (args.from_recording is None):
        raise ValueError("expected either a log path or --from-recording ROBOT")
    if args.log is not None:
        require_file(args.log)
    if args.particles is not None and args.particles < 1:
        raise ValueError(f"--particles must be >= 1, got {args.particles}")

    def body(c: ServiceClient) -> int:
        opts = {"estimator": args.estimator, "particles": args.particles, "seed": args.seed}
        if args.log is not None:
            try:
                job = c.submit_evaluation(args.log, **opts)
            except ApiError as exc:  # the service names an upload "upload"; the user knows it by its file name
                raise ApiError(exc.status, local_detail(exc.detail, args.log), "POST", "/v1/evaluations") from None
            log_name = Path(args.log).name
        else:
            job = c.evaluate_recording(args.from_recording, **opts)
            log_name = f"recording of robot {args.from_recording}"
        print(f"evaluation {job.id} queued: {c.url}{job.links.self}", file=sys.stderr)
        follow = _Follow(args.quiet)
        try:
            final = c.wait_evaluation(job.id, timeout_s=args.wait, on_progress=follow)
        except KeyboardInterrupt:
            follow.end()
            c.cancel_evaluation(job.id)
            print(f"evaluation {job.id}: cancelled", file=sys.stderr)
            return 130
        follow.end()
        if final.status != "succeeded":
            print(f"evaluation {job.id} {final.status}: {final.error or final.message}", file=sys.stderr)
            return 1
        raw = c.report_bytes(job.id)
        report = json.loads(raw)
        urls = report_urls(c.url, final)
        if args.out is not None:
            _download(c, final, raw, args.out)
        if args.json:
            print(json.dumps({**report, "urls": urls}, indent=2))
            return 0
        print("\n".join(report_lines(report, log_name=log_name)))
        print()
        print(f"report     {urls['report']}")
        for name, url in urls["plots"].items():
            print(f"plot       {url}" + (f"  (saved as {args.out / name})" if args.out is not None else ""))
        return 0

    return run_http_command(args, body)
