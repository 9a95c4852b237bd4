"""The paper's experiments as paired Monte Carlo runs, with statistics, tables and plots.

Three experiments (docs/design.md, section "Experiments"; issue 6):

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

One module per job: :mod:`.plan` (settings, experiments, tasks), :mod:`.tasks` (what a task
computes), :mod:`.backends` (where tasks run: this process or a process pool, behind one
interface; :mod:`.ray_backend` on Ray, docs/ray.md), :mod:`.runner` (a sweep through a backend), :mod:`.partial` (finished tasks on disk,
for ``--resume``), :mod:`.stats` (pure statistics), :mod:`.progress`, :mod:`.provenance`,
:mod:`.rows_io` (the CSV), :mod:`.report` (markdown and every output file), :mod:`.plots`
(docs/experiments.md).
The names below are loaded from their module on first use, so importing this package (or
:mod:`.plan`, which the command's parser reads) imports neither numpy nor scipy.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS: dict[str, tuple[str, ...]] = {
    "plan": ("DIVERGENCE_RMSE_M", "ESTIMATORS", "LABELS", "NOISE_LEVELS", "PARTICLE_COUNTS", "PARTICLE_NOISE",
             "CSV_COLUMNS", "Row", "Scenario", "Setting", "Experiment", "ReferenceTask", "RunTask", "Task",
             "EXPERIMENTS", "DEFAULT_RUNS", "noise_experiment", "particles_experiment", "timing_experiment",
             "make_experiment", "build_tasks", "is_diverged", "plan_of"),
    "tasks": ("execute", "lost_row"),
    "backends": ("Backend", "InProcessBackend", "ProcessPoolBackend", "make_backend"),
    "ray_backend": ("RayBackend",),
    "runner": ("run_experiment", "join_rows"),
    "partial": ("PartialResults", "PARTIAL_NAME"),
    "stats": ("Interval", "PairedDifference", "HOLDS", "CONTRADICTED", "INCONCLUSIVE", "COMPARISONS", "mean_ci",
              "paired_difference", "claim_verdict", "combine_verdicts", "trend_verdict", "summarize"),
    "progress": ("Progress",),
    "provenance": ("software_version", "git_revision", "git_state", "dirty_error", "source_fingerprint", "machine_info",
                   "experiment_meta"),
    "rows_io": ("write_csv", "read_rows", "jsonable"),
    "report": ("markdown_tables", "claims_text", "markdown_report", "write_outputs"),
}  # fmt: skip
_WHERE = {name: mod for mod, names in _EXPORTS.items() for name in names}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{mod}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

