"""The CSS natural landmark extractor of one scan (Section 2.1.1): pure, no I/O.

``extract(ranges_m, angles_rad, params)`` segments the scan (A1), runs the curvature
scale space on every curve segment (A2-A5) and turns small isolated segments into
point landmarks. Angles are in the LASER frame (x forward, y left, CCW from x).

Two implementations give the same points: this module's numpy path (the reference,
checked against tests/css_oracle.py) and the compiled kernel of
:mod:`services.extractor.compiled` (one C call per scan, used when it is built).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import numpy.typing as npt

from services.extractor import compiled, css
from services.extractor.errors import ExtractorError
from services.extractor.params import CssParams
from services.extractor.poles import circle_centre, pole_extra_std_m, radius_ambiguity_std_m
from services.extractor.refine import (
    SMALL_BATCH,
    covariance_one,
    covariance_xy,
    refine_corners,
    refine_one,
)
from services.extractor.segment import Segments, check_scan, check_shapes, segment_scan
from services.extractor.types import (
    DominantPoint,
    ExtractionResult,
    SegmentScaleSpace,
)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]

DEFAULT_PARAMS = CssParams()
#: "auto": the compiled kernel when built (and no scale-space map is asked for), else
#: numpy; "numpy": the reference path; "compiled": the kernel or RuntimeError.
Impl = Literal["auto", "numpy", "compiled"]


def extract(
    ranges_m: npt.ArrayLike,
    angles_rad: npt.ArrayLike,
    params: CssParams = DEFAULT_PARAMS,
    *,
    want_scale_space: bool = False,
    impl: Impl = "auto",
) -> ExtractionResult:
    """Dominant points of one scan.

    ranges_m: (N,) float, metres; NaN, <= 0, < min_range_m or >= max_range_m are gaps.
    angles_rad: (N,) bearing of each beam in the laser frame (finite).
    Returns an :class:`ExtractionResult` (empty when no beam is usable). Raises
    :class:`ExtractorError` for arrays of the wrong dimension or unequal sizes.
    ``want_scale_space`` (the Fig. 4 map per segment) runs the numpy path.
    """
    if impl != "numpy" and not want_scale_space and (impl == "compiled" or compiled.available()):
        return compiled.extract_compiled(*check_shapes(ranges_m, angles_rad), params)
    if impl == "compiled" and want_scale_space:
        raise ExtractorError("the compiled kernel gives no scale-space map (use impl='numpy')")
    r, a = check_scan(ranges_m, angles_rad)
    segs = segment_scan(r, a, params)
    nseg = int(segs.starts.size)
    if nseg == 0:
        return ExtractionResult([], 0, [] if want_scale_space else None)
    curve, small = classify(segs, params)
    points: list[DominantPoint] = []
    spaces: list[SegmentScaleSpace] | None = [] if want_scale_space else None
    if curve.size:
        points += _css_points(segs, curve, params, spaces)
    if small.size:
        points += small_points(r, a, segs, small.tolist(), params)
    return ExtractionResult(points, nseg, spaces)


def classify(segs: Segments, params: CssParams) -> tuple[IntArray, IntArray]:
    """Indices of the curve segments (>= min_curve_points, not small) and of the small
    ones (bounding-box diagonal <= small_extent_m, >= small_min_points), both sorted."""
    npts = segs.ends - segs.starts
    if not params.small_objects:
        return np.flatnonzero(npts >= params.min_curve_points), np.zeros(0, dtype=np.intp)
    small = (_extent(segs) <= params.small_extent_m) & (npts >= params.small_min_points)
    return np.flatnonzero((npts >= params.min_curve_points) & ~small), np.flatnonzero(small)


def _extent(segs: Segments) -> FloatArray:
    """Diagonal of the axis-aligned bounding box of every segment (m)."""
    st = segs.starts
    dx = np.maximum.reduceat(segs.x_m, st) - np.minimum.reduceat(segs.x_m, st)
    dy = np.maximum.reduceat(segs.y_m, st) - np.minimum.reduceat(segs.y_m, st)
    return np.asarray(np.sqrt(dx * dx + dy * dy))


def small_points(
    ranges_m: FloatArray,
    angles_rad: FloatArray,
    segs: Segments,
    idx: list[int],
    params: CssParams,
) -> list[DominantPoint]:
    """Point landmarks at the centre of the small segments ``idx`` that are isolated:
    both neighbour beams invalid or farther than the segment's nearest point (not at
    the edge of the scan). Poles, trunks: the centre of the circle through the hits by
    :func:`services.extractor.poles.circle_centre` (unbiased over the beam phase; see
    its docstring). Covariance: the polar range/bearing noise plus
    :func:`services.extractor.poles.pole_extra_std_m` of the range D and the fitted
    radius R: across the ray (D Delta / sqrt(12))^2, the spread of a uniform error over
    one beam spacing Delta, along it the larger of that and the radius ambiguity
    (:func:`services.extractor.poles.radius_ambiguity_std_m`), and on both (0.15 R)^2,
    the view-dependent centre of a real trunk. A few segments per scan: plain Python.
    """
    out = []
    n = ranges_m.size
    lo_ok, hi_ok = params.min_range_m, params.max_range_m
    for sid in idx:
        st, en = int(segs.starts[sid]), int(segs.ends[sid])
        near = float(segs.range_m[st:en].min())
        b0, b1 = int(segs.beam[st]), int(segs.beam[en - 1])
        free = b0 >= 1 and b1 + 1 < n
        for beam in (b0 - 1, b1 + 1) if free else ():
            rb = float(ranges_m[beam])
            if lo_ok <= rb < hi_ok and rb > 0.0 and rb <= near:
                free = False
                break
        if not free:
            continue
        th = angles_rad[b0 - 1 : b1 + 2].tolist()
        if th[-1] < th[0]:
            th.reverse()
            rr, bb = segs.range_m[st:en][::-1].tolist(), segs.bearing_rad[st:en][::-1].tolist()
        else:
            rr, bb = segs.range_m[st:en].tolist(), segs.bearing_rad[st:en].tolist()
        spacing = 0.5 * (th[1] - th[0] + th[-1] - th[-2])
        rng, brg, radius = circle_centre(rr, bb, spacing)
        along, across = pole_extra_std_m(rng, radius, spacing, radius_ambiguity_std_m(rr, bb, spacing))
        cov = covariance_one(rng, brg, across, params, along)
        out.append(
            DominantPoint(rng * math.cos(brg), rng * math.sin(brg), rng, brg, cov, math.nan, 0.0, sid, "point", 0.5)
        )
    return out


def _css_points(
    segs: Segments,
    curve: IntArray,
    params: CssParams,
    spaces: list[SegmentScaleSpace] | None,
) -> list[DominantPoint]:
    rs = css.resample(segs.x_m, segs.y_m, segs.step_m, segs.starts, segs.ends, curve, params)
    if rs.n.size == 0:
        return []
    x1, y1, x2, y2 = css.derivatives(rs, params)
    kabs, ext, strong = css.kappa_extrema(x1, y1, x2, y2, rs, params)
    tracks = css.track(ext, kabs, strong, rs.sseg, params, rs.sigma_samples)
    if spaces is not None:
        spaces += _scale_space(segs, rs, ext, kabs, params)
    if not tracks:
        return []
    return _localise(segs, rs, kabs, tracks, params)


def _localise(
    segs: Segments,
    rs: css.Resampled,
    kabs: FloatArray,
    tracks: list[css.Track],
    params: CssParams,
) -> list[DominantPoint]:
    """Dominant points from the tracks' samples at sigma_min: sub-sample |kappa| peak
    (parabola through three samples), read on the raw polyline, corner refinement,
    covariance. A few points are done one by one in Python (cheaper than numpy's
    per-call overhead), many at once with numpy; both give the same points."""
    if len(tracks) <= SMALL_BATCH:
        return [_localise_one(segs, rs, kabs, t, params) for t in tracks]
    pos = np.array([t.pos for t in tracks], dtype=np.intp)
    ident = [t.scale_idx for t in tracks]
    k = rs.sseg[pos]
    k0 = kabs[:, 0]
    a0, a1, a2 = k0[pos - 1], k0[pos], k0[pos + 1]
    den = a0 - 2.0 * a1 + a2
    peak = den < 0.0
    delta = np.minimum(np.maximum(0.5 * (a0 - a2) / np.where(peak, den, -1.0), -0.5), 0.5)
    delta *= peak
    u = rs.u0_m[k] + (rs.local[pos] + delta) * rs.step_m[k]
    seg_id = rs.seg[k]
    start = segs.starts[seg_id]
    q = rs.cum_m[start] + u
    px = np.interp(q, rs.cum_m, segs.x_m)
    py = np.interp(q, rs.cum_m, segs.y_m)
    if params.refine_corners:
        px, py = refine_corners(segs.x_m, segs.y_m, rs.cum_m, start, segs.ends[seg_id], q, px, py, params)
    sig = params.sigmas()
    length = rs.length_m[k]
    if params.sigma_unit == "arc_m":
        cov = covariance_xy(px, py, params.loc_std_per_sigma * sig[0], params)
    else:
        cov = covariance_xy(px, py, params.loc_std_per_sigma * sig[0] * length, params)
    s_norm = (u / length).tolist()
    xs, ys, kl, sl = px.tolist(), py.tolist(), a1.tolist(), seg_id.tolist()
    return [
        DominantPoint(
            xs[i], ys[i], math.hypot(xs[i], ys[i]), math.atan2(ys[i], xs[i]), cov[i],
            sig[ident[i]], kl[i], sl[i], "corner", s_norm[i],
        )
        for i in range(pos.size)
    ]


def _localise_one(segs: Segments, rs: css.Resampled, kabs: FloatArray, tr: css.Track, params: CssParams) -> DominantPoint:
    """:func:`_localise` for one track, in plain Python."""
    pos = tr.pos
    k = int(rs.sseg[pos])
    a0, a1, a2 = float(kabs[pos - 1, 0]), float(kabs[pos, 0]), float(kabs[pos + 1, 0])
    den = a0 - 2.0 * a1 + a2
    delta = min(max(0.5 * (a0 - a2) / den, -0.5), 0.5) if den < 0.0 else 0.0
    length = float(rs.length_m[k])
    u = float(rs.u0_m[k]) + (int(rs.local[pos]) + delta) * float(rs.step_m[k])
    seg_id = int(rs.seg[k])
    start, end = int(segs.starts[seg_id]), int(segs.ends[seg_id])
    cum = rs.cum_m
    q = float(cum[start]) + u
    j = min(max(int(cum.searchsorted(q, side="right")), start + 1), end - 1)
    c0, c1 = float(cum[j - 1]), float(cum[j])
    w = (q - c0) / (c1 - c0) if c1 > c0 else 0.0
    px = float(segs.x_m[j - 1]) + w * (float(segs.x_m[j]) - float(segs.x_m[j - 1]))
    py = float(segs.y_m[j - 1]) + w * (float(segs.y_m[j]) - float(segs.y_m[j - 1]))
    if params.refine_corners:
        px, py = refine_one(segs.x_m, segs.y_m, cum, start, end, q, px, py, params)
    sig = params.sigmas()
    loc = params.loc_std_per_sigma * sig[0] * (1.0 if params.sigma_unit == "arc_m" else length)
    rng = math.hypot(px, py)
    brg = math.atan2(py, px)
    return DominantPoint(
        px, py, rng, brg, covariance_one(rng, brg, loc, params), sig[tr.scale_idx], a1, seg_id, "corner", u / length
    )


def _scale_space(
    segs: Segments,
    rs: css.Resampled,
    ext: npt.NDArray[np.bool_],
    kabs: FloatArray,
    params: CssParams,
) -> list[SegmentScaleSpace]:
    out = []
    sig = params.sigmas()
    for k in range(rs.n.size):
        o, n = int(rs.off[k]), int(rs.n[k])
        sid = int(rs.seg[k])
        length = float(rs.length_m[k])
        s_grid = (rs.u0_m[k] + np.arange(n) * rs.step_m[k]) / length
        e = ext[o : o + n]
        kk = kabs[o : o + n]
        st, en = int(segs.starts[sid]), int(segs.ends[sid])
        s_raw = (rs.cum_m[st:en] - rs.cum_m[st]) / length
        out.append(
            SegmentScaleSpace(
                segment_id=sid,
                length_m=length,
                sigmas=sig,
                s_at_scale=[s_grid[e[:, j]] for j in range(len(sig))],
                kappa_at_scale=[kk[e[:, j], j] for j in range(len(sig))],
                x_m=segs.x_m[st:en].copy(),
                y_m=segs.y_m[st:en].copy(),
                s_raw=s_raw,
                s_grid=s_grid,
                kappa_grid=kk.copy(),
            )
        )
    return out
