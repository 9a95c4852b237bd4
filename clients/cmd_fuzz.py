"""``sofastslam fuzz``: hostile Zenoh messages beside a valid robot, against a ``serve`` subprocess.

Starts ``sofastslam serve`` on free loopback HTTP and Zenoh ports with a temporary data dir
(recording on), warms the four estimators up, then streams ``--messages`` hostile messages
(``clients/hostile.py``, a seeded numpy Generator; aimed at the valid robot's keys only when
they change nothing, otherwise at ``--robots`` other robot ids and odd keys) interleaved with a
valid robot's simulated run (``clients/fuzz_stream.py``), and prints:

- crashes: the service process exited during the run;
- dead sessions: a robot of ``GET /v1/robots`` whose status says closed or whose
  status/map/trajectory does not answer 200;
- writer restarts: ``/healthz`` ``recorder.restarts`` (and the writer pids seen, from /proc);
- counts: messages put vs handled by ingest (``GET /v1/ingest``), and its breakdown;
- RSS (VmRSS from /proc) of the service and of its writer process: before, peak, after;
- REST reads during the run: a reader thread on ``GET /v1/robots`` and the valid robot's status;
- whether the valid robot's final map (pose and landmarks) equals an offline run of its
  messages, bit for bit, and whether each of its counters (rejected by reason, dropped, late,
  config errors) equals what was aimed at it (``clients/hostile_expect.py``).

Targets at N = 30,000 (issue 11): 0 / 0 / 0 / equal / peak growth < 200 MB / p99 < 50 ms; the
exit status is 1 when one is missed. The service stack is imported only when the command runs.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from clients.fuzz_report import (
    TARGET_P99_MS, TARGET_RSS_GROWTH_MB, VALID_ROBOT, figures, flat_ingest, get_json, print_report, targets,
)

__all__ = ["register", "main", "run", "VALID_ROBOT", "ESTIMATORS", "TARGET_RSS_GROWTH_MB", "TARGET_P99_MS"]

log = logging.getLogger(__name__)

ESTIMATORS = ("sofastslam", "fastslam1", "fastslam2", "ufastslam")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "fuzz",
        help="hostile Zenoh messages beside a valid robot against a `serve` subprocess; prints crashes, dead "
             "sessions, writer restarts, accounting, RSS and REST read p99",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--messages", type=int, default=30_000, help="hostile messages to send (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the hostile stream and of the valid run (default %(default)s)")
    p.add_argument("--robots", type=int, default=4, help="other robot ids the hostile messages aim at (default %(default)s)")
    p.add_argument("--particles", type=int, default=100, help="particles of the valid robot (default %(default)s)")
    p.add_argument("--loops", type=int, default=1, help="loops of the valid robot's simulated run (default %(default)s)")
    p.add_argument("--reorder-every", type=int, default=0, metavar="K",
                   help="send about one observation epoch in K after the control that follows it (the session's "
                        "20 ms reorder window must put them back: timing-dependent under load; default 0: in order)")
    p.add_argument("--kill-writer-at", type=float, default=None, metavar="S",
                   help="SIGKILL the service's own MCAP writer process S seconds into the stream (checks that its "
                        "restart is seen and counted; the writer-restarts target is then missed by design)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON instead of text")
    p.add_argument("--keep", type=Path, default=None, metavar="DIR",
                   help="use DIR as the service's data dir and keep it (default: a temporary dir, deleted)")
    p.set_defaults(func=run)


# ------------------------------------------------------------------------------------------ the service
def _start_service(work: Path, data_dir: Path, port: int, endpoint: str) -> subprocess.Popen:
    import httpx

    cmd = [sys.executable, "-m", "clients.cli", "serve", "--http", f"127.0.0.1:{port}", "--zenoh-listen", endpoint,
           "--data-dir", str(data_dir), "--log-level", "warning"]
    logf = open(work / "service.log", "wb")
    env = {k: v for k, v in os.environ.items() if k != "SOFASTSLAM_DEMO"}
    proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, env=env)
    logf.close()
    deadline = time.monotonic() + 120.0
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"the service exited with {proc.returncode} at start:\n{_tail(work / 'service.log')}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2.0).status_code in (200, 503):
                return proc
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"the service did not answer /healthz within 120 s:\n{_tail(work / 'service.log')}")
        time.sleep(0.1)


def _stop_service(proc: subprocess.Popen) -> int | None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            log.error("the service did not stop within 60 s of SIGTERM; killing it")
            proc.kill()
            proc.wait(10)
    return proc.returncode


def _tail(path: Path, n: int = 20) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return "(no log)"


def _warm_up(zs: Any, seed: int) -> None:
    """Compile (or load from the numba cache) every estimator in the service before measuring."""
    from clients.publish import publish_messages
    from clients.simulator import SimConfig, simulate
    from service.mcaplog import messages_from_sequence

    cfg, seq = simulate(SimConfig(seed=seed + 1000, loops=1))
    for est in ESTIMATORS:
        c = cfg.model_copy(update={"robot_id": f"warmup_{est}", "estimator": est, "particles": 10, "seed": 1})
        msgs = [m for m in messages_from_sequence(c, seq, include_truth=False) if getattr(m, "stamp_ns", 0) <= 3e9]
        publish_messages(zs, msgs, rate=0, wait_timeout=300, config_timeout=300)


def _writer_killer(rss: Any, at_s: float | None, out: dict[str, Any]) -> threading.Thread | None:
    """A thread that SIGKILLs the writer child of the service this command started, ``at_s`` seconds
    after it is started (only that process: found among the service's own children in /proc)."""
    if at_s is None:
        return None

    def kill() -> None:
        time.sleep(at_s)
        pid = rss.writer_now()
        if pid is None:
            out["writer_killed"] = None
            return
        os.kill(pid, signal.SIGKILL)
        out["writer_killed"] = pid
        log.warning("killed the service's writer process %d (--kill-writer-at %.1f)", pid, at_s)

    return threading.Thread(target=kill, name="fuzz-kill-writer", daemon=True)


def _percentile(values: list[float], q: float) -> float | None:
    import numpy as np

    return float(np.percentile(np.asarray(values), q)) if values else None


def main(args: argparse.Namespace) -> dict[str, Any]:
    import numpy as np

    from clients.fuzz_probes import Reader, RssSampler
    from clients.fuzz_stream import Sender, stream_with_hostile
    from clients.hostile import OWN, Context, RngDraw
    from clients.hostile_expect import Harmful, Tally, expected_outcome
    from clients.publish import open_client_session, query_status
    from clients.simulator import SimConfig, simulate
    from service.mcaplog import messages_from_sequence
    from service.options import SessionOptions
    from service.zenoh_config import free_endpoint, free_port

    import httpx

    out: dict[str, Any] = {"messages": args.messages, "seed": args.seed, "robots": args.robots}
    with tempfile.TemporaryDirectory(prefix="sofastslam-fuzz-") as tmp:
        work = Path(tmp)
        data_dir = args.keep if args.keep is not None else work / "data"
        port, endpoint = free_port(), free_endpoint()
        url = f"http://127.0.0.1:{port}"
        proc = _start_service(work, data_dir, port, endpoint)
        out["service_pid"] = proc.pid
        http = httpx.Client(base_url=url, timeout=30.0)
        try:
            with open_client_session([endpoint]) as zs, RssSampler(proc.pid) as rss:
                _warm_up(zs, args.seed)
                time.sleep(1.0)
                before = rss.sample()
                rss.reset_peak()
                handled_before = _handled_now(http)
                cfg, seq = simulate(SimConfig(seed=args.seed, loops=args.loops))
                cfg = cfg.model_copy(update={"robot_id": VALID_ROBOT, "particles": args.particles, "seed": args.seed + 1})
                msgs = list(messages_from_sequence(cfg, seq))
                opts = SessionOptions()
                ctx = Context(valid_robot=VALID_ROBOT, others=tuple(f"h{i}" for i in range(args.robots)),
                              max_payload_bytes=opts.max_payload_bytes, max_map_payload_bytes=opts.max_map_payload_bytes)
                sender = Sender(zs, VALID_ROBOT)
                tally, harmful = Tally(), []

                def expect(h: Any) -> None:  # what the valid session must count for each message aimed at it
                    if h.target == OWN:
                        try:
                            tally.add(*expected_outcome(h, ctx, cfg, opts.max_particles))
                        except Harmful as exc:
                            harmful.append(str(exc)[:300])

                killer = _writer_killer(rss, args.kill_writer_at, out)
                with Reader(url, VALID_ROBOT) as reader:
                    if killer is not None:
                        killer.start()
                    try:
                        res = stream_with_hostile(sender, msgs, ctx, RngDraw(np.random.default_rng(args.seed)),
                                                  args.messages, lambda: query_status(zs, VALID_ROBOT, timeout=5.0),
                                                  reorder_every=args.reorder_every, on_hostile=expect)
                    finally:
                        sender.close()
                    handled = _wait_handled(http, proc, handled_before + res.sent, timeout=600.0)
                out["stream_wall_s"] = res.wall_s
                time.sleep(3.0)  # let a burst's memory be returned before "after"
                after = rss.sample()
                peak = dict(rss.peak)
                writer_pids = sorted(rss.writer_pids)
            out["crashed"] = proc.poll() is not None
            out.update(figures(http, res, handled, handled_before, cfg, seq))
            st = out.pop("valid_status", None)
            out["valid_counters_differ"] = None if st is None else {k: list(v) for k, v in tally.differences(st).items()}
            out["harmful_generated"] = harmful
            out["rss_mb"] = {k: {"before": before[k] / 1024, "peak": max(peak[k], before[k]) / 1024,
                                 "after": after[k] / 1024} for k in before}
            out["writer_pids"] = writer_pids
            lat = reader.latencies_ms
            out["rest"] = {"reads": len(lat), "p50_ms": _percentile(lat, 50), "p99_ms": _percentile(lat, 99),
                           "max_ms": max(lat) if lat else None, "errors": reader.errors,
                           "not_found_before_start": reader.not_yet}
        finally:
            http.close()
            if args.keep is not None:
                (data_dir / "service.log").write_bytes((work / "service.log").read_bytes())
            out["service_exit_code"] = _stop_service(proc)
            out["service_log_tail"] = _tail(work / "service.log", 5)
    return out


def _wait_handled(http: Any, proc: subprocess.Popen, sent: int, timeout: float) -> dict[str, Any] | None:
    """GET /v1/ingest until it has handled ``sent`` messages and the valid robot has nothing pending."""
    deadline = time.monotonic() + timeout
    ingest: Any = None
    while time.monotonic() < deadline and proc.poll() is None:
        code, ingest = get_json(http, "/v1/ingest")
        code2, st = get_json(http, f"/v1/robots/{VALID_ROBOT}/status")
        flat = flat_ingest(ingest) if code == 200 and isinstance(ingest, dict) else {}
        if (flat.get("received", -1) >= sent and flat.get("admin_pending", 0) == 0
                and code2 == 200 and st.get("pending", 1) == 0):
            return ingest
        time.sleep(0.2)
    return ingest if isinstance(ingest, dict) else None


def _handled_now(http: Any) -> int:
    code, ingest = get_json(http, "/v1/ingest")
    if code != 200 or not isinstance(ingest, dict):
        raise RuntimeError(f"GET /v1/ingest answered {code}: {ingest}")
    return int(ingest["received"])


def run(args: argparse.Namespace) -> int:
    if args.messages < 0 or args.robots < 1 or args.particles < 1 or args.loops < 1 or args.reorder_every < 0:
        raise ValueError("--messages and --reorder-every must be >= 0, --robots, --particles and --loops >= 1")
    if args.kill_writer_at is not None and not args.kill_writer_at >= 0:
        raise ValueError(f"--kill-writer-at: expected seconds >= 0, got {args.kill_writer_at}")
    res = main(args)
    res["targets"] = targets(res)
    if args.json:
        print(json.dumps(res, indent=2, default=str))
    else:
        print_report(res)
    return 0 if all(res["targets"].values()) else 1
