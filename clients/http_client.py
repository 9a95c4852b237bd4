"""A small typed Python client for the sofastslam REST API (httpx).

>>> with ServiceClient("http://127.0.0.1:8000") as c:       # doctest: +SKIP
...     c.pose("sim").x
...     job = c.submit_evaluation("run.mcap", seed=1)
...     job = c.wait_evaluation(job.id, timeout_s=600, on_progress=print)
...     report = c.report(job.id)

Every method raises :class:`ApiError` (with the HTTP status and the server's ``detail``)
on an error response, and ``httpx.HTTPError`` when the service cannot be reached. The thin
read-only commands (``pose``, ``map``) use :mod:`clients.http_lite` instead (standard library only,
for start-up time); ``ApiError``, ``add_http_arguments`` and ``default_url`` live there.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx

from clients.http_lite import DEFAULT_URL, ApiError, add_http_arguments, default_url
from service.api_models import Evaluation, Health, RobotList, RobotSummary
from service.messages import MapEstimate, PoseEstimate, SessionStatus, Trajectory

__all__ = ["DEFAULT_URL", "ApiError", "ServiceClient", "add_http_arguments", "default_url"]


class ServiceClient:
    """Client of one sofastslam service. Use as a context manager (or call :meth:`close`)."""

    def __init__(
        self,
        url: str = DEFAULT_URL,
        *,
        token: str | None = None,
        timeout_s: float = 30.0,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.url = url.rstrip("/")
        self._http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout_s, transport=transport)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "ServiceClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- plumbing ----------------------------------------------------------------------
    def _check(self, r: httpx.Response) -> httpx.Response:
        if r.is_success:
            return r
        try:
            detail = r.json().get("detail", r.text)
        except ValueError:
            detail = r.text
        if not isinstance(detail, str):
            detail = json.dumps(detail)
        raise ApiError(r.status_code, detail, r.request.method, str(r.request.url))

    def _get(self, path: str, **params: Any) -> httpx.Response:
        return self._check(self._http.get(path, params={k: v for k, v in params.items() if v is not None}))

    # -- service and robots ------------------------------------------------------------
    def health(self) -> Health:
        return Health.model_validate_json(self._get("/healthz").content)

    def robots(self) -> list[RobotSummary]:
        return RobotList.model_validate_json(self._get("/v1/robots").content).robots

    def pose(self, robot: str) -> PoseEstimate:
        return PoseEstimate.model_validate_json(self._get(f"/v1/robots/{robot}/pose").content)

    def map(self, robot: str) -> MapEstimate:
        return MapEstimate.model_validate_json(self._get(f"/v1/robots/{robot}/map").content)

    def trajectory(self, robot: str) -> Trajectory:
        return Trajectory.model_validate_json(self._get(f"/v1/robots/{robot}/trajectory").content)

    def status(self, robot: str) -> SessionStatus:
        return SessionStatus.model_validate_json(self._get(f"/v1/robots/{robot}/status").content)

    def reset(self, robot: str, pose: tuple[float, float, float] | None = None) -> SessionStatus:
        body = None if pose is None else {"x": pose[0], "y": pose[1], "theta": pose[2]}
        r = self._check(self._http.post(f"/v1/robots/{robot}/reset", json=body))
        return SessionStatus.model_validate_json(r.content)

    def download_recording(self, robot: str, dest: str | Path) -> Path:
        """Save the robot's recording (a finished snapshot while live) to ``dest``."""
        dest = Path(dest)
        with self._http.stream("GET", f"/v1/robots/{robot}/recording") as r:
            if not r.is_success:
                r.read()
                self._check(r)
            with open(dest, "wb") as f:
                for block in r.iter_bytes():
                    f.write(block)
        return dest

    # -- evaluations -------------------------------------------------------------------
    def submit_evaluation(
        self,
        log_path: str | Path,
        *,
        estimator: str | None = None,
        particles: int | None = None,
        seed: int | None = None,
        timeout_s: float = 600.0,
    ) -> Evaluation:
        """Upload a log (streamed, raw body) and queue its evaluation."""
        p = Path(log_path)
        size = p.stat().st_size
        params = {k: v for k, v in {"estimator": estimator, "particles": particles, "seed": seed}.items() if v is not None}
        with open(p, "rb") as f:
            r = self._http.post(
                "/v1/evaluations",
                params=params,
                content=iter(lambda: f.read(1 << 20), b""),
                headers={"Content-Type": "application/octet-stream", "Content-Length": str(size)},
                timeout=timeout_s,
            )
        return Evaluation.model_validate_json(self._check(r).content)

    def evaluate_recording(
        self, robot: str, *, estimator: str | None = None, particles: int | None = None, seed: int | None = None
    ) -> Evaluation:
        """Queue the evaluation of a robot session's recording."""
        params = {k: v for k, v in {"estimator": estimator, "particles": particles, "seed": seed}.items() if v is not None}
        r = self._check(self._http.post(f"/v1/evaluations/from-recording/{robot}", params=params))
        return Evaluation.model_validate_json(r.content)

    def evaluation(self, job: str) -> Evaluation:
        return Evaluation.model_validate_json(self._get(f"/v1/evaluations/{job}").content)

    def cancel_evaluation(self, job: str) -> Evaluation:
        return Evaluation.model_validate_json(self._check(self._http.delete(f"/v1/evaluations/{job}")).content)

    def report(self, job: str) -> dict[str, Any]:
        return json.loads(self.report_bytes(job))

    def report_bytes(self, job: str) -> bytes:
        """The report exactly as the service stores it (``report.json``)."""
        return self._get(f"/v1/evaluations/{job}/report.json").content

    def download_plot(self, job: str, name: str, dest: str | Path) -> Path:
        dest = Path(dest)
        dest.write_bytes(self._get(f"/v1/evaluations/{job}/plots/{name}").content)
        return dest

    def events(self, job: str, *, timeout_s: float = 3600.0) -> Iterator[tuple[str, Evaluation]]:
        """Follow ``/events``: (event name, evaluation) pairs until the final status."""
        deadline = time.monotonic() + timeout_s
        with self._http.stream("GET", f"/v1/evaluations/{job}/events", timeout=httpx.Timeout(30.0, read=60.0)) as r:
            if not r.is_success:
                r.read()
                self._check(r)
            event, data = "message", []
            for line in r.iter_lines():
                if time.monotonic() > deadline:
                    raise TimeoutError(f"evaluation {job}: no final status within {timeout_s} s")
                if line.startswith("event:"):
                    event = line[6:].strip()
                elif line.startswith("data:"):
                    data.append(line[5:].strip())
                elif line == "" and data:
                    yield event, Evaluation.model_validate_json("\n".join(data))
                    event, data = "message", []

    def wait_evaluation(
        self, job: str, *, timeout_s: float = 3600.0, on_progress: Callable[[Evaluation], None] | None = None
    ) -> Evaluation:
        """Follow the job's events until it finishes (reconnecting if a stream ends early); the final evaluation."""
        deadline = time.monotonic() + timeout_s
        while True:
            for _name, ev in self.events(job, timeout_s=max(deadline - time.monotonic(), 0.0)):
                if on_progress is not None:
                    on_progress(ev)
                if ev.status in ("succeeded", "failed", "cancelled"):
                    return ev
            final = self.evaluation(job)  # the stream ended before the final status
            if final.status in ("succeeded", "failed", "cancelled"):
                return final
            if time.monotonic() > deadline:
                raise TimeoutError(f"evaluation {job}: still {final.status} after {timeout_s} s")
            time.sleep(1.0)


def client_from_args(args: Any) -> ServiceClient:
    return ServiceClient(args.url, token=args.token, timeout_s=args.timeout)


def run_http_command(args: Any, body: Callable[[ServiceClient], int]) -> int:
    """Run ``body`` with a client; service errors become a message on stderr and exit code 1."""
    import sys

    try:
        with client_from_args(args) as c:
            return body(c)
    except ApiError as exc:
        print(f"sofastslam {args.command}: {exc.detail} (HTTP {exc.status})", file=sys.stderr)
        return 1
    except httpx.HTTPError as exc:
        print(f"sofastslam {args.command}: cannot reach the service at {args.url}: {exc}", file=sys.stderr)
        return 1
