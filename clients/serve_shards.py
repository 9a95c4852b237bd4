"""``sofastslam serve --shards K`` (``$SOFASTSLAM_SHARDS``): the robots' sessions in K shard processes
(docs/fleet.md "Shards"; :mod:`service.shards`).

Wiring in ``clients/cmd_serve.py``::

    add_shards_arguments(p)                          # where the parser is built
    config, extras = shards_setup(args, config)       # in run(), after the fleet's config
    main(config, extras=[*extras, ...], subscribe=not extras)

K = 1 (the default) is the single process, unchanged. With K >= 2 this process is a Zenoh router on
the service's listen endpoints plus a loopback endpoint for the shards, keeps the REST API and the
evaluation jobs, and records nothing itself (the shards record into its data dir). Combinations this
version cannot run across processes are refused with a one-line error naming both flags:
``--demo``, ``--foxglove``, ``--ros2``, ``--robots`` (a fleet instance), Zenoh authentication
(``--token``, ``--zenoh-auth``: the access-control list names only robot and output keys) and a
``--cfg mode:...`` (the parent must be a router).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
from collections.abc import Iterator
from typing import Any, Callable

__all__ = ["add_shards_arguments", "shards_count", "shards_setup"]


def add_shards_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shards", default=None, metavar="K",
                        help="run the robots' sessions in K shard processes (robot id -> shard crc32(id) %% K), this "
                             "process a Zenoh router with the REST API ($SOFASTSLAM_SHARDS, default 1: one process; "
                             "docs/fleet.md 'Shards')")


def shards_count(args: argparse.Namespace) -> int:
    """``--shards`` (else ``$SOFASTSLAM_SHARDS``, else 1); ValueError naming the flag."""
    raw = getattr(args, "shards", None)
    if raw is None:
        raw = os.environ.get("SOFASTSLAM_SHARDS") or "1"
    text = str(raw).strip()
    if not text.isdigit() or not 1 <= int(text) <= 64:
        raise ValueError(f"--shards ($SOFASTSLAM_SHARDS): expected a whole number from 1 to 64, got {raw!r}")
    return int(text)


def _ros2_on(args: argparse.Namespace) -> bool:
    from clients.serve_ros2 import _enabled

    return _enabled(args)


def _refuse(args: argparse.Namespace, config: Any) -> None:
    conflicts = [
        ("--demo", bool(getattr(args, "demo", False))),
        ("--foxglove", bool(getattr(args, "foxglove", None))),
        ("--ros2", _ros2_on(args)),
        ("--robots", bool(getattr(args, "robots", None) or os.environ.get("SOFASTSLAM_ROBOTS"))),
        ("--token/--zenoh-auth (Zenoh authentication)",
         config.zenoh_security is not None and config.zenoh_security.authenticates),
        ("--cfg mode:...", any(o.split(":", 1)[0].strip() == "mode" for o in config.zenoh_overrides)),
    ]
    for flag, on in conflicts:
        if on:
            raise ValueError(f"--shards with {flag}: not supported together in this version; drop one of them "
                             "(docs/fleet.md 'Shards')")


def shards_setup(args: argparse.Namespace, config: Any) -> tuple[Any, list[Callable[[Any], Any]]]:
    """``(config, extras)`` for ``serve``: unchanged and ``[]`` with one shard; else the parent's config
    (a Zenoh router, plus a loopback endpoint for the shards; recording and cross-check off in the parent)
    and one extra starting the shards (:class:`service.shards.ShardSupervisor`) and the parent's fleet
    membership (:class:`service.shards.ShardParent`)."""
    count = shards_count(args)
    if count == 1:
        return config, []
    _refuse(args, config)
    from service.zenoh_config import free_endpoint

    inner = free_endpoint()
    shard_options = config.session_options
    parent = dataclasses.replace(
        config,
        zenoh_listen=(*config.zenoh_listen, inner),
        zenoh_overrides=('mode:"router"', *config.zenoh_overrides),
        session_options=dataclasses.replace(shard_options, record=False, crosscheck_every_s=0.0),
    )
    instance = getattr(args, "instance", None) or os.environ.get("SOFASTSLAM_INSTANCE") or None
    level = str(getattr(args, "log_level", "info"))

    @contextlib.contextmanager
    def extra(services: Any) -> Iterator[Any]:
        from service.shards import ShardParent, ShardSupervisor

        sup = ShardSupervisor(inner, config.data_dir, count, options=shard_options, instance=instance,
                              log_level=level)
        with ShardParent(services.live, sup) as member, sup:  # the parent's view first: it sees every shard join
            yield member

    return parent, [extra]
