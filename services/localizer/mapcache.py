"""The localizer node's map cache (pure: positions and versions in, decisions out).

The node asks the map service for a disc ahead of the vehicle and keeps it; a new
query is due when the vehicle's look-ahead point leaves the inner part of the cached
disc, or when a reply (or a whole-map update) carries another map version.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.localizer.mapview import MapView
from services.runtime.params import param


@dataclass(frozen=True)
class CacheParams:
    """Attributes:
        radius_m: radius of the region asked for.
        lookahead_m: the region is centred this far ahead of the laser.
        refresh_m: a new query when the look-ahead point is farther than this from the
            cached centre.
    """

    radius_m: float = param(80.0, "m", "radius of the map region asked for", gt=0.0)
    lookahead_m: float = param(20.0, "m", "the region is centred this far ahead of the "
                               "laser", ge=0.0)
    refresh_m: float = param(20.0, "m", "a new region is asked for when the look-ahead point "
                             "is farther than this from the cached centre", gt=0.0)


class MapCache:
    """Holds the landmarks of the last region (or whole map) and its version."""

    def __init__(self, params: CacheParams | None = None) -> None:
        self.params = params or CacheParams()
        self.view = MapView.empty()
        self.centre_xy: np.ndarray | None = None
        self.whole = False
        self.version_changes = 0

    @property
    def version(self) -> int:
        """Version of the cached landmarks (0 before the first reply)."""
        return self.view.version

    def lookahead(self, pose: np.ndarray) -> np.ndarray:
        """(2,) point ``lookahead_m`` ahead of a pose (3,)."""
        d = self.params.lookahead_m
        return np.array([pose[0] + d * math.cos(pose[2]), pose[1] + d * math.sin(pose[2])])

    def due(self, pose: np.ndarray) -> tuple[float, float, float] | None:
        """``(centre_x_m, centre_y_m, radius_m)`` of the query to make now, or None."""
        if self.whole:
            return None
        c = self.lookahead(pose)
        if self.centre_xy is not None and float(np.hypot(*(c - self.centre_xy))) <= self.params.refresh_m:
            return None
        return float(c[0]), float(c[1]), self.params.radius_m

    def store(self, view: MapView, centre_xy: tuple[float, float] | None) -> bool:
        """Keep a reply (``centre_xy`` None = the whole map); True when the version changed."""
        changed = view.version != self.view.version and self.view.version != 0
        if changed:
            self.version_changes += 1
        self.view = view
        self.whole = centre_xy is None
        self.centre_xy = None if centre_xy is None else np.array(centre_xy, dtype=float)
        return changed

    def invalidate(self) -> None:
        """Forget the region so that the next :meth:`due` asks again (e.g. new version)."""
        self.centre_xy = None
        self.whole = False

    def provider(self, pose: np.ndarray) -> MapView:
        """The :data:`~services.localizer.core.MapProvider` the Localizer calls."""
        return self.view
