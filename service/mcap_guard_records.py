"""Record-level pieces of the bounded MCAP reader (``service/mcap_guard.py``).

:class:`McapCorrupt` (the one error, naming a byte offset), an exact field reader that
lets the mcap library's record classes parse one record body but never past its end, and
:func:`decompress_chunk`, which asks a streaming decompressor for at most a chunk's
declared size plus one byte. See ``docs/uploads.md``.
"""

from __future__ import annotations

import io
import struct
from collections.abc import Callable
from typing import TypeVar

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.records import Chunk, Message

from .mcaplog_writer import LogError

__all__ = ["MCAP_MAGIC", "RECORD_HEAD", "McapCorrupt", "Exact", "parse", "read_message", "decompress_chunk"]

MCAP_MAGIC = b"\x89MCAP0\r\n"
RECORD_HEAD = struct.Struct("<BQ")  # opcode, record length
_MESSAGE_FIXED = 2 + 4 + 8 + 8  # channel id, sequence, log time, publish time
_PIECE = 1 << 20  # decompressor output per call
_R = TypeVar("_R")


class McapCorrupt(LogError):
    """The file is damaged or hostile; ``offset`` is the byte offset of the offending record."""

    def __init__(self, offset: int, message: str) -> None:
        super().__init__(f"byte offset {offset}: {message}")
        self.offset = offset
        self.detail = message


class _Short(Exception):
    """A field ran past the end of its record."""


class Exact(ReadDataStream):
    """mcap's field reader over one record body, refusing reads past its end."""

    def read(self, length: int) -> bytes:
        try:
            data = super().read(length)
        except EndOfFile:
            raise _Short() from None
        if len(data) != length:
            raise _Short()
        return data


def parse(reader: Callable[[ReadDataStream], _R], body: bytes | memoryview, what: str, offset: int) -> _R:
    """A record's fields parsed by the mcap class ``reader`` from exactly ``body``."""
    try:
        return reader(Exact(io.BytesIO(body)))
    except _Short:
        raise McapCorrupt(offset, f"a {what} record whose fields run past its length ({len(body)} bytes)") from None
    except UnicodeDecodeError:
        raise McapCorrupt(offset, f"a {what} record with a string that is not UTF-8; expected UTF-8 text") from None


def read_message(body: bytes | memoryview, offset: int) -> Message:
    """A Message record (its data is the rest of the body, so the body must hold the fixed fields)."""
    if len(body) < _MESSAGE_FIXED:
        raise McapCorrupt(offset, f"a Message record of {len(body)} bytes; expected at least {_MESSAGE_FIXED}")
    return parse(lambda s: Message.read(s, len(body)), body, "Message", offset)


def decompress_chunk(chunk: Chunk, offset: int) -> bytes | bytearray:
    """A chunk's content, exactly its declared size: the decompressor is never asked for more than that plus one byte."""
    declared = chunk.uncompressed_size
    where = f"the chunk at byte offset {offset}"
    if chunk.compression == "":
        if len(chunk.data) != declared:
            raise McapCorrupt(
                offset, f"{where} is uncompressed with {len(chunk.data)} bytes but declares {declared}; expected them equal"
            )
        return chunk.data
    out = bytearray()
    try:
        if chunk.compression == "zstd":
            reader = zstandard.ZstdDecompressor().stream_reader(chunk.data, read_across_frames=True)
            while len(out) < declared:
                piece = reader.read(min(_PIECE, declared - len(out)))
                if not piece:
                    break
                out += piece
            extra = reader.read(1) if len(out) == declared else b""
        elif chunk.compression == "lz4":
            dec = lz4.frame.LZ4FrameDecompressor()
            data: bytes = chunk.data
            while len(out) < declared and not dec.eof:
                piece = dec.decompress(data, max_length=min(_PIECE, declared - len(out)))
                data = b""
                out += piece
                if dec.needs_input and not piece:
                    break  # the frame is cut: the size check below refuses it
            extra = b""
            if len(out) == declared:
                if not dec.eof:
                    extra = dec.decompress(b"", max_length=1)
                if not extra and not dec.eof:
                    raise McapCorrupt(offset, f"{where} holds an lz4 frame without its end; expected a complete frame")
                if dec.eof and dec.unused_data:
                    extra = dec.unused_data[:1]  # bytes after the frame
        else:
            raise McapCorrupt(
                offset, f"{where} uses compression {chunk.compression!r}; expected '', 'zstd' or 'lz4'"
            )
    except McapCorrupt:
        raise
    except Exception as exc:  # noqa: BLE001 - zstandard.ZstdError, lz4's RuntimeError on corrupt frames
        raise McapCorrupt(
            offset, f"{where} does not decompress as {chunk.compression} ({type(exc).__name__}: {exc}); "
            "expected valid compressed data"
        ) from None
    if len(out) < declared:
        raise McapCorrupt(
            offset, f"{where} declares {declared} uncompressed bytes but holds {len(out)}; expected the declared size"
        )
    if extra:
        raise McapCorrupt(
            offset, f"{where} declares {declared} uncompressed bytes but holds more (decompression stopped there); "
            "expected the declared size"
        )
    return out
