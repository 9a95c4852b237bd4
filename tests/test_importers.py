"""Dataset importers on excerpts of the real files (tests/data, see its README).

The expected counts come from the excerpts themselves (counted with awk, independently of the
importers): e.g. Robot1_Measurement.dat holds 29 rows, 12 of them barcode 14 (robot 2).
"""

from __future__ import annotations

import argparse
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from clients.cli import main
from clients.importers import DatasetFormatError, import_gtsam_graph, import_mrclam, import_victoria, write_result
from clients.importers import common as common_mod
from clients.importers.common import stamp_ns
from estimators.models import unicycle
from service.mcaplog import read_log, read_sequence, sequence_from_log

DATA = Path(__file__).parent / "data"
MRCLAM = DATA / "mrclam"
VICTORIA = DATA / "victoria"
GTSAM = DATA / "gtsam"


def _no_leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


# ----------------------------------------------------------------------------------------------
# common


def test_stamps_are_exact_nanoseconds() -> None:
    assert stamp_ns("1248272272.841", "f", 1) == 1_248_272_272_841_000_000
    assert stamp_ns("0.973", "f", 1) == 973_000_000
    assert stamp_ns("12", "f", 1) == 12_000_000_000
    assert stamp_ns("1.0000000005", "f", 1) == 1_000_000_001  # rounds the 10th decimal
    assert stamp_ns("1.5e0", "f", 1) == 1_500_000_000
    with pytest.raises(DatasetFormatError, match="f:7: expected a finite, non-negative time"):
        stamp_ns("-1.0", "f", 7)
    with pytest.raises(DatasetFormatError, match="f:3: expected a time in seconds"):
        stamp_ns("abc", "f", 3)


# ----------------------------------------------------------------------------------------------
# MRCLAM


def test_mrclam_counts_ids_units_stamps() -> None:
    r = import_mrclam(MRCLAM, 1, command_delay_s=0.0)
    seq, cfg = r.sequence, r.config
    # 400 odometry rows, distinct stamps: 399 controls, row i's command at row i+1's stamp.
    assert seq.n_controls == 399
    assert seq.start_stamp_ns == 1_248_272_272_841_000_000
    assert seq.control_stamps_ns[0] == 1_248_272_272_852_000_000
    np.testing.assert_allclose(seq.controls[0], [0.074, 0.229])
    assert seq.control_stamps_ns[-1] == 1_248_272_285_274_000_000
    assert np.all(np.diff(seq.control_stamps_ns) > 0)
    # 29 measurement rows: 12 robot sightings (barcode 14), 3 x barcode 18 (subject 11), 14 x barcode 90 (subject 16).
    assert seq.n_observations == 17
    assert sorted(set(seq.obs_ids.tolist())) == [11, 16]
    assert int(np.sum(seq.obs_ids == 16)) == 14 and int(np.sum(seq.obs_ids == 11)) == 3
    assert seq.n_epochs == 14  # distinct stamps among the kept rows; shared stamps form one epoch
    z, ids = seq.epoch(0)
    assert seq.epoch_stamps_ns[0] == 1_248_272_276_038_000_000
    np.testing.assert_allclose(z, [[2.148, 0.025]])  # metres, radians as in the file
    assert ids.tolist() == [16]
    assert r.skipped["robot-to-robot sightings"] == 12
    assert cfg.motion_model.name == "unicycle" and cfg.observations_have_ids
    assert cfg.source == "dataset:utias-mrclam:mrclam:robot1"
    # The Vicon map: 15 landmarks, ids = subjects 6..20.
    assert seq.true_landmark_ids.tolist() == list(range(6, 21))
    np.testing.assert_allclose(seq.true_landmarks[0], [5.70928255, 4.96404466])
    # No Robot1_Groundtruth.dat here: no truth, run starts at the origin, and the summary says so.
    assert seq.truth_poses is None
    np.testing.assert_array_equal(seq.initial_pose, [0.0, 0.0, 0.0])
    assert any("no Robot1_Groundtruth.dat" in n for n in r.notes)


def test_mrclam_command_delay_shifts_every_command_exactly(tmp_path: Path) -> None:
    """The default delay (robots move ~0.22 s after their commands, docs/real-data.md) moves the
    commands and the start by exactly that many nanoseconds; observations keep their stamps."""
    from clients.importers.mrclam import DEFAULT_COMMAND_DELAY_S

    raw = import_mrclam(MRCLAM, 1, command_delay_s=0.0).sequence
    d = import_mrclam(MRCLAM, 1).sequence
    shift = round(DEFAULT_COMMAND_DELAY_S * 1e9)
    assert shift == 220_000_000
    assert d.start_stamp_ns == raw.start_stamp_ns + shift
    np.testing.assert_array_equal(d.control_stamps_ns, raw.control_stamps_ns + shift)
    np.testing.assert_array_equal(d.controls, raw.controls)
    kept = raw.epoch_stamps_ns >= d.start_stamp_ns  # detections before the delayed start are left out
    np.testing.assert_array_equal(d.epoch_stamps_ns, raw.epoch_stamps_ns[kept])
    e = import_mrclam(MRCLAM, 1, command_delay_s=0.5).sequence
    assert e.start_stamp_ns == raw.start_stamp_ns + 500_000_000
    with pytest.raises(ValueError, match=r"--command-delay: expected seconds in \[0, 2\]"):
        import_mrclam(MRCLAM, 1, command_delay_s=-0.1)
    out = tmp_path / "d.mcap"
    assert main(["import", "mrclam", str(MRCLAM), "--robot", "1", "--command-delay", "0", "-o", str(out)]) == 0
    assert sequence_from_log(read_log(out)).start_stamp_ns == raw.start_stamp_ns
    with pytest.raises((SystemExit, argparse.ArgumentError), match="seconds >= 0|2"):
        main(["import", "mrclam", str(MRCLAM), "--robot", "1", "--command-delay", "-1", "-o", str(out)])


def test_mrclam_crlf_and_comment_headers(tmp_path: Path) -> None:
    """The originals have CRLF endings and 4 '#' lines; an LF copy without headers gives the same run."""
    for name in ("Robot1_Odometry.dat", "Robot1_Measurement.dat"):
        raw = (MRCLAM / name).read_bytes()
        assert raw.count(b"\r\n") == raw.count(b"\n")  # every line is CRLF
        assert raw.startswith(b"# UTIAS")
    r = import_mrclam(MRCLAM, 1)
    assert r.read["CRLF lines"] == 404 + 33 and r.read["header/comment lines"] == 8
    lf = tmp_path / "lf"
    lf.mkdir()
    for p in MRCLAM.iterdir():
        lines = [ln for ln in p.read_bytes().replace(b"\r\n", b"\n").split(b"\n") if not ln.startswith(b"#")]
        (lf / p.name).write_bytes(b"\n".join(lines))
    r2 = import_mrclam(lf, 1)
    for a in ("control_stamps_ns", "controls", "epoch_stamps_ns", "obs_offsets", "obs_z", "obs_ids", "true_landmarks"):
        np.testing.assert_array_equal(getattr(r.sequence, a), getattr(r2.sequence, a))
    assert r2.read["CRLF lines"] == 0 and r2.read["header/comment lines"] == 0


def test_mrclam_spurious_barcode_43_and_robot_sightings_dropped() -> None:
    r = import_mrclam(MRCLAM, 3, command_delay_s=0.0)
    # 18 rows: 2 x barcode 43 (in no Barcodes.dat), 1 x 45 (subject 18), 15 x 63 (subject 20).
    assert r.skipped["unknown barcodes (43)"] == 2
    assert r.details["unknown_barcodes"] == [43]
    assert r.sequence.n_observations == 16
    assert sorted(set(r.sequence.obs_ids.tolist())) == [18, 20]
    assert "robot-to-robot sightings" not in r.skipped
    assert any("unknown barcodes (43): 2" in line for line in r.summary_lines())


def test_mrclam_repeated_odometry_stamp_holds_no_time(tmp_path: Path) -> None:
    d = tmp_path / "ds"
    shutil.copytree(MRCLAM, d)
    p = d / "Robot1_Odometry.dat"
    lines = p.read_bytes().split(b"\r\n")
    lines.insert(10, lines[9].replace(b"0.229", b"9.999"))  # a second row at row 9's stamp
    p.write_bytes(b"\r\n".join(lines))
    r = import_mrclam(d, 1)
    assert r.skipped["odometry rows with a repeated stamp (hold no time)"] == 1
    assert r.sequence.n_controls == 399
    assert not np.any(r.sequence.controls[:, 1] == 9.999)  # the zero-length row never acts


def test_mrclam_swap_truth_and_duration() -> None:
    r = import_mrclam(MRCLAM, 1, swap_truth=((11, 17),), duration_s=5.0)
    ids, xy = r.sequence.true_landmark_ids.tolist(), r.sequence.true_landmarks
    np.testing.assert_allclose(xy[ids.index(11)], [0.03596156, -2.84396626])
    np.testing.assert_allclose(xy[ids.index(17)], [3.15071999, 2.38294871])
    end = r.sequence.start_stamp_ns + 5_000_000_000
    assert r.sequence.control_stamps_ns[-1] <= end and r.sequence.epoch_stamps_ns[-1] <= end
    assert r.skipped["controls after --duration"] > 0
    with pytest.raises(ValueError, match="swap-truth 3,17"):
        import_mrclam(MRCLAM, 1, swap_truth=((3, 17),))


def _synthetic_mrclam(folder: Path, sigma_v: float, sigma_w: float, sigma_r: float, sigma_b: float) -> None:
    """A 120 s run with Vicon truth: commands perturbed by known noise give the true path."""
    rng = np.random.default_rng(4)
    shutil.copy(MRCLAM / "Barcodes.dat", folder)
    shutil.copy(MRCLAM / "Landmark_Groundtruth.dat", folder)
    lm = np.loadtxt(MRCLAM / "Landmark_Groundtruth.dat")
    barcode_of = {int(s): int(b) for s, b in np.loadtxt(MRCLAM / "Barcodes.dat")}
    t0 = 1_000.0
    t = t0 + np.arange(0, 120.0, 0.02)
    v = 0.2 + 0.05 * np.sin(0.3 * (t - t0))
    w = 0.4 * np.sin(0.11 * (t - t0))
    pose = np.array([2.0, 0.0, 0.3])
    truth = [np.r_[t0 - 1.0, pose], np.r_[t[0], pose]]
    meas = []
    for i in range(1, t.size):
        dt = t[i] - t[i - 1]
        u = np.array([v[i - 1], w[i - 1]]) + rng.normal(size=2) * [sigma_v, sigma_w]
        pose = unicycle(pose, u, dt)
        truth.append(np.r_[t[i], pose])
        if i % 10 == 0:
            d = lm[:, 1:3] - pose[:2]
            r = np.hypot(d[:, 0], d[:, 1])
            b = np.arctan2(d[:, 1], d[:, 0]) - pose[2]
            b = (b + np.pi) % (2 * np.pi) - np.pi
            for j in np.flatnonzero((r > 1) & (r < 6) & (np.abs(b) < 0.6)):
                meas.append((t[i], barcode_of[int(lm[j, 0])], r[j] + sigma_r * rng.normal(), b[j] + sigma_b * rng.normal()))
    (folder / "Robot1_Odometry.dat").write_text("".join(f"{a:.3f} {b:.6f} {c:.6f}\n" for a, b, c in zip(t, v, w)))
    (folder / "Robot1_Groundtruth.dat").write_text("".join(f"{a:.3f} {x:.6f} {y:.6f} {th:.6f}\n" for a, x, y, th in truth))
    (folder / "Robot1_Measurement.dat").write_text("".join(f"{a:.3f} {c} {r:.5f} {b:.5f}\n" for a, c, r, b in meas))


def test_mrclam_ground_truth_and_estimate_noise(tmp_path: Path) -> None:
    _synthetic_mrclam(tmp_path, sigma_v=0.05, sigma_w=0.1, sigma_r=0.1, sigma_b=0.02)
    r = import_mrclam(tmp_path, 1, estimate_noise_from_truth=True, command_delay_s=0.0)  # synthetic: no delay
    seq = r.sequence
    assert seq.truth_poses is not None and seq.truth_stamps_ns[0] == seq.start_stamp_ns
    assert r.skipped["ground-truth rows before the run starts"] == 1
    np.testing.assert_allclose(seq.initial_pose, [2.0, 0.0, 0.3])  # Vicon pose at the first odometry stamp
    est = r.details["noise_estimate"]
    assert est["sigma_range_m"] == pytest.approx(0.1, rel=0.2)
    assert est["sigma_bearing_rad"] == pytest.approx(0.02, rel=0.2)
    assert est["sigma_v_mps"] == pytest.approx(0.05, rel=0.3)
    assert est["sigma_omega_radps"] == pytest.approx(0.1, rel=0.3)
    assert r.config.sensor.sigma_range_m == est["sigma_range_m"]
    assert r.config.control_noise == [est["sigma_v_mps"], est["sigma_omega_radps"]]
    # explicit sigmas win over the estimate
    r2 = import_mrclam(tmp_path, 1, estimate_noise_from_truth=True, sigma_range_m=0.3, command_delay_s=0.0)
    assert r2.config.sensor.sigma_range_m == 0.3


def test_mrclam_estimate_noise_needs_ground_truth() -> None:
    with pytest.raises(DatasetFormatError, match=r"Robot1_Groundtruth\.dat: expected a robot ground-truth file"):
        import_mrclam(MRCLAM, 1, estimate_noise_from_truth=True)


@pytest.mark.parametrize(
    ("name", "line_no", "replacement", "expected"),
    [
        ("Robot1_Measurement.dat", 7, b"1248272277.773 \t  14 \t  3.309", r"Robot1_Measurement\.dat:7: expected 4 whitespace-separated numbers \(time\[s\] barcode# range\[m\] bearing\[rad\]\)"),
        ("Robot1_Odometry.dat", 20, b"1248272273.100 \t  0.074 \t  fast", r"Robot1_Odometry\.dat:20: expected 3 whitespace-separated numbers"),
        ("Robot1_Odometry.dat", 30, b"1248272200.000 \t  0.074 \t  0.229", r"Robot1_Odometry\.dat:30: expected non-decreasing time \(previous row, line 29"),
        ("Robot1_Measurement.dat", 9, b"1248272278.000 \t  90 \t  -2.0 \t  0.024", r"Robot1_Measurement\.dat:9: expected range >= 0 m"),
        ("Robot1_Measurement.dat", 9, b"1248272278.000 \t  90 \t  nan \t  0.024", r"Robot1_Measurement\.dat:9: expected finite numbers"),
        ("Barcodes.dat", 6, b"  2 \t   5 ", r"Barcodes\.dat:6: expected each barcode once"),
        ("Landmark_Groundtruth.dat", 5, b"  6.5 \t 5.7 \t 4.9 \t 0.0 \t 0.0 ", r"Landmark_Groundtruth\.dat:5: expected an integer landmark subject#"),
    ],
)
def test_mrclam_malformed_files_name_file_line_and_expectation(
    tmp_path: Path, name: str, line_no: int, replacement: bytes, expected: str
) -> None:
    d = tmp_path / "ds"
    shutil.copytree(MRCLAM, d)
    lines = (d / name).read_bytes().split(b"\r\n")
    lines[line_no - 1] = replacement
    (d / name).write_bytes(b"\r\n".join(lines))
    with pytest.raises(DatasetFormatError, match=expected) as info:
        import_mrclam(d, 1)
    assert info.value.line == line_no and info.value.path.name == name
    # The CLI reports the same error and leaves no output (nor a temporary file) behind.
    out = tmp_path / "out"
    out.mkdir()
    assert main(["import", "mrclam", str(d), "--robot", "1", "-o", str(out / "r1.mcap")]) == 2
    assert _no_leftovers(out) == []


def test_mrclam_missing_file() -> None:
    with pytest.raises(DatasetFormatError, match=r"Robot5_Odometry\.dat: expected a file with 3 whitespace-separated"):
        import_mrclam(MRCLAM, 5)


def test_mrclam_cli_writes_log_and_prints_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "r1.mcap"
    assert main(["import", "mrclam", str(MRCLAM), "--robot", "1", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "robot-to-robot sightings: 12" in text and "observations 17" in text
    lg = read_log(out)
    seq = sequence_from_log(lg)
    assert seq.n_controls == 399 and seq.n_observations == 17 and seq.has_ids
    assert lg.true_map is not None and len(lg.true_map.landmarks) == 15
    assert lg.config is not None and lg.config.source.startswith("dataset:utias-mrclam")
    assert _no_leftovers(tmp_path) == ["r1.mcap"]


# ----------------------------------------------------------------------------------------------
# Victoria Park


def test_victoria_counts_units_stamps_and_no_ids() -> None:
    r = import_victoria(VICTORIA)
    seq, cfg = r.sequence, r.config
    assert seq.start_stamp_ns == 973_000_000  # the first input
    assert seq.n_controls == 361  # 362 inputs at 40 Hz
    assert seq.control_stamps_ns[0] == 998_000_000
    assert np.all(np.diff(seq.control_stamps_ns) == 25_000_000)
    np.testing.assert_allclose(seq.controls[0], [0.0, -0.0035])  # row 0 acts over (0.973, 0.998]
    # 382 detections in 43 scans; the scan at 0.852 s (8 detections) precedes the first input.
    assert r.skipped["detections before the first input"] == 8
    assert seq.n_observations == 374 and seq.n_epochs == 42
    assert seq.epoch_stamps_ns[:2].tolist() == [1_066_000_000, 1_279_000_000]
    assert not seq.has_ids and not cfg.observations_have_ids and np.all(seq.obs_ids == -1)
    assert cfg.motion_model.name == "acfr"
    assert seq.motion_params == {"wheelbase_m": 2.83, "encoder_offset_m": 0.76, "laser_forward_m": 0.95, "laser_lateral_m": 0.5}
    assert r.read["scans (distinct detection times)"] == 43


def test_victoria_bearing_offset_to_forward_zero_ccw() -> None:
    """Laser bearings run 0..pi with pi/2 straight ahead; the log's are forward-zero, CCW positive."""
    raw = np.loadtxt(VICTORIA / "leung_rfs_slam" / "measurements.dat")
    raw = raw[raw[:, 0] >= 0.973]
    r = import_victoria(VICTORIA)
    np.testing.assert_allclose(r.sequence.obs_z[:, 0], raw[:, 1])
    np.testing.assert_allclose(r.sequence.obs_z[:, 1], raw[:, 2] - math.pi / 2)
    # Left of the vehicle (laser bearing > pi/2) is positive; everything lies within the laser's half-plane.
    assert np.all(np.abs(r.sequence.obs_z[:, 1]) <= math.pi / 2)
    assert np.all((r.sequence.obs_z[:, 1] > 0) == (raw[:, 2] > math.pi / 2))


def test_victoria_gps_position_only_truth_in_the_estimate_frame(tmp_path: Path) -> None:
    r = import_victoria(VICTORIA)
    seq = r.sequence
    # 46 gps.dat rows; 44 listed valid in acfr_ascii/GPS.txt (CRLF); the fix at 0 s precedes the first input.
    assert seq.truth_stamps_ns.shape[0] == 43
    assert r.skipped["GPS fixes not valid in acfr_ascii/GPS.txt"] == 2
    assert np.all(np.isnan(seq.truth_poses[:, 2]))
    raw = np.loadtxt(VICTORIA / "leung_rfs_slam" / "gps.dat")
    np.testing.assert_allclose(seq.truth_poses[0, :2], raw[1, 1:])  # written unchanged (gps.dat's frame)
    # The initial laser pose is fitted to the first fixes: near the first fix, heading a few degrees.
    assert np.hypot(*(seq.initial_pose[:2] - raw[0, 1:])) < 1.0
    assert abs(math.degrees(seq.initial_pose[2])) < 10.0
    assert any("R(-33 deg)" in n for n in r.notes)
    out = tmp_path / "vp.mcap"
    write_result(r, out)
    lg = read_log(out)
    assert all(t.theta is None for t in lg.truth) and len(lg.truth) == 43
    assert not read_sequence(out).has_ids
    r_all = import_victoria(VICTORIA, gps="all")
    assert r_all.sequence.truth_stamps_ns.shape[0] == 45


def test_victoria_accepts_the_rfs_folder_itself_and_max_range() -> None:
    r = import_victoria(VICTORIA / "leung_rfs_slam")  # finds ../acfr_ascii/GPS.txt
    assert r.sequence.truth_stamps_ns.shape[0] == 43
    r2 = import_victoria(VICTORIA, max_range_m=20.0)
    assert np.all(r2.sequence.obs_z[:, 0] <= 20.0)
    assert r2.skipped["detections beyond 20 m"] == int(np.sum(r.sequence.obs_z[:, 0] > 20.0)) > 0


@pytest.mark.parametrize(
    ("name", "line_no", "replacement", "expected"),
    [
        ("measurements.dat", 12, "     1.066   10.0    3.5    0.2", r"measurements\.dat:12: expected range >= 0 m and a laser bearing in \[0, pi\]"),
        ("measurements.dat", 12, "     1.066   10.0    1.5", r"measurements\.dat:12: expected 4 whitespace-separated numbers"),
        ("inputs.dat", 40, "     0.001      0.000    -0.0042", r"inputs\.dat:40: expected non-decreasing time"),
        ("gps.dat", 3, "     1.201     -2.057     x", r"gps\.dat:3: expected 3 whitespace-separated numbers"),
    ],
)
def test_victoria_malformed(tmp_path: Path, name: str, line_no: int, replacement: str, expected: str) -> None:
    d = tmp_path / "vp"
    shutil.copytree(VICTORIA, d)
    p = d / "leung_rfs_slam" / name
    lines = p.read_text().split("\n")
    lines[line_no - 1] = replacement
    p.write_text("\n".join(lines))
    with pytest.raises(DatasetFormatError, match=expected):
        import_victoria(d)
    out = tmp_path / "out"
    out.mkdir()
    assert main(["import", "victoria", str(d), "-o", str(out / "vp.mcap")]) == 2
    assert _no_leftovers(out) == []


# ----------------------------------------------------------------------------------------------
# GTSAM load2D graphs


def test_gtsam_example_graph_edge2_br() -> None:
    r = import_gtsam_graph(GTSAM / "example.graph")
    seq, cfg = r.sequence, r.config
    assert seq.n_controls == 94 and seq.n_observations == 422 and seq.n_epochs == 95
    assert np.unique(seq.obs_ids).size == 24
    assert cfg.motion_model.name == "odometry" and seq.has_ids
    np.testing.assert_allclose(seq.controls[0], [0.717448855412, 0.179994080198, 0.13818539933])
    np.testing.assert_array_equal(seq.control_stamps_ns[:3], [1_000_000_000, 2_000_000_000, 3_000_000_000])
    # BR i l bearing range sb sr: first line "BR 0 144 0.185182458717 9.13212526936 0.0349 0.1"
    assert seq.epoch_stamps_ns[0] == 0
    z, ids = seq.epoch(0)
    assert ids[0] == 144
    np.testing.assert_allclose(z[0], [9.13212526936, 0.185182458717])
    assert cfg.sensor.sigma_range_m == pytest.approx(0.1) and cfg.sensor.sigma_bearing_rad == pytest.approx(0.0349)
    assert cfg.control_noise == [1.0, 1.0, 1.0]  # EDGE2 covariance (TORO order) is the identity here
    np.testing.assert_allclose(seq.initial_pose, [-0.13824042322, 0.342115061624, -0.21557075232])  # VERTEX2 0
    assert r.skipped["VERTEX lines beyond the first pose's (initial guesses, unused)"] == 94


def test_gtsam_victoria_odometry_landmark() -> None:
    r = import_gtsam_graph(GTSAM / "victoria_park_head.txt")
    seq, cfg = r.sequence, r.config
    assert seq.n_controls == 172 and seq.n_observations == 128
    assert np.unique(seq.obs_ids).size == 20 and seq.n_epochs == 110
    # "LANDMARK 4 5 11.5387 -3.2007 0.4 0 0.4": pose 4 is the 5th pose of the chain (stamp 4 s)
    assert seq.epoch_stamps_ns[0] == 4_000_000_000
    z, ids = seq.epoch(0)
    assert ids.tolist() == [5]
    np.testing.assert_allclose(z[0], [math.hypot(11.5387, -3.2007), math.atan2(-3.2007, 11.5387)])
    assert cfg.sensor.sigma_range_m == pytest.approx(math.sqrt(0.4))
    assert cfg.sensor.sigma_bearing_rad == pytest.approx(math.sqrt(0.04))
    np.testing.assert_allclose(cfg.control_noise, [0.01, 0.002, 0.002])
    assert r.details["pose_ids"][-1] == 192


def test_gtsam_loop_closure_edges_are_skipped(tmp_path: Path) -> None:
    p = tmp_path / "g.txt"
    p.write_text(
        "# a comment\n"
        "ODOMETRY 0 1 1 0 0 0.01 0 0 0.01 0 0.01\n"
        "ODOMETRY 1 2 1 0 0.5 0.01 0 0 0.01 0 0.01\n"
        "ODOMETRY 2 0 1 0 0 0.01 0 0 0.01 0 0.01\n"  # back to the start: a loop closure
        "LANDMARK 2 7 3 4 0.4 0 0.4\n"
        "LANDMARK 9 7 3 4 0.4 0 0.4\n"  # pose 9 is not on the chain
    )
    r = import_gtsam_graph(p, dt_s=0.5)
    assert r.sequence.n_controls == 2 and r.sequence.n_observations == 1
    assert r.skipped["odometry edges off the chain (loop closures; not expressible as controls)"] == 1
    assert r.skipped["observations from poses off the odometry chain"] == 1
    assert r.sequence.epoch_stamps_ns.tolist() == [1_000_000_000]


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("ODOMETRY 0 1 1 0 0 0.01 0 0 0.01 0 0.01\nPOSE 1 2 3\n", r"g\.txt:2: expected a line starting with one of VERTEX2"),
        ("ODOMETRY 0 1 1 0 0 0.01 0 0 0.01 0\n", r"g\.txt:1: expected 12 fields: ODOMETRY i j dx dy dtheta c11"),
        ("ODOMETRY 0 1.5 1 0 0 0.01 0 0 0.01 0 0.01\n", r"g\.txt:1: expected a non-negative integer pose id j"),
        ("ODOMETRY 0 1 1 0 0 0.01 0 0 0.01 0 0.01\nBR 1 3 0.1 -2 0.01 0.1\n", r"g\.txt:2: expected range >= 0"),
        ("LANDMARK 0 3 1 1 0.4 0 0.4\n", r"g\.txt: expected at least one odometry line"),
    ],
)
def test_gtsam_malformed(tmp_path: Path, text: str, expected: str) -> None:
    p = tmp_path / "g.txt"
    p.write_text(text)
    with pytest.raises(DatasetFormatError, match=expected):
        import_gtsam_graph(p)
    assert main(["import", "gtsam-graph", str(p), "-o", str(tmp_path / "g.mcap")]) == 2
    assert _no_leftovers(tmp_path) == ["g.txt"]


# ----------------------------------------------------------------------------------------------
# atomic output


def test_failed_write_leaves_no_partial_output(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    r = import_gtsam_graph(GTSAM / "example.graph")
    out = tmp_path / "g.mcap"
    out.write_bytes(b"previous content")

    def broken(path, config, seq):  # noqa: ANN001, ANN202
        Path(path).write_bytes(b"half a log")
        raise OSError("disk full")

    monkeypatch.setattr(common_mod, "write_sequence", broken)
    with pytest.raises(OSError, match="disk full"):
        write_result(r, out)
    assert out.read_bytes() == b"previous content"
    assert _no_leftovers(tmp_path) == ["g.mcap"]
    monkeypatch.undo()
    write_result(r, out)
    assert read_sequence(out).n_observations == 422
