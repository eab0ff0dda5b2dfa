"""Persistence of dominant points over consecutive scans (Section 2.2, last paragraph).

A dominant point becomes a landmark once it has been seen in ``persist_k`` of the last
``persist_n`` scans (this one included). Points of earlier scans are carried into the
current laser frame with the odometry motion between scans and associated by nearest
neighbour within ``assoc_gate_m`` (same kind only). Pure: no clock, no I/O.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import numpy.typing as npt

from services.extractor.params import CssParams
from services.extractor.types import DominantPoint, Landmark

FloatArray = npt.NDArray[np.float64]
Motion = tuple[float, float, float]


def move_points(xy: FloatArray, motion: Motion) -> FloatArray:
    """Express points (K, 2) of the previous laser frame in the current one.

    ``motion`` = (dx_m, dy_m, dphi_rad): the pose of the current laser frame in the
    previous one. p_now = R(-dphi) (p_prev - [dx, dy]).
    """
    dx, dy, dphi = motion
    c, s = math.cos(dphi), math.sin(dphi)
    tx = xy[:, 0] - dx
    ty = xy[:, 1] - dy
    return np.column_stack((c * tx + s * ty, -s * tx + c * ty))


class PersistenceTracker:
    """k-of-n persistence filter over scans. Memory: at most n-1 past scans of points."""

    def __init__(self, params: CssParams) -> None:
        self._p = params
        # past scans, newest last: (xy (K, 2) in the current frame, is_point (K,))
        self._past: deque[tuple[FloatArray, npt.NDArray[np.bool_]]] = deque(maxlen=max(params.persist_n - 1, 0))

    def reset(self) -> None:
        """Forget all past scans (e.g. after a gap in the data)."""
        self._past.clear()

    def update(self, points: list[DominantPoint], motion: Motion = (0.0, 0.0, 0.0)) -> list[Landmark]:
        """Add one scan; return its points seen in >= k of the last n scans.

        ``motion``: (dx_m, dy_m, dphi_rad) of the laser frame since the previous scan,
        expressed in the previous laser frame (from odometry).
        """
        if not all(math.isfinite(v) for v in motion):
            self.reset()
            motion = (0.0, 0.0, 0.0)
        self._past = deque(
            ((move_points(xy, motion), kind) for xy, kind in self._past), maxlen=self._past.maxlen
        )
        xy = np.array([[q.x_m, q.y_m] for q in points], dtype=np.float64).reshape(-1, 2)
        is_pt = np.array([q.kind == "point" for q in points], dtype=bool)
        count = np.ones(len(points), dtype=np.intp)
        gate2 = self._p.assoc_gate_m**2
        for pxy, pkind in self._past:
            if pxy.shape[0] == 0 or xy.shape[0] == 0:
                continue
            d2 = ((xy[:, None, :] - pxy[None, :, :]) ** 2).sum(axis=2)
            d2 = np.where(is_pt[:, None] == pkind[None, :], d2, np.inf)
            count += d2.min(axis=1) <= gate2
        if self._past.maxlen:
            self._past.append((xy, is_pt))
        k = self._p.persist_k
        return [Landmark(q, int(c)) for q, c in zip(points, count, strict=True) if c >= k]
