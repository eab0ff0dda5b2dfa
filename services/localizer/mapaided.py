"""Map-aided localization: the map's landmarks with their errors in the state, and
map-aided SLAM where the map ends (``backend = "map_aided"``; the default stays the
paper's filter until the full test suite and the scenario suite have run with it).

Why (measured on the ACFR runs, docs/localizer.md "On data it has not seen"): the error
of a map landmark as the laser sees it (the map's own error plus where the extractor puts
the feature from this side) is shared by every sighting from nearby places: sightings of
one landmark correlate 0.6-0.8 while standing and ~0 after 8-16 m of travel. The paper's
filter (:class:`~services.localizer.filters.MapFilter`) takes every scan as independent
evidence, so a standstill or a slow pass shrinks the pose std to 1-2 cm while the landmark
is off by ~9 cm: the filter says 3 cm and is wrong by 10-50 cm.

Model: a map landmark matched for the first time enters the state as a 2-vector with the
map's position as its mean and the map's covariance as its prior (no correlation with the
pose): for its first sighting this is exactly the paper's filter. While it is in the state
its estimate relaxes back to the map (a Gauss-Markov process in *path length*, correlation
length ``map_decorrelation_m``): after the vehicle moved ``ds``,
``l = m + rho (l - m)``, its covariance and cross-covariances are scaled by ``rho`` and
``(1 - rho^2) C`` is added, ``rho = exp(-ds / map_decorrelation_m)``. Standing still, ds = 0:
repeated sightings are the same evidence and do not pull the pose. A landmark whose
correlation with its last sighting fell below ``map_drop_correlation`` leaves the state
(it is the map again).

Landmarks whose existence probability (map service) is below ``min_exist_prob`` are not
used; a corner's (and a segment end's) prior covariance is scaled by ``corner_cov_scale``
(car corners are seen from different sides; poles are points).

Past the map's edge (``extend_map``): an unmatched observation farther than
``new_landmark_min_sep_m`` from every map landmark starts a tentative landmark of the
EKF-SLAM machinery (:class:`~services.localizer.slam.SlamFilter`); confirmed, it is a
*provisional* landmark in the state (never relaxed: there is no map to relax to), used
like a map landmark and offered to the map service (:meth:`MapAidedFilter.provisional`)
with how often and on how many separate passes it was seen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.messages import LANDMARK_POINT as KIND_POINT
from protocol.vehicle import VehicleGeometry
from services.localizer.association import associate, nis_matrix
from services.localizer.filters import Correction, MatchParams
from services.localizer.mapview import MapIndex, MapView
from services.localizer.model import STATE_DIM
from services.localizer.slam import SlamFilter, SlamParams
from services.runtime.params import param

#: Travel after which a provisional landmark seen again counts as seen on a new pass (m).
PASS_GAP_M = 10.0


@dataclass(frozen=True)
class MapAidedParams:
    """The map-aided backend's keys (``natnav localizer --help``)."""

    backend: str = param("map", "", "filter backend: map_aided (map landmarks' errors "
                         "in the state, SLAM past the map's edge) or map (the paper's 3-state "
                         "EKF against a fixed map); --slam / slam=true overrides both",
                         choices=("map_aided", "map"))
    map_decorrelation_m: float = param(
        10.0, "m", "path length over which a map landmark's error as seen by the laser "
        "decorrelates (Gauss-Markov e-folding); ACFR runs: sightings of one landmark "
        "correlate 0.4-0.7 over the first 4 m, ~0 after 8-16 m (5-10 m fits; 10 m has "
        "the better worst cv split)", gt=0.0)
    map_drop_correlation: float = param(
        0.05, "", "a map landmark leaves the state when its correlation with its last "
        "sighting falls below this", gt=0.0, lt=1.0)
    min_exist_prob: float = param(0.3, "probability", "map landmarks less likely than this "
                                  "to still be there are not used", ge=0.0, le=1.0)
    corner_cov_scale: float = param(1.0, "", "factor on the map covariance of corners and "
                                    "segment ends (not of point features)", gt=0.0)
    extend_map: bool = param(True, "", "add provisional landmarks where the map has none "
                             "(map-aided SLAM past the map's edge)")
    new_landmark_min_sep_m: float = param(
        1.0, "m", "an unmatched observation this close to a map landmark does not start a "
        "provisional landmark (it is that landmark, seen badly)", ge=0.0)


@dataclass
class _Ref:
    """What a state landmark is: ``map_index`` >= 0 into the prior view (relaxed to
    ``mean`` with prior ``C``), or -1 for a provisional landmark."""

    map_index: int
    mean: np.ndarray
    C: np.ndarray
    rho: float = 1.0
    kind: int = KIND_POINT
    sightings: int = 1
    passes: int = 1
    last_seen_s_m: float = 0.0  # odometer at the last sighting


class MapAidedFilter(SlamFilter):
    """Map landmarks' errors and provisional landmarks in one EKF state
    (:class:`~services.localizer.filters.FilterBackend` API).

    Args:
        x0: (3,) initial pose; P0: (3, 3). params: this backend's keys.
        prior: the map (or None: the localizer's map, passed to :meth:`correct`).
        slam: tentative/confirm/prune parameters of provisional landmarks.
    """

    def __init__(self, x0: np.ndarray, P0: np.ndarray, params: MapAidedParams | None = None,
                 prior: MapView | None = None, slam: SlamParams | None = None) -> None:
        super().__init__(x0, P0, prior=prior, params=slam)
        self.aided = params or MapAidedParams()
        self._refs: list[_Ref] = []
        self._active: dict[int, int] = {}  # map index -> state landmark column
        self._pending_m = 0.0  # travel not yet applied to the map landmarks
        self._odometer_m = 0.0
        self._prior_view: MapView | None = None

    # -------------------------------------------------------------- access
    @property
    def n_map_active(self) -> int:
        """Map landmarks in the state."""
        return len(self._active)

    @property
    def n_provisional(self) -> int:
        """Provisional landmarks (added past the map's edge) in the state."""
        return sum(1 for r in self._refs if r.map_index < 0)

    def provisional(self) -> tuple[MapView, np.ndarray, np.ndarray]:
        """The provisional landmarks: a view (world xy, 2x2 covariances, local ids,
        kinds), their sightings (N,) and the separate passes they were seen on (N,)."""
        self._relax()
        cols = [c for c, r in enumerate(self._refs) if r.map_index < 0]
        xy = np.array([self.x[STATE_DIM + 2 * c: STATE_DIM + 2 * c + 2] for c in cols])
        cov = np.array([self.P[STATE_DIM + 2 * c: STATE_DIM + 2 * c + 2,
                               STATE_DIM + 2 * c: STATE_DIM + 2 * c + 2] for c in cols])
        view = MapView.from_arrays(xy.reshape(-1, 2), cov.reshape(-1, 2, 2),
                                   np.array([self._meta.ids[c] for c in cols], np.int64),
                                   kind=np.array([self._refs[c].kind for c in cols], np.int64))
        return (view, np.array([self._refs[c].sightings for c in cols], np.int64),
                np.array([self._refs[c].passes for c in cols], np.int64))

    def reset(self, x: np.ndarray, P: np.ndarray) -> None:
        """Reset the pose; landmarks kept (decorrelated) if finite, else dropped."""
        self._relax()
        n_before = self.n_landmarks
        super().reset(x, P)
        if self.n_landmarks != n_before:  # dropped: non-finite landmarks
            self._refs = []
            self._active = {}

    # ------------------------------------------------------------ predict
    def predict(self, v_axle_mps: float, steer_rad: float, dt_s: float,
                geom: VehicleGeometry, Q: np.ndarray) -> None:
        """Eq. 2 on the vehicle block; the travel is applied to the map landmarks'
        errors lazily (before the next correction: the two commute)."""
        super().predict(v_axle_mps, steer_rad, dt_s, geom, Q)
        ds = abs(v_axle_mps) * max(dt_s, 0.0)
        self._pending_m += ds
        self._odometer_m += ds

    def _relax(self) -> None:
        """Apply the travel since the last call to the map landmarks in the state."""
        ds, self._pending_m = self._pending_m, 0.0
        if ds <= 0.0 or not self._active:
            return
        rho = math.exp(-ds / self.aided.map_decorrelation_m)
        n = self.x.shape[0]
        s = np.ones(n)
        for col in self._active.values():
            j = STATE_DIM + 2 * col
            ref = self._refs[col]
            s[j:j + 2] = rho
            self.x[j:j + 2] = ref.mean + rho * (self.x[j:j + 2] - ref.mean)
            ref.rho *= rho
        self.P *= s[:, None] * s[None, :]
        for col in self._active.values():
            j = STATE_DIM + 2 * col
            self.P[j:j + 2, j:j + 2] += (1.0 - rho * rho) * self._refs[col].C
        dead = [c for c in self._active.values()
                if self._refs[c].rho < self.aided.map_drop_correlation]
        if dead:
            self._remove(dead)

    # ------------------------------------------------------------- correct
    def _prior_cov(self, view: MapView, i: int) -> np.ndarray:
        C = (np.asarray(view.cov_m2[i], dtype=float) if view.cov_m2 is not None
             else np.zeros((2, 2)))
        if view.kind is not None and int(view.kind[i]) != KIND_POINT:
            C = C * self.aided.corner_cov_scale
        return C

    def correct(self, stamp_ns: int, z: np.ndarray, R: np.ndarray, index: MapIndex,
                params: MatchParams) -> Correction:
        """Associate with the map landmarks not in the state (pose + map covariance)
        and the state landmarks (joint covariance), bring newly matched map landmarks
        into the state, update jointly, then manage provisional landmarks.

        Args:
            stamp_ns: scan stamp; z: (M, 2) ``[range_m, bearing_rad]``; R: (M, 2, 2).
            index: the localizer's map (used when this filter has no prior of its own).
            params: association parameters.
        """
        self._relax()
        out = Correction()
        prior = self._prior if self._prior is not None else (index if len(index.view) else None)
        if prior is not None and prior.view is not self._prior_view:
            self._new_map(prior.view)
        xv = self.x[:STATE_DIM].copy()
        radius = params.max_range_m + params.search_margin_m
        if prior is not None:
            pc = prior.within(xv[:2], radius)
            view = prior.view
            keep = np.array([int(i) not in self._active for i in pc], dtype=bool)
            if view.exist_prob is not None and len(pc):
                keep &= view.exist_prob[pc] >= self.aided.min_exist_prob
            pc = pc[keep] if len(pc) else pc
            p_xy = view.xy_m[pc]
            p_cov = np.array([self._prior_cov(view, int(i)) for i in pc]).reshape(-1, 2, 2)
        else:
            pc = np.zeros(0, dtype=np.int64)
            p_xy = np.zeros((0, 2))
            p_cov = np.zeros((0, 2, 2))
        n = self.n_landmarks
        lxy = self.x[STATE_DIM:].reshape(n, 2)
        sc = np.flatnonzero(np.hypot(lxy[:, 0] - xv[0], lxy[:, 1] - xv[1]) <= radius)
        q_prior = nis_matrix(xv, self.P[:STATE_DIM, :STATE_DIM], z, R, p_xy, p_cov)
        q_state = self._state_nis(z, R, sc)
        assoc = associate(np.concatenate([q_prior, q_state], axis=1), params.gate)
        out.unmatched = len(assoc.unmatched)
        out.ambiguous = len(assoc.ambiguous)
        out.conflicts = len(assoc.conflicts)
        n_prior = len(pc)
        matched_state: set[int] = set()
        rows_y, rows_h, rows_r, lm_cols = [], [], [], []
        for m, c, _ in assoc.pairs:
            if c < n_prior:
                assert prior is not None
                col = self._activate(prior.view, int(pc[c]), p_cov[c])
            else:
                col = int(sc[c - n_prior])
            matched_state.add(col)
            j = STATE_DIM + 2 * col
            dx, dy = self.x[j] - xv[0], self.x[j + 1] - xv[1]
            d2 = max(dx * dx + dy * dy, 1e-12)
            d = math.sqrt(d2)
            y = np.array([z[m, 0] - d,
                          math.remainder(z[m, 1] - (math.atan2(dy, dx) - xv[2]), math.tau)])
            rows_y.append(y)
            rows_h.append(np.array([[-dx / d, -dy / d, 0.0], [dy / d2, -dx / d2, -1.0]]))
            rows_r.append(R[m])
            lm_cols.append(col)
            out.matched_ids.append(self._meta.ids[col])
            ref = self._refs[col]
            if ref.map_index < 0:
                out.matched_own += 1
                if self._odometer_m - ref.last_seen_s_m >= PASS_GAP_M:
                    ref.passes += 1
                ref.sightings += 1
            ref.rho = 1.0
            ref.last_seen_s_m = self._odometer_m
        if rows_y:
            out.nis = self._joint_update(rows_y, rows_h, rows_r, lm_cols)
            out.matched = len(rows_y)
        unmatched = assoc.unmatched
        if not self.aided.extend_map:
            unmatched = []
        elif prior is not None and len(prior.view) and unmatched:
            unmatched = self._far_from_map(prior, xv, z, unmatched)
        self._manage(stamp_ns, z, R, unmatched, matched_state, sc, out)
        return out

    def _new_map(self, view: MapView) -> None:
        """A new map: map landmarks in the state are forgotten (they are indices into
        the old view); provisional landmarks stay."""
        drop = list(self._active.values())
        if drop:
            self._remove(drop)
        self._prior_view = view

    def _far_from_map(self, prior: MapIndex, xv: np.ndarray, z: np.ndarray,
                      unmatched: list[int]) -> list[int]:
        """The unmatched observations farther than ``new_landmark_min_sep_m`` from every
        map landmark."""
        sep = self.aided.new_landmark_min_sep_m
        out = []
        for m in unmatched:
            a = xv[2] + z[m, 1]
            w = np.array([xv[0] + z[m, 0] * math.cos(a), xv[1] + z[m, 0] * math.sin(a)])
            if len(prior.within(w, sep)) == 0:
                out.append(m)
        return out

    def _activate(self, view: MapView, i: int, C: np.ndarray) -> int:
        """Bring map landmark ``i`` into the state (mean = the map, prior ``C``, no
        correlation with the rest); returns its column."""
        n = self.x.shape[0]
        P = np.zeros((n + 2, n + 2))
        P[:n, :n] = self.P
        P[n:, n:] = C
        self.P = P
        self.x = np.concatenate([self.x, view.xy_m[i]])
        self._meta.ids.append(int(view.ids[i]))
        self._meta.hits.append(1)
        self._meta.misses.append(0)
        col = self.n_landmarks - 1
        kind = int(view.kind[i]) if view.kind is not None else KIND_POINT
        self._refs.append(_Ref(i, np.array(view.xy_m[i], dtype=float), np.array(C), kind=kind,
                               last_seen_s_m=self._odometer_m))
        self._active[i] = col
        return col

    def _augment(self, z: np.ndarray, R: np.ndarray) -> None:
        """A provisional landmark from one observation (SLAM's augmentation)."""
        super()._augment(z, R)
        self._refs.append(_Ref(-1, np.zeros(2), np.zeros((2, 2)),
                               last_seen_s_m=self._odometer_m))

    def _remove(self, cols: list[int]) -> None:
        """Delete state landmarks (columns) and their references."""
        drop = set(cols)
        super()._remove(cols)
        self._refs = [r for c, r in enumerate(self._refs) if c not in drop]
        self._active = {r.map_index: c for c, r in enumerate(self._refs) if r.map_index >= 0}
