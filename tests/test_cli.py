"""The command line: start-up imports, human output (units, significant figures), ``--json`` round trips.

``evaluate`` runs against an ``httpx.MockTransport`` serving the service's own models (the service's
answers are tested in tests/test_api.py); its report is a real ``score_log`` report of a small log.
The robot commands (``pose``, ``map``, ``status``) are tested against a real loopback HTTP server in
tests/test_cli_rest.py, which imports the fixtures defined here.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import httpx
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import clients.http_client as http_client
from clients import format as fmt
from clients.cli import build_parser, command_index, main
from service.api_models import Evaluation, EvaluationLinks, RobotSummary
from service.messages import LandmarkEstimate, MapEstimate, PoseEstimate, SessionStatus
from service_helpers import write_small_log

HEAVY = ("gtsam", "numba", "scipy", "matplotlib", "zenoh")
URL = "http://sofastslam.test:8000"
LONG_FLOAT = re.compile(r"(?<![\d.])(?:[1-9]\d*\.\d{5,}|0\.0*[1-9]\d{4,})")  # more than 4-5 significant digits


# -- start-up ---------------------------------------------------------------------------------------
def _modules_after(argv: list[str]) -> tuple[set[str], str]:
    """Top-level packages imported by ``sofastslam ARGV`` (run in a fresh interpreter) and its stdout."""
    code = (
        "import sys, contextlib, io\n"
        "from clients.cli import main\n"
        f"sys.argv = ['sofastslam', *{argv!r}]\n"
        "out = io.StringIO()\n"
        "with contextlib.redirect_stdout(out):\n"
        "    try:\n"
        "        main()\n"
        "    except SystemExit:\n"
        "        pass\n"
        "import json\n"
        "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))\n"
        "print(out.getvalue())\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    first, _, rest = r.stdout.partition("\n")
    return set(json.loads(first)), rest


@pytest.mark.parametrize("argv", [["--help"], ["pose", "--help"], ["map", "--help"], ["status", "--help"], ["evaluate", "--help"]])
def test_help_imports_nothing_heavy(argv: list[str]) -> None:
    mods, out = _modules_after(argv)
    assert not mods & set(HEAVY), f"sofastslam {' '.join(argv)} imported {sorted(mods & set(HEAVY))}"
    assert "usage: sofastslam" in out
    if argv == ["--help"]:
        assert "numpy" not in mods and "httpx" not in mods
        for info in command_index():
            assert re.search(rf"^\s+{re.escape(info.name)}\b", out, re.M), f"{info.name} missing from --help"


def test_command_index_matches_what_the_modules_register() -> None:
    """The stand-ins read from source name the same commands, with the same help, as the real parsers."""
    parser = build_parser()  # every module imported
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    real = [(a.dest, a.help) for a in sub._choices_actions]
    assert real == [(c.name, c.help) for c in command_index()]
    assert len(real) >= 15


def test_unknown_command_lists_the_commands(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["no-such-command"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'no-such-command'" in err and "'pose'" in err and "'serve'" in err


# -- format -----------------------------------------------------------------------------------------
@settings(max_examples=300, deadline=None, database=None)
@given(st.floats(min_value=1e-4, max_value=1e6) | st.floats(min_value=-1e6, max_value=-1e-4), st.integers(3, 4))
def test_num_keeps_sig_significant_figures(x: float, sig: int) -> None:
    text = fmt.num(x, sig)
    assert "e" not in text
    assert math.isclose(float(text), x, rel_tol=0.5 * 10 ** (1 - sig) * 1.0001)
    digits = text.lstrip("-").replace(".", "").lstrip("0")
    assert len(digits) >= sig or abs(x) >= 10 ** (sig - 1)  # whole numbers keep every digit


@given(st.floats(allow_nan=False, allow_infinity=False, min_value=-1e9, max_value=1e9))
@settings(max_examples=200, deadline=None, database=None)
def test_metres_and_degrees_resolution(x: float) -> None:
    m = fmt.metres(x)
    assert m != "-0" and not m.startswith("-0.000")
    if "." in m and "e" not in m:
        assert len(m.split(".")[1]) <= 3
    d = fmt.degrees(x)
    if "." in d and "e" not in d:
        assert len(d.split(".")[1]) <= 2
    assert abs(float(d) - math.degrees(x)) <= max(0.005, 5e-4 * abs(math.degrees(x)))


def test_num_examples() -> None:
    assert fmt.num(3.1845369875782232, 3) == "3.18"
    assert fmt.num(9.9996) == "10.00"
    assert fmt.num(123456.7) == "123457"
    assert fmt.num(None) == "-" and fmt.num(7) == "7" and fmt.num(float("nan")) == "nan"
    assert fmt.num(0.3, trim=True) == "0.3" and fmt.degrees(math.pi) == "180.0"


def test_table_aligns_columns_and_checks_rows() -> None:
    lines = fmt.table(["name", "x [m]"], [["a", "1.5"], ["longer", "-10.25"]])
    assert len({line.index("x [m]") if i == 0 else None for i, line in enumerate(lines)} - {None}) == 1
    assert lines[1].endswith("1.5") and lines[2].endswith("-10.25")
    assert len(lines[1]) == len(lines[2])  # numbers right-aligned to one edge
    with pytest.raises(ValueError, match="expected 2"):
        fmt.table(["a", "b"], [["only one"]])


def test_progress_lines_off_a_terminal_are_whole_lines() -> None:
    import io

    buf = io.StringIO()
    p = fmt.ProgressLines(buf, tty=False)
    for i in range(101):
        p(i / 100, f"step {i} " + "x" * 100)
    p.end()
    text = buf.getvalue()
    assert "\r" not in text and text.endswith("\n")
    lines = text.splitlines()
    assert len(lines) == 11 and "x" * 100 in lines[-1]  # one line per 10 %, messages whole
    tty = io.StringIO()
    q = fmt.ProgressLines(tty, tty=True)
    q(0.5, "half")
    q(1.0, "done")
    assert tty.getvalue().count("\r") == 2 and tty.getvalue().endswith("\n")


# -- REST fixtures (the robot commands: tests/test_cli_rest.py; evaluate below, on a mock transport) ---
COV3 = [0.01, 0.0, 0.0, 0.0, 0.04, 0.0, 0.0, 0.0, 0.0003]
POSE = PoseEstimate(robot_id="sim", stamp_ns=12_345_678_901, update_index=9, trigger="control",
                    x=1.23456789, y=-7.5, theta=0.5, covariance=COV3, controls_processed=7, observations_processed=2)
MAP = MapEstimate(robot_id="sim", stamp_ns=12_345_678_901, update_index=9, x=1.23456789, y=-7.5, theta=-3.0,
                  covariance=COV3, n_eff=45.678912, particles=100,
                  landmarks=[LandmarkEstimate(id=3, x=10.123456, y=-4.5, covariance=[0.04, 0.0, 0.0, 0.09]),
                             LandmarkEstimate(id=17, x=-0.000001, y=2.0, covariance=[0.0001, 0.0, 0.0, 0.0001])])
STATUS = SessionStatus(robot_id="sim", estimator="sofastslam", particles=100, seed=3, default_config=False,
                       state="tracking", n_eff=12.3456789, nis_mean=1.23456789, nis_bound_99=3.1845369875782232,
                       started_unix_s=1.7e9, age_s=0.1234567, rejected={"malformed_json": 2},
                       last_processed_stamp_ns=99_123_456_789, controls_processed=7, observations_processed=2)
ROBOTS = [RobotSummary(id="sim", state="tracking", estimator="sofastslam", default_config=False, controls_processed=7,
                       observations_processed=2, last_processed_stamp_ns=99_123_456_789, closed=False, links={})]


def _serve(monkeypatch: pytest.MonkeyPatch, handler: Callable[[httpx.Request], httpx.Response]) -> list[httpx.Request]:
    """Route the commands' client to ``handler``; the requests it saw."""
    seen: list[httpx.Request] = []

    def record(req: httpx.Request) -> httpx.Response:
        seen.append(req)
        return handler(req)

    def client(args: Any) -> http_client.ServiceClient:
        return http_client.ServiceClient(args.url, token=args.token, timeout_s=args.timeout,
                                         transport=httpx.MockTransport(record))

    monkeypatch.setattr(http_client, "client_from_args", client)
    return seen


# -- evaluate -------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scored(tmp_path_factory: pytest.TempPathFactory, one_loop) -> tuple[Path, bytes]:
    """A simulated log with truth and the bytes of a real score report of it (as a job's report.json)."""
    from service.mcaplog import write_sequence
    from service.scoring import score_log

    log = tmp_path_factory.mktemp("eval") / "mine.mcap"
    write_sequence(log, *one_loop)
    report = score_log(log, "sofastslam", 10, 1)
    return log, json.dumps(report, indent=2).encode()


def _job(status: str, progress: float, message: str, plots: dict[str, str] | None = None) -> Evaluation:
    base = "/v1/evaluations/j1"
    now = datetime(2026, 1, 1, tzinfo=timezone.utc)
    done = status == "succeeded"
    return Evaluation(
        id="j1", status=status, progress=progress, message=message, error=None, options={}, source="upload",
        created_at=now, started_at=now, finished_at=now if done else None, attempts=1, cancel_requested=False,
        links=EvaluationLinks(self=base, events=f"{base}/events", report=f"{base}/report.json" if done else None,
                              plots=plots or {}),
    )


def _evaluation_routes(report: bytes) -> Callable[[httpx.Request], httpx.Response]:
    plots = {"trajectories.png": "/v1/evaluations/j1/plots/trajectories.png"}
    final = _job("succeeded", 1.0, "done", plots)
    events = [_job("queued", 0.0, "queued"), *(_job("running", i / 20, f"step {i} " + "m" * 80) for i in range(20)), final]

    def handler(req: httpx.Request) -> httpx.Response:
        p = req.url.path
        if req.method == "POST" and p == "/v1/evaluations":
            return httpx.Response(202, content=events[0].model_dump_json())
        if p == "/v1/evaluations/j1/events":
            # as service.api_evaluations sends them: "progress" per change, the last named after the final status
            body = "".join(
                f"event: {'progress' if e is not final else e.status}\nid: {n}\ndata: {e.model_dump_json()}\n\n"
                for n, e in enumerate(events)
            )
            return httpx.Response(200, content=body.encode(), headers={"content-type": "text/event-stream"})
        if p == "/v1/evaluations/j1":
            return httpx.Response(200, content=final.model_dump_json())
        if p == "/v1/evaluations/j1/report.json":
            return httpx.Response(200, content=report, headers={"content-type": "application/json"})
        if p == "/v1/evaluations/j1/plots/trajectories.png":
            return httpx.Response(200, content=b"\x89PNG fake")
        return httpx.Response(404, json={"detail": f"no route {p}"})

    return handler


def test_evaluate_summary_progress_and_urls(monkeypatch, capsys, scored, tmp_path: Path) -> None:
    log, report = scored
    seen = _serve(monkeypatch, _evaluation_routes(report))
    out_dir = tmp_path / "out"
    assert main(["evaluate", str(log), "--url", URL, "--out", str(out_dir)]) == 0
    cap = capsys.readouterr()
    # progress: whole lines (stderr is not a terminal here), no \r, messages not cut
    assert "\r" not in cap.err and "m" * 80 in cap.err and "succeeded: done" in cap.err
    assert 3 <= len([line for line in cap.err.splitlines() if line.startswith("[")]) <= 13
    out = cap.out
    for header in ("pos RMSE [m]", "heading RMSE [deg]", "final error [m]", "map RMSE [m]", "path RMSE [m]"):
        assert header in out
    for row in ("filter", "batch smoother (GTSAM)", "causal iSAM2 (GTSAM)", "filter vs batch smoother", "filter vs causal iSAM2"):
        assert re.search(rf"^\s+{re.escape(row)}\s+\d", out, re.M), row
    assert "mine.mcap" in out and "final graph error (1/2 sum of squared whitened residuals)" in out
    assert f"report     {URL}/v1/evaluations/j1/report.json" in out
    assert f"plot       {URL}/v1/evaluations/j1/plots/trajectories.png" in out
    assert not LONG_FLOAT.search(out) and "{" not in out
    assert str(log.parent) not in out and "input.mcap" not in out  # no local or server path
    # --out: the report byte for byte, and the plot
    assert (out_dir / "report.json").read_bytes() == report
    assert (out_dir / "trajectories.png").read_bytes() == b"\x89PNG fake"
    upload = next(r for r in seen if r.method == "POST")
    assert upload.read() == log.read_bytes()


def test_evaluate_json_is_the_full_report_with_urls(monkeypatch, capsys, scored) -> None:
    log, report = scored
    _serve(monkeypatch, _evaluation_routes(report))
    assert main(["evaluate", str(log), "--url", URL, "--json", "--quiet"]) == 0
    cap = capsys.readouterr()
    got = json.loads(cap.out)
    urls = got.pop("urls")
    assert got == json.loads(report)
    assert urls == {"evaluation": f"{URL}/v1/evaluations/j1", "report": f"{URL}/v1/evaluations/j1/report.json",
                    "plots": {"trajectories.png": f"{URL}/v1/evaluations/j1/plots/trajectories.png"}}
    assert "[" not in cap.err  # --quiet: no progress lines


def test_evaluate_bad_arguments(capsys) -> None:
    assert main(["evaluate", "--url", URL]) == 2
    assert "expected either a log path or --from-recording ROBOT" in capsys.readouterr().err
    assert main(["evaluate", "missing.mcap", "--url", URL]) == 2
    assert "missing.mcap: no such file; expected an MCAP log" in capsys.readouterr().err


# -- info and score -----------------------------------------------------------------------------------
def test_info_human_and_json(tmp_path: Path, capsys) -> None:
    log = write_small_log(tmp_path / "small.mcap", controls=40)
    assert main(["info", str(log)]) == 0
    out = capsys.readouterr().out
    assert "{" not in out and "rad" not in out and not LONG_FLOAT.search(out)
    assert "steer 3 deg" in out and "bearing sigma 1 deg" in out and "field of view 180 deg" in out
    assert re.search(r"^controls\s+40$", out, re.M) and re.search(r"^/control\s+40$", out, re.M)
    assert main(["info", str(log), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["controls"] == 40 and math.isclose(s["config"]["sensor"]["fov_rad"], math.pi)


def test_score_summary_units(scored) -> None:
    from clients.score_report import report_lines

    _, report = scored
    rep = json.loads(report)
    text = "\n".join(report_lines(rep))
    head = rep["filter_vs_truth"]["heading_rmse_rad"]
    filter_row = next(line for line in text.splitlines() if line.strip().startswith("filter ") and "vs" not in line)
    assert filter_row.split()[2] == fmt.degrees(head)  # degrees, as in run, status and pose
    assert "heading RMSE [deg]" in text and " d " not in text and not LONG_FLOAT.search(text)
    assert "kept the one with the lowest final graph error" in text


def test_evaluate_ctrl_c_cancels_the_job(monkeypatch, capsys, scored) -> None:
    log, report = scored
    routes = _evaluation_routes(report)

    def handler(req: httpx.Request) -> httpx.Response:
        if req.url.path.endswith("/events"):
            raise KeyboardInterrupt  # Ctrl-C while following
        if req.method == "DELETE" and req.url.path == "/v1/evaluations/j1":
            return httpx.Response(200, content=_job("cancelled", 0.1, "cancelled").model_dump_json())
        return routes(req)

    seen = _serve(monkeypatch, handler)
    assert main(["evaluate", str(log), "--url", URL]) == 130
    assert [(r.method, r.url.path) for r in seen][-1] == ("DELETE", "/v1/evaluations/j1")
    cap = capsys.readouterr()
    assert "evaluation j1: cancelled" in cap.err and cap.out == ""


def test_bench_startup_reports_each_command(capsys) -> None:
    assert main(["bench-startup", "--commands", "--help, info --help", "--repeat", "2", "--top", "3", "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["argv"] for r in rows] == [["--help"], ["info", "--help"]]
    for r in rows:
        assert r["exit_code"] == 0 and r["runs"] == 2 and 0 < r["min_s"] <= r["median_s"]
        assert 1 <= len(r["slowest_imports_us"]) <= 3 and all(v > 0 for v in r["slowest_imports_us"].values())
    assert not set(rows[0]["slowest_imports_us"]) & set(HEAVY)
    assert main(["bench-startup", "--repeat", "0"]) == 2


def test_score_summary_smoother_starts(scored) -> None:
    from clients.score_report import START_NAMES, report_lines

    rep = json.loads(scored[1])
    starts = rep["smoother"]["starts"]
    text = "\n".join(report_lines(rep))
    assert f"solved from {len(starts)} initial guesses" in text
    for name, err in starts.items():
        assert f"{START_NAMES[name]} {fmt.num(err)}" in text
    rep["smoother"]["starts"] = {"dead_reckoning": rep["smoother"]["final_error"]}  # score --single-start
    text = "\n".join(report_lines(rep))
    assert f"one initial guess, dead reckoning; final graph error (1/2 sum of squared whitened residuals) {fmt.num(rep['smoother']['final_error'])}" in text
