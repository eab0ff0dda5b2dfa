"""``natnav localizer``: the EKF localizer as a Zenoh service.

Subscribes to ``odometry`` and ``landmarks`` (stream registry) and ``map_update``;
publishes ``pose`` after every odometry sample and after every landmark update, with
its covariance, status, NIS and matched / rejected counts; serves ``set_pose``. A
backend that builds provisional landmarks past the map's edge has them offered to the
map service on ``map_offer`` (:mod:`services.localizer.offering`: changed ones at most
once a second, all at shutdown). The
map comes from the map service: a region ahead of the vehicle is asked for with
``map_query`` and cached; a new region is asked for when the vehicle nears its edge,
and at once when a reply or a ``map_update`` carries a new map version.

Config keys (besides the runtime's common ones; docs/runtime.md for the layers):
:class:`~services.localizer.params.LocalizerParams`: every parameter of the core's
``LocalizerConfig`` (noise, gate, status thresholds, start pose), the map cache
(``map_*``) and ``vehicle_profile``, ``slam``, ``use_landmark_cov``;
``natnav localizer --help`` and docs/localizer.md list them with units and defaults.

Start and restart: with ``checkpoint_path`` the state is written there at most every
``checkpoint_period_s`` (atomic replace; :mod:`services.localizer.checkpoint_file`) and
resumed from at start when at most ``checkpoint_max_age_s`` old (the covariance grown
over the restart gap). Without a fresh checkpoint the localizer starts ``lost`` unless
``initial_pose_known``, and searches the whole map for its pose (``relocalize``; status
``relocalizing``; :mod:`services.localizer.relocalize`).
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from protocol.messages import (
    Ack,
    Header,
    LandmarkOffer,
    Landmarks,
    MapQuery,
    MapReply,
    Odometry,
    Pose,
    SetPose,
)
from protocol.pose2d import range_bearing_covariance
from protocol.vehicle import load_profile
from services.localizer.checkpoint import Checkpoint
from services.localizer.checkpoint_file import CheckpointWriter, load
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
from services.localizer.offering import OfferTracker
from services.localizer.params import LocalizerParams
from services.localizer.relocalize import Relocalizer, RelocParams
from services.localizer.slambackends import make_slam_backend
from services.runtime.command import entry_point, service_args
from services.runtime.config import Config
from services.runtime.node import Node
from services.runtime.params import defaults as schema_defaults
from services.runtime.shutdown import shutdown_signals

SERVICE = "localizer"
STATUS_CODE = {"tracking": 0.0, "dead_reckoning": 1.0, "lost": 2.0, "relocalizing": 3.0}


def defaults() -> dict[str, Any]:
    """Config defaults of the localizer service."""
    return schema_defaults(LocalizerParams)


def localizer_params(config: Config) -> LocalizerParams:
    """The service's parameters from its config, checked, with the core's geometry taken
    from ``vehicle_profile``.

    Raises:
        BadValueError: a value of the wrong type or out of range (naming the key).
        VehicleProfileError: the vehicle profile cannot be loaded.
    """
    params: LocalizerParams = config.build(LocalizerParams)
    geometry = load_profile(params.vehicle_profile).geometry
    return replace(params, filter=replace(params.filter, geometry=geometry,
                                          start_trusted=params.initial_pose_known))


def localizer_config(config: Config) -> LocalizerConfig:
    """The core's config from the service config (raises ConfigError)."""
    return localizer_params(config).filter


def rb_covariance(msg: Landmarks) -> np.ndarray:
    """(M, 2, 2) range/bearing covariance from the laser-frame ``cov_xy`` of a scan."""
    return range_bearing_covariance(msg.x_m, msg.y_m, msg.cov_xy)


def view_from_reply(reply: MapReply) -> MapView:
    """A map view of a ``MapReply``."""
    return MapView.from_arrays(np.column_stack([reply.x_m, reply.y_m]), reply.cov_xy,
                               reply.ids, int(reply.map_version), kind=reply.kind,
                               exist_prob=reply.exist_prob)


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
        config: core config; slam: use a SLAM backend; slam_backend: which (``ekf`` or
            ``isam2``); cache: map cache parameters;
        use_landmark_cov: take each scan's cov_xy as the observation covariance;
        reloc: parameters of the whole-map search while lost (None: no search; never
            with the SLAM backend).
    """

    def __init__(self, config: LocalizerConfig, *, slam: bool = False, slam_backend: str = "ekf",
                 cache: CacheParams | None = None, use_landmark_cov: bool = False,
                 reloc: RelocParams | None = None, session: str = "localizer") -> None:
        self.cache = MapCache(cache)
        backend = make_slam_backend(slam_backend, config) if slam else None
        relocalizer = Relocalizer(reloc) if reloc is not None and not slam else None
        self.localizer = Localizer(config, map_provider=self._provider, backend=backend,
                                   relocalizer=relocalizer)
        self.use_landmark_cov = use_landmark_cov
        self.offers = OfferTracker(session, SERVICE)
        self._lock = threading.Lock()
        self._pose = np.array(config.initial_pose, dtype=float)
        self._stamp_ns = 0
        self._global: MapView | None = None

    def _provider(self, pose: np.ndarray) -> MapView:
        """The cached region, or the whole map when the pose is outside the region
        (right after a relocalization, before the next region query)."""
        view = self.cache.provider(pose)
        g = self._global
        if g is None or self.cache.whole:
            return view
        c = self.cache.centre_xy
        inner = self.cache.params.radius_m - self.localizer.config.max_range_m
        if c is None or float(np.hypot(pose[0] - c[0], pose[1] - c[1])) > inner:
            return g if g.version >= view.version else view
        return view

    def needs_whole_map(self) -> bool:
        """True when the relocalizer has no whole map of the current version."""
        with self._lock:
            if self.localizer.reloc is None:
                return False
            g = self._global
            return g is None or (self.cache.version != 0 and g.version != self.cache.version)

    def on_whole_map(self, reply: MapReply) -> None:
        """The whole map (a whole-map reply or a ``map_update``): for the relocalizer."""
        view = view_from_reply(reply)
        with self._lock:
            if self._global is not None and self._global.version == view.version:
                return
            self._global = view
            self.localizer.set_global_map(view)

    def checkpoint(self, now_ns: int, vehicle_id: str) -> Checkpoint | None:
        """The localizer's checkpoint now (wall clock ``now_ns``)."""
        with self._lock:
            return self.localizer.checkpoint(now_ns, vehicle_id)

    def pose(self) -> np.ndarray:
        """(3,) latest pose estimate."""
        with self._lock:
            return self._pose.copy()

    def _out(self, est: list[PoseEstimate], rx_ns: int) -> list[Pose]:
        if est:
            self._pose = est[-1].pose.copy()
            self._stamp_ns = max(self._stamp_ns, int(est[-1].stamp_ns))
        return [to_pose_msg(e, rx_ns) for e in est]

    def offer_due(self, final: bool = False) -> LandmarkOffer | None:
        """The provisional landmarks to offer the map service now, if any."""
        with self._lock:
            return self.offers.due(self.localizer.filter, self._stamp_ns, self.cache.version,
                                   final)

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

    def release_held(self, now_ns: int) -> list[Pose]:
        """Scans held for their odometry longer than the core's ``scan_hold_s``."""
        with self._lock:
            return self._out(self.localizer.release_held(now_ns), 0)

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
        """A whole-map publication: a new version invalidates the cached region (and
        the relocalizer searches the new map)."""
        self.on_whole_map(reply)
        with self._lock:
            if int(reply.map_version) == self.cache.version:
                return False
            self.cache.invalidate()
            return True


def attach(node: Node, app: LocalizerApp) -> Callable[[list[Pose]], None]:
    """Wire the app into a started node: subscriptions, the pose publisher, set_pose.
    Returns the function that publishes poses (and updates health)."""
    pub = node.publisher("pose")
    dropped = [0]
    held = [0]

    def publish(poses: list[Pose]) -> None:
        for p in poses:
            pub.put(p)
        node.health.count("poses_out", len(poses))
        st = app.localizer.stats
        if st.dropped_late > dropped[0]:
            node.health.drop("late_input", st.dropped_late - dropped[0])
            dropped[0] = st.dropped_late
        if st.held_released > held[0]:
            node.health.count("scans_released_unheld", st.held_released - held[0])
            held[0] = st.held_released
        node.health.metric("reorder_window_ms", app.localizer.reorder_window_ns() / 1e6)
        node.health.metric("late_compensated", float(st.late_compensated))
        if poses:
            last = poses[-1]
            node.health.metric("status", STATUS_CODE.get(last.status, 2.0))
            node.health.metric("pos_std_m", float(math.sqrt(max(last.cov[0, 0], last.cov[1, 1]))))
            node.health.set_status("degraded" if last.status in ("lost", "relocalizing")
                                   else None)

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
    return publish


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


def fetch_whole_map(node: Node, app: LocalizerApp, timeout_s: float) -> bool:
    """Ask the map service for the whole map (the relocalizer's); True when stored."""
    q = MapQuery(header=Header(stamp_ns=time.time_ns(), seq=0, source=SERVICE),
                 centre_x_m=0.0, centre_y_m=0.0, radius_m=0.0, whole=True)
    replies = [r for r in node.query("map_query", q, timeout_s=timeout_s)
               if isinstance(r, MapReply)]
    if not replies:
        return False
    app.on_whole_map(max(replies, key=lambda r: int(r.map_version)))
    node.health.count("whole_map_queries")
    return True


def start_from_checkpoint(app: LocalizerApp, params: LocalizerParams, vehicle_id: str,
                          now_ns: int) -> str:
    """Resume from the configured checkpoint if there is a usable one; the log line of
    what the start is based on ("" when no checkpoint is configured)."""
    path = params.checkpoint_path
    if not path:
        return ""
    loaded = load(Path(path), now_ns, params.checkpoint_max_age_s, vehicle_id)
    loc = app.localizer
    if loaded.state == "missing":
        how = "from its configured pose" if loc.trusted else "lost, relocalizing from the map"
        return f"no checkpoint at {path}: starting {how}"
    ckpt = loaded.checkpoint
    if loaded.state == "fresh" and ckpt is not None:
        loc.resume(ckpt, params.checkpoint_max_age_s)
        return f"resuming from checkpoint {loaded.detail}"
    # the vehicle ran before and may have moved since: never the configured pose
    guess = ckpt if ckpt is not None and loaded.state == "too_old" else None
    if guess is not None:
        loc.resume(replace(guess, status="lost"), 0.0)
    else:
        loc.distrust()
    return f"checkpoint {loaded.detail}: starting lost, relocalizing from the map"


def main(config: Config) -> int:
    """Run the localizer until SIGINT/SIGTERM; 0 on a clean stop.

    Raises:
        ConfigError: a bad value or vehicle profile, before the session is opened.
    """
    params = localizer_params(config)
    app = LocalizerApp(params.filter, slam=params.slam, slam_backend=params.slam_backend,
                       cache=params.cache,
                       use_landmark_cov=params.use_landmark_cov,
                       reloc=params.reloc if params.relocalize else None,
                       session=f"{SERVICE}-{os.getpid()}-{time.time_ns()}")
    period = params.map_poll_period_s
    timeout = params.map_query_timeout_s
    start = start_from_checkpoint(app, params, config.vehicle_id, time.time_ns())
    if start:
        sys.stderr.write(f"natnav localizer: {start}\n")
        sys.stderr.flush()
    writer = (CheckpointWriter(Path(params.checkpoint_path), params.checkpoint_period_s)
              if params.checkpoint_path else None)
    with Node(SERVICE, config) as node:
        publish = attach(node, app)
        offers = node.publisher("map_offer")

        def offer(final: bool = False) -> None:
            msg = app.offer_due(final)
            if msg is not None:
                offers.put(msg)
                node.health.count("offers")
                node.health.metric("offered_landmarks", float(len(msg)))

        with shutdown_signals(node.stop):
            while not node.wait(period):
                refresh_map(node, app, timeout)
                if app.needs_whole_map():
                    fetch_whole_map(node, app, timeout)
                now = time.time_ns()
                publish(app.release_held(now))
                flags = app.localizer.check_timeouts(now)
                node.health.metric("odometry_timeout", 1.0 if "odometry_timeout" in flags else 0.0)
                if writer is not None:
                    failures = writer.failures
                    if writer.maybe_write(app.checkpoint(now, config.vehicle_id), now):
                        node.health.count("checkpoints_written")
                    elif writer.failures > failures:
                        node.health.drop("checkpoint_write_failed")
                        node.health.error(writer.last_error)
                st = app.localizer.stats
                node.health.metric("relocalized", float(st.relocalized))
                node.health.metric("relocalization_rejected", float(st.verify_failed))
                node.health.metric("resumed", float(st.resumed))
                offer()
        offer(final=True)
    return 0


@entry_point(SERVICE)
def cli(argv: list[str]) -> int:
    """Entry point of ``natnav localizer``: parse the layered config, then :func:`main`."""
    config, _ = service_args(SERVICE, LocalizerParams, argv, description=__doc__)
    return main(config)
