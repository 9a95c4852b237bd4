"""A session's stream order: the reorder buffer with duplicate, late, time-jump and stamp-horizon checks.

One :class:`ReorderBuffer` per :class:`~service.session.RobotSession`, used by its worker thread
only (no locking). Documented in docs/design.md, "Service internals":

- entries are ordered by (stamp, control before observations, seq); one is released once its
  stamp is <= min(latest control stamp, latest observations stamp) seen, once
  ``reorder_window_s`` wall seconds have passed since it arrived (in the session's input queue)
  and nothing that arrived after it is still waiting in that queue (a backlog never shortens the
  window), or when the buffer holds ``reorder_max``;
- dropped and counted: a seq among the last 4096 seen on the channel (``dropped["duplicate"]``),
  older than the last processed stamp or a control at the stamp of a processed epoch
  (``late[channel]``), more than ``time_jump_back_s`` behind (``dropped["time_jump_back"]``,
  reported until :meth:`ReorderBuffer.clear`), the buffer's content at a reset (``dropped["reset"]``);
- rejected (``rejected["stamp_horizon"]``): a stamp more than ``stamp_horizon_s`` ahead of the last
  processed stamp, once an input has been processed since the start or the last clear;
- seq gaps counted per channel, at release.

The hot path (every data message) is :meth:`accept` then :meth:`release_ready`; entries are
lists ``[stamp, rank, seq, counter, accepted_wall, kind, msg, alive, raw, data]``.
"""

from __future__ import annotations

import heapq
import logging
import time
from collections import Counter, deque
from typing import Any, Callable

from .options import RateLimitedLog, SessionOptions

__all__ = ["ReorderBuffer", "RECENT_SEQS"]

log = logging.getLogger(__name__)

#: seqs remembered per channel for duplicate detection (an older duplicate also has an old stamp: late)
RECENT_SEQS = 4096

#: process(kind, msg, raw, data) -> True when the input changed the estimate (then it is the last processed)
Process = Callable[[str, Any, Any, Any], bool]


class ReorderBuffer:
    """Orders one robot's data stream and counts what it drops (see the module docstring)."""

    def __init__(self, robot_id: str, options: SessionOptions, start_stamp_ns: int | None, rlog: RateLimitedLog) -> None:
        self.robot_id = robot_id
        self.options = options
        self._rlog = rlog
        self._jump_ns = int(options.time_jump_back_s * 1e9)
        self._horizon_ns = int(options.stamp_horizon_s * 1e9)
        # counters (over the session's life; a clear keeps them)
        self.dropped: Counter[str] = Counter()
        self.late: Counter[str] = Counter()
        self.gaps: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self.truth = 0
        self.clear(start_stamp_ns)

    def clear(self, start_stamp_ns: int | None) -> int:
        """Forget the stream (buffer, seqs, stamps, the time-jump flag); the buffered entries are
        counted as dropped ``reset``. Returns their number."""
        n = len(getattr(self, "heap", ()))
        if n:
            self.dropped["reset"] += n
        self.heap: list[list[Any]] = []
        self.arrivals: deque[list[Any]] = deque()
        self._counter = 0
        self._seen: dict[str, set[int]] = {"control": set(), "observations": set(), "truth": set()}
        self._recent: dict[str, deque[int]] = {k: deque() for k in self._seen}
        self.max_seq: dict[str, int | None] = {"control": None, "observations": None, "truth": None}
        self._released_seq: dict[str, int | None] = {"control": None, "observations": None}
        self.last_control_stamp_seen: int | None = None
        self.last_obs_stamp_seen: int | None = None
        self.last_truth_stamp: int | None = None
        self.last_processed_stamp: int | None = start_stamp_ns
        self.last_processed_kind: str | None = None  # None until an input is processed
        self.jump_stamp: int | None = None
        return n

    def __len__(self) -> int:
        return len(self.heap)

    # -- acceptance
    def accept(self, kind: str, msg: Any, raw: Any, data: Any, arrived: float) -> bool:
        """Take one valid control, observations or truth message that arrived at monotonic time
        ``arrived``; False when it is dropped or rejected (counted). A truth message is never
        buffered: True means the caller records it."""
        seq = msg.seq
        seen = self._seen[kind]
        if seq in seen:
            self.dropped["duplicate"] += 1
            self._rlog.warning(f"duplicate:{self.robot_id}", "robot %s: duplicate %s seq %d dropped", self.robot_id, kind, seq)
            return False
        stamp = msg.stamp_ns
        last = self.last_processed_stamp
        if last is not None:
            if self.last_processed_kind is not None and stamp - last > self._horizon_ns:
                self.rejected["stamp_horizon"] += 1
                self._rlog.warning(
                    f"stamp_horizon:{self.robot_id}",
                    "robot %s: %s seq %d stamp %d ns is more than %.0f s ahead of the last processed %d ns; rejected",
                    self.robot_id, kind, seq, stamp, self.options.stamp_horizon_s, last,
                )
                return False
            if kind != "truth" and (
                stamp < last or (stamp == last and kind == "control" and self.last_processed_kind == "observations")
            ):
                self._count_old(kind, stamp, seq)
                return False
        seen.add(seq)
        recent = self._recent[kind]
        recent.append(seq)
        if len(recent) > RECENT_SEQS:
            seen.discard(recent.popleft())
        top = self.max_seq[kind]
        if top is None or seq > top:
            self.max_seq[kind] = seq
        if kind == "truth":
            self.truth += 1
            lt = self.last_truth_stamp
            if lt is None or stamp > lt:
                self.last_truth_stamp = stamp
            return True
        if kind == "control":
            w = self.last_control_stamp_seen
            if w is None or stamp > w:
                self.last_control_stamp_seen = stamp
            rank = 0
        else:
            w = self.last_obs_stamp_seen
            if w is None or stamp > w:
                self.last_obs_stamp_seen = stamp
            rank = 1
        entry = [stamp, rank, seq, self._counter, arrived, kind, msg, True, raw, data]
        self._counter += 1
        heapq.heappush(self.heap, entry)
        self.arrivals.append(entry)
        return True

    def _count_old(self, kind: str, stamp: int, seq: int) -> None:
        """Count an input older than the last processed one: ``time_jump_back`` or ``late``."""
        last = self.last_processed_stamp
        assert last is not None
        if stamp < last - self._jump_ns:
            self.dropped["time_jump_back"] += 1
            if self.jump_stamp is None:
                self.jump_stamp = stamp
                log.warning(
                    "robot %s: time jumped back (%s seq %d at %d ns, %.3f s before the last processed %d ns); "
                    "dropping the old timeline until a reset or a new config",
                    self.robot_id, kind, seq, stamp, (last - stamp) * 1e-9, last,
                )
            return
        self.late[kind] += 1
        self._rlog.warning(
            f"late:{self.robot_id}", "robot %s: late %s seq %d (stamp %d < last processed %d) dropped",
            self.robot_id, kind, seq, stamp, last,
        )

    # -- release
    def release_ready(self, process: Process, windowed: bool = True) -> None:
        """Release (to ``process``) every entry that is due (see the module docstring); with
        ``windowed`` False (messages still queued behind the accepted ones) none by its window."""
        opts = self.options
        heap = self.heap
        release = self.release_one
        while len(heap) > opts.reorder_max:
            release(process)
        wm_c, wm_o = self.last_control_stamp_seen, self.last_obs_stamp_seen
        if wm_c is not None and wm_o is not None:
            wm = wm_c if wm_c < wm_o else wm_o
            while heap and heap[0][0] <= wm:
                release(process)
        arrivals = self.arrivals
        if not arrivals or not windowed:
            return
        now = time.monotonic()
        window = opts.reorder_window_s
        while arrivals:
            front = arrivals[0]
            if not front[7]:
                arrivals.popleft()
                continue
            if now - front[4] < window:
                break
            key = front[:4]
            while heap and heap[0][:4] <= key:
                release(process)

    def release_all(self, process: Process) -> None:
        while self.heap:
            self.release_one(process)

    def release_one(self, process: Process) -> None:
        """Pop the first entry; hand it to ``process`` unless it is older than the last processed."""
        entry = heapq.heappop(self.heap)
        entry[7] = False
        arrivals = self.arrivals
        while arrivals and not arrivals[0][7]:
            arrivals.popleft()
        stamp, _rank, seq, _c, _t, kind, msg, _alive, raw, data = entry
        last = self.last_processed_stamp
        if last is not None and (
            stamp < last or (stamp == last and kind == "control" and self.last_processed_kind == "observations")
        ):
            self._count_old(kind, stamp, seq)
            return
        released = self._released_seq
        prev = released[kind]
        if prev is None or seq > prev:
            if prev is not None and seq > prev + 1:
                self.gaps[kind] += seq - prev - 1
            released[kind] = seq
        if process(kind, msg, raw, data):
            self.last_processed_stamp = stamp
            self.last_processed_kind = kind

    def next_deadline(self) -> float | None:
        """Monotonic time at which the oldest buffered entry's reorder window ends (None: empty)."""
        arrivals = self.arrivals
        while arrivals and not arrivals[0][7]:
            arrivals.popleft()
        return arrivals[0][4] + self.options.reorder_window_s if arrivals else None
