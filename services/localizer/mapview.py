"""An immutable view of map landmarks used for association (arrays, no database)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class MapView:
    """Landmarks in the world frame.

    Attributes:
        xy_m: (N, 2) positions (x east, y north).
        cov_m2: (N, 2, 2) position covariances, or None for an exact map.
        ids: (N,) int64 landmark ids.
        version: map version this view was taken from (0 if unknown).
        kind: (N,) int64 the map's kind codes (0 corner, 1 pole / point, ...), or None.
        exist_prob: (N,) float in [0, 1], probability that each landmark is there, or
            None (unknown: all 1).
    """

    xy_m: np.ndarray
    cov_m2: np.ndarray | None
    ids: np.ndarray
    version: int = 0
    kind: np.ndarray | None = None
    exist_prob: np.ndarray | None = None

    @staticmethod
    def from_arrays(
        xy_m: np.ndarray, cov_m2: np.ndarray | None = None, ids: np.ndarray | None = None,
        version: int = 0, kind: np.ndarray | None = None, exist_prob: np.ndarray | None = None,
    ) -> MapView:
        """Build a view, checking shapes; ids default to 0..N-1."""
        xy = np.asarray(xy_m, dtype=float).reshape(-1, 2)
        n = xy.shape[0]
        cov = None if cov_m2 is None else np.asarray(cov_m2, dtype=float).reshape(n, 2, 2)
        idv = np.arange(n, dtype=np.int64) if ids is None else np.asarray(ids, dtype=np.int64)
        if idv.shape != (n,):
            raise ValueError(f"ids must have shape ({n},), got {idv.shape}")
        kv = None if kind is None else np.asarray(kind, dtype=np.int64).reshape(n)
        ev = None if exist_prob is None else np.asarray(exist_prob, dtype=float).reshape(n)
        return MapView(xy, cov, idv, version, kv, ev)

    @staticmethod
    def empty() -> MapView:
        """A map with no landmarks."""
        return MapView.from_arrays(np.zeros((0, 2)))

    def __len__(self) -> int:
        return int(self.xy_m.shape[0])


class MapIndex:
    """A k-d tree over a :class:`MapView` for radius look-ups around the vehicle."""

    def __init__(self, view: MapView) -> None:
        self.view = view
        self._tree = cKDTree(view.xy_m) if len(view) else None

    def within(self, centre_xy_m: np.ndarray, radius_m: float) -> np.ndarray:
        """Indices (into the view) of landmarks within ``radius_m`` of the centre."""
        if self._tree is None:
            return np.zeros(0, dtype=np.int64)
        idx = self._tree.query_ball_point(np.asarray(centre_xy_m, dtype=float), radius_m)
        return np.asarray(sorted(idx), dtype=np.int64)
