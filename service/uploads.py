"""Uploaded logs: streamed to disk under a size limit, then checked before they are accepted.

:func:`receive_body` writes a request body to a file while counting bytes, refusing at
once when ``Content-Length`` declares too much and aborting mid-stream when a chunked
body grows past the limit (:class:`UploadTooLarge` -> HTTP 413).

:func:`check_log` decides whether a file is a log the scorer can read
(:class:`UploadRejected` -> HTTP 422, with the reason): one pass of the bounded, verifying
reader :class:`service.mcap_guard.VerifiedMcap` (record sizes capped, chunks decompressed
by a streaming decompressor that stops at the declared size, chunk, data section and
summary CRCs checked, a corrupt chunk named by its byte offset), decoding every message
of the known topics strictly as it goes (:class:`service.mcap_guard_log.LogTally`: counts,
not the log, stay in memory), then the checks of ``sequence_from_log`` (a run config; every
control fits its motion model) and at least one control. Only a clean truncation (writer
killed: no footer, every complete record valid) is accepted with ``recovered``.
``docs/uploads.md`` lists the limits and the reasons a log is refused.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from starlette.requests import Request

from .mcap_guard import GuardLimits, VerifiedMcap
from .mcap_guard_log import LogTally
from .mcap_guard_records import MCAP_MAGIC
from .mcaplog import LogError
from .messages import MessageError

__all__ = ["MCAP_MAGIC", "UploadTooLarge", "UploadRejected", "LogCheck", "receive_body", "check_log"]

log = logging.getLogger(__name__)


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


def check_log(
    path: str | Path,
    *,
    max_record_bytes: int = 64 * 1024 * 1024,
    max_decompressed_bytes: int = 2 * 1024**3,
    label: str = "upload",
) -> LogCheck:
    """Check that ``path`` is a sofastslam MCAP log that can be scored; raises :class:`UploadRejected`.

    ``max_record_bytes`` caps every record and every chunk's uncompressed content,
    ``max_decompressed_bytes`` all chunks' together. Messages name ``label``, never the path.
    """
    p = Path(path)
    size = p.stat().st_size
    with open(p, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        shown = head[:8].hex() if head else "an empty body"
        raise UploadRejected(f"{label}: expected an MCAP file starting with magic 894d434150300d0a, got {shown}")
    limits = GuardLimits(max_record_bytes=max_record_bytes, max_decompressed_bytes=max_decompressed_bytes)
    vm = VerifiedMcap(p, limits)
    tally = LogTally(label)
    try:
        for channel, message in vm.messages():
            tally.add(channel, message)
        cfg = tally.config(vm.facts.metadata)
    except (LogError, MessageError) as exc:
        raise UploadRejected(_named(exc, p, label)) from None
    if tally.controls == 0:
        raise UploadRejected(f"{label}: the log has no /control messages; expected at least one control to score")
    if vm.facts.recovered:
        log.info("%s accepted as a truncated log (cut at %s)", label, vm.facts.cut_at)
    return LogCheck(
        bytes=size,
        robot_id=cfg.robot_id,
        estimator=cfg.estimator,
        particles=cfg.particles,
        seed=cfg.seed,
        controls=tally.controls,
        observation_epochs=tally.observation_epochs,
        truth=tally.truth,
        has_true_map=tally.has_true_map,
        recovered=vm.facts.recovered,
    )


def _named(exc: Exception, path: Path, label: str) -> str:
    """The error text with ``label`` in place of any server path, prefixed with the label once."""
    text = str(exc).replace(str(path), label).replace(path.name, label)
    return text if text.startswith(label) else f"{label}: {text}"
