"""ROS 2 types and rmw_zenoh layout: RIHS01 hashes, DDS names, keys, liveliness tokens, attachments.

The expected hashes are those rmw_zenoh nodes publish for the standard Jazzy types (seen in
``ros2 topic info -v`` output and in other rmw_zenoh clients' sources); the service computes its
own (``service.ros2_types.type_hash``) from the type definitions.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import zenoh
import zenoh.ext as zext

from service import ros2_graph as g
from service import ros2_types as rt

PUBLISHED_JAZZY = {
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "nav_msgs/msg/Odometry": "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "geometry_msgs/msg/TwistStamped": "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64",
    "geometry_msgs/msg/PoseStamped": "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
    "geometry_msgs/msg/PoseWithCovarianceStamped":
        "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e",
    "nav_msgs/msg/Path": "RIHS01_1957a5bb3cee5da65c4e52e52b65a93df227efce4c20f8458b36e73066ca334b",
    "visualization_msgs/msg/MarkerArray": "RIHS01_86cb8800b6fb05b5eff1abd7a56f62a5641d3ae9a1c29e78e67e704f1d067dcf",
    "tf2_msgs/msg/TFMessage": "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
}


@pytest.mark.parametrize("typename", sorted(PUBLISHED_JAZZY))
def test_computed_hash_equals_the_published_one(typename):
    assert rt.type_hash(typename) == PUBLISHED_JAZZY[typename]


def test_every_service_type_has_a_hash_and_the_interface_type_is_computed_from_its_msg_file(tmp_path, monkeypatch):
    hashes = rt.type_hashes()
    assert set(hashes) == set(rt.SERVICE_TYPES)
    assert all(re.fullmatch(r"RIHS01_[0-9a-f]{64}", h) for h in hashes.values())
    ours = hashes[rt.RANGE_BEARING_ARRAY]
    # a changed field list gives another hash; comments and constants do not count (REP 2011)
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    text = (rt.INTERFACE_DIR / "msg" / "RangeBearingArray.msg").read_text()
    for variant, same in ((text + "\n# another comment\nint32 OTHER_CONSTANT = 3\n", True),
                          (text.replace("int64[] ids", "int32[] ids"), False)):
        ts = get_typestore(Stores.ROS2_JAZZY)
        ts.register(get_types_from_msg(variant, rt.RANGE_BEARING_ARRAY))
        assert (ts.hash_rihs01(rt.RANGE_BEARING_ARRAY) == ours) is same


def test_interface_package_is_a_ros2_package():
    root = rt.INTERFACE_DIR
    pkg = (root / "package.xml").read_text()
    cmake = (root / "CMakeLists.txt").read_text()
    assert "<name>sofastslam_msgs</name>" in pkg and "rosidl_interface_packages" in pkg
    assert "rosidl_generate_interfaces" in cmake and '"msg/RangeBearingArray.msg"' in cmake
    fields = rt.msg_class(rt.RANGE_BEARING_ARRAY).__dataclass_fields__
    assert [f for f in fields if not f.isupper() and not f.startswith("__")] == [
        "header", "ranges", "bearings", "ids", "covariances"]


def test_dds_names_round_trip_and_bad_names_are_refused():
    assert rt.dds_type_name("nav_msgs/msg/Odometry") == "nav_msgs::msg::dds_::Odometry_"
    assert rt.ros_type_name("sofastslam_msgs::msg::dds_::RangeBearingArray_") == rt.RANGE_BEARING_ARRAY
    for bad in ("nav_msgs/Odometry", "a//b"):
        with pytest.raises(rt.Ros2TypeError, match="package/msg/Type"):
            rt.dds_type_name(bad)
    with pytest.raises(rt.Ros2TypeError, match="dds_"):
        rt.ros_type_name("nav_msgs::msg::Odometry")
    with pytest.raises(rt.Ros2TypeError, match="unknown ROS 2 type"):
        rt.type_hash("nav_msgs/msg/Nope")
    with pytest.raises(rt.Ros2TypeError, match="unknown ROS 2 distribution"):
        rt.typestore("rolling-ridley")


def test_cdr_round_trip_and_malformed_bytes_are_one_error():
    C = rt.msg_class(rt.RANGE_BEARING_ARRAY)
    H, T = rt.msg_class("std_msgs/msg/Header"), rt.msg_class("builtin_interfaces/msg/Time")
    m = C(header=H(stamp=T(sec=3, nanosec=4), frame_id="base_link"), ranges=np.array([1.5, 2.5]),
          bearings=np.array([0.1, -0.2]), ids=np.array([7, -1], dtype=np.int64), covariances=np.zeros(0))
    b = rt.serialize(m, rt.RANGE_BEARING_ARRAY)
    back = rt.deserialize(b, rt.RANGE_BEARING_ARRAY)
    assert back.header.frame_id == "base_link" and back.ids.tolist() == [7, -1]
    np.testing.assert_array_equal(back.ranges, [1.5, 2.5])
    for bad in (b[:-5], b"", b"\x07\x07\x00\x00" + b[4:], b + bytes(8), b[:4] + b"\xff" * 40):
        with pytest.raises(rt.Ros2TypeError, match="RangeBearingArray"):
            rt.deserialize(bad, rt.RANGE_BEARING_ARRAY)


def test_topic_keys_parse_and_build():
    h = PUBLISHED_JAZZY["nav_msgs/msg/Odometry"]
    key = g.topic_key(3, "/robot1/odom", "nav_msgs/msg/Odometry", h)
    assert key == f"3/robot1/odom/nav_msgs::msg::dds_::Odometry_/{h}"
    tk = g.parse_topic_key(key)
    assert (tk.domain, tk.topic, tk.typename, tk.type_hash) == (3, "robot1/odom", "nav_msgs/msg/Odometry", h)
    for bad in ("x/odom/nav_msgs::msg::dds_::Odometry_/h", "0/nav_msgs::msg::dds_::Odometry_/h", "0/odom/Odometry/h"):
        with pytest.raises(ValueError, match="expected"):
            g.parse_topic_key(bad)


def test_liveliness_tokens_have_rmw_zenohs_layout():
    # a token rmw_zenoh (Jazzy) declared for ros2 run tf2_ros static_transform_publisher
    real = ("@ros2_lv/87/35014fbe89d585c32f08f47d73e62323/0/11/MP/%/%/static_transform_publisher_QjRTOJWJVsBx8onc/"
            "%tf_static/tf2_msgs::msg::dds_::TFMessage_/RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe8"
            "5d020f087/:1:,1:,:,:,,")
    ours = g.entity_token("MP", 87, "35014fbe89d585c32f08f47d73e62323", 0, 11, "", "static_transform_publisher_QjRTOJWJVsBx8onc",
                          "/tf_static", "tf2_msgs/msg/TFMessage", rt.type_hash("tf2_msgs/msg/TFMessage"),
                          g.TRANSIENT_LOCAL_DEPTH_1_QOS)
    assert ours == real
    assert g.node_token(0, "abc", 0, "/robot1", "sofastslam") == "@ros2_lv/0/abc/0/0/NN/%/%robot1/sofastslam"
    assert g.entity_token("MS", 0, "abc", 0, 2, "", "n", "robot1/odom", "nav_msgs/msg/Odometry", "RIHS01_x").endswith(
        "/MS/%/%/n/%robot1%odom/nav_msgs::msg::dds_::Odometry_/RIHS01_x/::,:,:,:,,")
    with pytest.raises(ValueError, match="MP"):
        g.entity_token("SS", 0, "a", 0, 1, "", "n", "t", "nav_msgs/msg/Odometry", "h")


def test_attachments_both_layouts_and_bad_ones():
    gid = bytes(range(16))
    new = g.encode_attachment(42, 1_700_000_000_123, gid)
    assert len(new) == 33
    assert g.decode_attachment(new) == g.Attachment(42, 1_700_000_000_123, gid)
    assert g.decode_attachment(zenoh.ZBytes(new)).sequence_number == 42
    jazzy = zext.z_serialize(("sequence_number", zext.Int64(7), "source_timestamp", zext.Int64(9),
                              "source_gid", gid)).to_bytes()
    assert len(jazzy) == 77
    assert g.decode_attachment(jazzy) == g.Attachment(7, 9, gid)
    for bad in (None, b"", b"\x01\x02\x03", new[:-1], new + b"\x00", jazzy[:-3], jazzy.replace(b"source_gid", b"source_xyz")):
        with pytest.raises(g.AttachmentError, match="expected"):
            g.decode_attachment(bad)


def test_the_docs_quote_the_computed_hash_of_the_interface_type():
    text = (rt.INTERFACE_DIR.parents[2] / "docs" / "ros2.md").read_text()
    assert rt.type_hash(rt.RANGE_BEARING_ARRAY) in text
