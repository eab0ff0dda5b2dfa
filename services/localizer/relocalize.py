"""Global relocalization from the landmark constellation (pure: no I/O, no clock).

When the localizer has no pose it trusts (a start without a checkpoint, a checkpoint
too old, or ``lost``), :class:`Relocalizer` finds the pose from what the laser sees
against the whole map, with no set-pose and no GPS:

1. **Local constellation.** Each scan's observations are placed in the odometry frame
   (the localizer's dead-reckoned pose, which drifts slowly) and kept for
   ``window_s``; sightings closer than ``cluster_radius_m`` are one local landmark.
2. **Hypotheses (geometric hashing over pairs).** Every pair of local landmarks
   between ``min_pair_m`` and ``max_pair_m`` apart is looked up in a table of the
   map's landmark pairs sorted by distance (within ``pair_tolerance_m``); each match,
   in both orientations, is a rigid transform odometry frame -> world. Transforms vote
   in bins of ``vote_bin_m`` x ``vote_bin_deg``; the correct one collects the votes of
   every consistent pair.
3. **Scoring.** The best-voted bins are refined (one-to-one nearest map landmark within
   ``inlier_radius_m``, then a weighted least-squares rigid fit on the inliers, twice)
   and ranked by the local landmarks they explain *counted by fit*: each inlier counts
   ``exp(-d^2 / 2 score_std_m^2)``. The right place fits its landmarks to 0.02-0.2 m;
   a wrong one that explains as many within ``inlier_radius_m`` does so at 0.25-0.4 m
   (measured on ACFR and the simulated lots), so counted by fit it falls behind.
4. **Verification against aliasing** (rows of similar cars repeat the constellation):
   a hypothesis is offered only when (a) it explains at least ``min_inliers`` local
   landmarks and ``min_inlier_fraction`` of the sightings, (b) the best *different*
   hypothesis (more than ``distinct_m`` / ``distinct_deg`` apart at the current pose)
   explains at least ``margin_inliers`` fewer local landmarks (counted by fit), (c) the same hypothesis won ``confirm_scans``
   consecutive searches (the transform agrees within ``agree_m`` / ``agree_deg``) and
   (d) its evidence spans at least ``min_travel_m`` of driving (observations from
   different places, all explained by one rigid transform: motion consistency).
5. **Local refit.** The offered pose comes from a last fit of every sighting in the
   window to its map landmark, weighted by ``exp(-travel / refit_decay_m)`` (travel
   from the sighting's scan to now), so the odometry's drift over the window does not
   bias the pose at the current scan.

The localizer then checks the offered pose with its EKF gate over several scans
(:class:`services.localizer.core.Localizer`) before it reports ``tracking``.

**Prior.** When the pose is still known roughly (a restart bridged over a gap too
long to trust, a trusted pose whose covariance grew past ``prior_search_std_m`` after
an odometry gap so that the EKF gate holds neighbouring landmarks at once) the
localizer passes its pose and covariance: hypotheses outside it (chi-square, 3 dof,
0.999), rivals included, are left out for the first ``prior_travel_m`` of the search.

Units: metres, radians, nanoseconds. Poses are ``[x_m, y_m, phi_rad]`` of the laser point.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from protocol.pose2d import polar_to_world, to_world, wrap_angle, wrap_angles
from services.localizer.hypbank import BankParams, HypothesisBank, Member
from services.localizer.mapview import MapView
from services.runtime.params import param

NS_PER_S = 1_000_000_000
#: Chi-square quantile (3 dof, 0.999): a hypothesis farther from the prior is outside it.
PRIOR_GATE = 16.27


@dataclass(frozen=True)
class RelocParams:
    """Parameters of the global search (units in the names; keys ``reloc_*`` of
    ``natnav localizer``). The verification ones (``verify_*``) are applied by the
    localizer's EKF to an offered pose before it reports ``tracking``."""

    window_s: float = param(8.0, "s", "observations older than this are forgotten by the "
                            "search (odometry drifts)", gt=0.0)
    cluster_radius_m: float = param(0.6, "m", "sightings closer than this (odometry frame) "
                                    "are one local landmark", gt=0.0)
    min_sightings: int = param(2, "sightings", "a local landmark needs this many sightings "
                               "to count", ge=1)
    sighting_cap: int = param(3, "sightings", "a local landmark weighs at most this many "
                              "sightings in the scores (a standing vehicle sees the same few "
                              "landmarks in every scan: that is not more evidence)", ge=1)
    max_local_landmarks: int = param(14, "landmarks", "pairs are formed among this many "
                                     "best-seen local landmarks", ge=3)
    max_scored_landmarks: int = param(40, "landmarks", "hypotheses are scored on this many "
                                      "best-seen local landmarks", ge=3)
    min_pair_m: float = param(1.5, "m", "shortest pair of landmarks used for hypotheses",
                              ge=0.0)
    max_pair_m: float = param(40.0, "m", "longest pair of landmarks used for hypotheses",
                              gt=0.0)
    pair_tolerance_m: float = param(0.3, "m", "a map pair matches a local pair within this "
                                    "length difference", gt=0.0)
    vote_bin_m: float = param(1.0, "m", "translation bin of the transform vote", gt=0.0)
    vote_bin_deg: float = param(3.0, "deg", "rotation bin of the transform vote", gt=0.0)
    max_hypotheses: int = param(200, "hypotheses", "best-voted bins refined and scored per "
                                "search (bounds the work of one search)", ge=1)
    inlier_radius_m: float = param(0.6, "m", "a local landmark is explained by a map "
                                   "landmark within this distance under a hypothesis", gt=0.0)
    min_inliers: int = param(5, "landmarks", "local landmarks a hypothesis must explain",
                             ge=3)
    min_inlier_fraction: float = param(0.6, "share", "share of the window's sightings a "
                                       "hypothesis must explain", ge=0.0, le=1.0)
    margin_inliers: float = param(
        1.5, "landmarks", "the best hypothesis must explain this many more local landmarks than "
        "the best one at a different place (an absolute count: along a row of identical cars "
        "the share stays near 1, only the landmarks one place explains tell them apart), "
        "counted by fit (score_std_m)", gt=0.0)
    score_std_m: float = param(
        0.2, "m", "a local landmark counts exp(-d^2 / 2 s^2) of one landmark in the ranking and "
        "the margin, d its distance to the map landmark under the hypothesis (0 = every inlier "
        "counts 1): the right place fits with an RMS of 0.02-0.2 m (ACFR and the simulated "
        "lots), a wrong one that explains as many landmarks within inlier_radius_m only by "
        "stretching it, 0.25-0.4 m", ge=0.0)
    distinct_m: float = param(1.5, "m", "hypotheses farther apart than this at the current "
                              "pose are different places", gt=0.0)
    distinct_deg: float = param(8.0, "deg", "... or whose headings differ more than this",
                                gt=0.0)
    confirm_scans: int = param(2, "searches", "consecutive searches the same hypothesis must "
                               "win, each at least confirm_travel_m from the last", ge=1)
    confirm_travel_m: float = param(0.5, "m", "driving between two wins that count (a "
                                    "standing vehicle sees the same evidence again)", ge=0.0)
    agree_m: float = param(0.6, "m", "two searches found the same hypothesis when the pose "
                           "under both differs less than this ...", gt=0.0)
    agree_deg: float = param(4.0, "deg", "... and the heading less than this", gt=0.0)
    min_travel_m: float = param(2.0, "m", "the winning evidence must span this much driving "
                                "(one rigid transform explaining sightings from different "
                                "places)", ge=0.0)
    search_period_s: float = param(0.15, "s", "at most one search per this much scan time",
                                   ge=0.0)
    refit_decay_m: float = param(6.0, "m", "travel over which a sighting's weight in the "
                                 "final fit falls by e (odometry drift over the window)",
                                 gt=0.0)
    verify_scans: int = param(3, "scans", "scans with observations over which the EKF gate "
                              "checks an offered pose before tracking", ge=1)
    verify_min_matched: int = param(4, "landmarks", "matches (EKF gate) the offered pose needs "
                                    "over those scans", ge=1)
    verify_match_ratio: float = param(0.5, "share", "share of the judged observations the "
                                      "offered pose must match over those scans", ge=0.0,
                                      le=1.0)
    verify_travel_m: float = param(1.5, "m", "the check lasts at least this much driving (a "
                                   "standing vehicle matches the same landmarks again)",
                                   ge=0.0)
    prior_travel_m: float = param(
        30.0, "m", "a search given a prior (a pose still known roughly: a restart bridged over "
        "its gap, a covariance grown past lost_pos_std_m) keeps to hypotheses inside it "
        "(chi-square, 3 dof, 0.999) for this much driving, then searches the whole map",
        ge=0.0)
    prior_search_std_m: float = param(
        0.5, "m", "a trusted pose this uncertain (position std) is searched for too, near "
        "itself (prior_travel_m): after an odometry gap or a restart the EKF gate holds "
        "neighbouring corners at once and matches nothing", gt=0.0)
    bank: bool = param(False, "", "also keep every candidate place of the search alive and "
                       "update it with each scan (services/localizer/hypbank.py): a place "
                       "is offered once its likelihood beats all others' by bank_llr_bound "
                       "(off: measured faster on ACFR but not safe in symmetric lots, see "
                       "docs/localizer.md)")
    bank_capacity: int = param(16, "hypotheses", "places the bank tracks at once; when the "
                               "search finds more of comparable fit, none is accepted", ge=1)
    bank_propose_delta: float = param(
        1.5, "landmarks", "a search proposes to the bank every place whose fit (counted as "
        "score_std_m) is within this of the best one's", ge=0.0)
    bank_propose_min_inliers: int = param(3, "landmarks", "local landmarks a place must "
                                          "explain to be proposed", ge=2)
    bank_obs_std_m: float = param(0.3, "m", "std of an observed landmark about its map "
                                  "landmark (extraction and map error), each axis", gt=0.0)
    bank_drift_pos_m_per_sqrt_m: float = param(
        0.04, "m/sqrt(m)", "odometry drift of a tracked place, position random walk per "
        "metre driven", ge=0.0)
    bank_drift_heading_deg_per_sqrt_m: float = param(
        0.4, "deg/sqrt(m)", "... and heading random walk per metre driven", ge=0.0)
    bank_llr_bound: float = param(
        12.0, "log", "a place is offered when its log-likelihood beats the log-sum of every "
        "other tracked place's, and of 'nothing seen is in the map', by this", gt=0.0)
    bank_prune_llr: float = param(20.0, "log", "a place this far behind the best is dropped "
                                  "and not proposed again", gt=0.0)
    bank_min_matched: int = param(8, "observations", "gated observations a place needs "
                                  "before it is offered", ge=1)
    bank_min_landmarks: int = param(3, "landmarks", "distinct map landmarks among them",
                                    ge=2)
    bank_min_travel_m: float = param(1.0, "m", "driving since the place was proposed before "
                                     "it is offered (sightings from different places)",
                                     ge=0.0)
    fix_std_floor_m: float = param(0.15, "m", "floor of the offered pose's position std",
                                   ge=0.0)
    fix_std_floor_deg: float = param(1.5, "deg", "floor of the offered pose's heading std",
                                     ge=0.0)


@dataclass(frozen=True)
class Hypothesis:
    """A rigid transform odometry frame -> world and what it explains.

    Attributes:
        theta_rad, t_m: rotation and (2,) translation: ``world = R(theta) odo + t``.
        inliers: local landmarks explained; sightings: sightings they hold.
        fraction: share of the window's sightings explained.
        rms_m: RMS distance of the inliers to their map landmarks.
        cond_m2: (2, 2) scatter of the inlier positions about their mean (m^2).
        score: the inliers counted by fit (``RelocParams.score_std_m``; = inliers
            without it).
    """

    theta_rad: float
    t_m: np.ndarray
    inliers: int
    sightings: int
    fraction: float
    rms_m: float
    cond_m2: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))
    score: float = math.nan

    @property
    def fit_count(self) -> float:
        """The inliers counted by fit (``score``), or their number when not scored."""
        return float(self.inliers) if math.isnan(self.score) else self.score

    def apply(self, pose_odo: np.ndarray) -> np.ndarray:
        """(3,) world pose of an odometry-frame pose."""
        xy = to_world((float(self.t_m[0]), float(self.t_m[1]), self.theta_rad),
                      np.asarray(pose_odo[:2], dtype=float).reshape(1, 2))[0]
        return np.array([xy[0], xy[1], wrap_angle(float(pose_odo[2]) + self.theta_rad)])


@dataclass(frozen=True)
class Fix:
    """A verified global pose: ``pose`` (3,) world, ``cov`` (3, 3), at ``stamp_ns``,
    with the hypothesis behind it and the runner-up's sightings (0 when none)."""

    stamp_ns: int
    pose: np.ndarray
    cov: np.ndarray
    hypothesis: Hypothesis
    second_sightings: int


@dataclass
class SearchStats:
    """Counters of the search (published with the localizer's health)."""

    searches: int = 0
    hypotheses: int = 0
    offered: int = 0
    rejected_margin: int = 0
    rejected_support: int = 0
    restarts: int = 0
    outside_prior: int = 0
    bank_offered: int = 0


class PairTable:
    """The map's landmark pairs sorted by length (the geometric hash of the map)."""

    def __init__(self, view: MapView, max_pair_m: float, min_pair_m: float) -> None:
        self.xy = np.asarray(view.xy_m, dtype=float).reshape(-1, 2)
        self.tree = cKDTree(self.xy) if len(self.xy) else None
        if self.tree is not None and len(self.xy) > 1:
            pairs = self.tree.query_pairs(max_pair_m, output_type="ndarray")
        else:
            pairs = np.zeros((0, 2), dtype=np.int64)
        d = np.hypot(*(self.xy[pairs[:, 1]] - self.xy[pairs[:, 0]]).T) if len(pairs) else np.zeros(0)
        keep = d >= min_pair_m - 1.0
        order = np.argsort(d[keep], kind="stable")
        self.i = pairs[keep, 0][order]
        self.j = pairs[keep, 1][order]
        self.d = d[keep][order]

    def __len__(self) -> int:
        return len(self.d)

    def matching(self, length_m: float, tol_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Indices ``(i, j)`` of map pairs with ``|d - length_m| <= tol_m``."""
        lo = int(np.searchsorted(self.d, length_m - tol_m, side="left"))
        hi = int(np.searchsorted(self.d, length_m + tol_m, side="right"))
        return self.i[lo:hi], self.j[lo:hi]


def rigid_fit(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> tuple[float, np.ndarray]:
    """Weighted least-squares rigid transform (2D Kabsch): ``dst ~ R(theta) src + t``.

    Args:
        src, dst: (K, 2) corresponding points; w: (K,) weights > 0.

    Returns:
        ``(theta_rad, t (2,))``.
    """
    ws = w / w.sum()
    ms = ws @ src
    md = ws @ dst
    a = src - ms
    b = dst - md
    sxx = float(np.sum(ws * (a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])))
    sxy = float(np.sum(ws * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])))
    theta = math.atan2(sxy, sxx)
    c, s = math.cos(theta), math.sin(theta)
    t = md - np.array([c * ms[0] - s * ms[1], s * ms[0] + c * ms[1]])
    return theta, t


def cluster_points(xy: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Greedy clustering of (N, 2) points: each joins the nearest centroid within
    ``radius_m`` or starts a cluster. Returns ``(centroids (K, 2), counts (K,),
    label (N,))``."""
    cent: list[np.ndarray] = []
    count: list[int] = []
    label = np.zeros(len(xy), dtype=np.int64)
    r2 = radius_m * radius_m
    for n, p in enumerate(xy):
        best, best_d2 = -1, r2
        for k, c in enumerate(cent):
            d2 = float((c[0] - p[0]) ** 2 + (c[1] - p[1]) ** 2)
            if d2 <= best_d2:
                best, best_d2 = k, d2
        if best < 0:
            cent.append(p.astype(float).copy())
            count.append(1)
            label[n] = len(cent) - 1
        else:
            count[best] += 1
            cent[best] += (p - cent[best]) / count[best]
            label[n] = best
    if not cent:
        return np.zeros((0, 2)), np.zeros(0, dtype=np.int64), label
    return np.array(cent), np.array(count, dtype=np.int64), label


class Relocalizer:
    """Global pose search against the whole map (see the module docstring).

    Call :meth:`set_map` with the whole map, then :meth:`observe` with every scan's
    observations and the odometry-frame pose at the scan; it returns a :class:`Fix`
    once a hypothesis passed every check, else None. :meth:`reset` starts afresh.
    """

    def __init__(self, params: RelocParams | None = None) -> None:
        self.params = params or RelocParams()
        self.stats = SearchStats()
        self._table: PairTable | None = None
        self._map_version: int | None = None
        # (stamp, odometry pose, (M, 2) sightings, path length travelled so far)
        self._obs: deque[tuple[int, np.ndarray, np.ndarray, float]] = deque()
        self._travel_total_m = 0.0
        self._last_pose: np.ndarray | None = None
        self._streak: list[tuple[Hypothesis, int, np.ndarray]] = []  # (hyp, stamp, odo pose)
        self._last_search_ns: int | None = None
        self.best: Hypothesis | None = None
        self.second: Hypothesis | None = None
        self._prior: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.scored: list[Hypothesis] = []  # the last search's hypotheses, best first
        self.bank: HypothesisBank | None = None
        self._rivals_ok = False

    # ------------------------------------------------------------------ state
    @property
    def has_map(self) -> bool:
        """True when a map with at least three landmarks is set."""
        return self._table is not None and len(self._table.xy) >= 3

    @property
    def map_version(self) -> int | None:
        """Version of the map searched (None before :meth:`set_map`)."""
        return self._map_version

    def set_map(self, view: MapView) -> None:
        """Search in ``view`` (the whole map); a new version restarts the search."""
        if self._table is not None and view.version == self._map_version and len(view) == len(
                self._table.xy):
            return
        p = self.params
        self._table = PairTable(view, p.max_pair_m, p.min_pair_m)
        self._map_version = view.version
        self._streak.clear()
        self.bank = None
        if p.bank and self._table.tree is not None:
            self.bank = HypothesisBank(self._table.xy, self._table.tree, BankParams(
                capacity=p.bank_capacity, obs_std_m=p.bank_obs_std_m,
                ref_std_m=max(p.score_std_m, p.bank_obs_std_m),
                drift_pos_m_per_sqrt_m=p.bank_drift_pos_m_per_sqrt_m,
                drift_heading_rad_per_sqrt_m=math.radians(p.bank_drift_heading_deg_per_sqrt_m),
                llr_bound=p.bank_llr_bound, prune_llr=p.bank_prune_llr,
                min_matched=p.bank_min_matched, min_landmarks=p.bank_min_landmarks,
                min_travel_m=p.bank_min_travel_m, same_m=p.distinct_m,
                same_rad=math.radians(p.distinct_deg)))

    def reset(self) -> None:
        """Forget the observations and the winning streak (a new search)."""
        self._obs.clear()
        self._streak.clear()
        self._last_search_ns = None
        self._last_pose = None
        self.best = self.second = None
        self.scored = []
        self._rivals_ok = False
        if self.bank is not None:
            self.bank.clear()
        self.stats.restarts += 1

    # ------------------------------------------------------------------ input
    def observe(self, stamp_ns: int, pose_odo: np.ndarray, z: np.ndarray,
                prior: tuple[np.ndarray, np.ndarray] | None = None) -> Fix | None:
        """One scan: (M, 2) ``[range_m, bearing_rad]`` seen from the odometry-frame
        laser pose ``pose_odo`` (3,) at ``stamp_ns``. Returns a :class:`Fix` when the
        search is verified (the pose is then ``hypothesis.apply(pose_odo)``).

        ``prior``: ``(pose (3,), cov (3, 3))`` of the world pose now when it is still
        known roughly; hypotheses outside it (:data:`PRIOR_GATE`) are left out, rivals
        included, for the first ``prior_travel_m`` of the search."""
        p = self.params
        pose = np.asarray(pose_odo, dtype=float).copy()
        z = np.asarray(z, dtype=float).reshape(-1, 2)
        if self._last_pose is not None:
            self._travel_total_m += math.hypot(pose[0] - self._last_pose[0],
                                               pose[1] - self._last_pose[1])
        self._last_pose = pose
        self._prior = None
        if prior is not None and self._travel_total_m <= p.prior_travel_m:
            self._prior = (np.asarray(prior[0], float).reshape(3),
                           np.asarray(prior[1], float).reshape(3, 3), pose)
        if len(z):
            self._obs.append((stamp_ns, pose, polar_to_world(pose, z[:, 0], z[:, 1]),
                              self._travel_total_m))
        horizon = stamp_ns - int(p.window_s * NS_PER_S)
        while self._obs and self._obs[0][0] < horizon:
            self._obs.popleft()
        if not self.has_map:
            return None
        if self.bank is not None:
            self.bank.step(pose, z)
            fix = self._bank_fix(stamp_ns)
            if fix is not None:
                return fix
        if self._last_search_ns is not None and (
                stamp_ns - self._last_search_ns < p.search_period_s * NS_PER_S):
            return None
        self._last_search_ns = stamp_ns
        best, second = self.search()
        self.best, self.second = best, second
        if self.bank is not None:
            self._propose(pose)
        if best is None:
            self._streak.clear()
            return None
        ok = self._supported(best, second)
        if not ok:
            self._streak.clear()
            return None
        if self._streak and not self._agree(self._streak[-1][0], best, pose):
            self._streak.clear()
        if self._streak and math.hypot(*(pose[:2] - self._streak[-1][2][:2])) < p.confirm_travel_m:
            # no new viewpoint since the last win (standing): the same evidence again
            self._streak[-1] = (best, self._streak[-1][1], self._streak[-1][2])
        else:
            self._streak.append((best, stamp_ns, pose))
        if len(self._streak) < p.confirm_scans:
            return None
        if self._travel_m() < p.min_travel_m:
            return None
        fitted, cov = self._local_fit(best, pose)
        if fitted is None:
            self._streak.clear()
            return None
        self.stats.offered += 1
        return Fix(stamp_ns, fitted, cov, best, second.sightings if second is not None else 0)

    # ------------------------------------------------------------------- bank
    def _propose(self, pose: np.ndarray) -> None:
        """Propose the last search's places of comparable fit to the bank; note whether
        every one of them is tracked (else nothing is accepted: a rival is untested)."""
        p = self.params
        bank = self.bank
        assert bank is not None
        if not self.scored:
            return
        top = self.scored[0].fit_count
        places: list[Hypothesis] = []
        for h in self.scored:
            if h.fit_count < top - p.bank_propose_delta:
                break
            if h.inliers < p.bank_propose_min_inliers:
                continue
            if any(self._same_place(h, g, pose, p.distinct_m, p.distinct_deg) for g in places):
                continue
            places.append(h)
        untracked = 0
        for h in places:
            fitted, cov = self._local_fit(h, pose, p.bank_obs_std_m / 2.0, 0.5)
            if fitted is None:
                continue
            if not bank.propose(fitted, cov, pose) and not bank.tracks(fitted, pose):
                untracked += 1
        self._rivals_ok = untracked == 0

    def bank_ready(self) -> Member | None:
        """The bank's leader when it meets every condition of an offer but the
        likelihood-ratio bound (``bank.llr(m) >= bank_llr_bound`` makes it an offer):
        its own support, every comparable place of the last search tracked, and inside
        the prior when one is given."""
        bank = self.bank
        if bank is None:
            return None
        m = bank.leader()
        if m is None or not self._rivals_ok or not bank.supported(m):
            return None
        theta, t = m.transform()
        here = Hypothesis(theta, t, 0, 0, 0.0, 0.0)
        if self._prior is not None and not self._in_prior(here):
            return None
        return m

    def _bank_fix(self, stamp_ns: int) -> Fix | None:
        """A :class:`Fix` from the bank's leader when it is ready and passes the bound."""
        bank = self.bank
        assert bank is not None
        m = self.bank_ready()
        if m is None or bank.llr(m) < self.params.bank_llr_bound:
            return None
        theta, t = m.transform()
        h = Hypothesis(theta, t, len(m.landmarks), m.matched, m.matched / max(m.judged, 1),
                       math.nan, np.zeros((2, 2)), bank.llr(m))
        cov = m.cov.copy()
        cov[0, 0] += self.params.fix_std_floor_m**2
        cov[1, 1] += self.params.fix_std_floor_m**2
        cov[2, 2] += math.radians(self.params.fix_std_floor_deg) ** 2
        rivals = [o for o in bank.members if o is not m]
        second = max(rivals, key=lambda o: o.loglik) if rivals else None
        self.stats.offered += 1
        self.stats.bank_offered += 1
        return Fix(stamp_ns, m.pose.copy(), cov, h, second.matched if second is not None else 0)

    # ----------------------------------------------------------------- search
    def local_landmarks(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Local landmarks of the window: ``(xy (K, 2) odometry frame, sightings (K,),
        label per sighting (N,))`` (only those with ``min_sightings``; label -1 else)
        and every sighting's position is :attr:`sightings_xy`."""
        pts = self.sightings_xy()
        cent, count, label = cluster_points(pts, self.params.cluster_radius_m)
        keep = count >= self.params.min_sightings
        remap = np.full(len(cent), -1, dtype=np.int64)
        remap[keep] = np.arange(int(keep.sum()))
        return cent[keep], count[keep], remap[label] if len(label) else label

    def sightings_xy(self) -> np.ndarray:
        """(N, 2) every sighting in the window, odometry frame."""
        if not self._obs:
            return np.zeros((0, 2))
        return np.concatenate([o[2] for o in self._obs])

    def search(self) -> tuple[Hypothesis | None, Hypothesis | None]:
        """The best hypothesis and the best one at a different place (either None)."""
        p = self.params
        table = self._table
        if table is None or table.tree is None:
            return None, None
        self.stats.searches += 1
        self.scored = []
        loc, raw, label = self.local_landmarks()
        recency = np.full(len(loc), -1, dtype=np.int64)
        seen = label >= 0
        np.maximum.at(recency, label[seen], np.flatnonzero(seen))
        least = min(p.min_inliers, p.bank_propose_min_inliers) if p.bank else p.min_inliers
        if len(loc) < max(least, 2):
            return None, None
        # the best-seen first (capped: a long look is not more evidence), the most
        # recently seen among equals (what differs between two places may just have
        # come into view)
        capped = np.minimum(raw, p.sighting_cap)
        order = np.lexsort((-recency, -capped))[: p.max_scored_landmarks]
        loc, count = loc[order], capped[order]
        total = int(count.sum())
        theta, t = self._vote(loc[: p.max_local_landmarks])
        self.stats.hypotheses += len(theta)
        if not len(theta):
            return None, None
        scored = self._score(theta, t, loc, count, total)
        if self._prior is not None:
            n = len(scored)
            scored = [h for h in scored if self._in_prior(h)]
            self.stats.outside_prior += n - len(scored)
        if not scored:
            return None, None
        scored.sort(key=lambda h: (h.fit_count, h.inliers, h.sightings, -h.rms_m), reverse=True)
        self.scored = scored
        best = scored[0]
        ref = self.current_pose()
        second = None
        for h in scored[1:]:
            if not self._same_place(best, h, ref, p.distinct_m, p.distinct_deg):
                second = h
                break
        return best, second

    def _vote(self, loc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(theta (H,), t (H, 2))``: the mean transform of each of the best-voted bins,
        from every local pair x every map pair of the same length (both orientations)."""
        p = self.params
        table = self._table
        assert table is not None
        ia, ib = np.triu_indices(len(loc), 1)
        dv = loc[ib] - loc[ia]
        d = np.hypot(dv[:, 0], dv[:, 1])
        ok = (d >= p.min_pair_m) & (d <= p.max_pair_m)
        ia, ib, dv, d = ia[ok], ib[ok], dv[ok], d[ok]
        lo = np.searchsorted(table.d, d - p.pair_tolerance_m, side="left")
        hi = np.searchsorted(table.d, d + p.pair_tolerance_m, side="right")
        n = hi - lo
        if not len(n) or int(n.sum()) == 0:
            return np.zeros(0), np.zeros((0, 2))
        rep = np.repeat(np.arange(len(n)), n)
        offs = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n) + np.repeat(lo, n)
        mi, mj = table.i[offs], table.j[offs]
        # both orientations: (a->i, b->j) and (a->j, b->i)
        src = np.concatenate([mi, mj])
        dst = np.concatenate([mj, mi])
        rep = np.concatenate([rep, rep])
        la = loc[ia[rep]]
        mv = table.xy[dst] - table.xy[src]
        th = wrap_angles(np.arctan2(mv[:, 1], mv[:, 0]) - np.arctan2(dv[rep, 1], dv[rep, 0]))
        c, s = np.cos(th), np.sin(th)
        tx = table.xy[src, 0] - (c * la[:, 0] - s * la[:, 1])
        ty = table.xy[src, 1] - (s * la[:, 0] + c * la[:, 1])
        # vote where the transform puts the constellation's centre, so that the bins in
        # translation do not depend on how far the odometry origin is
        centre = loc.mean(axis=0)
        cx = c * centre[0] - s * centre[1] + tx
        cy = s * centre[0] + c * centre[1] + ty
        bin_th = math.radians(p.vote_bin_deg)
        k_th = np.floor((th + math.pi) / bin_th).astype(np.int64)
        k_x = np.floor(cx / p.vote_bin_m).astype(np.int64) + (1 << 20)
        k_y = np.floor(cy / p.vote_bin_m).astype(np.int64) + (1 << 20)
        keys = (k_th << 42) | (k_x << 21) | k_y
        uniq, inv, votes = np.unique(keys, return_inverse=True, return_counts=True)
        inv = inv.reshape(-1)
        top = np.argsort(-votes, kind="stable")[: p.max_hypotheses]
        top = top[votes[top] >= min(2, int(votes.max()))]
        nb = len(uniq)
        sin_m = np.bincount(inv, np.sin(th), nb)[top]
        cos_m = np.bincount(inv, np.cos(th), nb)[top]
        v = votes[top].astype(float)
        t = np.column_stack([np.bincount(inv, tx, nb)[top] / v, np.bincount(inv, ty, nb)[top] / v])
        return np.arctan2(sin_m, cos_m), t

    def _score(self, theta: np.ndarray, t: np.ndarray, loc: np.ndarray, count: np.ndarray,
               total: int) -> list[Hypothesis]:
        """Refine H transforms at once (one-to-one nearest map landmark within
        ``inlier_radius_m``, weighted least-squares rigid fit on the inliers, three
        times) and score them; hypotheses with fewer than two inliers are left out."""
        p = self.params
        table = self._table
        assert table is not None and table.tree is not None
        H, K = len(theta), len(loc)
        n_map = len(table.xy)
        hyp_of = np.repeat(np.arange(H), K)
        lk_of = np.tile(np.arange(K), H)
        wk = count.astype(float)
        th = theta.astype(float).copy()
        tt = t.astype(float).copy()
        for it in range(4):
            c, s = np.cos(th), np.sin(th)
            wx = c[:, None] * loc[None, :, 0] - s[:, None] * loc[None, :, 1] + tt[:, 0:1]
            wy = s[:, None] * loc[None, :, 0] + c[:, None] * loc[None, :, 1] + tt[:, 1:2]
            dist, nn = table.tree.query(np.column_stack([wx.ravel(), wy.ravel()]),
                                        distance_upper_bound=p.inlier_radius_m)
            sel = np.flatnonzero(np.isfinite(dist))
            # one-to-one: a map landmark explains one local landmark (the nearest)
            sel = sel[np.lexsort((dist[sel], nn[sel], hyp_of[sel]))]
            key = hyp_of[sel] * (n_map + 1) + nn[sel]
            first = np.ones(len(sel), dtype=bool)
            first[1:] = key[1:] != key[:-1]
            sel = sel[first]
            h = hyp_of[sel]
            src = loc[lk_of[sel]]
            dst = table.xy[nn[sel]]
            w = wk[lk_of[sel]]
            n_in = np.bincount(h, minlength=H)
            if it == 3:
                break
            W = np.maximum(np.bincount(h, w, H), 1e-12)
            ms = np.column_stack([np.bincount(h, w * src[:, 0], H), np.bincount(h, w * src[:, 1], H)]) / W[:, None]
            md = np.column_stack([np.bincount(h, w * dst[:, 0], H), np.bincount(h, w * dst[:, 1], H)]) / W[:, None]
            a = src - ms[h]
            b = dst - md[h]
            sxx = np.bincount(h, w * (a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]), H)
            sxy = np.bincount(h, w * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), H)
            fit = n_in >= 2
            new_th = np.arctan2(sxy, sxx)
            c2, s2 = np.cos(new_th), np.sin(new_th)
            new_t = md - np.column_stack([c2 * ms[:, 0] - s2 * ms[:, 1], s2 * ms[:, 0] + c2 * ms[:, 1]])
            th = np.where(fit, new_th, th)
            tt = np.where(fit[:, None], new_t, tt)
        res2 = dist[sel] ** 2
        sight = np.bincount(h, w, H)
        if p.score_std_m > 0.0:
            by_fit = np.bincount(h, np.exp(-0.5 * res2 / p.score_std_m**2), H)
        else:
            by_fit = n_in.astype(float)
        rms = np.sqrt(np.bincount(h, res2, H) / np.maximum(n_in, 1))
        mean_src = np.column_stack([np.bincount(h, src[:, 0], H), np.bincount(h, src[:, 1], H)]) / np.maximum(n_in, 1)[:, None]
        a = src - mean_src[h]
        sxx_ = np.bincount(h, a[:, 0] ** 2, H)
        syy_ = np.bincount(h, a[:, 1] ** 2, H)
        sxy_ = np.bincount(h, a[:, 0] * a[:, 1], H)
        out = []
        for k in np.flatnonzero(n_in >= 2):
            out.append(Hypothesis(wrap_angle(float(th[k])), tt[k].copy(), int(n_in[k]),
                                  int(sight[k]), float(sight[k]) / max(total, 1), float(rms[k]),
                                  np.array([[sxx_[k], sxy_[k]], [sxy_[k], syy_[k]]]),
                                  float(by_fit[k])))
        return out

    # ------------------------------------------------------------ verification
    def _supported(self, best: Hypothesis, second: Hypothesis | None) -> bool:
        p = self.params
        if best.inliers < p.min_inliers or best.fraction < p.min_inlier_fraction:
            self.stats.rejected_support += 1
            return False
        if second is not None and best.fit_count - second.fit_count < p.margin_inliers:
            self.stats.rejected_margin += 1
            return False
        return True

    def _in_prior(self, h: Hypothesis) -> bool:
        """True when ``h`` puts the pose now inside the prior (:data:`PRIOR_GATE`)."""
        assert self._prior is not None
        mean, cov, pose_odo = self._prior
        x = h.apply(pose_odo)
        e = np.array([x[0] - mean[0], x[1] - mean[1], wrap_angle(float(x[2] - mean[2]))])
        try:
            d2 = float(e @ np.linalg.solve(cov, e))
        except np.linalg.LinAlgError:
            return True
        return not d2 > PRIOR_GATE

    def current_pose(self) -> np.ndarray:
        """(3,) odometry-frame pose of the latest scan with observations."""
        return self._obs[-1][1] if self._obs else np.zeros(3)

    @staticmethod
    def _same_place(h1: Hypothesis, h2: Hypothesis, pose_odo: np.ndarray, dist_m: float,
                    ang_deg: float) -> bool:
        a, b = h1.apply(pose_odo), h2.apply(pose_odo)
        return bool(math.hypot(a[0] - b[0], a[1] - b[1]) <= dist_m
                    and abs(wrap_angle(float(a[2] - b[2]))) <= math.radians(ang_deg))

    def _agree(self, h_prev: Hypothesis, h: Hypothesis, pose_odo: np.ndarray) -> bool:
        return self._same_place(h_prev, h, pose_odo, self.params.agree_m, self.params.agree_deg)

    def _travel_m(self) -> float:
        """Driving spanned by the observations of the window (odometry path length)."""
        if len(self._obs) < 2:
            return 0.0
        return self._obs[-1][3] - self._obs[0][3]

    def _local_fit(self, h: Hypothesis, pose_odo: np.ndarray, floor_m: float | None = None,
                   floor_deg: float | None = None) -> tuple[np.ndarray | None, np.ndarray]:
        """The pose now under ``h`` refitted on every sighting of the window, recent ones
        weighted more (see the module docstring), and its (3, 3) covariance, floored by
        ``floor_m`` / ``floor_deg`` (default ``fix_std_floor_*``)."""
        p = self.params
        table = self._table
        assert table is not None and table.tree is not None
        pts = self.sightings_xy()
        age_m = np.concatenate([np.full(len(o[2]), self._travel_total_m - o[3]) for o in self._obs])
        w = np.exp(-age_m / p.refit_decay_m)
        theta, t = h.theta_rad, h.t_m
        for _ in range(3):
            c, s = math.cos(theta), math.sin(theta)
            wx = c * pts[:, 0] - s * pts[:, 1] + t[0]
            wy = s * pts[:, 0] + c * pts[:, 1] + t[1]
            dist, nn = table.tree.query(np.column_stack([wx, wy]),
                                        distance_upper_bound=p.inlier_radius_m)
            ok = np.isfinite(dist)
            if int(ok.sum()) < 3:
                return None, np.eye(3)
            theta, t = rigid_fit(pts[ok], table.xy[nn[ok]], w[ok])
        refit = Hypothesis(wrap_angle(theta), t, h.inliers, h.sightings, h.fraction, h.rms_m,
                           h.cond_m2, h.score)
        pose = refit.apply(pose_odo)
        # covariance: weighted residual spread, effective number of sightings, lever arm
        c, s = math.cos(theta), math.sin(theta)
        src = pts[ok]
        wx = c * src[:, 0] - s * src[:, 1] + t[0]
        wy = s * src[:, 0] + c * src[:, 1] + t[1]
        res2 = (wx - table.xy[nn[ok], 0]) ** 2 + (wy - table.xy[nn[ok], 1]) ** 2
        wk = w[ok]
        n_eff = float(wk.sum() ** 2 / np.sum(wk**2))
        var_pt = float(np.sum(wk * res2) / wk.sum()) / 2.0  # per axis
        world = np.column_stack([wx, wy])
        mean = (wk @ world) / wk.sum()
        spread = float(np.sum(wk * np.sum((world - mean) ** 2, axis=1)) / wk.sum())
        # independent sightings are fewer than n_eff (a landmark seen many times):
        # count the local landmarks instead when smaller
        n_ind = max(min(n_eff, float(h.inliers)), 1.0)
        fm = p.fix_std_floor_m if floor_m is None else floor_m
        fd = p.fix_std_floor_deg if floor_deg is None else floor_deg
        var_phi = var_pt / max(spread, 1e-3) / n_ind + math.radians(fd) ** 2
        lever2 = float((pose[0] - mean[0]) ** 2 + (pose[1] - mean[1]) ** 2)
        var_pos = var_pt / n_ind + lever2 * var_phi + fm**2
        cov = np.diag([var_pos, var_pos, var_phi])
        return pose, cov
