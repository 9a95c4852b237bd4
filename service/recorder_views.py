"""The Foxglove views of a recorded map, built by the recorder's writer process (``service/recorder_writer.py``;
split from it by job): ``/slam/landmarks`` (a sphere and a 2-sigma ellipse per landmark) and, with the
best particle's path, ``/slam/path`` (docs/recording.md). Each map is parsed and its views built before
any of them is written, so a map that fails writes nothing. The views' JSON is formatted directly
(:func:`service.foxglove.scene_update_json`, :func:`service.foxglove.poses_in_frame_json`: the bytes
``json.dumps`` of the message dicts gives).
"""

from __future__ import annotations

import numpy as np

from . import foxglove
from .messages import MapEstimate

__all__ = ["map_views"]


def map_views(stamp: int, data: bytes, path: bytes | None) -> list[tuple[str, bytes]]:
    """The Foxglove views of one map (landmarks, and the path when given), built before any is written."""
    m = MapEstimate.from_json(data)
    ids = np.asarray([lm.id for lm in m.landmarks], dtype=np.int64)
    means = np.asarray([(lm.x, lm.y) for lm in m.landmarks], dtype=np.float64).reshape(-1, 2)
    covs = np.asarray([lm.covariance for lm in m.landmarks], dtype=np.float64).reshape(-1, 2, 2)
    out = [("/slam/landmarks", foxglove.scene_update_json(stamp, ids, means, covs))]
    if path is not None:
        poses = np.frombuffer(path, dtype=np.float64).reshape(-1, 3)
        out.append(("/slam/path", foxglove.poses_in_frame_json(stamp, poses)))
    return out
