"""The ``--ros2`` flags of ``sofastslam serve``: ROS 2 robots over rmw_zenoh, in and out (docs/ros2.md).

Wiring (two lines in ``clients/cmd_serve.py``)::

    add_ros2_arguments(parser)                       # where the parser is built
    extras.extend(ros2_extras_from_args(args))       # in run(), before main(config, extras=extras)

Off by default: without ``--ros2`` (or ``SOFASTSLAM_ROS2=1``) :func:`ros2_extras_from_args`
returns nothing. The robots come from ``--ros2-map FILE`` (TOML, :mod:`service.ros2_mapping`)
and/or ``--ros2-robot ID[:NAMESPACE]`` flags (the default topics ``odom`` and ``landmarks`` under
the namespace, ``/<ID>`` by default); ``--ros2-domain`` and ``--ros2-distro`` override the file.
"""

from __future__ import annotations

import argparse
import os
from typing import Any, Callable

__all__ = ["add_ros2_arguments", "ros2_mapping_from_args", "ros2_extras_from_args"]


def add_ros2_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``ROS 2 (rmw_zenoh)`` group to ``parser``."""
    g = parser.add_argument_group("ROS 2 (rmw_zenoh)", "ROS 2 robots in and out over Zenoh; docs/ros2.md")
    g.add_argument("--ros2", action="store_true", default=None,
                   help="subscribe to mapped ROS 2 topics and publish the estimates as ROS 2 topics "
                        "(env SOFASTSLAM_ROS2=1)")
    g.add_argument("--ros2-domain", type=int, default=None, metavar="N",
                   help="ROS_DOMAIN_ID of the robots, 0..232 (default 0, or the mapping file's; env ROS_DOMAIN_ID)")
    g.add_argument("--ros2-map", default=None, metavar="FILE",
                   help="TOML mapping of robots to topics, frames and run settings (env SOFASTSLAM_ROS2_MAP)")
    g.add_argument("--ros2-robot", action="append", default=[], metavar="ID[:NAMESPACE]",
                   help="a robot publishing <NAMESPACE>/odom (nav_msgs/msg/Odometry) and <NAMESPACE>/landmarks "
                        "(sofastslam_msgs/msg/RangeBearingArray); NAMESPACE defaults to /ID; repeatable")
    g.add_argument("--ros2-distro", default=None, choices=("humble", "iron", "jazzy", "kilted"),
                   help="the ROS 2 distribution whose type definitions (and hashes) to expect (default jazzy)")
    g.add_argument("--ros2-no-outputs", action="store_true",
                   help="ROS 2 input only: publish no pose, path, markers or /tf")


def _enabled(args: argparse.Namespace) -> bool:
    if getattr(args, "ros2", None):
        return True
    env = os.environ.get("SOFASTSLAM_ROS2", "").strip().lower()
    if env not in ("", "0", "1", "true", "false", "yes", "no"):
        raise ValueError(f"SOFASTSLAM_ROS2={env!r}: expected 1/true/yes or 0/false/no")
    return env in ("1", "true", "yes")


def ros2_mapping_from_args(args: argparse.Namespace) -> Any:
    """The :class:`~service.ros2_mapping.Ros2Mapping` of the flags (ValueError naming the flag otherwise)."""
    from pydantic import ValidationError

    from service.ros2_mapping import MappingError, Ros2Mapping, load_mapping

    path = args.ros2_map or os.environ.get("SOFASTSLAM_ROS2_MAP") or None
    domain = args.ros2_domain
    if domain is None and os.environ.get("ROS_DOMAIN_ID", "").strip():
        text = os.environ["ROS_DOMAIN_ID"].strip()
        if not text.isdigit():
            raise ValueError(f"ROS_DOMAIN_ID={text!r}: expected an integer 0..232")
        domain = int(text)
    try:
        base = load_mapping(path, domain=domain, distro=args.ros2_distro)
    except MappingError as exc:
        flag = "--ros2-map" if path else "--ros2-domain/--ros2-distro (or ROS_DOMAIN_ID)"
        raise ValueError(f"{flag}: {exc}") from None
    robots = dict(base.robots)
    for spec in args.ros2_robot:
        rid, _, ns = spec.partition(":")
        if rid in robots:
            raise ValueError(f"--ros2-robot {spec!r}: robot {rid!r} is already mapped")
        robots[rid] = {"namespace": ns} if ns else {}
    if not robots:
        raise ValueError("--ros2: no robot mapped; give --ros2-map FILE or --ros2-robot ID[:NAMESPACE]")
    try:
        return Ros2Mapping.model_validate({**base.model_dump(), "robots": {
            k: (v.model_dump() if hasattr(v, "model_dump") else v) for k, v in robots.items()
        }})
    except ValidationError as exc:  # one line per error, naming the flag and the key
        errs = "; ".join(
            ": ".join(x for x in (".".join(str(p) for p in e["loc"]), e["msg"].removeprefix("Value error, ")) if x)
            for e in exc.errors()
        )
        raise ValueError(f"--ros2-robot {' '.join(args.ros2_robot)}: {errs}") from None


def ros2_extras_from_args(args: argparse.Namespace) -> list[Callable[[Any], Any]]:
    """``[]`` without ``--ros2``; else one ``extras`` entry for :func:`service.app.serve` (a Ros2Bridge).

    A ``--ros2-*`` flag without ``--ros2`` (or ``SOFASTSLAM_ROS2=1``) is a ValueError naming it, not
    silently ignored (the environment variables ROS_DOMAIN_ID and SOFASTSLAM_ROS2_MAP are, as a ROS
    shell sets them for other programs too).
    """
    if not _enabled(args):
        given = [flag for flag, on in (
            ("--ros2-robot", bool(getattr(args, "ros2_robot", None))),
            ("--ros2-map", getattr(args, "ros2_map", None) is not None),
            ("--ros2-domain", getattr(args, "ros2_domain", None) is not None),
            ("--ros2-distro", getattr(args, "ros2_distro", None) is not None),
            ("--ros2-no-outputs", bool(getattr(args, "ros2_no_outputs", False))),
        ) if on]
        if given:
            raise ValueError(f"{', '.join(given)} given without --ros2; expected --ros2 (or SOFASTSLAM_ROS2=1) "
                             "to turn ROS 2 in and out on")
        return []
    mapping = ros2_mapping_from_args(args)
    outputs = not getattr(args, "ros2_no_outputs", False)

    def extra(services: Any) -> Any:
        from service.ros2_bridge import Ros2Bridge

        return Ros2Bridge(services.live, mapping, outputs=outputs)

    return [extra]
