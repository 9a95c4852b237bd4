"""Benchmark of the live dashboard in the system's headless Chromium: first paint and update rate with N
simulated robots (default 10) streaming the paper's world at real time into a ``sofastslam serve``
subprocess, and the service's CPU use with and without the page open (docs/dashboard.md).

    .venv/bin/python tests/bench_dashboard.py [--robots 10] [--seconds 20] [--rate 1]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _dashboard_browser import (  # noqa: E402
    chromium_page,
    chromium_path,
    cpu_seconds,
    paint_and_rate,
    running_service,
    streaming_robots,
)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=20.0, help="measurement window (s)")
    ap.add_argument("--rate", type=float, default=1.0, help="times real time each robot streams at")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    browser = chromium_path()
    if browser is None:
        print("no Chromium found (apt-get install -y chromium)", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as d, running_service(Path(d)) as (url, endpoint, _log, proc):
        with streaming_robots(endpoint, args.robots, rate=args.rate) as ids:
            time.sleep(5.0)  # every session started and warmed up
            c0, t0 = cpu_seconds(proc.pid), time.monotonic()
            time.sleep(args.seconds)
            idle_cpu = (cpu_seconds(proc.pid) - c0) / (time.monotonic() - t0)
            with chromium_page(browser) as page:
                fig = paint_and_rate(page, url, ids, args.seconds)
                c0, t0 = cpu_seconds(proc.pid), time.monotonic()
                page.wait_for_timeout(args.seconds * 1000)
                fig["service_cpu_cores_page_open"] = (cpu_seconds(proc.pid) - c0) / (time.monotonic() - t0)
                fig["page_js_heap_mb"] = page.evaluate("() => performance.memory ? performance.memory.usedJSHeapSize / 1e6 : NaN")
            fig["service_cpu_cores_no_page"] = idle_cpu
    fig = {"robots": args.robots, "rate": args.rate, **fig}
    if args.json:
        print(json.dumps(fig, indent=2))
    else:
        for k, v in fig.items():
            print(f"{k:32s} {v:.4g}" if isinstance(v, float) else f"{k:32s} {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
