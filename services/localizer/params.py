"""The keys of ``natnav localizer``, declared once (``--help`` and docs/localizer.md are
generated from :class:`LocalizerParams`).

Every field of the core's :class:`~services.localizer.types.LocalizerConfig` is a key
(its noise models too: ``range_std_m``, ``steer_std_deg``, ...), the map cache's fields
are ``map_*`` keys, and the node has a few of its own.
"""

from __future__ import annotations

from dataclasses import dataclass

from services.localizer.mapcache import CacheParams
from services.localizer.relocalize import RelocParams
from services.localizer.types import LocalizerConfig
from services.runtime.params import nested, param, vehicle_profile_param


@dataclass(frozen=True)
class LocalizerParams:
    """Every key of ``natnav localizer`` (besides the runtime's common ones)."""

    vehicle_profile: str = vehicle_profile_param(
        "its geometry (L, encoder side and H, a, b) is the motion model's")
    slam: bool = param(False, "", "SLAM: adds landmarks where the map has none (the cached "
                       "map is its prior); slam_backend says which")
    slam_backend: str = param(
        "ekf", "", "the SLAM backend when slam is true: ekf (EKF-SLAM, services/localizer/"
        "slam.py; small maps, ~1 ms a scan) or isam2 (incremental smoothing on a factor graph, "
        "services/localizer/smoother.py; long routes, thousands of landmarks, loop closure, "
        "odometry scale and steering bias estimated; docs/slam.md)", choices=("ekf", "isam2"))
    use_landmark_cov: bool = param(False, "", "use each scan's cov_xy as the observation "
                                   "covariance instead of range_std_m / bearing_std_deg")
    map_query_timeout_s: float = param(1.0, "s", "longest wait for the map service's reply "
                                       "to a region query", gt=0.0)
    map_poll_period_s: float = param(0.1, "s", "how often the node checks whether a new map "
                                     "region is due (and the odometry timeout)", gt=0.0)
    initial_pose_known: bool = param(
        False, "", "initial_pose is the vehicle's real start pose (e.g. surveyed, or DGPS); "
        "false: there is no known pose, the localizer starts lost and relocalizes from the "
        "map (relocalize). A fresh checkpoint always wins over initial_pose")
    relocalize: bool = param(True, "", "search the whole map for the pose while lost or "
                             "without a trusted pose (status relocalizing; not with slam)")
    checkpoint_path: str = param(
        "", "path", "file the state (pose, covariance, status, map version) is checkpointed "
        "to and resumed from at start; \"\" = no checkpoint. An existing one that is too old, "
        "torn or of another vehicle starts the localizer lost (never from initial_pose: the "
        "vehicle has moved since)")
    checkpoint_period_s: float = param(0.5, "s", "at most one checkpoint write per this "
                                       "period", gt=0.0)
    checkpoint_max_age_s: float = param(30.0, "s", "a checkpoint older than this (wall "
                                        "clock), or a restart gap longer than this (sensor "
                                        "clock), is not resumed from", gt=0.0)
    cache: CacheParams = nested(CacheParams, "map_", "the map region cache")
    reloc: RelocParams = nested(RelocParams, "reloc_", "the global relocalization search")
    filter: LocalizerConfig = nested(LocalizerConfig, "", "the EKF (keys without prefix)")
