"""ROS 2 over rmw_zenoh, end to end: a ROS 2 robot (tests/_ros2_robot.py: rosbags CDR and rmw_zenoh's
key and attachment layout, none of the service's ROS 2 code) publishes a short run of the paper's world
over a real Zenoh session to ``sofastslam serve``'s app with the ``--ros2`` extra.

- the service's estimate equals (1e-9) the same data sent through the JSON path (increments taken by
  gtsam's Pose2.between, not by the service's code) to a twin robot of the same config and seed;
- the ROS 2 outputs (PoseWithCovarianceStamped, Path, MarkerArray, /tf) decode with rosbags to the
  pose of ``GET /v1/robots/{id}/pose`` and the map of ``GET .../map``;
- malformed CDR, a wrong type hash, a wrong type, an unknown topic, a bad attachment: each rejected
  and counted by reason (the robot's status, ``GET /v1/ingest``), and the stream goes on.
"""

from __future__ import annotations

import argparse
import math
import threading
import time

import gtsam
import numpy as np
import pytest
from fastapi.testclient import TestClient

from _ros2_robot import Ros2Robot, robot_typestore, short_world
from clients.publish import open_client_session
from clients.serve_ros2 import add_ros2_arguments, ros2_extras_from_args
from service.api import create_app
from service.options import SessionOptions
from service.zenoh_config import free_endpoint
from service_helpers import api_config, wait_for

COLD = 300.0  # a cold numba compile on a busy machine
N_CONTROLS = 120
SENSOR = ("sigma_range_m", "sigma_bearing_rad", "max_range_m", "fov_rad")


def _twin_messages(world, seed: int) -> list[tuple[str, bytes]]:
    """The same run as JSON messages of the JSON path (robot ``twin``), increments by gtsam."""
    from service.messages import Control, Observation, Observations, Odometry, RunConfig, SensorModel

    cfg = RunConfig(robot_id="twin", motion_model=Odometry(), control_noise=[0.05, 0.05, math.radians(1.0)],
                    sensor=SensorModel(**{k: getattr(world, k) for k in SENSOR}), start_stamp_ns=world.odom_stamps[0],
                    particles=20, seed=seed, source="ros2")
    out = [("config", cfg.to_json())]
    items = [(s, 0, k) for k, s in enumerate(world.odom_stamps) if k > 0] + [(s, 1, e) for e, s in enumerate(world.epoch_stamps)]
    for stamp, kind, i in sorted(items):
        if kind == 0:
            a, b = (gtsam.Pose2(*map(float, world.odom_poses[j])) for j in (i - 1, i))
            d = a.between(b)
            out.append(("control", Control(stamp_ns=stamp, seq=i + 1, u=[d.x(), d.y(), d.theta()]).to_json()))
        else:
            z, ids = world.epochs[i]
            obs = [Observation(range_m=float(r), bearing_rad=float(br), landmark_id=int(j)) for (r, br), j in zip(z, ids)]
            out.append(("observations", Observations(stamp_ns=stamp, seq=i + 1, observations=obs).to_json()))
    return out


@pytest.fixture
def served(tmp_path, monkeypatch):
    """The app with the ROS 2 extra from ``serve``'s flags, a robot session connected to it, and a collector."""
    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    world = short_world(N_CONTROLS)
    mapfile = tmp_path / "ros2.toml"
    sensor = "\n".join(f"{k} = {getattr(world, k)!r}" for k in SENSOR)
    mapfile.write_text(f'domain = 0\n[robots.ros]\nnamespace = "/ros"\nparticles = 20\nseed = 11\n'
                       f'[robots.ros.sensor]\n{sensor}\n')
    parser = argparse.ArgumentParser()
    add_ros2_arguments(parser)
    args = parser.parse_args(["--ros2", "--ros2-map", str(mapfile)])
    extras = ros2_extras_from_args(args)
    assert len(extras) == 1
    ep = free_endpoint()
    config = api_config(tmp_path, zenoh_listen=(ep,), session_options=SessionOptions(map_period_s=0.05))
    app = create_app(config, extras=extras)
    with TestClient(app) as client, open_client_session([ep]) as zs:
        got: dict[str, list[bytes]] = {}
        lock = threading.Lock()

        def collect(sample):
            with lock:
                got.setdefault(str(sample.key_expr).split("/")[-2], []).append(sample.payload.to_bytes())

        sub = zs.declare_subscriber("0/**", collect)
        tokens = zs.liveliness().get("@ros2_lv/0/**")
        time.sleep(0.3)  # routes from the service's subscribers reach this session
        yield world, client, zs, got, lock, [str(r.ok.key_expr) for r in tokens if r.ok is not None]
        sub.undeclare()


def _wait_done(client, robot: str, controls: int, observations: int) -> dict:
    def done():
        r = client.get(f"/v1/robots/{robot}/status")
        if r.status_code != 200:
            return None
        s = r.json()
        return s if s["controls_processed"] == controls and s["observations_processed"] == observations and s["pending"] == 0 else None

    return wait_for(done, COLD, f"{robot}: every input processed")


def test_ros2_robot_estimate_equals_the_json_path_and_outputs_decode_to_the_pose(served):
    world, client, zs, got, lock, tokens = served
    robot = Ros2Robot(zs, "/ros")
    n = robot.play(world)
    assert n == len(world.odom_stamps) + len(world.epochs)
    services = client.app.state.services
    for kind, data in _twin_messages(world, seed=11):
        services.live.ingest.handle(f"sofastslam/robots/twin/{kind}", data)
    n_obs = len(world.epochs)
    ros = _wait_done(client, "ros", N_CONTROLS, n_obs)
    _wait_done(client, "twin", N_CONTROLS, n_obs)
    assert ros["rejected"] == {} and ros["dropped"] == {} and ros["seq_gaps"] == {}

    pose = client.get("/v1/robots/ros/pose").json()
    twin = client.get("/v1/robots/twin/pose").json()
    for k in ("x", "y", "theta"):
        assert pose[k] == pytest.approx(twin[k], abs=1e-9)
    # (the pose's covariance is of the last full estimate, taken on a wall-clock period: compare the maps')
    def final_map(rid: str):
        mm = client.get(f"/v1/robots/{rid}/map").json()
        return mm if mm["update_index"] == pose["update_index"] else None

    m, mt = wait_for(lambda: final_map("ros"), 30.0, "ros's final map"), wait_for(lambda: final_map("twin"), 30.0, "twin's")
    np.testing.assert_allclose([m["x"], m["y"], m["theta"]], [mt["x"], mt["y"], mt["theta"]], atol=1e-9)
    np.testing.assert_allclose(m["covariance"], mt["covariance"], atol=1e-9)
    np.testing.assert_allclose([lm["covariance"] for lm in m["landmarks"]],
                               [lm["covariance"] for lm in mt["landmarks"]], atol=1e-9)
    assert [lm["id"] for lm in m["landmarks"]] == [lm["id"] for lm in mt["landmarks"]] and m["landmarks"]
    np.testing.assert_allclose([[lm["x"], lm["y"]] for lm in m["landmarks"]],
                               [[lm["x"], lm["y"]] for lm in mt["landmarks"]], atol=1e-9)

    # the ROS 2 outputs, decoded by rosbags: the last pose is GET .../pose
    ts = robot_typestore()
    def last_pose():
        with lock:
            raw = list(got.get("geometry_msgs::msg::dds_::PoseWithCovarianceStamped_", []))
        if not raw:
            return None
        msg = ts.deserialize_cdr(raw[-1], "geometry_msgs/msg/PoseWithCovarianceStamped")
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        return msg if stamp == pose["stamp_ns"] else None

    msg = wait_for(last_pose, 30.0, "the ROS 2 pose of the last update")
    q = msg.pose.pose.orientation
    assert msg.header.frame_id == "map"
    assert msg.pose.pose.position.x == pytest.approx(pose["x"], abs=1e-12)
    assert msg.pose.pose.position.y == pytest.approx(pose["y"], abs=1e-12)
    assert math.atan2(2 * q.w * q.z, 1 - 2 * q.z * q.z) == pytest.approx(pose["theta"], abs=1e-12)
    cov = np.asarray(msg.pose.covariance).reshape(6, 6)
    np.testing.assert_allclose(cov[np.ix_((0, 1, 5), (0, 1, 5))], np.reshape(pose["covariance"], (3, 3)), atol=1e-15)

    with lock:
        tf_raw = list(got.get("tf2_msgs::msg::dds_::TFMessage_", []))
    # map -> ros/odom composed with the robot's last odometry pose gives the estimate
    tf = ts.deserialize_cdr(tf_raw[-1], "tf2_msgs/msg/TFMessage").transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id) == ("map", "ros/odom")
    yaw = 2 * math.atan2(tf.transform.rotation.z, tf.transform.rotation.w)
    est = gtsam.Pose2(tf.transform.translation.x, tf.transform.translation.y, yaw).compose(
        gtsam.Pose2(*map(float, world.odom_poses[-1])))
    assert (est.x(), est.y()) == pytest.approx((pose["x"], pose["y"]), abs=1e-9)
    assert math.remainder(est.theta() - pose["theta"], 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    # the last landmark markers and path are GET .../map and the trajectory's path
    def last_of(dds: str, typename: str):
        with lock:
            raw = list(got.get(dds, []))
        for r in reversed(raw):
            msg = ts.deserialize_cdr(r, typename)
            if msg_stamp(msg) == m["stamp_ns"]:
                return msg
        return None

    def msg_stamp(msg):
        h = msg.header if hasattr(msg, "header") else msg.markers[0].header
        return h.stamp.sec * 1_000_000_000 + h.stamp.nanosec

    ma = wait_for(lambda: last_of("visualization_msgs::msg::dds_::MarkerArray_", "visualization_msgs/msg/MarkerArray"),
                  30.0, "the markers of the last map")
    assert ma.markers[0].action == 3  # DELETEALL first
    ellipses = {mk.id: mk for mk in ma.markers if mk.ns == "landmarks"}
    assert sorted(ellipses) == sorted(lm["id"] for lm in m["landmarks"])
    for lm in m["landmarks"]:
        mk = ellipses[lm["id"]]
        assert (mk.pose.position.x, mk.pose.position.y) == pytest.approx((lm["x"], lm["y"]), abs=1e-12)
        lam = np.linalg.eigvalsh(np.reshape(lm["covariance"], (2, 2)))
        assert mk.scale.x == pytest.approx(max(2 * math.sqrt(5.991464547107979 * lam[1]), 1e-3), rel=1e-9)
        assert mk.scale.y == pytest.approx(max(2 * math.sqrt(5.991464547107979 * max(lam[0], 0.0)), 1e-3), rel=1e-9)
    path = wait_for(lambda: last_of("nav_msgs::msg::dds_::Path_", "nav_msgs/msg/Path"), 30.0, "the path of the last map")
    traj = client.get("/v1/robots/ros/trajectory").json()
    assert path.header.frame_id == "map" and len(path.poses) == len(traj["path"]) > 0
    np.testing.assert_allclose([[p.pose.position.x, p.pose.position.y] for p in path.poses],
                               [p[:2] for p in traj["path"]], atol=1e-12)
    assert [msg_stamp(p) for p in path.poses] == traj["path_stamps_ns"]

    # discovery: the node, its subscriptions and its publishers have rmw_zenoh liveliness tokens
    assert any("/NN/%/%/sofastslam" in t for t in tokens)
    assert any("/MS/%/%/sofastslam/%ros%odom/nav_msgs::msg::dds_::Odometry_/" in t for t in tokens)
    tokens_now = [str(r.ok.key_expr) for r in zs.liveliness().get("@ros2_lv/0/**") if r.ok is not None]
    assert any("/MP/%/%/sofastslam/%tf/tf2_msgs::msg::dds_::TFMessage_/RIHS01_e369d0f0" in t for t in tokens_now)
    assert any("/MP/%/%/sofastslam/%ros%slam%pose/" in t for t in tokens_now)


def test_ros2_bad_samples_are_counted_by_reason_and_the_stream_goes_on(served):
    world, client, zs, _got, _lock, _tokens = served
    robot = Ros2Robot(zs, "/ros")
    odom_key = robot.key("odom", "nav_msgs/msg/Odometry")
    good = robot.odometry(world.odom_stamps[0], 0.0, 0.0, 0.0)
    robot.put_raw(odom_key, good)  # the reference; the robot's session starts
    wait_for(lambda: client.get("/v1/robots/ros/status").status_code == 200 or None, COLD, "the ros session")
    bad_hash = odom_key.rsplit("/", 1)[0] + "/RIHS01_" + "0" * 64
    robot.put_raw(odom_key, good[:-7])                                    # ros2_malformed_cdr
    robot.put_raw(odom_key, b"\x00\x01\x00\x00" + b"\xff" * 40)          # ros2_malformed_cdr
    robot.put_raw(bad_hash, good)                                         # ros2_type_hash
    robot.put_raw(robot.key("odom", "geometry_msgs/msg/PoseStamped"), good)  # ros2_wrong_type
    robot.put_raw(robot.key("scan", "nav_msgs/msg/Odometry"), good)       # ros2_unknown_topic (in the namespace)
    robot.put_raw(odom_key, good, attachment=b"\x01\x02\x03")            # ros2_bad_attachment
    other = Ros2Robot(zs, "/stranger")
    robot.put_raw(robot.key("odom", "nav_msgs/msg/Odometry").replace("0/ros/", "0/ros/x/"), good)  # unknown, in ns
    other.put_raw(other.key("odom", "nav_msgs/msg/Odometry"), good)      # not subscribed: never reaches the service
    # the stream goes on: one good increment
    robot.put_raw(odom_key, robot.odometry(world.odom_stamps[1], 0.1, 0.0, 0.0))

    def settled():
        s = client.get("/v1/robots/ros/status").json()
        return s if s["controls_processed"] == 1 and sum(s["rejected"].values()) == 7 else None

    s = wait_for(settled, COLD, "the good increment and 7 rejections")
    assert s["rejected"] == {"ros2_malformed_cdr": 2, "ros2_type_hash": 1, "ros2_wrong_type": 1,
                             "ros2_unknown_topic": 2, "ros2_bad_attachment": 1}
    pose = client.get("/v1/robots/ros/pose").json()
    assert pose["controls_processed"] == 1
    ingest = client.get("/v1/ingest").json()
    assert ingest["other"].get("ros2:odometry_reference") == 1
    acc = ingest["accounting"]
    assert acc["handled"] == sum(v for k, v in acc.items() if k != "handled")
    assert acc["handled"] == 1 + 1 + 7 + 1  # reference, config, rejections, the increment
