"""The ``sofastslam serve`` process: the FastAPI app of :mod:`service.api` on uvicorn.

:func:`serve` runs uvicorn in the calling (main) thread, so SIGTERM and SIGINT trigger a
graceful shutdown: the app's lifespan closes Zenoh, finishes every recording and stops the
job workers, then uvicorn re-raises the signal (the process ends with -15 / -2; nothing
placed after ``server.run()`` would run, which is why all cleanup lives in the lifespan).

Security: HTTP binds loopback by default; :func:`check_bind` refuses any other address
unless a token is configured (then every mutating route requires it).
"""

from __future__ import annotations

import ipaddress
import logging
import socket
from collections.abc import Sequence

import uvicorn

from .api import Extra, ServiceConfig, create_app

__all__ = ["serve", "check_bind", "check_ports_free", "is_loopback_host", "parse_host_port"]

log = logging.getLogger(__name__)


def is_loopback_host(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    if host.strip("[]") == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name other than localhost may resolve anywhere


def check_bind(host: str, token: str | None) -> None:
    """Raise ``ValueError`` when HTTP would listen beyond loopback without a token."""
    if not is_loopback_host(host) and not token:
        raise ValueError(
            f"refusing to serve HTTP on {host}, beyond loopback, without a token: "
            "pass --token (or SOFASTSLAM_TOKEN) or bind 127.0.0.1"
        )


def parse_host_port(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` for IPv6) -> (host, port)."""
    host, sep, port = text.strip().rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--http {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8000 or [::1]:8000")
    return host.strip("[]"), int(port)


def _tcp_port_free(host: str, port: int) -> OSError | None:
    """Try to bind ``host:port`` (then release it); the error if it cannot be bound."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            return exc
    return None


def check_ports_free(config: ServiceConfig) -> None:
    """Raise ``ValueError`` naming the flag when the HTTP port or a TCP or TLS Zenoh listen port is taken.

    A check before start-up gives a one-line error instead of a Zenoh or uvicorn traceback
    (a port taken in between is still reported by them).
    """
    if config.http_port:
        err = _tcp_port_free(config.http_host, config.http_port)
        if err is not None:
            raise ValueError(
                f"--http {config.http_host}:{config.http_port}: cannot listen ({err.strerror}); "
                "stop the other process or pick another port"
            )
    for endpoint in config.zenoh_listen:
        proto, _, addr = endpoint.partition("/")
        host, sep, port = addr.split("#")[0].rpartition(":")
        if proto not in ("tcp", "tls") or not sep or not port.isdigit() or int(port) == 0:  # TLS runs over TCP
            continue
        err = _tcp_port_free(host.strip("[]"), int(port))
        if err is not None:
            raise ValueError(
                f"--zenoh-listen {endpoint}: cannot listen ({err.strerror}); "
                "stop the other process or pick another endpoint"
            )


def serve(config: ServiceConfig, *, extras: Sequence[Extra] = (), log_level: str = "info",
          subscribe: bool = True) -> int:
    """Run the service until SIGTERM/SIGINT (then the signal ends the process) or a failed start (returns 1).
    ``subscribe``: as :func:`service.api.create_app` (False for the parent of shards)."""
    check_bind(config.http_host, config.token)
    check_ports_free(config)
    app = create_app(config, extras=extras, subscribe=subscribe)
    server = uvicorn.Server(
        uvicorn.Config(
            app,
            host=config.http_host,
            port=config.http_port,
            lifespan="on",
            log_level=log_level,
            access_log=log_level == "debug",
            timeout_graceful_shutdown=5,
        )
    )
    app.state.shutting_down = lambda: server.should_exit  # ends event streams so shutdown is not held up
    log.info("serving HTTP on http://%s:%d (OpenAPI docs at /docs)", config.http_host, config.http_port)
    server.run()
    # reached only when uvicorn returns without a signal: the lifespan startup failed, or the port was taken
    if not server.started:
        log.error("the service did not start (see the errors above)")
        return 1
    return 0
