"""Result types of the extractor: dominant points, landmarks, the scale-space map."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
Kind = Literal["corner", "point"]


@dataclass(frozen=True, slots=True)
class DominantPoint:
    """One dominant point of one scan, in the LASER frame (x forward, y left).

    ``cov_xy`` is the 2x2 covariance of (x_m, y_m) in m^2. ``sigma_identified`` is the
    scale (unit of ``CssParams.sigma_unit``) at which the point was identified, NaN for
    ``kind == "point"`` (small isolated objects). ``kappa_abs`` is |curvature| in 1/m at
    sigma_min (0 for points). ``s`` is the normalised path length of the point on its
    segment in [0, 1].
    """

    x_m: float
    y_m: float
    range_m: float
    bearing_rad: float
    cov_xy: FloatArray
    sigma_identified: float
    kappa_abs: float
    segment_id: int
    kind: Kind
    s: float = 0.0


@dataclass(frozen=True, slots=True)
class Landmark:
    """A dominant point confirmed over consecutive scans (seen in ``persistence`` of the
    last ``CssParams.persist_n`` scans, this one included)."""

    point: DominantPoint
    persistence: int


@dataclass(frozen=True, slots=True)
class SegmentScaleSpace:
    """The scale-space map of one curve segment (Fig. 4 of the paper).

    ``s_at_scale[j]`` holds the normalised path length s in [0, 1] of every |kappa|
    extremum at scale ``sigmas[j]``; ``kappa_at_scale[j]`` their |kappa| (1/m).
    ``x_m``, ``y_m`` are the raw points of the segment (laser frame), ``s_raw`` their s.
    """

    segment_id: int
    length_m: float
    sigmas: tuple[float, ...]
    s_at_scale: list[FloatArray]
    kappa_at_scale: list[FloatArray]
    x_m: FloatArray
    y_m: FloatArray
    s_raw: FloatArray
    s_grid: FloatArray = field(default_factory=lambda: np.zeros(0))
    kappa_grid: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))


@dataclass(frozen=True, slots=True)
class ExtractionResult:
    """Output of :func:`services.extractor.core.extract`."""

    points: list[DominantPoint]
    n_segments: int = 0
    scale_space: list[SegmentScaleSpace] | None = None
