"""``sofastslam serve``: the live service in one process (embedded Zenoh peer + REST API + job workers).

Every flag's default is also an environment variable (listed in ``--help``). ``--demo``
also starts a simulated robot ``sim`` that streams the paper's world over the service's
own Zenoh session at ``--demo-rate`` times real time (4 by default), round after round
with a new seed each time, so ``/v1/robots/sim/pose`` shows live estimates within seconds.
Each round restarts the demo session and so starts a recording; only the newest
``--demo-keep`` (3) of them are kept. ``--keep-recordings N`` bounds every robot's recordings
the same way (default: keep all).

Resource limits (``--max-particles``, ``--max-sessions``, ``--queue-mb``, ...; docs/limits.md) and
Zenoh security (``--zenoh-auth``, ``--zenoh-publishers``, ``--zenoh-tls-*``, ``--insecure-zenoh``;
docs/security.md) are flags too, each with its ``SOFASTSLAM_*`` variable. ``--token`` also turns
on Zenoh user/password authentication (user ``sofastslam``, password = the token) unless
``--zenoh-auth`` names the users, and listening on Zenoh beyond loopback without authentication
is refused unless ``--insecure-zenoh``.

``--foxglove HOST:PORT`` (``SOFASTSLAM_FOXGLOVE``; default off; loopback only) also serves every
robot live to the Foxglove app (docs/foxglove-live.md).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from clients.serve_flags import (
    add_crosscheck_arguments,
    add_limit_arguments,
    add_security_arguments,
    add_worker_arguments,
    crosscheck_options_from_args,
    demo_security,
    session_options_from_args,
    worker_options_from_args,
    zenoh_security_from_args,
)
from clients.serve_fleet import add_fleet_arguments, fleet_extras_from_args, fleet_service_config
from clients.serve_jobs import add_jobs_arguments, jobs_backend_from_args
from clients.serve_shards import add_shards_arguments, shards_setup
from clients.serve_ros2 import add_ros2_arguments, ros2_extras_from_args

if TYPE_CHECKING:  # the service stack is imported when `serve` runs, not for every CLI command
    from service.api import ServiceConfig, Services
    from service.zenoh_security import ZenohSecurity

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
    p.add_argument("--demo-keep", type=int, default=int(_env("SOFASTSLAM_DEMO_KEEP", "3")),
                   help=f"recordings of the demo robot '{DEMO_ROBOT}' kept, newest first; it starts one per round "
                        "($SOFASTSLAM_DEMO_KEEP, default %(default)s; 0 keeps all)")
    p.add_argument("--keep-recordings", type=int, default=int(_env("SOFASTSLAM_KEEP_RECORDINGS", "0")),
                   help="recordings kept per robot, newest first, the live one included; older ones are deleted "
                        "when a session restarts ($SOFASTSLAM_KEEP_RECORDINGS, default %(default)s: keep all)")
    p.add_argument("--foxglove", default=_env("SOFASTSLAM_FOXGLOVE", None), metavar="HOST:PORT",
                   help="also serve every robot live to the Foxglove app over a Foxglove WebSocket, e.g. "
                        "127.0.0.1:8765; loopback only; needs pip install -e '.[foxglove]' "
                        "($SOFASTSLAM_FOXGLOVE, default off; docs/foxglove-live.md)")
    add_limit_arguments(p)
    add_crosscheck_arguments(p)
    add_worker_arguments(p)
    add_ros2_arguments(p)
    add_fleet_arguments(p)
    add_shards_arguments(p)
    add_security_arguments(p)
    add_jobs_arguments(p)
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
    if args.keep_recordings < 0 or args.demo_keep < 0:
        raise ValueError(f"--keep-recordings and --demo-keep: expected counts >= 0 (0 keeps all), got "
                         f"{args.keep_recordings} and {args.demo_keep}")
    check_foxglove(getattr(args, "foxglove", None), args.token)
    options = session_options_from_args(args, keep_recordings=args.keep_recordings,
                                        **crosscheck_options_from_args(args), **worker_options_from_args(args))
    security, insecure = zenoh_security_from_args(args)
    if args.demo:
        demo_security(security)  # the demo robot needs the service's own credentials
    from service.zenoh_config import make_config

    # the whole zenoh config is checked now (exposure, TLS files, overrides): a one-line error, not a failed start
    make_config(listen=listen, connect=connect, config_file=args.zenoh_config, overrides=cfg,
                security=security, insecure=insecure)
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
        session_options=options,
        zenoh_security=security,
        insecure_zenoh=insecure,
        jobs_backend=jobs_backend_from_args(args),
    )


def check_foxglove(address: str | None, token: str | None) -> None:
    """Refuse a bad ``--foxglove`` before anything starts: not HOST:PORT, beyond loopback (the
    foxglove-sdk server authenticates no client, token or not), or foxglove-sdk not installed."""
    if not address:
        return
    import importlib.util

    from service.foxglove_live import check_address, parse_address

    check_address(parse_address(address)[0], token)
    if importlib.util.find_spec("foxglove") is None:
        raise ValueError("--foxglove needs the foxglove-sdk package: pip install -e '.[foxglove]'")


def start_foxglove(address: str | None, token: str | None) -> Any:
    """The ``--foxglove`` server (a :class:`service.foxglove_live.FoxgloveLive`, installed as the
    process's server the sessions feed), or None when the flag is off."""
    if not address:
        return None
    from service.foxglove_live import FoxgloveLive, parse_address

    host, port = parse_address(address)
    return FoxgloveLive(host, port, token=token, install=True)


def demo_connect_endpoint(listen: tuple[str, ...]) -> str:
    """Where the demo robot connects: the service's first TCP listen endpoint, on loopback."""
    for ep in listen:
        proto, _, rest = ep.partition("/")
        host, _, port = rest.split("#", 1)[0].rpartition(":")
        if proto in ("tcp", "udp") and port.isdigit() and int(port) > 0:
            if host.strip("[]") in ("0.0.0.0", "::", ""):
                host = "127.0.0.1"
            return f"{proto}/{host}:{port}"
    raise ValueError(f"--demo needs a zenoh listen endpoint with a fixed port to connect to; got {list(listen)}")


def _demo_process(endpoint: str, robot_id: str, rate: float, stop: Any, security: ZenohSecurity | None = None) -> None:
    """Entry point of the demo process: simulated rounds of the paper's world, new seed each round.

    Ctrl-C in a terminal reaches the whole process group: the demo ignores SIGINT (it is started
    with SIGINT ignored, see :meth:`DemoRobot.__enter__`) and stops when the service sets ``stop``,
    or when the service is gone (its parent changed), so it never prints a KeyboardInterrupt.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s demo: %(message)s")
    from clients.publish import open_client_session, publish_messages
    from clients.simulator import SimConfig, simulate
    from service.mcaplog import messages_from_sequence

    def messages(seed: int) -> Iterator[Any]:
        run_config, seq = simulate(SimConfig(robot_id=robot_id, seed=seed))
        for msg in messages_from_sequence(run_config, seq):
            if stop.is_set() or os.getppid() != parent:
                return
            yield msg

    with open_client_session([endpoint], security=security) as zs:
        seed = 0
        while not stop.is_set() and os.getppid() == parent:
            log.info("robot %r: round with seed %d at %.3g x real time", robot_id, seed, rate)
            try:
                publish_messages(zs, messages(seed), robot_id=robot_id, rate=rate, wait=False)
            except Exception:  # noqa: BLE001 - keep the demo going; the service logs its own side
                if stop.is_set():
                    break
                log.exception("round failed; retrying in 5 s")
                stop.wait(5.0)
            seed += 1


class DemoRobot:
    """A spawned process streaming the paper's world as robot ``sim`` to the service over Zenoh.

    A separate process (``spawn``: Zenoh is already open here) keeps the simulator's Python work
    off the service's GIL, and talks to the service like any external robot would.
    """

    def __init__(self, services: Services, rate: float, robot_id: str = DEMO_ROBOT, keep: int = 3) -> None:
        import multiprocessing

        services.live.manager.set_keep_recordings(robot_id, keep)  # one recording per round: bounded

        ctx = multiprocessing.get_context("spawn")
        self._stop = ctx.Event()
        endpoint = demo_connect_endpoint(services.config.zenoh_listen)
        security = demo_security(services.config.zenoh_security)
        self._proc = ctx.Process(
            target=_demo_process, args=(endpoint, robot_id, rate, self._stop, security), name="sofastslam-demo",
            daemon=True,
        )
        log.info("demo: robot %r connects to %s, %.3g x real time", robot_id, endpoint, rate)

    def __enter__(self) -> "DemoRobot":
        # started with SIGINT ignored (the disposition survives exec): a Ctrl-C cannot reach it while it imports
        in_main = threading.current_thread() is threading.main_thread()
        old = signal.signal(signal.SIGINT, signal.SIG_IGN) if in_main else None
        try:
            self._proc.start()
        finally:
            if in_main:
                signal.signal(signal.SIGINT, old if old is not None else signal.default_int_handler)
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._proc.join(timeout=10.0)
        if self._proc.is_alive():
            log.warning("demo process %s did not stop within 10 s; terminating it", self._proc.pid)
            self._proc.terminate()
            self._proc.join(timeout=5.0)


@contextlib.contextmanager
def _peer_log(services: Services) -> Iterator[None]:
    """Log every Zenoh peer that connects or disconnects (only authenticated ones can), and the totals
    at shutdown (service/zenoh_peers.py; docs/security.md says what zenoh does not report)."""
    from service.zenoh_peers import PeerMonitor

    monitor = PeerMonitor(services.live.zenoh)
    try:
        yield
    finally:
        monitor.close()
        log.info("zenoh peers: %s", monitor.stats())


def run(args: argparse.Namespace) -> int:
    config = fleet_service_config(args, config_from_args(args))
    config, shards = shards_setup(args, config)  # --shards K: the sessions in K processes (docs/fleet.md)
    ros2 = ros2_extras_from_args(args)  # the mapping is checked before anything starts
    fleet = fleet_extras_from_args(args)
    logging.getLogger("service").setLevel(getattr(logging, args.log_level.upper()))
    logging.getLogger("clients").setLevel(getattr(logging, args.log_level.upper()))
    security = config.zenoh_security
    log.info("zenoh security: %s", security.describe() if security is not None else "none")
    extras: list[Any] = [_peer_log, *fleet, *shards]  # the fleet's gate first, before any robot can start a session
    if args.demo:
        rate, keep = args.demo_rate, args.demo_keep
        extras.append(lambda services: DemoRobot(services, rate, keep=keep))
    fox = start_foxglove(getattr(args, "foxglove", None), config.token)  # before any session: they all feed it
    if fox is not None:
        extras.append(lambda services: contextlib.closing(fox))  # stopped before the sessions close
    extras.extend(ros2)
    try:
        return main(config, extras=extras, log_level=args.log_level, subscribe=not shards)
    finally:
        if fox is not None:
            fox.close()


def main(config: ServiceConfig, *, extras: list[Any] | None = None, log_level: str = "info",
         subscribe: bool = True) -> int:
    """Serve until SIGTERM/SIGINT (``subscribe=False``: the parent of shards, clients/serve_shards.py)."""
    from service.app import serve

    with contextlib.suppress(KeyboardInterrupt):
        return serve(config, extras=extras or (), log_level=log_level, subscribe=subscribe)
    return 130
