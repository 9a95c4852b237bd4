"""Rerun the regime sweep of estimator_audit.md section 2 and print its table (issue 3's audit, issue 13's rerun).

Every setting of the table is listed below with the exact ``regime_sweep.py`` arguments, so the table can be
regenerated from a clean commit: ``.venv/bin/python docs/results/regime_table.py OUT_DIR``. The 4x denser map
(140 landmarks) is the paper's 35 plus 105 drawn uniformly (numpy seed 0) over the bounding box of the paper's
landmarks; it is written to ``OUT_DIR/dense_map.json`` (the audit's original denser map was not kept).
Columns: RMSE mean / median (m); wins = seeds where the estimator beats FastSLAM 1.0; p = Wilcoxon signed-rank.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from scipy import stats

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
HARD = ["--sv", "1", "--sg", "10", "--sr", "0.05", "--sb", "0.5"]
#: (label, M, seeds, extra regime_sweep.py arguments; "DENSE" is replaced by the denser map's path)
SETTINGS: list[tuple[str, int, str, list[str]]] = [
    ("default noise", 10, "0-19", []),
    ("1 m/s, 10 deg; 0.05 m, 0.5 deg", 10, "0-19", HARD),
    ("same, observe every 1 s", 10, "0-19", HARD + ["--dto", "1"]),
    ("0.3 m/s, 3 deg; 0.02 m, 0.2 deg", 10, "0-9", ["--sr", "0.02", "--sb", "0.2"]),
    ("1 m/s, 10 deg; 0.02 m, 0.2 deg", 10, "0-9", ["--sv", "1", "--sg", "10", "--sr", "0.02", "--sb", "0.2"]),
    ("4x denser map (140), default noise", 10, "0-9", ["--map", "DENSE"]),
    ("denser map, 1 m/s, 10 deg; 0.05 m, 0.5 deg", 10, "0-9", ["--map", "DENSE"] + HARD),
    ("denser map, 1 m/s, 10 deg; 0.01 m, 0.1 deg", 10, "0-9", ["--map", "DENSE", "--sv", "1", "--sg", "10", "--sr", "0.01", "--sb", "0.1"]),
    ("default noise", 3, "0-9", []),
    ("1 m/s, 10 deg; 0.05 m, 0.5 deg", 3, "0-9", HARD),
    ("default noise", 2, "0-9", []),
    ("1 m/s, 10 deg; 0.05 m, 0.5 deg", 2, "0-19", HARD),
    ("default noise", 1, "0-19", []),
    ("1 m/s, 10 deg; 0.05 m, 0.5 deg", 1, "0-19", HARD),
]


def dense_map(out: Path) -> Path:
    """The paper's map with 105 extra landmarks, uniform over its landmarks' bounding box (seed 0)."""
    base = json.loads((ROOT / "clients" / "data" / "webmap.json").read_text())
    lm = np.asarray(base["landmarks"], dtype=float)
    extra = np.random.default_rng(0).uniform(lm.min(axis=0), lm.max(axis=0), size=(3 * len(lm), 2))
    path = out / "dense_map.json"
    path.write_text(json.dumps({"landmarks": np.vstack([lm, extra]).round(3).tolist(), "waypoints": base["waypoints"]}))
    return path


def cell(x: np.ndarray, y: np.ndarray | None) -> str:
    s = f"{x.mean():.3g} / {np.median(x):.3g}"
    if y is None:
        return s
    p = stats.wilcoxon(x, y).pvalue
    return f"{s} ({int(np.sum(x < y))}/{len(x)}, {p:.2g})"


def main(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    dense = dense_map(out)
    print("| setting | M | seeds | FS1 | FS2 (wins, p) | SO (wins, p) | UF (wins, p) |")
    print("|---|---|---|---|---|---|---|")
    for i, (label, m, seeds, extra) in enumerate(SETTINGS):
        rows_path = out / f"setting{i:02d}.jsonl"
        rows_path.unlink(missing_ok=True)
        args = [str(dense) if a == "DENSE" else a for a in extra]
        subprocess.run([sys.executable, str(HERE / "regime_sweep.py"), str(rows_path), "--seeds", seeds, "--M", str(m), *args],
                       check=True, cwd=ROOT)
        by: dict[str, dict[int, float]] = {}
        for line in rows_path.read_text().splitlines():
            r = json.loads(line)
            by.setdefault(r["est"], {})[r["seed"]] = r["rmse"]
        keys = sorted(by["fastslam1"])
        fs1 = np.array([by["fastslam1"][k] for k in keys])
        cells = [cell(np.array([by[e][k] for k in keys]), None if e == "fastslam1" else fs1)
                 for e in ("fastslam1", "fastslam2", "sofastslam", "ufastslam")]
        print(f"| {label} | {m} | {len(keys)} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("regime_out"))
