"""The writer process's reader of its socket (service/recorder_writer.py ``_Frames``): every message
``multiprocessing.connection.Connection`` sends comes out whole and in order, whatever the sizes (many in
one read, one larger than the read buffer, a header split across reads, the 8-byte length form), nothing
before it is complete, and the end of the stream is EOFError."""

from __future__ import annotations

import socket
import struct
import threading
from multiprocessing.connection import Connection

import pytest

from service.recorder_writer import _READ, _Frames


def _receive(frames: _Frames, n: int) -> list[bytes]:
    out: list[bytes] = []
    while len(out) < n:
        out += frames.read(30.0)
    return out


def test_every_message_comes_out_whole_and_in_order() -> None:
    a, b = socket.socketpair()
    sender = Connection(a.detach())
    frames = _Frames(b.fileno())
    sizes = [0, 1, 3, 4, 5, 100, 16_384, 16_385, 3 * _READ + 17, 7, _READ - 4, _READ, 2] + [11] * 500
    msgs = [bytes([k % 251]) * s for k, s in enumerate(sizes)]
    t = threading.Thread(target=lambda: [sender.send_bytes(m) for m in msgs])
    t.start()
    got = _receive(frames, len(msgs))
    t.join()
    assert got == msgs
    assert frames.read(0.0) == []  # nothing more arrived
    sender.close()
    with pytest.raises(EOFError):
        frames.read(5.0)
    b.close()


def test_a_split_header_and_the_long_length_form() -> None:
    a, b = socket.socketpair()
    frames = _Frames(b.fileno())
    whole = struct.pack("!i", 3) + b"abc" + struct.pack("!i", -1) + struct.pack("!Q", 5) + b"hello"
    a.sendall(whole[:2])
    assert frames.read(5.0) == []  # half a header: nothing yet
    a.sendall(whole[2:13])  # the first message, and the long form's header cut in two
    assert frames.read(5.0) == [b"abc"]
    a.sendall(whole[13:])
    assert frames.read(5.0) == [b"hello"]
    a.close()
    b.close()
