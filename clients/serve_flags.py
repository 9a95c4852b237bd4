"""The flags of ``sofastslam serve`` for resource limits and Zenoh security, each with a
``SOFASTSLAM_*`` environment variable (docs/limits.md, docs/security.md).

A flag given on the command line wins over its variable; an unset flag and variable keep the
default of :class:`~service.options.SessionOptions`. Every value is validated here with an error
naming the flag, the variable and what was expected (a limit is never clamped).
"""

from __future__ import annotations

import argparse
import math
import os
from dataclasses import dataclass
from pathlib import Path

from service.options import SessionOptions
from service.zenoh_security import DEFAULT_SERVICE_USER, ZenohSecurity, client_security, service_security

__all__ = [
    "LIMITS",
    "Limit",
    "add_limit_arguments",
    "session_options_from_args",
    "add_security_arguments",
    "zenoh_security_from_args",
    "demo_security",
    "add_crosscheck_arguments",
    "crosscheck_options_from_args",
    "SERVE_CROSSCHECK_EVERY_S",
    "add_worker_arguments",
    "worker_options_from_args",
]

#: ``serve``'s default period of the live cross-check (the library's SessionOptions default is 0: off)
SERVE_CROSSCHECK_EVERY_S = 60.0

_MIB = 1024 * 1024
_KIB = 1024


@dataclass(frozen=True)
class Limit:
    """One resource-limit flag: ``--flag`` / ``$env`` -> ``SessionOptions.<option>`` (value x ``scale``)."""

    flag: str
    env: str
    option: str
    scale: int  # bytes per unit (1 for counts and seconds)
    unit: str  # "" (a count), "MiB", "KiB" or "s"
    what: str

    @property
    def dest(self) -> str:
        return self.flag.lstrip("-").replace("-", "_")

    @property
    def integer(self) -> bool:
        return self.unit == ""

    def default_text(self) -> str:
        v = getattr(SessionOptions(), self.option) / self.scale
        return f"{v:g}" + (f" {self.unit}" if self.unit else "")

    def parse(self, raw: str) -> int | float:
        """The option's value for ``raw`` (a flag's or variable's text); ``ValueError`` naming both."""
        text = str(raw).strip()
        if self.integer:
            expected = "a whole number >= 1"
            ok = text.isdigit() and int(text) >= 1
            value: int | float = int(text) if ok else 0
        else:
            expected = f"a positive number of {self.unit}" if self.unit != "s" else "a positive number of seconds"
            try:
                f = float(text)
            except ValueError:
                f = math.nan
            ok = math.isfinite(f) and f > 0
            value = (f if self.unit == "s" else int(f * self.scale)) if ok else 0
            if ok and self.unit != "s" and value < 1:
                ok, expected = False, f"at least one byte ({1 / self.scale:.2g} {self.unit})"
        if not ok:
            raise ValueError(f"{self.flag} (${self.env}): expected {expected}, got {raw!r}")
        return value


LIMITS: tuple[Limit, ...] = (
    Limit("--max-particles", "SOFASTSLAM_MAX_PARTICLES", "max_particles", 1, "", "particles a config may ask for"),
    Limit("--max-sessions", "SOFASTSLAM_MAX_SESSIONS", "max_sessions", 1, "", "robot sessions alive at once"),
    Limit("--max-starts-per-minute", "SOFASTSLAM_MAX_STARTS_PER_MINUTE", "max_starts_per_minute", 1, "",
          "session starts and restarts per robot in any 60 s"),
    Limit("--queue-mb", "SOFASTSLAM_QUEUE_MB", "queue_bytes", _MIB, "MiB", "queued input payloads per session"),
    Limit("--total-queue-mb", "SOFASTSLAM_TOTAL_QUEUE_MB", "total_queue_bytes", _MIB, "MiB",
          "queued input payloads over all sessions"),
    Limit("--max-payload-kb", "SOFASTSLAM_MAX_PAYLOAD_KB", "max_payload_bytes", _KIB, "KiB",
          "largest payload on a config or data key"),
    Limit("--max-map-payload-kb", "SOFASTSLAM_MAX_MAP_PAYLOAD_KB", "max_map_payload_bytes", _KIB, "KiB",
          "largest payload on .../truth/map"),
    Limit("--stamp-horizon-s", "SOFASTSLAM_STAMP_HORIZON_S", "stamp_horizon_s", 1, "s",
          "how far a stamp may lie ahead of the session's last processed stamp"),
    Limit("--path-history-mb", "SOFASTSLAM_PATH_HISTORY_MB", "max_path_history_bytes", _MIB, "MiB",
          "memory of a session's best-particle path history"),
)



def add_limit_arguments(p: argparse.ArgumentParser) -> None:
    """The resource-limit flags (docs/limits.md); parsed by :func:`session_options_from_args`."""
    g = p.add_argument_group("resource limits (a config or message over a limit is rejected and counted, never clamped)")
    for lim in LIMITS:
        metavar = {"": "N", "s": "SECONDS", "MiB": "MB", "KiB": "KB"}[lim.unit]
        g.add_argument(lim.flag, dest=lim.dest, default=None, metavar=metavar,
                       help=f"{lim.what} (${lim.env}, default {lim.default_text()})")


def session_options_from_args(args: argparse.Namespace, **other: object) -> SessionOptions:
    """:class:`SessionOptions` from the limit flags (flag, else variable, else default) and ``other`` fields."""
    values: dict[str, object] = dict(other)
    for lim in LIMITS:
        raw = getattr(args, lim.dest, None)
        if raw is None:
            raw = os.environ.get(lim.env)
        if raw is not None:
            values[lim.option] = lim.parse(raw)
    return SessionOptions(**values)  # type: ignore[arg-type]


def _env(name: str) -> str | None:
    v = os.environ.get(name)
    return v if v else None


def _env_bool(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes", "on")


def add_security_arguments(p: argparse.ArgumentParser) -> None:
    """The Zenoh security flags (docs/security.md); parsed by :func:`zenoh_security_from_args`."""
    g = p.add_argument_group("zenoh security (docs/security.md)")
    g.add_argument("--zenoh-auth", type=Path, default=_env("SOFASTSLAM_ZENOH_AUTH"), metavar="FILE",
                   help="USER:PASSWORD lines, one per user: who may connect over Zenoh ($SOFASTSLAM_ZENOH_AUTH); "
                        "with it, or --token (user sofastslam, password = the token), Zenoh requires "
                        "user/password authentication and an access-control list")
    g.add_argument("--zenoh-user", default=_env("SOFASTSLAM_ZENOH_USER") or DEFAULT_SERVICE_USER,
                   help="the service's own zenoh user ($SOFASTSLAM_ZENOH_USER, default %(default)s); "
                        "always accepted and allowed to publish (the --demo robot uses it)")
    g.add_argument("--zenoh-password", default=_env("SOFASTSLAM_ZENOH_PASSWORD"),
                   help="the service's own zenoh password ($SOFASTSLAM_ZENOH_PASSWORD; prefer the variable); "
                        "default: the --zenoh-auth line of --zenoh-user, else the --token")
    g.add_argument("--zenoh-publishers", default=_env("SOFASTSLAM_ZENOH_PUBLISHERS"), metavar="USER[,USER]",
                   help="users allowed to put on sofastslam/robots/** ($SOFASTSLAM_ZENOH_PUBLISHERS; "
                        "default: every accepted user); the others may only read")
    g.add_argument("--zenoh-tls-cert", type=Path, default=_env("SOFASTSLAM_ZENOH_TLS_CERT"), metavar="PEM",
                   help="certificate for tls/HOST:PORT listen endpoints ($SOFASTSLAM_ZENOH_TLS_CERT; with --zenoh-tls-key)")
    g.add_argument("--zenoh-tls-key", type=Path, default=_env("SOFASTSLAM_ZENOH_TLS_KEY"), metavar="PEM",
                   help="the certificate's private key ($SOFASTSLAM_ZENOH_TLS_KEY)")
    g.add_argument("--zenoh-tls-ca", type=Path, default=_env("SOFASTSLAM_ZENOH_TLS_CA"), metavar="PEM",
                   help="CA whose certificates clients must present on tls/ endpoints: mutual TLS "
                        "($SOFASTSLAM_ZENOH_TLS_CA)")
    g.add_argument("--insecure-zenoh", action="store_true", default=_env_bool("SOFASTSLAM_INSECURE_ZENOH"),
                   help="allow listening beyond loopback with no Zenoh authentication (anyone who reaches the "
                        "port can start sessions and inject data) ($SOFASTSLAM_INSECURE_ZENOH=1)")


def _user_list(text: str | None) -> list[str] | None:
    if text is None:
        return None
    users = [u.strip() for u in text.split(",") if u.strip()]
    if not users:
        raise ValueError(f"--zenoh-publishers {text!r}: expected USER[,USER]")
    return users


def zenoh_security_from_args(args: argparse.Namespace) -> tuple[ZenohSecurity | None, bool]:
    """``(security, insecure)`` for ``ServiceConfig.zenoh_security`` / ``insecure_zenoh``."""
    sec = service_security(
        users_file=args.zenoh_auth,
        user=args.zenoh_user or DEFAULT_SERVICE_USER,
        password=args.zenoh_password or None,
        token=getattr(args, "token", None) or None,
        publishers=_user_list(args.zenoh_publishers),
        tls_cert=args.zenoh_tls_cert,
        tls_key=args.zenoh_tls_key,
        tls_ca=args.zenoh_tls_ca,
    )
    return sec, bool(args.insecure_zenoh)


def demo_security(sec: ZenohSecurity | None) -> ZenohSecurity | None:
    """The demo robot's client security: the service's own credentials (the demo connects over a
    loopback tcp/ endpoint, so no TLS files). ``ValueError`` when the service accepts users but has
    no own password for the demo to use."""
    if sec is None or not sec.authenticates:
        return None
    if sec.user is None or sec.password is None:
        raise ValueError(
            "--demo with --zenoh-auth: the demo robot connects as the service's own user; expected "
            f"--zenoh-password (or a line for user {DEFAULT_SERVICE_USER!r} in the --zenoh-auth file)"
        )
    return client_security(user=sec.user, password=sec.password)


def add_crosscheck_arguments(p: argparse.ArgumentParser) -> None:
    """``--crosscheck-every`` and ``--crosscheck-cpu`` (docs/crosscheck-live.md); parsed by
    :func:`crosscheck_options_from_args`."""
    g = p.add_argument_group("live GTSAM cross-check (docs/crosscheck-live.md)")
    g.add_argument("--crosscheck-every", default=None, metavar="SECONDS",
                   help="stream seconds between batch checks of every live session against the GTSAM smoother, "
                        "beside a causal iSAM2 reference; 0 turns the cross-check off "
                        f"($SOFASTSLAM_CROSSCHECK_EVERY, default {SERVE_CROSSCHECK_EVERY_S:g})")
    g.add_argument("--crosscheck-cpu", default=None, metavar="FRACTION",
                   help="CPU of the check worker, a fraction of one core in (0, 1]: it idles after each check "
                        f"to stay under it, at low OS priority ($SOFASTSLAM_CROSSCHECK_CPU, default "
                        f"{SessionOptions().crosscheck_cpu:g})")


def crosscheck_options_from_args(args: argparse.Namespace) -> dict[str, float]:
    """``crosscheck_every_s`` and ``crosscheck_cpu`` for :class:`SessionOptions` (flag, else variable, else
    ``serve``'s default); ``ValueError`` naming the flag, the variable and what was expected."""
    out: dict[str, float] = {}
    for flag, env, option, default, ok, expected in (
        ("--crosscheck-every", "SOFASTSLAM_CROSSCHECK_EVERY", "crosscheck_every_s", SERVE_CROSSCHECK_EVERY_S,
         lambda v: v >= 0, "seconds >= 0 (0 turns the cross-check off)"),
        ("--crosscheck-cpu", "SOFASTSLAM_CROSSCHECK_CPU", "crosscheck_cpu", SessionOptions().crosscheck_cpu,
         lambda v: 0 < v <= 1, "a fraction of one core in (0, 1]"),
    ):
        raw = getattr(args, flag.lstrip("-").replace("-", "_"), None)
        if raw is None:
            raw = _env(env)
        if raw is None:
            out[option] = default
            continue
        try:
            v = float(str(raw).strip())
        except ValueError:
            v = math.nan
        if not (math.isfinite(v) and ok(v)):
            raise ValueError(f"{flag} (${env}): expected {expected}, got {raw!r}")
        out[option] = v
    return out


def add_worker_arguments(p: argparse.ArgumentParser) -> None:
    """``--worker-threads`` (docs/live-performance.md); parsed by :func:`worker_options_from_args`."""
    p.add_argument("--worker-threads", default=None, metavar="N",
                   help="threads of the pool that runs every session's worker; 0 gives each session its own "
                        f"thread ($SOFASTSLAM_WORKER_THREADS, default {SessionOptions().worker_threads})")


def worker_options_from_args(args: argparse.Namespace) -> dict[str, int]:
    """``worker_threads`` for :class:`SessionOptions` (flag, else variable, else the default); ``ValueError``
    naming the flag and what was expected."""
    raw = getattr(args, "worker_threads", None)
    if raw is None:
        raw = _env("SOFASTSLAM_WORKER_THREADS")
    if raw is None:
        return {"worker_threads": SessionOptions().worker_threads}
    text = str(raw).strip()
    if not text.isdigit():
        raise ValueError(f"--worker-threads ($SOFASTSLAM_WORKER_THREADS): expected an integer >= 0 "
                         f"(0: a thread per session), got {raw!r}")
    return {"worker_threads": int(text)}
