"""Zenoh ingest: validate every robot message and route it to the robot's session.

One subscriber on ``sofastslam/robots/**`` (so one publisher's messages keep their order
across channels: a config sent before the first control is applied before it). The key
``sofastslam/robots/<id>/<channel>`` names the robot and the channel:

============================  =============================================================
``.../<id>/config``           :class:`~service.messages.RunConfig`: starts or restarts the session
``.../<id>/control``          :class:`~service.messages.Control`
``.../<id>/observations``     :class:`~service.messages.Observations`
``.../<id>/truth``            :class:`~service.messages.GroundTruth` (recorded, not used online)
``.../<id>/truth/map``        :class:`~service.messages.TrueMap` (recorded)
============================  =============================================================

Payloads are JSON, parsed with :func:`service.messages.parse`. A message that fails
validation is rejected, counted per reason (on the robot's session when the robot id is
valid, else in :meth:`Ingest.stats`), logged at most once per reason per minute, and changes
no state. A robot that streams without a config gets the default config (see
:meth:`service.session.SessionManager.get_or_create`). A config whose ``robot_id`` differs
from the key's is rejected (``robot_id_mismatch``).

:class:`LiveService` bundles a Zenoh session, a :class:`~service.session.SessionManager` and an
:class:`Ingest` (what ``sofastslam serve`` runs); ``python -m service.ingest`` runs it alone.
"""

from __future__ import annotations

import argparse
import logging
import re
import signal
import sys
import threading
from collections import Counter
from pathlib import Path
from typing import Any

from .messages import Control, GroundTruth, MessageError, Observations, RunConfig, TrueMap, parse
from .session import KEY_PREFIX, RateLimitedLog, SessionManager, SessionOptions
from .zenoh_config import DEFAULT_ENDPOINT, exposure_warnings, make_config

__all__ = ["Ingest", "LiveService", "CHANNELS", "ROBOT_ID_RE", "main"]

log = logging.getLogger(__name__)

ROBOT_ID_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")

#: channel suffix -> (session kind, model)
CHANNELS: dict[str, tuple[str, type]] = {
    "config": ("config", RunConfig),
    "control": ("control", Control),
    "observations": ("observations", Observations),
    "truth": ("truth", GroundTruth),
    "truth/map": ("truth_map", TrueMap),
}


class Ingest:
    """Subscribe to ``sofastslam/robots/**`` and route validated messages to ``manager``.

    Use as a context manager or call :meth:`close` (undeclares the subscriber). With
    ``zenoh_session`` None nothing is subscribed and :meth:`handle` is the only input.
    """

    def __init__(self, zenoh_session: Any, manager: SessionManager, *, key_prefix: str = KEY_PREFIX) -> None:
        self.manager = manager
        self._prefix = f"{key_prefix}/robots/"
        self._rlog = RateLimitedLog(log)
        self._stats: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._sub = (
            None if zenoh_session is None else zenoh_session.declare_subscriber(f"{key_prefix}/robots/**", self._on_sample)
        )

    def stats(self) -> dict[str, int]:
        """Counters of messages that could not be attributed to a robot, and totals."""
        with self._lock:
            return dict(self._stats)

    def _count(self, key: str) -> None:
        with self._lock:
            self._stats[key] += 1

    def _on_sample(self, sample: Any) -> None:
        try:
            self.handle(str(sample.key_expr), sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - an exception here would only reach zenoh's thread
            log.exception("ingest: unexpected error on %s", sample.key_expr)
            self._count("internal_error")

    def handle(self, key: str, payload: bytes) -> bool:
        """Validate and route one message; returns True when it was accepted into a session."""
        self._count("received")
        if not key.startswith(self._prefix):
            self._count("unknown_key")
            return False
        robot_id, _, channel = key[len(self._prefix):].partition("/")
        if not ROBOT_ID_RE.match(robot_id):
            self._count("invalid_robot_id")
            self._rlog.warning(
                "invalid_robot_id", "ingest: key %r: robot id must match %s; message rejected", key, ROBOT_ID_RE.pattern
            )
            return False
        spec = CHANNELS.get(channel)
        if spec is None:
            self._reject(robot_id, "unknown_channel", f"key {key!r}: expected one of the channels {sorted(CHANNELS)}")
            return False
        kind, model = spec
        try:
            msg = parse(model, payload)
        except MessageError as exc:
            self._reject(robot_id, exc.reason, f"{channel}: {exc}")
            return False
        if kind == "config":
            if msg.robot_id != robot_id:
                self._reject(
                    robot_id, "robot_id_mismatch",
                    f"config robot_id {msg.robot_id!r} does not match the key's robot id {robot_id!r}",
                )
                return False
            try:
                self.manager.configure(msg)
            except Exception as exc:  # noqa: BLE001 - e.g. an estimator that cannot be built
                self._reject(robot_id, "config_error", f"config: cannot start the session: {exc}")
                return False
            self._count("configs")
            return True
        try:
            session = self.manager.get_or_create(robot_id)
        except RuntimeError:  # manager closing
            self._count("closed")
            return False
        return session.submit(kind, msg, payload)

    def _reject(self, robot_id: str, reason: str, text: str) -> None:
        session = self.manager.get(robot_id)
        if session is not None:
            session.count_rejected(reason)
        else:
            self._count(f"rejected_{reason}")
        self._rlog.warning(f"reject:{reason}", "ingest: robot %s: rejected (%s): %s", robot_id, reason, text)

    def close(self) -> None:
        sub, self._sub = self._sub, None
        if sub is not None:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - the zenoh session may be closed already
                log.debug("ingest: undeclare failed", exc_info=True)

    def __enter__(self) -> "Ingest":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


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
    ) -> None:
        import zenoh

        for w in exposure_warnings(zenoh_config):
            log.warning("%s", w)
        self.zenoh = zenoh.open(zenoh_config)
        try:
            self.manager = SessionManager(self.zenoh, data_dir, options, default_config)
            self.ingest = Ingest(self.zenoh, self.manager)
        except BaseException:
            self.zenoh.close()
            raise
        self._closed = False

    def close(self, timeout: float = 10.0) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.ingest.close()
            self.manager.close(timeout)
        finally:
            self.zenoh.close()

    def __enter__(self) -> "LiveService":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def main(
    listen: list[str],
    data_dir: str | Path | None,
    *,
    options: SessionOptions = SessionOptions(),
    zenoh_config_file: str | None = None,
    overrides: list[str] = (),  # type: ignore[assignment]
    ready_file: str | None = None,
) -> int:
    """Run the live side alone (no HTTP) until SIGTERM/SIGINT: used by ``bench-service`` and tests."""
    cfg = make_config(listen=listen, config_file=zenoh_config_file, overrides=overrides)
    stop = threading.Event()

    def _stop(_sig: int, _frm: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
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
        )
    )
