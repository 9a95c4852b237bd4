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

log = logging.getLogger(__name__)

VALID_ROBOT = "valid"
ESTIMATORS = ("sofastslam", "fastslam1", "fastslam2", "ufastslam")
TARGET_RSS_GROWTH_MB = 200.0
TARGET_P99_MS = 50.0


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


def _get(http: Any, path: str) -> tuple[int, Any]:
    try:
        r = http.get(path)
    except Exception as exc:  # noqa: BLE001 - reported as not answering
        return 0, repr(exc)
    try:
        return r.status_code, r.json()
    except ValueError:
        return r.status_code, r.text[:200]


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
            out.update(_figures(http, res, handled, handled_before, cfg, seq))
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
        code, ingest = _get(http, "/v1/ingest")
        code2, st = _get(http, f"/v1/robots/{VALID_ROBOT}/status")
        flat = _flat_ingest(ingest) if code == 200 and isinstance(ingest, dict) else {}
        if (flat.get("received", -1) >= sent and flat.get("admin_pending", 0) == 0
                and code2 == 200 and st.get("pending", 1) == 0):
            return ingest
        time.sleep(0.2)
    return ingest if isinstance(ingest, dict) else None


def _flat_ingest(ingest: dict[str, Any]) -> dict[str, int]:
    """``GET /v1/ingest`` as flat counters (``rejected:<reason>``, ...): grouped or flat answers alike."""
    out: dict[str, int] = {}
    for key, value in ingest.items():
        if isinstance(value, dict):
            for reason, n in value.items():
                if isinstance(n, int):
                    out[f"{key}:{reason}" if key != "counters" else reason] = n
        elif isinstance(value, int) and not isinstance(value, bool):
            out[key] = value
    return out


def _handled_now(http: Any) -> int:
    code, ingest = _get(http, "/v1/ingest")
    if code != 200 or not isinstance(ingest, dict):
        raise RuntimeError(f"GET /v1/ingest answered {code}: {ingest}")
    return int(ingest["received"])


def _figures(http: Any, res: Any, ingest: dict[str, Any] | None, handled_before: int, cfg: Any,
             seq: Any) -> dict[str, Any]:
    """Dead sessions, writer restarts, the accounting and the valid robot's result, from the REST API."""
    out: dict[str, Any] = {"sent": res.sent, "sent_valid": res.sent_valid, "sent_hostile": res.sent_hostile,
                           "refused_by_zenoh": res.refused, "by_class": dict(res.by_class)}
    code, robots = _get(http, "/v1/robots")
    if isinstance(robots, dict):
        robots = robots.get("robots")
    ids = [r["id"] for r in robots] if code == 200 and isinstance(robots, list) else []
    dead, live_received, statuses = [], 0, {}
    for rid in ids:
        code, st = _get(http, f"/v1/robots/{rid}/status")
        ok = code == 200 and isinstance(st, dict) and not st.get("closed", True)
        if code == 200 and isinstance(st, dict):
            live_received += int(st.get("received", 0))
            statuses[rid] = st
        for part in ("map", "trajectory", "pose"):
            c, _ = _get(http, f"/v1/robots/{rid}/{part}")
            ok = ok and (c == 200 or (part == "pose" and c == 404))
        if not ok:
            dead.append(rid)
    out["sessions"] = len(ids)
    out["dead_sessions"] = dead
    code, health = _get(http, "/healthz")
    rec = health.get("recorder") if isinstance(health, dict) else None
    out["healthz"] = code
    out["writer_restarts"] = None if not isinstance(rec, dict) else rec.get("restarts")
    out["writer_alive"] = None if not isinstance(rec, dict) else rec.get("alive")
    out["writer_skipped_items"] = None if not isinstance(rec, dict) else rec.get("skipped_items")
    if ingest is not None:
        counters = {k: v for k, v in _flat_ingest(ingest).items() if not k.startswith("accounting:")}
        total = counters.pop("received", -1)
        routed = counters.pop("routed", 0)
        counters.pop("admin_pending", None)  # not part of the identity (0 once idle)
        out["handled"] = total - handled_before  # the warm-up's messages excluded
        out["handled_total"] = total
        out["ingest_counters"] = counters
        out["routed"] = routed
        out["ingest_sum"] = routed + sum(int(v) for v in counters.values())
        out["live_sessions_received"] = live_received  # retired (restarted) sessions hold routed - this
        acc = ingest.get("accounting")  # LiveService.accounting(), when the API exposes it
        if isinstance(acc, dict) and "handled" in acc:
            out["accounting_identity"] = int(acc["handled"]) == sum(int(v) for k, v in acc.items() if k != "handled")
    else:
        out["handled"] = None
    st = statuses.get(VALID_ROBOT)
    out["valid_status"] = st
    out["valid"] = None if st is None else {
        "controls": [st.get("controls_processed"), seq.n_controls],
        "epochs": [st.get("observations_processed"), seq.n_epochs],
        "rejected": st.get("rejected"), "dropped": st.get("dropped"), "late": st.get("late"),
        "diverged": st.get("diverged"), "state": st.get("state"),
    }
    out["valid_pose_equal_offline"] = _compare_offline(http, cfg, seq)
    return out


def _compare_offline(http: Any, cfg: Any, seq: Any) -> dict[str, Any]:
    """The valid robot's final map (``GET .../map``: the full estimate's pose and landmarks, JSON
    floats round-trip exactly) against the offline run of its messages (``run_sequence``)."""
    import numpy as np

    from estimators.base import make_estimator
    from estimators.runner import run_sequence
    from service.session import filter_config_for

    est = make_estimator(cfg.estimator, filter_config_for(cfg), np.random.default_rng(cfg.seed))
    final = run_sequence(est, seq, warmup=False).final
    code, m = _get(http, f"/v1/robots/{VALID_ROBOT}/map")
    if code != 200 or not isinstance(m, dict):
        return {"equal": False, "why": f"GET map answered {code}"}
    live_pose = np.array([m["x"], m["y"], m["theta"]], dtype=np.float64)
    live_lm = {int(lm["id"]): (lm["x"], lm["y"]) for lm in m["landmarks"]}
    off_lm = {int(i): (float(p[0]), float(p[1])) for i, p in zip(final.landmark_ids, final.landmarks)}
    return {
        "equal": bool(np.array_equal(live_pose, final.pose)) and live_lm == off_lm,
        "max_abs_diff": float(np.max(np.abs(live_pose - final.pose))),
        "landmarks": [len(live_lm), len(off_lm)],
    }


def _targets(res: dict[str, Any]) -> dict[str, bool]:
    rss = res["rss_mb"]["total"]
    p99 = res["rest"]["p99_ms"]
    return {
        "crashes 0": not res["crashed"],
        "dead sessions 0": not res["dead_sessions"],
        "writer restarts 0": res["writer_restarts"] in (0, None) and res["writer_alive"] is not False
        and len(res["writer_pids"]) <= 1,
        "sent == handled": res["handled"] == res["sent"] and res.get("ingest_sum") == res.get("handled_total")
        and res.get("accounting_identity", True),
        f"peak RSS growth < {TARGET_RSS_GROWTH_MB:.0f} MB": rss["peak"] - rss["before"] < TARGET_RSS_GROWTH_MB,
        f"REST read p99 < {TARGET_P99_MS:.0f} ms": p99 is not None and p99 < TARGET_P99_MS and not res["rest"]["errors"],
        "valid robot == offline": bool(res["valid_pose_equal_offline"].get("equal")) and not res["harmful_generated"],
        "valid robot's counters == what was aimed at it": res["valid_counters_differ"] == {},
    }


def _print(res: dict[str, Any]) -> None:
    rss, rest, v = res["rss_mb"], res["rest"], res["valid"]
    print(f"sofastslam fuzz: {res['sent_hostile']} hostile messages (seed {res['seed']}, {res['robots']} other robots) "
          f"beside robot {VALID_ROBOT!r} ({res['sent_valid']} messages) against `serve` (pid {res['service_pid']}), "
          f"streamed in {res['stream_wall_s']:.1f} s")
    print(f"  crashes (service exited during the run): {int(res['crashed'])}; exit code at SIGTERM: "
          f"{res['service_exit_code']}")
    print(f"  dead sessions (closed or not answering): {len(res['dead_sessions'])} of {res['sessions']}"
          + (f" {res['dead_sessions']}" if res["dead_sessions"] else ""))
    if "writer_killed" in res:
        print(f"  (--kill-writer-at: this command SIGKILLed the service's writer, pid {res['writer_killed']})")
    if res["writer_restarts"] is None:
        print(f"  writer restarts: {len(res['writer_pids']) - 1} (writer pids seen in /proc: {res['writer_pids']}; "
              "/healthz reports no recorder state)")
    else:
        print(f"  writer restarts: {res['writer_restarts']} (/healthz: alive {res['writer_alive']}, items skipped "
              f"{res['writer_skipped_items']}; writer pids seen in /proc {res['writer_pids']})")
    eq = "equal" if res["handled"] == res["sent"] else "NOT equal"
    print(f"  sent {res['sent']} (+{res['refused_by_zenoh']} refused by zenoh itself), handled by ingest "
          f"{res['handled']}: {eq}")
    if res.get("ingest_counters") is not None:
        parts = ", ".join(f"{k} {v}" for k, v in sorted(res["ingest_counters"].items()) if v)
        print(f"    breakdown of all {res['handled_total']} handled (warm-up included): routed to sessions "
              f"{res['routed']} + {parts} = {res['ingest_sum']}; received by live sessions "
              f"{res['live_sessions_received']} (the rest by restarted ones)")
    if "accounting_identity" in res:
        print(f"    GET /v1/ingest accounting: handled == sum of its breakdown: {res['accounting_identity']}")
    for k in ("total", "service", "writer"):
        r = rss[k]
        print(f"  RSS {k}: before {r['before']:.0f} MB, peak {r['peak']:.0f} MB (+{r['peak'] - r['before']:.0f}), "
              f"after {r['after']:.0f} MB")
    if rest["reads"]:
        print(f"  REST reads during the run (GET /v1/robots and /v1/robots/{VALID_ROBOT}/status): {rest['reads']}, "
              f"p50 {rest['p50_ms']:.1f} ms, p99 {rest['p99_ms']:.1f} ms, max {rest['max_ms']:.1f} ms; "
              f"errors {rest['errors'] or 0}")
    if v is not None:
        cmp_ = res["valid_pose_equal_offline"]
        print(f"  valid robot: controls {v['controls'][0]}/{v['controls'][1]}, epochs {v['epochs'][0]}/{v['epochs'][1]}, "
              f"state {v['state']}, diverged {v['diverged']}; final map (pose and landmarks) equal to the "
              f"offline run: {'yes' if cmp_.get('equal') else 'NO'} (pose max |diff| {cmp_.get('max_abs_diff')}, "
              f"landmarks live/offline {cmp_.get('landmarks')})")
        print(f"    its rejected {v['rejected']}, dropped {v['dropped']}, late {v['late']}")
        diff = res["valid_counters_differ"]
        print("    each of its counters equals what was aimed at it (clients/hostile_expect.py): "
              + ("yes" if diff == {} else f"NO: expected/got {diff}"))
    print("  sent by class: " + ", ".join(f"{k} {n}" for k, n in sorted(res["by_class"].items())))
    for name, ok in res["targets"].items():
        print(f"  target {name}: {'met' if ok else 'MISSED'}")


def run(args: argparse.Namespace) -> int:
    if args.messages < 0 or args.robots < 1 or args.particles < 1 or args.loops < 1 or args.reorder_every < 0:
        raise ValueError("--messages and --reorder-every must be >= 0, --robots, --particles and --loops >= 1")
    if args.kill_writer_at is not None and not args.kill_writer_at >= 0:
        raise ValueError(f"--kill-writer-at: expected seconds >= 0, got {args.kill_writer_at}")
    res = main(args)
    res["targets"] = _targets(res)
    if args.json:
        print(json.dumps(res, indent=2, default=str))
    else:
        _print(res)
    return 0 if all(res["targets"].values()) else 1
