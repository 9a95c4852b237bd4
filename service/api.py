"""The REST API (FastAPI), versioned under ``/v1``; OpenAPI docs at ``/docs``.

:func:`create_app` builds the application from a :class:`ServiceConfig`. Its lifespan owns
every resource: the job store and runner (scoring in ``spawn`` worker processes), the live
side (:class:`service.ingest.LiveService`: the Zenoh peer, the per-robot sessions and their
recorders), and any ``extras`` (e.g. the ``--demo`` robot) entered last and closed first.
Shutdown (uvicorn re-raises SIGTERM after it, so nothing after ``server.run()`` runs)
closes them in reverse order: extras, Zenoh and recordings, the worker pool, the store.

Routes: ``GET /healthz``; robots: ``GET /v1/robots``, ``/v1/robots/{id}/pose|map|trajectory|status``,
``POST /v1/robots/{id}/reset``, ``GET /v1/robots/{id}/recording``; evaluations:
``POST /v1/evaluations`` (raw MCAP body), ``POST /v1/evaluations/from-recording/{robot}``,
``GET /v1/evaluations``, ``GET /v1/evaluations/{job}``, ``.../report.json``, ``.../plots/{name}``,
``.../events`` (Server-Sent Events), ``DELETE /v1/evaluations/{job}``.

With a token every mutating route (POST, DELETE) needs ``Authorization: Bearer <token>``.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import shutil
import time
import uuid
from collections.abc import AsyncIterator, Callable, Sequence
from contextlib import AbstractContextManager, ExitStack, asynccontextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Path as PathParam, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.sse import EventSourceResponse, ServerSentEvent
from starlette.background import BackgroundTask

from .ingest import LiveService
from .api_models import (
    Evaluation,
    EvaluationLinks,
    EvaluationList,
    EvaluationOptions,
    Health,
    InputSummary,
    ResetRequest,
    RobotList,
    RobotSummary,
)
from .jobs import DEFAULT_SCORE_FN, PLOT_NAME, JobRunner, JobsConfig
from .messages import MapEstimate, PoseEstimate, SessionStatus, Trajectory, software_version
from .manager import recording_files
from .options import SessionOptions
from .session import RobotSession
from .storage import Job, JobStore
from .uploads import LogCheck, UploadRejected, UploadTooLarge, check_log, receive_body
from .zenoh_config import DEFAULT_ENDPOINT, make_config  # LiveService logs exposure warnings

__all__ = ["ServiceConfig", "Services", "create_app", "Evaluation", "EvaluationOptions", "RobotSummary"]

log = logging.getLogger(__name__)

ROBOT_ID = r"^[A-Za-z0-9_\-]{1,64}$"
JOB_ID = r"^[0-9a-f]{32}$"
SSE_POLL_S = 0.25


@dataclass(frozen=True)
class ServiceConfig:
    """Everything ``sofastslam serve`` is configured with (flags and environment variables)."""

    data_dir: Path = Path("sofastslam-data")
    http_host: str = "127.0.0.1"
    http_port: int = 8000
    token: str | None = None
    max_jobs: int = 1
    max_upload_bytes: int = 256 * 1024 * 1024
    max_record_bytes: int = 64 * 1024 * 1024
    max_decompressed_bytes: int = 2 * 1024**3
    zenoh_listen: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    zenoh_connect: tuple[str, ...] = ()
    zenoh_config_file: Path | None = None
    zenoh_overrides: tuple[str, ...] = ()
    score_fn: str = DEFAULT_SCORE_FN
    session_options: SessionOptions = field(default_factory=SessionOptions)

    def __post_init__(self) -> None:
        if self.max_upload_bytes < 1:
            raise ValueError(f"max_upload_bytes: expected a positive size, got {self.max_upload_bytes}")
        if self.token is not None and not self.token.strip():
            raise ValueError("token: expected a non-empty string (or no token)")


@dataclass
class Services:
    """The resources the lifespan opened (``app.state.services``)."""

    config: ServiceConfig
    store: JobStore
    runner: JobRunner
    live: LiveService
    upload_dir: Path
    tmp_dir: Path
    started: float = field(default_factory=time.time)
    shutting_down: Callable[[], bool] = lambda: False  # set by the server (app.state.shutting_down)


def _ts(t: float | None) -> datetime | None:
    return None if t is None else datetime.fromtimestamp(t, tz=timezone.utc)


def evaluation_view(job: Job, check: LogCheck | None = None) -> Evaluation:
    base = f"/v1/evaluations/{job.id}"
    done = job.status == "succeeded"
    return Evaluation(
        id=job.id,
        status=job.status,  # type: ignore[arg-type]
        progress=job.progress,
        message=job.message,
        error=job.error,
        options=job.options,
        source=job.source,
        created_at=_ts(job.created_at),  # type: ignore[arg-type]
        started_at=_ts(job.started_at),
        finished_at=_ts(job.finished_at),
        attempts=job.attempts,
        cancel_requested=job.cancel_requested,
        links=EvaluationLinks(
            self=base,
            events=f"{base}/events",
            report=f"{base}/report.json" if done else None,
            plots={n: f"{base}/plots/{n}" for n in job.plots} if done else {},
        ),
        input=None if check is None else InputSummary(**check.__dict__),
    )


# ---------------------------------------------------------------------------------------
# dependencies
# ---------------------------------------------------------------------------------------
def get_services(request: Request) -> Services:
    return request.app.state.services


ServicesDep = Annotated[Services, Depends(get_services)]
RobotId = Annotated[str, PathParam(pattern=ROBOT_ID, description="robot id")]
JobId = Annotated[str, PathParam(pattern=JOB_ID, description="evaluation job id")]
_bearer = HTTPBearer(auto_error=False, description="the token given to `sofastslam serve --token`")


def _require_token(token: str | None) -> Callable[..., None]:
    def require_token(creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> None:
        if token is None:
            return
        if creds is None or not hmac.compare_digest(creds.credentials.encode(), token.encode()):
            raise HTTPException(
                status_code=401,
                detail="expected 'Authorization: Bearer <token>' with the token the service was started with",
                headers={"WWW-Authenticate": "Bearer"},
            )

    return require_token


def _session(services: Services, robot_id: str) -> RobotSession:
    s = services.live.manager.get(robot_id)
    if s is None:
        known = services.live.manager.robot_ids()
        raise HTTPException(404, f"robot {robot_id!r} is unknown; known robots: {known}")
    return s


def _job(services: Services, job_id: str) -> Job:
    job = services.store.get(job_id)
    if job is None:
        raise HTTPException(404, f"evaluation {job_id} does not exist")
    return job


def existing_job(job_id: JobId, services: ServicesDep) -> Job:
    return _job(services, job_id)


JobDep = Annotated[Job, Depends(existing_job)]


# ---------------------------------------------------------------------------------------
# routes
# ---------------------------------------------------------------------------------------
_RAW_BODY = {
    "requestBody": {
        "required": True,
        "description": "the MCAP log, as raw bytes",
        "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
    }
}


def _robot_routes(auth: Any) -> APIRouter:
    r = APIRouter(prefix="/v1/robots", tags=["robots"])

    @r.get("", response_model=RobotList, summary="Robots with a session")
    def list_robots(services: ServicesDep) -> RobotList:
        out = []
        for s in services.live.manager.sessions():
            st = s.status()
            base = f"/v1/robots/{st.robot_id}"
            out.append(
                RobotSummary(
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
            )
        return RobotList(robots=out)

    @r.get("/{robot_id}/pose", response_model=PoseEstimate, summary="Latest pose estimate")
    def pose(robot_id: RobotId, services: ServicesDep) -> PoseEstimate:
        p = _session(services, robot_id).pose()
        if p is None:
            raise HTTPException(404, f"robot {robot_id!r} has no pose estimate yet (no input processed)")
        return p

    @r.get("/{robot_id}/map", response_model=MapEstimate, summary="Map and full pose estimate")
    def map_(robot_id: RobotId, services: ServicesDep) -> MapEstimate:
        return _session(services, robot_id).map()

    @r.get("/{robot_id}/trajectory", response_model=Trajectory, summary="Smoothed path and causal mean trajectory")
    def trajectory(robot_id: RobotId, services: ServicesDep) -> Trajectory:
        return _session(services, robot_id).trajectory()

    @r.get("/{robot_id}/status", response_model=SessionStatus, summary="Tracking state and counters")
    def status(robot_id: RobotId, services: ServicesDep) -> SessionStatus:
        return _session(services, robot_id).status()

    @r.post(
        "/{robot_id}/reset",
        response_model=SessionStatus,
        dependencies=[auth],
        summary="Reset the estimate (optionally to an initial pose)",
    )
    def reset(robot_id: RobotId, services: ServicesDep, body: ResetRequest | None = None) -> SessionStatus:
        s = _session(services, robot_id)
        try:
            s.reset(None if body is None else (body.x, body.y, body.theta), timeout=5.0)
        except TimeoutError:
            raise HTTPException(503, f"robot {robot_id!r}: the session did not apply the reset within 5 s") from None
        return s.status()

    @r.get(
        "/{robot_id}/recording",
        response_class=FileResponse,
        summary="Download the session's MCAP recording (a finished snapshot while live)",
        responses={200: {"content": {"application/octet-stream": {}}}},
    )
    def recording(robot_id: RobotId, services: ServicesDep) -> FileResponse:
        """The live session's recording, or the robot's newest finished recording once it has no session."""
        dest = services.tmp_dir / f"{robot_id}-{uuid.uuid4().hex}.mcap"
        _recording_to(services, robot_id, dest)
        return FileResponse(
            dest,
            media_type="application/octet-stream",
            filename=f"{robot_id}.mcap",
            background=BackgroundTask(dest.unlink, missing_ok=True),
        )

    return r


def _snapshot(s: RobotSession, dest: Path) -> None:
    if s.recording_path is None:
        raise HTTPException(404, f"robot {s.robot_id!r} is not being recorded (recording is off)")
    try:
        s.recording_snapshot(dest, timeout=10.0)
    except TimeoutError:
        dest.unlink(missing_ok=True)
        raise HTTPException(503, f"robot {s.robot_id!r}: the recorder did not produce a snapshot within 10 s") from None
    except BaseException:
        dest.unlink(missing_ok=True)
        raise


def latest_recording(services: Services, robot_id: str) -> Path | None:
    """The newest recording file of ``robot_id`` under ``<data_dir>/recordings`` (``<robot>-<UTC time>.mcap``)."""
    files = recording_files(Path(services.config.data_dir) / "recordings", robot_id)
    return files[-1] if files else None


def _recording_to(services: Services, robot_id: str, dest: Path) -> None:
    """Write a finished copy of the robot's recording to ``dest``: its live session's, else its newest file."""
    s = services.live.manager.get(robot_id)
    if s is not None:
        _snapshot(s, dest)
        return
    found = latest_recording(services, robot_id)
    if found is None:
        known = services.live.manager.robot_ids()
        raise HTTPException(404, f"robot {robot_id!r} has no session and no recording; live robots: {known}")
    shutil.copyfile(found, dest)


def _evaluation_routes(auth: Any) -> APIRouter:
    r = APIRouter(prefix="/v1/evaluations", tags=["evaluations"])

    def accept(services: Services, path: Path, options: EvaluationOptions, source: str, response: Response) -> Evaluation:
        cfg = services.config
        check = check_log(
            path,
            max_record_bytes=cfg.max_record_bytes,
            max_decompressed_bytes=cfg.max_decompressed_bytes,
            label=source,
        )
        resolved = options.resolved(check.estimator, check.particles, check.seed)
        job = services.runner.submit(path, resolved, source)
        response.headers["Location"] = f"/v1/evaluations/{job.id}"
        return evaluation_view(job, check)

    @r.post(
        "",
        status_code=202,
        response_model=Evaluation,
        dependencies=[auth],
        openapi_extra=_RAW_BODY,
        summary="Upload an MCAP log (raw body) and queue its evaluation",
        responses={
            413: {"description": "the body is larger than --max-upload-mb"},
            415: {"description": "the body is not application/octet-stream"},
            422: {"description": "the body is not a valid sofastslam log (the reason is in 'detail')"},
        },
    )
    async def create(
        request: Request, response: Response, options: Annotated[EvaluationOptions, Query()], services: ServicesDep
    ) -> Evaluation:
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype != "application/octet-stream":
            raise HTTPException(
                415,
                f"expected the MCAP log as a raw body with Content-Type application/octet-stream, got {ctype or 'none'}",
            )
        tmp = services.upload_dir / f"{uuid.uuid4().hex}.part"
        try:
            await receive_body(request, tmp, services.config.max_upload_bytes)
            return await run_in_threadpool(accept, services, tmp, options, "upload", response)
        except UploadTooLarge as exc:
            raise HTTPException(413, str(exc)) from None
        except UploadRejected as exc:
            raise HTTPException(422, str(exc)) from None
        finally:
            tmp.unlink(missing_ok=True)  # accepted uploads were moved into the job folder

    @r.post(
        "/from-recording/{robot_id}",
        status_code=202,
        response_model=Evaluation,
        dependencies=[auth],
        summary="Queue the evaluation of a robot session's recording (live or finished)",
    )
    def from_recording(
        robot_id: RobotId, response: Response, options: Annotated[EvaluationOptions, Query()], services: ServicesDep
    ) -> Evaluation:
        tmp = services.upload_dir / f"{uuid.uuid4().hex}.part"
        try:
            _recording_to(services, robot_id, tmp)
            return accept(services, tmp, options, f"recording:{robot_id}", response)
        except UploadRejected as exc:
            raise HTTPException(422, str(exc)) from None
        finally:
            tmp.unlink(missing_ok=True)

    @r.get("", response_model=EvaluationList, summary="Evaluations, newest first")
    def list_(
        services: ServicesDep,
        status: Annotated[Literal["queued", "running", "succeeded", "failed", "cancelled"] | None, Query()] = None,
        limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    ) -> EvaluationList:
        return EvaluationList(evaluations=[evaluation_view(j) for j in services.store.list(status=status, limit=limit)])

    @r.get("/{job_id}", response_model=Evaluation, summary="Status, progress, error and result links")
    def get(job: JobDep) -> Evaluation:
        return evaluation_view(job)

    @r.get("/{job_id}/report.json", response_class=FileResponse, summary="The scoring report")
    def report(job: JobDep) -> FileResponse:
        if job.status != "succeeded" or job.report_path is None:
            raise HTTPException(404, f"evaluation {job.id} has no report: it is {job.status}")
        return FileResponse(job.report_path, media_type="application/json")

    @r.get("/{job_id}/plots/{name}", response_class=FileResponse, summary="One plot of the report")
    def plot(job: JobDep, name: Annotated[str, PathParam(pattern=PLOT_NAME.pattern)], services: ServicesDep) -> FileResponse:
        if job.status != "succeeded" or name not in job.plots:
            raise HTTPException(404, f"evaluation {job.id} has no plot {name!r}; plots: {job.plots}")
        return FileResponse(services.runner.job_dir(job.id) / "plots" / name)

    @r.get("/{job_id}/events", response_class=EventSourceResponse, summary="Progress as Server-Sent Events")
    async def events(job: JobDep, request: Request, services: ServicesDep) -> AsyncIterator[ServerSentEvent]:
        """One ``progress`` event per change; the last event is named after the final status."""
        last: tuple[str, float, str] | None = None
        n = 0
        current: Job | None = job
        while current is not None:
            key = (current.status, current.progress, current.message)
            if key != last:
                last = key
                n += 1
                kind = current.status if current.terminal else "progress"
                yield ServerSentEvent(data=evaluation_view(current), event=kind, id=str(n))
            if current.terminal or await request.is_disconnected() or services.shutting_down():
                return
            await asyncio.sleep(SSE_POLL_S)
            current = services.store.get(job.id)

    @r.delete(
        "/{job_id}",
        response_model=Evaluation,
        dependencies=[auth],
        summary="Cancel a queued or running evaluation",
        responses={202: {"description": "cancellation requested; the job stops shortly"}, 409: {"description": "already finished"}},
    )
    def cancel(job: JobDep, response: Response, services: ServicesDep) -> Evaluation:
        if job.terminal:
            raise HTTPException(409, f"evaluation {job.id} already {job.status}; only queued or running ones can be cancelled")
        after = services.runner.cancel(job.id) or job
        if not after.terminal:
            response.status_code = 202
        return evaluation_view(after)

    return r


# ---------------------------------------------------------------------------------------
# the app
# ---------------------------------------------------------------------------------------
Extra = Callable[[Services], AbstractContextManager[Any]]


def create_app(config: ServiceConfig, *, extras: Sequence[Extra] = ()) -> FastAPI:
    """The FastAPI application; resources open in its lifespan (use ``with TestClient(app)``)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        data_dir = Path(config.data_dir)
        upload_dir = data_dir / "uploads"
        tmp_dir = data_dir / "run" / "tmp"
        for d in (upload_dir, tmp_dir):
            shutil.rmtree(d, ignore_errors=True)  # leftovers of a killed process
            d.mkdir(parents=True, exist_ok=True)
        with ExitStack() as stack:
            store = JobStore(data_dir / "jobs.sqlite3")
            stack.callback(store.close)
            runner = JobRunner(store, JobsConfig(data_dir=data_dir, max_jobs=config.max_jobs, score_fn=config.score_fn))
            runner.start()
            stack.callback(runner.close)
            zcfg = make_config(
                listen=config.zenoh_listen,
                connect=config.zenoh_connect,
                config_file=config.zenoh_config_file,
                overrides=config.zenoh_overrides,
            )
            live = stack.enter_context(LiveService(zcfg, data_dir, options=config.session_options))
            services = Services(
                config=config,
                store=store,
                runner=runner,
                live=live,
                upload_dir=upload_dir,
                tmp_dir=tmp_dir,
                shutting_down=getattr(app.state, "shutting_down", lambda: False),
            )
            for extra in extras:
                stack.enter_context(extra(services))
            app.state.services = services
            log.info(
                "sofastslam service up: data dir %s, zenoh listen %s, %d job worker(s)",
                data_dir,
                list(config.zenoh_listen),
                config.max_jobs,
            )
            yield
            log.info("sofastslam service shutting down")
        log.info("sofastslam service stopped")

    app = FastAPI(
        title="sofastslam",
        version=software_version(),
        summary="SOFastSLAM online over Zenoh, MCAP recordings, and GTSAM-cross-checked evaluations",
        lifespan=lifespan,
    )
    auth = Depends(_require_token(config.token))
    app.include_router(_robot_routes(auth))
    app.include_router(_evaluation_routes(auth))

    @app.get("/healthz", response_model=Health, tags=["service"], summary="Liveness and a few counters")
    def healthz(services: ServicesDep) -> Health:
        return Health(
            version=software_version(),
            uptime_s=time.time() - services.started,
            robots=len(services.live.manager.robot_ids()),
            jobs_queued=len(services.store.list(status="queued", limit=10_000)),
            jobs_running=len(services.runner.running_ids),
        )

    return app
