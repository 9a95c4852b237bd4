"""Building blocks of the hostile message generators (``clients/hostile.py``): the two sources
of randomness behind one :class:`Draw` interface, the message and context types.

Kept apart from the classes themselves (``clients/hostile_classes.py``) so the table in
``clients/hostile.py`` and every class import these without a cycle.
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

__all__ = [
    "Draw", "RngDraw", "StrategyDraw", "pick", "pick_any", "Hostile", "Context", "HostileClass", "Maker",
    "OWN", "OTHER", "PREFIX", "INT64_MAX", "LATE_MARGIN_NS",
]

T = TypeVar("T")

OWN = "own"
OTHER = "other"
PREFIX = "sofastslam/robots/"
INT64_MAX = 2**63 - 1
#: late messages are made only while the valid stream is less than this far (stamps) ahead of what
#: its session has processed, so a late stamp stays within the session's time_jump_back_s (1 s)
LATE_MARGIN_NS = 500_000_000


class Draw(Protocol):
    """The randomness a class draws from (hypothesis or numpy), integers inclusive of both ends."""

    def integer(self, lo: int, hi: int) -> int: ...

    def blob(self, n: int) -> bytes: ...

    def grouped(self, fn: Callable[["Draw"], T]) -> T:
        """``fn(draw)`` as one unit (hypothesis: one ``draw`` call, one line in a failure report)."""
        ...


def pick(draw: Draw, options: Sequence[T]) -> T:
    """One of ``options`` (a fixed list: its length is part of the draw's shape)."""
    return options[draw.integer(0, len(options) - 1)]


def pick_any(draw: Draw, options: Sequence[T]) -> T:
    """One of ``options`` whose length depends on the run (hypothesis needs the same draws for the
    same choices whatever the service did: one draw of a fixed range, reduced modulo the length)."""
    return options[draw.integer(0, 2**16 - 1) % len(options)]


class RngDraw:
    """Draws from a seeded ``numpy.random.Generator`` (``sofastslam fuzz``)."""

    def __init__(self, rng: Any) -> None:
        self.rng = rng

    def integer(self, lo: int, hi: int) -> int:
        if hi - lo < 2**62:
            return lo + int(self.rng.integers(0, hi - lo + 1))
        return lo + int.from_bytes(self.rng.bytes(16), "little") % (hi - lo + 1)

    def blob(self, n: int) -> bytes:
        return bytes(self.rng.bytes(n))

    def grouped(self, fn: Callable[[Draw], T]) -> T:
        return fn(self)


class StrategyDraw:
    """Draws through hypothesis (``draw`` of ``st.composite`` or ``st.data().draw``); hypothesis is
    imported only here, so the command does not need it."""

    def __init__(self, draw: Callable[[Any], Any]) -> None:
        from hypothesis import strategies as st

        self._draw = draw
        self._st = st

    def integer(self, lo: int, hi: int) -> int:
        return int(self._draw(self._st.integers(lo, hi)))

    def blob(self, n: int) -> bytes:
        return bytes(self._draw(self._st.binary(min_size=n, max_size=n)))

    def grouped(self, fn: Callable[[Draw], T]) -> T:
        return self._draw(self._st.composite(lambda draw: fn(StrategyDraw(draw)))())


@dataclass(frozen=True)
class Hostile:
    """One message to put: ``key``, ``payload``; ``cls`` and ``target`` say where it came from."""

    cls: str
    key: str
    payload: bytes
    target: str

    def __repr__(self) -> str:  # payloads can be megabytes: a failure report shows their start
        head = self.payload[:96] + (b"..." if len(self.payload) > 96 else b"")
        return f"Hostile({self.cls}, {self.target}, {self.key!r}, {len(self.payload)} B: {head!r})"

    def _repr_pretty_(self, p: Any, cycle: bool) -> None:  # hypothesis' failure report uses this
        p.text(repr(self))


@dataclass
class Context:
    """What the classes need to know about the run (updated by the sender as it goes).

    :attr:`late_stamp_ns`: a stamp certainly older than what the valid robot's session has
    processed, yet within its ``time_jump_back_s`` (1 s) of it; from the processed stamp the
    sender reads in the session's status (:meth:`note_processed`), and None (no late messages)
    while the valid stream is :data:`LATE_MARGIN_NS` or more ahead of that stamp.
    """

    valid_robot: str
    others: tuple[str, ...] = ("h0", "h1", "h2", "h3")
    max_payload_bytes: int = 1024 * 1024
    max_map_payload_bytes: int = 16 * 1024 * 1024
    processed_ns: int | None = None
    #: per channel of the valid robot: (seq, stamp, payload) of recent messages sent
    sent: dict[str, deque[tuple[int, int, bytes]]] = field(
        default_factory=lambda: {c: deque(maxlen=256) for c in ("control", "observations", "truth")}
    )
    last_stamp_ns: int = 0
    next_seq: int = 1 << 40  # fresh seqs of hostile messages: never one of the valid stream's
    other_stamps: dict[str, int] = field(default_factory=dict)

    def note_valid(self, channel: str, payload: bytes) -> None:
        """Remember one valid message of the valid robot as sent (for duplicates and templates)."""
        if channel not in self.sent:
            return
        d = json.loads(payload)
        self.sent[channel].append((int(d["seq"]), int(d["stamp_ns"]), payload))
        self.last_stamp_ns = max(self.last_stamp_ns, int(d["stamp_ns"]))

    def note_processed(self, stamp_ns: int | None) -> None:
        """The valid session's last processed stamp, as read from its status (never decreases)."""
        if stamp_ns is not None and (self.processed_ns is None or stamp_ns > self.processed_ns):
            self.processed_ns = int(stamp_ns)

    @property
    def late_stamp_ns(self) -> int | None:
        p = self.processed_ns
        if p is None or p < 1 or self.last_stamp_ns - p >= LATE_MARGIN_NS:
            return None
        return p - 1

    def fresh_seq(self) -> int:
        self.next_seq += 1
        return self.next_seq

    def own_key(self, channel: str) -> str:
        return f"{PREFIX}{self.valid_robot}/{channel}" if channel else f"{PREFIX}{self.valid_robot}"


Maker = Callable[[Draw, Context], list[Hostile]]


@dataclass(frozen=True)
class HostileClass:
    """One class of hostile input: ``weight`` (relative frequency) and ``make`` (its messages)."""

    name: str
    target: str
    weight: int
    make: Maker
