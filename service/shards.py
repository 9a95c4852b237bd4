"""A service whose robots' sessions run in K shard processes (``serve --shards K``, ``python -m
service.ingest --shards K``; docs/fleet.md "Shards").

Why: one process's GIL runs every session's Python (the worker pool, the ingest's Zenoh callbacks);
K processes have K interpreters. The shards reuse the fleet machinery (service/fleet*.py):

- the parent's Zenoh session is a **router** on the service's listen endpoints (robots connect
  there, in peer or client mode, as to a single-process service) plus one loopback endpoint the
  shards connect to;
- shard ``i`` (:mod:`service.shard_proc`, a child process) is a :class:`~service.ingest.LiveService`
  in Zenoh **client** mode with its own :class:`~service.manager.SessionManager`, ingest and MCAP
  writer process, and a :class:`~service.fleet.FleetMember` named ``<instance>-s<i>`` whose filter is
  its hash shard (:class:`~service.fleet_keys.ShardFilter`: robot ``id`` belongs to shard
  ``zlib.crc32(id.encode()) % K``). The filters are disjoint, so a claim never waits to settle;
  every shard hears every robot's messages and refuses the others' on its callback thread (cached
  route, counted ``other_shard``);
- in ``serve`` the parent keeps the REST API and the jobs; its own LiveService takes no robot
  (:class:`ShardParent`, a FleetMember with :class:`~service.fleet_keys.ShardParentFilter`) and reads
  every robot from its shard through the fleet's reads over Zenoh (service/api_robots.py);
  ``GET /v1/ingest`` is the sum over the shards (:meth:`ShardParent.ingest_totals`).

Start-up order (:class:`ShardSupervisor`): the parent finishes recordings a killed earlier run left
unfinished, then starts the K shards; each builds its manager (which scans the recordings directory)
with its ingest subscribed to nothing, reports ``managed``, and subscribes only when the parent says
``go`` once all K are managed, so no shard's scan ever sees another shard's live file. A shard that
dies is logged; its robots' tokens vanish and the fleet reports them orphaned, while the other
shards keep running. Stopping sends SIGTERM to every shard, which finishes its recordings.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from .fleet import FleetMember, default_instance_name
from .fleet_keys import ShardParentFilter, ingest_key
from .options import SessionOptions

__all__ = ["ShardSupervisor", "ShardParent", "sum_ingest", "run_router_with_shards", "shard_instance",
           "START_TIMEOUT_S", "STOP_TIMEOUT_S"]

log = logging.getLogger(__name__)

#: seconds the parent waits for every shard to build its manager, then to subscribe (a cold start imports numba)
START_TIMEOUT_S = 120.0
#: seconds the parent waits for the shards to finish their recordings and exit after SIGTERM
STOP_TIMEOUT_S = 30.0


def shard_instance(parent: str, index: int) -> str:
    """The fleet instance name of shard ``index`` of the parent instance ``parent``."""
    return f"{parent}-s{index}"


class ShardSupervisor:
    """Start, watch and stop the K shard processes of a sharded service (module docstring); a context manager.

    ``connect`` is the parent's loopback endpoint the shards connect to (without Zenoh authentication:
    ``serve --shards`` refuses it in this version, docs/fleet.md "Shards").
    """

    def __init__(self, connect: str, data_dir: str | Path | None, count: int, *,
                 options: SessionOptions = SessionOptions(), instance: str | None = None,
                 log_level: str = "warning") -> None:
        if count < 2:
            raise ValueError(f"--shards: a supervisor runs 2 or more shards, got {count}")
        self.connect = connect
        self.data_dir = None if data_dir is None else Path(data_dir)
        self.count = int(count)
        self.options = options
        self.instance = instance or default_instance_name()
        self.log_level = log_level
        self.procs: list[subprocess.Popen] = []
        self._dir: Path | None = None
        self._stop = threading.Event()
        self._monitor: threading.Thread | None = None
        self._reported: set[int] = set()

    @property
    def instances(self) -> list[str]:
        return [shard_instance(self.instance, i) for i in range(self.count)]

    # ------------------------------------------------------------------ life cycle
    def __enter__(self) -> "ShardSupervisor":
        try:
            self._start()
        except BaseException:
            self.close()
            raise
        return self

    def _start(self) -> None:
        if self.data_dir is not None and self.options.record:
            from .mcap_snapshot import finish_unfinished  # before any shard writes: no writer has files open

            rec = self.data_dir / "recordings"
            rec.mkdir(parents=True, exist_ok=True)
            done = finish_unfinished(rec)
            if done:
                log.info("shards: finished %d recording(s) left unfinished by an earlier run", len(done))
        self._dir = Path(tempfile.mkdtemp(prefix="sofastslam-shards-"))
        env = dict(os.environ)
        opts = json.dumps(dataclasses.asdict(self.options))
        for i, name in enumerate(self.instances):
            cmd = [sys.executable, "-m", "service.shard_proc", "--index", str(i), "--count", str(self.count),
                   "--connect", self.connect, "--instance", name, "--options", opts,
                   "--signal-dir", str(self._dir), "--log-level", self.log_level]
            if self.data_dir is not None:
                cmd += ["--data-dir", str(self.data_dir)]
            self.procs.append(subprocess.Popen(cmd, stdin=subprocess.PIPE, env=env))
        log.info("shards: started %d shard processes %s", self.count, [p.pid for p in self.procs])
        self._wait_for("managed")
        for p in self.procs:  # every manager is built: the shards may subscribe and record now
            assert p.stdin is not None
            p.stdin.write(b"go\n")
            p.stdin.flush()
        self._wait_for("ready")
        self._monitor = threading.Thread(target=self._watch, name="shard-monitor", daemon=True)
        self._monitor.start()
        log.info("shards: %d shards ready (instances %s)", self.count, self.instances)

    def _wait_for(self, stage: str) -> None:
        assert self._dir is not None
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            missing = [i for i in range(self.count) if not (self._dir / f"{i}.{stage}").exists()]
            if not missing:
                return
            for i in missing:
                code = self.procs[i].poll()
                if code is not None:
                    raise RuntimeError(f"shard {i} exited with code {code} before it was {stage} (see its log above)")
            if time.monotonic() > deadline:
                raise RuntimeError(f"shards {missing} not {stage} within {START_TIMEOUT_S:g} s")
            time.sleep(0.05)

    def _watch(self) -> None:
        while not self._stop.wait(0.5):
            for i, p in enumerate(self.procs):
                code = p.poll()
                if code is not None and i not in self._reported:
                    self._reported.add(i)
                    log.error("shard %d (pid %d, instance %s) exited with code %s; its robots are orphaned "
                              "(docs/fleet.md), the other shards keep running", i, p.pid, self.instances[i], code)

    def alive(self) -> list[bool]:
        """Per shard: is its process running."""
        return [p.poll() is None for p in self.procs]

    def close(self) -> None:
        """SIGTERM every shard (each finishes its recordings), wait up to STOP_TIMEOUT_S, then kill stragglers."""
        self._stop.set()
        for p in self.procs:
            if p.poll() is None:
                try:
                    p.send_signal(signal.SIGTERM)
                except OSError:
                    pass
        deadline = time.monotonic() + STOP_TIMEOUT_S
        for i, p in enumerate(self.procs):
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.error("shard %d (pid %d) did not stop within %.0f s of SIGTERM; killing it", i, p.pid, STOP_TIMEOUT_S)
                p.kill()
                p.wait(10)
            if p.stdin is not None:
                try:
                    p.stdin.close()
                except OSError:
                    pass
        if self._monitor is not None:
            self._monitor.join(2.0)
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
        log.info("shards: stopped (exit codes %s)", [p.returncode for p in self.procs])

    def __exit__(self, *exc: object) -> None:
        self.close()


def sum_ingest(answers: list[dict[str, Any]]) -> tuple[dict[str, int], dict[str, int]]:
    """The ingest counters and the accounting of a sharded service from its instances' ``ingest`` answers
    (``{"stats": ..., "accounting": ...}``, the parent's own included).

    Every shard hears every message and counts those of the other shards' robots ``other_shard``; the
    sum leaves them out of ``received``/``handled`` and the breakdown, so each message counts once and
    the accounting identity (docs/limits.md) holds for the sum as it does for each shard."""
    stats: dict[str, int] = {}
    acc: dict[str, int] = {}
    for a in answers:
        st, ac = dict(a.get("stats") or {}), dict(a.get("accounting") or {})
        foreign = int(st.pop("other_shard", 0))
        st["received"] = int(st.get("received", 0)) - foreign
        ac.pop("ingest:other_shard", None)
        ac["handled"] = int(ac.get("handled", 0)) - foreign
        for src, dst in ((st, stats), (ac, acc)):
            for k, v in src.items():
                dst[k] = dst.get(k, 0) + int(v)
    return stats, acc


class ShardParent(FleetMember):
    """The parent's fleet membership in a sharded ``serve``: takes no robot, reads them all from the shards."""

    def __init__(self, live: Any, supervisor: ShardSupervisor, **kw: Any) -> None:
        super().__init__(live, ShardParentFilter(supervisor.count), supervisor.instance, settle_s=0.0, **kw)
        self.supervisor = supervisor
        self._last: dict[str, dict[str, Any]] = {}  # shard -> its last ingest answer (kept when it dies)

    def ingest_totals(self) -> tuple[dict[str, int], dict[str, int]]:
        """``(Ingest.stats(), accounting)`` summed over the parent and every shard (:func:`sum_ingest`); a shard
        that does not answer (dead) counts with its last answer."""
        import zenoh

        mine = set(self.supervisor.instances)
        replies = self._zs.get(ingest_key("*"), target=zenoh.QueryTarget.ALL,
                               consolidation=zenoh.ConsolidationMode.NONE, timeout=self.query_timeout_s)
        for reply in replies:  # one query to every shard at once
            if reply.ok is None:
                continue
            try:
                answer = json.loads(reply.ok.payload.to_bytes())
            except ValueError:
                log.warning("shards: %s sent an ingest answer that is not JSON", reply.ok.key_expr)
                continue
            if isinstance(answer, dict) and answer.get("instance") in mine:
                self._last[answer["instance"]] = answer
        own = {"stats": self.live.ingest.stats(), "accounting": self.live.accounting()}
        return sum_ingest([own, *self._last.values()])


def run_router_with_shards(listen: list[str], data_dir: str | Path | None, count: int, *, options: SessionOptions,
                           stop: threading.Event, ready_file: str | None = None,
                           zenoh_config_file: str | None = None, overrides: list[str] = ()) -> int:  # type: ignore[assignment]
    """``python -m service.ingest --shards K``: this process a Zenoh router on ``listen`` (and a loopback
    endpoint for the shards), the sessions in ``count`` shards, until ``stop`` is set."""
    import zenoh

    from .zenoh_config import free_endpoint, make_config

    inner = free_endpoint()
    cfg = make_config(listen=[*listen, inner], config_file=zenoh_config_file,
                      overrides=['mode:"router"', *overrides])
    zs = zenoh.open(cfg)
    try:
        level = logging.getLevelName(logging.getLogger().getEffectiveLevel()).lower()
        with ShardSupervisor(inner, data_dir, count, options=options, log_level=level) as sup:
            log.info("live service: router on %s, %d shards %s", listen, count, sup.instances)
            if ready_file:
                Path(ready_file).write_text("ready\n")
            while not stop.wait(0.2):
                pass
            log.info("live service stopping (%d shards)", count)
    finally:
        zs.close()
    return 0
