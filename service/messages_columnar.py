"""The fast lane of :class:`~service.messages_batch.Batch`: one sample decoded in one pass into columns.

A session's worker decodes a batch sample (docs/messages.md, "Batches") with
:func:`decode_batch`: msgspec (``msgspec.json.Decoder`` into the Structs below, their bounds in
``msgspec.Meta``) builds no pydantic model per member, and a second decode into ``msgspec.Raw``
keeps each member's exact bytes for the recording (a member is recorded as received, as a single
message is). The Structs mirror :class:`~service.messages.Control`,
:class:`~service.messages.Observations` (with :class:`~service.messages.Observation`) and
:class:`~service.messages.GroundTruth`: the same fields, defaults, bounds and strictness (an
integer field takes a JSON integer only, a float field a JSON number, never a string or a
boolean; unknown fields rejected).

The lane only ever **accepts**: whatever msgspec refuses (a bound, a type, bad JSON, a number
literal beyond the float range) returns None, and the caller validates the sample with
pydantic as before (:meth:`service.session_inputs.InputQueue.validate_batch`), which either
accepts it (the lane was stricter: the same members, the slow path) or rejects it with today's
reason and text. So a malformed batch is still one reject naming what was expected, and a test
(tests/test_messages_columnar.py) checks that every sample the lane accepts gives exactly the
values pydantic gives.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, NamedTuple, Sequence

import msgspec
import numpy as np

from .messages import (
    INT64_MAX,
    MAX_ABS_ANGLE_RAD,
    MAX_ABS_CONTROL,
    MAX_ABS_COORD_M,
    MAX_OBSERVATIONS_PER_MESSAGE,
    MAX_RANGE_M,
)
from .messages_batch import MAX_BATCH_MESSAGES

__all__ = ["ColumnarBatch", "decode_batch", "decode_batches", "member_raws", "member_values"]

_Int = Annotated[int, msgspec.Meta(ge=0, le=INT64_MAX)]
_Coord = Annotated[float, msgspec.Meta(ge=-MAX_ABS_COORD_M, le=MAX_ABS_COORD_M)]
_Heading = Annotated[float, msgspec.Meta(ge=-MAX_ABS_ANGLE_RAD, le=MAX_ABS_ANGLE_RAD)]
_U = Annotated[float, msgspec.Meta(ge=-MAX_ABS_CONTROL, le=MAX_ABS_CONTROL)]
_Range = Annotated[float, msgspec.Meta(ge=0.0, le=MAX_RANGE_M)]
_Bearing = Annotated[float, msgspec.Meta(ge=-2 * math.pi, le=2 * math.pi)]


class _Control(msgspec.Struct, forbid_unknown_fields=True):
    stamp_ns: _Int
    seq: _Int
    u: Annotated[list[_U], msgspec.Meta(min_length=1, max_length=6)]


class _Observation(msgspec.Struct, forbid_unknown_fields=True):
    range_m: _Range
    bearing_rad: _Bearing
    landmark_id: _Int | None = None


class _Observations(msgspec.Struct, forbid_unknown_fields=True):
    stamp_ns: _Int
    seq: _Int
    observations: Annotated[list[_Observation], msgspec.Meta(max_length=MAX_OBSERVATIONS_PER_MESSAGE)]


class _Truth(msgspec.Struct, forbid_unknown_fields=True):
    stamp_ns: _Int
    seq: _Int
    x: _Coord
    y: _Coord
    theta: _Heading | None = None
    observed_landmark_ids: Annotated[list[_Int], msgspec.Meta(max_length=MAX_OBSERVATIONS_PER_MESSAGE)] | None = None




class _Batch(msgspec.Struct, forbid_unknown_fields=True):
    control: Annotated[list[_Control], msgspec.Meta(max_length=MAX_BATCH_MESSAGES)] = []
    observations: Annotated[list[_Observations], msgspec.Meta(max_length=MAX_BATCH_MESSAGES)] = []
    truth: Annotated[list[_Truth], msgspec.Meta(max_length=MAX_BATCH_MESSAGES)] = []


class _BatchRaw(msgspec.Struct):
    control: list[msgspec.Raw] = []
    observations: list[msgspec.Raw] = []
    truth: list[msgspec.Raw] = []


_NO_CONTROLS = np.zeros((0, 0))
_NO_CONTROLS.flags.writeable = False
_DECODE = msgspec.json.Decoder(_Batch).decode
_DECODE_RAW = msgspec.json.Decoder(_BatchRaw).decode


class ColumnarBatch(NamedTuple):
    """A decoded batch as columns, each channel in the order sent. ``c_u`` is (n, k) float64
    (k the control size; every control of the batch has the same size, else the sample is not
    columnar); ``o_z[i]`` (n_i, 2) ranges and bearings and ``o_ids[i]`` (n_i,) int64 landmark ids
    (-1: unknown) of epoch i, fresh arrays; ``*_raw`` each member's JSON as received; ``k``, ``u_max``,
    ``range_max`` what the session checks against its config."""

    c_stamps: list[int]
    c_seqs: list[int]
    c_u: np.ndarray
    c_raw: list[bytes]
    o_stamps: list[int]
    o_seqs: list[int]
    o_z: list[np.ndarray]
    o_ids: list[np.ndarray]
    o_raw: list[bytes]
    t_stamps: list[int]
    t_seqs: list[int]
    t_raw: list[bytes]
    #: the size of every control (0: no control), the largest |u_i| and the largest range of the batch
    k: int = 0
    u_max: float = 0.0
    range_max: float = 0.0
    #: controls and epochs of each sample decoded (:func:`decode_batches`), in order
    c_per: tuple[int, ...] = ()
    o_per: tuple[int, ...] = ()

    def members(self) -> int:
        """How many members the batch holds."""
        return len(self.c_stamps) + len(self.o_stamps) + len(self.t_stamps)


def _decode(payload: bytes) -> _Batch | None:
    try:
        b = _DECODE(payload)
    except (msgspec.DecodeError, msgspec.ValidationError, ValueError, TypeError, RecursionError):
        return None
    n = len(b.control) + len(b.observations) + len(b.truth)
    return b if 1 <= n <= MAX_BATCH_MESSAGES else None


def decode_batch(payload: bytes) -> ColumnarBatch | None:
    """The batch of ``payload`` as columns, or None when the lane does not take it (the caller then
    validates it with pydantic: see the module docstring). Never raises for any bytes."""
    return decode_batches((payload,))


def decode_batches(payloads: Sequence[bytes]) -> ColumnarBatch | None:
    """Consecutive batch samples of one robot as one :class:`ColumnarBatch`, each channel's members in
    the samples' order (what :func:`decode_batch` of each, concatenated, gives), or None when the lane
    does not take one of them or their controls differ in size. Each sample is decoded on its own (a
    sample is valid or not by itself, never by its neighbours); the columns are built once, which is
    what a worker's pass saves at real time (two samples a pass: docs/live-performance.md). Never
    raises for any bytes."""
    ctl: list[_Control] = []
    obs: list[_Observations] = []
    tru: list[_Truth] = []
    rc: list[msgspec.Raw] = []
    ro: list[msgspec.Raw] = []
    rt: list[msgspec.Raw] = []
    c_per: list[int] = []
    o_per: list[int] = []
    for payload in payloads:
        b = _decode(payload)
        if b is None:
            return None
        r = _DECODE_RAW(payload)  # valid JSON of the same shape: it cannot fail
        c_per.append(len(b.control))
        o_per.append(len(b.observations))
        ctl += b.control
        obs += b.observations
        tru += b.truth
        rc += r.control
        ro += r.observations
        rt += r.truth
    u_max = r_max = 0.0
    if ctl:
        us = [c.u for c in ctl]
        k = len(us[0])
        for u in us:
            if len(u) != k:
                return None  # ragged: the per-member checks of the slow path say which is wrong
            for v in u:
                a = v if v >= 0.0 else -v
                if a > u_max:
                    u_max = a
        c_u = np.array(us, dtype=np.float64)
    else:
        k = 0
        c_u = _NO_CONTROLS
    o_z: list[np.ndarray] = []
    o_ids: list[np.ndarray] = []
    for e in obs:
        ol = e.observations
        zl = [(o.range_m, o.bearing_rad) for o in ol]
        for rb in zl:
            if rb[0] > r_max:
                r_max = rb[0]
        o_z.append(np.array(zl, dtype=np.float64).reshape(-1, 2))
        o_ids.append(np.array([-1 if o.landmark_id is None else o.landmark_id for o in ol], dtype=np.int64))
    return ColumnarBatch(
        [c.stamp_ns for c in ctl], [c.seq for c in ctl], c_u, [bytes(x) for x in rc],
        [e.stamp_ns for e in obs], [e.seq for e in obs], o_z, o_ids, [bytes(x) for x in ro],
        [t.stamp_ns for t in tru], [t.seq for t in tru], [bytes(x) for x in rt], k, u_max, r_max,
        tuple(c_per), tuple(o_per),
    )


def member_raws(payload: bytes) -> list[bytes] | None:
    """Each member's JSON as received, in the order controls, observations, truth (what
    :func:`service.session_inputs.batch_members` lists); None when ``payload`` is not JSON of that shape."""
    try:
        r = _DECODE_RAW(payload)
    except (msgspec.DecodeError, msgspec.ValidationError, ValueError, TypeError, RecursionError):
        return None
    return [bytes(x) for x in (*r.control, *r.observations, *r.truth)]


def member_values(payload: bytes) -> dict[str, list[Any]] | None:
    """Every member of ``payload`` as plain values (``msgspec.to_builtins`` of the lane's Structs),
    or None when the lane does not take it: what tests compare with pydantic's ``model_dump``."""
    b = _decode(payload)
    return None if b is None else msgspec.to_builtins(b)
