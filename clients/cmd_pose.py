"""``sofastslam pose --robot ID``: the latest pose estimate of a live session (REST)."""

from __future__ import annotations

import argparse
import math

from clients.http_client import ServiceClient, add_http_arguments, run_http_command


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pose", help="latest pose estimate of a robot (from `sofastslam serve`)")
    add_http_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    def body(c: ServiceClient) -> int:
        pose = c.pose(args.robot)
        if args.json:
            print(pose.model_dump_json(indent=2))
            return 0
        print(
            f"{pose.robot_id}: x={pose.x:.3f} m  y={pose.y:.3f} m  theta={math.degrees(pose.theta):.2f} deg  "
            f"[{pose.state}]  stamp={pose.stamp_ns / 1e9:.3f} s  "
            f"controls={pose.controls_processed} observations={pose.observations_processed}"
        )
        if pose.covariance is not None:
            sx, sy, st = (math.sqrt(max(pose.covariance[4 * i], 0.0)) for i in range(3))  # row-major 3x3
            print(f"  1-sigma: x {sx:.3f} m, y {sy:.3f} m, theta {math.degrees(st):.2f} deg")
        return 0

    return run_http_command(args, body)
