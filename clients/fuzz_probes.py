"""Probes of ``sofastslam fuzz`` (``clients/cmd_fuzz.py``): RSS of the service and of its MCAP writer
from /proc, and REST read latencies measured from a separate process.

Linux only (/proc). The reader runs in a spawned process of its own: the fuzzing client is busy
sending, and a thread of it would add its own GIL stalls to the figures.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

__all__ = ["RssSampler", "Reader"]


# ------------------------------------------------------------------------------------------ /proc
def _status_kb(pid: int, field: str = "VmRSS") -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def _children(pid: int) -> dict[int, str]:
    """Direct children of ``pid`` and their command lines (Linux /proc)."""
    out: dict[int, str] = {}
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            stat = (p / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            if ppid == pid:
                out[int(p.name)] = (p / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, ValueError, IndexError):
            continue
    return out


class RssSampler:
    """Samples VmRSS of the service and of its MCAP writer (a child running ``service.recorder...``)."""

    def __init__(self, pid: int, period_s: float = 0.05) -> None:
        self.pid = pid
        self.period_s = period_s
        self.writer_pids: set[int] = set()
        self.peak = {"service": 0, "writer": 0, "total": 0}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fuzz-rss", daemon=True)

    def writer_now(self) -> int | None:
        """The pid of the service's writer process now (a child of the service running the recorder)."""
        for cpid, cmd in _children(self.pid).items():
            if "recorder" in cmd:
                return cpid
        return None

    def sample(self) -> dict[str, int]:
        """RSS in kB now: service, writer (the live one), total."""
        svc = _status_kb(self.pid) or 0
        writer = 0
        for cpid, cmd in _children(self.pid).items():
            if "recorder" in cmd:
                self.writer_pids.add(cpid)
                writer += _status_kb(cpid) or 0
        return {"service": svc, "writer": writer, "total": svc + writer}

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            s = self.sample()
            for k, v in s.items():
                self.peak[k] = max(self.peak[k], v)

    def reset_peak(self) -> None:
        self.peak = {"service": 0, "writer": 0, "total": 0}

    def __enter__(self) -> "RssSampler":
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)


# ------------------------------------------------------------------------------------------ REST reader
def _read_loop(url: str, robot: str, pause_s: float, stop: Any, conn: Any) -> None:
    """Entry point of the reader process: GET /v1/robots and the robot's status in turn until
    ``stop``; sends (latencies of the 200s in ms, error counts by code, 404s before the robot existed)."""
    import httpx

    paths = ("/v1/robots", f"/v1/robots/{robot}/status")
    lat: list[float] = []
    errors: dict[str, int] = {}
    not_yet = 0
    ok: set[str] = set()
    i = 0
    with httpx.Client(base_url=url, timeout=30.0) as http:
        while not stop.is_set():
            path = paths[i % 2]
            i += 1
            t0 = time.perf_counter()
            try:
                code = str(http.get(path).status_code)
            except Exception as exc:  # noqa: BLE001 - counted and reported
                code = type(exc).__name__
            dt = (time.perf_counter() - t0) * 1e3
            if code == "200":
                lat.append(dt)
                ok.add(path)
            elif code == "404" and path not in ok:  # the valid robot does not exist yet
                not_yet += 1
            else:
                errors[code] = errors.get(code, 0) + 1
            stop.wait(pause_s)
    conn.send((lat, errors, not_yet))
    conn.close()


class Reader:
    """A spawned process hitting ``GET /v1/robots`` and the valid robot's status in a loop (its own
    process: this one's GIL, busy sending, would otherwise add its own stalls to the figures)."""

    def __init__(self, url: str, robot: str, pause_s: float = 0.01) -> None:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        self._stop = ctx.Event()
        self._recv, send = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_read_loop, args=(url, robot, pause_s, self._stop, send),
                                 name="sofastslam-fuzz-reader", daemon=True)
        self.latencies_ms: list[float] = []
        self.errors: dict[str, int] = {}
        self.not_yet = 0

    def __enter__(self) -> "Reader":
        self._proc.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._recv.poll(60.0):
            self.latencies_ms, self.errors, self.not_yet = self._recv.recv()
        else:
            self.errors["reader_no_answer"] = 1
        self._proc.join(10.0)
        if self._proc.is_alive():
            self._proc.terminate()
