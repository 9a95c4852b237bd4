"""MRCLAM Dataset 6 through ``import mrclam`` (the real files; skipped without them).

Needs ``../shared/datasets/utias_mrclam_dataset6`` next to the repository (or the folder in
``SOFASTSLAM_MRCLAM6``). The expected counts are read from the files here with plain Python,
independently of the importer; the barcode map is Dataset 6's own (barcode 63 is landmark 6
there, landmark 20 in Dataset 1).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

from clients.importers import import_mrclam
from clients.importers.mrclam import DEFAULT_COMMAND_DELAY_S, read_barcodes
from service.score_types import truth_at

MRCLAM6 = Path(os.environ.get("SOFASTSLAM_MRCLAM6", Path(__file__).resolve().parents[2] / "shared" / "datasets" / "utias_mrclam_dataset6"))

pytestmark = pytest.mark.skipif(
    not (MRCLAM6 / "Robot1_Groundtruth.dat").is_file(), reason=f"MRCLAM Dataset 6 not found at {MRCLAM6}"
)

ROBOT_BARCODES = {5, 14, 41, 32, 23}


def _rows(name: str) -> list[list[str]]:
    lines = (MRCLAM6 / name).read_text().splitlines()
    return [ln.split() for ln in lines if ln.strip() and not ln.lstrip().startswith("#")]


def test_dataset6_barcode_map_is_its_own() -> None:
    codes = read_barcodes(MRCLAM6 / "Barcodes.dat")
    assert {b for b, s in codes.items() if s <= 5} == ROBOT_BARCODES
    assert codes[63] == 6 and codes[81] == 7 and codes[25] == 20 and codes[72] == 19  # README's Dataset 6 map
    seq = import_mrclam(MRCLAM6, 1).sequence
    raw = [row for row in _rows("Robot1_Measurement.dat") if int(row[1]) == 63]
    assert len(raw) > 10 and int(np.sum(seq.obs_ids == 6)) == len(raw)


@pytest.mark.parametrize("robot", [1, 2, 3, 4, 5])
def test_dataset6_counts_and_truth(robot: int) -> None:
    r = import_mrclam(MRCLAM6, robot)
    seq = r.sequence
    meas = _rows(f"Robot{robot}_Measurement.dat")
    codes = read_barcodes(MRCLAM6 / "Barcodes.dat")
    start_s = float(_rows(f"Robot{robot}_Odometry.dat")[0][0]) + DEFAULT_COMMAND_DELAY_S  # the run's start
    robots = sum(int(m[1]) in ROBOT_BARCODES for m in meas)
    unknown = sum(int(m[1]) not in codes for m in meas)
    landmark = [m for m in meas if int(m[1]) in codes and codes[int(m[1])] > 5 and float(m[0]) >= start_s]
    assert r.read[f"Robot{robot}_Measurement.dat rows"] == len(meas)
    assert r.skipped["robot-to-robot sightings"] == robots
    assert sum(v for k, v in r.skipped.items() if k.startswith("unknown barcodes")) == unknown
    assert seq.n_observations == len(landmark)
    assert set(seq.obs_ids.tolist()) <= set(range(6, 21))
    # the truth is Vicon's, from the first odometry stamp on; the run starts at the Vicon pose
    gt = np.array(_rows(f"Robot{robot}_Groundtruth.dat"), dtype=np.float64)
    assert seq.truth_poses is not None and seq.truth_stamps_ns is not None
    assert seq.truth_stamps_ns.shape[0] == int(np.sum(gt[:, 0] >= start_s - 5e-4))
    i = int(np.searchsorted(gt[:, 0], start_s))
    lo, hi = sorted((gt[i - 1, 1], gt[i, 1]))
    assert lo - 1e-9 <= seq.initial_pose[0] <= hi + 1e-9
    assert r.config.initial_pose == tuple(seq.initial_pose)


def test_dataset6_robot1_truth_ends_early_and_is_scored_only_where_it_exists() -> None:
    r = import_mrclam(MRCLAM6, 1)
    seq = r.sequence
    assert any("ground truth ends 128." in n and "not scored" in n for n in r.notes), r.notes
    gap = (int(seq.control_stamps_ns[-1]) - int(seq.truth_stamps_ns[-1])) * 1e-9
    assert 125.0 < gap < 131.0  # README: truth ends about 128 s before the odometry
    paired = truth_at(seq, seq.control_stamps_ns)
    after = seq.control_stamps_ns > seq.truth_stamps_ns[-1] + 10_000_000  # beyond the 10 ms pairing tolerance
    assert after.sum() > 5000 and np.isnan(paired[after]).all()
    assert np.isfinite(paired[~after][:, 0]).mean() > 0.5


def test_dataset6_estimate_noise_uses_detections_with_truth_only() -> None:
    r = import_mrclam(MRCLAM6, 1, estimate_noise_from_truth=True)
    est = r.details["noise_estimate"]
    seq = r.sequence
    assert est["detections_used"] <= seq.n_observations
    # the estimate against Vicon: camera range about 0.1 m, bearing about 0.01 rad (README: camera detections)
    assert 0.05 < est["sigma_range_m"] < 0.3 and 0.003 < est["sigma_bearing_rad"] < 0.03
    assert all(math.isfinite(v) for v in est.values())


def test_dataset6_commands_lead_the_motion_and_the_default_delay_takes_it_out() -> None:
    """The evidence for DEFAULT_COMMAND_DELAY_S: on the logged stamps the commands match the Vicon
    heading best shifted by about 0.2 s (half the 1 s heading error); after the default delay no
    further shift helps."""
    from clients.real_data_noise import command_delay_scan, noise_validation

    raw = command_delay_scan(import_mrclam(MRCLAM6, 3, command_delay_s=0.0).sequence)
    assert 0.16 <= raw["best_extra_delay_s"] <= 0.3 and raw["mse_best_rad2"] < 0.6 * raw["mse_at_zero_rad2"]
    seq = import_mrclam(MRCLAM6, 3).sequence
    assert command_delay_scan(seq)["best_extra_delay_s"] <= 0.04
    nv = noise_validation(seq)
    assert nv["bearing"]["within_2_sigma"] > 0.95 and nv["range"]["within_2_sigma"] > 0.85
    # the per-command model fits one time scale: the measured spread grows with the window
    w = nv["controls_by_window_s"]
    assert w["1"]["sigma_omega_radps"] < w["20"]["sigma_omega_radps"]


def test_sweep_verdict_follows_from_its_numbers() -> None:
    from clients.real_data_sweep import sweep_robot

    r = sweep_robot(MRCLAM6, 3, {"duration_s": 60.0}, particles=10, seeds=[0, 1])
    assert [s["seed"] for s in r["seeds"]] == [0, 1]
    pos = [s["position_m"] for s in r["seeds"]]
    head = [s["heading_rad"] for s in r["seeds"]]
    assert r["position_worst_m"] == max(pos) and r["heading_worst_rad"] == max(head)
    assert r["position_worst_ratio"] == pytest.approx(max(pos) / r["smoother"]["position_m"])
    assert r["met"] == (r["position_worst_ratio"] <= 2.0 and max(head) < 0.1)
    assert 0.0 < r["smoother"]["position_m"] < 0.5  # the first minute of robot 3, aligned


def test_straight_variant_is_the_calibrated_import_with_the_straight_noise() -> None:
    from clients.importers.mrclam import DATASET6_COMMAND_CALIBRATION, DATASET6_STRAIGHT_CONTROL_NOISE
    from clients.real_data_dataset6 import VARIANTS

    kw = VARIANTS["straight"][1]
    seq = import_mrclam(MRCLAM6, 3, duration_s=30.0, **kw).sequence
    cal = import_mrclam(MRCLAM6, 3, duration_s=30.0, command_calibration=DATASET6_COMMAND_CALIBRATION).sequence
    np.testing.assert_array_equal(seq.control_noise, np.array(DATASET6_STRAIGHT_CONTROL_NOISE))
    np.testing.assert_array_equal(seq.controls, cal.controls)  # only the declared noise differs
    np.testing.assert_array_equal(seq.obs_z, cal.obs_z)
