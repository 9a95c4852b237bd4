"""One shard of a sharded service (``python -m service.shard_proc``, started by
:class:`service.shards.ShardSupervisor`; docs/fleet.md "Shards").

The shard is a :class:`~service.ingest.LiveService` in Zenoh ``client`` mode connected to the
parent's loopback endpoint, with a :class:`~service.fleet.FleetMember` whose filter is its hash shard
(:class:`~service.fleet_keys.ShardFilter`). Protocol with the parent (files in ``--signal-dir`` and a
line on stdin): build the manager with the ingest subscribed to nothing, write ``<index>.managed``,
wait for ``go`` on stdin, join the fleet (the gate subscribes), write ``<index>.ready``. It stops on
SIGTERM or SIGINT (Ctrl-C reaches the whole process group) or when stdin closes (the parent is gone),
closing the LiveService: every recording is finished.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
from pathlib import Path

__all__ = ["main"]

log = logging.getLogger("service.shard")


def _parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m service.shard_proc", description="one shard of a sharded sofastslam service")
    p.add_argument("--index", type=int, required=True)
    p.add_argument("--count", type=int, required=True)
    p.add_argument("--connect", required=True, help="the parent's loopback Zenoh endpoint")
    p.add_argument("--instance", required=True, help="this shard's fleet instance name")
    p.add_argument("--options", required=True, help="SessionOptions as JSON")
    p.add_argument("--signal-dir", required=True)
    p.add_argument("--data-dir", default=None)
    p.add_argument("--log-level", default="warning")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    a = _parse(argv)
    logging.basicConfig(level=getattr(logging, a.log_level.upper(), logging.WARNING),
                        format=f"%(asctime)s %(levelname)s shard {a.index}/{a.count} %(name)s: %(message)s")
    from .fleet import FleetMember
    from .fleet_keys import ShardFilter
    from .ingest import LiveService
    from .options import SessionOptions
    from .zenoh_config import make_config

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda _s, _f: stop.set())
    go = threading.Event()

    def read_parent() -> None:  # "go", then EOF when the parent closes the pipe or dies
        # raw reads of fd 0, not sys.stdin: a daemon thread blocked inside the buffered reader holds its
        # lock, and the interpreter's shutdown then aborts ("could not acquire lock for <stdin>")
        seen = b""
        while True:
            try:
                chunk = os.read(0, 64)
            except OSError:
                break
            if not chunk:
                break
            seen += chunk
            if b"go\n" in seen:
                go.set()
                seen = b""
        stop.set()

    threading.Thread(target=read_parent, name="shard-parent", daemon=True).start()
    options = SessionOptions(**json.loads(a.options))
    cfg = make_config(connect=[a.connect], overrides=['mode:"client"'], security=None)
    sig_dir = Path(a.signal_dir)
    with LiveService(cfg, a.data_dir, options, subscribe=False) as live:
        (sig_dir / f"{a.index}.managed").write_text("managed\n")
        while not go.is_set():
            if stop.wait(0.05):
                return 0
        with FleetMember(live, ShardFilter(a.index, a.count), a.instance, settle_s=0.0):
            (sig_dir / f"{a.index}.ready").write_text("ready\n")
            log.info("shard %s up: robots with crc32(id) %% %d == %d", a.instance, a.count, a.index)
            while not stop.wait(0.2):
                pass
            log.info("shard %s stopping (%d sessions)", a.instance, len(live.manager.robot_ids()))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
