"""How a live session is configured: its estimator config (as offline), default config, config digest,
recording names, and the one-off ``gc.freeze`` after warm-up. Used by :mod:`service.session`
and re-exported there (docs/design.md, "Service internals")."""

from __future__ import annotations

import gc
import hashlib
import threading
from datetime import datetime, timezone

from estimators.base import FilterConfig

from .mcaplog import Log, sequence_from_log
from .messages import MessageError, RunConfig, parse
from .options import SessionOptions

__all__ = [
    "filter_config_for",
    "default_config_for",
    "config_digest",
    "path_history_epochs",
    "freeze_gc_once",
    "gc_frozen",
    "utc_name",
    "message_error",
]

_gc_frozen: set[str] = set()
_gc_lock = threading.Lock()


def config_digest(config: RunConfig) -> str:
    """Short digest of a config as received (lets a publisher see that its config took effect)."""
    return hashlib.sha256(config.to_json()).hexdigest()[:16]


def default_config_for(robot_id: str, base: RunConfig | None = None) -> RunConfig:
    """The config of a robot that streams without one: ``base`` (or ``RunConfig()``) with its id."""
    base = base if base is not None else RunConfig()
    return base.model_copy(update={"robot_id": robot_id, "source": base.source or "default"})


def filter_config_for(config: RunConfig) -> FilterConfig:
    """The estimator configuration of a run, built exactly as for an offline run of its log."""
    seq = sequence_from_log(Log(config=config))
    return FilterConfig.from_sequence(seq, particles=config.particles)


def path_history_epochs(options: SessionOptions, particles: int) -> int:
    """Epochs of the best particle's path a session keeps in memory: at most
    ``max_path_history_bytes // (32 * particles)`` (32 bytes per particle and epoch) and at most
    ``path_history_max`` (0: no count limit), never fewer than 2."""
    n = max(2, options.max_path_history_bytes // (32 * max(1, particles)))
    return min(n, options.path_history_max) if options.path_history_max else n


def gc_frozen(estimator: str) -> bool:
    return estimator in _gc_frozen


def freeze_gc_once(estimator: str) -> None:
    """Move every object alive now out of the cyclic garbage collector's generations (``gc.freeze``).

    Once per estimator kind and process, when its first session has warmed up: the imported
    modules and the estimator's numba kernels (loaded at their first call) are ~120k tracked
    objects that every full collection would walk again (40 ms to over 100 ms, holding the
    GIL, every few thousand messages at full rate). A young collection first, so short-lived
    cycles are not frozen. Frozen objects are still freed by reference counting.
    """
    with _gc_lock:
        if estimator in _gc_frozen:
            return
        _gc_frozen.add(estimator)
        gc.collect(1)
        gc.freeze()


def utc_name() -> str:
    """The UTC time part of a recording's name (``<robot_id>-<UTC time>.mcap``)."""
    return datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")


def message_error(model: type, payload: bytes) -> MessageError:
    """The :class:`MessageError` that :func:`service.messages.parse` raises for an invalid payload."""
    try:
        parse(model, payload)
    except MessageError as exc:
        return exc
    return MessageError(f"{model.__name__}: invalid message", reason="schema")  # validation is deterministic
