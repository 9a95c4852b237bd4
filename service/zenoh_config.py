"""Zenoh configuration for the service and its clients: loopback-only by default.

Zenoh's own defaults (multicast scouting on, listening on every interface) are wrong for a
service that should be reachable only from this machine, so :func:`make_config` always turns
multicast and gossip scouting off and sets explicit ``listen``/``connect`` endpoints. A JSON5
config file may be given first (``--zenoh-config``); ``key:json5`` overrides (``--cfg``) are
applied last, so they win. :func:`exposure_warnings` names listen endpoints that are reachable
beyond loopback while no Zenoh authentication is configured (the service logs them as warnings).
"""

from __future__ import annotations

import ipaddress
import json
import logging
import socket
from collections.abc import Iterable
from pathlib import Path

import zenoh

__all__ = [
    "DEFAULT_ENDPOINT",
    "make_config",
    "parse_override",
    "exposure_warnings",
    "is_loopback_endpoint",
    "free_endpoint",
    "free_port",
]

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def parse_override(text: str) -> tuple[str, str]:
    """Split a ``key:json5`` override (e.g. ``transport/shared_memory/enabled:false``).

    The key is a ``/``-separated config path; the value is JSON5 text. Raises ``ValueError``
    naming what was expected when there is no ``:`` or the key is empty.
    """
    key, sep, value = text.partition(":")
    key = key.strip()
    if not sep or not key or not value.strip():
        raise ValueError(f"zenoh override {text!r}: expected KEY:JSON5_VALUE, e.g. 'mode:\"peer\"' or 'scouting/multicast/enabled:false'")
    return key, value.strip()


def make_config(
    *,
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    config_file: str | Path | None = None,
    overrides: Iterable[str] = (),
    mode: str = "peer",
) -> zenoh.Config:
    """A zenoh config: ``mode``, scouting off, the given endpoints, then file-less overrides.

    ``listen``/``connect`` replace the endpoint lists (an empty ``listen`` means "listen
    nowhere"; the peer then only connects). With ``config_file`` the file is the base and the
    endpoints given here replace its endpoint lists only when non-empty.
    """
    listen = list(listen)
    connect = list(connect)
    if config_file is not None:
        p = Path(config_file)
        if not p.is_file():
            raise ValueError(f"zenoh config file {p}: no such file; expected a JSON5 zenoh config")
        try:
            cfg = zenoh.Config.from_file(str(p))
        except Exception as exc:  # noqa: BLE001 - zenoh raises ZError with the parser's text
            raise ValueError(f"zenoh config file {p}: {exc}") from None
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(mode))
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    _insert(cfg, "scouting/multicast/enabled", "false")
    _insert(cfg, "scouting/gossip/enabled", "false")
    if config_file is not None:
        if listen:
            _insert(cfg, "listen/endpoints", json.dumps(listen))
    if connect or config_file is None:
        _insert(cfg, "connect/endpoints", json.dumps(connect))
    for item in overrides:
        key, value = parse_override(item)
        _insert(cfg, key, value)
    return cfg


def _insert(cfg: zenoh.Config, key: str, value: str) -> None:
    try:
        cfg.insert_json5(key, value)
    except Exception as exc:  # noqa: BLE001 - ZError
        raise ValueError(f"zenoh config {key}={value}: {exc}") from None


def _endpoint_host(endpoint: str) -> str | None:
    """Host part of ``proto/host:port[#...]``; None when it cannot be parsed."""
    _proto, sep, rest = endpoint.partition("/")
    if not sep:
        return None
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    if rest.startswith("["):
        host, _, _ = rest[1:].partition("]")
        return host
    host, _, _ = rest.rpartition(":")
    return host or rest


def is_loopback_endpoint(endpoint: str) -> bool:
    """True when ``endpoint`` binds only a loopback address (127.0.0.0/8, ::1, localhost)."""
    host = _endpoint_host(endpoint)
    if host is None:
        return False
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _auth_configured(cfg: zenoh.Config) -> bool:
    try:
        auth = json.loads(cfg.get_json("transport/auth"))
    except Exception:  # noqa: BLE001
        return False
    usr = (auth or {}).get("usrpwd") or {}
    pub = (auth or {}).get("pubkey") or {}
    if usr.get("user") and (usr.get("password") or usr.get("dictionary_file")):
        return True
    if any(pub.get(k) for k in ("public_key_pem", "public_key_file", "known_keys_file")):
        return True
    try:
        tls = json.loads(cfg.get_json("transport/link/tls"))
        if (tls or {}).get("enable_mtls"):
            return True
    except Exception:  # noqa: BLE001
        pass
    return False


def exposure_warnings(cfg: zenoh.Config) -> list[str]:
    """Warnings for listen endpoints beyond loopback without Zenoh authentication configured."""
    try:
        eps = json.loads(cfg.get_json("listen/endpoints"))
    except Exception:  # noqa: BLE001
        return []
    if isinstance(eps, dict):  # per-mode form {"router": [...], "peer": [...]}
        mode = json.loads(cfg.get_json("mode") or '"peer"') or "peer"
        eps = eps.get(mode, [])
    exposed = [e for e in eps or [] if not is_loopback_endpoint(str(e))]
    if not exposed or _auth_configured(cfg):
        return []
    return [
        f"zenoh listens on {e}, beyond loopback, with no authentication configured "
        "(set transport/auth/usrpwd or mTLS in the zenoh config, or listen on tcp/127.0.0.1)"
        for e in exposed
    ]


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago (bind port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def free_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/<host>:<free port>``, for tests and benchmarks."""
    return f"tcp/{host}:{free_port(host)}"
