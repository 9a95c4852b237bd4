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

Payloads are JSON, validated with :func:`service.messages.parse` (pydantic), each exactly once
and never re-serialised. A message that fails validation is rejected, counted per reason (on
the robot's session when it has one, else in :meth:`Ingest.stats`), logged at most once per
reason per minute, and changes no state. Configs, and the first message of a robot without a
session, are validated on the subscriber's callback thread; every other data message is only
routed there (one dict lookup) and validated by its session's worker
(:meth:`~service.session.RobotSession.submit_raw`), so the callback thread and the worker do not
compete for the GIL per message. A robot that streams without a config gets the default config (see
:meth:`service.manager.SessionManager.get_or_create`). A config whose ``robot_id`` differs
from the key's is rejected (``robot_id_mismatch``).

:class:`LiveService` bundles a Zenoh session, a :class:`~service.manager.SessionManager` and an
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
from .manager import SessionManager
from .options import RateLimitedLog, SessionOptions
from .session import KEY_PREFIX
from .zenoh_config import DEFAULT_ENDPOINT, exposure_warnings, make_config

__all__ = ["Ingest", "LiveService", "CHANNELS", "ROBOT_ID_RE", "main"]

log = logging.getLogger(__name__)

ROBOT_ID_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")

_MAX_ROUTES = 4096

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
        # key -> (robot_id, channel, kind, model) of keys already seen to be valid: the hot path
        # is one dict lookup instead of a prefix check, a split, a regex and a channel lookup.
        self._routes: dict[str, tuple[str, str, str, type]] = {}
        # Messages handled; not under the lock: handle() runs on the subscriber's single callback
        # thread (direct callers from several threads at once may undercount this statistic only).
        self._received = 0
        self._sub = (
            None if zenoh_session is None else zenoh_session.declare_subscriber(f"{key_prefix}/robots/**", self._on_sample)
        )

    def stats(self) -> dict[str, int]:
        """Counters of messages that could not be attributed to a robot, and totals."""
        with self._lock:
            out = dict(self._stats)
        out["received"] = self._received
        return out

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
        """Route one message; returns True when it was taken by a session.

        A config is validated here (it starts or restarts the session before the next
        message is routed), and so is the first message of a robot without a session (only a
        valid one starts a default-config session). Any other data message is queued as
        received and validated by its session's worker
        (:meth:`~service.session.RobotSession.submit_raw`): rejected there, counted per reason
        on the session, and it changes no state.
        """
        self._received += 1
        route = self._routes.get(key)
        if route is None:
            route = self._route(key)
            if route is None:
                return False
        robot_id, channel, kind, model = route
        if kind == "config":
            return self._configure(robot_id, payload)
        session = self.manager.get(robot_id)
        if session is None:  # the robot's first message: only a valid one starts a (default) session
            return self._first_message(robot_id, channel, kind, model, payload)
        return session.submit_raw(kind, model, payload, channel)

    def _first_message(self, robot_id: str, channel: str, kind: str, model: type, payload: bytes) -> bool:
        try:
            msg = parse(model, payload)
        except MessageError as exc:
            self._reject(robot_id, exc.reason, f"{channel}: {exc}")
            return False
        try:
            session = self.manager.get_or_create(robot_id)
        except RuntimeError:  # manager closing
            self._count("closed")
            return False
        return session.submit(kind, msg, payload)

    def _configure(self, robot_id: str, payload: bytes) -> bool:
        try:
            msg = parse(RunConfig, payload)
        except MessageError as exc:
            self._reject(robot_id, exc.reason, f"config: {exc}")
            return False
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

    def _route(self, key: str) -> tuple[str, str, str, type] | None:
        """Check a key not seen before: its route, or None (rejected and counted)."""
        if not key.startswith(self._prefix):
            self._count("unknown_key")
            return None
        robot_id, _, channel = key[len(self._prefix):].partition("/")
        if not ROBOT_ID_RE.match(robot_id):
            self._count("invalid_robot_id")
            self._rlog.warning(
                "invalid_robot_id", "ingest: key %r: robot id must match %s; message rejected", key, ROBOT_ID_RE.pattern
            )
            return None
        spec = CHANNELS.get(channel)
        if spec is None:
            self._reject(robot_id, "unknown_channel", f"key {key!r}: expected one of the channels {sorted(CHANNELS)}")
            return None
        route = (robot_id, channel, spec[0], spec[1])
        if len(self._routes) >= _MAX_ROUTES:  # bounded: many robot ids only cost a re-check
            self._routes.clear()
        self._routes[key] = route
        return route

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
