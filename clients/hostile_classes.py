"""The hostile message classes: each a function ``(draw, ctx) -> list[Hostile]`` (see the table
and the targets in ``clients/hostile.py``). A class's draws depend only on the values drawn,
never on ``ctx`` (hypothesis replays an example and needs the same draws); ``ctx`` only fills in
values (recent seqs, the processed stamp, stamps of the other robots).
"""

from __future__ import annotations

import json
from typing import Any

from clients.hostile_base import INT64_MAX, OTHER, OWN, PREFIX, Context, Draw, Hostile, pick

__all__ = [
    "non_finite",
    "huge_number",
    "huge_stamp",
    "wrong_type",
    "unknown_field",
    "missing_field",
    "wrong_shape",
    "bad_json",
    "bad_batch",
    "oversize",
    "big_junk",
    "oversize_map",
    "unknown_channel",
    "bad_config_own",
    "duplicate",
    "late",
    "odd_robot_id",
    "odd_key",
    "bad_config_other",
    "restart_burst",
    "data_other",
    "junk_other",
    "ODD_ROBOT_IDS",
    "ODD_KEYS",
    "UNKNOWN_CHANNELS",
]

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
def non_finite(draw: Draw, ctx: Context) -> list[Hostile]:
    ch = pick(draw, _DATA)
    return _own("non_finite", ctx, ch, _with_text(_template(draw, ctx, ch), pick(draw, _FLOAT_PATHS[ch]),
                                                 pick(draw, NON_FINITE_TEXT)))


def huge_number(draw: Draw, ctx: Context) -> list[Hostile]:
    ch = pick(draw, _DATA)
    return _own("huge_number", ctx, ch, _with_text(_template(draw, ctx, ch), pick(draw, _FLOAT_PATHS[ch]),
                                                  pick(draw, HUGE_TEXT)))


def huge_stamp(draw: Draw, ctx: Context) -> list[Hostile]:
    ch = pick(draw, _DATA)
    return _own("huge_stamp", ctx, ch, _with_text(_template(draw, ctx, ch), pick(draw, _INT_PATHS),
                                                 str(pick(draw, HUGE_INTS))))


def wrong_type(draw: Draw, ctx: Context) -> list[Hostile]:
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


def unknown_field(draw: Draw, ctx: Context) -> list[Hostile]:
    ch = pick(draw, _DATA)
    obj = _template(draw, ctx, ch)
    name = pick(draw, ("extra", "U", "stamp", "Seq", "robot_id", "__proto__", ""))
    if ch == "observations" and draw.integer(0, 1):
        obj["observations"][0][name] = 1
    else:
        obj[name] = pick(draw, (1, None, "x", [1.0]))
    return _own("unknown_field", ctx, ch, json.dumps(obj).encode())


def missing_field(draw: Draw, ctx: Context) -> list[Hostile]:
    ch = pick(draw, _DATA)
    obj = _template(draw, ctx, ch)
    required = {"control": ("stamp_ns", "seq", "u"), "observations": ("stamp_ns", "seq", "observations"),
                "truth": ("stamp_ns", "seq", "x", "y")}[ch]
    if ch == "observations" and draw.integer(0, 1):
        del obj["observations"][0][pick(draw, ("range_m", "bearing_rad"))]
    else:
        del obj[pick(draw, required)]
    return _own("missing_field", ctx, ch, json.dumps(obj).encode())


def wrong_shape(draw: Draw, ctx: Context) -> list[Hostile]:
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


def bad_json(draw: Draw, ctx: Context, target: str = OWN, robot: str | None = None,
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


_BATCHABLE_INVALID = ("non_finite", "huge_number", "huge_stamp", "wrong_type", "unknown_field", "missing_field")


def bad_batch(draw: Draw, ctx: Context) -> list[Hostile]:
    """A batch (``.../batch``, docs/messages.md "Batches") that must be rejected as a whole: one of the
    schema-invalid members above among valid-looking ones (their fresh seqs must never be applied), or
    the batch itself broken (truncated, a member of no channel, no member, not an object)."""
    k = draw.integer(0, 4)
    if k == 0:
        junk = pick(draw, (b'{"control": [', b'{"truth": 5}', b"{}", b"[]", b'{"config": []}', b'{"truth/map": []}'))
        return _own("bad_batch", ctx, "batch", junk)
    bad_h = _CLASS_FNS[pick(draw, _BATCHABLE_INVALID)](draw, ctx)[0]
    ch, bad = bad_h.key.rsplit("/", 1)[1], bad_h.payload
    good = [json.dumps(_template(draw, ctx, ch)).encode() for _ in range(draw.integer(0, 3))]
    at = draw.integer(0, len(good))
    members = good[:at] + [bad] + good[at:]
    return _own("bad_batch", ctx, "batch", b'{"%s":[%s]}' % (ch.encode(), b",".join(members)))


def _padded(obj: dict[str, Any], size: int) -> bytes:
    body = json.dumps(obj).encode()
    return body[:-1] + b" " * max(0, size - len(body)) + b"}"


def oversize(draw: Draw, ctx: Context) -> list[Hostile]:
    """Valid JSON padded with whitespace past the payload limit (rejected before parsing)."""
    ch = pick(draw, _DATA)
    size = ctx.max_payload_bytes + 1 + draw.integer(0, 4096)
    return _own("oversize", ctx, ch, _padded(_template(draw, ctx, ch), size))


def big_junk(draw: Draw, ctx: Context) -> list[Hostile]:
    """Invalid payloads just under the size limit: they pass the size check and take queue bytes
    until the worker rejects them (the byte budgets, and memory returned after a burst)."""
    ch = pick(draw, _DATA)
    size = ctx.max_payload_bytes - draw.integer(0, ctx.max_payload_bytes // 2)
    head = b'{"stamp_ns": 1, "pad": "'
    return _own("big_junk", ctx, ch, head + b"a" * max(0, size - len(head) - 2) + b'"}')


def oversize_map(draw: Draw, ctx: Context) -> list[Hostile]:
    size = ctx.max_map_payload_bytes + 1 + draw.integer(0, 4096)
    obj = {"stamp_ns": ctx.last_stamp_ns + 1, "landmarks": [{"id": 0, "x": 1.0, "y": 2.0}]}
    return _own("oversize_map", ctx, "truth/map", _padded(obj, size))


def unknown_channel(draw: Draw, ctx: Context) -> list[Hostile]:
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


def bad_config_own(draw: Draw, ctx: Context) -> list[Hostile]:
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


def duplicate(draw: Draw, ctx: Context) -> list[Hostile]:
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


def late(draw: Draw, ctx: Context) -> list[Hostile]:
    """A fresh seq with a stamp the session has already passed (dropped as late)."""
    ch = pick(draw, ("control", "observations"))
    obj = _template(draw, ctx, ch)
    back = draw.integer(0, 1000)
    behind = ctx.late_stamp_ns
    if behind is None or behind - back < 0:
        return _fallback(draw, ctx, "late_fallback")
    obj["stamp_ns"] = behind - back
    return _own("late", ctx, ch, json.dumps(obj).encode())


# ---------------------------------------------------------------------------------------------- other robots
def odd_robot_id(draw: Draw, ctx: Context) -> list[Hostile]:
    rid = pick(draw, ODD_ROBOT_IDS)
    ch = pick(draw, ("control", "observations", "truth", "config"))
    copy = draw.integer(0, 1)
    payload = json.dumps(_template(draw, ctx, ch if ch in _DATA else "control")).encode()
    if ch == "config":
        payload = json.dumps(_config(rid)).encode()
    elif copy and ctx.sent.get(ch):
        payload = ctx.sent[ch][-1][2]  # a valid message of the valid robot, under an odd id
    return [Hostile("odd_robot_id", f"{PREFIX}{rid}/{ch}", payload, OTHER)]


def odd_key(draw: Draw, ctx: Context) -> list[Hostile]:
    payload = json.dumps(_template(draw, ctx, "control")).encode()
    return [Hostile("odd_key", pick(draw, ODD_KEYS), payload, OTHER)]


def bad_config_other(draw: Draw, ctx: Context) -> list[Hostile]:
    rid = pick(draw, ctx.others)
    obj = _config(rid, **pick(draw, _BAD_CONFIGS))
    return [Hostile("bad_config_other", f"{PREFIX}{rid}/config", json.dumps(obj).encode(), OTHER)]


def restart_burst(draw: Draw, ctx: Context) -> list[Hostile]:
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


def data_other(draw: Draw, ctx: Context) -> list[Hostile]:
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


def junk_other(draw: Draw, ctx: Context) -> list[Hostile]:
    """Junk for another robot (often one without a session: counted by ingest, not by a session)."""
    rid = pick(draw, ctx.others + ("ghost0", "ghost1"))
    if draw.integer(0, 1):
        return bad_json(draw, ctx, OTHER, rid, "junk_other")
    ch = pick(draw, UNKNOWN_CHANNELS)
    return [Hostile("junk_other", f"{PREFIX}{rid}/{ch}" if ch else f"{PREFIX}{rid}", b"{}", OTHER)]


_CLASS_FNS = {
    "non_finite": non_finite, "huge_number": huge_number, "huge_stamp": huge_stamp, "wrong_type": wrong_type,
    "unknown_field": unknown_field, "missing_field": missing_field,
}
