"""``sofastslam serve``'s resource-limit and Zenoh security flags and their variables (parsing only;
nothing is started). docs/limits.md and docs/security.md describe them."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import pytest

from clients.cli import build_parser
from clients.serve_flags import (
    LIMITS,
    SERVE_CROSSCHECK_EVERY_S,
    demo_security,
    session_options_from_args,
    zenoh_security_from_args,
)
from service.options import SessionOptions
from service.zenoh_config import ZenohExposureError, make_config
from service.zenoh_security import ZenohSecurity

MIB, KIB = 1024 * 1024, 1024


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    for k in list(os.environ):
        if k.startswith("SOFASTSLAM_"):
            monkeypatch.delenv(k)


def _args(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(["serve", *argv])


def test_every_limit_flag_names_a_session_option() -> None:
    names = {f.name for f in dataclasses.fields(SessionOptions)}
    assert {lim.option for lim in LIMITS} <= names
    assert len({lim.flag for lim in LIMITS}) == len({lim.env for lim in LIMITS}) == len(LIMITS) == 9
    for lim in LIMITS:
        assert lim.env == "SOFASTSLAM_" + lim.flag.lstrip("-").replace("-", "_").upper()


def test_limits_default_to_session_options() -> None:
    assert session_options_from_args(_args()) == SessionOptions()
    assert session_options_from_args(_args(), keep_recordings=3) == SessionOptions(keep_recordings=3)


def test_limit_flags_and_variables(monkeypatch: pytest.MonkeyPatch) -> None:
    argv = ["--max-particles", "2000", "--max-sessions", "8", "--max-starts-per-minute", "2", "--queue-mb", "1.5",
            "--total-queue-mb", "100", "--max-payload-kb", "64", "--max-map-payload-kb", "2048",
            "--stamp-horizon-s", "60.5", "--path-history-mb", "32"]
    o = session_options_from_args(_args(*argv))
    assert (o.max_particles, o.max_sessions, o.max_starts_per_minute) == (2000, 8, 2)
    assert (o.queue_bytes, o.total_queue_bytes) == (int(1.5 * MIB), 100 * MIB)
    assert (o.max_payload_bytes, o.max_map_payload_bytes) == (64 * KIB, 2048 * KIB)
    assert o.stamp_horizon_s == 60.5 and o.max_path_history_bytes == 32 * MIB
    # each variable alone
    for lim, value, expected in (
        (LIMITS[0], "7", 7), (LIMITS[3], "2", 2 * MIB), (LIMITS[5], "1", KIB), (LIMITS[7], "10", 10.0),
    ):
        monkeypatch.setenv(lim.env, value)
        assert getattr(session_options_from_args(_args()), lim.option) == expected
        # the flag wins over the variable
        assert getattr(session_options_from_args(_args(lim.flag, value + "0")), lim.option) == lim.parse(value + "0")
        monkeypatch.delenv(lim.env)


@pytest.mark.parametrize("flag,bad", [
    ("--max-particles", "0"), ("--max-particles", "1.5"), ("--max-particles", "-3"), ("--max-particles", "many"),
    ("--max-sessions", "true"), ("--max-starts-per-minute", ""), ("--queue-mb", "0"), ("--queue-mb", "nan"),
    ("--total-queue-mb", "inf"), ("--max-payload-kb", "-1"), ("--max-map-payload-kb", "x"),
    ("--stamp-horizon-s", "0"), ("--stamp-horizon-s", "inf"), ("--path-history-mb", "1e-9"),
])
def test_bad_limits_name_the_flag_the_variable_and_the_expectation(flag: str, bad: str) -> None:
    env = "SOFASTSLAM_" + flag.lstrip("-").replace("-", "_").upper()
    with pytest.raises(ValueError) as err:
        session_options_from_args(_args(flag, bad))
    text = str(err.value)
    assert flag in text and env in text and "expected" in text and repr(bad) in text


def test_bad_limit_in_a_variable_is_reported_too(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SOFASTSLAM_MAX_SESSIONS", "lots")
    with pytest.raises(ValueError, match=r"--max-sessions \(\$SOFASTSLAM_MAX_SESSIONS\): expected a whole number"):
        session_options_from_args(_args())


def test_no_security_by_default() -> None:
    assert zenoh_security_from_args(_args()) == (None, False)


def test_token_implies_zenoh_user_password(monkeypatch: pytest.MonkeyPatch) -> None:
    sec, insecure = zenoh_security_from_args(_args("--token", "tok"))
    assert sec is not None and not insecure
    assert (sec.user, sec.password, sec.users, sec.publishers) == ("sofastslam", "tok", (("sofastslam", "tok"),),
                                                                    ("sofastslam",))
    monkeypatch.setenv("SOFASTSLAM_TOKEN", "from-env")
    monkeypatch.setenv("SOFASTSLAM_ZENOH_USER", "svc")
    sec, _ = zenoh_security_from_args(_args())
    assert sec is not None and sec.users == (("svc", "from-env"),)
    assert demo_security(sec) == ZenohSecurity(user="svc", password="from-env")


def test_security_flags_and_variables(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    users = tmp_path / "users.txt"
    users.write_text("robot1:one\nrobot2:two\nviewer:three\n")
    sec, _ = zenoh_security_from_args(_args("--zenoh-auth", str(users), "--zenoh-publishers", "robot1, robot2",
                                            "--zenoh-password", "own", "--token", "http-only"))
    assert sec is not None
    assert dict(sec.users) == {"robot1": "one", "robot2": "two", "viewer": "three", "sofastslam": "own"}
    assert sec.publishers == ("robot1", "robot2", "sofastslam")
    monkeypatch.setenv("SOFASTSLAM_ZENOH_AUTH", str(users))
    monkeypatch.setenv("SOFASTSLAM_ZENOH_PUBLISHERS", "viewer")
    monkeypatch.setenv("SOFASTSLAM_ZENOH_PASSWORD", "own2")
    monkeypatch.setenv("SOFASTSLAM_INSECURE_ZENOH", "1")
    sec, insecure = zenoh_security_from_args(_args())
    assert sec is not None and insecure and sec.publishers == ("sofastslam", "viewer")
    assert dict(sec.users)["sofastslam"] == "own2"
    with pytest.raises(ValueError, match="--zenoh-publishers"):
        zenoh_security_from_args(_args("--zenoh-publishers", " , "))
    monkeypatch.setenv("SOFASTSLAM_ZENOH_PUBLISHERS", "nobody")
    with pytest.raises(ValueError, match="nobody"):
        zenoh_security_from_args(_args())


def test_demo_needs_the_services_own_credentials(tmp_path: Path) -> None:
    users = tmp_path / "users.txt"
    users.write_text("robot1:one\n")
    sec, _ = zenoh_security_from_args(_args("--zenoh-auth", str(users)))
    assert sec is not None and sec.user is None
    with pytest.raises(ValueError, match="--demo.*--zenoh-password"):
        demo_security(sec)
    assert demo_security(None) is None


def test_tls_flags(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    for name in ("cert.pem", "key.pem", "ca.pem"):
        (tmp_path / name).write_text("-----BEGIN CERTIFICATE-----\n")
    monkeypatch.setenv("SOFASTSLAM_ZENOH_TLS_CERT", str(tmp_path / "cert.pem"))
    monkeypatch.setenv("SOFASTSLAM_ZENOH_TLS_KEY", str(tmp_path / "key.pem"))
    sec, _ = zenoh_security_from_args(_args())
    assert sec is not None and sec.tls_certificate == tmp_path / "cert.pem" and not sec.mtls and not sec.authenticates
    cfg = make_config(listen=["tls/127.0.0.1:7447"], security=sec)
    tls = json.loads(cfg.get_json("transport/link/tls"))
    assert (tls["listen_certificate"], tls["listen_private_key"]) == (str(tmp_path / "cert.pem"), str(tmp_path / "key.pem"))
    with pytest.raises(ZenohExposureError):  # TLS alone encrypts, it does not authenticate
        make_config(listen=["tls/0.0.0.0:7447"], security=sec)
    sec, _ = zenoh_security_from_args(_args("--zenoh-tls-ca", str(tmp_path / "ca.pem")))
    assert sec is not None and sec.mtls
    make_config(listen=["tls/0.0.0.0:7447"], security=sec)  # mutual TLS authenticates tls/ links
    with pytest.raises(ValueError, match="--zenoh-tls-ca"):
        zenoh_security_from_args(_args("--zenoh-tls-ca", str(tmp_path / "missing.pem")))
    monkeypatch.delenv("SOFASTSLAM_ZENOH_TLS_KEY")
    with pytest.raises(ValueError, match="--zenoh-tls-key"):
        zenoh_security_from_args(_args())


def test_client_flags() -> None:
    from clients.publish import security_from_args

    sim = build_parser().parse_args(["simulate", "--publish", "--zenoh-user", "robot1", "--zenoh-password", "pw"])
    assert security_from_args(sim) == ZenohSecurity(user="robot1", password="pw")
    replay = build_parser().parse_args(["replay", "run.mcap"])
    assert security_from_args(replay) is None
    with pytest.raises(ValueError, match="--zenoh-password"):
        security_from_args(build_parser().parse_args(["replay", "run.mcap", "--zenoh-user", "robot1"]))


def test_client_flags_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    from clients.publish import security_from_args

    monkeypatch.setenv("SOFASTSLAM_ZENOH_PASSWORD", "pw")
    assert security_from_args(build_parser().parse_args(["replay", "run.mcap"])) == ZenohSecurity(
        user="sofastslam", password="pw")


def test_serve_refuses_an_open_zenoh_port_before_starting(tmp_path: Path) -> None:
    from clients.cmd_serve import config_from_args

    with pytest.raises(ZenohExposureError, match="tcp/0.0.0.0:7447.*--insecure-zenoh"):
        config_from_args(_args("--zenoh-listen", "tcp/0.0.0.0:7447"))
    config_from_args(_args("--zenoh-listen", "tcp/0.0.0.0:7447", "--insecure-zenoh"))
    config_from_args(_args("--zenoh-listen", "tcp/0.0.0.0:7447", "--token", "tok"))
    with pytest.raises(ValueError, match="--zenoh-tls-cert"):
        config_from_args(_args("--zenoh-listen", "tls/127.0.0.1:7447"))
    users = tmp_path / "users.txt"
    users.write_text("robot1:one\n")
    with pytest.raises(ValueError, match="--demo"):
        config_from_args(_args("--demo", "--zenoh-auth", str(users)))
    config_from_args(_args("--demo", "--zenoh-auth", str(users), "--zenoh-password", "own"))
    with pytest.raises(ValueError, match="--max-particles"):
        config_from_args(_args("--max-particles", "0"))
    assert config_from_args(_args("--max-particles", "12")).session_options.max_particles == 12


def test_config_from_args_carries_the_security_and_limits(tmp_path: Path) -> None:
    from clients.cmd_serve import config_from_args

    cfg = config_from_args(_args())
    assert cfg.zenoh_security is None and cfg.insecure_zenoh is False
    assert cfg.session_options == SessionOptions(crosscheck_every_s=SERVE_CROSSCHECK_EVERY_S)
    assert config_from_args(_args("--worker-threads", "0")).session_options.worker_threads == 0
    with pytest.raises(ValueError, match="--worker-threads"):
        config_from_args(_args("--worker-threads", "-1"))
    cfg = config_from_args(_args("--token", "tok", "--queue-mb", "8", "--keep-recordings", "2"))
    assert cfg.zenoh_security == zenoh_security_from_args(_args("--token", "tok"))[0]
    assert cfg.zenoh_security is not None and cfg.zenoh_security.users == (("sofastslam", "tok"),)
    assert cfg.session_options == SessionOptions(queue_bytes=8 * MIB, keep_recordings=2,
                                                 crosscheck_every_s=SERVE_CROSSCHECK_EVERY_S)
    cfg = config_from_args(_args("--zenoh-listen", "tcp/0.0.0.0:7447", "--insecure-zenoh"))
    assert cfg.insecure_zenoh is True and cfg.zenoh_security is None
