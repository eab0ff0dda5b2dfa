"""SLAM by incremental smoothing: a factor graph of poses and landmarks solved by iSAM2.

Behind the same :class:`~services.localizer.filters.FilterBackend` interface as the
EKFs, for long routes with thousands of landmarks (GTSAM's iSAM2, Kaess et al. 2012).

Graph:
- one pose node ``x<k>`` (``gtsam.Pose2`` of the LASER point, world frame) per keyframe:
  a scan with observations after the vehicle moved at least ``keyframe_min_motion_m`` /
  ``keyframe_min_turn_rad`` (a standing vehicle's repeated scans are not independent
  evidence and only cost);
- between consecutive keyframes, the odometry PRE-INTEGRATED with the Ackermann +
  laser-offset model of :func:`protocol.kinematics.motion_jacobians` (the one
  kinematics), starting at the identity: ``d = d (+) f(u dt)`` and
  ``P = F P F^T + G Q G^T`` with the control-noise covariance ``Q`` of every step. It
  enters as a ``BetweenFactorPose2`` whose covariance is ``P`` moved into GTSAM's
  tangent space at ``d``;
- one landmark node ``l<j>`` (``Point2``) per confirmed landmark, with one
  ``BearingRangeFactor2D`` per matched observation (its own covariance, R floored by
  the caller); a prior map's landmarks get a prior factor with their covariance.

Data association stays natnav's: the NIS of every observation against every candidate
(landmarks within ``max_range_m + search_margin_m``) with the innovation covariance
from the smoothed JOINT marginal of the last keyframe pose and the candidates
(``jointMarginalCovariance``, so the gate follows the uncertainty of the landmark
RELATIVE to the vehicle, which is what stays small in SLAM while both absolute
marginals grow), plus the pre-integrated odometry since that keyframe; the chi-square
gate and nearest neighbour with ambiguity rejection of
:func:`services.localizer.association.associate`. After the update, every new
observation factor is tested again on the SMOOTHED estimate (chi-square,
``post_fit_probability``): one that fails is removed (a wrong association the gate let
through) and counted.

Landmarks: an unmatched observation starts or feeds a *tentative* landmark (world
position from the current estimate, kept outside the graph with its sightings); seen
``confirm_sightings`` times (one per keyframe, within the chi-square gate of the
sightings' spread) it is *confirmed*: a node with every sighting's factor. Tentative
ones unseen for ``tentative_timeout_s`` are forgotten. A confirmed landmark predicted
visible ``prune_expected`` keyframes in a row without a match, and matched fewer than
``keep_sightings`` times, is *pruned*: its factors are removed and a weak prior keeps
the orphaned node determined (iSAM2 cannot delete variables). There is no cap on the
number of landmarks: candidates come from a radius query, and the graph's cost grows
with what the solver touches, not with the map's size.

Published covariance: the marginal of the last keyframe pose (exact, from the Bayes
tree) composed with the odometry since, in world coordinates (x, y, phi).

Loop closure needs no place recognition: re-observing old landmarks adds factors to old
nodes, iSAM2 re-eliminates the affected part of the tree and the whole trajectory moves.

Pure: no I/O, no clock. ``gtsam`` is imported here only (the EKF backends do not need it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import gtsam
import numpy as np
from scipy.special import chdtri

from protocol.kinematics import motion_jacobians
from protocol.pose2d import wrap_angle, wrap_angles
from protocol.vehicle import VehicleGeometry
from services.localizer.association import Association, associate
from services.localizer.filters import Correction, MatchParams
from services.localizer.mapview import MapIndex, MapView

NS_PER_S = 1_000_000_000
#: std of the weak prior that keeps a pruned landmark's orphaned node determined, m.
_ORPHAN_PRIOR_STD_M = 1.0e3
#: floor of a tentative landmark's match gate, m (numerical safety only).
_MIN_TENTATIVE_STD_M = 0.02
#: variance added to every pose covariance given to GTSAM (numerical floor; (3e-5)^2).
_MIN_VARIANCE = 1.0e-9
#: Floor of the pre-integrated odometry covariance between keyframes: an Ackermann model
#: cannot move sideways, so its covariance is nearly singular (rank 2 per step), which
#: makes the smoother's system indeterminate; real tyres slip. Position std floor
#: ``_SLIP_FLOOR_M + _SLIP_PER_M * distance`` on both axes, heading std _SLIP_FLOOR_RAD.
_SLIP_FLOOR_M = 0.002
_SLIP_PER_M = 0.01
_SLIP_FLOOR_RAD = 1.0e-4


@dataclass(frozen=True)
class SmootherParams:
    """Parameters of the smoothing backend (units in the names).

    Attributes:
        confirm_sightings: sightings (on distinct keyframes) that confirm a tentative
            landmark.
        tentative_probability: chi-square (2 dof) probability of the gate between a
            sighting and a tentative landmark (world positions, both covariances).
        tentative_timeout_s: a tentative landmark unseen this long is forgotten.
        prune_expected: keyframes in a row predicted visible without a match to prune.
        keep_sightings: a landmark matched this often is never pruned.
        new_landmark_min_range_m / new_landmark_max_range_m: range band of new
            landmarks (far detections are the noisiest).
        visible_fov_rad: half field of view in which a landmark is predicted visible.
        post_fit_probability: chi-square (2 dof) probability of the test of each new
            observation factor on the smoothed estimate.
        keyframe_min_motion_m / keyframe_min_turn_rad: a scan becomes a keyframe only
            after this much motion since the last one.
        relinearize_pose / relinearize_landmark_m: iSAM2 relinearises a variable whose
            update since its linearisation exceeds these (pose: x_m, y_m, phi_rad in the
            pose's tangent space; landmark: m per axis). Every factor is relative, so a
            translation of pose and landmark together leaves its Jacobians unchanged;
            a rotation turns them. Positions get a loose threshold, the heading a tight
            one: on a second lap every re-observation bends the first lap, and with one
            0.1 threshold for all, each check relinearised ~2,300 variables (the
            per-scan cost's tail: 4 km park p99 82 -> 41 ms, same RMS and final error).
        relinearize_skip: iSAM2 checks for relinearisation every this many updates.
        wildfire_threshold: iSAM2's back-substitution stops descending the Bayes tree
            where a variable's update changes by less than this (tangent-space norm).
        loop_extra_iterations: extra iSAM2 iterations after a loop closure that moved
            the vehicle at least ``loop_iterate_shift_m`` (a closing loop's first vote;
            the votes that follow on a second lap move it by centimetres and need none).
        loop_iterate_shift_m: see above, m.
        batch_keyframes: keyframes whose factors go to the solver in one update (the
            scans between are answered with the odometry from the last solved one: their
            association, landmark management and status are immediate); a loop closure
            or ``exact_loop_gate`` updates at once. The cost of an update hardly grows
            with what it adds (it is the path from the touched cliques to the root), so
            this divides the per-scan cost. A batched keyframe's pose is corrected by
            its own observations alone (an EKF step on the pose) unless that correction
            exceeds ``batch_max_correction_sigma`` sigmas of the motion since the last
            solve: then the solver runs at once (rough odometry, e.g. a car park's tight
            turns, is solved every keyframe; a smooth drive is batched).
        batch_max_correction_sigma: see above.
        loop_gap_keyframes: see above.
        refresh_landmarks_every: keyframes between refreshes of every landmark's
            position from the estimate (the candidates are refreshed every scan).
        local_window_keyframes: a landmark matched within this many keyframes is gated
            with the conservative local covariance (no solver query); older ones with
            the exact joint marginal.
        loop_search_max_m: largest distance between an observation and an old
            landmark for the joint-marginal gate (a cap on the pose's 3 sigma).
        loop_vote_min / loop_vote_margin / loop_vote_tolerance_m: the joint
            compatibility of a closing loop (see ``_loop_vote``): fewest observations
            one shift must place on distinct old landmarks, by how many it must beat
            any other shift, and how close each must land (m).
        loop_vote_probability: chi-square (2 dof) probability of the gate inside which
            an old landmark may propose a shift.
        exact_loop_gate: that gate from the exact joint marginal of the pose and the
            old landmarks (a Bayes-tree query, ~50-100 ms on a 2 km graph) instead of a
            bound from their marginals (no query; the vote does the real test).
        estimate_calibration: estimate the odometry's calibration ``[speed scale error,
            steering gain error, steering bias rad]``, a slowly varying state (random
            walk), from the smoothed keyframes (see ``_calibrate``); the odometry is
            corrected by it before pre-integration.
        calib_prior_std: prior std of the calibration at the start (scale error, gain
            error, bias rad): what a vehicle profile may be off by.
        calib_walk_std_per_sqrt_km: how fast the calibration may change (tyre wear,
            load, pressure; a steering linkage re-settling): std per sqrt(km).
        calib_settle_keyframes: a keyframe's smoothed motion is used for the calibration
            once this many newer keyframes (their landmark observations) have fixed it.
        calib_noise_scale: factor on the odometry covariance as the noise of one
            keyframe's motion residual (> 1: the smoothed motion is itself uncertain and
            shares the odometry factor's information).
    """

    confirm_sightings: int = 3
    tentative_probability: float = 0.99
    tentative_timeout_s: float = 3.0
    prune_expected: int = 15
    keep_sightings: int = 6
    new_landmark_min_range_m: float = 1.0
    new_landmark_max_range_m: float = 30.0
    visible_fov_rad: float = math.radians(80.0)
    post_fit_probability: float = 0.999
    keyframe_min_motion_m: float = 0.05
    keyframe_min_turn_rad: float = math.radians(0.5)
    relinearize_pose: tuple[float, float, float] = (0.5, 0.5, 0.02)
    relinearize_landmark_m: float = 0.5
    relinearize_skip: int = 10
    wildfire_threshold: float = 0.01
    loop_extra_iterations: int = 2
    loop_iterate_shift_m: float = 0.3
    batch_keyframes: int = 3
    batch_max_correction_sigma: float = 1.0
    loop_gap_keyframes: int = 200
    refresh_landmarks_every: int = 25
    local_window_keyframes: int = 100
    loop_search_max_m: float = 15.0
    loop_vote_min: int = 3
    loop_vote_margin: int = 2
    loop_vote_tolerance_m: float = 0.6
    loop_vote_probability: float = 0.999
    exact_loop_gate: bool = False
    estimate_calibration: bool = True
    calib_prior_std: tuple[float, float, float] = (0.05, 0.10, math.radians(2.0))
    calib_walk_std_per_sqrt_km: tuple[float, float, float] = (0.005, 0.01, math.radians(0.2))
    calib_settle_keyframes: int = 30
    calib_noise_scale: float = 2.0


def _relinearize_thresholds(p: SmootherParams) -> gtsam.ISAM2ThresholdMap:
    """iSAM2's relinearisation thresholds per variable type (pose ``x``, landmark ``l``)."""
    m = gtsam.ISAM2ThresholdMap()
    m.insert(("x", np.array(p.relinearize_pose, dtype=float)))
    m.insert(("l", np.full(2, p.relinearize_landmark_m)))
    return m


def _x(k: int) -> int:
    return int(gtsam.symbol("x", k))


def _l(j: int) -> int:
    return int(gtsam.symbol("l", j))


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _tangent_to_world(theta: float) -> np.ndarray:
    """(3, 3) ``A`` with ``d[x, y, phi]_world = A d(xi)`` for Pose2's local coordinates."""
    A = np.eye(3)
    A[:2, :2] = _rot(theta)
    return A


def _compose(pose: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``pose (+) d`` (both (3,), d in pose's frame) and the Jacobians w.r.t. pose and d."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    out = np.array([pose[0] + c * d[0] - s * d[1], pose[1] + s * d[0] + c * d[1],
                    wrap_angle(float(pose[2] + d[2]))])
    Jp = np.eye(3)
    Jp[0, 2] = -s * d[0] - c * d[1]
    Jp[1, 2] = c * d[0] - s * d[1]
    Jd = np.eye(3)
    Jd[:2, :2] = [[c, -s], [s, c]]
    return out, Jp, Jd


def corrected_controls(v_mps: float, steer_rad: float, calib: np.ndarray
                       ) -> tuple[float, float]:
    """The odometry corrected by the calibration ``calib`` = ``[speed_scale_error,
    steer_gain_error, steer_bias_rad]`` (3,): ``v (1 + s)``, ``g (1 + k) + b``."""
    return (v_mps * (1.0 + float(calib[0])),
            steer_rad * (1.0 + float(calib[1])) + float(calib[2]))


@dataclass
class _Preint:
    """Odometry pre-integrated since a keyframe: relative pose ``d`` (3,) in the
    keyframe's frame, its covariance ``P`` (3, 3), the calibration it was corrected
    with ``c0`` (3,) and the Jacobian of ``d`` with respect to the calibration ``Jc``
    (3, 3) (first order: ``d(c) = d + Jc (c - c0)``, as an IMU's bias correction)."""

    d: np.ndarray = field(default_factory=lambda: np.zeros(3))
    P: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    c0: np.ndarray = field(default_factory=lambda: np.zeros(3))
    Jc: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))

    def step(self, v_mps: float, steer_rad: float, dt_s: float, geom: VehicleGeometry,
             Q: np.ndarray) -> None:
        v, g = corrected_controls(v_mps, steer_rad, self.c0)
        self.d, F, G = motion_jacobians(self.d, v, g, dt_s, geom)
        P = F @ self.P @ F.T + G @ Q @ G.T
        self.P = 0.5 * (P + P.T)
        # d(control)/d(calibration): v' = v (1 + s), g' = g (1 + k) + b
        Bu = np.array([[v_mps, 0.0, 0.0], [0.0, steer_rad, 1.0]])
        self.Jc = F @ self.Jc + G @ Bu

    def then(self, other: _Preint) -> _Preint:
        """This motion followed by ``other`` (in this one's end frame)."""
        d, Ja, Jb = _compose(self.d, other.d)
        P = Ja @ self.P @ Ja.T + Jb @ other.P @ Jb.T
        return _Preint(d, 0.5 * (P + P.T), other.c0, Ja @ self.Jc + Jb @ other.Jc)

    def moved(self, min_m: float, min_rad: float) -> bool:
        return bool(math.hypot(self.d[0], self.d[1]) >= min_m or abs(self.d[2]) >= min_rad)


@dataclass(eq=False)
class _Tentative:
    xy: np.ndarray  # (2,) mean world position
    cov: np.ndarray  # (2, 2) covariance of one sighting (world), the latest
    sightings: list[tuple[int, np.ndarray, np.ndarray]]  # (keyframe, z (2,), R (2, 2))
    last_seen_ns: int


@dataclass(frozen=True)
class _Pending:
    """A keyframe whose factors wait for the next solver update: its number, its matched
    observations, how many observation factors it added (matched first, then the ones of
    landmarks it confirmed) and their landmark slots."""

    k: int
    matched: list[_Obs]
    n_factors: int
    factor_lm: list[int]


@dataclass(frozen=True)
class _Obs:
    """One matched observation: observation index, landmark slot, NIS."""

    m: int
    slot: int
    nis: float


class SmootherSlam:
    """Incremental-smoothing SLAM backend (iSAM2) with the FilterBackend API.

    Args:
        x0: (3,) initial laser-point pose; P0: (3, 3) its covariance (the prior of the
            first keyframe: it fixes the gauge).
        prior: a fixed prior map (landmarks with covariance), or None.
        params: backend parameters.
    """

    #: The localizer judges a map-building backend by SLAM rules (see core).
    builds_map = True

    def __init__(self, x0: np.ndarray, P0: np.ndarray, prior: MapView | None = None,
                 params: SmootherParams | None = None) -> None:
        self.params = params or SmootherParams()
        self._prior = prior if prior is not None and len(prior) else None
        self.pruned = 0
        self.confirmed = 0
        self.post_fit_rejected = 0
        self.loop_closures = 0
        self.keyframes = 0
        self.joint_queries = 0
        self.loop_votes = 0
        self.loop_votes_ambiguous = 0
        self.duplicates = 0
        self._vote_gate = float(chdtri(2, 1.0 - self.params.loop_vote_probability))
        self.last_error = ""
        self._post_gate = float(chdtri(2, 1.0 - self.params.post_fit_probability))
        self._tent_gate = float(chdtri(2, 1.0 - self.params.tentative_probability))
        self._calib = np.zeros(3)
        self._start(np.asarray(x0, dtype=float), np.asarray(P0, dtype=float), keep=None)

    # ------------------------------------------------------------ set-up
    def _start(self, x0: np.ndarray, P0: np.ndarray,
               keep: tuple[np.ndarray, np.ndarray, np.ndarray] | None) -> None:
        """A fresh graph with a prior on pose 0; ``keep`` = landmarks (xy, cov, ids)
        carried over as priors (reset)."""
        ip = gtsam.ISAM2Params()
        ip.setRelinearizeThreshold(_relinearize_thresholds(self.params))
        ip.relinearizeSkip = self.params.relinearize_skip
        gn = gtsam.ISAM2GaussNewtonParams()
        gn.setWildfireThreshold(self.params.wildfire_threshold)
        ip.setOptimizationParams(gn)
        self._isam = gtsam.ISAM2(ip)
        self._k = 0
        self._kf_pose = np.array([x0[0], x0[1], wrap_angle(float(x0[2]))])
        self._kf_cov = 0.5 * (P0 + P0.T)
        prior_std = np.array(self.params.calib_prior_std, dtype=float)
        self._calib_cov = np.diag(prior_std**2) if self.params.estimate_calibration else (
            np.zeros((3, 3)))
        if not self.params.estimate_calibration:
            self._calib = np.zeros(3)
        self._odo_hist: dict[int, _Preint] = {}  # keyframe -> its motion (calibration)
        self._last_refresh = 0
        self._pre = _Preint(c0=self._calib.copy())
        self._since_match = _Preint()
        self._matched_once = False
        self._last_loop_kf = -10**9
        self._win_P = np.zeros((1, 3, 3))
        self._win_rel_theta = np.zeros(1)
        self._win_theta = np.array([self._kf_pose[2]])
        self._win_d = self._win_rel_theta
        self._cov_cache: tuple[int, np.ndarray] | None = None
        self._drift_cache: tuple[int, float] | None = None
        self._version = 0
        self._pend: list[_Pending] = []
        self._pend_g = gtsam.NonlinearFactorGraph()
        self._pend_v = gtsam.Values()
        self._pend_lm: set[int] = set()
        self._pend_rel_P = np.zeros((3, 3))  # world cov of the motion since the last solve
        self._nis_jac: tuple[np.ndarray, np.ndarray] = (np.zeros((0, 2, 3)), np.zeros((0, 2, 2)))
        self._removed_since_estimate = False
        self._loop_shift_m = 0.0
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        A = _tangent_to_world(self._kf_pose[2])
        Ainv = np.linalg.inv(A)
        cov0 = Ainv @ self._kf_cov @ Ainv.T + np.eye(3) * _MIN_VARIANCE
        g.add(gtsam.PriorFactorPose2(_x(0), gtsam.Pose2(*self._kf_pose),
                                     gtsam.noiseModel.Gaussian.Covariance(cov0)))
        v.insert(_x(0), gtsam.Pose2(*self._kf_pose))
        # landmark tables (slots); alive = still associated
        self._lm_xy = np.zeros((0, 2))
        self._lm_cov = np.zeros((0, 2, 2))
        self._lm_obs_cov = np.zeros((0, 2, 2))
        self._lm_ids: list[int] = []
        self._lm_hits: list[int] = []
        self._lm_misses: list[int] = []
        self._lm_last_kf: list[int] = []
        self._lm_first_kf: list[int] = []
        self._lm_alive: list[bool] = []
        self._lm_fixed: list[bool] = []
        self._lm_factors: list[list[int]] = []
        self._prior_slot: dict[int, int] = {}
        self._tentative: list[_Tentative] = []
        self._pending_factor_lm: list[int] = []
        if keep is not None:
            xy, cov, ids = keep
            ok = [i for i in range(len(ids))
                  if np.all(np.isfinite(cov[i])) and np.linalg.eigvalsh(cov[i])[0] > 1e-8]
            for i in ok:
                slot = self._new_slot(int(ids[i]), xy[i], cov[i], fixed=False)
                g.add(gtsam.PriorFactorPoint2(_l(slot), gtsam.Point2(*xy[i]),
                                              gtsam.noiseModel.Gaussian.Covariance(cov[i])))
                v.insert(_l(slot), gtsam.Point2(*xy[i]))
        try:
            self._isam.update(g, v)
        except RuntimeError:
            if keep is None:
                raise
            self._start(x0, P0, None)
            return
        self._healthy = True

    def _new_slot(self, lm_id: int, xy: np.ndarray, cov: np.ndarray, fixed: bool) -> int:
        slot = len(self._lm_ids)
        self._lm_xy = np.vstack([self._lm_xy, np.asarray(xy, float).reshape(1, 2)])
        self._lm_cov = np.concatenate([self._lm_cov, np.asarray(cov, float).reshape(1, 2, 2)])
        self._lm_obs_cov = np.concatenate([self._lm_obs_cov,
                                           np.asarray(cov, float).reshape(1, 2, 2)])
        self._lm_ids.append(lm_id)
        self._lm_hits.append(0)
        self._lm_misses.append(0)
        self._lm_last_kf.append(self._k)
        self._lm_first_kf.append(self._k)
        self._lm_alive.append(True)
        self._lm_fixed.append(fixed)
        self._lm_factors.append([])
        return slot

    # -------------------------------------------------------------- access
    @property
    def pose(self) -> np.ndarray:
        """(3,) laser-point pose: the last keyframe's estimate (+) the odometry since."""
        return _compose(self._kf_pose, self._pre.d)[0]

    @property
    def cov(self) -> np.ndarray:
        """(3, 3) pose covariance in world (x, y, phi): the last keyframe's marginal
        composed with the pre-integrated odometry covariance."""
        key = self._version
        if self._cov_cache is not None and self._cov_cache[0] == key:
            return self._cov_cache[1]
        _, Jp, Jd = _compose(self._kf_pose, self._pre.d)
        P = Jp @ self._kf_cov @ Jp.T + Jd @ (self._pre.P + self._calib_part(self._pre)) @ Jd.T
        P = 0.5 * (P + P.T)
        self._cov_cache = (key, P)
        return P

    @property
    def n_landmarks(self) -> int:
        """Confirmed landmarks in use (not pruned; prior-map landmarks included)."""
        return int(sum(self._lm_alive))

    @property
    def n_tentative(self) -> int:
        """Tentative landmarks (outside the graph)."""
        return len(self._tentative)

    def motion_std_since_match_m(self) -> float:
        """Position std (m, larger axis) of the motion since the last keyframe that
        matched a confirmed landmark (inf before the first match): what the vehicle
        may have drifted from the map it last saw."""
        if not self._matched_once:
            return math.inf
        if self._drift_cache is not None and self._drift_cache[0] == self._version:
            return self._drift_cache[1]
        rel = self._since_match.then(self._pre)
        P = rel.P[:2, :2]
        half = 0.5 * (P[0, 0] + P[1, 1])
        big = half + math.sqrt(max(0.25 * (P[0, 0] - P[1, 1]) ** 2 + P[0, 1] ** 2, 0.0))
        std = math.sqrt(max(big, 0.0))
        self._drift_cache = (self._version, std)
        return std

    def landmarks(self) -> MapView:
        """The confirmed landmarks in use: positions, marginal covariances, ids."""
        self._refresh_all()
        alive = np.flatnonzero(np.array(self._lm_alive, dtype=bool))
        return MapView.from_arrays(self._lm_xy[alive], self._lm_cov[alive],
                                   np.array([self._lm_ids[i] for i in alive], dtype=np.int64))

    def trajectory(self) -> np.ndarray:
        """(K, 3) smoothed laser-point pose of every keyframe (world)."""
        self.flush()
        est = self._isam.calculateEstimate()
        return np.array([[p.x(), p.y(), p.theta()] for p in
                         (est.atPose2(_x(k)) for k in range(self._k + 1))])

    def healthy(self) -> bool:
        """True unless the solver failed or the state went non-finite."""
        return self._healthy and bool(np.all(np.isfinite(self._kf_pose))
                                      and np.all(np.isfinite(self._kf_cov)))

    def reset(self, x: np.ndarray, P: np.ndarray) -> None:
        """Restart the graph at pose ``x`` with covariance ``P`` (3, 3); confirmed
        landmarks are kept as priors with their marginal covariance (if finite)."""
        keep = None
        if self._healthy:
            try:
                view = self.landmarks()
                if len(view) and np.all(np.isfinite(view.xy_m)):
                    assert view.cov_m2 is not None
                    keep = (view.xy_m, view.cov_m2, view.ids)
            except RuntimeError:
                keep = None
        self._start(np.asarray(x, dtype=float)[:3], np.asarray(P, dtype=float)[:3, :3], keep)

    # ------------------------------------------------------------ predict
    def predict(self, v_axle_mps: float, steer_rad: float, dt_s: float,
                geom: VehicleGeometry, Q: np.ndarray) -> None:
        """Pre-integrate one odometry step (Eq. 2 with the control noise ``Q`` (2, 2))."""
        self._version += 1
        self._pre.step(v_axle_mps, steer_rad, dt_s, geom, Q)

    # ------------------------------------------------------------ correct
    def correct(self, stamp_ns: int, z: np.ndarray, R: np.ndarray, index: MapIndex,
                params: MatchParams) -> Correction:
        """Associate the scan's observations, add a keyframe with its factors, update
        iSAM2, test the new factors on the smoothed estimate, manage landmarks.

        Args:
            stamp_ns: scan stamp; z: (M, 2) ``[range_m, bearing_rad]``; R: (M, 2, 2).
            index: the localizer's map (the prior map when none was given).
            params: association parameters.
        """
        out = Correction()
        self._version += 1
        if z.shape[0] == 0 or not self._healthy:
            return out
        if self._k > 0 and not self._pre.moved(self.params.keyframe_min_motion_m,
                                               self.params.keyframe_min_turn_rad):
            out.unmatched = 0  # standing still: the scan adds no independent evidence
            return out
        try:
            return self._correct(stamp_ns, z, R, index, params, out)
        except RuntimeError as e:  # gtsam's IndeterminantLinearSystem and friends
            self._healthy = False
            self.last_error = f"{type(e).__name__}: {e}"
            return out

    def _candidates(self, xy: np.ndarray, radius: float) -> np.ndarray:
        if not len(self._lm_ids):
            return np.zeros(0, dtype=np.int64)
        d = np.hypot(self._lm_xy[:, 0] - xy[0], self._lm_xy[:, 1] - xy[1])
        alive = np.array(self._lm_alive, dtype=bool)
        return np.flatnonzero((d <= radius) & alive)

    def _add_prior_landmarks(self, index: MapIndex, xy: np.ndarray, radius: float,
                             g: gtsam.NonlinearFactorGraph, v: gtsam.Values) -> None:
        """Prior-map landmarks near ``xy`` enter the graph (once) with a prior factor."""
        prior_index = MapIndex(self._prior) if self._prior is not None else index
        view = prior_index.view
        if not len(view):
            return
        for i in prior_index.within(xy, radius).tolist():
            lm_id = int(view.ids[i])
            if lm_id in self._prior_slot:
                continue
            cov = (view.cov_m2[i] if view.cov_m2 is not None else np.eye(2) * 1e-6)
            slot = self._new_slot(lm_id, view.xy_m[i], cov, fixed=True)
            self._prior_slot[lm_id] = slot
            g.add(gtsam.PriorFactorPoint2(_l(slot), gtsam.Point2(*view.xy_m[i]),
                                          gtsam.noiseModel.Gaussian.Covariance(cov)))
            v.insert(_l(slot), gtsam.Point2(*view.xy_m[i]))

    def _correct(self, stamp_ns: int, z: np.ndarray, R: np.ndarray, index: MapIndex,
                 params: MatchParams, out: Correction) -> Correction:
        p = self.params
        x_pred, Jp, Jd = _compose(self._kf_pose, self._pre.d)
        radius = params.max_range_m + params.search_margin_m
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        if self._prior is not None or len(index.view):
            self._add_prior_landmarks(index, x_pred[:2], radius, g, v)
            if v.size():
                self._isam.update(g, v)
                g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        cand = self._candidates(x_pred[:2], radius)
        self._refresh(cand)
        q, zp, old = self._nis(x_pred, Jp, Jd, z, R, cand)
        dups: list[tuple[int, int]] = []
        votes = self.loop_votes
        if old.size:  # old landmarks: only through the joint vote, never one by one
            q_local = q.copy()
            q_local[:, old] = np.inf
            assoc = associate(q_local, params.gate)
            assoc, dups = self._loop_vote(x_pred, z, cand, old, q, assoc)
        else:
            assoc = associate(q, params.gate)
        out.unmatched = len(assoc.unmatched)
        out.ambiguous = len(assoc.ambiguous)
        out.conflicts = len(assoc.conflicts)
        commit = (self.loop_votes > votes or len(self._pend) + 1 >= p.batch_keyframes
                  or p.exact_loop_gate)
        if not commit and assoc.pairs:
            x_upd, size = self._pose_only_update(x_pred, Jp, Jd, z, R, cand, zp, assoc)
            if size > p.batch_max_correction_sigma:
                commit = True  # the odometry since the last solve was off: solve now
            else:
                x_pred = x_upd
        # the keyframe
        k_prev, k = self._k, self._k + 1
        d = self._pre.d
        B = np.linalg.inv(_tangent_to_world(d[2]))  # keyframe-frame delta -> tangent at d
        dist = math.hypot(d[0], d[1])
        floor = np.diag([(_SLIP_FLOOR_M + _SLIP_PER_M * dist) ** 2] * 2 + [_SLIP_FLOOR_RAD**2])
        cov_d = B @ (self._pre.P + floor) @ B.T + np.eye(3) * _MIN_VARIANCE
        g.add(gtsam.BetweenFactorPose2(_x(k_prev), _x(k), gtsam.Pose2(*d),
                                       gtsam.noiseModel.Gaussian.Covariance(cov_d)))
        if p.estimate_calibration:
            self._odo_hist[k] = _Preint(d.copy(), self._pre.P + floor, self._pre.c0,
                                        self._pre.Jc)
        v.insert(_x(k), gtsam.Pose2(*x_pred))
        matched: list[_Obs] = []
        loop = False
        factor_lm: list[int] = []
        for m, c, nis in assoc.pairs:
            slot = int(cand[c])
            matched.append(_Obs(m, slot, nis))
            g.add(self._obs_factor(k, slot, z[m], R[m]))
            factor_lm.append(slot)
            if (k - self._lm_last_kf[slot] >= p.loop_gap_keyframes
                    and k - self._last_loop_kf >= p.loop_gap_keyframes):
                loop = True
        # tentative landmarks (use the predicted pose), confirmations add nodes + factors
        confirmed = self._tentatives(stamp_ns, k, x_pred, z, R, assoc.unmatched, g, v,
                                     factor_lm)
        out.added = confirmed
        for young, old_slot in dups:
            self._retire_duplicate(young, old_slot)
        loop = loop or self.loop_votes > votes  # old landmarks matched again
        self._pend_g.push_back(g)
        self._pend_v.insert(v)
        self._pend.append(_Pending(k, matched, len(factor_lm), factor_lm))
        self._k = k
        self.keyframes += 1
        # the keyframe's pose until the solver has it: the prediction
        step = Jd @ (self._pre.P + floor + self._calib_part(self._pre)) @ Jd.T
        P_pred = Jp @ self._kf_cov @ Jp.T + step
        self._kf_pose, self._kf_cov = x_pred, 0.5 * (P_pred + P_pred.T)
        self._pend_rel_P = Jp @ self._pend_rel_P @ Jp.T + step
        bad: set[int] = set()
        big_loop = loop and self._loop_shift_m >= p.loop_iterate_shift_m
        if loop or commit:
            bad = self._commit(k, matched)
            if loop:
                self.loop_closures += 1
                self._last_loop_kf = k
            if big_loop:
                for _ in range(p.loop_extra_iterations):
                    self._isam.update()
                self._kf_pose, self._kf_cov = self._keyframe_estimate(k)
        used = [o for o in matched if o.m not in bad]
        out.unmatched += len(bad)
        for o in used:
            self._lm_obs_cov[o.slot] = self._obs_world_cov(z[o.m], R[o.m])
            self._lm_cov[o.slot] = self._lm_obs_cov[o.slot] + self._kf_cov[:2, :2]
            self._lm_hits[o.slot] += 1
            self._lm_misses[o.slot] = 0
            self._lm_last_kf[o.slot] = k
            out.nis.append(o.nis)
            out.matched_ids.append(self._lm_ids[o.slot])
        out.matched = len(used)
        pre, self._pre = self._pre, _Preint(c0=self._calib.copy())
        self._window_push(d, pre.P + floor)
        if used:
            self._since_match = _Preint()
            self._matched_once = True
        else:
            self._since_match = self._since_match.then(pre)
        self._visibility(cand, {o.slot for o in used}, zp)
        if self.keyframes - self._last_refresh >= p.refresh_landmarks_every and not self._pend:
            self._refresh_positions()
        return out

    def _pose_only_update(self, x_pred: np.ndarray, Jp: np.ndarray, Jd: np.ndarray,
                          z: np.ndarray, R: np.ndarray, cand: np.ndarray, zp: np.ndarray,
                          assoc: Association) -> tuple[np.ndarray, float]:
        """(3,) the predicted pose of a keyframe whose solve is batched, corrected by its
        own matched observations (one EKF step on the pose alone, relative to the last
        solved keyframe: prior = the motion since it, each landmark with its last
        observation's covariance, as in the association gate). It is the keyframe's
        initial value, its published pose and the base of the next prediction; the
        solver later replaces it. The covariance is left at the prediction's
        (conservative). Also returns the size of the correction, sqrt(dx^T P^-1 dx)
        with P the covariance of the motion since the last solve."""
        Hv_all, Hl_all = self._nis_jac
        P = Jp @ self._pend_rel_P @ Jp.T + Jd @ (self._pre.P + self._calib_part(self._pre)) @ Jd.T
        n = len(assoc.pairs)
        H = np.zeros((2 * n, 3))
        y = np.zeros(2 * n)
        Rn = np.zeros((2 * n, 2 * n))
        for i, (m, c, _) in enumerate(assoc.pairs):
            slot = int(cand[c])
            H[2 * i:2 * i + 2] = Hv_all[c]
            y[2 * i] = z[m, 0] - zp[c, 0]
            y[2 * i + 1] = wrap_angle(float(z[m, 1] - zp[c, 1]))
            Hl = Hl_all[c]
            Rn[2 * i:2 * i + 2, 2 * i:2 * i + 2] = R[m] + Hl @ self._lm_obs_cov[slot] @ Hl.T
        S = H @ P @ H.T + Rn
        try:
            K = np.linalg.solve(S, H @ P).T
            dx = K @ y
            size = math.sqrt(max(float(dx @ np.linalg.solve(P, dx)), 0.0))
        except np.linalg.LinAlgError:
            return x_pred, math.inf
        out = x_pred + dx
        out[2] = wrap_angle(float(out[2]))
        return out, size

    def _calib_part(self, pre: _Preint) -> np.ndarray:
        """(3, 3) covariance the calibration's uncertainty adds to ``pre``'s motion."""
        return np.asarray(pre.Jc @ self._calib_cov @ pre.Jc.T)

    def _calibrate(self, est: gtsam.Values) -> None:
        """Update the odometry calibration from the settled keyframes' smoothed motion.

        For keyframe k (at least ``calib_settle_keyframes`` old, its motion fixed by the
        landmarks seen after it) the residual of its odometry, ``r = Log(d^-1 x_{k-1}^-1
        x_k)``, is to first order ``B Jc (c - c0) + noise``: ``d`` and ``Jc`` were
        pre-integrated with the calibration ``c0`` of that time, ``B`` maps the motion
        to the tangent space at ``d``. One information-form update of the calibration
        (a random walk over the distance driven) with all of them; the noise is the
        odometry covariance times ``calib_noise_scale``. Kept outside the graph: a
        calibration node on every odometry factor made each iSAM2 update 10 times
        dearer on a second lap (measured)."""
        p = self.params
        ready = sorted(k for k in self._odo_hist if k <= self._k - p.calib_settle_keyframes)
        if not ready:
            return
        info = np.linalg.inv(self._calib_cov)
        rhs = np.zeros(3)
        walk_m = 0.0
        for k in ready:
            pre = self._odo_hist.pop(k)
            if not (est.exists(_x(k - 1)) and est.exists(_x(k))):
                continue
            rel = est.atPose2(_x(k - 1)).between(est.atPose2(_x(k)))
            r = np.asarray(gtsam.Pose2.Logmap(gtsam.Pose2(*pre.d).between(rel)))
            B = np.linalg.inv(_tangent_to_world(float(pre.d[2])))
            H = B @ pre.Jc
            Rk = p.calib_noise_scale * (B @ pre.P @ B.T) + np.eye(3) * _MIN_VARIANCE
            y = r - H @ (self._calib - pre.c0)
            Ri = np.linalg.inv(Rk)
            info += H.T @ Ri @ H
            rhs += H.T @ Ri @ y
            walk_m += math.hypot(pre.d[0], pre.d[1])
        C = np.linalg.inv(info)
        self._calib = self._calib + C @ rhs
        walk = np.array(p.calib_walk_std_per_sqrt_km) ** 2 * (walk_m / 1000.0)
        self._calib_cov = 0.5 * (C + C.T) + np.diag(walk)

    def calibration(self) -> dict[str, float]:
        """The odometry calibration estimated now: speed scale and steering gain
        (multipliers on the readings), steering bias (rad, added), with their stds."""
        self.flush()
        c, P = self._calib, self._calib_cov
        sd = np.sqrt(np.maximum(np.diag(P), 0.0))
        return {"speed_scale": 1.0 + float(c[0]), "speed_scale_std": float(sd[0]),
                "steer_gain": 1.0 + float(c[1]), "steer_gain_std": float(sd[1]),
                "steer_bias_rad": float(c[2]), "steer_bias_std_rad": float(sd[2])}

    def flush(self) -> None:
        """Give the solver the keyframes still batched (see ``batch_keyframes``)."""
        if self._pend:
            self._commit(self._k, [])

    def _commit(self, k: int, matched: list[_Obs]) -> set[int]:
        """One iSAM2 update with every batched keyframe's factors and values; the
        chi-square test of their observation factors on the smoothed estimate. Returns
        the observation indices of keyframe ``k``'s ``matched`` that failed (earlier
        keyframes' failures are removed and counted only: their scans are answered)."""
        result = self._isam.update(self._pend_g, self._pend_v)
        new_idx = list(result.getNewFactorsIndices())
        pend, self._pend = self._pend, []
        self._pend_g, self._pend_v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        self._pend_lm.clear()
        self._pend_rel_P = np.zeros((3, 3))
        at = 0
        checks: list[tuple[int, list[_Obs], list[int]]] = []
        for pk in pend:
            # per keyframe: the odometry factor, then its observation factors in order
            obs_idx = [int(i) for i in new_idx[at + 1:at + 1 + pk.n_factors]]
            at += 1 + pk.n_factors
            for fi, slot in zip(obs_idx, pk.factor_lm, strict=True):
                self._lm_factors[slot].append(fi)
            checks.append((pk.k, pk.matched, obs_idx[:len(pk.matched)]))
        self._kf_pose, self._kf_cov = self._keyframe_estimate(k)
        bad_last: set[int] = set()
        for kk, mm, idx in checks:
            bad = self._post_fit(kk, mm, idx)
            if kk == k:
                bad_last = bad
        if any(bad_last) or self._removed_since_estimate:
            self._kf_pose, self._kf_cov = self._keyframe_estimate(k)
        self._removed_since_estimate = False
        return bad_last

    def _obs_world_cov(self, z: np.ndarray, R: np.ndarray) -> np.ndarray:
        """(2, 2) world covariance of the point observed as ``z`` with ``R`` from the
        current keyframe (pose taken as exact)."""
        a = float(self._kf_pose[2] + z[1])
        r = float(z[0])
        G = np.array([[math.cos(a), -r * math.sin(a)], [math.sin(a), r * math.cos(a)]])
        return np.asarray(G @ R @ G.T)

    def _obs_factor(self, k: int, slot: int, z: np.ndarray, R: np.ndarray
                    ) -> gtsam.BearingRangeFactor2D:
        """BearingRangeFactor2D of one observation; GTSAM orders it [bearing, range]."""
        Rb = np.array([[R[1, 1], R[0, 1]], [R[1, 0], R[0, 0]]])
        return gtsam.BearingRangeFactor2D(_x(k), _l(slot), gtsam.Rot2(float(z[1])),
                                          float(z[0]),
                                          gtsam.noiseModel.Gaussian.Covariance(Rb))

    def _keyframe_estimate(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        pose = self._isam.calculateEstimatePose2(_x(k))
        x = np.array([pose.x(), pose.y(), pose.theta()])
        A = _tangent_to_world(x[2])
        P = A @ self._isam.marginalCovariance(_x(k)) @ A.T
        return x, 0.5 * (P + P.T)

    def _refresh(self, slots: np.ndarray) -> None:
        """Positions of ``slots`` from the current estimate."""
        for s in slots.tolist():
            if s not in self._pend_lm:
                self._lm_xy[s] = self._isam.calculateEstimatePoint2(_l(s))

    def _refresh_positions(self) -> None:
        """Every landmark's position from the estimate (after a loop closure the far
        ones move too; the radius query needs them roughly right)."""
        self.flush()
        self._last_refresh = self.keyframes
        est = self._isam.calculateEstimate()
        if self.params.estimate_calibration:
            self._calibrate(est)
        for s in range(len(self._lm_ids)):
            self._lm_xy[s] = est.atPoint2(_l(s))

    def _refresh_all(self) -> None:
        """Every landmark's position and marginal covariance from the estimate."""
        self._refresh_positions()
        for s in range(len(self._lm_ids)):
            if self._lm_alive[s]:
                self._lm_cov[s] = self._isam.marginalCovariance(_l(s))

    def _nis(self, x_pred: np.ndarray, Jp: np.ndarray, Jd: np.ndarray, z: np.ndarray,
             R: np.ndarray, cand: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M, C) NIS of the observations against candidate slots, the (C, 2)
        predicted observations and the indices (into ``cand``) of the old candidates
        near an observation.

        A candidate matched within the last ``local_window_keyframes`` keyframes (at
        keyframe k0) is gated with a conservative innovation covariance that needs no
        solver query: the odometry pre-integrated from k0 to now (an upper bound of the
        relative pose uncertainty) plus the covariance of its observation at k0 (an
        upper bound of the smoothed landmark's, relative to x_k0). Older candidates (a
        loop closing) near an observation get the exact joint marginal of the last
        keyframe pose and the landmarks from the Bayes tree."""
        M, C = z.shape[0], cand.shape[0]
        if M == 0 or C == 0:
            return np.zeros((M, C)), np.zeros((C, 2)), np.zeros(0, dtype=np.int64)
        lxy = self._lm_xy[cand]
        dx, dy = lxy[:, 0] - x_pred[0], lxy[:, 1] - x_pred[1]
        d2 = np.maximum(dx * dx + dy * dy, 1e-12)
        dd = np.sqrt(d2)
        zp = np.stack([dd, wrap_angles(np.arctan2(dy, dx) - x_pred[2])], axis=1)
        Hv = np.zeros((C, 2, 3))  # w.r.t. the predicted pose (world)
        Hv[:, 0, 0], Hv[:, 0, 1] = -dx / dd, -dy / dd
        Hv[:, 1, 0], Hv[:, 1, 1], Hv[:, 1, 2] = dy / d2, -dx / d2, -1.0
        Hl = -Hv[:, :, :2]
        HvT = Hv.transpose(0, 2, 1)
        S = np.empty((C, 2, 2))
        last = np.array([self._lm_last_kf[s] for s in cand.tolist()], dtype=np.int64)
        age = self._k - last
        local = (age >= 0) & (age < len(self._win_d)) & ~np.array(
            [self._lm_fixed[s] for s in cand.tolist()], dtype=bool)
        if local.any():
            li = np.flatnonzero(local)
            w = len(self._win_d) - 1 - age[li]  # window rows of their keyframes
            th = self._win_theta[w]
            # pose of now relative to x_k0: window motion then the odometry since
            rel_P = self._win_P[w] + self._pre_in(w)  # (L, 3, 3) in the k0 frames
            c, sn = np.cos(th), np.sin(th)
            Rk = np.zeros((len(li), 3, 3))
            Rk[:, 0, 0], Rk[:, 0, 1], Rk[:, 1, 0], Rk[:, 1, 1] = c, -sn, sn, c
            Rk[:, 2, 2] = 1.0
            Pw = Rk @ rel_P @ Rk.transpose(0, 2, 1)
            Cl = self._lm_obs_cov[cand[li]]
            S[li] = (np.einsum("cij,cjk,ckl->cil", Hv[li], Pw, HvT[li])
                     + np.einsum("cij,cjk,clk->cil", Hl[li], Cl, Hl[li]))
        old = np.flatnonzero(~local)
        oi = np.zeros(0, dtype=np.int64)
        if old.size:
            S[old] = np.inf
            near = self._near_observations(x_pred, z, lxy[old])
            oi = old[near]
            if oi.size:
                S[oi] = (self._joint_S(Jp, Jd, cand[oi], Hv[oi], Hl[oi], HvT[oi])
                         if self.params.exact_loop_gate
                         else self._bound_S(Jp, Jd, cand[oi], Hv[oi], Hl[oi], HvT[oi]))
        self._nis_jac = (Hv, Hl)
        St = S[None, :, :, :] + R[:, None, :, :]
        y0 = z[:, None, 0] - zp[None, :, 0]
        y1 = wrap_angles(z[:, None, 1] - zp[None, :, 1])
        a, b, c2, e = St[..., 0, 0], St[..., 0, 1], St[..., 1, 0], St[..., 1, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            det = a * e - b * c2
            q = (e * y0 * y0 - (b + c2) * y0 * y1 + a * y1 * y1) / det
            ok = np.isfinite(det) & (det > 0.0)
        return np.asarray(np.where(ok, q, np.inf)), zp, oi

    def _loop_vote(self, x_pred: np.ndarray, z: np.ndarray, cand: np.ndarray,
                   old: np.ndarray, q: np.ndarray, assoc: Association
                   ) -> tuple[Association, list[tuple[int, int]]]:
        """Joint compatibility for a closing loop; the only way an old landmark (not
        matched within ``local_window_keyframes``) is matched again.

        After a long loop the vehicle may be metres off the old landmarks: one
        observation alone gates with several of them, or with the wrong one. Every
        pairing of an eligible observation (unmatched, or matched to a *young* landmark:
        one confirmed within ``loop_gap_keyframes``, maybe a duplicate of an old one)
        with an old candidate inside the joint-marginal gate proposes a shift of the
        scan; the shift is refined to a rigid motion (rotation and translation) on the
        observations it brings within ``3 * loop_vote_tolerance_m`` of an old landmark,
        and its support is the number of observations then within
        ``loop_vote_tolerance_m`` of distinct old landmarks. The best is taken when its
        support is at least ``loop_vote_min`` and every rival (a motion that puts the
        vehicle more than ``2 * loop_vote_tolerance_m`` elsewhere) has at least
        ``loop_vote_margin`` fewer. Its pairs join the matches; a young landmark that
        one of them had matched is a duplicate of the old one (returned as
        ``(young_slot, old_slot)``, retired by the caller). The smoothed estimate's chi-square test checks
        the pairs after the update.
        """
        p = self.params
        young_of = {m: int(cand[c]) for m, c, _ in assoc.pairs
                    if self._lm_first_kf[int(cand[c])] > self._k - p.loop_gap_keyframes
                    and not self._lm_fixed[int(cand[c])]}
        taken = {m for m, _, _ in assoc.pairs}
        elig = np.array([m for m in range(z.shape[0]) if m not in taken or m in young_of],
                        dtype=np.int64)
        if len(elig) < p.loop_vote_min:
            return assoc, []
        a = x_pred[2] + z[elig, 1]
        w = np.column_stack([x_pred[0] + z[elig, 0] * np.cos(a),
                             x_pred[1] + z[elig, 0] * np.sin(a)])  # (E, 2)
        lxy = self._lm_xy[cand[old]]  # (O, 2)
        qe = q[elig][:, old]
        hi, hj = np.nonzero(np.isfinite(qe) & (qe <= self._vote_gate))
        if not hi.size:
            return assoc, []
        tol = p.loop_vote_tolerance_m
        T = lxy[hj] - w[hi]  # (H, 2) translations
        # coarse inliers of each translation, then a rigid fit on them
        D = np.hypot(w[None, :, None, 0] + T[:, None, None, 0] - lxy[None, None, :, 0],
                     w[None, :, None, 1] + T[:, None, None, 1] - lxy[None, None, :, 1])
        jn = np.argmin(D, axis=2)  # (H, E)
        dn = np.take_along_axis(D, jn[:, :, None], axis=2)[:, :, 0]
        wt = (dn <= 3.0 * tol).astype(float)  # (H, E)
        tgt = lxy[jn]  # (H, E, 2)
        n = np.maximum(wt.sum(axis=1), 1.0)
        cw = (wt[:, :, None] * w[None]).sum(axis=1) / n[:, None]  # (H, 2)
        ct = (wt[:, :, None] * tgt).sum(axis=1) / n[:, None]
        u = w[None] - cw[:, None]
        v = tgt - ct[:, None]
        th = np.arctan2((wt * (u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0])).sum(axis=1),
                        (wt * (u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1])).sum(axis=1))
        th = np.where(wt.sum(axis=1) >= 2, th, 0.0)
        c, sn = np.cos(th), np.sin(th)
        wx = c[:, None] * u[..., 0] - sn[:, None] * u[..., 1] + ct[:, None, 0]  # (H, E)
        wy = sn[:, None] * u[..., 0] + c[:, None] * u[..., 1] + ct[:, None, 1]
        D2 = np.hypot(wx[:, :, None] - lxy[None, None, :, 0], wy[:, :, None] - lxy[None, None, :, 1])
        # the vehicle under each motion (for telling rivals apart)
        vu = x_pred[:2][None] - cw
        vx = c * vu[:, 0] - sn * vu[:, 1] + ct[:, 0]
        vy = sn * vu[:, 0] + c * vu[:, 1] + ct[:, 1]
        support = np.zeros(len(T), dtype=np.int64)
        pairs_of: list[list[tuple[int, int]]] = []
        for h in range(len(T)):
            jj = np.argmin(D2[h], axis=1)
            ok = D2[h, np.arange(len(elig)), jj] <= tol
            best_for: dict[int, tuple[int, float]] = {}
            for e in np.flatnonzero(ok).tolist():
                o, dist = int(jj[e]), float(D2[h, e, jj[e]])
                if o not in best_for or dist < best_for[o][1]:
                    best_for[o] = (e, dist)
            pairs_of.append([(e, o) for o, (e, _) in best_for.items()])
            support[h] = len(best_for)
        b = int(np.argmax(support))
        if support[b] < p.loop_vote_min:
            return assoc, []
        far = np.hypot(vx - vx[b], vy - vy[b]) > 2.0 * tol
        rival = int(support[far].max()) if far.any() else 0
        if rival > support[b] - p.loop_vote_margin:
            self.loop_votes_ambiguous += 1
            return assoc, []
        self.loop_votes += 1
        self._loop_shift_m = float(math.hypot(vx[b] - x_pred[0], vy[b] - x_pred[1]))
        chosen = {int(elig[e]): int(old[o]) for e, o in pairs_of[b]}
        dups = [(young_of[m], int(cand[c])) for m, c in chosen.items() if m in young_of]
        kept = [(m, c, qq) for m, c, qq in assoc.pairs if m not in chosen]
        new = [(m, c, float(q[m, c])) for m, c in chosen.items()]
        return Association(
            sorted(kept + new), [m for m in assoc.unmatched if m not in chosen],
            [m for m in assoc.ambiguous if m not in chosen],
            [m for m in assoc.conflicts if m not in chosen]), dups

    def _pre_in(self, rows: np.ndarray) -> np.ndarray:
        """(L, 3, 3) covariance of the odometry since the last keyframe, moved into the
        frames of window keyframes ``rows`` (first order: rotate by their relative
        heading, lever arm of the window motion ignored: it is in the window's P)."""
        th = self._win_rel_theta[rows]
        c, s = np.cos(th), np.sin(th)
        Rr = np.zeros((len(rows), 3, 3))
        Rr[:, 0, 0], Rr[:, 0, 1], Rr[:, 1, 0], Rr[:, 1, 1] = c, -s, s, c
        Rr[:, 2, 2] = 1.0
        P = self._pre.P
        return np.asarray(Rr @ P @ Rr.transpose(0, 2, 1))

    def _near_observations(self, x_pred: np.ndarray, z: np.ndarray, lxy: np.ndarray
                           ) -> np.ndarray:
        """(C,) bool: landmarks within the pose's 3-sigma (capped) of an observation."""
        a = x_pred[2] + z[:, 1]
        wx = x_pred[0] + z[:, 0] * np.cos(a)
        wy = x_pred[1] + z[:, 0] * np.sin(a)
        P = self._kf_cov
        big = 0.5 * (P[0, 0] + P[1, 1]) + math.sqrt(
            max(0.25 * (P[0, 0] - P[1, 1]) ** 2 + P[0, 1] ** 2, 0.0))
        reach = min(1.0 + 3.0 * math.sqrt(max(big, 0.0)) + 0.1 * float(np.max(z[:, 0])),
                    self.params.loop_search_max_m)
        d = np.hypot(lxy[:, None, 0] - wx[None, :], lxy[:, None, 1] - wy[None, :])
        return np.asarray(np.any(d <= reach, axis=1))

    def _bound_S(self, Jp: np.ndarray, Jd: np.ndarray, slots: np.ndarray, Hv: np.ndarray,
                 Hl: np.ndarray, HvT: np.ndarray) -> np.ndarray:
        """(C, 2, 2) an upper bound of the innovation covariance (without R) that needs
        no solver query: ``2 (Hv P Hv^T + Hl L Hl^T)`` with the pose's marginal P and
        each landmark's last absolute covariance L (``(a+b)(a+b)^T <= 2 (a a^T + b b^T)``
        whatever their correlation)."""
        Ppred = Jp @ self._kf_cov @ Jp.T + Jd @ self._pre.P @ Jd.T
        Pll = self._lm_cov[slots]
        return 2.0 * np.asarray(np.einsum("cij,jk,ckl->cil", Hv, Ppred, HvT)
                                + np.einsum("cij,cjk,clk->cil", Hl, Pll, Hl))

    def _joint_S(self, Jp: np.ndarray, Jd: np.ndarray, slots: np.ndarray, Hv: np.ndarray,
                 Hl: np.ndarray, HvT: np.ndarray) -> np.ndarray:
        """(C, 2, 2) innovation covariance (without R) from the joint marginal of the
        last keyframe pose and landmarks ``slots``, plus the odometry since."""
        C = len(slots)
        keys = gtsam.KeyVector()
        keys.append(_x(self._k))
        for sl in slots.tolist():
            keys.append(_l(sl))
        J = self._isam.jointMarginalCovariance(keys).fullMatrix()
        self.joint_queries += 1
        A = _tangent_to_world(self._kf_pose[2])
        Pxx = A @ J[:3, :3] @ A.T
        Pxl = (A @ J[:3, 3:]).T.reshape(C, 2, 3)  # (C, 2, 3): cov(l_c, x_k)
        Pll = np.stack([J[3 + 2 * i:5 + 2 * i, 3 + 2 * i:5 + 2 * i] for i in range(C)])
        self._lm_cov[slots] = Pll
        Ppred = Jp @ Pxx @ Jp.T + Jd @ self._pre.P @ Jd.T
        Plp = Pxl @ Jp.T  # (C, 2, 3) cov(l, x_pred)
        return np.asarray(np.einsum("cij,jk,ckl->cil", Hv, Ppred, HvT)
                          + np.einsum("cij,cjk,clk->cil", Hl, Pll, Hl)
                          + np.einsum("cij,cjk,ckl->cil", Hl, Plp, HvT)
                          + np.einsum("cij,ckj,clk->cil", Hv, Plp, Hl))

    def _window_push(self, d: np.ndarray, P: np.ndarray) -> None:
        """A new keyframe reached by motion ``d`` (3,) with covariance ``P`` (keyframe-
        frame coordinates): every window row's motion to now is extended by it."""
        W = self.params.local_window_keyframes
        th = self._win_rel_theta
        c, s = np.cos(th), np.sin(th)
        n = len(th)
        if n:
            Ja = np.tile(np.eye(3), (n, 1, 1))
            Ja[:, 0, 2] = -s * d[0] - c * d[1]
            Ja[:, 1, 2] = c * d[0] - s * d[1]
            Jb = np.zeros((n, 3, 3))
            Jb[:, 0, 0], Jb[:, 0, 1], Jb[:, 1, 0], Jb[:, 1, 1] = c, -s, s, c
            Jb[:, 2, 2] = 1.0
            self._win_P = (Ja @ self._win_P @ Ja.transpose(0, 2, 1)
                           + Jb @ P @ Jb.transpose(0, 2, 1))
            self._win_rel_theta = th + d[2]
        self._win_P = np.concatenate([self._win_P, np.zeros((1, 3, 3))])[-W:]
        self._win_rel_theta = np.concatenate([self._win_rel_theta, [0.0]])[-W:]
        self._win_theta = np.concatenate([self._win_theta, [self._kf_pose[2]]])[-W:]
        self._win_d = self._win_rel_theta  # length marker

    def _post_fit(self, k: int, matched: list[_Obs], factor_idx: list[int]) -> set[int]:
        """Observation indices whose factor fails the chi-square test on the smoothed
        estimate; their factors are removed from the graph."""
        if not matched:
            return set()
        vals = gtsam.Values()
        vals.insert(_x(k), self._isam.calculateEstimatePose2(_x(k)))
        graph = self._isam.getFactorsUnsafe()
        bad: set[int] = set()
        remove: list[int] = []
        for o, fi in zip(matched, factor_idx, strict=True):
            key = _l(o.slot)
            if not vals.exists(key):
                vals.insert(key, self._isam.calculateEstimatePoint2(key))
            chi2 = 2.0 * graph.at(fi).error(vals)
            if chi2 > self._post_gate:
                bad.add(o.m)
                remove.append(fi)
                self._lm_factors[o.slot].remove(fi)
        if remove:
            self.post_fit_rejected += len(remove)
            self._isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(),
                              remove)
            self._removed_since_estimate = True
        return bad

    def _tentatives(self, stamp_ns: int, k: int, x_pred: np.ndarray, z: np.ndarray,
                    R: np.ndarray, unmatched: list[int], g: gtsam.NonlinearFactorGraph,
                    v: gtsam.Values, factor_lm: list[int]) -> int:
        p = self.params
        horizon = stamp_ns - int(p.tentative_timeout_s * NS_PER_S)
        self._tentative = [t for t in self._tentative if t.last_seen_ns >= horizon]
        added = 0
        for m in unmatched:
            r, b = float(z[m, 0]), float(z[m, 1])
            if not p.new_landmark_min_range_m <= r <= p.new_landmark_max_range_m:
                continue
            a = x_pred[2] + b
            ca, sa = math.cos(a), math.sin(a)
            w = np.array([x_pred[0] + r * ca, x_pred[1] + r * sa])
            Gz = np.array([[ca, -r * sa], [sa, r * ca]])
            cw = Gz @ R[m] @ Gz.T + np.eye(2) * _MIN_TENTATIVE_STD_M**2
            best, best_q = None, self._tent_gate
            for t in self._tentative:
                y = w - t.xy
                q = float(y @ np.linalg.solve(cw + t.cov, y))
                if q <= best_q:
                    best, best_q = t, q
            if best is None:
                self._tentative.append(_Tentative(w, cw, [(k, z[m].copy(), R[m].copy())],
                                                  stamp_ns))
                continue
            if best.sightings[-1][0] == k:
                continue  # one sighting per keyframe
            n = len(best.sightings)
            best.xy = best.xy + (w - best.xy) / (n + 1)
            best.cov = cw
            best.sightings.append((k, z[m].copy(), R[m].copy()))
            best.last_seen_ns = stamp_ns
            if len(best.sightings) >= p.confirm_sightings:
                slot = self._new_slot(self._next_id(), best.xy, cw, fixed=False)
                self._pend_lm.add(slot)
                self._lm_cov[slot] = cw + self._kf_cov[:2, :2]  # absolute (pose + sighting)
                v.insert(_l(slot), gtsam.Point2(*best.xy))
                for kk, zz, RR in best.sightings:
                    g.add(self._obs_factor(kk, slot, zz, RR))
                    factor_lm.append(slot)
                self._lm_hits[slot] = len(best.sightings)
                self._lm_last_kf[slot] = k
                self._tentative.remove(best)
                self.confirmed += 1
                added += 1
        return added

    def _retire_duplicate(self, young: int, old: int) -> None:
        """A young landmark found to be an old one (a duplicate made before the loop
        closed) goes out of use: later observations go to the old one. Its factors stay
        (they tie it to the poses that saw it, consistently); tying it to the old
        landmark instead would put the whole loop's error into one stiff factor, on
        which iSAM2's Gauss-Newton step diverges."""
        self._lm_alive[young] = False
        self._lm_hits[old] += self._lm_hits[young]
        self.duplicates += 1

    def _next_id(self) -> int:
        return 1_000_000 + self.confirmed

    def _visibility(self, near: np.ndarray, matched: set[int], zp: np.ndarray) -> None:
        """Count misses of candidates predicted visible; prune the ones never confirmed
        by enough matches."""
        p = self.params
        prune = []
        for i, s in enumerate(near.tolist()):
            if s in matched or self._lm_fixed[s]:
                continue
            if (zp.shape[0] > i and zp[i, 0] <= p.new_landmark_max_range_m
                    and abs(zp[i, 1]) <= p.visible_fov_rad):
                self._lm_misses[s] += 1
                if (self._lm_misses[s] >= p.prune_expected
                        and self._lm_hits[s] < p.keep_sightings):
                    prune.append(s)
        if prune:
            self._prune(prune)

    def _prune(self, slots: list[int]) -> None:
        remove: list[int] = []
        g = gtsam.NonlinearFactorGraph()
        for s in slots:
            remove += self._lm_factors[s]
            self._lm_factors[s] = []
            self._lm_alive[s] = False
            g.add(gtsam.PriorFactorPoint2(_l(s), gtsam.Point2(*self._lm_xy[s]),
                                          gtsam.noiseModel.Isotropic.Sigma(
                                              2, _ORPHAN_PRIOR_STD_M)))
        self.pruned += len(slots)
        self._isam.update(g, gtsam.Values(), remove)
