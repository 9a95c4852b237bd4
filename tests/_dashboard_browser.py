"""Helpers for the dashboard's browser test and its benchmark: a ``sofastslam serve`` subprocess, simulated
robots streaming over Zenoh, the system Chromium through Playwright (no browser download), and the page's
first paint and update rate (docs/dashboard.md)."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx

from service.zenoh_config import free_endpoint, free_port

#: seconds a wait on the service allows: a cold numba compile and spawned workers on a busy 2-core machine
COLD_START_S = 300.0
CHROMIUM_CANDIDATES = ("/usr/bin/chromium", "/usr/bin/chromium-browser", "/usr/bin/google-chrome")


def chromium_path() -> str | None:
    """The system Chromium, or None (``SOFASTSLAM_CHROMIUM`` overrides the search)."""
    env = os.environ.get("SOFASTSLAM_CHROMIUM")
    if env:
        return env if Path(env).is_file() else None
    for c in CHROMIUM_CANDIDATES:
        if Path(c).is_file():
            return c
    return shutil.which("chromium")


def _tail(path: Path, n: int = 4000) -> str:
    try:
        return path.read_text(errors="replace")[-n:]
    except OSError:
        return ""


@contextlib.contextmanager
def running_service(tmp: Path, *extra: str) -> Iterator[tuple[str, str, Path, subprocess.Popen]]:
    """``sofastslam serve`` on free loopback ports: (base URL, zenoh endpoint, log file, process)."""
    endpoint, port = free_endpoint(), free_port()
    log_path = tmp / "serve.log"
    env = {k: v for k, v in os.environ.items() if not k.startswith("SOFASTSLAM_")}
    env["PYTHONUNBUFFERED"] = "1"
    cmd = [sys.executable, "-m", "clients.cli", "serve", "--http", f"127.0.0.1:{port}", "--zenoh-listen", endpoint,
           "--data-dir", str(tmp / "data"), "--max-jobs", "1", *extra]
    with open(log_path, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=tmp)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + COLD_START_S
        while True:
            if proc.poll() is not None:
                raise AssertionError(f"serve exited with {proc.returncode}:\n{_tail(log_path)}")
            try:
                if httpx.get(f"{url}/healthz", timeout=2.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise AssertionError(f"serve did not answer /healthz within {COLD_START_S:g} s:\n{_tail(log_path)}")
            time.sleep(0.2)
        yield url, endpoint, log_path, proc
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=30)


@contextlib.contextmanager
def streaming_robots(endpoint: str, n: int, *, rate: float = 1.0, loops: int = 1) -> Iterator[list[str]]:
    """``n`` simulated robots (``bot0`` ...; the paper's world with truth, seeds 0..n-1) streaming at ``rate``
    times real time from one Zenoh client session, one thread each, until the block ends."""
    from clients.publish import open_client_session, publish_messages
    from clients.simulator import SimConfig, simulate
    from service.mcaplog import messages_from_sequence

    ids = [f"bot{i}" for i in range(n)]
    streams = []
    for i, rid in enumerate(ids):
        cfg, seq = simulate(SimConfig(loops=loops, seed=i, robot_id=rid))
        streams.append(list(messages_from_sequence(cfg.model_copy(update={"particles": 50}), seq)))
    errors: list[BaseException] = []
    with open_client_session([endpoint]) as zs:
        def run(msgs: list[Any], rid: str) -> None:
            try:
                publish_messages(zs, msgs, robot_id=rid, rate=rate, wait=False, config_timeout=COLD_START_S)
            except BaseException as exc:  # noqa: BLE001 - reported by the caller
                errors.append(exc)

        threads = [threading.Thread(target=run, args=(m, rid), daemon=True) for m, rid in zip(streams, ids)]
        for t in threads:
            t.start()
        try:
            yield ids
        finally:
            if errors:
                raise AssertionError(f"publishing failed: {errors[0]!r}")


@contextlib.contextmanager
def chromium_page(executable: str) -> Iterator[Any]:
    """A Playwright page in the system's headless Chromium."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=executable, headless=True, args=["--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            yield page
        finally:
            browser.close()


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process and its reaped children (``/proc/<pid>/stat``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def paint_and_rate(page: Any, url: str, robots: list[str], seconds: float) -> dict[str, float]:
    """Load the dashboard; first contentful paint (ms), time until every robot has drawn a frame (ms), and
    frames drawn per second per robot over ``seconds`` of streaming (the page's ``dashboardStats``)."""
    page.goto(url + "/")
    page.wait_for_selector("#robots")
    fcp = page.evaluate(
        "() => (performance.getEntriesByName('first-contentful-paint')[0] || {startTime: NaN}).startTime"
    )
    sel = ", ".join(f'#pose-marker-{r}' for r in robots)
    page.wait_for_function(f"() => document.querySelectorAll('{sel}').length === {len(robots)}",
                           timeout=COLD_START_S * 1000)
    all_drawn = page.evaluate("() => performance.now()")
    before = page.evaluate("() => ({...window.dashboardStats.perRobot, t: performance.now()})")
    page.wait_for_timeout(seconds * 1000)
    after = page.evaluate("() => ({...window.dashboardStats.perRobot, t: performance.now()})")
    dt = (after["t"] - before["t"]) / 1000.0
    rates = [(after[r] - before[r]) / dt for r in robots]
    return {
        "first_contentful_paint_ms": float(fcp),
        "all_robots_drawn_ms": float(all_drawn),
        "frames_per_s_per_robot_mean": sum(rates) / len(rates),
        "frames_per_s_per_robot_min": min(rates),
        "frames_per_s_total": sum(rates),
    }
