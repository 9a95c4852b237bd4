"""``sofastslam experiment noise|particles|timing|pareto``: the paper's experiments as paired Monte Carlo runs.

``pareto``: RMSE against CPU seconds of every estimator at M = 10 ... 3000, with the causal iSAM2 pass
and the batch smoother as points, and opt-in variants (``--variants``; docs/pareto.md).

See :mod:`clients.experiments`. Writes ``runs.csv``, ``results.md``, ``summary.json``,
``meta.json`` and PNG plots into ``--out``; while running, each finished task is appended to
``runs.partial.jsonl`` there and flushed (removed once the outputs are written). Ctrl-C stops the
sweep at once (the workers are terminated) with the finished tasks in that file, and ``--resume``
runs only what is missing, ending with the rows of a sweep never stopped (wall times aside);
docs/experiments.md.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import shlex
import signal
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from clients.experiments import plan as ex
from service.ray_connect import RAY_EXTRA

if TYPE_CHECKING:
    from clients.experiments.backends import Backend
    from clients.experiments.partial import PartialResults

log = logging.getLogger(__name__)


def _noise_pair(text: str) -> tuple[float, float]:
    try:
        r, b = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected SIGMA_R_M,SIGMA_B_DEG such as 0.2,2; got {text!r}") from None
    if not (r > 0 and b > 0 and math.isfinite(r) and math.isfinite(b)):
        raise argparse.ArgumentTypeError(f"noise sigmas must be positive, got {text!r}")
    return r, b


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "experiment",
        help="run the paper's experiments (noise sweep, particle sweep, timing) with statistics",
        description=(
            "Paired Monte Carlo runs of FastSLAM 1.0/2.0, UFastSLAM and SOFastSLAM on the simulated "
            "test bed, with the GTSAM smoother and causal iSAM2 references per seed; writes a CSV of "
            "every run, a markdown report with 95 % confidence intervals and paired differences, "
            "and PNG plots. Each finished run is written at once to OUT/runs.partial.jsonl; Ctrl-C stops "
            "the sweep keeping them, and --resume continues it."
        ),
    )
    p.add_argument("name", choices=sorted(ex.EXPERIMENTS), help="which experiment")
    p.add_argument("--runs", type=int, default=None,
                   help="seeds per setting (default: noise 30, particles 30, timing 10, pareto 30)")  # fmt: skip
    p.add_argument("--seed0", type=int, default=1, help="first seed; seeds are seed0 .. seed0+runs-1 (default 1)")
    p.add_argument("--jobs", type=int, default=None,
                   help="worker processes (default: the number of cores; timing: 1, since runs sharing "
                        "the cores distort each other's wall time); 1 runs in this process")  # fmt: skip
    p.add_argument("--out", default=None, help="output directory (default results/NAME)")
    p.add_argument("--loops", type=int, default=2, help="loops through the waypoints (default 2, the paper's)")
    p.add_argument("--map", default=None, help="map JSON (default: the paper's webmap)")
    p.add_argument("--particles", type=int, nargs="+", default=None,
                   help="M: one value for noise (default 100), the sweep for particles/timing (default 5 10 20 50 100), "
                        "pareto (default 10 30 100 300 1000 3000)")  # fmt: skip
    p.add_argument("--noise", type=_noise_pair, nargs="+", default=None, metavar="R,B",
                   help="measurement noise sigma_r [m],sigma_b [deg]: the levels for noise (default the "
                        "paper's five), one pair for particles/timing (default 0.2,2) and pareto (default 0.1,1)")  # fmt: skip
    p.add_argument("--estimators", nargs="+", choices=list(ex.ESTIMATORS), default=None,
                   help="estimators (default all four)")  # fmt: skip
    p.add_argument("--variants", nargs="+", default=None, metavar="ESTIMATOR:KEY=VALUE,...",
                   help="pareto only: estimators with options run as extra lines at every M, e.g. "
                        "sofastslam:remedy=resample-move,lag=4 (docs/pareto.md)")  # fmt: skip
    p.add_argument("--resume", action="store_true",
                   help="continue the stopped sweep whose finished runs are in OUT/runs.partial.jsonl "
                        "(give the same flags; --jobs may differ)")  # fmt: skip
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run the tasks as Ray tasks: on a new local Ray instance (loopback only; --jobs CPUs) "
                        "when no ADDRESS is given, else on the cluster at ADDRESS ('auto', HOST:PORT); needs "
                        f"{RAY_EXTRA} (docs/ray.md)")  # fmt: skip
    p.add_argument("--ray-logs", default=None, metavar="DIR",
                   help="with --ray: the simulated logs go to the workers by path, as MCAP files in DIR (storage "
                        "every node mounts at the same path), not as Ray objects; they are kept there")  # fmt: skip
    p.add_argument("--allow-dirty", action="store_true",
                   help="run from a source tree with uncommitted changes (refused otherwise); the changed files "
                        "are written into meta.json and results.md")  # fmt: skip
    p.add_argument("--json", action="store_true",
                   help="print a JSON summary on stdout when the sweep ends (output folder, runs, failures, files, "
                        "the meta.json record); progress stays on stderr")  # fmt: skip
    p.add_argument("--report-partial", action="store_true",
                   help="do not run: write the report of the seeds whose every task has finished, read from "
                        "OUT/runs.partial.jsonl of a running or stopped sweep with these flags (the file is left as "
                        "it is: --resume continues the sweep)")  # fmt: skip
    p.add_argument("--from-csv", default=None, metavar="CSV",
                   help="do not run: rebuild the report and plots from an existing runs.csv (and its meta.json)")  # fmt: skip
    p.set_defaults(func=run)


def _build(args: argparse.Namespace) -> ex.Experiment:
    kw: dict[str, object] = {
        "runs": args.runs if args.runs is not None else ex.DEFAULT_RUNS[args.name],
        "seed0": args.seed0,
        "loops": args.loops,
        "map_path": args.map,
        "estimators": tuple(args.estimators) if args.estimators else None,
    }
    if args.name == "noise":
        if args.particles is not None and len(args.particles) != 1:
            raise ValueError("noise takes one --particles value")
        kw["particles"] = args.particles[0] if args.particles else None
        kw["levels"] = tuple(args.noise) if args.noise else None
    elif args.name == "pareto" or args.variants:
        if args.name != "pareto":
            raise ValueError("--variants: expected the pareto experiment")
        if args.noise is not None and len(args.noise) != 1:
            raise ValueError("pareto takes one --noise pair")
        kw["counts"] = tuple(args.particles) if args.particles else None
        kw["noise"] = args.noise[0] if args.noise else None
        kw["variants"] = tuple(args.variants) if args.variants else None
    else:
        if args.noise is not None and len(args.noise) != 1:
            raise ValueError(f"{args.name} takes one --noise pair")
        kw["counts"] = tuple(args.particles) if args.particles else None
        kw["noise"] = args.noise[0] if args.noise else None
    return ex.make_experiment(args.name, **kw)


def canonical_command(exp: ex.Experiment, jobs: int, out: Path, args: argparse.Namespace | None = None) -> str:
    """The full command line (every setting explicit) that reproduces ``exp`` (with ``args``' backend flags)."""
    sc = exp.settings[0].scenario
    parts = ["sofastslam", "experiment", exp.name, "--runs", str(len(exp.seeds)), "--seed0", str(exp.seeds[0]),
             "--jobs", str(jobs), "--out", str(out), "--loops", str(sc.loops)]  # fmt: skip
    if sc.map_path:
        parts += ["--map", sc.map_path]
    if exp.name == "noise":
        parts += ["--particles", str(exp.settings[0].particles), "--noise"]
        parts += [f"{s.scenario.sigma_r_m:g},{s.scenario.sigma_b_deg:g}" for s in exp.settings]
    elif exp.name == "pareto":
        from clients.experiments.pareto import pareto_flags

        parts += pareto_flags(exp)
    else:
        parts += ["--particles"] + [str(s.particles) for s in exp.settings]
        parts += ["--noise", f"{sc.sigma_r_m:g},{sc.sigma_b_deg:g}"]
    if exp.name != "pareto":
        parts += ["--estimators", *exp.estimators]
    if args is not None and getattr(args, "ray", None):
        parts += ["--ray"] + ([] if args.ray == "local" else [args.ray])
        if args.ray_logs:
            parts += ["--ray-logs", args.ray_logs]
    if args is not None and getattr(args, "allow_dirty", False):
        parts.append("--allow-dirty")
    return shlex.join(parts)


def _report_module(name: str) -> Any:
    """The module whose ``write_outputs(out, rows, meta)`` writes this experiment's report."""
    if name == "pareto":
        from clients.experiments import pareto_report

        return pareto_report
    from clients.experiments import report

    return report


def _from_csv(args: argparse.Namespace) -> int:
    from clients.experiments import provenance, rows_io

    csv_path = Path(args.from_csv)
    rows = rows_io.read_rows(csv_path)
    if not rows:
        raise ValueError(f"{csv_path}: no rows")
    meta_path = csv_path.with_name("meta.json")
    if meta_path.exists():
        meta = json.loads(meta_path.read_text())
    else:
        meta = {"experiment": args.name, "command": f"(rebuilt from {csv_path})",
                "software_version": provenance.software_version(), "git": provenance.git_revision(),
                "machine": provenance.machine_info(), "jobs": 0, "seeds": sorted({int(r["seed"]) for r in rows})}  # fmt: skip
    out = Path(args.out) if args.out else csv_path.parent
    _report_module(args.name).write_outputs(out, rows, meta)
    print(f"rebuilt {out} from {csv_path}", file=sys.stderr)
    return 0


@contextlib.contextmanager
def _sigterm_as_interrupt(got: list[int]) -> Iterator[None]:
    """SIGTERM stops the sweep as Ctrl-C does (finished tasks kept, workers ended); appends it to ``got``."""

    def handler(signum: int, frame: object) -> None:
        got.append(signum)
        raise KeyboardInterrupt

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old if old is not None else signal.SIG_DFL)


def _open_partial(path: Path, exp: ex.Experiment, command: str, resume: bool) -> PartialResults:
    from clients.experiments.partial import PartialResults

    if resume:
        return PartialResults.resume(path, exp)
    n = PartialResults.finished_tasks(path)
    if n:
        raise ValueError(f"{path} holds {n} finished tasks of a stopped sweep: continue it with --resume "
                         "(same flags), or delete the file to start over")  # fmt: skip
    return PartialResults.start(path, exp, command)


def run(args: argparse.Namespace) -> int:
    if args.from_csv:
        if args.resume:
            raise ValueError("--resume and --from-csv: expected one of them")
        return _from_csv(args)
    exp = _build(args)
    if not exp.seeds:
        raise ValueError("--runs must be >= 1")
    if any(s.particles < 1 for s in exp.settings if not (exp.name == "pareto" and s.name == "references")):
        raise ValueError("--particles must be >= 1")
    if args.loops < 1:
        raise ValueError("--loops must be >= 1")
    jobs = args.jobs if args.jobs is not None else (1 if exp.name == "timing" else (os.cpu_count() or 1))
    if jobs < 1:
        raise ValueError("--jobs must be >= 1")
    if getattr(args, "report_partial", False):
        return _report_partial(args, exp, jobs)
    if args.ray_logs and not args.ray:
        raise ValueError("--ray-logs: expected --ray as well (the local pool simulates each log in its worker)")
    from clients.experiments import provenance

    out = Path(args.out) if args.out else Path("results") / exp.name
    git = provenance.git_state(exclude=out, allow_dirty=args.allow_dirty)
    if git["dirty"] and not args.allow_dirty:
        raise ValueError(provenance.dirty_error(git))
    backend = _backend(args, jobs)  # Ray started (or reached) now: a missing extra or cluster fails before any file
    try:
        return _sweep(args, exp, jobs, out, git, backend)
    finally:
        close = getattr(backend, "close", None)
        if close is not None:
            close()


def _report_partial(args: argparse.Namespace, exp: ex.Experiment, jobs: int) -> int:
    """``--report-partial``: the report of the complete seeds in OUT/runs.partial.jsonl (the file untouched)."""
    from dataclasses import replace

    from clients.experiments import provenance
    from clients.experiments.partial import PARTIAL_NAME
    from clients.experiments.partial_report import complete_seed_rows
    from clients.experiments.runner import join_rows

    if args.resume:
        raise ValueError("--report-partial and --resume: expected one of them")
    out = Path(args.out) if args.out else Path("results") / exp.name
    runs, refs, seeds, header = complete_seed_rows(out / PARTIAL_NAME, exp)
    part = replace(exp, seeds=tuple(seeds))
    git = provenance.git_state(exclude=out, allow_dirty=True)
    meta = provenance.experiment_meta(part, header.get("command", canonical_command(exp, jobs, out, args)), jobs, git=git)
    if exp.name == "pareto":
        from clients.experiments.pareto import reproduce_one_row

        meta["reproduce_one_row"] = reproduce_one_row(part)
    meta["partial"] = {"complete_seeds": len(seeds), "planned_seeds": len(exp.seeds), "started": header.get("started"),
                       "note": "written from runs.partial.jsonl while the sweep ran; continue it with --resume"}  # fmt: skip
    meta["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    rows = join_rows(exp, runs, refs)
    paths = _report_module(exp.name).write_outputs(out, rows, meta)
    print(f"{exp.name}: report of {len(seeds)} complete seeds of {len(exp.seeds)} ({len(rows)} runs); wrote "
          + ", ".join(p.name for p in paths), file=sys.stderr)  # fmt: skip
    return 0


def _backend(args: argparse.Namespace, jobs: int) -> Backend:
    from clients.experiments.backends import make_backend

    if not args.ray:
        return make_backend(jobs)
    from clients.experiments.ray_backend import RayBackend

    local = args.ray == "local"
    given = args.jobs is not None
    b = RayBackend(None if local else args.ray, num_cpus=jobs if local else None, logs_dir=args.ray_logs,
                   max_in_flight=2 * jobs if (given and not local) else None)  # fmt: skip
    b.connect()
    return b


def _sweep(args: argparse.Namespace, exp: ex.Experiment, jobs: int, out: Path, git: dict[str, Any],
           backend: Backend) -> int:  # fmt: skip
    from clients.experiments import provenance
    from clients.experiments.partial import PARTIAL_NAME
    from clients.experiments.runner import run_experiment

    out.mkdir(parents=True, exist_ok=True)
    command = canonical_command(exp, jobs, out, args)
    partial = _open_partial(out / PARTIAL_NAME, exp, command, args.resume)
    describe = getattr(backend, "describe", None)
    meta = provenance.experiment_meta(exp, command, jobs, git=git, backend=describe() if describe else None)
    if exp.name == "pareto":
        from clients.experiments.pareto import reproduce_one_row

        meta["reproduce_one_row"] = reproduce_one_row(exp)
    if git["dirty"]:
        log.warning("running from a dirty tree (--allow-dirty): %d changed files, written into meta.json", len(git["changed"]))
    n_tasks = len(ex.build_tasks(exp))
    n_runs = sum(not isinstance(t, ex.ReferenceTask) for t in ex.build_tasks(exp))
    where = f"{jobs} job(s)" if backend.name != "ray" else f"ray ({meta['backend']['cpus']} CPUs at {meta['backend']['address']})"
    print(f"{exp.name}: {n_runs} runs ({len(exp.settings)} settings x {len(exp.estimators)} estimators x "
          f"{len(exp.seeds)} seeds) on {where} -> {out}", file=sys.stderr)  # fmt: skip
    if args.resume:
        meta["resumed"] = {"tasks_finished_before": len(partial.done), "first_started": partial.header.get("started")}
        print(f"{exp.name}: resuming: {len(partial.done)} of {n_tasks} tasks finished before", file=sys.stderr)
    t0 = time.perf_counter()
    got: list[int] = []  # the signal that stopped the sweep, if SIGTERM
    try:
        with _sigterm_as_interrupt(got):
            rows = run_experiment(exp, jobs=jobs, on_result=partial.record, done=partial.done, backend=backend)
    except KeyboardInterrupt:
        partial.close()
        have = len(partial.done) + partial.written
        print(f"\n{exp.name}: stopped after {time.perf_counter() - t0:.1f} s; {have} of {n_tasks} tasks finished, "
              f"kept in {partial.path}; continue with:\n  {command} --resume", file=sys.stderr)  # fmt: skip
        return 128 + (got[0] if got else signal.SIGINT)
    meta["wall_time_s"] = time.perf_counter() - t0
    meta["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    paths = _report_module(exp.name).write_outputs(out, rows, meta)
    partial.remove()
    bad = sum(r["status"] != "ok" for r in rows)
    print(f"{exp.name}: {len(rows)} runs in {meta['wall_time_s']:.0f} s ({bad} failed or diverged); wrote "
          + ", ".join(p.name for p in paths), file=sys.stderr)  # fmt: skip
    if getattr(args, "json", False):
        print(json.dumps({"experiment": exp.name, "out": str(out), "runs": len(rows), "failed_or_diverged": bad,
                          "files": [str(p) for p in paths], "meta": meta}, indent=2, default=str))
    return 0
