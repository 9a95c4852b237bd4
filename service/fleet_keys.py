"""Names of a fleet of services (docs/fleet.md): the ``--robots`` filter, instance names and the
liveliness token keys every instance declares.

- ``--robots KEYEXPR`` is one chunk of a Zenoh key expression over robot ids: ``fleet-a-*`` (a
  ``*`` inside a chunk is written ``$*`` in Zenoh; both spellings are accepted), ``*`` (every
  robot) or a plain id. Checked with :class:`zenoh.KeyExpr`, so the instance's subscription
  (``sofastslam/robots/<KEYEXPR>/**``) and the local check (:meth:`RobotFilter.matches`) agree.
- ``sofastslam/fleet/<instance>/member/<KEYEXPR>``: the instance is alive and takes those robots;
- ``sofastslam/fleet/<instance>/robot/<id>``: the instance owns robot ``<id>`` (its session runs there);
- ``sofastslam/fleet/<instance>/trajectory/<id>``: queryable answering the robot's
  :class:`~service.messages.Trajectory` (the ``state`` queryable of the session carries no path).
"""

from __future__ import annotations

import re
from functools import lru_cache

import zenoh

from .messages import ROBOT_ID_PATTERN, is_robot_id

__all__ = [
    "FLEET_PREFIX", "INSTANCE_PATTERN", "RobotFilter", "is_instance_name", "robots_keyexpr",
    "member_token", "robot_token", "trajectory_key", "parse_token",
]

FLEET_PREFIX = "sofastslam/fleet"
#: instance names: the robot ids' alphabet (one key chunk, no wildcard)
INSTANCE_PATTERN = ROBOT_ID_PATTERN
_FILTER_CHARS = re.compile(r"[A-Za-z0-9_\-*$]{1,128}")


def is_instance_name(name: str) -> bool:
    return is_robot_id(name)


def robots_keyexpr(text: str) -> str:
    """The Zenoh chunk of a ``--robots`` filter (``fleet-a-*`` -> ``fleet-a-$*``); ValueError naming
    what was expected when it is not one chunk over robot ids."""
    t = text.strip()
    if not _FILTER_CHARS.fullmatch(t) or "**" in t.replace("$*", "") or "$$" in t:
        raise ValueError(
            f"--robots {text!r}: expected one key-expression chunk over robot ids ([A-Za-z0-9_-] and '*'), "
            "e.g. 'fleet-a-*' or '*'; '/' and '**' are not allowed"
        )
    chunk = "*" if t in ("*", "$*") else re.sub(r"(?<!\$)\*", "$*", t)
    try:
        zenoh.KeyExpr(f"sofastslam/robots/{chunk}")
    except Exception as exc:  # noqa: BLE001 - zenoh's ZError names the rule broken
        raise ValueError(f"--robots {text!r}: not a valid key expression chunk ({exc})") from None
    return chunk


class RobotFilter:
    """Which robot ids an instance takes: one chunk of a key expression (:func:`robots_keyexpr`)."""

    def __init__(self, text: str = "*") -> None:
        self.chunk = robots_keyexpr(text)
        self._ke = zenoh.KeyExpr(f"r/{self.chunk}")
        self._cached = lru_cache(maxsize=4096)(self._match)

    def _match(self, robot_id: str) -> bool:
        return is_robot_id(robot_id) and self._ke.intersects(zenoh.KeyExpr(f"r/{robot_id}"))

    def matches(self, robot_id: str) -> bool:
        """True when ``robot_id`` is a robot of this filter (cached: a dict lookup after the first)."""
        return self._cached(robot_id)

    @property
    def subscription(self) -> str:
        """The ingest's Zenoh subscription: ``sofastslam/robots/<chunk>/**``."""
        return f"sofastslam/robots/{self.chunk}/**"

    def __repr__(self) -> str:
        return f"RobotFilter({self.chunk!r})"


def member_token(instance: str, chunk: str) -> str:
    return f"{FLEET_PREFIX}/{instance}/member/{chunk}"


def robot_token(instance: str, robot_id: str) -> str:
    return f"{FLEET_PREFIX}/{instance}/robot/{robot_id}"


def trajectory_key(instance: str, robot_id: str) -> str:
    return f"{FLEET_PREFIX}/{instance}/trajectory/{robot_id}"


def parse_token(key: str) -> tuple[str, str, str] | None:
    """``(instance, kind, name)`` of a fleet token key (kind ``member`` or ``robot``), else None."""
    parts = key.split("/")
    if len(parts) != 5 or "/".join(parts[:2]) != FLEET_PREFIX or parts[3] not in ("member", "robot"):
        return None
    return parts[2], parts[3], parts[4]
