"""One recorder writer process, seen from the service: start it, talk to it, notice its end.

:class:`WriterProcess` starts ``python -m service.recorder_writer FD`` (a fresh interpreter
that gets one end of a socket pair; never ``fork``: Zenoh may be open), reads its replies and
notes on a thread, sends requests and item batches, and reports its death once (socket EOF,
a failed send, or :meth:`WriterProcess.kill`) with a reason that names the exit status or
signal. The protocol is described in ``service/recorder_writer.py``; the supervision that
restarts it lives in ``service/recorder_host.py`` (docs/recording.md).
"""

from __future__ import annotations

import itertools
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

__all__ = ["WriterProcess", "RecorderError", "RecorderTimeout", "DEFAULT_COMMAND"]

log = logging.getLogger(__name__)

DEFAULT_COMMAND = (sys.executable, "-m", "service.recorder_writer")


class RecorderError(RuntimeError):
    """The recorder is closed, or its writer process is down, failed a request or did not answer in time."""


class RecorderTimeout(RecorderError, TimeoutError):
    """The writer process did not answer a request in time."""


@dataclass
class _Pending:
    done: threading.Event = field(default_factory=threading.Event)
    value: Any = None
    error: str | None = None


class WriterProcess:
    """A running writer process. ``on_note(proc, kind, key, value)`` gets the writer's notes
    (``flushes``, ``skipped``) on the reader thread; ``on_exit(proc)`` is called once when it is
    gone (``why`` says how). :meth:`call` raises :class:`RecorderError` (with ``why``) once it
    is dead. Raises :class:`RecorderError` when it does not answer a first ping in ``start_timeout``."""

    def __init__(
        self,
        on_note: Callable[["WriterProcess", str, Any, Any], None],
        on_exit: Callable[["WriterProcess"], None],
        *,
        command: Sequence[str] = DEFAULT_COMMAND,
        start_timeout: float = 60.0,
        restarted: bool = False,
        name: str = "writer",
    ) -> None:
        self.name = name  # in messages: "the <name> process ..." (the cross-check's processes reuse this class)
        self._on_note = on_note
        self._on_exit = on_exit
        self.restarted = restarted  # started by a restart (not the host's first writer)
        self.dead = False
        self.why = ""
        self._kill_reason = ""
        self._pending: dict[int, _Pending] = {}
        self._tokens = itertools.count(1)
        self._send_lock = threading.Lock()
        self._exit_lock = threading.Lock()
        ours, theirs = socket.socketpair()
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([p for p in sys.path if p] + [env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        try:
            self.proc = subprocess.Popen(
                [*command, str(theirs.fileno())],
                pass_fds=[theirs.fileno()], stdin=subprocess.DEVNULL, env=env, close_fds=True,
            )
        except OSError as exc:
            ours.close()
            raise RecorderError(f"could not start the {name} process: {exc}") from None
        finally:
            theirs.close()
        self.pid = self.proc.pid
        self.conn = Connection(ours.detach())
        self.started = self.last_seen = time.monotonic()
        threading.Thread(target=self._read_loop, name=f"{name}-replies:{self.pid}", daemon=True).start()
        try:
            self.call(("ping",), start_timeout)
        except RecorderError as exc:
            self.kill("did not start")
            raise RecorderError(f"the {name} process did not start: {exc}") from None

    def _read_loop(self) -> None:
        why = "closed its socket"
        try:
            while True:
                try:
                    kind, key, value, error = self.conn.recv()
                except (EOFError, OSError):
                    break
                except Exception as exc:  # noqa: BLE001 - an unreadable reply: the writer is broken
                    why = f"sent an unreadable reply ({exc!r})"
                    self.kill(why)
                    break
                self.last_seen = time.monotonic()
                if kind == "reply":
                    p = self._pending.get(key)
                    if p is not None:
                        p.value, p.error = value, error
                        p.done.set()
                else:
                    self._on_note(self, kind, key, value)
        finally:
            self._exited(why)
            try:
                self.conn.close()
            except OSError:
                pass

    def _exited(self, why: str) -> None:
        with self._exit_lock:
            if self.dead:
                return
            try:
                rc = self.proc.wait(2.0)
                how = f"was killed by signal {-rc} ({signal.Signals(-rc).name})" if rc < 0 else f"exited with status {rc}"
            except (subprocess.TimeoutExpired, ValueError):  # its socket closed, but it runs on: end it
                how = why
                self.kill(why)
            self.why = f"the {self.name} process {self.pid} {how}" + (f" ({self._kill_reason})" if self._kill_reason else "")
            self.dead = True
            for p in list(self._pending.values()):
                p.error = self.why
                p.done.set()
        self._on_exit(self)

    def kill(self, why: str) -> None:
        """SIGKILL the process (its end is then reported as usual, with ``why``)."""
        self._kill_reason = self._kill_reason or why
        try:
            self.proc.kill()
        except OSError:
            pass

    def send(self, msg: tuple[Any, ...]) -> None:
        """Send one message (an item batch, a note request); raises :class:`RecorderError` once dead."""
        if self.dead:
            raise RecorderError(self.why or f"the {self.name} process is gone")
        try:
            with self._send_lock:
                self.conn.send(msg)
        except (OSError, EOFError, ValueError) as exc:
            self.kill(f"send failed: {exc!r}")
            self._exited(f"send failed: {exc!r}")
            raise RecorderError(self.why) from None

    def call(self, msg: tuple[Any, ...], timeout: float) -> Any:
        """Send request ``(op, *args)`` and wait for its answer."""
        token = next(self._tokens)
        p = _Pending()
        self._pending[token] = p
        try:
            self.send((msg[0], token) + tuple(msg[1:]))
            if not p.done.wait(timeout):
                raise RecorderTimeout(f"the {self.name} process did not answer {msg[0]!r} within {timeout:.0f} s")
        finally:
            self._pending.pop(token, None)
        if p.error is not None:
            raise RecorderError(p.error)
        return p.value

    def ping_async(self) -> None:
        """A ping whose answer only refreshes ``last_seen`` (the watchdog's heartbeat). Never
        waits: skipped while another thread is sending (the writer's flush notes answer then)."""
        if self.dead or not self._send_lock.acquire(blocking=False):
            return
        try:
            self.conn.send(("ping", 0))
        except (OSError, EOFError, ValueError):
            pass  # the reader thread sees the end
        finally:
            self._send_lock.release()

    def wait(self, timeout: float) -> None:
        """Wait for the process to exit; SIGKILL it after ``timeout``."""
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            log.error("%s process %d did not exit within %.0f s; killing it", self.name, self.pid, timeout)
            self.proc.kill()
            self.proc.wait(5.0)
