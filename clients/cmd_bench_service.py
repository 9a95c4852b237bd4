"""``sofastslam bench-service``: throughput and latency of the live service over Zenoh on loopback.

Starts the live side (``python -m service.ingest``: Zenoh ingest, sessions, recording; no
HTTP) as a subprocess on a free loopback port, unless ``--zenoh-connect`` names a running
service, and measures from this process (another process, so the service's GIL does not hide
its own stalls):

1. **one robot as fast as possible**: the simulated scenario published with ``--rate 0``;
   messages/s ingested, wall time until the last message is processed, and the ratio to the
   offline run of the same sequence (``estimators.runner.run_sequence``, compile excluded);
   The CPU of the service's processes (service and MCAP writer) over the offline run's CPU is
   printed as a ratio (target, issue 17: <= 1.5x);
2. **N robots at real time** (``--robots 1,10``: 1, then 10 at once): ``--duration`` seconds of
   seeded scenarios at ``--rate``, published by one thread of this process with pre-encoded
   payloads (``clients/bench_fleet.py``); drops, latency from each observation's ``put`` to the
   arrival of the ``sofastslam/slam/<id>/pose`` message of that epoch (p50, p99, max), the
   publisher's own lateness, the service's CPU, and the largest N that held (0 drops, p99 < 50 ms).

``--shards K`` runs the service's sessions in K shard processes behind a router process
(docs/fleet.md "Shards"); the service's CPU is then summed over its whole process tree (router,
shards, each shard's MCAP writer) and printed per process kind; statuses, drops and rejects are
read per robot over Zenoh from whichever shard runs it.

Targets (issue 17): 100 robots at real time with p99 < 50 ms; the service's processes at most
1.5x the offline run's CPU. Figures and how to read them: docs/live-performance.md.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from clients.bench_fleet import SCENARIOS, fleet_sizes
from clients.bench_fleet import LatencyProbe as _LatencyProbe
from clients.bench_fleet import add_phase_argument, phase_spread
from clients.bench_fleet import warmup_ids as _warmup_ids
from clients.bench_procs import cores as _cores
from clients.bench_procs import cpu_delta as _cpu_delta
from clients.bench_procs import tree_cpu_by_kind as _tree_cpu
from clients.bench_service_report import print_report
from service.zenoh_drain import DrainedSubscriber

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench-service", help="benchmark the live service over Zenoh (throughput, latency)")
    p.add_argument("--robots", type=fleet_sizes, default=[1, 10],
                   help="comma-separated numbers of robots streaming at once at real time (default 1,10)")
    p.add_argument("--rate", type=float, default=1.0, help="real-time test speed, x real time (default %(default)s)")
    p.add_argument("--duration", type=float, default=20.0, help="seconds of data per robot in the real-time test (default %(default)s)")
    p.add_argument("--particles", type=int, default=100, help="particles (default %(default)s)")
    p.add_argument("--estimator", default="sofastslam", help="estimator (default %(default)s)")
    p.add_argument("--loops", type=int, default=1, help="loops of the scenario in the fast test (default %(default)s)")
    p.add_argument("--repeat", type=int, default=2, help="fast-test repetitions, offline and live alternating; best kept (default %(default)s)")
    p.add_argument("--no-truth", action="store_true", help="do not stream the truth channels")
    p.add_argument("--no-record", action="store_true", help="service does not record (default: records to a temp dir)")
    p.add_argument("--skip-fast", action="store_true", help="skip the as-fast-as-possible test")
    p.add_argument("--skip-realtime", action="store_true", help="skip the real-time multi-robot test")
    p.add_argument("--zenoh-connect", default=None, metavar="ENDPOINT",
                   help="benchmark a running service at ENDPOINT instead of starting one")
    p.add_argument("--crosscheck-every", type=float, default=0.0, metavar="SECONDS",
                   help="run the live GTSAM cross-check in the service, a check every SECONDS of stream time "
                        "(default 0: off; docs/crosscheck-live.md)")
    p.add_argument("--crosscheck-cpu", type=float, default=0.5, metavar="FRACTION",
                   help="the check worker's CPU bound with --crosscheck-every (default %(default)s)")
    p.add_argument("--batch", type=int, default=64, metavar="N",
                   help="publishers put at most N messages due together in one sample (docs/messages.md, "
                        "'Batches'); 1 = single messages, as before batches (default %(default)s)")
    p.add_argument("--shards", type=int, default=1, metavar="K",
                   help="run the service's sessions in K shard processes behind a router process "
                        "(docs/fleet.md 'Shards'; default %(default)s: one process)")
    add_phase_argument(p)
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")
    p.set_defaults(func=run)


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def _start_service(data_dir: Path | None, endpoint: str, workdir: Path, crosscheck: tuple[float, float] = (0.0, 0.5),
                   shards: int = 1) -> subprocess.Popen:
    ready = workdir / "ready"
    cmd = [sys.executable, "-m", "service.ingest", "--zenoh-listen", endpoint, "--ready-file", str(ready)]
    if shards > 1:
        cmd += ["--shards", str(shards)]
    if crosscheck[0] > 0:  # the live side with the cross-check's options (clients/bench_fleet.py)
        cmd = [sys.executable, "-m", "clients.bench_fleet", "--zenoh-listen", endpoint, "--ready-file", str(ready),
               "--crosscheck-every", repr(crosscheck[0]), "--crosscheck-cpu", repr(crosscheck[1])]
    if data_dir is not None:
        cmd += ["--data-dir", str(data_dir)]
    logf = open(workdir / "service.log", "wb")
    proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, env=dict(os.environ))
    logf.close()
    deadline = time.monotonic() + 60.0 + 60.0 * (shards > 1)
    while not ready.exists():
        if proc.poll() is not None:
            raise RuntimeError(f"service exited with {proc.returncode}; see {workdir / 'service.log'}")
        if time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError("service did not start in time")
        time.sleep(0.05)
    return proc


def _stop_service(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            log.error("service did not stop on SIGTERM within 30 s; killing it")
            proc.kill()
            proc.wait(10)


def _messages(cfg: Any, seq: Any, robot_id: str, include_truth: bool, duration_s: float | None) -> list[Any]:
    from service.mcaplog import messages_from_sequence

    out = []
    limit = None if duration_s is None else seq.start_stamp_ns + int(duration_s * 1e9)
    for m in messages_from_sequence(cfg.model_copy(update={"robot_id": robot_id}), seq, include_truth=include_truth):
        if limit is not None and getattr(m, "stamp_ns", 0) > limit:
            continue
        out.append(m)
    return out


def main(args: argparse.Namespace) -> dict[str, Any]:
    from clients.publish import open_client_session, publish_messages
    from clients.simulator import SimConfig, simulate
    from estimators.base import make_estimator
    from estimators.runner import run_sequence
    from service.session import filter_config_for
    from service.zenoh_config import free_endpoint

    if args.crosscheck_every > 0 and args.no_record:
        raise SystemExit("bench-service: --crosscheck-every needs the recording (the checks read it); drop --no-record")
    if args.shards > 1 and args.crosscheck_every > 0:
        raise SystemExit("bench-service: --shards with --crosscheck-every is not supported; drop one of them")
    if args.shards > 1 and args.zenoh_connect:
        raise SystemExit("bench-service: --shards starts the service; with --zenoh-connect drop --shards")
    results: dict[str, Any] = {"estimator": args.estimator, "particles": args.particles, "truth": not args.no_truth,
                               "batch": args.batch, "shards": args.shards, "phase": args.phase,
                               "crosscheck_every_s": args.crosscheck_every, "crosscheck_cpu": args.crosscheck_cpu}
    with tempfile.TemporaryDirectory(prefix="sofastslam-bench-") as tmp:
        work = Path(tmp)
        proc = None
        endpoint = args.zenoh_connect
        if endpoint is None:
            endpoint = free_endpoint()
            proc = _start_service(None if args.no_record else work / "data", endpoint, work,
                                  (args.crosscheck_every, args.crosscheck_cpu), args.shards)
        results["service"] = "external " + endpoint if proc is None else (
            f"subprocess on {endpoint}" + (f", {args.shards} shards" if args.shards > 1 else ""))
        try:
            with open_client_session([endpoint]) as zs:
                probe = _LatencyProbe()
                sub = DrainedSubscriber(zs, probe.KEY, probe.on_pose, name="bench-probe")  # fewer GIL hand-overs
                try:
                    base_cfg, seq = simulate(SimConfig(seed=0, loops=args.loops))
                    base_cfg = base_cfg.model_copy(update={"estimator": args.estimator, "particles": args.particles, "seed": 1})
                    # warm the service's kernels (numba cache) before timing
                    for rid in _warmup_ids(args.shards):  # one robot on every shard (each loads the kernels)
                        publish_messages(zs, _messages(base_cfg, seq, rid, False, 3.0), rate=0, wait_timeout=120)
                    if not args.skip_fast:
                        results["fast"] = _bench_fast(zs, probe, base_cfg, seq, args, publish_messages,
                                                      make_estimator, run_sequence, filter_config_for,
                                                      None if proc is None else proc.pid)
                    if not args.skip_realtime:
                        results["realtime"] = []
                        for n in args.robots:
                            r = _bench_realtime(endpoint, probe, args, n, simulate, SimConfig, zs,
                                                None if proc is None else proc.pid)
                            results["realtime"].append(r)
                            log.info("real time, %d robots: %s", n, r)
                        held_n = [r["robots"] for r in results["realtime"] if r["held"]]
                        results["largest_held"] = max(held_n) if held_n else 0
                finally:
                    sub.undeclare()
        finally:
            if proc is not None:
                _stop_service(proc)
                results["service_exit_code"] = proc.returncode
    return results


def _bench_fast(zs: Any, probe: _LatencyProbe, cfg: Any, seq: Any, args: argparse.Namespace,
                publish_messages: Any, make_estimator: Any, run_sequence: Any, filter_config_for: Any,
                service_pid: int | None) -> dict[str, Any]:
    from clients.publish import Encoded
    from estimators.runner import warm_up

    updates = seq.n_controls + seq.n_epochs
    runs: list[dict[str, Any]] = []
    for rep in range(args.repeat):
        est = make_estimator(cfg.estimator, filter_config_for(cfg), np.random.default_rng(cfg.seed))
        warm_up(est, seq)
        c0 = time.process_time()
        off = run_sequence(est, seq, warmup=False)
        off_cpu = time.process_time() - c0
        rid = f"fast{rep}"
        msgs = _messages(cfg, seq, rid, not args.no_truth, None)
        # encoded before timing: the client's JSON encoding is not the service's work
        msgs = msgs[:1] + [Encoded(m, m.to_json()) for m in msgs[1:]]
        tree0 = _tree_cpu(service_pid)  # the service (and shards) vs its other processes (MCAP writers, ...)
        me0 = time.process_time()
        t0 = time.perf_counter()
        res = publish_messages(zs, msgs, rate=0, wait_timeout=600, on_put=probe.hook(rid), batch=args.batch)
        wall = time.perf_counter() - t0
        me1 = time.process_time()
        tree1 = _tree_cpu(service_pid)
        d = _cpu_delta(tree0, tree1)
        cpu0 = cpu1 = None
        kid_cpu = None
        if d is not None:
            cpu0, cpu1 = 0.0, d.get("service", 0.0) + d.get("shard", 0.0)
            kid_cpu = sum(v for k, v in d.items() if k not in ("service", "shard"))
        st = res.status
        time.sleep(0.2)
        lat, _missing = probe.latencies_ms(rid)
        out = {
            "messages": res.sent_data,
            "controls": seq.n_controls,
            "epochs": seq.n_epochs,
            "live_wall_s": wall,
            "live_messages_per_s": res.sent_data / wall,
            "live_updates_per_s": updates / wall,
            "offline_wall_s": off.wall_time_s,
            "offline_updates_per_s": updates / off.wall_time_s,
            "speed_ratio": off.wall_time_s / wall,
            "offline_cpu_s": off_cpu,
            "service_cpu_s": None if cpu0 is None or cpu1 is None else cpu1 - cpu0,
            "writer_cpu_s": kid_cpu,
            "client_cpu_s": me1 - me0,
            "processed": None if st is None else {"controls": st.controls_processed, "epochs": st.observations_processed,
                                                   "dropped": st.dropped, "rejected": st.rejected},
            "latency_ms": _summary(lat),
        }
        log.info("fast run %d: %s", rep, out)
        runs.append(out)
    # best (smallest) live and offline times taken independently: the machine's load varies between runs
    best = dict(min(runs, key=lambda r: r["live_wall_s"]))
    off_best = min(runs, key=lambda r: r["offline_wall_s"])
    best["offline_wall_s"] = off_best["offline_wall_s"]
    best["offline_updates_per_s"] = off_best["offline_updates_per_s"]
    best["speed_ratio"] = best["offline_wall_s"] / best["live_wall_s"]
    cpus = [r["service_cpu_s"] for r in runs if r["service_cpu_s"] is not None]
    best["service_cpu_s"] = min(cpus) if cpus else None
    best["offline_cpu_s"] = min(r["offline_cpu_s"] for r in runs)
    best["repeats"] = args.repeat
    best["cores"] = _cores()
    # Every process's CPU in the best live run (service, its MCAP writer, this client publishing
    # and subscribing): with this much work, the machine's cores bound the live wall time below.
    parts = [best["service_cpu_s"], best["writer_cpu_s"], best["client_cpu_s"]]
    if all(v is not None for v in parts):
        total = float(sum(parts))  # type: ignore[arg-type]
        best["total_cpu_s"] = total
        floor = total / best["cores"]
        best["cpu_bound_speed_ratio"] = best["offline_wall_s"] / floor if floor > 0 else None
    best["lossless"] = all(
        r["processed"] is not None and not r["processed"]["dropped"] and not r["processed"]["rejected"]
        and r["processed"]["controls"] == r["controls"] and r["processed"]["epochs"] == r["epochs"]
        for r in runs
    )
    return best


def _summary(lat: list[float]) -> dict[str, float]:
    if not lat:
        return {"n": 0}
    return {"n": len(lat), "median": statistics.median(lat), "p99": _percentile(lat, 99), "max": max(lat)}


def _bench_realtime(endpoint: str, probe: _LatencyProbe, args: argparse.Namespace, n: int, simulate: Any,
                    SimConfig: Any, zs: Any, service_pid: int | None) -> dict[str, Any]:
    """``n`` robots at ``--rate`` from this one process (clients/bench_fleet.py): drops, latency, service CPU."""
    from clients.bench_fleet import held, run_fleet

    prefix = f"rt{n}x"
    scen: list[Any] = []
    for i in range(min(n, SCENARIOS)):  # a few distinct worlds; every robot has its own filter seed
        cfg, seq = simulate(SimConfig(seed=10 + i, loops=1))
        scen.append((cfg, seq))
    streams = []
    for i in range(n):
        cfg, seq = scen[i % len(scen)]
        cfg = cfg.model_copy(update={"estimator": args.estimator, "particles": args.particles, "seed": 100 + i})
        rid = f"{prefix}{i:03d}"
        streams.append((rid, _messages(cfg, seq, rid, not args.no_truth, args.duration)))
    period = float(np.median(np.diff(scen[0][1].control_stamps_ns[:100]))) * 1e-9
    spread = phase_spread(scen[0][1], args.phase)
    hooks = {rid: probe.hook(rid) for rid, _ in streams}

    readings: list[dict[str, float] | None] = []

    def cpu() -> float | None:  # the whole process tree: router, shards, every MCAP writer
        tree = _tree_cpu(service_pid)
        readings.append(tree)
        return None if tree is None else float(sum(tree.values()))

    try:
        fr = run_fleet(zs, streams, rate=args.rate, control_period_s=period,
                       on_put=lambda rid, ch, msg, t: hooks[rid](ch, msg, t), cpu_of_service=cpu,
                       wait_timeout=args.duration * 3 + 120, batch=args.batch, spread_s=spread)
    except Exception as exc:  # noqa: BLE001 - reported as this N's error
        return {"robots": n, "duration_s": args.duration, "messages": 0, "wall_s": 0.0, "messages_per_s": 0.0,
                "errors": [repr(exc)], "latency_ms": {"n": 0}, "poses_missing": 0, "all_processed": False,
                "dropped": {}, "rejected": {}, "put_lag_ms": {}, "service_cpu_s": None, "cpu_wall_s": 0.0,
                "held": False}
    time.sleep(0.2)
    lat, missing = probe.latencies_ms(prefix)
    dropped: dict[str, int] = {}
    rejected: dict[str, int] = {}
    for st in fr.statuses:
        for src, dst in ((getattr(st, "dropped", None) or {}, dropped), (getattr(st, "rejected", None) or {}, rejected)):
            for k, v in src.items():
                dst[k] = dst.get(k, 0) + int(v)
    out = {
        "robots": n,
        "shards": args.shards,
        "service_cpu_by_kind": _cpu_delta(readings[0], readings[-1]) if len(readings) >= 2 else None,
        "rate": args.rate,
        "duration_s": args.duration,
        "messages": fr.messages,
        "wall_s": fr.wall_s,
        "messages_per_s": fr.messages / fr.wall_s if fr.wall_s > 0 else 0.0,
        "errors": fr.errors,
        "latency_ms": _summary(lat),
        "p99_by_tenth_ms": probe.p99_by_window_ms(prefix, 10),
        "poses_missing": missing,
        "all_processed": all(st is not None and st.pending == 0 for st in fr.statuses),
        "dropped": dropped,
        "rejected": rejected,
        "put_lag_ms": fr.put_lag_ms,
        "service_cpu_s": fr.service_cpu_s,
        "cpu_wall_s": fr.cpu_wall_s,
        "crosscheck_checks": sum(int(getattr(st, "crosscheck_checks", 0) or 0) for st in fr.statuses if st is not None),
        "crosscheck_verdicts": sorted({st.crosscheck_verdict for st in fr.statuses
                                       if st is not None and getattr(st, "crosscheck_verdict", None)}),
    }
    out["held"] = held(out)
    return out


def run(args: argparse.Namespace) -> int:
    if args.duration <= 0 or args.particles < 1 or args.repeat < 1 or args.shards < 1:
        raise ValueError("--duration must be > 0, --particles >= 1, --repeat >= 1 and --shards >= 1")
    res = main(args)
    print_report(res)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2, default=str))
    ok = not any(r["errors"] for r in res.get("realtime") or [])
    return 0 if ok else 1
