"""Uploaded logs: streamed to disk under a size limit, then checked before they are accepted.

:func:`receive_body` writes a request body to a file while counting bytes, refusing at
once when ``Content-Length`` declares too much and aborting mid-stream when a chunked
body grows past the limit (:class:`UploadTooLarge` -> HTTP 413).

:func:`check_log` decides whether a file is a log the scorer can read
(:class:`UploadRejected` -> HTTP 422, with the reason): MCAP magic; a pass over the raw
records that validates CRCs and caps each chunk's and the sum of all chunks' declared
uncompressed sizes *before* anything is decompressed (the Python reader trusts those
sizes by default); then :func:`service.mcaplog.read_log` with CRC validation and a record
size cap, and conversion into the estimators' arrays (config present, controls fit the
motion model). A truncated log (writer killed) is accepted and marked ``recovered``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Chunk
from mcap.stream_reader import StreamReader
from starlette.requests import Request

from .mcaplog import LogError, read_log, sequence_from_log
from .messages import MessageError

__all__ = ["MCAP_MAGIC", "UploadTooLarge", "UploadRejected", "LogCheck", "receive_body", "check_log"]

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"


class UploadTooLarge(Exception):
    """The body is larger than the configured limit."""

    def __init__(self, limit: int, declared: int | None = None) -> None:
        what = f"declares {declared} bytes" if declared is not None else "grew past the limit while streaming"
        super().__init__(f"upload too large: the body {what}; expected at most {limit} bytes")
        self.limit = limit


class UploadRejected(ValueError):
    """The file is not a log that can be scored; the text says what was expected."""


@dataclass(frozen=True)
class LogCheck:
    """What the check learnt about an accepted log."""

    bytes: int
    robot_id: str
    estimator: str
    particles: int
    seed: int | None
    controls: int
    observation_epochs: int
    truth: int
    has_true_map: bool
    recovered: bool


async def receive_body(request: Request, dest: Path, max_bytes: int) -> int:
    """Stream ``request``'s body into a new file ``dest``; the number of bytes written.

    Raises :class:`UploadTooLarge` before reading anything when ``Content-Length`` is over
    ``max_bytes``, and as soon as the streamed body passes it. The caller removes ``dest``.
    """
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            n_declared = int(declared)
        except ValueError:
            raise UploadRejected(f"Content-Length {declared!r}: expected a whole number of bytes") from None
        if n_declared > max_bytes:
            raise UploadTooLarge(max_bytes, n_declared)
    n = 0
    with open(dest, "xb") as f:
        async for chunk in request.stream():
            n += len(chunk)
            if n > max_bytes:
                raise UploadTooLarge(max_bytes)
            f.write(chunk)
    return n


def _scan_chunks(path: Path, *, max_record_bytes: int, max_decompressed_bytes: int) -> None:
    """Validate record CRCs and declared chunk sizes without decompressing anything."""
    total = 0
    with open(path, "rb") as f:
        reader = StreamReader(f, emit_chunks=True, validate_crcs=True, record_size_limit=max_record_bytes)
        try:
            for rec in reader.records:
                if isinstance(rec, Chunk):
                    if rec.uncompressed_size > max_record_bytes:
                        raise UploadRejected(
                            f"a chunk declares {rec.uncompressed_size} uncompressed bytes; "
                            f"expected at most {max_record_bytes}"
                        )
                    total += rec.uncompressed_size
                    if total > max_decompressed_bytes:
                        raise UploadRejected(
                            f"the chunks declare more than {max_decompressed_bytes} uncompressed bytes in all; "
                            f"expected at most that"
                        )
        except UploadRejected:
            raise
        except Exception as exc:  # noqa: BLE001 - mcap raises many types; a cut file is left to recovery
            name = type(exc).__name__
            if "crc" in str(exc).lower() or "CRC" in name:
                raise UploadRejected(f"corrupt MCAP record ({name}: {exc}); expected valid CRCs") from None
            log.debug("chunk scan of %s stopped early (%s); leaving it to recovery", path, name)


def check_log(
    path: str | Path,
    *,
    max_record_bytes: int = 64 * 1024 * 1024,
    max_decompressed_bytes: int = 2 * 1024**3,
    label: str = "upload",
) -> LogCheck:
    """Check that ``path`` is a sofastslam MCAP log that can be scored; raises :class:`UploadRejected`."""
    p = Path(path)
    size = p.stat().st_size
    with open(p, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        shown = head[:8].hex() if head else "an empty body"
        raise UploadRejected(f"{label}: expected an MCAP file starting with magic 894d434150300d0a, got {shown}")
    _scan_chunks(p, max_record_bytes=max_record_bytes, max_decompressed_bytes=max_decompressed_bytes)
    try:
        lg = read_log(p, validate_crcs=True, max_record_bytes=max_record_bytes, recover=True, strict=True)
        seq = sequence_from_log(lg)
    except (LogError, MessageError) as exc:
        raise UploadRejected(str(exc).replace(str(p), label)) from None
    except Exception as exc:  # noqa: BLE001 - decompression and decoding errors of a hostile file
        raise UploadRejected(f"{label}: unreadable MCAP content ({type(exc).__name__}: {exc})") from None
    if len(seq.control_stamps_ns) == 0:
        raise UploadRejected(f"{label}: the log has no /control messages; expected at least one control to score")
    assert lg.config is not None  # sequence_from_log checked it
    return LogCheck(
        bytes=size,
        robot_id=lg.config.robot_id,
        estimator=lg.config.estimator,
        particles=lg.config.particles,
        seed=lg.config.seed,
        controls=len(seq.control_stamps_ns),
        observation_epochs=len(seq.epoch_stamps_ns),
        truth=len(lg.truth),
        has_true_map=lg.true_map is not None,
        recovered=lg.recovered,
    )
