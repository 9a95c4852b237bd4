"""Messages of the live cross-check (issue 16; docs/crosscheck.md).

- :class:`ReferencePose`: the causal iSAM2 reference's latest pose beside a live session
  (Zenoh ``sofastslam/slam/<id>/reference/pose``, recording ``/reference/pose``).
- :class:`CrosscheckReport`: one periodic batch check of a session's data so far against the
  multi-start batch smoother ``score`` uses, with its verdict (Zenoh ``sofastslam/slam/<id>/crosscheck``,
  recording ``/crosscheck``, ``GET /v1/robots/{id}/crosscheck``).
- :class:`CrosscheckFigures`: the figures of one comparison (filter vs smoother, vs reference, vs truth).

Like :mod:`service.messages_out`, the service builds these from its own state: numbers are finite
(NaN/inf rejected; an undefined figure is ``None``), unknown fields are rejected, and
``Model.model_validate_json(m.to_json()) == m``. ``Model.json_schema()`` is the MCAP/Zenoh schema
(:func:`service.messages_base.schema_bytes`).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from .messages_base import Finite, Msg, NonNeg, StampNs

__all__ = [
    "ReferencePose",
    "CrosscheckFigures",
    "CrosscheckReport",
    "Verdict",
    "VERDICTS",
    "CROSSCHECK_SCHEMA_NAMES",
]

Verdict = Literal["consistent", "drifting", "diverged"]
#: The verdicts, from best to worst (an index is a severity).
VERDICTS: tuple[str, ...] = ("consistent", "drifting", "diverged")

Cov3 = Annotated[list[Finite], Field(min_length=9, max_length=9, description="3x3 covariance, row-major")]
Count = Annotated[int, Field(ge=0)]


class ReferencePose(Msg):
    """The causal iSAM2 reference's latest keyframe pose (reference.isam_stream.IsamStream.pose()).

    ``stamp_ns`` is the stamp of the latest keyframe (an observation epoch, or the first control);
    ``covariance`` its marginal covariance (x, y, theta; row-major) when it was computed.
    """

    robot_id: str
    stamp_ns: StampNs
    x: Finite
    y: Finite
    theta: Finite
    covariance: Cov3 | None = Field(default=None, description="marginal covariance of the latest keyframe pose")
    keyframes: Count = Field(description="iSAM2 keyframes so far")
    controls: Count = Field(description="controls fed so far")
    epochs: Count = Field(default=0, description="observation epochs fed so far")
    landmarks: Count = Field(default=0, description="landmarks in the iSAM2 estimate")


class CrosscheckFigures(Msg):
    """Figures of one estimate against another over a check's window.

    Positions in metres, headings in radians (wrapped differences). ``poses`` is how many poses were
    paired; ``landmarks_matched`` how many landmarks after association (None: maps not compared);
    ``nees_mean`` the mean pose NEES (3 dof) against the other's covariance (None: not computed).
    """

    position_rmse_m: NonNeg | None = None
    heading_rmse_rad: NonNeg | None = None
    final_position_error_m: NonNeg | None = None
    final_heading_error_rad: NonNeg | None = None
    landmark_rmse_m: NonNeg | None = None
    landmarks_matched: Count | None = None
    nees_mean: NonNeg | None = None
    nees_count: Count | None = None
    poses: Count = 0


class CrosscheckReport(Msg):
    """One batch check of a session over its data so far (docs/crosscheck.md).

    The window runs from ``window_start_stamp_ns`` (the session's first input) to ``stamp_ns`` (the
    last input included). ``verdict`` comes from ``thresholds`` applied to ``filter_vs_smoother``
    (and the NEES); ``reasons`` says which threshold decided, with the numbers.
    """

    robot_id: str
    check_index: Count = Field(description="0 for the session's first check, then 1, 2, ...")
    window_start_stamp_ns: StampNs
    stamp_ns: StampNs = Field(description="stamp of the last input included in the check")
    controls: Count
    epochs: Count
    verdict: Verdict
    reasons: list[str] = Field(default_factory=list, description="the thresholds that decided, in words, with numbers")
    filter_vs_smoother: CrosscheckFigures
    filter_vs_reference: CrosscheckFigures
    filter_vs_smoother_recent: CrosscheckFigures | None = Field(
        default=None, description="filter vs smoother over the last thresholds['recent_s'] seconds of the window"
    )
    filter_vs_reference_recent: CrosscheckFigures | None = Field(
        default=None, description="filter vs the causal reference over the last thresholds['recent_s'] seconds"
    )
    smoother_vs_truth: CrosscheckFigures | None = None
    filter_vs_truth: CrosscheckFigures | None = None
    reference_vs_truth: CrosscheckFigures | None = None
    thresholds: dict[str, Finite] = Field(default_factory=dict)
    smoother_final_error: NonNeg | None = Field(default=None, description="final graph error of the chosen start")
    smoother_chi2_ratio: NonNeg | None = Field(
        default=None, description="2 * final error / dof of the smoother's graph (about 1 when the noise models fit)"
    )
    smoother_dof: Count = Field(default=0, description="degrees of freedom of the smoother's graph")
    smoother_start_used: str | None = Field(default=None, description="initial guess the smoother kept")
    smoother_keyframes: Count = 0
    map_extent_m: NonNeg | None = Field(default=None, description="diagonal of the smoother's map and path bounds")
    duration_s: NonNeg = Field(description="wall seconds of the check (smoother and figures)")
    cpu_s: NonNeg | None = Field(default=None, description="process CPU seconds of the check")


CROSSCHECK_SCHEMA_NAMES: dict[type[Msg], str] = {
    ReferencePose: "sofastslam.ReferencePose",
    CrosscheckReport: "sofastslam.CrosscheckReport",
}
