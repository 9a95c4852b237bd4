"""The sweep plan: scenarios, settings, experiments and the tasks that compute them (no numerics here).

Importing this module is cheap (no numpy, scipy or numba): the ``experiment`` command's parser reads
its names. docs/design.md, section "Experiments", describes the plan; the simulator is imported only
when a scenario builds its :class:`clients.simulator.SimConfig`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from clients.simulator import SimConfig

__all__ = [
    "DIVERGENCE_RMSE_M",
    "ESTIMATORS",
    "LABELS",
    "NOISE_LEVELS",
    "PARTICLE_COUNTS",
    "PARTICLE_NOISE",
    "CSV_COLUMNS",
    "Row",
    "Scenario",
    "Setting",
    "Experiment",
    "ReferenceTask",
    "RunTask",
    "Task",
    "EXPERIMENTS",
    "DEFAULT_RUNS",
    "noise_experiment",
    "particles_experiment",
    "timing_experiment",
    "pareto_experiment",
    "make_experiment",
    "build_tasks",
    "is_diverged",
    "plan_of",
]

#: A run whose position RMSE is above this (or not finite) is marked diverged. The scenario is
#: about 200 m x 160 m; the original code's FastSLAM 2.0 runs stay below 20 m (simulator.md).
DIVERGENCE_RMSE_M = 50.0

#: Estimators in table/plot order; FastSLAM 1.0 is the floor.
ESTIMATORS: tuple[str, ...] = ("fastslam1", "fastslam2", "ufastslam", "sofastslam")
LABELS: dict[str, str] = {
    "fastslam1": "FastSLAM 1.0",
    "fastslam2": "FastSLAM 2.0",
    "ufastslam": "UFastSLAM",
    "sofastslam": "SOFastSLAM",
}
#: The paper's measurement-noise levels (sigma_r [m], sigma_b [deg]), Fig. 3.
NOISE_LEVELS: tuple[tuple[float, float], ...] = ((0.1, 1.0), (0.2, 1.0), (0.2, 2.0), (0.3, 3.0), (0.4, 5.0))
#: The paper's particle counts (section 5.2) at measurement noise (0.2 m, 2 deg).
PARTICLE_COUNTS: tuple[int, ...] = (5, 10, 20, 50, 100)
PARTICLE_NOISE: tuple[float, float] = (0.2, 2.0)

CSV_COLUMNS: tuple[str, ...] = (
    "experiment",
    "setting",
    "estimator",
    "particles",
    "sigma_r_m",
    "sigma_b_deg",
    "seed",
    "position_rmse_m",
    "final_position_error_m",
    "heading_rmse_rad",
    "nees_pose_mean",
    "wall_time_s",
    "time_per_step_ms",
    "diverged",
    "status",
    "smoother_position_rmse_m",
    "causal_position_rmse_m",
    "n_controls",
    "n_epochs",
    "loops",
    "error",
)

Row = dict[str, Any]


def is_diverged(position_rmse_m: float, threshold_m: float = DIVERGENCE_RMSE_M) -> bool:
    """Non-finite or above ``threshold_m``."""
    return not math.isfinite(position_rmse_m) or position_rmse_m > threshold_m


@dataclass(frozen=True)
class Scenario:
    """What defines the simulated data (everything but the seed); estimators do not change it."""

    sigma_r_m: float
    sigma_b_deg: float
    loops: int = 2
    map_path: str | None = None
    sigma_v_mps: float = 0.3
    sigma_g_deg: float = 3.0

    def sim_config(self, seed: int, world: Any = None) -> SimConfig:
        """The simulator configuration of ``sofastslam simulate`` with these flags and ``--seed seed``.

        ``world``: the map already loaded from :attr:`map_path` (a :class:`clients.simulator.WorldMap`,
        e.g. sent to a Ray worker that cannot read the driver's file); default: read it here."""
        from clients.simulator import SimConfig, load_map

        return SimConfig(
            sigma_v_mps=self.sigma_v_mps,
            sigma_g_rad=math.radians(self.sigma_g_deg),
            sigma_r_m=self.sigma_r_m,
            sigma_b_rad=math.radians(self.sigma_b_deg),
            loops=self.loops,
            seed=int(seed),
            world=world if world is not None else (load_map(self.map_path) if self.map_path else None),
        )

    def simulate_args(self, seed: int) -> list[str]:
        """The ``sofastslam simulate`` flags that reproduce this scenario's log for ``seed``."""
        out = [
            "--loops", str(self.loops), "--seed", str(seed),
            "--sigma-v", repr(self.sigma_v_mps), "--sigma-g", repr(self.sigma_g_deg),
            "--sigma-r", repr(self.sigma_r_m), "--sigma-b", repr(self.sigma_b_deg),
        ]  # fmt: skip
        if self.map_path:
            out += ["--map", self.map_path]
        return out


@dataclass(frozen=True)
class Setting:
    """One cell of an experiment: a scenario and a particle count, run by every estimator."""

    name: str
    particles: int
    scenario: Scenario


@dataclass(frozen=True)
class Experiment:
    name: str
    settings: tuple[Setting, ...]
    estimators: tuple[str, ...]
    seeds: tuple[int, ...]
    references: bool = True  # smoother and causal reference per (scenario, seed)

    def __post_init__(self) -> None:
        names = [s.name for s in self.settings]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"experiment {self.name!r}: each setting once, got {dup} more than once")
        if len(set(self.estimators)) != len(self.estimators) or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"experiment {self.name!r}: each estimator and seed once, got {list(self.estimators)} "
                             f"and seeds {list(self.seeds)}")

    def scenarios(self) -> list[Scenario]:
        """Distinct scenarios in setting order (the particle sweep has one)."""
        out: list[Scenario] = []
        for s in self.settings:
            if s.scenario not in out:
                out.append(s.scenario)
        return out


def plan_of(exp: Experiment) -> dict[str, Any]:
    """Everything that determines the rows of ``exp``, as plain JSON values (jobs and times excluded).

    Two sweeps with equal plans compute equal rows (wall time aside); ``--resume`` checks it.
    """
    return {
        "experiment": exp.name,
        "estimators": list(exp.estimators),
        "seeds": list(exp.seeds),
        "references": exp.references,
        "settings": [{"name": s.name, "particles": s.particles, **asdict(s.scenario)} for s in exp.settings],
    }


def _noise_name(r: float, b: float) -> str:
    return f"{r:g} m, {b:g} deg"


def noise_experiment(
    runs: int = 30,
    seed0: int = 1,
    loops: int = 2,
    map_path: str | None = None,
    particles: int = 100,
    levels: Iterable[tuple[float, float]] = NOISE_LEVELS,
    estimators: Iterable[str] = ESTIMATORS,
) -> Experiment:
    settings = tuple(
        Setting(_noise_name(r, b), particles, Scenario(sigma_r_m=r, sigma_b_deg=b, loops=loops, map_path=map_path))
        for r, b in levels
    )
    return Experiment("noise", settings, tuple(estimators), tuple(range(seed0, seed0 + runs)))


def particles_experiment(
    runs: int = 30,
    seed0: int = 1,
    loops: int = 2,
    map_path: str | None = None,
    counts: Iterable[int] = PARTICLE_COUNTS,
    noise: tuple[float, float] = PARTICLE_NOISE,
    estimators: Iterable[str] = ESTIMATORS,
    name: str = "particles",
    references: bool = True,
) -> Experiment:
    sc = Scenario(sigma_r_m=noise[0], sigma_b_deg=noise[1], loops=loops, map_path=map_path)
    settings = tuple(Setting(f"M={m}", int(m), sc) for m in counts)
    return Experiment(name, settings, tuple(estimators), tuple(range(seed0, seed0 + runs)), references)


def timing_experiment(
    runs: int = 10,
    seed0: int = 1,
    loops: int = 2,
    map_path: str | None = None,
    counts: Iterable[int] = PARTICLE_COUNTS,
    noise: tuple[float, float] = PARTICLE_NOISE,
    estimators: Iterable[str] = ESTIMATORS,
) -> Experiment:
    """Wall time at each M; no references (they do not time the estimators)."""
    return particles_experiment(runs, seed0, loops, map_path, counts, noise, estimators, name="timing", references=False)


def pareto_experiment(**kw: Any) -> Experiment:
    """RMSE against CPU seconds (:func:`clients.experiments.pareto.pareto_experiment`; docs/pareto.md)."""
    from clients.experiments.pareto import pareto_experiment as build

    return build(**kw)


EXPERIMENTS: dict[str, Callable[..., Experiment]] = {
    "noise": noise_experiment,
    "particles": particles_experiment,
    "timing": timing_experiment,
    "pareto": pareto_experiment,
}
DEFAULT_RUNS: dict[str, int] = {"noise": 30, "particles": 30, "timing": 10, "pareto": 30}


def make_experiment(name: str, **kw: Any) -> Experiment:
    """``noise`` / ``particles`` / ``timing`` / ``pareto`` with keyword overrides (``None`` values are ignored)."""
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; expected one of {sorted(EXPERIMENTS)}")
    return EXPERIMENTS[name](**{k: v for k, v in kw.items() if v is not None})


# ---------------------------------------------------------------------------------------------
# Tasks (executed by a backend, possibly in another process: everything here must pickle)


@dataclass(frozen=True)
class ReferenceTask:
    """The smoother and the causal reference over one simulated log (shared by its estimators)."""

    scenario: Scenario
    seed: int

    @property
    def weight(self) -> float:
        return 30.0 * self.scenario.loops

    @property
    def key(self) -> tuple[Any, ...]:
        """Identity within a sweep (also in the partial-results file)."""
        return ("reference", self.scenario, self.seed)


@dataclass(frozen=True)
class RunTask:
    """One estimator on one simulated log: one CSV row."""

    experiment: str
    setting: Setting
    estimator: str
    seed: int

    @property
    def weight(self) -> float:
        # cost ~ affine in M; UFastSLAM/SOFastSLAM sigma points cost a few times FastSLAM
        return (10.0 + self.setting.particles) * self.setting.scenario.loops

    @property
    def key(self) -> tuple[Any, ...]:
        """Identity within a sweep (setting names are unique in an experiment)."""
        return ("run", self.setting.name, self.estimator, self.seed)


Task = ReferenceTask | RunTask


def build_tasks(exp: Experiment) -> list[Task]:
    """Reference tasks and run tasks, seed by seed (so partial results are complete seeds).

    ``pareto``: its own run tasks, reference points included (:func:`clients.experiments.pareto.pareto_tasks`)."""
    if exp.name == "pareto":
        from clients.experiments.pareto import pareto_tasks

        return list(pareto_tasks(exp))
    tasks: list[Task] = []
    for seed in exp.seeds:
        if exp.references:
            tasks.extend(ReferenceTask(sc, seed) for sc in exp.scenarios())
        for st in exp.settings:
            tasks.extend(RunTask(exp.name, st, est, seed) for est in exp.estimators)
    return tasks
