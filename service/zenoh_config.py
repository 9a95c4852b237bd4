"""Zenoh configuration for the service and its clients: loopback-only by default.

Zenoh's own defaults (multicast scouting on, listening on every interface) are wrong for a
service that should be reachable only from this machine, so :func:`make_config` always turns
multicast and gossip scouting off and sets explicit ``listen``/``connect`` endpoints. A JSON5
config file may be given first (``--zenoh-config``), then the security part
(:class:`~service.zenoh_security.ZenohSecurity`: user/password authentication, access control,
TLS); ``key:json5`` overrides (``--cfg``) are applied last, so they win.

The finished config is checked: listening beyond loopback while nothing authenticates the peers
is refused with :class:`~service.zenoh_security.ZenohExposureError` unless ``insecure`` is given
(then :func:`exposure_warnings` names the open endpoints, and the service logs them). A ``tls/``
listen endpoint without a certificate is a ``ValueError`` naming the flags. See docs/security.md.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import socket
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import zenoh

from .zenoh_security import ZenohExposureError, ZenohSecurity

__all__ = [
    "DEFAULT_ENDPOINT",
    "make_config",
    "parse_override",
    "exposure_warnings",
    "is_loopback_endpoint",
    "ZenohExposureError",
    "ZenohSecurity",
    "check_exposure",
    "unprotected_endpoints",
    "listen_endpoints",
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
    security: ZenohSecurity | None = None,
    insecure: bool = False,
) -> zenoh.Config:
    """A zenoh config: ``mode``, scouting off, the given endpoints, ``security``, then the overrides.

    ``listen``/``connect`` replace the endpoint lists (an empty ``listen`` means "listen
    nowhere"; the peer then only connects). With ``config_file`` the file is the base and the
    endpoints given here replace its endpoint lists only when non-empty.

    Raises :class:`ZenohExposureError` (a ``ValueError``) when the result listens beyond loopback
    with no authentication, unless ``insecure``; ``ValueError`` for a bad file, override, or a
    ``tls/``/``quic/`` listen endpoint without a certificate and key.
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
    if security is not None:
        for key, value in security.config_entries():
            _insert(cfg, key, value)
    for item in overrides:
        key, value = parse_override(item)
        _insert(cfg, key, value)
    _check_tls_endpoints(cfg)
    check_exposure(cfg, insecure=insecure)  # with insecure: LiveService logs exposure_warnings(cfg)
    return cfg


def _check_tls_endpoints(cfg: zenoh.Config) -> None:
    tls_eps = [e for e in listen_endpoints(cfg) if e.partition("/")[0] in ("tls", "quic")]
    if not tls_eps:
        return
    try:
        tls = json.loads(cfg.get_json("transport/link/tls")) or {}
    except Exception:  # noqa: BLE001
        tls = {}
    if not (tls.get("listen_certificate") and tls.get("listen_private_key")):
        raise ValueError(
            f"zenoh listens on {', '.join(tls_eps)}: a TLS endpoint needs a certificate and its key; "
            "expected --zenoh-tls-cert FILE and --zenoh-tls-key FILE (PEM)"
        )


def _insert(cfg: zenoh.Config, key: str, value: str) -> None:
    try:
        cfg.insert_json5(key, value)
    except Exception as exc:  # noqa: BLE001 - ZError
        raise ValueError(f"zenoh config {key}={value}: {exc}") from None


#: protocols whose links carry a TLS client certificate (mutual TLS authenticates them)
_TLS_PROTOCOLS = ("tls", "quic")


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


def _get(cfg: Any, key: str) -> Any:
    try:
        return json.loads(cfg.get_json(key))
    except Exception:  # noqa: BLE001 - zenoh raises ZError for a key it does not know
        return None


def listen_endpoints(cfg: Any) -> list[str]:
    """The listen endpoints a zenoh config resolves to for its mode (per-mode form included)."""
    eps = _get(cfg, "listen/endpoints")
    if isinstance(eps, dict):  # per-mode form {"router": [...], "peer": [...]}
        mode = _get(cfg, "mode") or "peer"
        eps = eps.get(mode, [])
    return [str(e) for e in eps or []]


def _usrpwd_on(cfg: Any) -> bool:
    usr = _get(cfg, "transport/auth/usrpwd") or {}
    # a dictionary accepts its users; credentials alone make the handshake refuse every user
    return bool(usr.get("dictionary_file")) or bool(usr.get("user") and usr.get("password"))


def _mtls_on(cfg: Any) -> bool:
    tls = _get(cfg, "transport/link/tls") or {}
    return bool(tls.get("enable_mtls")) and bool(tls.get("root_ca_certificate"))


def unprotected_endpoints(cfg: Any) -> list[str]:
    """Listen endpoints beyond loopback that no authentication protects.

    User/password authentication protects every link; mutual TLS protects ``tls/`` and ``quic/`` links
    only (a ``tcp/`` endpoint beside them stays open).
    """
    exposed = [e for e in listen_endpoints(cfg) if not is_loopback_endpoint(e)]
    if not exposed or _usrpwd_on(cfg):
        return []
    mtls = _mtls_on(cfg)
    return [e for e in exposed if not (mtls and e.partition("/")[0] in _TLS_PROTOCOLS)]


FIX_FLAGS = (
    "--zenoh-auth FILE or --token (user/password authentication), --zenoh-tls-cert/--zenoh-tls-key/--zenoh-tls-ca "
    "with a tls/ endpoint (mutual TLS), a loopback endpoint such as tcp/127.0.0.1:7447, "
    "or --insecure-zenoh to accept an open Zenoh port"
)


def check_exposure(cfg: Any, *, insecure: bool = False) -> list[str]:
    """Raise :class:`ZenohExposureError` for listen endpoints beyond loopback without authentication.

    With ``insecure`` the same findings are returned (to be logged as warnings) instead of raised.
    """
    bad = unprotected_endpoints(cfg)
    if not bad:
        return []
    messages = [f"zenoh listens on {e}, beyond loopback, with no authentication configured" for e in bad]
    if insecure:
        return [m + " (--insecure-zenoh: anyone who reaches it can start sessions and inject data)" for m in messages]
    raise ZenohExposureError(f"{'; '.join(messages)}; expected one of: {FIX_FLAGS}")


def exposure_warnings(cfg: zenoh.Config) -> list[str]:
    """Warnings for listen endpoints beyond loopback that no authentication protects (empty when none).

    The same check as :func:`make_config`'s, reported instead of raised (for configs built with
    ``insecure=True`` or elsewhere).
    """
    return check_exposure(cfg, insecure=True)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago (bind port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def free_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/<host>:<free port>``, for tests and benchmarks."""
    return f"tcp/{host}:{free_port(host)}"
