"""The localizer as a pure class: inputs ``(t_ns, kind, payload)`` in, pose estimates out.

No clock, no I/O: the caller passes the arrival time ``t_ns`` and each payload carries
its own ``stamp_ns``. Inputs are ordered by stamp inside a reorder window; an input
older than what was already processed is counted and dropped (a late scan within
``late_tolerance_s`` is moved into the current laser frame instead).

Scans wait for their odometry, and only for it: a landmarks input is processed (with
every input stamped before it) once odometry has reached within one odometry period (the
median interval) of its stamp, as a replay in stamp order would, whatever the two streams'
relative delays and the reorder window (each stream comes in its own stamp order, so
nothing older can still come) (a CAN path slower than the laser path
no longer makes the odometry behind a scan "late"), or when it has waited ``scan_hold_s``
of arrival time (:meth:`Localizer.release_held`: the odometry stopped). Before a few
odometry inputs, and without any, inputs are released by the reorder window alone.

The reorder window is measured (``reorder_measured``): a quantile of how far behind the
newest odometry the scans arrive (the extractor's time, the laser path's delay), so that
scans are used in stamp order rather than moved by the odometry since their stamp; it
holds the odometry (and its poses) that long, and never longer than ``late_tolerance_s``;
a scan is not held by it.

Status, decided from evidence:
- ``tracking``: a landmark matched within ``tracking_timeout_s`` and the windowed NIS
  is inside its bound;
- ``dead_reckoning``: no match for ``tracking_timeout_s`` of motion (or odometry
  timed out);
- ``lost``: no match for ``lost_after_s`` of motion, or fewer than
  ``lost_match_ratio`` of the observations matched over ``match_window_s``, or the position std exceeds
  ``lost_pos_std_m``, or the windowed mean NIS is above its chi-square bound, or the
  filter was reset by the divergence guard and has not matched since, or the start
  pose is not trusted (``no_trusted_pose``);
- ``relocalizing``: lost, and a :class:`~services.localizer.relocalize.Relocalizer`
  searches the whole map for the pose (reason: the lost evidence, or
  ``no_trusted_pose``), or checks a pose it found (``verifying``): the offered pose
  must match ``verify_min_matched`` landmarks in the EKF gate over ``verify_scans``
  scans (``verify_match_ratio`` of the judged observations), spanning
  ``verify_travel_m`` of driving (a scan counts only ``VERIFY_STEP_M`` from the last
  one: a standing vehicle matches the same landmarks again), before ``tracking``.

Restart: :meth:`Localizer.resume` takes a
:class:`~services.localizer.checkpoint.Checkpoint`; at the first odometry sample the
pose is bridged over the gap (:func:`~services.localizer.checkpoint.bridge`) and
trusted when its position std is within ``lost_pos_std_m`` (status ``dead_reckoning``,
reason ``resumed``, until a match), else it is a pose not trusted.
"""

from __future__ import annotations

import functools
import heapq
import math
from collections import deque
from collections.abc import Callable

import numpy as np
from scipy.special import chdtri  # chi-square quantile; scipy.stats costs ~1 s to import

from protocol.kinematics import axle_speed_mps, laser_euler_step
from protocol.pose2d import polar_to_world, wrap_angle, wrap_angles
from services.localizer.checkpoint import Checkpoint, bridge
from services.localizer.ekf import gate_threshold
from services.localizer.filters import Correction, FilterBackend, MapFilter, MatchParams
from services.localizer.mapaided import MapAidedFilter
from services.localizer.mapview import MapIndex, MapView
from services.localizer.relocalize import Fix, Relocalizer
from services.localizer.types import (
    InputKind,
    LandmarksInput,
    LocalizerConfig,
    LocalizerStats,
    OdometryInput,
    PoseEstimate,
    SetPoseInput,
    Status,
)

__all__ = [
    "InputKind", "LandmarksInput", "Localizer", "LocalizerConfig", "LocalizerStats",
    "MapProvider", "OdometryInput", "PoseEstimate", "SetPoseInput", "Status",
]

NS_PER_S = 1_000_000_000
#: Longest prediction step over a stretch without odometry, s.
BLIND_STEP_S = 0.05
#: A verifying scan counts only this far (m, dead reckoned) from the last counted one.
VERIFY_STEP_M = 0.1
#: Odometry intervals whose median is the odometry period, and the fewest before it counts.
ODOM_PERIOD_WINDOW = 16
ODOM_PERIOD_SAMPLES = 4
#: Scans whose lateness sizes the measured reorder window, and the fewest before it does.
LATENESS_WINDOW = 64
LATENESS_MIN_SAMPLES = 8

MapProvider = Callable[[np.ndarray], MapView]


def default_backend(config: LocalizerConfig) -> FilterBackend:
    """The backend ``config.map_aided.backend`` names, at the config's initial pose."""
    x0 = np.asarray(config.initial_pose, dtype=float)
    P0 = np.diag(config.initial_cov if config.start_trusted else config.untrusted_cov)
    if config.map_aided.backend == "map":
        return MapFilter(x0, P0)
    return MapAidedFilter(x0, P0, config.map_aided)


@functools.lru_cache(maxsize=4096)
def _nis_mean_bounds(n: int, probability: float) -> tuple[float, float]:
    """Two-sided ``probability`` bounds of the mean of ``n`` chi-square(2) values."""
    lo = float(chdtri(2 * n, 1.0 - (1.0 - probability) / 2.0)) / n
    hi = float(chdtri(2 * n, (1.0 - probability) / 2.0)) / n
    return lo, hi


class Localizer:
    """EKF localizer against a landmark map (or SLAM with a SLAM backend).

    Args:
        config: parameters.
        map_view: the map to localise in (may be replaced with :meth:`set_map`).
        map_provider: optional callable ``pose (3,) -> MapView`` asked before each scan
            (the node's cache); when it returns a view with another version the index
            is rebuilt.
        backend: filter backend (default :class:`MapFilter`).
        relocalizer: global search used while lost or without a trusted pose (its map:
            :meth:`set_global_map`, else the map in use).
    """

    def __init__(
        self,
        config: LocalizerConfig | None = None,
        map_view: MapView | None = None,
        map_provider: MapProvider | None = None,
        backend: FilterBackend | None = None,
        relocalizer: Relocalizer | None = None,
    ) -> None:
        self.config = config or LocalizerConfig()
        c = self.config
        x0 = np.asarray(c.initial_pose, dtype=float)
        P0 = np.diag(c.initial_cov if c.start_trusted else c.untrusted_cov)
        self.filter: FilterBackend = backend if backend is not None else default_backend(c)
        self.match = MatchParams(gate=gate_threshold(c.gate_probability), max_range_m=c.max_range_m)
        self.stats = LocalizerStats()
        self._provider = map_provider
        self._index = MapIndex(map_view or MapView.empty())
        self._heap: list[tuple[int, int, str, object]] = []
        self._seq = 0
        self._newest_ns: int | None = None
        self._newest_odom_ns: int | None = None
        self._odom_intervals: deque[int] = deque(maxlen=ODOM_PERIOD_WINDOW)
        self._lateness: deque[int] = deque(maxlen=LATENESS_WINDOW)  # scans behind odometry
        self._arrival: dict[int, int] = {}  # heap seq -> arrival time (for release_held)
        self._processed_ns: int | None = None  # stamp of the last processed input
        self._filter_ns: int | None = None  # time the filter state refers to
        self._last_odom_ns: int | None = None
        self._last_odom_arrival_ns: int | None = None
        self._u: tuple[float, float] = (0.0, 0.0)  # axle speed, steer held (ZOH)
        self._dr = x0.copy()  # odometry-only track, for late scans
        self._dr_track: deque[tuple[int, np.ndarray]] = deque()
        self._last_accepted_odom: tuple[int, float] | None = None  # (stamp, speed)
        self._last_match_ns: int | None = None
        self._unmatched_motion_s = 0.0  # time moving since the last match
        self._start_ns: int | None = None
        self._diverged = False
        self._nis_window: deque[tuple[int, float]] = deque()
        self._nis_sum = 0.0
        self._match_window: deque[tuple[int, int, int]] = deque()  # (stamp, matched, obs)
        self._match_sums = [0, 0]
        self._last_good = (x0.copy(), P0.copy())
        self.reloc = relocalizer
        self._global_map = False  # the relocalizer was given the whole map
        # "trusted": the EKF as usual; "untrusted": no landmark used, the relocalizer
        # searches; "verifying": an offered pose is checked by the EKF gate
        self._mode = "trusted" if c.start_trusted else "untrusted"
        self._verify = [0, 0, 0]  # scans, matched, judged while verifying
        self._verify_from = np.zeros(2)  # dead-reckoned position at the fix
        self._verify_last: np.ndarray | None = None  # ... at the last counted scan
        self._reloc_active = False
        self._resume: Checkpoint | None = None
        self._resume_max_gap_s = 30.0
        # an untrusted pose still known roughly (a trusted checkpoint bridged over a gap
        # too long to trust): the relocalizer keeps to its region at first
        self._prior_ok = False
        self.status: Status = "dead_reckoning" if c.start_trusted else "lost"
        self.status_reason = "start" if c.start_trusted else "no_trusted_pose"
        if self.reloc is not None and map_view is not None:
            self.reloc.set_map(map_view)

    # ----------------------------------------------------------------- inputs
    def set_map(self, view: MapView) -> None:
        """Replace the map used for association (and searched, unless a whole map was
        given with :meth:`set_global_map`)."""
        self._index = MapIndex(view)
        if self.reloc is not None and not self._global_map:
            self.reloc.set_map(view)

    def set_global_map(self, view: MapView) -> None:
        """The whole map, for the relocalizer's search (the node's cache holds a region)."""
        if self.reloc is not None:
            self._global_map = True
            self.reloc.set_map(view)

    @property
    def trusted(self) -> bool:
        """False while the pose is not trusted (untrusted start, or a fix being checked)."""
        return self._mode == "trusted"

    def resume(self, ckpt: Checkpoint, max_gap_s: float = 30.0) -> None:
        """Resume from a checkpoint: its pose is bridged over the restart gap at the first
        odometry sample (see the module docstring). A checkpoint of a pose that was not
        trusted, or a gap (first odometry stamp minus the checkpoint's) outside
        ``[0, max_gap_s]`` (another clock, or too long) starts untrusted at that pose."""
        self._resume = ckpt
        self._resume_max_gap_s = max_gap_s
        self.filter.reset(np.asarray(ckpt.pose, float), np.asarray(ckpt.cov, float))
        self._dr = np.asarray(ckpt.pose, float).copy()
        self._mode = "untrusted"
        self._prior_ok = False
        self.status, self.status_reason = "lost", "resuming"

    def distrust(self) -> None:
        """Do not trust the current pose (e.g. a checkpoint that could not be read):
        status ``lost`` until a verified relocalization or a set-pose."""
        self._mode = "untrusted"
        self._resume = None
        self._prior_ok = False
        self.filter.reset(self.filter.pose[:3].copy(), np.diag(self.config.untrusted_cov))
        self.status, self.status_reason = "lost", "no_trusted_pose"

    def checkpoint(self, written_ns: int = 0, vehicle_id: str = "") -> Checkpoint | None:
        """The state to checkpoint now (None before the first input)."""
        if self._filter_ns is None:
            return None
        return Checkpoint(int(self._filter_ns), self.filter.pose[:3].copy(),
                          self.filter.cov[:3, :3].copy(), self.status, self.status_reason,
                          self.map_version, float(self._u[0]), float(self._u[1]),
                          int(written_ns), vehicle_id)

    @property
    def map_version(self) -> int:
        """Version of the map in use."""
        return self._index.view.version

    def handle(self, t_ns: int, kind: InputKind, payload: object) -> list[PoseEstimate]:
        """Take one input arriving at ``t_ns``; return the poses it released.

        Args:
            t_ns: arrival time (ns, the caller's clock).
            kind: ``odometry`` (:class:`OdometryInput`), ``landmarks``
                (:class:`LandmarksInput`) or ``set_pose`` (:class:`SetPoseInput`).
            payload: the input.
        """
        stamp = int(getattr(payload, "stamp_ns"))  # noqa: B009 - payload is any input type
        if kind not in ("odometry", "landmarks", "set_pose"):
            raise ValueError(f"unknown input kind {kind!r}")
        if kind == "landmarks" and self._newest_odom_ns is not None:
            self._lateness.append(self._newest_odom_ns - stamp)
        if self._processed_ns is not None and stamp < self._processed_ns:
            if kind == "landmarks" and self._can_compensate(stamp):
                assert isinstance(payload, LandmarksInput)
                return self._late_landmarks(payload)
            self.stats.dropped_late += 1
            return []
        if kind == "odometry":
            self._last_odom_arrival_ns = t_ns
            self._note_odometry(stamp)
        heapq.heappush(self._heap, (stamp, self._seq, kind, payload))
        self._arrival[self._seq] = t_ns
        self._seq += 1
        self._newest_ns = stamp if self._newest_ns is None else max(self._newest_ns, stamp)
        return self._release(self._newest_ns - self.reorder_window_ns())

    def reorder_window_ns(self) -> int:
        """The reorder window now, ns: ``reorder_window_s``, or with ``reorder_measured``
        the ``reorder_quantile`` of how late the recent scans arrived behind the newest
        odometry when that is longer, at most ``late_tolerance_s`` (later scans are
        moved by the odometry instead of waited for)."""
        c = self.config
        base = int(c.reorder_window_s * NS_PER_S)
        if not c.reorder_measured or len(self._lateness) < LATENESS_MIN_SAMPLES:
            return base
        lat = sorted(self._lateness)
        q = lat[min(len(lat) - 1, int(c.reorder_quantile * len(lat)))]
        return max(base, min(q, int(c.late_tolerance_s * NS_PER_S)))

    def _note_odometry(self, stamp: int) -> None:
        """Track the newest odometry stamp and the odometry period (median interval)."""
        last = self._newest_odom_ns
        if last is not None and stamp > last:
            self._odom_intervals.append(stamp - last)
        self._newest_odom_ns = stamp if last is None else max(last, stamp)

    def _scan_may_go(self, stamp: int) -> bool:
        """A scan goes once odometry reaches within one odometry period of its stamp (the
        prediction to it then holds the last controls, as in a replay by stamp)."""
        if self._newest_odom_ns is None or len(self._odom_intervals) < ODOM_PERIOD_SAMPLES:
            return True
        period = sorted(self._odom_intervals)[len(self._odom_intervals) // 2]
        return stamp <= self._newest_odom_ns + period

    def release_held(self, t_ns: int) -> list[PoseEstimate]:
        """Release the inputs held longer than ``scan_hold_s`` of arrival time (caller's
        clock ``t_ns``): the odometry they wait for stopped coming. Call it now and then."""
        hold = int(self.config.scan_hold_s * NS_PER_S)
        out: list[PoseEstimate] = []
        while self._heap and t_ns - self._arrival.get(self._heap[0][1], t_ns) > hold:
            self.stats.held_released += 1
            out.extend(self._pop())
        return out

    def _release(self, release_until: int) -> list[PoseEstimate]:
        # A scan whose odometry is in goes now, with everything before it, whatever the
        # window: each stream arrives in its own stamp order, so nothing older than it
        # can still come (the window is for a scan arriving after odometry past it)
        ready = [s for s, _, k, _ in self._heap if k == "landmarks" and self._scan_may_go(s)]
        if ready:
            release_until = max(release_until, max(ready))
        out: list[PoseEstimate] = []
        while self._heap and self._heap[0][0] <= release_until:
            if self._heap[0][2] == "landmarks" and not self._scan_may_go(self._heap[0][0]):
                break  # its odometry is not in yet: everything after it waits too
            out.extend(self._pop())
        return out

    def _pop(self) -> list[PoseEstimate]:
        stamp, seq, kind, payload = heapq.heappop(self._heap)
        self._arrival.pop(seq, None)
        return self._process(stamp, kind, payload)

    def flush(self) -> list[PoseEstimate]:
        """Process every held input regardless of the reorder window."""
        out: list[PoseEstimate] = []
        while self._heap:
            out.extend(self._pop())
        return out

    def set_pose_now(self, request: SetPoseInput) -> list[PoseEstimate]:
        """Apply a set-pose request at once: the held inputs are processed first, then
        the pose is reset (at the request's stamp, or the last processed one if later)."""
        out = self.flush()
        stamp = request.stamp_ns
        if self._processed_ns is not None:
            stamp = max(stamp, self._processed_ns)
        out.extend(self._process(stamp, "set_pose", request))
        return out

    def check_timeouts(self, t_ns: int) -> list[str]:
        """Flags due at caller time ``t_ns`` with no input (e.g. ``odometry_timeout``)."""
        flags: list[str] = []
        if self._last_odom_arrival_ns is not None and (
            t_ns - self._last_odom_arrival_ns > self.config.odometry_timeout_s * NS_PER_S
        ):
            flags.append("odometry_timeout")
        return flags

    # ----------------------------------------------------------- processing
    def _process(self, stamp: int, kind: str, payload: object) -> list[PoseEstimate]:
        self._processed_ns = stamp
        if self._start_ns is None:
            self._start_ns = stamp
        if kind == "set_pose":
            assert isinstance(payload, SetPoseInput)
            self.filter.reset(payload.pose, payload.cov)
            self._filter_ns = stamp
            self._diverged = False
            self._mode = "trusted"
            self._resume = None
            self._last_good = (np.array(payload.pose, dtype=float), np.array(payload.cov))
            self.stats.set_poses += 1
            return [self._estimate(stamp, "set_pose", None, ("set_pose",))]
        flags: list[str] = []
        if kind == "odometry":
            assert isinstance(payload, OdometryInput)
            bad = self._implausible(stamp, payload)
            u_next = None if bad else self._controls(payload)
            flags += self._advance(stamp, u_next)
            if self._last_odom_ns is not None:
                gap_s = (stamp - self._last_odom_ns) / NS_PER_S
                if gap_s > self.config.odometry_timeout_s:
                    self.stats.odometry_timeouts += 1
                    flags.append("odometry_timeout")
                elif gap_s > self.config.odometry_gap_s:
                    self.stats.odometry_gaps += 1
                    flags.append("odometry_gap")
            self._last_odom_ns = stamp
            if u_next is None:
                self.stats.odometry_rejected += 1
                flags.append(bad)
                flags += self._guard()
                return [self._estimate(stamp, "odometry", None, tuple(flags))]
            self._u = u_next
            self.stats.odometry += 1
            if self._resume is not None:
                flags += self._apply_resume(stamp)
            flags += self._guard()
            return [self._estimate(stamp, "odometry", None, tuple(flags))]
        assert isinstance(payload, LandmarksInput)
        flags += self._advance(stamp)
        corr = self._scan(stamp, payload, flags)
        flags += self._guard()
        return [self._estimate(stamp, "update", corr, tuple(flags))]

    def _apply_resume(self, stamp: int) -> list[str]:
        """Bridge the checkpoint over the restart gap (first odometry after a restart)."""
        ckpt, self._resume = self._resume, None
        assert ckpt is not None
        c = self.config
        gap_s = (stamp - ckpt.stamp_ns) / NS_PER_S
        if not 0.0 <= gap_s <= self._resume_max_gap_s:
            self._mode = "untrusted"
            self._filter_ns = stamp
            self.filter.reset(np.asarray(ckpt.pose, float), np.diag(c.untrusted_cov))
            return ["resume_gap_rejected"]
        x, P = bridge(ckpt, stamp, self._u[0], self._u[1], c.geometry, c.gap_noise)
        self.filter.reset(x, P)
        self._dr = x.copy()
        self._filter_ns = stamp
        self._last_good = (x.copy(), P.copy())
        self.stats.resumed += 1
        std = math.sqrt(max(float(np.linalg.eigvalsh(P[:2, :2])[-1]), 0.0))
        if ckpt.trusted and std <= c.lost_pos_std_m:
            self._mode = "trusted"
            return ["resumed"]
        self._mode = "untrusted"
        if ckpt.trusted and bool(np.all(np.isfinite(P))):
            self._prior_ok = True  # honest, only too wide: the search keeps to it first
        else:
            self.filter.reset(x, np.diag(c.untrusted_cov))
        return ["resumed_untrusted"]

    def _scan(self, stamp: int, obs: LandmarksInput, flags: list[str]) -> Correction:
        """One scan: the relocalizer's search when due, then the EKF correction (none
        while the pose is not trusted)."""
        z, R = self._observations(obs)
        searching = self._searching()
        if searching != self._reloc_active:
            self._reloc_active = searching
            if searching and self.reloc is not None:
                self.reloc.reset()
        if searching and self.reloc is not None:
            fix = self.reloc.observe(stamp, self._dr.copy(), z, self._reloc_prior())
            if fix is not None:
                self._accept_fix(fix)
                flags.append("relocalized")
                self._reloc_active = False
                self.stats.scans += 1
                return Correction()  # this scan found the fix: not used again
        if self._mode == "untrusted":
            self.stats.scans += 1
            return Correction()
        corr = self._correct(stamp, obs, z, R)
        if self._mode == "verifying":
            flags += self._check_fix(corr)
        return corr

    def _reloc_prior(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The pose and covariance the search may keep to: an untrusted pose still known
        roughly (a bridged restart), or a trusted one not judged wrong (too uncertain
        to match, or lost only because its covariance grew past ``lost_pos_std_m``)."""
        if (self._mode == "untrusted" and self._prior_ok) or (
                self._mode == "trusted" and (self.status not in ("lost", "relocalizing")
                                             or self.status_reason == "position_std")):
            return self.filter.pose[:3].copy(), self.filter.cov[:3, :3].copy()
        return None

    def _pos_std_m(self) -> float:
        """Position std (sqrt of the larger eigenvalue of the position covariance), m."""
        P = self.filter.cov
        half_tr = 0.5 * (P[0, 0] + P[1, 1])
        big = half_tr + math.sqrt(max(0.25 * (P[0, 0] - P[1, 1]) ** 2 + P[0, 1] ** 2, 0.0))
        return math.sqrt(max(big, 0.0)) if math.isfinite(big) else math.inf

    def _searching(self) -> bool:
        if self.reloc is None or not self.reloc.has_map or self._mode == "verifying":
            return False
        if self._mode == "untrusted" or self.status in ("lost", "relocalizing"):
            return True
        # trusted but too uncertain to match (after a gap): search near the pose
        return (not getattr(self.filter, "builds_map", False)
                and self._pos_std_m() > self.reloc.params.prior_search_std_m)

    def _accept_fix(self, fix: Fix) -> None:
        """Reset the filter to a relocalizer's fix and start checking it."""
        self.filter.reset(fix.pose, fix.cov)
        self._last_good = (fix.pose.copy(), fix.cov.copy())
        self._mode = "verifying"
        self._prior_ok = False
        self._verify = [0, 0, 0]
        self._verify_from = self._dr[:2].copy()
        self._verify_last = None
        self._diverged = False
        self._nis_window.clear()
        self._nis_sum = 0.0
        self._match_window.clear()
        self._match_sums = [0, 0]
        self._unmatched_motion_s = 0.0
        self._last_match_ns = None
        self.stats.relocalized += 1

    def _check_fix(self, corr: Correction) -> list[str]:
        """Count a verifying scan; trusted when the EKF gate confirmed the fix."""
        assert self.reloc is not None
        vp = self.reloc.params
        judged = corr.matched + corr.rejected - corr.ambiguous
        here = self._dr[:2].copy()
        if judged <= 0 or (self._verify_last is not None and float(
                np.hypot(*(here - self._verify_last))) < VERIFY_STEP_M):
            return []  # nothing judged, or no new viewpoint (standing): not evidence
        self._verify_last = here
        v = self._verify
        v[0] += 1
        v[1] += corr.matched
        v[2] += judged
        travelled = float(np.hypot(*(here - self._verify_from)))
        if v[0] < vp.verify_scans or travelled < vp.verify_travel_m:
            return []
        if v[1] >= vp.verify_min_matched and v[1] >= vp.verify_match_ratio * v[2]:
            self._mode = "trusted"
            return ["relocalization_verified"]
        self._mode = "untrusted"
        self.stats.verify_failed += 1
        return ["relocalization_rejected"]

    def _controls(self, odo: OdometryInput) -> tuple[float, float]:
        """``(axle speed m/s, steer rad)`` of an odometry sample."""
        v = (axle_speed_mps(odo.speed_mps, odo.steer_rad, self.config.geometry)
             if odo.is_encoder_wheel else odo.speed_mps)
        return v, odo.steer_rad

    def _implausible(self, stamp: int, odo: OdometryInput) -> str:
        """Name of the check an odometry sample fails ("" when plausible).

        Non-finite values, speeds or steering beyond the vehicle's limits, and speed
        jumps beyond ``max_accel_mps2`` since the last accepted sample are rejected
        (the previous controls are held).
        """
        c = self.config
        v, g = odo.speed_mps, odo.steer_rad
        if not (math.isfinite(v) and math.isfinite(g)):
            return "odometry_nonfinite"
        if abs(v) > c.max_speed_mps or abs(g) > c.max_steer_rad:
            return "odometry_out_of_range"
        if self._last_accepted_odom is not None:
            t_prev, v_prev = self._last_accepted_odom
            dt_s = max((stamp - t_prev) / NS_PER_S, 1e-3)
            if abs(v - v_prev) > c.max_accel_mps2 * dt_s + c.speed_jump_tolerance_mps:
                return "odometry_spike"
        self._last_accepted_odom = (stamp, v)
        return ""

    def _advance(self, stamp: int,
                 u_next: tuple[float, float] | None = None) -> list[str]:
        """Predict from the filter time to ``stamp``.

        The controls are held from the last odometry sample. Past ``odometry_gap_s``
        after it the motion was not seen (a CAN cut, a gateway restart): that stretch
        is predicted in steps of at most ``BLIND_STEP_S``, with the controls
        interpolated to ``u_next`` (the sample that ends the gap, when this is it) or
        held, and the covariance grown by ``gap_noise``'s bounded-change model
        (:meth:`~services.localizer.checkpoint.GapNoise.blind_q`), so a gap of
        seconds leaves a pose whose std covers the motion it missed (flag
        ``blind_prediction``).
        """
        if self._filter_ns is None:
            self._filter_ns = stamp
            return []
        t0, self._filter_ns = self._filter_ns, stamp
        if stamp <= t0:
            return []
        c = self.config
        v0, g0 = self._u
        t_odom = self._last_odom_ns
        gap_ns = int(c.odometry_gap_s * NS_PER_S)
        blind_from = None if t_odom is None else t_odom + gap_ns
        if blind_from is None or stamp <= blind_from:
            self._step(v0, g0, (stamp - t0) / NS_PER_S, None)
        else:
            assert t_odom is not None
            v1, g1 = u_next if u_next is not None else (v0, g0)
            span = stamp - t_odom
            cuts = [t0] if t0 >= blind_from else [t0, blind_from]
            n = max(1, math.ceil((stamp - cuts[-1]) / (BLIND_STEP_S * NS_PER_S)))
            cuts += [cuts[-1] + (stamp - cuts[-1]) * k // n for k in range(1, n + 1)]
            for a, b in zip(cuts[:-1], cuts[1:], strict=True):
                w = ((a + b) / 2 - t_odom) / span
                blind = None
                if b > blind_from:
                    blind = c.gap_noise.blind_q(
                        (max(a, blind_from) - blind_from) / NS_PER_S,
                        (b - blind_from) / NS_PER_S, v1 - v0, g1 - g0)
                self._step(v0 + w * (v1 - v0), g0 + w * (g1 - g0), (b - a) / NS_PER_S, blind)
            self.stats.blind_predictions += 1
        self._dr_track.append((stamp, self._dr.copy()))
        horizon = stamp - int((c.late_tolerance_s + 0.5) * NS_PER_S)
        while len(self._dr_track) > 2 and self._dr_track[1][0] < horizon:
            self._dr_track.popleft()
        return ["blind_prediction"] if blind_from is not None and stamp > blind_from else []

    def _step(self, v: float, steer: float, dt_s: float, blind_q: np.ndarray | None) -> None:
        """One prediction step of the filter and the dead-reckoned track."""
        if dt_s <= 0.0:
            return
        if abs(v) >= self.config.moving_speed_mps:
            self._unmatched_motion_s += dt_s
        Q = self.config.process_noise.q(v, dt_s)
        if blind_q is not None:
            Q = Q + blind_q
        self.filter.predict(v, steer, dt_s, self.config.geometry, Q)
        self._dr = laser_euler_step(self._dr, v, steer, dt_s, self.config.geometry)

    def _can_compensate(self, stamp: int) -> bool:
        """True when a late scan at ``stamp`` is inside the odometry track we keep."""
        tol = int(self.config.late_tolerance_s * NS_PER_S)
        return (tol > 0 and self._processed_ns is not None and len(self._dr_track) >= 2
                and stamp >= self._processed_ns - tol and stamp >= self._dr_track[0][0])

    def _dr_at(self, stamp: int) -> np.ndarray:
        """Dead-reckoned pose (odometry only) at ``stamp``, interpolated in the track."""
        track = self._dr_track
        for (t0, p0), (t1, p1) in zip(track, list(track)[1:], strict=False):
            if t0 <= stamp <= t1:
                w = 0.0 if t1 == t0 else (stamp - t0) / (t1 - t0)
                dphi = wrap_angle(float(p1[2] - p0[2]))
                return np.array([p0[0] + w * (p1[0] - p0[0]), p0[1] + w * (p1[1] - p0[1]),
                                 wrap_angle(float(p0[2] + w * dphi))])
        return track[-1][1].copy()

    def _late_landmarks(self, obs: LandmarksInput) -> list[PoseEstimate]:
        """A scan older than what was processed: move its points into the laser frame
        of now by the odometry motion since its stamp, then update as usual."""
        now = int(self._processed_ns) if self._processed_ns is not None else obs.stamp_ns
        then_pose = self._dr_at(obs.stamp_ns)
        now_pose = self._dr_track[-1][1] if self._dr_track[-1][0] == now else self._dr_at(now)
        r = np.asarray(obs.range_m, dtype=float).reshape(-1)
        b = np.asarray(obs.bearing_rad, dtype=float).reshape(-1)
        w = polar_to_world(then_pose, r, b)
        dx, dy = w[:, 0] - now_pose[0], w[:, 1] - now_pose[1]
        moved = LandmarksInput(now, np.hypot(dx, dy),
                               wrap_angles(np.arctan2(dy, dx) - now_pose[2]), obs.cov_rb)
        self.stats.late_compensated += 1
        flags = ["late_scan_compensated"]
        corr = self._scan(now, moved, flags)
        flags += self._guard()
        return [self._estimate(now, "update", corr, tuple(flags))]

    def _observations(self, obs: LandmarksInput) -> tuple[np.ndarray, np.ndarray]:
        """``(z (M, 2), R (M, 2, 2))`` of a scan's usable observations."""
        r = np.asarray(obs.range_m, dtype=float).reshape(-1)
        b = np.asarray(obs.bearing_rad, dtype=float).reshape(-1)
        keep = np.isfinite(r) & np.isfinite(b) & (r > 0.0) & (r <= self.config.max_range_m)
        z = np.stack([r[keep], b[keep]], axis=1)
        if obs.cov_rb is not None:
            R = self.config.observation_noise.floor(
                np.asarray(obs.cov_rb, dtype=float).reshape(-1, 2, 2)[keep])
        else:
            R = np.broadcast_to(self.config.observation_noise.r(), (z.shape[0], 2, 2)).copy()
        return z, R

    def _correct(self, stamp: int, obs: LandmarksInput, z: np.ndarray,
                 R: np.ndarray) -> Correction:
        if self._provider is not None:
            view = self._provider(self.filter.pose.copy())
            if view is not self._index.view:
                self._index = MapIndex(view)
        corr = self.filter.correct(stamp, z, R, self._index, self.match)
        self.stats.scans += 1
        self.stats.matched += corr.matched
        self.stats.rejected += corr.rejected
        self.stats.ambiguous += corr.ambiguous
        # matches with the filter's own (provisional) landmarks keep the estimate going
        # past the map's edge but are no evidence that it agrees with the map: a
        # diverged filter would match what it made of its own wrong view
        with_map = corr.matched - corr.matched_own
        if with_map:
            self._last_match_ns = stamp
            self._unmatched_motion_s = 0.0
            self._diverged = False
        # ambiguous observations are not evidence either way (close map landmarks)
        # nor are matches with its own landmarks (they are what the map does not have)
        judged = with_map + corr.rejected - corr.ambiguous
        self._match_window.append((stamp, with_map, judged))
        self._match_sums[0] += with_map
        self._match_sums[1] += judged
        m_horizon = stamp - int(self.config.match_window_s * NS_PER_S)
        while self._match_window and self._match_window[0][0] < m_horizon:
            _, m_old, n_old = self._match_window.popleft()
            self._match_sums[0] -= m_old
            self._match_sums[1] -= n_old
        for q in corr.nis:
            self._nis_window.append((stamp, q))
            self._nis_sum += q
        horizon = stamp - int(self.config.nis_window_s * NS_PER_S)
        while self._nis_window and self._nis_window[0][0] < horizon:
            self._nis_sum -= self._nis_window.popleft()[1]
        return corr

    def _guard(self) -> list[str]:
        """Divergence guard: non-finite state -> reset to the last good pose, flag."""
        if self.filter.healthy():
            self._last_good = (self.filter.pose[:3].copy(), self.filter.cov[:3, :3].copy())
            return []
        x_good = self._last_good[0]
        self.filter.reset(x_good, np.diag(self.config.reset_cov))
        self.stats.resets += 1
        self._diverged = True
        self._nis_window.clear()
        self._nis_sum = 0.0
        return ["diverged_reset"]

    # --------------------------------------------------------------- status
    def windowed_nis_bounds(self, n: int) -> tuple[float, float]:
        """Two-sided bounds of the mean of ``n`` NIS values (2 dof each)."""
        return _nis_mean_bounds(n, self.config.nis_bound_probability)

    def _decide_status(self, stamp: int) -> tuple[Status, str]:
        """Status and the evidence that decided it."""
        status, reason = self._evidence_status(stamp)
        if status == "lost" and self.reloc is not None and self.reloc.has_map:
            return "relocalizing", reason
        return status, reason

    def _evidence_status(self, stamp: int) -> tuple[Status, str]:
        c = self.config
        if self._mode == "untrusted":
            return "lost", "no_trusted_pose"
        if self._mode == "verifying":
            return "relocalizing", "verifying"
        if self._diverged:
            return "lost", "diverged_reset"
        if getattr(self.filter, "builds_map", False):
            return self._slam_status(stamp)
        if not self._pos_std_m() <= c.lost_pos_std_m:
            return "lost", "position_std"
        no_match_s = self._unmatched_motion_s
        if no_match_s >= c.lost_after_s:
            return "lost", "no_match"
        n = len(self._nis_window)
        if n >= c.nis_window_min:
            mean = self._nis_sum / n
            if mean > self.windowed_nis_bounds(n)[1]:
                return "lost", "nis_window"
        m, n_obs = self._match_sums
        if (c.lost_match_ratio > 0.0 and n_obs >= c.match_window_min_obs
                and m < c.lost_match_ratio * n_obs):
            return "lost", "match_ratio"
        if self._last_match_ns is None:
            return "dead_reckoning", "resumed" if self.stats.resumed else "no_match_yet"
        if no_match_s >= c.tracking_timeout_s:
            return "dead_reckoning", "no_match"
        if self._last_odom_ns is not None and (
            stamp - self._last_odom_ns > c.odometry_timeout_s * NS_PER_S
        ):
            return "dead_reckoning", "odometry_timeout"
        return "tracking", "matching"

    def _slam_status(self, stamp: int) -> tuple[Status, str]:
        """Status of a map-building backend (``builds_map``): unmatched detections are
        normal there (new landmarks) and the absolute std grows by design, so ``lost``
        means an inconsistent filter: the windowed NIS above its bound, or the std of
        the motion since the last match with a confirmed landmark
        (``motion_std_since_match_m()``) above ``lost_pos_std_m``."""
        c = self.config
        n = len(self._nis_window)
        if n >= c.nis_window_min and self._nis_sum / n > self.windowed_nis_bounds(n)[1]:
            return "lost", "nis_window"
        drift = getattr(self.filter, "motion_std_since_match_m", None)
        if drift is not None and self._last_match_ns is not None:
            std = float(drift())
            if not math.isfinite(std) or std > c.lost_pos_std_m:
                return "lost", "motion_std"
        if self._last_match_ns is None:
            return "dead_reckoning", "no_match_yet"
        if self._unmatched_motion_s >= c.tracking_timeout_s:
            return "dead_reckoning", "no_match"
        if self._last_odom_ns is not None and (
            stamp - self._last_odom_ns > c.odometry_timeout_s * NS_PER_S
        ):
            return "dead_reckoning", "odometry_timeout"
        return "tracking", "matching"

    def _estimate(
        self, stamp: int, source: str, corr: Correction | None, flags: tuple[str, ...]
    ) -> PoseEstimate:
        self.status, self.status_reason = self._decide_status(stamp)
        return PoseEstimate(
            stamp_ns=stamp,
            pose=self.filter.pose[:3].copy(),
            cov=self.filter.cov[:3, :3].copy(),
            status=self.status,
            status_reason=self.status_reason,
            source=source,
            nis=tuple(corr.nis) if corr else (),
            matched=corr.matched if corr else 0,
            rejected=corr.rejected if corr else 0,
            flags=flags,
        )
