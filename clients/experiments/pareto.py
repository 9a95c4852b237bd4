"""The ``pareto`` experiment's plan: RMSE against CPU seconds (docs/pareto.md, docs/experiments.md).

Every estimator at each particle count ``M`` (:data:`PARETO_COUNTS`), plus opt-in estimator *variants*
(an estimator with options, e.g. ``sofastslam:remedy=resample-move,lag=4``; docs/pareto.md), plus the
causal iSAM2 pass and the GTSAM batch smoother as two reference *points* per seed: they are run tasks of
a setting ``references`` (``particles = 0``) whose rows carry their own RMSE and CPU seconds, so the
plot and the table put them beside the filters. Each task measures the process CPU of its own
computation (``time.process_time`` around it, compilation excluded: :mod:`.pareto_tasks`).

Importing this module is cheap (no numpy): the command's parser reads it.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from clients.estimator_options import parse_variant  # the shared KEY=VALUE parser (also run/score --option)
from clients.experiments.plan import ESTIMATORS, Experiment, Row, RunTask, Scenario, Setting

__all__ = [
    "PARETO_COUNTS",
    "PARETO_NOISE",
    "REFERENCE_POINTS",
    "REFERENCE_SETTING",
    "ParetoRunTask",
    "pareto_experiment",
    "pareto_flags",
    "pareto_tasks",
    "world_of",
    "parse_variant",
    "reproduce_one_row",
    "variant_label",
]

#: Particle counts of the sweep.
PARETO_COUNTS: tuple[int, ...] = (10, 30, 100, 300, 1000, 3000)
#: The paper's default measurement noise (sigma_r [m], sigma_b [deg]), the README's headline setting.
PARETO_NOISE: tuple[float, float] = (0.1, 1.0)
#: The reference points, in table order: the causal iSAM2 pass and the batch smoother.
REFERENCE_POINTS: tuple[str, ...] = ("causal-isam2", "gtsam-smoother")
#: Name of the setting holding the reference points.
REFERENCE_SETTING = "references"


def variant_label(spec: str, labels: dict[str, str]) -> str:
    """A table/plot label: ``SOFastSLAM + remedy=resample-move, lag=4``."""
    name, opts = parse_variant(spec)
    base = labels.get(name, name)
    return base if not opts else base + " + " + ", ".join(f"{k}={v}" for k, v in opts.items())


@dataclass(frozen=True)
class ParetoRunTask(RunTask):
    """One estimator (or variant, or reference point) on one simulated log, with its CPU seconds."""

    @property
    def weight(self) -> float:
        if self.setting.name == REFERENCE_SETTING:
            return 30.0 * self.setting.scenario.loops
        cost = 3.0 if self.estimator.startswith("ufastslam") else 1.0
        return (10.0 + cost * self.setting.particles) * self.setting.scenario.loops

    def execute(self, sequence: Any = None) -> Row:
        """The row of this task (never raises: a failure is a ``failed`` row); :func:`.pareto_tasks.execute`."""
        from clients.experiments.pareto_tasks import execute

        return execute(self, sequence)


def _world_name(map_path: str | None) -> str:
    if not map_path:
        return "paper"
    stem = map_path.replace("\\", "/").rsplit("/", 1)[-1]
    return stem.rsplit(".", 1)[0] or "map"


def pareto_experiment(
    runs: int = 30,
    seed0: int = 1,
    loops: int = 2,
    map_path: str | None = None,
    counts: Iterable[int] = PARETO_COUNTS,
    noise: tuple[float, float] = PARETO_NOISE,
    estimators: Iterable[str] = ESTIMATORS,
    variants: Iterable[str] = (),
) -> Experiment:
    """Settings ``M=<m>`` for each count and ``references``; estimators, then variants, then the reference points.

    The variants are checked here (:func:`parse_variant`); the reference points run only in ``references``
    and the estimators only in the ``M=`` settings (:func:`pareto_tasks`)."""
    variants = tuple(variants)
    for v in variants:
        parse_variant(v)
    sc = Scenario(sigma_r_m=noise[0], sigma_b_deg=noise[1], loops=loops, map_path=map_path)
    settings = tuple(Setting(f"M={m}", int(m), sc) for m in counts) + (Setting(REFERENCE_SETTING, 0, sc),)
    names = tuple(estimators) + variants + REFERENCE_POINTS
    return Experiment("pareto", settings, names, tuple(range(seed0, seed0 + runs)), references=False)


def pareto_tasks(exp: Experiment) -> list[ParetoRunTask]:
    """Seed by seed: the two reference points, then every estimator and variant at every ``M``."""
    tasks: list[ParetoRunTask] = []
    for seed in exp.seeds:
        for st in exp.settings:
            if st.name == REFERENCE_SETTING:
                tasks.extend(ParetoRunTask(exp.name, st, r, seed) for r in exp.estimators if r in REFERENCE_POINTS)
        for st in exp.settings:
            if st.name != REFERENCE_SETTING:
                tasks.extend(ParetoRunTask(exp.name, st, e, seed) for e in exp.estimators if e not in REFERENCE_POINTS)
    return tasks


def world_of(exp: Experiment) -> str:
    """``paper`` for the paper's map, else the map file's stem."""
    return _world_name(exp.settings[0].scenario.map_path)


def pareto_flags(exp: Experiment) -> list[str]:
    """The command-line flags after ``--loops``/``--map`` that reproduce ``exp`` (canonical command)."""
    sc = exp.settings[0].scenario
    parts = ["--particles"] + [str(s.particles) for s in exp.settings if s.name != REFERENCE_SETTING]
    parts += ["--noise", f"{sc.sigma_r_m:g},{sc.sigma_b_deg:g}"]
    ests = [e for e in exp.estimators if e not in REFERENCE_POINTS]
    parts += ["--estimators", *[e for e in ests if e in ESTIMATORS]]
    variants = [e for e in ests if e not in ESTIMATORS]
    return parts + (["--variants", *variants] if variants else [])


def reproduce_one_row(exp: Experiment) -> str:
    """Shell commands that give one filter row directly (the first M, the first seed, the last filter without
    options: ``run`` takes no estimator options; its RMSE equals the row's, its wall time is not the row's CPU)."""
    import shlex

    st, seed = exp.settings[0], exp.seeds[0]
    plain = [e for e in exp.estimators if e not in REFERENCE_POINTS and not parse_variant(e)[1]]
    name = plain[-1] if plain else "sofastslam"
    sim = shlex.join(["sofastslam", "simulate", *st.scenario.simulate_args(seed), "-o", "log.mcap"])
    run = ["sofastslam", "run", "log.mcap", "--estimator", name, "--particles", str(st.particles), "--seed", str(seed)]
    return f"{sim} && {shlex.join(run + ['--json'])}"
