"""``sofastslam status [--robot ID]``: a session's tracking state and counters, or the robot list (REST)."""

from __future__ import annotations

import argparse
import json

from clients.http_client import ServiceClient, add_http_arguments, run_http_command


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("status", help="tracking state and counters of a robot (from `sofastslam serve`)")
    add_http_arguments(p, robot=False)
    p.add_argument("--robot", default=None, help="robot id (default: list every robot)")
    p.set_defaults(func=run)


def _counts(d: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(d.items())) or "none"


def run(args: argparse.Namespace) -> int:
    def body(c: ServiceClient) -> int:
        if args.robot is None:
            robots = c.robots()
            if args.json:
                print(json.dumps([r.model_dump() for r in robots], indent=2))
                return 0
            if not robots:
                print("no robots")
            for r in robots:
                print(
                    f"{r.id:<20} {r.state:<9} {r.estimator:<11} controls {r.controls_processed:>7} "
                    f"observations {r.observations_processed:>6}{'  (closed)' if r.closed else ''}"
                )
            return 0
        s = c.status(args.robot)
        if args.json:
            print(s.model_dump_json(indent=2))
            return 0
        neff = "-" if s.n_eff is None else f"{s.n_eff:.1f}"
        nis = "-" if s.nis_mean is None else f"{s.nis_mean:.2f} (99% bound {s.nis_bound_99})"
        print(f"robot          {s.robot_id} ({s.estimator}, {s.particles} particles, seed {s.seed})")
        print(f"state          {s.state}{' - ' + s.state_reason if s.state_reason else ''}")
        print(f"N_eff          {neff}    NIS {nis}")
        print(f"processed      controls {s.controls_processed}, observations {s.observations_processed}, pending {s.pending}")
        print(f"rejected       {_counts(s.rejected)}")
        print(f"dropped        {_counts(s.dropped)}")
        print(f"late           {_counts(s.late)}    seq gaps {_counts(s.seq_gaps)}")
        if s.time_jump_back:
            print(f"time jump back at {s.time_jump_back_stamp_ns} ns: dropping input until a reset")
        print(f"recording      {s.recording or 'off'}")
        return 0

    return run_http_command(args, body)
