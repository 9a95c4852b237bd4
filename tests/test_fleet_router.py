"""``sofastslam router``'s config checks (clients/cmd_router.py, docs/fleet.md): an open endpoint beyond
loopback is refused with the router's own remedies."""

from __future__ import annotations

import argparse

import pytest

from clients.cmd_router import register, router_config
from service.zenoh_config import listen_endpoints


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    return parser.parse_args(["router", *argv])


def test_an_open_endpoint_beyond_loopback_names_the_router_s_flags() -> None:
    with pytest.raises(ValueError) as err:
        router_config(_args("--listen", "tcp/0.0.0.0:17999"))
    text = str(err.value)
    assert text.startswith("router: listening on tcp/0.0.0.0:17999, beyond loopback, with no authentication")
    assert "--zenoh-config FILE" in text and "--insecure-zenoh" in text
    for flag in ("--token", "--zenoh-auth", "--zenoh-tls-cert"):  # serve's flags; the router has none of them
        assert flag not in text


def test_loopback_and_insecure_endpoints_are_accepted() -> None:
    assert listen_endpoints(router_config(_args("--listen", "tcp/127.0.0.1:17999"))) == ["tcp/127.0.0.1:17999"]
    cfg = router_config(_args("--listen", "tcp/0.0.0.0:17999", "--insecure-zenoh"))
    assert listen_endpoints(cfg) == ["tcp/0.0.0.0:17999"]


def test_user_password_authentication_in_the_config_protects_an_open_endpoint() -> None:
    cfg = router_config(_args("--listen", "tcp/0.0.0.0:17999",
                              "--cfg", 'transport/auth/usrpwd:{user:"r",password:"p",dictionary_file:"/dev/null"}'))
    assert listen_endpoints(cfg) == ["tcp/0.0.0.0:17999"]
