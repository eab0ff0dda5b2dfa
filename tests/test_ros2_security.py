"""ROS 2 through the secure vehicle router (deploy/zenoh/secure/router.json5): an
operator's ``/initialpose`` reaches the localizer's set-pose; the same put from a client
whose certificate (same CA) lacks the operator role is refused by the access control;
the operator sees the ROS 2 graph and the pose topic, never the scan topic."""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from protocol.messages import Header, LaserScan, Odometry, Pose, decode, encode
from protocol.streams import key_for
from services.localizer.node import LocalizerApp, attach, defaults, localizer_config
from services.runtime.certs import write_bundle
from services.runtime.config import load_config
from services.runtime.node import Node
from tests.test_security import SETTLE_S, Inbox, Net

ROS = get_typestore(Stores.ROS2_JAZZY)
POSE_T = "geometry_msgs/msg/PoseWithCovarianceStamped"
DDS_POSE = "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_"
VID = "ute1"
#: A certificate of the vehicle's CA whose common name has no role in router.json5.
GUEST = "natnav-guest"


@pytest.fixture
def ros_net(tmp_path: Path, free_port: Callable[[], int]) -> Iterator[Net]:
    certs = tmp_path / "certs"
    write_bundle(certs, clients=("natnav-vehicle", "natnav-operator", GUEST))
    with ExitStack() as stack:
        yield Net(certs, free_port(), free_port(), stack)


def initial_pose(x: float) -> bytes:
    t = ROS.types
    cov = np.zeros(36)
    cov[0], cov[7], cov[35] = 0.25, 0.25, 0.0685
    msg = t[POSE_T](
        header=t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=int(time.time()), nanosec=0),
            frame_id="map"),
        pose=t["geometry_msgs/msg/PoseWithCovariance"](
            pose=t["geometry_msgs/msg/Pose"](
                position=t["geometry_msgs/msg/Point"](x=x, y=3.0, z=0.0),
                orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(0.1),
                                                              w=math.cos(0.1))),
            covariance=cov))
    return bytes(ROS.serialize_cdr(msg, POSE_T))


def test_initialpose_only_from_the_operator_role(ros_net: Net) -> None:
    net = ros_net
    cfg = load_config("localizer", defaults(), ["--vehicle-id", VID, "--set", "ros2=true",
                                                "--set", "reorder_window_s=0.0"], environ={})
    service = net.loopback_service()
    watcher = net.loopback_service()
    poses = Inbox()
    watcher.declare_subscriber(key_for("pose", VID), poses)
    operator = net.tls_client("natnav-operator")
    guest = net.tls_client(GUEST)  # connects: its certificate is the vehicle CA's
    key = f"0/initialpose/{DDS_POSE}/{ROS.hash_rihs01(POSE_T)}"
    att = struct.pack("<qqB16s", 1, time.time_ns(), 16, b"\x02" * 16)

    def xs() -> set[float]:
        return {decode(p, Pose).x_m for _, p in poses.items}

    with Node("localizer", cfg, session=service) as node:
        attach(node, LocalizerApp(localizer_config(cfg)))
        # the operator sees natnav's ROS 2 graph and the pose topic's data
        ros_pose_key = f"0/natnav/pose/{DDS_POSE}/{ROS.hash_rihs01(POSE_T)}"
        got = Inbox()
        operator.declare_subscriber(ros_pose_key, got)
        ros_scan_key = "0/natnav/scan/**"
        scans, scans_on_vehicle = Inbox(), Inbox()
        operator.declare_subscriber(ros_scan_key, scans)
        watcher.declare_subscriber(ros_scan_key, scans_on_vehicle)
        time.sleep(SETTLE_S)
        tokens = [str(r.ok.key_expr) for r in operator.liveliness().get("@ros2_lv/0/**",
                                                                        timeout=2.0)
                  if r.ok is not None]
        assert any("/MP/%/%natnav/localizer/%natnav%pose/" in t for t in tokens), tokens
        assert any("/MS/%/%natnav/localizer/%initialpose/" in t for t in tokens), tokens
        # a guest certificate is refused: many puts, for longer than the operator needs
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            guest.put(key, initial_pose(-50.0), attachment=att)
            time.sleep(0.05)
        # the operator's reaches the localizer (control on the same path)
        deadline = time.monotonic() + 10.0
        while 8.0 not in xs() and time.monotonic() < deadline:
            operator.put(key, initial_pose(8.0), attachment=att)
            time.sleep(0.2)
        assert 8.0 in xs(), "the operator's /initialpose did not set the pose"
        assert -50.0 not in xs(), "a client without the operator role set the pose"
        # the ROS 2 pose reaches the operator; a scan published by the gateway's
        # presentation (same node here) does not: scans are on-vehicle only
        node.ros2.publish(LaserScan(Header(time.time_ns(), 0, "gateway"), -1.5, 0.01, 80.0,  # type: ignore[union-attr]
                                    np.ones(300, np.float32), np.zeros(300, np.uint8)))
        service.put(key_for("odometry", VID), encode(Odometry(Header(time.time_ns(), 0, "t"),
                                                              1.0, 0.0)))
        deadline = time.monotonic() + 5.0
        while not got.items and time.monotonic() < deadline:
            time.sleep(0.05)
        assert got.items, "the operator received no ROS 2 pose"
        assert ROS.deserialize_cdr(got.items[-1][1], POSE_T).header.frame_id == "map"
        time.sleep(SETTLE_S)
        assert scans_on_vehicle.items and scans.items == []
        assert node.health.counts()["set_pose"] >= 1
