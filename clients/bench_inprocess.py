"""What a robot costs the service at real time, in process (docs/live-performance.md, "Cheaper checkpoints").

``python -m clients.bench_inprocess --robots 40 --duration 8``: one :class:`~service.manager.SessionManager`
(recording to a temporary directory, no Zenoh), N robots streaming the paper's simulated worlds (robot
``i`` world ``i mod 10``, as ``clients/bench_fleet.py``) at real time from this thread, a robot's
messages due together in one batch sample handed to :meth:`RobotSession.submit_raw` as the Zenoh ingest
hands it. Prints the service's CPU per robot in ms of CPU per s of stream: this process's CPU less
this (feeding) thread's, plus the recorder's writer process, over the stream and until every session is
idle. Without Zenoh's receive and output paths, so below what ``bench-service`` costs; for
before/after comparisons of the session's own work (run both in one command line, alternating).
"""

from __future__ import annotations

import argparse
import heapq
import tempfile
import time
from typing import Any

__all__ = ["main"]

SCENARIOS = 10


def _streams(n: int, duration_s: float) -> tuple[list[tuple[str, Any, list[tuple[float, bytes]]]], float]:
    from clients.cmd_bench_service import _messages
    from clients.simulator import SimConfig, simulate
    from service.messages import TrueMap
    from service.messages_batch import batch_payload

    worlds = [simulate(SimConfig(seed=s)) for s in range(min(n, SCENARIOS))]
    out = []
    period = float(worlds[0][1].dts()[1]) if len(worlds[0][1].dts()) > 1 else 0.025
    for i in range(n):
        cfg, seq = worlds[i % SCENARIOS]
        rid = f"robot_{i}"
        msgs = _messages(cfg.model_copy(update={"seed": i}), seq, rid, True, duration_s)
        t0 = msgs[1].stamp_ns
        shift = i * period / n
        groups: list[tuple[float, list[Any]]] = []
        for m in msgs[1:]:
            if isinstance(m, TrueMap):
                continue
            due = (m.stamp_ns - t0) * 1e-9 + shift
            if groups and groups[-1][0] == due and len(groups[-1][1]) < 64:
                groups[-1][1].append(m)
            else:
                groups.append((due, [m]))
        rows = [(due, batch_payload([(m, m.to_json()) for m in ms])) for due, ms in groups]
        out.append((rid, msgs[0], rows))
    return out, period


def run(robots: int, duration_s: float, map_period_s: float = 0.5) -> dict[str, float]:
    """One in-process run; the figures (see the module docstring)."""
    from clients.bench_procs import child_pids, proc_cpu_s
    from service.manager import SessionManager
    from service.messages_batch import Batch
    from service.options import SessionOptions

    streams, _period = _streams(robots, duration_s)
    with tempfile.TemporaryDirectory() as tmp:
        mgr = SessionManager(None, tmp, SessionOptions(record=True, map_period_s=map_period_s))
        try:
            sessions = [mgr.configure(cfg.model_copy(update={"robot_id": rid})) for rid, cfg, _ in streams]
            merged = heapq.merge(*[[(due, i, k, p) for k, (due, p) in enumerate(rows)]
                                   for i, (_r, _c, rows) in enumerate(streams)])
            import os

            pid = os.getpid()
            writers = child_pids(pid)
            w0 = sum(proc_cpu_s(w) or 0.0 for w in writers)
            p0, f0, t0 = time.process_time(), time.thread_time(), time.perf_counter()
            start = t0 + 0.2
            lags = []
            for due, i, _k, payload in merged:
                t = start + due
                now = time.perf_counter()
                if t > now:
                    time.sleep(t - now)
                else:
                    lags.append(now - t)
                sessions[i].submit_raw("batch", Batch, payload, "batch")
            stream_wall = time.perf_counter() - start
            f1 = time.thread_time()
            mgr.wait_idle(300.0)
            wall = time.perf_counter() - t0
            p1 = time.process_time()
            w1 = sum(proc_cpu_s(w) or 0.0 for w in writers)
        finally:
            mgr.close()
    service = (p1 - p0) - (f1 - f0)
    writer = w1 - w0
    per = (service + writer) / robots / stream_wall * 1e3
    return {"robots": robots, "stream_s": stream_wall, "wall_s": wall, "service_cpu_s": service, "writer_cpu_s": writer,
            "feeder_cpu_s": f1 - f0, "ms_per_robot_s": per, "feeder_late_max_s": max(lags, default=0.0)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m clients.bench_inprocess", description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=40)
    p.add_argument("--duration", type=float, default=8.0, help="seconds of data per robot")
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--map-period", default="0.5", help="map_period_s, comma-separated to alternate (default %(default)s)")
    a = p.parse_args(argv)
    periods = [float(v) for v in a.map_period.split(",")]
    for _ in range(a.repeat):
        for mp in periods:
            r = run(a.robots, a.duration, mp)
            print(f"map_period_s {mp}: {r['robots']} robots, {r['stream_s']:.1f} s stream ({r['wall_s']:.1f} s to idle): "
                  f"service {r['service_cpu_s']:.2f} s + writer {r['writer_cpu_s']:.2f} s CPU = {r['ms_per_robot_s']:.2f} ms/s "
                  f"a robot (feeder {r['feeder_cpu_s']:.2f} s, late up to {r['feeder_late_max_s'] * 1e3:.0f} ms)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
