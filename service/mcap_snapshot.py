"""Finished MCAP files from recordings still being written (or whose writer died), without re-encoding.

A snapshot is a recording's flushed prefix verbatim plus the few kilobytes that finish it
(``service/mcap_summary.py`` scans the prefix's record headers and builds them), so its first
byte is ready after the flush and a header scan, not after re-encoding every message.

- :func:`prefix_stream` -- a finished file of the first ``offset`` bytes (a flush boundary);
- :func:`finished_file_stream` -- a finished file as is (an unfinished one is recovered first);
- :func:`copy_finished_prefix` -- the same as :func:`prefix_stream`, written to a file;
- :func:`recover_in_place` -- rewrite an unfinished file (writer killed) as a finished one,
  up to its last complete chunk whose CRC checks (temporary file, then ``os.replace``);
- :func:`finish_unfinished` -- the same for every unfinished file of a directory (at start).

See docs/recording.md.
"""

from __future__ import annotations

import io
import logging
import os
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from .mcap_summary import Scan, SnapshotError, finish_records, is_finished, scan

__all__ = [
    "Scan",
    "SnapshotError",
    "SnapshotStream",
    "prefix_stream",
    "finished_file_stream",
    "copy_finished_prefix",
    "recover_in_place",
    "finish_unfinished",
]

log = logging.getLogger(__name__)


class SnapshotStream(Iterator[bytes]):
    """A finished MCAP file as blocks of bytes: ``length`` bytes of ``f`` verbatim, then ``tail``.

    ``size`` is the total (for a Content-Length). The file is open from construction on, so
    a later rename or rewrite of the path does not change what is streamed. Closes the file
    when exhausted or on :meth:`close`.
    """

    def __init__(self, f: IO[bytes], length: int, tail: bytes, *, chunk: int = 1 << 20, messages: int = 0) -> None:
        if chunk <= 0:
            raise ValueError(f"chunk: expected a block size > 0, got {chunk}")
        self._f: IO[bytes] | None = f
        self._left = int(length)
        self._tail: bytes | None = tail
        self._chunk = int(chunk)
        self.size = int(length) + len(tail)
        self.messages = messages
        f.seek(0)

    def __next__(self) -> bytes:
        if self._f is not None and self._left > 0:
            block = self._f.read(min(self._chunk, self._left))
            if not block:
                self.close()
                raise SnapshotError(f"file shrank while streaming ({self._left} bytes missing)")
            self._left -= len(block)
            return block
        self._close_file()
        if self._tail is not None:
            tail, self._tail = self._tail, None
            if tail:
                return tail
        raise StopIteration

    def _close_file(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def close(self) -> None:
        self._close_file()
        self._tail = None

    def __del__(self) -> None:
        self._close_file()


def prefix_stream(path: str | Path, offset: int, *, chunk: int = 1 << 20) -> SnapshotStream:
    """A finished MCAP file of the first ``offset`` bytes of ``path`` (a flush boundary of a file
    being written; bytes beyond ``offset`` are never read). The scan happens now; the bytes as
    the stream is consumed."""
    f = open(path, "rb")
    try:
        s = scan(f, offset)
        if s.stopped:
            log.warning("%s: snapshot ends at byte %d, before the flushed %d (%s)", path, s.end, offset, s.stopped)
        return SnapshotStream(f, s.end, finish_records(s), chunk=chunk, messages=s.message_count)
    except BaseException:
        f.close()
        raise


def finished_file_stream(path: str | Path, chunk: int = 1 << 20) -> SnapshotStream:
    """The MCAP file ``path`` for download: verbatim if finished, else recovered up to its last
    complete chunk (the file itself is not changed)."""
    f = open(path, "rb")
    try:
        if is_finished(f):
            size = f.seek(0, io.SEEK_END)
            return SnapshotStream(f, size, b"", chunk=chunk)
        s = scan(f, recover=True)
        return SnapshotStream(f, s.end, finish_records(s), chunk=chunk, messages=s.message_count)
    except BaseException:
        f.close()
        raise


def copy_finished_prefix(src: str | Path, offset: int, dest: str | Path) -> int:
    """Write a finished MCAP copy of the first ``offset`` bytes of ``src`` (a flushed, unfinished
    file) to ``dest``; returns the number of messages in it."""
    stream = prefix_stream(src, offset)
    with open(dest, "wb") as out:
        for block in stream:
            out.write(block)
    return stream.messages


def recover_in_place(path: str | Path, upto: int | None = None) -> Scan:
    """Rewrite the unfinished MCAP ``path`` as a finished file: the prefix up to byte ``upto``
    (a flush boundary), or without it up to the last complete chunk whose CRC checks, then the
    summary and footer. Written to a temporary file in the same directory, then ``os.replace``:
    a reader never sees a half-written file. A finished file is left as it is."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.recovering")
    with open(path, "rb") as f:
        if is_finished(f):
            return Scan(end=f.seek(0, io.SEEK_END), finished=True)
        s = scan(f, upto, recover=upto is None)
        if upto is not None and s.stopped:  # not a clean boundary after all: check every chunk
            s = scan(f, upto, recover=True)
        stream = SnapshotStream(f, s.end, finish_records(s))
        try:
            with open(tmp, "wb") as out:
                for block in stream:
                    out.write(block)
                out.flush()
                os.fsync(out.fileno())
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    os.replace(tmp, path)
    log.info("recording %s finished after its writer died: %d messages, %d bytes kept",
             path.name, s.message_count, s.end)
    return s


def finish_unfinished(directory: str | Path) -> list[Path]:
    """Finish (:func:`recover_in_place`) every unfinished ``*.mcap`` in ``directory``: files
    left by a service and writer killed together. Call it only when no writer has files there
    open (at service start). Returns the files it finished; one that cannot be read is logged
    and left as it is."""
    done = []
    for p in sorted(Path(directory).glob("*.mcap")):
        try:
            with open(p, "rb") as f:
                if is_finished(f):
                    continue
            recover_in_place(p)
            done.append(p)
        except (OSError, SnapshotError) as exc:
            log.warning("recording %s left unfinished: %s", p, exc)
    return done
