"""A whole log as arrays: the input every estimator run and the reference consume.

Pure data; the MCAP reader (``service.mcaplog``) and the simulator fill it.
See ``docs/design.md`` for the control/observation timing semantics.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

__all__ = ["Sequence"]


@dataclass(frozen=True)
class Sequence:
    """Controls, observation epochs (CSR layout) and optional truth of one run."""

    motion_model: str
    motion_params: dict[str, float]
    control_noise: NDArray[np.float64]
    sigma_range_m: float
    sigma_bearing_rad: float
    max_range_m: float
    fov_rad: float
    has_ids: bool
    start_stamp_ns: int
    initial_pose: NDArray[np.float64]
    control_stamps_ns: NDArray[np.int64]
    controls: NDArray[np.float64]
    epoch_stamps_ns: NDArray[np.int64]
    obs_offsets: NDArray[np.int64]
    obs_z: NDArray[np.float64]
    obs_ids: NDArray[np.int64]
    truth_stamps_ns: NDArray[np.int64] | None = None
    truth_poses: NDArray[np.float64] | None = None
    true_landmark_ids: NDArray[np.int64] | None = None
    true_landmarks: NDArray[np.float64] | None = None
    obs_true_ids: NDArray[np.int64] | None = None  # true association, even when obs_ids are hidden
    robot_id: str = "robot"
    seed: int | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = self.control_stamps_ns.shape[0]
        if self.controls.ndim != 2 or self.controls.shape[0] != n:
            raise ValueError(f"controls must have shape (N={n}, k), got {self.controls.shape}")
        e = self.epoch_stamps_ns.shape[0]
        if self.obs_offsets.shape != (e + 1,):
            raise ValueError(f"obs_offsets must have shape ({e + 1},), got {self.obs_offsets.shape}")
        k = int(self.obs_offsets[-1]) if e >= 0 else 0
        if self.obs_z.shape != (k, 2) or self.obs_ids.shape != (k,):
            raise ValueError(f"obs_z must be ({k}, 2) and obs_ids ({k},), got {self.obs_z.shape}, {self.obs_ids.shape}")

    @property
    def n_controls(self) -> int:
        return int(self.control_stamps_ns.shape[0])

    @property
    def n_epochs(self) -> int:
        return int(self.epoch_stamps_ns.shape[0])

    @property
    def n_observations(self) -> int:
        return int(self.obs_z.shape[0])

    def dts(self) -> NDArray[np.float64]:
        """Seconds each control is applied for: ``t_k - t_{k-1}`` with ``t_0 = start_stamp_ns``."""
        prev = np.concatenate(([self.start_stamp_ns], self.control_stamps_ns[:-1]))
        return (self.control_stamps_ns - prev).astype(np.float64) * 1e-9

    def epoch_control_index(self) -> NDArray[np.int64]:
        """Number of controls processed before each epoch (controls with stamp <= epoch stamp)."""
        return np.searchsorted(self.control_stamps_ns, self.epoch_stamps_ns, side="right").astype(np.int64)

    def epoch(self, e: int) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """Observations ``(z (k, 2), ids (k,))`` of epoch ``e``."""
        a, b = int(self.obs_offsets[e]), int(self.obs_offsets[e + 1])
        return self.obs_z[a:b], self.obs_ids[a:b]

    def duration_s(self) -> float:
        last = max(
            int(self.control_stamps_ns[-1]) if self.n_controls else self.start_stamp_ns,
            int(self.epoch_stamps_ns[-1]) if self.n_epochs else self.start_stamp_ns,
        )
        return (last - self.start_stamp_ns) * 1e-9
