"""The MCAP log format: one reader and one writer for the project's exchange format.

The writer (:class:`LogWriter`, :data:`TOPICS`, :class:`LogError`) is in ``service.mcaplog_writer``, re-exported here.

A log holds:

- metadata record ``sofastslam`` (``run_config`` JSON, ``seed``, ``software_version``);
- ``/config``: the :class:`~service.messages.RunConfig` (once, first);
- ``/control``, ``/observations``: the inputs;
- ``/truth`` (:class:`GroundTruth`) and ``/truth/map`` (:class:`TrueMap`, once): optional truth;
- any other channels (the service's outputs, Foxglove views) registered with :meth:`LogWriter.add_channel`.

All channels are ``json`` with ``jsonschema`` schemas named ``sofastslam.<Type>``;
``log_time = publish_time = stamp_ns``.

Reading goes through the bounded reader of uploads (``service/mcap_guard.py``, docs/uploads.md):
every declared CRC checked, a cap on record and chunk sizes and on all decompressed content, a
corrupt file refused with the byte offset of the bad record, and a file whose writer died before
``finish()`` read up to its last complete chunk (see ``docs/design.md``). The file is read linearly, never
through its indexes; index records that disagree with the data are listed in ``Log.index_problems``
(``service/mcap_guard_index.py``) and the data is read in full all the same.
"""

from __future__ import annotations

import hashlib
import logging
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.records import Channel, Message

from estimators.sequence import Sequence

from .mcap_guard import GuardLimits, McapCorrupt, StreamFacts, VerifiedMcap
from .mcaplog_writer import TOPICS, LogError, LogWriter
from .messages import (
    Control,
    GroundTruth,
    MessageError,
    Observation,
    Observations,
    RunConfig,
    TrueLandmark,
    TrueMap,
)

__all__ = [
    "TOPICS",
    "LogError",
    "LogWriter",
    "Log",
    "read_log",
    "read_sequence",
    "sequence_from_log",
    "sequence_fields",
    "messages_from_sequence",
    "write_sequence",
    "file_sha256",
]

log = logging.getLogger(__name__)

DEFAULT_MAX_RECORD_BYTES = 64 * 1024 * 1024  # any record, and any chunk's uncompressed content
DEFAULT_MAX_DECOMPRESSED_BYTES = 2 * 1024**3  # all chunks' uncompressed content (a decompression bomb's bound)


@dataclass
class Log:
    """A log's messages, decoded and validated, in file order per topic."""

    config: RunConfig | None
    controls: list[Control] = field(default_factory=list)
    observations: list[Observations] = field(default_factory=list)
    truth: list[GroundTruth] = field(default_factory=list)
    true_map: TrueMap | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    topic_counts: dict[str, int] = field(default_factory=dict)
    recovered: bool = False
    rejected: dict[str, int] = field(default_factory=dict)
    #: index records (MessageIndex, ChunkIndex, Statistics) that disagree with the data, read in full without
    #: them (service/mcap_guard_index.py): hand such a file to no index-using reader as it is
    index_problems: list[str] = field(default_factory=list)

    def add(self, msg: RunConfig | Control | Observations | GroundTruth | TrueMap) -> None:
        """Append one decoded message to its list (the first config and the last true map are kept)."""
        if isinstance(msg, RunConfig):
            if self.config is None:
                self.config = msg
        elif isinstance(msg, Control):
            self.controls.append(msg)
        elif isinstance(msg, Observations):
            self.observations.append(msg)
        elif isinstance(msg, GroundTruth):
            self.truth.append(msg)
        elif isinstance(msg, TrueMap):
            self.true_map = msg


def _verified_items(
    path: Path, *, max_record_bytes: int, max_decompressed_bytes: int, recover: bool
) -> tuple[list[tuple[Channel, Message]], StreamFacts]:
    """Every message of ``path`` in log-time order (file order on ties) from one bounded, CRC-checked pass.

    The reader is the uploads' (``service/mcap_guard.py``): a damaged or hostile file raises
    :class:`LogError` naming the byte offset; a clean truncation (writer killed) is kept as recovered.
    """
    limits = GuardLimits(max_record_bytes=max_record_bytes, max_decompressed_bytes=max_decompressed_bytes)
    vm = VerifiedMcap(path, limits)
    try:
        items = list(vm.messages())  # fully verified before anything is decoded
    except McapCorrupt as exc:
        raise LogError(f"{path}: {exc}") from None
    facts = vm.facts
    if facts.recovered:
        cut = facts.cut_at
        where = "at a record boundary" if cut is None else f"inside the record at byte offset {cut}"
        if not recover:
            raise LogError(
                f"{path}: not a finished MCAP file (no footer; it ends {where}); expected a finished file "
                "(or read it with recover=True)"
            )
        log.info("recovered %d messages from unfinished log %s (it ends %s)", len(items), path, where)
    items.sort(key=lambda cm: cm[1].log_time)  # stable: file order on equal stamps, as the indexed reader
    return items, facts


def read_log(
    path: str | Path,
    *,
    validate_crcs: bool = True,
    max_record_bytes: int = DEFAULT_MAX_RECORD_BYTES,
    max_decompressed_bytes: int = DEFAULT_MAX_DECOMPRESSED_BYTES,
    recover: bool = True,
    strict: bool = True,
) -> Log:
    """Read and validate a sofastslam log through the bounded reader of uploads (``service/mcap_guard.py``).

    Every CRC the file declares is checked (``validate_crcs`` cannot be switched off); a record or a
    chunk's content above ``max_record_bytes``, or all chunks' content above ``max_decompressed_bytes``,
    is refused before it is read or decompressed; a corrupt file raises :class:`LogError` naming the
    byte offset, as an upload is refused (docs/uploads.md). ``recover`` reads an unfinished file
    (writer killed) up to its last complete chunk. ``strict`` raises :class:`LogError` on the first
    invalid message; otherwise invalid messages are skipped and counted in ``Log.rejected``.
    """
    p = Path(path)
    if p.is_dir():
        raise LogError(f"{p}: a folder; expected an MCAP log (a file)")
    if not p.is_file():
        raise LogError(f"{p}: no such file; expected an MCAP log")
    if not validate_crcs:
        raise LogError(f"{p}: validate_crcs=False: a local log is read with its CRCs checked, as an upload")
    items, facts = _verified_items(
        p, max_record_bytes=max_record_bytes, max_decompressed_bytes=max_decompressed_bytes, recover=recover
    )
    metadata = facts.metadata
    out = Log(config=None, metadata=metadata)
    counts: Counter[str] = Counter()
    rejected: Counter[str] = Counter()
    for channel, message in items:
        counts[channel.topic] += 1
        model = TOPICS.get(channel.topic)
        if model is None:
            continue
        try:
            msg = model.from_json(message.data)
        except MessageError as exc:
            if strict:
                raise LogError(f"{p}: message {message.sequence} on {channel.topic}: {exc}") from None
            rejected[exc.reason] += 1
            continue
        out.add(msg)
    if out.config is None and "sofastslam" in metadata and "run_config" in metadata["sofastslam"]:
        out.config = RunConfig.from_json(metadata["sofastslam"]["run_config"])
    out.topic_counts = dict(counts)
    out.recovered = facts.recovered
    out.rejected = dict(rejected)
    out.index_problems = list(facts.index_problems)
    return out


def sequence_fields(cfg: RunConfig) -> dict[str, Any]:
    """The :class:`~estimators.sequence.Sequence` fields that come from a run's config.

    Producers of a Sequence (the log reader, the simulator, the importers) build it as
    ``Sequence(**sequence_fields(config), control_stamps_ns=..., ...)``, so the two never disagree.
    """
    return {
        "motion_model": cfg.motion_model.name,
        "motion_params": {key: float(v) for key, v in cfg.motion_model.model_dump().items() if key != "name"},
        "control_noise": np.array(cfg.control_noise, dtype=np.float64),
        "sigma_range_m": cfg.sensor.sigma_range_m,
        "sigma_bearing_rad": cfg.sensor.sigma_bearing_rad,
        "max_range_m": cfg.sensor.max_range_m,
        "fov_rad": cfg.sensor.fov_rad,
        "has_ids": cfg.observations_have_ids,
        "start_stamp_ns": cfg.start_stamp_ns,
        "initial_pose": np.array(cfg.initial_pose, dtype=np.float64),
        "robot_id": cfg.robot_id,
        "seed": cfg.seed,
        "extra": {"source": cfg.source},
    }


def sequence_from_log(lg: Log) -> Sequence:
    """Arrays of a log, in the estimators' :class:`~estimators.sequence.Sequence` form."""
    cfg = lg.config
    if cfg is None:
        raise LogError("log has no /config channel or run_config metadata; expected a RunConfig")
    k = len(cfg.control_noise)
    controls = sorted(lg.controls, key=lambda c: (c.stamp_ns, c.seq))
    for c in controls:
        c.check_against(cfg)
    obs = sorted(lg.observations, key=lambda o: (o.stamp_ns, o.seq))
    offsets = np.zeros(len(obs) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(o.observations) for o in obs])
    z = np.array([[d.range_m, d.bearing_rad] for o in obs for d in o.observations], dtype=np.float64).reshape(-1, 2)
    ids = np.array(
        [-1 if d.landmark_id is None else d.landmark_id for o in obs for d in o.observations], dtype=np.int64
    )
    truth = sorted(lg.truth, key=lambda t: t.stamp_ns)
    true_ids = _true_observation_ids(truth, obs)
    tp = None
    ts = None
    if truth:
        ts = np.array([t.stamp_ns for t in truth], dtype=np.int64)
        tp = np.array([[t.x, t.y, np.nan if t.theta is None else t.theta] for t in truth], dtype=np.float64)
    lid = lm = None
    if lg.true_map is not None and lg.true_map.landmarks:
        lid = np.array([m.id for m in lg.true_map.landmarks], dtype=np.int64)
        lm = np.array([[m.x, m.y] for m in lg.true_map.landmarks], dtype=np.float64)
    fields = sequence_fields(cfg)
    fields["has_ids"] = bool(cfg.observations_have_ids) and bool(ids.size == 0 or np.all(ids >= 0))
    return Sequence(
        **fields,
        control_stamps_ns=np.array([c.stamp_ns for c in controls], dtype=np.int64),
        controls=np.array([c.u for c in controls], dtype=np.float64).reshape(-1, k),
        epoch_stamps_ns=np.array([o.stamp_ns for o in obs], dtype=np.int64),
        obs_offsets=offsets,
        obs_z=z,
        obs_ids=ids,
        truth_stamps_ns=ts,
        truth_poses=tp,
        true_landmark_ids=lid,
        true_landmarks=lm,
        obs_true_ids=true_ids,
    )


def _true_observation_ids(truth: list[GroundTruth], obs: list[Observations]) -> np.ndarray | None:
    """True landmark id of every observation, from the truth channel, or None if it has none."""
    by_stamp = {t.stamp_ns: t.observed_landmark_ids for t in truth if t.observed_landmark_ids is not None}
    if not by_stamp:
        return None
    out: list[int] = []
    for o in obs:
        known = by_stamp.get(o.stamp_ns)
        if known is None or len(known) != len(o.observations):
            return None
        out.extend(known)
    return np.array(out, dtype=np.int64)


def read_sequence(path: str | Path, **kwargs: Any) -> Sequence:
    """Read a log straight into a :class:`~estimators.sequence.Sequence`."""
    return sequence_from_log(read_log(path, **kwargs))


def messages_from_sequence(
    config: RunConfig, seq: Sequence, *, include_truth: bool = True
) -> Iterator[RunConfig | Control | Observations | GroundTruth | TrueMap]:
    """The messages of a run in stream order: config, true map, then by stamp.

    On equal stamps the order is control, truth, observations (a control at ``t`` is
    processed before the epoch at ``t``).
    """
    yield config
    if include_truth and seq.true_landmarks is not None and seq.true_landmark_ids is not None:
        yield TrueMap(
            stamp_ns=seq.start_stamp_ns,
            landmarks=[
                TrueLandmark(id=int(i), x=float(x), y=float(y))
                for i, (x, y) in zip(seq.true_landmark_ids, seq.true_landmarks)
            ],
        )
    events: list[tuple[int, int, int]] = [(int(t), 0, i) for i, t in enumerate(seq.control_stamps_ns)]
    if include_truth and seq.truth_stamps_ns is not None:
        events += [(int(t), 1, i) for i, t in enumerate(seq.truth_stamps_ns)]
    true_ids_at: dict[int, list[int]] = {}
    if include_truth and seq.obs_true_ids is not None:
        for e, t in enumerate(seq.epoch_stamps_ns):
            a, b = int(seq.obs_offsets[e]), int(seq.obs_offsets[e + 1])
            true_ids_at[int(t)] = seq.obs_true_ids[a:b].tolist()
    events += [(int(t), 2, i) for i, t in enumerate(seq.epoch_stamps_ns)]
    events.sort()
    controls = seq.controls.tolist()
    for stamp, kind, i in events:
        if kind == 0:
            yield Control(stamp_ns=stamp, seq=i, u=controls[i])
        elif kind == 1:
            x, y, th = (float(v) for v in seq.truth_poses[i])  # type: ignore[index]
            yield GroundTruth(
                stamp_ns=stamp,
                seq=i,
                x=x,
                y=y,
                theta=None if np.isnan(th) else th,
                observed_landmark_ids=true_ids_at.get(stamp),
            )
        else:
            z, ids = seq.epoch(i)
            yield Observations(
                stamp_ns=stamp,
                seq=i,
                observations=[
                    Observation(
                        range_m=float(r), bearing_rad=float(b), landmark_id=int(j) if (seq.has_ids and j >= 0) else None
                    )
                    for (r, b), j in zip(z.tolist(), ids.tolist())
                ],
            )


def write_sequence(path: str | Path, config: RunConfig, seq: Sequence, *, include_truth: bool = True) -> None:
    """Write a whole run as a log."""
    with LogWriter(path) as w:
        for msg in messages_from_sequence(config, seq, include_truth=include_truth):
            w.write(msg)


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's content."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def iter_messages_in_order(lg: Log) -> Iterable[Any]:
    """All input messages of a read log in stream order (for replay)."""
    seq = sequence_from_log(lg)
    assert lg.config is not None
    return messages_from_sequence(lg.config, seq)
