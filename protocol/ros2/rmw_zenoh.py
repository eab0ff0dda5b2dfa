"""The wire format of ROS 2's Zenoh middleware, rmw_zenoh_cpp (pure).

Target release: ROS 2 **Jazzy**, rmw_zenoh_cpp **0.2.10** (its sources as released in
``ros2-gbp/rmw_zenoh-release`` tag ``upstream/0.2.10``; the files this module follows
are byte-identical in Kilted's 0.6.7). References below are to that tree:

- data key expression ``<domain_id>/<fully_qualified_name>/<type_name>/<type_hash>``:
  ``rmw_zenoh_cpp/src/detail/liveliness_utils.cpp`` (``TopicInfo::TopicInfo``, line 87)
  and ``docs/design.md`` ("Topic and Service name mapping to Zenoh key expressions");
- liveliness tokens of nodes (``NN``), publishers (``MP``) and subscriptions (``MS``):
  ``liveliness_utils.cpp`` (``Entity::Entity``, constants lines 122-131) and
  ``docs/design.md`` ("Graph Cache");
- the QoS string: ``qos_to_keyexpr`` in ``liveliness_utils.cpp``, with the defaults of
  ``rmw_zenoh_cpp/src/detail/qos.cpp`` (a value equal to the default is left empty);
- the entity GID: XXH3-128 of the liveliness token, low 64 bits then high 64 bits, little
  endian (``liveliness_utils.cpp`` lines 489-493);
- the attachment of every sample: int64 sequence number (from 1), int64 source timestamp
  (ns since the UNIX epoch, the publisher's clock), then the 16-byte GID with a one-byte
  length prefix (``attachment_helpers.cpp`` lines 70-72, ``zenoh::ext::Serializer``;
  ``docs/design.md`` "Publishers"). A sample without it is dropped by rmw_zenoh.

Names are ROS 2 names (``/natnav/pose``); the type name is the DDS one
(:func:`protocol.ros2.cdr.dds_type_name`); QoS values are rosbags' ``Qos`` (the same
numbering as ``rmw/types.h``).
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from enum import StrEnum

import xxhash
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)

from protocol.errors import DecodeError, EncodeError

#: The ROS 2 release whose rmw_zenoh format this module follows.
ROS_DISTRO = "jazzy"
#: rmw_zenoh_cpp release read for it (Kilted's 0.6.7 has the same format).
RMW_ZENOH_VERSION = "0.2.10"
#: Prefix of every liveliness token (a Zenoh hermetic chunk: ``**`` never matches it).
ADMIN_SPACE = "@ros2_lv"
#: ``ROS_DOMAIN_ID`` when none is set.
DEFAULT_DOMAIN_ID = 0
#: The SROS enclave of a node started without one.
DEFAULT_ENCLAVE = "/"
#: Length of an entity GID, bytes (``RMW_GID_STORAGE_SIZE``).
GID_SIZE = 16
#: rmw's infinite duration (``RMW_DURATION_INFINITE``: sec, nsec).
DURATION_INFINITE = QosTime(9223372036, 854775807)

_SLASH_REPLACEMENT = "%"
_QOS_DELIMITER = ":"
_QOS_COMPONENT_DELIMITER = ","
_ATTACHMENT = struct.Struct("<qqB16s")
_NAME_CHUNK = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class EntityKind(StrEnum):
    """The ``<entity_kind>`` chunk of a liveliness token."""

    NODE = "NN"
    PUBLISHER = "MP"
    SUBSCRIPTION = "MS"
    SERVICE = "SS"
    CLIENT = "SC"


def qos(depth: int, *, reliable: bool = True, transient_local: bool = False) -> Qos:
    """A keep-last QoS profile with infinite deadline, lifespan and lease (rclcpp's
    defaults but for depth, reliability and durability)."""
    return Qos(
        QosHistory.KEEP_LAST, depth,
        QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
        QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
        DURATION_INFINITE, DURATION_INFINITE, QosLiveliness.AUTOMATIC, DURATION_INFINITE,
        False,
    )


#: rmw_zenoh's default profile (``qos.cpp``): keep last 42, reliable, volatile, automatic
#: liveliness, infinite durations. A token leaves every value equal to it empty.
RMW_ZENOH_DEFAULT_QOS = qos(42)


def mangle(name: str) -> str:
    """A name as one key chunk: every ``/`` replaced by ``%`` (``mangle_name``)."""
    return name.replace("/", _SLASH_REPLACEMENT)


def demangle(chunk: str) -> str:
    """Inverse of :func:`mangle` (``demangle_name``)."""
    return chunk.replace(_SLASH_REPLACEMENT, "/")


def fully_qualified_name(name: str, namespace: str = "/") -> str:
    """The fully qualified ROS 2 name of topic ``name`` in ``namespace``.

    An absolute name (``/tf``) is kept; a relative one (``pose``) is put in the
    namespace (``/natnav/pose``). Raises ``ValueError`` for a name ROS 2 refuses
    (empty token, a token starting with a digit, characters outside ``[A-Za-z0-9_]``).
    """
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    fq = name if name.startswith("/") else f"{ns}/{name}"
    check_name(fq, "topic name")
    return fq


def check_name(fq: str, what: str) -> None:
    """Raise ``ValueError`` unless ``fq`` is an absolute ROS 2 name (``/a/b_c``)."""
    tokens = fq.split("/")
    if not fq.startswith("/") or fq.endswith("/") or any(
            not _NAME_CHUNK.match(t) for t in tokens[1:]):
        raise ValueError(f"{what} {fq!r} is not a valid absolute ROS 2 name "
                         "(tokens of [A-Za-z0-9_], not starting with a digit)")


def node_name_for(name: str) -> str:
    """A valid ROS 2 node name from a natnav node name (invalid characters -> ``_``)."""
    out = re.sub(r"[^A-Za-z0-9_]", "_", name) or "natnav"
    return f"_{out}" if out[0].isdigit() else out


def topic_key(domain_id: int, fq_name: str, dds_type: str, type_hash: str) -> str:
    """Key expression of a topic's samples: ``<domain>/<name>/<type>/<hash>``.

    The fully qualified name loses one leading and one trailing ``/``
    (``strip_slashes`` in ``liveliness_utils.cpp``).
    """
    name = fq_name[1:] if fq_name.startswith("/") else fq_name
    name = name[:-1] if name.endswith("/") else name
    return f"{domain_id}/{name}/{dds_type}/{type_hash}"


def _duration(value: QosTime, default: QosTime) -> str:
    sec = "" if value.sec == default.sec else str(value.sec)
    nsec = "" if value.nsec == default.nsec else str(value.nsec)
    return sec + _QOS_COMPONENT_DELIMITER + nsec


def qos_string(q: Qos) -> str:
    """The ``<qos>`` chunk of a token (``qos_to_keyexpr``): reliability, durability,
    history+depth, deadline, lifespan, liveliness+lease, values equal to
    :data:`RMW_ZENOH_DEFAULT_QOS` left empty. Default QoS with depth 10: ``::,10:,:,:,,``."""
    d = RMW_ZENOH_DEFAULT_QOS
    parts = [
        "" if q.reliability == d.reliability else str(q.reliability.value),
        "" if q.durability == d.durability else str(q.durability.value),
        ("" if q.history == d.history else str(q.history.value)) + _QOS_COMPONENT_DELIMITER
        + ("" if q.depth == d.depth else str(q.depth)),
        _duration(q.deadline, d.deadline),
        _duration(q.lifespan, d.lifespan),
        ("" if q.liveliness == d.liveliness else str(q.liveliness.value))
        + _QOS_COMPONENT_DELIMITER + _duration(q.liveliness_lease_duration,
                                               d.liveliness_lease_duration),
    ]
    return _QOS_DELIMITER.join(parts)


def parse_qos_string(text: str) -> Qos:
    """Inverse of :func:`qos_string` (``keyexpr_to_qos``); raises :class:`DecodeError`."""
    d = RMW_ZENOH_DEFAULT_QOS
    parts = text.split(_QOS_DELIMITER)
    try:
        hist, depth = parts[2].split(_QOS_COMPONENT_DELIMITER)
        dl = parts[3].split(_QOS_COMPONENT_DELIMITER)
        ls = parts[4].split(_QOS_COMPONENT_DELIMITER)
        lv = parts[5].split(_QOS_COMPONENT_DELIMITER)
        if len(parts) != 6 or len(dl) != 2 or len(ls) != 2 or len(lv) != 3:
            raise ValueError("wrong number of fields")

        def num(s: str, default: int) -> int:
            return default if s == "" else int(s)

        def time(p: list[str], default: QosTime) -> QosTime:
            return QosTime(num(p[0], default.sec), num(p[1], default.nsec))

        return Qos(
            QosHistory(num(hist, d.history.value)), num(depth, d.depth),
            QosReliability(num(parts[0], d.reliability.value)),
            QosDurability(num(parts[1], d.durability.value)),
            time(dl, d.deadline), time(ls, d.lifespan),
            QosLiveliness(num(lv[0], d.liveliness.value)),
            time(lv[1:], d.liveliness_lease_duration), False)
    except (IndexError, ValueError) as exc:
        raise DecodeError(f"bad rmw_zenoh QoS string {text!r}: {exc}") from exc


@dataclass(frozen=True)
class Token:
    """One liveliness token of the ROS 2 graph.

    Attributes:
        domain_id: ``ROS_DOMAIN_ID``.
        session_id: the Zenoh session id (hex, as ``str(session.info.zid())``).
        node_id, entity_id: ids within the session / node (a node's entity id is its
            node id).
        kind: node, publisher, subscription, service or client.
        enclave, namespace, node_name: the node's (``/`` for none).
        topic: fully qualified topic name, "" for a node.
        dds_type: DDS type name (``std_msgs::msg::dds_::String_``), "" for a node.
        type_hash: ``RIHS01_<hex>``, "" for a node.
        qos: the entity's QoS, None for a node.
    """

    domain_id: int
    session_id: str
    node_id: int
    entity_id: int
    kind: EntityKind
    namespace: str
    node_name: str
    enclave: str = DEFAULT_ENCLAVE
    topic: str = ""
    dds_type: str = ""
    type_hash: str = ""
    qos: Qos | None = None

    @property
    def key(self) -> str:
        """The token's key expression (``Entity::Entity``)."""
        parts = [ADMIN_SPACE, str(self.domain_id), self.session_id, str(self.node_id),
                 str(self.entity_id), self.kind.value, mangle(self.enclave),
                 mangle(self.namespace), mangle(self.node_name)]
        if self.kind is not EntityKind.NODE:
            if self.qos is None or not (self.topic and self.dds_type and self.type_hash):
                raise EncodeError(f"a {self.kind.name.lower()} token needs topic, type, "
                                  "hash and QoS")
            parts += [mangle(self.topic), mangle(self.dds_type), mangle(self.type_hash),
                      qos_string(self.qos)]
        if any(not p for p in parts):
            raise EncodeError(f"empty chunk in liveliness token {parts}")
        return "/".join(parts)

    @property
    def gid(self) -> bytes:
        """The entity's 16-byte GID: XXH3-128 of :attr:`key`, low word first, LE."""
        return gid_of(self.key)


def node_token(domain_id: int, session_id: str, node_id: int, namespace: str,
               node_name: str, enclave: str = DEFAULT_ENCLAVE) -> Token:
    """The ``NN`` token of a node (its entity id is its node id)."""
    return Token(domain_id, session_id, node_id, node_id, EntityKind.NODE, namespace,
                 node_name, enclave)


def gid_of(token_key: str) -> bytes:
    """GID of the entity whose liveliness token is ``token_key``."""
    return xxhash.xxh3_128_intdigest(token_key.encode()).to_bytes(GID_SIZE, "little")


def parse_token(key: str) -> Token:
    """A liveliness token from its key expression (``Entity::make(keyexpr)``).

    Raises :class:`DecodeError` for a key that is not a well-formed rmw_zenoh token.
    """
    parts = key.split("/")
    if len(parts) < 9 or parts[0] != ADMIN_SPACE or any(not p for p in parts):
        raise DecodeError(f"not an rmw_zenoh liveliness token: {key!r}")
    try:
        kind = EntityKind(parts[5])
        base = (int(parts[1]), parts[2], int(parts[3]), int(parts[4]), kind,
                demangle(parts[7]), demangle(parts[8]), demangle(parts[6]))
    except ValueError as exc:
        raise DecodeError(f"bad liveliness token {key!r}: {exc}") from exc
    if kind is EntityKind.NODE:
        if len(parts) != 9:
            raise DecodeError(f"node token with extra chunks: {key!r}")
        return Token(*base)
    if len(parts) != 13:
        raise DecodeError(f"{kind.name.lower()} token needs 13 chunks: {key!r}")
    return Token(*base, topic=demangle(parts[9]), dds_type=demangle(parts[10]),
                 type_hash=demangle(parts[11]), qos=parse_qos_string(parts[12]))


@dataclass(frozen=True)
class Attachment:
    """The attachment of an rmw_zenoh sample.

    Attributes:
        sequence_number: per-publisher counter, 1 for the first sample.
        source_timestamp_ns: publisher clock at publication, ns since the UNIX epoch.
        source_gid: the publisher's 16-byte GID.
    """

    sequence_number: int
    source_timestamp_ns: int
    source_gid: bytes


def encode_attachment(a: Attachment) -> bytes:
    """The 33 attachment bytes (``AttachmentData::serialize_to_zbytes``)."""
    if len(a.source_gid) != GID_SIZE:
        raise EncodeError(f"source GID must be {GID_SIZE} bytes, got {len(a.source_gid)}")
    try:
        return _ATTACHMENT.pack(a.sequence_number, a.source_timestamp_ns, GID_SIZE,
                                a.source_gid)
    except struct.error as exc:
        raise EncodeError(f"attachment: {exc}") from exc


def decode_attachment(data: bytes) -> Attachment:
    """Inverse of :func:`encode_attachment`; raises :class:`DecodeError`."""
    if len(data) != _ATTACHMENT.size:
        raise DecodeError(f"rmw_zenoh attachment is {_ATTACHMENT.size} bytes, got {len(data)}")
    seq, ts, n, gid = _ATTACHMENT.unpack(data)
    if n != GID_SIZE:
        raise DecodeError(f"attachment GID length {n}, expected {GID_SIZE}")
    return Attachment(seq, ts, gid)
