"""``sofastslam pose --robot ID``: the latest pose estimate of a live session (REST).

Human output (docs/cli.md): position in metres, heading in degrees, with 1-sigma when the
session reports a covariance; ``--json`` prints the service's ``PoseEstimate`` as it is.
Standard library only (clients/http_lite.py), so the command answers at once.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from typing import Any

from clients.format import degrees, metres, sigma, stamp_s, table
from clients.http_lite import add_http_arguments, dumps_indented, require, run_rest_command

__all__ = ["register", "run", "pose_lines", "POSE_FIELDS"]

#: the ``PoseEstimate`` fields the human output reads
POSE_FIELDS = ("robot_id", "stamp_ns", "trigger", "x", "y", "theta", "covariance", "state",
               "controls_processed", "observations_processed")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pose", help="latest pose estimate of a robot (from `sofastslam serve`)")
    add_http_arguments(p)
    p.set_defaults(func=run)


def pose_lines(pose: Mapping[str, Any]) -> list[str]:
    """The human summary of a pose estimate (the service's ``PoseEstimate`` JSON object)."""
    lines = [
        f"{pose['robot_id']}: {pose['state']} at stamp {stamp_s(pose['stamp_ns'])} s, after {pose['trigger']} "
        f"(controls {pose['controls_processed']}, observations {pose['observations_processed']})"
    ]
    cov = pose["covariance"]
    rows: list[list[str]] = [["estimate", metres(pose["x"]), metres(pose["y"]), degrees(pose["theta"])]]
    if cov is not None:
        sx, sy, st = (sigma(cov[4 * i]) for i in range(3))  # row-major 3x3 diagonal
        rows.append(["1-sigma", metres(sx), metres(sy), degrees(st)])
    lines += table(["", "x [m]", "y [m]", "heading [deg]"], rows)
    cov_stamp = pose.get("covariance_stamp_ns")
    if cov is not None and cov_stamp not in (None, pose["stamp_ns"]):
        lines.append(f"(1-sigma as of stamp {stamp_s(cov_stamp)} s)")
    return lines


def run(args: argparse.Namespace) -> int:
    def body(get: Any) -> int:
        pose = require(get(f"/v1/robots/{args.robot}/pose"), POSE_FIELDS, "pose estimate")
        print(dumps_indented(pose) if args.json else "\n".join(pose_lines(pose)))
        return 0

    return run_rest_command(args, body)
