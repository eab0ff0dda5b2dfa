"""Extractor over a whole recorded run, scored by repeatability (pure: takes the run
already loaded by :func:`navdata.acfr.load_run`, see :func:`posed_scans`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from navdata.acfr import AcfrRun, bearings
from navdata.groundtruth import scan_poses
from protocol.pose2d import relative, to_world
from protocol.vehicle import VehicleGeometry
from services.extractor.core import extract
from services.extractor.params import CssParams
from services.extractor.persistence import PersistenceTracker
from services.extractor.repeatability import Repeatability, repeatability

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class PosedScans:
    """A run's scans with a ground-truth pose: ``ranges_m`` (K, 361) with NaN for invalid,
    ``angles_rad`` (361,) in the laser frame, ``t_s`` (K,) scan times from the first GPS
    fix, ``pose`` (K, 3) the GPS laser pose [x_east_m, y_north_m, phi_rad] at each scan,
    ``intensity`` (K, 361)."""

    ranges_m: FloatArray
    angles_rad: FloatArray
    t_s: FloatArray
    pose: FloatArray
    intensity: npt.NDArray[np.uint8]


def posed_scans(run: AcfrRun, geom: VehicleGeometry | None = None) -> PosedScans:
    """The scans of a loaded run, posed by :func:`navdata.groundtruth.scan_poses`
    (the GPS track interpolated to the scans, slip-corrected with the vehicle ``geom``,
    default :func:`protocol.vehicle.default_geometry`); bearings from :func:`bearings`."""
    t_s, pose = scan_poses(run, geom)
    ranges = run.laser.range_m
    return PosedScans(ranges, bearings(ranges.shape[1]), t_s, pose, run.laser.intensity)


def landmarks_in_world(
    run: PosedScans,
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
            motion = relative(run.pose[k - 1], run.pose[k]) if k else (0.0, 0.0, 0.0)
            pts = [lm.point for lm in tracker.update(pts, motion)]
        xy = np.array([[q.x_m, q.y_m] for q in pts], dtype=np.float64).reshape(-1, 2)
        out.append(to_world(run.pose[k], xy))
    return out


def run_repeatability(
    run: PosedScans, params: CssParams, *, kinds: Sequence[str] = ("corner", "point"), persistent: bool = True
) -> Repeatability:
    """Repeatability (re-observed within 0.30 m on a pass >= 20 s later) of a run."""
    lw = landmarks_in_world(run, params, kinds=kinds, persistent=persistent)
    return repeatability(run.t_s, run.pose, run.ranges_m, run.angles_rad, lw)
