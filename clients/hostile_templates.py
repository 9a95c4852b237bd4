"""What the hostile classes draw from: tables of hostile values, valid-looking message templates,
and the helpers that put a raw JSON value into a template.

The values are beyond the schema's bounds and types (docs/messages.md "Strict types", "Bounds",
"Robot ids") and beyond ``InputLimits``' defaults (docs/limits.md "The limits"); the configs in
:data:`BAD_CONFIGS` are the ones docs/limits.md "A config that fails" refuses. The classes that
use them: ``clients/hostile_own.py`` and ``clients/hostile_other.py`` (re-exported by
``clients/hostile_classes.py``).

Like the classes, the helpers draw only from ``draw``; ``ctx`` only fills in values.
"""

from __future__ import annotations

import json
from typing import Any

from clients.hostile_base import OWN, Context, Draw, Hostile

__all__ = [
    "ODD_ROBOT_IDS", "ODD_KEYS", "UNKNOWN_CHANNELS", "NON_FINITE_TEXT", "HUGE_TEXT", "HUGE_INTS",
    "WRONG_TYPE_TEXT", "ODD_FLOATS", "BAD_JSON", "BAD_CONFIGS", "FLOAT_PATHS", "INT_PATHS", "DATA",
    "template", "with_text", "own", "padded", "config", "fallback",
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
#: configs the service must refuse: field updates of :func:`config`; all keep a matching robot_id
BAD_CONFIGS: tuple[dict[str, Any], ...] = (
    {"seed": -1}, {"seed": 2**64}, {"seed": "1"}, {"seed": 1.5}, {"particles": 0}, {"particles": -5},
    {"particles": 100_000}, {"particles": 6000}, {"particles": 100_001}, {"particles": "100"}, {"particles": 100.0},
    {"particles": True}, {"estimator": "fastslam3"}, {"estimator": ""}, {"control_noise": [0.1, 0.1, 0.1]},
    {"control_noise": []}, {"control_noise": [-1.0, 0.1]}, {"motion_model": {"name": "tank"}},
    {"unknown": 1}, {"initial_pose": [1e300, 0.0, 0.0]}, {"sensor": {"fov_rad": 7.0}},
    {"sensor": {"sigma_range_m": 0.0}}, {"start_stamp_ns": 2**64}, {"start_stamp_ns": -1},
    {"limits": {"max_abs_control": -1.0}},
)

#: where the float fields of each data channel's template are (paths into :func:`template`'s dict)
FLOAT_PATHS: dict[str, tuple[tuple[Any, ...], ...]] = {
    "control": (("u", 0), ("u", 1)),
    "observations": (("observations", 0, "range_m"), ("observations", 0, "bearing_rad")),
    "truth": (("x",), ("y",), ("theta",)),
}
#: the int fields every data message has
INT_PATHS: tuple[tuple[str], ...] = (("stamp_ns",), ("seq",))
#: the data channels (the ones with a :func:`template`)
DATA: tuple[str, ...] = ("control", "observations", "truth")
_MARK = "__HOSTILE_VALUE__"


def template(draw: Draw, ctx: Context, channel: str) -> dict[str, Any]:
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


def with_text(obj: dict[str, Any], path: tuple[Any, ...], text: str) -> bytes:
    """``obj`` as JSON with the value at ``path`` replaced by raw JSON ``text`` (``obj`` is left as it was)."""
    marked: Any = json.loads(json.dumps(obj))
    inner = marked
    for p in path[:-1]:
        inner = inner[p]
    inner[path[-1]] = _MARK
    return json.dumps(marked).replace(f'"{_MARK}"', text).encode()


def own(cls: str, ctx: Context, channel: str, payload: bytes) -> list[Hostile]:
    """One message of class ``cls`` on the valid robot's ``channel``."""
    return [Hostile(cls, ctx.own_key(channel), payload, OWN)]


def padded(obj: dict[str, Any], size: int) -> bytes:
    """``obj`` as JSON padded with spaces before its closing brace to at least ``size`` bytes."""
    body = json.dumps(obj).encode()
    return body[:-1] + b" " * max(0, size - len(body)) + b"}"


def config(robot_id: str, **update: Any) -> dict[str, Any]:
    """A small valid config for ``robot_id``, with ``update`` applied."""
    cfg: dict[str, Any] = {"robot_id": robot_id, "estimator": "sofastslam", "particles": 20, "seed": 7}
    cfg.update(update)
    return cfg


def fallback(draw: Draw, ctx: Context, cls: str) -> list[Hostile]:
    """When a class has nothing to aim at yet (no valid message sent, no processed stamp known): an
    invalid message in its place, made without further draws (the same draws whatever the state)."""
    obj = {"stamp_ns": -1 - ctx.fresh_seq() % 1000, "seq": ctx.fresh_seq(), "u": [3.0, 0.0]}
    return own(cls, ctx, "control", json.dumps(obj).encode())
