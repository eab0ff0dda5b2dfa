"""The rosbag2 layout of a ``natnav record --ros2`` file (pure).

rosbag2's MCAP storage (Jazzy) reads a file whose header profile is ``ros2``, whose
every channel has a ``ros2msg`` schema (name ``pkg/msg/Name``, the definition with
its dependencies) and ``cdr`` message encoding, with channel metadata
``offered_qos_profiles`` (YAML) and ``topic_type_hash`` (RIHS01), and an MCAP
metadata record ``rosbag2`` whose ``serialized_metadata`` is the bag's metadata.yaml
(version 9). ``ros2 bag`` refuses a file whose topics mix serialization formats, so
in this layout natnav's raw samples are CDR too: each is a
``natnav_msgs/msg/RawSample`` (Zenoh key + natnav payload bytes) on the topic
``/natnav_raw/<key>``, which ``natnav report`` and ``natnav replay`` unwrap
(:func:`raw_of`) and which ``ros2 bag play`` skips with a warning (its type is not
installed on a ROS 2 machine). The ROS 2 presentation topics are those of the live
presentation (:mod:`protocol.ros2.topics`), from the same conversions.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field

import numpy as np
from rosbags.interfaces import Qos

from protocol.ros2 import cdr
from protocol.ros2.rmw_zenoh import ROS_DISTRO, fully_qualified_name, qos
from protocol.ros2.topics import Topic

#: MCAP header profile rosbag2 and rosbags require.
PROFILE = "ros2"
#: rosbag2 metadata version written (Jazzy's).
BAG_VERSION = 9
#: Prefix of the raw natnav topics.
RAW_PREFIX = "/natnav_raw"
#: Channel metadata key holding the exact Zenoh key of a raw topic.
META_KEY = "natnav.key"
#: QoS recorded for the raw topics.
RAW_QOS = qos(100)


@dataclass(frozen=True)
class ChannelSpec:
    """An MCAP channel of the rosbag2 layout: topic, schema and channel metadata."""

    topic: str
    schema: cdr.SchemaText
    metadata: dict[str, str]


def qos_yaml(profile: Qos) -> str:
    """``offered_qos_profiles`` of a channel: the v9 YAML list (written as JSON, which
    YAML parsers read)."""
    # here, not at the top: rosbags.rosbag2 pulls in ~100 modules (its sqlite3 and mcap
    # storages, ruamel.yaml, zstd), ~8 MiB of every recorder's RSS, and only a rosbag2
    # recording needs it
    from rosbags.rosbag2.metadata import dump_qos_v9

    return json.dumps(dump_qos_v9([profile]))


def _channel(topic: str, msgtype: str, profile: Qos, **extra: str) -> ChannelSpec:
    return ChannelSpec(topic, cdr.schema(msgtype), {
        "offered_qos_profiles": qos_yaml(profile), "topic_type_hash": cdr.type_hash(msgtype),
        **extra})


def raw_topic(key: str) -> str:
    """ROS 2 topic name of the raw channel of Zenoh key ``key``."""
    tokens = [re.sub(r"[^A-Za-z0-9_]", "_", t) or "_" for t in key.split("/")]
    tokens = [f"_{t}" if t[0].isdigit() else t for t in tokens]
    return f"{RAW_PREFIX}/{'/'.join(tokens)}"


def raw_channel(key: str, natnav_metadata: dict[str, str]) -> ChannelSpec:
    """The channel of the raw samples of ``key``."""
    return _channel(raw_topic(key), cdr.RAW_SAMPLE, RAW_QOS, **natnav_metadata,
                    **{META_KEY: key})


def raw_sample(key: str, payload: bytes) -> bytes:
    """CDR of one raw sample."""
    msg = cdr.msgtype(cdr.RAW_SAMPLE)(key=key, payload=np.frombuffer(payload, dtype=np.uint8))
    return cdr.serialize(msg, cdr.RAW_SAMPLE)


def raw_of(data: bytes) -> tuple[str, bytes]:
    """``(key, natnav payload)`` of a raw sample's CDR (raises ``DecodeError``)."""
    msg = cdr.deserialize(data, cdr.RAW_SAMPLE)
    return str(msg.key), bytes(msg.payload)


def presentation_channel(topic: Topic, namespace: str) -> ChannelSpec:
    """The channel of a presentation topic."""
    return _channel(fully_qualified_name(topic.name, namespace), topic.msgtype, topic.qos)


@dataclass
class BagStats:
    """What the metadata needs: per-topic counts and the log-time span."""

    counts: dict[str, int] = field(default_factory=dict)
    types: dict[str, str] = field(default_factory=dict)
    qos: dict[str, str] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None

    def add(self, spec: ChannelSpec, log_time_ns: int) -> None:
        self.counts[spec.topic] = self.counts.get(spec.topic, 0) + 1
        self.types[spec.topic] = spec.schema.name
        self.qos[spec.topic] = spec.metadata["offered_qos_profiles"]
        self.start_ns = log_time_ns if self.start_ns is None else min(self.start_ns, log_time_ns)
        self.end_ns = log_time_ns if self.end_ns is None else max(self.end_ns, log_time_ns)


def bag_metadata(stats: BagStats, file_name: str) -> str:
    """The ``serialized_metadata`` of the ``rosbag2`` record (metadata.yaml, version 9)."""
    start = stats.start_ns or 0
    duration = (stats.end_ns or start) - start
    total = sum(stats.counts.values())
    topics = [{"topic_metadata": {
        "name": t, "type": stats.types[t], "serialization_format": cdr.MESSAGE_ENCODING,
        "offered_qos_profiles": json.loads(stats.qos[t]),
        "type_description_hash": cdr.type_hash(stats.types[t])},
        "message_count": n} for t, n in sorted(stats.counts.items())]
    return json.dumps({
        "version": BAG_VERSION, "storage_identifier": "mcap",
        "duration": {"nanoseconds": duration},
        "starting_time": {"nanoseconds_since_epoch": start},
        "message_count": total, "topics_with_message_count": topics,
        "compression_format": "", "compression_mode": "",
        "relative_file_paths": [file_name],
        "files": [{"path": file_name, "starting_time": {"nanoseconds_since_epoch": start},
                   "duration": {"nanoseconds": duration}, "message_count": total}],
        "custom_data": {}, "ros_distro": ROS_DISTRO,
    })
