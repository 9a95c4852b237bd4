"""The publishing commands' shared CLI flags and the client's Zenoh session (split from ``clients/publish.py``).

``--rate``, ``--robot``, ``--zenoh-connect``, ``--batch`` and the Zenoh credentials
(``--zenoh-user``/``--zenoh-password``, ``--zenoh-tls-ca``/``--zenoh-tls-cert``/``--zenoh-tls-key``) for
``replay`` and ``simulate --publish``; :func:`security_from_args` turns them into the
:class:`~service.zenoh_security.ZenohSecurity` that :func:`open_client_session` takes
(docs/security.md). Batches: docs/messages.md, "Batches".
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Iterable
from contextlib import contextmanager
from typing import Any, Iterator

from service.messages_batch import MAX_BATCH_MESSAGES
from service.zenoh_config import DEFAULT_ENDPOINT, make_config
from service.zenoh_security import ZenohSecurity, client_security

__all__ = [
    "DEFAULT_BATCH",
    "DEFAULT_BATCH_BYTES",
    "parse_rate",
    "add_publish_arguments",
    "add_zenoh_client_arguments",
    "security_from_args",
    "open_client_session",
]

#: data messages per sample by default (``--batch``); 1 = single messages
DEFAULT_BATCH = 64
#: JSON bytes per batched sample at most (the service's ``max_payload_bytes`` is 1 MiB by default)
DEFAULT_BATCH_BYTES = 256 * 1024


def parse_rate(text: str) -> float:
    """``--rate``: a positive factor (1 = real time), or ``0``/``max`` for as fast as possible."""
    t = str(text).strip().lower()
    if t in ("max", "0", "0.0", "inf"):
        return 0.0
    try:
        v = float(t)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--rate {text!r}: expected a number > 0 (1 = real time) or 0/max") from None
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"--rate {text!r}: expected a number > 0 (1 = real time) or 0/max")
    return v


def add_publish_arguments(p: argparse.ArgumentParser, *, robot: bool = True) -> None:
    """``--rate``, ``--robot`` (unless ``robot=False``: the command has its own), ``--zenoh-connect``,
    ``--zenoh-config``, ``--cfg``, ``--wait-timeout`` (shared by the publishing commands)."""
    p.add_argument("--rate", type=parse_rate, default=1.0,
                   help="with publishing: 1 = real time (default), X = X times faster, 0 or 'max' = as fast as possible")
    if robot:
        p.add_argument("--robot", default=None, help="robot id to publish as (default: the config's robot_id)")
    p.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
                   help=f"zenoh endpoint of the service (default {DEFAULT_ENDPOINT}; repeatable)")
    p.add_argument("--zenoh-config", default=None, help="zenoh JSON5 config file")
    p.add_argument("--cfg", action="append", default=[], metavar="KEY:JSON5", help="zenoh config override")
    p.add_argument("--wait-timeout", type=float, default=60.0,
                   help="seconds to wait for the service to handle the last message (default %(default)s)")
    p.add_argument("--batch", type=_batch_size, default=DEFAULT_BATCH, metavar="N",
                   help="at most N data messages per Zenoh sample: those due together (real time: one control "
                        "period), or the next N flat out; 1 = single messages (default %(default)s; docs/messages.md)")
    add_zenoh_client_arguments(p)


def _batch_size(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = 0
    if not 1 <= v <= MAX_BATCH_MESSAGES:
        raise argparse.ArgumentTypeError(f"--batch {text!r}: expected an integer 1..{MAX_BATCH_MESSAGES} (1 = single messages)")
    return v


def add_zenoh_client_arguments(p: argparse.ArgumentParser) -> None:
    """``--zenoh-user``/``--zenoh-password`` and the TLS files of a client (docs/security.md)."""
    p.add_argument("--zenoh-user", default=os.environ.get("SOFASTSLAM_ZENOH_USER"),
                   help="zenoh user name sent to the service ($SOFASTSLAM_ZENOH_USER; default sofastslam "
                        "when a password is given)")
    p.add_argument("--zenoh-password", default=os.environ.get("SOFASTSLAM_ZENOH_PASSWORD"),
                   help="zenoh password ($SOFASTSLAM_ZENOH_PASSWORD; prefer the variable): the service's "
                        "--token for user sofastslam, or the user's line of its --zenoh-auth file")
    p.add_argument("--zenoh-tls-ca", default=os.environ.get("SOFASTSLAM_ZENOH_TLS_CA"), metavar="PEM",
                   help="CA certificate that signed the service's certificate, for tls/ endpoints ($SOFASTSLAM_ZENOH_TLS_CA)")
    p.add_argument("--zenoh-tls-cert", default=os.environ.get("SOFASTSLAM_ZENOH_TLS_CERT"), metavar="PEM",
                   help="client certificate for mutual TLS ($SOFASTSLAM_ZENOH_TLS_CERT; with --zenoh-tls-key)")
    p.add_argument("--zenoh-tls-key", default=os.environ.get("SOFASTSLAM_ZENOH_TLS_KEY"), metavar="PEM",
                   help="the client certificate's private key ($SOFASTSLAM_ZENOH_TLS_KEY)")


def security_from_args(args: argparse.Namespace) -> ZenohSecurity | None:
    """The client's :class:`ZenohSecurity` from :func:`add_zenoh_client_arguments`' flags (None: none)."""
    return client_security(
        user=getattr(args, "zenoh_user", None) or None,
        password=getattr(args, "zenoh_password", None) or None,
        tls_ca=getattr(args, "zenoh_tls_ca", None) or None,
        tls_cert=getattr(args, "zenoh_tls_cert", None) or None,
        tls_key=getattr(args, "zenoh_tls_key", None) or None,
    )


@contextmanager
def open_client_session(connect: Iterable[str] | None = None, *, config_file: str | None = None,
                        overrides: Iterable[str] = (), security: ZenohSecurity | None = None) -> Iterator[Any]:
    """A zenoh peer session that connects (listens nowhere, no scouting), with ``security``'s
    credentials and TLS files; closed on exit."""
    import zenoh

    cfg = make_config(connect=list(connect or [DEFAULT_ENDPOINT]), config_file=config_file, overrides=overrides,
                      security=security)
    s = zenoh.open(cfg)
    try:
        yield s
    finally:
        s.close()
