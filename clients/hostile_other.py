"""The hostile classes aimed away from the valid robot (target ``other``, see ``clients/hostile.py``):
odd robot ids and keys outside any robot (refused: docs/messages.md "Robot ids"), and a pool of other
robots whose state these may change (that is the point): bad configs (docs/limits.md "A config that
fails"), rapid restarts, valid-looking data with odd numbers, ids and stamps, and junk.

Each class is a function ``(draw, ctx) -> list[Hostile]`` whose draws depend only on the values
drawn, never on ``ctx``; ``ctx.other_stamps`` keeps the last in-order stamp of each other robot.
"""

from __future__ import annotations

import json

from clients.hostile_base import INT64_MAX, OTHER, PREFIX, Context, Draw, Hostile, pick
from clients.hostile_own import bad_json
from clients.hostile_templates import (
    BAD_CONFIGS, DATA, ODD_FLOATS, ODD_KEYS, ODD_ROBOT_IDS, UNKNOWN_CHANNELS, config, template,
)

__all__ = ["odd_robot_id", "odd_key", "bad_config_other", "restart_burst", "data_other", "junk_other"]


def odd_robot_id(draw: Draw, ctx: Context) -> list[Hostile]:
    """A message or config under a robot id the service must refuse (a copy of a valid one, at times)."""
    rid = pick(draw, ODD_ROBOT_IDS)
    ch = pick(draw, ("control", "observations", "truth", "config"))
    copy = draw.integer(0, 1)
    payload = json.dumps(template(draw, ctx, ch if ch in DATA else "control")).encode()
    if ch == "config":
        payload = json.dumps(config(rid)).encode()
    elif copy and ctx.sent.get(ch):
        payload = ctx.sent[ch][-1][2]  # a valid message of the valid robot, under an odd id
    return [Hostile("odd_robot_id", f"{PREFIX}{rid}/{ch}", payload, OTHER)]


def odd_key(draw: Draw, ctx: Context) -> list[Hostile]:
    """A valid control on a key with wildcards, or no robot's key."""
    payload = json.dumps(template(draw, ctx, "control")).encode()
    return [Hostile("odd_key", pick(draw, ODD_KEYS), payload, OTHER)]


def bad_config_other(draw: Draw, ctx: Context) -> list[Hostile]:
    """A config another robot's session must refuse."""
    rid = pick(draw, ctx.others)
    obj = config(rid, **pick(draw, BAD_CONFIGS))
    return [Hostile("bad_config_other", f"{PREFIX}{rid}/config", json.dumps(obj).encode(), OTHER)]


def restart_burst(draw: Draw, ctx: Context) -> list[Hostile]:
    """Several valid configs at once for one robot: the first few start it, then the rate limit."""
    rid = pick(draw, ctx.others)
    out = []
    for _ in range(draw.integer(2, 10)):
        obj = config(rid, estimator=pick(draw, ("sofastslam", "fastslam1", "fastslam2", "ufastslam")),
                     particles=draw.integer(1, 50), seed=draw.integer(0, 2**64 - 1))
        if draw.integer(0, 3) == 0:
            del obj["seed"]
        out.append(Hostile("restart_burst", f"{PREFIX}{rid}/config", json.dumps(obj).encode(), OTHER))
    ctx.other_stamps.pop(rid, None)
    return out


def _chaos_stamp(draw: Draw, ctx: Context, rid: str) -> int:
    """A stamp for robot ``rid``: mostly ahead, else late, jumping back, beyond the horizon, at int64's end,
    or the same again; only the ones ahead move ``ctx.other_stamps[rid]``."""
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
