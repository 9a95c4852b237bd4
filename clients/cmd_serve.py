"""``sofastslam serve``: the live service in one process (embedded Zenoh peer + REST API + job workers).

Every flag's default is also an environment variable (listed in ``--help``). ``--demo``
also starts a simulated robot ``sim`` that streams the paper's world over the service's
own Zenoh session at ``--demo-rate`` times real time (4 by default), round after round
with a new seed each time, so ``/v1/robots/sim/pose`` shows live estimates within seconds.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the service stack is imported when `serve` runs, not for every CLI command
    from service.api import ServiceConfig, Services

log = logging.getLogger(__name__)

DEMO_ROBOT = "sim"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"  # service.zenoh_config.DEFAULT_ENDPOINT (checked by the tests)


def _env(name: str, default: str | None) -> str | None:
    return os.environ.get(name, default)


def _env_list(name: str, default: list[str], sep: str = ",") -> list[str]:
    raw = os.environ.get(name)
    if raw is None:
        return default
    return [x.strip() for x in raw.split(sep) if x.strip()]


def _env_bool(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes", "on")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="run the live service: Zenoh ingest, online SLAM, recordings, REST API, evaluation jobs",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--http", default=_env("SOFASTSLAM_HTTP", "127.0.0.1:8000"),
                   help="HTTP HOST:PORT ($SOFASTSLAM_HTTP, default %(default)s); beyond loopback needs --token")
    p.add_argument("--data-dir", type=Path, default=Path(_env("SOFASTSLAM_DATA_DIR", "sofastslam-data")),
                   help="recordings, jobs database, evaluation results ($SOFASTSLAM_DATA_DIR, default %(default)s)")
    p.add_argument("--token", default=_env("SOFASTSLAM_TOKEN", None),
                   help="bearer token required by every mutating route ($SOFASTSLAM_TOKEN; prefer the variable)")
    p.add_argument("--max-jobs", type=int, default=int(_env("SOFASTSLAM_MAX_JOBS", "1")),
                   help="evaluations run at once, each in a worker process ($SOFASTSLAM_MAX_JOBS, default %(default)s)")
    p.add_argument("--max-upload-mb", type=float, default=float(_env("SOFASTSLAM_MAX_UPLOAD_MB", "256")),
                   help="largest accepted upload in MiB ($SOFASTSLAM_MAX_UPLOAD_MB, default %(default)s)")
    p.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT",
                   help=f"zenoh listen endpoint, repeatable; 'none' to listen nowhere "
                        f"($SOFASTSLAM_ZENOH_LISTEN, comma-separated; default {DEFAULT_ENDPOINT})")
    p.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
                   help="zenoh endpoint to connect to, repeatable ($SOFASTSLAM_ZENOH_CONNECT, comma-separated)")
    p.add_argument("--zenoh-config", type=Path, default=_env("SOFASTSLAM_ZENOH_CONFIG", None),
                   help="zenoh JSON5 config file as the base ($SOFASTSLAM_ZENOH_CONFIG)")
    p.add_argument("--cfg", action="append", default=None, metavar="KEY:JSON5",
                   help="zenoh config override, repeatable, applied last ($SOFASTSLAM_ZENOH_CFG, ';'-separated)")
    p.add_argument("--demo", action="store_true", default=_env_bool("SOFASTSLAM_DEMO"),
                   help=f"also stream a simulated robot '{DEMO_ROBOT}' (the paper's world) ($SOFASTSLAM_DEMO=1)")
    p.add_argument("--demo-rate", type=float, default=float(_env("SOFASTSLAM_DEMO_RATE", "4")),
                   help="demo speed, times real time ($SOFASTSLAM_DEMO_RATE, default %(default)s)")
    p.add_argument("--log-level", default=_env("SOFASTSLAM_LOG_LEVEL", "info"),
                   choices=["debug", "info", "warning", "error"], help="($SOFASTSLAM_LOG_LEVEL, default %(default)s)")
    p.set_defaults(func=run)


def config_from_args(args: argparse.Namespace) -> ServiceConfig:
    from service.api import ServiceConfig
    from service.app import parse_host_port

    host, port = parse_host_port(args.http)
    listen = args.zenoh_listen if args.zenoh_listen is not None else _env_list("SOFASTSLAM_ZENOH_LISTEN", [DEFAULT_ENDPOINT])
    listen = [e for e in listen if e.lower() != "none"]
    connect = args.zenoh_connect if args.zenoh_connect is not None else _env_list("SOFASTSLAM_ZENOH_CONNECT", [])
    cfg = args.cfg if args.cfg is not None else _env_list("SOFASTSLAM_ZENOH_CFG", [], sep=";")
    if args.max_jobs < 1:
        raise ValueError(f"--max-jobs: expected at least 1, got {args.max_jobs}")
    if args.max_upload_mb <= 0:
        raise ValueError(f"--max-upload-mb: expected a positive size, got {args.max_upload_mb}")
    if args.demo and args.demo_rate <= 0:
        raise ValueError(f"--demo-rate: expected a positive factor, got {args.demo_rate}")
    return ServiceConfig(
        data_dir=args.data_dir,
        http_host=host,
        http_port=port,
        token=args.token or None,
        max_jobs=args.max_jobs,
        max_upload_bytes=int(args.max_upload_mb * 1024 * 1024),
        zenoh_listen=tuple(listen),
        zenoh_connect=tuple(connect),
        zenoh_config_file=args.zenoh_config,
        zenoh_overrides=tuple(cfg),
    )


class DemoRobot:
    """A thread streaming simulated rounds of the paper's world over the service's Zenoh session."""

    def __init__(self, services: Services, rate: float, robot_id: str = DEMO_ROBOT) -> None:
        self._services = services
        self._rate = rate
        self._robot = robot_id
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="demo-robot", daemon=True)

    def _messages(self, seed: int) -> Iterator[Any]:
        from clients.simulator import SimConfig, simulate
        from service.mcaplog import messages_from_sequence

        run_config, seq = simulate(SimConfig(robot_id=self._robot, seed=seed))
        for msg in messages_from_sequence(run_config, seq):
            if self._stop.is_set():
                return
            yield msg

    def _run(self) -> None:
        from clients.publish import publish_messages

        seed = 0
        while not self._stop.is_set():
            log.info("demo: robot %r round with seed %d at %.3g x real time", self._robot, seed, self._rate)
            try:
                publish_messages(self._services.live.zenoh, self._robot, self._messages(seed), rate=self._rate)
            except Exception:  # noqa: BLE001 - the demo must not take the service down
                if self._stop.is_set():
                    return
                log.exception("demo robot failed; retrying in 5 s")
                self._stop.wait(5.0)
            seed += 1

    def __enter__(self) -> "DemoRobot":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=15.0)
        if self._thread.is_alive():
            log.warning("demo robot thread did not stop within 15 s")


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    logging.getLogger("service").setLevel(getattr(logging, args.log_level.upper()))
    logging.getLogger("clients").setLevel(getattr(logging, args.log_level.upper()))
    extras = []
    if args.demo:
        rate = args.demo_rate
        extras.append(lambda services: DemoRobot(services, rate))
    return main(config, extras=extras, log_level=args.log_level)


def main(config: ServiceConfig, *, extras: list[Any] | None = None, log_level: str = "info") -> int:
    """Serve until SIGTERM/SIGINT."""
    from service.app import serve

    with contextlib.suppress(KeyboardInterrupt):
        return serve(config, extras=extras or (), log_level=log_level)
    return 130
