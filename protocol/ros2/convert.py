"""natnav messages as ROS 2 messages, and ``/initialpose`` as a natnav ``SetPose`` (pure).

Frames (REP-105 names): :data:`MAP_FRAME` is natnav's world frame (x east, y north);
:data:`BASE_FRAME` is the laser point, the point whose pose the paper's EKF estimates;
:data:`LASER_FRAME` is the laser's own frame, at the same point with the same axes (so
``base_link -> laser`` is the identity). Stamps are the natnav header stamps.

=================  ==============================================  ==================
natnav message     ROS 2 message                                   frame
=================  ==============================================  ==================
Pose               geometry_msgs/msg/PoseWithCovarianceStamped     map
Pose               tf2_msgs/msg/TFMessage                          map -> base_link,
                                                                   base_link -> laser
LaserScan          sensor_msgs/msg/LaserScan                       laser
Odometry           geometry_msgs/msg/TwistStamped                  base_link
Landmarks          visualization_msgs/msg/MarkerArray              laser
Health             diagnostic_msgs/msg/DiagnosticArray             (none)
=================  ==============================================  ==================

Odometry is a TwistStamped, not a nav_msgs/Odometry: natnav's odometry stream is a
velocity measurement (encoder wheel speed and steering angle) with no pose; an
Odometry message would need a dead-reckoned pose and its covariance that natnav does
not produce (the pose is the localizer's, on ``pose``). The twist is the laser point's
velocity given by the vehicle model, which the caller passes in (:data:`TwistModel`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np

from protocol.errors import DecodeError, EncodeError, ProtocolError
from protocol.messages import (
    LANDMARK_CORNER,
    Header,
    Health,
    Landmarks,
    LaserScan,
    Message,
    Odometry,
    Pose,
    SetPose,
    decode,
    encode,
)
from protocol.ros2 import topics as tp
from protocol.ros2.cdr import msgtype

MAP_FRAME = "map"
BASE_FRAME = "base_link"
LASER_FRAME = "laser"
#: Half-axes of a landmark's drawn ellipse, in sigmas.
ELLIPSE_SIGMA = 2.0
#: Height of a landmark's ellipse disc, m.
ELLIPSE_HEIGHT_M = 0.05
#: Marker namespaces of the two landmark kinds.
MARKER_NS = {LANDMARK_CORNER: "natnav/corner", 1: "natnav/point"}
#: Colours (r, g, b, a) of the two landmark kinds: orange corners, green points.
MARKER_RGBA = {LANDMARK_CORNER: (1.0, 0.55, 0.0, 0.8), 1: (0.1, 0.8, 0.2, 0.8)}
#: diagnostic_msgs levels of natnav's health statuses.
DIAGNOSTIC_LEVEL = {"ok": 0, "degraded": 1, "error": 2}
#: Largest tilt of an /initialpose orientation still taken as planar, rad.
MAX_TILT_RAD = math.radians(1.0)
NS_PER_S = 1_000_000_000
_INT32_MAX = 2**31 - 1

#: ``(wheel_speed_mps, steer_rad) -> (vx_mps, vy_mps, wz_radps)``: the laser point's
#: velocity in base_link axes and the yaw rate, from the vehicle model.
TwistModel = Callable[[float, float], tuple[float, float, float]]


class InitialPoseError(DecodeError):
    """An ``/initialpose`` message natnav does not accept as a set-pose request."""


# --------------------------------------------------------------------------- basics


def ros_time(stamp_ns: int) -> Any:
    """``builtin_interfaces/msg/Time`` of a natnav stamp (ns since the epoch)."""
    sec, nsec = divmod(int(stamp_ns), NS_PER_S)
    if not 0 <= sec <= _INT32_MAX:
        raise EncodeError(f"stamp {stamp_ns} ns does not fit a ROS 2 Time")
    return msgtype("builtin_interfaces/msg/Time")(sec=sec, nanosec=nsec)


def stamp_ns(t: Any) -> int:
    """natnav stamp (ns) of a ``builtin_interfaces/msg/Time``."""
    return int(t.sec) * NS_PER_S + int(t.nanosec)


def header(h: Header, frame_id: str) -> Any:
    """``std_msgs/msg/Header`` with the natnav stamp."""
    return msgtype("std_msgs/msg/Header")(stamp=ros_time(h.stamp_ns), frame_id=frame_id)


def yaw_quaternion(phi_rad: float) -> Any:
    """``geometry_msgs/msg/Quaternion`` of a rotation by ``phi_rad`` about z."""
    return msgtype("geometry_msgs/msg/Quaternion")(
        x=0.0, y=0.0, z=math.sin(phi_rad / 2.0), w=math.cos(phi_rad / 2.0))


def quaternion_yaw(q: Any) -> tuple[float, float]:
    """``(yaw_rad, tilt_rad)`` of a quaternion (tilt = angle of its z axis from z).

    Raises :class:`InitialPoseError` for a zero or non-finite quaternion.
    """
    v = np.array([q.x, q.y, q.z, q.w], dtype=float)
    n = float(np.linalg.norm(v))
    if not math.isfinite(n) or n < 1e-9:
        raise InitialPoseError(f"orientation quaternion {v.tolist()} is zero or not finite")
    x, y, z, w = v / n
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    cos_tilt = 1.0 - 2.0 * (x * x + y * y)
    return yaw, math.acos(max(-1.0, min(1.0, cos_tilt)))


# --------------------------------------------------------------------------- outputs

#: Rows / columns of x, y, yaw in a ROS 6x6 pose covariance (x, y, z, rx, ry, rz).
POSE_COV_INDEX = (0, 1, 5)


def pose_covariance_6x6(cov3: np.ndarray) -> np.ndarray:
    """(36,) row-major 6x6 covariance with the (3, 3) x/y/yaw block placed; z, roll and
    pitch, which the planar filter does not estimate, are 0."""
    out = np.zeros((6, 6))
    idx = np.array(POSE_COV_INDEX)
    out[np.ix_(idx, idx)] = np.asarray(cov3, dtype=float)
    return out.reshape(36)


def pose_3x3(cov36: np.ndarray) -> np.ndarray:
    """(3, 3) x/y/yaw block of a row-major 6x6 covariance."""
    idx = np.array(POSE_COV_INDEX)
    return np.asarray(cov36, dtype=float).reshape(6, 6)[np.ix_(idx, idx)]


def pose_with_covariance(p: Pose) -> Any:
    """``PoseWithCovarianceStamped`` of base_link in map."""
    g = "geometry_msgs/msg/"
    pose = msgtype(g + "Pose")(position=msgtype(g + "Point")(x=p.x_m, y=p.y_m, z=0.0),
                               orientation=yaw_quaternion(p.phi_rad))
    return msgtype(g + "PoseWithCovarianceStamped")(
        header=header(p.header, MAP_FRAME),
        pose=msgtype(g + "PoseWithCovariance")(pose=pose,
                                                covariance=pose_covariance_6x6(p.cov)))


def _transform(h: Any, child: str, x: float, y: float, phi: float) -> Any:
    g = "geometry_msgs/msg/"
    tf = msgtype(g + "Transform")(translation=msgtype(g + "Vector3")(x=x, y=y, z=0.0),
                                  rotation=yaw_quaternion(phi))
    return msgtype(g + "TransformStamped")(header=h, child_frame_id=child, transform=tf)


def transforms(p: Pose) -> Any:
    """``TFMessage``: map -> base_link (the pose) and base_link -> laser (identity)."""
    return msgtype("tf2_msgs/msg/TFMessage")(transforms=[
        _transform(header(p.header, MAP_FRAME), BASE_FRAME, p.x_m, p.y_m, p.phi_rad),
        _transform(header(p.header, BASE_FRAME), LASER_FRAME, 0.0, 0.0, 0.0),
    ])


def laser_scan(s: LaserScan) -> Any:
    """``sensor_msgs/msg/LaserScan`` in frame laser.

    Invalid beams stay NaN (REP-117); ``range_min`` is 0 (natnav has already set returns
    closer than the laser's minimum to NaN); ``time_increment`` is 0 (unknown per beam);
    ``scan_time`` is the nominal period; intensities are the LMS flag levels.
    """
    n = len(s.ranges_m)
    return msgtype("sensor_msgs/msg/LaserScan")(
        header=header(s.header, LASER_FRAME),
        angle_min=float(s.angle_min_rad),
        angle_max=float(s.angle_min_rad + s.angle_increment_rad * max(n - 1, 0)),
        angle_increment=float(s.angle_increment_rad),
        time_increment=0.0,
        scan_time=float(1.0 / s.scan_rate_hz) if s.scan_rate_hz > 0 else 0.0,
        range_min=0.0,
        range_max=float(s.range_max_m),
        ranges=np.asarray(s.ranges_m, dtype=np.float32),
        intensities=np.asarray(s.intensity, dtype=np.float32),
    )


def twist(o: Odometry, model: TwistModel) -> Any:
    """``geometry_msgs/msg/TwistStamped`` of base_link in base_link axes."""
    vx, vy, wz = model(float(o.wheel_speed_mps), float(o.steer_rad))
    g = "geometry_msgs/msg/"
    return msgtype(g + "TwistStamped")(
        header=header(o.header, BASE_FRAME),
        twist=msgtype(g + "Twist")(linear=msgtype(g + "Vector3")(x=vx, y=vy, z=0.0),
                                   angular=msgtype(g + "Vector3")(x=0.0, y=0.0, z=wz)))


def ellipse(cov_xy: Any, sigmas: float = ELLIPSE_SIGMA) -> tuple[float, float, float]:
    """``(diameter_major_m, diameter_minor_m, angle_rad)`` of the ``sigmas`` ellipse of a
    (2, 2) covariance (angle of the major axis from x; closed-form eigenvalues)."""
    (a, b1), (b2, c) = (float(v) for v in cov_xy[0]), (float(v) for v in cov_xy[1])
    b = 0.5 * (b1 + b2)
    mid, half = 0.5 * (a + c), math.hypot(0.5 * (a - c), b)
    major, minor = max(mid + half, 0.0), max(mid - half, 0.0)
    angle = 0.5 * math.atan2(2.0 * b, a - c)
    return 2.0 * sigmas * math.sqrt(major), 2.0 * sigmas * math.sqrt(minor), angle


def ellipse_covariance(d_major: float, d_minor: float, angle_rad: float,
                       sigmas: float = ELLIPSE_SIGMA) -> np.ndarray:
    """Inverse of :func:`ellipse`: the (2, 2) covariance of a drawn ellipse."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    r = np.array([[c, -s], [s, c]])
    d = np.diag([(d_major / (2 * sigmas)) ** 2, (d_minor / (2 * sigmas)) ** 2])
    return np.asarray(r @ d @ r.T)


@cache
def _marker_parts() -> dict[str, Any]:
    """Sub-messages every landmark marker shares (never mutated)."""
    v = "visualization_msgs/msg/"
    u8 = np.zeros(0, dtype=np.uint8)
    return dict(
        lifetime=msgtype("builtin_interfaces/msg/Duration")(sec=0, nanosec=0),
        texture=msgtype("sensor_msgs/msg/CompressedImage")(
            header=msgtype("std_msgs/msg/Header")(stamp=ros_time(0), frame_id=""),
            format="", data=u8),
        mesh_file=msgtype(v + "MeshFile")(filename="", data=u8),
        colors={k: msgtype("std_msgs/msg/ColorRGBA")(r=r, g=g, b=b, a=a)
                for k, (r, g, b, a) in MARKER_RGBA.items()},
        clear=msgtype("std_msgs/msg/ColorRGBA")(r=0.0, g=0.0, b=0.0, a=0.0),
    )


def landmark_markers(lm: Landmarks) -> Any:
    """``MarkerArray``: a DELETEALL, then one flat cylinder per landmark in frame laser,
    at its position, its diameters the 2-sigma ellipse of ``cov_xy``; namespace and
    colour by kind (:data:`MARKER_NS`), id = index in the message."""
    Marker = msgtype("visualization_msgs/msg/Marker")
    Pose_ = msgtype("geometry_msgs/msg/Pose")
    Point = msgtype("geometry_msgs/msg/Point")
    Vector3 = msgtype("geometry_msgs/msg/Vector3")
    shared = _marker_parts()
    h = header(lm.header, LASER_FRAME)

    def marker(ns: str, i: int, action: int, pose: Any, scale: Any, color: Any) -> Any:
        return Marker(header=h, ns=ns, id=i, type=Marker.CYLINDER, action=action, pose=pose,
                      scale=scale, color=color, lifetime=shared["lifetime"], frame_locked=False,
                      points=[], colors=[], texture_resource="", texture=shared["texture"],
                      uv_coordinates=[], text="", mesh_resource="",
                      mesh_file=shared["mesh_file"], mesh_use_embedded_materials=False)

    origin = Pose_(position=Point(x=0.0, y=0.0, z=0.0), orientation=yaw_quaternion(0.0))
    out = [marker("natnav", 0, Marker.DELETEALL, origin, Vector3(x=0.0, y=0.0, z=0.0),
                  shared["clear"])]
    xs, ys, kinds, covs = lm.x_m.tolist(), lm.y_m.tolist(), lm.kind.tolist(), lm.cov_xy.tolist()
    for i in range(len(lm)):
        kind = kinds[i] if kinds[i] in MARKER_NS else 1
        d1, d2, ang = ellipse(covs[i])
        out.append(marker(
            MARKER_NS[kind], i, Marker.ADD,
            Pose_(position=Point(x=xs[i], y=ys[i], z=0.0), orientation=yaw_quaternion(ang)),
            Vector3(x=max(d1, 1e-3), y=max(d2, 1e-3), z=ELLIPSE_HEIGHT_M),
            shared["colors"][kind]))
    return msgtype("visualization_msgs/msg/MarkerArray")(markers=out)


def diagnostics(h: Health, vehicle_id: str) -> Any:
    """``DiagnosticArray`` with one status: name ``natnav/<vehicle>/<service>``, level
    OK / WARN / ERROR for ok / degraded / error, message = last error (or the status),
    hardware id = vehicle id, and every health field as a key/value (``rate_in/scan``,
    ``count/scans_in``, ``drop/stale``, ``metric/processing_ms``, ``instance``,
    ``uptime_s``, ``last_error``; numbers as Python reprs)."""
    d = "diagnostic_msgs/msg/"
    KV = msgtype(d + "KeyValue")
    values = [KV(key="instance", value=h.instance), KV(key="uptime_s", value=repr(h.uptime_s)),
              KV(key="last_error", value=h.last_error)]
    for prefix, table in (("rate_in", h.rates_in), ("rate_out", h.rates_out),
                          ("count", h.counts), ("drop", h.drops), ("metric", h.metrics)):
        values += [KV(key=f"{prefix}/{k}", value=repr(v)) for k, v in table.items()]
    status = msgtype(d + "DiagnosticStatus")(
        level=DIAGNOSTIC_LEVEL[h.status], name=f"natnav/{vehicle_id}/{h.service}",
        message=h.last_error or h.status, hardware_id=vehicle_id, values=values)
    return msgtype(d + "DiagnosticArray")(header=header(h.header, ""), status=[status])


def health_of(array: Any) -> Health:
    """Inverse of :func:`diagnostics` (for tests and ROS-side tools)."""
    st = array.status[0]
    kv = {v.key: v.value for v in st.values}
    tables: dict[str, dict[str, Any]] = {p: {} for p in
                                         ("rate_in", "rate_out", "count", "drop", "metric")}
    for k, v in kv.items():
        prefix, _, name = k.partition("/")
        if prefix in ("count", "drop"):
            tables[prefix][name] = int(v)
        elif prefix in tables:
            tables[prefix][name] = float(v)
    status = {lvl: s for s, lvl in DIAGNOSTIC_LEVEL.items()}[int(st.level)]
    return Health(Header(stamp_ns(array.header.stamp), 0, ""),
                  service=st.name.rsplit("/", 1)[-1], instance=kv["instance"], status=status,
                  uptime_s=float(kv["uptime_s"]), rates_in=tables["rate_in"],
                  rates_out=tables["rate_out"], counts=tables["count"], drops=tables["drop"],
                  metrics=tables["metric"], last_error=kv["last_error"])


@dataclass(frozen=True)
class Presented:
    """One ROS 2 message presenting a natnav message on ``topic``."""

    topic: tp.Topic
    message: Any


def present(msg: Message, *, vehicle_id: str, twist_model: TwistModel | None) -> list[Presented]:
    """Every ROS 2 message of natnav message ``msg`` (table :data:`protocol.ros2.topics.TOPICS`).

    Odometry is presented only with a ``twist_model``; streams without a row give [].
    Raises :class:`EncodeError` for a message that does not fit (e.g. a stamp past 2038).
    """
    if isinstance(msg, Pose):
        return [Presented(tp.POSE, pose_with_covariance(msg)), Presented(tp.TF, transforms(msg))]
    if isinstance(msg, LaserScan):
        return [Presented(tp.SCAN, laser_scan(msg))]
    if isinstance(msg, Landmarks):
        return [Presented(tp.LANDMARKS, landmark_markers(msg))]
    if isinstance(msg, Health):
        return [Presented(tp.DIAGNOSTICS, diagnostics(msg, vehicle_id))]
    if isinstance(msg, Odometry) and twist_model is not None:
        return [Presented(tp.ODOMETRY, twist(msg, twist_model))]
    return []


# --------------------------------------------------------------------------- inputs


def set_pose_of(msg: Any) -> SetPose:
    """The natnav ``SetPose`` of an ``/initialpose`` ``PoseWithCovarianceStamped``.

    Accepted: frame ``map``; an orientation about z only (tilt up to
    :data:`MAX_TILT_RAD`; z, roll and pitch are dropped); a finite, symmetric,
    positive definite x/y/yaw covariance. The request then goes through the same
    encode / decode checks as a natnav ``set_pose`` query. Raises
    :class:`InitialPoseError` naming what is wrong.
    """
    frame = str(msg.header.frame_id).lstrip("/")
    if frame != MAP_FRAME:
        raise InitialPoseError(f"/initialpose in frame {msg.header.frame_id!r}; natnav takes "
                               f"poses in {MAP_FRAME!r} (set RViz's fixed frame to map)")
    p = msg.pose.pose
    yaw, tilt = quaternion_yaw(p.orientation)
    if tilt > MAX_TILT_RAD:
        raise InitialPoseError(f"/initialpose is tilted {math.degrees(tilt):.1f} deg; natnav "
                               "poses are planar (rotation about z only)")
    cov = pose_3x3(np.asarray(msg.pose.covariance, dtype=float))
    if not np.isfinite(cov).all() or not np.allclose(cov, cov.T, rtol=1e-9, atol=1e-12):
        raise InitialPoseError("/initialpose x/y/yaw covariance is not finite and symmetric")
    if float(np.linalg.eigvalsh(cov).min()) <= 0.0:
        raise InitialPoseError("/initialpose x/y/yaw covariance is not positive definite "
                               f"(diagonal {np.diag(cov).tolist()})")
    request = SetPose(header=Header(stamp_ns(msg.header.stamp), 0, "ros2:/initialpose"),
                      x_m=float(p.position.x), y_m=float(p.position.y), phi_rad=yaw, cov=cov)
    try:
        return decode(encode(request), SetPose)
    except ProtocolError as exc:
        raise InitialPoseError(f"/initialpose: {exc}") from exc
