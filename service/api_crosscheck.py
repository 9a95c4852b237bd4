"""The live cross-check's routes: ``GET`` and ``POST /v1/robots/{id}/crosscheck`` (docs/crosscheck-live.md).

``GET`` answers the session's :class:`~service.crosscheck_tap.CrosscheckState` (the latest report,
the history, the causal reference's pose, the counters) without waiting for anything; ``POST`` asks
for a check now (202: queued; it replaces a queued request of the same robot that has not run).
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException
from fastapi.responses import JSONResponse

from .api_deps import RobotId, ServicesDep, errors
from .api_robots import session_or_404
from .crosscheck_tap import CrosscheckState

__all__ = ["crosscheck_routes"]


def _off_state(robot_id: str, services: Any) -> CrosscheckState:
    o = services.live.manager.options
    return CrosscheckState(robot_id=robot_id, enabled=False, every_s=o.crosscheck_every_s, cpu=o.crosscheck_cpu)


def crosscheck_routes(auth: Any) -> APIRouter:
    """The router; ``auth`` guards the POST."""
    r = APIRouter(prefix="/v1/robots", tags=["robots"])

    @r.get(
        "/{robot_id}/crosscheck",
        response_model=CrosscheckState,
        summary="The live GTSAM cross-check of the session: latest report, history, reference pose, counters",
        responses=errors(404, 422, e404="no live session of this robot"),
    )
    def crosscheck(robot_id: RobotId, services: ServicesDep) -> CrosscheckState:
        """``enabled`` is false when the service runs without cross-checks (``serve --crosscheck-every 0``)
        or without a recording; ``latest`` is null until the first check of the session has finished."""
        session_or_404(services, robot_id)
        host = services.live.manager.crosscheck
        st = None if host is None else host.state(robot_id)
        return _off_state(robot_id, services) if st is None else st

    @r.post(
        "/{robot_id}/crosscheck",
        response_model=CrosscheckState,
        status_code=202,
        dependencies=[auth],
        summary="Ask for a cross-check of the session's data so far (queued; the report arrives on GET)",
        responses=errors(
            401, 404, 409, 422,
            e404="no live session of this robot",
            e409="the cross-check is off (serve --crosscheck-every 0, or recording off), or the session has closed",
        ),
    )
    def request_crosscheck(robot_id: RobotId, services: ServicesDep) -> Any:
        session_or_404(services, robot_id)
        host = services.live.manager.crosscheck
        if host is None:
            raise HTTPException(409, f"robot {robot_id!r}: the cross-check is off (serve --crosscheck-every 0, "
                                     "or the service does not record); expected it on to ask for a check")
        if not host.request(robot_id):
            raise HTTPException(409, f"robot {robot_id!r}: its session has no cross-check (closed, or started "
                                     "before the cross-check was on)")
        st = host.state(robot_id)
        return JSONResponse(st.model_dump(mode="json") if st is not None else {}, status_code=202)

    return r
