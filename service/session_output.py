"""A session's outputs after each update: the pose JSON, its recording and taps, and its publication per pass.

Also the session's Zenoh outputs (``.../pose``, ``.../poses``, ``.../map``, the ``.../state``
queryable): their declaration, matching listeners and undeclaration.

The base of :class:`~service.session_worker.SessionWorker` (on top of
:class:`~service.session_estimates.SessionEstimates`, the map and checkpoints): :meth:`SessionOutput._emit_pose`
builds the pose JSON of one update by hand (the fields and order of
:class:`~service.messages.PoseEstimate`), appends it to the readers' history, hands it with the
processed input to the recorder and the taps (service/session_taps.py), and keeps it for
:meth:`SessionOutput._flush_poses`, which the worker calls once per pass: the latest pose on
``sofastslam/slam/<id>/pose``, all of them in one :class:`~service.messages_batch.PoseBatch` on
``.../poses`` (docs/messages.md, "Pose publication"; docs/live-performance.md).
"""

from __future__ import annotations

import logging
from typing import Any

from .session_estimates import SessionEstimates
from .session_pose import pose_json
from .tracking import tracking_state

__all__ = ["SessionOutput", "KEY_PREFIX", "INPUT_TOPICS"]

KEY_PREFIX = "sofastslam"

log = logging.getLogger("service.session")

#: recording topics of processed inputs
INPUT_TOPICS = {"control": "/control", "observations": "/observations"}
_INPUT_TOPICS = INPUT_TOPICS


class SessionOutput(SessionEstimates):
    """Pose output of a session's worker (see the module docstring)."""

    robot_id: str
    _taps: tuple[Any, ...]
    _recorder: Any
    _pub_pose: Any
    _pub_poses: Any
    _poses_out: list[bytes]
    _matched: dict[str, bool]
    _zs: Any
    _out_lock: Any
    _on_query: Any

    # ------------------------------------------------------------------ zenoh outputs
    def _declare_outputs(self) -> None:
        import zenoh

        base = f"{KEY_PREFIX}/slam/{self.robot_id}"
        with self._out_lock:
            try:
                drop = zenoh.CongestionControl.DROP
                self._pub_pose = self._zs.declare_publisher(f"{base}/pose", congestion_control=drop)
                self._pub_poses = self._zs.declare_publisher(f"{base}/poses", congestion_control=drop)
                # a pose put only while someone subscribes (kept by Zenoh's matching listeners, not asked per pass)
                for key, pub in (("pose", self._pub_pose), ("poses", self._pub_poses)):
                    self._matched[key] = bool(pub.matching_status.matching)
                    setattr(self, f"_match_{key}", pub.declare_matching_listener(
                        lambda st, k=key: self._matched.__setitem__(k, bool(st.matching))))
                self._pub_map = self._zs.declare_publisher(f"{base}/map", congestion_control=drop)
                self._queryable = self._zs.declare_queryable(f"{base}/state", self._on_query)
            except Exception:
                self._undeclare_outputs()
                raise

    def _undeclare_outputs(self) -> None:
        for name in ("_queryable", "_match_pose", "_match_poses", "_pub_pose", "_pub_poses", "_pub_map"):
            ent = getattr(self, name, None)
            setattr(self, name, None)
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception:  # noqa: BLE001 - the zenoh session may already be closed
                    log.debug("undeclare %s of %s failed", name, self.robot_id, exc_info=True)


    def _nis_now(self) -> Any:
        """The NIS window's summary, computed once after each change of the window."""
        s = self._nis_summary
        if s is None:
            s = self._nis_summary = self._nis.summary()
        return s

    def _tap(self, method: str, *args: Any, **kwargs: Any) -> None:
        """Call ``method`` on every tap; one that raises is counted and skipped (service/session_taps.py)."""
        for tap in self._taps:
            try:
                getattr(tap, method)(*args, **kwargs)
            except Exception:  # noqa: BLE001 - a tap never stops the estimate or the other taps
                self._internal_errors += 1
                self._rlog.warning(f"tap:{self.robot_id}:{type(tap).__name__}",
                                   "robot %s: tap %s.%s failed", self.robot_id, type(tap).__name__, method)
                log.debug("tap failed", exc_info=True)

    def _emit_pose(
        self, stamp: int, trigger: str, seq: int | None, x: float, y: float, th: float, msg: Any = None,
        raw: bytes | None = None,
    ) -> None:
        """Publish and record the pose after one update; ``msg`` (with ``raw``, its JSON as
        received): the processed input, recorded first, in the same recorder item."""
        rec = self._recorder
        ui = self._update_index
        view = self._view
        if (ui & 7) == 0 or view.pose_json is None:
            o = self._order
            self._state = tracking_state(
                self._nis_now(), self.options, nonfinite=self._nonfinite, last_cap_wall=self._last_cap_wall,
                jump_stamp=o.jump_stamp, n_eff=view.n_eff, particles=self.config.particles,
                last_processed_wall=self._last_processed_wall,
            )[0]
        # Hand-built JSON of PoseEstimate (service/session_pose.py; tests check it validates as PoseEstimate)
        data = pose_json(self._pose_head, stamp, ui, trigger, seq, x, y, th, self._cov_json, self._cov_stamp_json,
                         self._state, self._controls, self._epochs)
        view.pose_json = data
        self._last_pose_stamp = stamp
        view.append_mean(stamp, x, y, th)
        taps = self._taps
        if rec is not None or taps:
            fox = trigger != "control" or stamp - self._fox_stamp >= self._fox_period_ns
            if fox:
                self._fox_stamp = stamp
            if msg is None:
                if rec is not None:
                    rec.write_estimate(stamp, data, x, y, th, foxglove_pose=fox)
                if taps:
                    self._tap("write_estimate", stamp, data, x, y, th, foxglove_pose=fox)
            else:
                if raw is None:
                    raw = msg.to_json()
                topic = _INPUT_TOPICS[trigger]
                if rec is not None:
                    rec.write_update(topic, stamp, raw, data, x, y, th, fox)
                if taps:
                    self._tap("write_update", topic, stamp, raw, data, x, y, th, fox)
        if self._pub_pose is not None:
            self._poses_out.append(data)  # published per pass of the worker (_flush_poses)

    def _flush_poses(self) -> None:
        """Publish the poses of this pass: the latest on ``.../pose``, all of them in one
        :class:`~service.messages_batch.PoseBatch` on ``.../poses``, each only while someone subscribes
        to it (``_matched``, kept by Zenoh's matching listeners: service/session.py). At real time a pass has one or two updates; flat out up to a batch's worth, so
        Zenoh's cost is per pass, not per update (docs/messages.md, "Pose publication")."""
        poses = self._poses_out
        if not poses:
            return
        self._poses_out = []
        matched = self._matched
        try:
            pub = self._pub_pose
            if pub is not None and matched["pose"]:
                pub.put(poses[-1])
            many = self._pub_poses
            if many is not None and matched["poses"]:
                many.put(b"".join((self._poses_head, b",".join(poses), b"]}")))
        except Exception:  # noqa: BLE001 - zenoh session closing
            self._rlog.warning(f"publish:{self.robot_id}", "robot %s: pose publication failed", self.robot_id)
