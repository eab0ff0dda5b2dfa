"""The SLAM backends by name, for the localizer service (``slam_backend``) and
``natnav eval slam`` (``--backend``): one place that makes them.

``gtsam`` is imported only when ``isam2`` is asked for (the EKF backends do not need it).
"""

from __future__ import annotations

import numpy as np

from services.localizer.filters import FilterBackend
from services.localizer.slam import SlamFilter
from services.localizer.types import LocalizerConfig

#: The SLAM backends' names: EKF-SLAM and incremental smoothing (iSAM2).
SLAM_BACKENDS = ("ekf", "isam2")


def make_slam_backend(name: str, config: LocalizerConfig) -> FilterBackend:
    """A fresh SLAM backend ``name`` (one of :data:`SLAM_BACKENDS`) at the config's
    initial pose and covariance.

    Raises:
        ValueError: an unknown name.
    """
    x0 = np.asarray(config.initial_pose, dtype=float)
    P0 = np.diag(config.initial_cov)
    if name == "isam2":
        from services.localizer.smoother import SmootherSlam  # noqa: PLC0415 - gtsam

        return SmootherSlam(x0, P0)
    if name == "ekf":
        return SlamFilter(x0, P0)
    raise ValueError(f"SLAM backend must be one of {', '.join(SLAM_BACKENDS)}, got {name!r}")
