"""ROS 2 message types for the service: a rosbags type store, CDR, DDS names and RIHS01 type hashes.

One :class:`rosbags.typesys.store.Typestore` holds the standard ROS 2 types of a distribution
(default Jazzy, the first LTS with rmw_zenoh as a tier-1 middleware) plus this project's interface
package ``sofastslam_msgs`` (``service/ros2_msgs/sofastslam_msgs/msg/*.msg`` in the repository, a real ROS 2
package: docs/ros2.md). Serialisation is rosbags' CDR (little-endian, with the 4-byte
encapsulation header), never hand-written. Type hashes are computed from the type definitions
(REP 2011: SHA-256 of the type description, ``RIHS01_<hex>``) by rosbags'
``Typestore.hash_rihs01``; tests check them against hashes rmw_zenoh publishes for standard
types. Names on the wire (rmw_zenoh key expressions) use the DDS type name
``pkg::msg::dds_::Type_`` (:func:`dds_type_name`).
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path
from typing import Any

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

__all__ = [
    "DEFAULT_DISTRO",
    "INTERFACE_PACKAGE",
    "INTERFACE_DIR",
    "RANGE_BEARING_ARRAY",
    "ODOMETRY",
    "TWIST_STAMPED",
    "POSE_STAMPED",
    "POSE_WITH_COVARIANCE_STAMPED",
    "PATH",
    "MARKER_ARRAY",
    "TF_MESSAGE",
    "SERVICE_TYPES",
    "Ros2TypeError",
    "typestore",
    "type_hash",
    "type_hashes",
    "dds_type_name",
    "ros_type_name",
    "serialize",
    "deserialize",
    "msg_class",
]

log = logging.getLogger(__name__)

DEFAULT_DISTRO = "jazzy"
INTERFACE_PACKAGE = "sofastslam_msgs"
INTERFACE_DIR = Path(__file__).resolve().parent / "ros2_msgs" / INTERFACE_PACKAGE
"""The interface package in the repository (package.xml, CMakeLists.txt, msg/*.msg)."""

RANGE_BEARING_ARRAY = f"{INTERFACE_PACKAGE}/msg/RangeBearingArray"
ODOMETRY = "nav_msgs/msg/Odometry"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_WITH_COVARIANCE_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
PATH = "nav_msgs/msg/Path"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"

SERVICE_TYPES: tuple[str, ...] = (
    ODOMETRY, TWIST_STAMPED, POSE_STAMPED, RANGE_BEARING_ARRAY,  # inputs
    POSE_WITH_COVARIANCE_STAMPED, PATH, MARKER_ARRAY, TF_MESSAGE,  # outputs
)
"""Every type the service reads or writes."""

_STORES = {
    "humble": Stores.ROS2_HUMBLE,
    "iron": Stores.ROS2_IRON,
    "jazzy": Stores.ROS2_JAZZY,
    "kilted": Stores.ROS2_KILTED,
}


class Ros2TypeError(ValueError):
    """A ROS 2 type that is unknown, or bytes that are not a valid CDR message of the type."""


def _interface_types(msg_dir: Path) -> dict[str, Any]:
    """Parse every ``msg/*.msg`` of the interface package into rosbags type definitions."""
    files = sorted(msg_dir.glob("*.msg"))
    if not files:
        raise Ros2TypeError(
            f"no .msg files in {msg_dir}; expected the interface package {INTERFACE_PACKAGE} (docs/ros2.md)"
        )
    types: dict[str, Any] = {}
    for f in files:
        types.update(get_types_from_msg(f.read_text(encoding="utf-8"), f"{INTERFACE_PACKAGE}/msg/{f.stem}"))
    return types


@functools.lru_cache(maxsize=None)
def typestore(distro: str = DEFAULT_DISTRO) -> Typestore:
    """The type store of ``distro`` (humble, iron, jazzy, kilted) with ``sofastslam_msgs`` registered."""
    store_id = _STORES.get(distro)
    if store_id is None:
        raise Ros2TypeError(f"unknown ROS 2 distribution {distro!r}; expected one of {sorted(_STORES)}")
    store = get_typestore(store_id)
    store.register(_interface_types(INTERFACE_DIR / "msg"))
    return store


def _known(store: Typestore, typename: str) -> None:
    if typename not in store.types:
        raise Ros2TypeError(f"unknown ROS 2 type {typename!r}; expected a type like 'nav_msgs/msg/Odometry'")


@functools.lru_cache(maxsize=256)
def type_hash(typename: str, distro: str = DEFAULT_DISTRO) -> str:
    """The RIHS01 type hash of ``typename`` (``RIHS01_`` + 64 hex digits), computed from its definition."""
    store = typestore(distro)
    _known(store, typename)
    return store.hash_rihs01(typename)


def type_hashes(distro: str = DEFAULT_DISTRO, typenames: tuple[str, ...] = SERVICE_TYPES) -> dict[str, str]:
    """``{typename: RIHS01 hash}`` of every type the service uses (or of ``typenames``)."""
    return {t: type_hash(t, distro) for t in typenames}


def dds_type_name(typename: str) -> str:
    """``nav_msgs/msg/Odometry`` -> ``nav_msgs::msg::dds_::Odometry_`` (the name in rmw_zenoh keys)."""
    parts = typename.split("/")
    if len(parts) != 3 or not all(parts):
        raise Ros2TypeError(f"ROS 2 type name {typename!r}: expected 'package/msg/Type'")
    pkg, kind, name = parts
    return f"{pkg}::{kind}::dds_::{name}_"


def ros_type_name(dds_name: str) -> str:
    """The inverse of :func:`dds_type_name`: ``nav_msgs::msg::dds_::Odometry_`` -> ``nav_msgs/msg/Odometry``."""
    parts = dds_name.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_") or len(parts[3]) < 2:
        raise Ros2TypeError(f"DDS type name {dds_name!r}: expected 'package::msg::dds_::Type_'")
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


def msg_class(typename: str, distro: str = DEFAULT_DISTRO) -> Any:
    """The rosbags message class of ``typename`` (a dataclass; build messages with it)."""
    store = typestore(distro)
    _known(store, typename)
    return store.types[typename]


def serialize(msg: Any, typename: str, distro: str = DEFAULT_DISTRO) -> bytes:
    """CDR bytes (little-endian, with the encapsulation header) of a rosbags message object."""
    return bytes(typestore(distro).serialize_cdr(msg, typename))


def deserialize(data: bytes | memoryview, typename: str, distro: str = DEFAULT_DISTRO) -> Any:
    """A rosbags message object from CDR ``data``; :class:`Ros2TypeError` when the bytes are not one.

    rosbags raises a variety of exceptions on bad input (struct errors, index errors, unicode
    errors, ...); every one becomes a :class:`Ros2TypeError` naming the type. rosbags rejects
    trailing bytes beyond CDR's alignment padding (at most 3) itself.
    """
    store = typestore(distro)
    _known(store, typename)
    raw = bytes(data)
    if len(raw) < 4 or raw[0] != 0 or raw[1] not in (0, 1):
        raise Ros2TypeError(
            f"{typename}: expected CDR bytes starting with an encapsulation header 00 00 or 00 01, "
            f"got {raw[:4].hex() or 'nothing'}"
        )
    try:
        return store.deserialize_cdr(raw, typename)
    except Exception as exc:  # noqa: BLE001 - rosbags raises many kinds on malformed bytes
        raise Ros2TypeError(f"{typename}: malformed CDR ({type(exc).__name__}: {exc})") from None
