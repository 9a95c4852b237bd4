"""``export --rosbag2`` then ``import rosbag2`` gives back the same run; the bag opens with rosbags'
own reader (types from the bag's definitions, not ours) and with the mcap library (docs/rosbag2.md)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from _rosbag2_data import mcap_of, odometry_run
from clients.import_rosbag2_args import add_rosbag2_parser
from clients.importers.rosbag2 import import_rosbag2
from clients.rosbag2_export import Estimates, write_bag
from estimators.sequence import Sequence
from reference.keyframes import control_increments, dead_reckoning
from service.mcaplog import read_log, read_sequence, write_sequence
from service.rosbag2_log import BagTopics


def _estimates(seq: Sequence) -> Estimates:
    """Made-up but well-formed estimates (the filter itself is tested elsewhere)."""
    e = seq.n_epochs
    idx = np.minimum(seq.epoch_control_index(), seq.n_controls) - 1
    means = seq.truth_poses[np.maximum(idx, 0)] + 0.05
    covs = np.tile(np.diag([0.04, 0.09, 0.01]), (e, 1, 1))
    return Estimates(
        name="test",
        epoch_stamps_ns=seq.epoch_stamps_ns,
        epoch_means=means,
        epoch_covs=covs,
        control_stamps_ns=seq.control_stamps_ns,
        control_means=seq.truth_poses + 0.01,
        landmark_ids=seq.true_landmark_ids,
        landmarks=seq.true_landmarks + 0.1,
        landmark_covs=np.tile(np.diag([0.25, 0.16]), (seq.true_landmarks.shape[0], 1, 1)),
    )


def assert_same_run(a: Sequence, b: Sequence) -> None:
    """Same stamps, observations, ids, truth, true map exactly; controls and poses to 1e-9."""
    assert b.motion_model == "odometry"
    assert b.start_stamp_ns == a.start_stamp_ns
    np.testing.assert_array_equal(b.control_stamps_ns, a.control_stamps_ns)
    np.testing.assert_allclose(b.controls, control_increments(a), rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.initial_pose, a.initial_pose, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(b.epoch_stamps_ns, a.epoch_stamps_ns)
    np.testing.assert_array_equal(b.obs_offsets, a.obs_offsets)
    np.testing.assert_array_equal(b.obs_z, a.obs_z)
    np.testing.assert_array_equal(b.obs_ids, a.obs_ids)
    assert b.has_ids == a.has_ids
    np.testing.assert_array_equal(b.truth_stamps_ns, a.truth_stamps_ns)
    np.testing.assert_allclose(b.truth_poses, a.truth_poses, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(b.true_landmark_ids, a.true_landmark_ids)
    np.testing.assert_array_equal(b.true_landmarks, a.true_landmarks)
    assert (b.sigma_range_m, b.sigma_bearing_rad, b.max_range_m, b.fov_rad) == (
        a.sigma_range_m, a.sigma_bearing_rad, a.max_range_m, a.fov_rad)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_round_trip_gives_the_same_run(tmp_path: Path, storage: str) -> None:
    cfg, seq = odometry_run()
    counts = write_bag(tmp_path / "bag", cfg, seq, _estimates(seq), storage=storage)
    n, e = seq.n_controls, seq.n_epochs
    assert counts == {"/odom": n + 1, "/tf": n + 1 + e, "/truth": n, "/landmarks": e,
                      "/slam/pose": e, "/slam/path": 1, "/slam/landmarks": 1}
    back = import_rosbag2(tmp_path / "bag", BagTopics(truth="/truth"))
    assert_same_run(seq, back.sequence)
    np.testing.assert_allclose(back.sequence.controls, seq.controls, rtol=0, atol=1e-9)  # odometry: the controls
    np.testing.assert_allclose(back.config.control_noise, cfg.control_noise, rtol=0, atol=0)
    assert (back.config.robot_id, back.config.seed, back.config.source) == ("bagbot", 7, "test:rosbag2")
    assert dict(back.skipped) == {}
    # written again as a log, the run reads back the same
    write_sequence(tmp_path / "back.mcap", back.config, back.sequence)
    assert_same_run(seq, read_sequence(tmp_path / "back.mcap"))


def test_lone_mcap_file_reads_like_the_folder(tmp_path: Path) -> None:
    cfg, seq = odometry_run(has_ids=False)
    write_bag(tmp_path / "bag", cfg, seq, None)
    folder = import_rosbag2(tmp_path / "bag", BagTopics(truth="/truth")).sequence
    lone = import_rosbag2(mcap_of(tmp_path / "bag"), BagTopics(truth="/truth")).sequence
    assert not folder.has_ids and np.all(folder.obs_ids == -1)
    assert_same_run(seq, folder)
    assert_same_run(folder, lone)
    np.testing.assert_array_equal(folder.controls, lone.controls)


def test_a_bicycle_log_comes_back_as_its_dead_reckoning(tmp_path: Path) -> None:
    from _scenario import make_sequence
    from service.messages import Bicycle

    seq = make_sequence(n_controls=200)
    cfg = RunConfig_for(seq, Bicycle(wheelbase_m=4.0))
    write_bag(tmp_path / "bag", cfg, seq, None)
    back = import_rosbag2(tmp_path / "bag", BagTopics(truth="/truth")).sequence
    np.testing.assert_allclose(
        dead_reckoning(back.initial_pose, back.controls), dead_reckoning(seq.initial_pose, control_increments(seq)),
        rtol=0, atol=1e-9,
    )
    np.testing.assert_array_equal(back.obs_z, seq.obs_z)
    # the control noise propagated to the increments (first order), against the bicycle's analytic Jacobian:
    # d(dx, dy, dth)/d(v, g) = dt [[cos g, -v sin g], [sin g, v cos g], [sin g / L, v cos g / L]]
    v, g = seq.controls[:, 0], seq.controls[:, 1]
    dt, (sv, sg), wb = seq.dts(), seq.control_noise, 4.0
    std = np.sqrt(np.column_stack([
        (dt * np.cos(g) * sv) ** 2 + (v * dt * np.sin(g) * sg) ** 2,
        (dt * np.sin(g) * sv) ** 2 + (v * dt * np.cos(g) * sg) ** 2,
        (dt * np.sin(g) / wb * sv) ** 2 + (v * dt * np.cos(g) / wb * sg) ** 2,
    ]))
    np.testing.assert_allclose(back.control_noise, np.median(std, axis=0), rtol=1e-6)


def RunConfig_for(seq: Sequence, model):  # noqa: ANN001, ANN201, N802 - small test helper
    from service.messages import RunConfig, SensorModel

    return RunConfig(
        robot_id="bike", motion_model=model, control_noise=seq.control_noise.tolist(),
        sensor=SensorModel(sigma_range_m=seq.sigma_range_m, sigma_bearing_rad=seq.sigma_bearing_rad,
                           max_range_m=seq.max_range_m, fov_rad=seq.fov_rad),
        observations_have_ids=seq.has_ids, start_stamp_ns=seq.start_stamp_ns,
        initial_pose=tuple(seq.initial_pose.tolist()),
    )


def test_the_bag_opens_with_rosbags_and_the_mcap_library(tmp_path: Path) -> None:
    """rosbags' AnyReader builds its types from the bag's embedded definitions; every message decodes."""
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader

    cfg, seq = odometry_run()
    est = _estimates(seq)
    write_bag(tmp_path / "bag", cfg, seq, est)
    n, e = seq.n_controls, seq.n_epochs
    expected = {
        "/odom": ("nav_msgs/msg/Odometry", n + 1),
        "/tf": ("tf2_msgs/msg/TFMessage", n + 1 + e),
        "/truth": ("geometry_msgs/msg/PoseStamped", n),
        "/landmarks": ("sofastslam_msgs/msg/RangeBearingArray", e),
        "/slam/pose": ("geometry_msgs/msg/PoseWithCovarianceStamped", e),
        "/slam/path": ("nav_msgs/msg/Path", 1),
        "/slam/landmarks": ("visualization_msgs/msg/MarkerArray", 1),
    }
    with AnyReader([tmp_path / "bag"]) as reader:
        assert {t: (i.msgtype, i.msgcount) for t, i in reader.topics.items()} == expected
        last_pose = path = markers = None
        decoded = 0
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            decoded += 1
            if conn.topic == "/slam/pose":
                last_pose = msg
            elif conn.topic == "/slam/path":
                path = msg
            elif conn.topic == "/slam/landmarks":
                markers = msg
        assert decoded == sum(c for _, c in expected.values())
    p = last_pose.pose.pose.position
    assert (p.x, p.y) == (est.epoch_means[-1, 0], est.epoch_means[-1, 1])
    assert last_pose.pose.covariance[0] == 0.04 and last_pose.pose.covariance[35] == 0.01  # x and yaw variances
    assert len(path.poses) == n and path.header.frame_id == "map"
    # DELETEALL, then per landmark its 95 % ellipse (a flat cylinder) and its id (the live output's markers)
    assert len(markers.markers) == 1 + 2 * len(est.landmark_ids)
    assert {m.ns for m in markers.markers[1:]} == {"landmarks", "landmark_ids"}
    first = markers.markers[1]
    assert (first.pose.position.x, first.pose.position.y) == tuple(est.landmarks[0])
    # diameters 2 sqrt(chi2(2, 0.95) lambda) of the covariance diag(0.25, 0.16)
    assert first.scale.x == pytest.approx(2 * np.sqrt(5.991464547107979 * 0.25))
    assert first.scale.y == pytest.approx(2 * np.sqrt(5.991464547107979 * 0.16))
    with open(mcap_of(tmp_path / "bag"), "rb") as f:
        r = make_reader(f)
        header = r.get_header()
        summary = r.get_summary()
        assert header.profile == "ros2"
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        assert "sofastslam.run_config" in next(iter(r.iter_metadata())).metadata["serialized_metadata"]


def test_import_cli_through_its_parser(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg, seq = odometry_run()
    write_bag(tmp_path / "bag", cfg, seq, None)
    top = argparse.ArgumentParser()
    add_rosbag2_parser(top.add_subparsers(dest="kind"))
    out = tmp_path / "log.mcap"
    args = top.parse_args(["rosbag2", str(tmp_path / "bag"), "--odom", "/odom", "--landmarks", "/landmarks",
                           "--truth", "/truth", "-o", str(out), "--robot", "r7", "--json"])
    assert args.func(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert (summary["controls"], summary["epochs"]) == (seq.n_controls, seq.n_epochs)
    lg = read_log(out)
    assert lg.config.robot_id == "r7" and lg.config.motion_model.name == "odometry"
    assert_same_run(seq, read_sequence(out))
    with pytest.raises(SystemExit):
        top.parse_args(["rosbag2", "b", "--odom", "odom", "--landmarks", "/l", "-o", "x"])  # not a topic name


def test_export_cli_writes_a_bag_and_refuses_an_existing_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from clients.cli import main

    cfg, seq = odometry_run()
    write_sequence(tmp_path / "run.mcap", cfg, seq)
    assert main(["export", str(tmp_path / "run.mcap"), "--rosbag2", str(tmp_path / "bag"), "--estimates", "none",
                 "--storage", "sqlite3"]) == 0
    assert "/landmarks" in capsys.readouterr().out
    assert sorted(p.suffix for p in (tmp_path / "bag").iterdir()) == [".db3", ".yaml"]
    assert_same_run(seq, import_rosbag2(tmp_path / "bag", BagTopics(truth="/truth")).sequence)
    assert main(["export", str(tmp_path / "run.mcap"), "--rosbag2", str(tmp_path / "bag"), "--estimates", "none"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary folder left


_WIRED = "add_rosbag2_parser" in (Path(__file__).resolve().parents[1] / "clients" / "cmd_import.py").read_text()


@pytest.mark.skipif(not _WIRED, reason="clients/cmd_import.py does not add the rosbag2 kind yet")
def test_import_rosbag2_through_the_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from clients.cli import main

    cfg, seq = odometry_run()
    write_bag(tmp_path / "bag", cfg, seq, None)
    out = tmp_path / "log.mcap"
    assert main(["import", "rosbag2", str(tmp_path / "bag"), "--odom", "/odom", "--landmarks", "/landmarks",
                 "--truth", "/truth", "-o", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    assert_same_run(seq, read_sequence(out))
    assert main(["import", "rosbag2", str(tmp_path / "bag"), "--odom", "/nope", "--landmarks", "/landmarks",
                 "-o", str(tmp_path / "x.mcap")]) == 2
    assert "no topic /nope; expected odom on it" in capsys.readouterr().err
    assert not (tmp_path / "x.mcap").exists()


def test_a_recording_s_own_estimates_are_exported(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A log with /slam/estimate and /slam/map (as the service records them): those estimates go into the bag."""
    from rosbags.highlevel import AnyReader

    from service.mcaplog import LogWriter, messages_from_sequence
    from service.messages import SCHEMA_NAMES, MapEstimate, PoseEstimate, schema_bytes
    from service.messages_out import LandmarkEstimate

    cfg, seq = odometry_run(n_controls=40)
    rec = tmp_path / "rec.mcap"
    cov = [0.04, 0.0, 0.0, 0.0, 0.09, 0.0, 0.0, 0.0, 0.01]  # row-major, as the service records it
    with LogWriter(rec) as w:
        for msg in messages_from_sequence(cfg, seq):
            w.write(msg)
        w.add_channel("/slam/estimate", SCHEMA_NAMES[PoseEstimate], schema_bytes(PoseEstimate))
        w.add_channel("/slam/map", SCHEMA_NAMES[MapEstimate], schema_bytes(MapEstimate))
        for i, t in enumerate(seq.control_stamps_ns.tolist()):
            pe = PoseEstimate(robot_id="bagbot", stamp_ns=t, update_index=i, trigger="control", x=float(i), y=1.0, theta=0.0)
            w.write_raw("/slam/estimate", t, pe.model_dump_json().encode())
        for i, t in enumerate(seq.epoch_stamps_ns.tolist()):
            pe = PoseEstimate(robot_id="bagbot", stamp_ns=t, update_index=1000 + i, trigger="observations",
                              x=float(i), y=2.0, theta=0.1, covariance=cov, covariance_stamp_ns=t)
            w.write_raw("/slam/estimate", t, pe.model_dump_json().encode())
        lm = [LandmarkEstimate(id=100, x=3.0, y=4.0, covariance=[0.25, 0.0, 0.0, 0.16])]
        me = MapEstimate(robot_id="bagbot", stamp_ns=int(seq.epoch_stamps_ns[-1]), update_index=2000, x=0.0, y=0.0,
                         theta=0.0, covariance=cov, n_eff=50.0, particles=100, landmarks=lm)
        w.write_raw("/slam/map", int(seq.epoch_stamps_ns[-1]), me.model_dump_json().encode())
    from clients.cli import main

    assert main(["export", str(rec), "--rosbag2", str(tmp_path / "bag")]) == 0  # auto: the recording's estimates
    with AnyReader([tmp_path / "bag"]) as reader:
        poses = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages() if c.topic == "/slam/pose"]
        (path,) = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages() if c.topic == "/slam/path"]
        (marks,) = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages() if c.topic == "/slam/landmarks"]
    assert [(p.pose.pose.position.x, p.pose.pose.position.y) for p in poses] == [(float(i), 2.0) for i in range(seq.n_epochs)]
    assert poses[0].pose.covariance[7] == 0.09
    assert [p.pose.position.x for p in path.poses] == [float(i) for i in range(seq.n_controls)]
    assert [(m.ns, m.id) for m in marks.markers[1:]] == [("landmarks", 100), ("landmark_ids", 100)]
    write_sequence(tmp_path / "run.mcap", cfg, seq)  # a log without estimates
    assert main(["export", str(tmp_path / "run.mcap"), "--rosbag2", str(tmp_path / "b2"), "--estimates", "recording"]) == 2
    assert "no /slam/estimate messages; expected a service recording" in capsys.readouterr().err


def test_the_bag_decodes_with_foxglove_s_ros2_decoder(tmp_path: Path) -> None:
    """mcap-ros2-support (the MCAP project's own ros2msg parser and CDR decoder) reads every message."""
    decoder = pytest.importorskip("mcap_ros2.decoder", reason="mcap-ros2-support is not installed")
    from mcap.reader import make_reader

    cfg, seq = odometry_run()
    est = _estimates(seq)
    write_bag(tmp_path / "bag", cfg, seq, est)
    counts: dict[str, int] = {}
    odom = []
    with open(mcap_of(tmp_path / "bag"), "rb") as f:
        for _, channel, _, msg in make_reader(f, decoder_factories=[decoder.DecoderFactory()]).iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/odom":
                odom.append((msg.pose.pose.position.x, msg.pose.pose.position.y))
            elif channel.topic == "/landmarks" and counts["/landmarks"] == 1:
                z, ids = seq.epoch(0)
                assert list(msg.ranges) == z[:, 0].tolist() and list(msg.ids) == ids.tolist()
    n, e = seq.n_controls, seq.n_epochs
    assert counts == {"/odom": n + 1, "/tf": n + 1 + e, "/truth": n, "/landmarks": e,
                      "/slam/pose": e, "/slam/path": 1, "/slam/landmarks": 1}
    dr = dead_reckoning(seq.initial_pose, control_increments(seq))
    np.testing.assert_array_equal(np.array(odom), dr[:, :2])
