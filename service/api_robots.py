"""The robot routes of the REST API (``/v1/robots``): live estimates, reset and the recording.

Reads (``GET /v1/robots``, ``.../pose|map|trajectory|status``) answer from the session's last
published snapshot and never wait for its worker. In a fleet (``serve --robots``, docs/fleet.md) a
robot another instance owns is read from its owner over Zenoh (its ``sofastslam/slam/<id>/state``
queryable; the answer carries ``X-Sofastslam-Owner``), and ``GET /v1/robots`` lists the whole fleet
with each robot's owner and the orphaned robots. ``GET .../recording`` streams a finished MCAP:
the live session's recording so far, or the robot's newest recording once it has no session.
See docs/design.md, "Service: REST API and evaluation jobs".
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from fastapi import APIRouter, HTTPException, Response
from fastapi.responses import StreamingResponse

from .api_deps import RobotId, Services, ServicesDep, errors, without_paths
from .api_models import ResetRequest
from .fleet_models import FleetRobotList, FleetRobotSummary, OrphanedRobot
from .manager import recording_files
from .mcap_snapshot import SnapshotError, SnapshotStream, finished_file_stream
from .messages import MapEstimate, PoseEstimate, SessionState, SessionStatus, Trajectory
from .recorder import RecorderError, RecorderTimeout
from .session import RobotSession

__all__ = ["robot_routes", "latest_recording", "recording_stream", "recording_to", "session_or_404"]

RESET_TIMEOUT_S = 5.0
SNAPSHOT_TIMEOUT_S = 10.0


OWNER_HEADER = "X-Sofastslam-Owner"


def session_or_404(services: Services, robot_id: str) -> RobotSession:
    s = services.live.manager.get(robot_id)
    if s is None:
        known = services.live.manager.robot_ids()
        fleet = getattr(services.live, "fleet", None)
        owner = None if fleet is None else fleet.owner(robot_id)
        if owner is not None and hasattr(fleet, "supervisor"):  # the parent of shards (docs/fleet.md "Shards")
            raise HTTPException(404, f"robot {robot_id!r} runs on shard {owner!r} of this service; this route acts "
                                     "on the parent's own sessions only (not forwarded to shards in this version)")
        if owner is not None:
            raise HTTPException(404, f"robot {robot_id!r} runs on fleet instance {owner!r}, not here; ask that instance")
        raise HTTPException(404, f"robot {robot_id!r} is unknown; known robots: {known}")
    return s


def _remote(services: Services, robot_id: str, response: Response, status_only: bool = False) -> Any:
    """The robot's SessionState (or SessionStatus) from its fleet owner over Zenoh; 404 when no instance
    answers (unknown, orphaned), naming what is known."""
    fleet = getattr(services.live, "fleet", None)
    if fleet is None:
        session_or_404(services, robot_id)  # raises
    owner = fleet.owner(robot_id)
    got = fleet.remote_status(robot_id) if status_only else fleet.remote_state(robot_id)
    if got is None:
        if fleet.view is not None and fleet.view.is_orphaned(robot_id):
            last = fleet.view.orphaned().get(robot_id, ("?", 0.0))[0]
            raise HTTPException(404, f"robot {robot_id!r} is orphaned: its instance {last!r} is gone and no instance "
                                     "has taken it over yet (at its next config message)")
        known = sorted(set(services.live.manager.robot_ids()) | set(fleet.view.owned() if fleet.view else {}))
        raise HTTPException(404, f"robot {robot_id!r} is unknown to the fleet; known robots: {known}")
    response.headers[OWNER_HEADER] = owner or "unknown"
    return got


def _state(services: Services, robot_id: str, response: Response) -> tuple[RobotSession | None, SessionState | None]:
    s = services.live.manager.get(robot_id)
    if s is not None:
        return s, None
    return None, _remote(services, robot_id, response)


def latest_recording(services: Services, robot_id: str) -> Path | None:
    """The newest recording file of ``robot_id`` under ``<data_dir>/recordings`` (``<robot>-<UTC time>.mcap``)."""
    files = recording_files(Path(services.config.data_dir) / "recordings", robot_id)
    return files[-1] if files else None


def recording_stream(services: Services, robot_id: str) -> SnapshotStream:
    """A finished MCAP of the robot's recording as blocks of bytes (``.size`` is the total): its live
    session's recording so far, else its newest file (recovered up to its last complete chunk when a
    killed writer left it unfinished). Raises HTTPException 404 / 503."""
    s = services.live.manager.get(robot_id)
    if s is not None:
        if s.recording_path is None:
            raise HTTPException(404, f"robot {robot_id!r} is not being recorded (recording is off)")
        try:
            return s.recording_stream(timeout=SNAPSHOT_TIMEOUT_S)
        except FileNotFoundError:
            raise HTTPException(404, f"robot {robot_id!r} is not being recorded (recording is off)") from None
        except RecorderTimeout:
            raise HTTPException(
                503, f"robot {robot_id!r}: the recorder did not produce a snapshot within {SNAPSHOT_TIMEOUT_S:g} s"
            ) from None
        except RecorderError as exc:
            raise HTTPException(
                503, f"robot {robot_id!r}: the recorder is unavailable ({without_paths(str(exc))}); retry shortly"
            ) from None
    found = latest_recording(services, robot_id)
    if found is None:
        known = services.live.manager.robot_ids()
        raise HTTPException(404, f"robot {robot_id!r} has no session and no recording; live robots: {known}")
    try:
        return finished_file_stream(found)
    except FileNotFoundError:  # pruned in between
        raise HTTPException(404, f"robot {robot_id!r}: its newest recording was just deleted; retry") from None
    except SnapshotError as exc:
        raise HTTPException(
            503, f"robot {robot_id!r}: its newest recording cannot be read back ({without_paths(str(exc))})"
        ) from None


def recording_to(services: Services, robot_id: str, dest: Path) -> None:
    """Write a finished copy of the robot's recording (as :func:`recording_stream`) to ``dest``."""
    stream = recording_stream(services, robot_id)
    try:
        with open(dest, "wb") as out:
            for block in stream:
                out.write(block)
    except BaseException:
        stream.close()
        dest.unlink(missing_ok=True)
        raise


def _blocks(stream: SnapshotStream) -> Iterator[bytes]:
    try:
        yield from stream
    finally:
        stream.close()  # also when the client goes away mid-download


def _summary(st: SessionStatus, owner: str | None = None, local: bool = True) -> FleetRobotSummary:
    base = f"/v1/robots/{st.robot_id}"
    return FleetRobotSummary(
        owner=owner,
        local=local,
        id=st.robot_id,
        state=st.state,
        estimator=st.estimator,
        default_config=st.default_config,
        controls_processed=st.controls_processed,
        observations_processed=st.observations_processed,
        last_processed_stamp_ns=st.last_processed_stamp_ns,
        closed=st.closed,
        links={k: f"{base}/{k}" for k in ("pose", "map", "trajectory", "status", "recording")},
    )


def robot_routes(auth: Any) -> APIRouter:
    """The ``/v1/robots`` router; ``auth`` guards the mutating route (reset)."""
    r = APIRouter(prefix="/v1/robots", tags=["robots"])
    unknown = errors(404, 422, e404="no live session of this robot", e422="the robot id does not match the pattern")

    @r.get("", response_model=FleetRobotList, summary="Robots with a session (in a fleet: every instance's)")
    def list_robots(services: ServicesDep) -> FleetRobotList:
        fleet = getattr(services.live, "fleet", None)
        me = None if fleet is None else fleet.instance
        local = [_summary(s.status(), me) for s in services.live.manager.sessions()]
        if fleet is None or fleet.view is None:
            return FleetRobotList(robots=local)
        here = {x.id for x in local}
        owned = fleet.view.owned()
        remote = [_summary(st, owned.get(rid), local=False)
                  for rid, st in sorted(fleet.fleet_statuses().items()) if rid not in here]
        orphaned = [OrphanedRobot(id=rid, last_owner=last, since_unix_s=t)
                    for rid, (last, t) in fleet.view.orphaned().items() if rid not in here]
        return FleetRobotList(robots=sorted(local + remote, key=lambda x: x.id), instance=me, orphaned=orphaned,
                              instances=fleet.view.members())

    @r.get(
        "/{robot_id}/pose",
        response_model=PoseEstimate,
        summary="Latest pose estimate",
        responses=errors(404, 422, e404="no live session of this robot, or no input processed yet"),
    )
    def pose(robot_id: RobotId, services: ServicesDep, response: Response) -> PoseEstimate:
        s, state = _state(services, robot_id, response)
        p = s.pose() if s is not None else state.pose  # type: ignore[union-attr]
        if p is None:
            raise HTTPException(404, f"robot {robot_id!r} has no pose estimate yet (no input processed)")
        return p

    @r.get("/{robot_id}/map", response_model=MapEstimate, summary="Map and full pose estimate", responses=unknown)
    def map_(robot_id: RobotId, services: ServicesDep, response: Response) -> MapEstimate:
        s, state = _state(services, robot_id, response)
        if s is not None:
            return s.map()
        if state is None or state.map is None:  # type: ignore[union-attr]
            raise HTTPException(404, f"robot {robot_id!r}: its owner sent no map")
        return state.map

    @r.get(
        "/{robot_id}/trajectory",
        response_model=Trajectory,
        summary="Smoothed path and causal mean trajectory",
        responses=unknown,
    )
    def trajectory(robot_id: RobotId, services: ServicesDep, response: Response) -> Trajectory:
        s = services.live.manager.get(robot_id)
        fleet = getattr(services.live, "fleet", None)
        if s is not None or fleet is None:
            return session_or_404(services, robot_id).trajectory()
        t = fleet.remote_trajectory(robot_id)
        if t is None:
            _remote(services, robot_id, response, status_only=True)  # raises the 404 naming why
            raise HTTPException(404, f"robot {robot_id!r}: its owner did not answer with a trajectory")
        response.headers[OWNER_HEADER] = fleet.owner(robot_id) or "unknown"
        return t

    @r.get("/{robot_id}/status", response_model=SessionStatus, summary="Tracking state and counters", responses=unknown)
    def status(robot_id: RobotId, services: ServicesDep, response: Response) -> SessionStatus:
        s = services.live.manager.get(robot_id)
        if s is not None:
            return s.status()
        return _remote(services, robot_id, response, status_only=True)

    @r.post(
        "/{robot_id}/reset",
        response_model=SessionStatus,
        dependencies=[auth],
        summary="Reset the estimate (optionally to an initial pose)",
        responses=errors(
            400, 401, 404, 422, 503,
            e422="the robot id or the pose is invalid (not finite, beyond the coordinate bounds)",
            e503="the session did not apply the reset in time",
        ),
    )
    def reset(robot_id: RobotId, services: ServicesDep, body: ResetRequest | None = None) -> SessionStatus:
        s = session_or_404(services, robot_id)
        try:
            s.reset(None if body is None else (body.x, body.y, body.theta), timeout=RESET_TIMEOUT_S)
        except TimeoutError:
            raise HTTPException(
                503, f"robot {robot_id!r}: the session did not apply the reset within {RESET_TIMEOUT_S:g} s"
            ) from None
        except ValueError as exc:
            raise HTTPException(422, f"robot {robot_id!r}: reset refused: {exc}") from None
        return s.status()

    @r.get(
        "/{robot_id}/recording",
        response_class=StreamingResponse,
        summary="Download the session's MCAP recording (a finished snapshot while live), streamed",
        responses={
            200: {"content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}},
            **errors(
                404, 422, 503,
                e404="the robot has neither a session nor a recording, or recording is off",
                e503="the recorder did not produce a snapshot in time, is down, or the file cannot be read back",
            ),
        },
    )
    def recording(robot_id: RobotId, services: ServicesDep) -> StreamingResponse:
        """The live session's recording so far, or the robot's newest recording once it has no session. The
        first bytes go out at once (the flushed prefix of the file verbatim, then the summary): no copy first."""
        stream = recording_stream(services, robot_id)
        return StreamingResponse(
            _blocks(stream),
            media_type="application/octet-stream",
            headers={
                "Content-Length": str(stream.size),
                "Content-Disposition": f'attachment; filename="{robot_id}.mcap"',
            },
        )

    return r
