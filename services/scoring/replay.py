"""The one offline replay loop: a run's sensor data through the extractor and
localizer cores, in stamp order, into a run record (pure: no I/O, no clock).

    RunInputs (a hw_sim run, an ACFR run, or gateway messages)
        -> extractor (per-scan CSS or simple features; or the extractor service's
           k-of-n persistence over consecutive scans, as the live node)
        -> Localizer core -> PoseEstimate per input -> Track / RunRecord

``natnav eval``, the tests, the HIL trial and the benches replay through
:func:`replay_steps` / :func:`replay`. Inputs are merged by stamp, odometry before a
scan of the same stamp (as the services receive them when nothing is late).

The switch between per-scan features and the live extractor's persistence is one
flag, :attr:`ExtractorChoice.persistence`, whose default is
:data:`DEFAULT_PERSISTENCE`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

from protocol.messages import Header, LaserScan, Odometry
from services.extractor.features import (
    KIND_CORNER,
    KIND_POINT,
    FeatureFn,
    ScanFeatures,
    css_feature_fn,
    simple_features,
)
from services.localizer.core import LandmarksInput, Localizer, OdometryInput, PoseEstimate
from services.scoring.metrics import Observations, RunRecord, Track, Truth

if TYPE_CHECKING:
    from hw_sim.sim import Run
    from navdata.acfr import AcfrRun
    from protocol.vehicle import VehicleGeometry
    from services.extractor.params import CssParams

Progress = Callable[[str], None]
#: Persistence over consecutive scans (the live extractor node's k-of-n) by default:
#: offline runs what runs live ([6/8]); per-scan features only when asked for.
DEFAULT_PERSISTENCE = True
#: Progress every this many scans.
PROGRESS_EVERY_SCANS = 200
NS_PER_S = 1e9


@dataclass(frozen=True)
class RunInputs:
    """A run's sensor data on one clock, as the cores see it.

    Attributes:
        odom_stamp_ns: (N,) int64. speed_mps: (N,) encoder-wheel speed, m/s.
        steer_rad: (N,) steering angle, rad (positive left).
        scan_stamp_ns: (S,) int64. ranges_m: (S, B) ranges, NaN for no return.
        bearing_rad: (B,) beam bearings in the laser frame. intensity: (S, B) uint8
            reflectivity (zeros when unknown).
    """

    odom_stamp_ns: np.ndarray
    speed_mps: np.ndarray
    steer_rad: np.ndarray
    scan_stamp_ns: np.ndarray
    ranges_m: np.ndarray
    bearing_rad: np.ndarray
    intensity: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.uint8))

    def __post_init__(self) -> None:
        if self.intensity.shape != self.ranges_m.shape:
            object.__setattr__(self, "intensity", np.zeros(self.ranges_m.shape, np.uint8))

    @property
    def scans(self) -> int:
        return len(self.scan_stamp_ns)

    @classmethod
    def from_sim(cls, run: Run) -> RunInputs:
        """A simulated run (``hw_sim.sim.simulate``), stamps = simulated time."""
        return cls(np.round(run.odom_t_s * NS_PER_S).astype(np.int64),
                   np.asarray(run.odom_wheel_speed_mps, float),
                   np.asarray(run.odom_steer_rad, float), np.asarray(run.scan_t_ns, np.int64),
                   np.asarray(run.ranges_m, float), np.asarray(run.angles_rad, float),
                   np.asarray(run.intensity))

    @classmethod
    def from_acfr(cls, run: AcfrRun) -> RunInputs:
        """A logged ACFR run, stamps = the log's clock."""
        return cls(np.asarray(run.ute.stamp_ns, np.int64), np.asarray(run.ute.speed_mps, float),
                   np.asarray(run.ute.steer_rad, float), np.asarray(run.laser.stamp_ns, np.int64),
                   np.asarray(run.laser.range_m, float), np.asarray(run.laser.bearing_rad, float),
                   np.asarray(run.laser.intensity))

    @classmethod
    def from_messages(cls, odometry: Sequence[Odometry], scans: Sequence[LaserScan]) -> RunInputs:
        """Gateway messages (header stamps); every scan must have the same beams."""
        if scans:
            bearing = scans[0].angles_rad()
            ranges = np.array([s.ranges_m for s in scans], dtype=float)
            intensity = np.array([s.intensity for s in scans], dtype=np.uint8)
        else:
            bearing, ranges, intensity = np.zeros(0), np.zeros((0, 0)), np.zeros((0, 0), np.uint8)
        return cls(np.array([m.header.stamp_ns for m in odometry], dtype=np.int64),
                   np.array([m.wheel_speed_mps for m in odometry], dtype=float),
                   np.array([m.steer_rad for m in odometry], dtype=float),
                   np.array([s.header.stamp_ns for s in scans], dtype=np.int64),
                   ranges, bearing, intensity)


def merged_events(inputs: RunInputs) -> list[tuple[int, int, int]]:
    """``(stamp_ns, kind, index)`` of every input in stamp order; kind 0 = odometry,
    1 = scan (odometry first at equal stamps, then by index)."""
    o = np.asarray(inputs.odom_stamp_ns, dtype=np.int64)
    s = np.asarray(inputs.scan_stamp_ns, dtype=np.int64)
    t = np.concatenate([o, s])
    kind = np.concatenate([np.zeros(len(o), np.int64), np.ones(len(s), np.int64)])
    index = np.concatenate([np.arange(len(o)), np.arange(len(s))])
    order = np.lexsort((index, kind, t))
    return list(zip(t[order].tolist(), kind[order].tolist(), index[order].tolist(), strict=True))


class Extractor(Protocol):
    """Landmark extraction over a run: odometry and scans in stamp order."""

    def odometry(self, stamp_ns: int, speed_mps: float, steer_rad: float) -> None:
        """One odometry sample (used for the motion between scans)."""

    def scan(self, stamp_ns: int, ranges_m: np.ndarray, bearing_rad: np.ndarray,
             intensity: np.ndarray) -> ScanFeatures | None:
        """The landmarks of one scan (laser frame), None when the scan is dropped."""


class PerScanExtractor:
    """Each scan's features on their own (no memory of earlier scans)."""

    def __init__(self, fn: FeatureFn) -> None:
        self.fn = fn

    def odometry(self, stamp_ns: int, speed_mps: float, steer_rad: float) -> None:
        return None

    def scan(self, stamp_ns: int, ranges_m: np.ndarray, bearing_rad: np.ndarray,
             intensity: np.ndarray) -> ScanFeatures | None:
        return self.fn(ranges_m, bearing_rad, intensity)


class PersistentExtractor:
    """The extractor service's core (CSS + k-of-n persistence over consecutive scans,
    motion from odometry), exactly as the live extractor node runs it."""

    def __init__(self, params: CssParams | None = None, geometry: VehicleGeometry | None = None) -> None:
        from services.extractor.params import CssParams  # noqa: PLC0415
        from services.extractor.service import ExtractorService  # noqa: PLC0415

        self.service = ExtractorService(params or CssParams(), geometry, source="replay")
        self._seq = 0

    def odometry(self, stamp_ns: int, speed_mps: float, steer_rad: float) -> None:
        self.service.on_odometry(Odometry(Header(stamp_ns, self._seq, "replay"), speed_mps,
                                          steer_rad, self._seq))
        self._seq += 1

    def scan(self, stamp_ns: int, ranges_m: np.ndarray, bearing_rad: np.ndarray,
             intensity: np.ndarray) -> ScanFeatures | None:
        inc = float(bearing_rad[1] - bearing_rad[0]) if len(bearing_rad) > 1 else 1.0
        msg = LaserScan(Header(stamp_ns, self._seq, "replay"), float(bearing_rad[0]), inc,
                        float(np.nanmax(ranges_m)) if np.isfinite(ranges_m).any() else 1.0,
                        np.asarray(ranges_m, np.float32), np.asarray(intensity, np.uint8))
        lms, _ = self.service.on_scan(msg)
        if lms is None:
            return None
        from protocol.messages import LANDMARK_POINT  # noqa: PLC0415

        return ScanFeatures(lms.range_m.astype(float), lms.bearing_rad.astype(float),
                            np.where(lms.kind == LANDMARK_POINT, KIND_POINT, KIND_CORNER))


@dataclass(frozen=True)
class ExtractorChoice:
    """Which extractor a replay runs.

    Attributes:
        features: ``css`` (the project's CSS extractor) or ``simple`` (the geometric
            stand-in of :mod:`services.extractor.features`).
        persistence: run the extractor service's k-of-n persistence over consecutive
            scans (css only), as the live node does; None: :data:`DEFAULT_PERSISTENCE`
            for css, per-scan for simple.
        params: CSS parameters (default: the extractor's defaults).
        geometry: vehicle geometry for the persistence's motion (default: the
            extractor service's).
    """

    features: str = "css"
    persistence: bool | None = None
    params: CssParams | None = None
    geometry: VehicleGeometry | None = None

    def make(self) -> Extractor:
        """A fresh extractor (persistence state starts empty)."""
        if self.features not in ("css", "simple"):
            raise ValueError(f"features must be css or simple, got {self.features!r}")
        persist = self.persistence
        if persist is None:
            persist = DEFAULT_PERSISTENCE and self.features == "css"
        if persist:
            if self.features != "css":
                raise ValueError("persistence runs the CSS extractor service; features=css")
            return PersistentExtractor(self.params, self.geometry)
        return PerScanExtractor(css_feature_fn(self.params) if self.features == "css"
                                else simple_features)


def extract_features(inputs: RunInputs, extractor: Extractor,
                     progress: Progress | None = None, label: str = "run"
                     ) -> list[ScanFeatures | None]:
    """The extractor's landmarks of every scan (None where it dropped the scan), with
    the odometry fed in stamp order."""
    out: list[ScanFeatures | None] = [None] * inputs.scans
    n = inputs.scans
    for t, kind, i in merged_events(inputs):
        if kind == 0:
            extractor.odometry(t, float(inputs.speed_mps[i]), float(inputs.steer_rad[i]))
            continue
        out[i] = extractor.scan(t, inputs.ranges_m[i], inputs.bearing_rad, inputs.intensity[i])
        if progress and (i % PROGRESS_EVERY_SCANS == 0 or i == n - 1):
            progress(f"{label}: extracted {i + 1}/{n} scans")
    return out


@dataclass(frozen=True)
class ScanStep:
    """What the localizer released for one scan.

    Attributes:
        index: the scan's index in the inputs. stamp_ns: its stamp.
        estimates: every estimate released by that input (the last is the scan's
            update when it was not dropped).
    """

    index: int
    stamp_ns: int
    estimates: list[PoseEstimate]


def replay_steps(inputs: RunInputs, localizer: Localizer,
                 features: Sequence[ScanFeatures | None],
                 sink: list[PoseEstimate] | None = None) -> Iterator[ScanStep]:
    """Feed odometry and each scan's ``features`` to ``localizer`` in stamp order;
    yields one :class:`ScanStep` per scan given (scans without features are skipped).

    Every estimate released (odometry ones too, and the final flush) is appended to
    ``sink`` when given.
    """
    out = sink if sink is not None else []
    for t, kind, i in merged_events(inputs):
        if kind == 0:
            out += localizer.handle(t, "odometry", OdometryInput(
                t, float(inputs.speed_mps[i]), float(inputs.steer_rad[i])))
            continue
        f = features[i]
        if f is None:
            continue
        res = localizer.handle(t, "landmarks", LandmarksInput(t, f.range_m, f.bearing_rad))
        out += res
        yield ScanStep(i, t, res)
    out += localizer.flush()


def replay(inputs: RunInputs, localizer: Localizer,
           features: Sequence[ScanFeatures | None] | None = None,
           extractor: ExtractorChoice | None = None, truth: Truth | None = None,
           progress: Progress | None = None, label: str = "run") -> RunRecord:
    """Replay a run through the extractor (unless ``features`` are given) and the
    localizer; the run record of every odometry and update pose, with ``truth`` and the
    observations given (covariance from the localizer's configured R)."""
    if features is None:
        features = extract_features(inputs, (extractor or ExtractorChoice()).make(),
                                    progress, label)
    estimates: list[PoseEstimate] = []
    n = inputs.scans
    scans = 0
    for step in replay_steps(inputs, localizer, features, estimates):
        scans += 1
        if progress and (step.index % PROGRESS_EVERY_SCANS == 0 or step.index == n - 1):
            last = step.estimates[-1] if step.estimates else None
            progress(f"{label}: localised {step.index + 1}/{n} scans"
                     + (f" status={last.status}" if last else ""))
    r_rb = localizer.config.observation_noise.r()
    given = [(int(t), f) for t, f in zip(inputs.scan_stamp_ns, features, strict=True)
             if f is not None]
    obs = Observations(np.array([t for t, _ in given], dtype=np.int64),
                       [(f.range_m, f.bearing_rad, cov_xy_of(f.range_m, f.bearing_rad, r_rb))
                        for _, f in given])
    return RunRecord(Track.from_estimates(estimates), truth if truth is not None else Truth.empty(),
                     scans=scans, observations=obs)


def cov_xy_of(range_m: np.ndarray, bearing_rad: np.ndarray, r_rb: np.ndarray) -> np.ndarray:
    """(M, 2, 2) laser-frame position covariances of observations with the range/bearing
    covariance ``r_rb`` (2, 2): ``J R J^T``, J = d(x, y) / d(r, b)."""
    r = np.asarray(range_m, dtype=float)
    c, s = np.cos(bearing_rad), np.sin(bearing_rad)
    J = np.stack([np.stack([c, -r * s], axis=-1), np.stack([s, r * c], axis=-1)], axis=-2)
    out: np.ndarray = J @ r_rb @ J.transpose(0, 2, 1)
    return out
