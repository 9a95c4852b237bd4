"""What the REST routers share: :class:`ServiceConfig`, :class:`Services`, request dependencies
(path parameters, the bearer-token guard) and the documented error answers.

The routers (:mod:`service.api_robots`, :mod:`service.api_evaluations`) and the app factory
(:mod:`service.api`) import from here, so no router imports the factory (docs/design.md,
"Service: REST API and evaluation jobs").
"""

from __future__ import annotations

import hmac
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Path as PathParam, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from .api_models import ErrorBody, ValidationErrorBody
from .ingest import LiveService
from .jobs import DEFAULT_SCORE_FN, JobRunner
from .jobs_backend import JobsBackend
from .messages import ROBOT_ID_PATTERN
from .options import SessionOptions
from .storage import JobStore
from .zenoh_config import DEFAULT_ENDPOINT
from .zenoh_security import ZenohSecurity

__all__ = [
    "ServiceConfig",
    "Services",
    "ServicesDep",
    "RobotId",
    "JobId",
    "ROBOT_ID",
    "JOB_ID",
    "get_services",
    "require_token",
    "errors",
    "without_paths",
]

#: the robot id of a REST path: service.messages.ROBOT_ID_PATTERN, anchored (pydantic's and JSON Schema's
#: patterns search, they do not fullmatch; pydantic's Rust regex ``$`` matches only at the very end)
ROBOT_ID = f"^{ROBOT_ID_PATTERN}$"
JOB_ID = r"^[0-9a-f]{32}$"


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
    #: Zenoh authentication, access control and TLS (docs/security.md); None: none of them
    zenoh_security: ZenohSecurity | None = None
    #: allow Zenoh to listen beyond loopback without authentication (``--insecure-zenoh``)
    insecure_zenoh: bool = False
    #: where evaluation jobs run: worker processes (default) or Ray tasks (``serve --jobs ray``; docs/ray.md)
    jobs_backend: JobsBackend = field(default_factory=JobsBackend)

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


def get_services(request: Request) -> Services:
    return request.app.state.services


ServicesDep = Annotated[Services, Depends(get_services)]
RobotId = Annotated[str, PathParam(pattern=ROBOT_ID, description="robot id: 1 to 64 of A-Z a-z 0-9 _ -")]
JobId = Annotated[str, PathParam(pattern=JOB_ID, description="evaluation job id (32 hex digits)")]
_bearer = HTTPBearer(auto_error=False, description="the token given to `sofastslam serve --token`")


def require_token(token: str | None) -> Callable[..., None]:
    """A dependency answering 401 unless the request carries ``Authorization: Bearer <token>`` (no-op without a token)."""

    def check(creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> None:
        if token is None:
            return
        if creds is None or not hmac.compare_digest(creds.credentials.encode(), token.encode()):
            raise HTTPException(
                status_code=401,
                detail="expected 'Authorization: Bearer <token>' with the token the service was started with",
                headers={"WWW-Authenticate": "Bearer"},
            )

    return check


_DEFAULT_TEXT = {
    400: "the body cannot be parsed (not JSON, or not UTF-8)",
    401: "missing or wrong bearer token (only when the service has a token)",
    404: "not found (the reason is in 'detail')",
    409: "conflict with the resource's state (the reason is in 'detail')",
    413: "the body is larger than the service accepts",
    415: "wrong Content-Type",
    422: "invalid input: a list of pydantic errors for a bad parameter or body, else the reason as a string",
    503: "temporarily unavailable (the reason is in 'detail'); retry later",
}


#: an absolute path, or a relative one naming a file with an extension (``data/recordings/r1.mcap``)
_ABSOLUTE_PATH = re.compile(r"(?<![\w.~/-])/(?:[\w.~-]+/)*([\w.~-]+)")
_RELATIVE_FILE = re.compile(r"(?<![\w.~/-])(?:[\w.~-]+/)+([\w.~-]+\.[A-Za-z0-9]+)\b")


def without_paths(text: str) -> str:
    """``text`` with every file path cut to its last component (``/srv/data/recordings/r1-...mcap`` ->
    ``r1-...mcap``): answers name files, never where the server keeps them."""
    return _RELATIVE_FILE.sub(r"\1", _ABSOLUTE_PATH.sub(r"\1", text))


def errors(*codes: int, by_reference: bool = False, **texts: str) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for error answers: ``errors(404, 422, e404="robot unknown")``.

    Every error body is JSON ``{"detail": str}`` (:class:`ErrorBody`), except 422, which is also
    FastAPI's list of validation errors (:class:`ValidationErrorBody`). FastAPI files a response
    ``model`` under the route's own media type; a route that answers another type on success (an
    event stream) takes ``by_reference=True``: the JSON content refers to the component schemas
    (which the other routes' ``model`` entries put into the OpenAPI).
    """
    out: dict[int | str, dict[str, Any]] = {}
    for code in codes:
        model = ValidationErrorBody if code == 422 else ErrorBody
        text = texts.get(f"e{code}", _DEFAULT_TEXT[code])
        if by_reference:
            ref = {"$ref": f"#/components/schemas/{model.__name__}"}
            out[code] = {"description": text, "content": {"application/json": {"schema": ref}}}
        else:
            out[code] = {"model": model, "description": text}
    return out
