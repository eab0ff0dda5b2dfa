"""Offline replay of a hw_sim run through the CSS extractor and a Localizer (tests only)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from hw_sim.sim import Run
from services.extractor.core import extract
from services.extractor.params import CssParams
from services.localizer.core import LandmarksInput, Localizer, OdometryInput, PoseEstimate


def replay_run(
    loc: Localizer, run: Run, params: CssParams | None = None
) -> Iterator[tuple[int, PoseEstimate]]:
    """Feed ``run``'s odometry and each scan's CSS points to ``loc`` in stamp order.

    Yields ``(k, estimate)`` after scan ``k``: the last estimate the localizer returned
    for it (compare with ``run.scan_pose[k]``).
    """
    css = params or CssParams()
    odom_ns = np.round(run.odom_t_s * 1e9).astype(np.int64)
    events = sorted([(int(t), 0, k) for k, t in enumerate(odom_ns)]
                    + [(int(t), 1, k) for k, t in enumerate(run.scan_t_ns)])
    for t, kind, k in events:
        if kind == 0:
            loc.handle(t, "odometry", OdometryInput(t, float(run.odom_wheel_speed_mps[k]),
                                                    float(run.odom_steer_rad[k])))
            continue
        pts = extract(run.ranges_m[k].astype(float), run.angles_rad, css).points
        yield k, loc.handle(t, "landmarks", LandmarksInput(
            t, np.array([p.range_m for p in pts]), np.array([p.bearing_rad for p in pts])))[-1]
