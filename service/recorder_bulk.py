"""Bulk recorder items: many records in one IPC item (the in-order lane of a session's worker).

Producers (:class:`BulkProducers`, a base of :class:`~service.recorder.Recorder`) and their
decoding in the writer process (:func:`write_bulk_item`, called by
``service/recorder_writer.py``). The recording is what the single items write, record for
record (docs/recording.md, "IPC items"):

- ``("ins", topic, stamps, raws)``: input messages on ``topic`` (``/truth`` of a batch), as
  ``("in", topic, stamp, raw)`` of each;
- ``("run", topic, stamps, raws, head, trigger, seqs, xs, ys, ths, ui0, c0, dc, epochs, cov,
  cov_stamp, states, fox, ests)``: a run of updates (the controls between two epochs), as ``("upd", ...)``
  of each: the input ``raws[k]`` on ``topic``, its ``/slam/estimate`` (the PoseEstimate JSON of
  :func:`service.session_pose.pose_json_run`, built here in the writer), and with ``fox[k]`` its
  Foxglove ``/slam/pose`` (``states[k]``: update k's tracking state; ``ests``: the estimates' JSON when the
  session built them already, for a subscriber of ``.../poses``, else None).

Everything of an item is checked before anything of it is written; a malformed item is skipped
whole with a reason, as a single item is.
"""

from __future__ import annotations

import math
from typing import Any

from . import foxglove
from .session_pose import pose_json_run

__all__ = ["BulkProducers", "write_bulk_item", "BULK_KINDS"]

BULK_KINDS = frozenset({"ins", "run"})
_INT = (int,)
_NUM = (float, int)


class BulkProducers:
    """The bulk producers of :class:`~service.recorder.Recorder` (see the module docstring)."""

    def _put(self, item: tuple[Any, ...]) -> None:  # pragma: no cover - Recorder's
        raise NotImplementedError

    def write_input_raw(self, topic: str, stamp_ns: int, raw: bytes) -> None:
        """Record one input message as received (``raw``) on its log ``topic``."""
        self._put(("in", topic, stamp_ns, raw))

    def write_inputs_raw(self, topic: str, stamps_ns: list[int], raws: list[bytes]) -> None:
        """Record input messages as received on ``topic``, in order (one item)."""
        if stamps_ns:
            self._put(("ins", topic, stamps_ns, raws))

    def write_run(self, topic: str, stamps: list[int], raws: list[bytes], head: str, trigger: str, seqs: list[int],
                  xs: list[float], ys: list[float], ths: list[float], ui0: int, c0: int, dc: int, epochs: int,
                  cov: str, cov_stamp: str, states: list[str], fox: list[bool], ests: list[bytes] | None = None) -> None:
        """Record a run of updates in one item: per update the input (``raws[k]`` on ``topic``), its
        ``/slam/estimate`` and, with ``fox[k]``, its Foxglove ``/slam/pose`` (see the module docstring)."""
        if stamps:
            self._put(("run", topic, stamps, raws, head, trigger, seqs, xs, ys, ths, ui0, c0, dc, epochs, cov,
                       cov_stamp, states, fox, ests))


def _stamps_ok(stamps: Any) -> bool:
    return type(stamps) is list and all(type(s) is int and 0 <= s < (1 << 64) for s in stamps)


def _finite(x: Any, y: Any, t: Any) -> bool:
    try:
        return (type(x) in _NUM and type(y) in _NUM and type(t) in _NUM
                and math.isfinite(x) and math.isfinite(y) and math.isfinite(t))
    except OverflowError:
        return False


def write_bulk_item(w: Any, item: tuple[Any, ...], data_topics: frozenset[str]) -> str | None:
    """Write an ``ins`` or ``run`` item with ``w`` (a :class:`~service.mcaplog.LogWriter`); None, or the
    reason it was skipped (wholly: nothing of it written) or partly (``nonfinite_pose``: a Foxglove pose left out)."""
    kind = item[0]
    if kind == "ins":
        if len(item) != 4:
            return "bad_item"
        _k, topic, stamps, raws = item
        if topic not in data_topics:
            return "unknown_topic"
        if not _stamps_ok(stamps):
            return "bad_stamp"
        if type(raws) is not list or len(raws) != len(stamps) or not all(type(r) is bytes for r in raws):
            return "bad_payload"
        w.write_raw_many([topic] * len(stamps), stamps, raws)
        return None
    if len(item) != 19:
        return "bad_item"
    (_k, topic, stamps, raws, head, trigger, seqs, xs, ys, ths, ui0, c0, dc, epochs, cov, cov_stamp, states,
     fox, ests) = item
    if topic not in data_topics:
        return "unknown_topic"
    if not _stamps_ok(stamps):
        return "bad_stamp"
    n = len(stamps)
    cols = (raws, seqs, xs, ys, ths, states, fox)
    if any(type(c) is not list or len(c) != n for c in cols) or not all(type(r) is bytes for r in raws):
        return "bad_payload"
    if not (all(type(v) is int for v in (ui0, c0, dc, epochs)) and all(type(q) is int for q in seqs)
            and all(type(v) is str for v in (head, trigger, cov, cov_stamp)) and all(type(v) is str for v in states)):
        return "bad_item"
    if ests is None:
        ests = pose_json_run(head, trigger, stamps, seqs, xs, ys, ths, ui0, c0, dc, epochs, cov, cov_stamp, states)
    elif type(ests) is not list or len(ests) != n or not all(type(e) is bytes for e in ests):
        return "bad_payload"
    topics: list[str] = []
    ts: list[int] = []
    payloads: list[bytes] = []
    fk = [k for k in range(n) if fox[k]]
    ok = [k for k in fk if _finite(xs[k], ys[k], ths[k])]
    poses = dict(zip(ok, foxglove.pose_in_frame_json_many([stamps[k] for k in ok], [xs[k] for k in ok],
                                                          [ys[k] for k in ok], [ths[k] for k in ok])))
    for k in range(n):
        s = stamps[k]
        topics += (topic, "/slam/estimate")
        ts += (s, s)
        payloads += (raws[k], ests[k])
        p = poses.get(k)
        if p is not None:
            topics.append("/slam/pose")
            ts.append(s)
            payloads.append(p)
    w.write_raw_many(topics, ts, payloads)
    return "nonfinite_pose" if len(ok) != len(fk) else None
