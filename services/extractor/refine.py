"""Localisation of dominant points on the raw scan, corner refinement and covariance.

The CSS localises a dominant point at sigma_min as a path-length position s. The point
itself is read on the raw polyline at s. With ``refine_corners`` the corner is then
placed at the intersection of the two lines fitted (total least squares) to the raw
points on either side of the nearest raw point: between two laser beams the polyline
cuts the corner, the line intersection does not. All functions are vectorised over the
P dominant points of a scan.

A side's fit window ends at a bend of its raw points (``split_side``): a weaker corner
next to the refined one (one below the identification floor is no dominant point, so
the dominant points cannot bound the window) would otherwise tilt the fitted line and
move the intersection by 8-11 cm (a 40 deg corner 0.3-0.5 m from a 60 deg one). The
test compares the residuals of one line with those of two lines broken at the best
raw point (a likelihood-ratio test, the noise estimated from the residuals themselves
with a floor).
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


#: up to this many points, :func:`refine_one` per point is cheaper than the vectorised path.
SMALL_BATCH = 5


def _tls(xs: list[float], ys: list[float], x0: float, y0: float) -> tuple[float, float, float, float]:
    """Total-least-squares line through points (relative to x0, y0): mean and unit direction."""
    sx = sy = sxx = syy = sxy = 0.0
    for x, y in zip(xs, ys, strict=True):
        dx, dy = x - x0, y - y0
        sx += dx
        sy += dy
        sxx += dx * dx
        syy += dy * dy
        sxy += dx * dy
    n = len(xs)
    mx, my = sx / n, sy / n
    th = 0.5 * math.atan2(2.0 * (sxy / n - mx * my), (sxx / n - mx * mx) - (syy / n - my * my))
    return mx, my, math.cos(th), math.sin(th)


#: numerical floor of the split test, per fitted point (m^2): (1 mm)^2, the LMS range
#: resolution; a noiseless leg's rounding residuals stay below it.
SPLIT_FLOOR_M2 = 1e-6


def split_threshold(p: float) -> float:
    """Critical value of chi-square with 2 degrees of freedom at significance ``p``
    (closed form: -2 ln p; 9.21 at 0.01): one line against two lines broken at a raw
    point adds 2 parameters (a direction and an offset)."""
    return -2.0 * math.log(p)


def _sse(xs: list[float], ys: list[float], lo: int, hi: int, x0: float, y0: float) -> float:
    """Sum of squared perpendicular residuals (m^2) of the total-least-squares line
    through points lo..hi-1 (relative to x0, y0): n x the smaller eigenvalue of their
    covariance."""
    n = hi - lo
    if n < 3:
        return 0.0
    sx = sy = sxx = syy = sxy = 0.0
    for i in range(lo, hi):
        dx, dy = xs[i] - x0, ys[i] - y0
        sx += dx
        sy += dy
        sxx += dx * dx
        syy += dy * dy
        sxy += dx * dy
    mx, my = sx / n, sy / n
    a, b, c = sxx / n - mx * mx, syy / n - my * my, sxy / n - mx * my
    lam = 0.5 * (a + b) - math.sqrt(0.25 * (a - b) * (a - b) + c * c)
    return n * max(lam, 0.0)


def split_side(
    xs: list[float], ys: list[float], lo: int, hi: int, inner_hi: bool, x0: float, y0: float,
    params: CssParams,
) -> tuple[int, int]:
    """The fit window [lo, hi) of one side, ended at a bend: while it has k >= 4 points,
    the break b (the inner part keeps >= 2 points, the outer >= 2) that minimises the
    two lines' residuals S2 is found. The likelihood ratio of one line (residuals S1)
    against two is (S1 - S2) / sigma^2, chi-square(2) under one line; sigma^2 is
    estimated by S2 / (k - 4) (none for k = 4: the two 2-point lines fit exactly), but no
    lower than ``corner_fit_noise_m`` squared (a few points estimate it badly). Above
    ``split_threshold(corner_fit_split_p)`` (and above ``SPLIT_FLOOR_M2`` per point)
    the window keeps only the inner part (the points nearer the corner: at ``hi`` when
    ``inner_hi``, else at ``lo``) and is tested again. The best of several breaks is
    taken, so the true level is above p: a choice, measured in docs/extractor.md.
    ``corner_fit_split_p`` 0 never splits."""
    p = params.corner_fit_split_p
    if p <= 0.0:
        return lo, hi
    chi2 = split_threshold(p)
    var_min = params.corner_fit_noise_m * params.corner_fit_noise_m
    while hi - lo >= 4:
        k = hi - lo
        one = _sse(xs, ys, lo, hi, x0, y0)
        best, bb = one, 0
        for b in range(2, k - 1):
            mid = hi - b if inner_hi else lo + b
            t = _sse(xs, ys, lo, mid, x0, y0) + _sse(xs, ys, mid, hi, x0, y0)
            if t < best:
                best, bb = t, b
        var = max(best / (k - 4), var_min) if k > 4 else var_min
        if bb == 0 or one - best <= max(k * SPLIT_FLOOR_M2, chi2 * var):
            break
        if inner_hi:
            lo = hi - bb
        else:
            hi = lo + bb
    return lo, hi


def refine_one(
    x_m: FloatArray,
    y_m: FloatArray,
    cum_m: FloatArray,
    seg_start: int,
    seg_end: int,
    q_m: float,
    px: float,
    py: float,
    params: CssParams,
) -> tuple[float, float]:
    """:func:`refine_corners` for one point, in plain Python (same rules, same result)."""
    j = min(max(int(cum_m.searchsorted(q_m)), seg_start), seg_end - 1)
    jl = max(j - 1, seg_start)
    c = jl if abs(float(cum_m[jl]) - q_m) < abs(float(cum_m[j]) - q_m) else j
    kmax = params.corner_fit_max_points
    cc = float(cum_m[c])
    arc = params.corner_fit_arc_m
    lo_b, hi_b = cum_m.searchsorted((cc - arc, cc + arc)).tolist()
    a_lo = max(min(lo_b, c - 2), c - kmax, seg_start)
    b_hi = min(max(hi_b, c + 3), c + kmax + 1, seg_end)
    if c - a_lo < 2 or b_hi - (c + 1) < 2:
        return px, py
    x0, y0 = float(x_m[c]), float(y_m[c])
    xs, ys = x_m[a_lo:b_hi].tolist(), y_m[a_lo:b_hi].tolist()
    al, ah = split_side(xs, ys, 0, c - a_lo, True, x0, y0, params)
    bl, bh = split_side(xs, ys, c + 1 - a_lo, b_hi - a_lo, False, x0, y0, params)
    ax, ay, adx, ady = _tls(xs[al:ah], ys[al:ah], x0, y0)
    bx, by, bdx, bdy = _tls(xs[bl:bh], ys[bl:bh], x0, y0)
    cross = adx * bdy - ady * bdx
    if abs(cross) < math.sin(MIN_CORNER_ANGLE_RAD):
        return px, py
    t = ((bx - ax) * bdy - (by - ay) * bdx) / cross
    ex, ey = ax + t * adx, ay + t * ady  # relative to the nearest raw point
    cl, cr = max(c - 1, seg_start), min(c + 1, seg_end - 1)
    reach = max(cc - float(cum_m[cl]), float(cum_m[cr]) - cc) + 0.05
    if ex * ex + ey * ey > reach * reach:
        return px, py
    return ex + x0, ey + y0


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
    ``seg_start``/``seg_end`` the raw index range of its segment. Side A uses the raw
    points before the nearest raw point c, side B those after it: at least the two
    nearest, then up to ``corner_fit_max_points`` within ``corner_fit_arc_m`` of c,
    ended at a bend (:func:`split_side`). Lines are total-least-squares fits from prefix
    sums (O(1) per side). The
    intersection is kept if the lines meet at >= MIN_CORNER_ANGLE_RAD and it lies
    within the chords next to c (plus 5 cm).
    """
    if q_m.size == 0:
        return px, py
    if q_m.size <= SMALL_BATCH:
        xy = [
            refine_one(x_m, y_m, cum_m, int(a), int(b), float(q), float(u), float(v), params)
            for a, b, q, u, v in zip(seg_start, seg_end, q_m, px, py, strict=True)
        ]
        return np.array([p[0] for p in xy]), np.array([p[1] for p in xy])
    m = x_m.size
    j = np.minimum(np.maximum(cum_m.searchsorted(q_m), seg_start), seg_end - 1)
    jl = np.maximum(j - 1, seg_start)
    c = np.where(np.abs(cum_m[jl] - q_m) < np.abs(cum_m[j] - q_m), jl, j)
    kmax = params.corner_fit_max_points
    cc = cum_m[c]
    arc = params.corner_fit_arc_m
    bounds = cum_m.searchsorted(np.concatenate((cc - arc, cc + arc)))
    n_p = q_m.size
    a_lo = np.maximum(np.maximum(np.minimum(bounds[:n_p], c - 2), c - kmax), seg_start)
    # side="left" at cc + arc: the first index beyond is where cum > cc + arc, up to ties
    b_hi = np.minimum(np.minimum(np.maximum(bounds[n_p:], c + 3), c + kmax + 1), seg_end)
    lo = np.concatenate((a_lo, c + 1))
    hi = np.concatenate((c, b_hi))
    # prefix sums (M+1, 5) of the raw points, relative to a reference for precision
    x0, y0 = float(x_m[c[0]]), float(y_m[c[0]])
    dx, dy = x_m - x0, y_m - y0
    pre = np.zeros((m + 1, 5))
    np.cumsum(np.column_stack((dx, dy, dx * dx, dy * dy, dx * dy)), axis=0, out=pre[1:])
    if params.corner_fit_split_p > 0.0:
        inner_hi = np.arange(2 * n_p) < n_p  # side A ends at c, side B starts after it
        lo, hi = _split_sides(pre, lo, hi, inner_hi, params)
    sums = pre[hi] - pre[lo]  # (2P, 5)
    cnt = hi - lo
    inv = 1.0 / np.maximum(cnt, 1)
    mx, my = sums[:, 0] * inv, sums[:, 1] * inv
    sxx = sums[:, 2] * inv - mx * mx
    syy = sums[:, 3] * inv - my * my
    sxy = sums[:, 4] * inv - mx * my
    th = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    ux, uy = np.cos(th), np.sin(th)
    ax, ay, adx, ady = mx[:n_p], my[:n_p], ux[:n_p], uy[:n_p]
    bx, by, bdx, bdy = mx[n_p:], my[n_p:], ux[n_p:], uy[n_p:]
    cross = adx * bdy - ady * bdx
    ok = (cnt[:n_p] >= 2) & (cnt[n_p:] >= 2) & (np.abs(cross) >= math.sin(MIN_CORNER_ANGLE_RAD))
    t = ((bx - ax) * bdy - (by - ay) * bdx) / np.where(ok, cross, 1.0)
    cx = ax + t * adx + x0
    cy = ay + t * ady + y0
    cl = np.maximum(c - 1, seg_start)
    cr = np.minimum(c + 1, seg_end - 1)
    reach = np.maximum(cc - cum_m[cl], cum_m[cr] - cc) + 0.05
    ex, ey = cx - x_m[c], cy - y_m[c]
    ok &= ex * ex + ey * ey <= reach * reach
    return np.where(ok, cx, px), np.where(ok, cy, py)


def _sse_v(pre: FloatArray, lo: IntArray, hi: IntArray) -> FloatArray:
    """:func:`_sse` of the ranges [lo, hi) from prefix sums (see refine_corners)."""
    sums = pre[hi] - pre[lo]
    n = hi - lo
    inv = 1.0 / np.maximum(n, 1)
    mx, my = sums[:, 0] * inv, sums[:, 1] * inv
    a = sums[:, 2] * inv - mx * mx
    b = sums[:, 3] * inv - my * my
    c = sums[:, 4] * inv - mx * my
    lam = 0.5 * (a + b) - np.sqrt(0.25 * (a - b) * (a - b) + c * c)
    return np.where(n >= 3, n * np.maximum(lam, 0.0), 0.0)


def _split_sides(
    pre: FloatArray, lo: IntArray, hi: IntArray, inner_hi: npt.NDArray[np.bool_], params: CssParams
) -> tuple[IntArray, IntArray]:
    """:func:`split_side` of every side at once (windows [lo, hi), prefix sums ``pre``)."""
    chi2 = split_threshold(params.corner_fit_split_p)
    var_min = params.corner_fit_noise_m * params.corner_fit_noise_m
    lo, hi = lo.copy(), hi.copy()
    active = np.flatnonzero(hi - lo >= 4)
    while active.size:
        lo_a, hi_a, inn = lo[active], hi[active], inner_hi[active]
        k = hi_a - lo_a
        one = _sse_v(pre, lo_a, hi_a)
        best = np.full(active.size, np.inf)
        bb = np.zeros(active.size, dtype=np.intp)
        for b in range(2, int(k.max()) - 1):
            mid = np.clip(np.where(inn, hi_a - b, lo_a + b), lo_a, hi_a)  # b > k - 2: unused
            t = np.where(b <= k - 2, _sse_v(pre, lo_a, mid) + _sse_v(pre, mid, hi_a), np.inf)
            better = t < best
            best = np.where(better, t, best)
            bb = np.where(better, b, bb)
        var = np.where(k > 4, best / np.maximum(k - 4, 1), 0.0)
        allowed = chi2 * np.maximum(var, var_min)
        split = (best < one) & (one - best > np.maximum(k * SPLIT_FLOOR_M2, allowed))
        lo[active] = np.where(split & inn, hi_a - bb, lo_a)
        hi[active] = np.where(split & ~inn, lo_a + bb, hi_a)
        active = active[split & (hi[active] - lo[active] >= 4)]
    return lo, hi


def covariance_xy(
    x_m: FloatArray, y_m: FloatArray, extra_std_m: FloatArray | float, params: CssParams
) -> FloatArray:
    """Covariance (P, 2, 2) in m^2: range/bearing noise through the polar Jacobian
    plus an isotropic localisation term ``extra_std_m**2``."""
    r = np.sqrt(x_m * x_m + y_m * y_m)
    inv = 1.0 / np.maximum(r, 1e-12)
    cb, sb = x_m * inv, y_m * inv
    sr2 = params.range_noise_m**2
    sb2 = (r * params.bearing_noise_rad) ** 2
    cov = np.empty((x_m.size, 2, 2))
    e2 = np.square(extra_std_m)
    cov[:, 0, 0] = cb * cb * sr2 + sb * sb * sb2 + e2
    cov[:, 1, 1] = sb * sb * sr2 + cb * cb * sb2 + e2
    cov[:, 0, 1] = cov[:, 1, 0] = cb * sb * (sr2 - sb2)
    return cov


def covariance_one(range_m: float, bearing_rad: float, extra_std_m: float, params: CssParams,
                   along_extra_m: float | None = None) -> FloatArray:
    """:func:`covariance_xy` for one point given in polar form (2, 2). ``along_extra_m``
    (>= ``extra_std_m``; default: the same) replaces the extra std along the ray (a
    pole's radius ambiguity), ``extra_std_m`` stays across it."""
    cb, sb = math.cos(bearing_rad), math.sin(bearing_rad)
    sr2 = params.range_noise_m**2
    sb2 = (range_m * params.bearing_noise_rad) ** 2
    e2 = extra_std_m * extra_std_m
    a2 = e2 if along_extra_m is None else along_extra_m * along_extra_m
    sr2 += a2 - e2  # the along-ray excess is range variance
    off = cb * sb * (sr2 - sb2)
    return np.array([[cb * cb * sr2 + sb * sb * sb2 + e2, off], [off, sb * sb * sr2 + cb * cb * sb2 + e2]])
