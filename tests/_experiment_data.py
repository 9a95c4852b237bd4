"""A short scenario for the experiment tests: 12 landmarks, 5 waypoints (one loop is about 1,300 controls)."""

from __future__ import annotations

import json
from pathlib import Path

SHORT_MAP = {
    "landmarks": [[10, -8], [20, 8], [32, 5], [30, 22], [15, 30], [0, 28], [-10, 18], [-8, 2], [5, 12], [22, -5],
                  [38, 14], [-2, 36]],
    "waypoints": [[25, 0], [35, 15], [25, 30], [5, 30], [-5, 15]],
}  # fmt: skip


def write_short_map(directory: Path) -> str:
    """Write the map as ``short_map.json`` in ``directory``; its path."""
    p = Path(directory) / "short_map.json"
    p.write_text(json.dumps(SHORT_MAP))
    return str(p)
