"""The one scorer of natnav: a localization run against ground truth (pure).

Every command that scores a run goes through :func:`score`: ``natnav demo``,
``natnav eval``, ``natnav report`` and the HIL trial. A run is a :class:`RunRecord`
(the localizer's poses as a :class:`Track`, the ground truth as a :class:`Truth`, and
optionally the landmark observations and the map, for the innovations). The metrics,
their units and their definitions are the table :data:`METRICS`; ``docs/scoring.md``
is generated from it (:func:`metrics_markdown`) and a test fails when they drift.

Conventions: poses are of the laser point in the world frame (x east, y north, phi
CCW from east); stamps are ns on one clock; the estimate is interpolated at the
truth stamps inside its time span (linearly, heading unwrapped first; the covariance
element-wise, which keeps it positive semi-definite). Errors are ``estimate - truth``.
A truth heading of NaN means "unknown" (e.g. RTK GPS while the vehicle stands).

No I/O, no clock, no scipy.stats (it costs ~1 s to import, 24 s in the HIL guest).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.special import chdtri

from protocol.pose2d import wrap_angles

if TYPE_CHECKING:
    from protocol.messages import Landmarks, Pose
    from services.localizer.types import PoseEstimate

#: Share of a Gaussian within +-2 sigma on one axis.
TWO_SIGMA_SHARE = 0.9544997361036416
#: Two-sided probability of the chi-square consistency bands.
NEES_BAND_P = 0.95
#: "Truly lost": position error above this (m) ...
LOST_ERROR_M = 0.5
#: ... or above this many standard deviations (Mahalanobis, 2 dof).
LOST_SIGMAS = 3.0
#: Heading "while moving": truth speed at least this, m/s.
MOVING_MIN_SPEED_MPS = 0.5
#: Association gate of the recomputed innovations (chi-square, 2 dof).
INNOVATION_GATE_P = 0.99
NS_PER_S = 1e9
STATUSES = ("tracking", "dead_reckoning", "lost", "relocalizing")
#: Statuses that claim the pose is not known (lost, or searching the map for it).
LOST_STATUSES = ("lost", "relocalizing")


def chi2_quantile(p: float, dof: float) -> float:
    """Chi-square quantile (inverse CDF) at ``p`` for ``dof`` degrees of freedom."""
    return float(chdtri(dof, 1.0 - p))


def _fill(values: np.ndarray, n: int, fill: Any, dtype: Any) -> np.ndarray:
    """``values`` if it has ``n`` entries, else ``n`` copies of ``fill``."""
    return values if len(values) == n else np.full(n, fill, dtype=dtype)


@dataclass(frozen=True)
class Track:
    """The localizer's poses, K samples in stamp order.

    Attributes:
        stamp_ns: (K,) int64. pose: (K, 3) x_m, y_m, phi_rad. cov: (K, 3, 3).
        status: (K,) str (``tracking``, ``dead_reckoning``, ``lost``, ``relocalizing``).
        updated: (K,) bool, True for poses right after a landmark update (a scan).
        nis: (K,) float, the mean over the update's matched landmarks of each one's
            2-dof NIS (as ``Pose.nis``), NaN when no landmark matched.
        matched: (K,) int landmarks matched. rejected: (K,) int observations not used
            (zeros when unknown). reason: (K,) str status reason ("" when unknown).
    """

    stamp_ns: np.ndarray
    pose: np.ndarray
    cov: np.ndarray
    status: np.ndarray
    updated: np.ndarray
    nis: np.ndarray
    matched: np.ndarray
    rejected: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    reason: np.ndarray = field(default_factory=lambda: np.zeros(0, "<U32"))

    def __post_init__(self) -> None:
        k = len(self.stamp_ns)
        object.__setattr__(self, "rejected", _fill(np.asarray(self.rejected), k, 0, np.int64))
        object.__setattr__(self, "reason", _fill(np.asarray(self.reason), k, "", "<U32"))

    def __len__(self) -> int:
        return len(self.stamp_ns)

    @classmethod
    def empty(cls) -> Track:
        """A track without poses."""
        return cls(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3)),
                   np.zeros(0, "<U16"), np.zeros(0, bool), np.zeros(0), np.zeros(0, np.int64))

    @classmethod
    def from_estimates(cls, estimates: Sequence[PoseEstimate]) -> Track:
        """The track of the core's outputs (odometry and update poses, in stamp order)."""
        est = sorted((e for e in estimates if e.source in ("odometry", "update")),
                     key=lambda e: e.stamp_ns)
        k = len(est)
        return cls(
            np.array([e.stamp_ns for e in est], dtype=np.int64),
            np.array([e.pose for e in est], dtype=float).reshape(k, 3),
            np.array([e.cov for e in est], dtype=float).reshape(k, 3, 3),
            np.array([e.status for e in est], dtype="<U16"),
            np.array([e.source == "update" for e in est], dtype=bool),
            np.array([float(np.mean(e.nis)) if e.nis else math.nan for e in est], dtype=float),
            np.array([e.matched for e in est], dtype=np.int64),
            np.array([e.rejected for e in est], dtype=np.int64),
            np.array([e.status_reason for e in est], dtype="<U32"),
        )

    @classmethod
    def from_poses(cls, poses: Sequence[Pose]) -> Track:
        """The track of ``Pose`` messages (sorted by stamp)."""
        ps = sorted(poses, key=lambda p: p.header.stamp_ns)
        k = len(ps)
        return cls(
            np.array([p.header.stamp_ns for p in ps], dtype=np.int64),
            np.array([[p.x_m, p.y_m, p.phi_rad] for p in ps], dtype=float).reshape(k, 3),
            np.array([p.cov for p in ps], dtype=float).reshape(k, 3, 3),
            np.array([p.status for p in ps], dtype="<U16"),
            np.array([p.updated for p in ps], dtype=bool),
            np.array([p.nis for p in ps], dtype=float),
            np.array([p.matched for p in ps], dtype=np.int64),
            np.array([p.rejected for p in ps], dtype=np.int64),
        )


@dataclass(frozen=True)
class Truth:
    """Ground truth of the laser point, N samples in stamp order.

    Attributes:
        stamp_ns: (N,) int64. xy_m: (N, 2). phi_rad: (N,) NaN where unknown.
        sigma_m: (N,) 1-sigma accuracy of the truth itself, m.
    """

    stamp_ns: np.ndarray
    xy_m: np.ndarray
    phi_rad: np.ndarray
    sigma_m: np.ndarray

    def __len__(self) -> int:
        return len(self.stamp_ns)

    @classmethod
    def empty(cls) -> Truth:
        return cls(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0), np.zeros(0))

    @classmethod
    def from_poses(cls, stamp_ns: np.ndarray, pose: np.ndarray,
                   sigma_m: np.ndarray | float = 0.0) -> Truth:
        """Truth from (N,) stamps and (N, 3) ``[x_m, y_m, phi_rad]`` poses."""
        p = np.asarray(pose, dtype=float).reshape(-1, 3)
        return cls(np.asarray(stamp_ns, dtype=np.int64), p[:, :2].copy(),
                   wrap_angles(p[:, 2]), np.broadcast_to(np.asarray(sigma_m, float),
                                                         (len(p),)).copy())


@dataclass(frozen=True)
class Observations:
    """The landmark observations of a run, one entry per scan given to the localizer.

    Attributes:
        stamp_ns: (S,) scan stamps. scans: per scan ``(range_m (M,), bearing_rad (M,),
        cov_xy (M, 2, 2))`` in the laser frame (m, rad, m^2).
    """

    stamp_ns: np.ndarray
    scans: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
    xy_m: list[np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.stamp_ns)

    def laser_xy(self, k: int) -> np.ndarray:
        """(M, 2) laser-frame positions of scan ``k``'s landmarks (``xy_m`` when given,
        else from range and bearing), m."""
        if self.xy_m is not None:
            return np.asarray(self.xy_m[k], dtype=float).reshape(-1, 2)
        r, b = np.asarray(self.scans[k][0], float), np.asarray(self.scans[k][1], float)
        return np.stack([r * np.cos(b), r * np.sin(b)], axis=1)

    @classmethod
    def from_landmarks(cls, msgs: Sequence[Landmarks]) -> Observations:
        """The observations of ``Landmarks`` messages (sorted by stamp)."""
        ms = sorted(msgs, key=lambda m: m.header.stamp_ns)
        return cls(np.array([m.header.stamp_ns for m in ms], dtype=np.int64),
                   [(np.asarray(m.range_m, float), np.asarray(m.bearing_rad, float),
                     np.asarray(m.cov_xy, float)) for m in ms],
                   [np.stack([np.asarray(m.x_m, float), np.asarray(m.y_m, float)], axis=1)
                    for m in ms])


def observed_world_xy(track: Track, obs: Observations) -> np.ndarray:
    """(O, 2) every observation put in the world with the estimate interpolated at its
    scan's stamp (scans outside the track's span are skipped), m."""
    if len(track) == 0:
        return np.zeros((0, 2))
    te = track.stamp_ns
    ks = [k for k, t in enumerate(obs.stamp_ns) if te[0] <= t <= te[-1]]
    if not ks:
        return np.zeros((0, 2))
    pose, _ = _interp_track(track, obs.stamp_ns[ks].astype(np.float64))
    out = []
    for k, (x, y, phi) in zip(ks, pose, strict=True):
        xy = obs.laser_xy(k)
        c, s = math.cos(phi), math.sin(phi)
        out.append(np.stack([x + c * xy[:, 0] - s * xy[:, 1], y + s * xy[:, 0] + c * xy[:, 1]],
                            axis=1))
    return np.concatenate(out) if out else np.zeros((0, 2))


@dataclass(frozen=True)
class RunRecord:
    """One localization run, as every scorer input: the one run-record type.

    Attributes:
        track: the localizer's poses. truth: the ground truth (matched by stamp).
        scans: scans (landmark messages) given to the localizer; -1 = unknown (then
            the update poses are counted).
        observations: the landmark observations (for innovations and the path
            figure), or None.
        map_xy_m: (L, 2) map landmarks, world frame, m; map_cov: (L, 2, 2), m^2.
        undecodable: messages of a recording that did not decode.
    """

    track: Track
    truth: Truth
    scans: int = -1
    observations: Observations | None = None
    map_xy_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    map_cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))
    undecodable: int = 0

    @property
    def observed_xy_m(self) -> np.ndarray:
        """(O, 2) the observations placed in the world with the estimate, m."""
        if self.observations is None:
            return np.zeros((0, 2))
        return observed_world_xy(self.track, self.observations)


@dataclass(frozen=True)
class Errors:
    """Estimate minus truth at the M truth samples inside the estimate's span.

    Attributes:
        stamp_ns: (M,). index: (M,) int, each sample's index in the truth.
        err: (M, 3) ex_m, ey_m, ephi_rad (NaN where the truth heading is unknown).
        sigma: (M, 3) estimate standard deviations on x, y, phi.
        cov: (M, 3, 3) estimate covariance. nees_pos: (M,) 2-dof position NEES.
        nees_pose: (M,) 3-dof NEES (NaN where the heading is unknown).
        status: (M,) status of the last pose at or before each sample.
    """

    stamp_ns: np.ndarray
    index: np.ndarray
    err: np.ndarray
    sigma: np.ndarray
    cov: np.ndarray
    nees_pos: np.ndarray
    nees_pose: np.ndarray
    status: np.ndarray

    def __len__(self) -> int:
        return len(self.stamp_ns)

    def select(self, keep: np.ndarray) -> Errors:
        """The samples where ``keep`` (M,) bool is True."""
        return Errors(*(getattr(self, f.name)[keep] for f in fields(self)))


def _interp_track(track: Track, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Q, 3) pose and (Q, 3, 3) covariance of ``track`` at times ``t`` (ns, float)."""
    te = track.stamp_ns.astype(np.float64)
    pose = np.stack([np.interp(t, te, track.pose[:, 0]), np.interp(t, te, track.pose[:, 1]),
                     np.interp(t, te, np.unwrap(track.pose[:, 2]))], axis=1)
    cov = np.empty((len(t), 3, 3))
    for i in range(3):
        for j in range(3):
            cov[:, i, j] = np.interp(t, te, track.cov[:, i, j])
    return pose, cov


def _errors(stamp_ns: np.ndarray, index: np.ndarray, est: np.ndarray, cov: np.ndarray,
            truth: Truth, status: np.ndarray) -> Errors:
    err = np.stack([est[:, 0] - truth.xy_m[index, 0], est[:, 1] - truth.xy_m[index, 1],
                    wrap_angles(est[:, 2] - truth.phi_rad[index])], axis=1)
    sigma = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0.0, None))
    nees_pos = np.einsum("ni,nij,nj->n", err[:, :2], np.linalg.pinv(cov[:, :2, :2]), err[:, :2])
    has_phi = np.isfinite(err[:, 2])
    nees_pose = np.full(len(err), np.nan)
    if has_phi.any():
        e3 = err[has_phi]
        nees_pose[has_phi] = np.einsum("ni,nij,nj->n", e3, np.linalg.pinv(cov[has_phi]), e3)
    return Errors(stamp_ns, index, err, sigma, cov, nees_pos, nees_pose, status)


def align(track: Track, truth: Truth) -> Errors:
    """Errors of ``track`` at the stamps of ``truth`` (see the module doc)."""
    if len(track) == 0 or len(truth) == 0:
        z3 = np.zeros((0, 3))
        return Errors(np.zeros(0, np.int64), np.zeros(0, np.int64), z3, z3.copy(),
                      np.zeros((0, 3, 3)), np.zeros(0), np.zeros(0), np.zeros(0, "<U16"))
    tg = truth.stamp_ns.astype(np.float64)
    index = np.flatnonzero((truth.stamp_ns >= track.stamp_ns[0])
                           & (truth.stamp_ns <= track.stamp_ns[-1]))
    est, cov = _interp_track(track, tg[index])
    last = np.searchsorted(track.stamp_ns, truth.stamp_ns[index], side="right") - 1
    status = track.status[np.clip(last, 0, None)].astype("<U16")
    return _errors(truth.stamp_ns[index], index, est, cov, truth, status)


@dataclass(frozen=True)
class RigidFit:
    """Best-fit rigid transform ``p_truth ~ R(theta) p_est + t`` (no scale).

    Attributes: theta_rad: rotation, rad. t_m: (2,) translation, m.
    """

    theta_rad: float
    t_m: np.ndarray

    def apply(self, pose: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Transform (Q, 3) poses and (Q, 3, 3) covariances."""
        c, s = math.cos(self.theta_rad), math.sin(self.theta_rad)
        R = np.array([[c, -s], [s, c]])
        out = pose.copy()
        out[:, :2] = pose[:, :2] @ R.T + self.t_m
        out[:, 2] = pose[:, 2] + self.theta_rad
        T = np.eye(3)
        T[:2, :2] = R
        return out, T @ cov @ T.T


def rigid_fit(est_xy_m: np.ndarray, truth_xy_m: np.ndarray) -> RigidFit:
    """Least-squares rotation and translation taking (M, 2) ``est_xy_m`` onto
    ``truth_xy_m`` (Kabsch / Umeyama without scale); identity for fewer than 2 points."""
    if len(est_xy_m) < 2:
        return RigidFit(0.0, np.zeros(2))
    me, mt = est_xy_m.mean(axis=0), truth_xy_m.mean(axis=0)
    a, b = est_xy_m - me, truth_xy_m - mt
    # 2-D: the rotation angle maximising sum b . R a.
    theta = math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])),
                       float(np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])))
    c, s = math.cos(theta), math.sin(theta)
    t = mt - np.array([[c, -s], [s, c]]) @ me
    return RigidFit(theta, t)


def moving_mask(truth: Truth, min_speed_mps: float = MOVING_MIN_SPEED_MPS) -> np.ndarray:
    """(N,) True where the truth moves at ``min_speed_mps`` or faster (central
    differences, one-sided at the ends); all False for fewer than 2 samples."""
    n = len(truth)
    if n < 2:
        return np.zeros(n, dtype=bool)
    t = truth.stamp_ns.astype(np.float64) / NS_PER_S
    v = np.gradient(truth.xy_m, t, axis=0)
    return np.asarray(np.hypot(v[:, 0], v[:, 1]) >= min_speed_mps)


def nees_band(dof: int, n: int, p: float = NEES_BAND_P) -> tuple[float, float]:
    """Two-sided ``p`` band of the MEAN of ``n`` chi-square(dof) samples (Bar-Shalom)."""
    if n <= 0:
        return (math.nan, math.nan)
    return (chi2_quantile((1.0 - p) / 2.0, dof * n) / n,
            chi2_quantile((1.0 + p) / 2.0, dof * n) / n)


@dataclass(frozen=True)
class Innovations:
    """Range and bearing innovations of the landmarks matched to the map, J samples.

    Attributes:
        stamp_ns: (J,) scan stamps. innov: (J, 2) observed minus predicted range (m)
        and bearing (rad, wrapped). std: (J, 2) sqrt of the diagonal of the innovation
        covariance S = H P H^T + H_m P_m H_m^T + R.
    """

    stamp_ns: np.ndarray
    innov: np.ndarray
    std: np.ndarray

    def __len__(self) -> int:
        return len(self.stamp_ns)

    @classmethod
    def empty(cls) -> Innovations:
        z = np.zeros((0, 2))
        return cls(np.zeros(0, np.int64), z, z.copy())


def _prior_index(track: Track, t_ns: int) -> int:
    """Index of the last pose at or before ``t_ns`` that is not the result of an update
    at ``t_ns`` itself (the prior of that scan's update); -1 if none."""
    i = int(np.searchsorted(track.stamp_ns, t_ns, side="right")) - 1
    while i >= 0 and track.stamp_ns[i] == t_ns and track.updated[i]:
        i -= 1
    return i


def innovations(track: Track, obs: Observations, map_xy_m: np.ndarray,
                map_cov: np.ndarray | None = None,
                gate_probability: float = INNOVATION_GATE_P) -> Innovations:
    """Innovations of each scan's landmarks against the map, from the prior pose.

    Recomputes what the localizer's update saw (the wire carries only its NIS): for
    each scan, the estimate just before it (see :func:`_prior_index`) predicts the
    range and bearing of every map landmark (the paper's Eq. 3, laser point pose);
    each observation is matched to the landmark of smallest Mahalanobis distance if
    that distance passes the chi-square (2 dof) ``gate_probability`` gate.
    """
    if len(track) == 0 or len(map_xy_m) == 0:
        return Innovations.empty()
    gate = chi2_quantile(gate_probability, 2)
    stamps: list[int] = []
    nus: list[np.ndarray] = []
    stds: list[np.ndarray] = []
    pm_cov = (np.asarray(map_cov, float) if map_cov is not None and len(map_cov) == len(map_xy_m)
              else np.zeros((len(map_xy_m), 2, 2)))
    for t, (rng, brg, cov_xy) in zip(obs.stamp_ns, obs.scans, strict=True):
        i = _prior_index(track, int(t))
        if i < 0 or len(rng) == 0:
            continue
        x, y, phi = track.pose[i]
        P = track.cov[i]
        dx = map_xy_m[:, 0] - x
        dy = map_xy_m[:, 1] - y
        q = dx * dx + dy * dy
        r_hat = np.sqrt(q)
        b_hat = wrap_angles(np.arctan2(dy, dx) - phi)
        # H wrt (x, y, phi) and wrt the landmark (xm, ym), per map landmark: (L, 2, 3), (L, 2, 2).
        H = np.zeros((len(q), 2, 3))
        H[:, 0, 0], H[:, 0, 1] = -dx / r_hat, -dy / r_hat
        H[:, 1, 0], H[:, 1, 1], H[:, 1, 2] = dy / q, -dx / q, -1.0
        Hm = -H[:, :, :2]
        base = H @ P @ H.transpose(0, 2, 1) + Hm @ pm_cov @ Hm.transpose(0, 2, 1)
        for r, b, c in zip(rng, brg, cov_xy, strict=True):
            r, b = float(r), float(b)
            lx, ly = r * math.cos(b), r * math.sin(b)
            J = np.array([[lx / r, ly / r], [-ly / (r * r), lx / (r * r)]])
            S = base + J @ np.asarray(c, float) @ J.T
            nu = np.stack([r - r_hat, wrap_angles(b - b_hat)], axis=1)
            d2 = np.einsum("li,lij,lj->l", nu, np.linalg.inv(S), nu)
            k = int(np.argmin(d2))
            if d2[k] <= gate:
                stamps.append(int(t))
                nus.append(nu[k])
                stds.append(np.sqrt(np.diag(S[k])))
    if not stamps:
        return Innovations.empty()
    return Innovations(np.array(stamps, np.int64), np.array(nus), np.array(stds))


# --------------------------------------------------------------------------- metrics


@dataclass(frozen=True)
class Metric:
    """One row of the metrics table: name, unit, ideal value, definition."""

    name: str
    unit: str
    ideal: str
    definition: str


#: Every metric :func:`score` computes, in table order (docs/scoring.md is made of it).
METRICS: tuple[Metric, ...] = (
    Metric("truth_samples", "", "", "truth samples scored: inside the track's time span "
           "and the mask"),
    Metric("headings_scored", "", "", "of those, samples with a truth heading"),
    Metric("rms_pos_m", "m", "0", "RMS of the position error `hypot(ex, ey)`"),
    Metric("p95_pos_m", "m", "0", "95th percentile of the position error (linear "
           "interpolation)"),
    Metric("max_pos_m", "m", "0", "largest position error (the paper's peak error)"),
    Metric("rms_heading_deg", "deg", "0", "RMS of the wrapped heading error over the "
           "samples with a truth heading"),
    Metric("max_heading_deg", "deg", "0", "largest absolute heading error, same samples"),
    Metric("max_heading_moving_deg", "deg", "0", "largest absolute heading error while "
           f"moving (truth speed >= {MOVING_MIN_SPEED_MPS} m/s, central differences)"),
    Metric("rms_heading_moving_deg", "deg", "0", "RMS of the heading error while moving"),
    Metric("within_2sigma_x", "share", "0.954", "share of samples with `|ex| <= 2 sqrt(P_xx)`"),
    Metric("within_2sigma_y", "share", "0.954", "the same on y"),
    Metric("within_2sigma_phi", "share", "0.954", "the same on the heading (samples with "
           "a truth heading)"),
    Metric("within_2sigma_xy", "share", "0.911", "share within 2 sigma on x AND on y at "
           "once (0.954^2 for uncorrelated axes)"),
    Metric("within_2sigma_worst", "share", "0.954", "the worst of the x, y and heading "
           "shares"),
    Metric("mean_nees_pos", "", "2", "mean position NEES `e^T P^-1 e` over (x, y), 2 dof"),
    Metric("nees_pos_band_lo", "", "", f"lower end of the {NEES_BAND_P:.0%} chi-square "
           "band of that mean (chi2(2n)/n)"),
    Metric("nees_pos_band_hi", "", "", "upper end of that band"),
    Metric("mean_nees_pose", "", "3", "mean pose NEES over (x, y, phi), 3 dof, samples "
           "with a truth heading"),
    Metric("nees_mean", "", "nees_dof", "`mean_nees_pose` when the truth has headings, "
           "else `mean_nees_pos`"),
    Metric("nees_dof", "", "", "3 or 2: which NEES `nees_mean` is"),
    Metric("mean_pos_std_m", "m", "", "mean over the poses of the filter's position std "
           "(sqrt of the larger eigenvalue of P_xy)"),
    Metric("mean_nis", "", "2", "mean over every matched landmark of its 2-dof NIS "
           "(update poses weighted by their landmarks)"),
    Metric("nis_per_dof", "", "1", "THE NIS per degree of freedom: `mean_nis / 2`, "
           "weighted by matched landmarks"),
    Metric("nis_per_dof_scan_weighted", "", "1", "mean over the corrected updates of "
           "`Pose.nis / 2`, each scan weighted alike (the demo's `nis_mean_per_dof`)"),
    Metric("poses", "", "", "poses in the track"),
    Metric("scans", "", "", "scans given to the localizer (the update poses when "
           "unknown)"),
    Metric("update_poses", "", "", "poses published after a scan's update"),
    Metric("corrected_updates", "", "", "update poses with at least one landmark matched"),
    Metric("landmark_updates", "", "", "landmarks matched, summed over the updates (one "
           "sequential EKF update each)"),
    Metric("matched_per_scan", "", "", "`landmark_updates / scans`"),
    Metric("matched_per_update", "", "", "`landmark_updates / corrected_updates`"),
    Metric("duration_s", "s", "", "last pose stamp minus first"),
    Metric("tracking_s", "s", "", "time in status tracking: each pose's status holds "
           "until the next pose"),
    Metric("dead_reckoning_s", "s", "", "time in status dead_reckoning, the same way"),
    Metric("lost_s", "s", "0", "time in status lost, the same way (seconds lost)"),
    Metric("relocalizing_s", "s", "", "time in status relocalizing (lost, searching the "
           "map for its pose or checking one found), the same way"),
    Metric("truly_lost", "", "", f"samples truly lost: position error > {LOST_ERROR_M} m "
           f"or > {LOST_SIGMAS:g} sigma (position NEES > {LOST_SIGMAS ** 2:g})"),
    Metric("lost_claimed", "", "", "samples whose status (the last pose's) is lost or "
           "relocalizing"),
    Metric("lost_precision", "share", "1", "truly lost among the claimed lost (1 when "
           "none is claimed)"),
    Metric("lost_recall", "share", "1", "claimed lost among the truly lost (1 when none "
           "is truly lost)"),
    Metric("rigid_rotation_deg", "deg", "", "rotation of the best-fit rigid alignment "
           "applied before scoring (0 without `rigid`)"),
    Metric("rigid_translation_m", "m", "", "length of its translation (0 without `rigid`)"),
    Metric("innovations", "", "", "recomputed range/bearing innovations (with "
           "observations and a map)"),
    Metric("innov_within_2sigma_range", "share", "0.954", "share of range innovations "
           "within 2 sqrt(S_rr)"),
    Metric("innov_within_2sigma_bearing", "share", "0.954", "the same on bearing"),
)
METRIC_NAMES = tuple(m.name for m in METRICS)

#: Per command, the ``--json`` keys that existed before this scorer and the metric
#: each stands for (same value, computed once). ``status_s`` of the eval is
#: :attr:`Score.status_reason_s`; of the demo, :attr:`Score.status_s`.
ALIASES: dict[str, dict[str, str]] = {
    "demo": {"peak_pos_m": "max_pos_m", "peak_heading_deg": "max_heading_deg",
             "within_2sigma": "within_2sigma_worst",
             "nis_mean_per_dof": "nis_per_dof_scan_weighted", "updates": "update_poses"},
    "eval": {"gps_fixes_scored": "truth_samples", "updates": "landmark_updates"},
    "report": {"mean_nis_per_dof": "nis_per_dof", "updates": "corrected_updates"},
    "hil": {"peak_pos_m": "max_pos_m", "peak_heading_deg": "max_heading_deg",
            "samples": "truth_samples", "updates": "update_poses",
            "matched_per_update": "matched_per_scan"},
}


@dataclass(frozen=True)
class Score:
    """The metrics of one run (see :data:`METRICS`; NaN where nothing was scored).

    Attributes:
        values: metric name -> value, every name of :data:`METRICS`.
        status_s: seconds per status (tracking, dead_reckoning, lost).
        status_reason_s: seconds per ``status:reason``.
        errors: the aligned errors behind the position / heading / NEES metrics (after
            the mask and the rigid alignment), for the figures.
        innov: the recomputed innovations, or None.
    """

    values: dict[str, float]
    status_s: dict[str, float]
    status_reason_s: dict[str, float]
    errors: Errors
    innov: Innovations | None = None

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def view(self, command: str, **extra: Any) -> ScoreView:
        """This score under ``command``'s names (:class:`ScoreView`)."""
        return ScoreView(self, command, extra)

    def to_json(self, command: str | None = None) -> dict[str, Any]:
        """JSON-ready dict: every metric (non-finite -> None), ``status_s``,
        ``status_reason_s`` and ``within_2sigma_axes``; with ``command``, also that
        command's legacy keys (:data:`ALIASES`)."""
        out: dict[str, Any] = {k: _clean(v) for k, v in self.values.items()}
        out["within_2sigma_axes"] = {a: _clean(self.values[f"within_2sigma_{a}"])
                                     for a in ("x", "y", "phi")}
        out["status_s"] = {k: round(v, 3) for k, v in self.status_s.items()}
        out["status_reason_s"] = {k: round(v, 3) for k, v in sorted(self.status_reason_s.items())}
        for legacy, name in ALIASES.get(command or "", {}).items():
            out[legacy] = out[name]
        if command == "eval":
            out["status_s"] = out["status_reason_s"]
        return out


class ScoreView:
    """A command's view of a score: its ``--json`` names (:data:`ALIASES`) as attributes.

    ``view.peak_pos_m`` is ``score.values["max_pos_m"]`` for the demo; ``extra`` holds
    figures that are not metrics of the run (e.g. the demo's ``latency_ms``).
    """

    def __init__(self, score: Score, command: str, extra: dict[str, Any] | None = None) -> None:
        self.score = score
        self.command = command
        self.extra = dict(extra or {})

    def __getattr__(self, name: str) -> Any:
        if name in ("score", "command", "extra"):
            raise AttributeError(name)
        if name in self.extra:
            return self.extra[name]
        if name == "within_2sigma_axes":
            return {a: self.score.values[f"within_2sigma_{a}"] for a in ("x", "y", "phi")}
        if name == "status_s":
            return self.score.status_reason_s if self.command == "eval" else self.score.status_s
        key = ALIASES.get(self.command, {}).get(name, name)
        if key not in self.score.values:
            raise AttributeError(f"no metric {name!r} (docs/scoring.md)")
        return self.score.values[key]

    def to_json(self) -> dict[str, Any]:
        """The command's JSON: every metric, its legacy keys and ``extra``."""
        out = self.score.to_json(self.command)
        out.update({k: _clean_any(v) for k, v in self.extra.items()})
        return out


def _clean_any(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _clean_any(x) for k, x in v.items()}
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _clean(v: float) -> float | None:
    return v if math.isfinite(v) else None


def _share(mask: np.ndarray) -> float:
    return float(mask.mean()) if mask.size else math.nan


def _rms(v: np.ndarray) -> float:
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v**2))) if v.size else math.nan


def _max(v: np.ndarray) -> float:
    v = v[np.isfinite(v)]
    return float(v.max()) if v.size else math.nan


def _mean(v: np.ndarray) -> float:
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else math.nan


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 else math.nan


def score(record: RunRecord, *, mask: np.ndarray | None = None, rigid: bool = False,
          moving_min_speed_mps: float = MOVING_MIN_SPEED_MPS,
          innovations_of: bool = True, truth_sigma: bool = False) -> Score:
    """Score a run: every metric of :data:`METRICS`.

    Args:
        record: the run.
        mask: (N,) bool over the truth samples to score (e.g. in-map stretches); None
            scores all. Status times and counts are over the whole run.
        rigid: apply the best-fit rigid alignment (rotation + translation, fitted on
            the scored samples) to the estimate first (non-RTK GPS truth).
        moving_min_speed_mps: truth speed of "while moving" for the heading.
        innovations_of: recompute the innovations when the record has observations
            and a map.
        truth_sigma: add the truth's own variance (``Truth.sigma_m``, on x and y) to the
            estimate's covariance before the 2-sigma shares and the NEES: the honest
            consistency test against a reference that is itself metres off (non-RTK GPS).
    """
    track, truth = record.track, record.truth
    v: dict[str, float] = {}
    errors = align(track, truth)
    keep = np.ones(len(errors), dtype=bool)
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != (len(truth),):
            raise ValueError(f"mask must have one entry per truth sample ({len(truth)}), "
                             f"got shape {m.shape}")
        keep = m[errors.index]
    moving = moving_mask(truth, moving_min_speed_mps)[errors.index]
    errors = errors.select(keep)
    moving = moving[keep]
    fit = RigidFit(0.0, np.zeros(2))
    if rigid and len(errors):
        est = errors.err.copy()
        est[:, :2] += truth.xy_m[errors.index]
        fit = rigid_fit(est[:, :2], truth.xy_m[errors.index])
        est[:, 2] = truth.phi_rad[errors.index] + errors.err[:, 2]
        est_t, cov_t = fit.apply(np.nan_to_num(est), errors.cov)
        errors = _errors(errors.stamp_ns, errors.index, est_t, cov_t, truth, errors.status)
    if truth_sigma and len(errors):
        est = errors.err.copy()
        est[:, :2] += truth.xy_m[errors.index]
        est[:, 2] += truth.phi_rad[errors.index]
        cov = errors.cov.copy()
        s2 = np.square(np.nan_to_num(truth.sigma_m[errors.index]))
        cov[:, 0, 0] += s2
        cov[:, 1, 1] += s2
        errors = _errors(errors.stamp_ns, errors.index, est, cov, truth, errors.status)
    e = errors.err
    pos = np.hypot(e[:, 0], e[:, 1])
    hdg = np.degrees(np.abs(e[:, 2]))
    has_phi = np.isfinite(e[:, 2])
    v["truth_samples"] = float(len(errors))
    v["headings_scored"] = float(has_phi.sum())
    v["rms_pos_m"] = _rms(pos)
    v["p95_pos_m"] = float(np.percentile(pos, 95)) if pos.size else math.nan
    v["max_pos_m"] = _max(pos)
    v["rms_heading_deg"] = math.degrees(_rms(e[:, 2]))
    v["max_heading_deg"] = _max(hdg)
    v["max_heading_moving_deg"] = _max(hdg[moving])
    v["rms_heading_moving_deg"] = math.degrees(_rms(e[moving, 2]))
    inside = np.abs(e) <= 2.0 * errors.sigma
    for i, axis in enumerate(("x", "y", "phi")):
        ok = np.isfinite(e[:, i])
        v[f"within_2sigma_{axis}"] = _share(inside[ok, i])
    v["within_2sigma_xy"] = _share(inside[:, 0] & inside[:, 1])
    shares = [v[f"within_2sigma_{a}"] for a in ("x", "y", "phi")]
    finite = [s for s in shares if math.isfinite(s)]
    v["within_2sigma_worst"] = min(finite) if finite else math.nan
    n_pos = int(np.isfinite(errors.nees_pos).sum())
    v["mean_nees_pos"] = _mean(errors.nees_pos)
    v["nees_pos_band_lo"], v["nees_pos_band_hi"] = nees_band(2, n_pos)
    v["mean_nees_pose"] = _mean(errors.nees_pose)
    pose_nees = math.isfinite(v["mean_nees_pose"])
    v["nees_mean"] = v["mean_nees_pose"] if pose_nees else v["mean_nees_pos"]
    v["nees_dof"] = 3.0 if pose_nees else 2.0
    if len(track):
        big = np.linalg.eigvalsh(track.cov[:, :2, :2])[:, -1]
        v["mean_pos_std_m"] = float(np.mean(np.sqrt(np.clip(big, 0.0, None))))
    else:
        v["mean_pos_std_m"] = math.nan
    upd = track.updated
    corrected = upd & np.isfinite(track.nis) & (track.matched > 0)
    matched = track.matched[corrected].astype(np.float64)
    landmark_updates = float(track.matched[upd].sum())
    v["mean_nis"] = (float(np.sum(track.nis[corrected] * matched) / np.sum(matched))
                     if corrected.any() else math.nan)
    v["nis_per_dof"] = v["mean_nis"] / 2.0
    v["nis_per_dof_scan_weighted"] = (float(np.mean(track.nis[corrected]) / 2.0)
                                      if corrected.any() else math.nan)
    v["poses"] = float(len(track))
    v["update_poses"] = float(upd.sum())
    v["scans"] = float(record.scans if record.scans >= 0 else upd.sum())
    v["corrected_updates"] = float(corrected.sum())
    v["landmark_updates"] = landmark_updates
    v["matched_per_scan"] = _ratio(landmark_updates, v["scans"])
    v["matched_per_update"] = _ratio(landmark_updates, v["corrected_updates"])
    status_s, reason_s = _status_times(track)
    v["duration_s"] = (float(track.stamp_ns[-1] - track.stamp_ns[0]) / NS_PER_S
                       if len(track) > 1 else 0.0)
    for s in STATUSES:
        v[f"{s}_s"] = status_s[s]
    truly = (pos > LOST_ERROR_M) | (errors.nees_pos > LOST_SIGMAS**2)
    claimed = np.isin(errors.status, LOST_STATUSES)
    tp = float(np.sum(truly & claimed))
    v["truly_lost"] = float(truly.sum())
    v["lost_claimed"] = float(claimed.sum())
    v["lost_precision"] = tp / v["lost_claimed"] if v["lost_claimed"] else 1.0
    v["lost_recall"] = tp / v["truly_lost"] if v["truly_lost"] else 1.0
    v["rigid_rotation_deg"] = math.degrees(fit.theta_rad)
    v["rigid_translation_m"] = float(np.hypot(*fit.t_m))
    innov = None
    if innovations_of and record.observations is not None and len(record.map_xy_m):
        innov = innovations(track, record.observations, record.map_xy_m, record.map_cov)
    v["innovations"] = float(len(innov)) if innov is not None else 0.0
    ii = innov if innov is not None else Innovations.empty()
    v["innov_within_2sigma_range"] = _share(np.abs(ii.innov[:, 0]) <= 2.0 * ii.std[:, 0])
    v["innov_within_2sigma_bearing"] = _share(np.abs(ii.innov[:, 1]) <= 2.0 * ii.std[:, 1])
    values = {name: float(v[name]) for name in METRIC_NAMES}
    return Score(values, status_s, reason_s, errors, innov)


def _status_times(track: Track) -> tuple[dict[str, float], dict[str, float]]:
    """Seconds per status and per ``status:reason``: each pose's status holds until the
    next pose (the last one for no time)."""
    by_status = dict.fromkeys(STATUSES, 0.0)
    by_reason: dict[str, float] = {}
    if len(track) < 2:
        return by_status, by_reason
    dt = np.diff(track.stamp_ns.astype(np.float64), append=float(track.stamp_ns[-1])) / NS_PER_S
    for s in np.unique(track.status):
        by_status[str(s)] = float(dt[track.status == s].sum())
    keys = np.char.add(np.char.add(track.status.astype(str), ":"), track.reason.astype(str))
    for k in np.unique(keys):
        by_reason[str(k)] = float(dt[keys == k].sum())
    return by_status, by_reason


def latency_percentiles_ms(latency_ns: np.ndarray) -> dict[str, float]:
    """``{"p50", "p99", "max", "n"}`` of the non-negative latencies (ns in, ms out)."""
    lat = np.asarray(latency_ns, dtype=np.float64)
    lat = lat[lat >= 0] / 1e6
    if lat.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan, "n": 0}
    return {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
            "max": float(lat.max()), "n": int(lat.size)}


# --------------------------------------------------------------------------- text


def format_markdown(s: Score, names: Sequence[str] = METRIC_NAMES) -> str:
    """The metrics as a Markdown table (name | value | unit)."""
    units = {m.name: m.unit for m in METRICS}
    lines = ["| metric | value | unit |", "| --- | ---: | --- |"]
    for name in names:
        value = s.values[name]
        unit = units.get(name, "")
        text = "nan" if not math.isfinite(value) else (
            f"{int(value)}" if unit in ("", "s") and value == int(value) and abs(value) < 1e12
            and not name.startswith(("mean", "nees", "nis")) else f"{value:.4g}")
        lines.append(f"| {name} | {text} | {unit} |")
    return "\n".join(lines) + "\n"


def format_summary(s: Score, title: str, latency_ms: dict[str, float] | None = None) -> str:
    """The end-of-run table of the demo (one metric per line)."""
    v = s.values

    def f(x: float, fmt: str) -> str:
        return format(x, fmt) if math.isfinite(x) else "n/a"

    rows = [
        ("peak position error", f"{f(v['max_pos_m'] * 100, '.1f')} cm"),
        ("RMS position error", f"{f(v['rms_pos_m'] * 100, '.1f')} cm"),
        ("peak heading error", f"{f(v['max_heading_deg'], '.2f')} deg"),
        ("RMS heading error", f"{f(v['rms_heading_deg'], '.2f')} deg"),
        ("within 2 sigma (worst axis)", f"{f(v['within_2sigma_worst'] * 100, '.1f')} %  ("
         + ", ".join(f"{a} {f(v[f'within_2sigma_{a}'] * 100, '.1f')}" for a in ("x", "y", "phi"))
         + ")"),
        (f"mean NEES ({int(v['nees_dof'])} dof, ideal {int(v['nees_dof'])})",
         f(v["nees_mean"], ".2f")),
        ("mean NIS per dof (ideal 1)", f(v["nis_per_dof"], ".2f")),
        ("landmarks matched per scan", f(v["matched_per_scan"], ".2f")),
    ]
    if latency_ms is not None:
        rows += [("latency scan->pose p50", f"{f(latency_ms['p50'], '.2f')} ms"),
                 ("latency scan->pose p99", f"{f(latency_ms['p99'], '.2f')} ms")]
    rows += [
        ("truth samples / updates / scans",
         f"{int(v['truth_samples'])} / {int(v['update_poses'])} / {int(v['scans'])}"),
        ("time per status", ", ".join(f"{k} {x:.1f} s" for k, x in s.status_s.items())),
    ]
    width = max(len(r[0]) for r in rows)
    line = "-" * (width + 32)
    return "\n".join([title, line, *[f"{k:<{width}}  {x}" for k, x in rows], line])


def metrics_markdown() -> str:
    """The generated part of docs/scoring.md: the metrics and the legacy keys."""
    out = ["| metric | unit | ideal | definition |", "| --- | --- | --- | --- |"]
    out += [f"| `{m.name}` | {m.unit} | {m.ideal} | {m.definition} |" for m in METRICS]
    out += ["", "| command | `--json` key | is the metric |", "| --- | --- | --- |"]
    for cmd, table in ALIASES.items():
        out += [f"| {cmd} | `{k}` | `{name}` |" for k, name in table.items() if k != name]
    out += ["| eval | `status_s` | `status_reason_s` (seconds per status:reason) |",
            "| demo | `status_s` | seconds per status |"]
    return "\n".join(out) + "\n"


if __name__ == "__main__":  # regenerate the table of docs/scoring.md
    import sys

    sys.stdout.write(metrics_markdown())
