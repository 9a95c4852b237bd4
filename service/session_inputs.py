"""A session's input side: the queue bounded in messages and in bytes, validation, and the producers' counters.

One :class:`InputQueue` per :class:`~service.session.RobotSession`. Producers (the ingest
threads, the REST side) call :meth:`InputQueue.submit`, :meth:`~InputQueue.submit_raw`,
:meth:`~InputQueue.count_rejected` and :meth:`~InputQueue.note_config_error`; they never wait
for the worker (only for :attr:`InputQueue.lock`, held for a few counter updates). The worker
takes batches with :meth:`~InputQueue.pop_batch`, validates raw payloads with
:meth:`~InputQueue.validate` and gives the bytes back with :meth:`~InputQueue.done`.

Limits (docs/limits.md): ``queue_size`` messages (``dropped["queue_full"]``), ``queue_bytes``
payload bytes per session (``queue_bytes``), and a :class:`~service.options.ByteBudget` shared by
every session of a manager (``total_queue_bytes``). A queued payload's bytes are held until its
batch has been processed. Value limits of the config (``RunConfig.limits``): a control component
beyond ``max_abs_control`` or a range beyond ``max_range_m`` is rejected ``out_of_range``.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from typing import Any

import numpy as np

from .messages import RunConfig
from .messages_batch import BATCH_ADAPTER, Batch
from .messages_columnar import member_raws
from .options import ByteBudget, RateLimitedLog, SessionOptions
from .session_config import message_error

__all__ = ["InputQueue", "INPUT_KINDS", "STOP", "NOMINAL_ITEM_BYTES", "batch_members"]

INPUT_KINDS = ("control", "observations", "truth", "truth_map")
_INPUT_KIND_SET = frozenset(INPUT_KINDS)
#: what submit_raw and submit take: the inputs, and a batch of them (service/messages_batch.py)
_RAW_KIND_SET = frozenset(INPUT_KINDS + ("batch",))
#: queue item that ends the worker (never counted as received)
STOP: Any = object()
#: bytes counted for a queued message given parsed, without its JSON (submit() without raw)
NOMINAL_ITEM_BYTES = 1024
#: items the worker takes per batch (one lock hold)
BATCH = 64
#: the largest slack a worker gives a buffered entry's reorder window, twice (s): see InputQueue.hold_s
DEFER_MAX_S = 0.025
#: a batch sample holds an observation epoch only if its JSON has this key (service/messages_batch.py)
_OBS_KEY = b'"observations"'
#: bytes a queue takes from the shared budget at a time (its lock is then taken once per chunk,
#: not per message); what a queue holds beyond its use goes back when it empties
BUDGET_CHUNK = 64 * 1024


def batch_members(batch: Batch) -> list[tuple[str, Any]]:
    """``(kind, message)`` of every member of a :class:`~service.messages_batch.Batch`: its controls,
    observation epochs and truth poses, each list in its order (the reorder buffer orders them by stamp)."""
    return ([("control", m) for m in batch.control] + [("observations", m) for m in batch.observations]
            + [("truth", m) for m in batch.truth])


class InputQueue:
    """Bounded input queue and producer-side counters of one robot's session (see the module docstring)."""

    def __init__(
        self, config: RunConfig, options: SessionOptions, rlog: RateLimitedLog, budget: ByteBudget | None = None
    ) -> None:
        self.robot_id = config.robot_id
        self.config = config
        self.options = options
        self._rlog = rlog
        self._budget = budget
        self._k = len(config.control_noise)
        self._max_u = float(config.limits.max_abs_control)
        self._max_range = float(config.limits.max_range_m)
        # a deque (append/popleft are atomic) plus a wake-up event: cheaper than queue.Queue
        self.queue: deque[Any] = deque()
        self.wake = threading.Event()
        self.sleeping = False
        #: monotonic time by which the sleeping worker wakes by itself (set by it before sleeping)
        self.wake_by = 0.0
        #: the slack a worker gives a buffered entry's reorder window (twice this: see :attr:`hold_s`)
        self.defer_s = min(float(options.reorder_window_s), DEFER_MAX_S)
        #: a control or truth message (or a batch without observations) does not wake a worker that wakes
        #: within this of its arrival (observations always do): it could not be released earlier anyway (its
        #: reorder window), and the worker waits for the oldest entry's window with ``2 defer_s`` of slack, so
        #: at real time one pass releases two control periods' controls (docs/live-performance.md)
        self.hold_s = float(options.reorder_window_s) + 2 * self.defer_s
        self._reserved = 0  # bytes taken from the shared budget (>= self.bytes)
        self.lock = threading.Lock()  # the counters below; never held while processing
        self.received = 0  # data messages routed to the session (configs never)
        self.samples = 0  # samples routed to it: a single message or a whole batch counts once
        self.rejected: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()
        self.inflight = 0  # items popped by the worker whose batch is not processed yet
        self.bytes = 0  # payload bytes queued or in flight
        self.closed = False
        self.config_errors = 0
        self.last_config_error: str | None = None

    # -- producers
    def submit(self, kind: str, msg: Any, raw: bytes | None = None) -> bool:
        if kind == "batch":  # a validated Batch: its members, each as if sent alone (re-encoded when recorded)
            ok = True
            for i, (member_kind, member) in enumerate(batch_members(msg)):
                ok = self._submit(member_kind, member, None, i == 0) and ok
            return ok
        if kind not in _INPUT_KIND_SET:
            raise ValueError(f"kind {kind!r}: expected one of {INPUT_KINDS} or 'batch'")
        return self._submit(kind, msg, raw, True)

    def _submit(self, kind: str, msg: Any, raw: bytes | None, sample: bool) -> bool:
        item = self.prepare(kind, msg, raw)
        if item is None:
            with self.lock:
                self.received += 1
                self.samples += sample
            return False
        return self._enqueue(item + (time.monotonic(),), NOMINAL_ITEM_BYTES if raw is None else len(raw),
                             kind == "observations", sample)

    def submit_raw(self, kind: str, model: type, payload: bytes, channel: str | None = None) -> bool:
        """Queue a payload to be validated by the worker; a batch is one item, urgent when it may hold an
        observation epoch (its JSON has the key ``"observations"``: a batch without it holds none, and
        one that has it escaped or is malformed only waits for the worker's own wake, as a control does)."""
        if kind not in _RAW_KIND_SET:
            raise ValueError(f"kind {kind!r}: expected one of {INPUT_KINDS} or 'batch'")
        return self._enqueue((kind, None, payload, (model, channel or kind), time.monotonic()), len(payload),
                             kind == "observations" or (kind == "batch" and _OBS_KEY in payload))

    def _enqueue(self, item: tuple[str, Any, Any, Any, float], n: int, urgent: bool, sample: bool = True) -> bool:
        """Queue ``item`` (kind, msg or None, raw, data, arrival time) of ``n`` bytes; ``urgent``
        wakes a sleeping worker whenever (observations); ``sample``: it counts as a sample received
        (not the second and later members of a batch given parsed)."""
        opts = self.options
        with self.lock:
            self.received += 1
            self.samples += sample
            used = self.bytes + n
            if self.closed:
                reason = "session_closed"
            elif len(self.queue) >= opts.queue_size:
                reason = "queue_full"
            elif used > opts.queue_bytes:
                reason = "queue_bytes"
            elif used > self._reserved and not self._reserve(used):
                reason = "total_queue_bytes"
            else:
                self.queue.append(item)
                self.bytes = used
                reason = None
            if reason is not None:
                self.dropped[reason] += 1
        if reason is not None:
            if reason != "session_closed":
                self._rlog.warning(
                    f"{reason}:{self.robot_id}", "robot %s: input dropped (%s): %d messages, %d bytes queued",
                    self.robot_id, reason, len(self.queue), self.bytes,
                )
            return False
        # A control or truth message need not wake a worker that wakes by itself before the message
        # could be released (hold_s): at real time one wake per two control periods, not one per message.
        if urgent:
            wake = self.wake
            ahead = getattr(wake, "set_urgent", None)
            if ahead is not None:  # a pool's: a session already queued or running is put ahead too
                ahead()
            elif self.sleeping:
                wake.set()
        elif self.sleeping and self.wake_by > time.monotonic() + self.hold_s:
            self.wake.set()
        return True

    def _reserve(self, used: int) -> bool:
        """Hold at least ``used`` bytes of the shared budget (under :attr:`lock`): a chunk more if it
        fits, else exactly what is needed; False when even that does not fit."""
        budget = self._budget
        if budget is None:
            self._reserved = 1 << 62
            return True
        need = used - self._reserved
        if budget.try_acquire(need + BUDGET_CHUNK):
            self._reserved += need + BUDGET_CHUNK
            return True
        if budget.try_acquire(need):
            self._reserved += need
            return True
        return False

    def count_rejected(self, reason: str) -> None:
        with self.lock:
            self.received += 1
            self.samples += 1
            self.rejected[reason] += 1

    def note_config_error(self, reason: str, text: str) -> None:
        with self.lock:
            self.config_errors += 1
            self.last_config_error = f"{reason}: {text}"[:1000]

    def close(self) -> bool:
        """Refuse further input and queue the worker's end; False if already closed."""
        with self.lock:
            if self.closed:
                return False
            self.closed = True
            self.queue.append(STOP)
        self.wake.set()
        return True

    # -- validation (the worker for submit_raw items, the producer for submit)
    def _reject(self, reason: str, text: str) -> None:
        with self.lock:
            self.rejected[reason] += 1
        self._rlog.warning(f"reject:{reason}:{self.robot_id}", "robot %s: rejected (%s): %s", self.robot_id, reason, text)

    def prepare(self, kind: str, msg: Any, raw: bytes | None) -> tuple[str, Any, Any, Any] | None:
        """The queue item of a validated message: (kind, msg, raw, the estimator's input arrays);
        None (counted as rejected) for a control that does not fit the motion model (``shape``)
        or a value beyond the config's limits (``out_of_range``)."""
        if kind == "control":
            u = msg.u
            if len(u) != self._k:
                self._reject("shape", f"control seq {msg.seq} has {len(u)} values; expected {self._k} "
                             f"for motion model {self.config.motion_model.name!r}")
                return None
            lim = self._max_u
            for v in u:
                if v > lim or v < -lim:
                    self._reject("out_of_range", f"control seq {msg.seq}: |u| = {abs(v):g} beyond the limit "
                                 f"max_abs_control = {lim:g} of the config")
                    return None
            return kind, msg, raw, np.array(u, dtype=np.float64)
        if kind == "observations":
            obs = msg.observations
            rmax = self._max_range
            for o in obs:
                if o.range_m > rmax:
                    self._reject("out_of_range", f"observations seq {msg.seq}: range {o.range_m:g} m beyond the "
                                 f"limit max_range_m = {rmax:g} of the config")
                    return None
            return kind, msg, raw, (
                np.array([(o.range_m, o.bearing_rad) for o in obs], dtype=np.float64).reshape(-1, 2),
                np.array([-1 if o.landmark_id is None else o.landmark_id for o in obs], dtype=np.int64),
            )
        return kind, msg, raw, None

    def validate(self, item: tuple[str, Any, Any, Any, float]) -> tuple[str, Any, Any, Any] | None:
        """Worker side of :meth:`submit_raw`: parse the payload; None when it is rejected (counted)."""
        kind, _none, payload, (model, channel), _t = item
        try:
            # The one validation of the message (no re-serialisation): what parse() does, minus
            # two Python frames. A failure is re-run through parse() for its reason and text.
            msg = model.__pydantic_validator__.validate_json(payload)
        except Exception:  # noqa: BLE001 - ValidationError, or undecodable bytes
            exc = message_error(model, payload)
            self._reject(exc.reason, f"{channel}: {exc}")
            return None
        return self.prepare(kind, msg, payload)

    def validate_batch(self, item: tuple[str, Any, Any, Any, float]) -> list[tuple[str, Any, Any, Any]]:
        """Worker side of a ``batch`` item of :meth:`submit_raw`: the whole sample validated in one pass,
        then its members' queue items (as :meth:`prepare` gives them, in the order controls,
        observations, truth). A malformed batch is one reject (its reason); a valid one counts as
        its members in ``received`` (the sample was counted once when queued), and a member beyond
        the config's limits is rejected alone, as if sent alone. Each member carries its JSON as
        received (its bytes inside the sample: service/messages_columnar.py, ``member_raws``)."""
        _kind, _none, payload, (model, channel), _t = item
        try:
            batch = BATCH_ADAPTER.validate_json(payload)
        except Exception:  # noqa: BLE001 - ValidationError, or undecodable bytes
            exc = message_error(model, payload)
            self._reject(exc.reason, f"{channel}: {exc}")
            return []
        n = len(batch)
        if n > 1:
            with self.lock:
                self.received += n - 1
        prepare = self.prepare
        members = batch_members(batch)
        raws = member_raws(payload)  # each member recorded as received, as a single message is
        if raws is None or len(raws) != len(members):
            raws = [None] * len(members)  # (cannot happen for a valid batch) re-encoded when recorded
        out = []
        for (kind, member), raw in zip(members, raws):
            it = prepare(kind, member, raw)
            if it is not None:
                out.append(it)
        return out

    # -- worker
    def pop_batch(self) -> tuple[list[Any], int]:
        """Up to 64 queued items and their bytes; they count as pending until :meth:`done`."""
        batch: list[Any] = []
        q = self.queue
        popleft = q.popleft
        nbytes = 0
        with self.lock:
            while q and len(batch) < BATCH:
                it = popleft()
                batch.append(it)
                if it is not STOP:
                    raw = it[2]
                    nbytes += NOMINAL_ITEM_BYTES if raw is None else len(raw)
            self.inflight = len(batch)
        return batch, nbytes

    def done(self, nbytes: int) -> None:
        """The popped batch is processed: no longer pending; its bytes are free."""
        budget = self._budget
        with self.lock:
            self.inflight = 0
            self.bytes -= nbytes
            if budget is None:
                return
            # an empty queue gives back all it holds; a busy one what it holds beyond a chunk's slack
            keep = 0 if self.bytes == 0 else self.bytes + BUDGET_CHUNK
            surplus = self._reserved - keep
            if surplus <= 0 or (keep and surplus < BUDGET_CHUNK):
                return
            self._reserved = keep
        budget.release(surplus)

    def counts(self) -> tuple[int, dict[str, int], dict[str, int], int, int, int, str | None, bool, int]:
        """(received, rejected, dropped, pending in the queue, bytes, config errors, last config error, closed,
        samples received)."""
        with self.lock:
            pending = len(self.queue) + self.inflight - (1 if self.closed and self.queue and self.queue[-1] is STOP else 0)
            return (
                self.received, dict(self.rejected), dict(self.dropped), max(0, pending), self.bytes,
                self.config_errors, self.last_config_error, self.closed, self.samples,
            )
