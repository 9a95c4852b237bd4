"""``sofastslam run``: run one estimator over an MCAP log and report its accuracy against the log's truth.

Position RMSE is the paper's eq. 39 on the weighted-mean position after every control (truth paired
by stamp as in ``sofastslam score``); wall time is the estimator's time over the log, excluding process
start-up and one-time compilation (``estimators.runner.run_sequence`` warms the kernels up first).

Library entry points (used by ``clients/experiments.py`` so a direct run is reproduced exactly):
:func:`estimator_rng` (the seeding convention) and :func:`run_and_score`.
"""

from __future__ import annotations

import argparse
import inspect
import json
import logging
from typing import Any

from clients.cli_inputs import named, require_controls, require_file
from estimators.base import estimator_names
from estimators.sequence import Sequence
from service.scoring import estimator_rng
from service.scoring import run_and_score as _score

__all__ = ["register", "run", "run_lines", "estimator_rng", "run_and_score"]

log = logging.getLogger(__name__)


TIME_UPDATES = ("equivariant", "per-particle")


def run_and_score(
    seq: Sequence, estimator: str, particles: int, seed: int, time_update: str | None = None
) -> dict[str, Any]:
    """What ``sofastslam run`` reports for ``seq``: ``position_rmse_m``, ``final_position_error_m``,
    ``heading_rmse_rad``, ``nees_pose_mean``, ``wall_time_s``, ``n_controls``, ``n_epochs``.

    ``time_update`` (SOFastSLAM, FastSLAM 2.0; docs/equivariant.md): None or ``"equivariant"`` is
    the estimators' default; ``"per-particle"`` is passed as ``options={"time_update": ...}``.
    """
    if particles < 1:
        raise ValueError(f"--particles must be >= 1, got {particles}")
    if estimator not in estimator_names():
        raise ValueError(f"unknown estimator {estimator!r}; expected one of {estimator_names()}")
    if time_update is not None and time_update not in TIME_UPDATES:
        raise ValueError(f"--time-update must be one of {list(TIME_UPDATES)}, got {time_update!r}")
    if time_update in (None, TIME_UPDATES[0]):
        out = _score(seq, estimator, particles, seed)
    elif "options" in inspect.signature(_score).parameters:
        out = _score(seq, estimator, particles, seed, options={"time_update": time_update})
    else:
        raise ValueError(
            "--time-update per-particle needs service.scoring.run_and_score(..., options=...) (not in this build); "
            "use 'sofastslam bench --time-update per-particle'"
        )
    out.update(estimator=estimator, particles=int(particles), seed=int(seed), time_update=time_update or TIME_UPDATES[0])
    return out


def run_lines(res: dict[str, Any], duration_s: float) -> list[str]:
    """The human summary of :func:`run_and_score`'s result (units as in every command: docs/cli.md)."""
    from clients.format import degrees, fields, metres, num, seconds

    wall = res["wall_time_s"]
    rtf = duration_s / wall if wall > 0 else None
    return fields([
        ("estimator", f"{res['estimator']} (M = {res['particles']} particles, seed {res['seed']}"
                      + (f", {res['time_update']} time update)" if res.get("time_update") else ")")),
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
    p.add_argument("--time-update", choices=TIME_UPDATES, default=TIME_UPDATES[0],
                   help="time update of sofastslam and fastslam2 (docs/equivariant.md; default %(default)s)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from service.mcaplog import LogError, read_sequence

    require_file(args.log)
    try:
        seq = read_sequence(args.log)
    except LogError as exc:
        raise named(args.log, exc) from None
    require_controls(args.log, seq)
    if seq.truth_poses is None or not len(seq.truth_poses):
        raise ValueError(f"{args.log}: the log has no /truth messages; expected ground truth to score against "
                         "(use 'sofastslam score' for the references)")
    res = run_and_score(seq, args.estimator, args.particles, args.seed, args.time_update)
    if args.json:
        print(json.dumps(res, sort_keys=True))
        return 0

    print("\n".join(run_lines(res, seq.duration_s())))
    return 0
