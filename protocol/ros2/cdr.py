"""CDR codecs of ROS 2 message types, from ``rosbags`` (pure).

``rosbags`` ships the standard message types of ROS 2 Jazzy, serializes them to CDR
(little endian, with the 4-byte encapsulation header rmw_zenoh and rosbag2 carry), and
computes their RIHS01 type hashes (REP-2016) and rosbag2-style message definitions. No
CDR is written by hand here.

natnav's own type :data:`RAW_SAMPLE` (``natnav_msgs/msg/RawSample``: a Zenoh key and
the natnav payload bytes) carries natnav's raw samples in ROS 2 recordings
(docs/recording.md); it is registered in the same store.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Any

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from protocol.errors import DecodeError, EncodeError

#: rosbags' type store of the target release (protocol.ros2.rmw_zenoh.ROS_DISTRO).
STORE_ID = Stores.ROS2_JAZZY
#: natnav's raw-sample carrier type, for ROS 2 recordings.
RAW_SAMPLE = "natnav_msgs/msg/RawSample"
#: Its definition (ROS 2 .msg syntax).
RAW_SAMPLE_MSG = """\
# One natnav sample as received from Zenoh: its key expression and its payload, the
# natnav msgpack message byte for byte (protocol/messages.py).
string key
uint8[] payload
"""
#: The ``encoding`` of a rosbag2 MCAP schema and channel.
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"


@cache
def store() -> Typestore:
    """The type store (built once, ~0.3 s): Jazzy's standard types + natnav's."""
    ts = get_typestore(STORE_ID)
    ts.register(get_types_from_msg(RAW_SAMPLE_MSG, RAW_SAMPLE))
    return ts


def msgtype(typename: str) -> Any:
    """The message class of ``typename`` (``"geometry_msgs/msg/Pose"``)."""
    return store().types[typename]


def serialize(message: object, typename: str) -> bytes:
    """CDR bytes (encapsulation header + little-endian body) of ``message``.

    Raises :class:`EncodeError` when the message does not fit its type.
    """
    try:
        return bytes(store().serialize_cdr(message, typename))
    except Exception as exc:  # noqa: BLE001 - rosbags raises several kinds
        raise EncodeError(f"{typename}: {type(exc).__name__}: {exc}") from exc


def deserialize(data: bytes | memoryview, typename: str) -> Any:
    """The message of type ``typename`` in CDR ``data``; raises :class:`DecodeError`."""
    try:
        return store().deserialize_cdr(data, typename)
    except Exception as exc:  # noqa: BLE001 - truncated, bad header, bad string...
        raise DecodeError(f"{typename}: {type(exc).__name__}: {exc}") from exc


@cache
def type_hash(typename: str) -> str:
    """RIHS01 hash of ``typename`` (``RIHS01_<64 hex>``), as rosidl computes it."""
    return str(store().hash_rihs01(typename))


def dds_type_name(typename: str) -> str:
    """The DDS type name rmw_zenoh uses in keys and tokens.

    ``geometry_msgs/msg/Pose`` -> ``geometry_msgs::msg::dds_::Pose_``
    (``_create_type_name`` in rmw_zenoh_cpp's ``type_support_common.cpp``).
    """
    pkg, kind, name = typename.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


@dataclass(frozen=True)
class SchemaText:
    """An MCAP schema for rosbag2: ``name`` (``pkg/msg/Name``), ``encoding``
    (:data:`SCHEMA_ENCODING`) and ``data`` (the definition with its dependencies,
    separated by ``====...`` / ``MSG: pkg/Name`` lines, as rosbag2 writes it)."""

    name: str
    encoding: str
    data: bytes


@cache
def schema(typename: str) -> SchemaText:
    """The rosbag2 MCAP schema of ``typename``."""
    text, _ = store().generate_msgdef(typename, ros_version=2)
    return SchemaText(typename, SCHEMA_ENCODING, text.encode())
