"""The text ``sofastslam bench-service`` prints from its result dict (clients/cmd_bench_service.py; the figures'
meaning is in docs/live-performance.md, "Measuring")."""

from __future__ import annotations

from typing import Any

__all__ = ["print_report"]


def print_report(res: dict[str, Any]) -> None:
    """Print the fast test, each real-time fleet and the largest fleet that held, with the targets named."""
    nb = res.get("batch", 1)
    batching = "single messages" if nb == 1 else f"batches of up to {nb} messages"
    print(f"bench-service: {res['estimator']}, {res['particles']} particles, truth {'on' if res['truth'] else 'off'}, "
          f"{batching}; "
          f"service {res['service']}; live cross-check "
          + (f"every {res['crosscheck_every_s']:g} s, cpu {res['crosscheck_cpu']:g}" if res.get("crosscheck_every_s") else "off"))
    f = res.get("fast")
    if f:
        lat = f["latency_ms"]
        print(f"  1 robot as fast as possible: {f['messages']} messages in {f['live_wall_s']:.2f} s = "
              f"{f['live_messages_per_s']:.0f} msg/s ({f['live_updates_per_s']:.0f} updates/s); offline run "
              f"{f['offline_wall_s']:.2f} s ({f['offline_updates_per_s']:.0f} updates/s): "
              f"{100 * f['speed_ratio']:.0f} % of offline speed (target >= 80 %), best times of {f['repeats']}")
        if f.get("service_cpu_s"):
            print(f"    CPU: service process {f['service_cpu_s']:.2f} s vs offline run {f['offline_cpu_s']:.2f} s "
                  f"({100 * f['offline_cpu_s'] / f['service_cpu_s']:.0f} %; the MCAP writer runs in its own process)")
        if f.get("total_cpu_s") is not None:
            print(f"    CPU of the live run: service {f['service_cpu_s']:.2f} s + MCAP writer {f['writer_cpu_s']:.2f} s + "
                  f"this client {f['client_cpu_s']:.2f} s = {f['total_cpu_s']:.2f} s on {f['cores']} cores: "
                  f"at best {100 * f['cpu_bound_speed_ratio']:.0f} % of offline speed on this machine with this work")
        if f.get("service_cpu_s") and f.get("writer_cpu_s") is not None and f.get("offline_cpu_s"):
            svc = f["service_cpu_s"] + f["writer_cpu_s"]
            print(f"    service processes' CPU / offline CPU: ({f['service_cpu_s']:.2f} + {f['writer_cpu_s']:.2f}) s / "
                  f"{f['offline_cpu_s']:.2f} s = {svc / f['offline_cpu_s']:.2f}x (target <= 1.5x)")
        if not f.get("lossless", True):
            print("    WARNING: some messages were dropped or rejected; the speed figures are not comparable")
        if lat.get("n"):
            print(f"    observation put -> pose (queueing under saturation): median {lat['median']:.1f} ms, "
                  f"p99 {lat['p99']:.1f} ms")
    for r in res.get("realtime") or []:
        lat, lag = r["latency_ms"], r["put_lag_ms"]
        phase = {"epoch": ", observation epochs spread (--phase epoch)",
                 "control": ", every robot's epoch in one control period (--phase control)"}.get(res.get("phase", ""), "")
        print(f"  {r['robots']} robots at {r.get('rate', 1.0):g}x real time for {r['duration_s']:.0f} s{phase}: {r['messages']} messages, "
              f"{r['messages_per_s']:.0f} msg/s from one publishing thread: {'HELD' if r['held'] else 'not held'}")
        if lat.get("n"):
            print(f"    observation put -> pose on zenoh: p50 {lat['median']:.2f} ms, p99 {lat['p99']:.2f} ms, "
                  f"max {lat['max']:.1f} ms over {lat['n']} epochs (target p99 < 50 ms); poses missing {r['poses_missing']}")
        tenths = r.get("p99_by_tenth_ms") or []
        if tenths:
            print("    p99 by tenth of the run (ms): " + " ".join("-" if v is None else f"{v:.0f}" for v in tenths))
        if lag:
            print(f"    publisher lateness: p50 {lag['median']:.2f} ms, p99 {lag['p99']:.2f} ms, max {lag['max']:.1f} ms")
        cpu = r.get("service_cpu_s")
        print(f"    drops {sum(r['dropped'].values())} {r['dropped'] or ''}, rejects {sum(r['rejected'].values())}, "
              f"all processed {r['all_processed']}; service CPU (with its writer) "
              + ("n/a" if cpu is None else f"{cpu:.2f} s = {cpu / r['cpu_wall_s']:.2f} cores over {r['cpu_wall_s']:.1f} s "
                 "(the stream and its backlog)"))
        kinds = r.get("service_cpu_by_kind")
        if kinds and r["cpu_wall_s"] > 0:
            print("    service CPU by process kind: " + ", ".join(
                f"{k} {v:.2f} s = {v / r['cpu_wall_s']:.2f} cores" for k, v in sorted(kinds.items())))
        if res.get("crosscheck_every_s"):
            print(f"    cross-checks run {r.get('crosscheck_checks', 0)}, verdicts {r.get('crosscheck_verdicts') or '-'}")
        if r["errors"]:
            print(f"    errors: {r['errors'][:5]}")
    if "largest_held" in res:
        print(f"  largest fleet that held at real time (0 drops, p99 < 50 ms): {res['largest_held']} robots "
              f"of {[r['robots'] for r in res['realtime']]} tried")
