"""EKF-SLAM by state augmentation (beyond the paper: its stated future work).

State ``[x_m, y_m, phi_rad, l1x, l1y, ..., lNx, lNy]`` with the laser-point pose first.
A prior map (optional) is used as fixed landmarks, exactly as in
:class:`~services.localizer.filters.MapFilter`; landmarks seen where the map ends are
added to the state.

Landmark management:
- an unmatched observation (outside the gate of every landmark) starts or feeds a
  *tentative* landmark kept outside the state (world position, sightings);
- a tentative landmark seen ``confirm_sightings`` times is *confirmed*: augmented into
  the state with the covariance of its latest observation;
- a tentative landmark not seen for ``tentative_timeout_s`` is forgotten; a confirmed
  one that was predicted visible ``prune_expected`` times in a row without a match,
  and has fewer than ``keep_sightings`` matches, is pruned.

Cost: prediction touches only the vehicle rows (O(n)); an update of m observations
gathers the vehicle and matched landmark columns of P (O(n m)) and applies one rank-2m
covariance update in place with BLAS (O(n^2 m)). The covariance update is the
standard ``P - K S K^T`` (Joseph form would cost O(n^3)), symmetrised by construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import blas

from protocol.kinematics import motion_jacobians
from protocol.pose2d import wrap_angle, wrap_angles
from protocol.vehicle import VehicleGeometry
from services.localizer.association import associate, nis_matrix
from services.localizer.filters import Correction, MatchParams
from services.localizer.mapview import MapIndex, MapView
from services.localizer.model import PHI_RAD, STATE_DIM

NS_PER_S = 1_000_000_000


@dataclass(frozen=True)
class SlamParams:
    """Landmark management parameters.

    Attributes:
        confirm_sightings: sightings that confirm a tentative landmark.
        tentative_radius_m: a sighting within this distance feeds a tentative landmark.
        tentative_timeout_s: a tentative landmark unseen this long is forgotten.
        prune_expected: consecutive predicted-visible scans without a match to prune.
        keep_sightings: confirmed landmarks matched this often are never pruned.
        max_landmarks: no augmentation beyond this many state landmarks.
        new_landmark_min_range_m / new_landmark_max_range_m: range band of new landmarks.
        visible_fov_rad: half field of view used to predict visibility.
    """

    confirm_sightings: int = 3
    tentative_radius_m: float = 0.4
    tentative_timeout_s: float = 3.0
    prune_expected: int = 15
    keep_sightings: int = 6
    max_landmarks: int = 500
    new_landmark_min_range_m: float = 1.0
    new_landmark_max_range_m: float = 20.0
    visible_fov_rad: float = math.radians(80.0)


@dataclass(eq=False)
class _Tentative:
    xy: np.ndarray
    sightings: int
    last_seen_ns: int


@dataclass
class _Meta:
    ids: list[int] = field(default_factory=list)
    hits: list[int] = field(default_factory=list)
    misses: list[int] = field(default_factory=list)


def _rank_update(P: np.ndarray, A: np.ndarray, B: np.ndarray) -> None:
    """In place ``P -= A @ B`` for a C-contiguous symmetric (n, n) P; A (n, k), B (k, n)."""
    Pt = P.T  # F-contiguous view of the same memory
    if P.flags["C_CONTIGUOUS"] and P.dtype == np.float64:
        blas.dgemm(-1.0, A, B, 1.0, Pt, overwrite_c=True)
    else:
        P -= A @ B


class SlamFilter:
    """EKF-SLAM backend with the :class:`~services.localizer.filters.FilterBackend` API.

    Args:
        x0: (3,) initial pose; P0: (3, 3) its covariance.
        prior: fixed prior map (or None / empty for SLAM from scratch).
        params: landmark management parameters.
    """

    def __init__(self, x0: np.ndarray, P0: np.ndarray, prior: MapView | None = None,
                 params: SlamParams | None = None) -> None:
        self.params = params or SlamParams()
        self.x = np.asarray(x0, dtype=float).copy()
        self.P = np.ascontiguousarray(np.asarray(P0, dtype=float).copy())
        self._prior = MapIndex(prior) if prior is not None and len(prior) else None
        self._meta = _Meta()
        self._tentative: list[_Tentative] = []
        self._next_id = 1_000_000
        self.pruned = 0
        self.confirmed = 0

    # -------------------------------------------------------------- access
    @property
    def pose(self) -> np.ndarray:
        """(3,) laser-point pose."""
        return self.x[:STATE_DIM]

    @property
    def cov(self) -> np.ndarray:
        """(3, 3) pose covariance (the vehicle block)."""
        return self.P[:STATE_DIM, :STATE_DIM]

    @property
    def n_landmarks(self) -> int:
        """Landmarks in the state."""
        return (self.x.shape[0] - STATE_DIM) // 2

    @property
    def n_tentative(self) -> int:
        """Tentative landmarks (outside the state)."""
        return len(self._tentative)

    def landmarks(self) -> MapView:
        """The state landmarks as a map view (positions, 2x2 covariances, ids)."""
        n = self.n_landmarks
        xy = self.x[STATE_DIM:].reshape(n, 2).copy()
        cov = np.zeros((n, 2, 2))
        for i in range(n):
            j = STATE_DIM + 2 * i
            cov[i] = self.P[j : j + 2, j : j + 2]
        return MapView.from_arrays(xy, cov, np.array(self._meta.ids, dtype=np.int64))

    def reset(self, x: np.ndarray, P: np.ndarray) -> None:
        """Reset the pose; landmarks are kept (decorrelated) if finite, else dropped."""
        n = self.n_landmarks
        lm_ok = n > 0 and bool(np.all(np.isfinite(self.x[STATE_DIM:]))) and bool(
            np.all(np.isfinite(self.P[STATE_DIM:, STATE_DIM:])))
        if lm_ok:
            self.x[:STATE_DIM] = np.asarray(x, dtype=float)[:STATE_DIM]
            self.P[:STATE_DIM, :] = 0.0
            self.P[:, :STATE_DIM] = 0.0
            self.P[:STATE_DIM, :STATE_DIM] = np.asarray(P, dtype=float)[:STATE_DIM, :STATE_DIM]
        else:
            self.x = np.asarray(x, dtype=float)[:STATE_DIM].copy()
            self.P = np.ascontiguousarray(np.asarray(P, dtype=float)[:STATE_DIM, :STATE_DIM])
            self._meta = _Meta()
        self._tentative.clear()

    def healthy(self) -> bool:
        """True when the state and covariance are finite."""
        return bool(np.all(np.isfinite(self.x)) and np.all(np.isfinite(self.P)))

    # ------------------------------------------------------------ predict
    def predict(self, v_axle_mps: float, steer_rad: float, dt_s: float,
                geom: VehicleGeometry, Q: np.ndarray) -> None:
        """Eq. 2 on the vehicle block: ``Pvv = F Pvv F^T + G Q G^T``, ``Pvm = F Pvm``."""
        xv, F, G = motion_jacobians(self.x[:STATE_DIM], v_axle_mps, steer_rad, dt_s, geom)
        self.x[:STATE_DIM] = xv
        top = F @ self.P[:STATE_DIM, :]
        self.P[:STATE_DIM, :] = top
        self.P[STATE_DIM:, :STATE_DIM] = top[:, STATE_DIM:].T
        pvv = top[:, :STATE_DIM] @ F.T + G @ Q @ G.T
        self.P[:STATE_DIM, :STATE_DIM] = 0.5 * (pvv + pvv.T)

    # ------------------------------------------------------------- correct
    def _state_nis(self, z: np.ndarray, R: np.ndarray, cand: np.ndarray) -> np.ndarray:
        """(M, C) NIS of observations against state landmarks ``cand`` (indices)."""
        M, C = z.shape[0], cand.shape[0]
        if M == 0 or C == 0:
            return np.zeros((M, C))
        xv = self.x[:STATE_DIM]
        cols = STATE_DIM + 2 * cand
        lxy = np.stack([self.x[cols], self.x[cols + 1]], axis=1)
        dx = lxy[:, 0] - xv[0]
        dy = lxy[:, 1] - xv[1]
        d2 = np.maximum(dx * dx + dy * dy, 1e-12)
        d = np.sqrt(d2)
        zp = np.stack([d, wrap_angles(np.arctan2(dy, dx) - xv[PHI_RAD])], axis=1)
        # H over [vehicle (3), landmark (2)]: (C, 2, 5)
        H = np.zeros((C, 2, 5))
        H[:, 0, 0], H[:, 0, 1] = -dx / d, -dy / d
        H[:, 1, 0], H[:, 1, 1], H[:, 1, 2] = dy / d2, -dx / d2, -1.0
        H[:, :, 3:] = -H[:, :, :2]
        idx = np.concatenate([np.tile(np.arange(STATE_DIM), (C, 1)),
                              np.stack([cols, cols + 1], axis=1)], axis=1)  # (C, 5)
        Pb = self.P[idx[:, :, None], idx[:, None, :]]  # (C, 5, 5)
        S = np.einsum("cij,cjk,clk->cil", H, Pb, H)[None] + R[:, None]
        y0 = z[:, None, 0] - zp[None, :, 0]
        y1 = wrap_angles(z[:, None, 1] - zp[None, :, 1])
        a, b, c, e = S[..., 0, 0], S[..., 0, 1], S[..., 1, 0], S[..., 1, 1]
        det = a * e - b * c
        with np.errstate(divide="ignore", invalid="ignore"):
            q = (e * y0 * y0 - (b + c) * y0 * y1 + a * y1 * y1) / det
        return np.asarray(np.where(det > 0.0, q, np.inf))

    def correct(self, stamp_ns: int, z: np.ndarray, R: np.ndarray, index: MapIndex,
                params: MatchParams) -> Correction:
        """Associate with the prior map and the state landmarks, update jointly,
        then manage landmarks (tentative, confirm, prune).

        Args:
            stamp_ns: scan stamp; z: (M, 2) ``[range_m, bearing_rad]``; R: (M, 2, 2).
            index: the localizer's map (used as the prior when this filter has none).
            params: association parameters.
        """
        out = Correction()
        prior = self._prior if self._prior is not None else (index if len(index.view) else None)
        xv = self.x[:STATE_DIM].copy()
        radius = params.max_range_m + params.search_margin_m
        # candidates: prior map (fixed) and state landmarks within range
        if prior is not None:
            pc = prior.within(xv[:2], radius)
            p_xy = prior.view.xy_m[pc]
            p_cov = None if prior.view.cov_m2 is None else prior.view.cov_m2[pc]
        else:
            pc = np.zeros(0, dtype=np.int64)
            p_xy = np.zeros((0, 2))
            p_cov = None
        n = self.n_landmarks
        lxy = self.x[STATE_DIM:].reshape(n, 2)
        sc = np.flatnonzero(np.hypot(lxy[:, 0] - xv[0], lxy[:, 1] - xv[1]) <= radius)
        q_prior = nis_matrix(xv, self.P[:STATE_DIM, :STATE_DIM], z, R, p_xy, p_cov)
        q_state = self._state_nis(z, R, sc)
        q = np.concatenate([q_prior, q_state], axis=1)
        assoc = associate(q, params.gate)
        out.unmatched = len(assoc.unmatched)
        out.ambiguous = len(assoc.ambiguous)
        out.conflicts = len(assoc.conflicts)
        n_prior = len(pc)
        matched_state: set[int] = set()
        rows_y, rows_h, rows_r, lm_cols = [], [], [], []
        for m, c, _ in assoc.pairs:
            if c < n_prior:
                lm_xy = p_xy[c]
                col = -1
            else:
                col = int(sc[c - n_prior])
                lm_xy = lxy[col]
                matched_state.add(col)
            dx, dy = lm_xy[0] - xv[0], lm_xy[1] - xv[1]
            d2 = dx * dx + dy * dy
            d = math.sqrt(d2)
            y = np.array([z[m, 0] - d, wrap_angle(z[m, 1] - (math.atan2(dy, dx) - xv[2]))])
            Hv = np.array([[-dx / d, -dy / d, 0.0], [dy / d2, -dx / d2, -1.0]])
            Rm = R[m]
            if col < 0 and p_cov is not None:
                Rm = Rm + Hv[:, :2] @ p_cov[c] @ Hv[:, :2].T
            rows_y.append(y)
            rows_h.append(Hv)
            rows_r.append(Rm)
            lm_cols.append(col)
            out.matched_ids.append(int(prior.view.ids[pc[c]]) if col < 0 and prior is not None
                                   else self._meta.ids[col])
        if rows_y:
            out.nis = self._joint_update(rows_y, rows_h, rows_r, lm_cols)
            out.matched = len(rows_y)
        self._manage(stamp_ns, z, R, assoc.unmatched, matched_state, sc, out)
        return out

    def _joint_update(self, ys: list[np.ndarray], Hvs: list[np.ndarray],
                      Rs: list[np.ndarray], cols: list[int]) -> list[float]:
        """One update with every matched observation; returns each one's NIS."""
        m = len(ys)
        state_cols = sorted({c for c in cols if c >= 0})
        pos = {c: STATE_DIM + 2 * k for k, c in enumerate(state_cols)}
        idx = np.array(list(range(STATE_DIM))
                       + [STATE_DIM + 2 * c + o for c in state_cols for o in (0, 1)])
        Hs = np.zeros((2 * m, idx.shape[0]))
        Rb = np.zeros((2 * m, 2 * m))
        y = np.zeros(2 * m)
        for k, (yk, Hv, Rk, c) in enumerate(zip(ys, Hvs, Rs, cols, strict=True)):
            r = slice(2 * k, 2 * k + 2)
            Hs[r, :STATE_DIM] = Hv
            if c >= 0:
                Hs[r, pos[c] : pos[c] + 2] = -Hv[:, :2]
            Rb[r, r] = Rk
            y[r] = yk
        PHt = self.P[:, idx] @ Hs.T  # (n, 2m)
        S = Hs @ PHt[idx, :] + Rb
        S = 0.5 * (S + S.T)
        nis = []
        for k in range(m):
            r = slice(2 * k, 2 * k + 2)
            nis.append(float(y[r] @ np.linalg.solve(S[r, r], y[r])))
        W = np.linalg.solve(S, PHt.T)  # (2m, n) = S^-1 (P H^T)^T
        self.x += PHt @ np.linalg.solve(S, y)
        self.x[PHI_RAD] = wrap_angle(float(self.x[PHI_RAD]))
        _rank_update(self.P, PHt, W)
        return nis

    def _manage(self, stamp_ns: int, z: np.ndarray, R: np.ndarray, unmatched: list[int],
                matched_state: set[int], near: np.ndarray, out: Correction) -> None:
        p = self.params
        meta = self._meta
        # visibility bookkeeping and pruning of confirmed landmarks
        xv = self.x[:STATE_DIM]
        prune: list[int] = []
        for col in near:
            c = int(col)
            if c in matched_state:
                meta.hits[c] += 1
                meta.misses[c] = 0
                continue
            j = STATE_DIM + 2 * c
            dx, dy = self.x[j] - xv[0], self.x[j + 1] - xv[1]
            rng = math.hypot(dx, dy)
            brg = wrap_angle(math.atan2(dy, dx) - xv[2])
            if rng <= p.new_landmark_max_range_m and abs(brg) <= p.visible_fov_rad:
                meta.misses[c] += 1
                if meta.misses[c] >= p.prune_expected and meta.hits[c] < p.keep_sightings:
                    prune.append(c)
        # tentative landmarks from unmatched observations
        horizon = stamp_ns - int(p.tentative_timeout_s * NS_PER_S)
        self._tentative = [t for t in self._tentative if t.last_seen_ns >= horizon]
        for m in unmatched:
            if not p.new_landmark_min_range_m <= z[m, 0] <= p.new_landmark_max_range_m:
                continue
            a = xv[2] + z[m, 1]
            w = np.array([xv[0] + z[m, 0] * math.cos(a), xv[1] + z[m, 0] * math.sin(a)])
            best, best_d = None, p.tentative_radius_m
            for t in self._tentative:
                dd = float(np.hypot(*(t.xy - w)))
                if dd <= best_d:
                    best, best_d = t, dd
            if best is None:
                self._tentative.append(_Tentative(w, 1, stamp_ns))
                continue
            if best.last_seen_ns == stamp_ns:
                continue  # one sighting per scan
            best.xy = best.xy + (w - best.xy) / (best.sightings + 1)
            best.sightings += 1
            best.last_seen_ns = stamp_ns
            if best.sightings >= p.confirm_sightings and self.n_landmarks < p.max_landmarks:
                self._augment(z[m], R[m])
                self._tentative.remove(best)
                out.added += 1
                self.confirmed += 1
        if prune:
            self._remove(prune)

    def _augment(self, z: np.ndarray, R: np.ndarray) -> None:
        """Add a landmark from one observation ``z`` (2,) with covariance ``R`` (2, 2)."""
        xv = self.x[:STATE_DIM]
        r, a = float(z[0]), float(xv[2] + z[1])
        ca, sa = math.cos(a), math.sin(a)
        lm = np.array([xv[0] + r * ca, xv[1] + r * sa])
        Gv = np.array([[1.0, 0.0, -r * sa], [0.0, 1.0, r * ca]])
        Gz = np.array([[ca, -r * sa], [sa, r * ca]])
        n = self.x.shape[0]
        P = np.zeros((n + 2, n + 2))
        P[:n, :n] = self.P
        cross = Gv @ self.P[:STATE_DIM, :]  # (2, n)
        P[n:, :n] = cross
        P[:n, n:] = cross.T
        P[n:, n:] = Gv @ self.P[:STATE_DIM, :STATE_DIM] @ Gv.T + Gz @ R @ Gz.T
        self.P = P
        self.x = np.concatenate([self.x, lm])
        self._meta.ids.append(self._next_id)
        self._meta.hits.append(1)
        self._meta.misses.append(0)
        self._next_id += 1

    def _remove(self, cols: list[int]) -> None:
        """Delete state landmarks (indices) from x, P and the bookkeeping."""
        drop = set(cols)
        keep_lm = [c for c in range(self.n_landmarks) if c not in drop]
        idx = np.array(list(range(STATE_DIM))
                       + [STATE_DIM + 2 * c + o for c in keep_lm for o in (0, 1)])
        self.x = self.x[idx]
        self.P = np.ascontiguousarray(self.P[np.ix_(idx, idx)])
        self._meta = _Meta([self._meta.ids[c] for c in keep_lm],
                           [self._meta.hits[c] for c in keep_lm],
                           [self._meta.misses[c] for c in keep_lm])
        self.pruned += len(drop)
