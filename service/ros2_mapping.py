"""Which ROS 2 topics feed which robot, and where its outputs go: the ``serve --ros2`` mapping.

A small TOML file (or the flags of ``clients/serve_ros2.py``) becomes a :class:`Ros2Mapping`,
validated by pydantic (unknown keys and wrong types are errors naming the key). Example, with
every default shown (docs/ros2.md, "Mapping"):

.. code-block:: toml

    domain = 0              # ROS_DOMAIN_ID of the robots
    distro = "jazzy"        # the type definitions (and so type hashes) to expect

    [robots.robot1]
    namespace = "/robot1"   # default "/<robot id>"; "" or "/" for none
    odometry = "odom"       # nav_msgs/msg/Odometry -> the odometry motion model (or twist = "cmd_vel")
    landmarks = "landmarks" # sofastslam_msgs/msg/RangeBearingArray
    truth = ""              # optional: nav_msgs/msg/Odometry or geometry_msgs/msg/PoseStamped (truth_type)
    control_noise = [0.05, 0.05, 0.01]

Topic names are relative to the robot's namespace unless they start with ``/``. Frames follow
REP 105: ``map`` (the service's world), ``<robot>/odom`` and ``<robot>/base_link``.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from .messages import (
    MAX_PARTICLES, ROBOT_ID_PATTERN, EstimatorName, Odometry, RunConfig, SensorModel, Unicycle, is_robot_id,
)

__all__ = ["Ros2Robot", "Ros2Outputs", "Ros2Mapping", "MappingError", "load_mapping", "topic_name", "DEFAULT_NOISE"]

_NAME = r"^/?([A-Za-z_~][A-Za-z0-9_]*)?(/[A-Za-z_][A-Za-z0-9_]*)*$"
"""A ROS 2 name (topic or namespace): slash-separated tokens of letters, digits and underscores."""

DEFAULT_NOISE: dict[str, list[float]] = {
    "odometry": [0.05, 0.05, math.radians(1.0)],
    "unicycle": [0.3, math.radians(3.0)],
}
"""Control noise (std per component) when the mapping gives none: dx, dy [m], dtheta [rad] per
odometry increment; v [m/s], omega [rad/s] for velocities."""


class MappingError(ValueError):
    """A ROS 2 mapping that is not valid; the text names the key and what was expected."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


Topic = Annotated[str, Field(pattern=_NAME, max_length=256)]


class Ros2Outputs(_Strict):
    """Output topics (relative to the robot's namespace unless absolute) and frames; "" turns one off."""

    pose: Topic = "slam/pose"
    path: Topic = "slam/path"
    landmarks: Topic = "slam/landmarks"
    tf: Topic = "/tf"
    map_frame: str = Field(default="map", min_length=1, max_length=128)
    odom_frame: str = Field(default="", max_length=128, description="default <robot>/odom")
    base_frame: str = Field(default="", max_length=128, description="default <robot>/base_link")
    path_max_poses: Annotated[int, Field(ge=1, le=100_000)] = 2000


class Ros2Robot(_Strict):
    """One robot: its input topics, the run's settings and its outputs."""

    namespace: Topic | None = Field(default=None, description="default /<robot id>")
    odometry: Topic = "odom"
    twist: Topic = Field(default="", description="geometry_msgs/msg/TwistStamped; replaces odometry")
    landmarks: Topic = "landmarks"
    truth: Topic = ""
    truth_type: Literal["odometry", "pose"] = "odometry"
    control_noise: Annotated[list[Annotated[float, Field(ge=0.0, le=1e6)]], Field(min_length=2, max_length=3)] | None = None
    sensor: SensorModel = Field(default_factory=SensorModel)
    observations_have_ids: bool = True
    estimator: EstimatorName = "sofastslam"
    particles: Annotated[int, Field(ge=1, le=MAX_PARTICLES)] = 100
    seed: Annotated[int, Field(ge=0, le=2**64 - 1)] | None = None
    initial_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    outputs: Ros2Outputs = Field(default_factory=Ros2Outputs)

    @model_validator(mode="after")
    def _one_motion_input(self) -> "Ros2Robot":
        if not self.twist and not self.odometry:
            raise ValueError("give odometry (nav_msgs/msg/Odometry) or twist (geometry_msgs/msg/TwistStamped)")
        k = 2 if self.twist else 3
        if self.control_noise is not None and len(self.control_noise) != k:
            raise ValueError(f"control_noise: expected {k} values for the {self.motion_model} motion model")
        return self

    @property
    def motion_model(self) -> str:
        return "unicycle" if self.twist else "odometry"

    def run_config(self, robot_id: str) -> RunConfig:
        """The session's RunConfig (the ROS 2 decoder sends it before the robot's first message)."""
        model = Unicycle() if self.twist else Odometry()
        noise = list(self.control_noise) if self.control_noise is not None else DEFAULT_NOISE[model.name]
        return RunConfig(
            robot_id=robot_id, motion_model=model, control_noise=noise, sensor=self.sensor,
            observations_have_ids=self.observations_have_ids, initial_pose=self.initial_pose,
            estimator=self.estimator, particles=self.particles, seed=self.seed, source="ros2",
        )


class Ros2Mapping(_Strict):
    """The whole ``serve --ros2`` mapping: the ROS domain and the robots."""

    domain: Annotated[int, Field(ge=0, le=232)] = 0
    distro: Literal["humble", "iron", "jazzy", "kilted"] = "jazzy"
    node_name: str = Field(default="sofastslam", pattern=r"^[A-Za-z_][A-Za-z0-9_]*$", max_length=64)
    robots: dict[str, Ros2Robot] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _robot_ids(self) -> "Ros2Mapping":
        for rid in self.robots:
            if not is_robot_id(rid):
                raise ValueError(f"robots.{rid}: a robot id must match {ROBOT_ID_PATTERN}")
        return self

    def namespace(self, robot_id: str) -> str:
        """The robot's namespace without slashes at either end ("" for none)."""
        ns = self.robots[robot_id].namespace
        return (f"/{robot_id}" if ns is None else ns).strip("/")

    def frames(self, robot_id: str) -> tuple[str, str, str]:
        """(map, odom, base_link) frame ids of the robot (REP 105; ``<robot>/odom`` by default)."""
        out = self.robots[robot_id].outputs
        return out.map_frame, out.odom_frame or f"{robot_id}/odom", out.base_frame or f"{robot_id}/base_link"


def topic_name(namespace: str, topic: str) -> str:
    """The fully qualified topic, without a leading slash: ``("robot1", "odom")`` -> ``robot1/odom``."""
    if topic.startswith("/"):
        return topic.strip("/")
    return "/".join(p for p in (namespace.strip("/"), topic.strip("/")) if p)


def load_mapping(path: str | Path | None = None, **overrides: object) -> Ros2Mapping:
    """Read a TOML mapping (or none), apply top-level ``overrides`` (e.g. ``domain=3``), validate.

    Raises :class:`MappingError` naming the file and the key on a TOML or validation error.
    """
    data: dict[str, object] = {}
    where = "the ROS 2 flags"
    if path is not None:
        where = str(path)
        try:
            data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
        except OSError as exc:
            raise MappingError(f"{path}: cannot read the ROS 2 mapping ({exc.strerror})") from None
        except tomllib.TOMLDecodeError as exc:
            raise MappingError(f"{path}: not valid TOML ({exc})") from None
    data.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return Ros2Mapping.model_validate(data)
    except ValidationError as exc:
        errs = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or '(top)'}: {e['msg']}" for e in exc.errors())
        raise MappingError(f"{where}: {errs}") from None
