"""An ACFR car-park run in the SLAM dataset format (``natnav eval slam-export``).

Odometry: the log's rear-left wheel speed (the encoder wheel of the ``acfr_ute``
profile) and steering, as logged. Detections: the CSS extractor's landmarks of every
scan (corners and pole centres, per scan, no persistence) with their covariance
(the extractor's laser-frame ``cov_xy`` moved to range/bearing). GPS: the RTK fixes with
their std. A real-data check of the format and of ``natnav eval slam`` (the car park is
small: no long loop).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from navdata.acfr import load_profiled_run
from navdata.slamcsv import Scan, SlamData
from protocol.pose2d import range_bearing_covariance
from protocol.vehicle import DEFAULT_PROFILE, load_profile
from services.extractor.core import extract
from services.extractor.params import CssParams


def rb_from_xy(range_m: np.ndarray, bearing_rad: np.ndarray, cov_xy: np.ndarray) -> np.ndarray:
    """(M, 2, 2) range/bearing covariance of points with laser-frame covariance ``cov_xy``
    (M, 2, 2) (:func:`protocol.pose2d.range_bearing_covariance` at their x, y)."""
    r = np.asarray(range_m, dtype=float)
    b = np.asarray(bearing_rad, dtype=float)
    return range_bearing_covariance(r * np.cos(b), r * np.sin(b), cov_xy)


def export_acfr(folder: Path, run: int, params: CssParams | None = None,
                profile: str = DEFAULT_PROFILE) -> SlamData:
    """The dataset of ACFR run ``run`` in ``folder`` (data/acfr-carpark-2001 layout), read
    as the vehicle ``profile`` (NAME|PATH) reads it (:func:`navdata.acfr.load_profiled_run`:
    its laser layout, and the laser and GPS on the odometry's clock by its time offsets,
    as eval and the gateway)."""
    r = load_profiled_run(folder, run, load_profile(profile))
    p = params or CssParams()
    scans = []
    for t, ranges in zip(r.laser.stamp_ns.tolist(), r.laser.range_m, strict=True):
        pts = extract(ranges, r.laser.bearing_rad, p).points
        rng = np.array([q.range_m for q in pts], dtype=float)
        brg = np.array([q.bearing_rad for q in pts], dtype=float)
        cov_xy = np.array([q.cov_xy for q in pts], dtype=float).reshape(-1, 2, 2)
        scans.append(Scan(int(t), rng, brg, rb_from_xy(rng, brg, cov_xy),
                          np.full(len(pts), np.nan)))
    return SlamData(
        np.asarray(r.ute.stamp_ns, np.int64), np.asarray(r.ute.speed_mps, float),
        np.asarray(r.ute.steer_rad, float), False, scans,
        np.asarray(r.gps.stamp_ns, np.int64), np.asarray(r.gps.xy_m, float),
        np.asarray(r.gps.sigma_m, float),
        meta={"description": f"ACFR car park 2001, run {run} (natnav eval slam-export): CSS "
                             "landmarks per scan, RTK GPS", "vehicle_profile": profile})
