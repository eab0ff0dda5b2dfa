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


#: one scan's points as the tracker keeps them: (x_m, y_m, is_point) in the current frame
_Kept = list[tuple[float, float, bool]]


class PersistenceTracker:
    """k-of-n persistence filter over scans. Memory: at most n-1 past scans of points.

    A scan has a few to a few tens of points and the window n-1 past scans, so the
    association is plain Python (numpy's per-call overhead would dominate)."""

    def __init__(self, params: CssParams) -> None:
        self._p = params
        # past scans, newest last, in the current laser frame
        self._past: deque[_Kept] = deque(maxlen=max(params.persist_n - 1, 0))

    def reset(self) -> None:
        """Forget all past scans (e.g. after a gap in the data)."""
        self._past.clear()

    def update(self, points: list[DominantPoint], motion: Motion = (0.0, 0.0, 0.0)) -> list[Landmark]:
        """Add one scan; return its points seen in >= k of the last n scans (each past
        scan counts once when it has a point of the same kind within assoc_gate_m).

        ``motion``: (dx_m, dy_m, dphi_rad) of the laser frame since the previous scan,
        expressed in the previous laser frame (from odometry); see :func:`move_points`.
        """
        dx, dy, dphi = motion
        if not (math.isfinite(dx) and math.isfinite(dy) and math.isfinite(dphi)):
            self.reset()
            dx = dy = dphi = 0.0
        c, s = math.cos(dphi), math.sin(dphi)
        past = [[(c * (x - dx) + s * (y - dy), c * (y - dy) - s * (x - dx), k) for x, y, k in scan]
                for scan in self._past]
        cur = [(q.x_m, q.y_m, q.kind == "point") for q in points]
        gate2 = self._p.assoc_gate_m**2
        k_min = self._p.persist_k
        out = []
        for q, (x, y, kind) in zip(points, cur, strict=True):
            count = 1
            for scan in past:
                for px, py, pk in scan:
                    if pk == kind and (x - px) * (x - px) + (y - py) * (y - py) <= gate2:
                        count += 1
                        break
            if count >= k_min:
                out.append(Landmark(q, count))
        self._past = deque(past, maxlen=self._past.maxlen)
        if self._past.maxlen:
            self._past.append(cur)
        return out
