"""Decoding a verified MCAP pass (``service/mcap_guard.py``) into the project's messages.

Two consumers, the same rules as :func:`service.mcaplog.read_log` with ``strict=True``:

- :func:`read_verified_log` materialises a :class:`~service.mcaplog.Log` (messages in
  log-time order, file order on ties, as the indexed reader yields them), for the job
  worker's scoring;
- :class:`LogTally` keeps only counts, the run config and one control per control length,
  so checking an upload in the service process costs one chunk of memory, not the log.

See ``docs/uploads.md``.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

from mcap.records import Channel, Message

from .mcap_guard import GuardLimits, VerifiedMcap
from .mcaplog import TOPICS, Log, LogError
from .messages import Control, GroundTruth, MessageError, Observations, RunConfig, TrueMap

__all__ = ["decode", "read_verified_log", "LogTally"]


def decode(channel: Channel, message: Message, label: str) -> Any | None:
    """The message's model instance for a known topic (None for other topics); raises :class:`LogError`."""
    model = TOPICS.get(channel.topic)
    if model is None:
        return None
    try:
        return model.from_json(message.data)
    except MessageError as exc:
        raise LogError(f"{label}: message {message.sequence} on {channel.topic}: {exc}") from None


def _config_from_metadata(metadata: dict[str, dict[str, str]]) -> RunConfig | None:
    """The run config of the ``sofastslam`` metadata record (used when the log has no /config message)."""
    text = metadata.get("sofastslam", {}).get("run_config")
    return None if text is None else RunConfig.from_json(text)


def read_verified_log(path: str | Path, limits: GuardLimits | None = None, *, label: str | None = None) -> Log:
    """``read_log(path, strict=True)``'s result from one bounded, verified pass; raises :class:`LogError`.

    ``recovered`` is set only for a clean truncation. Error texts name ``label`` (default: the
    file name), never the server path.
    """
    p = Path(path)
    name = label or p.name
    vm = VerifiedMcap(p, limits)
    items = list(vm.messages())  # fully verified before anything is decoded
    items.sort(key=lambda cm: cm[1].log_time)  # stable: file order on equal stamps
    out = Log(config=None, metadata=vm.facts.metadata)
    counts: Counter[str] = Counter()
    for channel, message in items:
        counts[channel.topic] += 1
        msg = decode(channel, message, name)
        if msg is not None:
            out.add(msg)
    if out.config is None:
        out.config = _config_from_metadata(vm.facts.metadata)
    out.topic_counts = dict(counts)
    out.recovered = vm.facts.recovered
    return out


class LogTally:
    """What checking a log needs, gathered message by message in O(1) memory (per control length, one sample)."""

    def __init__(self, label: str) -> None:
        self.label = label
        self._config: tuple[int, RunConfig] | None = None  # (log time, config): the earliest wins, file order on ties
        self.controls = 0
        self.observation_epochs = 0
        self.truth = 0
        self.has_true_map = False
        self._control_shapes: dict[int, Control] = {}

    def add(self, channel: Channel, message: Message) -> None:
        """Decode one message (strict) and count it."""
        msg = decode(channel, message, self.label)
        if isinstance(msg, RunConfig):
            if self._config is None or message.log_time < self._config[0]:
                self._config = (message.log_time, msg)
        elif isinstance(msg, Control):
            self.controls += 1
            self._control_shapes.setdefault(len(msg.u), msg)
        elif isinstance(msg, Observations):
            self.observation_epochs += 1
        elif isinstance(msg, GroundTruth):
            self.truth += 1
        elif isinstance(msg, TrueMap):
            self.has_true_map = True

    def config(self, metadata: dict[str, dict[str, str]]) -> RunConfig:
        """The run config (first /config message, else the metadata's); checks every control against it."""
        cfg = self._config[1] if self._config is not None else _config_from_metadata(metadata)
        if cfg is None:
            raise LogError(f"{self.label}: log has no /config channel or run_config metadata; expected a RunConfig")
        for sample in self._control_shapes.values():
            sample.check_against(cfg)
        return cfg
