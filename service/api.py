"""The REST API (FastAPI), versioned under ``/v1``; the live dashboard at ``/``; OpenAPI docs at
``/docs`` (Swagger UI) and ``/redoc``, both served from the package (no CDN).

:func:`create_app` builds the application from a :class:`ServiceConfig`. Its lifespan owns
every resource: the job store and runner (scoring in ``spawn`` worker processes), the live
side (:class:`service.ingest.LiveService`: the Zenoh peer, the per-robot sessions and their
recorders), and any ``extras`` (e.g. the ``--demo`` robot) entered last and closed first.
Shutdown (uvicorn re-raises SIGTERM after it, so nothing after ``server.run()`` runs)
closes them in reverse order: extras, Zenoh and recordings, the worker pool, the store.

Routes: service (here): ``GET /healthz``, ``GET /v1/ingest``; dashboard (:mod:`service.dashboard`):
``GET /`` with ``/static/...``, ``GET /v1/stream`` (Server-Sent Events of every robot); robots (:mod:`service.api_robots`):
``GET /v1/robots``, ``/v1/robots/{id}/pose|map|trajectory|status``, ``POST /v1/robots/{id}/reset``,
``GET /v1/robots/{id}/recording``; the live cross-check (:mod:`service.api_crosscheck`):
``GET`` and ``POST /v1/robots/{id}/crosscheck``; evaluations (:mod:`service.api_evaluations`):
``POST /v1/evaluations`` (raw MCAP body), ``POST /v1/evaluations/from-recording/{robot}``,
``GET /v1/evaluations``, ``GET /v1/evaluations/{job}``, ``.../report.json``, ``.../plots/{name}``,
``.../events`` (Server-Sent Events), ``DELETE /v1/evaluations/{job}`` (cancels a queued or running job,
deletes a finished one with its files). Every error answer is
``{"detail": ...}`` and documented in the OpenAPI (docs/design.md, "Service: REST API and evaluation jobs").

With a token every mutating route (POST, DELETE) needs ``Authorization: Bearer <token>``.
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import AsyncIterator, Callable, Sequence
from contextlib import AbstractContextManager, ExitStack, asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import Depends, FastAPI, Request
from fastapi.responses import JSONResponse
from fastapi_offline import FastAPIOffline

from .api_crosscheck import crosscheck_routes
from .api_deps import ServiceConfig, Services, ServicesDep, require_token, without_paths
from .api_evaluations import evaluation_routes
from .api_models import Evaluation, EvaluationOptions, Health, IngestStats, RecorderState, RobotSummary
from .api_robots import latest_recording, robot_routes
from .dashboard import DashboardFeed, mount_dashboard
from .ingest import LiveService
from .jobs import JobsConfig
from .jobs_backend import make_runner
from .messages import software_version
from .storage import JobStore
from .zenoh_config import make_config

__all__ = [
    "ServiceConfig",
    "Services",
    "Extra",
    "create_app",
    "latest_recording",
    "Evaluation",
    "EvaluationOptions",
    "RobotSummary",
]

log = logging.getLogger(__name__)

Extra = Callable[[Services], AbstractContextManager[Any]]


def ingest_stats(services: Services) -> IngestStats:
    """This process's ingest counters and accounting; in a sharded service (docs/fleet.md "Shards") the
    sum over the parent and every shard (:meth:`service.shards.ShardParent.ingest_totals`)."""
    totals = getattr(getattr(services.live, "fleet", None), "ingest_totals", None)
    if totals is not None:
        stats, accounting = totals()
        return IngestStats.from_stats(stats).model_copy(update={"accounting": accounting})
    out = IngestStats.from_stats(services.live.ingest.stats())
    return out.model_copy(update={"accounting": services.live.accounting()})


def _robot_count(services: Services) -> int:
    """Sessions here; for the parent of shards (docs/fleet.md "Shards") the robots its shards own."""
    n = len(services.live.manager.robot_ids())
    fleet = getattr(services.live, "fleet", None)
    if fleet is not None and hasattr(fleet, "supervisor") and fleet.view is not None:
        n += len(fleet.view.owned())
    return n


def health(services: Services) -> Health:
    """The service's health: ``unavailable``, with the reason, while the recorder's writer process is
    down (it is restarted and recording resumes); never waits for the writer or a session."""
    rh = services.live.manager.recorder_health()
    recorder = None if rh is None else RecorderState(
        alive=rh.alive,
        restarts=rh.restarts,
        skipped_items=rh.skipped_items,
        reason=None if rh.reason is None else without_paths(rh.reason),
    )
    detail = None
    if recorder is not None and not recorder.alive:
        detail = f"recorder: {recorder.reason or 'the writer process is down'} (restarts so far: {recorder.restarts})"
    return Health(
        status="ok" if detail is None else "unavailable",
        detail=detail,
        version=software_version(),
        uptime_s=time.time() - services.started,
        robots=_robot_count(services),
        jobs_queued=len(services.store.list(status="queued", limit=10_000)),
        jobs_running=len(services.runner.running_ids),
        recorder=recorder,
        ingest=ingest_stats(services),
    )


def uniform_tuples(node: Any) -> Any:
    """Rewrite, in place, every JSON Schema tuple whose items share one schema (``prefixItems: [A, A, A]``
    with ``minItems == maxItems == 3``, e.g. a pose ``(x, y, theta)``) as ``items: A``: the same
    constraint, and one that OpenAPI tools without JSON Schema 2020-12 ``prefixItems`` read (schemathesis
    4.32 turns ``prefixItems`` into a draft-4 ``items`` list and then fails to build a 2020-12 validator)."""
    if isinstance(node, dict):
        prefix = node.get("prefixItems")
        if (
            isinstance(prefix, list)
            and prefix
            and all(p == prefix[0] for p in prefix)
            and "items" not in node
            and node.get("minItems") == node.get("maxItems") == len(prefix)
        ):
            node["items"] = node.pop("prefixItems")[0]
        for value in node.values():
            uniform_tuples(value)
    elif isinstance(node, list):
        for value in node:
            uniform_tuples(value)
    return node


def create_app(config: ServiceConfig, *, extras: Sequence[Extra] = (), subscribe: bool = True) -> FastAPI:
    """The FastAPI application; resources open in its lifespan (use ``with TestClient(app)``).

    ``subscribe=False``: the live side's ingest hears no robot until an extra sets its gate (the parent
    of a sharded service, docs/fleet.md "Shards", whose robots run in its shard processes)."""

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
            jobs = JobsConfig(data_dir=data_dir, max_jobs=config.max_jobs, score_fn=config.score_fn,
                              backend=config.jobs_backend)
            runner = make_runner(store, jobs)  # worker processes, or Ray tasks (docs/ray.md)
            runner.start()
            stack.callback(runner.close)
            zcfg = make_config(
                listen=config.zenoh_listen,
                connect=config.zenoh_connect,
                config_file=config.zenoh_config_file,
                overrides=config.zenoh_overrides,
                security=config.zenoh_security,
                insecure=config.insecure_zenoh,
            )
            live = stack.enter_context(LiveService(zcfg, data_dir, options=config.session_options, subscribe=subscribe))
            app.state.dashboard = stack.enter_context(DashboardFeed(live.manager, live.zenoh))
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

    # FastAPIOffline: Swagger UI at /docs and ReDoc at /redoc load their scripts from the package
    # (fastapi-offline's copies under /static-offline-docs), never from a CDN
    app = FastAPIOffline(
        title="sofastslam",
        version=software_version(),
        summary="SOFastSLAM online over Zenoh, MCAP recordings, and GTSAM-cross-checked evaluations",
        lifespan=lifespan,
    )
    build_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = uniform_tuples(build_openapi())
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]

    @app.middleware("http")
    async def docs_images_local(request: Request, call_next: Any) -> Any:
        """ReDoc's page loads its logo from cdn.redoc.ly; on /docs and /redoc only local images are allowed."""
        response = await call_next(request)
        if request.url.path in ("/docs", "/redoc"):
            response.headers["Content-Security-Policy"] = "img-src 'self' data: blob:"
        return response

    auth = Depends(require_token(config.token))
    app.include_router(robot_routes(auth))
    app.include_router(crosscheck_routes(auth))
    app.include_router(evaluation_routes(auth))
    mount_dashboard(app)

    @app.get(
        "/healthz",
        response_model=Health,
        tags=["service"],
        summary="Liveness, the recorder's state and a few counters",
        responses={503: {"model": Health, "description": "a part the service needs is down (the reason is in 'detail')"}},
    )
    def healthz(services: ServicesDep) -> Any:
        h = health(services)
        if h.status != "ok":
            return JSONResponse(h.model_dump(mode="json"), status_code=503)
        return h

    @app.get(
        "/v1/ingest",
        response_model=IngestStats,
        tags=["service"],
        summary="Zenoh ingest counters of messages not attributed to a robot, by reason",
    )
    def ingest(services: ServicesDep) -> IngestStats:
        """Every message under ``sofastslam/robots/`` is counted here once: ``routed`` to a robot's session
        (then counted on its ``/v1/robots/{id}/status``), or by the reason it reached none (an unknown key,
        an invalid robot id, a rejected first message of a new robot, a limit) and configs applied or refused."""
        return ingest_stats(services)

    return app
