"""``sofastslam bench-fleet --instances K --robots N --rate 1``: a fleet of K service instances behind
a Zenoh router, loaded with N robots at real time (docs/fleet.md).

Starts, on loopback, ``sofastslam router`` and K ``serve --robots`` instances (``python -m
clients.cli serve --robots``, each a whole service: REST, jobs, recording to a temporary data dir), every
Zenoh session a client of the router. Instance ``k`` takes the robots ``b<k>-*``; robot ``i`` of a
fleet of N is ``b<i mod K>-n<N>-<i>``. One load generator in this process (the pre-encoded, merged
schedule of clients/bench_fleet.py, one publishing thread) streams seeded scenarios; every pose
goes back through the router to this process, which measures observation put -> pose arrival.

Printed per N (``--robots 10,20,40`` tries each): drops and rejects per robot, p50/p99 latency
(all robots and per instance), the generator's lateness, each instance's CPU (its process and its
MCAP writer), and the largest N that held: 0 drops, every message processed, p99 < 50 ms.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from clients.bench_fleet import SCENARIOS, add_phase_argument, fleet_sizes, phase_spread
from service.zenoh_drain import DrainedSubscriber

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench-fleet", help="benchmark K service instances behind a Zenoh router with N robots at real time")
    p.add_argument("--instances", type=int, default=2, help="service instances (default %(default)s)")
    p.add_argument("--robots", type=fleet_sizes, default=[10], help="comma-separated fleet sizes to try (default 10)")
    p.add_argument("--rate", type=float, default=1.0, help="x real time (default %(default)s)")
    p.add_argument("--duration", type=float, default=20.0, help="seconds of data per robot (default %(default)s)")
    p.add_argument("--particles", type=int, default=100, help="particles (default %(default)s)")
    p.add_argument("--estimator", default="sofastslam", help="estimator (default %(default)s)")
    p.add_argument("--no-truth", action="store_true", help="do not stream the truth channels")
    add_phase_argument(p)
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")
    p.set_defaults(func=run)


# ---------------------------------------------------------------------- processes
def _spawn(args: list[str], log_path: Path) -> subprocess.Popen:
    with open(log_path, "wb") as f:
        return subprocess.Popen([sys.executable, *args], stdout=f, stderr=subprocess.STDOUT, env=dict(os.environ))


def _wait(what: str, ok: Any, proc: subprocess.Popen, log_path: Path, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not ok():
        if proc.poll() is not None:
            raise RuntimeError(f"{what} exited with {proc.returncode}; see {log_path}: {log_path.read_text()[-500:]}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"{what} did not start within {timeout:.0f} s; see {log_path}")
        time.sleep(0.1)


def _healthy(url: str) -> bool:
    import urllib.error
    import urllib.request

    try:
        with urllib.request.urlopen(f"{url}/healthz", timeout=2.0) as r:
            return r.status == 200
    except (urllib.error.URLError, OSError):
        return False


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(10)


def _cpu(pid: int) -> float:
    from clients.bench_procs import child_pids, proc_cpu_s

    return float(sum(v for v in (proc_cpu_s(q) for q in [pid, *child_pids(pid)]) if v is not None))


# ---------------------------------------------------------------------- one fleet size
def _messages(cfg: Any, seq: Any, robot_id: str, truth: bool, duration_s: float) -> list[Any]:
    from service.mcaplog import messages_from_sequence

    limit = seq.start_stamp_ns + int(duration_s * 1e9)
    return [m for m in messages_from_sequence(cfg.model_copy(update={"robot_id": robot_id}), seq, include_truth=truth)
            if getattr(m, "stamp_ns", 0) <= limit]


def _lat(values: list[float]) -> dict[str, float]:
    if not values:
        return {"n": 0}
    a = np.asarray(values)
    return {"n": len(values), "median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def _fleet_run(zs: Any, probe: Any, scen: list[Any], args: argparse.Namespace, n: int, pids: list[int]) -> dict[str, Any]:
    from clients.bench_fleet import held, run_fleet

    k = len(pids)
    streams = []
    for i in range(n):
        cfg, seq = scen[i % len(scen)]
        cfg = cfg.model_copy(update={"estimator": args.estimator, "particles": args.particles, "seed": 100 + i})
        rid = f"b{i % k}-n{n}-{i:03d}"
        streams.append((rid, _messages(cfg, seq, rid, not args.no_truth, args.duration)))
    period = float(np.median(np.diff(scen[0][1].control_stamps_ns[:100]))) * 1e-9
    hooks = {rid: probe.hook(rid) for rid, _ in streams}
    snaps: list[list[float]] = []

    def cpu() -> float:
        snaps.append([_cpu(p) for p in pids])  # per instance, at the first put and after the backlog
        return sum(snaps[-1])

    fr = run_fleet(zs, streams, rate=args.rate, control_period_s=period,
                   on_put=lambda rid, ch, msg, t: hooks[rid](ch, msg, t), cpu_of_service=cpu,
                   wait_timeout=args.duration * 3 + 120, spread_s=phase_spread(scen[0][1], args.phase))
    time.sleep(0.2)
    per_robot: dict[str, dict[str, int]] = {}
    dropped: dict[str, int] = {}
    rejected: dict[str, int] = {}
    for (rid, _), st in zip(streams, fr.statuses):
        d = dict(getattr(st, "dropped", None) or {})
        r = dict(getattr(st, "rejected", None) or {})
        per_robot[rid] = {"dropped": sum(d.values()), "rejected": sum(r.values()), "answered": st is not None}
        for src, dst in ((d, dropped), (r, rejected)):
            for key, v in src.items():
                dst[key] = dst.get(key, 0) + int(v)
    per_instance = []
    for j, pid in enumerate(pids):
        li, mi = probe.latencies_ms(f"b{j}-n{n}-")
        cpu_s = snaps[-1][j] - snaps[0][j] if len(snaps) >= 2 else None
        per_instance.append({"instance": f"bench-{j}", "robots": sum(1 for i in range(n) if i % k == j),
                             "latency_ms": _lat(li), "poses_missing": mi, "cpu_s": cpu_s,
                             "cores": None if cpu_s is None else cpu_s / fr.cpu_wall_s})
    all_lat = [v for j in range(k) for v in probe.latencies_ms(f"b{j}-n{n}-")[0]]
    out = {
        "robots": n, "instances": k, "rate": args.rate, "duration_s": args.duration, "messages": fr.messages,
        "wall_s": fr.wall_s, "errors": fr.errors, "latency_ms": _lat(all_lat),
        "poses_missing": sum(x["poses_missing"] for x in per_instance),
        "all_processed": all(st is not None and st.pending == 0 for st in fr.statuses),
        "dropped": dropped, "rejected": rejected, "per_robot": per_robot, "per_instance": per_instance,
        "put_lag_ms": fr.put_lag_ms, "cpu_s": fr.service_cpu_s, "cpu_wall_s": fr.cpu_wall_s,
    }
    out["held"] = held(out)
    return out


def main(args: argparse.Namespace) -> dict[str, Any]:
    import zenoh

    from clients.bench_fleet import LatencyProbe
    from clients.publish import publish_messages
    from clients.simulator import SimConfig, simulate
    from service.zenoh_config import free_endpoint, free_port, make_config

    k = args.instances
    res: dict[str, Any] = {"instances": k, "estimator": args.estimator, "particles": args.particles,
                           "truth": not args.no_truth, "runs": []}
    with tempfile.TemporaryDirectory(prefix="sofastslam-bench-fleet-") as tmp:
        work = Path(tmp)
        ep = free_endpoint()
        procs: list[subprocess.Popen] = []
        try:
            ready = work / "router.ready"
            router = _spawn(["-m", "clients.cli", "router", "--listen", ep, "--ready-file", str(ready)], work / "router.log")
            procs.append(router)
            _wait("router", ready.exists, router, work / "router.log")
            urls = []
            for j in range(k):
                port = free_port()
                p = _spawn(["-m", "clients.cli", "serve", "--http", f"127.0.0.1:{port}", "--data-dir", str(work / f"i{j}"),
                            "--zenoh-connect", ep, "--robots", f"b{j}-*", "--instance", f"bench-{j}",
                            "--log-level", "warning"], work / f"i{j}.log")
                procs.append(p)
                urls.append(f"http://127.0.0.1:{port}")
            for j, url in enumerate(urls):
                _wait(f"instance bench-{j}", lambda u=url: _healthy(u), procs[1 + j], work / f"i{j}.log")
            pids = [p.pid for p in procs[1:]]
            res["topology"] = f"router {ep}; instances {urls}"
            with zenoh.open(make_config(connect=[ep], overrides=['mode:"client"'])) as zs:
                probe = LatencyProbe()
                sub = DrainedSubscriber(zs, probe.KEY, probe.on_pose, name="bench-probe")  # fewer GIL hand-overs
                try:
                    base, seq = simulate(SimConfig(seed=0, loops=1))
                    base = base.model_copy(update={"estimator": args.estimator, "particles": args.particles, "seed": 1})
                    for j in range(k):  # every instance compiles (numba cache) before the clock starts
                        publish_messages(zs, _messages(base, seq, f"b{j}-warmup", False, 3.0), rate=0, wait_timeout=300)
                    scen = [simulate(SimConfig(seed=10 + i, loops=1)) for i in range(min(max(args.robots), SCENARIOS))]
                    for n in args.robots:
                        try:
                            r = _fleet_run(zs, probe, scen, args, n, pids)
                        except Exception as exc:  # noqa: BLE001 - this N failed; the others still run
                            r = {"robots": n, "instances": k, "errors": [repr(exc)], "held": False}
                        res["runs"].append(r)
                        log.info("bench-fleet: %d robots: %s", n, {x: r.get(x) for x in ("held", "latency_ms", "dropped")})
                finally:
                    sub.undeclare()
        finally:
            _stop(procs)
    held_n = [r["robots"] for r in res["runs"] if r["held"]]
    res["largest_held"] = max(held_n) if held_n else 0
    return res


def _print(res: dict[str, Any]) -> None:
    print(f"bench-fleet: {res['instances']} instance(s) behind one router, {res['estimator']}, {res['particles']} particles, "
          f"truth {'on' if res['truth'] else 'off'}; {res.get('topology', '')}")
    for r in res["runs"]:
        if "latency_ms" not in r:
            print(f"  {r['robots']} robots: failed: {r['errors']}")
            continue
        lat, lag = r["latency_ms"], r["put_lag_ms"]
        print(f"  {r['robots']} robots at {r['rate']:g}x real time for {r['duration_s']:.0f} s: {r['messages']} messages: "
              f"{'HELD' if r['held'] else 'not held'}")
        if lat.get("n"):
            print(f"    observation put -> pose: p50 {lat['median']:.2f} ms, p99 {lat['p99']:.2f} ms, max {lat['max']:.1f} ms "
                  f"over {lat['n']} epochs; poses missing {r['poses_missing']}")
        print(f"    generator lateness: p50 {lag['median']:.2f} ms, p99 {lag['p99']:.2f} ms")
        bad = {rid: v for rid, v in r["per_robot"].items() if v["dropped"] or v["rejected"] or not v["answered"]}
        print(f"    per-robot drops: {'0 on every robot' if not bad else bad}; drops {r['dropped'] or 0}, "
              f"rejects {r['rejected'] or 0}, all processed {r['all_processed']}")
        for x in r["per_instance"]:
            li = x["latency_ms"]
            cpu = "n/a" if x["cpu_s"] is None else f"{x['cpu_s']:.1f} s = {x['cores']:.2f} cores"
            p99 = f"p50 {li['median']:.2f} / p99 {li['p99']:.2f} ms" if li.get("n") else "no latency"
            print(f"    {x['instance']}: {x['robots']} robots, {p99}, CPU (service + writer) {cpu} over {r['cpu_wall_s']:.1f} s")
        if r["errors"]:
            print(f"    errors: {r['errors'][:5]}")
    print(f"  largest fleet that held (0 drops, p99 < 50 ms): {res['largest_held']} robots of "
          f"{[r['robots'] for r in res['runs']]} tried")


def run(args: argparse.Namespace) -> int:
    if args.instances < 1 or args.duration <= 0 or args.particles < 1 or args.rate <= 0:
        raise ValueError("bench-fleet: expected --instances >= 1, --duration > 0, --particles >= 1 and --rate > 0")
    res = main(args)
    _print(res)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2, default=str))
    return 0 if all(not r.get("errors") for r in res["runs"]) else 1
