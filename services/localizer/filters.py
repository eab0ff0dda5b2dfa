"""Filter backends used by :class:`~services.localizer.core.Localizer`.

:class:`MapFilter` is the paper's localizer: a 3-state EKF against a fixed map.
Both backends share one interface: ``predict``, ``correct``, ``pose``, ``cov``, ``reset``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from protocol.vehicle import VehicleGeometry
from services.localizer.association import associate, nis_matrix
from services.localizer.ekf import innovation, observe, predict, update
from services.localizer.mapview import MapIndex
from services.localizer.model import STATE_DIM


@dataclass(frozen=True)
class MatchParams:
    """Association parameters.

    Attributes:
        gate: NIS threshold (chi-square, 2 dof) computed from the gate probability.
        max_range_m: observations farther than this are not used (paper: 30 m).
        search_margin_m: extra radius when fetching candidate landmarks.
    """

    gate: float
    max_range_m: float = 30.0
    search_margin_m: float = 3.0


@dataclass
class Correction:
    """What one scan's correction did.

    Attributes:
        nis: NIS of each applied update, in order.
        matched: number of observations used.
        unmatched: observations that gated with no landmark.
        ambiguous: observations that gated with two or more landmarks (not used).
        conflicts: observations that lost their landmark to a better observation.
        added: landmarks added to the state (SLAM only).
        matched_ids: ids of the landmarks used.
    """

    nis: list[float] = field(default_factory=list)
    matched: int = 0
    unmatched: int = 0
    ambiguous: int = 0
    conflicts: int = 0
    added: int = 0
    matched_ids: list[int] = field(default_factory=list)

    @property
    def rejected(self) -> int:
        """Observations not used (unmatched + ambiguous + conflicts)."""
        return self.unmatched + self.ambiguous + self.conflicts


class FilterBackend(Protocol):
    """The interface shared by :class:`MapFilter` and the SLAM filter."""

    @property
    def pose(self) -> np.ndarray: ...
    @property
    def cov(self) -> np.ndarray: ...
    def reset(self, x: np.ndarray, P: np.ndarray) -> None: ...
    def predict(
        self, v_axle_mps: float, steer_rad: float, dt_s: float, geom: VehicleGeometry,
        Q: np.ndarray,
    ) -> None: ...
    def correct(
        self, stamp_ns: int, z: np.ndarray, R: np.ndarray, index: MapIndex, params: MatchParams
    ) -> Correction: ...
    def healthy(self) -> bool: ...


class MapFilter:
    """The 3-state EKF of the paper: pose of the laser point against a fixed map."""

    def __init__(self, x0: np.ndarray, P0: np.ndarray) -> None:
        self.x = np.asarray(x0, dtype=float).copy()
        self.P = np.asarray(P0, dtype=float).copy()

    @property
    def pose(self) -> np.ndarray:
        """(3,) laser-point pose ``[x_m, y_m, phi_rad]``."""
        return self.x

    @property
    def cov(self) -> np.ndarray:
        """(3, 3) pose covariance."""
        return self.P

    def reset(self, x: np.ndarray, P: np.ndarray) -> None:
        """Replace the state and covariance."""
        self.x = np.asarray(x, dtype=float).copy()
        self.P = np.asarray(P, dtype=float).copy()

    def healthy(self) -> bool:
        """True when the state and covariance are finite."""
        return bool(np.all(np.isfinite(self.x)) and np.all(np.isfinite(self.P)))

    def predict(
        self, v_axle_mps: float, steer_rad: float, dt_s: float, geom: VehicleGeometry,
        Q: np.ndarray,
    ) -> None:
        """Eq. 2 prediction over ``dt_s`` with the axle speed and steering held."""
        self.x, self.P = predict(self.x, self.P, v_axle_mps, steer_rad, dt_s, geom, Q)

    def correct(
        self, stamp_ns: int, z: np.ndarray, R: np.ndarray, index: MapIndex, params: MatchParams
    ) -> Correction:
        """Associate the scan's observations with the map and update sequentially.

        Args:
            stamp_ns: scan stamp (unused by the fixed-map filter).
            z: (M, 2) ``[range_m, bearing_rad]``; R: (M, 2, 2).
            index: map index; params: association parameters.
        """
        out = Correction()
        view = index.view
        cand = index.within(self.x[:2], params.max_range_m + params.search_margin_m)
        xy = view.xy_m[cand]
        cov = None if view.cov_m2 is None else view.cov_m2[cand]
        q = nis_matrix(self.x, self.P[:STATE_DIM, :STATE_DIM], z, R, xy, cov)
        assoc = associate(q, params.gate)
        out.unmatched = len(assoc.unmatched)
        out.ambiguous = len(assoc.ambiguous)
        out.conflicts = len(assoc.conflicts)
        for m, n, _ in assoc.pairs:
            z_pred, H = observe(self.x, xy[n])
            y = innovation(z[m], z_pred)
            R_eff = R[m]
            if cov is not None:
                Hl = -H[:, :2]
                R_eff = R_eff + Hl @ cov[n] @ Hl.T
            res = update(self.x, self.P, y, H, R_eff)
            if res.nis > params.gate:  # moved out of the gate after earlier updates
                out.unmatched += 1
                continue
            self.x, self.P = res.x, res.P
            out.nis.append(res.nis)
            out.matched += 1
            out.matched_ids.append(int(view.ids[cand[n]]))
        return out
