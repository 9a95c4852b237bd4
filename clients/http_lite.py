"""Read-only REST calls for the thin commands (``pose``, ``map``, ``status``): standard library only.

These commands must answer at once (docs/cli.md "Start-up"), so they neither import httpx nor the
service's pydantic models: :func:`get_json` fetches an answer with ``urllib.request`` (which honours
``HTTP_PROXY``/``NO_PROXY`` as httpx does) and parses it with :func:`loads`, which keeps every JSON
number's text (:class:`Number`). :func:`dumps_indented` prints such an answer with two-space indents,
numbers exactly as the service wrote them, so ``--json`` prints what the service's own model would
(``Model.model_validate_json(answer).model_dump_json(indent=2)``, tested in tests/test_cli.py) without
importing the model. The full typed client (httpx, models, evaluations) is :mod:`clients.http_client`.

Hand-written here, and why: the pretty-printer (~20 lines), because ``json.dumps`` always re-formats
floats with ``float.__repr__`` (``1e-05``) where pydantic writes ``0.00001``.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable
from typing import Any

__all__ = [
    "DEFAULT_URL",
    "ApiError",
    "Number",
    "ServiceUnreachable",
    "UnexpectedAnswer",
    "add_http_arguments",
    "default_url",
    "dumps_indented",
    "get_json",
    "loads",
    "require",
    "run_rest_command",
]

DEFAULT_URL = "http://127.0.0.1:8000"


class ApiError(RuntimeError):
    """An error response of the service."""

    def __init__(self, status: int, detail: str, method: str, url: str) -> None:
        super().__init__(f"{method} {url}: HTTP {status}: {detail}")
        self.status = status
        self.detail = detail


class UnexpectedAnswer(ValueError):
    """The service answered 2xx with something that is not the expected JSON object."""


class ServiceUnreachable(OSError):
    """No answer from the service (refused, timed out, name not resolved, TLS failure)."""


class Number(float):
    """A JSON float that remembers its text (``token``), so it is printed back unchanged."""

    __slots__ = ("token",)
    token: str

    def __new__(cls, token: str) -> "Number":
        n = super().__new__(cls, token)
        n.token = token
        return n


def loads(raw: bytes | str) -> Any:
    """Parse JSON; floats become :class:`Number` (usable as floats, printed as they came)."""
    return json.loads(raw, parse_float=Number)


def dumps_indented(value: Any, indent: int = 2) -> str:
    """``value`` as JSON with ``indent``-space indents and ``": "`` after keys (the layout of pydantic's
    ``model_dump_json(indent=2)``); :class:`Number` as its token, other scalars as ``json.dumps`` writes them."""
    out: list[str] = []

    def write(v: Any, level: int) -> None:
        pad, inner = " " * (indent * level), " " * (indent * (level + 1))
        if isinstance(v, dict):
            if not v:
                out.append("{}")
                return
            out.append("{\n")
            for i, (k, item) in enumerate(v.items()):
                out.append(f"{inner}{json.dumps(str(k), ensure_ascii=False)}: ")
                write(item, level + 1)
                out.append(",\n" if i < len(v) - 1 else "\n")
            out.append(pad + "}")
        elif isinstance(v, list):
            if not v:
                out.append("[]")
                return
            out.append("[\n")
            for i, item in enumerate(v):
                out.append(inner)
                write(item, level + 1)
                out.append(",\n" if i < len(v) - 1 else "\n")
            out.append(pad + "]")
        elif isinstance(v, Number):
            out.append(v.token)
        else:
            out.append(json.dumps(v, ensure_ascii=False))

    write(value, 0)
    return "".join(out)


def default_url() -> str:
    """``$SOFASTSLAM_URL`` or :data:`DEFAULT_URL`."""
    return os.environ.get("SOFASTSLAM_URL", DEFAULT_URL)


def add_http_arguments(p: Any, *, robot: bool = True, json_help: str = "print the service's JSON answer as it is") -> None:
    """``--url``, ``--token``, ``--timeout``, ``--json`` (and ``--robot``) for the commands that talk to the REST API."""
    p.add_argument("--url", default=default_url(), help="service URL (default $SOFASTSLAM_URL or %(default)s)")
    p.add_argument(
        "--token",
        default=os.environ.get("SOFASTSLAM_TOKEN"),
        help="bearer token for mutating routes (default $SOFASTSLAM_TOKEN)",
    )
    p.add_argument("--timeout", type=float, default=30.0, help="HTTP timeout in seconds (default %(default)s)")
    if robot:
        p.add_argument("--robot", default="sim", help="robot id (default %(default)s)")
    p.add_argument("--json", action="store_true", help=json_help)


def _detail(body: bytes, fallback: str) -> str:
    try:
        detail = json.loads(body).get("detail", fallback)
    except (ValueError, AttributeError):
        return body.decode("utf-8", "replace") or fallback
    return detail if isinstance(detail, str) else json.dumps(detail)


def get_json(url: str, path: str, *, token: str | None = None, timeout_s: float = 30.0) -> Any:
    """``GET url + path``, parsed by :func:`loads`. Raises :class:`ApiError` on an error status,
    :class:`UnexpectedAnswer` when a success is not JSON, and :class:`ServiceUnreachable` when the
    service cannot be reached."""
    import urllib.error
    import urllib.request

    if not url.startswith(("http://", "https://")):
        raise ValueError(f"--url {url!r}: expected http://HOST:PORT or https://HOST:PORT (e.g. {DEFAULT_URL})")
    full = url.rstrip("/") + path
    headers = {"Accept": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    req = urllib.request.Request(full, headers=headers, method="GET")
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as r:
            body = r.read()
    except urllib.error.HTTPError as exc:
        raise ApiError(exc.code, _detail(exc.read(), str(exc.reason)), "GET", full) from None
    except OSError as exc:  # urllib.error.URLError, timeouts, refused connections
        raise ServiceUnreachable(str(getattr(exc, "reason", exc))) from exc
    try:
        return loads(body)
    except ValueError as exc:
        raise UnexpectedAnswer(f"GET {full}: the answer is not JSON ({exc}): {body[:200]!r}") from None


def require(answer: Any, fields: tuple[str, ...], what: str) -> dict[str, Any]:
    """``answer`` itself when it is a JSON object with every one of ``fields``; else :class:`UnexpectedAnswer`
    naming what was expected (a service of another version, or not a sofastslam service)."""
    if not isinstance(answer, dict):
        raise UnexpectedAnswer(f"expected a {what} object, got {type(answer).__name__}")
    missing = [f for f in fields if f not in answer]
    if missing:
        raise UnexpectedAnswer(f"the {what} lacks {', '.join(missing)} (a sofastslam service of another version?)")
    return answer


def run_rest_command(args: Any, body: Callable[[Callable[[str], Any]], int]) -> int:
    """Run ``body(get)``, where ``get(path)`` is :func:`get_json` against ``args.url`` with ``args.token``
    and ``args.timeout``; service errors become one line on stderr and exit code 1 (the messages of
    :func:`clients.http_client.run_http_command`)."""

    def get(path: str) -> Any:
        return get_json(args.url, path, token=args.token, timeout_s=args.timeout)

    try:
        return body(get)
    except ApiError as exc:
        print(f"sofastslam {args.command}: {exc.detail} (HTTP {exc.status})", file=sys.stderr)
        return 1
    except UnexpectedAnswer as exc:
        print(f"sofastslam {args.command}: unexpected answer from the service: {exc}", file=sys.stderr)
        return 1
    except ServiceUnreachable as exc:
        print(f"sofastslam {args.command}: cannot reach the service at {args.url}: {exc}", file=sys.stderr)
        return 1
