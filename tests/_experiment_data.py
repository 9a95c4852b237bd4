"""A short scenario for the experiment tests: 12 landmarks, 5 waypoints (one loop is about 1,300 controls)."""

from __future__ import annotations

import json
from pathlib import Path

SHORT_MAP = {
    "landmarks": [[10, -8], [20, 8], [32, 5], [30, 22], [15, 30], [0, 28], [-10, 18], [-8, 2], [5, 12], [22, -5],
                  [38, 14], [-2, 36]],
    "waypoints": [[25, 0], [35, 15], [25, 30], [5, 30], [-5, 15]],
}  # fmt: skip


def write_short_map(directory: Path) -> str:
    """Write the map as ``short_map.json`` in ``directory``; its path."""
    p = Path(directory) / "short_map.json"
    p.write_text(json.dumps(SHORT_MAP))
    return str(p)


def stop_sweep(argv: list[str], partial: Path, sig: int, err_path: Path, timeout_s: float = 300.0) -> tuple[int, float, str, list[int]]:
    """Run ``sofastslam ARGV`` in a subprocess, send ``sig`` once ``partial`` holds a finished task.

    Returns the exit status, the seconds from the signal to the exit, the stderr text and the pids of
    the command's children (its workers) just before the signal. ``timeout_s`` allows spawned workers
    and a cold numba compile on a busy machine.
    """
    import subprocess
    import sys
    import time

    with open(err_path, "w") as err:
        # the command starts as from a user's shell: SIGINT at its default and not blocked, whatever earlier
        # in-process tests did to this pytest process's signal state (both are inherited through fork and exec)
        proc = subprocess.Popen([sys.executable, "-m", "clients.cli", *argv], stdout=subprocess.DEVNULL, stderr=err,
                                preexec_fn=_user_signal_state)
        try:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline and proc.poll() is None:
                if partial.exists() and len(partial.read_text().splitlines()) >= 2:  # the plan + a finished task
                    break
                time.sleep(0.02)
            assert proc.poll() is None, "the sweep ended before it could be stopped: " + err_path.read_text()[-2000:]
            children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
            sig_state = _signal_lines(proc.pid)
            t0 = time.monotonic()
            proc.send_signal(sig)
            rc = proc.wait(timeout=60)
            stopped_s = time.monotonic() - t0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return rc, stopped_s, err_path.read_text() + sig_state, [int(c) for c in children]


def _user_signal_state() -> None:
    """In the child before exec: SIGINT handled by default and unblocked, as a shell starts a command."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _signal_lines(pid: int) -> str:
    """The process's signal masks (``/proc/PID/status``: blocked, ignored, caught), for a failure's message."""
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except OSError:
        return ""
    return "\n[signal state before the signal] " + " ".join(x for x in lines if x.startswith(("SigBlk", "SigIgn", "SigCgt")))


def alive(pid: int) -> bool:
    """``pid`` runs (exists and is not a zombie)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def all_exit(pids: list[int], within_s: float = 2.0) -> bool:
    """Every one of ``pids`` has exited (or is a zombie) within ``within_s`` seconds: the workers and the
    resource tracker of a stopped sweep, which end just after the command itself (terminated, or their pipe
    closed)."""
    import time

    deadline = time.monotonic() + within_s
    while any(alive(p) for p in pids):
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)
    return True
