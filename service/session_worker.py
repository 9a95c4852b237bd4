"""The worker of a :class:`~service.session.RobotSession`: batches, estimation, outputs, restore.

:class:`SessionWorker` is the part of ``RobotSession`` that runs on the worker: the session's
own thread, or passes (:meth:`SessionWorker._step`) on the manager's pool
(:mod:`service.session_pool`); ``session.py`` holds construction, the producer and reader API
and control. Per pass, up to 64 queue items
(under the session lock; a batched sample is one item): validate, :class:`~service.reorder.ReorderBuffer`
accept and release, estimator predict/update, pose JSON and recorder item
(:mod:`service.session_output`), or, for a batch in order, the in-order lane (:mod:`service.session_lane`,
a base of this class); then the status counters are published
(:class:`~service.session_view.Counters`) and the pass's poses put on Zenoh. The map is built at every ``map_period_s``
(put on Zenoh, recorded) and once the worker has been idle for ``min(map_period_s, 0.1 s)``
(for readers only). The map, checkpoints and the restore of a non-finite state are in
:mod:`service.session_estimates` (a base of this class).

No exception from the data ends the worker: an input whose handling raises is counted
``dropped["internal_error"]``, an estimator exception ``dropped["estimator_error"]``, anything
else is logged (rate-limited) and the loop goes on.
"""

from __future__ import annotations

import logging
import math
import time
import zlib
from array import array
from collections import Counter
from typing import Any

import numpy as np

from .session_config import freeze_gc_once, gc_frozen, path_history_epochs
from .session_estimates import CHECKPOINTS
from .session_inputs import STOP
from .session_output import INPUT_TOPICS as _INPUT_TOPICS
from .session_pose import pose_head
from .session_lane import SessionLane
from .session_view import Counters

__all__ = ["SessionWorker"]

log = logging.getLogger("service.session")

_GC_FREEZE_EPOCHS = 8  # observation epochs after which a session's estimator kind counts as warmed up
_IDLE_MAP_S = 0.1  # idle time after which the readers' map is brought up to date


#: consecutive batch samples of a pass are taken as one while their payloads add up to at most this (bytes):
#: at real time a robot's pass holds two small samples; flat out each sample is large and taken alone
_MERGE_BYTES = 16 * 1024


def _is_raw_batch(item: Any) -> bool:
    return item is not STOP and item[0] == "batch" and item[1] is None



def map_phase(robot_id: str) -> float:
    """A fraction of the map period in [0, 1), fixed by ``robot_id`` (CRC-32 of its UTF-8 bytes)."""
    return zlib.crc32(robot_id.encode()) / 2.0**32

class SessionWorker(SessionLane):
    """The worker side of :class:`~service.session.RobotSession` (see the module docstring)."""

    robot_id: str
    _lock: Any
    _est: Any

    def _init_worker_state(self) -> None:
        opts = self.options
        self._wdropped: Counter[str] = Counter()  # estimator_error, internal_error, diverged
        self._controls = self._epochs = self._truth_maps = 0
        self._dt_capped = self._obs_before_control = self._diverged = self._internal_errors = 0
        self._update_index = 0
        self._last_control_stamp: int | None = self.config.start_stamp_ns
        self._controls_since_reset = 0
        # stamp of each observation epoch since the reset, from index _update_stamps_start on
        # (bounded like the estimator's path history)
        self._update_stamps = array("q")
        self._update_stamps_start = 0
        self._stamps_cap = path_history_epochs(opts, self.config.particles)
        self._last_cap_wall: float | None = None
        self._last_processed_wall: float | None = None
        self._nonfinite = False
        self._state = "tracking"
        self._cov_json = "null"
        self._cov_stamp_json = "null"
        self._fox_stamp = -(1 << 62)
        self._fox_period_ns = int(opts.foxglove_pose_period_s * 1e9)
        self._pose_head = pose_head(self.robot_id)
        self._poses_head = f'{{"robot_id":"{self.robot_id}","poses":['.encode()
        self._poses_out: list[bytes] = []  # pose JSON of this pass, not yet published
        self._last_pose_stamp: int | None = None
        self._est_cache: tuple[int, Any] | None = None
        self._map_cache: tuple[int, Any, Any, int] | None = None  # (update index, JSON, estimate, stamp)
        self._map_index = -1  # update index of the readers' map
        self._pub_map_index = -1  # ... of the map last put on Zenoh and recorded
        self._pub_path_index = -1  # ... of the last map recorded with its path (service/session_estimates.py)
        self._next_path = 0.0  # monotonic time from which a recorded map carries its path again
        now = time.monotonic()
        # The first map after a phase of the period fixed by the robot's id: sessions started together
        # (a fleet connecting at once) spread their map publications (and the checkpoints taken with
        # them) over the period instead of all building a map in the same instant every period.
        self._next_map = now + opts.map_period_s * map_phase(self.robot_id)
        self._idle_s = min(_IDLE_MAP_S, opts.map_period_s)
        self._last_batch_wall = now
        self._checkpoint: Any = None
        self._ck_epochs = 0
        self._next_checkpoint = now
        self._ck_key = CHECKPOINTS.key()  # the process's checkpoint budget (service/session_estimates.py)
        self._restores = 0  # restores since the last finite map check
        self._reset_pose: tuple[float, float, float] | None = None
        # the NIS window's summary, recomputed when read after the window changed (track: None; clear): it
        # is read with every pass's counters and every 8th pose (about 5 us a call)
        self._nis_summary = self._nis.summary()
        # the session's taps (service/session_taps.py: live Foxglove, cross-check, ROS 2); RobotSession sets them
        self._taps: tuple[Any, ...] = ()

    # ------------------------------------------------------------------ loop
    def _idle(self) -> bool:
        inq = self._in
        with inq.lock:
            queued = bool(inq.queue) or inq.inflight > 0
        c = self._view.counters
        ui = self._update_index
        return not (queued or self._commands or c.buffered) and c.update_index == ui and self._map_index == ui

    def _has_work(self) -> bool:
        return bool(self._in.queue) or bool(self._commands)

    def _run(self) -> None:
        """The session's own thread (``worker_threads = 0``); a pool runs :meth:`_step` instead
        (service/session_pool.py)."""
        inq = self._in
        q, ev = inq.queue, inq.wake
        while True:
            if not q and not self._commands:
                timeout = self._next_timeout()
                inq.wake_by = math.inf if timeout is None else time.monotonic() + timeout
                inq.sleeping = True
                ev.clear()
                if not q and not self._commands:  # re-check after clear: no lost wake-up
                    ev.wait(timeout)
                inq.sleeping = False
            if self._step():
                break
        self._finish_worker()

    def _finish_worker(self) -> None:
        CHECKPOINTS.forget(self._ck_key)
        while self._commands:  # release the waiters of commands that will never run
            self._commands.pop(0)[2].set()
        self._worker_done.set()

    def _step(self) -> bool:
        """One pass of the worker: a batch of at most 64 inputs, commands, the map when due;
        True when the worker is finished (end of stream, or abandoned by close)."""
        inq = self._in
        stop = False
        try:
            batch, nbytes = inq.pop_batch()
            try:
                if self._commands:
                    self._run_commands()
                if self._closing.is_set():
                    return True
                if batch or self._order.heap:
                    stop = self._process_batch(batch)
            finally:
                inq.done(nbytes)
                if self._poses_out:
                    self._flush_poses()
            now = time.monotonic()
            if batch:
                self._last_batch_wall = now
            ui = self._update_index
            if ui != self._pub_map_index and (now >= self._next_map or stop):
                with self._lock:
                    self._refresh_map(publish=True, final=stop)
                    if self._view.counters.update_index != self._update_index:  # restored
                        self._publish_counters()
                self._next_map = now + self.options.map_period_s
            elif ui != self._map_index and not inq.queue and now - self._last_batch_wall >= self._idle_s:
                with self._lock:
                    self._refresh_map(publish=False)
                    if self._view.counters.update_index != self._update_index:
                        self._publish_counters()
            elif self._pub_path_index != self._pub_map_index and (stop or (
                    not inq.queue and now - self._last_batch_wall >= self._idle_s)):
                with self._lock:  # the last recorded map went without its path: at the end or idle, record it
                    self._record_path()
        except Exception:  # noqa: BLE001 - never end the session: log, count, go on
            self._internal_errors += 1
            self._rlog.warning(f"worker:{self.robot_id}", "robot %s: session worker error (continuing)", self.robot_id)
            log.debug("worker error", exc_info=True)
            time.sleep(0.01)
        return stop

    def _process_batch(self, batch: list[Any]) -> bool:
        """Accept the batch, release what is due, publish the counters; True at the end of the stream."""
        stop = False
        inq, order, process = self._in, self._order, self._process
        with self._lock:
            accept, validate, validate_batch = self._accept, inq.validate, inq.validate_batch
            take_batch = self._take_batch
            k, nb = 0, len(batch)
            tried = 0  # samples up to here were offered together once already (never twice: flat out is O(n))
            while k < nb:
                item = batch[k]
                k += 1
                if item is STOP:
                    stop = True
                    break
                try:
                    arrived = item[4]  # its reorder window counts from its arrival in the queue
                    if item[1] is None:  # from submit_raw: validate here
                        if item[0] == "batch":  # the in-order lane, else one pass over the sample, then its members
                            if k > tried:  # consecutive small samples (two a pass at real time) taken together
                                m, size = k, len(item[2])
                                while m < nb and _is_raw_batch(batch[m]) and size + len(batch[m][2]) <= _MERGE_BYTES:
                                    size += len(batch[m][2])
                                    m += 1
                                tried = m
                                if m > k and take_batch(batch[k - 1:m]):
                                    k = m
                                    continue
                            if take_batch([item]):
                                continue
                            for member in validate_batch(item):
                                accept(member, arrived)
                            continue
                        item = validate(item)
                        if item is None:
                            continue
                    accept(item, arrived)
                except Exception:  # noqa: BLE001 - a bug's victim is counted, the rest goes on
                    self._wdropped["internal_error"] += 1
                    self._rlog.warning(f"internal:{self.robot_id}", "robot %s: input handling failed", self.robot_id)
                    log.debug("input handling failed", exc_info=True)
            try:
                if stop:
                    order.release_all(process)
                else:  # with a backlog in the queue, entries wait for it (their windows count from arrival)
                    self._release_due(not inq.queue)
            except Exception:  # noqa: BLE001 - the entry being released is lost: counted
                self._wdropped["internal_error"] += 1
                self._rlog.warning(f"internal:{self.robot_id}", "robot %s: release failed", self.robot_id)
                log.debug("release failed", exc_info=True)
            self._publish_counters()
        return stop

    def _publish_counters(self) -> None:
        o = self._order
        dropped = dict(o.dropped)
        if self._wdropped:
            dropped.update(self._wdropped)
        self._view.counters = Counters(
            self._update_index, self._controls, self._epochs, o.truth, self._truth_maps, self._dt_capped,
            self._obs_before_control, self._diverged, len(o.heap), dropped, dict(o.late), dict(o.gaps),
            dict(o.rejected), o.last_control_stamp_seen, o.last_obs_stamp_seen, o.last_truth_stamp,
            o.last_processed_stamp, o.max_seq["control"], o.max_seq["observations"], o.jump_stamp,
            self._nis_now(), self._nonfinite, self._last_cap_wall, self._last_processed_wall,
            self._internal_errors,
        )

    def _next_timeout(self) -> float | None:
        """Seconds until the worker has something to do by itself (None: nothing until woken).

        The oldest buffered entry's reorder window is waited for with ``2 defer_s`` of slack, and
        producers do not wake a worker that wakes within ``hold_s = reorder_window_s + 2 defer_s``
        of a control's or truth message's arrival (or a batch's without observations:
        :meth:`~service.session_inputs.InputQueue.submit_raw`); observations wake it at once. At
        real time a pass so comes every second control period and releases two controls in one
        run (service/session_lane.py, ``_release_due``), instead of a pass per control. A control
        is released at most ``reorder_window_s + 2 defer_s`` after it arrived (60 ms with the
        defaults), an observation epoch as before (at once when the watermark passes it).
        """
        t = self._order.next_deadline()
        if t is not None:
            t += 2 * self._in.defer_s
        ui = self._update_index
        if ui != self._pub_map_index:
            t = self._next_map if t is None else min(t, self._next_map)
        if ui != self._map_index:
            ti = self._last_batch_wall + self._idle_s
            t = ti if t is None else min(t, ti)
        return None if t is None else max(0.0, t - time.monotonic())

    def _run_commands(self) -> None:
        while self._commands:
            name, arg, ev = self._commands.pop(0)
            try:
                if name == "reset":
                    with self._lock:
                        self._do_reset(arg)
            except Exception:  # noqa: BLE001
                log.exception("robot %s: command %s failed", self.robot_id, name)
            finally:
                ev.set()

    def _do_reset(self, pose: tuple[float, float, float] | None) -> None:
        self._order.clear(None)  # counts the buffered entries as dropped "reset"
        self._nis.clear()
        self._nis_summary = self._nis.summary()
        self._last_control_stamp = None
        self._controls_since_reset = 0
        self._update_stamps, self._update_stamps_start = array("q"), 0
        self._last_cap_wall = self._last_processed_wall = None
        self._est.reset(None if pose is None else np.asarray(pose, dtype=np.float64))
        self._reset_pose, self._checkpoint, self._restores = pose, None, 0
        self._update_index += 1
        self._cov_json, self._cov_stamp_json, self._nonfinite = "null", "null", False
        x, y, th = self._est.mean_pose().tolist()
        stamp = self._last_pose_stamp if self._last_pose_stamp is not None else self.config.start_stamp_ns
        self._emit_pose(stamp, "reset", None, x, y, th)
        self._refresh_map(publish=False)
        self._publish_counters()
        log.info("robot %s: reset to %s", self.robot_id, "initial pose" if pose is None else pose)

    # ------------------------------------------------------------------ inputs (the hot path)
    # _accept -> ReorderBuffer -> _process -> _emit_pose, for every input message.
    def _accept(self, item: tuple[str, Any, bytes | None, Any] | tuple[str, Any, bytes | None, Any, float],
                arrived: float) -> None:
        kind, msg, raw, data = item[0], item[1], item[2], item[3]
        if kind == "truth_map":
            self._truth_maps += 1
        elif not (self._order.accept(kind, msg, raw, data, arrived) and kind == "truth"):
            return
        if self._recorder is not None:
            self._recorder.write_input(msg, raw)
        if self._taps:
            self._tap("write_input", msg, raw)

    def _process(self, kind: str, msg: Any, raw: bytes | None, data: Any) -> bool:
        """Apply one control or observation epoch; True when it changed the estimate."""
        stamp = msg.stamp_ns
        est = self._est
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
                est.predict(data, dt)
            else:
                z, ids = data
                est.update(z, ids)
                us = self._update_stamps
                us.append(stamp)
                cap = self._stamps_cap
                if len(us) > 2 * cap:  # the estimator keeps at most the last `cap` epochs
                    del us[:cap]
                    self._update_stamps_start += cap
            x, y, th = est.mean_pose().tolist()
        except Exception as exc:  # noqa: BLE001 - a bad input must not kill the session
            self._wdropped["estimator_error"] += 1
            self._rlog.warning(
                f"estimator:{self.robot_id}", "robot %s: estimator rejected %s seq %d: %s", self.robot_id, kind, msg.seq, exc
            )
            return False
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(th)):
            if self._recorder is not None:
                if raw is None:
                    self._recorder.write_input(msg)
                else:  # as received (a member of the in-order lane has no pydantic model)
                    self._recorder.write_input_raw(_INPUT_TOPICS[kind], stamp, raw)
            if self._taps:
                self._tap("write_input", msg, raw)
            self._wdropped["diverged"] += 1
            self._diverge(f"the mean pose after {kind} seq {msg.seq} (stamp {stamp} ns)")
            return False
        if kind == "control":
            self._last_control_stamp = stamp
            self._controls += 1
            self._controls_since_reset += 1
        else:
            if self._controls_since_reset == 0:
                self._obs_before_control += 1
            self._epochs += 1
            self._nis.track(est, len(data[1]))
            self._nis_summary = None  # summarised when next read (_nis_now)
            if self._epochs == _GC_FREEZE_EPOCHS and not gc_frozen(self.config.estimator):
                freeze_gc_once(self.config.estimator)
        self._last_processed_wall = time.monotonic()
        self._update_index += 1
        try:
            self._emit_pose(stamp, kind, msg.seq, x, y, th, msg, raw)
        except Exception:  # noqa: BLE001 - outputs failing never undo an update
            self._internal_errors += 1
            self._rlog.warning(f"emit:{self.robot_id}", "robot %s: pose output failed", self.robot_id)
            log.debug("pose output failed", exc_info=True)
        return True
