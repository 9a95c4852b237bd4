"""``sofastslam status [--robot ID]``: a session's tracking state and counters, or the robot list (REST).

Human output (docs/cli.md): a table of robots, or one robot's fields with units (stamps and ages in
seconds, NIS to 3 significant figures beside its 99 % chi-square bound); ``--json`` prints the
service's ``SessionStatus`` (or the list of ``RobotSummary``) as it is. Standard library only
(clients/http_lite.py), so the command answers at once.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from typing import Any

from clients.format import counts, fields, num, seconds, stamp_s, table
from clients.http_lite import ApiError, UnexpectedAnswer, add_http_arguments, dumps_indented, require, run_rest_command

__all__ = ["register", "run", "robots_lines", "status_lines"]

#: the ``SessionStatus`` fields the human output reads
STATUS_FIELDS = ("seed", "nis_mean", "nis_bound_99", "robot_id", "estimator", "particles", "default_config", "state", "state_reason", "closed", "n_eff", "controls_processed", "observations_processed", "truth_received", "pending", "queue_bytes", "last_processed_stamp_ns", "last_control_stamp_ns", "last_observations_stamp_ns", "last_truth_stamp_ns", "age_s", "rejected", "dropped", "late", "seq_gaps", "dt_capped", "observations_before_control", "diverged", "config_errors", "last_config_error", "time_jump_back", "time_jump_back_stamp_ns", "recording", "crosscheck_verdict", "crosscheck_checks", "crosscheck_stamp_ns")
#: the ``RobotSummary`` fields the robot table reads
ROBOT_FIELDS = ("id", "state", "closed", "estimator", "default_config", "controls_processed", "observations_processed", "last_processed_stamp_ns")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("status", help="tracking state and counters of a robot (from `sofastslam serve`)")
    add_http_arguments(p, robot=False)
    p.add_argument("--robot", default=None, help="robot id (default: list every robot)")
    p.set_defaults(func=run)


def robots_lines(robots: list[Mapping[str, Any]], orphaned: list[Mapping[str, Any]] | None = None) -> list[str]:
    """One row per robot; in a fleet (docs/fleet.md) an owner column and a line per orphaned robot."""
    fleet = any(r.get("owner") for r in robots) or bool(orphaned)
    lost = [f"orphaned: {o.get('id')} (its owner {o.get('last_owner') or '?'} is gone; a standby takes it at its next "
            "config message)" for o in orphaned or ()]
    if not robots:
        return ["no robots", *lost]
    rows = [
        [
            r['id'],
            r['state'] + (" (closed)" if r['closed'] else ""),
            r['estimator'] + (" (default config)" if r['default_config'] else ""),
            r['controls_processed'],
            r['observations_processed'],
            stamp_s(r['last_processed_stamp_ns']),
            *([f"{r.get('owner') or '-'}{' (here)' if r.get('local') else ''}"] if fleet else []),
        ]
        for r in robots
    ]
    head = ["robot", "state", "estimator", "controls", "observations", "last stamp [s]", *(["owner"] if fleet else [])]
    return [*table(head, rows), *lost]


def status_lines(s: Mapping[str, Any], crosscheck_on: bool | None = None) -> list[str]:
    """The human summary of one session's status; ``crosscheck_on`` (None: unknown) says why no report is there."""
    seed = "drawn by the service" if s['seed'] is None else str(s['seed'])
    nis = (
        "-"
        if s['nis_mean'] is None
        else f"{num(s['nis_mean'], 3)} mean per innovation, recent window (99 % bound {num(s['nis_bound_99'], 3)})"
    )
    pairs: list[tuple[str, object]] = [
        ("robot", f"{s['robot_id']} ({s['estimator']}, {s['particles']} particles, seed {seed})"
         + (", default config" if s['default_config'] else "")),
        ("state", s['state'] + (f" - {s['state_reason']}" if s['state_reason'] else "") + (" (closed)" if s['closed'] else "")),
        ("N_eff", "-" if s['n_eff'] is None else f"{num(s['n_eff'], 3)} of {s['particles']}"),
        ("NIS", nis),
        ("processed", f"controls {s['controls_processed']}, observations {s['observations_processed']}, "
                      f"truth {s['truth_received']}, pending {s['pending']} ({s['queue_bytes']} bytes queued)"),
        ("last stamp [s]", f"processed {stamp_s(s['last_processed_stamp_ns'])}, control {stamp_s(s['last_control_stamp_ns'])}, "
                           f"observations {stamp_s(s['last_observations_stamp_ns'])}, truth {stamp_s(s['last_truth_stamp_ns'])}"),
        ("idle [s]", seconds(s['age_s'])),
        ("rejected", counts(s['rejected'])),
        ("dropped", counts(s['dropped'])),
        ("late", counts(s['late'])),
        ("seq gaps", counts(s['seq_gaps'])),
    ]
    if s['dt_capped'] or s['observations_before_control'] or s['diverged']:
        pairs.append(("other", f"dt capped {s['dt_capped']}, observations before a control {s['observations_before_control']}, "
                               f"divergences {s['diverged']}"))
    if s['config_errors']:
        pairs.append(("config errors", f"{s['config_errors']} (last: {s['last_config_error']})"))
    if s['time_jump_back']:
        pairs.append(("time jump back", f"at stamp {stamp_s(s['time_jump_back_stamp_ns'])} s: dropping input until a reset"))
    pairs.append(("recording", s['recording'] or "off"))
    waiting = {None: "no report yet (off, or the first check has not finished)",
               False: "off in this service (serve --crosscheck-every 0, or recording off)",
               True: "on, no report yet (the first check has not finished)"}[crosscheck_on]
    pairs.append(("cross-check", waiting
                  if s['crosscheck_verdict'] is None else
                  f"{s['crosscheck_verdict']} (latest of {s['crosscheck_checks']} checks, data to stamp "
                  f"{stamp_s(s['crosscheck_stamp_ns'])} s; GET /v1/robots/{s['robot_id']}/crosscheck for the figures)"))
    return fields(pairs)


def _crosscheck_enabled(get: Any, robot: str) -> bool | None:
    """Whether the robot's live cross-check is on (``GET .../crosscheck``); None when the service cannot say
    (an older service, or a robot another fleet instance owns)."""
    try:
        answer = get(f"/v1/robots/{robot}/crosscheck")
    except (ApiError, UnexpectedAnswer):
        return None
    on = answer.get("enabled") if isinstance(answer, Mapping) else None
    return on if isinstance(on, bool) else None


def run(args: argparse.Namespace) -> int:
    def body(get: Any) -> int:
        if args.robot is None:
            answer = require(get("/v1/robots"), ("robots",), "robot list")
            robots = answer["robots"]
            for r in robots:
                require(r, ROBOT_FIELDS, "robot summary")
            orphaned = answer.get("orphaned") or []
            print(dumps_indented(robots) if args.json else "\n".join(robots_lines(robots, orphaned)))
            return 0
        s = require(get(f"/v1/robots/{args.robot}/status"), STATUS_FIELDS, "session status")
        on = None
        if not args.json and s['crosscheck_verdict'] is None:
            on = _crosscheck_enabled(get, args.robot)
        print(dumps_indented(s) if args.json else "\n".join(status_lines(s, on)))
        return 0

    return run_rest_command(args, body)
