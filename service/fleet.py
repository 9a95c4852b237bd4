"""One instance of a fleet of services (``serve --robots KEYEXPR``; docs/fleet.md).

:class:`FleetMember` is an ``extras`` entry of :func:`service.app.serve` over the running
:class:`~service.ingest.LiveService`. On enter it

1. opens a :class:`~service.fleet_view.FleetView` (who is alive, who owns which robot);
2. declares its member token ``sofastslam/fleet/<instance>/member/<KEYEXPR>``;
3. narrows the ingest's subscription to ``sofastslam/robots/<KEYEXPR>/**`` and installs itself as
   the ingest's gate (:meth:`Ingest.set_gate <service.ingest.Ingest.set_gate>`): a robot without a
   session here is taken only through :meth:`claim`, which declares the ownership token
   ``sofastslam/fleet/<instance>/robot/<id>`` before the session starts;
4. answers ``sofastslam/fleet/<instance>/trajectory/<id>`` for its robots and
   ``sofastslam/fleet/<instance>/ingest`` (its ingest counters and accounting), and is reachable as
   ``live.fleet`` by the REST routes, which read other instances' robots through :meth:`remote_state`.

The filter is a ``--robots`` key expression (:class:`~service.fleet_keys.RobotFilter`) or, in a
sharded service (docs/fleet.md "Shards", :mod:`service.shards`), a shard's hash filter
(:class:`~service.fleet_keys.ShardFilter`) or the parent's (:class:`~service.fleet_keys.ShardParentFilter`).

Ownership. A robot is owned by the instance holding its token. An instance whose filter takes a
robot that another live instance owns stays passive (its data is refused and counted
``rejected:fleet_owned_elsewhere``, its configs ``config_rejected:fleet_owned_elsewhere``). When the
owner's tokens vanish (it stopped, or died: SIGKILL included) the robot is *orphaned*; its data is
refused (``rejected:fleet_orphaned``) until the next config message, which an instance whose filter
takes it claims. Two instances claiming at once (a standby with the same filter): each waits
``settle_s`` after declaring its token when another live instance's filter takes the robot, and the
one with the larger name withdraws, so exactly one session starts.
"""

from __future__ import annotations

import json
import logging
import os
import re
import socket
import threading
import time
from typing import Any

import zenoh

from .fleet_keys import (
    RobotFilter, ShardFilter, ShardParentFilter, ingest_key, is_instance_name, member_token, robot_token,
    trajectory_key,
)
from .fleet_view import FleetView
from .messages import MessageError, SessionState, SessionStatus, Trajectory, parse

__all__ = ["FleetMember", "default_instance_name", "SETTLE_S", "QUERY_TIMEOUT_S"]

log = logging.getLogger(__name__)

#: seconds a claim waits, when a rival instance could claim the same robot, for the rival's token
SETTLE_S = 0.5
#: seconds a REST read waits for the owner's answer over Zenoh
QUERY_TIMEOUT_S = 2.0


def default_instance_name() -> str:
    """``<host>-<pid>`` in the robot ids' alphabet (a new name every start: tokens of a dead process never
    look like the new one's)."""
    host = re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}"


class FleetMember:
    """The fleet side of one instance; see the module docstring. ``live`` is a running LiveService."""

    def __init__(self, live: Any, robots: str | RobotFilter | ShardFilter | ShardParentFilter = "*",
                 instance: str | None = None, *,
                 settle_s: float = SETTLE_S, query_timeout_s: float = QUERY_TIMEOUT_S) -> None:
        name = instance or default_instance_name()
        if not is_instance_name(name):
            raise ValueError(f"--instance {name!r}: expected 1-64 characters of [A-Za-z0-9_-]")
        if settle_s < 0 or query_timeout_s <= 0:
            raise ValueError(f"fleet: expected settle_s >= 0 and query_timeout_s > 0, got {settle_s}, {query_timeout_s}")
        self.live = live
        self.instance = name
        self.filter = RobotFilter(robots) if isinstance(robots, str) else robots
        self.settle_s = float(settle_s)
        self.query_timeout_s = float(query_timeout_s)
        self.view: FleetView | None = None
        self._zs = live.zenoh
        self._tokens: dict[str, Any] = {}  # robot -> its ownership token (claimed here)
        self._claim_lock = threading.Lock()
        self._member: Any = None
        self._queryable: Any = None
        self._ingest_queryable: Any = None

    @property
    def subscription(self) -> str | None:
        """The ingest's Zenoh subscription (None: subscribe to no robot's data, the shards' parent)."""
        return self.filter.subscription

    def foreign(self, robot_part: str) -> bool:
        """True when another shard of this service counts messages of this key's robot part (ingest's route)."""
        return self.filter.foreign(robot_part)

    # ------------------------------------------------------------------ life cycle
    def __enter__(self) -> "FleetMember":
        try:
            self.view = FleetView(self._zs)
            if self.instance in self.view.members():
                raise ValueError(f"--instance {self.instance!r}: an instance of that name is already live in the fleet")
            self._member = self._zs.liveliness().declare_token(member_token(self.instance, self.filter.chunk))
            self._queryable = self._zs.declare_queryable(trajectory_key(self.instance, "*"), self._on_trajectory)
            self._ingest_queryable = self._zs.declare_queryable(ingest_key(self.instance), self._on_ingest)
            for rid in self.live.manager.robot_ids():  # started before the gate was in place
                if self.filter.matches(rid):
                    self._tokens[rid] = self._zs.liveliness().declare_token(robot_token(self.instance, rid))
                else:
                    log.warning("fleet: robot %s has a session here but is not among --robots %s", rid, self.filter.chunk)
            self.live.ingest.set_gate(self)
            self.live.fleet = self
        except BaseException:
            self.close()
            raise
        log.info("fleet: instance %s takes robots %s; live instances %s", self.instance, self.filter.chunk,
                 sorted(self.view.members()))
        return self

    def close(self) -> None:
        """Undeclare every token (the robots show orphaned to the fleet) and the queryable; the
        sessions themselves are closed by the LiveService afterwards."""
        if getattr(self.live, "fleet", None) is self:
            self.live.fleet = None
        with self._claim_lock:
            tokens, self._tokens = list(self._tokens.values()), {}
        for ent in [*tokens, self._member, self._queryable, self._ingest_queryable]:
            if ent is not None:
                try:
                    ent.undeclare()
                except Exception:  # noqa: BLE001 - the zenoh session may be closed already
                    log.debug("fleet: undeclare failed", exc_info=True)
        self._member = self._queryable = self._ingest_queryable = None
        if self.view is not None:
            self.view.close()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ the ingest's gate
    def passive_reason(self, robot_id: str) -> str | None:
        """Why this instance must not take data of ``robot_id`` (which has no session here), or None.
        Called on the ingest's callback thread: a few dict lookups."""
        if robot_id in self._tokens:
            return None
        if not self.filter.matches(robot_id):
            return "fleet_not_owned"
        view = self.view
        if view is None:
            return "fleet_not_owned"
        if view.owners(robot_id) - {self.instance}:
            return "fleet_owned_elsewhere"
        if view.is_orphaned(robot_id):
            return "fleet_orphaned"
        return None

    def claim(self, robot_id: str, *, config: bool) -> str | None:
        """Take ownership of ``robot_id`` before its session starts (the ingest's admin thread): None when
        this instance owns it now, else the reason it stays passive. An orphaned robot is taken only by a
        config (``config=True``)."""
        with self._claim_lock:
            if robot_id in self._tokens:
                return None
            reason = self.passive_reason(robot_id)
            if reason == "fleet_orphaned" and config:
                reason = None
            if reason is not None:
                return reason
            self._tokens[robot_id] = self._zs.liveliness().declare_token(robot_token(self.instance, robot_id))
            assert self.view is not None
            rivals = self.view.competitors(robot_id, self.instance)
            if rivals:
                time.sleep(self.settle_s)  # a rival claiming at the same time shows its token meanwhile
                others = self.view.owners(robot_id) - {self.instance}
                if any(o < self.instance for o in others):
                    self._drop_token(robot_id)
                    log.info("fleet: robot %s: %s claimed it too and keeps it", robot_id, min(others))
                    return "fleet_owned_elsewhere"
            log.info("fleet: robot %s: owned by %s", robot_id, self.instance)
            return None

    def release(self, robot_id: str) -> None:
        """Give up a claim whose session did not start (a config refused by a limit)."""
        with self._claim_lock:
            if self.live.manager.get(robot_id) is None:
                self._drop_token(robot_id)

    def _drop_token(self, robot_id: str) -> None:
        tok = self._tokens.pop(robot_id, None)
        if tok is not None:
            try:
                tok.undeclare()
            except Exception:  # noqa: BLE001
                log.debug("fleet: undeclare of %s failed", robot_id, exc_info=True)

    def owned_here(self) -> list[str]:
        return sorted(self._tokens)

    # ------------------------------------------------------------------ reads of other instances' robots
    def owner(self, robot_id: str) -> str | None:
        if robot_id in self._tokens:
            return self.instance
        return None if self.view is None else self.view.owner(robot_id)

    def _get_one(self, key: str, model: type) -> Any:
        for reply in self._zs.get(key, timeout=self.query_timeout_s):
            if reply.ok is None:
                continue
            try:
                return parse(model, reply.ok.payload.to_bytes())
            except MessageError as exc:
                log.warning("fleet: %s: unexpected answer: %s", key, exc)
        return None

    def remote_state(self, robot_id: str) -> SessionState | None:
        """The robot's :class:`SessionState` from its owner's ``sofastslam/slam/<id>/state`` queryable."""
        return self._get_one(f"sofastslam/slam/{robot_id}/state", SessionState)

    def remote_status(self, robot_id: str) -> SessionStatus | None:
        return self._get_one(f"sofastslam/slam/{robot_id}/state?fields=status", SessionStatus)

    def remote_trajectory(self, robot_id: str) -> Trajectory | None:
        owner = self.owner(robot_id)
        if owner is None:
            return None
        return self._get_one(trajectory_key(owner, robot_id), Trajectory)

    def fleet_statuses(self) -> dict[str, SessionStatus]:
        """Every session's status the fleet answers for (one wildcard query to every instance)."""
        out: dict[str, SessionStatus] = {}
        replies = self._zs.get("sofastslam/slam/*/state?fields=status", target=zenoh.QueryTarget.ALL,
                               consolidation=zenoh.ConsolidationMode.NONE, timeout=self.query_timeout_s)
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                st = parse(SessionStatus, reply.ok.payload.to_bytes())
            except MessageError as exc:
                log.warning("fleet: a status answer is not a SessionStatus: %s", exc)
                continue
            out.setdefault(st.robot_id, st)
        return out

    def _on_ingest(self, query: Any) -> None:
        """``{"stats": Ingest.stats(), "accounting": LiveService.accounting()}`` of this instance."""
        try:
            body = {"instance": self.instance, "stats": self.live.ingest.stats(), "accounting": self.live.accounting()}
            query.reply(query.key_expr, json.dumps(body))
        except Exception as exc:  # noqa: BLE001 - never let a query kill the zenoh callback thread
            log.warning("fleet: ingest query failed: %s", exc)

    def _on_trajectory(self, query: Any) -> None:
        rid = str(query.key_expr).rsplit("/", 1)[-1]
        try:
            s = self.live.manager.get(rid)
            if s is None:
                query.reply_err(json.dumps({"detail": f"robot {rid!r} has no session on {self.instance}"}))
                return
            query.reply(query.key_expr, s.trajectory().to_json())
        except Exception as exc:  # noqa: BLE001 - never let a query kill the zenoh callback thread
            log.warning("fleet: trajectory query for %s failed: %s", rid, exc)
            try:
                query.reply_err(f"trajectory of {rid} unavailable: {exc}")
            except Exception:  # noqa: BLE001
                pass
