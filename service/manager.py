"""All robot sessions of a service: :class:`SessionManager` creates, restarts, looks up and closes them.

It owns the recorder's writer process (one :class:`~service.recorder.RecorderHost` for every
session's recording), the :class:`~service.events.EventPublisher` of session events, the byte
budget shared by every session's input queue, and prunes old recordings (:func:`recording_files`
lists a robot's files, named ``<robot_id>-<UTC time>.mcap``) to the newest ``keep_recordings`` per
robot: at start (files of earlier runs of the service), when a session starts or finishes, and at close.

Admission: a config or a robot's first message starts a session only within the limits of
:class:`~service.options.SessionOptions` (``max_particles``, ``max_sessions``,
``max_starts_per_minute``); beyond them :class:`ConfigRejected` names the limit and its ``serve``
flag. A replacement session is built completely before it takes the robot's place, so a config
that fails (estimator, recorder) leaves the running session untouched; the failure is noted on
it (``SessionStatus.config_errors``) and published as a ``config_rejected`` event. Sessions that
were replaced or closed keep counting in :meth:`SessionManager.accounting`. See docs/limits.md
and docs/design.md, "Service internals".
"""

from __future__ import annotations

import contextlib
import glob
import logging
import re
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

from .crosscheck_host import CrosscheckHost
from .events import EventPublisher
from .manager_limits import ConfigRejected, StartLimiter, check_particles, flag_text
from .mcap_snapshot import finish_unfinished
from .messages import RunConfig
from .options import ByteBudget, RateLimitedLog, SessionOptions
from .recorder import RecorderHealth, RecorderHost
from .messages_crosscheck import CrosscheckReport
from .session import RobotSession, config_digest, default_config_for
from .session_pool import WorkerPool
from .session_taps import register_tap_factory

__all__ = ["SessionManager", "ConfigRejected", "recording_files", "recorded_robots"]

log = logging.getLogger(__name__)


_RECORDING_NAME = re.compile(r"^([A-Za-z0-9_-]{1,64})-\d{8}T\d{6}(\.\d+)?Z\.mcap$")


def recorded_robots(recordings_dir: str | Path) -> list[str]:
    """The robot ids that have recordings (``<robot_id>-<UTC time>.mcap``) in ``recordings_dir``, sorted."""
    d = Path(recordings_dir)
    if not d.is_dir():
        return []
    return sorted({m.group(1) for p in d.glob("*.mcap") if (m := _RECORDING_NAME.fullmatch(p.name))})


def recording_files(recordings_dir: str | Path, robot_id: str) -> list[Path]:
    """The recordings of ``robot_id`` in ``recordings_dir``, oldest first: the files named
    ``<robot_id>-<UTC time>.mcap`` as sessions name them (another robot's files never match,
    even when its id starts with this one's)."""
    d = Path(recordings_dir)
    if not d.is_dir():
        return []
    pattern = re.compile(rf"^{re.escape(robot_id)}-\d{{8}}T\d{{6}}(\.\d+)?Z\.mcap$")
    return sorted((p for p in d.glob(f"{glob.escape(robot_id)}-*.mcap") if pattern.fullmatch(p.name)), key=lambda p: p.name)


class SessionManager:
    """All robot sessions of a service: create/restart on config, look up, reset, close.

    ``data_dir`` None disables recording. ``default_config`` is the base config of robots that
    stream without one (``RunConfig()`` when None). Thread-safe; session creation is serialised
    (one at a time) and runs outside the lock that guards lookups and listings.
    """

    def __init__(
        self,
        zenoh_session: Any | None,
        data_dir: str | Path | None,
        options: SessionOptions = SessionOptions(),
        default_config: RunConfig | None = None,
    ) -> None:
        if default_config is not None:
            check_particles(default_config, options)
        self._zs = zenoh_session
        self.options = options
        self.data_dir = None if data_dir is None else Path(data_dir)
        self.default_config = default_config
        self.events = EventPublisher(zenoh_session)
        #: bytes queued over every session's input queue (``options.total_queue_bytes``)
        self.budget = ByteBudget(options.total_queue_bytes)
        self._sessions: dict[str, RobotSession] = {}
        self._lock = threading.Lock()  # guards the dicts and lists below; never held while building a session
        self._create_lock = threading.Lock()  # one session built at a time (limits checked consistently)
        self._starts = StartLimiter(options.max_starts_per_minute)
        self._closers: list[threading.Thread] = []
        self._finishing: list[RobotSession] = []  # replaced sessions, until their close finishes
        self._retired: Counter[str] = Counter()  # summed accounting of sessions whose close finished
        self._keep: dict[str, int] = {}  # per-robot keep_recordings overrides
        self._rlog = RateLimitedLog(log)
        self._closed = False
        #: the worker threads every session's passes run on (None: a thread per session)
        self.pool = WorkerPool(options.worker_threads) if options.worker_threads > 0 else None
        self._host: RecorderHost | None = None
        if self.data_dir is not None and options.record:
            self.recordings_dir.mkdir(parents=True, exist_ok=True)
            # files left unfinished by an earlier kill -9 of service and writer together (no writer has them open yet)
            finished = finish_unfinished(self.recordings_dir)
            if finished:
                log.info("finished %d recording(s) left unfinished by an earlier run", len(finished))
            for rid in recorded_robots(self.recordings_dir):  # keep_recordings holds across restarts
                self.prune_recordings(rid)
            # the writer process of every recording (~0.5 s to start)
            self._host = RecorderHost(on_restart=self._on_recorder_restart)
        #: the live GTSAM cross-check (docs/crosscheck-live.md): on with crosscheck_every_s > 0 and a recording
        self.crosscheck: CrosscheckHost | None = None
        self._untap = None
        if options.crosscheck_every_s > 0 and self._records:
            self.crosscheck = CrosscheckHost(zenoh_session if options.publish else None, self.events, every_s=options.crosscheck_every_s,
                                             cpu=options.crosscheck_cpu, tmp_dir=self.data_dir / "run" / "crosscheck")
            self._untap = register_tap_factory(self.crosscheck.tap_for)

    @property
    def recordings_dir(self) -> Path:
        if self.data_dir is None:
            raise ValueError("no data_dir: this SessionManager does not record")
        return self.data_dir / "recordings"

    @property
    def _records(self) -> bool:
        return self.data_dir is not None and self.options.record

    # ------------------------------------------------------------------ creation
    def configure(self, config: RunConfig) -> RobotSession:
        """Start the robot's session with ``config``, or restart it (the old one finishes in the background).

        Raises :class:`ConfigRejected` when the config is over a limit (``max_particles``,
        ``max_sessions`` for a new robot, ``restart_rate``) or the session cannot be built
        (``config_error``); the robot's running session, if any, is untouched then, and the
        rejection is noted on it and published as an event. ``RuntimeError`` once closed.
        """
        try:
            return self._start(config, default=False)
        except ConfigRejected as exc:
            self.note_config_rejected(config.robot_id, exc.reason, exc.message)
            raise

    def get_or_create(self, robot_id: str) -> RobotSession:
        """The robot's session; a new one with the default config if it has none.

        Raises :class:`ConfigRejected` (``max_sessions``, ``restart_rate``, ``max_particles``,
        ``config_error``) when no session can be started for it; ``RuntimeError`` once closed.
        """
        s = self._sessions.get(robot_id)
        if s is not None:
            return s
        return self._start(default_config_for(robot_id, self.default_config), default=True)

    def _start(self, config: RunConfig, *, default: bool) -> RobotSession:
        rid = config.robot_id
        with self._create_lock:
            with self._lock:
                if self._closed:
                    raise RuntimeError("SessionManager is closed")
                old = self._sessions.get(rid)
                n_live = len(self._sessions)
            if default and old is not None:
                return old  # created meanwhile by another caller
            if old is None and n_live >= self.options.max_sessions:
                raise ConfigRejected(
                    "max_sessions",
                    f"robot {rid}: {n_live} sessions are running; expected at most {self.options.max_sessions} "
                    f"({flag_text('max_sessions')}); no session started",
                )
            check_particles(config, self.options)
            self._starts.check(rid)
            self._starts.record(rid)  # an attempt counts even if the build fails (each costs a build)
            new = self._build(config, default)
            with self._lock:
                closed = self._closed
                if not closed:
                    self._sessions[rid] = new
                    if old is not None:
                        self._finishing.append(old)
            if closed:
                new.close()
                raise RuntimeError("SessionManager is closed")
            if old is not None:
                old.detach()  # after the replacement has declared its outputs: the robot's keys never go dark
                t = threading.Thread(target=self._close_old, args=(old,), name=f"close:{rid}", daemon=True)
                with self._lock:
                    self._closers = [c for c in self._closers if c.is_alive()] + [t]
                t.start()
        self.prune_recordings(rid)  # the new file is among the newest kept; the live and finishing files stay
        kind = "session_restarted" if old is not None else "session_started"
        what = "restarted" if old is not None else "started"
        if default:
            log.warning("robot %s: streaming without a config; using the default config", rid)
        log.info(
            "robot %s: session %s (%s, %d particles, seed %s)", rid, what, new.config.estimator,
            new.config.particles, new.config.seed,
        )
        self.events.emit(
            rid, kind, f"robot {rid}: session {what} ({new.config.estimator}, {new.config.particles} particles)",
            default_config=default, particles=new.config.particles, seed=new.config.seed,
        )
        return new

    def _build(self, config: RunConfig, default: bool) -> RobotSession:
        """A complete new session, or ConfigRejected(config_error); a recording file the failed attempt
        created is deleted, and the message names no server path (it reaches the status and events)."""
        rid = config.robot_id
        before = set(recording_files(self.recordings_dir, rid)) if self._records else set()
        try:
            with self.crosscheck.building() if self.crosscheck is not None else contextlib.nullcontext():
                return RobotSession(
                    config,
                    options=self.options,
                    zenoh_session=self._zs,
                    recordings_dir=self.recordings_dir if self._records else None,
                    is_default_config=default,
                    received_digest=None if default else config_digest(config),
                    recorder_host=self._host,
                    events=self.events,
                    budget=self.budget,
                    pool=self.pool,
                )
        except Exception as exc:  # noqa: BLE001 - estimator, RNG or recorder: reported, never fatal
            if self._records:
                for p in set(recording_files(self.recordings_dir, rid)) - before:
                    try:
                        p.unlink()
                    except OSError as e:
                        log.warning("robot %s: could not delete the file of a session that failed: %s", rid, e)
            why = f"{type(exc).__name__}: {self._no_paths(str(exc))}"
            raise ConfigRejected("config_error", f"robot {rid}: cannot start a session with this config: {why}") \
                from exc

    def _no_paths(self, text: str) -> str:
        """``text`` with the data directory replaced by ``<data-dir>`` (errors shown to clients name no server path)."""
        if self.data_dir is None:
            return text
        forms = {str(self.data_dir.resolve()), str(self.data_dir.absolute()), str(self.data_dir)}
        for d in sorted(forms, key=len, reverse=True):  # the longest first: no partial replacement
            text = text.replace(d, "<data-dir>")
        return text

    def note_config_rejected(self, robot_id: str, reason: str, message: str) -> None:
        """Note a rejected config on the robot's running session (if any) and publish a ``config_rejected`` event."""
        s = self._sessions.get(robot_id)
        if s is not None:
            s.note_config_error(reason, message)
        self.events.emit(robot_id, "config_rejected", message, reason=reason, throttle_s=1.0)
        self._rlog.warning(f"config_rejected:{reason}", "robot %s: config rejected (%s): %s", robot_id, reason, message)

    # ------------------------------------------------------------------ lookups
    def get(self, robot_id: str) -> RobotSession | None:
        return self._sessions.get(robot_id)  # a dict read is atomic; writers hold the lock

    def at_capacity(self) -> bool:
        """True while ``options.max_sessions`` sessions are running (a new robot would be refused)."""
        return len(self._sessions) >= self.options.max_sessions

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

    def crosscheck_latest(self, robot_id: str) -> CrosscheckReport | None:
        """The robot's latest live cross-check report (None: cross-check off, unknown robot, or no check yet)."""
        return None if self.crosscheck is None else self.crosscheck.latest(robot_id)

    def recorder_health(self) -> RecorderHealth | None:
        """The writer process's :class:`~service.recorder.RecorderHealth`; None when not recording."""
        return None if self._host is None else self._host.health()

    def _on_recorder_restart(self, moved: list[tuple[Path, Path]]) -> None:
        """RecorderHost callback after it restarted its writer: one ``recorder_restarted`` event per live
        session, naming its old and new file (names only) when its recording is among ``moved``."""
        by_old = {str(old): (old, new) for old, new in moved}
        by_new = {str(new): (old, new) for old, new in moved}
        for s in self.sessions():
            cur = s.recording_path  # follows the recorder: already the new file, or still the old one
            old, new = by_new.get(str(cur)) or by_old.get(str(cur)) or (None, None)
            self.events.emit(
                s.robot_id, "recorder_restarted",
                f"robot {s.robot_id}: the recording writer restarted; the recording continues in a new file",
                reason="writer_restarted",
                old_file=None if old is None else Path(old).name, new_file=None if new is None else Path(new).name,
            )

    # ------------------------------------------------------------------ accounting
    def accounting(self) -> dict[str, int]:
        """Summed :meth:`RobotSession.accounting` of every session this manager ran: live, being
        finished after a restart, and retired (their final counts). Keys as the sessions' own."""
        with self._lock:  # a session moves from finishing to retired under this lock: never counted twice
            out = Counter(self._retired)
            for s in list(self._sessions.values()) + self._finishing:
                out.update(s.accounting())
        return dict(out)

    def wait_idle(self, timeout: float) -> bool:
        """Wait until every session (live or finishing) has processed what it was given."""
        deadline = time.monotonic() + timeout
        with self._lock:
            sessions = list(self._sessions.values()) + list(self._finishing)
        return all(s.wait_idle(max(0.0, deadline - time.monotonic())) for s in sessions)

    # ------------------------------------------------------------------ recordings
    def set_keep_recordings(self, robot_id: str, keep: int) -> None:
        """Keep only the newest ``keep`` recordings of ``robot_id`` (0: all), overriding
        ``options.keep_recordings`` for this robot; applied at once (files left by earlier runs of the
        service included), whenever one of its sessions starts or finishes, and at close."""
        if keep < 0:
            raise ValueError(f"keep: expected a count >= 0 (0 keeps all), got {keep}")
        with self._lock:
            self._keep[robot_id] = int(keep)
        self.prune_recordings(robot_id)

    def _close_old(self, old: RobotSession) -> None:
        try:
            old.close()
        except Exception:  # noqa: BLE001 - a thread of its own: log, and still retire the session
            log.exception("robot %s: closing the replaced session failed", old.robot_id)
        try:
            final = old.accounting()
        except Exception:  # noqa: BLE001
            log.exception("robot %s: accounting of the replaced session unavailable", old.robot_id)
            final = {}
        with self._lock:  # out of finishing and into retired at once (accounting() never counts it twice)
            self._finishing = [c for c in self._finishing if c is not old]
            self._retired.update(final)
        self.prune_recordings(old.robot_id)

    def prune_recordings(self, robot_id: str) -> list[Path]:
        """Delete the oldest finished recordings of ``robot_id`` beyond its keep count; returns them.

        Never deletes the live session's file, nor one a restarted session is still finishing.
        Evaluations started from a recording work on a copy, so they are not affected.
        """
        return self._prune(robot_id, spare_live=True)

    def _prune(self, robot_id: str, *, spare_live: bool) -> list[Path]:
        if self.data_dir is None or not self.options.record:
            return []
        with self._lock:
            keep = self._keep.get(robot_id, self.options.keep_recordings)
            if keep <= 0:
                return []
            live = self._sessions.get(robot_id) if spare_live else None
            busy = {live.recording_path} if live is not None else set()
            if spare_live:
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

    def close(self, timeout: float = 10.0) -> None:
        """Close every session (each drains its queue and finishes its recording). Idempotent."""
        if self._untap is not None:
            self._untap()
        with self._lock:
            self._closed = True
            sessions = list(self._sessions.values()) + list(self._finishing)  # close is idempotent
            closers = list(self._closers)
        for s in sessions:
            s.detach()
        threads = [threading.Thread(target=s.close, args=(timeout,), daemon=True) for s in sessions]
        for t in threads:
            t.start()
        for t in threads + closers:
            t.join(timeout + 5.0)
        if self.pool is not None:
            self.pool.close(timeout)
        if self.crosscheck is not None:  # before the recorder: its last outputs go into the recordings
            self.crosscheck.close()
        if self._host is not None:
            self._host.close(timeout)
        if self._records:  # every session has finished its file: none is live any more
            for rid in recorded_robots(self.recordings_dir):
                self._prune(rid, spare_live=False)

    def __enter__(self) -> "SessionManager":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

