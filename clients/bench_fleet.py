"""The real-time fleet load of ``sofastslam bench-service --robots N`` (docs/live-performance.md).

One process, one Zenoh session, one publishing thread: the N robots' streams are encoded before
the clock starts and merged into one schedule by due time (robot ``i`` starts ``i / N`` of a
control period after robot 0, so the fleet's messages are spread like independent robots').
The thread sleeps until each message is due and puts it (``BLOCK`` congestion control, as
robots publish). With ``batch`` > 1 (the default) a robot's messages due at the same time (a
control period's control, truth pose and observation epoch) go in one pre-encoded
:class:`~service.messages_batch.Batch` sample, as ``clients/publish.py`` sends them; ``batch=1``
puts every message alone. Poses are read from ``sofastslam/slam/<id>/poses`` (every pose of a
worker pass, docs/messages.md). The generator's own lateness is measured too: a run where the generator fell
behind its schedule did not test real time, and says so.

A run *held* real time when every message was processed (none dropped or rejected, none
pending after the stream), p99 of observation put -> pose arrival < ``p99_target_ms``, and the
generator's p99 lateness < ``p99_target_ms``.
"""

from __future__ import annotations

import heapq
import json
import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from service.messages import TrueMap

log = logging.getLogger(__name__)

__all__ = ["FleetResult", "LatencyProbe", "run_fleet", "held", "fleet_sizes", "warmup_ids", "SCENARIOS"]

#: p99 latency (ms) below which a fleet counts as held at real time (issue 17)
P99_TARGET_MS = 50.0
SCENARIOS = 10  #: distinct simulated worlds of a fleet run (robot i streams world i mod 10 with its own filter seed)


def fleet_sizes(text: str) -> list[int]:
    """``--robots N[,N...]``: positive integers separated by commas (an argparse type)."""
    import argparse

    try:
        out = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        out = []
    if not out or any(v < 1 for v in out):
        raise argparse.ArgumentTypeError(f"--robots {text!r}: expected positive integers separated by commas, e.g. 10,20")
    return out


def warmup_ids(shards: int) -> list[str]:
    """``warmup`` alone for one process; else one id per shard (the first ``warmup<j>`` hashing to it)."""
    if shards <= 1:
        return ["warmup"]
    from service.fleet_keys import shard_of

    found: dict[int, str] = {}
    j = 0
    while len(found) < shards:
        found.setdefault(shard_of(f"warmup{j}", shards), f"warmup{j}")
        j += 1
    return [found[k] for k in range(shards)]


class LatencyProbe:
    """put time of each observation epoch -> arrival time of its pose (same process, perf_counter)."""

    def __init__(self) -> None:
        self.put: dict[tuple[str, int], float] = {}
        self.got: dict[tuple[str, int], float] = {}
        self._lock = threading.Lock()

    def hook(self, robot_id: str) -> Any:
        """An ``on_put`` hook for :func:`clients.publish.publish_messages` of ``robot_id``."""

        def on_put(ch: str, msg: Any, t: float) -> None:
            if ch == "observations":
                with self._lock:
                    self.put[(robot_id, int(msg.seq))] = t

        return on_put

    #: the key expression :meth:`on_pose` reads (every pose, a PoseBatch per pass of a session's worker)
    KEY = "sofastslam/slam/*/poses"

    def on_pose(self, sample: Any) -> None:
        """A ``.../poses`` sample (a PoseBatch) or a ``.../pose`` one (a PoseEstimate)."""
        t = time.perf_counter()
        payload = sample.payload.to_bytes()
        if b'"trigger":"observations"' not in payload:  # the session's compact JSON; skip control poses unparsed
            return
        try:
            d = json.loads(payload)
        except ValueError:
            return
        poses = d.get("poses", [d]) if isinstance(d, dict) else []
        with self._lock:
            for p in poses:
                if p.get("trigger") == "observations":
                    self.got.setdefault((p["robot_id"], int(p["trigger_seq"])), t)

    def p99_by_window_ms(self, prefix: str, windows: int = 10) -> list[float | None]:
        """p99 latency (ms) of the epochs put in each of ``windows`` equal spans of the run (by put
        time; None: no epoch with a pose in that span): shows whether a long run degrades."""
        with self._lock:
            rows = [(self.put[k], (self.got[k] - self.put[k]) * 1e3)
                    for k in self.put if k[0].startswith(prefix) and k in self.got]
        if not rows:
            return []
        t = np.fromiter((r[0] for r in rows), float, len(rows))
        lat = np.fromiter((r[1] for r in rows), float, len(rows))
        span = max(float(t.max() - t.min()), 1e-9)
        idx = np.minimum(((t - t.min()) / span * windows).astype(int), windows - 1)
        return [float(np.percentile(lat[idx == w], 99)) if np.any(idx == w) else None for w in range(windows)]

    def latencies_ms(self, prefix: str) -> tuple[list[float], int]:
        """Latencies of the robots whose id starts with ``prefix``, and the count without a pose."""
        with self._lock:
            keys = [k for k in self.put if k[0].startswith(prefix)]
            return [(self.got[k] - self.put[k]) * 1e3 for k in keys if k in self.got], sum(k not in self.got for k in keys)


@dataclass
class FleetResult:
    robots: int
    messages: int
    wall_s: float
    put_lag_ms: dict[str, float]  # the generator's lateness against its schedule
    service_cpu_s: float | None  # service process and its children (the MCAP writer) over cpu_wall_s
    cpu_wall_s: float  # from the first put until every robot's status was read (the backlog included)
    statuses: list[Any]  # SessionStatus per robot after the stream (None: no answer)
    errors: list[str]


PHASES = ("epoch", "control")


def add_phase_argument(p: Any) -> None:
    """``--phase epoch|control`` of the fleet benchmarks (see :func:`phase_spread`)."""
    p.add_argument("--phase", choices=PHASES, default="epoch",
                   help="robot i of N starts i/N of an observation period after the first (epoch: the robots' "
                        "observation epochs spread as independent robots'), or of a control period (control: "
                        "every robot's epoch in the same 25 ms, the worst case; docs/live-performance.md "
                        "'Phases'; default %(default)s)")


def phase_spread(seq: Any, phase: str) -> float:
    """The interval (s) over which :func:`run_fleet` spreads the robots' starts for ``--phase``: the median
    observation period of ``seq`` (epoch) or its median control period (control)."""
    if phase not in PHASES:
        raise ValueError(f"phase {phase!r}: expected one of {PHASES}")
    stamps = seq.epoch_stamps_ns if phase == "epoch" else seq.control_stamps_ns[:100]
    return float(np.median(np.diff(stamps))) * 1e-9


def held(r: dict[str, Any], p99_target_ms: float = P99_TARGET_MS) -> bool:
    """True when the fleet run ``r`` (:func:`summary` of a :class:`FleetResult`) held real time."""
    lat = r["latency_ms"]
    return (
        not r["errors"] and r["all_processed"] and not r["dropped"] and not r["rejected"]
        and r["poses_missing"] == 0 and lat.get("n", 0) > 0 and lat["p99"] < p99_target_ms
        and r["put_lag_ms"].get("p99", float("inf")) < p99_target_ms
    )


def run_fleet(
    zs: Any,
    streams: list[tuple[str, list[Any]]],
    *,
    rate: float,
    control_period_s: float,
    on_put: Callable[[str, str, Any, float], None],
    cpu_of_service: Callable[[], float | None],
    wait_timeout: float = 120.0,
    batch: int = 64,
    spread_s: float | None = None,
) -> FleetResult:
    """Publish every robot's stream (``(robot_id, [RunConfig, data...])``) at ``rate`` x real time
    from this thread; ``on_put(robot_id, channel, msg, perf_counter_time)`` after each put (for a
    batch, per member). ``batch``: at most this many messages due together in one sample (1: single).
    Robot ``i`` of ``n`` starts ``i / n`` of ``spread_s`` (default: one control period) after the first:
    with one control period the robots' observation epochs all fall within that period (their worlds
    observe at the same control indices); with the observation period they are spread over it, as
    independent robots' are (docs/live-performance.md, "Phases")."""
    import zenoh

    from clients.publish import KEY_PREFIX, _send_config, _wait_connected, _wait_handled, channel_of, query_status
    from service.messages_batch import batch_payload

    n = len(streams)
    pubs: dict[tuple[str, str], Any] = {}
    errors: list[str] = []
    try:
        for rid, _msgs in streams:
            for ch in ("config", "control", "observations", "truth", "truth/map", "batch"):
                pubs[(rid, ch)] = zs.declare_publisher(
                    f"{KEY_PREFIX}/robots/{rid}/{ch}",
                    congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE,
                )
        _wait_connected(zs, 10.0)
        # the schedule: (due offset s, robot index, order, publisher, payload, [(msg, channel)]), encoded now
        schedule: list[list[tuple[float, int, int, Any, bytes, list[tuple[Any, str]]]]] = []
        for i, (rid, msgs) in enumerate(streams):
            _send_config(zs, pubs[(rid, "config")], msgs[0], rid, 30.0)
            t0 = msgs[1].stamp_ns
            shift = i * (control_period_s if spread_s is None else spread_s) / max(1, n)
            groups: list[tuple[float, list[Any]]] = []  # messages due together (batch > 1), in stream order
            for m in msgs[1:]:
                due = (getattr(m, "stamp_ns", t0) - t0) * 1e-9 / rate + shift
                alone = batch == 1 or isinstance(m, TrueMap)
                if groups and not alone and groups[-1][0] == due and len(groups[-1][1]) < batch \
                        and not isinstance(groups[-1][1][0], TrueMap):
                    groups[-1][1].append(m)
                else:
                    groups.append((due, [m]))
            rows = []
            for k, (due, ms) in enumerate(groups):
                if len(ms) == 1:
                    ch = channel_of(ms[0])
                    rows.append((due, i, k, pubs[(rid, ch)], ms[0].to_json(), [(ms[0], ch)]))
                else:
                    rows.append((due, i, k, pubs[(rid, "batch")], batch_payload([(m, m.to_json()) for m in ms]),
                                 [(m, channel_of(m)) for m in ms]))
            schedule.append(rows)
        lags: list[float] = []
        sent = [0] * n
        samples = [0] * n
        cpu0, cpu_t0 = cpu_of_service(), time.perf_counter()
        start = cpu_t0 + 0.2
        for due, i, _k, pub, payload, members in heapq.merge(*schedule, key=lambda r: (r[0], r[1], r[2])):
            t = start + due
            now = time.perf_counter()
            if t > now:
                time.sleep(t - now)
                now = time.perf_counter()
            pub.put(payload)
            done = time.perf_counter()
            lags.append((now - t) * 1e3)
            for msg, ch in members:
                on_put(streams[i][0], ch, msg, done)
            sent[i] += len(members)
            samples[i] += 1
        wall = time.perf_counter() - start
        statuses = []
        deadline = time.monotonic() + wait_timeout  # one deadline for the fleet, not one per robot
        for i, (rid, _msgs) in enumerate(streams):
            left = deadline - time.monotonic()
            try:
                if left <= 0:  # past the fleet's deadline: one look at each remaining robot
                    st = query_status(zs, rid, timeout=2.0)
                    if st is None or st.pending or (st.received < sent[i] and st.samples_received < samples[i]):
                        got = "no answer" if st is None else f"received {st.received}, pending {st.pending}"
                        raise RuntimeError(f"not all {sent[i]} messages handled by the fleet's deadline ({got})")
                    statuses.append(st)
                else:
                    statuses.append(_wait_handled(zs, rid, sent[i], left, samples[i]))
            except Exception as exc:  # noqa: BLE001 - reported, the other robots still count
                errors.append(f"{rid}: {exc}")
                statuses.append(query_status(zs, rid, timeout=2.0))
        cpu1, cpu_wall = cpu_of_service(), time.perf_counter() - cpu_t0
        lost = sum(max(0, sent[i] - st.received) for i, st in enumerate(statuses) if st is not None)
        if lost:
            errors.insert(0, f"{lost} messages put but never received by the service (not counted as drops by it)")
    finally:
        for p in pubs.values():
            try:
                p.undeclare()
            except Exception:  # noqa: BLE001
                log.debug("undeclare publisher failed", exc_info=True)
    la = np.asarray(lags) if lags else np.zeros(1)
    return FleetResult(
        robots=n, messages=sum(sent), wall_s=wall,
        put_lag_ms={"median": float(np.median(la)), "p99": float(np.percentile(la, 99)), "max": float(la.max())},
        service_cpu_s=None if cpu0 is None or cpu1 is None else cpu1 - cpu0, cpu_wall_s=cpu_wall,
        statuses=statuses, errors=errors,
    )


def serve_main(argv: list[str] | None = None) -> int:
    """``python -m clients.bench_fleet --zenoh-listen EP --ready-file F [--data-dir D] [--crosscheck-every S]
    [--crosscheck-cpu C]``: the live side alone (as ``python -m service.ingest``) with the live cross-check's
    options, for ``bench-service --crosscheck-every`` (docs/crosscheck-live.md)."""
    import argparse
    import signal
    from pathlib import Path

    from service.ingest import LiveService
    from service.options import SessionOptions
    from service.zenoh_config import make_config

    p = argparse.ArgumentParser(prog="python -m clients.bench_fleet", description="bench-service's live side")
    p.add_argument("--zenoh-listen", required=True)
    p.add_argument("--ready-file", required=True)
    p.add_argument("--data-dir", default=None)
    p.add_argument("--crosscheck-every", type=float, default=0.0)
    p.add_argument("--crosscheck-cpu", type=float, default=0.5)
    a = p.parse_args(argv)
    opts = SessionOptions(record=a.data_dir is not None, crosscheck_every_s=a.crosscheck_every,
                          crosscheck_cpu=a.crosscheck_cpu)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda _s, _f: stop.set())
    with LiveService(make_config(listen=[a.zenoh_listen]), a.data_dir, opts):
        Path(a.ready_file).write_text("ready\n")
        while not stop.wait(0.2):
            pass
    return 0


if __name__ == "__main__":
    import sys

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sys.exit(serve_main(sys.argv[1:]))
