"""One live session's side of the cross-check: its tap (the feed) and its state (reports, counters).

:class:`CrosscheckTap` is the session tap (service/session_taps.py) the
:class:`~service.crosscheck_host.CrosscheckHost` gives every session of its manager. The session's
worker calls it after the recorder, with the same arguments; it never blocks and never waits for
the cross-check: every input (its JSON as received) goes into a bounded queue that the host's
feeder thread ships to the reference process. When the queue is full the robot's reference is
marked ``behind``: the queue is emptied, later inputs are only counted, and the host rebuilds the
reference from the session's recording (docs/crosscheck-live.md, "What is lost when").

The tap also holds what the REST route, Zenoh, the status line and the dashboard read: the latest
reference pose, the reports (the newest ``history`` kept), and the counters (:class:`CrosscheckState`).
"""

from __future__ import annotations

import itertools
import threading
from collections import Counter, deque
from typing import Annotated, Any

from pydantic import Field

from .messages_base import Msg
from .messages_crosscheck import CrosscheckReport, ReferencePose, Verdict

__all__ = ["CrosscheckTap", "CrosscheckState", "CrosscheckCounters"]

_keys = itertools.count(1)
Count = Annotated[int, Field(ge=0)]


class CrosscheckCounters(Msg):
    """What the cross-check of one session did and lost (docs/crosscheck-live.md)."""

    inputs: Count = Field(0, description="inputs the session handed the cross-check")
    inputs_sent: Count = Field(0, description="inputs shipped to the reference process")
    inputs_skipped: Count = Field(0, description="inputs the reference could not use (counted, skipped)")
    behind: Count = Field(0, description="times the feed's queue overflowed and the reference was rebuilt from the recording")
    reference_restarts: Count = Field(0, description="rebuilds of the reference from the recording (overflow or its process restarting)")
    reference_poses: Count = Field(0, description="reference poses published")
    checks_requested: Count = 0
    checks_run: Count = 0
    checks_failed: Count = Field(0, description="checks that raised or whose worker died (the reason is in last_error)")
    checks_skipped: Count = Field(0, description="periodic checks skipped: predicted to run longer than the period")
    requests_dropped: Count = Field(0, description="requests replaced by a newer one before they ran (stale)")


class CrosscheckState(Msg):
    """``GET /v1/robots/{id}/crosscheck``: the session's latest report, its history, the reference, the counters."""

    robot_id: str
    enabled: bool = Field(description="whether the service runs cross-checks (serve --crosscheck-every > 0)")
    every_s: float = Field(description="stream seconds between periodic checks")
    cpu: float = Field(description="bound on the check worker's CPU, a fraction of one core")
    verdict: Verdict | None = Field(None, description="the latest report's verdict (None before the first)")
    behind: bool = Field(False, description="the reference is being rebuilt from the recording")
    reference_failed: str | None = Field(None, description="why the reference stopped (an iSAM2 failure), if it did")
    last_error: str | None = Field(None, description="the reason of the last failed check")
    pending: bool = Field(False, description="a check is queued or running")
    reference: ReferencePose | None = None
    latest: CrosscheckReport | None = None
    history: list[CrosscheckReport] = Field(default_factory=list, description="the newest reports, oldest first")
    counters: CrosscheckCounters = Field(default_factory=CrosscheckCounters)


class CrosscheckTap:
    """The tap and state of one session (see the module doc). Tap methods run on the session's
    worker thread; everything else on the host's threads. ``max_queue`` inputs at most wait."""

    def __init__(self, robot_id: str, config: Any, *, max_queue: int = 20_000, history: int = 100) -> None:
        self.robot_id = robot_id
        self.key = next(_keys)
        self.config_json: bytes = config.to_json()
        self.max_queue = int(max_queue)
        self.queue: deque[tuple[str, int, bytes]] = deque()
        self.lock = threading.Lock()  # the overflow and resume path only (never on the hot path)
        self.c: Counter[str] = Counter()  # CrosscheckCounters' fields
        self.seen = 0  # inputs handed to the tap (index of the next one)
        self.is_behind = False
        self.resume_at: int | None = None  # after a resume: inputs before it come from the recording
        self.behind_since: float | None = None
        self.first_stamp: int | None = None
        self.last_stamp: int | None = None  # stream time: the last processed input's stamp
        self.next_due: int | None = None
        self.session: Any = None  # the RobotSession (attach_session): its recorder and recording snapshots
        self.closed = False
        self.opened = False  # the reference process has this session's stream
        self.inflight = 0  # inputs shipped and not yet acknowledged by the reference process
        self.reference: ReferencePose | None = None
        self.reference_failed: str | None = None
        self.last_ref_stamp = -1
        self.reports: deque[CrosscheckReport] = deque(maxlen=history)
        self.check_index = 0
        self.pending = False
        self.last_error: str | None = None
        self.last_check_inputs = 0
        self.last_check_s: float | None = None

    # ------------------------------------------------------------------ the tap (session worker thread)
    def attach_session(self, session: Any) -> None:
        """Called by the session once its taps exist: the recording to write to and to snapshot."""
        self.session = session
        session.crosscheck = self

    def _put(self, topic: str, stamp: int, raw: bytes) -> None:
        if self.is_behind:
            with self.lock:
                if self.is_behind:  # re-checked under the lock: the host may have resumed meanwhile
                    self.seen += 1
                    return
        q = self.queue
        q.append((topic, stamp, raw))
        self.seen += 1
        if len(q) > self.max_queue:
            with self.lock:
                self.is_behind = True
                q.clear()
                self.c["behind"] += 1

    def write_input(self, msg: Any, raw: bytes | None = None) -> None:
        topic = _topic_of(msg)
        if topic is None:
            return  # the config (the tap has it already)
        self._put(topic, int(msg.stamp_ns), raw if raw is not None else msg.to_json())

    def write_update(self, topic: str, stamp_ns: int, raw: bytes, data: bytes, x: float, y: float, theta: float,
                     foxglove_pose: bool = True) -> None:
        self._put(topic, stamp_ns, raw)
        if self.first_stamp is None:
            self.first_stamp = stamp_ns
        self.last_stamp = stamp_ns

    def write_estimate(self, stamp_ns: int, data: bytes, x: float, y: float, theta: float, *,
                       foxglove_pose: bool = True) -> None:
        pass  # a reset: the data stream goes on; the reference does not reset (docs/crosscheck-live.md)

    def write_map(self, m: Any, path_poses: Any | None = None, *, data: bytes | None = None) -> None:
        pass  # the check reads the maps from the recording

    def close(self) -> None:
        self.closed = True

    # ------------------------------------------------------------------ host side
    def resume(self) -> int:
        """Leave ``behind``: inputs from the returned index on are queued live again."""
        with self.lock:
            self.is_behind = False
            self.resume_at = self.seen
            self.queue.clear()
            return self.seen

    def take(self, n: int) -> list[tuple[str, int, bytes]]:
        """Up to ``n`` queued inputs, oldest first."""
        q = self.queue
        out = []
        try:
            while len(out) < n:
                out.append(q.popleft())
        except IndexError:
            pass
        return out

    @property
    def verdict(self) -> Verdict | None:
        r = self.reports
        return r[-1].verdict if r else None

    def latest(self) -> CrosscheckReport | None:
        r = self.reports
        return r[-1] if r else None

    def state(self, *, enabled: bool, every_s: float, cpu: float) -> CrosscheckState:
        reports = list(self.reports)
        return CrosscheckState(
            robot_id=self.robot_id, enabled=enabled, every_s=every_s, cpu=cpu,
            verdict=reports[-1].verdict if reports else None, behind=self.is_behind or self.resume_at is not None,
            reference_failed=self.reference_failed, last_error=self.last_error, pending=self.pending,
            reference=self.reference, latest=reports[-1] if reports else None, history=reports,
            counters=CrosscheckCounters(**{**self.c, "inputs": self.seen}),
        )


def _topic_of(msg: Any) -> str | None:
    from .recorder import _INPUT_TOPIC

    t = _INPUT_TOPIC.get(type(msg))
    return None if t == "/config" else t
