"""The message schema, defined once.

Every message that enters or leaves sofastslam is one of these pydantic models: the
MCAP log channels (``service.mcaplog``) and the Zenoh payloads (``service.ingest``)
both use them, as JSON. Each model's JSON Schema is ``Model.json_schema()``. The inputs are
defined here, the outputs in :mod:`service.messages_out` (re-exported here), the base class
and :func:`parse` in :mod:`service.messages_base`. Rules, bounds and reasons: ``docs/messages.md``.

Units: SI and radians; stamps are integer nanoseconds. See ``docs/design.md`` for the
timing semantics (a control at ``t_k`` acts over ``(t_{k-1}, t_k]``).

Validation of an input rejects unknown fields, wrong shapes, NaN/inf, wrong JSON types
(strict: ``"1000"``, ``true`` or ``5.0`` for an integer; a string or boolean for a float) and
every number beyond its bound: stamps, seqs and ids 0 .. 2**63-1, seed 0 .. 2**64-1,
coordinates within :data:`MAX_ABS_COORD_M`, headings within :data:`MAX_ABS_ANGLE_RAD`,
controls within :data:`MAX_ABS_CONTROL`, ranges within :data:`MAX_RANGE_M`, noise stds within
[:data:`MIN_NOISE_STD`, :data:`MAX_NOISE_STD`]. Tighter per-run model limits
(:class:`InputLimits`, ``RunConfig.limits``) are checked by the live session
(:meth:`Control.check_limits`, :meth:`Observations.check_limits`).

Use :func:`parse` to turn bytes into a model: it raises :class:`MessageError`, whose ``reason``
is one of :data:`REASONS`, a short counter key:

- ``malformed_json``: not UTF-8, not JSON, or not a JSON object;
- ``non_finite``: NaN, Infinity, or a number literal beyond the float range (``1e400``);
- ``unknown_field``: a field the model does not have;
- ``missing_field``: a required field is absent;
- ``wrong_type``: a JSON value of the wrong type (``"1000"`` or ``true`` for an integer, ``1.5``
  for an integer, a string for a float, a number for a string, an object for a list, ...);
- ``out_of_range``: a number beyond its bound (the text names the field and the bound);
- ``shape``: a list or string of the wrong length;
- ``schema``: any other rule (an unknown motion-model or estimator name, a robot id that does not
  match :data:`ROBOT_ID_PATTERN`, control noise that does not fit the motion model).

Its text names the field, what was expected and what was given.
"""

from __future__ import annotations

import math
import re
from typing import Annotated, Literal, Union

from pydantic import Field, Strict, model_validator

from .messages_base import (
    INT64_MAX,
    MAX_LANDMARKS_IN_MAP,
    MAX_OBSERVATIONS_PER_MESSAGE,
    REASONS,
    UINT64_MAX,
    MessageError,
    Msg,
    Seq,
    StampNs,
    parse,
    schema_bytes,
    software_version,
    StrictInteger,
    StrictNumber,
)
from .messages_out import (
    OUTPUT_SCHEMA_NAMES,
    EventKind,
    LandmarkEstimate,
    MapEstimate,
    PoseEstimate,
    SessionEvent,
    SessionState,
    SessionStatus,
    Trajectory,
    TrackingState,
)

__all__ = [
    "EstimatorName",
    "MessageError",
    "REASONS",
    "Bicycle",
    "Unicycle",
    "Odometry",
    "Acfr",
    "MotionModel",
    "SensorModel",
    "InputLimits",
    "RunConfig",
    "Control",
    "Observation",
    "Observations",
    "GroundTruth",
    "TrueLandmark",
    "TrueMap",
    "SCHEMA_NAMES",
    "parse",
    "schema_bytes",
    "control_dim",
    "software_version",
    "ROBOT_ID_PATTERN",
    "ROBOT_ID_RE",
    "is_robot_id",
    "INT64_MAX",
    "UINT64_MAX",
    "MAX_ABS_COORD_M",
    "MAX_ABS_ANGLE_RAD",
    "MAX_ABS_CONTROL",
    "MAX_RANGE_M",
    "MAX_NOISE_STD",
    "MIN_NOISE_STD",
    "MAX_VEHICLE_DIM_M",
    "MIN_WHEELBASE_M",
    "MAX_PARTICLES",
    "MAX_OBSERVATIONS_PER_MESSAGE",
    "MAX_LANDMARKS_IN_MAP",
    "MAX_TEXT_CHARS",
    # outputs (service.messages_out)
    "TrackingState",
    "PoseEstimate",
    "LandmarkEstimate",
    "MapEstimate",
    "Trajectory",
    "SessionStatus",
    "SessionState",
    "EventKind",
    "SessionEvent",
]

ROBOT_ID_PATTERN = r"[A-Za-z0-9_\-]{1,64}"
"""The one robot-id pattern (no anchors): Zenoh key, REST path, file names, ``RunConfig.robot_id``."""
ROBOT_ID_RE = re.compile(ROBOT_ID_PATTERN)

MAX_ABS_COORD_M = 1e8
"""Bound on |x|, |y| of any input coordinate [m]: initial pose, truth, true map, reset pose. Holds
UTM eastings and northings (< 1e7 m) with room; float64 still resolves 2e-8 m there."""
MAX_ABS_ANGLE_RAD = 1e4
"""Bound on an input heading [rad] (initial pose, truth, reset pose): unwrapped headings of
~1,600 turns pass; float64 still resolves 2e-12 rad there."""
MAX_ABS_CONTROL = 1e9
"""Schema bound on each |u_i| of a control (its units); the per-run bound is ``RunConfig.limits``."""
MAX_RANGE_M = 1e9
"""Schema bound on a range [m] (an observation's, a sensor's maximum); per run: ``RunConfig.limits``."""
MAX_NOISE_STD = 1e6
"""Bound on a noise standard deviation (control noise in the control's units, range noise [m])."""
MIN_NOISE_STD = 1e-9
"""Smallest sensor noise std (range [m], bearing [rad]): its variance and inverse stay normal floats."""
MAX_VEHICLE_DIM_M = 1e3
"""Bound on a vehicle dimension [m] (wheelbase, sensor offsets)."""
MIN_WHEELBASE_M = 1e-3
"""Smallest wheelbase [m] (the bicycle models divide by it)."""
MAX_PARTICLES = 100_000
"""Schema bound on ``RunConfig.particles``; the live service's own cap is ``--max-particles``."""
MAX_TEXT_CHARS = 4096
"""Bound on the free-text fields (``RunConfig.source``, ``software_version``)."""


def is_robot_id(text: object) -> bool:
    """True when ``text`` is a str that matches :data:`ROBOT_ID_PATTERN` as a whole (``re.fullmatch``)."""
    return isinstance(text, str) and ROBOT_ID_RE.fullmatch(text) is not None


Coord = Annotated[StrictNumber, Field(ge=-MAX_ABS_COORD_M, le=MAX_ABS_COORD_M, description="coordinate [m]")]
Heading = Annotated[StrictNumber, Field(ge=-MAX_ABS_ANGLE_RAD, le=MAX_ABS_ANGLE_RAD, description="heading [rad]")]
ControlValue = Annotated[StrictNumber, Field(ge=-MAX_ABS_CONTROL, le=MAX_ABS_CONTROL)]
Bearing = Annotated[StrictNumber, Field(ge=-2 * math.pi, le=2 * math.pi, description="bearing [rad]")]
Range = Annotated[StrictNumber, Field(ge=0.0, le=MAX_RANGE_M, description="range [m]")]
ControlStd = Annotated[StrictNumber, Field(ge=0.0, le=MAX_NOISE_STD)]
Wheelbase = Annotated[StrictNumber, Field(ge=MIN_WHEELBASE_M, le=MAX_VEHICLE_DIM_M)]
Offset = Annotated[StrictNumber, Field(ge=-MAX_VEHICLE_DIM_M, le=MAX_VEHICLE_DIM_M)]
LandmarkId = Annotated[StrictInteger, Field(ge=0, le=INT64_MAX, description="landmark id (0 .. 2**63-1)")]
Text = Annotated[str, Field(max_length=MAX_TEXT_CHARS)]


class Bicycle(Msg):
    """Kinematic bicycle of Bailey's simulator: u = (V [m/s], G steer [rad])."""

    name: Literal["bicycle"] = "bicycle"
    wheelbase_m: Wheelbase = 4.0


class Unicycle(Msg):
    """Unicycle: u = (v [m/s], omega [rad/s]), midpoint integration."""

    name: Literal["unicycle"] = "unicycle"


class Odometry(Msg):
    """Body-frame increments: u = (dx [m], dy [m], dtheta [rad]) per control."""

    name: Literal["odometry"] = "odometry"


class Acfr(Msg):
    """ACFR Victoria Park utility vehicle (``estimators.models.acfr``): u = (v [m/s] rear-left wheel
    encoder speed, steer [rad] front-wheel angle). The estimated pose is the **laser's** (its position,
    the vehicle heading). Defaults: ACFR ``info.txt`` (Victoria Park README)."""

    name: Literal["acfr"] = "acfr"
    wheelbase_m: Wheelbase = Field(default=2.83, description="L: rear axle to front axle")
    encoder_offset_m: Annotated[StrictNumber, Field(ge=0.0, le=MAX_VEHICLE_DIM_M)] = Field(
        default=0.76, description="H: rear-axle centre to the encoder wheel, sideways"
    )
    laser_forward_m: Offset = Field(default=0.95, description="a: laser ahead of the front axle")
    laser_lateral_m: Offset = Field(default=0.50, description="b: laser lateral offset")


MotionModel = Annotated[Union[Bicycle, Unicycle, Odometry, Acfr], Field(discriminator="name")]

_CONTROL_DIMS = {"bicycle": 2, "unicycle": 2, "odometry": 3, "acfr": 2}


def control_dim(model_name: str) -> int:
    """Number of control components of a motion model."""
    try:
        return _CONTROL_DIMS[model_name]
    except KeyError:
        raise MessageError(f"unknown motion model {model_name!r}; expected one of {sorted(_CONTROL_DIMS)}") from None


class SensorModel(Msg):
    """Range-bearing sensor: noise std, maximum range and field of view (centred forward)."""

    sigma_range_m: Annotated[StrictNumber, Field(ge=MIN_NOISE_STD, le=MAX_NOISE_STD)] = 0.1
    sigma_bearing_rad: Annotated[StrictNumber, Field(ge=MIN_NOISE_STD, le=2 * math.pi)] = math.radians(1.0)
    max_range_m: Annotated[StrictNumber, Field(gt=0.0, le=MAX_RANGE_M)] = 30.0
    fov_rad: Annotated[StrictNumber, Field(gt=0.0, le=2 * math.pi)] = math.pi


class InputLimits(Msg):
    """Per-run model limits on the input values, checked by the live session (reason ``out_of_range``).

    Tighter than the schema's bounds; a log without ``limits`` gets these defaults.
    """

    max_abs_control: Annotated[StrictNumber, Field(gt=0.0, le=MAX_ABS_CONTROL)] = Field(
        default=1e3, description="bound on each |u_i| of a control, in the control's units (m/s, rad, m, ...)"
    )
    max_range_m: Annotated[StrictNumber, Field(gt=0.0, le=MAX_RANGE_M)] = Field(
        default=1e4, description="bound on an observation's range [m]"
    )


EstimatorName = Literal["sofastslam", "fastslam1", "fastslam2", "ufastslam", "sofastslam-rm", "sofastslam-islands",
                        "sofastslam-smooth"]
"""The registered estimators (estimators.base). The opt-in remedies of docs/pareto.md at their default options:
``sofastslam-rm`` (fixed-lag resample-move), ``sofastslam-islands`` (averaged islands), ``sofastslam-smooth``
(lineage smoothing at loop closures). A test checks this list against the registry."""


class RunConfig(Msg):
    """Configuration of one robot's run: models, noise, limits, and provenance (seed, version)."""

    robot_id: Annotated[str, Field(pattern=f"^{ROBOT_ID_PATTERN}$")] = "robot"
    motion_model: MotionModel = Field(default_factory=Bicycle)
    control_noise: Annotated[list[ControlStd], Field(min_length=1, max_length=6)] = Field(
        default_factory=lambda: [0.3, math.radians(3.0)],
        description="std of each control component, in the control's units",
    )
    sensor: SensorModel = Field(default_factory=SensorModel)
    observations_have_ids: Annotated[bool, Strict()] = True
    start_stamp_ns: StampNs = 0
    initial_pose: tuple[Coord, Coord, Heading] = (0.0, 0.0, 0.0)
    estimator: EstimatorName = "sofastslam"
    particles: Annotated[StrictInteger, Field(ge=1, le=MAX_PARTICLES)] = 100
    seed: Annotated[StrictInteger, Field(ge=0, le=UINT64_MAX)] | None = Field(
        default=None, description="RNG seed (0 .. 2**64-1); None: the service draws one"
    )
    software_version: Annotated[str, Field(max_length=128)] = Field(default_factory=software_version)
    source: Text = ""
    limits: InputLimits = Field(default_factory=InputLimits)

    @model_validator(mode="after")
    def _noise_matches_model(self) -> "RunConfig":
        k = _CONTROL_DIMS[self.motion_model.name]
        if len(self.control_noise) != k:
            raise ValueError(
                f"control_noise: expected {k} values for motion model {self.motion_model.name!r}, "
                f"got {len(self.control_noise)}"
            )
        return self


def _beyond(field: str, value: float, bound: float, name: str) -> MessageError:
    return MessageError(
        f"{field}: |{value!r}| exceeds {name} = {bound!r} (RunConfig.limits)", reason="out_of_range"
    )


class Control(Msg):
    """One control, acting over the interval that ends at ``stamp_ns``."""

    stamp_ns: StampNs
    seq: Seq
    u: Annotated[list[ControlValue], Field(min_length=1, max_length=6)]

    def check_against(self, config: RunConfig) -> None:
        """Raise :class:`MessageError` (reason ``shape``) if ``u`` does not fit the config's model."""
        k = _CONTROL_DIMS[config.motion_model.name]
        if len(self.u) != k:
            raise MessageError(
                f"Control.u: expected {k} values for motion model {config.motion_model.name!r}, got {len(self.u)}",
                reason="shape",
            )

    def check_limits(self, limits: InputLimits) -> None:
        """Raise :class:`MessageError` (reason ``out_of_range``) if some |u_i| > ``limits.max_abs_control``."""
        bound = limits.max_abs_control
        for i, v in enumerate(self.u):
            if abs(v) > bound:
                raise _beyond(f"Control.u.{i}", v, bound, "max_abs_control")


class Observation(Msg):
    """One range-bearing detection; ``landmark_id`` is None when association is unknown."""

    range_m: Range
    bearing_rad: Bearing
    landmark_id: LandmarkId | None = None


class Observations(Msg):
    """All detections of one sensor epoch."""

    stamp_ns: StampNs
    seq: Seq
    observations: Annotated[list[Observation], Field(max_length=MAX_OBSERVATIONS_PER_MESSAGE)]

    def check_limits(self, limits: InputLimits) -> None:
        """Raise :class:`MessageError` (reason ``out_of_range``) if a range > ``limits.max_range_m``."""
        bound = limits.max_range_m
        for i, o in enumerate(self.observations):
            if o.range_m > bound:
                raise _beyond(f"Observations.observations.{i}.range_m", o.range_m, bound, "max_range_m")


class GroundTruth(Msg):
    """True pose at ``stamp_ns``; ``theta`` is None for position-only truth (e.g. GPS)."""

    stamp_ns: StampNs
    seq: Seq
    x: Coord
    y: Coord
    theta: Heading | None = None
    observed_landmark_ids: Annotated[list[LandmarkId], Field(max_length=MAX_OBSERVATIONS_PER_MESSAGE)] | None = Field(
        default=None,
        description="true ids of the landmarks in the Observations with the same stamp, in their order",
    )


class TrueLandmark(Msg):
    id: LandmarkId
    x: Coord
    y: Coord


class TrueMap(Msg):
    """The true landmark map, sent once."""

    stamp_ns: StampNs
    landmarks: Annotated[list[TrueLandmark], Field(max_length=MAX_LANDMARKS_IN_MAP)]


SCHEMA_NAMES: dict[type[Msg], str] = {
    RunConfig: "sofastslam.RunConfig",
    Control: "sofastslam.Control",
    Observations: "sofastslam.Observations",
    GroundTruth: "sofastslam.GroundTruth",
    TrueMap: "sofastslam.TrueMap",
    **OUTPUT_SCHEMA_NAMES,
}
