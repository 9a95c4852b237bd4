"""The worker side of the evaluation job queue (``service/jobs.py`` is the parent side).

Runs in a ``spawn`` worker process: :func:`_worker_init` (the pool initializer: die with the
service, register the pid, leave the service's process group) and :func:`run_job` (score one
job's ``input.mcap`` with the configured ``score_fn``, report progress through
``state.json``, stop cooperatively when ``cancel`` or ``stop`` appears). See docs/uploads.md
for how workers die with the service.
"""

from __future__ import annotations

import ctypes
import importlib
import json
import logging
import math
import os
import re
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

__all__ = [
    "PLOT_NAME",
    "JobCancelled",
    "json_safe",
    "without_paths",
    "set_parent_death_signal",
    "start_parent_watchdog",
    "run_job",
]

log = logging.getLogger(__name__)

PLOT_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,127}$")
_STATE_WRITE_INTERVAL_S = 0.1


class JobCancelled(Exception):
    """Raised inside a worker's progress callback when the job is to stop."""


def json_safe(obj: Any) -> Any:
    """``obj`` with numpy values turned into Python ones and non-finite floats into None."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, (str, int, bool)) or obj is None:
        return obj
    if isinstance(obj, Path):
        return str(obj)
    tolist = getattr(obj, "tolist", None)  # numpy arrays and scalars
    if callable(tolist):
        return json_safe(tolist())
    raise TypeError(f"report value of type {type(obj).__name__} is not JSON-serialisable; expected numbers, strings, lists, dicts")


def without_paths(text: str, job_dir: Path) -> str:
    """``text`` with the job folder's server path removed (``.../evaluations/<job>/input.mcap`` -> ``input.mcap``)."""
    for form in {str(job_dir.resolve()), str(job_dir.absolute()), str(job_dir)}:
        text = text.replace(form + os.sep, "").replace(form, "<job>")
    return text


def _write_json_atomic(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, allow_nan=False, indent=1))
    os.replace(tmp, path)


def _resolve(spec: str) -> Callable[..., dict[str, Any]]:
    module, _, name = spec.partition(":")
    fn = getattr(importlib.import_module(module), name, None)
    if not callable(fn):
        raise ImportError(f"{spec}: expected a callable 'module:function'")
    return fn


PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
WATCHDOG_INTERVAL_S = 0.5


def set_parent_death_signal(sig: int = signal.SIGKILL) -> bool:
    """Ask Linux to send ``sig`` to this process when the thread that started it dies (``prctl``, via ctypes).

    The parent is the service's job-runner thread, which lives until every worker it started
    has ended (:meth:`JobRunner.close`), so in practice: when the service dies, however it died.
    False where ``prctl`` is not available (not Linux).
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
            log.warning("prctl(PR_SET_PDEATHSIG) failed: %s", os.strerror(ctypes.get_errno()))
            return False
    except (OSError, AttributeError) as exc:
        log.warning("prctl is not available (%s); relying on the parent watchdog", exc)
        return False
    return True


def start_parent_watchdog(parent_pid: int, interval_s: float = WATCHDOG_INTERVAL_S) -> threading.Thread:
    """A daemon thread that ends this process (``os._exit(1)``) once its parent is no longer ``parent_pid``.

    The portable half of dying with the service: an orphan is re-parented (to init or a
    subreaper), so ``os.getppid()`` changes within one ``interval_s`` of the parent's death.
    """

    def watch() -> None:
        while True:
            if os.getppid() != parent_pid:
                os._exit(1)  # no cleanup: the service is gone and re-queues the job when it restarts
            time.sleep(interval_s)

    t = threading.Thread(target=watch, name="parent-watchdog", daemon=True)
    t.start()
    return t


def _worker_init(pid_dir: str, parent_pid: int | None = None) -> None:
    """Pool initializer: die with the service, log to stderr, register this worker's pid, leave the parent's process group.

    Dying with the service: ``PR_SET_PDEATHSIG`` (SIGKILL) plus a watchdog thread on the parent
    pid, checked once after both are in place (the parent may have died before). Signals sent to
    the service's process group (Ctrl-C in a terminal, ``timeout``, ``kill -- -PGID``) reach only
    the service, which stops its jobs cooperatively and re-queues them; the pool's own
    ``terminate()`` still reaches the worker directly.
    """
    parent = os.getppid() if parent_pid is None else parent_pid
    set_parent_death_signal()
    start_parent_watchdog(parent)
    if os.getppid() != parent:
        os._exit(1)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s worker %(process)d %(name)s: %(message)s")
    Path(pid_dir, str(os.getpid())).touch()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        os.setsid()
    except OSError:  # already a session leader
        pass


def run_job(job_dir: str, options: dict[str, Any], score_fn: str) -> dict[str, Any]:
    """Score ``<job_dir>/input.mcap`` (in a worker process); returns the outcome as a dict.

    The outcome is ``{"outcome": "succeeded", "report": name, "plots": [names]}``,
    ``{"outcome": "failed", "error": text}`` or ``{"outcome": "cancelled"}``.
    """
    d = Path(job_dir)
    state = d / "state.json"
    last_write = [0.0]
    parent = os.getppid()

    def write_state(fraction: float, message: str, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - last_write[0] >= _STATE_WRITE_INTERVAL_S:
            last_write[0] = now
            _write_json_atomic(state, {"pid": os.getpid(), "progress": fraction, "message": message, "time": time.time()})

    def check_stop() -> None:
        if (d / "cancel").exists() or (d / "stop").exists() or os.getppid() != parent:
            raise JobCancelled()  # cancelled, service stopping, or the service died (orphaned worker)

    def progress(fraction: float, message: str = "") -> None:
        check_stop()
        f = float(fraction)
        write_state(min(1.0, max(0.0, f if math.isfinite(f) else 0.0)), str(message))

    write_state(0.0, "started", force=True)
    try:
        check_stop()
        fn = _resolve(score_fn)
        plots_dir = d / "plots"
        plots_dir.mkdir(exist_ok=True)
        kwargs = {k: v for k, v in options.items() if v is not None}
        report = fn(str(d / "input.mcap"), progress=progress, plots_dir=str(plots_dir), **kwargs)
        check_stop()
        _write_json_atomic(d / "report.json", json_safe(report))
    except JobCancelled:
        return {"outcome": "cancelled"}
    except Exception as exc:  # noqa: BLE001 - every failure of a job is reported, not raised
        log.warning("job in %s failed", d, exc_info=True)
        return {"outcome": "failed", "error": without_paths(f"{type(exc).__name__}: {exc}", d)}
    plots = sorted(p.name for p in plots_dir.iterdir() if p.is_file() and PLOT_NAME.fullmatch(p.name))
    write_state(1.0, "done", force=True)
    return {"outcome": "succeeded", "report": "report.json", "plots": plots}
