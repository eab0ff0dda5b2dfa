"""Parameters of the CSS extractor (Section 2.1.1 and Appendix A of the paper).

Every field has a unit in its name or its docstring; ``docs/extractor.md`` explains
each one with its default and why it has that value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import Literal

from services.extractor.errors import ExtractorError

SigmaUnit = Literal["arc_m", "normalised"]
IdentifyMode = Literal["sigma_max", "above_tr"]


@dataclass(frozen=True, slots=True)
class CssParams:
    """All tunables of segmentation, curvature scale space and persistence.

    The scale parameters ``sigma_min``, ``sigma_tr``, ``sigma_max`` are in metres of
    arc length when ``sigma_unit == "arc_m"`` and in the paper's normalised path
    length (s in [0, 1] over a segment) when ``sigma_unit == "normalised"``.
    """

    # --- scale space (A3-A5)
    sigma_unit: SigmaUnit = "arc_m"
    sigma_min: float = 0.10
    sigma_tr: float = 0.30
    sigma_max: float = 0.40
    n_scales: int = 8
    #: "sigma_max": identify at the coarsest scale only; "above_tr": every extremum
    #: present at some scale >= sigma_tr starts a track (the paper's Section 2.2).
    identify: IdentifyMode = "above_tr"
    #: resampling step along the arc (m) in "arc_m" mode.
    resample_step_m: float = 0.075
    #: samples per segment in "normalised" mode (s = 0, 1/(N-1), ..., 1).
    resample_n: int = 64
    #: kernel half-width in sigmas (truncation of the Gaussian).
    kernel_half_width_sigma: float = 4.0
    #: extrema closer than this many sigmas (of their scale) to a segment end are ignored.
    end_margin_sigma: float = 1.0
    #: an identified extremum needs sigma_arc * |kappa| >= this (dimensionless).
    min_kappa_sigma: float = 0.40
    #: an extremum of the scale-space map needs sigma_arc * |kappa| >= this.
    extremum_floor: float = 1e-3
    #: tracking gate between adjacent scales, in sigmas of the coarser scale.
    track_gate_sigma: float = 1.0
    # --- segmentation (A1)
    min_range_m: float = 0.5
    max_range_m: float = 30.0
    seg_abs_m: float = 0.30
    seg_rel: float = 0.03
    #: invalid beams allowed inside a segment (0: any gap splits).
    max_gap_beams: int = 0
    min_curve_points: int = 7
    # --- small isolated objects (poles, trunks)
    small_objects: bool = True
    small_extent_m: float = 0.40
    small_min_points: int = 2
    # --- localisation refinement
    refine_corners: bool = True
    corner_fit_arc_m: float = 1.0
    corner_fit_max_points: int = 10
    # --- noise model of the output covariance
    range_noise_m: float = 0.03
    bearing_noise_rad: float = math.radians(0.25)
    loc_std_per_sigma: float = 0.5
    # --- persistence over consecutive scans (k of n; 1 of 1 = every point is published).
    # Off by default: on the ACFR runs it removes a quarter of the points (2.7 vs 3.5 per
    # scan) and raised the peak error from 0.17 to 0.71 m (map run 1, run 2); the map
    # builder's min_sightings and the localizer's gate already reject transient points
    # (docs/demo.md, "Real data").
    persist_k: int = 1
    persist_n: int = 1
    assoc_gate_m: float = 0.5

    def __post_init__(self) -> None:
        checks = [
            (self.sigma_unit in ("arc_m", "normalised"), "sigma_unit"),
            (self.identify in ("sigma_max", "above_tr"), "identify"),
            (0.0 < self.sigma_min <= self.sigma_tr <= self.sigma_max, "0 < sigma_min <= sigma_tr <= sigma_max"),
            (self.n_scales >= 2 or self.sigma_min == self.sigma_max, "n_scales >= 2"),
            (self.n_scales >= 1, "n_scales >= 1"),
            (self.resample_step_m > 0.0, "resample_step_m > 0"),
            (self.resample_n >= 8, "resample_n >= 8"),
            (self.kernel_half_width_sigma >= 2.0, "kernel_half_width_sigma >= 2"),
            (self.end_margin_sigma >= 0.0, "end_margin_sigma >= 0"),
            (self.track_gate_sigma > 0.0, "track_gate_sigma > 0"),
            (0.0 <= self.min_range_m < self.max_range_m, "0 <= min_range_m < max_range_m"),
            (self.seg_abs_m > 0.0 and self.seg_rel >= 0.0, "segmentation thresholds"),
            (self.max_gap_beams >= 0, "max_gap_beams >= 0"),
            (self.min_curve_points >= 5, "min_curve_points >= 5"),
            (self.small_extent_m >= 0.0 and self.small_min_points >= 1, "small objects"),
            (self.corner_fit_max_points >= 2 and self.corner_fit_arc_m > 0, "corner fit"),
            (self.range_noise_m >= 0 and self.bearing_noise_rad >= 0, "noise"),
            (self.loc_std_per_sigma >= 0, "loc_std_per_sigma >= 0"),
            (1 <= self.persist_k <= self.persist_n, "1 <= persist_k <= persist_n"),
            (self.assoc_gate_m > 0.0, "assoc_gate_m > 0"),
        ]
        for ok, what in checks:
            if not ok:
                raise ExtractorError(f"invalid CssParams: {what}")

    def sigmas(self) -> tuple[float, ...]:
        """The scales, fine to coarse, geometrically spaced (unit: ``sigma_unit``)."""
        return _sigmas(self.sigma_min, self.sigma_max, self.n_scales)

    def with_(self, **changes: object) -> CssParams:
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)  # type: ignore[arg-type]


@lru_cache(maxsize=64)
def _sigmas(sigma_min: float, sigma_max: float, n_scales: int) -> tuple[float, ...]:
    if n_scales == 1:
        return (sigma_min,)
    ratio = (sigma_max / sigma_min) ** (1.0 / (n_scales - 1))
    return tuple(sigma_min * ratio**j for j in range(n_scales))


#: Parameters with the paper's normalised path length as the unit of sigma.
NORMALISED_DEFAULTS = CssParams(
    sigma_unit="normalised", sigma_min=0.03, sigma_tr=0.08, sigma_max=0.15
)
