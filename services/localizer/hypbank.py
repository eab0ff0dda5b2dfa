"""A bank of pose hypotheses tracked scan by scan, with a sequential likelihood-ratio
test between them (pure: no I/O, no clock).

The windowed vote of :mod:`services.localizer.relocalize` judges one window of
sightings at a time, with a fixed fit tolerance: the odometry's drift over the window
blurs the right place's fit, and evidence seen in one search is judged again in the
next. The bank instead keeps every candidate place the vote proposes alive and updates
each, with every scan, through its own small EKF (the pose of the laser point, 3
states):

- **predict** with the odometry increment since the last scan, the covariance grown
  by the motion's drift (``drift_pos_m_per_sqrt_m``, ``drift_heading_deg_per_sqrt_m``:
  a random walk per metre driven), so a hypothesis follows the odometry's drift
  instead of being blurred by it;
- **gate** each observation against its nearest map landmark (chi-square, 2 dof) and
  update on the gated ones;
- **score** the scan: a gated observation adds ``-0.5 (NIS + log det(S / s0^2))``, any
  other ``-0.5 gate`` (clutter: a landmark not in the map, or another place's), so two
  hypotheses are compared on the same observations and a hypothesis that explains an
  observation better gains on one that does not.

A hypothesis is accepted when its log-likelihood exceeds the log-sum-exp of every
other live one, and of the clutter-only hypothesis (nothing it saw since it was
proposed is in the map), by ``llr_bound`` (a sequential probability-ratio test: the bound is the
log of the odds it demands), with support of its own (matched observations, distinct
landmarks, driving since it was proposed). A candidate proposed later starts at the
best log-likelihood of the bank (benefit of the doubt: a new rival delays acceptance,
it never hastens it); a pruned one is remembered and not proposed again.

Units: metres, radians. Poses are ``[x_m, y_m, phi_rad]`` of the laser point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from protocol.pose2d import polar_to_world, relative, to_world, wrap_angle

#: Chi-square quantile, 2 dof, 0.99: an observation farther from its landmark is clutter.
GATE_2DOF = 9.21


@dataclass(frozen=True)
class BankParams:
    """What the bank needs from :class:`~services.localizer.relocalize.RelocParams`
    (units in the names). The fields without a default come from RelocParams' ``bank_*``
    keys, whose declarations hold the defaults (one place, no second set here)."""

    capacity: int
    obs_std_m: float
    ref_std_m: float
    drift_pos_m_per_sqrt_m: float
    drift_heading_rad_per_sqrt_m: float
    llr_bound: float
    prune_llr: float
    min_matched: int
    min_landmarks: int
    min_travel_m: float
    same_m: float
    same_rad: float
    forget_pruned_m: float = 10.0
    sighting_cap: int = 3
    cell_m: float = 1.0


@dataclass
class Member:
    """One live hypothesis: its world pose of the laser point now and covariance, its
    log-likelihood, and its support since it was proposed."""

    pose: np.ndarray
    cov: np.ndarray
    loglik: float
    odo: np.ndarray
    null: float = 0.0
    matched: int = 0
    judged: int = 0
    travel_m: float = 0.0
    landmarks: set[int] = field(default_factory=set)
    seen: dict[tuple[int, int, int], int] = field(default_factory=dict)

    def transform(self) -> tuple[float, np.ndarray]:
        """``(theta, t)`` of the odometry frame -> world transform it implies now."""
        theta = wrap_angle(float(self.pose[2] - self.odo[2]))
        c, s = math.cos(theta), math.sin(theta)
        t = self.pose[:2] - np.array([c * self.odo[0] - s * self.odo[1],
                                      s * self.odo[0] + c * self.odo[1]])
        return theta, t


class HypothesisBank:
    """Candidate poses updated with every scan and tested sequentially (see the module
    docstring). :meth:`propose` adds a candidate, :meth:`step` advances every member by
    one scan, :meth:`winner` names an accepted one (or None)."""

    def __init__(self, xy_map: np.ndarray, tree: cKDTree, params: BankParams) -> None:
        self.xy = xy_map
        self.tree = tree
        self.p = params
        self.members: list[Member] = []
        # transforms odo -> world of pruned places, with the odometer when pruned
        self._pruned: list[tuple[float, np.ndarray, float]] = []
        self._odometer_m = 0.0
        self._last_odo: np.ndarray | None = None

    def clear(self) -> None:
        self.members.clear()
        self._pruned.clear()
        self._last_odo = None

    # ------------------------------------------------------------------ proposals
    def _same(self, a: np.ndarray, b: np.ndarray) -> bool:
        return bool(math.hypot(a[0] - b[0], a[1] - b[1]) <= self.p.same_m
                    and abs(wrap_angle(float(a[2] - b[2]))) <= self.p.same_rad)

    def propose(self, pose: np.ndarray, cov: np.ndarray, pose_odo: np.ndarray) -> bool:
        """Add the candidate world pose ``pose`` (3,) with ``cov`` (3, 3) at the
        odometry pose ``pose_odo``; False when it is a member's place already, or a
        pruned one's, or the bank is full of better ones."""
        if self.tracks(pose, pose_odo):
            return False
        start = max((m.loglik for m in self.members), default=0.0)
        if len(self.members) >= self.p.capacity:
            return False
        self.members.append(Member(np.asarray(pose, float).copy(), np.asarray(cov, float).copy(),
                                   start, np.asarray(pose_odo, float).copy(), null=start))
        return True

    def tracks(self, pose: np.ndarray, pose_odo: np.ndarray) -> bool:
        """True when ``pose`` is a member's place, or a pruned one's (judged already)."""
        if any(self._same(m.pose, pose) for m in self.members):
            return True
        for theta, t, _ in self._pruned:
            xy = to_world((float(t[0]), float(t[1]), theta), pose_odo[:2].reshape(1, 2))[0]
            if self._same(np.array([xy[0], xy[1], pose_odo[2] + theta]), pose):
                return True
        return False

    # ------------------------------------------------------------------ scans
    def step(self, pose_odo: np.ndarray, z: np.ndarray) -> None:
        """Advance every member to the odometry pose ``pose_odo`` (3,) and update it
        with the scan's (M, 2) ``[range_m, bearing_rad]`` observations."""
        if self._last_odo is not None:
            self._odometer_m += math.hypot(pose_odo[0] - self._last_odo[0],
                                           pose_odo[1] - self._last_odo[1])
        self._last_odo = np.asarray(pose_odo, float).copy()
        # a pruned place may be proposed again after forget_m of driving (the place
        # proposed first may have been the right one with a poor start)
        self._pruned = [q for q in self._pruned
                        if self._odometer_m - q[2] <= self.p.forget_pruned_m]
        for m in self.members:
            self._predict(m, pose_odo)
            if len(z):
                self._update(m, z)
        self._prune()

    def _predict(self, m: Member, pose_odo: np.ndarray) -> None:
        d = relative(m.odo, pose_odo)
        ds = math.hypot(d[0], d[1])
        c, s = math.cos(m.pose[2]), math.sin(m.pose[2])
        x = m.pose[0] + c * d[0] - s * d[1]
        y = m.pose[1] + s * d[0] + c * d[1]
        F = np.array([[1.0, 0.0, -s * d[0] - c * d[1]], [0.0, 1.0, c * d[0] - s * d[1]],
                      [0.0, 0.0, 1.0]])
        q_pos = self.p.drift_pos_m_per_sqrt_m**2 * ds
        q_phi = self.p.drift_heading_rad_per_sqrt_m**2 * ds
        m.cov = F @ m.cov @ F.T + np.diag([q_pos, q_pos, q_phi])
        m.pose = np.array([x, y, wrap_angle(float(m.pose[2] + d[2]))])
        m.odo = np.asarray(pose_odo, float).copy()
        m.travel_m += ds

    def _update(self, m: Member, z: np.ndarray) -> None:
        p = self.p
        pts = polar_to_world(m.pose, z[:, 0], z[:, 1])
        sig_pos = math.sqrt(max(float(np.max(np.linalg.eigvalsh(m.cov[:2, :2]))), 0.0))
        reach = 3.0 * (sig_pos + math.sqrt(max(m.cov[2, 2], 0.0)) * float(np.max(z[:, 0])))
        radius = 3.0 * p.obs_std_m + reach
        dist, nn = self.tree.query(pts, distance_upper_bound=radius)
        r0 = p.obs_std_m**2
        ref = p.ref_std_m**2
        rows_h: list[np.ndarray] = []
        rows_v: list[np.ndarray] = []
        used: set[int] = set()
        for k in np.argsort(dist):
            m.judged += 1
            j = int(nn[k])
            nis = math.inf
            H = v = None
            if np.isfinite(dist[k]) and j not in used:
                v = self.xy[j] - pts[k]
                H = np.array([[1.0, 0.0, -(pts[k, 1] - m.pose[1])],
                              [0.0, 1.0, pts[k, 0] - m.pose[0]]])
                S = H @ m.cov @ H.T + r0 * np.eye(2)
                nis = float(v @ np.linalg.solve(S, v))
            matched = nis <= GATE_2DOF
            # evidence per landmark, not per scan: the same landmark seen again in the
            # next scans is not independent evidence (sighting_cap per landmark; an
            # unexplained one is keyed by its world cell under this hypothesis)
            key = (-1, j, 0) if matched else (
                1, int(math.floor(pts[k, 0] / p.cell_m)), int(math.floor(pts[k, 1] / p.cell_m)))
            n_seen = m.seen.get(key, 0)
            m.seen[key] = n_seen + 1
            counts = n_seen < p.sighting_cap
            if counts:
                m.null -= 0.5 * GATE_2DOF
            if not matched:
                if counts:
                    m.loglik -= 0.5 * GATE_2DOF
                continue
            assert H is not None and v is not None
            if counts:
                sign, logdet = np.linalg.slogdet(S / ref)
                m.loglik -= 0.5 * (nis + (logdet if sign > 0 else 0.0))
            m.matched += 1
            m.landmarks.add(j)
            used.add(j)
            rows_h.append(H)
            rows_v.append(v)
        if not rows_h:
            return
        Hs = np.vstack(rows_h)
        vs = np.concatenate(rows_v)
        S = Hs @ m.cov @ Hs.T + r0 * np.eye(len(vs))
        K = np.linalg.solve(S, Hs @ m.cov).T
        dx = K @ vs
        m.pose = np.array([m.pose[0] + dx[0], m.pose[1] + dx[1], wrap_angle(float(m.pose[2] + dx[2]))])
        ikh = np.eye(3) - K @ Hs
        m.cov = ikh @ m.cov @ ikh.T + K @ (r0 * np.eye(len(vs))) @ K.T

    def _prune(self) -> None:
        if not self.members:
            return
        top = max(m.loglik for m in self.members)
        keep = []
        for m in self.members:
            if m.loglik < top - self.p.prune_llr:
                self._pruned.append((*m.transform(), self._odometer_m))
            else:
                keep.append(m)
        self.members = keep

    # ------------------------------------------------------------------ test
    def llr(self, m: Member) -> float:
        """log L(m) - log sum of L(every other member), or of the clutter-only
        hypothesis (every observation since ``m`` was proposed unexplained) when that
        is larger or ``m`` is alone."""
        others = [o.loglik for o in self.members if o is not m] + [m.null]
        top = max(others)
        return m.loglik - (top + math.log(sum(math.exp(o - top) for o in others)))

    def leader(self) -> Member | None:
        return max(self.members, key=lambda m: m.loglik) if self.members else None

    def supported(self, m: Member) -> bool:
        p = self.p
        return (m.matched >= p.min_matched and len(m.landmarks) >= p.min_landmarks
                and m.travel_m >= p.min_travel_m)
