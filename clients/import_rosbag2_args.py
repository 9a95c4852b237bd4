"""``sofastslam import rosbag2 BAG --odom TOPIC --landmarks TOPIC [--truth TOPIC] -o log.mcap`` (docs/rosbag2.md).

A ROS 2 bag (folder, ``.mcap`` or ``.db3``; CDR) to the project's MCAP log: odometry to the
``odometry`` motion model, ``sofastslam_msgs/RangeBearingArray`` to observations, truth from
``nav_msgs/Odometry`` or ``geometry_msgs/PoseStamped``. :func:`add_rosbag2_parser` adds the
subcommand to ``import``'s subparsers; the heavy imports happen when it runs.
"""

from __future__ import annotations

import argparse
import json
import math
import time

__all__ = ["add_rosbag2_parser", "run_rosbag2"]


def _triple(what: str, nonnegative: bool):  # noqa: ANN202 - argparse type factory
    def parse(text: str) -> tuple[float, float, float]:
        try:
            vals = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected 3 comma-separated numbers ({what}), got {text!r}") from None
        if len(vals) != 3 or not all(math.isfinite(v) and (v >= 0 or not nonnegative) for v in vals):
            kind = "non-negative " if nonnegative else "finite "
            raise argparse.ArgumentTypeError(f"expected 3 comma-separated {kind}numbers ({what}), got {text!r}")
        return vals  # type: ignore[return-value]

    return parse


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _initial(text: str) -> str | tuple[float, float, float]:
    if text in ("odom", "truth"):
        return text
    try:
        return _triple("x m, y m, theta rad", nonnegative=False)(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected odom, truth or X,Y,THETA, got {text!r}") from None


def _topic(text: str) -> str:
    if not text.startswith("/") or any(c.isspace() for c in text) or len(text) < 2:
        raise argparse.ArgumentTypeError(f"expected a ROS 2 topic name such as /odom, got {text!r}")
    return text


def add_rosbag2_parser(kinds: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``rosbag2`` to the ``import`` subparsers ``kinds``; returns the new parser."""
    p = kinds.add_parser(
        "rosbag2",
        help="ROS 2 bag (MCAP or sqlite3, CDR): nav_msgs/Odometry, sofastslam_msgs/RangeBearingArray, optional truth",
        description="Odometry messages become controls of the odometry motion model (body-frame increments "
        "between consecutive messages), RangeBearingArray messages observation epochs, the truth topic "
        "(nav_msgs/Odometry or geometry_msgs/PoseStamped) ground truth. Stamps from header.stamp. "
        "See docs/rosbag2.md.",
    )
    p.add_argument("bag", help="bag folder (metadata.yaml), .mcap or .db3 file")
    p.add_argument("--odom", type=_topic, required=True, metavar="TOPIC", help="nav_msgs/msg/Odometry topic")
    p.add_argument("--landmarks", type=_topic, required=True, metavar="TOPIC", help="sofastslam_msgs/msg/RangeBearingArray topic")
    p.add_argument("--truth", type=_topic, default=None, metavar="TOPIC", help="nav_msgs/Odometry or geometry_msgs/PoseStamped truth (map frame)")
    p.add_argument("-o", "--output", required=True, help="output MCAP log")
    p.add_argument(
        "--control-noise", type=_triple("dx m, dy m, dtheta rad", nonnegative=True), default=None, metavar="DX,DY,DTH",
        help="std of each control (default: the twist covariance x dt, median; or the bag's sofastslam run config when it used the odometry model)",
    )
    p.add_argument("--sigma-range", type=_positive, default=None, help="range noise std, m (default: the messages' covariances)")
    p.add_argument("--sigma-bearing", type=_positive, default=None, help="bearing noise std, rad (default: the messages' covariances)")
    p.add_argument("--max-range", type=_positive, default=None, help="sensor max range, m (default: the farthest observation)")
    p.add_argument("--fov", type=_positive, default=None, help="sensor field of view, rad (default 2 pi)")
    p.add_argument("--initial-pose", type=_initial, default="odom", metavar="odom|truth|X,Y,TH",
                   help="the map-frame start: the first odometry pose (default), the truth at the start, or given")
    p.add_argument("--stamps", choices=("header", "log"), default="header", help="message stamps: header.stamp (default) or the bag's receive time")
    p.add_argument("--robot", default=None, metavar="ID", help="robot id of the log (default: rosbag2)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=run_rosbag2)
    return p


def run_rosbag2(args: argparse.Namespace) -> int:
    from pathlib import Path

    from clients.cli_inputs import named
    from clients.importers.common import write_result
    from clients.importers.rosbag2 import import_rosbag2
    from service.rosbag2_decode import BagError
    from service.rosbag2_log import BagOptions, BagTopics

    t0 = time.perf_counter()
    topics = BagTopics(odom=args.odom, landmarks=args.landmarks, truth=args.truth)
    options = BagOptions(
        robot_id=args.robot,
        control_noise=args.control_noise,
        sigma_range_m=args.sigma_range,
        sigma_bearing_rad=args.sigma_bearing,
        max_range_m=args.max_range,
        fov_rad=args.fov,
        initial_pose=args.initial_pose,
        stamps=args.stamps,
        name=Path(args.bag).name,
    )
    try:
        result = import_rosbag2(args.bag, topics, options)
    except BagError as exc:  # one line from the CLI, starting with the bag as typed (clients/cli_inputs.py)
        raise named(args.bag, exc) from None
    write_result(result, args.output)
    seconds = time.perf_counter() - t0
    if args.json:
        seq = result.sequence
        print(json.dumps({
            "output": args.output, "source": result.config.source, "controls": seq.n_controls, "epochs": seq.n_epochs,
            "observations": seq.n_observations, "read": result.read, "skipped": dict(result.skipped),
            "notes": result.notes, "seconds": round(seconds, 3),
        }, indent=2))
    else:
        print(f"wrote {args.output}")
        for line in result.summary_lines():
            print(f"  {line}")
        print(f"  took {seconds:.2f} s")
    return 0
