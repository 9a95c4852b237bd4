"""rmw_zenoh's wire conventions: topic key expressions, liveliness tokens and the attachment.

As rmw_zenoh (the ROS 2 middleware on Zenoh) lays them out (its ``docs/design.md`` and
``liveliness_utils.cpp``; summarised in docs/ros2.md):

- a topic's data key is ``<domain>/<topic without leading or trailing slash>/<dds type>/<type hash>``,
  e.g. ``0/robot1/odom/nav_msgs::msg::dds_::Odometry_/RIHS01_3cc9...``;
- every node, publisher and subscription declares a liveliness token under ``@ros2_lv``:
  ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN|MP|MS>/<enclave>/<namespace>/<node name>``
  and, for MP/MS, ``/<mangled topic>/<dds type>/<type hash>/<qos>``, where ``/`` in a name is
  written ``%`` and an empty enclave or namespace is ``%``; the QoS part lists only what differs
  from the default profile (reliable, volatile, keep last 10): ``::,:,:,:,,`` is the default;
- each sample carries an attachment, serialised with zenoh-ext's serializer: ``int64 sequence
  number, int64 source timestamp [ns], 16-byte gid`` (33 bytes, current rmw_zenoh), or the
  same with a name string before each field (77 bytes, earlier releases). Both are read; the short
  one is written.

Serialisation of the attachment uses ``zenoh.ext`` (the same serializer rmw_zenoh's zenoh-cpp
uses), not hand-packed bytes.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

import zenoh
import zenoh.ext as zext

from .ros2_types import Ros2TypeError, dds_type_name, ros_type_name

__all__ = [
    "ADMIN_SPACE",
    "GID_SIZE",
    "DEFAULT_QOS",
    "Attachment",
    "AttachmentError",
    "TopicKey",
    "topic_key",
    "parse_topic_key",
    "mangle",
    "node_token",
    "entity_token",
    "encode_attachment",
    "decode_attachment",
    "make_gid",
]

ADMIN_SPACE = "@ros2_lv"
GID_SIZE = 16
DEFAULT_QOS = "::,:,:,:,,"
"""The QoS part of a token for the default profile (reliable, volatile, keep last 10)."""
TRANSIENT_LOCAL_DEPTH_1_QOS = ":1:,1:,:,:,,"
"""Transient local, keep last 1 (``/tf_static``'s profile)."""

_JAZZY_NAMES = ("sequence_number", "source_timestamp", "source_gid")


class AttachmentError(ValueError):
    """An rmw_zenoh attachment that is missing or not in either known layout."""


@dataclass(frozen=True)
class Attachment:
    sequence_number: int
    source_timestamp_ns: int
    gid: bytes


@dataclass(frozen=True)
class TopicKey:
    """A parsed data key: domain, topic (no leading slash), ROS type name and RIHS01 hash."""

    domain: int
    topic: str
    typename: str
    type_hash: str


def topic_key(domain: int, topic: str, typename: str, type_hash: str) -> str:
    """The data key expression of a topic (``topic`` with or without its leading slash)."""
    return f"{domain}/{topic.strip('/')}/{dds_type_name(typename)}/{type_hash}"


def parse_topic_key(key: str) -> TopicKey:
    """The inverse of :func:`topic_key`; ``ValueError`` naming the expected layout otherwise."""
    parts = key.split("/")
    if len(parts) < 4 or not parts[0].isdigit() or not all(parts[1:-2]):
        raise ValueError(f"key {key!r}: expected <domain>/<topic>/<dds type>/<type hash>")
    try:
        typename = ros_type_name(parts[-2])
    except Ros2TypeError as exc:
        raise ValueError(f"key {key!r}: {exc}") from None
    return TopicKey(int(parts[0]), "/".join(parts[1:-2]), typename, parts[-1])


def mangle(name: str) -> str:
    """A ROS name as one key chunk: ``/`` -> ``%``; empty -> ``%``."""
    return name.replace("/", "%") if name else "%"


def node_token(domain: int, zid: str, node_id: int, namespace: str, node_name: str, enclave: str = "") -> str:
    """The liveliness key of a node (``NN``); ``namespace`` like ``/robot1`` or ``""``."""
    ns = mangle(f"/{namespace.strip('/')}" if namespace.strip("/") else "")
    return f"{ADMIN_SPACE}/{domain}/{zid}/{node_id}/{node_id}/NN/{mangle(enclave)}/{ns}/{node_name}"


def entity_token(
    kind: str, domain: int, zid: str, node_id: int, entity_id: int, namespace: str, node_name: str,
    topic: str, typename: str, type_hash: str, qos: str = DEFAULT_QOS, enclave: str = "",
) -> str:
    """The liveliness key of a publisher (``kind="MP"``) or subscription (``"MS"``) of ``topic``."""
    if kind not in ("MP", "MS"):
        raise ValueError(f"entity kind {kind!r}: expected 'MP' (publisher) or 'MS' (subscription)")
    ns = mangle(f"/{namespace.strip('/')}" if namespace.strip("/") else "")
    return (
        f"{ADMIN_SPACE}/{domain}/{zid}/{node_id}/{entity_id}/{kind}/{mangle(enclave)}/{ns}/{node_name}/"
        f"{mangle('/' + topic.strip('/'))}/{dds_type_name(typename)}/{type_hash}/{qos}"
    )


def make_gid(zid: str, entity_id: int) -> bytes:
    """A 16-byte gid unique to (session, entity), as rmw_zenoh derives one per entity."""
    return hashlib.sha256(f"{zid}/{entity_id}".encode()).digest()[:GID_SIZE]


def encode_attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """The 33-byte attachment (int64, int64, 16 bytes) via zenoh-ext's serializer."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"gid: expected {GID_SIZE} bytes, got {len(gid)}")
    return zext.z_serialize((zext.Int64(sequence_number), zext.Int64(source_timestamp_ns), bytes(gid))).to_bytes()


def decode_attachment(raw: Any) -> Attachment:
    """An :class:`Attachment` from either layout; :class:`AttachmentError` naming both otherwise."""
    if raw is None:
        raise AttachmentError("no attachment; expected rmw_zenoh's (sequence number, source timestamp, gid)")
    data = bytes(raw.to_bytes() if hasattr(raw, "to_bytes") else raw)
    try:
        if len(data) == 8 + 8 + 1 + GID_SIZE and data[16] == GID_SIZE:
            seq, stamp, gid = zext.z_deserialize(tuple[zext.Int64, zext.Int64, bytes], zenoh.ZBytes(data))
            return Attachment(int(seq), int(stamp), bytes(gid))
        if data[:1] == bytes([len(_JAZZY_NAMES[0])]) and data[1:16] == _JAZZY_NAMES[0].encode():
            n1, seq, n2, stamp, n3, gid = zext.z_deserialize(
                tuple[str, zext.Int64, str, zext.Int64, str, bytes], zenoh.ZBytes(data)
            )
            if (n1, n2, n3) == _JAZZY_NAMES and len(gid) == GID_SIZE:
                return Attachment(int(seq), int(stamp), bytes(gid))
    except (zext.ZDeserializeError, ValueError, TypeError):
        pass
    raise AttachmentError(
        f"attachment of {len(data)} bytes: expected rmw_zenoh's layout, 33 bytes (int64 sequence number, "
        "int64 source timestamp, 16-byte gid) or the same with field names (earlier rmw_zenoh)"
    )
