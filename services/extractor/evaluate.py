"""Extractor over a whole recorded run, scored by repeatability (pure: takes the run
already loaded, see :mod:`services.extractor.acfr`)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from services.extractor.acfr import AcfrRun
from services.extractor.core import extract
from services.extractor.groundtruth import relative_motion
from services.extractor.params import CssParams
from services.extractor.persistence import PersistenceTracker
from services.extractor.repeatability import Repeatability, repeatability, to_world

FloatArray = npt.NDArray[np.float64]


def landmarks_in_world(
    run: AcfrRun,
    params: CssParams,
    *,
    kinds: Sequence[str] = ("corner", "point"),
    persistent: bool = True,
) -> list[FloatArray]:
    """World positions (Lk, 2) of every scan's landmarks.

    With ``persistent`` the dominant points go through the k-of-n
    :class:`PersistenceTracker`, with the inter-scan motion taken from the ground-truth
    poses (standing in for odometry). Landmarks are projected with the scan's pose.
    """
    tracker = PersistenceTracker(params)
    out: list[FloatArray] = []
    for k in range(run.t_s.size):
        pts = [q for q in extract(run.ranges_m[k], run.angles_rad, params).points if q.kind in kinds]
        if persistent:
            motion = relative_motion(run.pose[k - 1], run.pose[k]) if k else (0.0, 0.0, 0.0)
            pts = [lm.point for lm in tracker.update(pts, motion)]
        xy = np.array([[q.x_m, q.y_m] for q in pts], dtype=np.float64).reshape(-1, 2)
        out.append(to_world(run.pose[k], xy))
    return out


def run_repeatability(
    run: AcfrRun, params: CssParams, *, kinds: Sequence[str] = ("corner", "point"), persistent: bool = True
) -> Repeatability:
    """Repeatability (re-observed within 0.30 m on a pass >= 20 s later) of a run."""
    lw = landmarks_in_world(run, params, kinds=kinds, persistent=persistent)
    return repeatability(run.t_s, run.pose, run.ranges_m, run.angles_rad, lw)
