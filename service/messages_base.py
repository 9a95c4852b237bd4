"""The base of the message schema: the model base class, bounded number types, :func:`parse`.

The models themselves are in :mod:`service.messages` (inputs, re-exported outputs) and
:mod:`service.messages_out` (outputs); import them from :mod:`service.messages`. The rules,
bounds and rejection reasons are documented in ``docs/messages.md``.

Numbers in the input models are *strict*: an integer field accepts only a JSON integer (not
``"1000"``, ``true`` or ``5.0``), a float field a JSON number (an integer such as ``3`` is
accepted and becomes ``3.0``), never a string or a boolean. Every integer and every float has
a bound, so a value that no estimator, array or MCAP record can hold is rejected at the edge.
"""

from __future__ import annotations

import functools
import json
from typing import Annotated, Any, TypeVar

from pydantic import AllowInfNan, BaseModel, ConfigDict, Field, Strict, ValidationError

__all__ = [
    "MessageError",
    "REASONS",
    "INT64_MAX",
    "MAX_OBSERVATIONS_PER_MESSAGE",
    "MAX_LANDMARKS_IN_MAP",
    "UINT64_MAX",
    "Msg",
    "parse",
    "schema_bytes",
    "software_version",
    "StrictNumber",
    "StrictInteger",
    "Finite",
    "NonNeg",
    "StampNs",
    "Seq",
]

INT64_MAX = 2**63 - 1
"""Largest stamp, seq or id: the session's ``array('q')`` and MCAP's uint64 fields both hold it."""
UINT64_MAX = 2**64 - 1
"""Largest seed (``numpy.random.default_rng`` accepts any non-negative int; the log keeps 64 bits)."""

MAX_OBSERVATIONS_PER_MESSAGE = 1000
MAX_LANDMARKS_IN_MAP = 100_000

REASONS = (
    "malformed_json",
    "non_finite",
    "unknown_field",
    "missing_field",
    "wrong_type",
    "out_of_range",
    "shape",
    "schema",
)
"""Every :attr:`MessageError.reason` that :func:`parse` gives (docs/messages.md, "Rejection reasons")."""

_REASON_OF_TYPE = {
    "json_invalid": "malformed_json",
    "json_type": "malformed_json",
    "finite_number": "non_finite",
    "extra_forbidden": "unknown_field",
    "missing": "missing_field",
    "too_short": "shape",
    "too_long": "shape",
    "string_too_short": "shape",
    "string_too_long": "shape",
    "less_than": "out_of_range",
    "less_than_equal": "out_of_range",
    "greater_than": "out_of_range",
    "greater_than_equal": "out_of_range",
    "int_parsing_size": "out_of_range",
    "int_type": "wrong_type",
    "int_parsing": "wrong_type",
    "int_from_float": "wrong_type",
    "float_type": "wrong_type",
    "float_parsing": "wrong_type",
    "bool_type": "wrong_type",
    "bool_parsing": "wrong_type",
    "string_type": "wrong_type",
    "list_type": "wrong_type",
    "tuple_type": "wrong_type",
    "dict_type": "wrong_type",
    "model_type": "wrong_type",
    "model_attributes_type": "wrong_type",
}
# Anything else (literal_error, union_tag_invalid, union_tag_not_found, string_pattern_mismatch,
# value_error of a model validator) is "schema".


def software_version() -> str:
    """The installed sofastslam version (``0+unknown`` when not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("sofastslam")
    except PackageNotFoundError:
        return "0+unknown"


class MessageError(ValueError):
    """A message failed validation. ``reason`` is a short key for counters (see :data:`REASONS`)."""

    def __init__(self, message: str, reason: str = "schema") -> None:
        super().__init__(message)
        self.reason = reason


class Msg(BaseModel):
    """Base of every message: unknown fields rejected, immutable, no NaN/inf."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    def to_json(self) -> bytes:
        """Compact JSON bytes (the wire and log form): ``model_dump_json().encode()``, byte for byte,
        straight from pydantic-core's serializer (no str in between: about 0.4 instead of 1.1 us for a
        control; the recorder encodes batch members with it)."""
        return self.__pydantic_serializer__.to_json(self)

    @classmethod
    def from_json(cls, data: bytes | str):  # noqa: ANN206 - returns cls
        """Parse and validate; raises :class:`MessageError`."""
        return parse(cls, data)

    @classmethod
    def json_schema(cls) -> dict[str, Any]:
        """The JSON Schema (draft 2020-12) of this message."""
        schema = cls.model_json_schema()
        schema.setdefault("$schema", "https://json-schema.org/draft/2020-12/schema")
        schema.setdefault("title", cls.__name__)
        return schema


StrictNumber = Annotated[float, Strict(), AllowInfNan(False)]
"""A finite JSON number (an integer becomes a float); strings and booleans rejected. Bound it with
``Annotated[StrictNumber, Field(ge=..., le=...)]``."""
StrictInteger = Annotated[int, Strict()]
"""A JSON integer only: strings, booleans and floats (even ``5.0``) rejected."""


# Output models (service.messages_out) are built by the service from its own state: finite but
# unbounded floats; their stamps come from validated inputs.
Finite = Annotated[float, Field(allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
StampNs = Annotated[StrictInteger, Field(ge=0, le=INT64_MAX, description="stamp, integer nanoseconds (0 .. 2**63-1)")]
Seq = Annotated[
    StrictInteger, Field(ge=0, le=INT64_MAX, description="sequence number per channel and source (0 .. 2**63-1)")
]

M = TypeVar("M", bound=Msg)


def _reason(err: dict[str, Any]) -> str:
    kind = err.get("type", "")
    if not err.get("loc") and kind in ("model_type", "model_attributes_type"):
        return "malformed_json"  # valid JSON, but not an object
    return _REASON_OF_TYPE.get(kind, "schema")


def _show(value: object, limit: int = 80) -> str:
    """A short repr of a rejected value (never fails: a huge int has no repr beyond 4300 digits)."""
    try:
        text = repr(value)
    except ValueError:
        return f"an integer of {value.bit_length() if isinstance(value, int) else '?'} bits"
    return text if len(text) <= limit else text[:limit] + "..."


def parse(model: type[M], data: bytes | bytearray | str) -> M:
    """Validate JSON ``data`` as ``model``.

    Raises :class:`MessageError` naming the first failing field, what was expected and what was
    given; its ``reason`` is one of :data:`REASONS`. Never raises anything else for any bytes.
    """
    try:
        return model.model_validate_json(data)
    except ValidationError as exc:
        errors = exc.errors(include_url=False)
        first = errors[0]
        loc = ".".join(str(p) for p in first.get("loc", ()))
        where = f"{model.__name__}.{loc}" if loc else model.__name__
        reason = _reason(first)
        msg = first.get("msg", "invalid")
        if reason == "malformed_json" and not loc and first.get("type") != "json_invalid":
            msg = "expected a JSON object"
        got = first.get("input")
        got_txt = "" if reason == "malformed_json" or isinstance(got, (dict, list)) else f" (got {_show(got)})"
        more = f" (+{len(errors) - 1} more errors)" if len(errors) > 1 else ""
        raise MessageError(f"{where}: {msg}{got_txt}{more}", reason=reason) from None
    except (ValueError, TypeError, RecursionError) as exc:  # e.g. undecodable bytes
        raise MessageError(f"{model.__name__}: expected UTF-8 JSON object: {exc}", reason="malformed_json") from None


@functools.lru_cache(maxsize=None)
def schema_bytes(model: type[Msg]) -> bytes:
    """The model's JSON Schema as bytes, for MCAP schema records (cached: every recording file writes them,
    and pydantic builds a schema in about 1 ms)."""
    return json.dumps(model.json_schema(), sort_keys=True).encode()
