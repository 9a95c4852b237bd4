"""``sofastslam pose --robot ID``: the latest pose estimate of a live session (REST).

Human output (docs/cli.md): position in metres, heading in degrees, with 1-sigma when the
session reports a covariance; ``--json`` prints the service's ``PoseEstimate`` as it is.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from clients.format import degrees, metres, sigma, stamp_s, table
from clients.http_client import ServiceClient, add_http_arguments, run_http_command

if TYPE_CHECKING:
    from service.messages import PoseEstimate

__all__ = ["register", "run", "pose_lines"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pose", help="latest pose estimate of a robot (from `sofastslam serve`)")
    add_http_arguments(p)
    p.set_defaults(func=run)


def pose_lines(pose: PoseEstimate) -> list[str]:
    """The human summary of a pose estimate."""
    lines = [
        f"{pose.robot_id}: {pose.state} at stamp {stamp_s(pose.stamp_ns)} s, after {pose.trigger} "
        f"(controls {pose.controls_processed}, observations {pose.observations_processed})"
    ]
    rows: list[list[str]] = [["estimate", metres(pose.x), metres(pose.y), degrees(pose.theta)]]
    if pose.covariance is not None:
        sx, sy, st = (sigma(pose.covariance[4 * i]) for i in range(3))  # row-major 3x3 diagonal
        rows.append(["1-sigma", metres(sx), metres(sy), degrees(st)])
    lines += table(["", "x [m]", "y [m]", "heading [deg]"], rows)
    if pose.covariance is not None and pose.covariance_stamp_ns not in (None, pose.stamp_ns):
        lines.append(f"(1-sigma as of stamp {stamp_s(pose.covariance_stamp_ns)} s)")
    return lines


def run(args: argparse.Namespace) -> int:
    def body(c: ServiceClient) -> int:
        pose = c.pose(args.robot)
        if args.json:
            print(pose.model_dump_json(indent=2))
            return 0
        print("\n".join(pose_lines(pose)))
        return 0

    return run_http_command(args, body)
