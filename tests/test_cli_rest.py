"""The thin REST commands (``pose``, ``map``, ``status``) against a real HTTP server on loopback serving
the service's own models as the service writes them (pydantic's compact JSON; the service's answers
themselves are tested in tests/test_api.py): human output (units, significant figures), ``--json``
equal to the model's own ``model_dump_json(indent=2)``, one-line errors, and the lean imports of
clients/http_lite.py (docs/cli.md)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from clients.cli import main
from clients.http_lite import dumps_indented, loads
from service.api_models import RobotSummary
from service.messages import LandmarkEstimate, MapEstimate
from test_cli import LONG_FLOAT, MAP, POSE, ROBOTS, STATUS

ODD = POSE.model_copy(update={"robot_id": "odd", "x": 1e-5, "y": -1.2345678901234568e-05, "theta": 1e-7,
                              "covariance": None})  # floats pydantic and float.__repr__ write differently


def _routes() -> dict[str, tuple[int, bytes]]:
    ok = {"/v1/robots/sim/pose": POSE, "/v1/robots/odd/pose": ODD, "/v1/robots/sim/map": MAP,
          "/v1/robots/sim/status": STATUS}
    out = {p: (200, m.model_dump_json().encode()) for p, m in ok.items()}
    out["/v1/robots"] = (200, json.dumps({"robots": [r.model_dump(mode="json") for r in ROBOTS]}).encode())
    out["/v1/robots/old/pose"] = (200, b'{"robot_id": "old", "x": 1.0}')  # a service of another version
    out["/v1/robots/html/pose"] = (200, b"<html>a proxy's page</html>")
    return out


@pytest.fixture(scope="module")
def url() -> Iterator[str]:
    routes = _routes()

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 - http.server's name
            code, body = routes.get(self.path, (404, json.dumps({"detail": f"no robot at {self.path}; robots: ['sim']"}).encode()))
            self.send_response(code)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args: Any) -> None:
            pass

    srv = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    yield f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


def _human(capsys: pytest.CaptureFixture[str], url: str, argv: list[str]) -> str:
    assert main([*argv, "--url", url]) == 0
    out = capsys.readouterr().out
    assert not LONG_FLOAT.search(out), out
    assert "{" not in out and "rad" not in out
    return out


def test_pose_human(capsys, url: str) -> None:
    out = _human(capsys, url, ["pose", "--robot", "sim"])
    assert "x [m]" in out and "y [m]" in out and "heading [deg]" in out and "12.346 s" in out
    est = next(line for line in out.splitlines() if line.startswith("estimate")).split()
    assert est[1:] == ["1.235", "-7.500", f"{math.degrees(0.5):.2f}"]
    sig = next(line for line in out.splitlines() if line.startswith("1-sigma")).split()
    assert sig[1:] == ["0.100", "0.200", f"{math.degrees(math.sqrt(0.0003)):.2f}"]  # degrees to the hundredth
    odd = _human(capsys, url, ["pose", "--robot", "odd"])
    assert "1-sigma" not in odd and next(ln for ln in odd.splitlines() if ln.startswith("estimate")).split()[1:] == ["0", "0", "0"]


def test_map_human(capsys, url: str) -> None:
    out = _human(capsys, url, ["map", "--robot", "sim"])
    assert "2 landmarks" in out and "N_eff 45.7 of 100" in out and "1-sigma x [m]" in out
    rows = {line.split()[0]: line.split()[1:] for line in out.splitlines() if line.strip()[:2].strip().isdigit()}
    assert rows["3"] == ["10.12", "-4.500", "0.200", "0.300"] and rows["17"] == ["0", "2.000", "0.010", "0.010"]


def test_status_human(capsys, url: str) -> None:
    out = _human(capsys, url, ["status", "--robot", "sim"])
    assert "99 % bound 3.18)" in out and "NIS" in out and "1.23 mean" in out
    assert "N_eff           12.3 of 100" in out and "idle [s]        0.123" in out
    assert "malformed_json 2" in out and "99.123" in out
    listing = _human(capsys, url, ["status"])
    header = listing.splitlines()[0]
    assert "last stamp [s]" in header and listing.splitlines()[1].split()[:2] == ["sim", "tracking"]


@pytest.mark.parametrize(("argv", "model"), [(["pose"], POSE), (["pose", "--robot", "odd"], ODD), (["map"], MAP),
                                             (["status", "--robot", "sim"], STATUS)])
def test_json_is_the_models_own_dump(capsys, url: str, argv: list[str], model: Any) -> None:
    """``--json`` prints, character for character, what the service's model prints with indent=2
    (what these commands printed when they validated the answer with the model)."""
    assert main([*argv, "--url", url, "--json"]) == 0
    out = capsys.readouterr().out
    assert out == model.model_dump_json(indent=2) + "\n"
    assert type(model).model_validate_json(out) == model
    assert main(["status", "--url", url, "--json"]) == 0
    assert [RobotSummary.model_validate(r) for r in json.loads(capsys.readouterr().out)] == ROBOTS


_finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e6, max_value=1e6)


@settings(max_examples=200, deadline=None, database=None)
@given(st.lists(st.tuples(_finite, _finite, st.floats(1e-12, 1e3)), max_size=4), _finite, st.floats(-math.pi, math.pi),
       st.floats(0.0, 1e4))
def test_dumps_indented_matches_pydantic(lms: list[tuple[float, float, float]], x: float, th: float, n_eff: float) -> None:
    m = MapEstimate(robot_id="r-1", stamp_ns=1, update_index=2, x=x, y=-x, theta=th, covariance=[x * x, 0, 0, 0, 1e-7, 0, 0, 0, 1e-5],
                    n_eff=n_eff, particles=7,
                    landmarks=[LandmarkEstimate(id=i, x=a, y=b, covariance=[v, 0.0, 0.0, v]) for i, (a, b, v) in enumerate(lms)])
    assert dumps_indented(loads(m.model_dump_json())) == m.model_dump_json(indent=2)


def test_service_errors_are_one_line(capsys, url: str) -> None:
    assert main(["pose", "--robot", "nobody", "--url", url]) == 1
    err = capsys.readouterr().err
    assert err.strip() == "sofastslam pose: no robot at /v1/robots/nobody/pose; robots: ['sim'] (HTTP 404)"
    assert main(["pose", "--robot", "old", "--url", url]) == 1
    err = capsys.readouterr().err
    assert err.startswith("sofastslam pose: unexpected answer from the service: the pose estimate lacks stamp_ns, trigger")
    assert main(["map", "--robot", "html", "--url", url]) == 1  # 404 here: a detail that is not JSON
    assert main(["pose", "--robot", "html", "--url", url]) == 1
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and "the answer is not JSON" in err[1]


def test_a_url_without_scheme_is_refused_naming_the_form(capsys) -> None:
    assert main(["pose", "--url", "127.0.0.1:8000"]) == 2
    err = capsys.readouterr().err
    assert err == ("sofastslam pose: error: --url '127.0.0.1:8000': expected http://HOST:PORT or https://HOST:PORT "
                   "(e.g. http://127.0.0.1:8000)\n")


def test_unreachable_service_is_one_line(capsys) -> None:
    with socket_closed_port() as port:
        assert main(["map", "--url", f"http://127.0.0.1:{port}"]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"sofastslam map: cannot reach the service at http://127.0.0.1:{port}: ") and err.count("\n") == 1


class socket_closed_port:  # noqa: N801 - used as a context manager
    """A loopback port nobody listens on (bound, then closed)."""

    def __enter__(self) -> int:
        import socket

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    def __exit__(self, *exc: object) -> None:
        pass


def test_pose_and_map_import_neither_httpx_nor_models(url: str) -> None:
    code = (
        "import sys\n"
        "from clients.cli import main\n"
        f"rc = [main(['pose', '--url', {url!r}]), main(['map', '--url', {url!r}, '--json'])]\n"
        "print(rc, sorted({m.split('.')[0] for m in sys.modules} & {'httpx', 'pydantic', 'numpy', 'service', 'fastapi'}))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    assert r.stdout.strip().splitlines()[-1] == "[0, 0] []"


def test_a_reader_that_leaves_ends_the_command_quietly(url: str) -> None:
    """``sofastslam map | head -1``: the pipe closes before the output is written; exit 141, nothing on
    stderr (no traceback, no 'Exception ignored' at the interpreter's exit)."""
    code = (
        "import os, sys\n"
        "r, w = os.pipe(); os.close(r); os.dup2(w, 1)\n"
        "from clients.cli import main\n"
        f"rc = main(['map', '--url', {url!r}])\n"
        "os.write(2, f'rc={rc}'.encode())\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert (r.returncode, r.stderr) == (0, "rc=141")
