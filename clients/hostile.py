"""Hostile Zenoh messages for the live service, described once for two sources of randomness.

Used by ``tests/test_fuzz_ingest.py`` (hypothesis: :class:`StrategyDraw` over ``st.data()``, or
:func:`hostile_messages` as a strategy) and by ``sofastslam fuzz`` (a seeded
``numpy.random.Generator``: :class:`RngDraw`). Each :class:`HostileClass` builds its messages
from a :class:`Draw`, so both sources share the one description in :data:`CLASSES`.

Where each class is aimed (``target``; see docs/design.md "Service internals" for the keys):

- ``own``: the valid robot's own keys (``sofastslam/robots/<valid>/...``). Only messages that
  must change no state of its estimate: invalid ones (non-finite and huge numbers, stamps and
  seqs beyond int64 or negative, strings and bools for numbers, unknown and missing fields,
  wrong shapes, bad JSON and random bytes, batches with such a member or broken themselves,
  payloads over ``max_payload_bytes`` and junk just under it, unknown channels, configs the service must refuse), duplicate seqs of messages it
  already sent, and late stamps (older than what the session has processed; only when the
  caller knows that stamp: :attr:`Context.late_stamp_ns`). So its estimate stays comparable
  with an offline run.
- ``other``: a pool of other robot ids, odd robot ids and keys outside any robot. These may
  change the state of those robots (that is the point): bad and over-limit configs, rapid
  restarts, valid-looking data with huge, tiny and negative-zero numbers, huge landmark ids,
  stamps out of order, jumping back, beyond the horizon, at 2**63-1.

When ``duplicate`` or ``late`` has nothing to aim at yet (no message sent, no processed stamp
known), it sends an invalid message instead, named ``duplicate_fallback`` / ``late_fallback``.

The valid robot's own stream may also be sent out of order (:func:`reorder_valid`: an
observation swapped with the control that follows it, the two back to back), which the
session's reorder buffer undoes within its ``reorder_window_s`` of wall time (20 ms by default:
the test widens it, ``sofastslam fuzz`` does not reorder unless asked), so the estimate is still
the offline one.

Modules: ``clients/hostile_base.py`` (the draws, :class:`Hostile`, :class:`Context`),
``clients/hostile_classes.py`` (the classes), this one (the table and the strategies);
``clients/fuzz_stream.py`` puts them on Zenoh beside the valid robot.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

from clients import hostile_classes as hc
from clients.hostile_base import (
    INT64_MAX, LATE_MARGIN_NS, OTHER, OWN, PREFIX, Context, Draw, Hostile, HostileClass, RngDraw, StrategyDraw,
    pick, pick_any,
)
from clients.hostile_classes import ODD_KEYS, ODD_ROBOT_IDS, UNKNOWN_CHANNELS

__all__ = [
    "Draw", "RngDraw", "StrategyDraw", "Hostile", "HostileClass", "Context", "CLASSES", "OWN", "OTHER",
    "ODD_ROBOT_IDS", "ODD_KEYS", "UNKNOWN_CHANNELS", "draw_hostile", "hostile_messages", "reorder_valid",
    "class_names", "count_by_class", "pick", "pick_any", "PREFIX", "INT64_MAX", "LATE_MARGIN_NS",
]

#: every class, with its target and relative weight (the one description both draws use)
CLASSES: tuple[HostileClass, ...] = (
    HostileClass("non_finite", OWN, 60, hc.non_finite),
    HostileClass("huge_number", OWN, 60, hc.huge_number),
    HostileClass("huge_stamp", OWN, 60, hc.huge_stamp),
    HostileClass("wrong_type", OWN, 50, hc.wrong_type),
    HostileClass("unknown_field", OWN, 40, hc.unknown_field),
    HostileClass("missing_field", OWN, 30, hc.missing_field),
    HostileClass("wrong_shape", OWN, 30, hc.wrong_shape),
    HostileClass("bad_json", OWN, 60, hc.bad_json),
    HostileClass("bad_batch", OWN, 30, hc.bad_batch),
    HostileClass("oversize", OWN, 3, hc.oversize),
    HostileClass("oversize_map", OWN, 1, hc.oversize_map),
    HostileClass("big_junk", OWN, 3, hc.big_junk),
    HostileClass("unknown_channel", OWN, 30, hc.unknown_channel),
    HostileClass("bad_config_own", OWN, 20, hc.bad_config_own),
    HostileClass("duplicate", OWN, 60, hc.duplicate),
    HostileClass("late", OWN, 40, hc.late),
    HostileClass("odd_robot_id", OTHER, 50, hc.odd_robot_id),
    HostileClass("odd_key", OTHER, 15, hc.odd_key),
    HostileClass("bad_config_other", OTHER, 25, hc.bad_config_other),
    HostileClass("restart_burst", OTHER, 4, hc.restart_burst),
    HostileClass("data_other", OTHER, 150, hc.data_other),
    HostileClass("junk_other", OTHER, 40, hc.junk_other),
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

