"""The in-order lane of a session's worker: a batch sample decoded in columns, its controls applied in runs.

A base of :class:`~service.session_worker.SessionWorker` (docs/live-performance.md, "The
in-order lane"). For a ``batch`` queue item, :meth:`SessionLane._take_batch` decodes the sample
in one pass (:func:`service.messages_columnar.decode_batch`: no pydantic model per member) and,
when the batch is in order (each channel's stamps and seqs strictly increasing, past the
watermark, every buffered entry before it: :meth:`~service.reorder.ReorderBuffer.accept_in_order`)
and within the config's limits, takes it whole:

- its truth poses are recorded (one recorder item) and counted;
- what the watermark releases is processed in stream order without a heap entry: the controls
  between two epochs in one call of the estimator's ``predict_many`` (the offline runner's call,
  estimators/runner.py: the same numbers as ``predict`` and ``mean_pose`` per control, so live
  still equals offline exactly), each epoch as before (:meth:`~service.session_worker.SessionWorker._process`);
- the run's poses as arrays: the readers' history extended at once, one recorder item per run
  (``run``: the writer builds each update's ``/slam/estimate`` JSON, service/recorder_bulk.py),
  and the pose JSON built for the latest pose only (all of them while someone subscribes to
  ``.../poses``);
- the rest (beyond the watermark) is buffered as :meth:`~service.reorder.ReorderBuffer.accept`
  would have buffered it.

Anything else takes the per-member path exactly as before: a sample the fast decoder does not
accept (the pydantic validation then rejects it with its reason, or accepts it), a member beyond
the config's limits or of the wrong control size (rejected alone there), a batch out of order or
overlapping buffered entries, and every batch of a session with taps (live Foxglove, cross-check,
ROS 2: they take the pydantic messages).

A non-finite mean pose inside a run is handled as the per-member path does: the runs' earlier
controls stand, that control is recorded and counted ``dropped["diverged"]``, the state restored,
and the run's later controls are applied one by one to the restored state (an estimator whose
``predict`` draws random numbers would draw them in another order there; the estimators with
``predict_many`` draw none). An exception of ``predict_many`` counts every control of the run as
``dropped["estimator_error"]``.
"""

from __future__ import annotations

import time
from bisect import bisect_right
from typing import Any, ClassVar, NamedTuple

import numpy as np

from .messages_columnar import ColumnarBatch, decode_batch
from .session_output import SessionOutput
from .session_pose import pose_json, pose_json_run
from .tracking import tracking_state

__all__ = ["SessionLane", "LaneMsg"]


class LaneMsg(NamedTuple):
    """What the reorder buffer and ``_process`` read of a member taken by the lane (its JSON is ``raw``)."""

    stamp_ns: int
    seq: int


class SessionLane(SessionOutput):
    """The in-order lane (see the module docstring)."""

    #: off: every batch takes the per-member path (tests compare the two)
    lane_enabled: ClassVar[bool] = True

    robot_id: str
    _in: Any
    _order: Any
    _est: Any
    _view: Any

    def _take_batch(self, item: tuple[Any, ...], arrived: float) -> bool:
        """Take a ``batch`` queue item by the lane; False (nothing changed) when it does not apply."""
        if not self.lane_enabled or self._taps:
            return False
        cb = decode_batch(item[2])
        if cb is None:
            return False
        inq = self._in
        if cb.c_stamps:
            u = cb.c_u
            if u.shape[1] != inq._k or not float(np.abs(u).max()) <= inq._max_u:
                return False
        rmax = inq._max_range
        for z in cb.o_z:
            if len(z) and not float(z[:, 0].max()) <= rmax:
                return False
        if not self._order.accept_in_order(cb.c_stamps, cb.c_seqs, cb.o_stamps, cb.o_seqs, cb.t_stamps, cb.t_seqs):
            return False
        n = len(cb)
        if n > 1:
            with inq.lock:
                inq.received += n - 1  # the sample was counted once when queued
        rec = self._recorder
        if cb.t_stamps and rec is not None:
            rec.write_inputs_raw("/truth", cb.t_stamps, cb.t_raw)
        self._release_lane(cb, arrived)
        return True

    def _release_lane(self, cb: ColumnarBatch, arrived: float) -> None:
        order = self._order
        cs, os_ = cb.c_stamps, cb.o_stamps
        nc, no = len(cs), len(os_)
        i = j = 0
        wm = order.watermark()
        if wm is not None:
            order.release_through(wm, self._process)  # what was buffered comes first
            if not order.heap:  # else every member comes after a buffered entry that still waits
                while True:
                    epoch = j < no and os_[j] <= wm
                    i2 = bisect_right(cs, os_[j] if epoch else wm, i)  # a control at an epoch's stamp comes first
                    if i2 > i:
                        self._lane_controls(cb, i, i2)
                        i = i2
                    if not epoch:
                        break
                    seq = cb.o_seqs[j]
                    ok = self._process("observations", LaneMsg(os_[j], seq), cb.o_raw[j], (cb.o_z[j], cb.o_ids[j]))
                    order.note_released("observations", os_[j], seq, seq, 1, ok)
                    j += 1
        if i < nc:
            u = cb.c_u
            order.push_in_order("control", cs[i:], cb.c_seqs[i:], [LaneMsg(s, q) for s, q in zip(cs[i:], cb.c_seqs[i:])],
                                cb.c_raw[i:], [u[k] for k in range(i, nc)], arrived)
        if j < no:
            order.push_in_order("observations", os_[j:], cb.o_seqs[j:],
                                [LaneMsg(s, q) for s, q in zip(os_[j:], cb.o_seqs[j:])], cb.o_raw[j:],
                                list(zip(cb.o_z[j:], cb.o_ids[j:])), arrived)

    def _lane_controls(self, cb: ColumnarBatch, i: int, i2: int) -> None:
        """Controls ``i .. i2-1`` of the batch, released in order: one ``predict_many``, then their outputs."""
        stamps, seqs, raws = cb.c_stamps[i:i2], cb.c_seqs[i:i2], cb.c_raw[i:i2]
        u = cb.c_u[i:i2]
        n = i2 - i
        order = self._order
        prev = self._last_control_stamp
        dts = np.empty(n)
        dts[0] = 0.0 if prev is None else (stamps[0] - prev) * 1e-9
        if n > 1:
            dts[1:] = np.diff(np.array(stamps, dtype=np.int64)) * 1e-9  # the same floats as (b - a) * 1e-9
        max_dt = self.options.max_dt_s
        over = np.flatnonzero(dts > max_dt)
        for k in over.tolist():
            self._dt_capped += 1
            self._last_cap_wall = time.monotonic()
            self._rlog.warning(f"dt_capped:{self.robot_id}", "robot %s: control seq %d dt %.3f s capped at %.3f s",
                               self.robot_id, seqs[k], float(dts[k]), max_dt)
            dts[k] = max_dt
        est = self._est
        out = np.empty((n, 3))
        try:
            many = getattr(est, "predict_many", None)
            if many is not None:
                many(u, dts, out)
            else:
                for k in range(n):
                    est.predict(u[k], float(dts[k]))
                    out[k] = est.mean_pose()
        except Exception as exc:  # noqa: BLE001 - a bad input must not kill the session
            self._wdropped["estimator_error"] += n
            self._rlog.warning(f"estimator:{self.robot_id}", "robot %s: estimator rejected controls seq %d..%d: %s",
                               self.robot_id, seqs[0], seqs[-1], exc)
            order.note_released("control", stamps[-1], seqs[0], seqs[-1], n, False)
            return
        fin = np.isfinite(out).all(axis=1)
        m = n if bool(fin.all()) else int(np.argmin(fin))
        if m:
            c0 = self._controls + 1
            self._last_control_stamp = stamps[m - 1]
            self._controls += m
            self._controls_since_reset += m
            self._last_processed_wall = time.monotonic()
            ui0 = self._update_index + 1
            self._update_index += m
            order.note_released("control", stamps[m - 1], seqs[0], seqs[m - 1], m, True)
            try:
                self._emit_run(stamps[:m], seqs[:m], raws[:m], out[:m], ui0, c0)
            except Exception:  # noqa: BLE001 - outputs failing never undo an update
                self._internal_errors += 1
                self._rlog.warning(f"emit:{self.robot_id}", "robot %s: pose output failed", self.robot_id)
        if m == n:
            return
        order.note_released("control", stamps[m], seqs[m], seqs[m], 1, False)
        if self._recorder is not None:
            self._recorder.write_input_raw("/control", stamps[m], raws[m])
        self._wdropped["diverged"] += 1
        self._diverge(f"the mean pose after control seq {seqs[m]} (stamp {stamps[m]} ns)")
        for k in range(m + 1, n):  # on the restored state, one by one (the per-member path)
            ok = self._process("control", LaneMsg(stamps[k], seqs[k]), raws[k], u[k])
            order.note_released("control", stamps[k], seqs[k], seqs[k], 1, ok)

    def _emit_run(self, stamps: list[int], seqs: list[int], raws: list[bytes], out: np.ndarray, ui0: int,
                  c0: int) -> None:
        """The outputs of a run of control updates ``ui0 ..``: history, recording, latest pose (see the module docstring)."""
        view = self._view
        m = len(stamps)
        last_ui = ui0 + m - 1
        if view.pose_json is None or (last_ui >> 3) != ((ui0 - 1) >> 3):  # an update index divisible by 8 in the run
            self._state = tracking_state(
                self._nis_summary, self.options, nonfinite=self._nonfinite, last_cap_wall=self._last_cap_wall,
                jump_stamp=self._order.jump_stamp, n_eff=view.n_eff, particles=self.config.particles,
                last_processed_wall=self._last_processed_wall,
            )[0]
        xs, ys, ths = out[:, 0].tolist(), out[:, 1].tolist(), out[:, 2].tolist()
        view.append_means(stamps, xs, ys, ths)
        self._last_pose_stamp = stamps[-1]
        head, cov, cov_stamp, state, epochs = self._pose_head, self._cov_json, self._cov_stamp_json, self._state, self._epochs
        rec = self._recorder
        if rec is not None:
            fs, per = self._fox_stamp, self._fox_period_ns
            fox = []
            for s in stamps:
                f = s - fs >= per
                if f:
                    fs = s
                fox.append(f)
            self._fox_stamp = fs
            rec.write_run("/control", stamps, raws, head, "control", seqs, xs, ys, ths, ui0, c0, 1, epochs, cov,
                          cov_stamp, state, fox)
        if self._pub_pose is not None and self._matched["poses"]:
            datas = pose_json_run(head, "control", stamps, seqs, xs, ys, ths, ui0, c0, 1, epochs, cov, cov_stamp, state)
            view.pose_json = datas[-1]
            self._poses_out.extend(datas)
            return
        data = pose_json(head, stamps[-1], last_ui, "control", seqs[-1], xs[-1], ys[-1], ths[-1], cov, cov_stamp,
                         state, c0 + m - 1, epochs)
        view.pose_json = data
        if self._pub_pose is not None:
            self._poses_out.append(data)
