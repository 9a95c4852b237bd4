"""The live side of a service: :class:`LiveService` (a Zenoh session, a :class:`~service.manager.SessionManager`
and an :class:`~service.ingest_core.Ingest`), the accounting over both, and ``python -m service.ingest``.

The routing of every robot message to its session is :mod:`service.ingest_core` (re-exported here:
``Ingest``, ``IngestGate``, ``CHANNELS``). :meth:`LiveService.accounting` sums the ingest's counters
and the sessions' (docs/limits.md, "Accounting"); ``python -m service.ingest`` runs the live side
alone (no HTTP), as ``sofastslam bench-service`` and tests do.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from .ingest_core import CHANNELS, Ingest, IngestGate
from .manager import SessionManager
from .messages import RunConfig
from .options import SessionOptions
from .zenoh_config import DEFAULT_ENDPOINT, exposure_warnings, make_config

__all__ = ["Ingest", "IngestGate", "LiveService", "CHANNELS", "combine_accounting", "main"]

log = logging.getLogger(__name__)


class LiveService:
    """A Zenoh session + :class:`SessionManager` + :class:`Ingest`; close it in ``finally`` or a lifespan.

    ``close()`` stops ingest, closes every session (finishing the recordings) and closes
    the Zenoh session, in that order. Warnings from
    :func:`service.zenoh_config.exposure_warnings` are logged at start.
    """

    def __init__(
        self,
        zenoh_config: Any,
        data_dir: str | Path | None,
        options: SessionOptions = SessionOptions(),
        default_config: RunConfig | None = None,
        *,
        subscribe: bool = True,
    ) -> None:
        """``subscribe=False``: the ingest hears nothing until a gate is set (a shard, docs/fleet.md "Shards")."""
        import zenoh

        for w in exposure_warnings(zenoh_config):
            log.warning("%s", w)
        self.zenoh = zenoh.open(zenoh_config)
        try:
            self.manager = SessionManager(self.zenoh, data_dir, options, default_config)
            try:
                self.ingest = Ingest(self.zenoh, self.manager, subscribe=subscribe)
            except BaseException:
                self.manager.close()
                raise
        except BaseException:
            self.zenoh.close()
            raise
        #: the fleet membership (service.fleet.FleetMember) while one is entered, else None
        self.fleet: Any = None
        self._closed = False

    def accounting(self) -> dict[str, int]:
        """Where every message the ingest handled went: ``handled`` and a breakdown that sums to it once idle.

        The breakdown: the ingest's own counters prefixed ``ingest:`` (:meth:`Ingest.stats` without
        ``received`` and ``routed``) plus the summed accounting of every session, live and
        retired (:meth:`SessionManager.accounting` without ``received``: ``processed:<kind>``,
        ``rejected:<reason>``, ``dropped:<reason>``, ``late:<channel>``, ``pending``). Identity
        (docs/limits.md): ``handled == sum(v for k, v in d.items() if k != "handled")``.
        """
        return combine_accounting(self.ingest.stats(), self.manager.accounting())

    def wait_idle(self, timeout: float) -> bool:
        """Wait (bounded) until the admin queue and every session have handled what they were given."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if not self.ingest.wait_idle(max(0.0, left)):
                return False
            if not self.manager.wait_idle(max(0.0, deadline - time.monotonic())):
                return False
            # a session's worker never feeds the admin queue, but the admin thread may have started a
            # session meanwhile: idle only when both are idle at once
            if self.ingest.stats()["admin_pending"] == 0:
                return True
            if time.monotonic() >= deadline:
                return False

    def close(self, timeout: float = 10.0) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.ingest.close(timeout)
            self.manager.close(timeout)
        finally:
            self.zenoh.close()

    def __enter__(self) -> "LiveService":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def combine_accounting(ingest_stats: dict[str, int], sessions: dict[str, int]) -> dict[str, int]:
    """:meth:`LiveService.accounting` from :meth:`Ingest.stats` and :meth:`SessionManager.accounting`.

    ``handled`` counts messages: the samples the ingest kept for itself (``received - routed``) plus
    what the sessions received, where a valid batch counts as its members (a rejected one as one).
    Without batches that is the ingest's ``received``."""
    routed = ingest_stats.get("routed", 0)
    taken = sessions.get("received", routed) if sessions else routed
    out: dict[str, int] = {"handled": ingest_stats.get("received", 0) - routed + taken}
    for k, v in ingest_stats.items():
        if k not in ("received", "routed"):
            out[f"ingest:{k}"] = v
    for k, v in sessions.items():
        if k != "received":
            out[k] = out.get(k, 0) + v
    return out


def main(
    listen: list[str],
    data_dir: str | Path | None,
    *,
    options: SessionOptions = SessionOptions(),
    zenoh_config_file: str | None = None,
    overrides: list[str] = (),  # type: ignore[assignment]
    ready_file: str | None = None,
    shards: int = 1,
) -> int:
    """Run the live side alone (no HTTP) until SIGTERM/SIGINT: used by ``bench-service`` and tests.

    ``shards`` > 1: this process is a Zenoh router on ``listen`` and the sessions run in that many
    shard processes (:mod:`service.shards`, docs/fleet.md "Shards"); 1 is the single process."""
    stop = threading.Event()

    def _stop(_sig: int, _frm: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    if shards > 1:
        from .shards import run_router_with_shards

        return run_router_with_shards(listen, data_dir, shards, options=options, stop=stop, ready_file=ready_file,
                                      zenoh_config_file=zenoh_config_file, overrides=overrides)
    cfg = make_config(listen=listen, config_file=zenoh_config_file, overrides=overrides)
    with LiveService(cfg, data_dir, options) as svc:
        log.info("live service listening on %s", listen)
        if ready_file:
            Path(ready_file).write_text("ready\n")
        while not stop.wait(0.2):
            pass
        log.info("live service stopping (%d sessions)", len(svc.manager.robot_ids()))
    return 0


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m service.ingest", description="sofastslam live ingest only (no HTTP)")
    p.add_argument("--zenoh-listen", action="append", default=None, help=f"endpoint (default {DEFAULT_ENDPOINT})")
    p.add_argument("--zenoh-config", default=None, help="zenoh JSON5 config file")
    p.add_argument("--cfg", action="append", default=[], help="zenoh config override KEY:JSON5")
    p.add_argument("--data-dir", default=None, help="record under DATA_DIR/recordings (default: no recording)")
    p.add_argument("--no-record", action="store_true")
    p.add_argument("--ready-file", default=None, help="write this file once listening")
    p.add_argument("--shards", type=int, default=1,
                   help="run the sessions in this many shard processes behind this one, a Zenoh router "
                        "(docs/fleet.md 'Shards'; default 1: one process)")
    p.add_argument("-v", "--verbose", action="count", default=0)
    return p.parse_args(argv)


if __name__ == "__main__":
    a = _parse_args(sys.argv[1:])
    logging.basicConfig(level=logging.WARNING - 10 * min(a.verbose, 2), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sys.exit(
        main(
            a.zenoh_listen or [DEFAULT_ENDPOINT],
            a.data_dir,
            options=SessionOptions(record=not a.no_record and a.data_dir is not None),
            zenoh_config_file=a.zenoh_config,
            overrides=a.cfg,
            ready_file=a.ready_file,
            shards=a.shards,
        )
    )
