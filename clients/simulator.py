"""The paper's test bed: a literal port of Tim Bailey's FastSLAM simulator.

Source: the ACFR SLAM simulator by Tim Bailey and Juan Nieto (``fastslam2_sim.m``,
``compute_steering.m``, ``vehicle_model.m``, ``get_observations.m``; OpenSLAM
collection). Facts restated in ``docs/simulator.md``:

- kinematic bicycle driven by the noise-free (V, G) from a waypoint steering controller;
- one noisy control per step, ``(V + sigma_V n1, G + sigma_G n2)``;
- the literal ``dtsum`` observation timing (``dtsum += dt; if dtsum >= DT_OBSERVE``),
  which with IEEE doubles observes every 9th step, not every 8th;
- a front 180 degree range-bearing sensor (bounding box, half-plane, circle tests),
  bearings ``atan2(dy, dx) - phi`` left unwrapped as in the original.

With the default map and two loops a run has 17,382 controls, 1,931 epochs and
2,050 observations of 30 landmarks. Randomness comes from one seeded
``numpy.random.Generator`` (two normals per control, then two per observation).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from importlib.resources import files
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from estimators.angles import wrap
from estimators.models import bicycle
from estimators.sequence import Sequence
from service.mcaplog import sequence_fields
from service.messages import Bicycle, RunConfig, SensorModel

__all__ = ["SimConfig", "WorldMap", "load_map", "default_map_path", "simulate"]


@dataclass(frozen=True)
class WorldMap:
    """Landmarks ``(L, 2)`` and waypoints ``(W, 2)`` in metres, world frame."""

    landmarks: NDArray[np.float64]
    waypoints: NDArray[np.float64]


def default_map_path() -> Path:
    """The paper's map (``example_webmap`` of Bailey's simulator), shipped with the package."""
    return Path(str(files("clients") / "data" / "webmap.json"))


def load_map(path: str | Path | None = None) -> WorldMap:
    """Read a map JSON file with ``landmarks`` and ``waypoints`` lists of [x, y]."""
    p = Path(path) if path is not None else default_map_path()
    try:
        data = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{p}: expected a JSON map file with 'landmarks' and 'waypoints': {exc}") from None
    out = {}
    for key in ("landmarks", "waypoints"):
        if key not in data:
            raise ValueError(f"{p}: missing key {key!r}; expected lists of [x, y] pairs")
        arr = np.asarray(data[key], dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] == 0 or not np.all(np.isfinite(arr)):
            raise ValueError(f"{p}: {key!r} must be a non-empty list of finite [x, y] pairs, got shape {arr.shape}")
        out[key] = arr
    return WorldMap(landmarks=out["landmarks"], waypoints=out["waypoints"])


@dataclass(frozen=True)
class SimConfig:
    """Every default of Bailey's ``configfile.m`` (docs/simulator.md)."""

    speed_mps: float = 3.0
    max_steer_rad: float = math.radians(30.0)
    rate_steer_radps: float = math.radians(20.0)
    wheelbase_m: float = 4.0
    dt_controls_s: float = 0.025
    dt_observe_s: float = 8 * 0.025
    sigma_v_mps: float = 0.3
    sigma_g_rad: float = math.radians(3.0)
    sigma_r_m: float = 0.1
    sigma_b_rad: float = math.radians(1.0)
    max_range_m: float = 30.0
    fov_rad: float = math.pi
    at_waypoint_m: float = 1.0
    loops: int = 2
    seed: int = 0
    ids: bool = True
    robot_id: str = "sim"
    max_steps: int = 1_000_000
    world: WorldMap | None = field(default=None, compare=False)

    def with_(self, **kw: object) -> "SimConfig":
        return replace(self, **kw)


def _visible(x: NDArray[np.float64], lm: NDArray[np.float64], rmax: float, fov: float) -> NDArray[np.intp]:
    """Indices of visible landmarks, in landmark order (Bailey's ``get_visible_landmarks``)."""
    dx = lm[:, 0] - x[0]
    dy = lm[:, 1] - x[1]
    phi = x[2]
    inside = (np.abs(dx) < rmax) & (np.abs(dy) < rmax) & ((dx * dx + dy * dy) < rmax * rmax)
    if fov == math.pi:
        inside &= (dx * math.cos(phi) + dy * math.sin(phi)) > 0
    elif fov < 2 * math.pi:
        inside &= np.abs(wrap(np.arctan2(dy, dx) - phi)) < 0.5 * fov
    return np.flatnonzero(inside)


def simulate(cfg: SimConfig = SimConfig()) -> tuple[RunConfig, Sequence]:
    """Run the simulator; returns the log's config and the whole run as a Sequence.

    Stamps: control ``k`` (1-based) at ``k * dt`` (integer ns), acting over the step that
    ends there; the observation epoch after step ``k`` carries the same stamp; truth is the
    pose after each step.
    """
    world = cfg.world if cfg.world is not None else load_map()
    lm, wp = world.landmarks, world.waypoints
    rng = np.random.default_rng(cfg.seed)
    dt = cfg.dt_controls_s
    dt_ns = int(round(dt * 1e9))
    params = {"wheelbase_m": cfg.wheelbase_m}
    xtrue = np.zeros(3)
    g = 0.0
    iwp = 0  # 0-based index of the current waypoint; -1 once the last one is reached
    loops = cfg.loops
    dtsum = 0.0
    max_delta = cfg.rate_steer_radps * dt

    controls: list[tuple[float, float]] = []
    truth: list[NDArray[np.float64]] = []
    epoch_steps: list[int] = []
    obs_z: list[tuple[float, float]] = []
    obs_ids: list[int] = []
    offsets = [0]
    step = 0
    while iwp != -1:
        if step >= cfg.max_steps:
            raise RuntimeError(f"simulation did not finish within max_steps={cfg.max_steps}; waypoints unreachable?")
        # compute_steering.m
        cwp = wp[iwp]
        d2 = (cwp[0] - xtrue[0]) ** 2 + (cwp[1] - xtrue[1]) ** 2
        reached_end = False
        if d2 < cfg.at_waypoint_m**2:
            iwp += 1
            if iwp >= len(wp):
                iwp = -1
                reached_end = True
            else:
                cwp = wp[iwp]
        if not reached_end:
            dg = float(wrap(math.atan2(cwp[1] - xtrue[1], cwp[0] - xtrue[0]) - xtrue[2] - g))
            if abs(dg) > max_delta:
                dg = math.copysign(max_delta, dg)
            g = g + dg
            if abs(g) > cfg.max_steer_rad:
                g = math.copysign(cfg.max_steer_rad, g)
        if iwp == -1 and loops > 1:
            iwp = 0
            loops -= 1
        # vehicle_model.m, driven by the noise-free control
        xtrue = bicycle(xtrue, (cfg.speed_mps, g), dt, params)
        n = rng.standard_normal(2)
        controls.append((cfg.speed_mps + cfg.sigma_v_mps * n[0], g + cfg.sigma_g_rad * n[1]))
        truth.append(xtrue)
        step += 1
        dtsum += dt
        if dtsum >= cfg.dt_observe_s:
            dtsum = 0.0
            idx = _visible(xtrue, lm, cfg.max_range_m, cfg.fov_rad)
            dx = lm[idx, 0] - xtrue[0]
            dy = lm[idx, 1] - xtrue[1]
            r = np.sqrt(dx * dx + dy * dy)
            b = np.arctan2(dy, dx) - xtrue[2]
            r = r + rng.standard_normal(len(idx)) * cfg.sigma_r_m
            b = b + rng.standard_normal(len(idx)) * cfg.sigma_b_rad
            epoch_steps.append(step)
            obs_z.extend(zip(r.tolist(), b.tolist()))
            obs_ids.extend(idx.tolist())
            offsets.append(len(obs_ids))

    stamps = np.arange(1, step + 1, dtype=np.int64) * dt_ns
    true_ids = np.array(obs_ids, dtype=np.int64)
    run_config = RunConfig(
        robot_id=cfg.robot_id,
        motion_model=Bicycle(wheelbase_m=cfg.wheelbase_m),
        control_noise=[cfg.sigma_v_mps, cfg.sigma_g_rad],
        sensor=SensorModel(
            sigma_range_m=cfg.sigma_r_m,
            sigma_bearing_rad=cfg.sigma_b_rad,
            max_range_m=cfg.max_range_m,
            fov_rad=cfg.fov_rad,
        ),
        observations_have_ids=cfg.ids,
        start_stamp_ns=0,
        initial_pose=(0.0, 0.0, 0.0),
        seed=cfg.seed,
        source="bailey-simulator",
    )
    seq = Sequence(
        **sequence_fields(run_config),
        control_stamps_ns=stamps,
        controls=np.array(controls, dtype=np.float64).reshape(-1, 2),
        epoch_stamps_ns=np.array(epoch_steps, dtype=np.int64) * dt_ns,
        obs_offsets=np.array(offsets, dtype=np.int64),
        obs_z=np.array(obs_z, dtype=np.float64).reshape(-1, 2),
        obs_ids=true_ids if cfg.ids else np.full(len(true_ids), -1, dtype=np.int64),
        truth_stamps_ns=stamps.copy(),
        truth_poses=np.array(truth, dtype=np.float64).reshape(-1, 3),
        true_landmark_ids=np.arange(len(lm), dtype=np.int64),
        true_landmarks=lm.copy(),
        obs_true_ids=true_ids,
    )
    return run_config, seq
