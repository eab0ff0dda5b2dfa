"""``natnav localizer``: the EKF localizer as a Zenoh service.

Subscribes to ``odometry`` and ``landmarks`` (stream registry) and ``map_update``;
publishes ``pose`` after every odometry sample and after every landmark update, with
its covariance, status, NIS and matched / rejected counts; serves ``set_pose``. The
map comes from the map service: a region ahead of the vehicle is asked for with
``map_query`` and cached; a new region is asked for when the vehicle nears its edge,
and at once when a reply or a ``map_update`` carries a new map version.

Config keys (besides the runtime's common ones; docs/runtime.md for the layers,
docs/localizer.md for their meaning):
- ``vehicle_profile`` (str, "acfr_ute"): geometry L, H, a, b.
- noise: ``speed_std_mps`` (0.05), ``speed_scale_std`` (0.05, fraction of speed),
  ``steer_std_deg`` (5.0), ``range_std_m`` (0.07), ``bearing_std_deg`` (0.7),
  ``use_landmark_cov`` (false: the scan's cov_xy instead of the range/bearing stds).
- gate and status: ``gate_probability`` (0.99), ``max_range_m`` (30),
  ``reorder_window_s`` (0.05), ``tracking_timeout_s`` (2), ``lost_after_s`` (15),
  ``lost_match_ratio`` (0.4), ``lost_pos_std_m`` (2.0; raise it for SLAM without a
  map, where the absolute uncertainty grows by design), ``odometry_timeout_s`` (0.5).
- start: ``initial_pose`` ([x_m, y_m, phi_deg], [0, 0, 0]), ``initial_std``
  ([m, m, deg], [0.1, 0.1, 2]).
- ``slam`` (false): EKF-SLAM backend (adds landmarks where the map has none).
- map cache: ``map_radius_m`` (80), ``map_lookahead_m`` (20), ``map_refresh_m`` (20),
  ``map_query_timeout_s`` (1.0), ``map_poll_period_s`` (0.1).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from typing import Any

import numpy as np

from protocol.messages import Ack, Header, Landmarks, MapQuery, MapReply, Odometry, Pose, SetPose
from protocol.vehicle import DEFAULT_PROFILE, VehicleProfileError, load_profile
from services.localizer.core import (
    LandmarksInput,
    Localizer,
    LocalizerConfig,
    OdometryInput,
    PoseEstimate,
    SetPoseInput,
)
from services.localizer.mapcache import CacheParams, MapCache
from services.localizer.mapview import MapView
from services.localizer.model import ObservationNoise, ProcessNoise
from services.localizer.slam import SlamFilter
from services.runtime.config import Config, ConfigError, load_config
from services.runtime.node import Node
from services.runtime.shutdown import shutdown_signals

SERVICE = "localizer"
STATUS_CODE = {"tracking": 0.0, "dead_reckoning": 1.0, "lost": 2.0}


def defaults() -> dict[str, Any]:
    """Config defaults of the localizer service."""
    return {
        "vehicle_profile": DEFAULT_PROFILE,
        "speed_std_mps": 0.05,
        "speed_scale_std": 0.05,
        "steer_std_deg": 5.0,
        "range_std_m": 0.07,
        "bearing_std_deg": 0.7,
        "use_landmark_cov": False,
        "gate_probability": 0.99,
        "max_range_m": 30.0,
        "reorder_window_s": 0.05,
        "tracking_timeout_s": 2.0,
        "lost_after_s": 15.0,
        "lost_match_ratio": 0.4,
        "lost_pos_std_m": 2.0,
        "odometry_timeout_s": 0.5,
        "initial_pose": [0.0, 0.0, 0.0],
        "initial_std": [0.1, 0.1, 2.0],
        "slam": False,
        "map_radius_m": 80.0,
        "map_lookahead_m": 20.0,
        "map_refresh_m": 20.0,
        "map_query_timeout_s": 1.0,
        "map_poll_period_s": 0.1,
    }


def localizer_config(config: Config) -> LocalizerConfig:
    """The core's config from the service config (raises VehicleProfileError, ValueError)."""
    prof = load_profile(config.get_str("vehicle_profile"))
    pose = [float(v) for v in config.get_list("initial_pose")]
    std = [float(v) for v in config.get_list("initial_std")]
    if len(pose) != 3 or len(std) != 3:
        raise ValueError("initial_pose and initial_std take 3 numbers [m, m, deg]")
    return LocalizerConfig(
        geometry=prof.geometry,
        process_noise=ProcessNoise(config.get_float("speed_std_mps"),
                                   config.get_float("speed_scale_std"),
                                   math.radians(config.get_float("steer_std_deg"))),
        observation_noise=ObservationNoise(config.get_float("range_std_m"),
                                           math.radians(config.get_float("bearing_std_deg"))),
        gate_probability=config.get_float("gate_probability"),
        max_range_m=config.get_float("max_range_m"),
        reorder_window_s=config.get_float("reorder_window_s"),
        tracking_timeout_s=config.get_float("tracking_timeout_s"),
        lost_after_s=config.get_float("lost_after_s"),
        lost_match_ratio=config.get_float("lost_match_ratio"),
        lost_pos_std_m=config.get_float("lost_pos_std_m"),
        odometry_timeout_s=config.get_float("odometry_timeout_s"),
        initial_pose=(pose[0], pose[1], math.radians(pose[2])),
        initial_cov=(std[0] ** 2, std[1] ** 2, math.radians(std[2]) ** 2),
    )


def rb_covariance(msg: Landmarks) -> np.ndarray:
    """(M, 2, 2) range/bearing covariance from the laser-frame ``cov_xy`` of a scan."""
    x = msg.x_m.astype(float)
    y = msg.y_m.astype(float)
    r2 = np.maximum(x * x + y * y, 1e-9)
    r = np.sqrt(r2)
    J = np.zeros((len(x), 2, 2))
    J[:, 0, 0], J[:, 0, 1] = x / r, y / r
    J[:, 1, 0], J[:, 1, 1] = -y / r2, x / r2
    return np.asarray(np.einsum("mij,mjk,mlk->mil", J, msg.cov_xy.astype(float), J))


def view_from_reply(reply: MapReply) -> MapView:
    """A map view of a ``MapReply``."""
    return MapView.from_arrays(np.column_stack([reply.x_m, reply.y_m]), reply.cov_xy,
                               reply.ids, int(reply.map_version))


def to_pose_msg(e: PoseEstimate, rx_stamp_ns: int) -> Pose:
    """A wire ``Pose`` from a core estimate."""
    return Pose(
        header=Header(stamp_ns=int(e.stamp_ns), seq=0, source=SERVICE),
        x_m=float(e.pose[0]), y_m=float(e.pose[1]), phi_rad=float(e.pose[2]),
        cov=np.asarray(e.cov, dtype=np.float64), status=e.status,
        updated=e.source == "update", nis=float(np.mean(e.nis)) if e.nis else float("nan"),
        matched=int(e.matched), rejected=int(e.rejected), input_rx_stamp_ns=int(rx_stamp_ns),
    )


class LocalizerApp:
    """The node's behaviour, transport-free: messages in, pose messages out (thread-safe).

    Args:
        config: core config; slam: use the SLAM backend; cache: map cache parameters;
        use_landmark_cov: take each scan's cov_xy as the observation covariance.
    """

    def __init__(self, config: LocalizerConfig, *, slam: bool = False,
                 cache: CacheParams | None = None, use_landmark_cov: bool = False) -> None:
        self.cache = MapCache(cache)
        backend = None
        if slam:
            backend = SlamFilter(np.array(config.initial_pose), np.diag(config.initial_cov))
        self.localizer = Localizer(config, map_provider=self.cache.provider, backend=backend)
        self.use_landmark_cov = use_landmark_cov
        self._lock = threading.Lock()
        self._pose = np.array(config.initial_pose, dtype=float)

    def pose(self) -> np.ndarray:
        """(3,) latest pose estimate."""
        with self._lock:
            return self._pose.copy()

    def _out(self, est: list[PoseEstimate], rx_ns: int) -> list[Pose]:
        if est:
            self._pose = est[-1].pose.copy()
        return [to_pose_msg(e, rx_ns) for e in est]

    def on_odometry(self, msg: Odometry, now_ns: int) -> list[Pose]:
        """An odometry message (rear-left encoder wheel speed and steering)."""
        inp = OdometryInput(msg.header.stamp_ns, float(msg.wheel_speed_mps), float(msg.steer_rad))
        with self._lock:
            return self._out(self.localizer.handle(now_ns, "odometry", inp), msg.rx_stamp_ns)

    def on_landmarks(self, msg: Landmarks, now_ns: int) -> list[Pose]:
        """A landmarks message of one scan."""
        cov = rb_covariance(msg) if self.use_landmark_cov else None
        inp = LandmarksInput(msg.header.stamp_ns, msg.range_m.astype(float),
                             msg.bearing_rad.astype(float), cov)
        with self._lock:
            return self._out(self.localizer.handle(now_ns, "landmarks", inp),
                             msg.scan_rx_stamp_ns)

    def on_set_pose(self, msg: SetPose, now_ns: int) -> list[Pose]:
        """Re-initialise at ``msg`` (stamp = the message header's)."""
        inp = SetPoseInput(msg.header.stamp_ns, np.array([msg.x_m, msg.y_m, msg.phi_rad]),
                           np.asarray(msg.cov, dtype=float))
        with self._lock:
            return self._out(self.localizer.set_pose_now(inp), 0)

    def map_due(self) -> tuple[float, float, float] | None:
        """The region query to make now, if any."""
        with self._lock:
            return self.cache.due(self._pose)

    def on_map_reply(self, reply: MapReply, centre_xy: tuple[float, float] | None) -> bool:
        """Store a region (or whole-map) reply; True when the map version changed."""
        view = view_from_reply(reply)
        with self._lock:
            return self.cache.store(view, centre_xy)

    def on_map_update(self, reply: MapReply) -> bool:
        """A whole-map publication: a new version invalidates the cached region."""
        with self._lock:
            if int(reply.map_version) == self.cache.version:
                return False
            self.cache.invalidate()
            return True


def attach(node: Node, app: LocalizerApp) -> None:
    """Wire the app into a started node: subscriptions, the pose publisher, set_pose."""
    pub = node.publisher("pose")
    dropped = [0]

    def publish(poses: list[Pose]) -> None:
        for p in poses:
            pub.put(p)
        node.health.count("poses_out", len(poses))
        st = app.localizer.stats
        if st.dropped_late > dropped[0]:
            node.health.drop("late_input", st.dropped_late - dropped[0])
            dropped[0] = st.dropped_late
        if poses:
            last = poses[-1]
            node.health.metric("status", STATUS_CODE.get(last.status, 2.0))
            node.health.metric("pos_std_m", float(math.sqrt(max(last.cov[0, 0], last.cov[1, 1]))))
            node.health.set_status("degraded" if last.status == "lost" else None)

    def on_odometry(msg: Odometry) -> None:
        node.health.count("odometry_in")
        publish(app.on_odometry(msg, time.time_ns()))

    def on_landmarks(msg: Landmarks) -> None:
        node.health.count("landmarks_in")
        poses = app.on_landmarks(msg, time.time_ns())
        for p in poses:
            if p.updated and not math.isnan(p.nis):
                node.health.metric("nis_mean", p.nis)
        publish(poses)

    def on_map_update(msg: MapReply) -> None:
        if app.on_map_update(msg):
            node.health.count("map_version_changes")

    def on_set_pose(msg: SetPose) -> Ack:
        publish(app.on_set_pose(msg, time.time_ns()))
        node.health.count("set_pose")
        return Ack(header=Header(stamp_ns=msg.header.stamp_ns, seq=0, source=SERVICE), ok=True,
                   message="pose set")

    node.subscribe("odometry", on_odometry, Odometry)
    node.subscribe("landmarks", on_landmarks, Landmarks)
    node.subscribe("map_update", on_map_update, MapReply, min_rate_hz=0.0)
    node.queryable("set_pose", on_set_pose, SetPose)
    # ROS 2 (config ros2 = true): RViz's /initialpose, checked, into the same handler.
    node.subscribe_ros2_set_pose(on_set_pose)


def refresh_map(node: Node, app: LocalizerApp, timeout_s: float) -> bool:
    """Ask the map service for the due region (if any); True when a reply was stored."""
    due = app.map_due()
    if due is None:
        return False
    cx, cy, radius = due
    q = MapQuery(header=Header(stamp_ns=time.time_ns(), seq=0, source=SERVICE),
                 centre_x_m=cx, centre_y_m=cy, radius_m=radius)
    replies = [r for r in node.query("map_query", q, timeout_s=timeout_s)
               if isinstance(r, MapReply)]
    if not replies:
        node.health.drop("map_query_unanswered")
        return False
    best = max(replies, key=lambda r: int(r.map_version))
    if app.on_map_reply(best, (cx, cy)):
        node.health.count("map_version_changes")
    node.health.count("map_queries")
    node.health.metric("map_version", float(best.map_version))
    node.health.metric("map_landmarks", float(len(best)))
    return True


def main(config: Config) -> int:
    """Run the localizer until SIGINT/SIGTERM; 0 on a clean stop, 2 for a bad config."""
    try:
        core = localizer_config(config)
    except (VehicleProfileError, ValueError) as e:
        sys.stderr.write(f"natnav localizer: {e}\n")
        return 2
    app = LocalizerApp(
        core, slam=config.get_bool("slam"),
        cache=CacheParams(config.get_float("map_radius_m"), config.get_float("map_lookahead_m"),
                          config.get_float("map_refresh_m")),
        use_landmark_cov=config.get_bool("use_landmark_cov"))
    period = config.get_float("map_poll_period_s")
    timeout = config.get_float("map_query_timeout_s")
    with Node(SERVICE, config) as node:
        attach(node, app)
        with shutdown_signals(node.stop):
            while not node.wait(period):
                refresh_map(node, app, timeout)
                flags = app.localizer.check_timeouts(time.time_ns())
                node.health.metric("odometry_timeout", 1.0 if "odometry_timeout" in flags else 0.0)
    return 0


def cli(argv: list[str]) -> int:
    """Entry point of ``natnav localizer``: parse the layered config, then :func:`main`."""
    try:
        config = load_config(SERVICE, defaults(), list(argv))
    except ConfigError as e:
        sys.stderr.write(f"natnav localizer: {e}\n")
        return 2
    return main(config)
