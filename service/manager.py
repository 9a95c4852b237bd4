"""All robot sessions of a service: :class:`SessionManager` creates, restarts, looks up and closes them.

It owns the recorder's writer process (one :class:`~service.recorder.RecorderHost` for every
session's recording) and prunes old recordings (:func:`recording_files` lists a robot's files,
named ``<robot_id>-<UTC time>.mcap``). See docs/design.md, "Service internals".
"""

from __future__ import annotations

import glob
import logging
import re
import threading
from pathlib import Path
from typing import Any

from .messages import RunConfig
from .options import SessionOptions
from .recorder import RecorderHost
from .session import RobotSession, config_digest, default_config_for

__all__ = ["SessionManager", "recording_files"]

log = logging.getLogger(__name__)


def recording_files(recordings_dir: str | Path, robot_id: str) -> list[Path]:
    """The recordings of ``robot_id`` in ``recordings_dir``, oldest first: the files named
    ``<robot_id>-<UTC time>.mcap`` as sessions name them (another robot's files never match,
    even when its id starts with this one's)."""
    d = Path(recordings_dir)
    if not d.is_dir():
        return []
    pattern = re.compile(rf"^{re.escape(robot_id)}-\d{{8}}T\d{{6}}(\.\d+)?Z\.mcap$")
    return sorted((p for p in d.glob(f"{glob.escape(robot_id)}-*.mcap") if pattern.match(p.name)), key=lambda p: p.name)


class SessionManager:
    """All robot sessions of a service: create/restart on config, look up, reset, close.

    ``data_dir`` None disables recording. ``default_config`` is the base config of robots that
    stream without one (``RunConfig()`` when None).
    """

    def __init__(
        self,
        zenoh_session: Any | None,
        data_dir: str | Path | None,
        options: SessionOptions = SessionOptions(),
        default_config: RunConfig | None = None,
    ) -> None:
        self._zs = zenoh_session
        self.options = options
        self.data_dir = None if data_dir is None else Path(data_dir)
        self.default_config = default_config
        self._sessions: dict[str, RobotSession] = {}
        self._lock = threading.Lock()
        self._closers: list[threading.Thread] = []
        self._finishing: list[RobotSession] = []  # restarted sessions, until their close finishes
        self._keep: dict[str, int] = {}  # per-robot keep_recordings overrides
        self._closed = False
        self._host: RecorderHost | None = None
        if self.data_dir is not None and options.record:
            self.recordings_dir.mkdir(parents=True, exist_ok=True)
            self._host = RecorderHost()  # the writer process of every recording (spawned, ~0.5 s)

    @property
    def recordings_dir(self) -> Path:
        if self.data_dir is None:
            raise ValueError("no data_dir: this SessionManager does not record")
        return self.data_dir / "recordings"

    def _new_session(self, config: RunConfig, default: bool, digest: str | None) -> RobotSession:
        return RobotSession(
            config,
            options=self.options,
            zenoh_session=self._zs,
            recordings_dir=self.recordings_dir if (self.data_dir is not None and self.options.record) else None,
            is_default_config=default,
            received_digest=digest,
            recorder_host=self._host,
        )

    def configure(self, config: RunConfig) -> RobotSession:
        """Start the robot's session with ``config``, or restart it (the old one finishes in the background)."""
        digest = config_digest(config)
        with self._lock:
            if self._closed:
                raise RuntimeError("SessionManager is closed")
            old = self._sessions.get(config.robot_id)
            if old is not None:
                old.detach()
                self._finishing.append(old)
            new = self._new_session(config, False, digest)
            self._sessions[config.robot_id] = new
            if old is not None:
                t = threading.Thread(target=self._close_old, args=(old,), name=f"close:{config.robot_id}", daemon=True)
                self._closers = [c for c in self._closers if c.is_alive()] + [t]
                t.start()
        log.info(
            "robot %s: session %s (%s, %d particles, seed %s)",
            config.robot_id, "restarted" if old is not None else "started", new.config.estimator,
            new.config.particles, new.config.seed,
        )
        return new

    def get(self, robot_id: str) -> RobotSession | None:
        return self._sessions.get(robot_id)  # a dict read is atomic; writers hold the lock

    def set_keep_recordings(self, robot_id: str, keep: int) -> None:
        """Keep only the newest ``keep`` recordings of ``robot_id`` (0: all), overriding
        ``options.keep_recordings`` for this robot; applied whenever one of its sessions finishes."""
        if keep < 0:
            raise ValueError(f"keep: expected a count >= 0 (0 keeps all), got {keep}")
        with self._lock:
            self._keep[robot_id] = int(keep)

    def _close_old(self, old: RobotSession) -> None:
        try:
            old.close()
        finally:
            with self._lock:
                self._finishing = [c for c in self._finishing if c is not old]
        self.prune_recordings(old.robot_id)

    def prune_recordings(self, robot_id: str) -> list[Path]:
        """Delete the oldest finished recordings of ``robot_id`` beyond its keep count; returns them.

        Never deletes the live session's file, nor one a restarted session is still finishing.
        Evaluations started from a recording work on a copy, so they are not affected.
        """
        if self.data_dir is None or not self.options.record:
            return []
        with self._lock:
            keep = self._keep.get(robot_id, self.options.keep_recordings)
            if keep <= 0:
                return []
            live = self._sessions.get(robot_id)
            busy = {live.recording_path} if live is not None else set()
            busy |= {c.recording_path for c in self._finishing if c.recording_path is not None}
        files = recording_files(self.recordings_dir, robot_id)  # directory listing: outside the lock
        doomed = [p for p in files[: max(0, len(files) - keep)] if p not in busy]
        removed = []
        for p in doomed:
            try:
                p.unlink()
                removed.append(p)
            except FileNotFoundError:
                pass
            except OSError as exc:
                log.warning("robot %s: could not delete old recording %s: %s", robot_id, p, exc)
        if removed:
            log.info("robot %s: deleted %d old recording(s), keeping the newest %d", robot_id, len(removed), keep)
        return removed

    def get_or_create(self, robot_id: str) -> RobotSession:
        """The robot's session; a new one with the default config if it has none."""
        s = self._sessions.get(robot_id)
        if s is not None:
            return s
        with self._lock:
            s = self._sessions.get(robot_id)
            if s is not None:
                return s
            if self._closed:
                raise RuntimeError("SessionManager is closed")
            s = self._new_session(default_config_for(robot_id, self.default_config), True, None)
            self._sessions[robot_id] = s
        log.warning("robot %s: streaming without a config; using the default config", robot_id)
        return s

    def robot_ids(self) -> list[str]:
        with self._lock:
            return sorted(self._sessions)

    def sessions(self) -> list[RobotSession]:
        with self._lock:
            return [self._sessions[k] for k in sorted(self._sessions)]

    def reset(self, robot_id: str, pose: tuple[float, float, float] | None = None) -> None:
        s = self.get(robot_id)
        if s is None:
            raise KeyError(robot_id)
        s.reset(pose)

    def close(self, timeout: float = 10.0) -> None:
        """Close every session (each drains its queue and finishes its recording). Idempotent."""
        with self._lock:
            self._closed = True
            sessions = list(self._sessions.values())
            closers = list(self._closers)
        for s in sessions:
            s.detach()
        threads = [threading.Thread(target=s.close, args=(timeout,), daemon=True) for s in sessions]
        for t in threads:
            t.start()
        for t in threads + closers:
            t.join(timeout + 5.0)
        if self._host is not None:
            self._host.close(timeout)

    def __enter__(self) -> "SessionManager":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
