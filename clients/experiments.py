"""The paper's experiments as paired Monte Carlo runs, with statistics, tables and plots.

Three experiments (``shared/docs/sofastslam.md``, section "Experiments"; issue 6):

- ``noise``: FastSLAM 1.0 (floor), FastSLAM 2.0, UFastSLAM, SOFastSLAM at M = 100 over the
  paper's five measurement-noise levels (control noise 0.3 m/s, 3 deg);
- ``particles``: the same estimators at M in {5, 10, 20, 50, 100}, measurement noise (0.2 m, 2 deg);
- ``timing``: wall time per run and per control step of each estimator at each M.

Paired design: seed ``s`` of a setting simulates the same truth and the same noisy controls and
observations for every estimator (the simulator's seed), and every estimator's own random numbers
come from the seed by the convention of ``sofastslam run`` (:func:`clients.cmd_run.estimator_rng`), so one
row of the CSV is exactly what ``sofastslam simulate ... --seed s`` followed by ``sofastslam run``
on that log prints. The GTSAM batch smoother and the causal iSAM2 reference depend on the data
only: they are computed once per (scenario, seed) and joined to every estimator's row.

A run that raises is recorded with ``status = failed`` and its error; a run whose position RMSE is
non-finite or above :data:`DIVERGENCE_RMSE_M` is ``diverged``. Nothing is dropped: diverged runs
keep their (large) errors in the statistics, failed runs (no number) are counted in the tables.

Statistics are pure functions (:func:`mean_ci`, :func:`paired_difference`, :func:`claim_verdict`):
mean with a two-sided 95 % Student-t interval, paired differences over seeds with their t interval
and a Wilcoxon signed-rank p-value.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats

from clients.simulator import SimConfig, load_map, simulate

__all__ = [
    "DIVERGENCE_RMSE_M",
    "ESTIMATORS",
    "NOISE_LEVELS",
    "PARTICLE_COUNTS",
    "CSV_COLUMNS",
    "Scenario",
    "Setting",
    "Experiment",
    "ReferenceTask",
    "RunTask",
    "Interval",
    "PairedDifference",
    "Progress",
    "noise_experiment",
    "particles_experiment",
    "timing_experiment",
    "make_experiment",
    "mean_ci",
    "paired_difference",
    "claim_verdict",
    "trend_verdict",
    "is_diverged",
    "execute",
    "run_experiment",
    "machine_info",
    "write_outputs",
    "summarize",
    "read_rows",
]

log = logging.getLogger(__name__)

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


# ---------------------------------------------------------------------------------------------
# Settings


@dataclass(frozen=True)
class Scenario:
    """What defines the simulated data (everything but the seed); estimators do not change it."""

    sigma_r_m: float
    sigma_b_deg: float
    loops: int = 2
    map_path: str | None = None
    sigma_v_mps: float = 0.3
    sigma_g_deg: float = 3.0

    def sim_config(self, seed: int) -> SimConfig:
        """The simulator configuration of ``sofastslam simulate`` with these flags and ``--seed seed``."""
        return SimConfig(
            sigma_v_mps=self.sigma_v_mps,
            sigma_g_rad=math.radians(self.sigma_g_deg),
            sigma_r_m=self.sigma_r_m,
            sigma_b_rad=math.radians(self.sigma_b_deg),
            loops=self.loops,
            seed=int(seed),
            world=load_map(self.map_path) if self.map_path else None,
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

    def scenarios(self) -> list[Scenario]:
        """Distinct scenarios in setting order (the particle sweep has one)."""
        out: list[Scenario] = []
        for s in self.settings:
            if s.scenario not in out:
                out.append(s.scenario)
        return out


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


EXPERIMENTS: dict[str, Callable[..., Experiment]] = {
    "noise": noise_experiment,
    "particles": particles_experiment,
    "timing": timing_experiment,
}
DEFAULT_RUNS: dict[str, int] = {"noise": 30, "particles": 30, "timing": 10}


def make_experiment(name: str, **kw: Any) -> Experiment:
    """``noise`` / ``particles`` / ``timing`` with keyword overrides (``None`` values are ignored)."""
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; expected one of {sorted(EXPERIMENTS)}")
    return EXPERIMENTS[name](**{k: v for k, v in kw.items() if v is not None})


# ---------------------------------------------------------------------------------------------
# Statistics (pure functions)


@dataclass(frozen=True)
class Interval:
    """Sample mean with a two-sided Student-t confidence interval (NaN bounds when n < 2)."""

    mean: float
    lo: float
    hi: float
    n: int
    std: float
    median: float

    def fmt(self, digits: int = 2) -> str:
        if self.n == 0:
            return "n/a"
        if not math.isfinite(self.lo):
            return f"{self.mean:.{digits}f}"
        return f"{self.mean:.{digits}f} [{self.lo:.{digits}f}, {self.hi:.{digits}f}]"


def mean_ci(values: ArrayLike, confidence: float = 0.95) -> Interval:
    """Mean and ``confidence`` t-interval of the finite values: ``mean -+ t_{n-1} s / sqrt(n)``."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    x = np.asarray(values, dtype=np.float64).ravel()
    x = x[np.isfinite(x)]
    n = int(x.size)
    if n == 0:
        nan = float("nan")
        return Interval(nan, nan, nan, 0, nan, nan)
    m = float(np.mean(x))
    med = float(np.median(x))
    if n < 2:
        return Interval(m, float("nan"), float("nan"), 1, float("nan"), med)
    s = float(np.std(x, ddof=1))
    h = float(stats.t.ppf(0.5 * (1.0 + confidence), n - 1)) * s / math.sqrt(n)
    return Interval(m, m - h, m + h, n, s, med)


@dataclass(frozen=True)
class PairedDifference:
    """``a - b`` over the pairs where both are finite: t-interval and Wilcoxon signed-rank p-value."""

    diff: Interval
    p_wilcoxon: float
    n_pairs: int
    wins: int  # pairs with a < b

    def fmt(self, digits: int = 2) -> str:
        p = "n/a" if not math.isfinite(self.p_wilcoxon) else f"{self.p_wilcoxon:.2g}"
        return f"{self.diff.fmt(digits)} (p={p})"


def paired_difference(a: ArrayLike, b: ArrayLike, confidence: float = 0.95) -> PairedDifference:
    """Paired ``a - b`` (same seeds, same order); pairs with a non-finite member are left out."""
    x = np.asarray(a, dtype=np.float64).ravel()
    y = np.asarray(b, dtype=np.float64).ravel()
    if x.shape != y.shape:
        raise ValueError(f"paired samples must have equal length, got {x.size} and {y.size}")
    ok = np.isfinite(x) & np.isfinite(y)
    d = x[ok] - y[ok]
    p = float("nan")
    if d.size >= 2 and np.any(d != 0):
        p = float(stats.wilcoxon(d).pvalue)
    return PairedDifference(mean_ci(d, confidence), p, int(d.size), int(np.sum(d < 0)))


HOLDS = "holds"
CONTRADICTED = "contradicted"
INCONCLUSIVE = "inconclusive"


def claim_verdict(diff: PairedDifference) -> str:
    """Verdict on "a < b" from a paired ``a - b``: holds if the CI lies below 0, contradicted if above."""
    d = diff.diff
    if d.n < 2 or not math.isfinite(d.hi):
        return INCONCLUSIVE
    if d.hi < 0.0:
        return HOLDS
    if d.lo > 0.0:
        return CONTRADICTED
    return INCONCLUSIVE


def combine_verdicts(verdicts: Iterable[str]) -> str:
    """All hold -> holds; any contradicted -> contradicted; else inconclusive."""
    v = list(verdicts)
    if v and all(x == HOLDS for x in v):
        return HOLDS
    if any(x == CONTRADICTED for x in v):
        return CONTRADICTED
    return INCONCLUSIVE


def trend_verdict(gap_low: ArrayLike, gap_high: ArrayLike, confidence: float = 0.95) -> tuple[str, PairedDifference]:
    """Does a (positive = better) gap grow? Paired ``gap_high - gap_low`` over seeds; holds if its CI is above 0."""
    d = paired_difference(gap_high, gap_low, confidence)
    if d.diff.n < 2 or not math.isfinite(d.diff.lo):
        return INCONCLUSIVE, d
    if d.diff.lo > 0.0:
        return HOLDS, d
    if d.diff.hi < 0.0:
        return CONTRADICTED, d
    return INCONCLUSIVE, d


def is_diverged(position_rmse_m: float, threshold_m: float = DIVERGENCE_RMSE_M) -> bool:
    """Non-finite or above ``threshold_m``."""
    return not math.isfinite(position_rmse_m) or position_rmse_m > threshold_m


# ---------------------------------------------------------------------------------------------
# Progress bar (stderr)


def _hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--"
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class Progress:
    """A text progress bar with elapsed time and an ETA from the weighted work done so far.

    On a terminal it redraws one line (at most every ``min_interval_s``); otherwise (a log file
    under nohup) it writes a full line every ``log_interval_s`` seconds and at the end.
    Work items carry weights (e.g. particle count) so the ETA is not skewed by cheap items first.
    """

    def __init__(
        self,
        total_weight: float,
        total_items: int,
        label: str = "",
        stream: TextIO | None = None,
        width: int = 30,
        min_interval_s: float = 0.2,
        log_interval_s: float = 30.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.total_weight = max(float(total_weight), 1e-12)
        self.total_items = int(total_items)
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self.clock = clock
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.interval = min_interval_s if self.tty else log_interval_s
        self.start = clock()
        self.done_weight = 0.0
        self.done_items = 0
        self.failed = 0
        self._last = -math.inf

    def eta_s(self) -> float:
        """Seconds left at the rate so far (inf before any work is done)."""
        if self.done_weight <= 0:
            return math.inf
        elapsed = self.clock() - self.start
        return elapsed * (self.total_weight - self.done_weight) / self.done_weight

    def line(self) -> str:
        frac = min(self.done_weight / self.total_weight, 1.0)
        filled = int(round(frac * self.width))
        bar = "#" * filled + "." * (self.width - filled)
        fails = f" failed/diverged {self.failed}" if self.failed else ""
        return (
            f"{self.label} [{bar}] {self.done_items}/{self.total_items} {100 * frac:5.1f}% "
            f"elapsed {_hms(self.clock() - self.start)} ETA {_hms(self.eta_s())}{fails}"
        )

    def update(self, weight: float = 1.0, items: int = 1, failed: bool = False) -> None:
        self.done_weight += weight
        self.done_items += items
        self.failed += int(failed)
        now = self.clock()
        if now - self._last >= self.interval or self.done_items >= self.total_items:
            self._last = now
            self._draw()

    def _draw(self) -> None:
        if self.tty:
            self.stream.write("\r" + self.line())
        else:
            self.stream.write(self.line() + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


# ---------------------------------------------------------------------------------------------
# Tasks (executed in worker processes; everything here must pickle)


@dataclass(frozen=True)
class ReferenceTask:
    """The smoother and the causal reference over one simulated log (shared by its estimators)."""

    scenario: Scenario
    seed: int

    @property
    def weight(self) -> float:
        return 30.0 * self.scenario.loops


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


Task = ReferenceTask | RunTask


def _finite_or_nan(x: Any) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return float("nan")
    return v if math.isfinite(v) else float("nan")


def _reference_values(task: ReferenceTask) -> Row:
    """Smoother and causal RMSE over the log of ``task`` (NaN with an error text if a solve fails)."""
    from service.scoring import reference_position_rmse

    _, seq = simulate(task.scenario.sim_config(task.seed))
    out: Row = {"smoother_position_rmse_m": float("nan"), "causal_position_rmse_m": float("nan"), "error": ""}
    t0 = time.perf_counter()
    smoother, causal = reference_position_rmse(seq)
    out["smoother_position_rmse_m"] = _finite_or_nan(smoother)
    out["causal_position_rmse_m"] = _finite_or_nan(causal)
    out["reference_time_s"] = time.perf_counter() - t0
    return out


def _run_values(task: RunTask) -> Row:
    """What ``sofastslam run LOG --estimator E --particles M --seed S`` reports for the log of ``task``.

    The simulated sequence equals the one ``sofastslam simulate`` writes and ``run`` reads back
    (the MCAP round trip is exact), and :func:`clients.cmd_run.run_and_score` is the function
    ``run`` calls, so the numbers are the same (wall time aside).
    """
    from clients.cmd_run import run_and_score

    _, seq = simulate(task.setting.scenario.sim_config(task.seed))
    return dict(run_and_score(seq, task.estimator, task.setting.particles, task.seed))


def _base_row(task: RunTask) -> Row:
    sc = task.setting.scenario
    return {
        "experiment": task.experiment,
        "setting": task.setting.name,
        "estimator": task.estimator,
        "particles": task.setting.particles,
        "sigma_r_m": sc.sigma_r_m,
        "sigma_b_deg": sc.sigma_b_deg,
        "seed": task.seed,
        "loops": sc.loops,
    }


def execute(task: Task) -> Row:
    """Run one task; never raises for a failing estimator or solver (the row records the failure)."""
    if isinstance(task, ReferenceTask):
        try:
            return _reference_values(task)
        except Exception as exc:  # a failed reference solve is recorded, not fatal
            log.warning("reference for seed %d failed: %s", task.seed, exc)
            return {
                "smoother_position_rmse_m": float("nan"),
                "causal_position_rmse_m": float("nan"),
                "error": f"reference: {type(exc).__name__}: {exc}",
            }
    row = _base_row(task)
    try:
        values = _run_values(task)
    except Exception as exc:  # recorded as failed, never dropped
        log.warning("%s M=%d seed %d failed: %s", task.estimator, task.setting.particles, task.seed, exc)
        row.update(status="failed", diverged=True, error=f"{type(exc).__name__}: {exc}")
        for k in ("position_rmse_m", "final_position_error_m", "heading_rmse_rad", "nees_pose_mean", "wall_time_s"):
            row[k] = float("nan")
        return row
    row.update(values)
    rmse = _finite_or_nan(row.get("position_rmse_m"))
    div = is_diverged(rmse)
    row["diverged"] = div
    row["status"] = "diverged" if div else "ok"
    n = int(row.get("n_controls") or 0)
    row["time_per_step_ms"] = 1e3 * float(row["wall_time_s"]) / n if n else float("nan")
    row.setdefault("error", "")
    return row


def build_tasks(exp: Experiment) -> list[Task]:
    """Reference tasks and run tasks, seed by seed (so partial results are complete seeds)."""
    tasks: list[Task] = []
    for seed in exp.seeds:
        if exp.references:
            tasks.extend(ReferenceTask(sc, seed) for sc in exp.scenarios())
        for st in exp.settings:
            tasks.extend(RunTask(exp.name, st, est, seed) for est in exp.estimators)
    return tasks


def _join(exp: Experiment, runs: list[Row], refs: Mapping[tuple[Scenario, int], Row]) -> list[Row]:
    by_name = {s.name: s for s in exp.settings}
    order_s = {s.name: i for i, s in enumerate(exp.settings)}
    order_e = {e: i for i, e in enumerate(exp.estimators)}
    out = []
    for r in runs:
        ref = refs.get((by_name[r["setting"]].scenario, int(r["seed"])), {})
        r = dict(r)
        r["smoother_position_rmse_m"] = ref.get("smoother_position_rmse_m", float("nan"))
        r["causal_position_rmse_m"] = ref.get("causal_position_rmse_m", float("nan"))
        if ref.get("error"):
            r["error"] = "; ".join(x for x in (r.get("error", ""), ref["error"]) if x)
        out.append(r)
    out.sort(key=lambda r: (order_s[r["setting"]], order_e.get(r["estimator"], 99), int(r["seed"])))
    return out


def run_experiment(
    exp: Experiment,
    jobs: int | None = None,
    progress_stream: TextIO | None = None,
    on_row: Callable[[Row], None] | None = None,
) -> list[Row]:
    """Every task of ``exp`` over ``jobs`` spawned worker processes (``jobs == 1``: in this process).

    Returns one row per (setting, estimator, seed), sorted, with the references joined.
    ``on_row`` sees each estimator row as it completes (before the join), e.g. to log it.
    """
    jobs = int(jobs or os.cpu_count() or 1)
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    tasks = build_tasks(exp)
    bar = Progress(sum(t.weight for t in tasks), len(tasks), label=exp.name, stream=progress_stream)
    runs: list[Row] = []
    refs: dict[tuple[Scenario, int], Row] = {}
    log.info("%s: %d tasks (%d settings x %d estimators x %d seeds) over %d job(s)",
             exp.name, len(tasks), len(exp.settings), len(exp.estimators), len(exp.seeds), jobs)  # fmt: skip

    def collect(task: Task, row: Row) -> None:
        if isinstance(task, ReferenceTask):
            refs[(task.scenario, task.seed)] = row
            bar.update(task.weight, failed=bool(row.get("error")))
            return
        runs.append(row)
        if on_row is not None:
            on_row(row)
        bar.update(task.weight, failed=row["status"] != "ok")

    try:
        if jobs == 1:
            for t in tasks:
                collect(t, execute(t))
        else:
            with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as pool:
                pending: dict[Future[Row], Task] = {pool.submit(execute, t): t for t in tasks}
                while pending:
                    done, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for fut in done:
                        t = pending.pop(fut)
                        try:
                            row = fut.result()
                        except Exception as exc:  # worker died (e.g. killed, out of memory)
                            log.error("task %s lost its worker: %s", t, exc)
                            row = _lost_row(t, exc)
                        collect(t, row)
    finally:
        bar.close()
    return _join(exp, runs, refs)


def _lost_row(task: Task, exc: BaseException) -> Row:
    err = f"worker: {type(exc).__name__}: {exc}"
    if isinstance(task, ReferenceTask):
        return {"smoother_position_rmse_m": float("nan"), "causal_position_rmse_m": float("nan"), "error": err}
    row = _base_row(task)
    row.update(status="failed", diverged=True, error=err)
    for k in ("position_rmse_m", "final_position_error_m", "heading_rmse_rad", "nees_pose_mean", "wall_time_s"):
        row[k] = float("nan")
    return row


# ---------------------------------------------------------------------------------------------
# Summary (pure: rows in, numbers out)


def _values(rows: Iterable[Row], key: str) -> NDArray[np.float64]:
    return np.array([_finite_or_nan(r.get(key)) for r in rows], dtype=np.float64)


def _by_seed(rows: Iterable[Row], key: str) -> dict[int, float]:
    return {int(r["seed"]): _finite_or_nan(r.get(key)) for r in rows}


def _paired(rows_a: list[Row], rows_b: list[Row], key: str) -> PairedDifference:
    a, b = _by_seed(rows_a, key), _by_seed(rows_b, key)
    seeds = sorted(set(a) & set(b))
    return paired_difference([a[s] for s in seeds], [b[s] for s in seeds])


COMPARISONS: tuple[tuple[str, str], ...] = (("sofastslam", "fastslam2"), ("sofastslam", "ufastslam"))


def summarize(rows: list[Row], estimators: Iterable[str] | None = None) -> dict[str, Any]:
    """Statistics of an experiment's rows (any experiment; settings in first-seen order).

    Returns ``{"settings": [...], "claims": {...}}`` where each setting has per-estimator RMSE and
    time intervals and run counts, the references' intervals, paired RMSE and time differences
    SOFastSLAM - FastSLAM 2.0 / - UFastSLAM and the per-setting verdicts.
    """
    names: list[str] = []
    for r in rows:
        if r["setting"] not in names:
            names.append(r["setting"])
    ests = list(estimators) if estimators is not None else [e for e in ESTIMATORS if any(r["estimator"] == e for r in rows)]
    ests += sorted({r["estimator"] for r in rows} - set(ests))
    out_settings = []
    for name in names:
        srows = [r for r in rows if r["setting"] == name]
        first = srows[0]
        per: dict[str, Any] = {}
        for e in ests:
            er = [r for r in srows if r["estimator"] == e]
            if not er:
                continue
            per[e] = {
                "runs": len(er),
                "ok": sum(r["status"] == "ok" for r in er),
                "diverged": sum(r["status"] == "diverged" for r in er),
                "failed": sum(r["status"] == "failed" for r in er),
                "position_rmse_m": mean_ci(_values(er, "position_rmse_m")),
                "final_position_error_m": mean_ci(_values(er, "final_position_error_m")),
                "heading_rmse_rad": mean_ci(_values(er, "heading_rmse_rad")),
                "nees_pose_mean": mean_ci(_values(er, "nees_pose_mean")),
                "wall_time_s": mean_ci(_values(er, "wall_time_s")),
                "time_per_step_ms": mean_ci(_values(er, "time_per_step_ms")),
            }
        seeds_rows = {int(r["seed"]): r for r in srows}.values()
        refs = {
            "smoother_position_rmse_m": mean_ci(_values(seeds_rows, "smoother_position_rmse_m")),
            "causal_position_rmse_m": mean_ci(_values(seeds_rows, "causal_position_rmse_m")),
        }
        diffs: dict[str, Any] = {}
        for a, b in COMPARISONS:
            ra = [r for r in srows if r["estimator"] == a]
            rb = [r for r in srows if r["estimator"] == b]
            if not ra or not rb:
                continue
            rmse = _paired(ra, rb, "position_rmse_m")
            wall = _paired(ra, rb, "wall_time_s")
            diffs[f"{a}-{b}"] = {
                "position_rmse_m": rmse,
                "rmse_verdict": claim_verdict(rmse),
                "wall_time_s": wall,
                "time_verdict": claim_verdict(wall),
            }
        out_settings.append(
            {
                "setting": name,
                "particles": int(first["particles"]),
                "sigma_r_m": float(first["sigma_r_m"]),
                "sigma_b_deg": float(first["sigma_b_deg"]),
                "estimators": per,
                "references": refs,
                "differences": diffs,
                "more_accurate": combine_verdicts(d["rmse_verdict"] for d in diffs.values()) if diffs else INCONCLUSIVE,
                "fastest": combine_verdicts(d["time_verdict"] for d in diffs.values()) if diffs else INCONCLUSIVE,
            }
        )
    claims: dict[str, Any] = {
        "more_accurate_every_setting": combine_verdicts(s["more_accurate"] for s in out_settings),
        "fastest_every_setting": combine_verdicts(s["fastest"] for s in out_settings),
    }
    # does the lead (b - SOFastSLAM, positive = SOFastSLAM better) grow from the first to the last setting?
    if len(out_settings) >= 2:
        lo, hi = names[0], names[-1]
        for a, b in COMPARISONS:
            gl = _gap_by_seed(rows, lo, a, b)
            gh = _gap_by_seed(rows, hi, a, b)
            seeds = sorted(set(gl) & set(gh))
            if not seeds:
                continue
            verdict, d = trend_verdict([gl[s] for s in seeds], [gh[s] for s in seeds])
            means = [
                -s["differences"][f"{a}-{b}"]["position_rmse_m"].diff.mean
                for s in out_settings
                if f"{a}-{b}" in s["differences"]
            ]
            rho = float(stats.spearmanr(np.arange(len(means)), means).statistic) if len(means) >= 3 else float("nan")
            claims[f"gap_grows_{b}"] = {"verdict": verdict, "gap_change": d, "from": lo, "to": hi,
                                        "mean_gaps": means, "spearman_rho": rho}  # fmt: skip
    return {"settings": out_settings, "estimators": ests, "claims": claims}


def _gap_by_seed(rows: list[Row], setting: str, a: str, b: str) -> dict[int, float]:
    ra = _by_seed((r for r in rows if r["setting"] == setting and r["estimator"] == a), "position_rmse_m")
    rb = _by_seed((r for r in rows if r["setting"] == setting and r["estimator"] == b), "position_rmse_m")
    return {s: rb[s] - ra[s] for s in set(ra) & set(rb) if math.isfinite(rb[s] - ra[s])}


# ---------------------------------------------------------------------------------------------
# Provenance


def software_version() -> str:
    try:
        from importlib.metadata import version

        return version("sofastslam")
    except Exception:  # not installed (running from a source tree)
        return "unknown"


def git_revision(cwd: Path | None = None) -> str:
    """``git describe --always --dirty`` of the source tree, or '' when not a git checkout."""
    here = cwd or Path(__file__).resolve().parent
    try:
        res = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--abbrev=12"],
            cwd=here, capture_output=True, text=True, timeout=10, check=False,
        )  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return ""
    return res.stdout.strip() if res.returncode == 0 else ""


#: Source files whose content determines the numbers (hashed into the metadata).
SOURCE_DIRS: tuple[str, ...] = ("estimators", "reference", "service/scoring.py", "clients/simulator.py", "clients/cmd_run.py")


def source_fingerprint(root: Path | None = None) -> dict[str, Any]:
    """SHA-256 over the code that computes the numbers, and which of those files git reports as changed."""
    import hashlib

    base = root or Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    files: list[Path] = []
    for entry in SOURCE_DIRS:
        p = base / entry
        files += sorted(p.rglob("*.py")) if p.is_dir() else ([p] if p.exists() else [])
    for f in files:
        h.update(str(f.relative_to(base)).encode() + b"\0" + f.read_bytes() + b"\0")
    changed: list[str] = []
    try:
        res = subprocess.run(["git", "status", "--porcelain", "--", *SOURCE_DIRS], cwd=base,
                             capture_output=True, text=True, timeout=10, check=False)  # fmt: skip
        changed = [line[3:] for line in res.stdout.splitlines() if line.strip()]
    except (OSError, subprocess.SubprocessError):
        pass
    return {"sha256": h.hexdigest(), "files": len(files), "uncommitted": changed}


def machine_info() -> dict[str, Any]:
    """Platform, CPU, core count, load and library versions (for the record of a timing)."""
    import numba
    import scipy

    info: dict[str, Any] = {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor() or "",
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "numba": numba.__version__,
    }
    try:
        info["cpu_model"] = next(
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        )
    except (OSError, StopIteration):
        pass
    try:
        info["load_average"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        pass
    return info


# ---------------------------------------------------------------------------------------------
# Output files


def _cell(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else "nan"
    return "" if v is None else str(v)


def write_csv(path: Path, rows: list[Row]) -> None:
    extra = sorted({k for r in rows for k in r} - set(CSV_COLUMNS))
    cols = list(CSV_COLUMNS) + extra
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in rows:
            w.writerow([_cell(r.get(c)) for c in cols])


_INT_COLUMNS = {"particles", "seed", "n_controls", "n_epochs", "loops"}
_STR_COLUMNS = {"experiment", "setting", "estimator", "status", "error"}


def read_rows(path: str | Path) -> list[Row]:
    """Rows of a results CSV with their types back (floats, ints, bools)."""
    rows = []
    with open(path, newline="") as f:
        for rec in csv.DictReader(f):
            r: Row = {}
            for k, v in rec.items():
                if k in _STR_COLUMNS:
                    r[k] = v
                elif k == "diverged":
                    r[k] = v == "true"
                elif k in _INT_COLUMNS:
                    r[k] = int(v) if v else 0
                else:
                    try:
                        r[k] = float(v)
                    except ValueError:
                        r[k] = v
            rows.append(r)
    return rows


def _pfmt(p: float) -> str:
    if not math.isfinite(p):
        return "n/a"
    return f"{p:.1e}" if p < 1e-3 else f"{p:.3f}"


def _dfmt(d: PairedDifference, digits: int = 2) -> str:
    return f"{d.diff.fmt(digits)}, p={_pfmt(d.p_wilcoxon)}, {d.wins}/{d.n_pairs}"


def _estimator_table(
    summary: Mapping[str, Any],
    cell: Callable[[Mapping[str, Any]], str],
    extra_head: tuple[str, ...] = (),
    extra_cells: Callable[[Mapping[str, Any]], list[str]] = lambda s: [],
) -> list[str]:
    """A markdown table with one row per setting and one column per estimator (``cell(stats)``)."""
    ests: list[str] = summary["estimators"]
    head = ["setting", "M"] + [LABELS.get(e, e) for e in ests] + list(extra_head)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in summary["settings"]:
        cells = [s["setting"], str(s["particles"])]
        for e in ests:
            st = s["estimators"].get(e)
            cells.append("" if st is None else cell(st))
        cells += extra_cells(s)
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _difference_table(summary: Mapping[str, Any], metric: str, verdict: str, question: str) -> list[str]:
    """Paired differences SOFastSLAM − FastSLAM 2.0 / − UFastSLAM of ``metric`` and the verdict per setting."""
    lines = [
        f"| setting | SOFastSLAM − FastSLAM 2.0 | SOFastSLAM − UFastSLAM | {question} |",
        "|---|---|---|---|",
    ]
    for s in summary["settings"]:
        d = s["differences"]
        c1 = _dfmt(d["sofastslam-fastslam2"][metric]) if "sofastslam-fastslam2" in d else ""
        c2 = _dfmt(d["sofastslam-ufastslam"][metric]) if "sofastslam-ufastslam" in d else ""
        lines.append(f"| {s['setting']} | {c1} | {c2} | {s[verdict]} |")
    return lines


def _rmse_cell(st: Mapping[str, Any]) -> str:
    bad = st["diverged"] + st["failed"]
    note = f" ({st['diverged']} div., {st['failed']} failed)" if bad else ""
    return st["position_rmse_m"].fmt() + note


def markdown_tables(summary: Mapping[str, Any], timing: bool = False) -> str:
    """The result tables (RMSE per estimator, paired differences with verdicts, wall time)."""
    lines: list[str] = []
    if not timing:
        lines += ["### Position RMSE (m): mean [95 % CI]", ""]
        lines += _estimator_table(
            summary,
            _rmse_cell,
            extra_head=("GTSAM smoother", "causal iSAM2"),
            extra_cells=lambda s: [
                s["references"]["smoother_position_rmse_m"].fmt(),
                s["references"]["causal_position_rmse_m"].fmt(),
            ],
        )
        lines += [
            "",
            "### Paired differences of position RMSE (m): mean [95 % CI], Wilcoxon p, SOFastSLAM wins / pairs",
            "",
        ]
        lines += _difference_table(summary, "position_rmse_m", "more_accurate", "SOFastSLAM most accurate?")
        lines.append("")
        lines += ["### Other metrics: final position error (m, mean) / heading RMSE (deg, mean) / mean pose NEES "
                  "(median over seeds; 3 if consistent)", ""]
        lines += _estimator_table(
            summary,
            lambda st: f"{st['final_position_error_m'].mean:.2f} / {math.degrees(st['heading_rmse_rad'].mean):.2f} / "
            f"{st['nees_pose_mean'].median:.3g}",
        )
        lines.append("")
    lines += ["### Wall time per run (s) and per control step (ms): mean [95 % CI]", ""]
    lines += _estimator_table(summary, lambda st: f"{st['wall_time_s'].fmt(2)} s; {st['time_per_step_ms'].fmt(3)} ms")
    lines += [
        "",
        "### Paired differences of wall time per run (s): mean [95 % CI], Wilcoxon p, SOFastSLAM faster / pairs",
        "",
    ]
    lines += _difference_table(summary, "wall_time_s", "fastest", "SOFastSLAM fastest?")
    lines.append("")
    return "\n".join(lines)


def claims_text(summary: Mapping[str, Any], experiment: str) -> str:
    c = summary["claims"]
    out = ["### The paper's claims", ""]
    if experiment != "timing":
        out.append(
            f"- SOFastSLAM has a lower position RMSE than FastSLAM 2.0 and UFastSLAM at every setting: "
            f"**{c['more_accurate_every_setting']}** (per setting: "
            + ", ".join(f"{s['setting']}: {s['more_accurate']}" for s in summary["settings"])
            + ")."
        )
        for b in ("fastslam2", "ufastslam"):
            g = c.get(f"gap_grows_{b}")
            if g is None or experiment != "noise":  # the paper's claim is about noise, not M
                continue
            gaps = ", ".join(f"{x:+.2f}" for x in g["mean_gaps"])
            out.append(
                f"- SOFastSLAM's lead over {LABELS[b]} ({LABELS[b]} − SOFastSLAM, m) grows from "
                f"{g['from']} to {g['to']}: **{g['verdict']}** (change of the paired lead "
                f"{g['gap_change'].diff.fmt()} m, p={_pfmt(g['gap_change'].p_wilcoxon)}; mean lead per setting "
                f"{gaps}; Spearman rho over settings {g['spearman_rho']:.2f})."
            )
    out.append(
        f"- SOFastSLAM has the shortest run time at equal M: **{c['fastest_every_setting']}** (per setting: "
        + ", ".join(f"{s['setting']}: {s['fastest']}" for s in summary["settings"])
        + ")."
    )
    out.append("")
    return "\n".join(out)


def _meta_text(meta: Mapping[str, Any]) -> str:
    m = meta["machine"]
    cpu = m.get("cpu_model") or m.get("processor") or m.get("machine")
    lines = [
        f"- command: `{meta['command']}`",
        f"- software: sofastslam {meta['software_version']}"
        + (f" (git {meta['git']})" if meta.get("git") else "")
        + f", Python {m['python']}, numpy {m['numpy']}, scipy {m['scipy']}, numba {m['numba']}"
        + (f"; sources sha256 {meta['sources']['sha256'][:16]}" if meta.get("sources") else "")
        + (f" (uncommitted: {', '.join(meta['sources']['uncommitted'])})" if meta.get("sources", {}).get("uncommitted") else ""),
        f"- machine: {m['platform']}, {cpu}, {m['cpu_count']} CPUs"
        + (f", load average at start {m['load_average']}" if "load_average" in m else ""),
        *([f"- one row directly (setting {meta['settings'][0]['name']}, seed {meta['seeds'][0]}): "
           f"`{meta['reproduce_one_row']}`"] if meta.get("reproduce_one_row") else []),
        f"- jobs: {meta['jobs']}; seeds {meta['seeds'][0]}..{meta['seeds'][-1]} ({len(meta['seeds'])} per setting); "
        f"wall time {meta.get('wall_time_s', float('nan')):.0f} s; finished {meta.get('finished', '')}",
    ]
    return "\n".join(lines)


POLICY = (
    "Paired design: seed s gives the same truth, noisy controls and observations to every estimator "
    "(and, in the noise sweep, the same random draws at every noise level). Intervals are two-sided 95 % "
    "Student-t intervals over seeds; differences are paired by seed, with a Wilcoxon signed-rank p-value. "
    f"A run is *diverged* when its position RMSE is above {DIVERGENCE_RMSE_M:g} m or not finite; diverged "
    "runs keep their error in the means, *failed* runs (an exception, no number) are counted and left out "
    "of the means and pairs. A claim *holds* at a setting when the CI of the paired difference lies below 0, "
    "is *contradicted* when it lies above 0, and is *inconclusive* otherwise. RMSE is eq. 39 over every "
    "control step of the weighted-mean pose; the GTSAM smoother (all data, hindsight) and the causal iSAM2 "
    "estimate (data up to each keyframe) are references per seed, computed once and shared by all estimators."
)


def markdown_report(summary: Mapping[str, Any], meta: Mapping[str, Any]) -> str:
    timing = meta["experiment"] == "timing"
    parts = [
        f"# Experiment `{meta['experiment']}`",
        "",
        _meta_text(meta),
        "",
        POLICY,
        "",
        markdown_tables(summary, timing=timing),
        claims_text(summary, meta["experiment"]),
        "Files: `runs.csv` (one row per estimator, setting and seed), `summary.json`, `meta.json`, plots `*.png`.",
        "",
    ]
    return "\n".join(parts)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, (Interval, PairedDifference)):
        return _jsonable(asdict(obj))
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    return obj


# ---------------------------------------------------------------------------------------------
# Plots (matplotlib's object API: no pyplot state)

_COLORS = {"fastslam1": "#999999", "fastslam2": "#1f77b4", "ufastslam": "#ff7f0e", "sofastslam": "#2ca02c"}


def _err(iv: Interval) -> tuple[float, float]:
    if not math.isfinite(iv.lo):
        return 0.0, 0.0
    return iv.mean - iv.lo, iv.hi - iv.mean


def plot_rmse_bars(summary: Mapping[str, Any], path: Path, title: str) -> None:
    """Grouped bars per setting like the paper's Fig. 3, 95 % CI whiskers, references as markers."""
    from matplotlib.figure import Figure

    ests: list[str] = summary["estimators"]
    settings = summary["settings"]
    fig = Figure(figsize=(9, 4.8), layout="constrained")
    ax = fig.add_subplot()
    n = len(ests)
    width = 0.8 / max(n, 1)
    x = np.arange(len(settings))
    for i, e in enumerate(ests):
        ivs = [s["estimators"].get(e, {}).get("position_rmse_m") for s in settings]
        means = [iv.mean if iv else np.nan for iv in ivs]
        yerr = np.array([_err(iv) if iv else (0.0, 0.0) for iv in ivs]).T
        ax.bar(x + (i - (n - 1) / 2) * width, means, width, yerr=yerr, capsize=3,
               label=LABELS.get(e, e), color=_COLORS.get(e))  # fmt: skip
    for key, marker, label in (("smoother_position_rmse_m", "_", "GTSAM smoother"), ("causal_position_rmse_m", "x", "causal iSAM2")):
        ys = [s["references"][key].mean for s in settings]
        if np.any(np.isfinite(ys)):
            ax.plot(x, ys, linestyle="none", marker=marker, markersize=14, color="k", label=label)
    ax.set_xticks(x, [s["setting"] for s in settings])
    ax.set_xlabel("measurement noise (σ_r, σ_b)" if len({s["particles"] for s in settings}) == 1 else "setting")
    ax.set_ylabel("position RMSE (m), mean and 95 % CI")
    ax.set_ylim(bottom=0.0)
    ax.set_title(title)
    ax.legend(fontsize="small", ncol=2)
    ax.grid(axis="y", alpha=0.3)
    fig.savefig(path, dpi=120)


def plot_rmse_box(rows: list[Row], summary: Mapping[str, Any], path: Path, title: str) -> None:
    """Distribution of the per-seed RMSE (box and points): the spread is heavy-tailed."""
    from matplotlib.figure import Figure

    ests: list[str] = summary["estimators"]
    settings = [s["setting"] for s in summary["settings"]]
    fig = Figure(figsize=(9, 4.8), layout="constrained")
    ax = fig.add_subplot()
    n = len(ests)
    width = 0.8 / max(n, 1)
    for i, e in enumerate(ests):
        pos = np.arange(len(settings)) + (i - (n - 1) / 2) * width
        data = []
        for s in settings:
            v = _values([r for r in rows if r["setting"] == s and r["estimator"] == e], "position_rmse_m")
            data.append(v[np.isfinite(v)])
        bp = ax.boxplot(data, positions=pos, widths=width * 0.8, patch_artist=True, showfliers=True,
                        flierprops={"markersize": 3}, medianprops={"color": "k"})  # fmt: skip
        for b in bp["boxes"]:
            b.set_facecolor(_COLORS.get(e, "#cccccc"))
            b.set_alpha(0.7)
        ax.plot([], [], color=_COLORS.get(e), linewidth=6, label=LABELS.get(e, e))
    ax.set_xticks(np.arange(len(settings)), settings)
    ax.set_yscale("log")
    ax.set_ylabel("position RMSE per seed (m, log)")
    ax.set_title(title)
    ax.legend(fontsize="small", ncol=2)
    ax.grid(axis="y", alpha=0.3, which="both")
    fig.savefig(path, dpi=120)


def plot_vs_m(summary: Mapping[str, Any], path: Path, key: str, ylabel: str, title: str, logy: bool = False,
              references: bool = False, rows: list[Row] | None = None) -> None:  # fmt: skip
    """``key`` against M (log axis): mean and 95 % CI band, or with ``rows`` the median and the
    min-max band over seeds (robust for wall times on a shared machine)."""
    from matplotlib.figure import Figure

    ests: list[str] = summary["estimators"]
    settings = summary["settings"]
    m = np.array([s["particles"] for s in settings], dtype=float)
    fig = Figure(figsize=(7, 4.5), layout="constrained")
    ax = fig.add_subplot()
    for e in ests:
        if rows is None:
            ivs = [s["estimators"].get(e, {}).get(key) for s in settings]
            mean = np.array([iv.mean if iv else np.nan for iv in ivs])
            lo = np.array([iv.lo if iv else np.nan for iv in ivs])
            hi = np.array([iv.hi if iv else np.nan for iv in ivs])
        else:
            vals = [_values([r for r in rows if r["setting"] == s["setting"] and r["estimator"] == e], key) for s in settings]
            vals = [v[np.isfinite(v)] for v in vals]
            mean = np.array([np.median(v) if v.size else np.nan for v in vals])
            lo = np.array([v.min() if v.size else np.nan for v in vals])
            hi = np.array([v.max() if v.size else np.nan for v in vals])
        ax.plot(m, mean, marker="o", label=LABELS.get(e, e), color=_COLORS.get(e))
        ax.fill_between(m, lo, hi, alpha=0.2, color=_COLORS.get(e))
    if references:
        for k, style, label in (("smoother_position_rmse_m", "--", "GTSAM smoother"), ("causal_position_rmse_m", ":", "causal iSAM2")):
            ys = np.array([s["references"][k].mean for s in settings])
            if np.any(np.isfinite(ys)):
                ax.plot(m, ys, linestyle=style, color="k", label=label)
    ax.set_xscale("log")
    ax.set_xticks(m, [f"{int(v)}" for v in m])
    ax.set_xticks([], minor=True)
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel("particles M (log)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize="small")
    ax.grid(alpha=0.3, which="both")
    fig.savefig(path, dpi=120)


def plot_differences(summary: Mapping[str, Any], path: Path, key: str, unit: str, title: str) -> None:
    """Paired differences SOFastSLAM - FastSLAM 2.0 / - UFastSLAM per setting with 95 % CIs (below 0 = SOFastSLAM better)."""
    from matplotlib.figure import Figure

    settings = summary["settings"]
    fig = Figure(figsize=(8, 4.2), layout="constrained")
    ax = fig.add_subplot()
    x = np.arange(len(settings))
    for j, (a, b) in enumerate(COMPARISONS):
        k = f"{a}-{b}"
        ivs = [s["differences"][k][key].diff if k in s["differences"] else None for s in settings]
        means = [iv.mean if iv else np.nan for iv in ivs]
        yerr = np.array([_err(iv) if iv else (0.0, 0.0) for iv in ivs]).T
        ax.errorbar(x + (j - 0.5) * 0.2, means, yerr=yerr, fmt="o", capsize=4, color=_COLORS.get(b),
                    label=f"{LABELS[a]} − {LABELS[b]}")  # fmt: skip
    ax.axhline(0.0, color="k", linewidth=0.8)
    ax.set_xticks(x, [s["setting"] for s in settings])
    ax.set_ylabel(f"paired difference ({unit}), mean and 95 % CI")
    ax.set_title(title)
    ax.legend(fontsize="small")
    ax.grid(axis="y", alpha=0.3)
    fig.savefig(path, dpi=120)


def write_plots(out_dir: Path, rows: list[Row], summary: Mapping[str, Any], experiment: str) -> list[Path]:
    paths: list[Path] = []
    if experiment == "noise":
        p = out_dir / "rmse_bars.png"
        plot_rmse_bars(summary, p, "Position RMSE against measurement noise (cf. the paper's Fig. 3)")
        paths.append(p)
        p = out_dir / "rmse_box.png"
        plot_rmse_box(rows, summary, p, "Per-seed position RMSE against measurement noise")
        paths.append(p)
    if experiment in ("noise", "particles"):
        p = out_dir / "rmse_differences.png"
        plot_differences(summary, p, "position_rmse_m", "m", "Paired position-RMSE differences (below 0: SOFastSLAM more accurate)")
        paths.append(p)
    if experiment in ("particles", "timing"):
        if experiment == "particles":
            p = out_dir / "rmse_vs_m.png"
            plot_vs_m(summary, p, "position_rmse_m", "position RMSE (m), mean and 95 % CI",
                      "Position RMSE against the number of particles", references=True)  # fmt: skip
            paths.append(p)
        p = out_dir / "time_vs_m.png"
        plot_vs_m(summary, p, "wall_time_s", "wall time per run (s): median, band min-max",
                  "Run time against the number of particles", logy=True, rows=rows)  # fmt: skip
        paths.append(p)
        if experiment == "timing":
            p = out_dir / "time_differences.png"
            plot_differences(summary, p, "wall_time_s", "s", "Paired wall-time differences (below 0: SOFastSLAM faster)")
            paths.append(p)
        p = out_dir / "time_per_step_vs_m.png"
        plot_vs_m(summary, p, "time_per_step_ms", "wall time per control step (ms): median, band min-max",
                  "Time per control step against the number of particles", logy=True, rows=rows)  # fmt: skip
        paths.append(p)
    return paths


def write_outputs(out_dir: str | Path, rows: list[Row], meta: Mapping[str, Any]) -> list[Path]:
    """``runs.csv``, ``summary.json``, ``meta.json``, ``results.md`` and the plots into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(rows)
    paths = [out / "runs.csv", out / "summary.json", out / "meta.json", out / "results.md"]
    write_csv(paths[0], rows)
    paths[1].write_text(json.dumps(_jsonable(summary), indent=1) + "\n")
    paths[2].write_text(json.dumps(_jsonable(dict(meta)), indent=1) + "\n")
    paths[3].write_text(markdown_report(summary, meta))
    paths += write_plots(out, rows, summary, meta["experiment"])
    log.info("wrote %s", ", ".join(str(p) for p in paths))
    return paths


def _reproduce_command(exp: Experiment) -> str:
    """Shell commands that give one row directly (the first setting, seed and last estimator)."""
    import shlex

    st, seed, est = exp.settings[0], exp.seeds[0], exp.estimators[-1]
    sim = shlex.join(["sofastslam", "simulate", *st.scenario.simulate_args(seed), "-o", "log.mcap"])
    run = shlex.join(["sofastslam", "run", "log.mcap", "--estimator", est, "--particles", str(st.particles),
                      "--seed", str(seed), "--json"])  # fmt: skip
    return f"{sim} && {run}"


def experiment_meta(exp: Experiment, command: str, jobs: int) -> dict[str, Any]:
    """Provenance of a run of ``exp`` (completed with ``finished`` and ``wall_time_s`` afterwards)."""
    return {
        "experiment": exp.name,
        "command": command,
        "software_version": software_version(),
        "git": git_revision(),
        "sources": source_fingerprint(),
        "machine": machine_info(),
        "jobs": jobs,
        "seeds": list(exp.seeds),
        "estimators": list(exp.estimators),
        "settings": [
            {"name": s.name, "particles": s.particles, **asdict(s.scenario)} for s in exp.settings
        ],
        "divergence_rmse_m": DIVERGENCE_RMSE_M,
        "reproduce_one_row": _reproduce_command(exp),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
