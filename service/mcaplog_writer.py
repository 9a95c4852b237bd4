"""The writer of the project's MCAP log format (``service.mcaplog``, which re-exports everything here).

Channels are ``json`` with ``jsonschema`` schemas named ``sofastslam.<Type>``, one topic per message
type (:data:`TOPICS`); ``log_time = publish_time = stamp_ns``; the run config also goes into the
metadata record ``sofastslam``. The reader, the format's doc and the sequence conversions are in
``service.mcaplog``. Pre-encoded records go in one by one (:meth:`LogWriter.write_raw`) or many at
once (:meth:`LogWriter.write_raw_many`); in the recorder's writer process both are collected and
added in bulk, the same bytes (docs/recording.md, "How the writer encodes").
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import IO, Any, Sequence

import numpy as np
from mcap.writer import CompressionType, Writer

from .messages import SCHEMA_NAMES, Control, GroundTruth, Observations, RunConfig, TrueMap, schema_bytes

__all__ = ["TOPICS", "LIBRARY", "DRAIN_AT", "LogError", "LogWriter"]

TOPICS: dict[str, type] = {
    "/config": RunConfig,
    "/control": Control,
    "/observations": Observations,
    "/truth": GroundTruth,
    "/truth/map": TrueMap,
}
_TOPIC_OF = {v: k for k, v in TOPICS.items()}

LIBRARY = "sofastslam"
_U64 = (1 << 64) - 1
#: records collected before they are handed to ``fast_add_many`` (a few chunks of the recorder's 256 KiB)
DRAIN_AT = 4096


class LogError(ValueError):
    """The file is not a readable sofastslam MCAP log; the text says what was expected."""


class LogWriter:
    """Write a sofastslam MCAP log.

    ``chunk_size`` bounds what a crash loses (the open chunk lives in memory until it fills
    or :meth:`flush` runs). Use as a context manager; :meth:`close` finishes the file.
    """

    def __init__(
        self,
        target: str | Path | IO[bytes],
        *,
        chunk_size: int = 256 * 1024,
        compression: CompressionType = CompressionType.ZSTD,
    ) -> None:
        if isinstance(target, (str, Path)):
            self._file: IO[bytes] = open(target, "wb")
            self._owns = True
        else:
            self._file = target
            self._owns = False
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=compression)
        self._writer.start(profile="", library=LIBRARY)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._seq: Counter[int] = Counter()  # each channel's next sequence number
        # records collected for fast_add_many (see write_raw), in order
        self._p_cids: list[int] = []
        self._p_stamps: list[int] = []
        self._p_payloads: list[bytes] = []
        self._closed = False

    # -- channels -------------------------------------------------------------------
    def add_channel(
        self, topic: str, schema_name: str, schema: dict[str, Any] | bytes, metadata: dict[str, str] | None = None
    ) -> int:
        """Register a JSON channel with a jsonschema schema (idempotent per topic)."""
        if topic in self._channels:
            return self._channels[topic]
        self._drain()  # the channel record goes into the open chunk: after what was written before
        if schema_name not in self._schemas:
            data = schema if isinstance(schema, bytes) else json.dumps(schema, sort_keys=True).encode()
            self._schemas[schema_name] = self._writer.register_schema(
                name=schema_name, encoding="jsonschema", data=data
            )
        cid = self._writer.register_channel(
            topic=topic, message_encoding="json", schema_id=self._schemas[schema_name], metadata=metadata or {}
        )
        self._channels[topic] = cid
        return cid

    def _channel_for(self, msg_type: type) -> int:
        topic = _TOPIC_OF[msg_type]
        if topic not in self._channels:
            self.add_channel(topic, SCHEMA_NAMES[msg_type], schema_bytes(msg_type))
        return self._channels[topic]

    # -- messages -------------------------------------------------------------------
    #: ``fast_add(writer, channel_id, stamp, data, sequence)``: set in the recorder's writer process by
    #: :func:`service.recorder_fast.install_fast_add_message` (the same bytes); None: the library's add_message
    fast_add: Any = None
    #: ``fast_add_many(writer, channel_ids, stamps, payloads, sequences)``: set in the recorder's writer
    #: process by :func:`service.recorder_fast.install_fast_add_message` (the same bytes as adding the
    #: records one by one). With it, ``write_raw`` and ``write_raw_many`` collect their (checked) records
    #: and hand them over :data:`DRAIN_AT` at a time, and before anything else touches the file
    #: (docs/recording.md, "How the writer encodes"); None: each record is added when written
    fast_add_many: Any = None

    def channel_id(self, topic: str) -> int:
        """The id of registered ``topic`` (KeyError otherwise), for :meth:`write_checked`."""
        return self._channels[topic]

    def write_raw(self, topic: str, stamp_ns: int, data: bytes) -> None:
        """Write pre-encoded JSON ``data`` on a registered ``topic`` (KeyError otherwise)."""
        cid = self._channels[topic]
        if self.fast_add_many is not None:
            stamp = stamp_ns if type(stamp_ns) is int else int(stamp_ns)
            if not 0 <= stamp <= _U64:
                raise ValueError(f"write_raw: expected a stamp in 0..2**64-1, got {stamp}")
            if not isinstance(data, bytes):
                raise ValueError(f"write_raw: expected bytes, got {type(data).__name__}")
            self._p_cids.append(cid)
            self._p_stamps.append(stamp)
            self._p_payloads.append(data)
            if len(self._p_payloads) >= DRAIN_AT:
                self._drain()
            return
        seq = self._seq[cid]
        self._seq[cid] = seq + 1
        fast = self.fast_add
        if fast is not None:
            fast(self._writer, cid, int(stamp_ns), data, seq)
            return
        self._writer.add_message(channel_id=cid, log_time=int(stamp_ns), publish_time=int(stamp_ns), data=data,
                                 sequence=seq)

    def write_raw_many(self, topics: Sequence[str], stamps_ns: Sequence[int], payloads: Sequence[bytes]) -> None:
        """Write pre-encoded JSON ``payloads[i]`` on the registered ``topics[i]`` at ``stamps_ns[i]``, in order.

        The file is byte for byte what ``write_raw`` of each record in order writes (the same
        records, sequences, chunks and indices). Everything is checked before anything is
        written: a topic that is not registered raises KeyError, a stamp outside 0..2**64-1 or a
        payload that is not bytes ValueError, and then nothing of the call is written.
        """
        n = len(topics)
        if len(stamps_ns) != n or len(payloads) != n:
            raise ValueError(f"write_raw_many: expected as many stamps and payloads as topics ({n}), "
                             f"got {len(stamps_ns)} stamps and {len(payloads)} payloads")
        if n == 0:
            return
        missing = set(topics).difference(self._channels)
        if missing:
            raise KeyError(f"write_raw_many: topic {sorted(missing)[0]!r} is not registered")
        stamps = stamps_ns.tolist() if isinstance(stamps_ns, np.ndarray) else stamps_ns
        if set(map(type, stamps)) != {int}:
            stamps = list(map(int, stamps))  # as write_raw's int(stamp_ns)
        if min(stamps) < 0 or max(stamps) > _U64:
            raise ValueError("write_raw_many: expected stamps in 0..2**64-1")
        kinds = set(map(type, payloads))
        if kinds != {bytes} and not all(issubclass(k, bytes) for k in kinds):
            raise ValueError("write_raw_many: expected every payload to be bytes")
        self.write_checked(list(map(self._channels.__getitem__, topics)), stamps, payloads)

    def write_checked(self, cids: Sequence[int], stamps: Sequence[int], payloads: Sequence[bytes]) -> None:
        """:meth:`write_raw_many` of records the caller has checked: ``cids`` registered channel ids
        (:meth:`channel_id`), ``stamps`` ints in 0..2**64-1, ``payloads`` bytes (service/recorder_bulk.py
        checks its items whole before it writes any record of them)."""
        if self.fast_add_many is not None:
            self._p_cids.extend(cids)
            self._p_stamps.extend(stamps)
            self._p_payloads.extend(payloads)
            if len(self._p_payloads) >= DRAIN_AT:
                self._drain()
            return
        add, seq = self._writer.add_message, self._seq
        for cid, t, data in zip(cids, stamps, payloads):
            s = seq[cid]
            seq[cid] = s + 1
            add(channel_id=cid, log_time=t, publish_time=t, data=data, sequence=s)

    def _drain(self) -> None:
        """Hand the collected records to ``fast_add_many``, each channel's sequence counting on from where it
        was: the records sorted by channel (stable), each channel's run numbered from its next sequence."""
        payloads = self._p_payloads
        if not payloads:
            return
        cids = np.array(self._p_cids, dtype=np.int64)
        stamps = self._p_stamps
        self._p_cids, self._p_stamps, self._p_payloads = [], [], []
        n = len(payloads)
        order = np.argsort(cids, kind="stable")
        by_channel = cids[order]
        starts = np.flatnonzero(np.concatenate(([True], by_channel[1:] != by_channel[:-1])))
        counts = np.diff(np.append(starts, n))
        chans = by_channel[starts].tolist()
        seq = self._seq
        first = np.array([seq[c] for c in chans], dtype=np.int64)
        seqs = np.empty(n, dtype=np.int64)
        seqs[order] = np.arange(n) + np.repeat(first - starts, counts)
        for c, k in zip(chans, counts.tolist()):
            seq[c] += k
        self.fast_add_many(self._writer, cids, np.asarray(stamps, dtype=np.uint64), payloads, seqs)

    def write(self, msg: RunConfig | Control | Observations | GroundTruth | TrueMap, stamp_ns: int | None = None) -> None:
        """Write one schema message on its topic."""
        cid = self._channel_for(type(msg))
        self._drain()
        if stamp_ns is None:
            stamp_ns = getattr(msg, "stamp_ns", None)
            if stamp_ns is None:  # RunConfig
                stamp_ns = msg.start_stamp_ns  # type: ignore[union-attr]
        self._writer.add_message(
            channel_id=cid,
            log_time=int(stamp_ns),
            publish_time=int(stamp_ns),
            data=msg.to_json(),
            sequence=self._seq[cid],
        )
        self._seq[cid] += 1
        if isinstance(msg, RunConfig):
            self._writer.add_metadata(
                "sofastslam",
                {
                    "run_config": msg.model_dump_json(),
                    "seed": "" if msg.seed is None else str(msg.seed),
                    "software_version": msg.software_version,
                },
            )

    def flush(self) -> None:
        """End the open chunk and flush it to the OS (bounds what a crash loses)."""
        self._drain()
        self._writer.flush()
        self._file.flush()

    def close(self) -> None:
        """Finish the file (summary, footer). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._drain()
        self._writer.finish()
        self._file.flush()
        if self._owns:
            self._file.close()

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
