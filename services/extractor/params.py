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
from services.runtime.params import nested, param, vehicle_profile_param

SigmaUnit = Literal["arc_m", "normalised"]
IdentifyMode = Literal["sigma_max", "above_tr"]


@dataclass(frozen=True, slots=True)
class CssParams:
    """All tunables of segmentation, curvature scale space and persistence.

    The scale parameters ``sigma_min``, ``sigma_tr``, ``sigma_max`` are in metres of
    arc length when ``sigma_unit == "arc_m"`` and in the paper's normalised path
    length (s in [0, 1] over a segment) when ``sigma_unit == "normalised"``. Each
    field's unit and meaning is in its declaration (``natnav extractor --help``); why
    each default has its value is in docs/extractor.md.
    """

    # --- scale space (A3-A5)
    sigma_unit: SigmaUnit = param(
        "arc_m", "", "unit of the three sigmas: arc_m = metres of arc length, normalised = "
        "the paper's s in [0, 1] over a segment")
    sigma_min: float = param(0.10, "sigma_unit", "finest scale, where points are localised",
                             gt=0.0)
    sigma_tr: float = param(0.30, "sigma_unit", "identification threshold scale: with "
                            "identify = above_tr any extremum present at a scale >= sigma_tr "
                            "is identified (Section 2.2)", gt=0.0)
    sigma_max: float = param(0.40, "sigma_unit", "coarsest scale", gt=0.0)
    n_scales: int = param(8, "", "scales, geometric from sigma_min to sigma_max", ge=1)
    identify: IdentifyMode = param(
        "above_tr", "", "sigma_max: identify at the coarsest scale only; above_tr: every "
        "extremum present at some scale >= sigma_tr starts a track (Section 2.2)")
    resample_step_m: float = param(0.075, "m", "resampling step along the arc in arc_m mode",
                                   gt=0.0)
    resample_n: int = param(64, "samples", "samples per segment in normalised mode", ge=8)
    kernel_half_width_sigma: float = param(4.0, "sigma", "Gaussian kernel half-width "
                                           "(truncation)", ge=2.0)
    end_margin_sigma: float = param(1.0, "sigma", "extrema closer than this many sigmas (of "
                                    "their scale) to a segment end are ignored", ge=0.0)
    min_kappa_sigma: float = param(0.40, "", "sigma x |kappa| (dimensionless) an identified "
                                   "extremum needs")
    extremum_floor: float = param(1e-3, "", "sigma x |kappa| below which an extremum of the "
                                  "scale-space map is numerical noise")
    track_gate_sigma: float = param(1.0, "sigma", "tracking gate between adjacent scales, in "
                                    "sigmas of the coarser scale", gt=0.0)
    # --- segmentation (A1)
    min_range_m: float = param(0.5, "m", "closer returns are gaps", ge=0.0)
    max_range_m: float = param(30.0, "m", "returns at or beyond this are gaps (the paper used "
                               "returns < 30 m)", gt=0.0)
    seg_abs_m: float = param(0.30, "m", "absolute part of the break threshold on the distance "
                             "between consecutive points", gt=0.0)
    seg_rel: float = param(0.03, "fraction of range", "relative part of the break threshold "
                           "(times the smaller range of the two points)", ge=0.0)
    max_gap_beams: int = param(0, "beams", "invalid beams allowed inside a segment (0: any gap "
                               "splits)", ge=0)
    min_curve_points: int = param(7, "points", "fewest points of a curve segment (the extremum "
                                  "rule needs 5)", ge=5)
    # --- small isolated objects (poles, trunks)
    small_objects: bool = param(True, "", "small isolated segments (poles, trunks) become "
                                "point landmarks")
    small_extent_m: float = param(0.40, "m", "largest bounding-box diagonal of a small object",
                                  ge=0.0)
    small_min_points: int = param(2, "points", "fewest points of a small object", ge=1)
    # --- localisation refinement
    refine_corners: bool = param(True, "", "place a corner at the intersection of two lines "
                                 "fitted to the raw points either side")
    corner_fit_arc_m: float = param(1.0, "m", "arc length of raw points fitted on each side "
                                    "(plus always the two nearest points)", gt=0.0)
    corner_fit_max_points: int = param(10, "points", "most raw points fitted on each side",
                                       ge=2)
    corner_fit_split_p: float = param(0.01, "", "significance of the test that ends a side's "
                                      "line fit at a bend of its raw points (a weak corner next "
                                      "to the refined one); 0: never split", ge=0.0, lt=1.0)
    corner_fit_noise_m: float = param(0.01, "m", "least perpendicular noise std of the raw "
                                      "points assumed by that test (the residuals estimate it, "
                                      "badly from a few points)", gt=0.0)
    # --- noise model of the output covariance
    range_noise_m: float = param(0.03, "m", "range noise of a beam, in the output "
                                 "covariance", ge=0.0)
    bearing_noise_rad: float = param(math.radians(0.25), "rad", "bearing noise of a beam, in "
                                     "the output covariance", ge=0.0)
    loc_std_per_sigma: float = param(0.5, "", "isotropic localisation std of a corner per "
                                     "metre of sigma_min, in the output covariance", ge=0.0)
    # --- persistence over consecutive scans
    persist_k: int = param(2, "scans", "a dominant point becomes a landmark once seen in "
                           "persist_k of the last persist_n scans", ge=1)
    persist_n: int = param(2, "scans", "window of the persistence rule (2 of 2: this scan and "
                           "the one before, the paper's consecutive scans)", ge=1)
    assoc_gate_m: float = param(0.5, "m", "nearest-neighbour gate between a point and the "
                                "previous scans' points (moved by odometry)", gt=0.0)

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
            (0.0 <= self.corner_fit_split_p < 1.0, "0 <= corner_fit_split_p < 1"),
            (self.corner_fit_noise_m > 0.0, "corner_fit_noise_m > 0"),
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


@dataclass(frozen=True)
class ExtractorParams:
    """Every key of ``natnav extractor`` (besides the runtime's common ones)."""

    vehicle_profile: str = vehicle_profile_param(
        "its geometry gives the odometry motion between scans")
    publish_scale_space: bool = param(False, "", "also publish the whole scale-space map of "
                                      "every scan on scale_space (for plots; costly)")
    css: CssParams = nested(CssParams, "", "the CSS extractor (keys without prefix)")


#: Parameters with the paper's normalised path length as the unit of sigma.
NORMALISED_DEFAULTS = CssParams(
    sigma_unit="normalised", sigma_min=0.03, sigma_tr=0.08, sigma_max=0.15
)
