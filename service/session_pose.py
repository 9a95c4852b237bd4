"""The pose JSON of a session's updates, one or a run at a time: the bytes of ``sofastslam/slam/<id>/pose``
and of the recording's ``/slam/estimate``.

Hand-built :class:`~service.messages.PoseEstimate` JSON (the model's fields in its order; a
robot id matching ``ROBOT_ID_PATTERN`` needs no escaping; floats as ``repr``): tests check that
it validates as the model. :func:`pose_json` is one update (the session's worker after an
epoch, a reset); :func:`pose_json_run` a run of updates between two epochs in one list
comprehension, called by the session for what it publishes and by the recorder's writer
process for the ``/slam/estimate`` records of a ``run`` item (service/recorder_writer.py), so
both hold the same bytes (docs/live-performance.md, "The in-order lane").

:func:`pose_json_run` formats a run with one template per run (the run's constant fields baked in) and the
floats' texts of the whole run from one msgspec call (:func:`service.json_floats.repr_texts`), about 1 us an
update instead of 2.5-4.4 us; the bytes are those of :func:`pose_json_run_fmt` (the one-by-one ``%``
formatting it replaces, kept as the fallback and the reference of the tests) for every input, the edge values
included (tests/test_session_pose.py). docs/live-performance.md, "The sixth pass".
"""

from __future__ import annotations

from collections.abc import Sequence

from .json_floats import repr_texts

__all__ = ["pose_head", "pose_json", "pose_json_run", "pose_json_run_fmt"]

_FMT = ('%s%d,"update_index":%d,"trigger":"%s","trigger_seq":%s,"x":%r,"y":%r,"theta":%r,"covariance":%s,'
        '"covariance_stamp_ns":%s,"state":"%s","controls_processed":%d,"observations_processed":%d}')


def pose_head(robot_id: str) -> str:
    """The JSON before a pose's stamp: ``{"robot_id":"<id>","stamp_ns":``."""
    return f'{{"robot_id":"{robot_id}","stamp_ns":'


def pose_json(head: str, stamp: int, ui: int, trigger: str, seq: int | None, x: float, y: float, th: float,
              cov: str, cov_stamp: str, state: str, controls: int, epochs: int) -> bytes:
    """One update's PoseEstimate JSON (``cov``, ``cov_stamp``: JSON text, ``null`` when unknown)."""
    return (_FMT % (head, stamp, ui, trigger, "null" if seq is None else seq, x, y, th, cov, cov_stamp, state,
                    controls, epochs)).encode()


def pose_json_run(head: str, trigger: str, stamps: Sequence[int], seqs: Sequence[int], xs: Sequence[float],
                  ys: Sequence[float], ths: Sequence[float], ui0: int, c0: int, dc: int, epochs: int, cov: str,
                  cov_stamp: str, states: Sequence[str]) -> list[bytes]:
    """``pose_json`` of update ``k`` of a run: update index ``ui0 + k``, ``controls_processed`` ``c0 + dc * k``,
    tracking state ``states[k]``, the other fields the run's (``dc`` is 1 for a run of controls).

    The bytes of :func:`pose_json_run_fmt`, faster (see the module docstring)."""
    n = len(stamps)
    texts = repr_texts((xs, ys, ths, seqs)) if n else None  # seqs: msgspec's text of an int is str's
    if (texts is None or not (len(seqs) == len(xs) == len(ys) == len(ths) == len(states) == n)
            or not (type(ui0) is int and type(c0) is int and type(dc) is int and type(epochs) is int)
            or not (type(head) is str and type(trigger) is str and type(cov) is str and type(cov_stamp) is str)
            or type(states) is not list or "%" in head + trigger + cov + cov_stamp):
        return pose_json_run_fmt(head, trigger, stamps, seqs, xs, ys, ths, ui0, c0, dc, epochs, cov, cov_stamp, states)
    tx, ty, tt, tq = texts
    st0 = states[0]
    same = type(st0) is str and "%" not in st0 and states.count(st0) == n
    if not same and not all(type(v) is str for v in states):
        return pose_json_run_fmt(head, trigger, stamps, seqs, xs, ys, ths, ui0, c0, dc, epochs, cov, cov_stamp, states)
    # one template for the run, its constant fields in it (none holds a '%')
    fmt = (head + '%d,"update_index":%d,"trigger":"' + trigger + '","trigger_seq":%s,"x":%s,"y":%s,"theta":%s,'
           '"covariance":' + cov + ',"covariance_stamp_ns":' + cov_stamp + ',"state":"' + (st0 if same else "%s")
           + '","controls_processed":%d,"observations_processed":' + str(epochs) + "}").encode().__mod__
    ui = range(ui0, ui0 + n)
    cs = range(c0, c0 + dc * n, dc) if dc else [c0] * n
    if same:
        return list(map(fmt, zip(stamps, ui, tq, tx, ty, tt, cs)))
    return list(map(fmt, zip(stamps, ui, tq, tx, ty, tt, [v.encode() for v in states], cs)))


def pose_json_run_fmt(head: str, trigger: str, stamps: Sequence[int], seqs: Sequence[int], xs: Sequence[float],
                      ys: Sequence[float], ths: Sequence[float], ui0: int, c0: int, dc: int, epochs: int, cov: str,
                      cov_stamp: str, states: Sequence[str]) -> list[bytes]:
    """:func:`pose_json_run` one update at a time (``%`` formatting with ``%r`` floats): the reference bytes."""
    fmt = _FMT
    return [
        (fmt % (head, s, ui0 + k, trigger, q, x, y, t, cov, cov_stamp, st, c0 + dc * k, epochs)).encode()
        for k, (s, q, x, y, t, st) in enumerate(zip(stamps, seqs, xs, ys, ths, states))
    ]
