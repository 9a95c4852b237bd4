"""``sofastslam real-data`` end to end on the GTSAM-graph excerpt (the other parts need the full datasets)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from clients.cli import main

DATA = Path(__file__).parent / "data"


def test_real_data_gtsam_part_writes_page_json_and_plot(tmp_path: Path) -> None:
    ds = tmp_path / "datasets" / "victoria_park" / "gtsam_isam_graph"
    ds.mkdir(parents=True)
    shutil.copy(DATA / "gtsam" / "victoria_park_head.txt", ds / "victoria_park.txt")
    out = tmp_path / "results"
    rc = main(["real-data", "--out", str(out), "--datasets", str(tmp_path / "datasets"), "--parts", "gtsam", "--estimators", "fastslam2"])
    assert rc == 0
    res = json.loads((out / "real-data.json").read_text())
    g = res["gtsam_graph"]
    assert g["controls"] == 172 and g["observations"] == 128 and g["landmarks"] == 20
    starts = g["smoother"]["starts"]
    assert {"dead reckoning", "iSAM2 pass"} <= set(starts)
    kept = min((v["final_error"], k) for k, v in starts.items() if "final_error" in v)
    assert g["smoother"]["start"] == kept[1]  # the lowest final error is the reference
    # GTSAM's own load2D graph, optimised from our solution, agrees with it (pre-integration only merges poses).
    assert g["smoother"]["vs_gtsam_load2d"]["keyframe_position_rmse_m"] < 0.5
    fr = g["filters"]["file's noise"]["fastslam2"]
    assert fr["vs_smoother"]["map"]["matched"] == 20
    assert fr["timing"]["wall_time_s"] > 0
    page = (out / "real-data.md").read_text()
    assert "sofastslam real-data --out" in page and "GTSAM's Victoria Park graph" in page
    assert "| file's noise (0.01, 0.002, 0.002) | FastSLAM 2.0 |" in page
    assert (out / "real-data-gtsam-graph.png").stat().st_size > 10_000
