"""Every ROS 2 payload of the presentation (protocol/ros2/convert.py) serialized to CDR,
deserialized by rosbags, and checked field by field against the natnav message; and
``/initialpose`` into a natnav SetPose, with what is refused."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.kinematics import axle_speed_mps, slip_angle_rad
from protocol.messages import (
    LANDMARK_CORNER,
    LANDMARK_POINT,
    Header,
    Health,
    Landmarks,
    LaserScan,
    Odometry,
    Pose,
)
from protocol.ros2 import cdr
from protocol.ros2 import convert as cv
from protocol.ros2 import topics as tp
from protocol.vehicle import load_profile
from services.ros2.presentation import twist_model_for

NS = 1_000_000_000
F32 = float(np.finfo(np.float32).eps)


def through_cdr(p: cv.Presented) -> object:
    """Serialize with the presentation's codec, deserialize with rosbags' own store."""
    data = cdr.serialize(p.message, p.topic.msgtype)
    assert data[:4] == b"\x00\x01\x00\x00"  # CDR little endian encapsulation
    return cdr.store().deserialize_cdr(data, p.topic.msgtype)


def one(msg: object, topic: tp.Topic, **kw: object) -> object:
    out = [p for p in cv.present(msg, vehicle_id="ute1", twist_model=kw.get("model"))  # type: ignore[arg-type]
           if p.topic is topic]
    assert len(out) == 1
    return through_cdr(out[0])


def check_stamp(ros_header: object, h: Header, frame: str) -> None:
    assert cv.stamp_ns(ros_header.stamp) == h.stamp_ns  # type: ignore[attr-defined]
    assert ros_header.frame_id == frame  # type: ignore[attr-defined]


def yaw_of(q: object) -> float:
    return cv.quaternion_yaw(q)[0]


def spd(a: np.ndarray) -> np.ndarray:
    m = a.reshape(3, 3)
    return np.asarray(m @ m.T + np.eye(3) * 1e-6)


_f = st.floats(-1e4, 1e4, allow_nan=False)
_stamp = st.integers(0, (2**31 - 1) * NS)


@settings(max_examples=60, deadline=None)
@given(_stamp, _f, _f, st.floats(-math.pi, math.pi), st.lists(st.floats(-1, 1), min_size=9,
                                                             max_size=9))
def test_pose_and_tf_round_trip_field_by_field(stamp: int, x: float, y: float, phi: float,
                                               c: list[float]) -> None:
    cov = spd(np.array(c))
    p = Pose(Header(stamp, 7, "localizer"), x, y, phi, cov)
    m = one(p, tp.POSE)
    check_stamp(m.header, p.header, "map")  # type: ignore[attr-defined]
    pose = m.pose.pose  # type: ignore[attr-defined]
    assert (pose.position.x, pose.position.y, pose.position.z) == (x, y, 0.0)
    assert math.isclose(math.remainder(yaw_of(pose.orientation) - phi, math.tau), 0.0,
                        abs_tol=1e-12)
    full = np.asarray(m.pose.covariance).reshape(6, 6)  # type: ignore[attr-defined]
    np.testing.assert_array_equal(cv.pose_3x3(full.reshape(36)), cov)
    assert full[2, 2] == full[3, 3] == full[4, 4] == 0.0 and full[0, 5] == cov[0, 2]
    tf = one(p, tp.TF)
    a, b = tf.transforms  # type: ignore[attr-defined]
    check_stamp(a.header, p.header, "map")
    assert a.child_frame_id == "base_link"
    assert (a.transform.translation.x, a.transform.translation.y) == (x, y)
    assert math.isclose(math.remainder(yaw_of(a.transform.rotation) - phi, math.tau), 0.0,
                        abs_tol=1e-12)
    check_stamp(b.header, p.header, "base_link")
    assert b.child_frame_id == "laser" and b.transform.rotation.w == 1.0
    assert (b.transform.translation.x, b.transform.translation.y) == (0.0, 0.0)


@settings(max_examples=40, deadline=None)
@given(_stamp, st.integers(1, 721), st.floats(-3.2, 0.0), st.floats(1e-3, 0.05),
       st.sampled_from([5.0, 37.5, 75.0]), st.integers(0, 2**32 - 1))
def test_scan_round_trips_field_by_field(stamp: int, n: int, a0: float, da: float,
                                         rate: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    ranges = rng.uniform(0.5, 80.0, n).astype(np.float32)
    ranges[rng.random(n) < 0.1] = np.nan
    inten = rng.integers(0, 8, n).astype(np.uint8)
    s = LaserScan(Header(stamp, 3, "gateway"), a0, da, 81.9, ranges, inten, scan_rate_hz=rate)
    m = one(s, tp.SCAN)
    check_stamp(m.header, s.header, "laser")  # type: ignore[attr-defined]
    np.testing.assert_array_equal(m.ranges, ranges)  # type: ignore[attr-defined]  # NaN == NaN
    np.testing.assert_array_equal(m.intensities, inten.astype(np.float32))  # type: ignore[attr-defined]
    # float32 fields of LaserScan: one float32 rounding
    assert m.angle_min == pytest.approx(a0, rel=F32, abs=F32)  # type: ignore[attr-defined]
    assert m.angle_increment == pytest.approx(da, rel=F32)  # type: ignore[attr-defined]
    assert m.angle_max == pytest.approx(a0 + da * (n - 1), rel=F32, abs=4 * F32)  # type: ignore[attr-defined]
    assert m.range_max == pytest.approx(81.9, rel=F32)  # type: ignore[attr-defined]
    assert m.scan_time == pytest.approx(1.0 / rate, rel=F32)  # type: ignore[attr-defined]
    assert m.range_min == 0.0 and m.time_increment == 0.0  # type: ignore[attr-defined]


def landmarks(seed: int, m: int) -> Landmarks:
    rng = np.random.default_rng(seed)
    f4 = np.float32
    a = rng.normal(size=(m, 2, 2)) * 0.1
    cov = (a @ a.transpose(0, 2, 1) + np.eye(2) * 1e-4).astype(f4)
    x, y = rng.uniform(-30, 30, m).astype(f4), rng.uniform(-30, 30, m).astype(f4)
    return Landmarks(Header(5 * NS + seed, seed, "extractor"), scan_seq=seed, x_m=x, y_m=y,
                     range_m=np.hypot(x, y).astype(f4), bearing_rad=np.arctan2(y, x).astype(f4),
                     cov_xy=cov, sigma=np.ones(m, f4), kappa=np.ones(m, f4),
                     segment_id=np.arange(m, dtype=np.int32),
                     persistence=np.full(m, 3, np.int32),
                     kind=rng.choice([LANDMARK_CORNER, LANDMARK_POINT], m).astype(np.uint8))


@pytest.mark.parametrize(("seed", "m"), [(0, 0), (1, 1), (2, 12), (3, 40)])
def test_landmarks_round_trip_as_markers_with_covariance_ellipses(seed: int, m: int) -> None:
    lm = landmarks(seed, m)
    arr = one(lm, tp.LANDMARKS)
    first, *marks = arr.markers  # type: ignore[attr-defined]
    assert first.action == first.DELETEALL and len(marks) == m
    for i, mk in enumerate(marks):
        check_stamp(mk.header, lm.header, "laser")
        assert mk.id == i and mk.action == mk.ADD and mk.type == mk.CYLINDER
        assert mk.ns == cv.MARKER_NS[int(lm.kind[i])]
        assert (mk.pose.position.x, mk.pose.position.y) == (float(lm.x_m[i]), float(lm.y_m[i]))
        back = cv.ellipse_covariance(mk.scale.x, mk.scale.y, yaw_of(mk.pose.orientation))
        # float32 covariance in, float64 eigen-decomposition: a few float32 epsilons
        np.testing.assert_allclose(back, lm.cov_xy[i], rtol=1e-5, atol=1e-9)
        assert (mk.color.r, mk.color.g, mk.color.b, mk.color.a) == pytest.approx(
            cv.MARKER_RGBA[int(lm.kind[i])])


def test_health_round_trips_as_diagnostics() -> None:
    h = Health(Header(9 * NS + 5, 2, "localizer"), service="localizer", instance="host-9-0",
               status="degraded", uptime_s=12.25, rates_in={"odometry": 39.9},
               rates_out={"pose": 45.1}, counts={"poses_out": 1234, "set_pose": 1},
               drops={"late_input": 3}, metrics={"nis_mean": 2.125, "pos_std_m": float("nan")},
               last_error="late input")
    arr = one(h, tp.DIAGNOSTICS)
    (st_,) = arr.status  # type: ignore[attr-defined]
    assert st_.level == 1 and st_.name == "natnav/ute1/localizer" and st_.hardware_id == "ute1"
    assert st_.message == "late input"
    back = cv.health_of(arr)
    assert back.header.stamp_ns == h.header.stamp_ns
    for f in ("service", "instance", "status", "uptime_s", "rates_in", "rates_out", "counts",
              "drops", "last_error"):
        assert getattr(back, f) == getattr(h, f), f
    assert back.metrics["nis_mean"] == 2.125 and math.isnan(back.metrics["pos_std_m"])
    ok = one(Health(Header(1, 0, ""), "gateway", "i", "ok"), tp.DIAGNOSTICS)
    assert ok.status[0].level == 0 and ok.status[0].message == "ok"  # type: ignore[attr-defined]


@pytest.mark.parametrize(("speed", "steer_deg"), [(0.0, 10.0), (3.0, 0.0), (5.5, 12.0),
                                                  (-1.0, -20.0)])
def test_odometry_is_the_laser_points_twist(speed: float, steer_deg: float) -> None:
    geom = load_profile("acfr_ute").geometry
    model = twist_model_for("acfr_ute")
    steer = math.radians(steer_deg)
    o = Odometry(Header(3 * NS, 1, "gateway"), wheel_speed_mps=speed, steer_rad=steer)
    m = one(o, tp.ODOMETRY, model=model)
    check_stamp(m.header, o.header, "base_link")  # type: ignore[attr-defined]
    t = m.twist  # type: ignore[attr-defined]
    vc = axle_speed_mps(speed, steer, geom)
    wz = t.angular.z
    # yaw rate of the Ackermann model (Eq. 1), and Eq. 2's laser-point velocity in body
    # axes: vc (1 - b tan(g) / L) ahead, vc a tan(g) / L left
    tan_l = math.tan(steer) / geom.wheelbase_m
    assert wz == pytest.approx(vc * tan_l, abs=1e-12)
    assert t.linear.x == pytest.approx(vc * (1 - geom.laser_left_m * tan_l), abs=1e-12)
    assert t.linear.y == pytest.approx(vc * geom.laser_ahead_m * tan_l, abs=1e-12)
    # its direction is the slip angle of protocol.kinematics
    if speed > 0:
        assert math.atan2(t.linear.y, t.linear.x) == pytest.approx(
            slip_angle_rad(steer, geom), abs=1e-12)
    assert (t.linear.z, t.angular.x, t.angular.y) == (0.0, 0.0, 0.0)
    if speed != 0.0:  # the steering angle is recoverable while moving
        assert math.atan2(wz * geom.wheelbase_m, vc) == pytest.approx(
            steer if speed > 0 else math.remainder(steer + math.pi, math.tau), abs=1e-9)
    assert cv.present(o, vehicle_id="ute1", twist_model=None) == []


# --------------------------------------------------------------------------- /initialpose

RVIZ_COV = (0.25, 0.25, 0.06853891945200942)  # RViz's 2D Pose Estimate defaults


def initial_pose(x: float = 3.0, y: float = -4.0, yaw: float = 1.2, frame: str = "map",
                 cov_diag: tuple[float, float, float] = RVIZ_COV, q: object | None = None,
                 stamp: int = 77 * NS) -> object:
    p = Pose(Header(stamp, 0, ""), x, y, yaw, np.diag(cov_diag))
    m = cv.pose_with_covariance(p)
    m.header.frame_id = frame  # type: ignore[attr-defined]
    if q is not None:
        m.pose.pose.orientation = q  # type: ignore[attr-defined]
    return cdr.deserialize(cdr.serialize(m, tp.INITIAL_POSE.msgtype), tp.INITIAL_POSE.msgtype)


def test_initialpose_becomes_a_set_pose() -> None:
    sp = cv.set_pose_of(initial_pose())
    assert (sp.x_m, sp.y_m) == (3.0, -4.0) and sp.phi_rad == pytest.approx(1.2, abs=1e-12)
    np.testing.assert_array_equal(sp.cov, np.diag(RVIZ_COV))
    assert sp.header.stamp_ns == 77 * NS and sp.header.source == "ros2:/initialpose"
    assert cv.set_pose_of(initial_pose(frame="/map")).x_m == 3.0


def test_initialpose_refusals_name_the_problem() -> None:
    Q = cdr.msgtype("geometry_msgs/msg/Quaternion")
    tilt = math.radians(5.0)
    cases = {
        "frame 'odom'": initial_pose(frame="odom"),
        "tilted": initial_pose(q=Q(x=math.sin(tilt / 2), y=0.0, z=0.0, w=math.cos(tilt / 2))),
        "zero or not finite": initial_pose(q=Q(x=0.0, y=0.0, z=0.0, w=0.0)),
        "not positive definite": initial_pose(cov_diag=(0.0, 0.0, 0.0)),
        "not finite": initial_pose(x=float("nan")),
    }
    for text, msg in cases.items():
        with pytest.raises(cv.InitialPoseError, match=text):
            cv.set_pose_of(msg)
    bad = initial_pose()
    cov = np.array(bad.pose.covariance)  # type: ignore[attr-defined]
    cov[1] = 0.1  # cov(x, y) but not cov(y, x)
    bad.pose.covariance = cov  # type: ignore[attr-defined]
    with pytest.raises(cv.InitialPoseError, match="symmetric"):
        cv.set_pose_of(bad)
