"""``sofastslam map --robot ID``: the current landmark map of a live session (REST).

Human output (docs/cli.md): a table of landmarks in metres with their 1-sigma; ``--json`` prints
the service's ``MapEstimate`` as it is. Standard library only (clients/http_lite.py), so the
command answers at once.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from typing import Any

from clients.format import degrees, metres, num, plural, sigma, stamp_s, table
from clients.http_lite import add_http_arguments, dumps_indented, require, run_rest_command

__all__ = ["register", "run", "map_lines", "MAP_FIELDS"]

#: the ``MapEstimate`` fields the human output reads (each landmark: id, x, y, covariance)
MAP_FIELDS = ("robot_id", "stamp_ns", "x", "y", "theta", "covariance", "n_eff", "particles", "landmarks")
LANDMARK_FIELDS = ("id", "x", "y", "covariance")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("map", help="landmark map of a robot (from `sofastslam serve`)")
    add_http_arguments(p)
    p.set_defaults(func=run)


def map_lines(m: Mapping[str, Any]) -> list[str]:
    """The human summary of a map estimate (the service's ``MapEstimate`` JSON object): pose, N_eff,
    then one row per landmark."""
    sx, sy, st = (sigma(m["covariance"][4 * i]) for i in range(3))
    lines = [
        f"{m['robot_id']}: {plural(len(m['landmarks']), 'landmark')} at stamp {stamp_s(m['stamp_ns'])} s, "
        f"N_eff {num(m['n_eff'], 3)} of {m['particles']} particles",
        *table(
            ["", "x [m]", "y [m]", "heading [deg]"],
            [["pose", metres(m["x"]), metres(m["y"]), degrees(m["theta"])],
             ["1-sigma", metres(sx), metres(sy), degrees(st)]],
        ),
    ]
    if m["landmarks"]:
        rows = []
        for lm in m["landmarks"]:
            lx, ly = (sigma(lm["covariance"][3 * i]) for i in range(2))  # row-major 2x2 diagonal: [0], [3]
            rows.append([lm["id"], metres(lm["x"]), metres(lm["y"]), metres(lx), metres(ly)])
        lines += ["", *table(["id", "x [m]", "y [m]", "1-sigma x [m]", "1-sigma y [m]"], rows)]
    return lines


def run(args: argparse.Namespace) -> int:
    def body(get: Any) -> int:
        m = require(get(f"/v1/robots/{args.robot}/map"), MAP_FIELDS, "map estimate")
        for lm in m["landmarks"]:
            require(lm, LANDMARK_FIELDS, "landmark estimate")
        print(dumps_indented(m) if args.json else "\n".join(map_lines(m)))
        return 0

    return run_rest_command(args, body)
