"""The fleet flags of ``sofastslam serve`` (docs/fleet.md): ``--robots KEYEXPR``, ``--instance NAME``,
``--fleet-settle SECONDS``, each with a ``SOFASTSLAM_*`` variable.

Wiring (three lines in ``clients/cmd_serve.py``)::

    add_fleet_arguments(p)                                # where the parser is built
    config = fleet_service_config(args, config)           # in run(), after config_from_args(args)
    extras.extend(fleet_extras_from_args(args))           # in run(), before main(config, extras=extras)

Off by default: without ``--robots`` the service takes every robot, as before. With it, and a
``--zenoh-connect`` to a router (``sofastslam router``), the service's Zenoh session runs in
``client`` mode and listens nowhere unless ``--zenoh-listen`` is given (two Zenoh *peers* that
both connect to a router exchange nothing unless they find each other directly; clients are
routed by the router).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from typing import Any, Callable

__all__ = ["add_fleet_arguments", "fleet_enabled", "fleet_extras_from_args", "fleet_service_config"]


def add_fleet_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``fleet`` group to ``parser``."""
    g = parser.add_argument_group("fleet (docs/fleet.md)", "several instances behind Zenoh routers, each owning a share of the robots")
    g.add_argument("--robots", default=None, metavar="KEYEXPR",
                   help="take only the robots whose id matches KEYEXPR, e.g. 'fleet-a-*' (one key-expression chunk); "
                        "a robot another live instance owns is left to it, an orphaned one taken at its next config "
                        "($SOFASTSLAM_ROBOTS; default: every robot, no fleet)")
    g.add_argument("--instance", default=None, metavar="NAME",
                   help="this instance's name in the fleet, [A-Za-z0-9_-]{1,64} ($SOFASTSLAM_INSTANCE; default "
                        "<host>-<pid>); of two instances claiming a robot at once the smaller name keeps it")
    g.add_argument("--fleet-settle", type=float, default=None, metavar="SECONDS",
                   help="how long a claim waits for a rival's token when another instance's --robots also takes the "
                        "robot ($SOFASTSLAM_FLEET_SETTLE, default 0.5)")


def _value(args: argparse.Namespace, dest: str, env: str) -> str | None:
    raw = getattr(args, dest, None)
    if raw is None:
        raw = os.environ.get(env) or None
    return None if raw is None else str(raw).strip()


def fleet_enabled(args: argparse.Namespace) -> bool:
    return _value(args, "robots", "SOFASTSLAM_ROBOTS") is not None


def _settings(args: argparse.Namespace) -> tuple[str, str | None, float]:
    from service.fleet import SETTLE_S
    from service.fleet_keys import is_instance_name, robots_keyexpr

    robots = _value(args, "robots", "SOFASTSLAM_ROBOTS") or "*"
    robots_keyexpr(robots)  # ValueError naming --robots
    instance = _value(args, "instance", "SOFASTSLAM_INSTANCE")
    if instance is not None and not is_instance_name(instance):
        raise ValueError(f"--instance ($SOFASTSLAM_INSTANCE) {instance!r}: expected 1-64 characters of [A-Za-z0-9_-]")
    raw = _value(args, "fleet_settle", "SOFASTSLAM_FLEET_SETTLE")
    try:
        settle = SETTLE_S if raw is None else float(raw)
    except ValueError:
        settle = -1.0
    if not settle >= 0:
        raise ValueError(f"--fleet-settle ($SOFASTSLAM_FLEET_SETTLE) {raw!r}: expected seconds >= 0")
    return robots, instance, settle


def fleet_service_config(args: argparse.Namespace, config: Any) -> Any:
    """``config`` (a ServiceConfig) for a fleet instance: with ``--robots`` and a ``--zenoh-connect``,
    Zenoh ``client`` mode (unless a ``--cfg mode:...`` names one) and no listen endpoint unless
    ``--zenoh-listen``/``$SOFASTSLAM_ZENOH_LISTEN`` gave one. Unchanged without ``--robots``."""
    if not fleet_enabled(args):
        return config
    _settings(args)
    overrides = tuple(config.zenoh_overrides)
    if not config.zenoh_connect or any(o.split(":", 1)[0].strip() == "mode" for o in overrides):
        return config
    listen_given = getattr(args, "zenoh_listen", None) is not None or "SOFASTSLAM_ZENOH_LISTEN" in os.environ
    return dataclasses.replace(config, zenoh_overrides=('mode:"client"', *overrides),
                               zenoh_listen=config.zenoh_listen if listen_given else ())


def fleet_extras_from_args(args: argparse.Namespace) -> list[Callable[[Any], Any]]:
    """``[]`` without ``--robots``; else one ``extras`` entry for :func:`service.app.serve` (a FleetMember)."""
    if not fleet_enabled(args):
        return []
    robots, instance, settle = _settings(args)

    def extra(services: Any) -> Any:
        from service.fleet import FleetMember

        return FleetMember(services.live, robots, instance, settle_s=settle)

    return [extra]
