"""One natnav process as one ROS 2 node on rmw_zenoh (thin adapter over a Zenoh session).

The node's ``NN`` liveliness token is declared at start; each topic's publisher
(``MP``) or subscription (``MS``) token with its first use. Samples are CDR on the
topic's key with rmw_zenoh's attachment (sequence number from 1, source timestamp =
the publication time on this host's clock, the publisher's GID). Formats, tokens and
the topic table: :mod:`protocol.ros2`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any, Protocol

import zenoh

from protocol import kinematics
from protocol.errors import DecodeError
from protocol.messages import Message, SetPose
from protocol.ros2 import cdr
from protocol.ros2.convert import InitialPoseError, TwistModel, present, set_pose_of
from protocol.ros2.rmw_zenoh import (
    Attachment,
    EntityKind,
    Token,
    check_name,
    decode_attachment,
    encode_attachment,
    fully_qualified_name,
    node_name_for,
    node_token,
    topic_key,
)
from protocol.ros2.topics import INITIAL_POSE, Direction, Topic, outputs_of
from protocol.vehicle import load_profile

log = logging.getLogger("natnav.ros2")

#: Namespace of natnav's relative topic names unless configured.
DEFAULT_NAMESPACE = "/natnav"


class RosPublisher:
    """An rmw_zenoh publisher: its ``MP`` token, a Zenoh publisher, the attachment."""

    def __init__(self, session: zenoh.Session, token: Token, msgtype: str,
                 clock: Callable[[], int]) -> None:
        self.token = token
        self.msgtype = msgtype
        self.key = topic_key(token.domain_id, token.topic, token.dds_type, token.type_hash)
        self._gid = token.gid
        self._clock = clock
        self._seq = 0
        self._lock = threading.Lock()
        self._pub = session.declare_publisher(
            self.key, congestion_control=zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.RELIABLE)
        self._live = session.liveliness().declare_token(token.key)

    def put(self, message: object) -> int:
        """Serialize and publish ``message``; returns the CDR size, bytes."""
        data = cdr.serialize(message, self.msgtype)
        with self._lock:
            self._seq += 1
            seq = self._seq
        self._pub.put(data, attachment=encode_attachment(Attachment(seq, self._clock(),
                                                                    self._gid)))
        return len(data)

    def undeclare(self) -> None:
        """Withdraw the token, then the publisher."""
        self._live.undeclare()
        self._pub.undeclare()


class Presentation:
    """The ROS 2 face of one natnav node.

    Args:
        session: the node's open Zenoh session.
        node_name: natnav node name (made a valid ROS 2 node name).
        vehicle_id: natnav vehicle id (diagnostics' hardware id).
        namespace: ROS 2 namespace of the node and its relative topics.
        domain_id: ``ROS_DOMAIN_ID`` of the ROS 2 side.
        twist_model: vehicle model for odometry; None: odometry is not presented.
        clock: source timestamp of samples, ns since the epoch.

    Raises:
        ValueError: the namespace is not a valid ROS 2 name.
    """

    def __init__(self, session: zenoh.Session, *, node_name: str, vehicle_id: str,
                 namespace: str = DEFAULT_NAMESPACE, domain_id: int = 0,
                 twist_model: TwistModel | None = None,
                 clock: Callable[[], int] = time.time_ns) -> None:
        if namespace.strip("/"):
            check_name("/" + namespace.strip("/"), "ros2_namespace")
        if domain_id < 0:
            raise ValueError(f"ros2_domain_id must be >= 0, got {domain_id}")
        self._session = session
        self.vehicle_id = vehicle_id
        self.namespace = "/" + namespace.strip("/") if namespace.strip("/") else "/"
        self.domain_id = domain_id
        self.twist_model = twist_model
        self._clock = clock
        self.node = node_token(domain_id, str(session.info.zid()), 0, self.namespace,
                               node_name_for(node_name))
        self._lock = threading.Lock()
        self._next_id = 1
        self._pubs: dict[str, RosPublisher] = {}
        self._declared: list[Any] = [session.liveliness().declare_token(self.node.key)]

    def _entity(self, topic: Topic, kind: EntityKind) -> Token:
        with self._lock:
            eid = self._next_id
            self._next_id += 1
        n = self.node
        return Token(n.domain_id, n.session_id, n.node_id, eid, kind, n.namespace,
                     n.node_name, n.enclave, fully_qualified_name(topic.name, self.namespace),
                     cdr.dds_type_name(topic.msgtype), cdr.type_hash(topic.msgtype), topic.qos)

    def publisher(self, topic: Topic) -> RosPublisher:
        """The publisher of output ``topic``, declared (token and all) on first call."""
        with self._lock:
            pub = self._pubs.get(topic.name)
        if pub is None:
            token = self._entity(topic, EntityKind.PUBLISHER)
            with self._lock:
                pub = self._pubs.get(topic.name)
                if pub is None:
                    pub = self._pubs[topic.name] = RosPublisher(self._session, token,
                                                                topic.msgtype, self._clock)
        return pub

    def declare_stream(self, stream: str) -> list[RosPublisher]:
        """Declare now the publishers of every topic presenting ``stream`` (so ROS 2
        tools list them before the first message)."""
        return [self.publisher(t) for t in outputs_of(stream)
                if t.stream != "odometry" or self.twist_model is not None]

    def publish(self, msg: Message) -> int:
        """Put every ROS 2 message of natnav message ``msg``; returns the bytes sent.

        Raises ``EncodeError`` when a message does not fit its ROS 2 type.
        """
        sent = 0
        for p in present(msg, vehicle_id=self.vehicle_id, twist_model=self.twist_model):
            sent += self.publisher(p.topic).put(p.message)
        return sent

    def subscribe(self, topic: Topic, callback: Callable[[Any, Attachment | None], None],
                  on_error: Callable[[str], None]) -> Token:
        """Subscribe to input ``topic``: ``callback(message, attachment)`` on a Zenoh
        thread for each sample; one that does not deserialize goes to ``on_error``."""
        if topic.direction is not Direction.IN:
            raise ValueError(f"{topic.name} is not an input topic")
        token = self._entity(topic, EntityKind.SUBSCRIPTION)
        key = topic_key(token.domain_id, token.topic, token.dds_type, token.type_hash)

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            att = None
            if sample.attachment is not None:
                try:
                    att = decode_attachment(sample.attachment.to_bytes())
                except DecodeError as exc:
                    on_error(f"{topic.name}: {exc}")
                    return
            try:
                message = cdr.deserialize(sample.payload.to_bytes(), topic.msgtype)
            except DecodeError as exc:
                on_error(f"{topic.name}: {exc}")
                return
            callback(message, att)

        self._declared.append(self._session.declare_subscriber(key, on_sample))
        self._declared.append(self._session.liveliness().declare_token(token.key))
        return token

    def undeclare(self) -> None:
        """Withdraw every token, publisher and subscriber (idempotent)."""
        with self._lock:
            pubs, self._pubs = list(self._pubs.values()), {}
            declared, self._declared = self._declared, []
        for obj in [*pubs, *reversed(declared)]:
            try:
                obj.undeclare()
            except Exception as exc:  # noqa: BLE001 - best effort during shutdown
                log.debug("ros2 undeclare failed: %s", exc)


def twist_model_for(profile_name: str) -> TwistModel:
    """The laser point's twist from wheel speed and steering, for vehicle profile
    ``profile_name`` (raises ``VehicleProfileError``): rear-axle speed ``vc`` and yaw
    rate ``w`` from :mod:`protocol.kinematics`, then the rigid-body velocity of the
    point (a ahead, b left of the rear-axle centre) in body axes: ``(vc - w b, w a)``."""
    geom = load_profile(profile_name).geometry

    def model(wheel_speed_mps: float, steer_rad: float) -> tuple[float, float, float]:
        vc = kinematics.axle_speed_mps(wheel_speed_mps, steer_rad, geom)
        w = kinematics.yaw_rate_rps(vc, steer_rad, geom)
        return vc - w * geom.laser_left_m, w * geom.laser_ahead_m, w

    return model


def from_config(session: zenoh.Session, config: Mapping[str, Any], node_name: str) -> Presentation:
    """The presentation of a node from its config: ``ros2_namespace``,
    ``ros2_domain_id``, ``vehicle_id``, and ``vehicle_profile`` when the service has
    one (for odometry). Raises ``ValueError`` / ``VehicleProfileError`` for bad values."""
    profile = config.get("vehicle_profile")
    return Presentation(
        session, node_name=node_name, vehicle_id=str(config["vehicle_id"]),
        namespace=str(config["ros2_namespace"]), domain_id=int(config["ros2_domain_id"]),
        twist_model=twist_model_for(str(profile)) if profile else None)


class _Health(Protocol):
    def message_in(self, stream: str) -> None: ...
    def drop(self, reason: str, n: int = 1, detail: str = "") -> None: ...


def subscribe_set_pose(presentation: Presentation, health: _Health,
                       handler: Callable[[SetPose], Any]) -> Token:
    """Subscribe to ``/initialpose``: each message checked and converted
    (:func:`protocol.ros2.convert.set_pose_of`) and given to ``handler``; a refused one
    is a drop ``ros2_initialpose_refused``, an undecodable one ``decode_initialpose``."""

    def on_message(message: Any, _att: Attachment | None) -> None:
        health.message_in("initialpose")
        try:
            request = set_pose_of(message)
        except InitialPoseError as exc:
            health.drop("ros2_initialpose_refused", detail=str(exc))
            return
        handler(request)

    return presentation.subscribe(
        INITIAL_POSE, on_message, lambda text: health.drop("decode_initialpose", detail=text))
