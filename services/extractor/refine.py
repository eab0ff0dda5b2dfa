"""Localisation of dominant points on the raw scan, corner refinement and covariance.

The CSS localises a dominant point at sigma_min as a path-length position s. The point
itself is read on the raw polyline at s. With ``refine_corners`` the corner is then
placed at the intersection of the two lines fitted (total least squares) to the raw
points on either side of the nearest raw point: between two laser beams the polyline
cuts the corner, the line intersection does not. All functions are vectorised over the
P dominant points of a scan.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from services.extractor.params import CssParams

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]

#: lines meeting at less than this angle are not intersected (rad).
MIN_CORNER_ANGLE_RAD = math.radians(25.0)


def _side_fit(
    x: FloatArray, y: FloatArray, idx: IntArray, w: npt.NDArray[np.bool_]
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """TLS line per row of ``idx`` (P, K) using points where ``w``.

    Returns (mx, my, dx, dy, count): a point on the line, its unit direction, points used.
    """
    wf = w.astype(np.float64)
    cnt = wf.sum(axis=1)
    den = np.maximum(cnt, 1.0)
    px = x[idx] * wf
    py = y[idx] * wf
    mx = px.sum(axis=1) / den
    my = py.sum(axis=1) / den
    ex = (x[idx] - mx[:, None]) * wf
    ey = (y[idx] - my[:, None]) * wf
    sxx = (ex * ex).sum(axis=1)
    syy = (ey * ey).sum(axis=1)
    sxy = (ex * ey).sum(axis=1)
    th = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    return mx, my, np.cos(th), np.sin(th), cnt


def refine_corners(
    x_m: FloatArray,
    y_m: FloatArray,
    cum_m: FloatArray,
    seg_start: IntArray,
    seg_end: IntArray,
    q_m: FloatArray,
    px: FloatArray,
    py: FloatArray,
    params: CssParams,
) -> tuple[FloatArray, FloatArray]:
    """Corner positions (P,) by two-line intersection; falls back to (px, py).

    ``q_m`` is each point's global chord parameter (see ``css.chord_parameter``),
    ``seg_start``/``seg_end`` the raw index range of its segment.
    """
    if q_m.size == 0:
        return px, py
    j = np.searchsorted(cum_m, q_m)
    j = np.clip(j, seg_start, seg_end - 1)
    jl = np.clip(j - 1, seg_start, seg_end - 1)
    c = np.where(np.abs(cum_m[jl] - q_m) < np.abs(cum_m[j] - q_m), jl, j)
    kmax = params.corner_fit_max_points
    o = np.arange(1, kmax + 1)
    ia = c[:, None] - o[None, :]
    ib = c[:, None] + o[None, :]
    wa = ia >= seg_start[:, None]
    wb = ib < seg_end[:, None]
    ia = np.clip(ia, 0, x_m.size - 1)
    ib = np.clip(ib, 0, x_m.size - 1)
    near = (o <= 2)[None, :]  # the two nearest raw points of a side are always used
    wa &= near | (np.abs(cum_m[ia] - cum_m[c][:, None]) <= params.corner_fit_arc_m)
    wb &= near | (np.abs(cum_m[ib] - cum_m[c][:, None]) <= params.corner_fit_arc_m)
    ax, ay, adx, ady, na = _side_fit(x_m, y_m, ia, wa)
    bx, by, bdx, bdy, nb = _side_fit(x_m, y_m, ib, wb)
    cross = adx * bdy - ady * bdx
    with np.errstate(divide="ignore", invalid="ignore"):
        t = ((bx - ax) * bdy - (by - ay) * bdx) / cross
        cx = ax + t * adx
        cy = ay + t * ady
    # the true corner lies within the chords around the nearest raw point
    cl = np.clip(c - 1, seg_start, seg_end - 1)
    cr = np.clip(c + 1, seg_start, seg_end - 1)
    reach = np.maximum(cum_m[c] - cum_m[cl], cum_m[cr] - cum_m[c]) + 0.05
    dist = np.hypot(cx - x_m[c], cy - y_m[c])
    ok = (na >= 2) & (nb >= 2) & (np.abs(cross) >= math.sin(MIN_CORNER_ANGLE_RAD))
    ok &= np.isfinite(cx) & np.isfinite(cy) & (dist <= reach)
    return np.where(ok, cx, px), np.where(ok, cy, py)


def covariance_xy(
    x_m: FloatArray, y_m: FloatArray, extra_std_m: FloatArray, params: CssParams
) -> FloatArray:
    """Covariance (P, 2, 2) in m^2: range/bearing noise through the polar Jacobian
    plus an isotropic localisation term ``extra_std_m**2``."""
    r = np.hypot(x_m, y_m)
    b = np.arctan2(y_m, x_m)
    cb, sb = np.cos(b), np.sin(b)
    sr2 = params.range_noise_m**2
    sb2 = (r * params.bearing_noise_rad) ** 2
    cov = np.empty((x_m.size, 2, 2))
    e2 = extra_std_m**2
    cov[:, 0, 0] = cb * cb * sr2 + sb * sb * sb2 + e2
    cov[:, 1, 1] = sb * sb * sr2 + cb * cb * sb2 + e2
    cov[:, 0, 1] = cov[:, 1, 0] = cb * sb * (sr2 - sb2)
    return cov
