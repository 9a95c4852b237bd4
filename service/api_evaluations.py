"""The evaluation routes of the REST API (``/v1/evaluations``): upload a log or evaluate a robot's
recording, follow the job (JSON or Server-Sent Events), fetch its report and plots, cancel it, delete it once finished.

Jobs run in spawned worker processes (:mod:`service.jobs`); uploads are checked by
:func:`service.uploads.check_log` before a job is queued. See docs/design.md, "Service: REST API
and evaluation jobs".
"""

from __future__ import annotations

import asyncio
import uuid
from collections.abc import AsyncIterator
from datetime import datetime, timezone
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, HTTPException, Path as PathParam, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse
from fastapi.sse import EventSourceResponse, ServerSentEvent

from .api_deps import JobId, RobotId, Services, ServicesDep, errors
from .api_models import Evaluation, EvaluationLinks, EvaluationList, EvaluationOptions, InputSummary
from .api_robots import recording_to
from .jobs import PLOT_NAME
from .storage import Job
from .uploads import BagForm, LogCheck, UploadRejected, UploadTooLarge, check_log, convert_if_bag, read_form, receive_body

__all__ = ["evaluation_routes", "evaluation_view"]

SSE_POLL_S = 0.25

_BAG_FIELDS = {
    name: {"type": "string", "description": f.description or name}
    for name, f in BagForm.model_fields.items()
}
_RAW_BODY = {
    "requestBody": {
        "required": True,
        "description": "the MCAP log or ROS 2 MCAP bag as raw bytes (a bag with the default topics), or a form "
        "with the file and a ROS 2 bag's topic mapping (docs/rosbag2.md)",
        "content": {
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {"file": {"type": "string", "format": "binary"}, **_BAG_FIELDS},
                }
            },
        },
    }
}
_FORMS = ("application/octet-stream", "multipart/form-data")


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


def existing_job(job_id: JobId, services: ServicesDep) -> Job:
    job = services.store.get(job_id)
    if job is None:
        raise HTTPException(404, f"evaluation {job_id} does not exist")
    return job


JobDep = Annotated[Job, Depends(existing_job)]


def _accept_upload(
    services: Services, path: Path, form: dict[str, str], options: EvaluationOptions, response: Response
) -> Evaluation:
    """Convert a ROS 2 bag to a log (docs/rosbag2.md), then accept the log."""
    cfg = services.config
    converted = path.with_name(path.name + ".log")
    try:
        log_path = convert_if_bag(
            path,
            converted,
            form,
            max_record_bytes=cfg.max_record_bytes,
            max_decompressed_bytes=cfg.max_decompressed_bytes,
        )
        return _accept(services, log_path, options, "upload" if log_path == path else "upload:rosbag2", response)
    finally:
        converted.unlink(missing_ok=True)


def _accept(services: Services, path: Path, options: EvaluationOptions, source: str, response: Response) -> Evaluation:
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


def evaluation_routes(auth: Any) -> APIRouter:
    """The ``/v1/evaluations`` router; ``auth`` guards the mutating routes (POST, DELETE)."""
    r = APIRouter(prefix="/v1/evaluations", tags=["evaluations"])
    no_job = errors(404, 422, e404="no evaluation with this id", e422="the id is not 32 hex digits")

    @r.post(
        "",
        status_code=202,
        response_model=Evaluation,
        dependencies=[auth],
        openapi_extra=_RAW_BODY,
        summary="Upload an MCAP log or a ROS 2 MCAP bag (raw body or form) and queue its evaluation",
        responses=errors(
            401, 413, 415, 422,
            e413="the body is larger than --max-upload-mb",
            e415="the body is neither application/octet-stream nor multipart/form-data",
            e422="a bad query option or form field, or the body is not a valid sofastslam log or ROS 2 bag with the "
            "mapped topics (the reason is in 'detail')",
        ),
    )
    async def create(
        request: Request, response: Response, options: Annotated[EvaluationOptions, Query()], services: ServicesDep
    ) -> Evaluation:
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype not in _FORMS:
            raise HTTPException(
                415,
                "expected the MCAP log as a raw body with Content-Type application/octet-stream, or a "
                f"multipart/form-data form with a 'file' part, got {ctype or 'none'}",
            )
        tmp = services.upload_dir / f"{uuid.uuid4().hex}.part"
        part = tmp.with_name(tmp.name + ".file")
        try:
            await receive_body(request, tmp, services.config.max_upload_bytes)
            form: dict[str, str] = {}
            path = tmp
            if ctype == "multipart/form-data":
                form = await read_form(request.headers, tmp, part)
                tmp.unlink()
                path = part
                from .rosbag2_upload import ROS2_PROFILE, mcap_profile  # rosbags only when a form comes

                if mcap_profile(part, services.config.max_record_bytes) != ROS2_PROFILE:
                    raise HTTPException(
                        415,
                        "a multipart form is for a ROS 2 MCAP bag and its topic mapping (docs/rosbag2.md); expected a "
                        "sofastslam log as a raw body with Content-Type application/octet-stream",
                    )
            return await run_in_threadpool(_accept_upload, services, path, form, options, response)
        except UploadTooLarge as exc:
            raise HTTPException(413, str(exc)) from None
        except UploadRejected as exc:
            raise HTTPException(422, str(exc)) from None
        finally:
            tmp.unlink(missing_ok=True)  # accepted uploads were moved into the job folder
            part.unlink(missing_ok=True)

    @r.post(
        "/from-recording/{robot_id}",
        status_code=202,
        response_model=Evaluation,
        dependencies=[auth],
        summary="Queue the evaluation of a robot session's recording (live or finished)",
        responses=errors(
            401, 404, 422, 503,
            e404="the robot has neither a session nor a recording, or recording is off",
            e422="a bad robot id or query option, or the recording is not a valid log (the reason is in 'detail')",
            e503="the recorder did not produce a snapshot in time (or is down)",
        ),
    )
    def from_recording(
        robot_id: RobotId, response: Response, options: Annotated[EvaluationOptions, Query()], services: ServicesDep
    ) -> Evaluation:
        tmp = services.upload_dir / f"{uuid.uuid4().hex}.part"
        try:
            recording_to(services, robot_id, tmp)
            return _accept(services, tmp, options, f"recording:{robot_id}", response)
        except UploadRejected as exc:
            raise HTTPException(422, str(exc)) from None
        finally:
            tmp.unlink(missing_ok=True)

    @r.get("", response_model=EvaluationList, summary="Evaluations, newest first", responses=errors(422))
    def list_(
        services: ServicesDep,
        status: Annotated[Literal["queued", "running", "succeeded", "failed", "cancelled"] | None, Query()] = None,
        limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    ) -> EvaluationList:
        return EvaluationList(evaluations=[evaluation_view(j) for j in services.store.list(status=status, limit=limit)])

    @r.get("/{job_id}", response_model=Evaluation, summary="Status, progress, error and result links", responses=no_job)
    def get(job: JobDep) -> Evaluation:
        return evaluation_view(job)

    @r.get(
        "/{job_id}/report.json",
        response_class=FileResponse,
        summary="The scoring report",
        responses={
            200: {"content": {"application/json": {"schema": {"type": "object"}}}},
            **errors(404, 422, e404="no evaluation with this id, or it has no report (not succeeded)"),
        },
    )
    def report(job: JobDep) -> FileResponse:
        if job.status != "succeeded" or job.report_path is None:
            raise HTTPException(404, f"evaluation {job.id} has no report: it is {job.status}")
        return FileResponse(job.report_path, media_type="application/json")

    @r.get(
        "/{job_id}/plots/{name}",
        response_class=FileResponse,
        summary="One plot of the report",
        responses={
            200: {"content": {"image/png": {}, "image/svg+xml": {}}},
            **errors(404, 422, e404="no evaluation with this id, or no such plot", e422="a bad id or plot name"),
        },
    )
    def plot(job: JobDep, name: Annotated[str, PathParam(pattern=PLOT_NAME.pattern)], services: ServicesDep) -> FileResponse:
        if job.status != "succeeded" or name not in job.plots:
            raise HTTPException(404, f"evaluation {job.id} has no plot {name!r}; plots: {job.plots}")
        return FileResponse(services.runner.job_dir(job.id) / "plots" / name)

    @r.get(
        "/{job_id}/events",
        response_class=EventSourceResponse,
        summary="Progress as Server-Sent Events",
        responses=errors(404, 422, by_reference=True, e404="no evaluation with this id", e422="the id is not 32 hex digits"),
    )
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
        summary="Delete a finished evaluation with its files, or cancel a queued or running one",
        responses={
            202: {"model": Evaluation, "description": "cancellation requested; the job stops shortly (DELETE it again then)"},
            **errors(401, 404, 409, 422, e404="no evaluation with this id", e409="the evaluation changed meanwhile; retry"),
        },
    )
    def delete(job: JobDep, response: Response, services: ServicesDep) -> Evaluation:
        """A finished job (succeeded, failed, cancelled) is removed with its input, report and plots: 200 with
        its last state, and it is 404 from then on. A queued job is cancelled at once (200, ``cancelled``; a
        second DELETE removes it); a running one is asked to stop (202)."""
        if job.terminal:
            gone = services.runner.delete(job.id)
            if gone is None:
                if services.store.get(job.id) is None:  # another DELETE removed it meanwhile
                    raise HTTPException(404, f"evaluation {job.id} does not exist")
                raise HTTPException(409, f"evaluation {job.id} changed while being deleted; retry")
            return evaluation_view(gone)
        after = services.runner.cancel(job.id) or job
        if not after.terminal:
            response.status_code = 202
        return evaluation_view(after)

    return r
