"""``sofastslam real-data --out docs/results``: regenerate the real-data results page.

Imports UTIAS MRCLAM Dataset 1 (robots 1-5), Victoria Park and GTSAM's Victoria Park graph from
``--datasets`` (default ``../shared/datasets``), runs the estimators and the GTSAM smoother, and
writes ``real-data.md``, ``real-data.json`` and the PNG plots into ``--out``.
"""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from clients.real_data import default_datasets, evaluate, write_json
from clients.real_data_page import write_page
from estimators.base import estimator_names


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("real-data", help="evaluate the estimators on the real datasets and write docs/results/real-data.md")
    p.add_argument("--out", default="docs/results", help="output folder (default docs/results)")
    p.add_argument("--datasets", default=None, help="folder holding utias_mrclam_dataset1/ and victoria_park/ (default ../shared/datasets)")
    p.add_argument("--estimators", default="sofastslam,fastslam2", help="comma-separated (default sofastslam,fastslam2)")
    p.add_argument("--particles", type=int, default=100, help="M (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of each filter run (default 0)")
    p.add_argument("--robots", default="1,2,3,4,5", help="MRCLAM robots (default 1,2,3,4,5)")
    p.add_argument("--parts", default="mrclam,victoria,gtsam", help="which datasets (default mrclam,victoria,gtsam)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    ests = [e.strip() for e in args.estimators.split(",") if e.strip()]
    unknown = [e for e in ests if e not in estimator_names()]
    if unknown or not ests:
        raise ValueError(f"--estimators: expected names from {estimator_names()}, got {args.estimators!r}")
    parts = tuple(p.strip() for p in args.parts.split(",") if p.strip())
    if not parts or any(p not in ("mrclam", "victoria", "gtsam") for p in parts):
        raise ValueError(f"--parts: expected some of mrclam,victoria,gtsam, got {args.parts!r}")
    robots = [int(r) for r in args.robots.split(",")]
    datasets = Path(args.datasets) if args.datasets else default_datasets()
    if not datasets.is_dir():
        raise FileNotFoundError(f"{datasets}: no datasets folder (expected utias_mrclam_dataset1/, victoria_park/)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = evaluate(datasets, ests, particles=args.particles, seed=args.seed, robots=robots, parts=parts)
    command = _command(args)
    page = write_page(res, out, command)
    write_json(res, out / "real-data.json")
    print(f"wrote {page} and {out / 'real-data.json'} ({res['total_wall_time_s']} s)")
    return 0


def _command(args: argparse.Namespace) -> str:
    """The command line that reproduces this run (non-default flags spelled out)."""
    words = ["sofastslam", "real-data", "--out", str(args.out)]
    defaults = {"datasets": None, "estimators": "sofastslam,fastslam2", "particles": 100, "seed": 0,
                "robots": "1,2,3,4,5", "parts": "mrclam,victoria,gtsam"}
    for key, default in defaults.items():
        value = getattr(args, key)
        if value != default:
            words += [f"--{key}", str(value)]
    return " ".join(shlex.quote(w) for w in words)
