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

A batch already in order takes the bulk route (:meth:`accept_in_order`, then
:meth:`note_released` for what the session processed at once, :meth:`push_in_order` for the
rest): the same checks, counters and release order as :meth:`accept` and :meth:`release_one`
of each member, without a heap entry for the members that the watermark releases at once
(docs/live-performance.md, "The in-order lane").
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

    # -- the in-order lane
    def accept_in_order(self, c_stamps: list[int], c_seqs: list[int], o_stamps: list[int], o_seqs: list[int],
                        t_stamps: list[int], t_seqs: list[int]) -> bool:
        """Take a whole batch at once when :meth:`accept` of each member would keep every one of them
        and the release order is the channels' own order: stamps and seqs strictly increasing on each
        channel, every seq above the channel's highest so far (no duplicate), nothing late or beyond
        the stamp horizon, and every buffered entry before the batch's first control and epoch. Then
        the counters, seqs and watermarks are updated as :meth:`accept` of each member would, and
        True is returned (the caller processes the members up to :meth:`watermark` and hands the rest
        to :meth:`push_in_order`); else nothing changes and False is returned (the caller takes the
        members one by one)."""
        last = self.last_processed_stamp
        horizon = last is not None and self.last_processed_kind is not None
        max_seq = self.max_seq
        for kind, stamps, seqs in (("control", c_stamps, c_seqs), ("observations", o_stamps, o_seqs),
                                   ("truth", t_stamps, t_seqs)):
            if not stamps:
                continue
            top = max_seq[kind]
            if top is not None and seqs[0] <= top:
                return False
            if len(stamps) > 1 and not (all(a < b for a, b in zip(stamps, stamps[1:]))
                                        and all(a < b for a, b in zip(seqs, seqs[1:]))):
                return False
            if last is not None:
                if horizon and stamps[-1] - last > self._horizon_ns:
                    return False
                first = stamps[0]
                if kind != "truth" and (first < last or (first == last and kind == "control"
                                                         and self.last_processed_kind == "observations")):
                    return False
        heap = self.heap
        if heap:
            top_key = max(e[:3] for e in heap)
            if (c_stamps and top_key >= [c_stamps[0], 0, c_seqs[0]]) or (o_stamps and top_key >= [o_stamps[0], 1, o_seqs[0]]):
                return False
        for kind, seqs in (("control", c_seqs), ("observations", o_seqs), ("truth", t_seqs)):
            if not seqs:
                continue
            seen, recent = self._seen[kind], self._recent[kind]
            seen.update(seqs)
            recent.extend(seqs)
            while len(recent) > RECENT_SEQS:
                seen.discard(recent.popleft())
            max_seq[kind] = seqs[-1]
        if t_stamps:
            self.truth += len(t_stamps)
            lt, mt = self.last_truth_stamp, t_stamps[-1]
            if lt is None or mt > lt:
                self.last_truth_stamp = mt
        if c_stamps:
            w = self.last_control_stamp_seen
            if w is None or c_stamps[-1] > w:
                self.last_control_stamp_seen = c_stamps[-1]
        if o_stamps:
            w = self.last_obs_stamp_seen
            if w is None or o_stamps[-1] > w:
                self.last_obs_stamp_seen = o_stamps[-1]
        return True

    def watermark(self) -> int | None:
        """min(latest control stamp, latest observations stamp) seen; None before both were seen."""
        wm_c, wm_o = self.last_control_stamp_seen, self.last_obs_stamp_seen
        if wm_c is None or wm_o is None:
            return None
        return wm_c if wm_c < wm_o else wm_o

    def note_released(self, kind: str, stamp: int, first_seq: int, last_seq: int, n: int, processed: bool) -> None:
        """``n`` entries of ``kind`` with strictly increasing seqs ``first_seq`` .. ``last_seq`` were
        released at once, the last at ``stamp``; ``processed``: the last one changed the estimate. The
        seq-gap counters and the last processed stamp as :meth:`release_one` of each would leave them."""
        released = self._released_seq
        prev = released[kind]
        gaps = (last_seq - first_seq) - (n - 1) if prev is None else (last_seq - prev) - n
        if gaps > 0:
            self.gaps[kind] += gaps
        released[kind] = last_seq
        if processed:
            self.last_processed_stamp = stamp
            self.last_processed_kind = kind

    def push_in_order(self, kind: str, stamps: list[int], seqs: list[int], msgs: list[Any], raws: list[Any],
                      datas: list[Any], arrived: list[float]) -> None:
        """Buffer members taken by :meth:`accept_in_order` that the watermark does not release yet
        (each after everything buffered, so appending keeps the heap ordered); ``arrived``: each one's
        arrival in the input queue (members of one sample share it)."""
        rank = 0 if kind == "control" else 1
        heap, arrivals = self.heap, self.arrivals
        c = self._counter
        for stamp, seq, msg, raw, data, t in zip(stamps, seqs, msgs, raws, datas, arrived):
            entry = [stamp, rank, seq, c, t, kind, msg, True, raw, data]
            c += 1
            heapq.heappush(heap, entry)
            arrivals.append(entry)
        self._counter = c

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

    def pop_ready(self, windowed: bool = True) -> list[list[Any]]:
        """Pop (in release order) exactly the entries :meth:`release_ready` would release now, for the
        caller to hand to :meth:`release_entry` in order or to process at once (the in-order lane:
        controls released by their windows in one run). Popping first changes nothing: what is due
        depends on the heap, the arrivals and the watermarks only, never on what a release processes."""
        opts = self.options
        heap, arrivals = self.heap, self.arrivals
        pop = heapq.heappop
        out: list[list[Any]] = []
        while len(heap) > opts.reorder_max:
            e = pop(heap)
            e[7] = False
            out.append(e)
        wm_c, wm_o = self.last_control_stamp_seen, self.last_obs_stamp_seen
        if wm_c is not None and wm_o is not None:
            wm = wm_c if wm_c < wm_o else wm_o
            while heap and heap[0][0] <= wm:
                e = pop(heap)
                e[7] = False
                out.append(e)
        if windowed and arrivals:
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
                    e = pop(heap)
                    e[7] = False
                    out.append(e)
        while arrivals and not arrivals[0][7]:
            arrivals.popleft()
        return out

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
        self.release_entry(entry, process)

    def pop_through(self, stamp: int) -> list[list[Any]]:
        """Pop (in release order) every buffered entry with a stamp <= ``stamp``; the caller hands each to
        :meth:`release_entry` in order, or processes them at once (the in-order lane)."""
        heap, pop = self.heap, heapq.heappop
        out = []
        while heap and heap[0][0] <= stamp:
            entry = pop(heap)
            entry[7] = False
            out.append(entry)
        arrivals = self.arrivals
        while arrivals and not arrivals[0][7]:
            arrivals.popleft()
        return out

    def release_entry(self, entry: list[Any], process: Process) -> None:
        """The release of a popped entry: its late check, seq gaps, ``process``, the last processed stamp."""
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
