"""The Dataset 6 section of docs/results/real-data.md from a result dict (no dataset needed).

The dict has the shape :func:`clients.real_data_dataset6.evaluate_dataset6` returns; the numbers
are made up here, the page must show them, the target verdict must follow from them, and the
section must replace itself in a page without touching the rest.
"""

from __future__ import annotations

import json
from pathlib import Path

from clients.cmd_real_data import _merge_previous
from clients.real_data_page6 import BEGIN, END, dataset6_section, replace_section


def _summary(values: list[float]) -> dict[str, float]:
    return {"median": sorted(values)[len(values) // 2], "worst": max(values)}


def _robot(pos: list[float], head: list[float], sm_pos: float) -> dict:
    seeds = [{"seed": i, "position_rmse_m": p, "heading_rmse_rad": h, "landmark_aligned_rmse_m": 0.1,
              "nees_pose_mean": 5.0, "wall_time_s": 1.0, "divergence": {"diverged": h > 0.3}} for i, (p, h) in enumerate(zip(pos, head))]
    fr = {"seeds": seeds, "position_rmse_m": _summary(pos), "heading_rmse_rad": _summary(head),
          "landmark_aligned_rmse_m": _summary([0.1] * len(pos)), "nees_pose_mean": _summary([5.0] * len(pos)),
          "diverged_seeds": sum(h > 0.3 for h in head), "wall_time_s": _summary([1.0] * len(pos))}
    ref = {"position_rmse_m": sm_pos, "heading_rmse_rad": 0.07, "landmark_aligned_rmse_m": 0.1, "nees_pose_mean": 9.0}
    return {"sigma_range_m": 0.15, "sigma_bearing_rad": 0.02, "control_noise": [0.05, 0.1],
            "references": {"smoother": ref, "isam2": dict(ref, position_rmse_m=2 * sm_pos)},
            "filters": {"sofastslam": fr}}


def _result(variant: str = "default") -> dict:
    return {
        "particles": 100, "seeds": [0, 1, 2], "estimators": ["sofastslam"], "huber_k": 1.345, "wall_time_s": 12.0,
        "variants": {variant: {"description": "test", "import": {}, "robots": {
            "1": _robot([0.30, 0.40, 0.45], [0.05, 0.06, 0.08], 0.25),  # worst 0.45 <= 2 x 0.25, heading < 0.1: met
            "2": _robot([0.30, 0.40, 1.35], [0.05, 0.06, 0.50], 0.25),  # missed
        }}},
    }


def test_section_shows_the_numbers_and_the_target_verdict() -> None:
    text = "\n".join(dataset6_section(_result(), "sofastslam real-data --parts mrclam6"))
    assert text.startswith(BEGIN) and text.endswith(END)
    assert "| 1 | SOFastSLAM | 0.400 (0.450) | 0.060 (0.080) |" in text
    assert "| 2 | GTSAM smoother | 0.250 | 0.070 |" in text and "| 2 | causal iSAM2 | 0.500 |" in text
    assert "- robot 1: met: worst position 0.450 m = 1.80x the smoother's 0.250 m" in text
    assert "- robot 2: **missed**: worst position 1.350 m = 5.40x" in text and "worst heading 0.500 rad" in text
    assert "- met on 1 of 2 robots." in text
    assert "| 2 | SOFastSLAM |" in text and "| 1/3 |" in text  # diverged seeds (the made-up seeds carry no share)


def test_section_replaces_itself_and_leaves_the_rest(tmp_path: Path) -> None:
    page = tmp_path / "real-data.md"
    page.write_text("# Real data\n\n## MRCLAM Dataset 1\n\nold text\n\n## Victoria Park\n\nvictoria\n")
    replace_section(page, dataset6_section(_result(), "cmd"))
    first = page.read_text()
    assert first.index("## MRCLAM Dataset 1") < first.index(BEGIN) < first.index("## Victoria Park")
    other = _result()
    other["variants"]["default"]["robots"]["1"]["filters"]["sofastslam"]["position_rmse_m"]["median"] = 0.123
    replace_section(page, dataset6_section(other, "cmd"))
    second = page.read_text()
    assert second.count(BEGIN) == 1 and second.count(END) == 1 and "0.123 (0.450)" in second
    assert second.replace(second[second.index(BEGIN):second.index(END)], "") == first.replace(
        first[first.index(BEGIN):first.index(END)], "")


def test_variants_of_an_earlier_run_are_kept_when_compatible(tmp_path: Path) -> None:
    path = tmp_path / "real-data-dataset6.json"
    path.write_text(json.dumps(_result("files")))
    merged = _merge_previous(_result("default"), path)
    assert list(merged["variants"]) == ["files", "default"]  # in VARIANTS order
    other = _result("files")
    other["seeds"] = [0]  # different seeds: the earlier run is not merged
    path.write_text(json.dumps(other))
    assert list(_merge_previous(_result("default"), path)["variants"]) == ["default"]


def _with_aligned(res: dict, pos_al: list[float], head_al: list[float], sm_al: float) -> dict:
    """Adds the SE(2)-aligned numbers (clients/real_data_heading.py) to robot 2 of ``res``."""
    rec = res["variants"]["default"]["robots"]["2"]
    fr = rec["filters"]["sofastslam"]
    for s, p, h in zip(fr["seeds"], pos_al, head_al):
        s.update(position_aligned_rmse_m=p, heading_aligned_rmse_rad=h, alignment_rotation_rad=-0.2)
    fr.update(position_aligned_rmse_m=_summary(pos_al), heading_aligned_rmse_rad=_summary(head_al),
              alignment_rotation_abs_rad=_summary([0.2] * len(pos_al)))
    rec["references"]["smoother"].update(position_aligned_rmse_m=sm_al, heading_aligned_rmse_rad=0.05,
                                         alignment_rotation_rad=-0.1)
    rec["heading_checks"] = {
        "motion_offset": {"windows": 100, "median_rad": 0.0123, "robust_std_rad": 0.004},
        "yaw_rate_lag": {"lag_s": -0.05, "correlation": 0.8},
        "yaw_rate_fit": {"windows": 50, "scale": 0.947, "bias_radps": -0.0023, "rms_before_rad": 0.06, "rms_after_rad": 0.05},
        "speed_fit": {"windows": 80, "scale": 0.924},
    }
    return res


def test_target_is_judged_after_the_alignment_when_the_run_has_it() -> None:
    # robot 2 misses raw (1.35 m, 0.5 rad) but meets after the alignment (0.28 <= 2 x 0.15, 0.09 < 0.1)
    res = _with_aligned(_result(), [0.20, 0.25, 0.28], [0.05, 0.07, 0.09], 0.15)
    text = "\n".join(dataset6_section(res, "cmd"))
    aligned, raw = text.split("raw, in the Vicon frame:")
    assert "after the SE(2) alignment (as the issue states it):" in aligned
    assert "- robot 2: met: worst position 0.280 m = 1.87x the smoother's 0.150 m" in aligned
    assert "- robot 2: **missed**: worst position 1.350 m = 5.40x" in raw
    assert "| 2 | SOFastSLAM | 0.400 (1.350) | 0.060 (0.500) | 0.250 (0.280) | 0.070 (0.090) | 0.200 (0.200) |" in text
    assert "| 2 | GTSAM smoother | 0.250 | 0.070 | 0.150 | 0.050 | -0.100 |" in text
    # the heading checks of robot 2
    assert "| default | 2 | +0.0123 (0.0040) | -0.05 (0.80) |" in text and "| 0.947, -0.0023 |" in text and "| 0.924 |" in text


def test_noise_windows_are_shown_in_time_order_after_a_json_round_trip() -> None:
    """The window keys of a result read back from real-data-dataset6.json are strings that a sorted
    dump puts in text order ("1", "20", "5", "60"); the table's columns are T = 1 / 5 / 20 / 60 s."""
    res = _result()
    cw = {w: {"ratio_v": float(w), "ratio_omega": 10.0 * float(w), "windows": 3} for w in (1, 5, 20, 60)}
    res["variants"]["default"]["robots"]["1"]["noise_validation"] = {
        "declared": {"sigma_v_mps": 0.05, "sigma_omega_radps": 0.1}, "controls_by_window_s": cw,
        "range": {"within_2_sigma": 0.95}, "bearing": {"within_2_sigma": 0.94}}
    back = json.loads(json.dumps(res, sort_keys=True))
    for r in (res, back):
        text = "\n".join(dataset6_section(r, "sofastslam real-data --parts mrclam6"))
        assert "| 1.00 / 5.00 / 20.00 / 60.00 | 10.00 / 50.00 / 200.00 / 600.00 |" in text


def test_target_summary_and_odometry_table() -> None:
    res = _with_aligned(_result(), [0.20, 0.25, 0.28], [0.05, 0.07, 0.09], 0.15)
    rec = res["variants"]["default"]["robots"]["2"]
    stat = lambda sd: {"windows": 50, "robust_std": sd, "median": 0.0, "rms": sd}  # noqa: E731
    rec["odometry_residuals"] = {
        "window_s": 1.0, "windows": 800, "per_command_scale_s": 0.125,
        "turn_bins": [{"from": 0.0, "to": 0.01, "yaw": stat(0.005), "speed": stat(0.004)}]
        + [{"from": f, "to": None, "yaw": stat(0.02 + f), "speed": stat(0.012)} for f in (0.01, 0.05, 0.1, 0.2)],
        "autocorrelation": {"lags": [1, 2, 5, 10], "yaw": [0.08, 0.0, 0.0, 0.0], "speed": [0.65, 0.4, 0.1, 0.0]},
        "yaw_fit": {"a_rad": 0.02, "b": 0.085},
    }
    rec["epoch_oracle"] = {"heading_rmse_rad": 0.1159, "heading_aligned_rmse_rad": 0.1157, "position_rmse_m": 0.106,
                           "position_aligned_rmse_m": 0.105, "share_over_5s_since_epoch": 0.26,
                           "share_over_20s_since_epoch": 0.12, "longest_gap_s": 47.5}
    text = "\n".join(dataset6_section(res, "cmd"))
    # robot 1 has no aligned numbers: only robot 2 is judged (met after the alignment)
    assert "- default: met on 1 of 1 robots (met: 2; missed: none)." in text
    assert ("| default | 2 | 0.0050 / 0.0300 / 0.0700 / 0.1200 / 0.2200 | 0.0040 / 0.0120 | (0.032, 0.040) | "
            "+0.08 / +0.65 | 0.0200, 0.085 | 0.116 / 0.116 | 0.106 | 26 % / 12 %, 48 s |") in text
