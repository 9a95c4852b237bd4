"""The recorder's supervised writer process (the parent side of ``service/recorder.py``).

A host owns one writer process (``python -m service.recorder_writer FD``, a
fresh interpreter, never ``fork``: Zenoh may be open) that holds every session's file; a
:class:`Recorder` is one session's handle on it. Producers only append small tuples to a
buffer; a supervisor thread ships the buffers to the writer every ``send_period_s`` (50 ms) over
a socket, so JSON building and MCAP encoding run outside the service process. Channels, file
layout and durability: docs/recording.md; the writer and its item checks:
``service/recorder_writer.py``; snapshots and recovery: ``service/mcap_snapshot.py``.

Supervision: the host notices the writer's death (socket EOF, a failed send, or no answer for
``hang_timeout_s``, then it is killed), logs it, counts it in :meth:`RecorderHost.health`, and
restarts it (at most once per ``restart_backoff_s``; after ``max_quick_failures`` failed restarts
in a row it stays down, with the reason, and retries every ``retry_after_s``). Every open
recording then continues in a NEW file in the same directory (``<robot>-<new UTC time>.mcap``):
its config first, then the items the old writer had not flushed to disk (each recorder keeps
what it shipped until the writer reports it flushed) and those buffered meanwhile; the old
file is finished in the background up to its last flush. So a writer's death loses nothing
that reached the recorder, unless the writer stays down past the buffer bound (``dropped``).
"""

from __future__ import annotations

import itertools
import logging
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .mcap_snapshot import recover_in_place
from .recorder_proc import DEFAULT_COMMAND, RecorderError, RecorderTimeout, WriterProcess

if TYPE_CHECKING:
    from .recorder import Recorder

__all__ = ["WriterHost", "RecorderHealth", "RecorderError", "RecorderTimeout", "next_recording_path"]

log = logging.getLogger(__name__)

_STAMPED_NAME = re.compile(r"^(?P<stem>.+)-\d{8}T\d{6}(\.\d+)?Z\.mcap$")


def next_recording_path(path: Path) -> Path:
    """The file a recording continues in after a writer restart: ``<stem>-<UTC now>.mcap`` in
    the same directory, ``<stem>`` taken from ``<stem>-YYYYmmddTHHMMSS.ffffffZ.mcap`` (or the
    whole name's stem when it has no time); never an existing file."""
    m = _STAMPED_NAME.fullmatch(path.name)
    stem = m.group("stem") if m else path.stem
    while True:
        new = path.with_name(f"{stem}-{datetime.now(timezone.utc).strftime('%Y%m%dT%H%M%S.%fZ')}.mcap")
        if new != path and not new.exists():
            return new
        time.sleep(1e-5)


@dataclass(frozen=True)
class RecorderHealth:
    """The writer process's state, as ``/healthz`` reports it: ``alive`` False (with ``reason``)
    while it is down; ``restarts`` so far; ``skipped_items`` the writer could not encode."""

    alive: bool
    restarts: int
    skipped_items: int
    reason: str | None


class WriterHost:
    """The supervised writer process shared by the recorders of one service (the base of
    :class:`service.recorder.RecorderHost`, which adds ``open``). Started on construction
    (about 0.5 s; raises :class:`RecorderError` if it cannot start at all); :meth:`close`
    finishes every open recording and stops it. Thread-safe.

    ``on_restart(pairs)`` is called after each restart with the ``(old file, new file)`` of
    every recording that moved. ``writer_command`` replaces ``[python, -m,
    service.recorder_writer]`` (the socket's fd number is appended).
    """

    def __init__(
        self,
        on_restart: Callable[[list[tuple[Path, Path]]], None] | None = None,
        *,
        send_period_s: float = 0.05,
        start_timeout: float = 60.0,
        writer_command: Sequence[str] | None = None,
        restart_backoff_s: float = 1.0,
        max_quick_failures: int = 5,
        retry_after_s: float = 30.0,
        hang_timeout_s: float = 30.0,
    ) -> None:
        self.on_restart = on_restart
        self.send_period_s = float(send_period_s)
        self.start_timeout = float(start_timeout)
        self._command = list(writer_command) if writer_command else list(DEFAULT_COMMAND)
        self.restart_backoff_s = float(restart_backoff_s)
        self.max_quick_failures = int(max_quick_failures)
        self.retry_after_s = float(retry_after_s)
        self.hang_timeout_s = float(hang_timeout_s)
        self._lock = threading.RLock()
        self._ids = itertools.count(1)
        self._recorders: dict[int, Recorder] = {}
        self._up = threading.Event()
        self._closed = False
        self._closing = False
        self._restarts = 0
        self._failures = 0  # failed (re)starts in a row
        self._reason: str | None = None
        self._skipped_base = 0  # skipped items reported by earlier writer processes
        self._skipped_cur = 0
        self._recoveries: list[threading.Thread] = []
        self._stop = threading.Event()
        self._last_attempt = time.monotonic()
        self._next_attempt = 0.0
        self._gen: WriterProcess = self._start_writer(False)
        self._up.set()
        self._sender = threading.Thread(target=self._supervise, name="recorder-supervisor", daemon=True)
        self._sender.start()
        self._watchdog = threading.Thread(target=self._watch, name="recorder-watchdog", daemon=True)
        self._watchdog.start()

    # ---------------------------------------------------------------------- writer processes
    def _start_writer(self, restarted: bool) -> WriterProcess:
        return WriterProcess(self._on_note, self._on_exit, command=self._command,
                             start_timeout=self.start_timeout, restarted=restarted)

    def _on_note(self, g: WriterProcess, kind: str, key: Any, value: Any) -> None:
        if kind == "flushes":  # (rid, items, offset) of each file the writer flushed together
            recorders = self._recorders
            for rid, items, offset in value:
                rec = recorders.get(rid)
                if rec is not None and rec._gen is g:
                    rec._acked(items, offset)
        elif kind == "skipped" and g is self._gen:
            self._skipped_cur = int(value)

    def _on_exit(self, g: WriterProcess) -> None:
        with self._lock:
            if g is not self._gen or self._closing or self._closed:
                return
            self._up.clear()
            self._skipped_base += self._skipped_cur
            self._skipped_cur = 0
            if g.restarted and time.monotonic() - g.started < self._stable_s():  # the restart did not hold
                self._failures += 1
            else:
                self._failures = 0
            self._reason = g.why + "; restarting"
            self._schedule_after_failure()
        log.error("recorder: %s; restarting it (%d open recordings continue in new files)", g.why, len(self._recorders))

    def _stable_s(self) -> float:
        return max(5.0, 3.0 * self.restart_backoff_s)

    def _schedule_after_failure(self) -> None:
        self._next_attempt = self._last_attempt + self.restart_backoff_s
        if self._failures >= self.max_quick_failures:
            self._next_attempt = time.monotonic() + self.retry_after_s
            self._reason = (f"{self._reason.removesuffix('; restarting') if self._reason else 'writer down'}; "
                            f"{self._failures} restarts failed in a row, next attempt in {self.retry_after_s:g} s")

    # ---------------------------------------------------------------------- state
    def _live(self) -> WriterProcess | None:
        g = self._gen
        return g if self._up.is_set() and not g.dead else None

    def _wait_up(self, timeout: float) -> WriterProcess | None:
        """The live writer, waiting up to ``timeout`` for a restart (not once closing)."""
        deadline = time.monotonic() + max(0.0, timeout)
        while True:
            g = self._live()
            if g is not None or self._closing or self._closed:
                return g
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self._up.wait(min(left, 0.1))

    # ---------------------------------------------------------------------- supervision
    def _supervise(self) -> None:
        while not self._stop.wait(self.send_period_s):
            try:
                self._tick()
            except Exception:  # noqa: BLE001 - the supervisor itself must not die
                log.exception("recorder: supervisor error (carrying on)")

    def _tick(self) -> None:
        """Ship every buffer, or (writer down) bound the buffers and restart when due."""
        g = self._live()
        if g is None:
            for rec in list(self._recorders.values()):
                rec._cap_buffer()
            if not self._closing and time.monotonic() >= self._next_attempt:
                self._restart()
            return
        pairs = []
        for rec in list(self._recorders.values()):
            if rec._gen is not g and not rec._done and not rec._closed:
                moved = self._reopen(rec, g)  # registered while down, or a restart could not reach it
                if moved is not None:
                    pairs.append(moved)
            rec._ship()
        self._notify(pairs)

    def _watch(self) -> None:
        """Kill a writer that stays silent for ``hang_timeout_s`` (its death is then handled as
        any other). Its own thread: the supervisor may be blocked sending to that writer."""
        while not self._stop.wait(min(0.5, self.hang_timeout_s / 4)):
            g = self._live()
            if g is None:
                continue
            quiet = time.monotonic() - g.last_seen
            if quiet > self.hang_timeout_s:
                log.error("recorder: the writer process %d did not answer for %.0f s; killing it", g.pid, quiet)
                g.kill(f"did not answer for {quiet:.0f} s")
            elif quiet > min(2.0, self.hang_timeout_s / 4):
                g.ping_async()  # any message back counts as an answer

    def _restart(self) -> None:
        self._last_attempt = time.monotonic()
        try:
            g = self._start_writer(True)
        except RecorderError as exc:
            with self._lock:
                self._failures += 1
                self._reason = f"{exc}; restarting"
                self._schedule_after_failure()
            log.error("recorder: restart failed: %s", exc)
            return
        with self._lock:
            if self._closing:
                g.call(("exit",), 5.0)
                return
            self._gen = g
        pairs = []
        for rec in list(self._recorders.values()):
            if g.dead:
                return  # died again: the next attempt reopens the rest
            moved = self._reopen(rec, g)
            if moved is not None:
                pairs.append(moved)
        with self._lock:
            if g.dead:
                return
            self._restarts += 1
            self._reason = None
            self._up.set()
        log.warning("recorder: writer process restarted (pid %d, restart %d); %d recordings continue in new files",
                    g.pid, self._restarts, len(pairs))
        self._notify(pairs)

    def _reopen(self, rec: Recorder, g: WriterProcess) -> tuple[Path, Path] | None:
        """Move ``rec`` to writer ``g``; its old file is finished in the background."""
        try:
            moved = rec._reopen(g)
        except RecorderError as exc:
            log.warning("recorder %s: the new writer died while it was reopened: %s", rec.path, exc)
            return None
        if moved is None:
            return None
        old, new, acked_offset = moved
        if old is not None:
            t = threading.Thread(target=self._finish_old, args=(old, acked_offset, new is not None),
                                 name=f"recover:{old.name}", daemon=True)
            with self._lock:
                self._recoveries = [r for r in self._recoveries if r.is_alive()] + [t]
            t.start()
        return (old, new) if old is not None and new is not None else None

    def _reopen_now(self, rec: Recorder, g: WriterProcess) -> None:
        pair = self._reopen(rec, g)
        if pair is not None:
            self._notify([pair])

    def _finish_old(self, old: Path, acked_offset: int | None, replayed: bool) -> None:
        """Finish a recording's file after its writer died: up to its last flush when what
        followed went to the new file (``replayed``), else up to its last complete chunk."""
        try:
            if not replayed:
                recover_in_place(old)
            elif acked_offset is None:  # nothing of it was flushed: all its items went to the new file
                old.unlink(missing_ok=True)
                log.info("recorder: %s held nothing flushed; removed (its items are in the new file)", old.name)
            else:
                recover_in_place(old, acked_offset)
        except Exception as exc:  # noqa: BLE001 - logged; read_log still recovers the unfinished file
            log.error("recorder: could not finish %s after the writer died: %s", old, exc)

    def _notify(self, pairs: list[tuple[Path, Path]]) -> None:
        if pairs and self.on_restart is not None:
            try:
                self.on_restart(pairs)
            except Exception:  # noqa: BLE001 - the callback's failure is not the recorder's
                log.exception("recorder: on_restart callback failed")

    # ---------------------------------------------------------------------- public
    def _register(self, rec: Recorder) -> int:
        if self._closed or self._closing:
            raise RecorderError("recorder host is closed")
        rec.path.parent.mkdir(parents=True, exist_ok=True)
        rid = next(self._ids)
        g = self._live()
        if g is not None:
            try:
                g.call(("open", rid, str(rec.path), rec.flush_period_s, rec.chunk_size, rec.compression), 30.0)
                rec._gen, rec._opened = g, True
            except RecorderError:
                if not g.dead:
                    raise  # e.g. the file exists
        self._recorders[rid] = rec  # not opened: the supervisor opens it once a writer is up
        return rid

    def _forget(self, rid: int) -> None:
        self._recorders.pop(rid, None)

    def _finish_later(self, rec: Recorder) -> None:
        """A recording closed while no writer could finish it: finish its file here."""
        try:
            recover_in_place(rec.path)
        except Exception as exc:  # noqa: BLE001
            log.error("recorder %s: not finished (writer down): %s", rec.path, exc)

    @property
    def alive(self) -> bool:
        return self._live() is not None

    @property
    def pid(self) -> int | None:
        """The current writer process's pid (None while down)."""
        g = self._live()
        return None if g is None else g.pid

    def health(self) -> RecorderHealth:
        """The writer's state now (never blocks, never talks to the writer)."""
        with self._lock:
            alive = self._live() is not None and not self._closed
            reason = None if alive else (self._reason or ("closed" if self._closed else "the writer process is down"))
            return RecorderHealth(alive=alive, restarts=self._restarts,
                                  skipped_items=self._skipped_base + self._skipped_cur, reason=reason)

    def stats(self, timeout: float = 10.0) -> dict[str, Any]:
        """The writer's exact counters: ``skipped`` and ``skip_reasons`` (this process), ``files``
        (per open recording: path, items, skipped, skip_reasons, error), plus ``restarts`` and
        ``skipped_total`` (every writer process so far). What is buffered is shipped first."""
        g = self._live()
        if g is None:
            raise RecorderError(f"the writer process is down: {self._reason}")
        for rec in list(self._recorders.values()):
            rec._ship()  # counters as of now: what is buffered is handed over first
        st = dict(g.call(("stats",), timeout))
        st["restarts"] = self._restarts
        st["skipped_total"] = self._skipped_base + int(st["skipped"])
        return st

    def close(self, timeout: float = 30.0) -> None:
        """Finish every open recording, then stop the writer process. Idempotent."""
        if self._closed:
            return
        self._closing = True
        for rec in list(self._recorders.values()):
            try:
                rec.close(timeout)
            except RecorderError as exc:
                log.error("recorder %s: %s", rec.path, exc)
        self._stop.set()
        self._sender.join(timeout)
        self._watchdog.join(timeout)
        g = self._gen
        with self._lock:
            self._closed = True
            self._up.clear()
        if not g.dead:
            try:
                g.call(("exit",), timeout)
            except RecorderError as exc:
                log.error("recorder process: %s", exc)
        g.wait(timeout)
        for t in list(self._recoveries):
            t.join(timeout)

    def __enter__(self) -> "WriterHost":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
