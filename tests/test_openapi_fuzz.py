"""Schemathesis against the app's own OpenAPI: every operation, generated valid and invalid
requests, a token set and Zenoh listening nowhere. No answer may be a 5xx and every answer must
conform to the documented schema (status code, content type, headers, body), with schemathesis'
default checks (which also send requests without the token to mutating routes: 401 expected).

Bounded: a few examples per operation, deadline None (the first robot update compiles numba).
A live robot (``fuzzbot``, with a processed stream) and an evaluation job exist, and half of the
generated robot and job ids are replaced by them so the routes are exercised past their 404.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode
from schemathesis.checks import positive_data_acceptance

from service.api import ServiceConfig, create_app
from service.messages import Control, Observation, Observations, RunConfig
from service.options import SessionOptions
from service_helpers import COLD_START_S, write_small_log

TOKEN = "fuzz-token"
ROBOT = "fuzzbot"
EXAMPLES_PER_OPERATION = 12

_known: dict[str, str] = {}
_state: dict[str, Any] = {}


class _HttpOnly:
    """The app as schemathesis sees it: HTTP only, the lifespan is the fixture's. (Schemathesis' pytest
    plugin ends every lifespan it started after each test, which would restart the service, and lose its
    robot and job, between operations.)"""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "lifespan":
            await self.app(scope, receive, send)
            return
        while True:
            message = await receive()
            if message["type"] == "lifespan.startup":
                await send({"type": "lifespan.startup.complete"})
            elif message["type"] == "lifespan.shutdown":
                await send({"type": "lifespan.shutdown.complete"})
                return


@pytest.fixture(scope="module")
def api_schema(tmp_path_factory: pytest.TempPathFactory) -> Iterator[schemathesis.BaseSchema]:
    data = tmp_path_factory.mktemp("fuzz") / "data"
    config = ServiceConfig(
        data_dir=data,
        token=TOKEN,
        zenoh_listen=(),
        score_fn="service_helpers:gated",  # jobs stay running until released: nothing heavy runs
        max_upload_bytes=2_000_000,
        session_options=SessionOptions(publish=False),
    )
    app = create_app(config)
    with TestClient(app) as client:  # the lifespan: Zenoh (listening nowhere), sessions, job workers
        services = app.state.services
        session = services.live.manager.configure(RunConfig(robot_id=ROBOT, seed=1, observations_have_ids=True))
        for i in range(1, 41):
            t = i * 25_000_000
            assert session.submit("control", Control(stamp_ns=t, seq=i - 1, u=[2.0, 0.0]))
            if i % 8 == 0:
                obs = [Observation(range_m=8.0, bearing_rad=0.2, landmark_id=3)]
                assert session.submit("observations", Observations(stamp_ns=t, seq=i // 8 - 1, observations=obs))
        assert session.wait_idle(COLD_START_S)
        log = write_small_log(data.parent / "small.mcap")
        seeded = services.runner.submit(log, {"estimator": "sofastslam", "particles": 5, "seed": 0}, "upload")
        _known.update(robot_id=ROBOT, job_id=seeded.id)
        _state["client"] = client
        yield schemathesis.openapi.from_asgi("/openapi.json", _HttpOnly(app))


def _cases() -> list[tuple[str, GenerationMode]]:
    """Every operation of the app with valid requests, and with invalid ones where there is something
    to make invalid (parameters or a body) (create_app only builds routes: resources open in the lifespan)."""
    spec = create_app(ServiceConfig(token=TOKEN, zenoh_listen=())).openapi()
    out = []
    for op in schemathesis.openapi.from_dict(spec).get_all_operations():
        operation = op.ok()
        out.append((operation.label, GenerationMode.POSITIVE))
        if list(operation.iter_parameters()) or operation.body:
            out.append((operation.label, GenerationMode.NEGATIVE))
    return out


def _aim(case: schemathesis.Case) -> None:
    """Replace half of the generated robot and job ids (chosen from the generated data itself) by known ones."""
    params = case.path_parameters or {}
    for name in ("robot_id", "job_id"):
        value = params.get(name)
        if isinstance(value, str) and zlib.crc32(value.encode()) % 2 == 0:
            params[name] = _known[name]


#: an upload's validity (an MCAP sofastslam log) is beyond JSON Schema: a schema-valid body (any bytes) gets 422
_EXCLUDED = {"POST /v1/evaluations": [positive_data_acceptance]}


@pytest.mark.parametrize(("label", "mode"), _cases(), ids=lambda v: v.value if isinstance(v, GenerationMode) else v)
def test_openapi_conformance(api_schema: schemathesis.BaseSchema, label: str, mode: GenerationMode) -> None:
    operation = api_schema.find_operation_by_label(label)
    assert operation is not None, label
    positive = mode is GenerationMode.POSITIVE

    @given(operation.as_strategy(generation_mode=mode))
    @settings(
        max_examples=EXAMPLES_PER_OPERATION,
        deadline=None,
        suppress_health_check=list(HealthCheck),
        derandomize=True,
        database=None,
    )
    def check(case: schemathesis.Case) -> None:
        headers = None
        if positive:  # valid requests reach past the 404 and 401; invalid ones are sent as generated
            _aim(case)
            if case.method.upper() in ("POST", "DELETE"):
                headers = {"Authorization": f"Bearer {TOKEN}"}
        case.call_and_validate(headers=headers, excluded_checks=_EXCLUDED.get(label))

    check()


def test_after_the_fuzzing_the_service_answers(api_schema: schemathesis.BaseSchema) -> None:
    """Runs after the fuzzing (file order): the same robot session and the health check still answer."""
    client = _state["client"]
    health = client.get("/healthz")
    assert health.status_code == 200 and health.json()["status"] == "ok", health.text
    st = client.get(f"/v1/robots/{ROBOT}/status")
    assert st.status_code == 200 and st.json()["closed"] is False, st.text
    assert st.json()["diverged"] == 0 and st.json()["received"] == 45, st.text
    job = client.get(f"/v1/evaluations/{_known['job_id']}")
    # a fuzzed DELETE cancels the running job and a later one deletes it with its files (a finished job)
    if job.status_code == 404:
        assert not client.app.state.services.runner.job_dir(_known["job_id"]).exists()
    else:
        assert job.status_code == 200, job.text


def test_every_route_documents_its_error_answers(tmp_path: Path) -> None:
    """404 and 422 on every route with a path parameter, 401 on every mutating one, errors as JSON."""
    app = create_app(ServiceConfig(data_dir=tmp_path, token=TOKEN, zenoh_listen=()))
    spec = app.openapi()
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            codes = set(op["responses"])
            if "{" in path:
                assert {"404", "422"} <= codes, (method, path, codes)
            if method in ("post", "delete"):
                assert "401" in codes, (method, path, codes)
            for code, resp in op["responses"].items():
                if code.startswith(("4", "5")):
                    assert list(resp["content"]) == ["application/json"], (method, path, code)
