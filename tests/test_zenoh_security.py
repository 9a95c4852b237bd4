"""Zenoh authentication, access control and TLS with real sessions on loopback (docs/security.md).

The service side is a peer listening with ``make_config(security=service_security(...))``, a
subscriber on ``sofastslam/robots/**`` and a ``state`` queryable answering the number of samples
received so far. A query on the same client session after its puts is the barrier: zenoh keeps
a transport's messages in order, so once the reply is in, the puts before it were delivered or
dropped.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from service.zenoh_config import (
    ZenohExposureError,
    exposure_warnings,
    free_endpoint,
    free_port,
    make_config,
    unprotected_endpoints,
)
from service.zenoh_peers import PeerMonitor
from service.zenoh_security import (
    KEY_PREFIX,
    ZenohSecurity,
    access_control_json,
    client_security,
    parse_users,
    read_users_file,
    service_security,
)

CONNECT_TIMEOUT_S = 30.0  # a loaded 2-core machine: generous, polled
REFUSED_WAIT_S = 2.0  # a refused client retries about once a second; two tries must all fail
STATE_KEY = "sofastslam/slam/r1/state"
CONTROL_KEY = "sofastslam/robots/r1/control"


class FakeService:
    """The service's Zenoh side: a subscriber on the robots' input and a state queryable."""

    def __init__(self, cfg: zenoh.Config) -> None:
        self.session = zenoh.open(cfg)
        self.got: list[str] = []
        self._lock = threading.Lock()
        self.monitor = PeerMonitor(self.session)
        self.session.declare_subscriber(f"{KEY_PREFIX}/robots/**", self._on_sample)
        self.session.declare_queryable(STATE_KEY, self._on_query)

    def _on_sample(self, sample: Any) -> None:
        with self._lock:
            self.got.append(sample.payload.to_string())

    def _on_query(self, query: Any) -> None:
        with self._lock:
            n = len(self.got)
        query.reply(STATE_KEY, json.dumps({"received": n}))

    def received(self) -> list[str]:
        with self._lock:
            return list(self.got)

    def close(self) -> None:
        self.monitor.close()
        self.session.close()


def _users_file(tmp_path: Path, text: str, name: str = "zenoh-users.txt") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _wait_peers(zs: Any, timeout: float = CONNECT_TIMEOUT_S) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        n = len(list(zs.info.peers_zid()))
        if n:
            return n
        time.sleep(0.02)
    return 0


def _barrier(zs: Any) -> dict[str, int] | None:
    """The state queryable's answer over the client's transport (None: no answer)."""
    for reply in zs.get(STATE_KEY, timeout=10.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_string())
    return None


def _wait_for(pred: Any, timeout: float = CONNECT_TIMEOUT_S) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


@pytest.fixture
def secured(tmp_path: Path) -> Iterator[tuple[FakeService, str]]:
    """A service listening with auth + ACL: users robot1 (publisher) and viewer (not a publisher)."""
    users = _users_file(tmp_path, "# who may connect\nrobot1:r1-secret\nviewer:v:with:colons\n")
    sec = service_security(users_file=users, password="svc-secret", publishers=["robot1"])
    assert sec is not None
    ep = free_endpoint()
    svc = FakeService(make_config(listen=[ep], security=sec))
    try:
        yield svc, ep
    finally:
        svc.close()


def _client(ep: str, user: str | None, password: str | None, **tls: Any) -> Any:
    return zenoh.open(make_config(connect=[ep], security=client_security(user=user, password=password, **tls)))


def test_authorised_publisher_streams_and_others_are_refused(secured: tuple[FakeService, str]) -> None:
    svc, ep = secured
    # 1. an authorised publisher: its puts arrive, in order
    zs = _client(ep, "robot1", "r1-secret")
    try:
        assert _wait_peers(zs) == 1
        pub = zs.declare_publisher(CONTROL_KEY, congestion_control=zenoh.CongestionControl.BLOCK)
        assert _wait_for(lambda: pub.matching_status.matching)
        for i in range(20):
            pub.put(f"robot1-{i}")
        assert _barrier(zs) is not None
        assert _wait_for(lambda: len(svc.received()) == 20)
        assert svc.received() == [f"robot1-{i}" for i in range(20)]
    finally:
        zs.close()
    assert _wait_for(lambda: svc.monitor.stats()["transports_closed"] == 1)
    opened_before = svc.monitor.stats()["transports_opened"]
    assert opened_before == 1

    # 2. a wrong password, an unknown user, no credentials: no transport, nothing delivered
    for user, password in (("robot1", "wrong"), ("mallory", "r1-secret"), (None, None)):
        zs = _client(ep, user, password)
        try:
            time.sleep(REFUSED_WAIT_S)
            assert list(zs.info.peers_zid()) == [], (user, password)
            zs.put(CONTROL_KEY, f"refused-{user}")
            assert list(zs.get(STATE_KEY, timeout=0.5)) == []  # nobody to ask: no route at all
        finally:
            zs.close()
    assert svc.monitor.stats()["transports_opened"] == opened_before  # refused handshakes open none

    # 3. a valid user that is not a publisher: connected and may read, but its puts are denied
    zs = _client(ep, "viewer", "v:with:colons")
    try:
        assert _wait_peers(zs) == 1
        pub = zs.declare_publisher(CONTROL_KEY, congestion_control=zenoh.CongestionControl.BLOCK)
        for i in range(20):
            pub.put(f"viewer-{i}")
            zs.put(f"{KEY_PREFIX}/robots/r2/config", "{}")
        answer = _barrier(zs)  # queries on sofastslam/slam/** are allowed for every authenticated user
        assert answer == {"received": 20}
        assert not pub.matching_status.matching  # the ACL does not even tell it where the service subscribes
    finally:
        zs.close()
    assert svc.received() == [f"robot1-{i}" for i in range(20)]
    assert svc.monitor.stats()["transports_opened"] == opened_before + 1


def test_ingress_rule_alone_denies_a_peer_that_knows_the_route(tmp_path: Path) -> None:
    """Defence in depth: even when the subscriber is announced to a non-publisher, its puts are dropped."""
    users = {"robot1": "r1-secret", "viewer": "v-secret"}
    sec = service_security(users_file=_users_file(tmp_path, "".join(f"{u}:{p}\n" for u, p in users.items())),
                           publishers=["robot1"])
    assert sec is not None
    acl = access_control_json(["robot1"])
    for policy in acl["policies"]:
        if policy["id"] == "read":
            policy["rules"].append("robots_route")  # announce the subscriber to everyone
    ep = free_endpoint()
    svc = FakeService(make_config(listen=[ep], security=sec, overrides=[f"access_control:{json.dumps(acl)}"]))
    try:
        zs = _client(ep, "viewer", "v-secret")
        try:
            assert _wait_peers(zs) == 1
            pub = zs.declare_publisher(CONTROL_KEY, congestion_control=zenoh.CongestionControl.BLOCK)
            assert _wait_for(lambda: pub.matching_status.matching)  # it knows the route now
            for i in range(20):
                pub.put(f"viewer-{i}")
            assert _barrier(zs) == {"received": 0}
        finally:
            zs.close()
        zs = _client(ep, "robot1", "r1-secret")
        try:
            assert _wait_peers(zs) == 1
            pub = zs.declare_publisher(CONTROL_KEY, congestion_control=zenoh.CongestionControl.BLOCK)
            assert _wait_for(lambda: pub.matching_status.matching)
            pub.put("robot1-0")
            assert _barrier(zs) is not None
            assert _wait_for(lambda: svc.received() == ["robot1-0"])
        finally:
            zs.close()
    finally:
        svc.close()


def test_token_alone_gives_user_sofastslam_with_the_token_as_password() -> None:
    sec = service_security(token="tok-123")
    assert sec is not None and sec.users == (("sofastslam", "tok-123"),) and sec.publishers == ("sofastslam",)
    assert "tok-123" not in repr(sec) and "tok-123" not in sec.describe()
    ep = free_endpoint()
    svc = FakeService(make_config(listen=[ep], security=sec))
    try:
        for password, expected in (("not-the-token", 0), ("tok-123", 1)):
            zs = _client(ep, None, password)  # client user defaults to sofastslam
            try:
                n = _wait_peers(zs, CONNECT_TIMEOUT_S if expected else REFUSED_WAIT_S)
                assert n == expected
                if expected:
                    pub = zs.declare_publisher(CONTROL_KEY, congestion_control=zenoh.CongestionControl.BLOCK)
                    assert _wait_for(lambda: pub.matching_status.matching)
                    pub.put("x")
                    assert _barrier(zs) is not None
                    assert _wait_for(lambda: svc.received() == ["x"])
            finally:
                zs.close()
    finally:
        svc.close()


def test_credentials_against_an_open_service_do_not_connect() -> None:
    """zenoh's handshake needs both sides to speak user/password: a client with credentials and a
    service without authentication do not connect (docs/security.md says so)."""
    ep = free_endpoint()
    svc = FakeService(make_config(listen=[ep]))
    try:
        zs = _client(ep, "robot1", "r1-secret")
        try:
            assert _wait_peers(zs, REFUSED_WAIT_S) == 0
        finally:
            zs.close()
        zs = _client(ep, None, None)
        try:
            assert _wait_peers(zs) == 1
        finally:
            zs.close()
    finally:
        svc.close()


# ------------------------------------------------------------------------------------------------
# TLS (a CA and a leaf certificate made with the openssl CLI in the test)
# ------------------------------------------------------------------------------------------------
def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    if shutil.which("openssl") is None:
        pytest.skip("no openssl CLI to make test certificates")
    d = tmp_path_factory.mktemp("pki")
    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
    _openssl("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", "/CN=sofastslam test CA",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign", cwd=d)
    (d / "leaf.cnf").write_text("basicConstraints=CA:FALSE\nsubjectAltName=DNS:localhost,IP:127.0.0.1\n"
                                "extendedKeyUsage=serverAuth,clientAuth\nkeyUsage=digitalSignature\n")
    for name in ("server", "client"):
        _openssl("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}", cwd=d)
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
                 "-out", f"{name}.pem", "-days", "2", "-extfile", "leaf.cnf", cwd=d)
    return {k: d / f for k, f in (("ca", "ca.pem"), ("cert", "server.pem"), ("key", "server.key"),
                                  ("client_cert", "client.pem"), ("client_key", "client.key"))}


def _tls_endpoint() -> str:
    return f"tls/127.0.0.1:{free_port()}"


def test_tls_with_authentication(pki: dict[str, Path]) -> None:
    sec = service_security(token="tok", tls_cert=pki["cert"], tls_key=pki["key"])
    assert sec is not None and not sec.mtls
    ep = _tls_endpoint()
    svc = FakeService(make_config(listen=[ep], security=sec))
    try:
        zs = _client(ep, "sofastslam", "tok")  # no CA: the service's certificate is not trusted
        try:
            assert _wait_peers(zs, REFUSED_WAIT_S) == 0
        finally:
            zs.close()
        zs = _client(ep, "sofastslam", "tok", tls_ca=pki["ca"])
        try:
            assert _wait_peers(zs) == 1
            assert all(link.src.startswith("tls/") for link in svc.session.info.links())
            pub = zs.declare_publisher(CONTROL_KEY, congestion_control=zenoh.CongestionControl.BLOCK)
            assert _wait_for(lambda: pub.matching_status.matching)
            pub.put("over-tls")
            assert _barrier(zs) is not None
            assert _wait_for(lambda: svc.received() == ["over-tls"])
        finally:
            zs.close()
    finally:
        svc.close()


def test_mutual_tls_counts_as_authentication_on_tls_endpoints_only(pki: dict[str, Path]) -> None:
    sec = service_security(tls_cert=pki["cert"], tls_key=pki["key"], tls_ca=pki["ca"])
    assert sec is not None and sec.mtls and not sec.authenticates
    wide_tls = f"tls/0.0.0.0:{free_port()}"
    assert unprotected_endpoints(make_config(listen=[wide_tls], security=sec)) == []
    with pytest.raises(ZenohExposureError, match="tcp/0.0.0.0"):
        make_config(listen=[wide_tls, "tcp/0.0.0.0:7447"], security=sec)
    ep = _tls_endpoint()
    svc = FakeService(make_config(listen=[ep], security=sec))
    try:
        zs = _client(ep, None, None, tls_ca=pki["ca"])  # no client certificate: refused
        try:
            assert _wait_peers(zs, REFUSED_WAIT_S) == 0
        finally:
            zs.close()
        zs = _client(ep, None, None, tls_ca=pki["ca"], tls_cert=pki["client_cert"], tls_key=pki["client_key"])
        try:
            assert _wait_peers(zs) == 1
        finally:
            zs.close()
    finally:
        svc.close()


def test_tls_endpoint_without_certificate_is_refused_naming_the_flags() -> None:
    with pytest.raises(ValueError, match="--zenoh-tls-cert"):
        make_config(listen=[_tls_endpoint()])


# ------------------------------------------------------------------------------------------------
# the exposure rule and the pieces, without sessions
# ------------------------------------------------------------------------------------------------
def test_listening_beyond_loopback_needs_authentication_or_insecure(tmp_path: Path) -> None:
    with pytest.raises(ZenohExposureError) as err:
        make_config(listen=["tcp/0.0.0.0:7447"])
    text = str(err.value)
    assert "tcp/0.0.0.0:7447" in text and "--zenoh-auth" in text and "--token" in text and "--insecure-zenoh" in text
    assert isinstance(err.value, ValueError)
    for ep in ("tcp/[::]:7447", "tcp/192.168.1.2:7447", "udp/0.0.0.0:7447"):
        with pytest.raises(ZenohExposureError, match="beyond loopback"):
            make_config(listen=[ep])
    # per-mode endpoint lists from a file are resolved for the file's mode
    f = tmp_path / "z.json5"
    f.write_text('{mode: "peer", listen: {endpoints: {router: ["tcp/127.0.0.1:1"], peer: ["tcp/0.0.0.0:2"]}}}')
    with pytest.raises(ZenohExposureError, match="tcp/0.0.0.0:2"):
        make_config(config_file=f)
    # insecure: allowed, and the warning names the endpoint
    cfg = make_config(listen=["tcp/0.0.0.0:7447"], insecure=True)
    (w,) = exposure_warnings(cfg)
    assert "tcp/0.0.0.0:7447" in w and "--insecure-zenoh" in w
    # loopback needs nothing; authentication (flags or the config's own keys) is enough
    assert exposure_warnings(make_config(listen=["tcp/127.0.0.1:7447", "tcp/[::1]:7448"])) == []
    make_config(listen=["tcp/0.0.0.0:7447"], security=service_security(token="t"))
    make_config(listen=["tcp/0.0.0.0:7447"], overrides=['transport/auth/usrpwd/user:"u"', 'transport/auth/usrpwd/password:"p"'])
    # TLS without client certificates encrypts but does not authenticate
    assert unprotected_endpoints(make_config(listen=["tls/0.0.0.0:7447"], insecure=True,
                                             overrides=['transport/link/tls/listen_certificate:"c"',
                                                        'transport/link/tls/listen_private_key:"k"'])) == ["tls/0.0.0.0:7447"]


def test_service_security_from_flags(tmp_path: Path) -> None:
    f = _users_file(tmp_path, "robot1:a\nrobot2:b\nsofastslam:own\n")
    assert service_security() is None
    sec = service_security(users_file=f)
    assert sec is not None
    assert dict(sec.users) == {"robot1": "a", "robot2": "b", "sofastslam": "own"}
    assert sec.user == "sofastslam" and sec.password == "own"  # the file's entry for the own user
    assert sec.publishers == ("robot1", "robot2", "sofastslam")  # default: every accepted user
    sec = service_security(users_file=f, publishers=["robot2"], token="ignored-with-a-file")
    assert sec is not None and sec.publishers == ("robot2", "sofastslam")
    assert dict(sec.users)["sofastslam"] == "own"
    f2 = _users_file(tmp_path, "robot1:a\n", "other-users.txt")
    sec = service_security(users_file=f2, token="t")
    assert sec is not None and sec.user is None and dict(sec.users) == {"robot1": "a"}  # a file replaces the token
    sec = service_security(users_file=f2, user="svc", password="pw")
    assert sec is not None and dict(sec.users) == {"robot1": "a", "svc": "pw"} and sec.publishers == ("robot1", "svc")
    with pytest.raises(ValueError, match="another password"):
        service_security(users_file=f, password="different")
    with pytest.raises(ValueError, match="mallory"):
        service_security(users_file=f, publishers=["mallory"])
    with pytest.raises(ValueError, match="needs user/password"):
        service_security(publishers=["robot1"])
    with pytest.raises(ValueError, match="--zenoh-tls-cert"):
        service_security(tls_cert=tmp_path / "missing.pem", tls_key=tmp_path / "missing.key")
    (tmp_path / "c.pem").write_text("x")
    with pytest.raises(ValueError, match="both"):
        service_security(tls_cert=tmp_path / "c.pem")
    cfg = make_config(listen=["tcp/127.0.0.1:7447"], security=service_security(users_file=f, publishers=["robot1"]))
    acl = json.loads(cfg.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["publishers"]["usernames"] == ["robot1", "sofastslam"]
    usr = json.loads(cfg.get_json("transport/auth/usrpwd"))
    assert usr["user"] == "sofastslam" and usr["password"] == "own"
    # the dictionary zenoh reads holds exactly the accepted users (in memory, not next to the data)
    assert parse_users(Path(usr["dictionary_file"]).read_text()) == {"robot1": "a", "robot2": "b", "sofastslam": "own"}


def test_users_file_errors_name_the_line(tmp_path: Path) -> None:
    assert parse_users("a:b\n\n# c:d\n  e : f:g \n") == {"a": "b", "e": "f:g"}
    for text, match in (("nocolon\n", "line 1: expected USER:PASSWORD"), ("a:b\na:c\n", "line 2.*twice"),
                        ("ok:1\nbad user:x\n", "line 2.*zenoh user"), ("a:\n", "line 1.*non-empty password")):
        with pytest.raises(ValueError, match=match):
            parse_users(text)
    with pytest.raises(ValueError, match="no USER:PASSWORD"):
        read_users_file(_users_file(tmp_path, "# nobody\n"))
    with pytest.raises(ValueError, match="cannot read"):
        read_users_file(tmp_path / "missing.txt")


def test_client_security_and_validation() -> None:
    assert client_security() is None
    sec = client_security(password="p")
    assert sec is not None and sec.user == "sofastslam" and not sec.authenticates and sec.publishers is None
    with pytest.raises(ValueError, match="--zenoh-password"):
        client_security(user="robot1")
    with pytest.raises(ValueError, match="both a user and a password"):
        ZenohSecurity(user="u")
    with pytest.raises(ValueError, match="zenoh user"):
        ZenohSecurity(user="a:b", password="p")
    with pytest.raises(ValueError, match="whitespace"):
        ZenohSecurity(user="a", password=" p")
    with pytest.raises(ValueError, match="needs --zenoh-tls-ca"):
        ZenohSecurity(mtls=True)


def test_key_prefix_is_the_sessions() -> None:
    from service.session import KEY_PREFIX as SESSION_KEY_PREFIX

    assert KEY_PREFIX == SESSION_KEY_PREFIX


# ------------------------------------------------------------------------------------------------
# the live service behind the ACL: everything it needs still works, nobody else may feed it
# ------------------------------------------------------------------------------------------------
LIVE_WAIT_S = 300.0  # a cold numba compile on a busy 2-core machine


def test_live_service_with_a_token_streams_for_publishers_only(tmp_path: Path) -> None:
    from _live import assert_same_estimate, offline, scenario, stream
    from clients.publish import open_client_session, publish_messages, query_status
    from service.ingest import LiveService
    from service.messages import PoseEstimate, parse
    from service.options import SessionOptions

    users = _users_file(tmp_path, "viewer:view-secret\n")
    sec = service_security(users_file=users, password="tok", publishers=[])  # publishers: the service's own user
    assert sec is not None and sec.publishers == ("sofastslam",)
    ep = free_endpoint()
    svc = LiveService(make_config(listen=[ep], security=sec), tmp_path, SessionOptions(map_period_s=0.05))
    try:
        cfg, seq = scenario("zs1", n_controls=80)
        # a viewer: authenticated, may read the outputs, may not feed the service
        poses: list[bytes] = []
        with open_client_session([ep], security=client_security(user="viewer", password="view-secret")) as viewer:
            sub = viewer.declare_subscriber("sofastslam/slam/zs1/pose", lambda s: poses.append(s.payload.to_bytes()))
            assert _wait_peers(viewer) == 1
            for msg in stream(*scenario("intruder", n_controls=16)):
                key = "config" if type(msg).__name__ == "RunConfig" else ("control" if type(msg).__name__ == "Control"
                                                                          else None)
                if key:
                    viewer.put(f"sofastslam/robots/intruder/{key}", msg.to_json())
            assert query_status(viewer, "intruder", timeout=2.0) is None  # no session was started
            # the publisher (the token's user) streams; its flow control reads the state queryable
            with open_client_session([ep], security=client_security(password="tok")) as robot:
                res = publish_messages(robot, stream(cfg, seq), rate=0, window=200, wait_timeout=LIVE_WAIT_S,
                                       config_timeout=LIVE_WAIT_S)
            assert res.completed and res.status is not None
            assert res.status.received == res.sent_data and not res.status.rejected and not res.status.dropped
            st = query_status(viewer, "zs1", timeout=5.0)  # the viewer reads the state too
            assert st is not None and st.controls_processed == seq.n_controls
            assert _wait_for(lambda: bool(poses) and parse(PoseEstimate, poses[-1]).update_index
                             == seq.n_controls + seq.n_epochs, 10.0)
            sub.undeclare()
        assert svc.manager.robot_ids() == ["zs1"]
        assert_same_estimate(svc.manager.get("zs1").estimate(), offline(cfg, seq))
    finally:
        svc.close()
