"""Every command that reads a file, given a bad one, prints one line naming the file and exits non-zero.

Bad files: missing, a folder, empty, not MCAP, and an MCAP file truncated inside its first chunk (an
unfinished file whose complete part holds no control). ``clients/cli.py`` prints a user error as
``sofastslam COMMAND: error: TEXT`` and returns 2; TEXT must start with the path as given and say what was
expected (``clients/cli_inputs.py``). ``evaluate`` shows the service's refusal of an upload with the local
file's name in place of the service's label ``upload``. A clean truncation that keeps data is read (the
recovered rule, docs/uploads.md) with one warning naming the file.
"""

from __future__ import annotations

import logging
import struct
import tempfile
from pathlib import Path
from typing import Any

import httpx
import pytest

import clients.http_client as http_client
from clients.cli import main
from clients.cmd_evaluate import local_detail
from service_helpers import write_small_log

URL = "http://sofastslam.test:8000"
CHUNK = 0x06


def _first_chunk(data: bytes) -> int:
    """Byte offset of the first top-level Chunk record."""
    pos = 8
    while pos < len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == CHUNK:
            return pos
        pos += 9 + length
    raise AssertionError("the log has no chunk")


@pytest.fixture(scope="module")
def bad(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("bad")
    good = write_small_log(d / "good.mcap", controls=200)
    data = good.read_bytes()
    files = {"missing": d / "missing.mcap", "folder": d / "folder.mcap", "empty": d / "empty.mcap",
             "text": d / "notes.mcap", "truncated": d / "cut.mcap"}
    files["folder"].mkdir()
    files["empty"].write_bytes(b"")
    files["text"].write_text("not an MCAP file\n")
    files["truncated"].write_bytes(data[: _first_chunk(data) + 40])
    files["good"] = good
    return files


def _expected(kind: str) -> str:
    return {
        "missing": "no such file; expected",
        "folder": "a folder; expected",
        "empty": "expected the MCAP magic 894d434150300d0a, got an empty file",
        "text": "expected the MCAP magic 894d434150300d0a, got 6e6f7420616e204d",
        "truncated": "the log has no /control messages; expected at least one control",
    }[kind]


def _one_error_line(capsys: pytest.CaptureFixture[str], command: str, path: Path, sep: str = ": ") -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"sofastslam {command}: error: {path}{sep}"), lines[0]
    return lines[0]


COMMANDS: dict[str, Any] = {
    "score": lambda p, d: ["score", "--quiet", str(p)],
    "run": lambda p, d: ["run", str(p)],
    "export-tum": lambda p, d: ["export", str(p), "--tum", str(d / "out.txt")],
    "export-rosbag2": lambda p, d: ["export", str(p), "--rosbag2", str(d / "outbag")],
}


@pytest.mark.parametrize("kind", ["missing", "folder", "empty", "text", "truncated"])
@pytest.mark.parametrize("command", list(COMMANDS))
def test_a_bad_log_is_one_line_naming_it(command: str, kind: str, bad: dict[str, Path], capsys, tmp_path) -> None:
    argv = COMMANDS[command](bad[kind], tmp_path)
    assert main(argv) == 2
    line = _one_error_line(capsys, argv[0], bad[kind])
    assert _expected(kind) in line
    assert not (tmp_path / "out.txt").exists() and not (tmp_path / "outbag").exists()


@pytest.mark.parametrize("kind", ["missing", "folder", "empty", "text"])
@pytest.mark.parametrize("command", ["info", "replay"])
def test_readers_of_other_helpers_name_the_file_too(command: str, kind: str, bad: dict[str, Path], capsys) -> None:
    """``info`` and ``replay`` read through service.mcaplog.read_log (before any Zenoh session)."""
    assert main([command, str(bad[kind])]) == 2
    line = _one_error_line(capsys, command, bad[kind])
    assert _expected(kind).split(" expected")[0].split(";")[0] in line and "expected" in line


@pytest.mark.parametrize("kind", ["missing", "folder", "empty", "text"])
def test_import_gtsam_graph_names_the_file(kind: str, bad: dict[str, Path], capsys, tmp_path) -> None:
    assert main(["import", "gtsam-graph", str(bad[kind]), "-o", str(tmp_path / "x.mcap")]) == 2
    line = _one_error_line(capsys, "import", bad[kind], sep=":")  # a text file's errors name its line: path:1:
    assert "expected" in line
    assert not (tmp_path / "x.mcap").exists()


def test_an_unfinished_file_with_data_is_read_with_one_warning(bad: dict[str, Path], tmp_path, caplog, capsys) -> None:
    """The recovered rule (docs/uploads.md): cut inside its last chunk, the log is exported from the chunks
    before the cut, and the reader warns once, naming the file and the cut."""
    from service.mcaplog import LogWriter
    from service.messages import Control, RunConfig

    path = tmp_path / "killed.mcap"
    with LogWriter(path) as w:  # several chunks: the writer's chunk size is 1 MiB
        w.write(RunConfig(robot_id="r", seed=1, start_stamp_ns=0))
        for i in range(1, 40_001):
            w.write(Control(stamp_ns=i * 25_000_000, seq=i - 1, u=[3.0, 0.01]))
    data = path.read_bytes()
    cut = len(data) // 2  # inside a chunk in the middle: the chunks after it and the footer are gone
    path.write_bytes(data[:cut])
    with caplog.at_level(logging.WARNING, logger="service.mcap_guard"):
        assert main(["export", str(path), "--tum", str(tmp_path / "dr.txt"), "--which", "dead-reckoning"]) == 0
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and r.name == "service.mcap_guard"]
    assert len(warnings) == 1 and warnings[0].startswith("killed.mcap: unfinished MCAP file (no footer")
    written = len([ln for ln in (tmp_path / "dr.txt").read_text().splitlines() if not ln.startswith("#")])
    assert 10_000 < written < 30_000
    assert f"wrote {written} poses" in capsys.readouterr().out


# -- evaluate: local checks, and the service's refusal with the file's name ------------------------------
def _serve_uploads(monkeypatch: pytest.MonkeyPatch) -> list[httpx.Request]:
    """The commands' client answers POST /v1/evaluations as the service does: its own upload check."""
    from service.uploads import UploadRejected, check_log

    seen: list[httpx.Request] = []

    def handler(req: httpx.Request) -> httpx.Response:
        seen.append(req)
        with tempfile.TemporaryDirectory() as d:
            f = Path(d) / "upload-1234.mcap"
            f.write_bytes(req.read())
            try:
                check_log(f)
            except UploadRejected as exc:
                return httpx.Response(422, json={"detail": str(exc)})
        return httpx.Response(500, json={"detail": "this test only refuses"})

    def client(args: Any) -> http_client.ServiceClient:
        return http_client.ServiceClient(args.url, token=args.token, timeout_s=args.timeout,
                                         transport=httpx.MockTransport(handler))

    monkeypatch.setattr(http_client, "client_from_args", client)
    return seen


@pytest.mark.parametrize("kind", ["missing", "folder"])
def test_evaluate_refuses_a_missing_file_before_any_request(kind, bad, monkeypatch, capsys) -> None:
    seen = _serve_uploads(monkeypatch)
    assert main(["evaluate", str(bad[kind]), "--url", URL]) == 2
    assert _expected(kind) in _one_error_line(capsys, "evaluate", bad[kind])
    assert seen == []


@pytest.mark.parametrize("kind", ["empty", "text", "truncated"])
def test_evaluate_names_the_local_file_not_upload(kind, bad, monkeypatch, capsys) -> None:
    seen = _serve_uploads(monkeypatch)
    assert main(["evaluate", str(bad[kind]), "--url", URL, "--quiet"]) == 1
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"sofastslam evaluate: {bad[kind]}: ") and lines[0].endswith("(HTTP 422)"), lines[0]
    assert "upload" not in lines[0] and "expected" in lines[0]
    assert len(seen) == 1


def test_local_detail_replaces_only_the_leading_label() -> None:
    assert local_detail("upload: byte offset 8: x; expected y", "a/b.mcap") == "a/b.mcap: byte offset 8: x; expected y"
    assert local_detail("upload:rosbag2: no topic /odom", "bag.mcap") == "bag.mcap: no topic /odom"
    assert local_detail("upload too large: the body of 9 bytes", "b.mcap") == "b.mcap: upload too large: the body of 9 bytes"


def test_replay_refuses_a_log_without_controls_before_any_zenoh_session(tmp_path: Path, capsys) -> None:
    """A log with its config but no /control message: one line naming the file, exit 2, nothing published."""
    from service.mcaplog import LogWriter
    from service.messages import RunConfig

    path = tmp_path / "config_only.mcap"
    with LogWriter(path) as w:
        w.write(RunConfig(robot_id="r1"))
    assert main(["replay", str(path)]) == 2
    line = _one_error_line(capsys, "replay", path)
    assert "no /control messages; expected at least one control to replay" in line


def test_simulate_names_a_map_file_that_is_not_text(tmp_path: Path, capsys) -> None:
    path = tmp_path / "map.json"
    path.write_bytes(b"\xa3\x00\xff binary")
    assert main(["simulate", "--map", str(path), "-o", str(tmp_path / "s.mcap")]) == 2
    err = capsys.readouterr().err
    assert f"{path}: expected a JSON map file with 'landmarks' and 'waypoints'" in err and "Traceback" not in err
