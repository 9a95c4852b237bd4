"""What one instance knows of the fleet: the live instances and which robot each owns, from Zenoh
liveliness tokens (docs/fleet.md).

:class:`FleetView` subscribes to ``sofastslam/fleet/**`` tokens (with history, and one liveliness
``get`` at start so the view is complete before the instance takes any robot). A token's
``DELETE`` arrives when its instance undeclares it, closes its session, or dies (SIGKILL
included: the router sees the TCP link close). A robot whose owner's token vanished and that no
instance owns now is *orphaned*, until some instance claims it again.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from .fleet_keys import FLEET_PREFIX, RobotFilter, ShardFilter, ShardParentFilter, member_filter, parse_token

__all__ = ["FleetView"]

log = logging.getLogger(__name__)


class FleetView:
    """Live instances, their robot filters and the robots they own; thread-safe. Close it (or use ``with``)."""

    def __init__(self, zenoh_session: Any, *, on_change: Callable[[str, str, str, bool], None] | None = None,
                 timeout: float = 2.0) -> None:
        self._lock = threading.Lock()
        self._owners: dict[str, set[str]] = {}  # robot -> instances holding its token
        self._members: dict[str, dict[str, RobotFilter | ShardFilter | ShardParentFilter]] = {}  # instance -> chunk -> filter
        self._last_owner: dict[str, str] = {}  # robot -> the last instance seen owning it
        self._orphaned_at: dict[str, float] = {}  # robot -> wall time its last owner vanished
        self._on_change = on_change
        self._sub = zenoh_session.liveliness().declare_subscriber(f"{FLEET_PREFIX}/**", self._on_sample, history=True)
        try:
            for reply in zenoh_session.liveliness().get(f"{FLEET_PREFIX}/**", timeout=timeout):
                if reply.ok is not None:
                    self._apply(str(reply.ok.key_expr), True)
        except Exception:
            self.close()
            raise

    # ------------------------------------------------------------------ updates
    def _on_sample(self, sample: Any) -> None:
        try:
            self._apply(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
        except Exception:  # noqa: BLE001 - never let an error reach zenoh's callback thread
            log.exception("fleet: bad liveliness sample %s", sample.key_expr)

    def _apply(self, key: str, alive: bool) -> None:
        parsed = parse_token(key)
        if parsed is None:
            return
        instance, kind, name = parsed
        changed = False
        with self._lock:
            if kind == "member":
                chunks = self._members.setdefault(instance, {})
                if alive and name not in chunks:
                    try:
                        chunks[name] = member_filter(name)
                        changed = True
                    except ValueError:
                        log.warning("fleet: instance %s announces a filter that is not one: %r", instance, name)
                elif not alive and name in chunks:
                    del chunks[name]
                    changed = True
                if not chunks:
                    self._members.pop(instance, None)
            else:
                owners = self._owners.setdefault(name, set())
                if alive and instance not in owners:
                    owners.add(instance)
                    self._orphaned_at.pop(name, None)
                    changed = True
                elif not alive and instance in owners:
                    owners.discard(instance)
                    changed = True
                    if not owners:
                        self._orphaned_at[name] = time.time()
                if owners:
                    # the owner by the claim's tie-break, not the last token seen: when two claims
                    # race, the loser's token may arrive after the winner's and is then withdrawn
                    self._last_owner[name] = min(owners)
                else:
                    self._owners.pop(name, None)
        if changed:
            log.info("fleet: %s %s %s %s", instance, kind, name, "up" if alive else "gone")
            if self._on_change is not None:
                self._on_change(instance, kind, name, alive)

    # ------------------------------------------------------------------ reads
    def owners(self, robot_id: str) -> set[str]:
        """The instances holding ``robot_id``'s token now (one, unless two claimed it at once)."""
        with self._lock:
            return set(self._owners.get(robot_id, ()))

    def owner(self, robot_id: str) -> str | None:
        """The robot's owner: the smallest name among its token holders (the claim's tie-break), or None."""
        with self._lock:
            o = self._owners.get(robot_id)
            return min(o) if o else None

    def is_orphaned(self, robot_id: str) -> bool:
        with self._lock:
            return robot_id in self._orphaned_at

    def orphaned(self) -> dict[str, tuple[str, float]]:
        """Robots whose owner vanished and that nobody owns now -> (their last owner, when it vanished)."""
        with self._lock:
            return {r: (self._last_owner.get(r, ""), t) for r, t in sorted(self._orphaned_at.items())}

    def owned(self) -> dict[str, str]:
        """Every robot owned now -> its owner."""
        with self._lock:
            return {r: min(o) for r, o in sorted(self._owners.items()) if o}

    def members(self) -> dict[str, list[str]]:
        """Live instances -> the filters they announce."""
        with self._lock:
            return {i: sorted(c) for i, c in sorted(self._members.items())}

    def competitors(self, robot_id: str, me: str) -> list[str]:
        """Other live instances whose filter takes ``robot_id`` (they may claim it at the same time)."""
        with self._lock:
            return sorted(i for i, chunks in self._members.items()
                          if i != me and any(f.matches(robot_id) for f in chunks.values()))

    def close(self) -> None:
        sub, self._sub = getattr(self, "_sub", None), None
        if sub is not None:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - the zenoh session may be closed already
                log.debug("fleet: undeclare of the liveliness subscriber failed", exc_info=True)

    def __enter__(self) -> "FleetView":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
