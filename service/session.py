"""Online estimation sessions: one :class:`RobotSession` per robot, managed by :class:`service.manager.SessionManager`.

A session's worker (its own thread, or passes on the manager's small pool of worker threads:
:mod:`service.session_pool`) is fed by a bounded queue (:class:`~service.session_inputs.InputQueue`:
:meth:`RobotSession.submit` never blocks), so the Zenoh callbacks and the HTTP server never wait
for a robot (on a pool, a slow robot's pass delays the others on its thread by one batch). The worker orders the stream (:class:`~service.reorder.ReorderBuffer`),
runs the config's estimator (default ``sofastslam``), publishes after every pass of its worker the
latest pose on ``sofastslam/slam/<id>/pose`` and every pose of the pass on ``.../poses``
(service/session_output.py), ``.../map`` throttled, answers the queryable
``sofastslam/slam/<id>/state``, and feeds the session's :class:`~service.recorder.Recorder`.
Readers never wait for it: :meth:`RobotSession.status`, :meth:`~RobotSession.pose`,
:meth:`~RobotSession.map`, :meth:`~RobotSession.trajectory` and :meth:`~RobotSession.snapshot`
come from the snapshot it publishes (:mod:`service.session_view`, which says how old a read can be).

A session never dies of its data (docs/design.md, "Service internals"): values beyond the
config's limits and stamps beyond the horizon are rejected; an exception in the worker is
logged and counted, and the worker goes on; after every update the mean pose, and at every map
publication the whole estimate, is checked finite. A non-finite state is replaced by the last
checkpoint (the estimator's arrays copied, :mod:`service.session_checkpoint`, restored exactly as a ``copy.deepcopy``; taken at the first map publication at least
``checkpoint_period_s`` after the previous one, and at least 50x its own cost after it, so at
most 2 % of the worker's time; always of a state checked finite), or by the
initial (reset) pose before the first checkpoint; counted ``diverged``, and an event
``diverged`` is published. The input that made it non-finite is counted ``dropped["diverged"]``.

Throughput and capacity (docs/live-performance.md): payloads from Zenoh are validated once by
the worker (:meth:`RobotSession.submit_raw`; a batched sample in one pass), up to 64 queue items a
pass; a batch in order takes the in-order lane (service/session_lane.py: decoded in columns, its
controls between epochs in one ``predict_many``, one recorder item per run); otherwise one
hand-built pose JSON per update is shared by the recording and the pass's publication.
"""

from __future__ import annotations

import logging
import math
import secrets
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from estimators.base import Estimate, make_estimator

from .events import EventPublisher
from .foxglove_live import robot_sink
from .session_taps import taps_for
from .messages import MAX_ABS_COORD_M, MapEstimate, PoseEstimate, RunConfig, SessionState, SessionStatus, Trajectory
from .options import ByteBudget, RateLimitedLog, SessionOptions
from .recorder import Recorder, RecorderError, RecorderHost
from .reorder import ReorderBuffer
from .session_config import config_digest, default_config_for, filter_config_for, path_history_epochs, utc_name
from .session_inputs import INPUT_KINDS, InputQueue
from .session_output import KEY_PREFIX
from .session_pool import WorkerPool
from .session_view import SessionView
from .session_worker import SessionWorker
from .tracking import TrackingMonitor, tracking_state

__all__ = [
    "RobotSession",
    "filter_config_for",
    "default_config_for",
    "config_digest",
    "KEY_PREFIX",
    "INPUT_KINDS",
]

log = logging.getLogger(__name__)


class RobotSession(SessionWorker):
    """One robot's online estimation (see the module docstring). All public methods are thread-safe."""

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
        events: EventPublisher | None = None,
        budget: ByteBudget | None = None,
        pool: WorkerPool | None = None,
    ) -> None:
        if config.seed is None:
            config = config.model_copy(update={"seed": secrets.randbits(32)})
        self.robot_id = config.robot_id
        self.config = config
        self.options = options
        self.is_default_config = is_default_config
        self.config_digest = received_digest or config_digest(config)
        self._zs = zenoh_session
        self._events = events
        self._lock = threading.RLock()  # the worker's, held while it processes a batch; estimate() takes it
        self._out_lock = threading.Lock()  # the Zenoh output declarations
        self._rlog = RateLimitedLog(log)
        self._in = InputQueue(config, options, self._rlog, budget)
        self._commands: list[tuple[str, Any, threading.Event]] = []
        self._started_unix = time.time()
        self._closing = threading.Event()
        self._worker_done = threading.Event()  # set when the worker has finished (thread or pool)

        fcfg = replace(filter_config_for(config), path_history_max=path_history_epochs(options, config.particles))
        self._est = make_estimator(config.estimator, fcfg, np.random.default_rng(config.seed))
        self._order = ReorderBuffer(self.robot_id, options, config.start_stamp_ns, self._rlog)
        self._nis = TrackingMonitor(options)
        self._view = SessionView(self.robot_id, options.mean_history_max)
        self._init_worker_state()

        self._recorder: Recorder | None = None
        if options.record and recordings_dir is not None:
            path = Path(recordings_dir) / f"{self.robot_id}-{utc_name()}.mcap"
            self._recorder = Recorder(path, host=recorder_host, flush_period_s=options.flush_period_s,
                                      compression=options.record_compression)
            self._recorder.write_input(config)

        self._pub_pose = self._pub_poses = self._pub_map = self._queryable = None
        self._matched = {"pose": False, "poses": False}  # someone subscribes to .../pose, .../poses
        #: the live cross-check's tap of this session (service/crosscheck_tap.py), set by its attach_session;
        #: set before the state queryable is declared: a query may arrive before construction ends
        self.crosscheck: Any = None
        if self._zs is not None and options.publish:
            self._declare_outputs()

        self._refresh_map(publish=False)  # readers have a map from the start
        self._publish_counters()
        # the taps (service/session_taps.py): the live Foxglove channels (docs/foxglove-live.md) and
        # every registered tap, fed like a second recorder; made last, so that a construction
        # failure above never leaves one open
        fox = robot_sink(self.robot_id)
        self._taps = ((fox,) if fox is not None else ()) + taps_for(self.robot_id, config)
        for tap in self._taps:  # a tap that wants the session (its recording) has attach_session
            attach = getattr(tap, "attach_session", None)
            if attach is not None:
                attach(self)
        if self._taps:
            self._tap("write_input", config)
        self._pool = pool
        if pool is not None:  # the manager's worker threads (service/session_pool.py)
            pool.add(self)
        else:
            threading.Thread(target=self._run, name=f"session:{self.robot_id}", daemon=True).start()

    # ------------------------------------------------------------------ zenoh outputs
    def _on_query(self, query: Any) -> None:
        try:
            params = str(query.parameters or "")
            payload = self.status().to_json() if "fields=status" in params else self.snapshot().to_json()
            query.reply(query.key_expr, payload)
        except Exception as exc:  # noqa: BLE001 - never let a query kill the zenoh callback thread
            log.warning("state query for %s failed: %s", self.robot_id, exc)
            try:
                query.reply_err(f"state of {self.robot_id} unavailable: {exc}")
            except Exception:  # noqa: BLE001
                pass

    # ------------------------------------------------------------------ producers
    def submit(self, kind: str, msg: Any, raw: bytes | None = None) -> bool:
        """Queue one validated input (never blocks). False when it is rejected (a value beyond the
        config's limits, a control of the wrong size), the queue is full or the session closed.

        ``raw`` is the message's JSON as received (recorded as is; re-encoded when None).
        """
        return self._in.submit(kind, msg, raw)

    def submit_raw(self, kind: str, model: type, payload: bytes, channel: str | None = None) -> bool:
        """Queue one input as received, to be validated as ``model`` by the worker (never blocks).

        What the Zenoh ingest uses for data channels: the subscriber's callback only routes the
        payload, and the pydantic validation runs on this session's worker, so one robot's
        stream never has two threads competing for the GIL per message. A payload that fails
        validation is counted in ``rejected`` (by reason) and changes no state, exactly as a
        message rejected by :func:`service.messages.parse` before queueing. False when the
        queue is full (in messages or bytes) or the session closed.
        """
        return self._in.submit_raw(kind, model, payload, channel)

    def count_rejected(self, reason: str) -> None:
        """Count a data message for this robot that failed validation (it changes no state)."""
        self._in.count_rejected(reason)

    def note_config_error(self, reason: str, text: str) -> None:
        """Count a config for this robot that was rejected (the session is unchanged): shown in the
        status as ``config_errors`` and ``last_config_error``; never counted in ``received``."""
        self._in.note_config_error(reason, text)

    # ------------------------------------------------------------------ readers
    def status(self) -> SessionStatus:
        """Counters (as of the worker's last batch), stamps and the tracking state."""
        c = self._view.counters
        n_eff = self._view.n_eff  # of the last map publication (no parse of the map's JSON)
        received, rejected, dropped, pending, qbytes, cfg_errors, last_cfg_error, closed, samples = self._in.counts()
        for k, v in c.rejected.items():
            rejected[k] = rejected.get(k, 0) + v
        for k, v in c.dropped.items():
            dropped[k] = dropped.get(k, 0) + v
        state, reason = tracking_state(
            c.nis, self.options, nonfinite=c.nonfinite, last_cap_wall=c.last_cap_wall, jump_stamp=c.jump_stamp,
            n_eff=n_eff, particles=self.config.particles, last_processed_wall=c.last_processed_wall,
        )
        lw = c.last_processed_wall
        rec = self._recorder
        xc = self.crosscheck
        xr = None if xc is None else xc.latest()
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
            nis_mean=c.nis.mean,
            nis_bound_99=c.nis.bound,
            last_control_stamp_ns=c.last_control_stamp_seen,
            last_observations_stamp_ns=c.last_obs_stamp_seen,
            last_truth_stamp_ns=c.last_truth_stamp,
            last_processed_stamp_ns=c.last_processed_stamp,
            last_control_seq=c.last_control_seq,
            last_observations_seq=c.last_obs_seq,
            controls_processed=c.controls,
            observations_processed=c.epochs,
            truth_received=c.truth,
            received=received,
            samples_received=samples,
            pending=pending + c.buffered,
            rejected=rejected,
            dropped=dropped,
            late=dict(c.late),
            seq_gaps=dict(c.gaps),
            dt_capped=c.dt_capped,
            observations_before_control=c.obs_before_control,
            time_jump_back=c.jump_stamp is not None,
            time_jump_back_stamp_ns=c.jump_stamp,
            age_s=None if lw is None else max(0.0, time.monotonic() - lw),
            started_unix_s=self._started_unix,
            recording=None if rec is None else rec.path.name,
            closed=closed,
            diverged=c.diverged,
            config_errors=cfg_errors,
            last_config_error=last_cfg_error,
            queue_bytes=qbytes,
            truth_maps_received=c.truth_maps,
            internal_errors=c.internal_errors,
            crosscheck_verdict=None if xr is None else xr.verdict,
            crosscheck_checks=0 if xc is None else xc.c["checks_run"],
            crosscheck_stamp_ns=None if xr is None else xr.stamp_ns,
        )

    def accounting(self) -> dict[str, int]:
        """Where every data message went: ``received``, ``processed:<kind>``, ``rejected:<reason>``,
        ``dropped:<reason>``, ``late:<channel>``, ``pending``. Once idle, ``received`` equals the sum
        of all the other entries."""
        st = self.status()
        out = {
            "received": st.received,
            "processed:control": st.controls_processed,
            "processed:observations": st.observations_processed,
            "processed:truth": st.truth_received,
            "processed:truth_map": st.truth_maps_received,
        }
        for prefix, counts in (("rejected", st.rejected), ("dropped", st.dropped), ("late", st.late)):
            for k, v in counts.items():
                out[f"{prefix}:{k}"] = v
        out["pending"] = st.pending
        return out

    def pose(self) -> PoseEstimate | None:
        """The latest pose (None before the first processed input)."""
        return self._view.pose()

    def map(self) -> MapEstimate:
        """The map and full pose estimate of the last map publication."""
        m, _ = self._view.snapshot_map()
        assert m is not None  # published before the worker starts
        return m

    def snapshot(self) -> SessionState:
        """Status, pose and map as published."""
        return SessionState(status=self.status(), pose=self.pose(), map=self.map())

    def trajectory(self) -> Trajectory:
        """The highest-weight particle's path (per observation epoch, as of the last map
        publication) and the causal mean poses (up to the last update)."""
        return self._view.trajectory()

    def estimate(self) -> Estimate:
        """The estimator's full :class:`~estimators.base.Estimate`, fresh: waits for the worker's
        current batch (scoring and tests; the REST reads use the published snapshot)."""
        with self._lock:
            return self._fresh_estimate()

    # ------------------------------------------------------------------ recording
    @property
    def recorder(self) -> Recorder | None:
        """The session's recorder (None when not recording); its producers are thread-safe."""
        return self._recorder

    @property
    def recording_path(self) -> Path | None:
        """The current recording file (it changes when the recorder's writer restarts)."""
        rec = self._recorder
        return None if rec is None else rec.path

    def recording_snapshot(self, dest: str | Path, timeout: float = 10.0) -> Path:
        """A finished MCAP copy of what is recorded so far (for download)."""
        if self._recorder is None:
            raise FileNotFoundError(f"robot {self.robot_id}: this session is not recording")
        return self._recorder.snapshot(dest, timeout)

    def recording_stream(self, timeout: float = 10.0) -> Iterator[bytes]:
        """The bytes of a finished MCAP file of what is recorded so far, produced as consumed."""
        if self._recorder is None:
            raise FileNotFoundError(f"robot {self.robot_id}: this session is not recording")
        return self._recorder.snapshot_stream(timeout)

    # ------------------------------------------------------------------ control
    def reset(self, pose: tuple[float, float, float] | None = None, timeout: float = 5.0) -> None:
        """Restart the estimate from ``pose`` (default: the config's initial pose) with an empty map.

        Applied by the worker between two inputs; clears the time-jump flag, the stamps, the
        seq history and the reorder buffer (its items are counted as dropped ``reset``).
        Raises ``ValueError`` for a pose that is not 3 finite numbers within +-MAX_ABS_COORD_M,
        ``TimeoutError`` if the worker did not apply it within ``timeout``.
        """
        if pose is not None:
            try:
                p = tuple(float(v) for v in pose)
            except (TypeError, ValueError):
                p = ()
            if len(p) != 3 or not all(math.isfinite(v) and abs(v) <= MAX_ABS_COORD_M for v in p):
                raise ValueError(
                    f"reset pose: expected 3 finite numbers (x, y, theta) within +-{MAX_ABS_COORD_M:g}, got {pose!r}"
                )
            pose = p  # type: ignore[assignment]
        self._command("reset", pose, timeout)

    def wait_idle(self, timeout: float) -> bool:
        """Wait until everything queued is processed and published (status, map) (tests, bench)."""
        deadline = time.monotonic() + timeout
        while True:
            if self._idle():
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)

    def detach(self) -> None:
        """Stop answering on Zenoh (before a replacement session declares the same keys); never
        waits for the worker."""
        with self._out_lock:
            self._undeclare_outputs()

    def close(self, timeout: float = 10.0) -> None:
        """Process what is queued (bounded by ``timeout``), publish a final map, finish the recording."""
        self._in.close()
        if not self._worker_done.wait(timeout):
            log.error("robot %s: worker did not finish within %.0f s; abandoning the rest", self.robot_id, timeout)
            self._closing.set()
            self._in.wake.set()
            self._worker_done.wait(timeout)
        self.detach()
        if self._recorder is not None:
            try:
                self._recorder.close(timeout)
            except RecorderError as exc:
                log.error("robot %s: recording %s not finished: %s", self.robot_id, self.recording_path, exc)
        if self._taps:
            self._tap("close")

    @property
    def closed(self) -> bool:
        return self._in.closed

    def _command(self, name: str, arg: Any, timeout: float) -> None:
        if self._in.closed:
            raise RuntimeError(f"robot {self.robot_id}: session is closed")
        ev = threading.Event()
        self._commands.append((name, arg, ev))
        self._in.wake.set()
        if not ev.wait(timeout):
            raise TimeoutError(f"robot {self.robot_id}: {name} not applied within {timeout} s")
