"""Hostile Zenoh messages for the live service, described once for two sources of randomness.

Used by ``tests/test_fuzz_ingest.py`` (hypothesis: :class:`StrategyDraw` over ``st.data()``, or
:func:`hostile_messages` as a strategy) and by ``sofastslam fuzz`` (a seeded
``numpy.random.Generator``: :class:`RngDraw`). Each :class:`HostileClass` builds its messages
from a :class:`Draw`, so both sources share the one description in :data:`CLASSES`.

Where each class is aimed (``target``; see docs/design.md "Service internals" for the keys):

- ``own``: the valid robot's own keys (``sofastslam/robots/<valid>/...``). Only messages that
  must change no state of its estimate: invalid ones (non-finite and huge numbers, stamps and
  seqs beyond int64 or negative, strings and bools for numbers, unknown and missing fields,
  wrong shapes, bad JSON and random bytes, payloads over ``max_payload_bytes``, unknown
  channels, configs the service must refuse), duplicate seqs of messages it already sent, and
  late stamps (older than what the session has processed; only when the caller knows that
  stamp: :attr:`Context.late_stamp_ns`). So its estimate stays comparable with an offline run.
- ``other``: a pool of other robot ids, odd robot ids and keys outside any robot. These may
  change the state of those robots (that is the point): bad and over-limit configs, rapid
  restarts, valid-looking data with huge, tiny and negative-zero numbers, huge landmark ids,
  stamps out of order, jumping back, beyond the horizon, at 2**63-1.

The valid robot's own stream may also be sent out of order (:func:`reorder_valid`: an
observation swapped with the control that follows it), which the session's reorder buffer
undoes, so the estimate is still the offline one.
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

__all__ = [
    "Draw",
    "RngDraw",
    "StrategyDraw",
    "Hostile",
    "HostileClass",
    "Context",
    "CLASSES",
    "OWN",
    "OTHER",
    "ODD_ROBOT_IDS",
    "draw_hostile",
    "hostile_messages",
    "reorder_valid",
    "class_names",
    "count_by_class",
]

T = TypeVar("T")

OWN = "own"
OTHER = "other"
PREFIX = "sofastslam/robots/"
INT64_MAX = 2**63 - 1
#: late messages are made only while the valid stream is less than this far (stamps) ahead of what
#: its session has processed, so a late stamp stays within the session's time_jump_back_s (1 s)
LATE_MARGIN_NS = 500_000_000

#: robot ids the service must refuse (every one is a valid Zenoh key chunk unless noted)
ODD_ROBOT_IDS: tuple[str, ...] = (
    "a\n",  # trailing newline: passes re.match(...$), not re.fullmatch
    "valid\n",  # the valid robot's id + newline: must not reach its session
    "ünïcødé",
    "x" * 65,
    "*",
    "**",
    "..",
    ".",
    "a b",
    "a$*",
    "r\x00",
    "r\t",
    "",  # empty chunk: Zenoh itself refuses the key (counted by the sender as refused)
    "a#b",  # '#' is forbidden in Zenoh keys: refused by Zenoh too
)
#: keys that are not ``sofastslam/robots/<id>/<channel>`` (wildcards and prefixes still reach the subscriber)
ODD_KEYS: tuple[str, ...] = (
    "sofastslam/**",
    "sofastslam/robots/**",
    "sofastslam/robots/*/config",
    "sofastslam/robots/*/control",
    "sofastslam/robots/**/observations",
    "sofastslam/robots/$*/truth",
)
#: channels that do not exist ("" is the robot key itself, without a channel)
UNKNOWN_CHANNELS: tuple[str, ...] = (
    "odometry", "Control", "control/x", "truth/map/x", "config/x", "", "pose", "state", "events", "truth/maps",
)
NON_FINITE_TEXT: tuple[str, ...] = ("NaN", "Infinity", "-Infinity", "1e309", "-1e309", "-NaN")
#: beyond every bound of the schema and of InputLimits' defaults (docs/messages.md)
HUGE_TEXT: tuple[str, ...] = ("1e300", "-1e300", "1e308", "1.7976931348623157e308", "1e10", "-5e12", "1e20")
HUGE_INTS: tuple[int, ...] = (2**63, 2**64, 2**64 + 1, 2**100, -1, -(2**63), 10**30)
#: not numbers (JSON text), for int and float fields
WRONG_TYPE_TEXT: tuple[str, ...] = ('"1000"', "true", "false", "null", "[]", "{}", '"1e3"', '"NaN"', '""')
#: numbers for the "other" robots: some valid, some not (valid ones may change those robots' state)
ODD_FLOATS: tuple[str, ...] = (
    "-0", "0", "5e-324", "-5e-324", "1e-300", "999", "-999", "1e3", "1e8", "1e300", "3.0", "0.5", "-0.0",
)
BAD_JSON: tuple[bytes, ...] = (
    b"", b" ", b"null", b"[]", b"{}", b"0", b'"x"', b"{", b"}", b'{"stamp_ns":', b"\xff\xfe\xfd", b"\x00" * 8,
    b"[" * 2000 + b"]" * 2000, b'{"a":' * 500 + b"1" + b"}" * 500, b'{"stamp_ns": 1, "seq": 1, "u": [1, 2]}{}',
    b"\xef\xbb\xbf{}", b'{"stamp_ns": 1e400}', b"'single quotes'",
)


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


# ---------------------------------------------------------------------------------------------- templates
def _template(draw: Draw, ctx: Context, channel: str) -> dict[str, Any]:
    """A valid-looking message of ``channel`` a little ahead of the valid stream, with a fresh seq."""
    stamp = ctx.last_stamp_ns + 1 + draw.integer(0, 10_000_000)
    seq = ctx.fresh_seq()
    if channel == "control":
        return {"stamp_ns": stamp, "seq": seq, "u": [3.0, 0.01 * draw.integer(-30, 30)]}
    if channel == "observations":
        n = draw.integer(1, 3)
        return {"stamp_ns": stamp, "seq": seq, "observations": [
            {"range_m": 5.0 + i, "bearing_rad": 0.1 * i, "landmark_id": draw.integer(0, 20)} for i in range(n)
        ]}
    return {"stamp_ns": stamp, "seq": seq, "x": 1.0, "y": 2.0, "theta": 0.5}


_FLOAT_PATHS = {
    "control": (("u", 0), ("u", 1)),
    "observations": (("observations", 0, "range_m"), ("observations", 0, "bearing_rad")),
    "truth": (("x",), ("y",), ("theta",)),
}
_INT_PATHS = (("stamp_ns",), ("seq",))
_DATA = ("control", "observations", "truth")
_MARK = "__HOSTILE_VALUE__"


def _set(obj: Any, path: tuple[Any, ...], value: Any) -> None:
    for p in path[:-1]:
        obj = obj[p]
    obj[path[-1]] = value


def _with_text(obj: dict[str, Any], path: tuple[Any, ...], text: str) -> bytes:
    """``obj`` as JSON with the value at ``path`` replaced by raw JSON ``text``."""
    _set(obj, path, _MARK)
    return json.dumps(obj).replace(f'"{_MARK}"', text).encode()


def _own(cls: str, ctx: Context, channel: str, payload: bytes) -> list[Hostile]:
    return [Hostile(cls, ctx.own_key(channel), payload, OWN)]


# ---------------------------------------------------------------------------------------------- own: invalid
def _non_finite(draw: Draw, ctx: Context) -> list[Hostile]:
    ch = pick(draw, _DATA)
    return _own("non_finite", ctx, ch, _with_text(_template(draw, ctx, ch), pick(draw, _FLOAT_PATHS[ch]),
                                                 pick(draw, NON_FINITE_TEXT)))


def _huge_number(draw: Draw, ctx: Context) -> list[Hostile]:
    ch = pick(draw, _DATA)
    return _own("huge_number", ctx, ch, _with_text(_template(draw, ctx, ch), pick(draw, _FLOAT_PATHS[ch]),
                                                  pick(draw, HUGE_TEXT)))


def _huge_stamp(draw: Draw, ctx: Context) -> list[Hostile]:
    ch = pick(draw, _DATA)
    return _own("huge_stamp", ctx, ch, _with_text(_template(draw, ctx, ch), pick(draw, _INT_PATHS),
                                                 str(pick(draw, HUGE_INTS))))


def _wrong_type(draw: Draw, ctx: Context) -> list[Hostile]:
    ch = pick(draw, _DATA)
    obj = _template(draw, ctx, ch)
    if draw.integer(0, 2) == 0:  # a float for an int field (strict: 1000.0 is not a stamp)
        path = pick(draw, _INT_PATHS)
        text = f"{float(obj[path[0]])!r}"
    else:
        path = pick(draw, _INT_PATHS + _FLOAT_PATHS[ch])
        text = pick(draw, WRONG_TYPE_TEXT)
        if path == ("theta",) and text == "null":  # theta is optional: null would be a valid truth
            path = ("x",)
    return _own("wrong_type", ctx, ch, _with_text(obj, path, text))


def _unknown_field(draw: Draw, ctx: Context) -> list[Hostile]:
    ch = pick(draw, _DATA)
    obj = _template(draw, ctx, ch)
    name = pick(draw, ("extra", "U", "stamp", "Seq", "robot_id", "__proto__", ""))
    if ch == "observations" and draw.integer(0, 1):
        obj["observations"][0][name] = 1
    else:
        obj[name] = pick(draw, (1, None, "x", [1.0]))
    return _own("unknown_field", ctx, ch, json.dumps(obj).encode())


def _missing_field(draw: Draw, ctx: Context) -> list[Hostile]:
    ch = pick(draw, _DATA)
    obj = _template(draw, ctx, ch)
    required = {"control": ("stamp_ns", "seq", "u"), "observations": ("stamp_ns", "seq", "observations"),
                "truth": ("stamp_ns", "seq", "x", "y")}[ch]
    if ch == "observations" and draw.integer(0, 1):
        del obj["observations"][0][pick(draw, ("range_m", "bearing_rad"))]
    else:
        del obj[pick(draw, required)]
    return _own("missing_field", ctx, ch, json.dumps(obj).encode())


def _wrong_shape(draw: Draw, ctx: Context) -> list[Hostile]:
    ch = pick(draw, ("control", "observations"))
    obj = _template(draw, ctx, ch)
    if ch == "control":
        obj["u"] = [1.0] * pick(draw, (0, 1, 3, 4, 7, 100))
    else:
        k = draw.integer(0, 2)
        if k == 0:
            obj["observations"] = [{"range_m": 5.0, "bearing_rad": 0.1, "landmark_id": 1}] * 1001
        elif k == 1:
            obj["observations"] = [[5.0, 0.1]]
        else:
            obj["observations"] = {"range_m": 5.0, "bearing_rad": 0.1}
    return _own("wrong_shape", ctx, ch, json.dumps(obj).encode())


def _bad_json(draw: Draw, ctx: Context, target: str = OWN, robot: str | None = None,
              cls: str = "bad_json") -> list[Hostile]:
    ch = pick(draw, ("control", "observations", "truth", "truth/map", "config"))
    k = draw.integer(0, 2)
    if k == 0:
        payload = pick(draw, BAD_JSON)
    elif k == 1:
        payload = draw.blob(draw.integer(1, 256))
        if payload[:1] in (b"{", b"[", b" ", b"\t", b"\n", b"\r"):  # keep random bytes random, never JSON
            payload = b"\x80" + payload
    else:  # a valid message cut short (strictly before its closing brace: never valid)
        full = json.dumps(_template(draw, ctx, ch if ch in _DATA else "control")).encode()
        payload = full[: draw.integer(0, 2**16 - 1) % (len(full) - 1)]
    rid = ctx.valid_robot if robot is None else robot
    return [Hostile(cls, f"{PREFIX}{rid}/{ch}", payload, target)]


def _padded(obj: dict[str, Any], size: int) -> bytes:
    body = json.dumps(obj).encode()
    return body[:-1] + b" " * max(0, size - len(body)) + b"}"


def _oversize(draw: Draw, ctx: Context) -> list[Hostile]:
    """Valid JSON padded with whitespace past the payload limit (rejected before parsing)."""
    ch = pick(draw, _DATA)
    size = ctx.max_payload_bytes + 1 + draw.integer(0, 4096)
    return _own("oversize", ctx, ch, _padded(_template(draw, ctx, ch), size))


def _oversize_map(draw: Draw, ctx: Context) -> list[Hostile]:
    size = ctx.max_map_payload_bytes + 1 + draw.integer(0, 4096)
    obj = {"stamp_ns": ctx.last_stamp_ns + 1, "landmarks": [{"id": 0, "x": 1.0, "y": 2.0}]}
    return _own("oversize_map", ctx, "truth/map", _padded(obj, size))


def _unknown_channel(draw: Draw, ctx: Context) -> list[Hostile]:
    ch = pick(draw, UNKNOWN_CHANNELS)
    return _own("unknown_channel", ctx, ch, json.dumps(_template(draw, ctx, "control")).encode())


def _config(robot_id: str, **update: Any) -> dict[str, Any]:
    cfg: dict[str, Any] = {"robot_id": robot_id, "estimator": "sofastslam", "particles": 20, "seed": 7}
    cfg.update(update)
    return cfg


#: configs the service must refuse: (field updates or raw JSON edits); all have a matching robot_id
_BAD_CONFIGS: tuple[dict[str, Any], ...] = (
    {"seed": -1}, {"seed": 2**64}, {"seed": "1"}, {"seed": 1.5}, {"particles": 0}, {"particles": -5},
    {"particles": 100_000}, {"particles": 6000}, {"particles": 100_001}, {"particles": "100"}, {"particles": 100.0},
    {"particles": True}, {"estimator": "fastslam3"}, {"estimator": ""}, {"control_noise": [0.1, 0.1, 0.1]},
    {"control_noise": []}, {"control_noise": [-1.0, 0.1]}, {"motion_model": {"name": "tank"}},
    {"unknown": 1}, {"initial_pose": [1e300, 0.0, 0.0]}, {"sensor": {"fov_rad": 7.0}},
    {"sensor": {"sigma_range_m": 0.0}}, {"start_stamp_ns": 2**64}, {"start_stamp_ns": -1},
    {"limits": {"max_abs_control": -1.0}},
)


def _bad_config_own(draw: Draw, ctx: Context) -> list[Hostile]:
    """A config on the valid robot's key that must be refused, its session left untouched."""
    k = draw.integer(0, len(_BAD_CONFIGS))
    if k == len(_BAD_CONFIGS):  # valid in itself, for another robot id
        obj = _config(pick(draw, ctx.others))
    else:
        obj = _config(ctx.valid_robot, **_BAD_CONFIGS[k])
    return _own("bad_config_own", ctx, "config", json.dumps(obj).encode())


# ---------------------------------------------------------------------------------------------- own: no-ops
def _fallback(draw: Draw, ctx: Context, cls: str) -> list[Hostile]:
    """When a class has nothing to aim at yet (no valid message sent, no processed stamp known): an
    invalid message in its place, made without further draws (the same draws whatever the state)."""
    obj = {"stamp_ns": -1 - ctx.fresh_seq() % 1000, "seq": ctx.fresh_seq(), "u": [3.0, 0.0]}
    return _own(cls, ctx, "control", json.dumps(obj).encode())


def _duplicate(draw: Draw, ctx: Context) -> list[Hostile]:
    """A seq the valid robot already sent: the same message again, or new content under that seq."""
    ch = pick(draw, _DATA)
    back = draw.integer(0, 63)
    new_content = draw.integer(0, 1)
    obj = _template(draw, ctx, ch)
    sent = ctx.sent[ch]
    if not sent:
        return _fallback(draw, ctx, "duplicate_fallback")
    seq, _stamp, payload = sent[-1 - back % len(sent)]
    if new_content:
        obj["seq"] = seq
        payload = json.dumps(obj).encode()
    return _own("duplicate", ctx, ch, payload)


def _late(draw: Draw, ctx: Context) -> list[Hostile]:
    """A fresh seq with a stamp the session has already passed (dropped as late)."""
    ch = pick(draw, ("control", "observations"))
    obj = _template(draw, ctx, ch)
    back = draw.integer(0, 1000)
    late = ctx.late_stamp_ns
    if late is None or late - back < 0:
        return _fallback(draw, ctx, "late_fallback")
    obj["stamp_ns"] = late - back
    return _own("late", ctx, ch, json.dumps(obj).encode())


# ---------------------------------------------------------------------------------------------- other robots
def _odd_robot_id(draw: Draw, ctx: Context) -> list[Hostile]:
    rid = pick(draw, ODD_ROBOT_IDS)
    ch = pick(draw, ("control", "observations", "truth", "config"))
    copy = draw.integer(0, 1)
    payload = json.dumps(_template(draw, ctx, ch if ch in _DATA else "control")).encode()
    if ch == "config":
        payload = json.dumps(_config(rid)).encode()
    elif copy and ctx.sent.get(ch):
        payload = ctx.sent[ch][-1][2]  # a valid message of the valid robot, under an odd id
    return [Hostile("odd_robot_id", f"{PREFIX}{rid}/{ch}", payload, OTHER)]


def _odd_key(draw: Draw, ctx: Context) -> list[Hostile]:
    payload = json.dumps(_template(draw, ctx, "control")).encode()
    return [Hostile("odd_key", pick(draw, ODD_KEYS), payload, OTHER)]


def _bad_config_other(draw: Draw, ctx: Context) -> list[Hostile]:
    rid = pick(draw, ctx.others)
    obj = _config(rid, **pick(draw, _BAD_CONFIGS))
    return [Hostile("bad_config_other", f"{PREFIX}{rid}/config", json.dumps(obj).encode(), OTHER)]


def _restart_burst(draw: Draw, ctx: Context) -> list[Hostile]:
    """Several valid configs at once for one robot: the first few start it, then the rate limit."""
    rid = pick(draw, ctx.others)
    out = []
    for _ in range(draw.integer(2, 10)):
        obj = _config(rid, estimator=pick(draw, ("sofastslam", "fastslam1", "fastslam2", "ufastslam")),
                      particles=draw.integer(1, 50), seed=draw.integer(0, 2**64 - 1))
        if draw.integer(0, 3) == 0:
            del obj["seed"]
        out.append(Hostile("restart_burst", f"{PREFIX}{rid}/config", json.dumps(obj).encode(), OTHER))
    ctx.other_stamps.pop(rid, None)
    return out


def _chaos_stamp(draw: Draw, ctx: Context, rid: str) -> int:
    last = ctx.other_stamps.get(rid, 0)
    k = draw.integer(0, 9)
    if k <= 4:
        stamp = last + draw.integer(1, 100_000_000)  # ahead: in order
    elif k == 5:
        stamp = max(0, last - draw.integer(1, 50_000_000))  # a little out of order / late
    elif k == 6:
        stamp = max(0, last - draw.integer(2_000_000_000, 10_000_000_000))  # time jump back
    elif k == 7:
        stamp = last + draw.integer(3601, 10**6) * 1_000_000_000  # beyond the stamp horizon
    elif k == 8:
        stamp = INT64_MAX - draw.integer(0, 1)  # the largest stamp, and one below
    else:
        stamp = last  # the same stamp again
    ctx.other_stamps[rid] = max(last, stamp) if k <= 4 else last
    return stamp


def _data_other(draw: Draw, ctx: Context) -> list[Hostile]:
    """Valid-looking data for another robot with odd numbers, ids and stamps (may change its state)."""
    rid = pick(draw, ctx.others)
    ch = pick(draw, ("control", "control", "observations", "truth", "truth/map"))
    stamp = _chaos_stamp(draw, ctx, rid)
    seq = draw.integer(0, 50) if draw.integer(0, 3) == 0 else ctx.fresh_seq()  # duplicates among the robot's own
    if ch == "control":
        u = [pick(draw, ODD_FLOATS) for _ in range(pick(draw, (2, 2, 2, 3)))]
        text = f'{{"stamp_ns": {stamp}, "seq": {seq}, "u": [{", ".join(u)}]}}'
    elif ch == "observations":
        obs = []
        for _ in range(draw.integer(0, 12)):
            lid = pick(draw, ("null", "0", "1", "7", str(INT64_MAX), str(2**31), str(draw.integer(0, 10**6))))
            obs.append(f'{{"range_m": {pick(draw, ODD_FLOATS).lstrip("-")}, '
                       f'"bearing_rad": {pick(draw, ("0", "-0", "3.14159", "-6.283185307179586", "1e-300", "0.5"))}, '
                       f'"landmark_id": {lid}}}')
        text = f'{{"stamp_ns": {stamp}, "seq": {seq}, "observations": [{", ".join(obs)}]}}'
    elif ch == "truth":
        theta = pick(draw, ("null", "0", "-0", "1e4", "3.0"))
        text = (f'{{"stamp_ns": {stamp}, "seq": {seq}, "x": {pick(draw, ODD_FLOATS)}, '
                f'"y": {pick(draw, ODD_FLOATS)}, "theta": {theta}}}')
    else:
        n = draw.integer(0, 50)
        lms = ", ".join(f'{{"id": {i}, "x": {pick(draw, ODD_FLOATS)}, "y": {float(i)}}}' for i in range(n))
        text = f'{{"stamp_ns": {stamp}, "landmarks": [{lms}]}}'
    return [Hostile("data_other", f"{PREFIX}{rid}/{ch}", text.encode(), OTHER)]


def _junk_other(draw: Draw, ctx: Context) -> list[Hostile]:
    """Junk for another robot (often one without a session: counted by ingest, not by a session)."""
    rid = pick(draw, ctx.others + ("ghost0", "ghost1"))
    if draw.integer(0, 1):
        return _bad_json(draw, ctx, OTHER, rid, "junk_other")
    ch = pick(draw, UNKNOWN_CHANNELS)
    return [Hostile("junk_other", f"{PREFIX}{rid}/{ch}" if ch else f"{PREFIX}{rid}", b"{}", OTHER)]


#: every class, with its target and relative weight (the one description both draws use)
CLASSES: tuple[HostileClass, ...] = (
    HostileClass("non_finite", OWN, 60, _non_finite),
    HostileClass("huge_number", OWN, 60, _huge_number),
    HostileClass("huge_stamp", OWN, 60, _huge_stamp),
    HostileClass("wrong_type", OWN, 50, _wrong_type),
    HostileClass("unknown_field", OWN, 40, _unknown_field),
    HostileClass("missing_field", OWN, 30, _missing_field),
    HostileClass("wrong_shape", OWN, 30, _wrong_shape),
    HostileClass("bad_json", OWN, 60, _bad_json),
    HostileClass("oversize", OWN, 3, _oversize),
    HostileClass("oversize_map", OWN, 1, _oversize_map),
    HostileClass("unknown_channel", OWN, 30, _unknown_channel),
    HostileClass("bad_config_own", OWN, 20, _bad_config_own),
    HostileClass("duplicate", OWN, 60, _duplicate),
    HostileClass("late", OWN, 40, _late),
    HostileClass("odd_robot_id", OTHER, 50, _odd_robot_id),
    HostileClass("odd_key", OTHER, 15, _odd_key),
    HostileClass("bad_config_other", OTHER, 25, _bad_config_other),
    HostileClass("restart_burst", OTHER, 4, _restart_burst),
    HostileClass("data_other", OTHER, 150, _data_other),
    HostileClass("junk_other", OTHER, 40, _junk_other),
)


def class_names(target: str | None = None) -> list[str]:
    """Names of the classes (of one target, or all)."""
    return [c.name for c in CLASSES if target is None or c.target == target]


def draw_hostile(draw: Draw, ctx: Context, classes: Sequence[HostileClass] = CLASSES) -> list[Hostile]:
    """One draw: a class by weight, then its messages (at least one). The shape of the draws
    depends only on the values drawn, never on ``ctx`` (what the run has done so far)."""
    return draw.grouped(lambda d: _draw_one(d, ctx, classes))


def _draw_one(draw: Draw, ctx: Context, classes: Sequence[HostileClass]) -> list[Hostile]:
    total = sum(c.weight for c in classes)
    r = draw.integer(0, total - 1)
    for c in classes:
        if r < c.weight:
            return c.make(draw, ctx)
        r -= c.weight
    raise AssertionError("unreachable: r < total")


def hostile_messages(ctx: Context, classes: Sequence[HostileClass] = CLASSES, max_size: int = 200) -> Any:
    """A hypothesis strategy: a list of hostile messages (from up to ``max_size`` draws) for ``ctx``."""
    from hypothesis import strategies as st

    @st.composite
    def _batch(draw: Any) -> list[Hostile]:
        d = StrategyDraw(draw)
        out: list[Hostile] = []
        for _ in range(d.integer(0, max_size)):
            out.extend(draw_hostile(d, ctx, classes))
        return out

    return _batch()


def reorder_valid(messages: Sequence[Any], draw: Draw, every: int = 3) -> list[Any]:
    """The valid stream with about one in ``every`` observation epochs swapped with the control that
    follows it (the reorder buffer restores the order; the estimate is unchanged).

    ``messages`` are schema messages (``Control``, ``Observations``, ...) or anything with a
    ``msg`` attribute holding one (``clients.publish.Encoded``)."""
    out = list(messages)

    def kind(m: Any) -> str:
        return type(getattr(m, "msg", m)).__name__

    i = 0
    while i < len(out) - 1:
        if kind(out[i]) == "Observations" and kind(out[i + 1]) == "Control" and draw.integer(0, every - 1) == 0:
            out[i], out[i + 1] = out[i + 1], out[i]
            i += 2
        else:
            i += 1
    return out


def count_by_class(items: Iterator[Hostile] | Sequence[Hostile]) -> dict[str, int]:
    """Messages per class name."""
    out: dict[str, int] = {}
    for h in items:
        out[h.cls] = out.get(h.cls, 0) + 1
    return out

