"""The hostile classes aimed at the valid robot's own keys (target ``own``, see ``clients/hostile.py``):
messages that must change no state of its estimate, so it stays equal to an offline run.

- invalid ones, each rejected with a counted reason (docs/messages.md "Strict types", "Bounds",
  "Batches", "Rejection reasons"; docs/limits.md "The limits", "A config that fails");
- no-ops: a seq the robot already sent (:func:`duplicate`) and a stamp the session has passed
  (:func:`late`).

Each class is a function ``(draw, ctx) -> list[Hostile]`` whose draws depend only on the values
drawn, never on ``ctx`` (hypothesis replays an example and needs the same draws).
"""

from __future__ import annotations

import json

from clients.hostile_base import OWN, PREFIX, Context, Draw, Hostile, Maker, pick
from clients.hostile_templates import (
    BAD_CONFIGS, BAD_JSON, DATA, FLOAT_PATHS, HUGE_INTS, HUGE_TEXT, INT_PATHS, NON_FINITE_TEXT, UNKNOWN_CHANNELS,
    WRONG_TYPE_TEXT, config, fallback, own, padded, template, with_text,
)

__all__ = [
    "non_finite", "huge_number", "huge_stamp", "wrong_type", "unknown_field", "missing_field", "wrong_shape",
    "bad_json", "bad_batch", "oversize", "big_junk", "oversize_map", "unknown_channel", "bad_config_own",
    "duplicate", "late",
]


# ---------------------------------------------------------------------------------------------- invalid
def non_finite(draw: Draw, ctx: Context) -> list[Hostile]:
    """A NaN, an infinity or a number that overflows to one, in a float field."""
    ch = pick(draw, DATA)
    return own("non_finite", ctx, ch, with_text(template(draw, ctx, ch), pick(draw, FLOAT_PATHS[ch]),
                                                pick(draw, NON_FINITE_TEXT)))


def huge_number(draw: Draw, ctx: Context) -> list[Hostile]:
    """A finite float beyond its field's bound (docs/messages.md "Bounds")."""
    ch = pick(draw, DATA)
    return own("huge_number", ctx, ch, with_text(template(draw, ctx, ch), pick(draw, FLOAT_PATHS[ch]),
                                                 pick(draw, HUGE_TEXT)))


def huge_stamp(draw: Draw, ctx: Context) -> list[Hostile]:
    """A stamp or seq beyond int64 or negative."""
    ch = pick(draw, DATA)
    return own("huge_stamp", ctx, ch, with_text(template(draw, ctx, ch), pick(draw, INT_PATHS),
                                                str(pick(draw, HUGE_INTS))))


def wrong_type(draw: Draw, ctx: Context) -> list[Hostile]:
    """A string, bool, null, list or object for a number, or a float for an int (docs/messages.md "Strict types")."""
    ch = pick(draw, DATA)
    obj = template(draw, ctx, ch)
    if draw.integer(0, 2) == 0:  # a float for an int field (strict: 1000.0 is not a stamp)
        path = pick(draw, INT_PATHS)
        text = f"{float(obj[path[0]])!r}"
    else:
        path = pick(draw, INT_PATHS + FLOAT_PATHS[ch])
        text = pick(draw, WRONG_TYPE_TEXT)
        if path == ("theta",) and text == "null":  # theta is optional: null would be a valid truth
            path = ("x",)
    return own("wrong_type", ctx, ch, with_text(obj, path, text))


def unknown_field(draw: Draw, ctx: Context) -> list[Hostile]:
    """A field the schema does not have (``extra="forbid"``), in the message or in an observation."""
    ch = pick(draw, DATA)
    obj = template(draw, ctx, ch)
    name = pick(draw, ("extra", "U", "stamp", "Seq", "robot_id", "__proto__", ""))
    if ch == "observations" and draw.integer(0, 1):
        obj["observations"][0][name] = 1
    else:
        obj[name] = pick(draw, (1, None, "x", [1.0]))
    return own("unknown_field", ctx, ch, json.dumps(obj).encode())


def missing_field(draw: Draw, ctx: Context) -> list[Hostile]:
    """A required field left out, of the message or of an observation."""
    ch = pick(draw, DATA)
    obj = template(draw, ctx, ch)
    required = {"control": ("stamp_ns", "seq", "u"), "observations": ("stamp_ns", "seq", "observations"),
                "truth": ("stamp_ns", "seq", "x", "y")}[ch]
    if ch == "observations" and draw.integer(0, 1):
        del obj["observations"][0][pick(draw, ("range_m", "bearing_rad"))]
    else:
        del obj[pick(draw, required)]
    return own("missing_field", ctx, ch, json.dumps(obj).encode())


def wrong_shape(draw: Draw, ctx: Context) -> list[Hostile]:
    """A control of other than two numbers, too many observations, observations as lists or an object."""
    ch = pick(draw, ("control", "observations"))
    obj = template(draw, ctx, ch)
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
    return own("wrong_shape", ctx, ch, json.dumps(obj).encode())


def bad_json(draw: Draw, ctx: Context, target: str = OWN, robot: str | None = None,
             cls: str = "bad_json") -> list[Hostile]:
    """Not JSON, JSON of no message, random bytes, or a valid message cut short; on the valid robot's
    keys unless ``robot`` (and ``target``, ``cls``) say otherwise (``junk_other`` uses it)."""
    ch = pick(draw, ("control", "observations", "truth", "truth/map", "config"))
    k = draw.integer(0, 2)
    if k == 0:
        payload = pick(draw, BAD_JSON)
    elif k == 1:
        payload = draw.blob(draw.integer(1, 256))
        if payload[:1] in (b"{", b"[", b" ", b"\t", b"\n", b"\r"):  # keep random bytes random, never JSON
            payload = b"\x80" + payload
    else:  # a valid message cut short (strictly before its closing brace: never valid)
        full = json.dumps(template(draw, ctx, ch if ch in DATA else "control")).encode()
        payload = full[: draw.integer(0, 2**16 - 1) % (len(full) - 1)]
    rid = ctx.valid_robot if robot is None else robot
    return [Hostile(cls, f"{PREFIX}{rid}/{ch}", payload, target)]


_BATCHABLE_INVALID = ("non_finite", "huge_number", "huge_stamp", "wrong_type", "unknown_field", "missing_field")


def bad_batch(draw: Draw, ctx: Context) -> list[Hostile]:
    """A batch (``.../batch``, docs/messages.md "Batches") that must be rejected as a whole: one of the
    schema-invalid members above among valid-looking ones (their fresh seqs must never be applied), or
    the batch itself broken (truncated, a member of no channel, no member, not an object)."""
    k = draw.integer(0, 4)
    if k == 0:
        junk = pick(draw, (b'{"control": [', b'{"truth": 5}', b"{}", b"[]", b'{"config": []}', b'{"truth/map": []}'))
        return own("bad_batch", ctx, "batch", junk)
    bad_h = _BATCHABLE_FNS[pick(draw, _BATCHABLE_INVALID)](draw, ctx)[0]
    ch, bad = bad_h.key.rsplit("/", 1)[1], bad_h.payload
    good = [json.dumps(template(draw, ctx, ch)).encode() for _ in range(draw.integer(0, 3))]
    at = draw.integer(0, len(good))
    members = good[:at] + [bad] + good[at:]
    return own("bad_batch", ctx, "batch", b'{"%s":[%s]}' % (ch.encode(), b",".join(members)))


def oversize(draw: Draw, ctx: Context) -> list[Hostile]:
    """Valid JSON padded with whitespace past the payload limit (rejected before parsing)."""
    ch = pick(draw, DATA)
    size = ctx.max_payload_bytes + 1 + draw.integer(0, 4096)
    return own("oversize", ctx, ch, padded(template(draw, ctx, ch), size))


def big_junk(draw: Draw, ctx: Context) -> list[Hostile]:
    """Invalid payloads just under the size limit: they pass the size check and take queue bytes
    until the worker rejects them (the byte budgets, and memory returned after a burst)."""
    ch = pick(draw, DATA)
    size = ctx.max_payload_bytes - draw.integer(0, ctx.max_payload_bytes // 2)
    head = b'{"stamp_ns": 1, "pad": "'
    return own("big_junk", ctx, ch, head + b"a" * max(0, size - len(head) - 2) + b'"}')


def oversize_map(draw: Draw, ctx: Context) -> list[Hostile]:
    """A true map padded past the map payload limit (``max_map_payload_bytes``)."""
    size = ctx.max_map_payload_bytes + 1 + draw.integer(0, 4096)
    obj = {"stamp_ns": ctx.last_stamp_ns + 1, "landmarks": [{"id": 0, "x": 1.0, "y": 2.0}]}
    return own("oversize_map", ctx, "truth/map", padded(obj, size))


def unknown_channel(draw: Draw, ctx: Context) -> list[Hostile]:
    """A valid control on a channel that does not exist."""
    ch = pick(draw, UNKNOWN_CHANNELS)
    return own("unknown_channel", ctx, ch, json.dumps(template(draw, ctx, "control")).encode())


def bad_config_own(draw: Draw, ctx: Context) -> list[Hostile]:
    """A config on the valid robot's key that must be refused, its session left untouched."""
    k = draw.integer(0, len(BAD_CONFIGS))
    if k == len(BAD_CONFIGS):  # valid in itself, for another robot id
        obj = config(pick(draw, ctx.others))
    else:
        obj = config(ctx.valid_robot, **BAD_CONFIGS[k])
    return own("bad_config_own", ctx, "config", json.dumps(obj).encode())


#: the classes a bad batch takes its invalid member from
_BATCHABLE_FNS: dict[str, Maker] = {
    "non_finite": non_finite, "huge_number": huge_number, "huge_stamp": huge_stamp, "wrong_type": wrong_type,
    "unknown_field": unknown_field, "missing_field": missing_field,
}


# ---------------------------------------------------------------------------------------------- no-ops
def duplicate(draw: Draw, ctx: Context) -> list[Hostile]:
    """A seq the valid robot already sent: the same message again, or new content under that seq."""
    ch = pick(draw, DATA)
    back = draw.integer(0, 63)
    new_content = draw.integer(0, 1)
    obj = template(draw, ctx, ch)
    sent = ctx.sent[ch]
    if not sent:
        return fallback(draw, ctx, "duplicate_fallback")
    seq, _stamp, payload = sent[-1 - back % len(sent)]
    if new_content:
        obj["seq"] = seq
        payload = json.dumps(obj).encode()
    return own("duplicate", ctx, ch, payload)


def late(draw: Draw, ctx: Context) -> list[Hostile]:
    """A fresh seq with a stamp the session has already passed (dropped as late)."""
    ch = pick(draw, ("control", "observations"))
    obj = template(draw, ctx, ch)
    back = draw.integer(0, 1000)
    behind = ctx.late_stamp_ns
    if behind is None or behind - back < 0:
        return fallback(draw, ctx, "late_fallback")
    obj["stamp_ns"] = behind - back
    return own("late", ctx, ch, json.dumps(obj).encode())
