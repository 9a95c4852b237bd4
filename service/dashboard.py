"""The live dashboard: the page at ``/``, its assets under ``/static/``, and its push stream ``GET /v1/stream``.

Everything the page loads is in the package (``service/static/``: one HTML page, one script, one style
sheet; the map is plain SVG drawn by the script, no plotting library and no CDN). The page opens one
Server-Sent Events stream, ``/v1/stream``, which carries a ``robot`` event per robot whose frame changed
(counters, pose and its 2-sigma ellipse, landmarks and theirs, the track points appended since the last
event, truth and the RMSE against it: :class:`service.dashboard_feed.DashboardFeed`) and a ``gone`` event
when a robot's session ends; evaluation jobs use the REST routes (upload, ``/v1/evaluations/{id}/events``,
report and plots). See docs/dashboard.md.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from importlib import resources
from pathlib import Path

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import FileResponse
from fastapi.sse import EventSourceResponse, ServerSentEvent
from fastapi.staticfiles import StaticFiles

from .dashboard_feed import DashboardFeed

__all__ = ["STATIC_DIR", "mount_dashboard", "DashboardFeed"]

STATIC_DIR = Path(str(resources.files("service") / "static"))
#: seconds between keep-alive comments on an idle stream (proxies drop silent connections)
KEEPALIVE_S = 15.0


def _feed(request: Request) -> DashboardFeed:
    return request.app.state.dashboard


def _shutting_down(request: Request) -> bool:
    services = getattr(request.app.state, "services", None)
    return bool(services is not None and services.shutting_down())


def dashboard_routes() -> APIRouter:
    """``GET /`` (the page) and ``GET /v1/stream`` (its Server-Sent Events)."""
    r = APIRouter()

    @r.get("/", include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(STATIC_DIR / "dashboard.html", media_type="text/html")

    # not in the OpenAPI: an endless stream, which generic OpenAPI clients and fuzzers (schemathesis over
    # ASGI) would wait on for ever; documented in docs/dashboard.md
    @r.get("/v1/stream", response_class=EventSourceResponse, include_in_schema=False)
    async def stream(request: Request) -> AsyncIterator[ServerSentEvent]:
        """A ``robot`` event (JSON frame: ``id``, ``status`` counters, ``pose`` with its 2-sigma ``ellipse``,
        ``landmarks`` with theirs (``a``, ``b`` semi-axes in m, ``angle`` in rad), ``track`` and
        ``truth_track`` (``reset`` and the points appended since the last event), ``true_landmarks``,
        ``rmse_m`` against truth over ``rmse_epochs`` epochs, ``crosscheck``) whenever a robot changes, at
        most every sampling period (0.2 s); a ``gone`` event (``{"id": ...}``) when its session ends."""
        feed = _feed(request)
        seen: dict[str, tuple[int, int, int, int, int]] = {}
        idle = 0.0
        feed.attach()
        try:
            while not (await request.is_disconnected() or _shutting_down(request)):
                frames, gone = feed.frames_since(seen)
                for rid in gone:
                    yield ServerSentEvent(data={"id": rid}, event="gone")
                for f in frames:
                    yield ServerSentEvent(data=f, event="robot", id=f"{f['id']}:{f['version']}")
                if frames or gone:
                    idle = 0.0
                elif idle >= KEEPALIVE_S:
                    idle = 0.0
                    yield ServerSentEvent(comment="keep-alive")
                await asyncio.sleep(feed.period_s)  # no thread per client: the feed samples once for all of them
                idle += feed.period_s
        finally:
            feed.detach()

    return r


def mount_dashboard(app: FastAPI) -> None:
    """Add the page, its assets (``/static``) and the stream to ``app``; the lifespan sets
    ``app.state.dashboard`` to a :class:`DashboardFeed`."""
    app.include_router(dashboard_routes())
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="dashboard-static")
