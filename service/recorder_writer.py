"""The recorder's writer process: ``python -m service.recorder_writer FD`` (started by
:class:`service.recorder.RecorderHost`, never by hand).

It holds every open recording's :class:`service.recorder_file.RecordingFile` (its file and
:class:`service.mcaplog.LogWriter`) and applies the requests that arrive on the socket ``FD`` in
order, one at a time, so it is the single writer the MCAP library needs. Nothing it is handed can
stop it: every item is checked before anything of it is encoded (``service/recorder_file.py``);
an item that fails is skipped and counted (per file and in total, by reason; ``stats`` reports
them), an exception while encoding is caught and counted the same way, and a request that fails
(``open`` of an existing path, say) answers an error.

Protocol (pickled tuples over the socket, framed as :class:`multiprocessing.connection.Connection`
frames them):

- parent -> writer: ``("items", rid, [item, ...])`` (no answer) and requests ``(op, token, ...)``
  for ``ping``, ``open rid path flush_period_s chunk_size [compression]`` (``zstd``, the default, ``lz4`` or
  ``none``: :data:`COMPRESSIONS`), ``flush rid``, ``close rid``,
  ``stats``, ``exit``;
- writer -> parent: ``("reply", token, value, error)``, and notes ``("flushes", 0, [(rid, items,
  offset), ...], None)``: the files flushed together (recording ``rid``'s first ``items`` items are on
  disk in its first ``offset`` bytes, a clean record boundary), one note for all the files flushed at
  one time), and ``("skipped", 0, total, None)`` when the total changed; both before the reply to a request.

The loop reads whatever has arrived on the socket at once (:class:`_Frames`: one ``poll`` and one read
for many messages, instead of a selector, a poll and two reads a message), applies every message, then
flushes the files whose ``flush_period_s`` has passed since their last flush (and those whose period ends
within 20 ms, together), keeping the earliest next one, so the files are looked at only when one is due. docs/recording.md, "The writer at real time".

Items: ``("upd", topic, stamp, raw, pose_json, x, y, theta, foxglove_pose)``, ``("in", topic,
stamp, raw)``, ``("config", json)``, ``("pose", stamp, pose_json, x, y, theta, foxglove_pose)``,
``("map", stamp, map_json, path_bytes | None)``, the bulk ``("ins", ...)`` and ``("run", ...)``
(``service/recorder_bulk.py``), and the live cross-check's ``("ref", stamp, reference_pose_json, x, y,
theta)`` and ``("crosscheck", stamp, report_json)`` (docs/crosscheck-live.md). See docs/recording.md.
"""

from __future__ import annotations

import logging
import math
import os
import pickle
import select
import signal
import sys
import time
from collections import Counter
from multiprocessing.connection import Connection
from typing import Any

from .recorder_channels import COMPRESSIONS, CROSSCHECK_TOPICS, INPUT_TOPICS, OUTPUT_TOPICS
from .recorder_fast import _fast_message_write, install_fast_add_message, install_fast_message_write  # noqa: F401
from .recorder_file import RecordingFile as _File
from .recorder_views import map_views as _map_views  # noqa: F401 - tests/test_foxglove_live.py

__all__ = ["OUTPUT_TOPICS", "CROSSCHECK_TOPICS", "INPUT_TOPICS", "COMPRESSIONS", "writer_main"]

log = logging.getLogger(__name__)

_READ = 256 * 1024  # bytes read from the socket at a time (a preallocated buffer)
_SLACK_S = 0.02  # a file due this soon is flushed with those due now


class _Frames:
    """The messages arriving on socket ``fd`` in :class:`multiprocessing.connection.Connection`'s framing
    (a 4-byte big-endian signed length, or -1 and an 8-byte length, then the bytes), as many as have arrived
    at once. Hand-written because ``Connection`` reads one message per call (a selector built per ``poll``,
    two reads per message) and has no read of whatever is there; the writer gets about a thousand messages
    a second from 100 recordings at real time."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.buf = bytearray()
        self.chunk = bytearray(_READ)
        self.view = memoryview(self.chunk)
        self.poller = select.poll()
        self.poller.register(fd, select.POLLIN)

    def read(self, timeout_s: float) -> list[bytes]:
        """The messages complete once what has arrived within ``timeout_s`` is read ([] when nothing did);
        EOFError once the other end has closed."""
        if not self.poller.poll(max(0, math.ceil(timeout_s * 1000))):
            return []
        n = os.readv(self.fd, [self.view])
        if n == 0:
            raise EOFError("the socket closed")
        buf = self.buf
        buf += self.view[:n]
        out: list[bytes] = []
        pos, end = 0, len(buf)
        while end - pos >= 4:
            size = int.from_bytes(buf[pos:pos + 4], "big", signed=True)
            head = 4
            if size == -1:
                if end - pos < 12:
                    break
                size = int.from_bytes(buf[pos + 4:pos + 12], "big")
                head = 12
            if end - pos - head < size:
                break
            out.append(bytes(buf[pos + head:pos + head + size]))
            pos += head + size
        if pos:
            del buf[:pos]
        return out


class _Writer:
    def __init__(self, conn: Any) -> None:
        self.conn = conn
        self.files: dict[int, _File] = {}
        self.skipped: Counter[str] = Counter()  # every file's, and items for no open file
        self.skipped_total = 0
        self.reported_skips = 0
        self.reports: list[tuple[int, int, int]] = []  # (rid, items, offset) of flushes not yet sent
        self.due = math.inf  # the earliest next_flush of a dirty file (or earlier: then nothing is due yet)
        self.stop = False

    def note(self, kind: str, rid: int, value: Any) -> None:
        self.conn.send((kind, rid, value, None))

    def send_reports(self) -> None:
        """One ``flushes`` note for the flushes since the last one."""
        if self.reports:
            reports, self.reports = self.reports, []
            if self.conn is not None:
                self.note("flushes", 0, reports)

    def skip(self, f: _File | None, reason: str, n: int = 1) -> None:
        self.skipped[reason] += n
        self.skipped_total += n
        if f is not None:
            f.skipped[reason] += n

    def items(self, rid: Any, batch: Any) -> None:
        f = self.files.get(rid)
        if not isinstance(batch, list):
            self.skip(f, "bad_item")
            return
        if f is None:
            self.skip(None, "no_open_file", len(batch))
            return
        if f.error is not None:
            f.items += len(batch)
            self.skip(f, "file_error", len(batch))
            return
        write = f.write
        f.items += len(batch)  # received: written or skipped, each below
        for item in batch:
            try:
                reason = write(item)
            except OSError as exc:  # disk full, I/O error: this file takes nothing more
                f.error = f"{type(exc).__name__}: {exc}"
                log.error("recorder %s: %s; the file takes no more items", f.path, f.error)
                reason = "file_error"
            except Exception as exc:  # noqa: BLE001 - validated above; whatever still fails is skipped
                reason = f"encode_error:{type(exc).__name__}"
            if reason is not None:
                self.skip(f, reason)
        if f.dirty and f.next_flush < self.due:
            self.due = f.next_flush

    def flush(self, rid: int, f: _File) -> int:
        offset = f.flush()
        self.reports.append((rid, f.items, offset))
        return offset

    def flush_due(self, now: float) -> None:
        """Flush every dirty file whose period has passed (or passes within :data:`_SLACK_S`: flushed together,
        one wake-up and one note); keep the earliest next one; report them in one note."""
        due = math.inf
        soon = now + _SLACK_S
        for rid, f in self.files.items():
            if not f.dirty or f.error is not None:
                continue
            if f.next_flush <= soon:
                try:
                    self.flush(rid, f)
                except OSError as exc:
                    f.error = f"{type(exc).__name__}: {exc}"
                    log.error("recorder %s: %s", f.path, f.error)
            elif f.next_flush < due:
                due = f.next_flush
        self.due = due
        self.send_reports()

    def request(self, req: tuple[Any, ...]) -> tuple[Any, str | None]:
        op = req[0]
        if op == "ping":
            return "pong", None
        if op == "open":
            _op, _t, rid, path, period, chunk, *rest = req
            if rid in self.files:
                return None, f"open: recording {rid} is already open"
            self.files[rid] = _File(str(path), float(period), int(chunk), *rest[:1])
            return None, None
        if op == "flush":
            f = self.files.get(req[2])
            if f is None:
                return None, f"flush: recording {req[2]} is not open"
            if f.error is not None:
                return None, f"flush: {f.path}: {f.error}"
            return self.flush(req[2], f), None
        if op == "close":
            f = self.files.pop(req[2], None)
            if f is not None:
                f.close()
            return None, None
        if op == "stats":
            return {
                "skipped": sum(self.skipped.values()),
                "skip_reasons": dict(self.skipped),
                "files": {rid: {"path": f.path, "items": f.items, "skipped": sum(f.skipped.values()),
                                "skip_reasons": dict(f.skipped), "error": f.error} for rid, f in self.files.items()},
            }, None
        if op == "exit":
            self.stop = True
            return None, None
        return None, f"unknown request {op!r}"

    def handle(self, raw: bytes) -> None:
        """Apply one message: items, or a request (answered after the flushes it made are reported)."""
        try:
            req = pickle.loads(raw)
        except Exception:  # noqa: BLE001 - an unreadable message is dropped, the next one read
            self.skip(None, "bad_request")
            return
        if type(req) is not tuple or not req:
            self.skip(None, "bad_request")
            return
        if req[0] == "items" and len(req) == 3:
            self.items(req[1], req[2])
            return
        token = req[1] if len(req) > 1 else None
        try:
            value, error = self.request(req)
        except Exception as exc:  # noqa: BLE001 - reported to the requester
            value, error = None, f"{req[0]}: {type(exc).__name__}: {exc}"
        if token is not None:
            self.send_notes()  # what the request made (or found) is known before its answer
            self.conn.send(("reply", token, value, error))

    def run(self) -> None:
        frames = _Frames(self.conn.fileno())
        while not self.stop:
            now = time.monotonic()
            if now >= self.due:
                self.flush_due(now)
            try:
                messages = frames.read(min(max(0.0, self.due - now), 0.5))
            except (EOFError, OSError):
                break  # the service went away: finish every file (caller)
            for raw in messages:
                self.handle(raw)
                if self.stop:
                    break
            self.send_notes()

    def send_notes(self) -> None:
        """The flushes not reported yet (one note), and the skipped items' total if it changed."""
        self.send_reports()
        if self.skipped_total != self.reported_skips:
            self.reported_skips = self.skipped_total
            self.note("skipped", 0, self.skipped_total)

    def finish_all(self) -> None:
        for f in self.files.values():
            try:
                f.close()
            except Exception as exc:  # noqa: BLE001 - finish the others
                log.error("recorder %s: could not finish: %s", f.path, exc)
        self.files.clear()


def writer_main(conn: Any) -> None:
    """The writer process: apply requests in order, flush periodically, finish files at the end."""
    # SIGTERM/SIGINT sent to the whole process group (Ctrl-C, systemd, `timeout`) are for the
    # service, which then closes every recording and asks us to exit; if the service dies
    # instead, the socket closes and we finish every file. So both signals are ignored here.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    w = _Writer(conn)
    try:
        w.run()
    except (OSError, EOFError):
        pass  # the socket broke while answering: the service is gone
    finally:
        w.finish_all()


if __name__ == "__main__":
    if len(sys.argv) != 2 or not sys.argv[1].isdigit():
        sys.exit("usage: python -m service.recorder_writer FD  (started by service.recorder.RecorderHost)")
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s recorder-writer %(levelname)s %(message)s")
    install_fast_message_write()
    install_fast_add_message()
    writer_main(Connection(int(sys.argv[1])))
