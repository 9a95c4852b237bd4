"""The pose JSON of a session's updates, one or a run at a time: the bytes of ``sofastslam/slam/<id>/pose``
and of the recording's ``/slam/estimate``.

Hand-built :class:`~service.messages.PoseEstimate` JSON (the model's fields in its order; a
robot id matching ``ROBOT_ID_PATTERN`` needs no escaping; floats as ``repr``): tests check that
it validates as the model. :func:`pose_json` is one update (the session's worker after an
epoch, a reset); :func:`pose_json_run` a run of updates between two epochs in one list
comprehension, called by the session for what it publishes and by the recorder's writer
process for the ``/slam/estimate`` records of a ``run`` item (service/recorder_writer.py), so
both hold the same bytes (docs/live-performance.md, "The in-order lane").
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["pose_head", "pose_json", "pose_json_run"]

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
    tracking state ``states[k]``, the other fields the run's (``dc`` is 1 for a run of controls)."""
    fmt = _FMT
    return [
        (fmt % (head, s, ui0 + k, trigger, q, x, y, t, cov, cov_stamp, st, c0 + dc * k, epochs)).encode()
        for k, (s, q, x, y, t, st) in enumerate(zip(stamps, seqs, xs, ys, ths, states))
    ]
