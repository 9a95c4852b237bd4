"""Compact storage of a bag's decoded messages while it is read (docs/rosbag2.md).

An uploaded bag is converted in the service process, so what it decodes is kept in flat typed
arrays (Python's ``array``), never one object per message: a few tens of bytes per message and
observation, less than the message itself took in the bag, whatever the bag holds (an empty
``RangeBearingArray`` is about 40 bytes of CDR and costs 16 bytes here).
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .rosbag2_decode import RangeBearing, StampedPose

__all__ = ["PoseTrack", "ObservationStore", "Epochs"]


class PoseTrack:
    """Stamped planar poses (and the twist variances of odometry), in arrival order."""

    def __init__(self) -> None:
        self.stamps = array("q")
        self._cols = [array("d") for _ in range(6)]  # x, y, yaw, var vx, var vy, var wz (NaN: unknown)

    def __len__(self) -> int:
        return len(self.stamps)

    def add(self, pose: StampedPose, stamp_ns: int | None = None) -> None:
        self.stamps.append(pose.stamp_ns if stamp_ns is None else int(stamp_ns))
        var = pose.twist_var or (math.nan, math.nan, math.nan)
        for col, v in zip(self._cols, (pose.x, pose.y, pose.yaw, *var)):
            col.append(v)

    def sorted(self) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
        """``(stamps (n,), poses (n, 3), twist variances (n, 3) with NaN rows when unknown)``, stable by stamp."""
        stamps = np.frombuffer(self.stamps, dtype=np.int64) if len(self) else np.zeros(0, dtype=np.int64)
        cols = np.stack([np.frombuffer(c, dtype=np.float64) for c in self._cols], axis=1) if len(self) else np.zeros((0, 6))
        order = np.argsort(stamps, kind="stable")
        return stamps[order].copy(), cols[order, :3].copy(), cols[order, 3:].copy()


@dataclass(frozen=True)
class Epochs:
    """Observations grouped in epochs (CSR), with what was left out."""

    stamps: NDArray[np.int64]  # (E,)
    offsets: NDArray[np.int64]  # (E + 1,)
    z: NDArray[np.float64]  # (K, 2) range, bearing
    ids: NDArray[np.int64]  # (K,), -1 unknown
    var: NDArray[np.float64]  # (K, 2) range and bearing variances, NaN when the message had none
    early: int  # messages before the start, left out
    merged: int  # messages merged into the epoch of the message before (same stamp)


class ObservationStore:
    """RangeBearingArray messages: per message a stamp and a count, per observation five numbers."""

    def __init__(self) -> None:
        self.stamps = array("q")
        self.counts = array("q")
        self._r, self._b, self._vr, self._vb = (array("d") for _ in range(4))
        self._ids = array("q")

    def __len__(self) -> int:
        return len(self.stamps)

    def add(self, rb: RangeBearing, stamp_ns: int | None = None) -> None:
        n = int(rb.ranges.shape[0])
        self.stamps.append(rb.stamp_ns if stamp_ns is None else int(stamp_ns))
        self.counts.append(n)
        if n == 0:
            return
        self._r.frombytes(np.ascontiguousarray(rb.ranges, dtype=np.float64).tobytes())
        self._b.frombytes(np.ascontiguousarray(rb.bearings, dtype=np.float64).tobytes())
        self._ids.frombytes(np.ascontiguousarray(rb.ids, dtype=np.int64).tobytes())
        if rb.covariances is None:
            var = np.full((n, 2), np.nan)
        else:
            var = np.diagonal(rb.covariances, axis1=1, axis2=2)
        self._vr.frombytes(np.ascontiguousarray(var[:, 0], dtype=np.float64).tobytes())
        self._vb.frombytes(np.ascontiguousarray(var[:, 1], dtype=np.float64).tobytes())

    def epochs(self, start_ns: int) -> Epochs:
        """Messages at or after ``start_ns`` sorted by stamp (stable), equal stamps in one epoch."""
        def arr(a: array, dtype: type) -> np.ndarray:
            return np.frombuffer(a, dtype=dtype) if len(a) else np.zeros(0, dtype=dtype)

        stamps, counts = arr(self.stamps, np.int64), arr(self.counts, np.int64)
        first = np.concatenate(([0], np.cumsum(counts)[:-1])).astype(np.int64) if counts.size else counts
        order = np.argsort(stamps, kind="stable")
        keep = order[stamps[order] >= start_ns]
        early = int(order.size - keep.size)
        c, s = counts[keep], first[keep]
        idx = np.repeat(s - np.cumsum(c) + c, c) + np.arange(int(c.sum()), dtype=np.int64)
        ks = stamps[keep]
        if ks.size:
            ep_stamps, starts = np.unique(ks, return_index=True)
            sizes = np.add.reduceat(c, starts)
        else:
            ep_stamps, sizes = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        offsets = np.concatenate(([0], np.cumsum(sizes))).astype(np.int64)
        z = np.stack([arr(self._r, np.float64)[idx], arr(self._b, np.float64)[idx]], axis=1).reshape(-1, 2)
        var = np.stack([arr(self._vr, np.float64)[idx], arr(self._vb, np.float64)[idx]], axis=1).reshape(-1, 2)
        return Epochs(ep_stamps.astype(np.int64), offsets, z, arr(self._ids, np.int64)[idx].copy(), var,
                      early, int(ks.size - ep_stamps.size))
