"""``sofastslam router --listen ENDPOINT...``: a Zenoh router where fleet instances and robots meet
(docs/fleet.md).

A Zenoh session in ``router`` mode (the eclipse-zenoh Python package routes like the upstream
``zenohd``, which a user may run instead): sessions in ``client`` mode that connect to it
(``serve --robots ... --zenoh-connect ENDPOINT``, robots with ``--cfg 'mode:"client"'``) exchange
data, queries and liveliness tokens through it. Multicast and gossip scouting are off; it listens
only where told, and listening beyond loopback without authentication is refused unless
``--insecure-zenoh`` (docs/security.md; ``--zenoh-config FILE`` carries users, ACL and TLS).
``--connect`` links it to other routers. It runs until Ctrl-C or SIGTERM, then closes the session.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from typing import Any

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("router", help="run a Zenoh router for a fleet of services and robots (docs/fleet.md)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--listen", nargs="+", required=True, metavar="ENDPOINT",
                   help="endpoints to listen on, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--connect", nargs="*", default=[], metavar="ENDPOINT", help="other routers to connect to")
    p.add_argument("--zenoh-config", default=None, metavar="FILE", help="zenoh JSON5 config file as the base")
    p.add_argument("--cfg", action="append", default=[], metavar="KEY:JSON5", help="zenoh config override, repeatable")
    p.add_argument("--insecure-zenoh", action="store_true",
                   help="allow listening beyond loopback without authentication")
    p.add_argument("--ready-file", default=None, help="write this file once the router listens (scripts, tests)")
    p.set_defaults(func=run)


def router_config(args: argparse.Namespace) -> Any:
    """The router's zenoh.Config (ValueError naming the flag for a bad endpoint or override).

    An endpoint beyond loopback with no authentication in the config is refused with the router's
    own remedies (its ``--zenoh-config`` file, not ``serve``'s ``--zenoh-auth``/``--token`` flags).
    """
    from service.zenoh_config import make_config, unprotected_endpoints

    for ep in [*args.listen, *args.connect]:
        proto, sep, addr = ep.partition("/")
        if not sep or not proto or not addr:
            raise ValueError(f"router: endpoint {ep!r}: expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447")
    cfg = make_config(mode="router", listen=args.listen, connect=args.connect, config_file=args.zenoh_config,
                      overrides=[*args.cfg, 'mode:"router"'], insecure=True)
    open_eps = unprotected_endpoints(cfg)
    if open_eps and not args.insecure_zenoh:
        raise ValueError(
            f"router: listening on {', '.join(open_eps)}, beyond loopback, with no authentication configured; "
            "expected --zenoh-config FILE with user/password authentication (transport/auth/usrpwd) or mutual "
            "TLS on tls/ endpoints (docs/security.md), a loopback endpoint such as tcp/127.0.0.1:7447, or "
            "--insecure-zenoh to accept an open Zenoh port"
        )
    return cfg


def run(args: argparse.Namespace) -> int:
    import zenoh

    from service.zenoh_config import exposure_warnings

    cfg = router_config(args)
    for w in exposure_warnings(cfg):
        log.warning("%s", w)
    stop = threading.Event()
    old = {s: signal.signal(s, lambda _s, _f: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            session = zenoh.open(cfg)
        except Exception as exc:  # noqa: BLE001 - zenoh's ZError: one line naming the endpoint's problem
            raise ValueError(f"router: cannot start: {exc}") from None
        try:
            print(f"sofastslam router {session.zid()} listening on {' '.join(args.listen)}; Ctrl-C stops it", flush=True)
            if args.ready_file:
                with open(args.ready_file, "w") as f:
                    f.write("ready\n")
            while not stop.wait(0.5):
                pass
        finally:
            session.close()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    print("sofastslam router stopped", flush=True)
    return 0
