"""The in-order lane of a session's worker: a batch sample decoded in columns, its controls applied in runs.

A base of :class:`~service.session_worker.SessionWorker` (docs/live-performance.md, "The
in-order lane"). For ``batch`` queue items (one sample, or consecutive small samples of one pass:
two a pass at real time), :meth:`SessionLane._take_batch` decodes each sample in one pass
(:func:`service.messages_columnar.decode_batches`: no pydantic model per member; the columns built
once for all of them) and, when the members are in order (each channel's stamps and seqs strictly
increasing, past the watermark, every buffered entry before them:
:meth:`~service.reorder.ReorderBuffer.accept_in_order`) and within the config's limits, takes them
whole (samples that do not go together are offered one by one):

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
  would have buffered it, each member with its own sample's arrival (from which its reorder window
  counts);
- what the reorder windows release later (:meth:`SessionLane._release_due`: at real time the controls
  beyond the last epoch, two control periods' worth a pass) is processed in columns the same way when
  it is two or more entries the lane buffered, one by one otherwise.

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

import math
import time
from bisect import bisect_right
from typing import Any, ClassVar, NamedTuple

import numpy as np

from .messages_columnar import ColumnarBatch, decode_batches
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

    def _take_batch(self, items: list[tuple[Any, ...]]) -> bool:
        """Take consecutive ``batch`` queue items of one pass by the lane, as one batch (their members in the
        samples' order, each keeping its sample's arrival); False (nothing changed) when it does not apply
        to them together (the caller then offers them one by one)."""
        if not self.lane_enabled or self._taps:
            return False
        cb = decode_batches([it[2] for it in items])
        if cb is None:
            return False
        inq = self._in
        if (cb.k and cb.k != inq._k) or cb.u_max > inq._max_u or cb.range_max > inq._max_range:
            return False  # the per-member path rejects the member alone (shape, out_of_range)
        if not self._order.accept_in_order(cb.c_stamps, cb.c_seqs, cb.o_stamps, cb.o_seqs, cb.t_stamps, cb.t_seqs):
            return False
        n = cb.members() - len(items)
        if n:
            with inq.lock:
                inq.received += n  # each sample was counted once when queued
        rec = self._recorder
        if cb.t_stamps and rec is not None:
            rec.write_inputs_raw("/truth", cb.t_stamps, cb.t_raw)
        if len(items) == 1:
            t = items[0][4]
            c_arr, o_arr = [t] * len(cb.c_stamps), [t] * len(cb.o_stamps)
        else:
            c_arr = [it[4] for it, m in zip(items, cb.c_per) for _ in range(m)]
            o_arr = [it[4] for it, m in zip(items, cb.o_per) for _ in range(m)]
        self._release_lane(cb, c_arr, o_arr)
        return True

    def _release_lane(self, cb: ColumnarBatch, c_arr: list[float], o_arr: list[float]) -> None:
        """Process what the watermark releases (the buffered entries first, then the batch's members), in
        stream order; buffer the rest (``c_arr``, ``o_arr``: each control's and epoch's arrival). Buffered
        entries that the lane itself buffered (in order) join the batch's columns; any other is released one
        by one, as :meth:`~service.reorder.ReorderBuffer.release_one` does."""
        order = self._order
        cs, cq, cu, cr = cb.c_stamps, cb.c_seqs, cb.c_u, cb.c_raw
        os_, oq, od, orw = cb.o_stamps, cb.o_seqs, list(zip(cb.o_z, cb.o_ids)), cb.o_raw
        wm = order.watermark()
        i = j = 0
        ic = jo = 0  # buffered entries joined in front of the batch's controls and epochs (all released)
        if wm is not None:
            old = order.pop_through(wm)
            if old and not all(type(e[6]) is LaneMsg for e in old):
                for e in old:
                    order.release_entry(e, self._process)
                old = []
            oc = [e for e in old if e[1] == 0]
            oo = [e for e in old if e[1] == 1]
            if order.heap:  # entries beyond the watermark still wait: every member of the batch comes after them
                if old:
                    self._release_cols([e[0] for e in oc], [e[2] for e in oc], np.array([e[9] for e in oc]),
                                       [e[8] for e in oc], [e[0] for e in oo], [e[2] for e in oo],
                                       [e[9] for e in oo], [e[8] for e in oo], wm)
            else:
                if oc:
                    ou = np.array([e[9] for e in oc])
                    cu = np.concatenate((ou, cu)) if cs else ou
                    cs, cq, cr = [e[0] for e in oc] + cs, [e[2] for e in oc] + cq, [e[8] for e in oc] + cr
                    ic = len(oc)
                if oo:
                    os_, oq = [e[0] for e in oo] + os_, [e[2] for e in oo] + oq
                    od, orw = [e[9] for e in oo] + od, [e[8] for e in oo] + orw
                    jo = len(oo)
                i, j = self._release_cols(cs, cq, cu, cr, os_, oq, od, orw, wm)
        nc, no = len(cs), len(os_)
        if i < nc:
            order.push_in_order("control", cs[i:], cq[i:], [LaneMsg(s, q) for s, q in zip(cs[i:], cq[i:])],
                                cr[i:], [cu[k] for k in range(i, nc)], c_arr[i - ic:])
        if j < no:
            order.push_in_order("observations", os_[j:], oq[j:], [LaneMsg(s, q) for s, q in zip(os_[j:], oq[j:])],
                                orw[j:], od[j:], o_arr[j - jo:])

    def _release_due(self, windowed: bool) -> None:
        """Release what :meth:`~service.reorder.ReorderBuffer.release_ready` would release now (``windowed``:
        by the reorder windows too). Two or more entries all buffered by the lane (in order) are processed in
        columns, as the watermark's releases are: at real time the controls whose windows passed since the
        last pass in one ``predict_many`` and one recorder item; anything else one by one."""
        order = self._order
        due = order.pop_ready(windowed)
        if not due:
            return
        if len(due) > 1 and all(type(e[6]) is LaneMsg for e in due):
            oc = [e for e in due if e[1] == 0]
            oo = [e for e in due if e[1] == 1]
            self._release_cols([e[0] for e in oc], [e[2] for e in oc],
                               np.array([e[9] for e in oc]) if oc else np.zeros((0, 0)), [e[8] for e in oc],
                               [e[0] for e in oo], [e[2] for e in oo], [e[9] for e in oo], [e[8] for e in oo],
                               due[-1][0])
            return
        process = self._process
        for e in due:
            order.release_entry(e, process)

    def _release_cols(self, cs: list[int], cq: list[int], cu: np.ndarray, cr: list[bytes], os_: list[int],
                      oq: list[int], od: list[Any], orw: list[bytes], wm: int) -> tuple[int, int]:
        """Process the controls and epochs (columns, in stream order) with a stamp <= ``wm``: the runs of
        controls between epochs at once, each epoch as before. Returns how many of each were processed."""
        order, process = self._order, self._process
        no = len(os_)
        i = j = 0
        while True:
            epoch = j < no and os_[j] <= wm
            i2 = bisect_right(cs, os_[j] if epoch else wm, i)  # a control at an epoch's stamp comes first
            if i2 > i:
                self._lane_controls(cs[i:i2], cq[i:i2], cu[i:i2], cr[i:i2])
                i = i2
            if not epoch:
                return i, j
            seq = oq[j]
            ok = process("observations", LaneMsg(os_[j], seq), orw[j], od[j])
            order.note_released("observations", os_[j], seq, seq, 1, ok)
            j += 1

    def _lane_controls(self, stamps: list[int], seqs: list[int], u: np.ndarray, raws: list[bytes]) -> None:
        """Controls released in order, strictly increasing seqs: one ``predict_many`` per segment (a capped dt
        starts a segment, so the tracking state sees each cap when the per-member path would), then their outputs."""
        n = len(stamps)
        prev = self._last_control_stamp
        # the same floats as the per-member path's (stamp - prev) * 1e-9
        dtl = [0.0 if prev is None else (stamps[0] - prev) * 1e-9]
        dtl += [(b - a) * 1e-9 for a, b in zip(stamps, stamps[1:])]
        max_dt = self.options.max_dt_s
        caps = [k for k, dt in enumerate(dtl) if dt > max_dt] if max(dtl) > max_dt else []
        cuts = [k for k in caps if k > 0] + [n]
        a = 0
        for b in cuts:
            if a in caps:  # as _process does before its predict
                self._dt_capped += 1
                self._last_cap_wall = time.monotonic()
                self._rlog.warning(f"dt_capped:{self.robot_id}", "robot %s: control seq %d dt %.3f s capped at %.3f s",
                                   self.robot_id, seqs[a], dtl[a], max_dt)
                dtl[a] = max_dt
            bad = self._lane_segment(stamps[a:b], seqs[a:b], u[a:b], raws[a:b], dtl[a:b])
            if bad is not None:  # diverged at a + bad: the rest one by one on the restored state (the per-member path)
                order = self._order
                for k in range(a + bad + 1, n):
                    ok = self._process("control", LaneMsg(stamps[k], seqs[k]), raws[k], u[k])
                    order.note_released("control", stamps[k], seqs[k], seqs[k], 1, ok)
                return
            a = b

    def _lane_segment(self, stamps: list[int], seqs: list[int], u: np.ndarray, raws: list[bytes],
                      dtl: list[float]) -> int | None:
        """One ``predict_many`` over controls with their dts; the index of a control whose mean pose is not
        finite (handled: counted, recorded, the state restored), else None."""
        n = len(stamps)
        order = self._order
        est = self._est
        out = np.empty((n, 3))
        try:
            many = getattr(est, "predict_many", None)
            if many is not None:
                many(u, np.array(dtl), out)
            else:
                for k in range(n):
                    est.predict(u[k], dtl[k])
                    out[k] = est.mean_pose()
        except Exception as exc:  # noqa: BLE001 - a bad input must not kill the session
            self._wdropped["estimator_error"] += n
            self._rlog.warning(f"estimator:{self.robot_id}", "robot %s: estimator rejected controls seq %d..%d: %s",
                               self.robot_id, seqs[0], seqs[-1], exc)
            order.note_released("control", stamps[-1], seqs[0], seqs[-1], n, False)
            return None
        xs, ys, ths = out[:, 0].tolist(), out[:, 1].tolist(), out[:, 2].tolist()
        m = n
        if not math.isfinite(sum(xs) + sum(ys) + sum(ths)):  # a non-finite pose (or a sum beyond the float range)
            fin = np.isfinite(out).all(axis=1)
            if not bool(fin.all()):
                m = int(np.argmin(fin))
                xs, ys, ths = xs[:m], ys[:m], ths[:m]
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
                self._emit_run(stamps[:m], seqs[:m], raws[:m], xs, ys, ths, ui0, c0)
            except Exception:  # noqa: BLE001 - outputs failing never undo an update
                self._internal_errors += 1
                self._rlog.warning(f"emit:{self.robot_id}", "robot %s: pose output failed", self.robot_id)
        if m == n:
            return None
        order.note_released("control", stamps[m], seqs[m], seqs[m], 1, False)
        if self._recorder is not None:
            self._recorder.write_input_raw("/control", stamps[m], raws[m])
        self._wdropped["diverged"] += 1
        self._diverge(f"the mean pose after control seq {seqs[m]} (stamp {stamps[m]} ns)")
        return m

    def _emit_run(self, stamps: list[int], seqs: list[int], raws: list[bytes], xs: list[float], ys: list[float],
                  ths: list[float], ui0: int, c0: int) -> None:
        """The outputs of a run of control updates ``ui0 ..``: history, recording, latest pose (see the module docstring)."""
        view = self._view
        m = len(stamps)
        last_ui = ui0 + m - 1
        # the tracking state is recomputed at every update index divisible by 8 (as _emit_pose does): once a run
        k8 = 0 if view.pose_json is None else (-ui0) % 8
        if k8 < m:
            old = self._state
            self._state = tracking_state(
                self._nis_now(), self.options, nonfinite=self._nonfinite, last_cap_wall=self._last_cap_wall,
                jump_stamp=self._order.jump_stamp, n_eff=view.n_eff, particles=self.config.particles,
                last_processed_wall=self._last_processed_wall,
            )[0]
            states = [self._state] * m if k8 == 0 or old == self._state else [old] * k8 + [self._state] * (m - k8)
        else:
            states = [self._state] * m
        view.append_means(stamps, xs, ys, ths)
        self._last_pose_stamp = stamps[-1]
        head, cov, cov_stamp, epochs = self._pose_head, self._cov_json, self._cov_stamp_json, self._epochs
        rec = self._recorder
        datas = None
        if self._pub_pose is not None and self._matched["poses"]:  # someone takes every pose: built once, here
            datas = pose_json_run(head, "control", stamps, seqs, xs, ys, ths, ui0, c0, 1, epochs, cov, cov_stamp, states)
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
                          cov_stamp, states, fox, datas)
        if datas is not None:
            view.pose_json = datas[-1]
            self._poses_out.extend(datas)
            return
        data = pose_json(head, stamps[-1], last_ui, "control", seqs[-1], xs[-1], ys[-1], ths[-1], cov, cov_stamp,
                         states[-1], c0 + m - 1, epochs)
        view.pose_json = data
        if self._pub_pose is not None:
            self._poses_out.append(data)
