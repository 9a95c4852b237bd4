"""``serve --demo``: a terminal's Ctrl-C (SIGINT to the whole process group) stops the service and its demo
robot without a KeyboardInterrupt traceback from either."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

COLD_START_S = 300.0  # spawned demo, zenoh, a cold numba compile on a busy machine


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _pose_served(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=2.0) as r:
            return r.status == 200
    except OSError:
        return False


def test_ctrl_c_on_serve_demo_prints_no_traceback(tmp_path: Path) -> None:
    http, zenoh = _free_port(), _free_port()
    err_path = tmp_path / "stderr.txt"
    argv = [sys.executable, "-m", "clients.cli", "serve", "--demo", "--http", f"127.0.0.1:{http}",
            "--zenoh-listen", f"tcp/127.0.0.1:{zenoh}", "--data-dir", str(tmp_path / "data")]  # fmt: skip
    with open(err_path, "w") as err:
        proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
        try:
            deadline = time.monotonic() + COLD_START_S
            url = f"http://127.0.0.1:{http}/v1/robots/sim/pose"
            while time.monotonic() < deadline and proc.poll() is None and not _pose_served(url):
                time.sleep(0.5)
            assert proc.poll() is None and _pose_served(url), err_path.read_text()[-2000:]
            time.sleep(1.0)  # the demo is mid-round, sleeping between messages
            os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
            rc = proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    text = err_path.read_text()
    assert "Traceback" not in text and "KeyboardInterrupt" not in text, text[-3000:]
    assert rc in (0, 130), (rc, text[-2000:])
    assert "robot 'sim': round with seed 0" in text  # the demo did run
