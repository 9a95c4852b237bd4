"""The live cross-check of every session of a :class:`~service.manager.SessionManager` (issue 16).

A :class:`CrosscheckHost` (docs/crosscheck-live.md) owns two supervised child processes
(``service/crosscheck_proc.py``; GTSAM holds the GIL, so neither runs in the service's process):

- the **reference** process: one causal iSAM2 stream per live session, fed the session's inputs by
  the host's *feeder* thread from each session's :class:`~service.crosscheck_tap.CrosscheckTap`
  (bounded queues; at most ``max_inflight`` inputs per session unacknowledged). Its poses are put
  on ``sofastslam/slam/<id>/reference/pose`` (``ReferencePose`` JSON) and recorded
  (``/reference/estimate``, Foxglove ``/reference/pose``).
- the **check** process: every ``every_s`` seconds of stream time and on request, the *dispatcher*
  thread takes a finished snapshot of the session's recording and has the worker run
  :mod:`service.crosscheck` over it. Requests wait in one slot per session (a newer request
  replaces a stale one: counted ``requests_dropped``); a periodic check predicted to run longer
  than its period is skipped (``checks_skipped``); after each check the dispatcher idles
  ``cpu_s * (1 / cpu - 1)`` so the worker's duty cycle stays under ``cpu`` of one core. Each
  report goes to ``sofastslam/slam/<id>/crosscheck``, the recording's ``/crosscheck`` and the
  session's history, and a verdict change is an event (``crosscheck_verdict``).

A child that dies (even SIGKILL) is restarted within about a second: the sessions go on
estimating and recording meanwhile; a lost check is counted ``checks_failed`` and asked again, a
lost reference is rebuilt from each session's recording.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import deque
from contextvars import ContextVar
from pathlib import Path
from typing import Any, Iterator

from . import foxglove_live
from .crosscheck_checks import PROC_COMMAND, CheckDispatcher, ChildProcess
from .crosscheck_tap import CrosscheckState, CrosscheckTap
from .messages_crosscheck import CrosscheckReport, ReferencePose
from .recorder_proc import RecorderError, WriterProcess

__all__ = ["CrosscheckHost", "PROC_COMMAND"]

log = logging.getLogger(__name__)

_building: ContextVar["CrosscheckHost | None"] = ContextVar("crosscheck_building", default=None)
_BATCH = 512  # inputs per message to the reference process


class CrosscheckHost(CheckDispatcher):
    """See the module doc. ``every_s`` > 0 (stream seconds between periodic checks), ``cpu`` in (0, 1]."""

    def __init__(
        self, zenoh_session: Any | None, events: Any, *, every_s: float, cpu: float, tmp_dir: Path,
        feed_period_s: float = 0.05, max_inflight: int = 4096, behind_retry_s: float = 2.0,
        max_queue: int = 20_000, command: tuple[str, ...] = PROC_COMMAND,
    ) -> None:
        if not every_s >= 0 or not 0 < cpu <= 1:
            raise ValueError(f"cross-check: expected every_s >= 0 and 0 < cpu <= 1, got {every_s}, {cpu}")
        self._zs = zenoh_session
        self._events = events
        self.every_s = float(every_s)
        self.cpu = float(cpu)
        self._tmp = Path(tmp_dir)
        self._period = feed_period_s
        self._max_inflight = max_inflight
        self._retry_s = behind_retry_s
        #: inputs a session's tap queues at most (beyond: ``behind``, rebuilt from the recording)
        self.max_queue = int(max_queue)
        self._lock = threading.Lock()
        self._live: list[CrosscheckTap] = []  # taps fed by the feeder, until closed and drained
        self._by_robot: dict[str, CrosscheckTap] = {}  # the newest tap of every robot (state for readers)
        self._by_key: dict[int, CrosscheckTap] = {}
        self._requests: deque[tuple[CrosscheckTap, bool]] = deque()  # (tap, periodic): one per tap at most
        self._wake = threading.Condition(self._lock)
        self._stop = threading.Event()
        self.reference = ChildProcess("reference", self._on_ref_note, command)
        self.check = ChildProcess("check", lambda *a: None, command)
        self._ref_generation = 0
        self._threads: list[threading.Thread] = []
        self._started = False
        #: the check worker's busy seconds (its CPU per check) and the dispatcher's idle seconds after them
        self.busy_s = 0.0
        self.idle_s = 0.0
        #: the robot whose check the worker is running now (None between checks)
        self.running: str | None = None

    # ------------------------------------------------------------------ sessions
    @contextlib.contextmanager
    def building(self) -> Iterator[None]:
        """Sessions built inside this block (by this host's manager, on this thread) get a tap."""
        token = _building.set(self)
        try:
            yield
        finally:
            _building.reset(token)

    def tap_for(self, robot_id: str, config: Any) -> CrosscheckTap | None:
        """The tap factory registered with service/session_taps.py (None for other managers' sessions)."""
        if _building.get() is not self or self._stop.is_set():
            return None
        tap = CrosscheckTap(robot_id, config, max_queue=self.max_queue)
        with self._lock:
            self._live.append(tap)
            self._by_robot[robot_id] = tap
            self._by_key[tap.key] = tap
            if not self._started:
                self._started = True
                for name, fn in (("feeder", self._feed_loop), ("dispatcher", self._check_loop)):
                    t = threading.Thread(target=fn, name=f"crosscheck-{name}", daemon=True)
                    t.start()
                    self._threads.append(t)
        return tap

    def state(self, robot_id: str) -> CrosscheckState | None:
        tap = self._by_robot.get(robot_id)
        return None if tap is None else tap.state(enabled=True, every_s=self.every_s, cpu=self.cpu)

    def latest(self, robot_id: str) -> CrosscheckReport | None:
        tap = self._by_robot.get(robot_id)
        return None if tap is None else tap.latest()

    def request(self, robot_id: str) -> bool:
        """Ask for a check of the robot's session now; False when it has no live session here."""
        tap = self._by_robot.get(robot_id)
        if tap is None or tap.closed:
            return False
        self._enqueue(tap, periodic=False)
        return True

    def pids(self) -> dict[str, int | None]:
        return {"reference": self.reference.pid, "check": self.check.pid}

    # ------------------------------------------------------------------ feeder (reference process)
    def _feed_loop(self) -> None:
        while not self._stop.wait(self._period):
            try:
                self._feed_once()
            except Exception:  # noqa: BLE001 - the feeder never ends: logged, next tick
                log.exception("cross-check feeder error (continuing)")

    def _feed_once(self) -> None:
        with self._lock:
            taps = list(self._live)
        if not taps:
            return
        ref = self.reference.get()
        if ref is not None and self.reference.generation != self._ref_generation:
            if self._ref_generation:  # a restarted process has no stream: rebuild each from its recording
                for tap in taps:
                    tap.opened, tap.inflight = False, 0
                    if not tap.is_behind and tap.resume_at is None:
                        with tap.lock:
                            tap.is_behind = True
                            tap.queue.clear()
                        tap.behind_since = None
            self._ref_generation = self.reference.generation
        now = time.monotonic()
        for tap in taps:
            self._schedule(tap)
            if tap.closed and not tap.queue:
                with self._lock:
                    self._live.remove(tap)
                if ref is not None:
                    self._send(ref, ("close", tap.key))
                continue
            if ref is None:
                continue
            if tap.is_behind:
                if tap.behind_since is None:
                    tap.behind_since = now
                    self._behind_event(tap)
                if now - tap.behind_since >= self._retry_s and tap.inflight == 0:
                    self._replay(ref, tap)
                continue
            if not tap.opened:  # a new session: its queue holds every input since its start
                if not self._send(ref, ("open", tap.key, tap.robot_id, tap.config_json)):
                    continue
                tap.opened = True
            while tap.inflight < self._max_inflight and tap.queue:
                items = tap.take(_BATCH)
                tap.inflight += len(items)
                tap.c["inputs_sent"] += len(items)
                if not self._send(ref, ("items", tap.key, items)):
                    break

    def _send(self, proc: WriterProcess, msg: tuple[Any, ...]) -> bool:
        try:
            proc.send(msg)
            return True
        except RecorderError:
            return False

    def _replay(self, ref: WriterProcess, tap: CrosscheckTap) -> None:
        """Rebuild the tap's reference from its recording, then feed it live again."""
        n = tap.resume()
        try:
            paths = self._snapshot(tap, f"replay-{tap.key}")
        except Exception as exc:  # noqa: BLE001 - recorder down or not recording: retried later
            with tap.lock:
                tap.is_behind, tap.resume_at = True, None
            tap.behind_since = time.monotonic()
            log.warning("robot %s: cross-check cannot rebuild its reference yet: %s", tap.robot_id, exc)
            return
        try:
            count, last, failed = ref.call(("replay", tap.key, tap.robot_id, tap.config_json,
                                            [str(p) for p in paths], n, tap.last_ref_stamp), 600.0)
        except RecorderError as exc:
            log.warning("robot %s: cross-check reference rebuild failed: %s", tap.robot_id, exc)
            with tap.lock:
                tap.is_behind, tap.resume_at = True, None
            tap.behind_since = time.monotonic()
            return
        finally:
            paths[-1].unlink(missing_ok=True)
        tap.reference_failed = failed
        if count < n:
            log.warning("robot %s: the recording had %d of %d inputs for the reference", tap.robot_id, count, n)
        tap.opened, tap.inflight, tap.resume_at, tap.behind_since = True, 0, None, None
        tap.c["reference_restarts"] += 1
        self._publish_poses(tap, last)

    def _on_ref_note(self, _proc: Any, kind: str, key: Any, value: Any) -> None:
        tap = self._by_key.get(key)
        if tap is None:
            return
        if kind == "done":
            n, errors, failed = value
            tap.inflight = max(0, tap.inflight - n)
            tap.c["inputs_skipped"] = errors
            tap.reference_failed = failed
        elif kind == "poses":
            self._publish_poses(tap, value)

    def _publish_poses(self, tap: CrosscheckTap, poses: list[tuple[int, bytes, float, float, float]]) -> None:
        """Record every new keyframe's pose (a rebuild's too: the recording misses none); put the latest on Zenoh."""
        fresh = [p for p in poses if p[0] > tap.last_ref_stamp]
        if not fresh:
            return
        rec = None if tap.session is None else tap.session.recorder
        for stamp, data, x, y, th in fresh:
            if rec is not None:
                try:
                    rec.write_reference(stamp, data, x, y, th)
                except RecorderError:
                    pass  # the session's recording is closed
            foxglove_live.write_reference(tap.robot_id, stamp, data, x, y, th)  # never raises
        tap.last_ref_stamp = fresh[-1][0]
        tap.reference = ReferencePose.model_validate_json(fresh[-1][1])
        tap.c["reference_poses"] += len(fresh)
        self._put(f"sofastslam/slam/{tap.robot_id}/reference/pose", fresh[-1][1])

    def _put(self, key: str, data: bytes) -> None:
        if self._zs is None:
            return
        try:
            import zenoh

            self._zs.put(key, data, congestion_control=zenoh.CongestionControl.DROP)
        except Exception as exc:  # noqa: BLE001 - the zenoh session may be closing
            log.debug("cross-check put %s failed: %s", key, exc)

    def _behind_event(self, tap: CrosscheckTap) -> None:
        self._events.emit(
            tap.robot_id, "crosscheck_behind",
            f"robot {tap.robot_id}: the cross-check's reference fell behind the stream (its queue of "
            f"{tap.max_queue} inputs overflowed or its process restarted); it is rebuilt from the recording",
            reason="behind", throttle_s=10.0, inputs=tap.seen,
        )

    # ------------------------------------------------------------------ end
    def close(self) -> None:
        self._stop.set()
        with self._lock:
            self._wake.notify_all()
        for t in self._threads:
            t.join(5.0)
        self.reference.close()
        self.check.close()
