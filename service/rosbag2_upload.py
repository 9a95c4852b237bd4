"""ROS 2 MCAP bags read by the bounded, CRC-checking pass, and converted to sofastslam logs (docs/rosbag2.md).

:func:`read_bag_mcap` reads one ``.mcap`` file of a ROS 2 bag (MCAP profile ``ros2``, CDR
messages, ``ros2msg``/``ros2idl`` schemas) with :class:`service.mcap_guard.VerifiedMcap` (record
sizes capped, chunks decompressed only up to their declared size, CRCs checked) and decodes the
mapped topics with :class:`service.rosbag2_log.BagAssembler`. A decoding error found before the
pass ends is raised only once the pass is complete, so a corrupt file is reported as corrupt
(with its byte offset) rather than as a bad message. :func:`convert_bag_upload` writes the
result as a sofastslam log next to the upload; the service then checks that log like any other
(``service/uploads.py``).
"""

from __future__ import annotations

import logging
from pathlib import Path

from mcap.records import Channel

from .mcap_guard import GuardLimits, VerifiedMcap
from .mcap_guard_records import MCAP_MAGIC, RECORD_HEAD, McapCorrupt, parse
from .mcaplog import write_sequence
from .messages import MessageError
from .rosbag2_decode import BagError
from .rosbag2_log import BagAssembler, BagConversion, BagOptions, BagTopics, custom_data_from_yaml

__all__ = ["ROS2_PROFILE", "mcap_profile", "read_bag_mcap", "convert_bag_upload"]

log = logging.getLogger(__name__)

ROS2_PROFILE = "ros2"
_SCHEMA_FORMATS = {"ros2msg": "msg", "ros2idl": "idl"}


def mcap_profile(path: str | Path, max_record_bytes: int = 64 * 1024 * 1024) -> str | None:
    """The profile of an MCAP file's Header record (bounded read), or None when the file does not start like MCAP."""
    from mcap.records import Header

    with open(path, "rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            return None
        head = f.read(RECORD_HEAD.size)
        if len(head) < RECORD_HEAD.size:
            return None
        opcode, length = RECORD_HEAD.unpack(head)
        if opcode != 0x01 or length > min(max_record_bytes, 1 << 20):
            return None
        body = f.read(length)
    try:
        return parse(Header.read, body, "Header", len(MCAP_MAGIC)).profile
    except McapCorrupt:
        return None


def read_bag_mcap(
    path: str | Path,
    topics: BagTopics,
    options: BagOptions,
    limits: GuardLimits | None = None,
    *,
    label: str = "bag",
    mapping_hint: str = "--odom/--landmarks/--truth",
) -> BagConversion:
    """The run of one ROS 2 MCAP file; :class:`BagError` (bad bag) or :class:`McapCorrupt` (bad file).

    ``mapping_hint`` names how the caller's user maps topics (flags, or an upload's form fields).
    A bag error of a truncated file says where the file was cut.
    """
    vm = VerifiedMcap(path, limits)
    asm = BagAssembler(topics, label, stamps=options.stamps, mapping_hint=mapping_hint)
    registered: set[int] = set()
    mapped: dict[int, bool] = {}
    deferred: BagError | None = None
    for channel, message in vm.messages():
        if deferred is not None:
            continue  # finish the verified pass first: file corruption wins over a bad message
        try:
            if channel.id not in registered:
                registered.add(channel.id)
                mapped[channel.id] = _register(asm, vm, channel)
            if mapped[channel.id]:
                asm.add(channel.topic, message.log_time, message.data)
            else:
                asm.other_messages += 1  # not decoded
        except BagError as exc:
            deferred = exc
    if deferred is not None:
        raise deferred
    if vm.facts.profile != ROS2_PROFILE:
        log.info("%s: MCAP profile %r, read as a ROS 2 bag", label, vm.facts.profile)
    serialized = vm.facts.metadata.get("rosbag2", {}).get("serialized_metadata")
    custom = custom_data_from_yaml(serialized) if serialized else {}
    try:
        return asm.finish(options, custom)
    except BagError as exc:
        if not vm.facts.recovered:
            raise
        cut = f"inside the record at byte offset {vm.facts.cut_at}" if vm.facts.cut_at is not None else "between records"
        raise BagError(
            f"{exc} (the file is truncated: no footer, cut {cut} of {vm.facts.file_bytes} bytes; "
            f"only the {vm.facts.chunks} complete chunk(s) before the cut were read)"
        ) from None


def _register(asm: BagAssembler, vm: VerifiedMcap, channel: Channel) -> bool:
    schema = vm.schema_of(channel)
    if channel.topic not in asm.topics.roles():
        return asm.connection(channel.topic, schema.name if schema else "")  # counted as another topic
    if schema is None:
        raise BagError(f"{asm.label}: topic {channel.topic} has no schema; expected a ros2msg or ros2idl schema naming its type")
    fmt = _SCHEMA_FORMATS.get(schema.encoding)
    if fmt is None:
        raise BagError(
            f"{asm.label}: topic {channel.topic} has a {schema.encoding!r} schema; expected 'ros2msg' or 'ros2idl' (a ROS 2 bag)"
        )
    try:
        definition = bytes(schema.data).decode("utf-8")
    except UnicodeDecodeError:
        raise BagError(f"{asm.label}: topic {channel.topic}: the schema is not UTF-8 text; expected a message definition") from None
    return asm.connection(
        channel.topic,
        schema.name,
        serialization=channel.message_encoding,
        definition=definition or None,
        definition_format=fmt,
    )


def convert_bag_upload(
    path: Path,
    dest: Path,
    topics: BagTopics,
    options: BagOptions,
    limits: GuardLimits,
    *,
    label: str = "upload",
) -> BagConversion:
    """Convert the uploaded bag ``path`` into the sofastslam log ``dest``; raises :class:`BagError`."""
    conv = read_bag_mcap(path, topics, options, limits, label=label, mapping_hint="the form fields odom, landmarks, truth")
    try:
        write_sequence(dest, conv.config, conv.sequence)
    except MessageError as exc:
        raise BagError(f"{label}: the bag's data do not make a valid log: {exc}") from None
    log.info("%s: ROS 2 bag converted (%d controls, %d epochs)", label, conv.sequence.n_controls, conv.sequence.n_epochs)
    return conv
