"""The localizer node on loopback Zenoh with the map service: odometry and landmarks
in, poses out; map region queries, version changes and set_pose. In-process and as a
``natnav localizer`` subprocess stopped with SIGINT."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from protocol.messages import (
    Ack,
    Header,
    Landmarks,
    Odometry,
    Pose,
    SetPose,
    decode,
    encode,
)
from protocol.paths import INSTALL_ROOT
from protocol.streams import key_for
from services.localizer.ekf import observe_many
from services.localizer.node import LocalizerApp, attach, defaults, localizer_config, refresh_map
from services.mapper.node import MapService
from services.mapper.node import attach as attach_mapper
from services.mapper.node import defaults as mapper_defaults
from services.mapper.store import Landmarks as MapLandmarks
from services.mapper.store import MapStore
from services.runtime.config import load_config
from services.runtime.node import Node
from services.runtime.session import open_session
from tests.conftest import StopProcess

LMS = np.array([[10.0, 3.0], [12.0, -4.0], [20.0, 1.0], [15.0, 6.0], [200.0, 0.0]])


def landmarks_msg(pose: np.ndarray, stamp_ns: int, seq: int) -> Landmarks:
    z, _ = observe_many(pose, LMS[:4])
    m = len(z)
    r = z[:, 0].astype(np.float32)
    b = z[:, 1].astype(np.float32)
    return Landmarks(
        header=Header(stamp_ns=stamp_ns, seq=seq, source="test"), scan_seq=seq,
        x_m=r * np.cos(b), y_m=r * np.sin(b), range_m=r, bearing_rad=b,
        cov_xy=np.tile(np.eye(2, dtype=np.float32) * 1e-3, (m, 1, 1)),
        sigma=np.ones(m, np.float32), kappa=np.ones(m, np.float32),
        segment_id=np.arange(m, dtype=np.int32), persistence=np.full(m, 3, np.int32),
        kind=np.zeros(m, np.uint8))


def odometry_msg(stamp_ns: int, seq: int, v: float = 0.0) -> Odometry:
    return Odometry(header=Header(stamp_ns=stamp_ns, seq=seq, source="test"),
                    wheel_speed_mps=v, steer_rad=0.0)


class Poses:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.got: list[Pose] = []

    def __call__(self, sample) -> None:  # type: ignore[no-untyped-def]
        with self.lock:
            self.got.append(decode(sample.payload.to_bytes(), Pose))

    def wait_for(self, pred: Callable[[Pose], bool], timeout_s: float) -> Pose | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                for p in self.got:
                    if pred(p):
                        return p
            time.sleep(0.02)
        return None


def test_in_process_with_map_service(tmp_path: Path, free_port: Callable[[], int]) -> None:
    path = tmp_path / "map.sqlite"
    with MapStore(path) as store:
        store.upsert(MapLandmarks.make(LMS))
    port = free_port()
    vid = "loctest"
    ep = f"tcp/127.0.0.1:{port}"
    cfg = load_config("localizer", defaults(), [
        "--listen", ep, "--vehicle-id", vid, "--set", "reorder_window_s=0.0",
        "--set", "initial_pose=[0.0, 0.0, 0.0]", "--set", "initial_pose_known=true",
        "--set", "map_radius_m=60.0"], environ={})
    mcfg = load_config("mapper", mapper_defaults(), ["--connect", ep, "--vehicle-id", vid],
                       environ={})
    app = LocalizerApp(localizer_config(cfg))
    poses = Poses()
    with Node("localizer", cfg) as node, MapStore(path, readonly=True) as ro, \
            Node("mapper", mcfg) as mnode:
        attach(node, app)
        service = MapService(ro)
        attach_mapper(mnode, service)
        upd_pub = mnode.publisher("map_update")
        with open_session(connect=[ep]) as session:
            sub = session.declare_subscriber(key_for("pose", vid), poses)
            deadline = time.monotonic() + 10.0
            while not refresh_map(node, app, 1.0) and time.monotonic() < deadline:
                time.sleep(0.1)
            assert app.cache.version == 1
            assert len(app.cache.view) == 4  # the landmark 200 m away is outside the disc
            t0 = 1_000_000_000
            truth = np.zeros(3)
            for k in range(40):
                stamp = t0 + k * 25_000_000
                session.put(key_for("odometry", vid), encode(odometry_msg(stamp, k)))
                if k % 8 == 4:
                    session.put(key_for("landmarks", vid),
                                encode(landmarks_msg(truth, stamp + 1_000_000, k)))
                time.sleep(0.005)
            p = poses.wait_for(lambda p: p.updated and p.matched == 4, 10.0)
            assert p is not None, f"no update; got {len(poses.got)} poses"
            assert p.status == "tracking" and abs(p.x_m) < 0.05 and p.cov.shape == (3, 3)
            assert poses.wait_for(lambda p: not p.updated, 1.0) is not None  # odometry rate
            # set_pose
            sp = SetPose(header=Header(stamp_ns=t0 + 2_000_000_000, seq=0, source="test"),
                         x_m=1.0, y_m=2.0, phi_rad=0.5, cov=np.eye(3) * 0.01)
            replies = list(session.get(key_for("set_pose", vid), payload=encode(sp), timeout=5.0))
            assert replies and replies[0].ok is not None
            assert decode(replies[0].ok.payload.to_bytes(), Ack).ok
            assert poses.wait_for(lambda p: abs(p.x_m - 1.0) < 1e-9 and abs(p.y_m - 2.0) < 1e-9,
                                  5.0) is not None
            # a new map version: the service publishes, the localizer re-asks
            with MapStore(path) as rw:
                rw.upsert(MapLandmarks.make(np.array([[11.0, 11.0]]), ids=np.array([50])))
            reply = service.whole_if_new()  # the service's watch loop does this
            assert reply is not None and reply.map_version == 2
            upd_pub.put(reply)
            assert poses.wait_for(lambda p: True, 0.1) is not None
            deadline = time.monotonic() + 5.0
            while app.cache.centre_xy is not None and time.monotonic() < deadline:
                time.sleep(0.02)  # the map_update invalidated the cached region
            assert app.cache.centre_xy is None
            deadline = time.monotonic() + 5.0
            while app.cache.version != 2 and time.monotonic() < deadline:
                refresh_map(node, app, 1.0)
                time.sleep(0.05)
            assert app.cache.version == 2 and app.cache.version_changes == 1
            sub.undeclare()
        counts = node.health.counts()
    assert counts["odometry_in"] == 40 and counts["landmarks_in"] == 5
    assert counts["map_version_changes"] >= 1 and counts["set_pose"] == 1


def start_localizer(port: int, vid: str, *args: str) -> subprocess.Popen[bytes]:
    """``natnav localizer`` as a subprocess connected to ``port`` (no NATNAV_ environment)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("NATNAV_")}
    env["PYTHONPATH"] = str(INSTALL_ROOT)
    return subprocess.Popen(
        [sys.executable, "-m", "services.cli", "localizer", "--connect",
         f"tcp/127.0.0.1:{port}", "--vehicle-id", vid, *args],
        cwd=INSTALL_ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def test_subprocess_publishes_poses_and_stops_on_sigint(
    free_port: Callable[[], int], stop_process: StopProcess
) -> None:
    port = free_port()
    vid = "locsub"
    poses = Poses()
    with open_session(listen=[f"tcp/127.0.0.1:{port}"]) as session:
        sub = session.declare_subscriber(key_for("pose", vid), poses)
        proc = start_localizer(port, vid, "--set", "initial_pose=[1.0, 2.0, 90.0]")
        try:
            deadline = time.monotonic() + 20.0
            k = 0
            while time.monotonic() < deadline and not poses.got:
                session.put(key_for("odometry", vid), encode(odometry_msg(k * 25_000_000, k, 1.0)))
                k += 1
                time.sleep(0.025)
            p = poses.wait_for(lambda p: True, 2.0)
            assert p is not None, "no pose from the subprocess"
            assert abs(p.x_m - 1.0) < 0.5 and p.y_m >= 2.0 and p.status in (
                "dead_reckoning", "tracking", "lost")
        finally:
            stopped = stop_process(proc)
            sub.undeclare()
    assert stopped.returncode == 0 and not stopped.killed, stopped.stderr.decode()


def test_bad_config_exits_2() -> None:
    from services.localizer.node import cli
    assert cli(["--set", "vehicle_profile=\"no_such_vehicle\""]) == 2
    assert cli(["--set", "initial_pose=[1.0, 2.0]"]) == 2


def _drive_straight(app: LocalizerApp, seconds: float) -> list[Pose]:
    """1 m/s straight along x from the origin: odometry at 40 Hz, a scan of LMS every
    0.2 s (from the true laser pose); the poses the app published."""
    out: list[Pose] = []
    t0 = 1_000_000_000
    for k in range(int(seconds * 40)):
        stamp = t0 + k * 25_000_000
        out += app.on_odometry(odometry_msg(stamp, k, 1.0), stamp)
        if k % 8 == 4:
            truth = np.array([k * 0.025, 0.0, 0.0])
            out += app.on_landmarks(landmarks_msg(truth, stamp, k), stamp)
    return out


def test_slam_backend_isam2_in_process() -> None:
    cfg = load_config("localizer", defaults(), [
        "--set", "slam=true", "--set", 'slam_backend="isam2"', "--set", "reorder_window_s=0.0",
        "--set", "initial_pose=[0.0, 0.0, 0.0]", "--set", "initial_pose_known=true"],
        environ={})
    from services.localizer.node import localizer_params
    params = localizer_params(cfg)
    assert params.slam and params.slam_backend == "isam2"
    app = LocalizerApp(params.filter, slam=True, slam_backend=params.slam_backend)
    from services.localizer.smoother import SmootherSlam
    backend = app.localizer.filter
    assert isinstance(backend, SmootherSlam)
    poses = _drive_straight(app, 4.0)
    assert backend.n_landmarks == 4 and backend.keyframes >= 15
    upd = [p for p in poses if p.updated and p.matched == 4]
    assert upd, f"no scan matched the 4 landmarks; {len(poses)} poses"
    last = upd[-1]
    # exact odometry and detections: off by the float32 rounding of the ranges only
    # (measured 5e-8 m; the ulp of a float32 range of 10-20 m is 1-2e-6 m)
    x_true = (last.header.stamp_ns - 1_000_000_000) * 1e-9  # 1 m/s from the origin
    assert abs(last.x_m - x_true) < 1e-6 and abs(last.y_m) < 1e-6
    assert last.status == "tracking", last.status


def test_slam_backend_unknown_is_a_bad_value() -> None:
    from services.localizer.node import cli
    assert cli(["--set", "slam=true", "--set", 'slam_backend="graph"']) == 2


def test_subprocess_runs_the_isam2_slam_backend(
    free_port: Callable[[], int], stop_process: StopProcess
) -> None:
    port = free_port()
    vid = "locisam"
    poses = Poses()
    with open_session(listen=[f"tcp/127.0.0.1:{port}"]) as session:
        sub = session.declare_subscriber(key_for("pose", vid), poses)
        proc = start_localizer(
            port, vid, "--set", "slam=true", "--set", 'slam_backend="isam2"', "--set",
            "reorder_window_s=0.0", "--set", "initial_pose=[0.0, 0.0, 0.0]", "--set",
            "initial_pose_known=true")
        try:
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline and not poses.got:  # up and subscribed
                session.put(key_for("odometry", vid), encode(odometry_msg(0, 0)))
                time.sleep(0.05)
            assert poses.got, "no pose from the subprocess"
            t0 = 1_000_000_000
            for k in range(160):  # 4 s at 1 m/s, a scan every 0.2 s
                stamp = t0 + k * 25_000_000
                session.put(key_for("odometry", vid), encode(odometry_msg(stamp, k + 1, 1.0)))
                if k % 8 == 4:
                    session.put(key_for("landmarks", vid), encode(
                        landmarks_msg(np.array([k * 0.025, 0.0, 0.0]), stamp, k)))
                time.sleep(0.004)
            p = poses.wait_for(lambda p: p.updated and p.matched == 4, 10.0)
            assert p is not None, f"no matched SLAM update; got {len(poses.got)} poses"
            assert p.status == "tracking" and abs(p.y_m) < 0.05
        finally:
            stopped = stop_process(proc)
            sub.undeclare()
    assert stopped.returncode == 0 and not stopped.killed, stopped.stderr.decode()
