"""The MCAP message record in two buffer writes, for the recorder's writer process
(``service/recorder_writer.py``; split from it by job): :func:`install_fast_message_write`
uses :func:`_fast_message_write` only when it encodes sample records byte for byte as the
installed ``mcap`` library does.
"""

from __future__ import annotations

import logging
import struct

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Message

__all__ = ["install_fast_message_write"]

log = logging.getLogger("service.recorder_writer")

_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel_id, sequence, log_time, publish_time


def _fast_message_write(self: Message, stream: RecordBuilder) -> None:
    """``mcap.records.Message.write`` in two buffer writes (the library packs each field
    separately and seeks back to patch the record length): the same bytes."""
    data = self.data
    buf = stream._buffer
    buf.write(_MESSAGE_HEAD.pack(
        Opcode.MESSAGE, 22 + len(data), self.channel_id, self.sequence, self.log_time, self.publish_time
    ))
    buf.write(data)


def install_fast_message_write() -> bool:
    """Use :func:`_fast_message_write` for MCAP message records in this (writer) process, if it
    encodes sample records byte for byte as the installed library does; returns whether it does.
    The records are most of the writer's work (a message per input, per estimate, per pose)."""
    if Message.write is _fast_message_write:
        return True
    samples = [
        Message(channel_id=3, log_time=1_234_567_890_123, data=b'{"a":1}', publish_time=1_234_567_890_124, sequence=42),
        Message(channel_id=65535, log_time=2**64 - 1, data=b"", publish_time=0, sequence=2**32 - 1),
    ]
    for m in samples:
        ref, fast = RecordBuilder(), RecordBuilder()
        ref.write(b"prefix")
        fast.write(b"prefix")
        Message.write(m, ref)
        _fast_message_write(m, fast)
        if ref.count != fast.count or ref.end() != fast.end():
            log.warning("recorder: mcap %s encodes messages differently; using its own writer", Message.__module__)
            return False
    Message.write = _fast_message_write  # type: ignore[method-assign]
    return True
