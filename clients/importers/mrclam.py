"""UTIAS MRCLAM (Leung et al., IJRR 2011) to a sofastslam run: one robot of one dataset.

Files (docs/real-data.md): ``Barcodes.dat`` (subject, barcode),
``Landmark_Groundtruth.dat`` (subject, x, y, x_std, y_std), ``RobotN_Odometry.dat`` (time, v, omega),
``RobotN_Measurement.dat`` (time, barcode, range, bearing) and, when present,
``RobotN_Groundtruth.dat`` (time, x, y, theta; Vicon). CRLF endings and ``#`` headers are accepted.

Mapping:

- odometry rows are velocity commands held until the next row: ``unicycle`` controls, row i's
  (v, omega) at stamp t_{i+1} + delay (rows with a repeated stamp act for no time and are
  skipped); the run starts at the first odometry stamp + delay. The robots move about 0.22 s
  after their commands (``DEFAULT_COMMAND_DELAY_S``, measured against Dataset 6's Vicon truth,
  docs/real-data.md; ``command_delay_s=0`` keeps the logged stamps). They also move slower and
  turn less than commanded: ``command_calibration`` scales the commands (off by default;
  ``DATASET6_COMMAND_CALIBRATION`` is Dataset 6's fit);
- measurement barcodes map to subjects with the same dataset's ``Barcodes.dat``; a landmark
  subject (6-20) becomes the observation's landmark id (the subject number, as in
  ``Landmark_Groundtruth.dat``); robot subjects (1-5: robot-to-robot sightings) and barcodes that are
  in no ``Barcodes.dat`` (e.g. 43) are dropped and counted; rows sharing a stamp form one epoch;
- ``Landmark_Groundtruth.dat`` is the true map (Vicon world frame);
- robot ground truth, when the file is there, becomes ``/truth`` (from the first odometry stamp on)
  and the initial pose (interpolated at the first odometry stamp), so the estimate is in the Vicon
  frame. Without it the run starts at (0, 0, 0): the estimate's frame differs from the Vicon frame
  by an unknown SE(2) transform and map scoring must align.

Stamps are the files' epoch seconds as exact integer nanoseconds.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from estimators.angles import wrap
from estimators.sequence import Sequence
from service.mcaplog import sequence_fields
from service.messages import RunConfig, SensorModel, Unicycle

from .common import (
    DatasetFormatError,
    ImportResult,
    TextTable,
    epochs_from_rows,
    read_table,
    require_nondecreasing,
    zero_order_hold,
)
from .mrclam_noise import _interp_poses, estimate_noise

__all__ = [
    "ROBOT_SUBJECTS",
    "DEFAULT_SIGMA_RANGE_M",
    "DEFAULT_SIGMA_BEARING_RAD",
    "DEFAULT_CONTROL_NOISE",
    "DEFAULT_COMMAND_DELAY_S",
    "DEFAULT_COMMAND_CALIBRATION",
    "DATASET6_COMMAND_CALIBRATION",
    "DATASET6_STRAIGHT_CONTROL_NOISE",
    "import_mrclam",
    "estimate_noise",
    "read_barcodes",
]

log = logging.getLogger(__name__)

#: Subjects 1-5 are the robots in every MRCLAM dataset (README, Barcodes.dat).
ROBOT_SUBJECTS = frozenset(range(1, 6))

#: Default sensor noise (std), from the GTSAM batch smoother's residuals on Dataset 1 robots 1-5
#: (docs/results/real-data.md, "noise settings"), confirmed against Dataset 6's Vicon truth
#: (docs/real-data.md, "Noise": 90 % of the ranges, 99 % of the bearings within 2 sigma).
DEFAULT_SIGMA_RANGE_M = 0.15
DEFAULT_SIGMA_BEARING_RAD = 0.02
#: Default control noise (v [m/s], omega [rad/s]) per command (~67 Hz). Dataset 6 against Vicon
#: (docs/real-data.md, "Noise"): --estimate-noise's 1 s-window estimate with the command delay is
#: (0.03-0.06, 0.05-0.10), median (0.051, 0.082); of (0.03-0.1, 0.07-0.3) tried with SOFastSLAM,
#: (0.05, 0.1) gave the lowest median and worst-seed position RMSE over 4 seeds x 5 robots (the
#: previous (0.1, 0.3), from the smoother's residuals on Dataset 1, 1.5-2x larger). Tuned on
#: Dataset 6: docs/results/real-data.md gives the numbers and Dataset 1 as the held-out check.
DEFAULT_CONTROL_NOISE = (0.05, 0.1)

#: Sensor limits from the README's measurement extent (ranges 1-8.4 m, bearings -0.59..+0.49 rad).
MAX_RANGE_M = 8.5
FOV_RAD = 1.3

#: The robots move about 0.2 s after their logged velocity commands (Dataset 6 against Vicon,
#: docs/results/real-data.md "command delay"): each command acts from its stamp plus this delay.
DEFAULT_COMMAND_DELAY_S = 0.22

#: (speed scale a, yaw-rate scale b, yaw-rate bias c [rad/s]) applied to every command: v' = a v,
#: omega' = b omega + c. The default (1, 1, 0) keeps the logged commands.
DEFAULT_COMMAND_CALIBRATION = (1.0, 1.0, 0.0)
#: Dataset 6's fit against its Vicon truth with the default delay (clients/real_data_heading.py:
#: speed_fit over 1 s windows, yaw_rate_fit over 5 s windows; median of robots 1-5: speed 0.90-0.95,
#: yaw rate 0.93-0.97, bias -0.0039..-0.0008 rad/s, the same sign on every robot). Opt-in
#: (``command_calibration=DATASET6_COMMAND_CALIBRATION``), not the default: on Dataset 1 (held out,
#: no robot truth) it made robot 1's maps worse (docs/real-data.md, "Command calibration").
DATASET6_COMMAND_CALIBRATION = (0.924, 0.947, -0.00228)
#: Per-command control noise (v [m/s], omega [rad/s]) of Dataset 6's straight driving against its Vicon truth,
#: with DATASET6_COMMAND_CALIBRATION (clients/real_data_odometry.py; docs/results/real-data.md "Odometry against
#: the Vicon truth"): 1 s windows commanding |omega| < 0.01 rad/s have a speed residual of 0.0035-0.0064 m
#: and a yaw residual of 0.0045-0.0069 rad (robust std, robots 1-5), i.e. (0.028-0.040 m/s,
#: 0.028-0.052 rad/s) per command. Turning windows spread 3-8x more in yaw, which a constant
#: per-command noise cannot represent; more noise made SOFastSLAM's heading worse (docs/real-data.md,
#: "Odometry against Vicon"). Opt-in (``control_noise=DATASET6_STRAIGHT_CONTROL_NOISE``); import variant
#: 'straight' of clients/real_data_dataset6.py.
DATASET6_STRAIGHT_CONTROL_NOISE = (0.03, 0.05)
MAX_COMMAND_DELAY_S = 2.0


def read_barcodes(path: Path) -> dict[int, int]:
    """``Barcodes.dat`` as barcode -> subject (both integers, barcodes unique)."""
    t = read_table(path, ("subject#", "barcode#"), time_column=False)
    out: dict[int, int] = {}
    for (subject, barcode), line in zip(t.values, t.line_numbers):
        if subject != int(subject) or barcode != int(barcode) or subject < 1 or barcode < 0:
            raise DatasetFormatError(path, int(line), "integer subject# >= 1 and barcode# >= 0", f"{subject:g} {barcode:g}")
        if int(barcode) in out:
            raise DatasetFormatError(path, int(line), "each barcode once", f"barcode {int(barcode)} repeated")
        out[int(barcode)] = int(subject)
    return out


def _read_landmarks(path: Path) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    t = read_table(path, ("subject#", "x[m]", "y[m]", "x_std[m]", "y_std[m]"), time_column=False)
    ids = t.col("subject#")
    seen: set[int] = set()
    for s, line in zip(ids, t.line_numbers):
        if s != int(s) or int(s) in ROBOT_SUBJECTS or s < 1:
            raise DatasetFormatError(path, int(line), "an integer landmark subject# (6 or more)", f"{s:g}")
        if int(s) in seen:
            raise DatasetFormatError(path, int(line), "each landmark subject once", f"subject {int(s)} repeated")
        seen.add(int(s))
    return ids.astype(np.int64), t.values[:, 1:3].copy()


def import_mrclam(
    directory: str | Path,
    robot: int,
    *,
    estimate_noise_from_truth: bool = False,
    sigma_range_m: float | None = None,
    sigma_bearing_rad: float | None = None,
    control_noise: tuple[float, float] | None = None,
    duration_s: float | None = None,
    dataset_name: str | None = None,
    swap_truth: tuple[tuple[int, int], ...] = (),
    command_delay_s: float | None = None,
    command_calibration: tuple[float, float, float] | None = None,
) -> ImportResult:
    """Import robot ``robot`` (1-5) of the MRCLAM dataset in ``directory``.

    ``estimate_noise_from_truth`` sets the noise from the data (:func:`estimate_noise`); it needs
    ``RobotN_Groundtruth.dat``. Explicit sigmas override both the defaults and the estimate.
    ``duration_s`` keeps only the first seconds of the run (controls, epochs and truth).
    ``swap_truth``: pairs of landmark subjects whose true positions are exchanged in the true map
    (Dataset 1: the smoother's map from each of robots 1, 2, 3, 5 fits the Vicon map to about 0.1 m
    only with subjects 11 and 17 exchanged; see docs/results/real-data.md). Observations are untouched.
    """
    d = Path(directory)
    if robot not in ROBOT_SUBJECTS:
        raise ValueError(f"--robot: expected one of {sorted(ROBOT_SUBJECTS)}, got {robot}")
    if not d.is_dir():
        raise DatasetFormatError(d, None, "a folder holding the MRCLAM .dat files", "no such folder")
    name = dataset_name or d.name
    barcodes = read_barcodes(d / "Barcodes.dat")
    lm_ids, lm_xy = _read_landmarks(d / "Landmark_Groundtruth.dat")
    notes: list[str] = []
    for a, b in swap_truth:
        ia, ib = np.flatnonzero(lm_ids == a), np.flatnonzero(lm_ids == b)
        if ia.size != 1 or ib.size != 1 or a == b:
            raise ValueError(f"--swap-truth {a},{b}: expected two different landmark subjects of Landmark_Groundtruth.dat")
        lm_xy[[ia[0], ib[0]]] = lm_xy[[ib[0], ia[0]]]
        notes.append(f"true map: positions of landmark subjects {a} and {b} exchanged (--swap-truth)")

    odo = read_table(d / f"Robot{robot}_Odometry.dat", ("time[s]", "v[m/s]", "omega[rad/s]"))
    require_nondecreasing(odo)
    meas = read_table(d / f"Robot{robot}_Measurement.dat", ("time[s]", "barcode#", "range[m]", "bearing[rad]"))
    require_nondecreasing(meas)
    _check_measurements(meas)
    gt_path = d / f"Robot{robot}_Groundtruth.dat"
    gt: TextTable | None = None
    if gt_path.is_file():
        gt = read_table(gt_path, ("time[s]", "x[m]", "y[m]", "theta[rad]"))
        require_nondecreasing(gt)
    skipped: Counter[str] = Counter()
    assert odo.stamps_ns is not None and meas.stamps_ns is not None

    delay = DEFAULT_COMMAND_DELAY_S if command_delay_s is None else float(command_delay_s)
    if not (math.isfinite(delay) and 0.0 <= delay <= MAX_COMMAND_DELAY_S):
        raise ValueError(f"--command-delay: expected seconds in [0, {MAX_COMMAND_DELAY_S:g}], got {delay!r}")
    odo_stamps = odo.stamps_ns + int(round(delay * 1e9))
    start = int(odo_stamps[0])
    c_stamps, controls, zero_rows, last_rows = zero_order_hold(odo_stamps, odo.values[:, 1:3])
    cal = DEFAULT_COMMAND_CALIBRATION if command_calibration is None else tuple(float(v) for v in command_calibration)
    if len(cal) != 3 or not all(math.isfinite(v) for v in cal) or not (0.5 <= cal[0] <= 1.5 and 0.5 <= cal[1] <= 1.5):
        raise ValueError(f"--command-calibration: expected speed scale, yaw-rate scale (0.5-1.5) and yaw-rate bias, got {cal!r}")
    if cal != (1.0, 1.0, 0.0):
        controls = np.column_stack([controls[:, 0] * cal[0], controls[:, 1] * cal[1] + cal[2]])
    skipped["odometry rows with a repeated stamp (hold no time)"] += zero_rows
    skipped["last odometry row (nothing follows it)"] += last_rows

    # Measurements: barcode -> subject -> landmark id.
    codes = meas.col("barcode#")
    if not np.all(codes == np.round(codes)):
        bad = int(np.flatnonzero(codes != np.round(codes))[0])
        raise DatasetFormatError(meas.path, int(meas.line_numbers[bad]), "an integer barcode#", f"{codes[bad]:g}")
    subjects = np.array([barcodes.get(int(c), -1) for c in codes], dtype=np.int64)
    unknown = subjects < 0
    robots = np.isin(subjects, list(ROBOT_SUBJECTS))
    known_lm = set(int(i) for i in lm_ids)
    no_truth = ~unknown & ~robots & ~np.isin(subjects, list(known_lm))
    before = meas.stamps_ns < start
    keep = ~unknown & ~robots & ~before
    skipped["robot-to-robot sightings"] += int(np.count_nonzero(robots))
    if np.any(unknown):
        listed = ", ".join(str(c) for c in sorted(set(codes[unknown].astype(int).tolist())))
        skipped[f"unknown barcodes ({listed})"] += int(np.count_nonzero(unknown))
    skipped["landmark detections before the run starts (first odometry row + command delay)"] += int(np.count_nonzero(before & ~unknown & ~robots))
    if np.any(no_truth):
        log.warning("%d detections of landmark subjects with no entry in Landmark_Groundtruth.dat", int(no_truth.sum()))

    if gt is not None:
        assert gt.stamps_ns is not None
        t_stamps = gt.stamps_ns
        t_poses = gt.values[:, 1:4].copy()
        t_poses[:, 2] = wrap(t_poses[:, 2])
        if not (t_stamps[0] <= start <= t_stamps[-1]):
            raise DatasetFormatError(
                gt.path, None, f"ground truth covering the first odometry stamp {start * 1e-9:.3f} s",
                f"{t_stamps[0] * 1e-9:.3f} .. {t_stamps[-1] * 1e-9:.3f} s",
            )
        initial = _interp_poses(t_stamps, t_poses, np.array([start], dtype=np.int64))[0]
        early = t_stamps < start
        skipped["ground-truth rows before the run starts"] += int(np.count_nonzero(early))
        t_stamps, t_poses = t_stamps[~early], t_poses[~early]
    else:
        initial = np.zeros(3)
        t_stamps = t_poses = None

    z_stamps = meas.stamps_ns[keep]
    z = meas.values[keep][:, 2:4].copy()
    z_ids = subjects[keep]

    if duration_s is not None:
        end = start + int(round(duration_s * 1e9))
        skipped["controls after --duration"] += int(np.count_nonzero(c_stamps > end))
        skipped["landmark detections after --duration"] += int(np.count_nonzero(z_stamps > end))
        c_keep = c_stamps <= end
        c_stamps, controls = c_stamps[c_keep], controls[c_keep]
        z_keep = z_stamps <= end
        z_stamps, z, z_ids = z_stamps[z_keep], z[z_keep], z_ids[z_keep]
        if t_stamps is not None and t_poses is not None:
            tk = t_stamps <= end
            t_stamps, t_poses = t_stamps[tk], t_poses[tk]

    noise_est: dict[str, float] | None = None
    if estimate_noise_from_truth:
        if t_stamps is None or t_poses is None:
            raise DatasetFormatError(
                gt_path, None, "a robot ground-truth file (time x y theta) for --estimate-noise",
                "no such file (Dataset 1 copies here lack it; see the dataset README)",
            )
        noise_est = estimate_noise(c_stamps, controls, start, z, z_stamps, z_ids, t_stamps, t_poses, lm_ids, lm_xy)
    sr = sigma_range_m if sigma_range_m is not None else (noise_est["sigma_range_m"] if noise_est else DEFAULT_SIGMA_RANGE_M)
    sb = (
        sigma_bearing_rad
        if sigma_bearing_rad is not None
        else (noise_est["sigma_bearing_rad"] if noise_est else DEFAULT_SIGMA_BEARING_RAD)
    )
    if control_noise is not None:
        cn = [float(v) for v in control_noise]
    elif noise_est:
        cn = [noise_est["sigma_v_mps"], noise_est["sigma_omega_radps"]]
    else:
        cn = list(DEFAULT_CONTROL_NOISE)

    epoch_stamps, offsets = epochs_from_rows(z_stamps)
    config = RunConfig(
        robot_id=f"mrclam-robot{robot}",
        motion_model=Unicycle(),
        control_noise=cn,
        sensor=SensorModel(sigma_range_m=sr, sigma_bearing_rad=sb, max_range_m=MAX_RANGE_M, fov_rad=FOV_RAD),
        observations_have_ids=True,
        start_stamp_ns=start,
        initial_pose=tuple(float(v) for v in initial),
        source=f"dataset:utias-mrclam:{name}:robot{robot}",
    )
    seq = Sequence(
        **sequence_fields(config),
        control_stamps_ns=c_stamps,
        controls=controls,
        epoch_stamps_ns=epoch_stamps,
        obs_offsets=offsets,
        obs_z=z,
        obs_ids=z_ids,
        truth_stamps_ns=t_stamps,
        truth_poses=t_poses,
        true_landmark_ids=lm_ids,
        true_landmarks=lm_xy,
    )
    read = {
        f"{odo.path.name} rows": len(odo),
        f"{meas.path.name} rows": len(meas),
        "landmark detections kept": int(z.shape[0]),
        f"{(d / 'Landmark_Groundtruth.dat').name} landmarks": int(lm_ids.shape[0]),
        "header/comment lines": odo.comment_lines + meas.comment_lines,
        "CRLF lines": odo.crlf_lines + meas.crlf_lines,
    }
    if gt is not None:
        read[f"{gt.path.name} rows"] = len(gt)
    if gt is None:
        notes.append(
            f"no {gt_path.name}: no robot ground truth; the run starts at (0, 0, 0), so the estimate's frame "
            "differs from the Vicon frame of the true map (score with SE(2) alignment)"
        )
    else:
        notes.append("robot ground truth present: initial pose from Vicon, estimate in the Vicon frame")
        if t_stamps is not None and len(t_stamps) and len(c_stamps):
            short = (int(c_stamps[-1]) - int(t_stamps[-1])) * 1e-9
            if short > 1.0:  # Dataset 6's robot 1: its Vicon file ends 128 s before the odometry
                notes.append(f"the ground truth ends {short:.1f} s before the last control: that stretch has no "
                             "reference and is not scored (score pairs estimates with truth within 10 ms)")
    notes.append(
        f"commands calibrated: v' = {cal[0]:g} v, omega' = {cal[1]:g} omega {cal[2]:+g} rad/s (docs/real-data.md)"
        if cal != (1.0, 1.0, 0.0) else "commands as logged (command_calibration (1, 1, 0))"
    )
    notes.append(
        f"commands act {delay:g} s after their stamps (--command-delay; the robots lag their commands, docs/real-data.md)"
        if delay else "commands act at their logged stamps (--command-delay 0)"
    )
    if noise_est:
        notes.append("noise estimated from ground truth: " + ", ".join(f"{k}={v:.4g}" for k, v in noise_est.items()))
    else:
        notes.append(
            f"noise: sigma_range {sr:g} m, sigma_bearing {sb:g} rad, control {cn} "
            + ("(defaults; see clients/importers/mrclam.py)" if sigma_range_m is None else "(given)")
        )
    return ImportResult(
        config=config,
        sequence=seq,
        read=read,
        skipped=Counter({k: v for k, v in skipped.items() if v}),
        notes=notes,
        details={"noise_estimate": noise_est, "unknown_barcodes": sorted(set(codes[unknown].astype(int).tolist()))},
    )


def _check_measurements(meas: TextTable) -> None:
    r = meas.col("range[m]")
    b = meas.col("bearing[rad]")
    bad = np.flatnonzero((r < 0) | (np.abs(b) > math.pi))
    if bad.size:
        i = int(bad[0])
        raise DatasetFormatError(
            meas.path, int(meas.line_numbers[i]), "range >= 0 m and |bearing| <= pi rad", f"{r[i]:g} m, {b[i]:g} rad"
        )
