"""Batched samples: several data messages of one robot in one Zenoh sample, and the poses of one worker pass.

:class:`Batch` is what a publisher puts on ``sofastslam/robots/<id>/batch`` (docs/messages.md,
"Batches"): the controls, observation epochs and truth poses of one control period (or of the
next N messages), each list in its stream order. The members are exactly the single-message
models of :mod:`service.messages` (``Control``, ``Observations``, ``GroundTruth``) with all their
rules and bounds, so a batch is accepted only when every member would be accepted alone; the
service validates the whole sample in one pass (pydantic ``TypeAdapter.validate_json``) and hands
it to the robot's session as one queue item (docs/live-performance.md). A malformed batch is
rejected as a whole and counted as **one** reject (reason and text name the member's field:
``Batch.control.3.u.0: ...``): its member count cannot be trusted, and nothing of it is applied.
The true map stays a single message (``truth/map``): it is large and sent once.

:class:`PoseBatch` is what the service puts on ``sofastslam/slam/<id>/poses`` after each pass of a
session's worker: every :class:`~service.messages_out.PoseEstimate` of that pass, in update order
(``.../pose`` carries the latest of them). The service builds its JSON by hand from the pose JSON it
already has (same fields and order as the model); tests check it validates as this model.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, TypeAdapter, model_validator

from .messages import Control, GroundTruth, Observations
from .messages_base import Msg
from .messages_out import PoseEstimate

__all__ = ["Batch", "PoseBatch", "MAX_BATCH_MESSAGES", "BATCH_SCHEMA_NAMES", "BATCH_ADAPTER", "batch_payload"]

MAX_BATCH_MESSAGES = 4096
"""At most this many members (controls + observations + truth) in one :class:`Batch`."""


class Batch(Msg):
    """Several data messages of one robot in one sample; each list in stream order (see the module docstring)."""

    control: Annotated[list[Control], Field(max_length=MAX_BATCH_MESSAGES)] = Field(default_factory=list)
    observations: Annotated[list[Observations], Field(max_length=MAX_BATCH_MESSAGES)] = Field(default_factory=list)
    truth: Annotated[list[GroundTruth], Field(max_length=MAX_BATCH_MESSAGES)] = Field(default_factory=list)

    @model_validator(mode="after")
    def _size(self) -> "Batch":
        n = len(self.control) + len(self.observations) + len(self.truth)
        if not 1 <= n <= MAX_BATCH_MESSAGES:
            raise ValueError(f"a batch holds 1 to {MAX_BATCH_MESSAGES} messages, got {n}")
        return self

    def __len__(self) -> int:
        return len(self.control) + len(self.observations) + len(self.truth)


class PoseBatch(Msg):
    """The poses of one pass of a session's worker, in update order (``sofastslam/slam/<id>/poses``)."""

    robot_id: str
    poses: list[PoseEstimate]


BATCH_SCHEMA_NAMES: dict[type[Msg], str] = {Batch: "sofastslam.Batch", PoseBatch: "sofastslam.PoseBatch"}

#: the batch's validator (one pass over the whole sample)
BATCH_ADAPTER: TypeAdapter[Batch] = TypeAdapter(Batch)

_KEYS = {Control: b"control", Observations: b"observations", GroundTruth: b"truth"}


def batch_payload(members: list[tuple[object, bytes]]) -> bytes:
    """The JSON of a :class:`Batch` from ``(message, its JSON)`` pairs in stream order (publishers:
    no re-encoding of members already encoded). Raises ``ValueError`` for a message that cannot be a
    member (a config, a true map) and for more than :data:`MAX_BATCH_MESSAGES` members."""
    if not 1 <= len(members) <= MAX_BATCH_MESSAGES:
        raise ValueError(f"a batch holds 1 to {MAX_BATCH_MESSAGES} messages, got {len(members)}")
    parts: dict[bytes, list[bytes]] = {b"control": [], b"observations": [], b"truth": []}
    for msg, raw in members:
        key = _KEYS.get(type(msg))
        if key is None:
            raise ValueError(f"{type(msg).__name__} cannot be in a batch; expected Control, Observations or GroundTruth")
        parts[key].append(raw)
    return b"{" + b",".join(b'"%s":[%s]' % (k, b",".join(v)) for k, v in parts.items() if v) + b"}"
