"""What the service must do with each hostile message aimed at the valid robot (``target == own``).

:func:`expected_outcome` says, for one such message, the counter it must land in on the valid
robot's session: a rejection reason (the one :func:`service.messages.parse` gives, which the
session validates with; ``too_large``, ``unknown_channel``, ``shape``), ``duplicate``, ``late``,
or a refused config. It raises :class:`Harmful` for a message that could change the session's
state (the claim of ``clients/hostile.py``, checked message by message). :class:`Tally` adds
them up into what ``SessionStatus`` must show: ``rejected``, ``dropped``, ``late`` and
``config_errors`` (docs/design.md "Service internals" for the counters).
"""

from __future__ import annotations

from collections import Counter
from typing import Any

from clients.hostile_base import PREFIX, Context, Hostile

__all__ = ["Harmful", "expected_outcome", "Tally"]


class Harmful(ValueError):
    """An own-target message that could change the valid robot's state."""


def expected_outcome(h: Hostile, ctx: Context, config: Any, max_particles: int) -> tuple[str, str]:
    """``(channel, reason)`` of an own-target message (see the module docstring)."""
    from service.ingest import CHANNELS
    from service.messages import MessageError, control_dim, parse

    rid, _, channel = h.key[len(PREFIX):].partition("/")
    if rid != ctx.valid_robot:
        raise Harmful(f"{h!r}: not on the valid robot's keys")
    limit = ctx.max_map_payload_bytes if channel == "truth/map" else ctx.max_payload_bytes
    if len(h.payload) > limit:
        return channel, "too_large"
    if channel not in CHANNELS:
        return channel, "unknown_channel"
    try:
        msg = parse(CHANNELS[channel][1], h.payload)
    except MessageError as exc:
        return channel, exc.reason
    if channel == "config":
        if msg.robot_id == ctx.valid_robot and msg.particles <= max_particles:
            raise Harmful(f"{h!r}: a config the service would apply")
        return channel, "config_refused"
    if channel == "control" and len(msg.u) != control_dim(config.motion_model.name):
        return channel, "shape"
    if channel in ctx.sent and msg.seq in {s for s, _t, _p in ctx.sent[channel]}:
        return channel, "duplicate"
    if channel in ("control", "observations") and ctx.processed_ns is not None and msg.stamp_ns < ctx.processed_ns:
        return channel, "late"
    raise Harmful(f"{h!r}: a valid message with a new seq and a stamp not yet processed")


class Tally:
    """Expected counters of the valid robot's session, from :func:`expected_outcome` of each message."""

    def __init__(self) -> None:
        self.rejected: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()
        self.late: Counter[str] = Counter()
        self.config_errors = 0

    def add(self, channel: str, reason: str) -> None:
        if channel == "config":
            self.config_errors += 1  # refused on the admin thread, noted on the session
        elif reason == "duplicate":
            self.dropped[reason] += 1
        elif reason == "late":
            self.late[channel] += 1
        else:
            self.rejected[reason] += 1

    def differences(self, status: Any) -> dict[str, tuple[Any, Any]]:
        """Fields of a ``SessionStatus`` (or its JSON as a dict) that differ: name -> (expected, got)."""
        get = status.get if isinstance(status, dict) else (lambda k: getattr(status, k))
        want = {"rejected": dict(self.rejected), "dropped": dict(self.dropped), "late": dict(self.late),
                "config_errors": self.config_errors}
        return {k: (v, get(k)) for k, v in want.items() if get(k) != v}
