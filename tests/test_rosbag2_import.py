"""``import rosbag2`` of bags written here with rosbags directly: the mapping to a run (increments, noise,
stamps, epochs) and the errors for malformed CDR, wrong types and definitions, missing topics (docs/rosbag2.md)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from _rosbag2_data import mcap_of, odom_msg, pose_msg, rb_msg, write_bag
from clients.importers.rosbag2 import import_rosbag2
from service.rosbag2_decode import BagError
from service.rosbag2_log import BagOptions, BagTopics

ODOM, RBA, POSE = "nav_msgs/msg/Odometry", "sofastslam_msgs/msg/RangeBearingArray", "geometry_msgs/msg/PoseStamped"
T0 = 50 * 10**9
H = 500_000_000  # 0.5 s between odometry messages
VAR = (0.04, 0.01, 0.0004)  # twist variances: std x 0.5 s = (0.1, 0.05, 0.01)
COV = [0.01, 0.0, 0.0, 0.0001]  # range std 0.1 m, bearing std 0.01 rad


def _foreign(tmp_path: Path, storage: str = "mcap") -> Path:
    """Odometry (one repeated, written out of order), landmarks (one early, two sharing a stamp), truth, a camera topic."""
    msgs = [
        ("/odom", ODOM, 7, odom_msg(T0 + H, 1.0, 0.0, 0.0, VAR)),  # log times are not the stamps
        ("/odom", ODOM, 5, odom_msg(T0, 0.0, 0.0, 0.0, VAR)),
        ("/odom", ODOM, 9, odom_msg(T0 + 2 * H, 1.0, 1.0, math.pi / 2, VAR)),
        ("/odom", ODOM, 10, odom_msg(T0 + 2 * H, 1.0, 1.0, math.pi / 2, VAR)),  # same stamp again: skipped
        ("/lm", RBA, 1, rb_msg(T0 - H, [5.0], [0.1], [1], COV)),  # before the first odometry: skipped
        ("/lm", RBA, 8, rb_msg(T0 + H, [3.0, 4.0], [0.5, -0.5], [3, 4], COV * 2)),
        ("/lm", RBA, 11, rb_msg(T0 + 2 * H, [2.0], [1.0], [3], COV)),
        ("/lm", RBA, 12, rb_msg(T0 + 2 * H, [6.0], [-1.0], [5], COV)),  # same stamp: merged into one epoch
        ("/gt", POSE, 2, pose_msg(T0, 10.0, 20.0, 0.25)),
        ("/gt", POSE, 3, pose_msg(T0 + H, 11.0, 20.0, 0.25)),
        ("/camera/info", "std_msgs/msg/String", 4, _string("hello")),
    ]
    return write_bag(tmp_path / "bag", msgs, storage=storage)


def _string(text: str):  # noqa: ANN202
    from _rosbag2_data import ts

    return ts().types["std_msgs/msg/String"](data=text)


TOPICS = BagTopics(odom="/odom", landmarks="/lm", truth="/gt")


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_foreign_bag_becomes_a_run(tmp_path: Path, storage: str) -> None:
    res = import_rosbag2(_foreign(tmp_path, storage), TOPICS)
    seq, cfg = res.sequence, res.config
    assert seq.start_stamp_ns == T0 and cfg.motion_model.name == "odometry"
    np.testing.assert_array_equal(seq.control_stamps_ns, [T0 + H, T0 + 2 * H])
    # (0,0,0) -> (1,0,0): one metre ahead; (1,0,0) -> (1,1,pi/2): one metre to the left, a quarter turn
    np.testing.assert_allclose(seq.controls, [[1.0, 0.0, 0.0], [0.0, 1.0, math.pi / 2]], rtol=0, atol=1e-15)
    np.testing.assert_allclose(cfg.control_noise, [0.1, 0.05, 0.01], rtol=1e-15)
    np.testing.assert_array_equal(seq.epoch_stamps_ns, [T0 + H, T0 + 2 * H])
    np.testing.assert_array_equal(seq.obs_offsets, [0, 2, 4])
    np.testing.assert_array_equal(seq.obs_z, [[3.0, 0.5], [4.0, -0.5], [2.0, 1.0], [6.0, -1.0]])
    np.testing.assert_array_equal(seq.obs_ids, [3, 4, 3, 5])
    assert seq.has_ids and (cfg.sensor.sigma_range_m, cfg.sensor.sigma_bearing_rad) == (0.1, 0.01)
    assert cfg.sensor.max_range_m == 6.0 and cfg.sensor.fov_rad == 2 * math.pi
    np.testing.assert_array_equal(seq.truth_stamps_ns, [T0, T0 + H])
    np.testing.assert_allclose(seq.truth_poses, [[10.0, 20.0, 0.25], [11.0, 20.0, 0.25]], rtol=1e-15)
    assert tuple(cfg.initial_pose) == (0.0, 0.0, 0.0) and cfg.source == "dataset:rosbag2:bag"
    assert dict(res.skipped) == {
        "odometry messages not after the previous one (stamp)": 1,
        "landmark messages before the first odometry message": 1,
    }
    assert res.read["messages on other topics (ignored)"] == 1
    assert any("merged" in n for n in res.notes)


def test_options_replace_what_the_bag_says(tmp_path: Path) -> None:
    bag = _foreign(tmp_path)
    opts = BagOptions(control_noise=(0.3, 0.2, 0.1), sigma_range_m=0.5, sigma_bearing_rad=0.05, max_range_m=40.0,
                      fov_rad=math.pi, initial_pose="truth", robot_id="r2", name="bag")
    cfg = import_rosbag2(bag, TOPICS, opts).config
    assert cfg.control_noise == [0.3, 0.2, 0.1] and cfg.robot_id == "r2"
    assert (cfg.sensor.sigma_range_m, cfg.sensor.sigma_bearing_rad, cfg.sensor.max_range_m, cfg.sensor.fov_rad) == (
        0.5, 0.05, 40.0, math.pi)
    assert tuple(cfg.initial_pose) == pytest.approx((10.0, 20.0, 0.25), abs=1e-15)  # the truth at the start
    # log times instead of header stamps: the order the bag received them
    seq = import_rosbag2(bag, TOPICS, BagOptions(stamps="log", name="bag")).sequence
    np.testing.assert_array_equal(seq.control_stamps_ns, [7, 9, 10])


def _bag(tmp_path: Path, msgs: list, storage: str = "mcap") -> Path:
    return write_bag(tmp_path / f"bag-{storage}", msgs, storage=storage)


GOOD_ODOM = [("/odom", ODOM, T0 + i * H, odom_msg(T0 + i * H, 0.1 * i, 0.0, 0.0, VAR)) for i in range(3)]
GOOD_LM = [("/lm", RBA, T0 + H, rb_msg(T0 + H, [3.0], [0.5], [1], COV))]


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_malformed_cdr_is_named(tmp_path: Path, storage: str) -> None:
    bad = GOOD_ODOM[:1] + [("/odom", ODOM, T0 + H, b"\x00\x01\x00\x00" + b"\xff" * 40)] + GOOD_ODOM[2:] + GOOD_LM
    with pytest.raises(BagError, match=r"message 2 on /odom: malformed CDR, expected a nav_msgs/msg/Odometry message"):
        import_rosbag2(_bag(tmp_path, bad, storage), BagTopics(landmarks="/lm"))


def test_wrong_type_on_a_mapped_topic(tmp_path: Path) -> None:
    msgs = [("/odom", POSE, T0, pose_msg(T0, 0.0, 0.0, 0.0))] + GOOD_LM
    with pytest.raises(BagError, match=r"topic /odom \(odom\) has type geometry_msgs/msg/PoseStamped; expected nav_msgs/msg/Odometry"):
        import_rosbag2(_bag(tmp_path, msgs), BagTopics(landmarks="/lm"))
    msgs = GOOD_ODOM + GOOD_LM + [("/gt", "std_msgs/msg/String", T0, _string("x"))]
    with pytest.raises(BagError, match=r"expected nav_msgs/msg/Odometry or geometry_msgs/msg/PoseStamped"):
        import_rosbag2(_bag(tmp_path / "t", msgs), BagTopics(landmarks="/lm", truth="/gt"))


def test_a_different_definition_of_the_landmark_type_is_refused(tmp_path: Path) -> None:
    """A RangeBearingArray with float32 ranges: same name, another RIHS01 hash (computed from the bag's definition)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    from service.ros2_types import type_hash

    other = get_typestore(Stores.ROS2_JAZZY)
    other.register(get_types_from_msg(
        "std_msgs/Header header\nfloat32[] ranges\nfloat64[] bearings\nint64[] ids\nfloat64[] covariances\n", RBA))
    theirs = other.hash_rihs01(RBA)
    assert theirs != type_hash(RBA)
    msg = other.types[RBA](header=odom_msg(T0, 0, 0, 0).header, ranges=np.array([1.0], dtype=np.float32),
                           bearings=np.array([0.1]), ids=np.array([1]), covariances=np.zeros(0))
    with Writer(tmp_path / "bag", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        from _rosbag2_data import ts

        c = w.add_connection("/odom", ODOM, typestore=ts())
        for _, _, t, m in GOOD_ODOM:
            w.write(c, t, bytes(ts().serialize_cdr(m, ODOM)))
        c2 = w.add_connection("/lm", RBA, typestore=other)
        w.write(c2, T0 + H, bytes(other.serialize_cdr(msg, RBA)))
    for path in (tmp_path / "bag", mcap_of(tmp_path / "bag")):  # rosbags' reader, and the verified pass
        with pytest.raises(BagError, match=rf"defines {RBA} differently \({theirs}\); expected {type_hash(RBA)}"):
            import_rosbag2(path, BagTopics(landmarks="/lm"))


def test_missing_topics_and_missing_noise_name_what_is_expected(tmp_path: Path) -> None:
    with pytest.raises(BagError, match=r"no topic /landmarks; expected landmarks on it \(topics in the bag: /lm, /odom"):
        import_rosbag2(_bag(tmp_path / "a", GOOD_ODOM + GOOD_LM))
    with pytest.raises(BagError, match=r"no topic /truth; expected the truth on it"):
        import_rosbag2(_bag(tmp_path / "b", GOOD_ODOM + GOOD_LM), BagTopics(landmarks="/lm", truth="/truth"))
    no_twist = [(t, y, s, odom_msg(s, 0.1 * i, 0.0, 0.0)) for i, (t, y, s, _) in enumerate(GOOD_ODOM)]
    with pytest.raises(BagError, match=r"no twist covariance; expected --control-noise DX,DY,DTH"):
        import_rosbag2(_bag(tmp_path / "c", no_twist + GOOD_LM), BagTopics(landmarks="/lm"))
    no_cov = [("/lm", RBA, T0 + H, rb_msg(T0 + H, [3.0], [0.5], [1]))]
    with pytest.raises(BagError, match=r"no covariances; expected --sigma-range"):
        import_rosbag2(_bag(tmp_path / "d", GOOD_ODOM + no_cov), BagTopics(landmarks="/lm"))
    with pytest.raises(BagError, match=r"1 usable nav_msgs/msg/Odometry messages on /odom; expected at least 2"):
        import_rosbag2(_bag(tmp_path / "e", GOOD_ODOM[:1] + GOOD_LM), BagTopics(landmarks="/lm"))


def test_bad_values_are_named(tmp_path: Path) -> None:
    from _rosbag2_data import ts

    q = ts().types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.5, w=0.5)
    tilted = GOOD_ODOM[:2] + [("/odom", ODOM, T0 + 2 * H, odom_msg(T0 + 2 * H, 0.0, 0.0, 0.0, VAR, q=q))]
    with pytest.raises(BagError, match=r"message 3 on /odom: orientation .* expected a unit quaternion"):
        import_rosbag2(_bag(tmp_path / "a", tilted + GOOD_LM), BagTopics(landmarks="/lm"))
    uneven = [("/lm", RBA, T0 + H, rb_msg(T0 + H, [3.0, 4.0], [0.5], [], []))]
    with pytest.raises(BagError, match=r"2 ranges and 1 bearings; expected one bearing per range"):
        import_rosbag2(_bag(tmp_path / "b", GOOD_ODOM + uneven), BagTopics(landmarks="/lm"))
    three = [("/lm", RBA, T0 + H, rb_msg(T0 + H, [3.0], [0.5], [1], [0.1, 0.0, 0.1]))]
    with pytest.raises(BagError, match=r"3 covariance numbers for 1 observations; expected none or 4 per observation"):
        import_rosbag2(_bag(tmp_path / "c", GOOD_ODOM + three), BagTopics(landmarks="/lm"))


def test_not_a_bag(tmp_path: Path) -> None:
    (tmp_path / "x.db3").write_bytes(b"not sqlite")
    with pytest.raises(BagError, match=r"expected a bag folder with metadata.yaml, a .db3 or a .mcap file"):
        import_rosbag2(tmp_path / "x.db3")
    with pytest.raises(BagError, match=r"no such file or folder"):
        import_rosbag2(tmp_path / "missing")
    good = _bag(tmp_path / "g", GOOD_ODOM + GOOD_LM)
    data = mcap_of(good).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:9] + b"\x01" + data[10:])  # the Header's opcode byte stays, its length is garbage
    with pytest.raises(BagError, match=r"cut.mcap: byte offset 8: a Header record"):
        import_rosbag2(cut, BagTopics(landmarks="/lm"))


def test_mutated_cdr_decodes_or_is_a_bag_error() -> None:
    """Any byte string on a mapped topic is a message or a BagError naming it, never another exception."""
    from hypothesis import given, settings, strategies as st

    from _rosbag2_data import ts
    from service.rosbag2_log import BagAssembler

    good = {
        "/odom": bytes(ts().serialize_cdr(odom_msg(T0, 1.0, 2.0, 0.5, VAR), ODOM)),
        "/lm": bytes(ts().serialize_cdr(rb_msg(T0, [3.0, 4.0], [0.5, -0.5], [1, 2], COV * 2), RBA)),
    }

    @settings(max_examples=150, deadline=None)
    @given(topic=st.sampled_from(sorted(good)), cuts=st.lists(st.tuples(st.integers(0, 800), st.integers(0, 255)), max_size=4),
           trim=st.integers(0, 40), extra=st.binary(max_size=16))
    def check(topic: str, cuts: list[tuple[int, int]], trim: int, extra: bytes) -> None:
        data = bytearray(good[topic])
        for at, value in cuts:
            data[at % len(data)] = value
        data = data[: max(0, len(data) - trim)] + extra
        asm = BagAssembler(BagTopics(landmarks="/lm"), "fuzz")
        asm.connection("/odom", ODOM)
        asm.connection("/lm", RBA)
        try:
            asm.add(topic, 0, bytes(data))
        except BagError as exc:
            assert f"message 1 on {topic}" in str(exc) and "expected" in str(exc)

    check()


def test_the_noise_note_gives_units(tmp_path: Path) -> None:
    res = import_rosbag2(_foreign(tmp_path), TOPICS)
    note = next(n for n in res.notes if n.startswith("control noise from the twist covariance"))
    assert note.endswith(f"dx 0.1 m, dy 0.05 m, dtheta {math.degrees(0.01):.4g} deg per control")


def test_a_folder_without_metadata_is_one_line_naming_what_was_expected(tmp_path: Path, capsys) -> None:
    """``import rosbag2 DIR`` of a folder without metadata.yaml: one error line naming the folder as typed
    and what a bag is, pointing at a lone storage file it holds; nothing is written."""
    from clients.cli import main

    good = _bag(tmp_path / "g", GOOD_ODOM + GOOD_LM)  # a bag folder: metadata.yaml and one .mcap
    topics = BagTopics(landmarks="/lm")
    whole = import_rosbag2(good, topics).sequence
    bare = tmp_path / "bare"
    bare.mkdir()
    out = tmp_path / "out.mcap"
    argv = ["--odom", "/odom", "--landmarks", "/lm", "-o", str(out)]
    for folder, hint in ((bare, None), (good, mcap_of(good).name)):
        if folder is good:
            (good / "metadata.yaml").unlink()
        assert main(["import", "rosbag2", str(folder), *argv]) == 2
        err = capsys.readouterr().err
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in err, err
        assert lines[0].startswith(f"sofastslam import: error: {folder}: a folder without metadata.yaml; expected a "
                                   "ROS 2 bag folder (metadata.yaml beside its .mcap or .db3 files), a .db3 or a "
                                   ".mcap file"), lines[0]
        assert (f"(it holds {hint}: give that file)" in lines[0]) == (hint is not None), lines[0]
        assert not out.exists()
    with pytest.raises(BagError, match=r"a folder without metadata.yaml"):
        import_rosbag2(bare)
    # the hint's file is the bag itself: importing it gives the run the folder gave
    lone = import_rosbag2(good / hint, topics).sequence
    assert lone.n_controls == whole.n_controls > 0 and np.array_equal(lone.controls, whole.controls)
