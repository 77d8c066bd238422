"""ROS 2 topics on zenoh, as ``rmw_zenoh`` lays them out: key expressions and CDR payloads.

A ROS 2 node running with ``RMW_IMPLEMENTATION=rmw_zenoh_cpp`` publishes each message of a topic
as one zenoh put on the key

    ``<domain_id>/<topic name without its leading slash>/<DDS type name>/<type hash>``

for example ``0/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_<64 hex digits>``
(``rmw_zenoh_cpp``'s ``liveliness_utils.cpp``: the topic's key is the domain id, the name with
slashes stripped at both ends, the type and its hash joined by ``/``). The type is the DDS-mangled
name (``<package>::msg::dds_::<Type>_``); the hash is the REP-2011 ``RIHS01_`` hash of the type
on Iron and later, and ``TypeHashNotSupported`` on Humble. The payload is the message in CDR,
with its 4-byte encapsulation header, as ``rosbags`` writes it; rmw_zenoh adds an attachment
(sequence number, source timestamp, publisher gid) that a reader may ignore.

:func:`subscription_key` matches any hash (``*``), so one subscriber reads a topic from every
ROS 2 distribution. :func:`topic_key` gives the full key, for a publisher (tests, a bridge).
``rosbags`` is imported on use (``pip install 'kcfed[ros]'``); this module loads no zenoh.
"""

from __future__ import annotations

from functools import cache
from typing import Any

from kcfed.errors import KcfedError

__all__ = [
    "JOINT_STATE",
    "STRING",
    "dds_type_name",
    "decode",
    "encode",
    "message_types",
    "subscription_key",
    "topic_key",
    "type_hash",
]

JOINT_STATE = "sensor_msgs/msg/JointState"
STRING = "std_msgs/msg/String"


@cache
def _typestore() -> Any:
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise KcfedError("reading ROS 2 messages needs rosbags: pip install 'kcfed[ros]'") from exc
    return get_typestore(Stores.ROS2_JAZZY)


def _topic(topic: str) -> str:
    name = topic.removeprefix("/").removesuffix("/")
    if not name or any(not part for part in name.split("/")) or any(c in name for c in "*$?#"):
        raise ValueError(f"not a ROS 2 topic name: {topic!r}")
    return name


def dds_type_name(msgtype: str) -> str:
    """``sensor_msgs/msg/JointState`` -> ``sensor_msgs::msg::dds_::JointState_``."""
    parts = msgtype.split("/")
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"not a ROS 2 message type: {msgtype!r}")
    pkg, kind, name = parts
    return f"{pkg}::{kind}::dds_::{name}_"


def type_hash(msgtype: str) -> str:
    """The REP-2011 hash rmw_zenoh puts in the key on Iron and later (``RIHS01_...``)."""
    return str(_typestore().hash_rihs01(msgtype))


def topic_key(topic: str, msgtype: str = JOINT_STATE, *, domain_id: int = 0,
              hash_: str | None = None) -> str:
    """The key rmw_zenoh publishes ``topic`` on (``hash_`` default: :func:`type_hash`)."""
    return (f"{int(domain_id)}/{_topic(topic)}/{dds_type_name(msgtype)}/"
            f"{type_hash(msgtype) if hash_ is None else hash_}")


def subscription_key(topic: str, msgtype: str = JOINT_STATE, *, domain_id: int = 0) -> str:
    """A key expression matching ``topic`` of ``msgtype`` from any distribution (any hash)."""
    return f"{int(domain_id)}/{_topic(topic)}/{dds_type_name(msgtype)}/*"


def decode(payload: bytes | bytearray | memoryview, msgtype: str = JOINT_STATE) -> Any:
    """A CDR payload as a ``rosbags`` message object; :class:`ValueError` if it is not one."""
    try:
        return _typestore().deserialize_cdr(bytes(payload), msgtype)
    except KcfedError:
        raise
    except Exception as exc:  # rosbags raises several kinds on truncated or foreign bytes
        raise ValueError(f"not a CDR {msgtype}: {exc}") from exc


def encode(msg: Any, msgtype: str = JOINT_STATE) -> bytes:
    """``msg`` (a ``rosbags`` message object) as CDR bytes, as rmw_zenoh puts them."""
    return bytes(_typestore().serialize_cdr(msg, msgtype))


def message_types() -> Any:
    """The ``rosbags`` typestore's message classes (``types["sensor_msgs/msg/JointState"]``)."""
    return _typestore().types
