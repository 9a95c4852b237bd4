"""What one map publication costs a session's worker (docs/live-performance.md, "The map publication without its model").

``python -m clients.bench_map_publication --calls 2000``: one session of the paper's world (recording on, to a
temporary directory; no Zenoh), fed ``--duration`` seconds of its stream at once; then, under the session's
lock as its worker holds it, ``SessionEstimates._refresh_map(publish=True)`` is called ``--calls`` times with
its caches dropped before each call (so each call estimates, builds the map's JSON, publishes it to the
readers and records it, as a due publication does), once without a checkpoint and once with a checkpoint at
every call. Prints the CPU (``time.thread_time`` of this thread) per call of each, and the mix at real time
with the defaults (a map every 0.5 s, a checkpoint every 1 s: one call in two). The estimator's cached path walk
is warm here (at real time about 20 updates pass between two maps), so the figures are below the live ones;
for before/after comparisons of the session's own work, run both trees in one command line, alternating.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from typing import Any

__all__ = ["main", "measure"]


def _calls(session: Any, n: int, checkpoint: bool) -> float:
    """CPU seconds per ``_refresh_map(publish=True)`` over ``n`` calls (a checkpoint at each when ``checkpoint``)."""
    with session._lock:
        total = 0.0
        for _ in range(n):
            session._map_cache = session._est_cache = None  # a new update since the last map: all of it again
            session._next_checkpoint = 0.0 if checkpoint else float("inf")
            t0 = time.thread_time()
            session._refresh_map(True)
            total += time.thread_time() - t0
        session._next_checkpoint = time.monotonic() + session.options.checkpoint_period_s
    return total / n


def measure(calls: int, duration_s: float, repeat: int = 3) -> dict[str, float]:
    """Microseconds per map publication without and with a checkpoint (the best of ``repeat`` rounds)."""
    from clients.bench_inprocess import _streams
    from service.manager import SessionManager
    from service.messages_batch import Batch
    from service.options import SessionOptions

    streams, _period = _streams(1, duration_s)
    rid, cfg, rows = streams[0]
    with tempfile.TemporaryDirectory() as tmp:
        mgr = SessionManager(None, tmp, SessionOptions(record=True))
        try:
            s = mgr.configure(cfg.model_copy(update={"robot_id": rid}))
            for _due, payload in rows:
                s.submit_raw("batch", Batch, payload, "batch")
            if not mgr.wait_idle(300.0):
                raise RuntimeError("the session did not finish its stream in 300 s")
            _calls(s, 20, True)  # warm
            plain = min(_calls(s, calls, False) for _ in range(repeat))
            with_ck = min(_calls(s, calls, True) for _ in range(repeat))
            updates = s._update_index
        finally:
            mgr.close()
    return {"publish_us": plain * 1e6, "publish_checkpoint_us": with_ck * 1e6,
            "real_time_mix_us": 0.5 * (plain + with_ck) * 1e6, "updates": updates}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m clients.bench_map_publication", description=__doc__.splitlines()[0])
    p.add_argument("--calls", type=int, default=2000, help="map publications per round (default %(default)s)")
    p.add_argument("--duration", type=float, default=10.0, help="seconds of the stream fed first (default %(default)s)")
    p.add_argument("--repeat", type=int, default=3, help="rounds; the best is printed (default %(default)s)")
    a = p.parse_args(argv)
    r = measure(a.calls, a.duration, a.repeat)
    print(f"map publication after {r['updates']} updates: {r['publish_us']:.1f} us a call, "
          f"{r['publish_checkpoint_us']:.1f} us with a checkpoint; at real time (one in two with one) "
          f"{r['real_time_mix_us']:.1f} us", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
