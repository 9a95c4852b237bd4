"""TUM trajectory files (``t x y z qx qy qz qw``, t in seconds) for planar poses (numpy only).

Planar poses are written with ``z = 0`` and the yaw quaternion ``(0, 0, sin(th/2), cos(th/2))``,
which evo and other tools read directly.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimators.angles import wrap

from .errors import MetricInputError

__all__ = ["write_tum", "read_tum"]


def write_tum(path: str | Path, stamps_ns: ArrayLike, poses_xyt: ArrayLike) -> None:
    """Write poses ``(N, 3)`` at integer-nanosecond stamps ``(N,)``; rows with NaN x/y are skipped, NaN heading -> 0."""
    s = np.asarray(stamps_ns, dtype=np.int64)
    p = np.asarray(poses_xyt, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or s.shape != (p.shape[0],):
        raise MetricInputError(f"need stamps (N,) and poses (N, 3), got {s.shape} and {p.shape}")
    keep = np.isfinite(p[:, 0]) & np.isfinite(p[:, 1])
    s, p = s[keep], p[keep]
    th = np.where(np.isfinite(p[:, 2]), p[:, 2], 0.0)
    with open(path, "w", encoding="ascii") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for t, (x, y), a in zip(s.tolist(), p[:, :2].tolist(), th.tolist()):
            sec, ns = divmod(int(t), 1_000_000_000)
            f.write(f"{sec}.{ns:09d} {x:.9f} {y:.9f} 0 0 0 {np.sin(0.5 * a):.12f} {np.cos(0.5 * a):.12f}\n")


def read_tum(path: str | Path) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Read a TUM file as ``(stamps_ns (N,), poses_xyt (N, 3))``; the heading is the quaternion's yaw."""
    stamps: list[int] = []
    rows: list[list[float]] = []
    with open(path, encoding="ascii") as f:
        for lineno, line in enumerate(f, 1):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            parts = text.replace(",", " ").split()
            if len(parts) != 8:
                raise MetricInputError(f"{path}:{lineno}: expected 8 fields 't x y z qx qy qz qw', got {len(parts)}")
            stamps.append(_seconds_to_ns(parts[0]))
            rows.append([float(v) for v in parts[1:]])
    a = np.array(rows, dtype=np.float64).reshape(-1, 7)
    qx, qy, qz, qw = a[:, 3], a[:, 4], a[:, 5], a[:, 6]
    yaw = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return np.array(stamps, dtype=np.int64), np.column_stack([a[:, 0], a[:, 1], wrap(yaw)])


def _seconds_to_ns(text: str) -> int:
    """Exact decimal seconds -> integer nanoseconds (no float rounding for 9 decimals)."""
    if "e" in text.lower():
        return int(round(float(text) * 1e9))
    neg = text.startswith("-")
    whole, _, frac = text.lstrip("+-").partition(".")
    ns = int(whole or "0") * 1_000_000_000 + int((frac + "000000000")[:9])
    return -ns if neg else ns
