"""The extractor service without transport: scans and odometry in, landmark messages
out. The node (:mod:`services.extractor.node`) wraps it in Zenoh; tests drive it
directly. Thread-safe (scan and odometry callbacks run on different threads).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from protocol.messages import (
    LANDMARK_CORNER,
    LANDMARK_POINT,
    Header,
    Landmarks,
    LaserScan,
    Odometry,
    ScaleSpace,
)
from protocol.pose2d import relative
from protocol.vehicle import VehicleGeometry
from services.extractor.core import extract
from services.extractor.errors import ExtractorError
from services.extractor.odometry import OdometryIntegrator
from services.extractor.params import CssParams
from services.extractor.persistence import PersistenceTracker
from services.extractor.types import ExtractionResult, Landmark


@dataclass
class Counters:
    """Health counters of the service (cumulative)."""

    scans_in: int = 0
    odometry_in: int = 0
    landmarks_out: int = 0
    drops: dict[str, int] = field(default_factory=dict)
    last_processing_s: float = 0.0

    def drop(self, reason: str) -> None:
        self.drops[reason] = self.drops.get(reason, 0) + 1


class ExtractorService:
    """CSS extraction + persistence for a stream of scans, with odometry motion."""

    def __init__(self, params: CssParams, geometry: VehicleGeometry | None = None, *,
                 source: str = "extractor") -> None:
        self.params = params
        self.counters = Counters()
        self._odo = OdometryIntegrator(geometry)
        self._tracker = PersistenceTracker(params)
        self._prev_pose: tuple[float, float, float] | None = None
        self._prev_stamp_ns: int | None = None
        self._lock = threading.Lock()
        self._source = source

    def on_odometry(self, msg: Odometry) -> None:
        """Feed one odometry sample (header stamp = time of validity)."""
        with self._lock:
            self.counters.odometry_in += 1
            if not self._odo.add(msg.header.stamp_ns, msg.wheel_speed_mps, msg.steer_rad):
                self.counters.drop("odometry_out_of_order")

    def on_scan(self, msg: LaserScan, *, want_scale_space: bool = False) -> tuple[Landmarks | None, ScaleSpace | None]:
        """Landmarks of one scan (header stamp and seq = the scan's); None on a bad scan."""
        t0 = time.perf_counter()
        with self._lock:
            self.counters.scans_in += 1
            stamp = msg.header.stamp_ns
            if self._prev_stamp_ns is not None and stamp <= self._prev_stamp_ns:
                self.counters.drop("scan_out_of_order")
                return None, None
            try:
                res = extract(msg.ranges_m, msg.angles_rad(), self.params, want_scale_space=want_scale_space)
            except ExtractorError:
                self.counters.drop("bad_scan")
                return None, None
            pose = self._odo.pose_at(stamp)
            if pose is None:
                self.counters.drop("no_odometry")  # counted; the scan is still used
                motion = (0.0, 0.0, 0.0)
                self._tracker.reset()
            elif self._prev_pose is None:
                motion = (0.0, 0.0, 0.0)
            else:
                motion = relative(self._prev_pose, pose)
            self._prev_pose = pose
            self._prev_stamp_ns = stamp
            lms = self._tracker.update(res.points, motion)
            dt = time.perf_counter() - t0
            self.counters.last_processing_s = dt
            self.counters.landmarks_out += len(lms)
            out = landmarks_message(msg, lms, dt, self._source)
            ss = scale_space_message(msg, res, self._source) if want_scale_space else None
            return out, ss


def landmarks_message(scan: LaserScan, lms: list[Landmark], processing_s: float, source: str) -> Landmarks:
    """The wire message of a scan's landmarks (float32 arrays, length M)."""
    n = len(lms)
    f4 = np.float32
    pts = [lm.point for lm in lms]
    cov = np.array([p.cov_xy for p in pts], dtype=f4).reshape(n, 2, 2)
    return Landmarks(
        header=Header(stamp_ns=scan.header.stamp_ns, seq=scan.header.seq, source=source),
        scan_seq=scan.header.seq,
        x_m=np.array([p.x_m for p in pts], dtype=f4),
        y_m=np.array([p.y_m for p in pts], dtype=f4),
        range_m=np.array([p.range_m for p in pts], dtype=f4),
        bearing_rad=np.array([p.bearing_rad for p in pts], dtype=f4),
        cov_xy=cov,
        sigma=np.array([0.0 if p.kind == "point" else p.sigma_identified for p in pts], dtype=f4),
        kappa=np.array([p.kappa_abs for p in pts], dtype=f4),
        segment_id=np.array([p.segment_id for p in pts], dtype=np.int32),
        persistence=np.array([lm.persistence for lm in lms], dtype=np.int32),
        kind=np.array([LANDMARK_CORNER if p.kind == "corner" else LANDMARK_POINT for p in pts], dtype=np.uint8),
        processing_s=float(processing_s),
        scan_rx_stamp_ns=int(scan.rx_stamp_ns),
    )


def scale_space_message(scan: LaserScan, res: ExtractionResult, source: str) -> ScaleSpace:
    """Every |kappa| extremum of every scale of every curve segment (s normalised)."""
    seg, s, sig, kap = [], [], [], []
    for sp in res.scale_space or []:
        for j, sigma in enumerate(sp.sigmas):
            k = sp.s_at_scale[j].size
            seg.append(np.full(k, sp.segment_id, dtype=np.int32))
            s.append(sp.s_at_scale[j])
            sig.append(np.full(k, sigma))
            kap.append(sp.kappa_at_scale[j])

    def cat(parts: list[np.ndarray], dtype: type) -> np.ndarray:
        return np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype=dtype)

    return ScaleSpace(
        header=Header(stamp_ns=scan.header.stamp_ns, seq=scan.header.seq, source=source),
        scan_seq=scan.header.seq,
        segment_id=cat(seg, np.int32),
        s=cat(s, np.float32),
        sigma=cat(sig, np.float32),
        kappa=cat(kap, np.float32),
    )
