"""``sofastslam run``: run one estimator over an MCAP log and report its accuracy against the log's truth.

Position RMSE is the paper's eq. 39 on the weighted-mean position after every control (truth paired
by stamp as in ``sofastslam score``); wall time is the estimator's time over the log, excluding process
start-up and one-time compilation (``estimators.runner.run_sequence`` warms the kernels up first).

Library entry points (used by ``clients/experiments.py`` so a direct run is reproduced exactly):
:func:`estimator_rng` (the seeding convention) and :func:`run_and_score`.
"""

from __future__ import annotations

import argparse
import json
import logging
from typing import Any

from clients.cli_inputs import named, require_controls, require_file
from estimators.base import estimator_names
from estimators.sequence import Sequence
from service.scoring import estimator_rng
from service.scoring import run_and_score as _score

__all__ = ["register", "run", "run_lines", "estimator_rng", "estimator_options", "run_and_score"]

log = logging.getLogger(__name__)


TIME_UPDATES = ("equivariant", "per-particle")


def estimator_options(
    estimator: str, particles: int, time_update: str | None = None, options: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The options :func:`run_and_score` passes, checked (one ``ValueError`` line naming what was expected):
    ``options`` (:func:`clients.estimator_options.check_options`) plus ``time_update`` unless it is the default."""
    from clients.estimator_options import check_options

    if particles < 1:
        raise ValueError(f"--particles must be >= 1, got {particles}")
    if estimator not in estimator_names():
        raise ValueError(f"unknown estimator {estimator!r}; expected one of {estimator_names()}")
    if time_update is not None and time_update not in TIME_UPDATES:
        raise ValueError(f"--time-update must be one of {list(TIME_UPDATES)}, got {time_update!r}")
    opts = dict(options or {})
    if time_update is not None and "time_update" in opts:
        raise ValueError(f"--time-update {time_update} and --option time_update={opts['time_update']}: "
                         "expected the time update given once")  # fmt: skip
    check_options(estimator, opts, particles)
    tu = opts.get("time_update", time_update)
    if tu not in (None, TIME_UPDATES[0]):
        opts["time_update"] = tu
    return opts


def run_and_score(
    seq: Sequence,
    estimator: str,
    particles: int,
    seed: int,
    time_update: str | None = None,
    options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """What ``sofastslam run`` reports for ``seq``: ``position_rmse_m``, ``final_position_error_m``,
    ``heading_rmse_rad``, ``nees_pose_mean``, ``wall_time_s``, ``n_controls``, ``n_epochs``.

    ``time_update`` (SOFastSLAM, FastSLAM 2.0; docs/equivariant.md): None or ``"equivariant"`` is
    the estimators' default; ``"per-particle"`` is passed as ``options={"time_update": ...}``.
    ``options``: the estimator's options (``run --option KEY=VALUE``, docs/cli.md "Estimator options"),
    checked first (:func:`estimator_options`); the result then has ``options``.
    """
    opts = estimator_options(estimator, particles, time_update, options)
    tu = opts.get("time_update", TIME_UPDATES[0])
    out = _score(seq, estimator, particles, seed, options=opts or None)
    out.update(estimator=estimator, particles=int(particles), seed=int(seed), time_update=tu or TIME_UPDATES[0])
    if options:
        out["options"] = dict(options)
    return out


def run_lines(res: dict[str, Any], duration_s: float) -> list[str]:
    """The human summary of :func:`run_and_score`'s result (units as in every command: docs/cli.md)."""
    from clients.format import degrees, fields, metres, num, seconds

    wall = res["wall_time_s"]
    rtf = duration_s / wall if wall > 0 else None
    opts = "".join(f", {k}={v}" for k, v in res.get("options", {}).items() if k != "time_update")
    return fields([
        ("estimator", f"{res['estimator']} (M = {res['particles']} particles, seed {res['seed']}"
                      + (f", {res['time_update']} time update" if res.get("time_update") else "") + opts + ")"),
        ("controls / epochs", f"{res['n_controls']} / {res['n_epochs']}"),
        ("position RMSE", f"{metres(res['position_rmse_m'])} m"),
        ("final position error", f"{metres(res['final_position_error_m'])} m"),
        ("heading RMSE", f"{degrees(res['heading_rmse_rad'])} deg"),
        ("mean pose NEES", f"{num(res['nees_pose_mean'], 3)} (3 if consistent)"),
        ("wall time", f"{seconds(wall)} s (real-time factor {num(rtf, 3)} over {seconds(duration_s)} s of log)"),
    ])


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run an estimator over an MCAP log; print RMSE vs truth and wall time")
    p.add_argument("log", help="MCAP log (e.g. from 'sofastslam simulate')")
    p.add_argument("--estimator", default="sofastslam", choices=estimator_names(), help="(default %(default)s)")
    p.add_argument("--particles", "-M", type=int, default=100, help="number of particles (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="estimator random seed (default %(default)s)")
    p.add_argument("--time-update", choices=TIME_UPDATES, default=None,
                   help=f"time update of sofastslam and fastslam2 (docs/equivariant.md; default {TIME_UPDATES[0]})")
    p.add_argument("--option", action="append", metavar="KEY=VALUE", dest="options",
                   help="an estimator option, repeatable (e.g. islands=4 of sofastslam-islands, lag=3 of sofastslam-rm; "
                   "docs/cli.md, 'Estimator options')")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from clients.estimator_options import options_from_args
    from service.mcaplog import LogError, read_sequence

    options = options_from_args(args.options)
    estimator_options(args.estimator, args.particles, args.time_update, options)  # refused before the log is read
    require_file(args.log)
    try:
        seq = read_sequence(args.log)
    except LogError as exc:
        raise named(args.log, exc) from None
    require_controls(args.log, seq)
    if seq.truth_poses is None or not len(seq.truth_poses):
        raise ValueError(f"{args.log}: the log has no /truth messages; expected ground truth to score against "
                         "(use 'sofastslam score' for the references)")
    res = run_and_score(seq, args.estimator, args.particles, args.seed, args.time_update, options)
    if args.json:
        print(json.dumps(res, sort_keys=True))
        return 0

    print("\n".join(run_lines(res, seq.duration_s())))
    return 0
