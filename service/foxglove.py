"""Foxglove-viewable JSON messages of the live estimate.

The recorder writes these on ``json`` channels whose ``jsonschema`` schema is the official
Foxglove schema of the same name, so Foxglove draws them without setup:

- ``foxglove.PoseInFrame``  : the current weighted-mean pose (``/slam/pose``);
- ``foxglove.PosesInFrame`` : the highest-weight particle's path (``/slam/path``);
- ``foxglove.SceneUpdate``  : the map, one entity ``landmarks`` holding a sphere and a
  ``n_sigma`` covariance ellipse (line loop) per landmark (``/slam/landmarks``).

The schemas are vendored unchanged in ``service/schemas/`` from the foxglove-sdk repository
(``schemas/jsonschema/``, MIT licence, ``service/schemas/LICENSE-foxglove-schemas``).
Everything is planar: z = 0, the heading is a rotation about z.
"""

from __future__ import annotations

import json
import math
from functools import lru_cache
from importlib import resources
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from .json_floats import repr_texts

__all__ = [
    "FOXGLOVE_SCHEMAS",
    "schema",
    "schema_bytes",
    "timestamp",
    "pose_in_frame",
    "pose_in_frame_json",
    "pose_in_frame_json_many",
    "poses_in_frame",
    "poses_in_frame_json",
    "scene_update",
    "scene_update_json",
    "ellipse_points",
]

#: schema name -> vendored file in service/schemas/
FOXGLOVE_SCHEMAS: dict[str, str] = {
    "foxglove.PoseInFrame": "PoseInFrame.json",
    "foxglove.PosesInFrame": "PosesInFrame.json",
    "foxglove.SceneUpdate": "SceneUpdate.json",
}

_ELLIPSE_POINTS = 24
_LANDMARK_COLOR = {"r": 0.1, "g": 0.5, "b": 1.0, "a": 1.0}
_ELLIPSE_COLOR = {"r": 1.0, "g": 0.6, "b": 0.0, "a": 0.9}


@lru_cache(maxsize=None)
def schema_bytes(name: str) -> bytes:
    """The vendored official JSON Schema ``name`` (e.g. ``foxglove.PoseInFrame``) as bytes."""
    try:
        fname = FOXGLOVE_SCHEMAS[name]
    except KeyError:
        raise ValueError(f"unknown Foxglove schema {name!r}; expected one of {sorted(FOXGLOVE_SCHEMAS)}") from None
    return resources.files("service").joinpath("schemas", fname).read_bytes()


def schema(name: str) -> dict[str, Any]:
    """The vendored official JSON Schema ``name`` as a dict."""
    return json.loads(schema_bytes(name))


def timestamp(stamp_ns: int) -> dict[str, int]:
    """Foxglove ``time`` of an integer-nanosecond stamp."""
    s, ns = divmod(int(stamp_ns), 1_000_000_000)
    return {"sec": int(s), "nsec": int(ns)}


def _pose(x: float, y: float, theta: float) -> dict[str, Any]:
    half = 0.5 * float(theta)
    return {
        "position": {"x": float(x), "y": float(y), "z": 0.0},
        "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)},
    }


_IDENTITY = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def pose_in_frame(stamp_ns: int, x: float, y: float, theta: float, frame_id: str = "map") -> dict[str, Any]:
    """A ``foxglove.PoseInFrame`` message."""
    return {"timestamp": timestamp(stamp_ns), "frame_id": frame_id, "pose": _pose(x, y, theta)}


def pose_in_frame_json(stamp_ns: int, x: float, y: float, theta: float, frame_id: str = "map") -> bytes:
    """The JSON bytes of :func:`pose_in_frame` (hand-built for speed; ``frame_id`` must need no escaping)."""
    s, ns = divmod(int(stamp_ns), 1_000_000_000)
    half = 0.5 * float(theta)
    return (
        f'{{"timestamp":{{"sec":{s},"nsec":{ns}}},"frame_id":"{frame_id}","pose":{{"position":'
        f'{{"x":{float(x)!r},"y":{float(y)!r},"z":0.0}},"orientation":{{"x":0.0,"y":0.0,'
        f'"z":{math.sin(half)!r},"w":{math.cos(half)!r}}}}}}}'
    ).encode()


def pose_in_frame_json_many(
    stamps_ns: Sequence[int], x: Sequence[float], y: Sequence[float], theta: Sequence[float]
) -> list[bytes]:
    """``[pose_in_frame_json(s, x, y, t) for ...]`` (frame ``map``): the same bytes for each pose.

    Like the single call it does not check finiteness (a non-finite value gives ``nan`` or ``inf``,
    not JSON): the recorder's writer checks each pose before asking for its message.
    """
    n = len(stamps_ns)
    if len(x) != n or len(y) != n or len(theta) != n:
        raise ValueError(f"pose_in_frame_json_many: expected as many x, y and theta as stamps ({n}), "
                         f"got {len(x)}, {len(y)} and {len(theta)}")
    if n == 0:
        return []
    fx, fy, ft = _floats(x), _floats(y), _floats(theta)
    halves = list(map(_HALF, ft))  # 0.5 * t, as the single call
    sz, cw = list(map(math.sin, halves)), list(map(math.cos, halves))
    secs = [divmod(int(v), 1_000_000_000) for v in (stamps_ns.tolist() if isinstance(stamps_ns, np.ndarray) else stamps_ns)]
    texts = repr_texts((fx, fy, sz, cw))  # repr's texts, through msgspec (service/json_floats.py), or None
    if texts is None:
        fmt = _POSE_FMT
        return [(fmt % (s, ns, px, py, a, b)).encode() for (s, ns), px, py, a, b in zip(secs, fx, fy, sz, cw)]
    sec, nsec = zip(*secs)
    return list(map(_POSE_FMT_BYTES.__mod__, zip(sec, nsec, *texts)))


def _floats(v: Sequence[float]) -> list[float]:
    """``[float(e) for e in v]`` (what the single call's ``float(x)`` gives), arrays at once."""
    return np.asarray(v, dtype=np.float64).tolist() if isinstance(v, np.ndarray) else list(map(float, v))


_POSE_FMT = (
    '{"timestamp":{"sec":%d,"nsec":%d},"frame_id":"map","pose":{"position":{"x":%r,"y":%r,"z":0.0},'
    '"orientation":{"x":0.0,"y":0.0,"z":%r,"w":%r}}}'
)
#: the same with the floats' texts given (bytes of repr)
_POSE_FMT_BYTES = _POSE_FMT.replace("%r", "%s").encode()
_HALF = (0.5).__mul__


def poses_in_frame(stamp_ns: int, poses: NDArray[np.float64], frame_id: str = "map") -> dict[str, Any]:
    """A ``foxglove.PosesInFrame`` message of ``poses`` (P, 3)."""
    arr = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    half = 0.5 * arr[:, 2]
    sz, cz = np.sin(half).tolist(), np.cos(half).tolist()
    return {
        "timestamp": timestamp(stamp_ns),
        "frame_id": frame_id,
        "poses": [
            {"position": {"x": px, "y": py, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": s, "w": c}}
            for (px, py), s, c in zip(arr[:, :2].tolist(), sz, cz)
        ],
    }


def ellipse_points(
    means: NDArray[np.float64], covs: NDArray[np.float64], n_sigma: float = 2.0, n_points: int = _ELLIPSE_POINTS
) -> NDArray[np.float64]:
    """Points (L, n_points, 2) of the ``n_sigma`` ellipses of 2x2 covariances ``covs`` (L, 2, 2).

    Uses a symmetric eigendecomposition with eigenvalues clipped at 0, so a slightly
    non-PD covariance still draws (as a degenerate ellipse) instead of failing.
    """
    means = np.asarray(means, dtype=np.float64).reshape(-1, 2)
    covs = np.asarray(covs, dtype=np.float64).reshape(-1, 2, 2)
    sym = 0.5 * (covs + np.swapaxes(covs, 1, 2))
    w, v = np.linalg.eigh(sym)
    sq = v * np.sqrt(np.clip(w, 0.0, None))[:, None, :]  # (L, 2, 2): columns scaled by sqrt(eig)
    t = np.linspace(0.0, 2.0 * np.pi, n_points, endpoint=False)
    unit = np.stack([np.cos(t), np.sin(t)], axis=0)  # (2, n)
    pts = means[:, :, None] + n_sigma * (sq @ unit)  # (L, 2, n)
    return np.swapaxes(pts, 1, 2)


def scene_update(
    stamp_ns: int,
    landmark_ids: NDArray[np.int64],
    landmarks: NDArray[np.float64],
    landmark_covs: NDArray[np.float64],
    *,
    frame_id: str = "map",
    n_sigma: float = 2.0,
    sphere_m: float = 0.5,
) -> dict[str, Any]:
    """A ``foxglove.SceneUpdate`` replacing the entity ``landmarks``: spheres and covariance ellipses."""
    ts = timestamp(stamp_ns)
    means = np.asarray(landmarks, dtype=np.float64).reshape(-1, 2)
    ids = np.asarray(landmark_ids).reshape(-1).tolist()
    spheres = [
        {
            "pose": {"position": {"x": mx, "y": my, "z": 0.0}, "orientation": dict(_IDENTITY["orientation"])},
            "size": {"x": sphere_m, "y": sphere_m, "z": sphere_m},
            "color": dict(_LANDMARK_COLOR),
        }
        for mx, my in means.tolist()
    ]
    lines = []
    if len(means):
        for pts in ellipse_points(means, landmark_covs, n_sigma).tolist():
            lines.append(
                {
                    "type": 1,  # LINE_LOOP
                    "pose": {"position": dict(_IDENTITY["position"]), "orientation": dict(_IDENTITY["orientation"])},
                    "thickness": 0.05,
                    "scale_invariant": False,
                    "points": [{"x": px, "y": py, "z": 0.0} for px, py in pts],
                    "color": dict(_ELLIPSE_COLOR),
                    "colors": [],
                    "indices": [],
                }
            )
    entity = {
        "timestamp": ts,
        "frame_id": frame_id,
        "id": "landmarks",
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [
            {"key": "count", "value": str(len(ids))},
            {"key": "ids", "value": ",".join(str(int(i)) for i in ids)},
            {"key": "ellipse", "value": f"{n_sigma:g}-sigma"},
        ],
        "arrows": [],
        "cubes": [],
        "spheres": spheres,
        "cylinders": [],
        "lines": lines,
        "triangles": [],
        "texts": [],
        "models": [],
    }
    return {"deletions": [], "entities": [entity]}


# -- the same messages as compact JSON bytes, formatted directly (docs/recording.md, "How the writer encodes"):
# json.dumps(message dict, separators=(",", ":"), allow_nan=False) of the functions above, byte for byte
# (floats as repr, as json does), without building the dicts; a non-finite number raises ValueError as
# json.dumps does. Hand-written because the recorder's writer builds these views for every map and the dicts'
# construction and encoding were most of its cost (tests/test_foxglove_many.py compares them).
_PATH_POSE = '{"position":{"x":%r,"y":%r,"z":0.0},"orientation":{"x":0.0,"y":0.0,"z":%r,"w":%r}}'
_SPHERE = ('{"pose":{"position":{"x":%r,"y":%r,"z":0.0},"orientation":{"x":0.0,"y":0.0,"z":0.0,"w":1.0}},'
           '"size":{"x":%r,"y":%r,"z":%r},"color":{"r":0.1,"g":0.5,"b":1.0,"a":1.0}}')
_LINE_HEAD = ('{"type":1,"pose":{"position":{"x":0.0,"y":0.0,"z":0.0},"orientation":{"x":0.0,"y":0.0,"z":0.0,'
              '"w":1.0}},"thickness":0.05,"scale_invariant":false,"points":[')
_LINE_TAIL = '],"color":{"r":1.0,"g":0.6,"b":0.0,"a":0.9},"colors":[],"indices":[]}'
_POINT = '{"x":%r,"y":%r,"z":0.0}'
assert _LANDMARK_COLOR == {"r": 0.1, "g": 0.5, "b": 1.0, "a": 1.0} and _ELLIPSE_COLOR == {"r": 1.0, "g": 0.6, "b": 0.0, "a": 0.9}


def _finite(name: str, *arrays: NDArray[np.float64]) -> None:
    for a in arrays:
        if not np.isfinite(a).all():
            raise ValueError(f"{name}: expected finite numbers (JSON has no NaN or Infinity)")


def _frame(frame_id: str) -> str:
    return json.dumps(frame_id)


def path_pose_values(poses: NDArray[np.float64]) -> NDArray[np.float64]:
    """(P, 4): the numbers each pose of :func:`poses_in_frame` shows (x, y, and the heading's quaternion
    z and w, computed as that function does), checked finite."""
    arr = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    half = 0.5 * arr[:, 2]
    with np.errstate(invalid="ignore"):  # a non-finite heading: refused just below
        vals = np.column_stack((arr[:, 0], arr[:, 1], np.sin(half), np.cos(half)))
    _finite("poses_in_frame_json", vals)
    return vals


def path_pose_strings(values: NDArray[np.float64]) -> list[str]:
    """The JSON of each pose of :func:`path_pose_values` rows."""
    fmt = _PATH_POSE
    return [fmt % tuple(v) for v in values.tolist()]


def poses_in_frame_json_from(stamp_ns: int, pose_strings: list[str], frame_id: str = "map") -> bytes:
    """The compact JSON of :func:`poses_in_frame` from its poses' strings (:func:`path_pose_strings`)."""
    s, ns = divmod(int(stamp_ns), 1_000_000_000)
    body = ",".join(pose_strings)
    return f'{{"timestamp":{{"sec":{s},"nsec":{ns}}},"frame_id":{_frame(frame_id)},"poses":[{body}]}}'.encode()


def poses_in_frame_json(stamp_ns: int, poses: NDArray[np.float64], frame_id: str = "map") -> bytes:
    """The compact JSON of :func:`poses_in_frame` (see above)."""
    return poses_in_frame_json_from(stamp_ns, path_pose_strings(path_pose_values(poses)), frame_id)


def landmark_rows(landmarks: NDArray[np.float64], landmark_covs: NDArray[np.float64], n_sigma: float = 2.0,
                  ) -> NDArray[np.float64]:
    """(L, 2 + 2 * points): each landmark's numbers in :func:`scene_update` (its mean, then its ellipse's
    points x, y, ...), checked finite."""
    means = np.asarray(landmarks, dtype=np.float64).reshape(-1, 2)
    if not len(means):
        return np.empty((0, 2 + 2 * _ELLIPSE_POINTS))
    rows = np.column_stack((means, ellipse_points(means, landmark_covs, n_sigma).reshape(len(means), -1)))
    _finite("scene_update_json", rows)
    return rows


def landmark_strings(rows: NDArray[np.float64], sphere_m: float = 0.5) -> tuple[list[str], list[str]]:
    """The JSON of each landmark's sphere and ellipse (line loop) in :func:`scene_update`, from its row of
    :func:`landmark_rows`."""
    sphere = float(sphere_m)
    if len(rows):
        _finite("scene_update_json", np.asarray([sphere]))
    flat = (_POINT * ((rows.shape[1] - 2) // 2)).replace("}{", "},{")
    spheres, lines = [], []
    for row in rows.tolist():
        spheres.append(_SPHERE % (row[0], row[1], sphere, sphere, sphere))
        lines.append(_LINE_HEAD + flat % tuple(row[2:]) + _LINE_TAIL)
    return spheres, lines


def scene_update_json_from(stamp_ns: int, landmark_ids: NDArray[np.int64], spheres: list[str], lines: list[str], *,
                           frame_id: str = "map", n_sigma: float = 2.0) -> bytes:
    """The compact JSON of :func:`scene_update` from its landmarks' strings (:func:`landmark_strings`)."""
    ids = np.asarray(landmark_ids).reshape(-1).tolist()
    s, ns = divmod(int(stamp_ns), 1_000_000_000)
    meta = (f'[{{"key":"count","value":{json.dumps(str(len(ids)))}}},'
            f'{{"key":"ids","value":{json.dumps(",".join(str(int(i)) for i in ids))}}},'
            f'{{"key":"ellipse","value":{json.dumps(f"{n_sigma:g}-sigma")}}}]')
    return (f'{{"deletions":[],"entities":[{{"timestamp":{{"sec":{s},"nsec":{ns}}},"frame_id":{_frame(frame_id)},'
            f'"id":"landmarks","lifetime":{{"sec":0,"nsec":0}},"frame_locked":false,"metadata":{meta},'
            f'"arrows":[],"cubes":[],"spheres":[{",".join(spheres)}],"cylinders":[],"lines":[{",".join(lines)}],'
            f'"triangles":[],"texts":[],"models":[]}}]}}').encode()


def scene_update_json(
    stamp_ns: int,
    landmark_ids: NDArray[np.int64],
    landmarks: NDArray[np.float64],
    landmark_covs: NDArray[np.float64],
    *,
    frame_id: str = "map",
    n_sigma: float = 2.0,
    sphere_m: float = 0.5,
) -> bytes:
    """The compact JSON of :func:`scene_update` (see above)."""
    spheres, lines = landmark_strings(landmark_rows(landmarks, landmark_covs, n_sigma), sphere_m)
    return scene_update_json_from(stamp_ns, landmark_ids, spheres, lines, frame_id=frame_id, n_sigma=n_sigma)
