"""Request and response models of the REST API (pydantic only, so clients import them cheaply).

The robot routes answer with the live output models of :mod:`service.messages`
(``PoseEstimate``, ``MapEstimate``, ``Trajectory``, ``SessionStatus``); these are the rest.
"""

from __future__ import annotations

import math
from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictFloat

from .messages import MAX_ABS_COORD_M, EstimatorName

__all__ = [
    "ErrorBody",
    "ValidationIssue",
    "ValidationErrorBody",
    "RecorderState",
    "IngestStats",
    "Health",
    "RobotSummary",
    "RobotList",
    "ResetRequest",
    "EvaluationOptions",
    "EvaluationLinks",
    "InputSummary",
    "Evaluation",
    "EvaluationList",
    "JOB_STATUSES",
]

JOB_STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")


class ErrorBody(BaseModel):
    """The body of every error answer (401, 404, 409, 413, 415, 503, and 422 from a check)."""

    detail: str = Field(description="what went wrong and what was expected")


class ValidationIssue(BaseModel):
    """One of FastAPI's request validation errors (pydantic's error format)."""

    model_config = ConfigDict(extra="allow")
    loc: list[str | int] = Field(description="where: e.g. ['body', 'x'] or ['query', 'particles']")
    msg: str
    type: str


class ValidationErrorBody(BaseModel):
    """A 422 answer: the list of validation errors of a bad parameter or body, or the reason as a string
    (a log that fails the upload check, a reset pose the session refuses)."""

    detail: str | list[ValidationIssue]


class RecorderState(BaseModel):
    """The recorder's writer process (``service.recorder.RecorderHost.health()``)."""

    alive: bool = Field(description="the writer process is running")
    restarts: int = Field(description="times the writer was restarted after it died")
    skipped_items: int = Field(description="items the writer could not encode and skipped")
    reason: str | None = Field(default=None, description="why the writer is down (None while it is alive)")


class IngestStats(BaseModel):
    """Zenoh ingest counters (``service.ingest.Ingest.stats()``): every message under ``sofastslam/robots/``
    is counted once here. ``routed`` ones are counted from then on by their robot's session
    (``/v1/robots/{id}/status``); the others reached no session and are counted here by reason. Once
    ingest is idle, ``received`` is the sum of all the other counters except ``admin_pending``."""

    received: int = Field(description="messages handled by ingest")
    routed: int = Field(default=0, description="taken by a robot's session (counted on its status)")
    configs: int = Field(default=0, description="configs applied (a session started or restarted)")
    admin_pending: int = Field(default=0, description="configs and new robots' first messages not yet handled")
    internal_error: int = Field(default=0, description="messages lost to an unexpected error (a bug)")
    rejected: dict[str, int] = Field(
        default_factory=dict,
        description="data attributed to no session, by reason: unknown_key, invalid_robot_id, unknown_channel, "
        "too_large, a validation reason of a robot's first message (malformed_json, out_of_range, ...), max_sessions, ...",
    )
    config_rejected: dict[str, int] = Field(default_factory=dict, description="configs not applied, by reason")
    dropped: dict[str, int] = Field(default_factory=dict, description="valid messages not handled, by reason")
    other: dict[str, int] = Field(default_factory=dict, description="any other counter of Ingest.stats(), as it is")
    accounting: dict[str, int] = Field(
        default_factory=dict,
        description="where every handled message went (service.ingest.LiveService.accounting): `handled` and a "
        "breakdown over the ingest and every session, live or restarted, that sums to it once idle (docs/limits.md)",
    )

    @classmethod
    def from_stats(cls, stats: dict[str, int]) -> "IngestStats":
        """Group the flat ``Ingest.stats()`` keys (``received``, ``rejected:<reason>``, ...)."""
        plain = {"received", "routed", "configs", "admin_pending", "internal_error"}
        groups: dict[str, dict[str, int]] = {"rejected": {}, "config_rejected": {}, "dropped": {}, "other": {}}
        fields: dict[str, Any] = {}
        for key, value in stats.items():
            prefix, sep, reason = key.partition(":")
            if key in plain:
                fields[key] = int(value)
            elif sep and prefix in ("rejected", "config_rejected", "dropped"):
                groups[prefix][reason] = int(value)
            else:
                groups["other"][key] = int(value)
        fields.setdefault("received", 0)
        return cls(**fields, **groups)


class Health(BaseModel):
    """``/healthz``: 200 with status ok, or 503 with status unavailable and the reason in ``detail``."""

    status: Literal["ok", "unavailable"] = "ok"
    detail: str | None = Field(default=None, description="why the service is unavailable (with status unavailable)")
    version: str
    uptime_s: float
    robots: int
    jobs_queued: int
    jobs_running: int
    recorder: RecorderState | None = Field(default=None, description="the recorder's writer (None: not recording)")
    ingest: IngestStats | None = Field(default=None, description="ingest counters not attributed to a robot")


class RobotSummary(BaseModel):
    id: str
    state: str
    estimator: str
    default_config: bool
    controls_processed: int
    observations_processed: int
    last_processed_stamp_ns: int | None
    closed: bool
    links: dict[str, str]


class RobotList(BaseModel):
    robots: list[RobotSummary]


class ResetRequest(BaseModel):
    """Optional initial pose of a reset (world frame, metres and radians): finite, ``|x|, |y| <=
    service.messages.MAX_ABS_COORD_M``, ``|theta| <= 2 pi`` (either convention, (-pi, pi] or [0, 2 pi))."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    x: StrictFloat = Field(ge=-MAX_ABS_COORD_M, le=MAX_ABS_COORD_M, description="metres")
    y: StrictFloat = Field(ge=-MAX_ABS_COORD_M, le=MAX_ABS_COORD_M, description="metres")
    theta: StrictFloat = Field(ge=-2 * math.pi, le=2 * math.pi, description="radians")


class EvaluationOptions(BaseModel):
    """Options of an evaluation (query parameters). Each defaults to the log's RunConfig value,
    so by default an evaluation re-runs exactly what the recorded session ran."""

    model_config = ConfigDict(extra="forbid")
    estimator: EstimatorName | None = Field(
        default=None, description="estimator (default: the log's, else sofastslam)"
    )
    particles: int | None = Field(default=None, ge=1, le=100_000, description="particles (default: the log's)")
    seed: int | None = Field(default=None, ge=0, description="estimator seed (default: the log's, else 0)")

    def resolved(self, estimator: str, particles: int, seed: int | None) -> dict[str, Any]:
        """The options with the log's values filled in where none was given."""
        return {
            "estimator": self.estimator or estimator,
            "particles": self.particles if self.particles is not None else particles,
            "seed": self.seed if self.seed is not None else (seed if seed is not None else 0),
        }


class EvaluationLinks(BaseModel):
    self: str
    events: str
    report: str | None = None
    plots: dict[str, str] = Field(default_factory=dict)


class InputSummary(BaseModel):
    bytes: int
    robot_id: str
    estimator: str = Field(description="the estimator of the log's RunConfig")
    particles: int = Field(description="the particle count of the log's RunConfig")
    seed: int | None = Field(description="the seed of the log's RunConfig")
    controls: int
    observation_epochs: int
    truth: int
    has_true_map: bool
    recovered: bool = Field(description="the log was unfinished (writer killed) and was read up to its last chunk")


class Evaluation(BaseModel):
    id: str
    status: Literal["queued", "running", "succeeded", "failed", "cancelled"]
    progress: float = Field(ge=0.0, le=1.0)
    message: str
    error: str | None
    options: dict[str, Any]
    source: str
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    attempts: int
    cancel_requested: bool
    links: EvaluationLinks
    input: InputSummary | None = Field(default=None, description="what the check learnt about the log (on creation)")


class EvaluationList(BaseModel):
    evaluations: list[Evaluation]
