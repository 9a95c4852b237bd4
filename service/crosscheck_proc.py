"""The live cross-check's two child processes: ``python -m service.crosscheck_proc reference|check FD``.

Started by :class:`service.crosscheck_host.CrosscheckHost` (never by hand), each a fresh
interpreter holding one end of a socket pair (the protocol of ``service/recorder_writer.py``:
pickled tuples; requests ``(op, token, ...)`` answered ``("reply", token, value, error)``, notes
``(kind, key, value, None)``). GTSAM holds the GIL while it solves, so neither runs in the
service's process; both lower their OS priority at start (docs/crosscheck-live.md).

- ``reference``: one :class:`reference.isam_stream.IsamStream` per live session (``key``), fed the
  session's inputs as received (``("open", key, robot_id, config_json)``, ``("items", key,
  [(topic, stamp_ns, raw), ...])``, ``("close", key)``; ``("replay", token, key, robot_id,
  config_json, paths, n, after)`` rebuilds a session's stream from the first ``n`` inputs of its
  recording files and answers the poses of keyframes after stamp ``after``). After every batch it notes ``("poses", key, [(stamp_ns, reference_pose_json, x, y, theta),
  ...])`` (one per new keyframe) and ``("done", key, (items, errors, failed))``.
- ``check``: ``("check", token, request)`` runs :func:`service.crosscheck.check_prefix` over a
  session's recording so far and answers the report's JSON.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

__all__ = ["reference_main", "check_main", "recorded_inputs", "REFERENCE_NICE", "CHECK_NICE"]

log = logging.getLogger(__name__)

#: OS priority increments (``os.nice``): the reference keeps up with real time, the check may wait
REFERENCE_NICE = 5
CHECK_NICE = 10
_INPUT_TOPICS = ("/control", "/observations", "/truth", "/truth/map")


def recorded_inputs(paths: list[str], limit: int) -> list[tuple[str, int, bytes]]:
    """The first ``limit`` inputs (``/control``, ``/observations``, ``/truth``, ``/truth/map``) of a
    recording's files in file order (processing order), as ``(topic, stamp_ns, raw)``: what the
    session's tap forwarded, in the same order. A later file (after a writer restart) starts with
    the config and the true map again; a true map equal to the last one is skipped."""
    from mcap.reader import make_reader

    out: list[tuple[str, int, bytes]] = []
    last_map: bytes | None = None
    for i, p in enumerate(paths):
        with open(p, "rb") as f:
            reader = make_reader(f)
            for _s, ch, m in reader.iter_messages(topics=list(_INPUT_TOPICS), log_time_order=False):
                if len(out) >= limit:
                    return out
                data = bytes(m.data)
                if ch.topic == "/truth/map":
                    if i > 0 and data == last_map:
                        continue
                    last_map = data
                out.append((ch.topic, int(m.log_time), data))
    return out


# ------------------------------------------------------------------ the reference process
class _Ref:
    """One session's causal reference."""

    def __init__(self, robot_id: str, config_json: bytes | str) -> None:
        from reference.isam_stream import IsamStream

        from .crosscheck_inputs import stream_model
        from .messages import RunConfig

        self.robot_id = robot_id
        self.stream = IsamStream(stream_model(RunConfig.from_json(config_json)))  # score's iSAM2 options
        self.errors = 0
        self.failed: str | None = None

    def feed(self, items: list[tuple[str, int, bytes]], out: list[tuple[int, bytes, float, float, float]] | None) -> None:
        from reference.errors import ReferenceInputError, ReferenceSolveError

        from .messages import Control, Observations

        s = self.stream
        for topic, _stamp, raw in items:
            if self.failed is not None:
                return
            if topic not in ("/control", "/observations"):
                continue  # truth is not the reference's input
            kf = s.n_keyframes
            try:
                if topic == "/control":
                    c = Control.from_json(raw)
                    s.add_control(c.stamp_ns, c.u)
                else:
                    o = Observations.from_json(raw)
                    z = [(b.range_m, b.bearing_rad) for b in o.observations]
                    ids = [-1 if b.landmark_id is None else b.landmark_id for b in o.observations]
                    s.add_epoch(o.stamp_ns, z, ids)
            except ReferenceSolveError as exc:
                self.failed = str(exc)
                log.warning("reference of %s failed: %s", self.robot_id, exc)
                return
            except (ReferenceInputError, ValueError) as exc:  # an input the reference cannot use: skipped
                self.errors += 1
                log.debug("reference of %s skipped an input: %s", self.robot_id, exc)
                continue
            if out is not None and s.n_keyframes != kf:
                out.append(self.pose_item())

    def pose_item(self) -> tuple[int, bytes, float, float, float]:
        from .messages_crosscheck import ReferencePose

        st = self.stream.pose()
        assert st is not None
        x, y, th = (float(v) for v in st.pose)
        msg = ReferencePose(
            robot_id=self.robot_id, stamp_ns=st.stamp_ns, x=x, y=y, theta=th,
            covariance=None if st.covariance is None else [float(v) for v in st.covariance.reshape(-1)],
            keyframes=st.keyframes, controls=st.controls, epochs=st.epochs, landmarks=st.landmarks,
        )
        return st.stamp_ns, msg.to_json(), x, y, th


def reference_main(conn: Any) -> None:
    """The reference process's loop (see the module doc)."""
    refs: dict[int, _Ref] = {}
    while True:
        try:
            req = conn.recv()
        except (EOFError, OSError):
            return  # the service went away
        op = req[0]
        try:
            if op == "items":
                _op, key, items = req
                ref = refs.get(key)
                poses: list[tuple[int, bytes, float, float, float]] = []
                if ref is not None:
                    ref.feed(items, poses)
                if poses:
                    conn.send(("poses", key, poses, None))
                conn.send(("done", key, (len(items), 0 if ref is None else ref.errors,
                                         None if ref is None else ref.failed), None))
            elif op == "open":
                _op, key, robot_id, cfg = req
                try:
                    refs[key] = _Ref(robot_id, cfg)
                except Exception as exc:  # noqa: BLE001 - a config the reference cannot model
                    conn.send(("done", key, (0, 0, f"cannot start the reference: {type(exc).__name__}: {exc}"), None))
            elif op == "close":
                refs.pop(req[1], None)
            elif op == "replay":
                _op, token, key, robot_id, cfg, paths, n, after = req
                ref = _Ref(robot_id, cfg)
                items = recorded_inputs(paths, n)
                rebuilt: list[tuple[int, bytes, float, float, float]] = []
                ref.feed(items, rebuilt)
                refs[key] = ref
                conn.send(("reply", token, (len(items), [p for p in rebuilt if p[0] > after], ref.failed), None))
            elif op == "ping":
                conn.send(("reply", req[1], "pong", None))
            elif op == "exit":
                return
        except Exception as exc:  # noqa: BLE001 - reported; the process goes on
            log.exception("reference: %s failed", op)
            if op in ("replay", "ping") and len(req) > 1:
                conn.send(("reply", req[1], None, f"{op}: {type(exc).__name__}: {exc}"))


# ------------------------------------------------------------------ the check process
def run_check(request: dict[str, Any]) -> bytes:
    """One check: :func:`service.crosscheck.check_prefix` over ``request["paths"]`` (the session's
    recording so far); the report's JSON, with its wall and CPU time."""
    from .crosscheck import check_recording

    t0, c0 = time.perf_counter(), time.process_time()
    report = check_recording([Path(p) for p in request["paths"]], robot_id=request["robot_id"],
                             check_index=int(request["check_index"]))
    report = report.model_copy(update={"duration_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0})
    return report.to_json()


def check_main(conn: Any) -> None:
    """The check process's loop: one check at a time, answered in order."""
    while True:
        try:
            req = conn.recv()
        except (EOFError, OSError):
            return
        op, token = req[0], req[1] if len(req) > 1 else None
        try:
            if op == "ping":
                conn.send(("reply", token, "pong", None))
            elif op == "check":
                conn.send(("reply", token, run_check(req[2]), None))
            elif op == "exit":
                return
        except Exception as exc:  # noqa: BLE001 - the check failed: its reason goes back, the process goes on
            log.warning("check failed: %s", exc, exc_info=log.isEnabledFor(logging.DEBUG))
            conn.send(("reply", token, None, f"{type(exc).__name__}: {exc}"))


def main(argv: list[str]) -> int:
    if len(argv) != 2 or argv[0] not in ("reference", "check") or not argv[1].isdigit():
        sys.exit("usage: python -m service.crosscheck_proc reference|check FD  (started by service.crosscheck_host)")
    role = argv[0]
    logging.basicConfig(level=logging.WARNING, format=f"%(asctime)s crosscheck-{role} %(levelname)s %(message)s")
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is for the service, which then closes us
    try:
        os.nice(REFERENCE_NICE if role == "reference" else CHECK_NICE)
    except OSError:
        pass
    conn = Connection(int(argv[1]))
    (reference_main if role == "reference" else check_main)(conn)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
