"""A1: validity of beams and segmentation of a scan at range discontinuities (pure)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.extractor.errors import ExtractorError
from services.extractor.params import CssParams

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]


@dataclass(frozen=True, slots=True)
class Segments:
    """The valid points of a scan cut into segments.

    Point arrays have shape (M,) (M valid beams, in beam order). Segment ``i`` is the
    slice ``starts[i]:ends[i]`` of them. Coordinates are in the laser frame (m).
    """

    x_m: FloatArray
    y_m: FloatArray
    range_m: FloatArray
    bearing_rad: FloatArray
    beam: IntArray
    starts: IntArray
    ends: IntArray
    #: (M-1,) distance between consecutive valid points (m)
    step_m: FloatArray


def check_scan(ranges_m: npt.ArrayLike, angles_rad: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Validate: two 1-D arrays of equal length N, finite angles. Returns float64
    copies/views. Raises :class:`ExtractorError` on a wrong shape, a size mismatch or
    a non-finite angle."""
    r, a = check_shapes(ranges_m, angles_rad)
    if not np.all(np.isfinite(a)):
        raise ExtractorError("angles must be finite")
    return r, a


def check_shapes(ranges_m: npt.ArrayLike, angles_rad: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """:func:`check_scan` without the finiteness of the angles (the compiled kernel
    checks them itself)."""
    try:
        r = np.asarray(ranges_m, dtype=np.float64)
        a = np.asarray(angles_rad, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ExtractorError(f"scan arrays are not numeric: {exc}") from exc
    if r.ndim != 1 or a.ndim != 1:
        raise ExtractorError(f"ranges and angles must be 1-D, got shapes {r.shape}, {a.shape}")
    if r.shape != a.shape:
        raise ExtractorError(f"ranges ({r.size}) and angles ({a.size}) differ in size")
    return r, a


def valid_mask(ranges_m: FloatArray, params: CssParams) -> npt.NDArray[np.bool_]:
    """True for usable beams: > 0, >= min_range_m and < max_range_m (NaN and inf fail)."""
    ok = (ranges_m >= params.min_range_m) & (ranges_m < params.max_range_m)
    if params.min_range_m <= 0.0:
        ok &= ranges_m > 0.0
    return ok


def segment_scan(ranges_m: FloatArray, angles_rad: FloatArray, params: CssParams) -> Segments:
    """Cut the valid beams into segments (A1).

    Consecutive valid beams j-1, j belong to one segment when at most
    ``max_gap_beams`` invalid beams lie between them and the distance between their
    points is at most ``seg_abs_m + seg_rel * min(r_{j-1}, r_j)``.
    """
    ok = valid_mask(ranges_m, params)
    beam = ok.nonzero()[0]
    r = ranges_m[beam]
    b = angles_rad[beam]
    x = r * np.cos(b)
    y = r * np.sin(b)
    m = beam.size
    if m == 0:
        empty = np.zeros(0, dtype=np.intp)
        return Segments(x, y, r, b, beam, empty, empty, np.zeros(0))
    gap = np.diff(beam) - 1
    dx = x[1:] - x[:-1]
    dy = y[1:] - y[:-1]
    step = np.sqrt(dx * dx + dy * dy)
    thresh = params.seg_abs_m + params.seg_rel * np.minimum(r[1:], r[:-1])
    brk = (gap > params.max_gap_beams) | (step > thresh)
    cut = brk.nonzero()[0] + 1
    starts = np.concatenate(([0], cut)).astype(np.intp)
    ends = np.concatenate((cut, [m])).astype(np.intp)
    return Segments(x, y, r, b, beam, starts, ends, step)
