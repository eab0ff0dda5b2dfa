"""The ROS 2 presentation live on loopback Zenoh, seen by a subscriber written only from
rmw_zenoh's documented format (docs/design.md of rmw_zenoh_cpp 0.2.10, Jazzy).

The subscriber below does not import natnav's ROS 2 code: it finds the pose topic in
the ROS 2 graph (``liveliness().get("@ros2_lv/<domain>/**")``, design.md "Graph
Cache"), builds the data key ``<domain>/<name>/<type>/<hash>`` from the publisher's
token ("Topic and Service name mapping"), reads the 33-byte attachment ("Publishers")
and decodes the CDR payload with rosbags' standard Jazzy types. It then sets the pose
the way RViz's "2D Pose Estimate" does, by publishing on ``/initialpose``.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import xxhash
import zenoh
from rosbags.typesys import Stores, get_typestore

from protocol.messages import Header, Odometry, Pose, decode, encode
from protocol.streams import key_for
from services.localizer.node import LocalizerApp, attach, defaults, localizer_config
from services.runtime.config import load_config
from services.runtime.node import Node
from services.runtime.session import open_session

ROS = get_typestore(Stores.ROS2_JAZZY)
POSE_T = "geometry_msgs/msg/PoseWithCovarianceStamped"
DOMAIN = 17
VID = "rostest"


def graph(session: zenoh.Session, domain: int) -> list[list[str]]:
    """Every liveliness token of the domain, split into its chunks (design.md)."""
    return [str(r.ok.key_expr).split("/") for r in
            session.liveliness().get(f"@ros2_lv/{domain}/**", timeout=2.0) if r.ok is not None]


def demangle(chunk: str) -> str:
    return chunk.replace("%", "/")


class Samples:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: list[tuple[bytes, bytes | None]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        att = sample.attachment.to_bytes() if sample.attachment is not None else None
        with self.lock:
            self.items.append((sample.payload.to_bytes(), att))

    def wait(self, n: int, timeout_s: float) -> list[tuple[bytes, bytes | None]]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if len(self.items) >= n:
                    return list(self.items)
            time.sleep(0.02)
        with self.lock:
            return list(self.items)


def wait_until(cond: Callable[[], Any], timeout_s: float) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if (v := cond()):
            return v
        time.sleep(0.05)
    return cond()


def test_ros2_subscriber_discovers_and_decodes_the_pose(free_port: Callable[[], int]) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = load_config("localizer", defaults(), [
        "--connect", ep, "--vehicle-id", VID, "--set", "ros2=true",
        "--set", f"ros2_domain_id={DOMAIN}", "--set", "reorder_window_s=0.0"], environ={})
    app = LocalizerApp(localizer_config(cfg))
    natnav_poses = Samples()
    with open_session(listen=[ep]) as s:
        with Node("localizer", cfg) as node:
            _run(node, app, s, natnav_poses)
        # 4. the tokens go away with the node
        assert wait_until(lambda: not [t for t in graph(s, DOMAIN) if t[8] == "localizer"], 5.0)


def _run(node: Node, app: LocalizerApp, s: zenoh.Session, natnav_poses: Samples) -> None:
    attach(node, app)
    s.declare_subscriber(key_for("pose", VID), natnav_poses)
    # 1. the graph: the node and its publisher of /natnav/pose, found by liveliness
    tokens = wait_until(lambda: [t for t in graph(s, DOMAIN) if t[5] == "MP"
                                 and demangle(t[9]) == "/natnav/pose"], 10.0)
    assert len(tokens) == 1, graph(s, DOMAIN)
    tok = tokens[0]
    assert tok[0] == "@ros2_lv" and tok[1] == str(DOMAIN) and len(tok) == 13
    assert (demangle(tok[7]), tok[8]) == ("/natnav", "localizer")
    assert tok[10] == "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_"
    assert tok[11] == ROS.hash_rihs01(POSE_T)
    nodes = [t for t in graph(s, DOMAIN) if t[5] == "NN" and t[8] == "localizer"]
    assert len(nodes) == 1 and nodes[0][2] == tok[2] and nodes[0][3] == nodes[0][4] == tok[3]
    # the other topics of the node: /tf out, /initialpose in, /diagnostics
    # (each entity's token is declared on its own, so the last may come a little after the pose's)
    want = {("MP", "/tf"), ("MP", "/diagnostics"), ("MS", "/initialpose")}

    def kinds() -> set[tuple[str, str]]:
        return {(t[5], demangle(t[9])) for t in graph(s, DOMAIN) if len(t) == 13}

    wait_until(lambda: want <= kinds(), 10.0)
    assert want <= kinds(), graph(s, DOMAIN)
    # 2. the data key from the token, and a subscriber on it
    key = f"{tok[1]}/{demangle(tok[9]).strip('/')}/{tok[10]}/{tok[11]}"
    ros_poses = Samples()
    s.declare_subscriber(key, ros_poses)
    time.sleep(0.3)
    t0 = time.time_ns()
    for k in range(20):
        s.put(key_for("odometry", VID), encode(Odometry(
            Header(t0 + k * 25_000_000, k, "test"), wheel_speed_mps=2.0, steer_rad=0.05)))
        time.sleep(0.01)
    got = ros_poses.wait(20, 10.0)
    nat = natnav_poses.wait(20, 5.0)
    assert len(got) >= 20 and len(nat) >= 20
    gid = xxhash.xxh3_128_intdigest("/".join(tok).encode()).to_bytes(16, "little")
    seqs = []
    by_stamp = {(p := decode(b, Pose)).header.stamp_ns: p for b, _ in nat}
    for payload, att in got:
        assert att is not None and len(att) == 33
        seq, ts, n = struct.unpack_from("<qqB", att)
        assert n == 16 and att[17:] == gid and abs(ts - time.time_ns()) < 60e9
        seqs.append(seq)
        m = ROS.deserialize_cdr(payload, POSE_T)
        assert m.header.frame_id == "map"
        stamp = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
        p = by_stamp[stamp]  # the same pose as on the natnav key
        q = m.pose.pose.orientation
        assert (m.pose.pose.position.x, m.pose.pose.position.y) == (p.x_m, p.y_m)
        assert math.isclose(math.atan2(2 * q.w * q.z, 1 - 2 * q.z * q.z), p.phi_rad,
                            abs_tol=1e-12)
        cov = np.asarray(m.pose.covariance).reshape(6, 6)[np.ix_([0, 1, 5], [0, 1, 5])]
        np.testing.assert_array_equal(cov, p.cov)
    assert seqs[0] == 1 and seqs == list(range(1, len(seqs) + 1))
    # 3. RViz's "2D Pose Estimate": /initialpose, as an rmw_zenoh publisher puts it
    ip_type = "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_"
    ip_key = f"{DOMAIN}/initialpose/{ip_type}/{ROS.hash_rihs01(POSE_T)}"
    t = ROS.types
    cov = np.zeros(36)
    cov[0], cov[7], cov[35] = 0.25, 0.25, 0.0685

    def initial_pose(frame: str, x: float) -> bytes:
        msg = t[POSE_T](
            header=t["std_msgs/msg/Header"](
                stamp=t["builtin_interfaces/msg/Time"](sec=int(time.time()), nanosec=0),
                frame_id=frame),
            pose=t["geometry_msgs/msg/PoseWithCovariance"](
                pose=t["geometry_msgs/msg/Pose"](
                    position=t["geometry_msgs/msg/Point"](x=x, y=-7.0, z=0.0),
                    orientation=t["geometry_msgs/msg/Quaternion"](
                        x=0.0, y=0.0, z=math.sin(0.25), w=math.cos(0.25))),
                covariance=cov))
        return bytes(ROS.serialize_cdr(msg, POSE_T))

    rviz_att = struct.pack("<qqB16s", 1, time.time_ns(), 16, b"\x01" * 16)
    s.put(ip_key, initial_pose("odom", 99.0), attachment=rviz_att)  # wrong frame: refused
    s.put(ip_key, initial_pose("map", 12.5), attachment=rviz_att)
    jumped = wait_until(lambda: [p for b, _ in natnav_poses.wait(0, 0)
                                 if abs((p := decode(b, Pose)).x_m - 12.5) < 1e-9], 10.0)
    assert jumped and jumped[0].y_m == -7.0 and abs(jumped[0].phi_rad - 0.5) < 1e-9
    assert jumped[0].cov[2, 2] == 0.0685
    assert not [b for b, _ in natnav_poses.wait(0, 0) if decode(b, Pose).x_m == 99.0]
    assert node.health.counts()["set_pose"] == 1
    assert node.health.drops()["ros2_initialpose_refused"] == 1
    assert "frame 'odom'" in node.health.last_error


def test_without_ros2_nothing_is_presented(free_port: Callable[[], int]) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = load_config("localizer", defaults(), ["--listen", ep, "--vehicle-id", VID,
                                                "--set", f"ros2_domain_id={DOMAIN}"],
                      environ={})
    with Node("localizer", cfg) as node, open_session(connect=[ep]) as s:
        attach(node, LocalizerApp(localizer_config(cfg)))
        time.sleep(0.5)
        assert node.ros2 is None and graph(s, DOMAIN) == []


def test_vehicle_and_simulation_profiles_present_ros2() -> None:
    from services.runtime.launch import Launcher
    from services.runtime.profile import load_profile

    for name in ("vehicle", "simulation"):
        prof = load_profile(name)
        assert prof.ros2, name
        launcher = Launcher(prof, endpoint="tcp/127.0.0.1:1")
        assert all(launcher.process(s.name).env["NATNAV_ROS2"] == "true" for s in prof.services)
    assert not load_profile("test").ros2
    assert Launcher(load_profile("test")).process("hb_a").env.get("NATNAV_ROS2") != "true"


def test_simulation_stack_shows_every_topic_in_the_ros2_graph(
        tmp_path: Path, free_port: Callable[[], int]) -> None:
    """``natnav launch simulation``: each service is a ROS 2 node holding the tokens of
    its topics (the gateway without vcan0 retries its bus, its publishers are up)."""
    from services.mapper.store import Landmarks as MapLandmarks
    from services.mapper.store import MapStore
    from services.runtime.launch import Launcher, apply_sets
    from services.runtime.profile import load_profile

    with MapStore(tmp_path / "map.sqlite") as store:
        store.upsert(MapLandmarks.make(np.array([[1.0, 2.0], [3.0, 4.0]])))
    profile = apply_sets(load_profile("simulation"),
                         [f'mapper.map_path="{tmp_path / "map.sqlite"}"'])
    ep = f"tcp/127.0.0.1:{free_port()}"
    launcher = Launcher(profile, endpoint=ep)
    want = {("MP", "localizer", "/natnav/pose"), ("MP", "localizer", "/tf"),
            ("MS", "localizer", "/initialpose"), ("MP", "gateway", "/natnav/scan"),
            ("MP", "gateway", "/natnav/odometry"), ("MP", "extractor", "/natnav/landmarks")}
    want |= {("MP", n, "/diagnostics") for n in ("gateway", "extractor", "localizer", "mapper")}
    try:
        launcher.start()
        assert launcher.wait_alive(["router", "gateway", "extractor", "mapper", "localizer"],
                                   timeout_s=60.0)
        with open_session("client", connect=[ep]) as s:
            def seen() -> set[tuple[str, str, str]]:
                return {(t[5], t[8], demangle(t[9])) for t in graph(s, 0) if len(t) == 13}
            assert wait_until(lambda: want <= seen(), 30.0), want - seen()
            nodes = {t[8] for t in graph(s, 0) if t[5] == "NN"}
            assert {"gateway", "extractor", "mapper", "localizer"} <= nodes
    finally:
        launcher.stop(timeout_s=3.0)


def test_a_ros2_router_connected_to_natnavs_router_carries_the_topics(
        free_port: Callable[[], int]) -> None:
    """docs/ros2.md's remote setup: natnav services are clients of natnav's router; a ROS 2
    machine's own router (rmw_zenohd: router mode, connects to natnav's) has the ROS 2
    nodes as peers. A peer there finds the pose publisher in the graph and gets poses."""
    natnav_ep, ros_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    cfg = load_config("localizer", defaults(), [
        "--connect", natnav_ep, "--zenoh-config", "client", "--vehicle-id", VID,
        "--set", "ros2=true", "--set", f"ros2_domain_id={DOMAIN}"], environ={})
    with open_session("router", listen=[natnav_ep], mode="router"), \
            open_session("router", listen=[ros_ep], connect=[natnav_ep], mode="router"), \
            open_session("peer", connect=[ros_ep]) as ros_peer, \
            Node("localizer", cfg) as node:
        attach(node, LocalizerApp(localizer_config(cfg)))
        tok = wait_until(lambda: [t for t in graph(ros_peer, DOMAIN) if t[5] == "MP"
                                  and demangle(t[9]) == "/natnav/pose"], 10.0)
        assert tok, graph(ros_peer, DOMAIN)
        got = Samples()
        ros_peer.declare_subscriber(f"{DOMAIN}/natnav/pose/{tok[0][10]}/{tok[0][11]}", got)
        time.sleep(0.5)
        deadline = time.monotonic() + 10.0
        k = 0
        while not got.wait(1, 0.05) and time.monotonic() < deadline:
            node.session.put(key_for("odometry", VID), encode(Odometry(
                Header(time.time_ns(), k, "test"), wheel_speed_mps=1.0, steer_rad=0.0)))
            k += 1
        (payload, att), *_ = got.wait(1, 1.0)
        assert att is not None and len(att) == 33
        assert ROS.deserialize_cdr(payload, POSE_T).header.frame_id == "map"


def test_presentation_failures_never_stop_the_natnav_streams(free_port: Callable[[], int]) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    # a bad namespace: presentation off, one error, the node runs
    bad = load_config("localizer", defaults(), ["--listen", ep, "--vehicle-id", VID, "--set",
                                                "ros2=true", "--set", 'ros2_namespace="/9x"'],
                      environ={})
    with Node("localizer", bad) as node:
        assert node.ros2 is None
        assert "presentation off: ros2_namespace '/9x'" in node.health.last_error
    # a message that does not fit its ROS 2 type (a stamp past 2038): a drop, natnav goes on
    cfg = load_config("localizer", defaults(), ["--listen", ep, "--vehicle-id", VID, "--set",
                                                "ros2=true", "--set", f"ros2_domain_id={DOMAIN}"],
                      environ={})
    got = Samples()
    with Node("localizer", cfg) as node, open_session(connect=[ep]) as s:
        s.declare_subscriber(key_for("pose", VID), got)
        pub = node.publisher("pose")
        time.sleep(0.5)
        pub.put(Pose(Header(2**62, 0, ""), 1.0, 2.0, 0.0, np.eye(3)))
        assert len(got.wait(1, 5.0)) == 1
        assert node.health.drops()["ros2_pose"] == 1
        assert "does not fit a ROS 2 Time" in node.health.last_error
