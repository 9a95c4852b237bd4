"""Zenoh's own security features for the service and its clients: user/password authentication,
an access-control list and TLS (see docs/security.md).

:class:`ZenohSecurity` is the whole security part of a zenoh config; ``make_config(security=...)``
(service/zenoh_config.py) merges :meth:`ZenohSecurity.config_entries` into the config, and
:func:`service.zenoh_config.check_exposure` refuses (:class:`ZenohExposureError`) a config that listens beyond loopback
while nothing authenticates the peers that connect there.

- **Authentication** (``transport/auth/usrpwd``): the listening side holds a dictionary of
  ``user:password`` lines and refuses, during the transport handshake, every peer that sends no
  credentials, an unknown user or a wrong password; the connecting side sends its own ``user`` and
  ``password``. The dictionary is validated here and handed to zenoh as an in-memory file
  (``memfd``; a private 0600 temporary file where memfd does not exist), so a token never lands on disk.
- **Access control** (``access_control``, default deny): authenticated ``publishers`` may ``put`` on
  ``sofastslam/robots/**`` and are told where the service subscribes; every authenticated peer may
  query ``sofastslam/slam/**`` (the ``state`` queryables) and subscribe to the outputs. Everything
  else a remote peer sends is dropped by zenoh before it reaches the service.
- **TLS** (``transport/link/tls``): the certificate and key serve ``tls/host:port`` listen endpoints
  (and are presented when connecting); a root CA verifies the other side, and on the listening side
  it also turns on mutual TLS (clients must present a certificate signed by it).

Every zenoh key used here was checked against eclipse-zenoh 1.10.2 (the tests open real sessions).
"""

from __future__ import annotations

import atexit
import hashlib
import json
import logging
import os
import re
import shutil
import tempfile
import threading
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "ZenohSecurity",
    "ZenohExposureError",
    "DEFAULT_SERVICE_USER",
    "KEY_PREFIX",
    "USER_PATTERN",
    "parse_users",
    "read_users_file",
    "service_security",
    "client_security",
    "access_control_json",
]

log = logging.getLogger(__name__)

#: the key prefix of every sofastslam key (the same value as service.session.KEY_PREFIX; tested)
KEY_PREFIX = "sofastslam"
#: the service's own Zenoh user name unless ``--zenoh-user`` says otherwise
DEFAULT_SERVICE_USER = "sofastslam"
#: a Zenoh user name: no ':' (the dictionary's separator), no whitespace (zenoh trims it)
USER_PATTERN = r"[A-Za-z0-9_.@\-]{1,64}"
_USER_RE = re.compile(USER_PATTERN)


class ZenohExposureError(ValueError):
    """A zenoh config listens beyond loopback while nothing authenticates the peers connecting there."""


# ------------------------------------------------------------------------------------------------
# the user:password dictionary
# ------------------------------------------------------------------------------------------------
def _check_user(user: object, where: str) -> str:
    if not isinstance(user, str) or not _USER_RE.fullmatch(user):
        raise ValueError(f"{where}: zenoh user {user!r}: expected 1-64 characters of A-Z a-z 0-9 _ . @ -")
    return user


def _check_password(password: object, where: str) -> str:
    if not isinstance(password, str) or not password or password != password.strip() or "\n" in password:
        raise ValueError(
            f"{where}: expected a non-empty password without leading or trailing whitespace "
            "(zenoh trims it) and without line breaks"
        )
    return password


def parse_users(text: str, source: str = "zenoh users") -> dict[str, str]:
    """``user:password`` lines (one per line; blank lines and ``#`` comment lines are skipped) as a dict.

    The password is everything after the first ``:`` (it may contain ``:``). Raises ``ValueError``
    naming ``source`` and the line for a line without ``:``, a bad user name, an empty password or a
    user given twice.
    """
    users: dict[str, str] = {}
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        user, sep, password = line.partition(":")
        where = f"{source} line {n}"
        if not sep:
            raise ValueError(f"{where}: expected USER:PASSWORD")
        user = _check_user(user.strip(), where)
        password = _check_password(password.strip(), where)
        if user in users:
            raise ValueError(f"{where}: user {user!r} is given twice; expected one line per user")
        users[user] = password
    return users


def read_users_file(path: str | Path) -> dict[str, str]:
    """:func:`parse_users` of a file; ``ValueError`` when it cannot be read or names no user."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"--zenoh-auth {p}: cannot read it ({exc}); expected a file of USER:PASSWORD lines") from None
    users = parse_users(text, f"--zenoh-auth {p}")
    if not users:
        raise ValueError(f"--zenoh-auth {p}: no USER:PASSWORD line; expected at least one user")
    return users


class _Dictionaries:
    """Dictionary files handed to zenoh, one per distinct content, alive as long as the process."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._paths: dict[str, str] = {}
        self._fds: list[int] = []
        self._tmpdir: str | None = None

    def path_for(self, users: Mapping[str, str]) -> str:
        content = "".join(f"{u}:{p}\n" for u, p in sorted(users.items())).encode("utf-8")
        digest = hashlib.sha256(content).hexdigest()
        with self._lock:
            path = self._paths.get(digest)
            if path is None:
                path = self._write(content)
                self._paths[digest] = path
            return path

    def _write(self, content: bytes) -> str:
        if hasattr(os, "memfd_create") and Path("/proc/self/fd").is_dir():
            fd = os.memfd_create("sofastslam-zenoh-users", os.MFD_CLOEXEC)
            os.write(fd, content)
            self._fds.append(fd)
            return f"/proc/{os.getpid()}/fd/{fd}"
        if self._tmpdir is None:  # no memfd: a private directory, removed at exit
            self._tmpdir = tempfile.mkdtemp(prefix="sofastslam-zenoh-")
            atexit.register(shutil.rmtree, self._tmpdir, True)
        fd, path = tempfile.mkstemp(dir=self._tmpdir, suffix=".users")
        with os.fdopen(fd, "wb") as f:
            f.write(content)
        return path


_DICTIONARIES = _Dictionaries()


# ------------------------------------------------------------------------------------------------
# the access-control list
# ------------------------------------------------------------------------------------------------
def access_control_json(publishers: Iterable[str], key_prefix: str = KEY_PREFIX) -> dict[str, Any]:
    """The service's ``access_control`` section (default deny; see the module docstring).

    ``publishers`` are the users allowed to put on ``<prefix>/robots/**``; every other rule applies to
    any peer that got through authentication (a subject without properties matches every transport).
    """
    pubs = sorted(set(publishers))
    if not pubs:
        raise ValueError("access control: expected at least one publisher user")
    robots, slam = f"{key_prefix}/robots/**", f"{key_prefix}/slam/**"
    rules = [
        # the robots' input, from publishers only; also where the service subscribes to it, so a
        # peer that may not publish is not even told there is a subscriber (its puts stay home)
        {"id": "robots_put", "messages": ["put"], "flows": ["ingress"], "permission": "allow", "key_exprs": [robots]},
        {"id": "robots_route", "messages": ["declare_subscriber"], "flows": ["egress"], "permission": "allow",
         "key_exprs": [robots]},
        # the outputs and the state queryables, for every authenticated peer
        {"id": "outputs_in", "messages": ["query", "declare_subscriber"], "flows": ["ingress"], "permission": "allow",
         "key_exprs": [slam]},
        {"id": "outputs_out", "messages": ["put", "reply", "declare_queryable"], "flows": ["egress"],
         "permission": "allow", "key_exprs": [slam]},
    ]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": "publishers", "usernames": pubs}, {"id": "authenticated"}],
        "policies": [
            {"id": "publish", "rules": ["robots_put", "robots_route"], "subjects": ["publishers"]},
            {"id": "read", "rules": ["outputs_in", "outputs_out"], "subjects": ["authenticated"]},
        ],
    }


# ------------------------------------------------------------------------------------------------
# ZenohSecurity
# ------------------------------------------------------------------------------------------------
def _existing_file(path: Path | str | None, flag: str) -> Path | None:
    if path is None:
        return None
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{flag} {p}: no such file; expected a PEM file")
    return p


@dataclass(frozen=True)
class ZenohSecurity:
    """The security part of a zenoh config (build it with :func:`service_security` or :func:`client_security`).

    - ``user``/``password``: the credentials this session sends when it connects.
    - ``users``: the ``(user, password)`` pairs accepted when peers connect to this session's listen
      endpoints (empty: no dictionary; a client). Passwords are kept out of ``repr``.
    - ``publishers``: with ``users``, the users allowed to put on ``sofastslam/robots/**`` (access
      control on, default deny); None: no access-control list.
    - ``tls_certificate``/``tls_private_key``: served on ``tls/`` listen endpoints and presented when
      connecting; ``tls_root_ca``: verifies the other side; ``mtls``: listeners require a client
      certificate signed by ``tls_root_ca``.
    """

    user: str | None = None
    password: str | None = field(default=None, repr=False)
    users: tuple[tuple[str, str], ...] = field(default=(), repr=False)
    publishers: tuple[str, ...] | None = None
    tls_certificate: Path | None = None
    tls_private_key: Path | None = None
    tls_root_ca: Path | None = None
    mtls: bool = False
    key_prefix: str = KEY_PREFIX

    def __post_init__(self) -> None:
        if (self.user is None) != (self.password is None):
            raise ValueError("zenoh credentials: expected both a user and a password, or neither")
        if self.user is not None:
            _check_user(self.user, "--zenoh-user")
            _check_password(self.password, "--zenoh-password")
        seen: set[str] = set()
        for user, password in self.users:
            _check_user(user, "zenoh users")
            _check_password(password, f"zenoh user {user!r}")
            if user in seen:
                raise ValueError(f"zenoh users: {user!r} is given twice; expected one password per user")
            seen.add(user)
        if self.publishers is not None:
            if not self.users:
                raise ValueError("--zenoh-publishers: access control needs user/password authentication "
                                 "(--zenoh-auth FILE, --token or --zenoh-password)")
            unknown = sorted(set(self.publishers) - seen)
            if unknown:
                raise ValueError(f"--zenoh-publishers: {', '.join(unknown)} not among the accepted zenoh users "
                                 f"({', '.join(sorted(seen))}); expected users of --zenoh-auth or the service's own")
            if not self.publishers:
                raise ValueError("--zenoh-publishers: expected at least one user")
        if (self.tls_certificate is None) != (self.tls_private_key is None):
            raise ValueError("--zenoh-tls-cert and --zenoh-tls-key: expected both (a certificate and its key) or neither")
        if self.mtls and self.tls_root_ca is None:
            raise ValueError("mutual TLS needs --zenoh-tls-ca (the CA that signed the clients' certificates)")

    @property
    def authenticates(self) -> bool:
        """True when peers connecting to this session must pass user/password authentication."""
        return bool(self.users)

    def config_entries(self) -> list[tuple[str, str]]:
        """``(key, json5 value)`` pairs for ``zenoh.Config.insert_json5``, in order.

        Writes the accepted users' dictionary (once per content) where zenoh reads it at ``zenoh.open``.
        """
        out: list[tuple[str, str]] = []
        usrpwd: dict[str, str] = {}
        if self.user is not None and self.password is not None:
            usrpwd.update(user=self.user, password=self.password)
        if self.users:
            usrpwd["dictionary_file"] = _DICTIONARIES.path_for(dict(self.users))
        for k, v in usrpwd.items():
            out.append((f"transport/auth/usrpwd/{k}", json.dumps(v)))
        if self.publishers is not None:
            out.append(("access_control", json.dumps(access_control_json(self.publishers, self.key_prefix))))
        tls: dict[str, Any] = {}
        if self.tls_certificate is not None and self.tls_private_key is not None:
            cert, key = str(self.tls_certificate), str(self.tls_private_key)
            tls.update(listen_certificate=cert, listen_private_key=key, connect_certificate=cert, connect_private_key=key)
        if self.tls_root_ca is not None:
            tls["root_ca_certificate"] = str(self.tls_root_ca)
        if self.mtls:
            tls["enable_mtls"] = True
        for k, v in tls.items():
            out.append((f"transport/link/tls/{k}", json.dumps(v)))
        return out

    def describe(self) -> str:
        """One line for the start-up log (no secrets)."""
        parts = []
        if self.users:
            parts.append(f"user/password authentication ({len(self.users)} user(s))")
        if self.publishers is not None:
            parts.append(f"access control: put on {self.key_prefix}/robots/** by {', '.join(self.publishers)}")
        if self.user is not None:
            parts.append(f"own user {self.user}")
        if self.tls_certificate is not None:
            parts.append("TLS certificate " + str(self.tls_certificate))
        if self.mtls:
            parts.append("mutual TLS")
        return "; ".join(parts) or "no zenoh security"


def service_security(
    *,
    users_file: str | Path | None = None,
    user: str = DEFAULT_SERVICE_USER,
    password: str | None = None,
    token: str | None = None,
    publishers: Sequence[str] | None = None,
    tls_cert: str | Path | None = None,
    tls_key: str | Path | None = None,
    tls_ca: str | Path | None = None,
) -> ZenohSecurity | None:
    """The service's security from its flags (docs/security.md); None when nothing is asked for.

    Accepted users: the ``--zenoh-auth`` file's, plus the service's own ``user``. Its password is
    ``password``, else the file's entry for ``user``, else (without a file) the HTTP ``token``: so
    ``--token T`` alone accepts user ``sofastslam`` with password ``T`` on Zenoh. Publishers: the
    given users (each must be accepted) and the service's own user; by default every accepted user.
    Whenever users are accepted, the access-control list is on. ``tls_ca`` turns on mutual TLS.
    """
    users: dict[str, str] = read_users_file(users_file) if users_file is not None else {}
    _check_user(user, "--zenoh-user")
    own = password or users.get(user) or (token if users_file is None else None)
    if own is not None:
        source = "--zenoh-password" if password else ("--zenoh-auth" if user in users else "--token")
        _check_password(own, source)
        if users.get(user, own) != own:
            raise ValueError(f"--zenoh-password: user {user!r} is also in --zenoh-auth {users_file} with another password; "
                             "expected one password per user")
        users[user] = own
    pubs: tuple[str, ...] | None = None
    if users:
        if publishers is None:
            pubs = tuple(sorted(users))
        else:
            pubs = tuple(sorted(set(publishers) | ({user} if own is not None else set())))
    elif publishers is not None:
        raise ValueError("--zenoh-publishers: access control needs user/password authentication "
                         "(--zenoh-auth FILE, --token or --zenoh-password)")
    cert, key = _existing_file(tls_cert, "--zenoh-tls-cert"), _existing_file(tls_key, "--zenoh-tls-key")
    ca = _existing_file(tls_ca, "--zenoh-tls-ca")
    if not users and cert is None and ca is None:
        return None
    return ZenohSecurity(
        user=user if own is not None else None,
        password=own,
        users=tuple(sorted(users.items())),
        publishers=pubs,
        tls_certificate=cert,
        tls_private_key=key,
        tls_root_ca=ca,
        mtls=ca is not None,
    )


def client_security(
    *,
    user: str | None = None,
    password: str | None = None,
    tls_ca: str | Path | None = None,
    tls_cert: str | Path | None = None,
    tls_key: str | Path | None = None,
) -> ZenohSecurity | None:
    """A client's security: credentials (``user`` defaults to ``sofastslam`` when a password is given),
    the CA that verifies the service's certificate, and a client certificate for mutual TLS."""
    if password is not None and user is None:
        user = DEFAULT_SERVICE_USER
    if user is not None and password is None:
        raise ValueError(f"--zenoh-user {user}: expected --zenoh-password (or $SOFASTSLAM_ZENOH_PASSWORD) too")
    cert, key = _existing_file(tls_cert, "--zenoh-tls-cert"), _existing_file(tls_key, "--zenoh-tls-key")
    ca = _existing_file(tls_ca, "--zenoh-tls-ca")
    if user is None and cert is None and ca is None:
        return None
    if cert is not None and ca is None:
        raise ValueError("--zenoh-tls-cert: a client certificate (mutual TLS) needs --zenoh-tls-ca too")
    # zenoh presents the connecting side's certificate only with enable_mtls on that side too
    return ZenohSecurity(user=user, password=password, tls_certificate=cert, tls_private_key=key, tls_root_ca=ca,
                         mtls=cert is not None)
