"""``sofastslam status [--robot ID]``: a session's tracking state and counters, or the robot list (REST).

Human output (docs/cli.md): a table of robots, or one robot's fields with units (stamps and ages in
seconds, NIS to 3 significant figures beside its 99 % chi-square bound); ``--json`` prints the
service's ``SessionStatus`` (or the list of ``RobotSummary``) as it is.
"""

from __future__ import annotations

import argparse
import json
from typing import TYPE_CHECKING

from clients.format import counts, fields, num, seconds, stamp_s, table
from clients.http_client import ServiceClient, add_http_arguments, run_http_command

if TYPE_CHECKING:
    from service.api_models import RobotSummary
    from service.messages import SessionStatus

__all__ = ["register", "run", "robots_lines", "status_lines"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("status", help="tracking state and counters of a robot (from `sofastslam serve`)")
    add_http_arguments(p, robot=False)
    p.add_argument("--robot", default=None, help="robot id (default: list every robot)")
    p.set_defaults(func=run)


def robots_lines(robots: list[RobotSummary]) -> list[str]:
    """One row per robot."""
    if not robots:
        return ["no robots"]
    rows = [
        [
            r.id,
            r.state + (" (closed)" if r.closed else ""),
            r.estimator + (" (default config)" if r.default_config else ""),
            r.controls_processed,
            r.observations_processed,
            stamp_s(r.last_processed_stamp_ns),
        ]
        for r in robots
    ]
    return table(["robot", "state", "estimator", "controls", "observations", "last stamp [s]"], rows)


def status_lines(s: SessionStatus) -> list[str]:
    """The human summary of one session's status."""
    seed = "drawn by the service" if s.seed is None else str(s.seed)
    nis = (
        "-"
        if s.nis_mean is None
        else f"{num(s.nis_mean, 3)} mean per innovation, recent window (99 % bound {num(s.nis_bound_99, 3)})"
    )
    pairs: list[tuple[str, object]] = [
        ("robot", f"{s.robot_id} ({s.estimator}, {s.particles} particles, seed {seed})"
         + (", default config" if s.default_config else "")),
        ("state", s.state + (f" - {s.state_reason}" if s.state_reason else "") + (" (closed)" if s.closed else "")),
        ("N_eff", "-" if s.n_eff is None else f"{num(s.n_eff, 3)} of {s.particles}"),
        ("NIS", nis),
        ("processed", f"controls {s.controls_processed}, observations {s.observations_processed}, "
                      f"truth {s.truth_received}, pending {s.pending} ({s.queue_bytes} bytes queued)"),
        ("last stamp [s]", f"processed {stamp_s(s.last_processed_stamp_ns)}, control {stamp_s(s.last_control_stamp_ns)}, "
                           f"observations {stamp_s(s.last_observations_stamp_ns)}, truth {stamp_s(s.last_truth_stamp_ns)}"),
        ("idle [s]", seconds(s.age_s)),
        ("rejected", counts(s.rejected)),
        ("dropped", counts(s.dropped)),
        ("late", counts(s.late)),
        ("seq gaps", counts(s.seq_gaps)),
    ]
    if s.dt_capped or s.observations_before_control or s.diverged:
        pairs.append(("other", f"dt capped {s.dt_capped}, observations before a control {s.observations_before_control}, "
                               f"divergences {s.diverged}"))
    if s.config_errors:
        pairs.append(("config errors", f"{s.config_errors} (last: {s.last_config_error})"))
    if s.time_jump_back:
        pairs.append(("time jump back", f"at stamp {stamp_s(s.time_jump_back_stamp_ns)} s: dropping input until a reset"))
    pairs.append(("recording", s.recording or "off"))
    pairs.append(("cross-check", "no report yet (off, or the first check has not finished)"
                  if s.crosscheck_verdict is None else
                  f"{s.crosscheck_verdict} (latest of {s.crosscheck_checks} checks, data to stamp "
                  f"{stamp_s(s.crosscheck_stamp_ns)} s; GET /v1/robots/{s.robot_id}/crosscheck for the figures)"))
    return fields(pairs)


def run(args: argparse.Namespace) -> int:
    def body(c: ServiceClient) -> int:
        if args.robot is None:
            robots = c.robots()
            if args.json:
                print(json.dumps([r.model_dump(mode="json") for r in robots], indent=2))
                return 0
            print("\n".join(robots_lines(robots)))
            return 0
        s = c.status(args.robot)
        if args.json:
            print(s.model_dump_json(indent=2))
            return 0
        print("\n".join(status_lines(s)))
        return 0

    return run_http_command(args, body)
