"""``sofastslam bench-startup``: how long the command line takes to start (docs/cli.md).

Runs ``python -m clients.cli ARGS`` in fresh interpreters, ``--repeat`` times per command, and
prints the minimum and median wall time; then, from ``python -X importtime``, the slowest imports
of each command (cumulative microseconds as Python reports them). ``pose``, ``map`` and ``status``
need a running service at ``--url`` (they are timed as they answer, or fail, there).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import time
from typing import Any

from clients.format import seconds, table

__all__ = ["register", "run", "time_command", "slowest_imports"]

DEFAULT_COMMANDS = ("--help", "pose --help", "pose", "map", "status")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench-startup", help="time the start-up of `sofastslam --help`, pose, map and status")
    p.add_argument("--commands", default=",".join(DEFAULT_COMMANDS),
                   help="comma-separated argument lists (default %(default)s)")
    p.add_argument("--url", default=None, help="service URL passed to pose, map, status (default: their own default)")
    p.add_argument("--robot", default="sim", help="robot id for pose and map (default %(default)s)")
    p.add_argument("--repeat", type=int, default=7, help="runs per command (default %(default)s)")
    p.add_argument("--top", type=int, default=5, help="slowest imports shown per command (default %(default)s; 0: none)")
    p.add_argument("--json", action="store_true", help="print one JSON object per command")
    p.set_defaults(func=run)


def _argv(command: str, url: str | None, robot: str) -> list[str]:
    argv = shlex.split(command)
    if argv and argv[0] in ("pose", "map", "status") and "--help" not in argv:
        if url is not None:
            argv += ["--url", url]
        if argv[0] != "status":
            argv += ["--robot", robot]
    return argv


def time_command(argv: list[str], repeat: int) -> dict[str, Any]:
    """Wall seconds of ``repeat`` fresh ``python -m clients.cli ARGV`` runs, and the last exit code."""
    walls, code = [], 0
    for _ in range(repeat):
        t0 = time.perf_counter()
        code = subprocess.run([sys.executable, "-m", "clients.cli", *argv], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, env=os.environ.copy()).returncode
        walls.append(time.perf_counter() - t0)
    return {"argv": argv, "min_s": min(walls), "median_s": statistics.median(walls), "exit_code": code,
            "runs": repeat}


def slowest_imports(argv: list[str], top: int) -> list[tuple[str, int]]:
    """The ``top`` imports made directly by the command (not nested) with the largest cumulative time (us)
    under ``-X importtime``."""
    r = subprocess.run([sys.executable, "-X", "importtime", "-m", "clients.cli", *argv], capture_output=True, text=True)
    found: list[tuple[str, int]] = []
    for line in r.stderr.splitlines():
        if not line.startswith("import time:") or "|" not in line:
            continue
        _, cumulative, name = line[len("import time:"):].split("|")
        if cumulative.strip().isdigit() and not name.startswith("  "):  # nested imports are indented further
            found.append((name.strip(), int(cumulative)))
    return sorted(found, key=lambda kv: -kv[1])[:top]


def run(args: argparse.Namespace) -> int:
    if args.repeat < 1:
        raise ValueError(f"--repeat must be >= 1, got {args.repeat}")
    rows, results = [], []
    for command in (c.strip() for c in args.commands.split(",") if c.strip()):
        argv = _argv(command, args.url, args.robot)
        res = time_command(argv, args.repeat)
        res["slowest_imports_us"] = dict(slowest_imports(argv, args.top)) if args.top > 0 else {}
        results.append(res)
        if args.json:
            print(json.dumps(res), flush=True)
        rows.append([f"sofastslam {command}", seconds(res["min_s"], 3), seconds(res["median_s"], 3), res["exit_code"]])
    if args.json:
        return 0
    print(f"{args.repeat} runs per command, fresh interpreters ({os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f})")
    print("\n".join(table(["command", "min [s]", "median [s]", "exit code"], rows)))
    for res in results:
        if res["slowest_imports_us"]:
            slow = ", ".join(f"{name} {seconds(us / 1e6, 3)} s" for name, us in res["slowest_imports_us"].items())
            print(f"  sofastslam {' '.join(res['argv'])}: slowest imports {slow}")
    return 0
