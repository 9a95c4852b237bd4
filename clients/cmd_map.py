"""``sofastslam map --robot ID``: the current landmark map of a live session (REST)."""

from __future__ import annotations

import argparse
import math

from clients.http_client import ServiceClient, add_http_arguments, run_http_command


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("map", help="landmark map of a robot (from `sofastslam serve`)")
    add_http_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    def body(c: ServiceClient) -> int:
        m = c.map(args.robot)
        if args.json:
            print(m.model_dump_json(indent=2))
            return 0
        print(
            f"{m.robot_id}: {len(m.landmarks)} landmarks, pose x={m.x:.3f} y={m.y:.3f} "
            f"theta={math.degrees(m.theta):.2f} deg, N_eff {m.n_eff:.1f}/{m.particles}"
        )
        print(f"{'id':>6} {'x [m]':>10} {'y [m]':>10} {'sx [m]':>8} {'sy [m]':>8}")
        for lm in m.landmarks:
            sx, sy = (math.sqrt(max(lm.covariance[3 * i], 0.0)) for i in range(2))  # row-major 2x2: [0], [3]
            print(f"{lm.id:>6} {lm.x:>10.3f} {lm.y:>10.3f} {sx:>8.3f} {sy:>8.3f}")
        return 0

    return run_http_command(args, body)
