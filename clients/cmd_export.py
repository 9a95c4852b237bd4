"""``sofastslam export``: a trajectory of a log (truth, filter or smoother) as a TUM file, or the log and a
filter's estimates as a ROS 2 bag (``--rosbag2 DIR``, docs/rosbag2.md)."""

from __future__ import annotations

import argparse
import json

import numpy as np

from clients.cli_inputs import named, require_controls, require_file
from estimators.base import estimator_names

WHICH = ("truth", "filter", "smoother", "causal", "dead-reckoning")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help="export a trajectory as a TUM file (t x y z qx qy qz qw) for evo, or the log and estimates as a ROS 2 bag",
        description="--tum: truth: the log's ground truth (a NaN heading is written as 0); filter: the estimator's "
        "weighted mean after every control; smoother: the GTSAM batch smoother at every control stamp; "
        "causal: the iSAM2 estimate of each keyframe right after its data; dead-reckoning: the controls integrated. "
        "--rosbag2: the inputs (/odom, /landmarks, /truth) and estimates (/slam/pose, /slam/path, "
        "/slam/landmarks, /tf) as a ROS 2 bag folder for ros2 bag play, RViz and Foxglove (docs/rosbag2.md).",
    )
    p.add_argument("log", help="MCAP log")
    out = p.add_mutually_exclusive_group(required=True)
    out.add_argument("--tum", metavar="FILE", help="output TUM trajectory file")
    out.add_argument("--rosbag2", metavar="DIR", help="output ROS 2 bag folder (must not exist)")
    p.add_argument("--which", default="smoother", choices=WHICH, help="which trajectory (default smoother)")
    p.add_argument("--estimator", default="sofastslam", choices=estimator_names(), help="for --which filter (and smoother on a log without ids)")
    p.add_argument("--particles", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print what was written (path, counts) as JSON")
    bag = p.add_argument_group("--rosbag2")
    bag.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="bag storage (default mcap)")
    bag.add_argument(
        "--estimates", choices=("auto", "filter", "recording", "none"), default="auto",
        help="the estimates in the bag: a filter run (--estimator, --particles, --seed), a service recording's own "
        "(/slam/estimate, /slam/map), none (inputs only); auto (default): the recording's when the log has them",
    )
    bag.add_argument("--map-frame", default="map", help="map frame id (default map)")
    bag.add_argument("--odom-frame", default="odom", help="odometry frame id (default odom)")
    bag.add_argument("--base-frame", default="base_link", help="robot frame id (default base_link)")
    p.set_defaults(func=run)


def trajectory(seq, which: str, estimator: str, particles: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``(stamps_ns, poses_xyt)`` of the chosen trajectory."""
    from reference.smoother import causal_reference, smooth
    from service.scoring import filter_association, run_filter

    if which == "truth":
        if seq.truth_stamps_ns is None or seq.truth_poses is None:
            raise ValueError("the log has no ground truth (/truth channel); choose --which filter or smoother")
        return seq.truth_stamps_ns, seq.truth_poses
    if which == "dead-reckoning":
        from reference.keyframes import control_increments, dead_reckoning

        return seq.control_stamps_ns, dead_reckoning(seq.initial_pose, control_increments(seq))[1:]
    if which == "filter":
        return seq.control_stamps_ns, run_filter(seq, estimator, particles, seed).mean_poses
    association = None if seq.has_ids else filter_association(seq, run_filter(seq, estimator, particles, seed))
    if which == "smoother":
        return seq.control_stamps_ns, smooth(seq, association=association).control_poses[1:]
    res = causal_reference(seq, association=association, pose_covs=False)
    return res.keyframe_stamps_ns, res.poses


def run_rosbag2(args: argparse.Namespace) -> int:
    from mcap.exceptions import McapError

    from clients.rosbag2_export import Frames, filter_estimates, recorded_estimates, write_bag
    from service.mcaplog import LogError, read_log, sequence_from_log

    try:
        lg = read_log(args.log)
        seq = sequence_from_log(lg)
    except LogError as exc:
        raise named(args.log, exc) from None
    assert lg.config is not None  # sequence_from_log raised otherwise
    require_controls(args.log, seq, "to export")
    est = None
    if args.estimates in ("auto", "recording") and lg.topic_counts.get("/slam/estimate", 0):
        if lg.index_problems:  # recorded_estimates reads through mcap's seeking reader, which trusts the indexes
            raise ValueError(
                f"{args.log}: its index records disagree with its data ({lg.index_problems[0]}); the recorded "
                "estimates are read through the index, so expected a file with a sound index, or pass --estimates "
                "filter (or none)"
            )
        try:
            est = recorded_estimates(args.log)
        except (McapError, ValueError) as exc:  # mcap's seeking reader: an unfinished file has no summary
            state = "an unfinished file (no footer)" if lg.recovered else "a file mcap's reader refuses"
            raise ValueError(
                f"{args.log}: its recorded estimates cannot be read: {state} ({type(exc).__name__}: {exc}); "
                "expected a finished MCAP recording, or pass --estimates filter (or none)"
            ) from None
    if est is None and args.estimates == "recording":
        raise ValueError(f"{args.log}: no /slam/estimate messages; expected a service recording (or --estimates filter)")
    if est is None and args.estimates in ("auto", "filter"):
        est = filter_estimates(seq, args.estimator, args.particles, args.seed)
    frames = Frames(map=args.map_frame, odom=args.odom_frame, base=args.base_frame)
    counts = write_bag(args.rosbag2, lg.config, seq, est, storage=args.storage, frames=frames)
    if args.json:
        print(json.dumps({"output": str(args.rosbag2), "storage": args.storage, "messages": counts}, indent=2))
    else:
        print(f"wrote {args.rosbag2} ({args.storage}): " + ", ".join(f"{t} {n}" for t, n in counts.items()))
    return 0


def run(args: argparse.Namespace) -> int:
    from reference.tum import write_tum
    from service.mcaplog import read_sequence

    from service.mcaplog import LogError

    require_file(args.log)
    if args.rosbag2 is not None:
        return run_rosbag2(args)
    try:
        seq = read_sequence(args.log)
    except LogError as exc:
        raise named(args.log, exc) from None
    if args.which != "truth":
        require_controls(args.log, seq, "to export")
    stamps, poses = trajectory(seq, args.which, args.estimator, args.particles, args.seed)
    write_tum(args.tum, stamps, poses)
    if args.json:
        print(json.dumps({"output": str(args.tum), "which": args.which, "poses": len(stamps)}, indent=2))
    else:
        print(f"wrote {len(stamps)} poses ({args.which}) to {args.tum}")
    return 0
