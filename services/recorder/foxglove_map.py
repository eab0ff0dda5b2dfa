"""natnav messages -> Foxglove-schema messages, for MCAP files and the live bridge (pure).

Each natnav message maps to zero or more ``(topic, bytes)`` outputs on fixed topics:

==================  =========================  ==========  ===============================
natnav message      topic                      encoding    Foxglove schema
==================  =========================  ==========  ===============================
LaserScan           ``/scan``                  protobuf    foxglove.LaserScan (frame laser)
Pose                ``/pose``                  protobuf    foxglove.PoseInFrame (world)
Pose                ``/pose/covariance``       protobuf    foxglove.Odometry (6x6 pose cov)
Pose                ``/pose/uncertainty``      protobuf    foxglove.SceneUpdate (2-sigma
                                                           ellipse)
Pose                ``/tf``                    protobuf    foxglove.FrameTransforms
                                                           (world -> laser)
GroundTruth         ``/ground_truth``          protobuf    foxglove.PoseInFrame (world)
Landmarks           ``/landmarks``             protobuf    foxglove.SceneUpdate (spheres,
                                                           frame laser)
MapReply            ``/map``                   protobuf    foxglove.SceneUpdate (cylinders,
                                                           world)
Odometry            ``/odometry``              json        natnav.Odometry (jsonschema)
Health              ``/health/<service>``      json        natnav.Health (jsonschema)
==================  =========================  ==========  ===============================

Frames: :data:`WORLD_FRAME` (x east, y north), :data:`LASER_FRAME` (x forward, y
left) at the laser point, whose pose in the world is the EKF pose. Protobuf schemas
(FileDescriptorSets) and encodings come from ``foxglove-sdk``, so the Foxglove and
Lichtblick apps decode them without plugins. The functions here do no I/O.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from foxglove import messages as fm

from protocol.messages import (
    LANDMARK_CORNER,
    GroundTruth,
    Health,
    Landmarks,
    LaserScan,
    MapReply,
    Message,
    Odometry,
    Pose,
)

WORLD_FRAME = "world"
LASER_FRAME = "laser"
#: Scale of the drawn pose uncertainty ellipse, in sigmas.
ELLIPSE_SIGMA = 2.0
#: Points on the drawn ellipse.
ELLIPSE_POINTS = 48
#: Diameter of a drawn landmark sphere (laser frame) / map cylinder, m.
LANDMARK_SIZE_M = 0.4
MAP_SIZE_M = 0.6
MAP_HEIGHT_M = 1.5

_PROTOBUF_TOPICS: dict[str, Any] = {
    "/scan": fm.LaserScan,
    "/pose": fm.PoseInFrame,
    "/pose/covariance": fm.Odometry,
    "/pose/uncertainty": fm.SceneUpdate,
    "/tf": fm.FrameTransforms,
    "/ground_truth": fm.PoseInFrame,
    "/landmarks": fm.SceneUpdate,
    "/map": fm.SceneUpdate,
}

_ODOMETRY_JSONSCHEMA = {
    "title": "natnav.Odometry",
    "type": "object",
    "properties": {
        "stamp_ns": {"type": "integer"},
        "seq": {"type": "integer"},
        "wheel_speed_mps": {"type": "number"},
        "steer_rad": {"type": "number"},
        "encoder_ticks": {"type": "integer"},
    },
}
_HEALTH_JSONSCHEMA = {
    "title": "natnav.Health",
    "type": "object",
    "properties": {
        "stamp_ns": {"type": "integer"},
        "service": {"type": "string"},
        "instance": {"type": "string"},
        "status": {"type": "string"},
        "uptime_s": {"type": "number"},
        "rates_in": {"type": "object"},
        "rates_out": {"type": "object"},
        "counts": {"type": "object"},
        "drops": {"type": "object"},
        "metrics": {"type": "object"},
        "last_error": {"type": "string"},
    },
}


#: Topics whose names do not depend on the data (``/health/<service>`` does).
STATIC_TOPICS: tuple[str, ...] = (*_PROTOBUF_TOPICS, "/odometry")


@dataclass(frozen=True)
class FoxgloveSchema:
    """An MCAP / Foxglove WebSocket schema: ``name``, ``encoding``, ``data``, plus the
    message encoding of its channel."""

    name: str
    encoding: str
    data: bytes
    message_encoding: str


@dataclass(frozen=True)
class FoxgloveOut:
    """One output message: its topic and encoded bytes (see :func:`schema_for`)."""

    topic: str
    data: bytes


def schema_for(topic: str) -> FoxgloveSchema:
    """Schema of a Foxglove topic produced by :func:`to_foxglove`; KeyError if unknown."""
    cls = _PROTOBUF_TOPICS.get(topic)
    if cls is not None:
        s = cls.get_schema()
        return FoxgloveSchema(s.name, s.encoding, bytes(s.data), "protobuf")
    if topic == "/odometry":
        return FoxgloveSchema("natnav.Odometry", "jsonschema",
                              json.dumps(_ODOMETRY_JSONSCHEMA).encode(), "json")
    if topic.startswith("/health/") and topic.count("/") == 2:
        return FoxgloveSchema("natnav.Health", "jsonschema",
                              json.dumps(_HEALTH_JSONSCHEMA).encode(), "json")
    raise KeyError(f"no Foxglove schema for topic {topic!r}")


def _stamp(stamp_ns: int) -> fm.Timestamp:
    return fm.Timestamp(stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)


def _yaw(phi_rad: float) -> fm.Quaternion:
    if not math.isfinite(phi_rad):
        phi_rad = 0.0
    return fm.Quaternion(x=0.0, y=0.0, z=math.sin(phi_rad / 2.0), w=math.cos(phi_rad / 2.0))


def _pose(x_m: float, y_m: float, phi_rad: float) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=x_m, y=y_m, z=0.0), orientation=_yaw(phi_rad))


def ellipse_points(mean_xy: np.ndarray, cov_xy: np.ndarray, k_sigma: float = ELLIPSE_SIGMA,
                   n: int = ELLIPSE_POINTS) -> np.ndarray:
    """(n + 1, 2) closed outline of the ``k_sigma`` ellipse of a 2-D Gaussian.

    Args:
        mean_xy: (2,) centre, m. cov_xy: (2, 2) covariance, m^2 (symmetrised; negative
            eigenvalues from round-off are clipped to 0).
    """
    cov = 0.5 * (np.asarray(cov_xy, dtype=float) + np.asarray(cov_xy, dtype=float).T)
    w, v = np.linalg.eigh(cov)
    radii = k_sigma * np.sqrt(np.clip(w, 0.0, None))
    t = np.linspace(0.0, 2.0 * math.pi, n + 1)
    circle = np.stack([np.cos(t) * radii[0], np.sin(t) * radii[1]], axis=1)
    out: np.ndarray = np.asarray(mean_xy, dtype=float)[None, :] + circle @ v.T
    return out


def _scan(m: LaserScan) -> list[FoxgloveOut]:
    n = len(m.ranges_m)
    msg = fm.LaserScan(
        timestamp=_stamp(m.header.stamp_ns), frame_id=LASER_FRAME, pose=_pose(0.0, 0.0, 0.0),
        start_angle=m.angle_min_rad,
        end_angle=m.angle_min_rad + m.angle_increment_rad * max(n - 1, 0),
        ranges=[float(r) for r in m.ranges_m],
        intensities=[float(i) for i in m.intensity],
    )
    return [FoxgloveOut("/scan", msg.encode())]


def _pose_outputs(m: Pose) -> list[FoxgloveOut]:
    ts = _stamp(m.header.stamp_ns)
    pose = _pose(m.x_m, m.y_m, m.phi_rad)
    cov6 = np.zeros((6, 6))
    idx = (0, 1, 5)  # x, y, yaw in (x, y, z, roll, pitch, yaw)
    for i, a in enumerate(idx):
        for j, b in enumerate(idx):
            cov6[a, b] = m.cov[i, j]
    odom = fm.Odometry(timestamp=ts, frame_id=WORLD_FRAME, body_frame_id=LASER_FRAME,
                       pose=pose, pose_covariance=[float(c) for c in cov6.ravel()])
    pts = ellipse_points(np.array([m.x_m, m.y_m]), m.cov[:2, :2])
    colour = fm.Color(r=0.1, g=0.6, b=1.0, a=1.0) if m.status == "tracking" else \
        fm.Color(r=1.0, g=0.5, b=0.0, a=1.0)
    ellipse = fm.SceneUpdate(entities=[fm.SceneEntity(
        timestamp=ts, frame_id=WORLD_FRAME, id="pose_uncertainty",
        metadata=[fm.KeyValuePair(key="status", value=m.status),
                  fm.KeyValuePair(key="k_sigma", value=str(ELLIPSE_SIGMA))],
        lines=[fm.LinePrimitive(
            type=fm.LinePrimitiveLineType.LineStrip, thickness=0.05, color=colour,
            points=[fm.Point3(x=float(p[0]), y=float(p[1]), z=0.0) for p in pts])],
    )])
    tf = fm.FrameTransforms(transforms=[fm.FrameTransform(
        timestamp=ts, parent_frame_id=WORLD_FRAME, child_frame_id=LASER_FRAME,
        translation=fm.Vector3(x=m.x_m, y=m.y_m, z=0.0), rotation=_yaw(m.phi_rad))])
    return [
        FoxgloveOut("/pose", fm.PoseInFrame(timestamp=ts, frame_id=WORLD_FRAME,
                                            pose=pose).encode()),
        FoxgloveOut("/pose/covariance", odom.encode()),
        FoxgloveOut("/pose/uncertainty", ellipse.encode()),
        FoxgloveOut("/tf", tf.encode()),
    ]


def _ground_truth(m: GroundTruth) -> list[FoxgloveOut]:
    msg = fm.PoseInFrame(timestamp=_stamp(m.header.stamp_ns), frame_id=WORLD_FRAME,
                         pose=_pose(m.x_m, m.y_m, m.phi_rad))
    return [FoxgloveOut("/ground_truth", msg.encode())]


def _landmarks(m: Landmarks) -> list[FoxgloveOut]:
    corner = fm.Color(r=1.0, g=0.4, b=0.1, a=1.0)
    point = fm.Color(r=0.2, g=0.9, b=0.3, a=1.0)
    size = fm.Vector3(x=LANDMARK_SIZE_M, y=LANDMARK_SIZE_M, z=LANDMARK_SIZE_M)
    spheres = [
        fm.SpherePrimitive(pose=_pose(float(x), float(y), 0.0), size=size,
                           color=corner if int(k) == LANDMARK_CORNER else point)
        for x, y, k in zip(m.x_m, m.y_m, m.kind, strict=True)
    ]
    msg = fm.SceneUpdate(entities=[fm.SceneEntity(
        timestamp=_stamp(m.header.stamp_ns), frame_id=LASER_FRAME, id="landmarks",
        spheres=spheres)])
    return [FoxgloveOut("/landmarks", msg.encode())]


def _map(m: MapReply) -> list[FoxgloveOut]:
    colour = fm.Color(r=0.8, g=0.8, b=0.2, a=0.8)
    size = fm.Vector3(x=MAP_SIZE_M, y=MAP_SIZE_M, z=MAP_HEIGHT_M)
    cylinders = [
        fm.CylinderPrimitive(
            pose=fm.Pose(position=fm.Vector3(x=float(x), y=float(y), z=MAP_HEIGHT_M / 2),
                         orientation=_yaw(0.0)),
            size=size, bottom_scale=1.0, top_scale=1.0, color=colour)
        for x, y in zip(m.x_m, m.y_m, strict=True)
    ]
    msg = fm.SceneUpdate(entities=[fm.SceneEntity(
        timestamp=_stamp(m.header.stamp_ns), frame_id=WORLD_FRAME, id="map",
        metadata=[fm.KeyValuePair(key="map_version", value=str(m.map_version))],
        cylinders=cylinders)])
    return [FoxgloveOut("/map", msg.encode())]


def _clean(v: Any) -> Any:
    """NaN / inf -> None (JSON has neither), recursively through dicts."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    return v


def _json(obj: dict[str, Any]) -> bytes:
    return json.dumps(_clean(obj), separators=(",", ":")).encode()


def _odometry(m: Odometry) -> list[FoxgloveOut]:
    return [FoxgloveOut("/odometry", _json({
        "stamp_ns": m.header.stamp_ns, "seq": m.header.seq,
        "wheel_speed_mps": m.wheel_speed_mps, "steer_rad": m.steer_rad,
        "encoder_ticks": m.encoder_ticks,
    }))]


def _health(m: Health) -> list[FoxgloveOut]:
    if not m.service or "/" in m.service:
        return []
    return [FoxgloveOut(f"/health/{m.service}", _json({
        "stamp_ns": m.header.stamp_ns, "service": m.service, "instance": m.instance,
        "status": m.status, "uptime_s": m.uptime_s, "rates_in": m.rates_in,
        "rates_out": m.rates_out, "counts": m.counts, "drops": m.drops,
        "metrics": m.metrics, "last_error": m.last_error,
    }))]


def to_foxglove(msg: Message) -> list[FoxgloveOut]:
    """The Foxglove messages that show ``msg`` (empty for kinds not shown)."""
    if isinstance(msg, LaserScan):
        return _scan(msg)
    if isinstance(msg, Pose):
        return _pose_outputs(msg)
    if isinstance(msg, GroundTruth):
        return _ground_truth(msg)
    if isinstance(msg, Landmarks):
        return _landmarks(msg)
    if isinstance(msg, MapReply):
        return _map(msg)
    if isinstance(msg, Odometry):
        return _odometry(msg)
    if isinstance(msg, Health):
        return _health(msg)
    return []
