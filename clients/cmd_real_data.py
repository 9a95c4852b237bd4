"""``sofastslam real-data --out docs/results``: regenerate the real-data results page.

Imports UTIAS MRCLAM Dataset 1 (robots 1-5), Victoria Park and GTSAM's Victoria Park graph from
``--datasets`` (default ``../shared/datasets``), runs the estimators and the GTSAM smoother, and
writes ``real-data.md``, ``real-data.json`` and the PNG plots into ``--out``.

``--parts mrclam6`` (MRCLAM Dataset 6, every robot's Vicon truth; ``clients/real_data_dataset6.py``)
scores ``--dataset6-estimators`` over ``--seeds`` seeds and writes ``real-data-dataset6.json`` and
the page's Dataset 6 section (replaced in place when the other parts are not run).
"""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

import json
import logging
import time

from clients.real_data import _environment, default_datasets, evaluate, write_json
from clients.real_data_dataset6 import VARIANTS, evaluate_dataset6
from clients.real_data_page import write_page
from clients.real_data_page6 import dataset6_section, replace_section
from estimators.base import estimator_names

PARTS = ("mrclam", "victoria", "gtsam", "mrclam6")
DEFAULTS = {"datasets": None, "estimators": "sofastslam,fastslam2", "particles": 100, "seed": 0,
            "robots": "1,2,3,4,5", "parts": "mrclam,victoria,gtsam,mrclam6",
            "dataset6_estimators": "sofastslam,fastslam2,ufastslam,fastslam1", "seeds": 10,
            "variants": "files,default", "jobs": 1}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("real-data", help="evaluate the estimators on the real datasets and write docs/results/real-data.md")
    p.add_argument("--out", default="docs/results", help="output folder (default docs/results)")
    p.add_argument("--datasets", default=None, help="folder holding utias_mrclam_dataset1/ and victoria_park/ (default ../shared/datasets)")
    p.add_argument("--estimators", default="sofastslam,fastslam2", help="comma-separated (default sofastslam,fastslam2)")
    p.add_argument("--particles", type=int, default=100, help="M (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of each filter run (default 0)")
    p.add_argument("--robots", default="1,2,3,4,5", help="MRCLAM robots (default 1,2,3,4,5)")
    p.add_argument("--parts", default=DEFAULTS["parts"], help=f"which datasets (default {DEFAULTS['parts']})")
    p.add_argument("--dataset6-estimators", default=DEFAULTS["dataset6_estimators"],
                   help=f"estimators on Dataset 6 (default {DEFAULTS['dataset6_estimators']})")
    p.add_argument("--seeds", type=int, default=DEFAULTS["seeds"], help="Dataset 6: estimator seeds 0..N-1 (default 10)")
    p.add_argument("--variants", default=DEFAULTS["variants"], help=f"Dataset 6 import variants (default {DEFAULTS['variants']})")
    p.add_argument("--jobs", type=int, default=1, help="Dataset 6: worker processes, one (variant, robot) each (default 1)")
    p.set_defaults(func=run)


def _names(text: str, allowed: list[str] | tuple[str, ...], flag: str) -> list[str]:
    names = [e.strip() for e in text.split(",") if e.strip()]
    if not names or any(n not in allowed for n in names):
        raise ValueError(f"{flag}: expected comma-separated names from {list(allowed)}, got {text!r}")
    return names


def run(args: argparse.Namespace) -> int:
    ests = _names(args.estimators, estimator_names(), "--estimators")
    parts = tuple(_names(args.parts, PARTS, "--parts"))
    ests6 = _names(args.dataset6_estimators, estimator_names(), "--dataset6-estimators")
    variants = _names(args.variants, tuple(VARIANTS), "--variants")
    if args.seeds < 1 or args.jobs < 1:
        raise ValueError(f"--seeds and --jobs: expected integers >= 1, got {args.seeds} and {args.jobs}")
    robots = [int(r) for r in args.robots.split(",")]
    datasets = Path(args.datasets) if args.datasets else default_datasets()
    if not datasets.is_dir():
        raise FileNotFoundError(f"{datasets}: no datasets folder (expected utias_mrclam_dataset1/, victoria_park/)")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    command = _command(args)
    others = tuple(p for p in parts if p != "mrclam6")
    res6 = None
    if "mrclam6" in parts:
        env = _environment()
        t0 = time.perf_counter()
        res6 = evaluate_dataset6(
            datasets / "utias_mrclam_dataset6", robots, ests6, particles=args.particles, seeds=args.seeds,
            variants=variants, jobs=args.jobs,
            on_done=lambda r: logging.getLogger(__name__).info("dataset 6: %s robot %s done", r["variant"], r["robot"]),
        )
        res6["environment"] = env
        res6["wall_time_s"] = time.perf_counter() - t0
        for v in res6["variants"].values():
            v["environment"], v["wall_time_s"], v["command"] = env, res6["wall_time_s"], command
        res6 = _merge_previous(res6, out / "real-data-dataset6.json")
        (out / "real-data-dataset6.json").write_text(json.dumps(res6, indent=2, sort_keys=True, allow_nan=False) + "\n")
        print(f"wrote {out / 'real-data-dataset6.json'} ({res6['wall_time_s']:.0f} s)")
    if others:
        res = evaluate(datasets, ests, particles=args.particles, seed=args.seed, robots=robots, parts=others)
        if res6 is not None:
            res["mrclam6"] = res6
        page = write_page(res, out, command)
        res.pop("mrclam6", None)
        write_json(res, out / "real-data.json")
        print(f"wrote {page} and {out / 'real-data.json'} ({res['total_wall_time_s']} s)")
    elif res6 is not None:
        page = out / "real-data.md"
        replace_section(page, dataset6_section(res6, command, res6["environment"]))
        print(f"wrote the Dataset 6 section of {page}")
    return 0


def _merge_previous(res6: dict, path: Path) -> dict:
    """Keep the variants of an earlier run in ``path`` that this run did not compute, when it used
    the same robots, estimators, particles and seeds (``--variants files`` then ``--variants default``
    builds one table; each variant keeps its own commit and date)."""
    if not path.is_file():
        return res6
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        return res6
    same = all(old.get(k) == res6.get(k) for k in ("particles", "seeds"))
    robots = lambda r: sorted(next(iter(r["variants"].values()))["robots"]) if r.get("variants") else []  # noqa: E731
    if not same or robots(old) != robots(res6):
        return res6
    merged = dict(res6)
    merged["variants"] = {**{k: v for k, v in old["variants"].items() if k not in res6["variants"]}, **res6["variants"]}
    order = [k for k in VARIANTS if k in merged["variants"]]
    merged["variants"] = {k: merged["variants"][k] for k in order}
    merged["wall_time_s"] = sum(float(v.get("wall_time_s") or 0.0) for v in merged["variants"].values())
    merged["estimators"] = sorted({e for v in merged["variants"].values() for r in v["robots"].values() for e in r["filters"]})
    return merged


def _command(args: argparse.Namespace) -> str:
    """The command line that reproduces this run (non-default flags spelled out)."""
    words = ["sofastslam", "real-data", "--out", str(args.out)]
    for key, default in DEFAULTS.items():
        value = getattr(args, key)
        if value != default and not (key == "jobs"):
            words += [f"--{key.replace('_', '-')}", str(value)]
    return " ".join(shlex.quote(w) for w in words)
