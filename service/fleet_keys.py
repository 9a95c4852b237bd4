"""Names of a fleet of services (docs/fleet.md): the ``--robots`` filter, instance names and the
liveliness token keys every instance declares.

- ``--robots KEYEXPR`` is one chunk of a Zenoh key expression over robot ids: ``fleet-a-*`` (a
  ``*`` inside a chunk is written ``$*`` in Zenoh; both spellings are accepted), ``*`` (every
  robot) or a plain id. Checked with :class:`zenoh.KeyExpr`, so the instance's subscription
  (``sofastslam/robots/<KEYEXPR>/**``) and the local check (:meth:`RobotFilter.matches`) agree.
- ``sofastslam/fleet/<instance>/member/<KEYEXPR>``: the instance is alive and takes those robots;
- ``sofastslam/fleet/<instance>/robot/<id>``: the instance owns robot ``<id>`` (its session runs there);
- ``sofastslam/fleet/<instance>/trajectory/<id>``: queryable answering the robot's
  :class:`~service.messages.Trajectory` (the ``state`` queryable of the session carries no path);
- ``sofastslam/fleet/<instance>/ingest``: queryable answering the instance's ingest counters and
  accounting (summed by a sharded service's parent, docs/fleet.md "Shards").

Shards (``serve --shards K``, docs/fleet.md "Shards"): robot ``id`` belongs to shard
``zlib.crc32(id.encode()) % K`` (:func:`shard_of`; stable across processes and runs, unlike Python's
salted ``hash``). A shard announces the member chunk ``crc32=<i>%<K>`` (:class:`ShardFilter`), the
shards' parent ``shards=<K>`` (:class:`ShardParentFilter`: takes no robot itself); neither is a key
expression over robot ids, so :func:`member_filter` reads the announced chunks back.
"""

from __future__ import annotations

import re
import zlib
from functools import lru_cache

import zenoh

from .messages import ROBOT_ID_PATTERN, is_robot_id

__all__ = [
    "FLEET_PREFIX", "INSTANCE_PATTERN", "RobotFilter", "is_instance_name", "robots_keyexpr",
    "member_token", "robot_token", "trajectory_key", "ingest_key", "parse_token",
    "shard_of", "ShardFilter", "ShardParentFilter", "member_filter",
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

    def foreign(self, robot_part: str) -> bool:
        """Never: a fleet instance refuses robots outside its filter through the gate (counted)."""
        return False

    def __repr__(self) -> str:
        return f"RobotFilter({self.chunk!r})"


def shard_of(robot_id: str, count: int) -> int:
    """The shard (0 .. ``count`` - 1) robot ``robot_id`` belongs to: ``zlib.crc32(id.encode()) % count``."""
    if count < 1:
        raise ValueError(f"shards: expected a count >= 1, got {count}")
    return zlib.crc32(robot_id.encode("utf-8", "surrogatepass")) % count


_SHARD_CHUNK = re.compile(r"crc32=(\d{1,4})%(\d{1,4})")
_PARENT_CHUNK = re.compile(r"shards=(\d{1,4})")


class ShardFilter:
    """The robots of shard ``index`` of ``count`` (:func:`shard_of`). Its subscription is every robot's key
    (a hash is no key expression): the ingest refuses the other shards' robots on the subscriber's
    thread with one cached dict lookup (:meth:`foreign`, counted ``other_shard``)."""

    subscription = "sofastslam/robots/**"

    def __init__(self, index: int, count: int) -> None:
        if not (count >= 1 and 0 <= index < count):
            raise ValueError(f"shard: expected 0 <= index < count, got index {index} of {count}")
        self.index, self.count = int(index), int(count)
        self.chunk = f"crc32={self.index}%{self.count}"
        self._cached = lru_cache(maxsize=4096)(self._match)

    def _match(self, robot_id: str) -> bool:
        return shard_of(robot_id, self.count) == self.index

    def matches(self, robot_id: str) -> bool:
        return is_robot_id(robot_id) and self._cached(robot_id)

    def foreign(self, robot_part: str) -> bool:
        """True when the key's robot part (valid id or not) hashes to another shard: that shard counts it."""
        return not self._cached(robot_part)

    def __repr__(self) -> str:
        return f"ShardFilter({self.index}, {self.count})"


class ShardParentFilter:
    """The parent of ``count`` shards: it takes no robot itself and subscribes to no robot's data."""

    subscription = None

    def __init__(self, count: int) -> None:
        self.count = int(count)
        self.chunk = f"shards={self.count}"

    def matches(self, robot_id: str) -> bool:
        return False

    def foreign(self, robot_part: str) -> bool:
        return False

    def __repr__(self) -> str:
        return f"ShardParentFilter({self.count})"


def member_filter(chunk: str) -> RobotFilter | ShardFilter | ShardParentFilter:
    """The filter an instance announced in its member token (``ValueError`` when it is none of them)."""
    m = _SHARD_CHUNK.fullmatch(chunk)
    if m:
        return ShardFilter(int(m.group(1)), int(m.group(2)))
    m = _PARENT_CHUNK.fullmatch(chunk)
    if m:
        return ShardParentFilter(int(m.group(1)))
    return RobotFilter(chunk)


def member_token(instance: str, chunk: str) -> str:
    return f"{FLEET_PREFIX}/{instance}/member/{chunk}"


def robot_token(instance: str, robot_id: str) -> str:
    return f"{FLEET_PREFIX}/{instance}/robot/{robot_id}"


def trajectory_key(instance: str, robot_id: str) -> str:
    return f"{FLEET_PREFIX}/{instance}/trajectory/{robot_id}"


def ingest_key(instance: str) -> str:
    return f"{FLEET_PREFIX}/{instance}/ingest"


def parse_token(key: str) -> tuple[str, str, str] | None:
    """``(instance, kind, name)`` of a fleet token key (kind ``member`` or ``robot``), else None."""
    parts = key.split("/")
    if len(parts) != 5 or "/".join(parts[:2]) != FLEET_PREFIX or parts[3] not in ("member", "robot"):
        return None
    return parts[2], parts[3], parts[4]
