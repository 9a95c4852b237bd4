"""ACFR Victoria Park (Guivant & Nebot) to a sofastslam run, from RFS-SLAM's extracted detections.

Files (``shared/datasets/victoria_park/README.md``, section 1, ``leung_rfs_slam/``):
``measurements.dat`` (time, range, bearing, diameter: tree trunks from ACFR's detector),
``inputs.dat`` (time, speed, steering at 40 Hz), ``gps.dat`` (time, x, y). Time is seconds since the
first GPS sample; stamps are those seconds as exact integer nanoseconds.

Mapping:

- inputs are held until the next row: ``acfr`` controls (rear-left encoder speed, steer), row i at
  stamp t_{i+1}; the run starts at the first input (0.973 s). The estimated pose is the
  **laser's** (``estimators.models.acfr``), so detections need no sensor offset;
- detections: bearing converted from the laser's 0..pi (0 = right, pi/2 = ahead) to forward-zero,
  counter-clockwise (``bearing - pi/2``); no landmark ids (unknown association); rows sharing a
  scan time form one epoch; the trunk diameter is not carried (the schema has no signature);
- GPS: position-only ground truth (``theta = None``). By default only the fixes ACFR marked valid
  are kept (the stamps listed in ``acfr_ascii/GPS.txt``, when that folder is next to
  ``leung_rfs_slam/``); the others jump and drop out.

Frames: the estimate's frame **is gps.dat's frame**, ``(x, y) = R(-33 deg) [Lo_m + 67, La_m + 39]``
(RFS-SLAM's rotation of ACFR's local GPS metres, ``acfr_mat/aa3_gpsx.txt``), so the GPS is written
unchanged. To put the run in it, the initial pose (the laser at the first input) is the SE(2)
transform that best fits (least squares, rotation + translation) the dead-reckoned laser positions
to the valid GPS fixes of the first ``align_s`` seconds (default 30 s: 90 fixes over the first 41 m).
The GPS antenna's offset from the laser is unknown; it is part of the fit's residual.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from estimators.models import acfr
from estimators.sequence import Sequence
from service.mcaplog import sequence_fields
from service.messages import Acfr, RunConfig, SensorModel

from .common import DatasetFormatError, ImportResult, epochs_from_rows, read_table, require_nondecreasing, zero_order_hold

__all__ = [
    "DEFAULT_SIGMA_RANGE_M",
    "DEFAULT_SIGMA_BEARING_RAD",
    "DEFAULT_CONTROL_NOISE",
    "import_victoria",
    "find_files",
    "fit_se2",
]

log = logging.getLogger(__name__)

#: Default noise (std), from RFS-SLAM's Victoria Park configuration (cfg/fastslam_VictoriaPark.xml):
#: var(speed) 0.2 and var(steer) 0.025 per input; var(range) 0.025 m^2 and var(bearing) 2.5e-5 rad^2,
#: which it uses with a measurement-noise inflation factor of 75 (std 1.37 m and 0.043 rad). The
#: sensor sigmas here sit between the raw and the inflated values (a 600 s check: 1.0 m / 0.03 rad
#: gave 272 landmarks and 1.33 m GPS RMSE, 0.5 m / 0.02 rad 358 landmarks and 1.49 m).
DEFAULT_SIGMA_RANGE_M = 1.0
DEFAULT_SIGMA_BEARING_RAD = 0.03
DEFAULT_CONTROL_NOISE = (math.sqrt(0.2), math.sqrt(0.025))  # (speed [m/s], steer [rad]) per 25 ms input
MAX_RANGE_M = 80.0  # detections reach 75.3 m
FOV_RAD = math.pi  # SICK LMS at 180 degrees
ALIGN_S = 30.0


def find_files(directory: str | Path) -> tuple[Path, Path | None]:
    """The ``leung_rfs_slam`` folder (``directory`` itself or its child) and ``acfr_ascii/GPS.txt`` if any."""
    d = Path(directory)
    if not d.is_dir():
        raise DatasetFormatError(d, None, "a Victoria Park folder (with leung_rfs_slam/ or its .dat files)", "no such folder")
    rfs = d / "leung_rfs_slam" if (d / "leung_rfs_slam").is_dir() else d
    for name in ("measurements.dat", "inputs.dat", "gps.dat"):
        if not (rfs / name).is_file():
            raise DatasetFormatError(rfs / name, None, "RFS-SLAM's Victoria Park files measurements.dat, inputs.dat, gps.dat", "missing")
    valid = None
    for cand in (rfs.parent / "acfr_ascii" / "GPS.txt", rfs / "acfr_ascii" / "GPS.txt"):
        if cand.is_file():
            valid = cand
            break
    return rfs, valid


def fit_se2(a: NDArray[np.float64], b: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
    """Least-squares rotation angle and translation with ``R a + t ~= b`` (points (n, 2))."""
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    h = (a - ma).T @ (b - mb)
    ang = math.atan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
    c, s = math.cos(ang), math.sin(ang)
    rot = np.array([[c, -s], [s, c]])
    return ang, mb - rot @ ma


def _dead_reckoning(stamps: NDArray[np.int64], controls: NDArray[np.float64], start: int, params: dict[str, float]) -> NDArray[np.float64]:
    """Laser poses from (0, 0, 0) after each control (the model is SE(2)-equivariant: compose increments)."""
    dts = np.diff(np.concatenate(([start], stamps))).astype(np.float64) * 1e-9
    inc = acfr(np.zeros((stamps.shape[0], 3)), controls, dts, params)
    theta = np.concatenate(([0.0], np.cumsum(inc[:, 2])))
    c, s = np.cos(theta[:-1]), np.sin(theta[:-1])
    dxy = np.column_stack([c * inc[:, 0] - s * inc[:, 1], s * inc[:, 0] + c * inc[:, 1]])
    xy = np.vstack([np.zeros((1, 2)), np.cumsum(dxy, axis=0)])
    return np.column_stack([xy, theta])


def import_victoria(
    directory: str | Path,
    *,
    gps: str = "valid",
    align_s: float = ALIGN_S,
    sigma_range_m: float | None = None,
    sigma_bearing_rad: float | None = None,
    control_noise: tuple[float, float] | None = None,
    max_range_m: float | None = None,
    duration_s: float | None = None,
) -> ImportResult:
    """Import Victoria Park from ``directory`` (the dataset folder or its ``leung_rfs_slam/``).

    ``gps``: ``"valid"`` keeps the fixes listed in ``acfr_ascii/GPS.txt`` (all of them if that file is
    absent, with a note), ``"all"`` keeps every row. ``max_range_m`` drops farther detections.
    ``duration_s`` keeps only the first seconds of the run.
    """
    if gps not in ("valid", "all"):
        raise ValueError(f"gps: expected 'valid' or 'all', got {gps!r}")
    rfs, valid_path = find_files(directory)
    meas = read_table(rfs / "measurements.dat", ("time[s]", "range[m]", "bearing[rad]", "diameter[m]"))
    require_nondecreasing(meas)
    inp = read_table(rfs / "inputs.dat", ("time[s]", "speed[m/s]", "steering[rad]"))
    require_nondecreasing(inp)
    gp = read_table(rfs / "gps.dat", ("time[s]", "x[m]", "y[m]"))
    require_nondecreasing(gp)
    assert meas.stamps_ns is not None and inp.stamps_ns is not None and gp.stamps_ns is not None
    r = meas.col("range[m]")
    b_laser = meas.col("bearing[rad]")
    bad = np.flatnonzero((r < 0) | (b_laser < 0) | (b_laser > math.pi))
    if bad.size:
        i = int(bad[0])
        raise DatasetFormatError(
            meas.path, int(meas.line_numbers[i]), "range >= 0 m and a laser bearing in [0, pi] rad (0 = right)",
            f"{r[i]:g} m, {b_laser[i]:g} rad",
        )
    skipped: Counter[str] = Counter()
    notes: list[str] = []

    start = int(inp.stamps_ns[0])
    c_stamps, controls, zero_rows, last_rows = zero_order_hold(inp.stamps_ns, inp.values[:, 1:3])
    skipped["input rows with a repeated stamp (hold no time)"] += zero_rows
    skipped["last input row (nothing follows it)"] += last_rows

    z_all = np.column_stack([r, b_laser - math.pi / 2])
    keep = meas.stamps_ns >= start
    skipped["detections before the first input"] += int(np.count_nonzero(~keep))
    if max_range_m is not None:
        far = keep & (r > max_range_m)
        skipped[f"detections beyond {max_range_m:g} m"] += int(np.count_nonzero(far))
        keep &= ~far
    z_stamps, z = meas.stamps_ns[keep], z_all[keep]

    g_keep = gp.stamps_ns >= start
    if gps == "valid" and valid_path is not None:
        v = read_table(valid_path, ("time[s]", "GPSLat[m]", "GPSLon[m]"))
        assert v.stamps_ns is not None
        listed = np.isin(gp.stamps_ns, v.stamps_ns)
        missing = np.flatnonzero(~np.isin(v.stamps_ns, gp.stamps_ns))
        if missing.size:
            i = int(missing[0])
            raise DatasetFormatError(
                valid_path, int(v.line_numbers[i]), "a valid-fix time that is also in gps.dat (same time base)",
                f"{v.stamps_ns[i] * 1e-9:.3f} s",
            )
        skipped[f"GPS fixes not valid in {valid_path.parent.name}/{valid_path.name}"] += int(np.count_nonzero(g_keep & ~listed))
        g_keep &= listed
    elif gps == "valid":
        notes.append("acfr_ascii/GPS.txt not found: every gps.dat row is used as ground truth (it has jumps)")
    skipped["GPS fixes before the first input"] += int(np.count_nonzero(gp.stamps_ns < start))
    g_stamps = gp.stamps_ns[g_keep]
    g_xy = gp.values[g_keep][:, 1:3]

    if duration_s is not None:
        end = start + int(round(duration_s * 1e9))
        skipped["inputs after --duration"] += int(np.count_nonzero(c_stamps > end))
        skipped["detections after --duration"] += int(np.count_nonzero(z_stamps > end))
        ck, zk, gk = c_stamps <= end, z_stamps <= end, g_stamps <= end
        c_stamps, controls, z_stamps, z, g_stamps, g_xy = c_stamps[ck], controls[ck], z_stamps[zk], z[zk], g_stamps[gk], g_xy[gk]

    model = Acfr()
    params = {k: float(v) for k, v in model.model_dump().items() if k != "name"}
    dr = _dead_reckoning(c_stamps, controls, start, params)
    sel = g_stamps <= start + int(round(align_s * 1e9))
    if np.count_nonzero(sel) < 3:
        raise DatasetFormatError(gp.path, None, f"at least 3 GPS fixes in the first {align_s:g} s to place the run in the GPS frame", f"{int(np.count_nonzero(sel))}")
    t_dr = np.concatenate(([start], c_stamps)).astype(np.float64)
    a = np.column_stack([np.interp(g_stamps[sel], t_dr, dr[:, 0]), np.interp(g_stamps[sel], t_dr, dr[:, 1])])
    ang, trans = fit_se2(a, g_xy[sel])
    c, s = math.cos(ang), math.sin(ang)
    resid = np.hypot(*((a @ np.array([[c, s], [-s, c]])) + trans - g_xy[sel]).T)
    initial = (float(trans[0]), float(trans[1]), float(ang))
    notes.append(
        "frame: gps.dat's, (x, y) = R(-33 deg) [Lo_m + 67, La_m + 39]; GPS written unchanged; initial laser pose "
        f"({initial[0]:.3f}, {initial[1]:.3f}, {math.degrees(initial[2]):.2f} deg) fitted to {int(sel.sum())} GPS fixes "
        f"of the first {align_s:g} s (rms {math.sqrt(float(np.mean(resid**2))):.2f} m)"
    )

    sr = sigma_range_m if sigma_range_m is not None else DEFAULT_SIGMA_RANGE_M
    sb = sigma_bearing_rad if sigma_bearing_rad is not None else DEFAULT_SIGMA_BEARING_RAD
    cn = [float(x) for x in (control_noise if control_noise is not None else DEFAULT_CONTROL_NOISE)]
    mr = float(max_range_m) if max_range_m is not None else MAX_RANGE_M
    epoch_stamps, offsets = epochs_from_rows(z_stamps)
    config = RunConfig(
        robot_id="victoria-park",
        motion_model=model,
        control_noise=cn,
        sensor=SensorModel(sigma_range_m=sr, sigma_bearing_rad=sb, max_range_m=mr, fov_rad=FOV_RAD),
        observations_have_ids=False,
        start_stamp_ns=start,
        initial_pose=initial,
        source="dataset:victoria-park:leung_rfs_slam",
    )
    truth = np.column_stack([g_xy, np.full(g_xy.shape[0], np.nan)])
    seq = Sequence(
        **sequence_fields(config),
        control_stamps_ns=c_stamps,
        controls=controls,
        epoch_stamps_ns=epoch_stamps,
        obs_offsets=offsets,
        obs_z=z,
        obs_ids=np.full(z.shape[0], -1, dtype=np.int64),
        truth_stamps_ns=g_stamps,
        truth_poses=truth,
    )
    read = {
        "measurements.dat rows": len(meas),
        "inputs.dat rows": len(inp),
        "gps.dat rows": len(gp),
        "scans (distinct detection times)": int(np.unique(meas.stamps_ns).shape[0]),
        "detections kept": int(z.shape[0]),
        "GPS fixes kept": int(g_stamps.shape[0]),
    }
    notes.append(f"noise: sigma_range {sr:g} m, sigma_bearing {sb:g} rad, control {[round(x, 4) for x in cn]} (speed m/s, steer rad)")
    notes.append("trunk diameters (4th column) are not carried: the observation schema has no signature field")
    return ImportResult(
        config=config,
        sequence=seq,
        read=read,
        skipped=Counter({k: v for k, v in skipped.items() if v}),
        notes=notes,
        details={"align_rms_m": math.sqrt(float(np.mean(resid**2))), "align_fixes": int(sel.sum())},
    )
