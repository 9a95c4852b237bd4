"""The estimator interface: configuration, estimate, abstract base class and factory.

Every estimator (``fastslam1``, ``fastslam2``, ``ufastslam``, ``sofastslam``) is a class
``Cls(config: FilterConfig, rng: numpy.random.Generator)`` deriving from :class:`Estimator`
(normally via :class:`ParticleEstimator`, which holds a :class:`estimators.particles.ParticleSet`
and implements ``mean_pose``, ``estimate`` and ``reset``). ``make_estimator`` imports the
estimator modules lazily from the static table :data:`ESTIMATORS` (name -> (module, class)).
"""

from __future__ import annotations

import importlib
import logging
from abc import ABC, abstractmethod
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from . import particles as pc
from .models import CONTROL_DIMS

if TYPE_CHECKING:  # pragma: no cover
    from .sequence import Sequence

__all__ = [
    "FilterConfig",
    "Estimate",
    "Estimator",
    "ParticleEstimator",
    "ESTIMATORS",
    "estimator_names",
    "make_estimator",
    "estimator_class",
]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: name -> (module, class). Each class is constructed as ``Cls(config, rng)``.
ESTIMATORS: dict[str, tuple[str, str]] = {
    "fastslam1": ("estimators.fastslam1", "FastSLAM1"),
    "fastslam2": ("estimators.fastslam2", "FastSLAM2"),
    "ufastslam": ("estimators.ufastslam", "UFastSLAM"),
    "sofastslam": ("estimators.sofastslam", "SOFastSLAM"),
    "sofastslam-rm": ("estimators.resample_move", "SOFastSLAMResampleMove"),  # opt-in remedy, docs/pareto.md
    "sofastslam-islands": ("estimators.islands", "SOFastSLAMIslands"),  # opt-in remedy, docs/pareto.md
    "sofastslam-smooth": ("estimators.smoothed", "SOFastSLAMSmooth"),  # opt-in remedy, docs/pareto.md
}


@dataclass(frozen=True)
class FilterConfig:
    """Everything an estimator needs to know about the vehicle, the sensor and the filter.

    Noise values are standard deviations (``control_noise`` per control component, in control
    units). ``association``: ``"known"`` uses the observation ids, ``"unknown"`` ignores them,
    ``"auto"`` uses them whenever an update carries ids (>= 0).

    Unknown association (see ``estimators.association``): an observation is associated with the
    maximum-likelihood landmark when its squared Mahalanobis distance is below ``gate_chi2``
    (99 %, 2 dof); it starts a new landmark when the distance to every landmark is at least
    ``new_landmark_chi2``; in between it is ambiguous and rejected as an outlier. With
    ``prune_misses > 0`` a landmark seen at most ``prune_max_count`` times is deleted after
    ``prune_misses`` consecutive epochs in which it was predicted inside range/FOV but not seen.
    """

    motion_model: str
    motion_params: dict[str, float]
    control_noise: Array
    sigma_range_m: float
    sigma_bearing_rad: float
    max_range_m: float = float("inf")
    fov_rad: float = 2.0 * np.pi
    particles: int = 100
    resample_threshold: float = 0.75
    resampler: str = "stratified"
    association: str = "auto"
    initial_pose: Array = field(default_factory=lambda: np.zeros(3))
    initial_cov: Array = field(default_factory=lambda: np.zeros((3, 3)))
    gate_chi2: float = 9.21
    new_landmark_chi2: float = 25.0
    prune_misses: int = 0
    prune_max_count: int = 1
    max_landmarks: int = 100_000
    #: updates of path history kept (0: all, for offline runs); a live session bounds it
    path_history_max: int = 0
    options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.motion_model not in CONTROL_DIMS and self.motion_model not in ("acfr",):
            raise ValueError(f"unknown motion model {self.motion_model!r}")
        object.__setattr__(self, "control_noise", np.asarray(self.control_noise, dtype=np.float64).reshape(-1))
        object.__setattr__(self, "initial_pose", np.asarray(self.initial_pose, dtype=np.float64).reshape(3))
        object.__setattr__(self, "initial_cov", np.asarray(self.initial_cov, dtype=np.float64).reshape(3, 3))
        if self.particles < 1:
            raise ValueError("particles must be >= 1")
        if not 0.0 <= self.resample_threshold <= 1.0:
            raise ValueError("resample_threshold must be in [0, 1]")
        if self.resampler not in ("stratified", "systematic"):
            raise ValueError(f"resampler must be 'stratified' or 'systematic', got {self.resampler!r}")
        if self.association not in ("auto", "known", "unknown"):
            raise ValueError(f"association must be auto/known/unknown, got {self.association!r}")
        if not (self.sigma_range_m > 0 and self.sigma_bearing_rad > 0):
            raise ValueError("measurement noise sigmas must be > 0")
        if self.new_landmark_chi2 < self.gate_chi2:
            raise ValueError("new_landmark_chi2 must be >= gate_chi2")
        if self.path_history_max < 0 or self.path_history_max == 1:
            raise ValueError(f"path_history_max must be 0 (all) or >= 2, got {self.path_history_max}")

    @classmethod
    def from_sequence(cls, seq: "Sequence", particles: int = 100, **kw: Any) -> "FilterConfig":
        """Configuration matching a log: its models, noise, sensor limits and start pose; ``kw`` overrides."""
        base: dict[str, Any] = dict(
            motion_model=seq.motion_model,
            motion_params=dict(seq.motion_params),
            control_noise=np.asarray(seq.control_noise, dtype=np.float64),
            sigma_range_m=float(seq.sigma_range_m),
            sigma_bearing_rad=float(seq.sigma_bearing_rad),
            max_range_m=float(seq.max_range_m),
            fov_rad=float(seq.fov_rad),
            particles=int(particles),
            initial_pose=np.asarray(seq.initial_pose, dtype=np.float64),
        )
        if not seq.has_ids:
            base["association"] = "unknown"
        base.update(kw)
        return cls(**base)

    def with_(self, **kw: Any) -> "FilterConfig":
        """A copy with some fields replaced."""
        return replace(self, **kw)

    @property
    def measurement_sqrt(self) -> Array:
        """Lower-triangular square root of R = diag(sigma_r^2, sigma_b^2)."""
        return np.diag([self.sigma_range_m, self.sigma_bearing_rad])

    @property
    def control_sqrt(self) -> Array:
        """Lower-triangular square root of Q = diag(control_noise^2)."""
        return np.diag(self.control_noise)


@dataclass(frozen=True)
class Estimate:
    """Snapshot of an estimator's state (see docs/design.md)."""

    pose: Array
    pose_cov: Array
    landmark_ids: NDArray[np.int64]
    landmarks: Array
    landmark_covs: Array
    n_eff: float
    particles: int
    path: Array
    path_stamps_index: NDArray[np.int64]
    nis: Array = field(default_factory=lambda: np.zeros(0))


class Estimator(ABC):
    """Abstract SLAM estimator: ``predict`` per control, ``update`` per observation epoch."""

    name: str = ""

    def __init__(self, config: FilterConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.rng = rng

    @abstractmethod
    def predict(self, control: Array, dt: float) -> None:
        """Apply one control over ``dt`` seconds (see the control semantics in docs/design.md)."""

    @abstractmethod
    def update(self, z: Array, ids: NDArray[np.int64] | None) -> None:
        """Process one observation epoch: ``z`` (k, 2) range/bearing, ``ids`` (k,) or None (-1 = unknown)."""

    @abstractmethod
    def mean_pose(self) -> Array:
        """Weighted mean pose (circular mean heading); cheap, called after every control."""

    @abstractmethod
    def estimate(self) -> Estimate:
        """Full snapshot: pose mean/cov, map of the highest-weight particle, N_eff, path."""

    @abstractmethod
    def reset(self, pose: Array | None = None) -> None:
        """Restart from ``pose`` (default: the configured initial pose) with an empty map."""


class ParticleEstimator(Estimator):
    """Base for the four Rao-Blackwellised particle filters.

    Holds ``self.ps`` (a :class:`estimators.particles.ParticleSet`) and implements
    ``mean_pose``, ``estimate`` and ``reset``. Subclasses implement ``predict`` and ``update``
    and may override ``_extra_arrays`` to carry per-particle arrays (e.g. a pose covariance)
    that resampling must gather too. ``update`` implementations should finish with
    ``pc.record_history(self.ps)`` and set ``self._last_nis``.
    """

    def __init__(self, config: FilterConfig, rng: np.random.Generator) -> None:
        super().__init__(config, rng)
        self._last_nis: Array = np.zeros(0)
        self.ps: pc.ParticleSet = self._new_particles(None)

    def _extra_arrays(self, m: int) -> dict[str, np.ndarray]:
        """Per-particle arrays (leading axis M) gathered on resampling; override in subclasses."""
        return {}

    def _new_particles(self, pose: Array | None) -> pc.ParticleSet:
        p0 = self.config.initial_pose if pose is None else np.asarray(pose, dtype=np.float64)
        ps = pc.make_particles(
            self.config.particles, p0, extra=self._extra_arrays(self.config.particles),
            history_max=self.config.path_history_max,
        )
        cov = self.config.initial_cov
        if np.any(cov != 0.0):
            # Spread the initial particles over the prior (the random draw comes from the injected rng).
            sq = pc.sqrt_psd(cov)
            ps.poses[:] = p0 + self.rng.standard_normal((self.config.particles, 3)) @ sq.T
            ps.poses[:, 2] = pc.wrap(ps.poses[:, 2])
        return ps

    def use_known(self, ids: NDArray[np.int64] | None) -> bool:
        """Whether this update uses known association (``config.association`` and the ids present)."""
        a = self.config.association
        if a == "unknown":
            return False
        has = ids is not None and len(ids) > 0 and bool(np.all(np.asarray(ids) >= 0))
        if a == "known" and ids is not None and len(ids) > 0 and not has:
            raise ValueError("association='known' but the observations carry no ids")
        return has or (a == "known")

    @property
    def last_nis(self) -> Array:
        """NIS of the known-landmark innovations of the last update (highest-weight particle)."""
        return self._last_nis

    def mean_pose(self) -> Array:
        return pc.mean_pose(self.ps)

    def estimate(self) -> Estimate:
        """The weighted mean pose and covariance, the highest-weight particle's map and path (its walk
        cached between calls: ``estimators/particle_paths.py``), N_eff and the last NIS (docs/design.md)."""
        ps = self.ps
        w = pc.weights(ps)
        mean, cov = pc.pose_mean_cov(ps, w)
        best = pc.best_index(ps)
        ids, lms, covs = pc.particle_map(ps, best)
        path, idx = pc.best_path(ps, best)
        return Estimate(
            pose=mean,
            pose_cov=cov,
            landmark_ids=ids,
            landmarks=lms,
            landmark_covs=covs,
            n_eff=float(1.0 / np.dot(w, w)),  # particles.n_eff(ps), from the same weights
            particles=ps.m,
            path=path,
            path_stamps_index=idx,
            nis=self._last_nis.copy(),
        )

    def reset(self, pose: Array | None = None) -> None:
        self._last_nis = np.zeros(0)
        self.ps = self._new_particles(pose)


def estimator_names() -> list[str]:
    """The registered estimator names."""
    return list(ESTIMATORS)


def estimator_class(name: str) -> type[Estimator]:
    """Import and return the estimator class registered under ``name``."""
    try:
        mod_name, cls_name = ESTIMATORS[name]
    except KeyError:
        raise ValueError(f"unknown estimator {name!r}; expected one of {sorted(ESTIMATORS)}") from None
    mod = importlib.import_module(mod_name)
    return getattr(mod, cls_name)


def make_estimator(name: str, config: FilterConfig, rng: np.random.Generator) -> Estimator:
    """Construct the estimator ``name`` (fastslam1, fastslam2, ufastslam, sofastslam)."""
    return estimator_class(name)(config, rng)
