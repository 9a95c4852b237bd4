"""``serve --ros2``: the service as a node of a ROS 2 system on rmw_zenoh (docs/ros2.md).

:class:`Ros2Bridge` is a context manager over a running :class:`service.ingest.LiveService`
(an ``extras`` entry of :func:`service.app.serve`). On enter it declares, on the service's own
Zenoh session: the node's liveliness token (``NN``, node ``/sofastslam``), one subscription
token (``MS``) per mapped input topic, the subscribers of :class:`~service.ros2_ingest.Ros2Ingest`
and, unless ``outputs`` is False, a :class:`~service.ros2_taps.Ros2Publisher` whose tap factory
is registered for every new session of a mapped robot. On exit everything is undeclared, in
reverse order (the outputs first publish what they have queued).
"""

from __future__ import annotations

import logging
from typing import Any

from .ros2_graph import DEFAULT_QOS, entity_token, node_token
from .ros2_ingest import Ros2Ingest
from .ros2_mapping import Ros2Mapping
from .ros2_taps import Ros2Publisher
from .session_taps import register_tap_factory

__all__ = ["Ros2Bridge", "NODE_ID"]

log = logging.getLogger(__name__)

NODE_ID = 0


class Ros2Bridge:
    """ROS 2 in (and out) for ``live`` (a LiveService: its ``zenoh`` session and ``ingest``)."""

    def __init__(self, live: Any, mapping: Ros2Mapping, *, outputs: bool = True) -> None:
        self.live = live
        self.mapping = mapping
        self.outputs = outputs
        self.ingest: Ros2Ingest | None = None
        self.publisher: Ros2Publisher | None = None
        self._tokens: list[Any] = []
        self._unregister: Any = None

    def __enter__(self) -> "Ros2Bridge":
        zs = self.live.zenoh
        m = self.mapping
        try:
            self.ingest = Ros2Ingest(self.live.ingest, m)
            zid = str(zs.zid())
            lv = zs.liveliness()
            self._tokens.append(lv.declare_token(node_token(m.domain, zid, NODE_ID, "", m.node_name)))
            for i, (topic, route) in enumerate(sorted(self.ingest.routes().items()), start=1):
                self._tokens.append(lv.declare_token(entity_token(
                    "MS", m.domain, zid, NODE_ID, i, "", m.node_name, topic, route.typename, route.type_hash, DEFAULT_QOS,
                )))
            if self.outputs:
                self.publisher = Ros2Publisher(zs, m, self.ingest.odom_pose_at, node_id=NODE_ID)
                self._unregister = register_tap_factory(self.publisher.tap_factory)
            self.ingest.subscribe(zs)
        except BaseException:
            self.close()
            raise
        log.info("ros2: domain %d, %d robot(s), subscribed to %s", m.domain, len(m.robots),
                 self.ingest.subscription_keys())
        return self

    def close(self) -> None:
        if self.ingest is not None:
            self.ingest.close()
        if self._unregister is not None:
            self._unregister()
            self._unregister = None
        if self.publisher is not None:
            self.publisher.close()
            self.publisher = None
        tokens, self._tokens = self._tokens, []
        for t in tokens:
            try:
                t.undeclare()
            except Exception:  # noqa: BLE001 - the zenoh session may be closed already
                log.debug("ros2: token undeclare failed", exc_info=True)

    def __exit__(self, *exc: object) -> None:
        self.close()
