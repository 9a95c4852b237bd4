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
from itertools import chain, compress
from typing import Any

from . import foxglove
from .session_pose import pose_json_run

__all__ = ["BulkProducers", "write_bulk_item", "BULK_KINDS"]

BULK_KINDS = frozenset({"ins", "run"})
_INT_SET = {int}
_LIST_SET = {list}
_NUM = (float, int)
_NUM_SET = {float, int}
_EST = "/slam/estimate"
_POSE = "/slam/pose"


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
    """A list of ints in 0..2**64-1 (bools are not ints here)."""
    if type(stamps) is not list:
        return False
    if not stamps:
        return True
    return set(map(type, stamps)) == _INT_SET and min(stamps) >= 0 and max(stamps) < (1 << 64)


def _all_type(values: list[Any], kind: type) -> bool:
    """Every element of ``values`` (a list) is exactly of type ``kind``: one set of the types."""
    return not values or set(map(type, values)) == {kind}


def _finite(x: Any, y: Any, t: Any) -> bool:
    try:
        return (type(x) in _NUM and type(y) in _NUM and type(t) in _NUM
                and math.isfinite(x) and math.isfinite(y) and math.isfinite(t))
    except OverflowError:
        return False


def _all_finite(*cols: list[Any]) -> bool:
    """Every value of the columns is a finite float or int (what :func:`_finite` checks one by one), at once:
    the types in one set, finiteness from the sum (a sum beyond the float range answers False: the caller
    then checks one by one)."""
    values = list(chain.from_iterable(cols))
    if not values:
        return True
    if not set(map(type, values)) <= _NUM_SET:
        return False
    try:
        return math.isfinite(sum(values))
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
        if type(raws) is not list or len(raws) != len(stamps) or not _all_type(raws, bytes):
            return "bad_payload"
        w.write_checked([w.channel_id(topic)] * len(stamps), stamps, raws)  # checked just above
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
    if set(map(type, cols)) != _LIST_SET or set(map(len, cols)) != {n} or not _all_type(raws, bytes):
        return "bad_payload"
    if not (type(ui0) is int and type(c0) is int and type(dc) is int and type(epochs) is int and _all_type(seqs, int)
            and type(head) is str and type(trigger) is str and type(cov) is str and type(cov_stamp) is str
            and _all_type(states, str)):
        return "bad_item"
    if ests is None:
        ests = pose_json_run(head, trigger, stamps, seqs, xs, ys, ths, ui0, c0, dc, epochs, cov, cov_stamp, states)
    elif type(ests) is not list or len(ests) != n or not _all_type(ests, bytes):
        return "bad_payload"
    fk = list(compress(range(n), fox))
    px, py, pt = list(compress(xs, fox)), list(compress(ys, fox)), list(compress(ths, fox))
    if not _all_finite(px, py, pt):  # some are not: keep those that are
        ok = [k for k in fk if _finite(xs[k], ys[k], ths[k])]
        px, py, pt = [xs[k] for k in ok], [ys[k] for k in ok], [ths[k] for k in ok]
    else:
        ok = fk
    # per update k: the input, its estimate, and (k in ok) its Foxglove pose: 2 or 3 records (channel, stamp,
    # payload) per update, flattened at once; everything was checked above (write_checked)
    two = (w.channel_id(topic), w.channel_id(_EST))
    if not ok:
        w.write_checked(list(two) * n, list(chain.from_iterable(zip(stamps, stamps))),
                        list(chain.from_iterable(zip(raws, ests))))
        return "nonfinite_pose" if fk else None
    poses = foxglove.pose_in_frame_json_many([stamps[k] for k in ok], px, py, pt)
    three = two + (w.channel_id(_POSE),)
    if len(ok) == n:
        w.write_checked(list(three) * n, list(chain.from_iterable(zip(stamps, stamps, stamps))),
                        list(chain.from_iterable(zip(raws, ests, poses))))
        return None
    cgroups = [two] * n
    sgroups = list(zip(stamps, stamps))
    pgroups = list(zip(raws, ests))
    for k, p in zip(ok, poses):
        s = stamps[k]
        cgroups[k] = three
        sgroups[k] = (s, s, s)
        pgroups[k] = (raws[k], ests[k], p)
    w.write_checked(list(chain.from_iterable(cgroups)), list(chain.from_iterable(sgroups)),
                    list(chain.from_iterable(pgroups)))
    return "nonfinite_pose" if len(ok) != len(fk) else None
