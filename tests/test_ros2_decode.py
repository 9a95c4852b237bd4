"""The ROS 2 decoder through its Python API (``Ros2Ingest.handle``): each ROS 2 input becomes the JSON
message the JSON path would get, and every bad sample is counted once by reason; the ``--ros2`` flags."""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest
import zenoh.ext as zext

from _ros2_robot import T0_NS, Ros2Robot
from clients.serve_ros2 import add_ros2_arguments, ros2_extras_from_args, ros2_mapping_from_args
from service.ingest import LiveService
from service.options import SessionOptions
from service.ros2_ingest import Ros2Ingest, body_increment
from service.ros2_mapping import MappingError, load_mapping
from service.zenoh_config import free_endpoint, make_config
from service_helpers import wait_for

COLD = 300.0


class _NoSession:
    """Stands in for a Zenoh session when only keys and payloads are built (no publishing)."""


def _att(seq: int) -> bytes:
    return zext.z_serialize((zext.Int64(seq), zext.Int64(0), bytes(16))).to_bytes()


@pytest.fixture
def live():
    svc = LiveService(make_config(listen=[free_endpoint()]), None, SessionOptions(map_period_s=0.05, publish=False))
    try:
        yield svc
    finally:
        svc.close()


def _status(svc, rid):
    s = svc.manager.get(rid)
    return None if s is None else s.status()


def test_twist_truth_and_landmarks_become_the_json_messages(live):
    mapping = load_mapping(None, robots={"tw": {"twist": "cmd_vel", "truth": "truth", "truth_type": "pose",
                                                "observations_have_ids": False, "seed": 1, "particles": 5}})
    dec = Ros2Ingest(live.ingest, mapping)
    r = Ros2Robot(_NoSession(), "/tw")
    T = r.ts.types
    hdr = r._header
    twist = T["geometry_msgs/msg/TwistStamped"](header=hdr(T0_NS + 10**8, "tw/base_link"), twist=T["geometry_msgs/msg/Twist"](
        linear=T["geometry_msgs/msg/Vector3"](x=1.5, y=0.0, z=0.0), angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.25)))
    pose = T["geometry_msgs/msg/PoseStamped"](header=hdr(T0_NS + 10**8, "map"), pose=T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=2.0, y=-1.0, z=0.0),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(0.35), w=math.cos(0.35))))
    ser = r.ts.serialize_cdr
    assert dec.handle(r.key("cmd_vel", "geometry_msgs/msg/TwistStamped"), bytes(ser(twist, "geometry_msgs/msg/TwistStamped")), _att(1))
    assert dec.handle(r.key("truth", "geometry_msgs/msg/PoseStamped"), bytes(ser(pose, "geometry_msgs/msg/PoseStamped")), _att(1))
    z = np.array([[3.0, 0.5], [4.0, -0.25]])
    assert dec.handle(r.key("landmarks", "sofastslam_msgs/msg/RangeBearingArray"),
                      r.landmarks(T0_NS + 10**8, z, np.array([-1, -1])), _att(1))
    st = wait_for(lambda: (s := _status(live, "tw")) is not None and s.observations_processed == 1 and s.pending == 0 and s,
                  COLD, "the tw session")
    assert (st.controls_processed, st.observations_processed, st.truth_received) == (1, 1, 1)
    sess = live.manager.get("tw")
    assert sess.config.motion_model.name == "unicycle" and sess.config.start_stamp_ns == T0_NS + 10**8
    assert sess.config.observations_have_ids is False and sess.config.source == "ros2"
    assert st.rejected == {}


def test_odometry_increments_duplicates_order_and_bad_samples(live):
    mapping = load_mapping(None, robots={"od": {"seed": 2, "particles": 5}})
    dec = Ros2Ingest(live.ingest, mapping)
    r = Ros2Robot(_NoSession(), "/od")
    key = r.key("odom", "nav_msgs/msg/Odometry")
    poses = [(1.0, 2.0, 0.3), (1.5, 2.2, 0.4), (1.9, 2.6, 0.6), (2.0, 3.0, 0.9)]
    msgs = [r.odometry(T0_NS + k * 10**8, *p) for k, p in enumerate(poses)]
    assert dec.handle(key, msgs[0], _att(1))       # the reference
    assert dec.handle(key, msgs[1], _att(2))       # increment 0 -> 1
    dec.handle(key, msgs[1], _att(2))              # a duplicate: the same control again, dropped downstream
    assert not dec.handle(key, msgs[0], _att(1))   # older seq: rejected
    assert dec.handle(key, msgs[2], _att(4))       # a gap of one (seq 3 lost): counted downstream
    bad_stamp = r.odometry(T0_NS, 0.0, 0.0, 0.0)
    msg = r.ts.deserialize_cdr(bad_stamp, "nav_msgs/msg/Odometry")
    msg.header.stamp.nanosec = 1_000_000_000
    assert not dec.handle(key, bytes(r.ts.serialize_cdr(msg, "nav_msgs/msg/Odometry")), _att(5))  # ros2_bad_stamp
    assert not dec.handle(key, r.odometry(T0_NS + 3 * 10**8, float("nan"), 0.0, 0.0), _att(6))   # non_finite
    msg = r.ts.deserialize_cdr(r.odometry(T0_NS + 3 * 10**8, 2.0, 3.0, 0.9), "nav_msgs/msg/Odometry")
    msg.pose.pose.orientation.z = msg.pose.pose.orientation.w = 0.0  # the zero quaternion: no heading
    assert not dec.handle(key, bytes(r.ts.serialize_cdr(msg, "nav_msgs/msg/Odometry")), _att(6))  # ros2_bad_orientation
    big = live.manager.options.max_payload_bytes + 1
    assert not dec.handle(key, b"\x00\x01\x00\x00" + bytes(big), _att(7))                          # too_large
    lm_key = r.key("landmarks", "sofastslam_msgs/msg/RangeBearingArray")
    C = r.ts.types["sofastslam_msgs/msg/RangeBearingArray"]
    uneven = C(header=r._header(T0_NS + 2 * 10**8, "od/base_link"), ranges=np.array([1.0, 2.0]),
               bearings=np.array([0.1]), ids=np.zeros(0, dtype=np.int64), covariances=np.zeros(0))
    assert not dec.handle(lm_key, bytes(r.ts.serialize_cdr(uneven, "sofastslam_msgs/msg/RangeBearingArray")), _att(1))
    assert dec.handle(key, msgs[3], _att(8))
    st = wait_for(lambda: (s := _status(live, "od")) is not None and s.controls_processed == 3 and s.pending == 0 and s,
                  COLD, "three increments")
    assert st.rejected == {"ros2_odometry_out_of_order": 1, "ros2_bad_stamp": 1, "non_finite": 1, "too_large": 1,
                           "ros2_shape": 1, "ros2_bad_orientation": 1}
    assert st.dropped == {"duplicate": 1}
    assert st.seq_gaps.get("control", 0) >= 1
    # the increments the session got are the poses' body-frame differences
    inc = body_increment(poses[0], poses[1])
    d = (poses[1][0] - poses[0][0], poses[1][1] - poses[0][1])
    assert math.hypot(*inc[:2]) == pytest.approx(math.hypot(*d), abs=1e-12) and inc[2] == pytest.approx(0.1, abs=1e-12)
    assert dec.odom_pose_at("od", T0_NS + 10**8 + 5)[0] == pytest.approx(1.5)
    assert dec.odom_pose_at("od", T0_NS - 1) is None
    acc = live.accounting()
    assert acc["handled"] == sum(v for k, v in acc.items() if k != "handled")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="serve")
    add_ros2_arguments(p)
    return p


def test_flags_off_by_default_and_robots_from_flags_or_a_file(tmp_path, monkeypatch):
    monkeypatch.delenv("SOFASTSLAM_ROS2", raising=False)
    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    assert ros2_extras_from_args(_parser().parse_args([])) == []
    with pytest.raises(ValueError, match="no robot mapped"):
        ros2_extras_from_args(_parser().parse_args(["--ros2"]))
    m = ros2_mapping_from_args(_parser().parse_args(["--ros2", "--ros2-domain", "7", "--ros2-robot", "a",
                                                     "--ros2-robot", "b:/fleet/b2"]))
    assert m.domain == 7 and m.namespace("a") == "a" and m.namespace("b") == "fleet/b2"
    assert m.frames("a") == ("map", "a/odom", "a/base_link")
    f = tmp_path / "m.toml"
    f.write_text('domain = 4\n[robots.r1]\ntwist = "cmd_vel"\ncontrol_noise = [0.2, 0.1]\n[robots.r1.outputs]\ntf = ""\n')
    monkeypatch.setenv("ROS_DOMAIN_ID", "9")
    m = ros2_mapping_from_args(_parser().parse_args(["--ros2", "--ros2-map", str(f)]))
    assert m.domain == 9 and m.robots["r1"].motion_model == "unicycle" and m.robots["r1"].outputs.tf == ""
    assert len(ros2_extras_from_args(_parser().parse_args(["--ros2", "--ros2-map", str(f)]))) == 1
    f.write_text('[robots.r1]\nodometry = "odom"\ncontrol_noise = [0.2, 0.1]\n')
    with pytest.raises(ValueError, match="control_noise: expected 3"):
        ros2_mapping_from_args(_parser().parse_args(["--ros2", "--ros2-map", str(f)]))
    f.write_text('[robots.r1]\nodom = "x"\n')
    with pytest.raises(MappingError, match=r"robots\.r1\.odom: Extra inputs"):
        load_mapping(f)
    f.write_text("domain = \n")
    with pytest.raises(MappingError, match="not valid TOML"):
        load_mapping(f)
    monkeypatch.setenv("ROS_DOMAIN_ID", "x")
    with pytest.raises(ValueError, match="ROS_DOMAIN_ID"):
        ros2_mapping_from_args(_parser().parse_args(["--ros2", "--ros2-robot", "a"]))


def test_ros2_flag_errors_name_the_flag_in_one_line(monkeypatch):
    monkeypatch.delenv("SOFASTSLAM_ROS2", raising=False)
    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    with pytest.raises(ValueError, match=r"^--ros2-robot, --ros2-domain given without --ros2; expected --ros2"):
        ros2_extras_from_args(_parser().parse_args(["--ros2-robot", "r1", "--ros2-domain", "3"]))
    with pytest.raises(ValueError) as err:
        ros2_mapping_from_args(_parser().parse_args(["--ros2", "--ros2-robot", "bad id!"]))
    text = str(err.value)
    assert text.startswith("--ros2-robot bad id!: robots.bad id!: a robot id must match")
    assert "\n" not in text and "pydantic" not in text
    with pytest.raises(ValueError, match=r"^--ros2-domain/--ros2-distro \(or ROS_DOMAIN_ID\): .*domain: Input should be less"):
        ros2_mapping_from_args(_parser().parse_args(["--ros2", "--ros2-domain", "300", "--ros2-robot", "a"]))
