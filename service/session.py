"""Online estimation sessions: one :class:`RobotSession` per robot, managed by :class:`service.manager.SessionManager`.

A session owns a worker thread fed by a bounded queue (:meth:`RobotSession.submit` never
blocks), so a slow robot never stalls another robot, the Zenoh callbacks or the HTTP server.
The worker orders the stream, runs the config's estimator (default ``sofastslam``), publishes
``sofastslam/slam/<id>/pose`` after every processed input and ``.../map`` throttled, answers
the queryable ``sofastslam/slam/<id>/state``, and feeds the session's :class:`~service.recorder.Recorder`.

Stream handling (documented in docs/design.md, "Service internals"):

- reorder buffer ordered by (stamp, control before observations, seq); an item is released
  once its stamp is <= min(latest control stamp, latest observations stamp) seen, after
  ``reorder_window_s`` wall seconds in the buffer, or when the buffer is full;
- dropped and counted: older than the last processed stamp (``late``), a seq seen before on
  the channel (``duplicate``), a jump back of more than ``time_jump_back_s`` (``time_jump_back``,
  also reported in the status until :meth:`RobotSession.reset`), a full queue (``queue_full``);
- seq gaps counted per channel; dt capped at ``max_dt_s`` (counted); observations before any
  control are processed from the prior pose (counted);
- tracking state from the NIS of recent updates against chi2 bounds.

All public methods are thread-safe; estimator state is only touched by the worker thread
(under the session lock, which readers take for a consistent snapshot).

Throughput (one robot as fast as possible; ``sofastslam bench-service``): the worker drains
its queue in batches of up to 64 under one lock hold; data from Zenoh arrives unparsed
(:meth:`RobotSession.submit_raw`) and is validated by the worker, so per message there is one
pydantic validation, routing by one dict lookup, no lock besides the queue's, and, per update, one
hand-built pose JSON shared by the Zenoh put and the recording (one recorder item for the
input and its estimate). The estimators' numba kernels release the GIL. A full cyclic garbage
collection would walk the ~120k objects of the imported modules and loaded kernels every few
thousand messages; they are frozen (``gc.freeze``) once the first session of an estimator
kind has warmed up.
"""

from __future__ import annotations

import gc
import hashlib
import heapq
import logging
import math
import secrets
import threading
import time
from array import array
from collections import Counter, deque
from dataclasses import replace
from datetime import datetime, timezone
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from estimators.base import Estimate, Estimator, FilterConfig, make_estimator

from .mcaplog import Log, sequence_from_log
from .messages import (
    Control,
    LandmarkEstimate,
    MapEstimate,
    MessageError,
    Observations,
    PoseEstimate,
    RunConfig,
    SessionState,
    SessionStatus,
    Trajectory,
    parse,
)
from .options import RateLimitedLog, SessionOptions
from .recorder import Recorder, RecorderError, RecorderHost

__all__ = [
    "RobotSession",
    "filter_config_for",
    "default_config_for",
    "config_digest",
    "KEY_PREFIX",
    "INPUT_KINDS",
]

log = logging.getLogger(__name__)

KEY_PREFIX = "sofastslam"
INPUT_KINDS = ("control", "observations", "truth", "truth_map")
_INPUT_KIND_SET = frozenset(INPUT_KINDS)
_STOP = object()
_RECENT_SEQS = 4096
_INPUT_TOPICS = {"control": "/control", "observations": "/observations"}  # recording topics of processed inputs
_BATCH = 64
_GC_FREEZE_EPOCHS = 8  # observation epochs after which a session's estimator kind counts as warmed up
_gc_frozen: set[str] = set()
_gc_lock = threading.Lock()


def _freeze_gc_once(estimator: str) -> None:
    """Move every object alive now out of the cyclic garbage collector's generations (``gc.freeze``).

    Once per estimator kind and process, when its first session has warmed up: the imported
    modules and the estimator's numba kernels (loaded at their first call) are ~120k tracked
    objects that every full collection would walk again (40 ms to over 100 ms, holding the
    GIL, every few thousand messages at full rate). A young collection first, so short-lived
    cycles are not frozen. Frozen objects are still freed by reference counting.
    """
    with _gc_lock:
        if estimator in _gc_frozen:
            return
        _gc_frozen.add(estimator)
        gc.collect(1)
        gc.freeze()



def _utc_name() -> str:
    return datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")


def _message_error(model: type, payload: bytes) -> MessageError:
    """The :class:`MessageError` that :func:`service.messages.parse` raises for an invalid payload."""
    try:
        parse(model, payload)
    except MessageError as exc:
        return exc
    return MessageError(f"{model.__name__}: invalid message", reason="schema")  # validation is deterministic


def config_digest(config: RunConfig) -> str:
    """Short digest of a config as received (lets a publisher see that its config took effect)."""
    return hashlib.sha256(config.to_json()).hexdigest()[:16]


def default_config_for(robot_id: str, base: RunConfig | None = None) -> RunConfig:
    """The config of a robot that streams without one: ``base`` (or ``RunConfig()``) with its id."""
    base = base if base is not None else RunConfig()
    return base.model_copy(update={"robot_id": robot_id, "source": base.source or "default"})


def filter_config_for(config: RunConfig) -> FilterConfig:
    """The estimator configuration of a run, built exactly as for an offline run of its log."""
    seq = sequence_from_log(Log(config=config))
    return FilterConfig.from_sequence(seq, particles=config.particles)


@lru_cache(maxsize=4096)
def _chi2_mean_bound(q: int, p: float) -> float:
    """Bound on the mean of q independent chi2(2) values at probability p."""
    from scipy.stats import chi2

    return float(chi2.ppf(p, 2 * q) / q)




class RobotSession:
    """One robot's online estimation (see the module docstring)."""

    def __init__(
        self,
        config: RunConfig,
        *,
        options: SessionOptions = SessionOptions(),
        zenoh_session: Any | None = None,
        recordings_dir: Path | None = None,
        is_default_config: bool = False,
        received_digest: str | None = None,
        recorder_host: RecorderHost | None = None,
    ) -> None:
        if config.seed is None:
            config = config.model_copy(update={"seed": secrets.randbits(32)})
        self.robot_id = config.robot_id
        self.config = config
        self.options = options
        self.is_default_config = is_default_config
        self.config_digest = received_digest or config_digest(config)
        self._zs = zenoh_session
        self._lock = threading.RLock()
        self._rlog = RateLimitedLog(log)
        # Bounded input queue: a deque (append/popleft are atomic) plus a wake-up event, cheaper
        # than queue.Queue on the ingest hot path; the bound is checked by submit().
        self._queue: deque[Any] = deque()
        self._wake_ev = threading.Event()
        self._sleeping = False
        self._in_lock = threading.Lock()  # counters written by producers (ingest threads)
        self._in_dropped: Counter[str] = Counter()
        self._inflight = 0  # items popped from the queue and not yet processed
        self._commands: deque[tuple[str, Any, threading.Event]] = deque()
        self._started_unix = time.time()
        self._closed = False
        self._closing = threading.Event()

        self._fcfg = replace(filter_config_for(config), path_history_max=options.path_history_max)
        self._rng = np.random.default_rng(config.seed)
        self._est: Estimator = make_estimator(config.estimator, self._fcfg, self._rng)
        self._k = len(config.control_noise)

        # counters (read by status(); written under the lock)
        self._rejected: Counter[str] = Counter()
        self._dropped: Counter[str] = Counter()
        self._late: Counter[str] = Counter()
        self._gaps: Counter[str] = Counter()
        self._received = 0
        self._controls = 0
        self._epochs = 0
        self._truth = 0
        self._dt_capped = 0
        self._obs_before_control = 0
        self._update_index = 0
        self._estimator_errors = 0
        self._reset_stream_state()

        # outputs
        self._last_pose_json: bytes | None = None
        self._last_pose_stamp: int | None = None
        self._pose_cache: tuple[bytes, PoseEstimate] | None = None
        self._state = "tracking"
        self._cov_json = "null"
        self._cov_stamp_json = "null"
        self._nonfinite = False
        self._fox_stamp = -(1 << 62)
        self._fox_period_ns = int(options.foxglove_pose_period_s * 1e9)
        self._estimate: Estimate | None = None
        self._estimate_index = -1
        self._estimate_stamp: int | None = None
        self._map: MapEstimate | None = None
        self._map_index = -1
        self._next_map = time.monotonic() + options.map_period_s
        self._hist_t = array("q")
        self._hist_x = array("d")
        self._hist_y = array("d")
        self._hist_th = array("d")
        self._hist_truncated = False
        self._hist_max = options.mean_history_max
        self._pose_head = f'{{"robot_id":"{self.robot_id}","stamp_ns":'

        self.recording_path: Path | None = None
        self._recorder: Recorder | None = None
        if options.record and recordings_dir is not None:
            self.recording_path = Path(recordings_dir) / f"{self.robot_id}-{_utc_name()}.mcap"
            self._recorder = Recorder(self.recording_path, host=recorder_host, flush_period_s=options.flush_period_s)
            self._recorder.write_input(config)

        self._pub_pose = self._pub_map = self._queryable = None
        if self._zs is not None and options.publish:
            self._declare_outputs()

        self._thread = threading.Thread(target=self._run, name=f"session:{self.robot_id}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ zenoh outputs
    def _declare_outputs(self) -> None:
        import zenoh

        base = f"{KEY_PREFIX}/slam/{self.robot_id}"
        try:
            self._pub_pose = self._zs.declare_publisher(
                f"{base}/pose", congestion_control=zenoh.CongestionControl.DROP
            )
            self._pub_map = self._zs.declare_publisher(f"{base}/map", congestion_control=zenoh.CongestionControl.DROP)
            self._queryable = self._zs.declare_queryable(f"{base}/state", self._on_query)
        except Exception:
            self._undeclare_outputs()
            raise

    def _undeclare_outputs(self) -> None:
        for name in ("_queryable", "_pub_pose", "_pub_map"):
            ent = getattr(self, name, None)
            setattr(self, name, None)
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception:  # noqa: BLE001 - the zenoh session may already be closed
                    log.debug("undeclare %s of %s failed", name, self.robot_id, exc_info=True)

    def _on_query(self, query: Any) -> None:
        try:
            params = str(query.parameters or "")
            if "fields=status" in params:
                payload = self.status().to_json()
            else:
                payload = self.snapshot().to_json()
            query.reply(query.key_expr, payload)
        except Exception as exc:  # noqa: BLE001 - never let a query kill the zenoh callback thread
            log.warning("state query for %s failed: %s", self.robot_id, exc)
            try:
                query.reply_err(f"state of {self.robot_id} unavailable: {exc}")
            except Exception:  # noqa: BLE001
                pass

    # ------------------------------------------------------------------ producers
    def submit(self, kind: str, msg: Any, raw: bytes | None = None) -> bool:
        """Queue one validated input (never blocks). False when the queue is full or the session closed.

        ``raw`` is the message's JSON as received (recorded as is; re-encoded when None).
        """
        if kind not in INPUT_KINDS:
            raise ValueError(f"kind {kind!r}: expected one of {INPUT_KINDS}")
        item = self._prepare(kind, msg, raw)
        if item is None:
            with self._in_lock:
                self._received += 1
            return False
        return self._enqueue(item)

    def submit_raw(self, kind: str, model: type, payload: bytes, channel: str | None = None) -> bool:
        """Queue one input as received, to be validated as ``model`` by the worker (never blocks).

        What the Zenoh ingest uses for data channels: the subscriber's callback only routes the
        payload, and the pydantic validation runs on this session's worker, so one robot's
        stream never has two threads competing for the GIL per message. A payload that fails
        validation is counted in ``rejected`` (by reason) and changes no state, exactly as a
        message rejected by :func:`service.messages.parse` before queueing. False when the
        queue is full or the session closed.
        """
        if kind not in _INPUT_KIND_SET:
            raise ValueError(f"kind {kind!r}: expected one of {INPUT_KINDS}")
        return self._enqueue((kind, None, payload, (model, channel or kind)))

    def _enqueue(self, item: tuple[str, Any, Any, Any]) -> bool:
        with self._in_lock:  # never the session lock: the worker holds that while processing
            self._received += 1
            if self._closed:
                self._in_dropped["session_closed"] += 1
                return False
            if len(self._queue) >= self.options.queue_size:
                self._in_dropped["queue_full"] += 1
                full = True
            else:
                self._queue.append(item)
                full = False
        if full:
            self._rlog.warning(
                f"queue_full:{self.robot_id}", "robot %s: session queue full (%d); dropping input",
                self.robot_id, self.options.queue_size,
            )
            return False
        if self._sleeping:
            self._wake_ev.set()
        return True

    def count_rejected(self, reason: str) -> None:
        """Count a message for this robot that failed validation (it changes no state)."""
        with self._in_lock:
            self._received += 1
            self._rejected[reason] += 1

    def _prepare(self, kind: str, msg: Any, raw: bytes | None) -> tuple[str, Any, Any, Any] | None:
        """The queue item of a validated message: (kind, msg, raw, the estimator's input arrays);
        None (counted as rejected ``shape``) for a control whose size does not fit the motion model."""
        if kind == "control":
            if len(msg.u) != self._k:
                with self._in_lock:
                    self._rejected["shape"] += 1
                self._rlog.warning(
                    f"shape:{self.robot_id}",
                    "robot %s: control seq %d has %d values; expected %d for motion model %r",
                    self.robot_id, msg.seq, len(msg.u), self._k, self.config.motion_model.name,
                )
                return None
            return kind, msg, raw, np.array(msg.u, dtype=np.float64)
        if kind == "observations":
            obs = msg.observations
            return kind, msg, raw, (
                np.array([(o.range_m, o.bearing_rad) for o in obs], dtype=np.float64).reshape(-1, 2),
                np.array([-1 if o.landmark_id is None else o.landmark_id for o in obs], dtype=np.int64),
            )
        return kind, msg, raw, None

    def _validate(self, item: tuple[str, Any, Any, Any]) -> tuple[str, Any, Any, Any] | None:
        """Worker side of :meth:`submit_raw`: parse the payload; None when it is rejected (counted)."""
        kind, _none, payload, (model, channel) = item
        try:
            # The one validation of the message (no re-serialisation): what parse() does, minus
            # two Python frames. A failure is re-run through parse() for its reason and text.
            msg = model.__pydantic_validator__.validate_json(payload)
        except Exception:  # noqa: BLE001 - ValidationError, or undecodable bytes
            exc = _message_error(model, payload)
            with self._in_lock:
                self._rejected[exc.reason] += 1
            self._rlog.warning(
                f"reject:{exc.reason}", "ingest: robot %s: rejected (%s): %s", self.robot_id, exc.reason, f"{channel}: {exc}"
            )
            return None
        return self._prepare(kind, msg, payload)

    # ------------------------------------------------------------------ readers
    def status(self) -> SessionStatus:
        """Counters, stamps and the tracking state."""
        with self._lock:
            state, reason, nis_mean, bound = self._tracking_state()
            n_eff = None if self._estimate is None else float(max(0.0, self._estimate.n_eff))
            age = None if self._last_processed_wall is None else max(0.0, time.monotonic() - self._last_processed_wall)
            with self._in_lock:
                received, rejected = self._received, dict(self._rejected)
                dropped = dict(self._dropped + self._in_dropped)
                pending = len(self._queue) + self._inflight + len(self._heap)
            if self._estimator_errors:
                dropped["estimator_error"] = self._estimator_errors
            return SessionStatus(
                robot_id=self.robot_id,
                estimator=self.config.estimator,
                particles=self.config.particles,
                seed=self.config.seed,
                default_config=self.is_default_config,
                config_digest=self.config_digest,
                state=state,
                state_reason=reason,
                n_eff=n_eff,
                nis_mean=nis_mean,
                nis_bound_99=bound,
                last_control_stamp_ns=self._last_control_stamp_seen,
                last_observations_stamp_ns=self._last_obs_stamp_seen,
                last_truth_stamp_ns=self._last_truth_stamp,
                last_processed_stamp_ns=self._last_processed_stamp,
                last_control_seq=self._max_seq["control"],
                last_observations_seq=self._max_seq["observations"],
                controls_processed=self._controls,
                observations_processed=self._epochs,
                truth_received=self._truth,
                received=received,
                pending=pending,
                rejected=rejected,
                dropped=dropped,
                late=dict(self._late),
                seq_gaps=dict(self._gaps),
                dt_capped=self._dt_capped,
                observations_before_control=self._obs_before_control,
                time_jump_back=self._jump_stamp is not None,
                time_jump_back_stamp_ns=self._jump_stamp,
                age_s=age,
                started_unix_s=self._started_unix,
                recording=None if self.recording_path is None else str(self.recording_path),
                closed=self._closed,
            )

    def pose(self) -> PoseEstimate | None:
        """The latest pose (None before the first processed input)."""
        with self._lock:
            return self._pose_locked()

    def _pose_locked(self) -> PoseEstimate | None:
        data = self._last_pose_json
        if data is None:
            return None
        if self._pose_cache is None or self._pose_cache[0] is not data:
            self._pose_cache = (data, PoseEstimate.model_validate_json(data))
        return self._pose_cache[1]

    def map(self) -> MapEstimate:
        """The map and full pose estimate, fresh."""
        with self._lock:
            return self._fresh_map()

    def snapshot(self) -> SessionState:
        """Status, pose and map at one instant."""
        with self._lock:
            m = self._fresh_map()
            return SessionState(status=self.status(), pose=self._pose_locked(), map=m)

    def trajectory(self) -> Trajectory:
        """The highest-weight particle's path (per observation epoch) and the causal mean poses."""
        with self._lock:
            est = self._fresh_estimate()
            idx = np.asarray(est.path_stamps_index, dtype=np.int64)
            us, start = self._update_stamps, self._update_stamps_start
            stamps = [us[i - start] if 0 <= i - start < len(us) else 0 for i in idx.tolist()]
            path = [tuple(p) for p in np.asarray(est.path, dtype=np.float64).reshape(-1, 3).tolist()]
            return Trajectory(
                robot_id=self.robot_id,
                path_stamps_ns=stamps,
                path=path,
                mean_stamps_ns=self._hist_t.tolist(),
                mean=list(zip(self._hist_x.tolist(), self._hist_y.tolist(), self._hist_th.tolist())),
                mean_truncated=self._hist_truncated,
            )

    def estimate(self) -> Estimate:
        """The estimator's full :class:`~estimators.base.Estimate`, fresh."""
        with self._lock:
            return self._fresh_estimate()

    # ------------------------------------------------------------------ control
    def reset(self, pose: tuple[float, float, float] | None = None, timeout: float = 5.0) -> None:
        """Restart the estimate from ``pose`` (default: the config's initial pose) with an empty map.

        Applied by the worker between two inputs; clears the time-jump flag, the stamps, the
        seq history and the reorder buffer (its items are counted as dropped ``reset``).
        Raises ``TimeoutError`` if the worker did not apply it within ``timeout``.
        """
        if pose is not None:
            p = tuple(float(v) for v in pose)
            if len(p) != 3 or not all(math.isfinite(v) for v in p):
                raise ValueError(f"reset pose: expected 3 finite numbers (x, y, theta), got {pose!r}")
            pose = p  # type: ignore[assignment]
        self._command("reset", pose, timeout)

    def wait_idle(self, timeout: float) -> bool:
        """Wait until the queue and the reorder buffer are empty and processed (tests, bench)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                idle = not self._queue and not self._inflight and not self._heap and not self._busy
            if idle:
                return True
            time.sleep(0.005)
        return False

    def recording_snapshot(self, dest: str | Path, timeout: float = 10.0) -> Path:
        """A finished MCAP copy of what is recorded so far (for download)."""
        if self._recorder is None:
            raise FileNotFoundError(f"robot {self.robot_id}: this session is not recording")
        return self._recorder.snapshot(dest, timeout)

    def detach(self) -> None:
        """Stop answering on Zenoh (before a replacement session declares the same keys)."""
        with self._lock:
            self._undeclare_outputs()

    def close(self, timeout: float = 10.0) -> None:
        """Process what is queued (bounded by ``timeout``), publish a final map, finish the recording."""
        with self._lock:
            if self._closed:
                first = False
            else:
                self._closed = True
                first = True
        if first:
            self._queue.append(_STOP)
            self._wake()
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.error("robot %s: worker did not finish within %.0f s; abandoning the rest", self.robot_id, timeout)
            self._closing.set()
            self._thread.join(timeout)
        with self._lock:
            self._undeclare_outputs()
        if self._recorder is not None:
            try:
                self._recorder.close(timeout)
            except RecorderError as exc:
                log.error("robot %s: recording %s not finished: %s", self.robot_id, self.recording_path, exc)

    @property
    def closed(self) -> bool:
        return self._closed

    def _command(self, name: str, arg: Any, timeout: float) -> None:
        if self._closed:
            raise RuntimeError(f"robot {self.robot_id}: session is closed")
        ev = threading.Event()
        self._commands.append((name, arg, ev))
        self._wake()
        if not ev.wait(timeout):
            raise TimeoutError(f"robot {self.robot_id}: {name} not applied within {timeout} s")

    def _wake(self) -> None:
        self._wake_ev.set()

    # ------------------------------------------------------------------ worker
    def _reset_stream_state(self) -> None:
        self._heap: list[list[Any]] = []
        self._arrivals: deque[list[Any]] = deque()
        self._counter = 0
        self._seen: dict[str, set[int]] = {"control": set(), "observations": set(), "truth": set()}
        self._recent: dict[str, deque[int]] = {k: deque() for k in self._seen}
        self._max_seq: dict[str, int | None] = {"control": None, "observations": None, "truth": None}
        self._released_seq: dict[str, int | None] = {"control": None, "observations": None}
        self._last_control_stamp_seen: int | None = None
        self._last_obs_stamp_seen: int | None = None
        self._last_truth_stamp: int | None = None
        self._last_processed_stamp: int | None = self.config.start_stamp_ns
        self._last_processed_kind: str | None = None
        self._last_control_stamp: int | None = self.config.start_stamp_ns
        self._controls_since_reset = 0
        self._last_processed_wall: float | None = None
        self._jump_stamp: int | None = None
        self._last_cap_wall: float | None = None
        self._nis_sum: deque[float] = deque(maxlen=self.options.nis_window)  # per update: sum of NIS values
        self._nis_n: deque[int] = deque(maxlen=self.options.nis_window)  # per update: number of values
        self._epochs_unassociated = 0
        # stamp of each observation epoch since the reset, from index _update_stamps_start on
        # (bounded like the estimator's path history)
        self._update_stamps = array("q")
        self._update_stamps_start = 0
        self._busy = False

    def _run(self) -> None:
        opts = self.options
        q, ev = self._queue, self._wake_ev
        popleft = q.popleft
        try:
            while True:
                if not q and not self._commands:
                    self._sleeping = True
                    ev.clear()
                    if not q and not self._commands:  # re-check after clear: no lost wake-up
                        ev.wait(self._next_timeout())
                    self._sleeping = False
                batch = []
                with self._in_lock:  # popped items stay "pending" until their batch is processed
                    while q and len(batch) < _BATCH:
                        batch.append(popleft())
                    self._inflight = len(batch)
                if self._commands:
                    self._run_commands()
                if self._closing.is_set():
                    break
                stop = False
                with self._lock:
                    self._busy = True
                    try:
                        accept, validate, now = self._accept, self._validate, time.monotonic()
                        for item in batch:
                            if item is _STOP:
                                stop = True
                                break
                            if item[1] is None:  # from submit_raw: validate here
                                item = validate(item)
                                if item is None:
                                    continue
                            accept(item, now)
                        if stop:
                            while self._heap:
                                self._release_one()
                        else:
                            self._release_ready()
                    finally:
                        self._inflight = 0
                        self._busy = False
                if stop:
                    break
                now = time.monotonic()
                if now >= self._next_map and self._update_index != self._map_index:
                    with self._lock:
                        self._publish_map()
                    self._next_map = now + opts.map_period_s
        except Exception:  # noqa: BLE001 - keep the process alive; the status shows the session closed
            log.exception("robot %s: session worker failed", self.robot_id)
            with self._lock:
                self._closed = True
        finally:
            try:
                with self._lock:
                    if self._update_index != self._map_index:
                        self._publish_map()
            except Exception:  # noqa: BLE001
                log.exception("robot %s: final map failed", self.robot_id)
            while self._commands:  # release waiters
                self._commands.popleft()[2].set()

    def _next_timeout(self) -> float | None:
        t: float | None = None
        now = time.monotonic()
        if self._arrivals:
            t = max(0.0, self._arrivals[0][4] + self.options.reorder_window_s - now)
        if self._update_index != self._map_index:
            tm = max(0.0, self._next_map - now)
            t = tm if t is None else min(t, tm)
        return t

    def _run_commands(self) -> None:
        while self._commands:
            name, arg, ev = self._commands.popleft()
            try:
                if name == "reset":
                    with self._lock:
                        self._do_reset(arg)
            except Exception:  # noqa: BLE001
                log.exception("robot %s: command %s failed", self.robot_id, name)
            finally:
                ev.set()

    def _do_reset(self, pose: tuple[float, float, float] | None) -> None:
        n = len(self._heap)
        if n:
            self._dropped["reset"] += n
        self._reset_stream_state()
        self._last_processed_stamp = None
        self._last_control_stamp = None
        self._est.reset(None if pose is None else np.asarray(pose, dtype=np.float64))
        self._estimate = None
        self._estimate_index = -1
        self._update_index += 1
        p = self._est.mean_pose()
        self._cov_json, self._cov_stamp_json, self._nonfinite = "null", "null", False
        stamp = self._last_pose_stamp if self._last_pose_stamp is not None else self.config.start_stamp_ns
        self._emit_pose(stamp, "reset", None, p)
        log.info("robot %s: reset to %s", self.robot_id, "initial pose" if pose is None else pose)

    # -- acceptance and ordering
    # The hot path (every input message): _accept -> heap -> _release_one -> _process -> _emit_pose.
    # Heap entries are lists [stamp, rank, seq, counter, accepted_wall, kind, msg, alive, raw, data]
    # (``data``: the estimator's input arrays, built by _prepare()).
    def _accept(self, item: tuple[str, Any, bytes | None, Any], now: float) -> None:
        kind, msg, raw, data = item
        if kind == "truth_map":
            if self._recorder is not None:
                self._recorder.write_input(msg, raw)
            return
        seq = msg.seq
        seen = self._seen[kind]
        # The last _RECENT_SEQS seqs per channel; an older duplicate also has an old stamp (late).
        if seq in seen:
            self._dropped["duplicate"] += 1
            self._rlog.warning(f"duplicate:{self.robot_id}", "robot %s: duplicate %s seq %d dropped", self.robot_id, kind, seq)
            return
        stamp = msg.stamp_ns
        if kind != "truth":
            last = self._last_processed_stamp
            if last is not None and (
                stamp < last or (stamp == last and kind == "control" and self._last_processed_kind == "observations")
            ):
                self._reject_old(kind, stamp, seq)  # counts it (late or time_jump_back)
                return
        # remember the seq
        seen.add(seq)
        recent = self._recent[kind]
        recent.append(seq)
        if len(recent) > _RECENT_SEQS:
            seen.discard(recent.popleft())
        top = self._max_seq[kind]
        if top is None or seq > top:
            self._max_seq[kind] = seq
        if kind == "truth":
            self._truth += 1
            lt = self._last_truth_stamp
            if lt is None or stamp > lt:
                self._last_truth_stamp = stamp
            if self._recorder is not None:
                self._recorder.write_input(msg, raw)
            return
        if kind == "control":
            w = self._last_control_stamp_seen
            if w is None or stamp > w:
                self._last_control_stamp_seen = stamp
            rank = 0
        else:
            w = self._last_obs_stamp_seen
            if w is None or stamp > w:
                self._last_obs_stamp_seen = stamp
            rank = 1
        entry = [stamp, rank, seq, self._counter, now, kind, msg, True, raw, data]
        self._counter += 1
        heapq.heappush(self._heap, entry)
        self._arrivals.append(entry)

    def _reject_old(self, kind: str, stamp: int, seq: int) -> bool:
        last = self._last_processed_stamp
        if last is None:
            return False
        if stamp < last - int(self.options.time_jump_back_s * 1e9):
            self._dropped["time_jump_back"] += 1
            if self._jump_stamp is None:
                self._jump_stamp = stamp
                log.warning(
                    "robot %s: time jumped back (%s seq %d at %d ns, %.3f s before the last processed %d ns); "
                    "dropping the old timeline until a reset or a new config",
                    self.robot_id, kind, seq, stamp, (last - stamp) * 1e-9, last,
                )
            return True
        if stamp < last or (kind == "control" and stamp == last and self._last_processed_kind == "observations"):
            self._late[kind] += 1
            self._rlog.warning(
                f"late:{self.robot_id}", "robot %s: late %s seq %d (stamp %d < last processed %d) dropped",
                self.robot_id, kind, seq, stamp, last,
            )
            return True
        return False

    def _release_ready(self) -> None:
        opts = self.options
        heap = self._heap
        release = self._release_one
        while len(heap) > opts.reorder_max:
            release()
        wm_c, wm_o = self._last_control_stamp_seen, self._last_obs_stamp_seen
        if wm_c is not None and wm_o is not None:
            wm = wm_c if wm_c < wm_o else wm_o
            while heap and heap[0][0] <= wm:
                release()
        arrivals = self._arrivals
        if not arrivals:
            return
        now = time.monotonic()
        while arrivals:
            front = arrivals[0]
            if not front[7]:
                arrivals.popleft()
                continue
            if now - front[4] < opts.reorder_window_s:
                break
            key = front[:4]
            while heap and heap[0][:4] <= key:
                release()

    def _release_one(self) -> None:
        entry = heapq.heappop(self._heap)
        entry[7] = False
        arrivals = self._arrivals
        while arrivals and not arrivals[0][7]:
            arrivals.popleft()
        stamp, _rank, seq, _c, _t, kind, msg, _alive, raw, data = entry
        last = self._last_processed_stamp
        if last is not None and (
            stamp < last or (stamp == last and kind == "control" and self._last_processed_kind == "observations")
        ):
            self._reject_old(kind, stamp, seq)  # counts it
            return
        released = self._released_seq
        prev = released[kind]
        if prev is None or seq > prev:
            if prev is not None and seq > prev + 1:
                self._gaps[kind] += seq - prev - 1
            released[kind] = seq
        self._process(kind, msg, raw, data)

    # -- estimation
    def _process(self, kind: str, msg: Control | Observations, raw: bytes | None, data: Any) -> None:
        stamp = msg.stamp_ns
        try:
            if kind == "control":
                prev = self._last_control_stamp
                dt = 0.0 if prev is None else (stamp - prev) * 1e-9
                if dt > self.options.max_dt_s:
                    self._dt_capped += 1
                    self._last_cap_wall = time.monotonic()
                    self._rlog.warning(
                        f"dt_capped:{self.robot_id}", "robot %s: control seq %d dt %.3f s capped at %.3f s",
                        self.robot_id, msg.seq, dt, self.options.max_dt_s,
                    )
                    dt = self.options.max_dt_s
                self._est.predict(data, dt)
                self._last_control_stamp = stamp
                self._controls += 1
                self._controls_since_reset += 1
            else:
                z, ids = data
                if self._controls_since_reset == 0:
                    self._obs_before_control += 1
                self._est.update(z, ids)
                us = self._update_stamps
                us.append(stamp)
                cap = self.options.path_history_max
                if cap and len(us) > 2 * cap:  # the estimator keeps at most the last `cap` epochs
                    del us[:cap]
                    self._update_stamps_start += cap
                self._epochs += 1
                self._track_nis(len(ids))
                if self._epochs == _GC_FREEZE_EPOCHS and self.config.estimator not in _gc_frozen:
                    _freeze_gc_once(self.config.estimator)
        except Exception as exc:  # noqa: BLE001 - a bad input must not kill the session
            self._estimator_errors += 1
            self._rlog.warning(
                f"estimator:{self.robot_id}", "robot %s: estimator rejected %s seq %d: %s", self.robot_id, kind, msg.seq, exc
            )
            return
        self._last_processed_stamp = stamp
        self._last_processed_kind = kind
        self._last_processed_wall = time.monotonic()
        self._update_index += 1
        self._emit_pose(stamp, kind, msg.seq, self._est.mean_pose(), msg, raw)

    def _track_nis(self, n_obs: int) -> None:
        nis = getattr(self._est, "last_nis", None)
        values = nis() if callable(nis) else getattr(self._est, "_last_nis", None)
        if values is None:
            return
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        v = v[np.isfinite(v)]
        if v.size:
            self._nis_sum.append(float(v.sum()))
            self._nis_n.append(int(v.size))
            self._epochs_unassociated = 0
        elif n_obs:
            self._epochs_unassociated += 1

    def _tracking_state(self) -> tuple[str, str, float | None, float | None]:
        if self._nonfinite:
            return "lost", "the estimator produced a non-finite pose; reset the session", None, None
        total = sum(self._nis_sum)
        q = sum(self._nis_n)
        mean = total / q if q else None
        bound = _chi2_mean_bound(q, 0.99) if q else None
        if mean is not None and bound is not None and mean > 5.0 * bound:
            return "lost", f"mean NIS {mean:.1f} over {q} innovations is above 5x the 99% bound {bound:.2f}", mean, bound
        if self._epochs_unassociated >= self.options.lost_after_epochs:
            return "lost", f"no observation associated in the last {self._epochs_unassociated} epochs", mean, bound
        reasons = []
        if mean is not None and bound is not None and mean > bound:
            reasons.append(f"mean NIS {mean:.2f} over {q} innovations above the 99% bound {bound:.2f}")
        now = time.monotonic()
        if self._last_cap_wall is not None and now - self._last_cap_wall < self.options.stale_after_s:
            reasons.append(f"control gap longer than {self.options.max_dt_s} s (dt capped)")
        if self._jump_stamp is not None:
            reasons.append("time jumped back; reset to accept the new timeline")
        if self._estimate is not None and self._estimate.n_eff < 0.1 * self.config.particles:
            reasons.append(f"N_eff {self._estimate.n_eff:.1f} below 10% of the particles")
        if self._last_processed_wall is not None and now - self._last_processed_wall > self.options.stale_after_s:
            reasons.append(f"no input for {now - self._last_processed_wall:.1f} s")
        if reasons:
            return "degraded", "; ".join(reasons), mean, bound
        return "tracking", "", mean, bound

    # -- outputs
    def _emit_pose(
        self, stamp: int, trigger: str, seq: int | None, p: np.ndarray, msg: Any = None, raw: bytes | None = None
    ) -> None:
        """Publish and record the pose after one update; ``msg`` (with ``raw``, its JSON as
        received): the processed input, recorded first, in the same recorder item."""
        rec = self._recorder
        x, y, th = p.tolist()
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(th)):
            self._nonfinite = True
            self._rlog.warning(f"nonfinite:{self.robot_id}", "robot %s: estimator produced a non-finite pose", self.robot_id)
            if rec is not None and msg is not None:
                rec.write_input(msg, raw)
            return
        ui = self._update_index
        if (ui & 7) == 0 or self._last_pose_json is None:
            self._state = self._tracking_state()[0]
        # Hand-built JSON of PoseEstimate (same fields and order as the model; the session's
        # robot id matches [A-Za-z0-9_-]); tests check it validates as PoseEstimate.
        data = (
            f'{self._pose_head}{stamp},"update_index":{ui},'
            f'"trigger":"{trigger}","trigger_seq":{"null" if seq is None else seq},'
            f'"x":{x!r},"y":{y!r},"theta":{th!r},"covariance":{self._cov_json},'
            f'"covariance_stamp_ns":{self._cov_stamp_json},"state":"{self._state}",'
            f'"controls_processed":{self._controls},"observations_processed":{self._epochs}}}'
        ).encode()
        self._last_pose_json = data
        self._last_pose_stamp = stamp
        hist_t = self._hist_t
        if len(hist_t) >= self._hist_max:
            half = len(hist_t) // 2
            for arr in (hist_t, self._hist_x, self._hist_y, self._hist_th):
                del arr[:half]
            self._hist_truncated = True
        hist_t.append(stamp)
        self._hist_x.append(x)
        self._hist_y.append(y)
        self._hist_th.append(th)
        if rec is not None:
            fox = trigger != "control" or stamp - self._fox_stamp >= self._fox_period_ns
            if fox:
                self._fox_stamp = stamp
            if msg is None:
                rec.write_estimate(stamp, data, x, y, th, foxglove_pose=fox)
            else:
                rec.write_update(
                    _INPUT_TOPICS[trigger], stamp, raw if raw is not None else msg.to_json(), data, x, y, th, fox
                )
        pub = self._pub_pose
        if pub is not None:
            try:
                pub.put(data)
            except Exception:  # noqa: BLE001 - zenoh session closing
                self._rlog.warning(f"publish:{self.robot_id}", "robot %s: pose publication failed", self.robot_id)

    def _fresh_estimate(self) -> Estimate:
        if self._estimate is None or self._estimate_index != self._update_index:
            self._estimate = self._est.estimate()
            self._estimate_index = self._update_index
            self._estimate_stamp = self._last_pose_stamp if self._last_pose_stamp is not None else self.config.start_stamp_ns
            cov = np.asarray(self._estimate.pose_cov, dtype=np.float64).reshape(9)
            if np.all(np.isfinite(cov)):
                self._cov_json = "[" + ",".join(repr(v) for v in cov.tolist()) + "]"
                self._cov_stamp_json = str(self._estimate_stamp)
        return self._estimate

    def _fresh_map(self) -> MapEstimate:
        if self._map is not None and self._map_index == self._update_index:
            return self._map
        est = self._fresh_estimate()
        covs = np.asarray(est.landmark_covs, dtype=np.float64).reshape(-1, 4).tolist()
        lms = np.asarray(est.landmarks, dtype=np.float64).reshape(-1, 2).tolist()
        ids = np.asarray(est.landmark_ids).reshape(-1).tolist()
        self._map = MapEstimate(
            robot_id=self.robot_id,
            stamp_ns=self._estimate_stamp or 0,
            update_index=self._update_index,
            x=float(est.pose[0]),
            y=float(est.pose[1]),
            theta=float(est.pose[2]),
            covariance=[float(v) for v in np.asarray(est.pose_cov).reshape(9)],
            n_eff=float(max(0.0, est.n_eff)),
            particles=int(est.particles),
            landmarks=[
                LandmarkEstimate(id=int(i), x=mx, y=my, covariance=c) for i, (mx, my), c in zip(ids, lms, covs)
            ],
        )
        self._map_index = self._update_index
        return self._map

    def _publish_map(self) -> None:
        m = self._fresh_map()
        if self._recorder is not None and not self._recorder.closed:
            est = self._estimate
            self._recorder.write_map(m, None if est is None else np.asarray(est.path, dtype=np.float64))
        pub = self._pub_map
        if pub is not None:
            try:
                pub.put(m.to_json())
            except Exception:  # noqa: BLE001
                self._rlog.warning(f"publish:{self.robot_id}", "robot %s: map publication failed", self.robot_id)
